//! `evompc check-config`, `evompc probe` and `evompc plants`: what a file, a board or the
//! registry says, without running anything.

use super::errln;
use crate::config::plants::Registry;
use crate::config::Config;

/// `evompc probe`.
pub(super) fn probe(config: &std::path::Path, cfg: &Config) -> anyhow::Result<u8> {
    match crate::drivers::probe(&cfg.driver) {
        Ok(Some(report)) => outln!("{report}"),
        Ok(None) => outln!("{}: driver \"sim\": no hardware to probe", config.display()),
        // The board, not the command line: the exit code `run` gives a driver it cannot
        // set up (2 is for usage and configuration errors).
        Err(e) => {
            errln(&format!(
                "{}: error: {}: {e}",
                super::program(),
                config.display()
            ));
            return Ok(crate::daemon::ExitCode::Setup as u8);
        }
    }
    Ok(0)
}

/// `evompc check-config`.
pub(super) fn check_config(file: &std::path::Path, cfg: &Config) -> anyhow::Result<u8> {
    for w in cfg.warnings() {
        errln(&format!("{}: warning: {w}", super::program()));
    }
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
                (false, false) => "scalar (batched rollouts exist for the built-in models only)",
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

/// `evompc plants`.
pub(super) fn plants(plants: &Registry) -> anyhow::Result<u8> {
    out!("{}", describe_plants(plants));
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
            Some(Ok(crate::config::plants::Defaults {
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
                // The layout beside each unit: what a sensor measures, which is whose rate.
                let names = m.state_names();
                let states: Vec<String> = (0..names.len())
                    .map(|i| {
                        let mut what: Vec<String> = Vec::new();
                        if let Some(u) = m.state_units().get(i).filter(|u| !u.is_empty()) {
                            what.push(u.to_string());
                        }
                        if m.is_measured(i) {
                            what.push("measured".into());
                        }
                        if let Some(c) =
                            (0..names.len()).find(|&c| m.is_measured(c) && m.rate_of(c) == Some(i))
                        {
                            what.push(format!("rate of {}", names[c]));
                        }
                        if m.is_periodic(i) {
                            what.push("periodic".into());
                        }
                        match what.is_empty() {
                            true => names[i].to_string(),
                            false => format!("{} ({})", names[i], what.join(", ")),
                        }
                    })
                    .collect();
                let _ = writeln!(out, "  states: {}", states.join(", "));
                let _ = writeln!(
                    out,
                    "  inputs: {}",
                    with_units(m.input_names(), m.input_units())
                );
                let p: Vec<String> = params
                    .iter()
                    .map(|(n, v)| match v.is_nan() {
                        true => format!("{n} (required)"),
                        false => format!("{n} = {v}"),
                    })
                    .collect();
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
            // A constructor that refuses its own defaults.
            Some(Err(e)) => {
                let _ = writeln!(out, "  params: {}", e);
            }
        }
    }
    out
}
