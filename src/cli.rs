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
    /// Validate a configuration file without running anything.
    CheckConfig {
        /// Configuration file.
        file: PathBuf,
    },
}

/// Runs the command line; errors are printed by the caller.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("evompc: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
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
            Ok(())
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
            Ok(())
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
            "u{}: mean |u| = {:.5} N·m ({:.3} N·cm)   max = {:.5}   min = {:.5} N·m",
            i + 1,
            s.mean_abs_u[i],
            100.0 * s.mean_abs_u[i],
            s.max_u[i],
            s.min_u[i]
        );
    }
}
