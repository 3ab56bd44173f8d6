//! The clap definitions: every subcommand, its flags and their value parsers.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

/// Evolutionary model-predictive control for lab rigs.
#[derive(Debug, Parser)]
#[command(name = "evompc", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands, each with its flags.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the closed loop on the simulated driver with a virtual clock, as fast as the
    /// CPU allows, and print a summary.
    Sim(SimArgs),
    /// Run the controller in real time against the configured driver (the daemon).
    Run(RunArgs),
    /// The servo timing loop alone: print the wake-up latency histogram (like cyclictest).
    Latency(LatencyArgs),
    /// Benchmarks: the daemon beside cyclictest, or the optimizer's rollouts against a
    /// plain loop.
    Bench {
        /// The benchmark to run.
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// Check the link to the configured board: firmware errors, bus voltage, one feedback
    /// line, the round-trip time.
    Probe {
        /// Configuration file (its `[driver]` section).
        #[arg(long)]
        config: PathBuf,
    },
    /// Validate a configuration file without running anything; print the plant's
    /// parameters in effect.
    CheckConfig {
        /// Configuration file.
        file: PathBuf,
    },
    /// The live summary of a running daemon's console ([console] listen).
    Status {
        /// The console's address: host:port or a Unix socket path.
        #[arg(long, default_value = "127.0.0.1:8642")]
        connect: String,
    },
    /// Change tunable keys of a running daemon at its next interval boundary, or save
    /// the configuration as tuned so far.
    Tune(TuneArgs),
    /// Summarise a deadline-miss log for tuning: counts per kind and phase, the worst
    /// cases, lateness histograms, and what to change.
    Misses {
        /// The log ([daemon] deadline_log).
        file: PathBuf,
        /// Also draw lateness against time and the histograms here (PNG).
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// List the plants this program knows (`[plant] kind`), with their states, inputs,
    /// units and default parameters.
    Plants,
    /// Run one of the chapter's experiments (shared/spec/experiments.md) on the simulator,
    /// or `grid` over any configuration: its table as CSV and Markdown, and its figures
    /// as PNG, in DIR.
    Experiment(ExperimentArgs),
    /// Combine the partial files of `experiment --shard` runs into the tables and figures
    /// an unsharded run writes.
    Merge {
        /// Directories holding NAME.part-I-of-N.jsonl files.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Where to write (default: the first directory).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Draw a telemetry CSV (from `run` or `sim`) as a PNG: one panel per column against t.
    Plot(PlotArgs),
    /// Fit parameters of the configuration's model to a logged run (Levenberg–Marquardt,
    /// multiple shooting): each with its standard error, the residual before and after,
    /// the fitted TOML snippet and a figure of logged against simulated outputs.
    Identify(IdentifyArgs),
}

// The flags of `evompc identify` (its about is the variant's doc comment).
#[derive(Debug, clap::Args)]
pub struct IdentifyArgs {
    /// Configuration file: its [model] (or [plant]) is the model fitted.
    #[arg(long)]
    pub config: PathBuf,
    /// The logged run (a telemetry CSV of `run` or `sim`).
    #[arg(long)]
    pub telemetry: PathBuf,
    /// Parameters to fit, comma-separated: K1 (in [model.params] where the file has a
    /// [model], else [plant.params]) or plant.params.K1 / model.params.K1.
    #[arg(long, value_delimiter = ',', required = true)]
    pub fit: Vec<String>,
    /// STATE=COLUMN: a model state or input logged under another name (repeatable),
    /// e.g. phi_dd=setpoint for the reduced beam's input.
    #[arg(long = "column", value_parser = mapping)]
    pub columns: Vec<(String, String)>,
    /// States compared, comma-separated (default: the model's logged coordinates).
    #[arg(long, value_delimiter = ',')]
    pub outputs: Vec<String>,
    /// States fitted as free initial values of each window although logged, e.g. a
    /// rig's estimated rates (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub free: Vec<String>,
    /// Samples per shooting window: each starts from the logged state.
    #[arg(long, default_value_t = 10)]
    pub window: usize,
    /// Write the fitted [TABLE.params] snippet here (default: the telemetry's name
    /// with .fit.toml).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Draw logged against simulated outputs here (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

fn mapping(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((a, b)) if !a.is_empty() && !b.is_empty() => Ok((a.to_string(), b.to_string())),
        _ => Err(format!("expected STATE=COLUMN, got \"{s}\"")),
    }
}

// The flags of `evompc sim` (its about is the variant's doc comment).
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Configuration file.
    #[arg(long)]
    pub config: PathBuf,
    /// Simulated time (seconds, or e.g. "90s"; at most an hour); default: the config's
    /// run.duration, else 10 s.
    #[arg(long, value_parser = sim_seconds)]
    pub duration: Option<f64>,
    /// Seed of every random choice; default: the config's run.seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write one CSV row per T_s sample here ("{run}" in the name: the first free
    /// run number).
    #[arg(long)]
    pub telemetry: Option<PathBuf>,
    /// Overwrite an existing telemetry file.
    #[arg(long)]
    pub force: bool,
}

// The flags of `evompc run` (its about is the variant's doc comment).
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Configuration file.
    #[arg(long)]
    pub config: PathBuf,
    /// Stop after this long (seconds, or e.g. "90s", "5min"); default: until a signal.
    #[arg(long, value_parser = run_seconds)]
    pub duration: Option<f64>,
    /// Write one CSV row per T_s sample here.
    #[arg(long)]
    pub telemetry: Option<PathBuf>,
    /// Write timing statistics here at exit.
    #[arg(long)]
    pub stats_json: Option<PathBuf>,
    /// Overwrite existing telemetry and statistics files (without it they are an
    /// error before anything is armed; "{run}" in a name picks a fresh run number).
    #[arg(long)]
    pub force: bool,
    /// Serve the operator's console here (host:port on loopback, or a socket path),
    /// over `[console] listen`; tuning still needs the file's token_file and
    /// [console.tune].
    #[arg(long)]
    pub console: Option<String>,
}

// The flags of `evompc latency` (its about is the variant's doc comment).
#[derive(Debug, clap::Args)]
pub struct LatencyArgs {
    /// Loop period (e.g. "1ms", "250us").
    #[arg(long, default_value = "1ms", value_parser = loop_period)]
    pub period: f64,
    /// How long to measure (e.g. "60s").
    #[arg(long, default_value = "10s", value_parser = measure_seconds)]
    pub duration: f64,
    /// SCHED_FIFO priority, 0..=99 (0: normal scheduling).
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(0..=99))]
    pub priority: u8,
    /// CPU to pin the loop to.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Also write the numbers as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

// The flags of `evompc tune` (its about is the variant's doc comment).
#[derive(Debug, clap::Args)]
pub struct TuneArgs {
    /// The console's address: host:port or a Unix socket path.
    #[arg(long, default_value = "127.0.0.1:8642")]
    pub connect: String,
    /// The token file ([console] token_file); default: $EVOMPC_CONSOLE_TOKEN.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Write the configuration as tuned so far here (a valid TOML file).
    #[arg(long)]
    pub save: Option<PathBuf>,
    /// Changes, e.g. mpc.track[0].weight=2.5 mpc.ea.sigma=0.002.
    #[arg(required_unless_present = "save")]
    pub changes: Vec<String>,
}

// The flags of `evompc experiment` (its about is the variant's doc comment).
#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    /// The experiment (`all`: every one, in order); `--list` names them.
    #[arg(required_unless_present = "list")]
    pub name: Option<String>,
    /// List the experiments and what each is.
    #[arg(long)]
    pub list: bool,
    /// Output directory (created if missing).
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// Runs per cell (default: the spec's, 10 or 20).
    #[arg(long)]
    pub runs: Option<u32>,
    /// Seed of run 0; run i uses seed + i.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Worker threads (default: one per core).
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=1024))]
    pub threads: Option<u16>,
    /// Do only the I-th of N disjoint slices of the runs (e.g. 2/8) and write a partial
    /// file for `evompc merge`.
    #[arg(long)]
    pub shard: Option<crate::experiment::Shard>,
    /// Cut every run to this much simulated time (a quick look: not the spec's tables).
    #[arg(long, value_parser = sim_seconds)]
    pub duration: Option<f64>,
    /// Overwrite existing results.
    #[arg(long)]
    pub force: bool,
    /// Keep the finished runs of an interrupted run in DIR and do only the rest.
    #[arg(long)]
    pub resume: bool,
    /// `grid`: the configuration to vary (any plant this program knows).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// `grid`: a key and its values, KEY=V1,V2,… (repeat for a cartesian product; the
    /// first key is the figure's x axis), e.g. --set mpc.interval=1,2,4.
    #[arg(long = "set", value_name = "KEY=V1,V2,…")]
    pub set: Vec<String>,
    /// `grid`: what the figure draws against the first key: mean_e, max_e, mean_abs_u,
    /// rollouts_per_tc or cpu_s.
    #[arg(long, default_value = "mean_e")]
    pub metric: String,
}

// The flags of `evompc plot` (its about is the variant's doc comment).
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// Telemetry CSV.
    pub telemetry: PathBuf,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Columns to draw, comma-separated; `a+b` draws two in one panel (default:
    /// every column but t).
    #[arg(long, value_delimiter = ',')]
    pub columns: Vec<String>,
}

/// `evompc bench ...`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// The daemon in real time beside cyclictest (servo wake latency, tick time,
    /// optimizer generations per T_c).
    Daemon {
        /// Configuration file.
        #[arg(long, default_value = "config/beam.toml")]
        config: PathBuf,
        /// How long (e.g. "30s").
        #[arg(long, default_value = "20s", value_parser = measure_seconds)]
        duration: f64,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Run with the console on and this many streaming clients, plus one that never
        /// reads (0: console as the file says).
        #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u16).range(0..=255))]
        console_clients: u16,
    },
    /// The optimizer's rollouts per second inside full generations, beside a plain
    /// rollout loop of the same model (and the C reference, if given).
    Optimizer {
        /// Configuration file (an MPC one).
        #[arg(long, default_value = "config/beam-mbpc.toml")]
        config: PathBuf,
        /// EA instances running at once, one per thread.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
        threads: u16,
        /// Generations per interval (default: the configuration's K).
        #[arg(long)]
        generations: Option<u32>,
        /// Seconds per measured figure.
        #[arg(long, default_value = "2s", value_parser = measure_seconds)]
        seconds: f64,
        /// The C reference binary (shared/bench/rollout_limit.c built with
        /// `gcc -O3 -march=native`), run before and after.
        #[arg(long)]
        reference: Option<PathBuf>,
        /// Write the report as JSON here; `-`: one line, last on stdout.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

/// A duration given as plain seconds ("0.5") or with a unit ("1ms", "60s", "5min").
fn parse_seconds(s: &str) -> Result<f64, String> {
    if let Ok(v) = s.parse::<f64>() {
        return if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{}: not a finite number of seconds", shown(s)))
        };
    }
    humantime::parse_duration(s)
        .map(|d| d.as_secs_f64())
        .map_err(|e| format!("{}: {e}", shown(s)))
}

/// A bad value as the user may see it again: at most 40 characters, control characters
/// escaped (a terminal must not act on them).
fn shown(s: &str) -> String {
    crate::config::ConfigError::quote(s)
}

/// Seconds in `(0, max]`.
fn seconds_up_to(s: &str, max: f64) -> Result<f64, String> {
    let v = parse_seconds(s)?;
    if v > 0.0 && v <= max {
        Ok(v)
    } else {
        Err(format!(
            "{}: must be more than 0 s and at most {max} s",
            shown(s)
        ))
    }
}

/// `sim --duration`: simulated seconds.
fn sim_seconds(s: &str) -> Result<f64, String> {
    seconds_up_to(s, crate::config::MAX_SIM_DURATION)
}

/// `run --duration`: wall-clock seconds.
fn run_seconds(s: &str) -> Result<f64, String> {
    seconds_up_to(s, crate::config::MAX_RUN_DURATION)
}

/// `latency --period`: from 10 µs (a zero period would spin at real-time priority) to 1 s.
fn loop_period(s: &str) -> Result<f64, String> {
    let v = parse_seconds(s)?;
    if (1e-5..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{}: must be from 10us to 1s", shown(s)))
    }
}

/// `latency` and `bench --duration`: up to a day.
fn measure_seconds(s: &str) -> Result<f64, String> {
    seconds_up_to(s, 86_400.0)
}
