//! `evompc sim`: the closed loop on the virtual clock, and its printed summary.

use std::path::PathBuf;

use anyhow::Context;

use super::args::SimArgs;
use crate::app::RunOptions;
use crate::config::plants::Registry;
use crate::config::Config;
use crate::sim::Simulation;
use crate::task::TaskSpec;
use crate::telemetry::Summary;

/// `evompc sim`.
pub(super) fn command(a: SimArgs, plants: &Registry) -> anyhow::Result<u8> {
    run(
        &Config::load_with(&a.config, plants)?,
        a.duration,
        a.seed,
        a.telemetry,
        a.force,
    )
}

fn run(
    cfg: &Config,
    duration: Option<f64>,
    seed: Option<u64>,
    telemetry: Option<PathBuf>,
    force: bool,
) -> anyhow::Result<u8> {
    for w in cfg.warnings() {
        super::errln(&format!("{}: warning: {w}", super::program()));
    }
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
    if outcome.estimator_fallbacks > 0 {
        outln!(
            "estimator: diverged {} time(s); the velocity filters stood in for each hold-off",
            outcome.estimator_fallbacks
        );
    }
    if let Some(p) = opts.telemetry.as_ref().or(cfg.telemetry.as_ref()) {
        outln!("telemetry: {}", p.display());
    }
    Ok(0)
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
    use crate::readable::sig;
    // Four significant digits whatever the plant's scale: a pump's 1e-4 m³/s is not 0.
    outln!(
        "mean |error| = {} {unit}   max |error| = {} {unit}",
        sig(s.mean_error, 4),
        sig(s.max_error, 4)
    );
    for i in 0..s.mean_abs_u.len() {
        let name = plant.input_names().get(i).copied().unwrap_or("u");
        let u = input_units.get(i).copied().unwrap_or("");
        // The chapter prints torques in N·cm.
        let cm = if u == "N·m" {
            format!(" ({} N·cm)", sig(100.0 * s.mean_abs_u[i], 4))
        } else {
            String::new()
        };
        outln!(
            "{name}: mean |u| = {} {u}{cm}   max = {}   min = {}   max |Δu| per T_s = {}",
            sig(s.mean_abs_u[i], 4),
            sig(s.max_u[i], 4),
            sig(s.min_u[i], 4),
            sig(s.max_du[i], 4)
        );
    }
    Ok(())
}
