//! The command line: clap definitions and one function per subcommand. `main.rs` only
//! calls [`main`] and turns its result into an exit code.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::config::Config;
use crate::sim::{RunOptions, Simulation, Summary};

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
        /// Simulated time (s); default: the config's run.duration, else 10 s.
        #[arg(long)]
        duration: Option<f64>,
        /// Seed of every random choice; default: the config's run.seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Write one CSV row per T_s sample here.
        #[arg(long)]
        telemetry: Option<PathBuf>,
    },
    /// Run the controller in real time against the configured driver (the daemon).
    Run {
        /// Configuration file.
        #[arg(long)]
        config: PathBuf,
        /// Stop after this long (seconds, or e.g. "90s", "5min"); default: until a signal.
        #[arg(long, value_parser = parse_seconds)]
        duration: Option<f64>,
        /// Write one CSV row per T_s sample here.
        #[arg(long)]
        telemetry: Option<PathBuf>,
        /// Write timing statistics here at exit.
        #[arg(long)]
        stats_json: Option<PathBuf>,
    },
    /// The servo timing loop alone: print the wake-up latency histogram (like cyclictest).
    Latency {
        /// Loop period (e.g. "1ms", "250us").
        #[arg(long, default_value = "1ms", value_parser = parse_seconds)]
        period: f64,
        /// How long to measure (e.g. "60s").
        #[arg(long, default_value = "10s", value_parser = parse_seconds)]
        duration: f64,
        /// SCHED_FIFO priority (0: normal scheduling).
        #[arg(long, default_value_t = 80)]
        priority: u8,
        /// CPU to pin the loop to.
        #[arg(long)]
        cpu: Option<usize>,
        /// Also write the numbers as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Benchmark the daemon in real time beside cyclictest (servo wake latency, tick
    /// time, optimizer generations per T_c).
    Bench {
        /// Configuration file.
        #[arg(long, default_value = "config/beam.toml")]
        config: PathBuf,
        /// How long (e.g. "30s").
        #[arg(long, default_value = "20s", value_parser = parse_seconds)]
        duration: f64,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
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
}

/// A duration given as plain seconds ("0.5") or with a unit ("1ms", "60s", "5min").
fn parse_seconds(s: &str) -> Result<f64, String> {
    if let Ok(v) = s.parse::<f64>() {
        return if v >= 0.0 && v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{s}: must be a non-negative number of seconds"))
        };
    }
    humantime::parse_duration(s)
        .map(|d| d.as_secs_f64())
        .map_err(|e| format!("{s}: {e}"))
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
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_target(false),
        )
        .try_init();
}

/// Runs the command line; errors are printed here and mapped to exit codes
/// (docs/daemon.md lists them).
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging();
    match run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("evompc: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<u8> {
    match cli.command {
        Command::Run {
            config,
            duration,
            telemetry,
            stats_json,
        } => {
            let cfg = match Config::load(&config) {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("evompc: error: {e}");
                    return Ok(crate::daemon::ExitCode::Setup as u8);
                }
            };
            let opts = crate::daemon::RunOptions {
                duration: duration.or(cfg.duration_for_daemon()),
                telemetry,
                stats_json,
            };
            match crate::daemon::run(&cfg, &opts) {
                Ok(out) => Ok(out.exit_code as u8),
                Err(e) => {
                    eprintln!("evompc: error: {e}");
                    Ok(e.exit_code() as u8)
                }
            }
        }
        Command::Latency {
            period,
            duration,
            priority,
            cpu,
            json,
        } => {
            let report = crate::daemon::latency::measure(period, duration, priority, cpu);
            print!("{}", report.text());
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&report.json())?)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(0)
        }
        Command::Sim {
            config,
            duration,
            seed,
            telemetry,
        } => {
            let mut cfg = Config::load(&config)?;
            if let Some(s) = seed {
                cfg.seed = s;
            }
            let duration = duration.or(cfg.duration).unwrap_or(10.0);
            let opts = RunOptions {
                duration,
                telemetry: telemetry.or_else(|| cfg.telemetry.clone()),
                keep_rows: false,
            };
            let outcome = Simulation::new(&cfg)
                .and_then(|s| s.run(&opts))
                .with_context(|| format!("simulating {}", config.display()))?;
            print_summary(&cfg, &outcome.summary);
            if let Some(p) = &opts.telemetry {
                println!("telemetry: {}", p.display());
            }
            Ok(0)
        }
        Command::Bench {
            config,
            duration,
            json,
        } => {
            let cfg = Config::load(&config)?;
            crate::daemon::bench::bench(&cfg, duration, json)?;
            Ok(0)
        }
        Command::Probe { config } => {
            let cfg = Config::load(&config)?;
            match &cfg.driver {
                crate::config::DriverSpec::Odrive { options, .. } => {
                    let mut d = crate::drivers::odrive::open(options.clone())?;
                    println!("{}", d.probe()?);
                    Ok(0)
                }
                crate::config::DriverSpec::Sim => {
                    println!("{}: driver \"sim\": no hardware to probe", config.display());
                    Ok(0)
                }
            }
        }
        Command::CheckConfig { file } => {
            let cfg = Config::load(&file)?;
            println!(
                "{}: ok (plant {}, T_servo {} s, T_s {} s)",
                file.display(),
                cfg.plant.build().name(),
                cfg.timing.servo_period,
                cfg.timing.sample_period()
            );
            Ok(0)
        }
    }
}

fn print_summary(cfg: &Config, s: &Summary) {
    let unit = match cfg.task {
        crate::config::TaskSpec::Regulate { .. } => "rad",
        crate::config::TaskSpec::Rectangle => "m",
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
        println!(
            "u{}: mean |u| = {:.5} N·m ({:.3} N·cm)   max = {:.5}   min = {:.5}   max |Δu| per T_s = {:.5}",
            i + 1,
            s.mean_abs_u[i],
            100.0 * s.mean_abs_u[i],
            s.max_u[i],
            s.min_u[i],
            s.max_du[i]
        );
    }
}
