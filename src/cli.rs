//! The command line: clap definitions and one function per subcommand. `main.rs` only
//! calls [`main`] and turns its result into an exit code.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::config::Config;
use crate::sim::{RunOptions, Simulation};
use crate::task::TaskSpec;
use crate::telemetry::Summary;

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
    /// Validate a configuration file without running anything.
    CheckConfig {
        /// Configuration file.
        file: PathBuf,
    },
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

/// Logs to journald when systemd runs us with a journal (JOURNAL_STREAM is set), else
/// to stderr; journald's absence is not an error.
fn init_logging() {
    use tracing_subscriber::prelude::*;
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        if let Ok(journald) = tracing_journald::layer() {
            let _ = tracing_subscriber::registry()
                .with(filter)
                .with(journald)
                .try_init();
            return;
        }
    }
    // Colour only for a person at a terminal who has not opted out (no-color.org): a file,
    // a pipe or the journal gets plain text.
    use std::io::IsTerminal;
    let ansi = std::io::stderr().is_terminal()
        && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_ansi(ansi)
                .with_target(false),
        )
        .try_init();
}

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

/// Runs the command line; errors are printed here and mapped to exit codes
/// (docs/daemon.md lists them).
pub fn main() -> ExitCode {
    reserve_standard_fds();
    // A file-size limit (RLIMIT_FSIZE) must fail the write (EFBIG), which the outputs
    // handle, not kill the process with the actuator driving.
    // SAFETY: setting a signal's disposition to SIG_IGN before any thread exists.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    let cli = Cli::parse();
    init_logging();
    match run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("evompc: error: {}", report(&e));
            ExitCode::from(2)
        }
    }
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

fn run(cli: Cli) -> anyhow::Result<u8> {
    match cli.command {
        Command::Run {
            config,
            duration,
            telemetry,
            stats_json,
            force,
        } => run_daemon(&config, duration, (telemetry, stats_json), force),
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
        } => sim(&config, duration, seed, telemetry, force),
        Command::Bench {
            which:
                BenchCommand::Daemon {
                    config,
                    duration,
                    json,
                },
        } => {
            crate::daemon::bench::bench(&Config::load(&config)?, duration, json)?;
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
            let report = crate::perf::optimizer(&Config::load(&config)?, &opts)?;
            print!("{}", crate::perf::text(&report));
            match json {
                Some(p) if p.as_os_str() == "-" => println!("{report}"),
                Some(p) => std::fs::write(&p, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", p.display()))?,
                None => {}
            }
            Ok(0)
        }
        Command::Probe { config } => probe(&config),
        Command::CheckConfig { file } => check_config(&file),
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
                    println!("{n:<18} {about}");
                }
                println!("{:<18} every experiment above, in order", "all");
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
                println!("{n}: merged into {}", out.display());
            }
            Ok(0)
        }
        Command::Plot {
            telemetry,
            out,
            columns,
        } => {
            crate::plot::plot(&telemetry, &out, &columns)?;
            println!("wrote {}", out.display());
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
                println!("{}", f.display());
            }
        } else {
            println!("{}", r.partial.display());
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
    print!("{}", report.text());
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&report.json())?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(0)
}

fn sim(
    config: &std::path::Path,
    duration: Option<f64>,
    seed: Option<u64>,
    telemetry: Option<PathBuf>,
    force: bool,
) -> anyhow::Result<u8> {
    let mut cfg = Config::load(config)?;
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
    print_summary(&cfg, &outcome.summary);
    if let Some(p) = opts.telemetry.as_ref().or(cfg.telemetry.as_ref()) {
        println!("telemetry: {}", p.display());
    }
    Ok(0)
}

fn probe(config: &std::path::Path) -> anyhow::Result<u8> {
    let cfg = Config::load(config)?;
    match crate::drivers::probe(&cfg.driver)? {
        Some(report) => println!("{report}"),
        None => println!("{}: driver \"sim\": no hardware to probe", config.display()),
    }
    Ok(0)
}

fn check_config(file: &std::path::Path) -> anyhow::Result<u8> {
    let cfg = Config::load(file)?;
    println!(
        "{}: ok (plant {}, T_servo {} s, T_s {} s)",
        file.display(),
        cfg.plant.build().name(),
        cfg.timing.servo_period,
        cfg.timing.sample_period()
    );
    Ok(0)
}

/// `evompc run`: the signal handlers go in first, so that a signal at any moment of
/// start-up is a safe stop (exit 0), never the default action.
fn run_daemon(
    config: &std::path::Path,
    duration: Option<f64>,
    (telemetry, stats_json): (Option<PathBuf>, Option<PathBuf>),
    force: bool,
) -> anyhow::Result<u8> {
    use crate::daemon::{signals::SignalThread, ExitCode};
    let signals = SignalThread::install().context("installing signal handlers")?;
    let code = match Config::load(config) {
        Err(e) => {
            eprintln!(
                "evompc: error: {}",
                crate::config::ConfigError::clean_message(&e.to_string())
            );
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
                    eprintln!(
                        "evompc: error: {}",
                        crate::config::ConfigError::clean_message(&e.to_string())
                    );
                    e.exit_code()
                }
            }
        }
    };
    signals.close();
    Ok(code as u8)
}

fn print_summary(cfg: &Config, s: &Summary) {
    // Names and units are the plant's own (rad/s² for the reduced beam's φ̈_d, N·m for a
    // torque), so a summary never calls an acceleration a torque.
    let plant = cfg.plant.build();
    let (state_units, input_units) = (plant.state_units(), plant.input_units());
    let unit = match cfg.task {
        TaskSpec::Regulate { channel, .. } => state_units.get(channel).copied().unwrap_or(""),
        TaskSpec::Rectangle => "m",
    };
    println!(
        "simulated {:.3} s, {} samples at T_s = {} s (seed {})",
        s.duration,
        s.samples,
        cfg.timing.sample_period(),
        cfg.seed
    );
    println!(
        "mean |error| = {:.5} {unit}   max |error| = {:.5} {unit}",
        s.mean_error, s.max_error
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
        println!(
            "{name}: mean |u| = {:.5} {u}{cm}   max = {:.5}   min = {:.5}   max |Δu| per T_s = {:.5}",
            s.mean_abs_u[i], s.max_u[i], s.min_u[i], s.max_du[i]
        );
    }
}
