//! The command line: clap definitions, one function per subcommand, and [`App`], which
//! gives a program the whole command line over its set of plants. `main.rs` is
//! `App::new().run()`; a user's binary registers its plants first.
//!
//! Invariant: every subcommand reads configurations through the app's registry, so a
//! registered plant gets the same logging, errors and exit codes as the built-in ones.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::config::{Config, ConfigError, Params};
use crate::model::Model;
use crate::plants::Registry;
use crate::sim::{RunOptions, Simulation};
use crate::task::TaskSpec;
use crate::telemetry::Summary;

/// `println!` that returns the error instead of panicking on a closed or full stdout.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*).map_err($crate::cli::StdoutError)?
    }};
}

/// `print!` that returns the error instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*).map_err($crate::cli::StdoutError)?
    }};
}

/// Evolutionary model-predictive control for lab rigs.
#[derive(Debug, Parser)]
#[command(name = "evompc", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the closed loop on the simulated driver with a virtual clock, as fast as the
    /// CPU allows, and print a summary.
    Sim {
        /// Configuration file.
        #[arg(long)]
        config: PathBuf,
        /// Simulated time (seconds, or e.g. "90s"; at most an hour); default: the config's
        /// run.duration, else 10 s.
        #[arg(long, value_parser = sim_seconds)]
        duration: Option<f64>,
        /// Seed of every random choice; default: the config's run.seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Write one CSV row per T_s sample here ("{run}" in the name: the first free
        /// run number).
        #[arg(long)]
        telemetry: Option<PathBuf>,
        /// Overwrite an existing telemetry file.
        #[arg(long)]
        force: bool,
    },
    /// Run the controller in real time against the configured driver (the daemon).
    Run {
        /// Configuration file.
        #[arg(long)]
        config: PathBuf,
        /// Stop after this long (seconds, or e.g. "90s", "5min"); default: until a signal.
        #[arg(long, value_parser = run_seconds)]
        duration: Option<f64>,
        /// Write one CSV row per T_s sample here.
        #[arg(long)]
        telemetry: Option<PathBuf>,
        /// Write timing statistics here at exit.
        #[arg(long)]
        stats_json: Option<PathBuf>,
        /// Overwrite existing telemetry and statistics files (without it they are an
        /// error before anything is armed; "{run}" in a name picks a fresh run number).
        #[arg(long)]
        force: bool,
        /// Serve the operator's console here (host:port on loopback, or a socket path),
        /// over `[console] listen`; tuning still needs the file's token_file and
        /// [console.tune].
        #[arg(long)]
        console: Option<String>,
    },
    /// The servo timing loop alone: print the wake-up latency histogram (like cyclictest).
    Latency {
        /// Loop period (e.g. "1ms", "250us").
        #[arg(long, default_value = "1ms", value_parser = loop_period)]
        period: f64,
        /// How long to measure (e.g. "60s").
        #[arg(long, default_value = "10s", value_parser = measure_seconds)]
        duration: f64,
        /// SCHED_FIFO priority, 0..=99 (0: normal scheduling).
        #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(0..=99))]
        priority: u8,
        /// CPU to pin the loop to.
        #[arg(long)]
        cpu: Option<usize>,
        /// Also write the numbers as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Benchmarks: the daemon beside cyclictest, or the optimizer's rollouts against a
    /// plain loop.
    Bench {
        /// Which.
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
    Tune {
        /// The console's address: host:port or a Unix socket path.
        #[arg(long, default_value = "127.0.0.1:8642")]
        connect: String,
        /// The token file ([console] token_file); default: $EVOMPC_CONSOLE_TOKEN.
        #[arg(long)]
        token_file: Option<PathBuf>,
        /// Write the configuration as tuned so far here (a valid TOML file).
        #[arg(long)]
        save: Option<PathBuf>,
        /// Changes, e.g. mpc.track[0].weight=2.5 mpc.ea.sigma=0.002.
        #[arg(required_unless_present = "save")]
        changes: Vec<String>,
    },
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
    /// Run one of the chapter's experiments (shared/spec/experiments.md) on the simulator:
    /// its table as CSV and Markdown, and its figures as PNG, in DIR.
    Experiment {
        /// The experiment (`all`: every one, in order); `--list` names them.
        #[arg(required_unless_present = "list")]
        name: Option<String>,
        /// List the experiments and what each is.
        #[arg(long)]
        list: bool,
        /// Output directory (created if missing).
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// Runs per cell (default: the spec's, 10 or 20).
        #[arg(long)]
        runs: Option<u32>,
        /// Seed of run 0; run i uses seed + i.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Worker threads (default: one per core).
        #[arg(long, value_parser = clap::value_parser!(u16).range(1..=1024))]
        threads: Option<u16>,
        /// Do only the I-th of N disjoint slices of the runs (e.g. 2/8) and write a partial
        /// file for `evompc merge`.
        #[arg(long)]
        shard: Option<crate::experiment::Shard>,
        /// Cut every run to this much simulated time (a quick look: not the spec's tables).
        #[arg(long, value_parser = sim_seconds)]
        duration: Option<f64>,
        /// Overwrite existing results.
        #[arg(long)]
        force: bool,
        /// Keep the finished runs of an interrupted run in DIR and do only the rest.
        #[arg(long)]
        resume: bool,
    },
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
    Plot {
        /// Telemetry CSV.
        telemetry: PathBuf,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
        /// Columns to draw, comma-separated; `a+b` draws two in one panel (default:
        /// every column but t).
        #[arg(long, value_delimiter = ',')]
        columns: Vec<String>,
    },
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

use crate::logging::flush_logs;
pub use crate::logging::init_logging;

/// A parent may start us with stdin, stdout or stderr closed; the next file we open would
/// then take that descriptor, and log lines would land in the telemetry. Each closed one
/// is pointed at /dev/null first.
fn reserve_standard_fds() {
    for fd in 0..3 {
        // SAFETY: F_GETFD only queries the descriptor; open() with a static C string
        // returns the lowest free descriptor, which is `fd` when `fd` is closed.
        unsafe {
            if libc::fcntl(fd, libc::F_GETFD) == -1 {
                libc::open(c"/dev/null".as_ptr(), libc::O_RDWR);
            }
        }
    }
}

/// A program with evompc's whole command line (run, sim, check-config, probe, latency,
/// bench, experiment, …) over a set of plants: the chapter's, and any a lab registers.
///
/// ```no_run
/// use evompc::config::{ConfigError, Params};
/// use evompc::model::Model;
///
/// #[derive(Debug, Clone)]
/// struct Rig { gain: f64 }
///
/// impl Model for Rig {
///     fn name(&self) -> &str { "rig" }
///     fn state_names(&self) -> &[&'static str] { &["x", "x_dot"] }
///     fn input_names(&self) -> &[&'static str] { &["force"] }
///     fn dof(&self) -> usize { 1 }
///     fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
///         dx[0] = x[1];
///         dx[1] = self.gain * u[0];
///     }
///     fn boxed_clone(&self) -> Box<dyn Model> { Box::new(self.clone()) }
/// }
///
/// fn main() -> std::process::ExitCode {
///     evompc::App::new()
///         .plant("my-rig", |p: &Params| -> Result<Rig, ConfigError> {
///             Ok(Rig { gain: p.positive("gain", 1.0)? })
///         })
///         .run()
/// }
/// ```
#[derive(Debug, Clone)]
pub struct App {
    registry: Registry,
}

impl Default for App {
    fn default() -> Self {
        App::new()
    }
}

impl App {
    /// The built-in plants ([`Registry::builtin`]).
    pub fn new() -> Self {
        App {
            registry: Registry::builtin(),
        }
    }

    /// Registers a plant: `[plant] kind = "name"` (or `[model] kind`) is then built by
    /// `ctor` from the file's `[plant.params]` (`[model.params]`) table.
    pub fn plant<M, F>(mut self, name: &str, ctor: F) -> Self
    where
        M: Model + 'static,
        F: Fn(&Params<'_>) -> Result<M, ConfigError> + Send + Sync + 'static,
    {
        self.registry = self.registry.with(name, ctor);
        self
    }

    /// The plants registered so far.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// Parses the process's command line and runs it; errors are printed here and
    /// mapped to exit codes (docs/daemon.md lists them).
    pub fn run(self) -> ExitCode {
        self.run_from(std::env::args_os())
    }

    /// [`App::run`] with the given arguments (the first is the program's name).
    pub fn run_from<I, T>(self, args: I) -> ExitCode
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        reserve_standard_fds();
        // A file-size limit (RLIMIT_FSIZE) must fail the write (EFBIG), which the outputs
        // handle, not kill the process with the actuator driving.
        // SAFETY: setting a signal's disposition to SIG_IGN before any thread exists.
        unsafe {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        }
        let cli = Cli::parse_from(args);
        init_logging();
        let result = run(cli, &self.registry).and_then(|code| {
            use std::io::Write;
            std::io::stdout().flush().map_err(StdoutError)?;
            Ok(code)
        });
        let code = match result {
            Ok(code) => ExitCode::from(code),
            Err(e) if e.downcast_ref::<StdoutError>().is_some() => {
                errln(&format!("evompc: error: {e}"));
                ExitCode::from(crate::daemon::ExitCode::Output as u8)
            }
            Err(e) => {
                errln(&format!("evompc: error: {}", report(&e)));
                ExitCode::from(2)
            }
        };
        flush_logs(std::time::Duration::from_millis(50));
        code
    }
}

/// Standard output could not be written (a closed pipe, a full disk): the subcommand
/// ends with this message and exit code 6, never a panic.
#[derive(Debug, thiserror::Error)]
#[error("cannot write to standard output: {0}")]
pub struct StdoutError(#[source] pub std::io::Error);

/// A line on stderr; a stderr that is gone is no reason to panic.
fn errln(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// The `evompc` binary: the built-in plants only.
pub fn main() -> ExitCode {
    App::new().run()
}

/// An error and its causes on one line, each cause once: most errors here already say
/// their cause, and `{:#}` would repeat it (`… (os error 2): … (os error 2)`).
fn report(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    crate::config::ConfigError::clean_message(&out)
}

fn run(cli: Cli, plants: &Registry) -> anyhow::Result<u8> {
    match cli.command {
        Command::Run {
            config,
            duration,
            telemetry,
            stats_json,
            force,
            console,
        } => run_daemon(
            &config,
            plants,
            duration,
            (telemetry, stats_json),
            (force, console.as_deref()),
        ),
        Command::Latency {
            period,
            duration,
            priority,
            cpu,
            json,
        } => latency(period, duration, priority, cpu, json),
        Command::Sim {
            config,
            duration,
            seed,
            telemetry,
            force,
        } => sim(
            &Config::load_with(&config, plants)?,
            duration,
            seed,
            telemetry,
            force,
        ),
        Command::Bench {
            which:
                BenchCommand::Daemon {
                    config,
                    duration,
                    json,
                    console_clients,
                },
        } => {
            let cfg = Config::load_with(&config, plants)?;
            let report =
                crate::daemon::bench::bench(&cfg, duration, json, usize::from(console_clients))?;
            out!("{}", crate::daemon::bench::text(&report));
            Ok(0)
        }
        Command::Bench {
            which:
                BenchCommand::Optimizer {
                    config,
                    threads,
                    generations,
                    seconds,
                    reference,
                    json,
                },
        } => {
            let opts = crate::perf::Options {
                seconds,
                threads: usize::from(threads),
                generations,
                reference,
            };
            let report = crate::perf::optimizer(&Config::load_with(&config, plants)?, &opts)?;
            out!("{}", crate::perf::text(&report));
            match json {
                Some(p) if p.as_os_str() == "-" => outln!("{report}"),
                Some(p) => std::fs::write(&p, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", p.display()))?,
                None => {}
            }
            Ok(0)
        }
        Command::Probe { config } => probe(&config, &Config::load_with(&config, plants)?),
        Command::CheckConfig { file } => check_config(&file, &Config::load_with(&file, plants)?),
        Command::Status { connect } => status(&connect),
        Command::Tune {
            connect,
            token_file,
            save,
            changes,
        } => tune(
            &connect,
            token_file.as_deref(),
            save.as_deref(),
            &changes,
            plants,
        ),
        Command::Misses { file, plot } => {
            out!("{}", crate::misses::run(&file, plot.as_deref())?);
            if let Some(p) = plot {
                outln!("wrote {}", p.display());
            }
            Ok(0)
        }
        Command::Plants => {
            out!("{}", describe_plants(plants));
            Ok(0)
        }
        Command::Experiment {
            name,
            list,
            out,
            runs,
            seed,
            threads,
            shard,
            duration,
            force,
            resume,
        } => {
            if list {
                for (n, about) in crate::experiment::list() {
                    outln!("{n:<18} {about}");
                }
                outln!("{:<18} every experiment above, in order", "all");
                return Ok(0);
            }
            let opts = crate::experiment::Options {
                out,
                runs,
                seed,
                threads: threads.map(usize::from),
                shard: shard.unwrap_or(crate::experiment::Shard::WHOLE),
                duration,
                force,
                resume,
            };
            experiment(name.as_deref().unwrap_or("all"), &opts)
        }
        Command::Merge { dirs, out } => {
            let out = out.unwrap_or_else(|| dirs[0].clone());
            for n in crate::experiment::merge(&dirs, &out)? {
                outln!("{n}: merged into {}", out.display());
            }
            Ok(0)
        }
        Command::Plot {
            telemetry,
            out,
            columns,
        } => {
            crate::plot::plot(&telemetry, &out, &columns)?;
            outln!("wrote {}", out.display());
            Ok(0)
        }
    }
}

/// Exit 130 when a signal cut the experiment short (its finished runs are kept).
fn experiment(name: &str, opts: &crate::experiment::Options) -> anyhow::Result<u8> {
    use std::io::IsTerminal;
    let mut bar = crate::experiment::Bar::new();
    let mut lines = crate::experiment::Lines::default();
    let progress: &mut dyn crate::experiment::Progress = if std::io::stderr().is_terminal() {
        &mut bar
    } else {
        &mut lines
    };
    let reports = crate::experiment::run(name, opts, progress)?;
    for r in &reports {
        if let Some(w) = &r.written {
            for f in &w.files {
                outln!("{}", f.display());
            }
        } else {
            outln!("{}", r.partial.display());
        }
    }
    Ok(if reports.iter().any(|r| r.interrupted) {
        130
    } else {
        0
    })
}

fn latency(
    period: f64,
    duration: f64,
    priority: u8,
    cpu: Option<usize>,
    json: Option<PathBuf>,
) -> anyhow::Result<u8> {
    let report = crate::daemon::latency::measure(period, duration, priority, cpu);
    out!("{}", report.text());
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&report.json())?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(0)
}

fn sim(
    cfg: &Config,
    duration: Option<f64>,
    seed: Option<u64>,
    telemetry: Option<PathBuf>,
    force: bool,
) -> anyhow::Result<u8> {
    let mut cfg = cfg.clone();
    let config = &cfg.path.clone();
    if let Some(s) = seed {
        cfg.set_seed(s);
    }
    let opts = RunOptions {
        duration,
        telemetry,
        force,
        ..RunOptions::default()
    };
    let outcome = Simulation::new(&cfg)
        .run(&opts)
        .with_context(|| format!("simulating {}", config.display()))?;
    print_summary(&cfg, &outcome.summary)?;
    if let Some(p) = opts.telemetry.as_ref().or(cfg.telemetry.as_ref()) {
        outln!("telemetry: {}", p.display());
    }
    Ok(0)
}

fn probe(config: &std::path::Path, cfg: &Config) -> anyhow::Result<u8> {
    match crate::drivers::probe(&cfg.driver) {
        Ok(Some(report)) => outln!("{report}"),
        Ok(None) => outln!("{}: driver \"sim\": no hardware to probe", config.display()),
        // The board, not the command line: the exit code `run` gives a driver it cannot
        // set up (2 is for usage and configuration errors).
        Err(e) => {
            errln(&format!("evompc: error: {}: {e}", config.display()));
            return Ok(crate::daemon::ExitCode::Setup as u8);
        }
    }
    Ok(0)
}

fn check_config(file: &std::path::Path, cfg: &Config) -> anyhow::Result<u8> {
    outln!(
        "{}: ok (plant {}, T_servo {} s, T_s {} s)",
        file.display(),
        cfg.plant.build().name(),
        cfg.timing.servo_period,
        cfg.timing.sample_period()
    );
    for (table, spec) in [("plant", Some(&cfg.plant)), ("model", cfg.model.as_ref())] {
        let Some(spec) = spec else { continue };
        let params: Vec<String> = spec
            .parameters
            .iter()
            .map(|(n, v)| format!("{n} = {v}"))
            .collect();
        if !params.is_empty() {
            outln!("[{table}] {}: {}", spec.kind, params.join(", "));
        }
    }
    if let crate::config::ControllerSpec::Mpc(spec) = &cfg.controller {
        let problem = spec
            .problem(cfg.timing.sample_period())
            .map_err(anyhow::Error::msg)?;
        outln!("[mpc] gradient: {}", gradient_kind(&problem));
        outln!(
            "[mpc] rollouts: {}",
            match (problem.batched(), problem.batchable()) {
                (true, _) => "batched (4 lanes, branch-free sin/cos)",
                (false, true) => "scalar (batch = false in the file)",
                (false, false) =>
                    "scalar (batched rollouts exist for the built-in beam models only)",
            }
        );
    }
    Ok(0)
}

/// How the problem's gradient is had, for `check-config`.
fn gradient_kind(problem: &crate::mpc::problem::Problem) -> String {
    if problem.has_exact_gradient() {
        "exact (reverse mode through the model's vector-Jacobian products)".into()
    } else {
        format!(
            "forward differences (model {} has no derivative_vjp; docs/custom-plant.md)",
            problem.model().name()
        )
    }
}

/// `evompc status`: `/schema` and `/stats` of a running console, as a few lines.
fn status(connect: &str) -> anyhow::Result<u8> {
    use crate::console::client::{parse_address, request};
    let to = parse_address(connect).map_err(anyhow::Error::msg)?;
    let get = |path: &str| -> anyhow::Result<serde_json::Value> {
        let r = request(&to, "GET", path, None, "").map_err(anyhow::Error::msg)?;
        anyhow::ensure!(r.status == 200, "{to}{path}: HTTP {}: {}", r.status, r.body);
        Ok(serde_json::from_str(&r.body)?)
    };
    let schema = get("/schema")?;
    let s = get("/stats")?;
    out!("{}", status_text(&to.to_string(), &schema, &s));
    Ok(0)
}

/// The status lines of a console's `/schema` and `/stats`.
pub fn status_text(at: &str, schema: &serde_json::Value, s: &serde_json::Value) -> String {
    let f = |v: &serde_json::Value| v.as_f64().map(|x| format!("{x:.1}")).unwrap_or("–".into());
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or(0);
    let a = &schema["about"];
    let state = match s["stop"]["reason"].as_str() {
        Some(r) => format!("stopped: {r}"),
        None if n(&s["servo"]["ticks"]) > 0 => "running".into(),
        None => "starting".into(),
    };
    let (sv, o, m) = (&s["servo"], &s["optimizer"], &s["misses"]);
    let mut out = format!(
        "{at}: {} (plant {}), {state}, t = {} s, {} rows
",
        a["config"].as_str().unwrap_or("?"),
        a["plant"].as_str().unwrap_or("?"),
        f(&s["last_row_t"]),
        n(&s["telemetry_rows"]),
    );
    out += &format!(
        "servo: {} ticks, wake p99 {} µs, tick p99 {} µs, {} overruns
",
        n(&sv["ticks"]),
        f(&sv["wake_latency_us"]["p99"]),
        f(&sv["tick_us"]["p99"]),
        n(&sv["overruns"])
    );
    out += &format!(
        "optimizer: {}/{} plans on time, generations/interval median {}, slack min {} µs
",
        n(&o["plans_on_time"]),
        n(&o["plans"]),
        n(&o["generations_per_interval"]["median"]),
        f(&o["slack_at_handover_us"]["min"])
    );
    out += &format!(
        "misses: {} ({} late, {} busy, {} exhausted, {} overruns); faults {}, reconnects {}, events dropped {}
",
        n(&m["total"]),
        n(&m["late_plan"]),
        n(&m["optimizer_busy"]),
        n(&m["plan_exhausted"]),
        n(&m["overrun"]),
        n(&s["driver_faults"]),
        n(&s["reconnects"]),
        n(&s["events_dropped"])
    );
    let t = &s["tuning"];
    let values: Vec<String> = t["values"]
        .as_object()
        .map(|o| o.iter().map(|(k, v)| format!("{k} = {v}")).collect())
        .unwrap_or_default();
    out += &format!(
        "tuning ({}): revision {} in force{}
",
        schema["tuning"].as_str().unwrap_or("?"),
        n(&t["applied_revision"]),
        if values.is_empty() {
            String::new()
        } else {
            format!(": {}", values.join(", "))
        }
    );
    out += &format!(
        "console: {} clients, {} messages dropped for slow clients
",
        n(&s["console"]["clients"]),
        n(&s["console"]["messages_dropped"])
    );
    out
}

/// `evompc tune`: the changes to `POST /tune`, or `--save` of `GET /config`.
fn tune(
    connect: &str,
    token_file: Option<&std::path::Path>,
    save: Option<&std::path::Path>,
    changes: &[String],
    plants: &Registry,
) -> anyhow::Result<u8> {
    use crate::console::client::{parse_address, request};
    let to = parse_address(connect).map_err(anyhow::Error::msg)?;
    if !changes.is_empty() {
        let token = match token_file {
            Some(p) => std::fs::read_to_string(p)
                .with_context(|| format!("reading {}", p.display()))?
                .trim()
                .to_string(),
            None => std::env::var("EVOMPC_CONSOLE_TOKEN").unwrap_or_default(),
        };
        let r = request(&to, "POST", "/tune", Some(&token), &changes.join("\n"))
            .map_err(anyhow::Error::msg)?;
        let v: serde_json::Value = serde_json::from_str(&r.body).unwrap_or_default();
        if r.status != 200 {
            let why = v["error"].as_str().unwrap_or(&r.body).to_string();
            anyhow::bail!("refused (HTTP {}): {why}", r.status);
        }
        for c in v["changes"].as_array().into_iter().flatten() {
            let num = |v: &serde_json::Value| v.as_f64().map(|x| x.to_string()).unwrap_or_default();
            outln!(
                "{}: {} -> {} (revision {}, from the next interval)",
                c["key"].as_str().unwrap_or("?"),
                num(&c["old"]),
                num(&c["new"]),
                v["revision"]
            );
        }
    }
    if let Some(path) = save {
        let r = request(&to, "GET", "/config", None, "").map_err(anyhow::Error::msg)?;
        anyhow::ensure!(r.status == 200, "{to}/config: HTTP {}", r.status);
        // What is saved is a configuration this program accepts as it is.
        Config::parse_with(&r.body, path, plants)?;
        // Whole or not at all: written beside the target, then renamed over it.
        let tmp = path.with_extension("toml.tmp");
        std::fs::write(&tmp, r.body.as_bytes())
            .and_then(|()| std::fs::rename(&tmp, path))
            .with_context(|| format!("writing {}", path.display()))?;
        outln!("saved {}", path.display());
    }
    Ok(0)
}

/// `evompc plants`: each registered kind built from an empty table, so with its defaults.
fn describe_plants(plants: &Registry) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    for name in plants.names() {
        let _ = writeln!(out, "{name}");
        match plants.defaults(name) {
            None => {}
            Some(Ok(crate::plants::Defaults {
                model: m,
                parameters: params,
            })) => {
                let with_units = |names: &[&str], units: &[&str]| -> String {
                    names
                        .iter()
                        .enumerate()
                        .map(|(i, n)| match units.get(i) {
                            Some(u) if !u.is_empty() => format!("{n} ({u})"),
                            _ => n.to_string(),
                        })
                        .collect::<Vec<_>>()
                        .join(", ")
                };
                let _ = writeln!(out, "  model:  {}", m.name());
                let _ = writeln!(
                    out,
                    "  states: {}",
                    with_units(m.state_names(), m.state_units())
                );
                let _ = writeln!(
                    out,
                    "  inputs: {}",
                    with_units(m.input_names(), m.input_units())
                );
                let p: Vec<String> = params.iter().map(|(n, v)| format!("{n} = {v}")).collect();
                let _ = writeln!(
                    out,
                    "  params: {}",
                    if p.is_empty() {
                        "none".into()
                    } else {
                        p.join(", ")
                    }
                );
            }
            // A plant with a required parameter has no defaults to show.
            Some(Err(e)) => {
                let _ = writeln!(out, "  params: {}", e);
            }
        }
    }
    out
}

/// `evompc run`: the signal handlers go in first, so that a signal at any moment of
/// start-up is a safe stop (exit 0), never the default action.
fn run_daemon(
    config: &std::path::Path,
    plants: &Registry,
    duration: Option<f64>,
    (telemetry, stats_json): (Option<PathBuf>, Option<PathBuf>),
    (force, console): (bool, Option<&str>),
) -> anyhow::Result<u8> {
    use crate::daemon::{signals::SignalThread, ExitCode};
    let signals = SignalThread::install().context("installing signal handlers")?;
    let loaded = Config::load_with(config, plants)
        .map_err(|e| e.to_string())
        .and_then(|mut cfg| {
            if let Some(at) = console {
                let remote = false;
                let listen = crate::console::parse_listen(at, remote)
                    .map_err(|e| format!("--console: {e}"))?;
                let spec = cfg.console.get_or_insert(crate::console::ConsoleSpec {
                    listen: listen.clone(),
                    token_file: None,
                    max_clients: 32,
                    tune: Vec::new(),
                });
                spec.listen = listen;
            }
            Ok(cfg)
        });
    let code = match loaded {
        Err(e) => {
            errln(&format!(
                "evompc: error: {}",
                crate::config::ConfigError::clean_message(&e.to_string())
            ));
            ExitCode::Setup
        }
        Ok(cfg) => {
            let opts = RunOptions {
                duration: duration.or(cfg.duration_for_daemon()),
                telemetry,
                stats_json,
                force,
                ..RunOptions::default()
            };
            match crate::daemon::run_with(&cfg, &opts, &signals.shared) {
                Ok(out) => out.exit_code,
                Err(e) => {
                    errln(&format!(
                        "evompc: error: {}",
                        crate::config::ConfigError::clean_message(&e.to_string())
                    ));
                    e.exit_code()
                }
            }
        }
    };
    signals.close();
    Ok(code as u8)
}

fn print_summary(cfg: &Config, s: &Summary) -> anyhow::Result<()> {
    // Names and units are the plant's own (rad/s² for the reduced beam's φ̈_d, N·m for a
    // torque), so a summary never calls an acceleration a torque.
    let plant = cfg.plant.build();
    let (state_units, input_units) = (plant.state_units(), plant.input_units());
    let unit = match cfg.task {
        TaskSpec::Regulate { channel, .. } => state_units.get(channel).copied().unwrap_or(""),
        TaskSpec::Rectangle => "m",
    };
    outln!(
        "simulated {:.3} s, {} samples at T_s = {} s (seed {})",
        s.duration,
        s.samples,
        cfg.timing.sample_period(),
        cfg.seed
    );
    outln!(
        "mean |error| = {:.5} {unit}   max |error| = {:.5} {unit}",
        s.mean_error,
        s.max_error
    );
    for i in 0..s.mean_abs_u.len() {
        let name = plant.input_names().get(i).copied().unwrap_or("u");
        let u = input_units.get(i).copied().unwrap_or("");
        // The chapter prints torques in N·cm.
        let cm = if u == "N·m" {
            format!(" ({:.3} N·cm)", 100.0 * s.mean_abs_u[i])
        } else {
            String::new()
        };
        outln!(
            "{name}: mean |u| = {:.5} {u}{cm}   max = {:.5}   min = {:.5}   max |Δu| per T_s = {:.5}",
            s.mean_abs_u[i], s.max_u[i], s.min_u[i], s.max_du[i]
        );
    }
    Ok(())
}
