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
