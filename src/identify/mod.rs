//! `evompc identify`: fits named parameters of a configuration's model to a logged run by
//! nonlinear least squares (Levenberg–Marquardt, crate `levenberg-marquardt`).
//!
//! The run is cut into windows of a few samples (multiple shooting). Each window starts
//! from the logged state and is simulated under the logged inputs, held per sample (the
//! zero-order hold the loop applies), so a model that is unstable or drifts still fits:
//! no error grows past one window. A state the log lacks must be named by `--free`: it is
//! then a free initial value of every window, fitted with the parameters ([`guard`] says
//! what else is refused before the fit). The residuals are the simulated outputs
//! against the logged ones, each output scaled by its spread over the run.
//!
//! The model is built by validating the configuration again with the trial values
//! written into its parameter table, through the same registry, so a user's plant
//! (registered with `evompc::App`) is identified exactly as a built-in one.

use std::path::{Path, PathBuf};

use evompc_model::{Layout, Model};
use levenberg_marquardt::LevenbergMarquardt;
use lm_nalgebra::DVector;

use crate::config::plants::Registry;
use crate::config::{Config, ConfigError, PlantSpec};

pub mod guard;
mod report;
mod windows;

use report::{report, Solved};
pub use report::{Fitted, Identification};
use windows::{free_guess, jacobian, variances, Log, Problem, Setup};

/// Why an identification could not be done.
#[derive(Debug, thiserror::Error)]
pub enum IdentifyError {
    /// The configuration with trial values was refused.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The telemetry could not be read.
    #[error(transparent)]
    Read(#[from] crate::plot::PlotError),
    /// The telemetry does not hold a run to fit.
    #[error("{path}: {message}")]
    Telemetry {
        /// The CSV.
        path: String,
        /// What is wrong with it.
        message: String,
    },
    /// The request does not fit the configuration or the run.
    #[error("{0}")]
    Invalid(String),
    /// The figure could not be written.
    #[error(transparent)]
    Figure(#[from] crate::figure::FigureError),
}

/// What to fit.
#[derive(Debug, Clone)]
pub struct IdentifyRequest {
    /// Parameter keys: `K1` (in `[model.params]` where the file has a `[model]`, else
    /// `[plant.params]`), or `plant.params.K1` / `model.params.K1`.
    pub fit: Vec<String>,
    /// `STATE_OR_INPUT=COLUMN`: where a model's state or input is logged under another
    /// name (the reduced beam's `phi_dd` is the MPC's `setpoint`).
    pub columns: Vec<(String, String)>,
    /// The states compared (default: the model's coordinates found in the log).
    pub outputs: Vec<String>,
    /// States fitted as free initial values of every window even where the log has them
    /// (a rig's logged rates are estimates, not measurements).
    pub free: Vec<String>,
    /// Samples per shooting window.
    pub window: usize,
}

/// Fits `req` to the run logged in `telemetry`, on the models `cfg` names.
pub fn identify(
    cfg: &Config,
    registry: &Registry,
    telemetry: &Path,
    req: &IdentifyRequest,
) -> Result<Identification, IdentifyError> {
    if req.fit.is_empty() {
        return Err(invalid("--fit names no parameter".into()));
    }
    if req.window < 1 {
        return Err(invalid("--window must be at least 1 sample".into()));
    }
    guard::once_each(&req.fit)?;
    let keys = fit_keys(cfg, req)?;
    let model = keys.spec.build();
    let run = read_run(model.as_ref(), telemetry, req, keys.names.len())?;
    let setup = build_setup(cfg, registry, &keys, model.as_ref(), run, req.window)?;
    let solved = solve(&setup, &keys)?;
    Ok(report(keys.table, model.as_ref(), &setup, solved))
}

fn invalid(m: String) -> IdentifyError {
    IdentifyError::Invalid(m)
}

/// The parameters `--fit` names: their table (`plant` or `model`), names, values in
/// effect, and the spec they are in.
struct FitKeys<'a> {
    table: String,
    names: Vec<String>,
    initial: Vec<f64>,
    spec: &'a PlantSpec,
}

fn fit_keys<'a>(cfg: &'a Config, req: &IdentifyRequest) -> Result<FitKeys<'a>, IdentifyError> {
    let default_table = if cfg.model().is_some() {
        "model"
    } else {
        "plant"
    };
    let mut table: Option<String> = None;
    let mut names = Vec::new();
    for key in &req.fit {
        let (t, n) = match key.split_once(".params.") {
            Some((t, n)) => (t.to_string(), n.to_string()),
            None => (default_table.to_string(), key.clone()),
        };
        if t != "plant" && t != "model" {
            return Err(invalid(format!(
                "--fit {key}: parameters are plant.params.KEY or model.params.KEY"
            )));
        }
        if table.as_ref().is_some_and(|old| *old != t) {
            return Err(invalid(format!(
                "--fit {key}: one model at a time; the others are in [{}.params]",
                table.unwrap_or_default()
            )));
        }
        table = Some(t);
        names.push(n);
    }
    let table = table.unwrap_or_else(|| default_table.to_string());
    let spec = match table.as_str() {
        "model" => cfg
            .model()
            .ok_or_else(|| invalid("--fit model.params.*: the file has no [model]".into()))?,
        _ => cfg.plant(),
    };
    let initial = names
        .iter()
        .map(|n| value_in_effect(cfg, spec, &table, n))
        .collect::<Result<_, _>>()?;
    Ok(FitKeys {
        table,
        names,
        initial,
        spec,
    })
}

/// Parameter `n`'s value in `spec`, or an error at the table it would be in (its kind
/// where the file has no such table) naming the ones it has.
fn value_in_effect(
    cfg: &Config,
    spec: &PlantSpec,
    table: &str,
    n: &str,
) -> Result<f64, IdentifyError> {
    if let Some((_, v)) = spec.parameters.iter().find(|(k, _)| k == n) {
        return Ok(*v);
    }
    let known: Vec<&str> = spec.parameters.iter().map(|(k, _)| k.as_str()).collect();
    let message = format!(
        "--fit {n}: {} has no parameter {n}; it has {}",
        spec.kind,
        if known.is_empty() {
            "none".to_string()
        } else {
            known.join(", ")
        }
    );
    let name = cfg.path().display().to_string();
    let src = crate::config::Source::new(&name, cfg.text());
    let params = format!("{table}.params");
    let at = if src.has(&params) {
        params
    } else {
        format!("{table}.kind")
    };
    Err(IdentifyError::Config(src.key(&at, message)))
}

/// The logged run as the fit reads it: each state's column (none where the log lacks
/// it), each input's, the compared outputs, the states fitted per window and the windows'
/// starts, every value the fit reads checked finite and the problem's size bounded.
struct Run {
    log: Log,
    states: Vec<Option<Vec<f64>>>,
    inputs: Vec<Vec<f64>>,
    outputs: Vec<usize>,
    free: Vec<usize>,
    starts: Vec<usize>,
    layout: Layout,
}

fn read_run(
    model: &dyn Model,
    telemetry: &Path,
    req: &IdentifyRequest,
    parameters: usize,
) -> Result<Run, IdentifyError> {
    guard::log_size(telemetry)?;
    let log = Log::read(telemetry)?;
    let mapped = |name: &str| -> String {
        req.columns
            .iter()
            .find(|(m, _)| m == name)
            .map_or(name.to_string(), |(_, c)| c.clone())
    };
    names_known(model, req)?;
    let states: Vec<Option<Vec<f64>>> = model
        .state_names()
        .iter()
        .map(|s| log.column(&mapped(s)))
        .collect();
    let found = &log.table.columns;
    guard::states_present(
        telemetry,
        model.state_names(),
        &states,
        &req.free,
        found,
        mapped,
    )?;
    let mut inputs = Vec::new();
    for i in model.input_names() {
        let c = mapped(i);
        let col = log.column(&c).ok_or_else(|| {
            invalid(format!(
                "{}: no column {c} for the input {i} of {} (map it with --column {i}=COLUMN)",
                telemetry.display(),
                model.name()
            ))
        })?;
        inputs.push(col);
    }
    let layout = Layout::of(model).map_err(|e| invalid(format!("{} {e}", model.name())))?;
    let outputs = compared(model, telemetry, req, &states, &layout)?;
    let names_of = model.state_names();
    let free: Vec<usize> = (0..model.state_dim())
        .filter(|&s| states[s].is_none() || req.free.iter().any(|f| f == names_of[s]))
        .collect();
    let starts: Vec<usize> = (0..log.t.len() - 1).step_by(req.window).collect();
    let read: Vec<(&str, &[f64])> = std::iter::once(("t", log.t.as_slice()))
        .chain(
            model
                .input_names()
                .iter()
                .zip(&inputs)
                .map(|(n, c)| (*n, c.as_slice())),
        )
        .chain(
            (0..model.state_dim())
                .filter(|s| !free.contains(s) || outputs.contains(s))
                .filter_map(|s| Some((names_of[s], states[s].as_deref()?))),
        )
        .collect();
    guard::finite(telemetry, &read)?;
    guard::problem_size(
        (log.t.len() - 1) * outputs.len(),
        parameters + free.len() * starts.len(),
    )?;
    Ok(Run {
        log,
        states,
        inputs,
        outputs,
        free,
        starts,
        layout,
    })
}

/// `--free` and `--column` name the model's own states and inputs.
fn names_known(model: &dyn Model, req: &IdentifyRequest) -> Result<(), IdentifyError> {
    for f in &req.free {
        if !model.state_names().contains(&f.as_str()) {
            return Err(invalid(format!(
                "--free {f}: {} has no state {f}",
                model.name()
            )));
        }
    }
    for (m, _) in &req.columns {
        let known =
            model.state_names().contains(&m.as_str()) || model.input_names().contains(&m.as_str());
        if !known {
            return Err(invalid(format!(
                "--column {m}=…: {} has no state or input {m}",
                model.name()
            )));
        }
    }
    Ok(())
}

/// The states compared: `--outputs`, or by default the model's coordinates in the log.
fn compared(
    model: &dyn Model,
    telemetry: &Path,
    req: &IdentifyRequest,
    states: &[Option<Vec<f64>>],
    layout: &Layout,
) -> Result<Vec<usize>, IdentifyError> {
    let outputs: Vec<usize> = if req.outputs.is_empty() {
        layout
            .measured()
            .iter()
            .copied()
            .filter(|&s| states[s].is_some())
            .collect()
    } else {
        req.outputs
            .iter()
            .map(|o| {
                let s = model.state_names().iter().position(|n| n == o);
                match s {
                    Some(s) if states[s].is_some() => Ok(s),
                    Some(_) => Err(invalid(format!("--outputs {o}: not in the log"))),
                    None => Err(invalid(format!(
                        "--outputs {o}: {} has no state {o}",
                        model.name()
                    ))),
                }
            })
            .collect::<Result<_, _>>()?
    };
    if outputs.is_empty() {
        return Err(invalid(format!(
            "{}: none of the coordinates of {} is logged",
            telemetry.display(),
            model.name()
        )));
    }
    Ok(outputs)
}

/// Everything a residual evaluation needs, from the run and the configuration's text.
fn build_setup<'a>(
    cfg: &'a Config,
    registry: &'a Registry,
    keys: &FitKeys<'_>,
    model: &dyn Model,
    run: Run,
    window: usize,
) -> Result<Setup<'a>, IdentifyError> {
    let Run {
        log,
        states,
        inputs,
        outputs,
        free,
        starts,
        layout,
    } = run;
    let free_guess = free_guess(&log, &states, &free, &starts, &layout);
    let spread: Vec<f64> = outputs
        .iter()
        .map(|&s| {
            let c = states[s].as_deref().unwrap_or(&[]);
            let mean = c.iter().sum::<f64>() / c.len() as f64;
            let var = c.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / c.len() as f64;
            var.sqrt().max(1e-12)
        })
        .collect();
    let mut base: toml::Table = toml::from_str(cfg.text()).map_err(|e| invalid(e.to_string()))?;
    // An older table name (`[plant.beam]`): its values move to [TABLE.params].
    if let Some(t) = base.get_mut(&keys.table).and_then(|t| t.as_table_mut()) {
        for (legacy, _) in crate::config::LEGACY_PARAM_TABLES {
            if let Some(v) = t.remove(legacy) {
                t.insert("params".into(), v);
            }
        }
    }
    Ok(Setup {
        cfg,
        registry,
        table: keys.table.clone(),
        base,
        names: keys.names.clone(),
        initial: keys.initial.clone(),
        log_t: log.t,
        states,
        inputs,
        outputs,
        spread,
        free,
        free_guess,
        starts,
        window,
        periodic: (0..model.state_dim())
            .map(|s| model.is_periodic(s))
            .collect(),
    })
}

fn solve(setup: &Setup<'_>, keys: &FitKeys<'_>) -> Result<Solved, IdentifyError> {
    let mut z0 = vec![0.0; keys.names.len()];
    z0.extend_from_slice(&setup.free_guess);
    // The configuration with the values as given must validate (its error is the
    // user's to read) before any trial value is.
    let before_spec = setup.model(&keys.initial)?;
    let r0 = setup.eval(&z0).ok_or_else(|| {
        invalid("the model as given does not simulate the log to finite values".into())
    })?;
    let before = setup.simulate(&before_spec, &setup.free_guess);
    let problem = Problem {
        setup,
        z: DVector::from_column_slice(&z0),
        len: r0.len(),
        r: Some(r0),
    };
    let (fit, report) = LevenbergMarquardt::new()
        .with_patience(200)
        .minimize(problem);
    let z = fit.z.as_slice().to_vec();
    let r = setup
        .eval(&z)
        .ok_or_else(|| invalid("the fitted model does not simulate the log".into()))?;
    let (p, free_values) = setup.split(&z);
    let after_spec = setup.model(&p)?;
    let after = setup.simulate(&after_spec, &free_values);
    // Standard errors: s² (JᵀJ)⁻¹ at the optimum, in the decision variables, then in
    // each parameter's own units.
    let jac = jacobian(setup, &z, &r);
    let dofs = r.len().saturating_sub(z.len()).max(1) as f64;
    let s2 = r.iter().map(|e| e * e).sum::<f64>() / dofs;
    let variances = jac
        .map(|j| variances(&j))
        .unwrap_or_else(|| vec![None; z.len()]);
    let parameters = keys
        .names
        .iter()
        .enumerate()
        .map(|(i, n)| Fitted {
            name: n.clone(),
            initial: keys.initial[i],
            value: p[i],
            std_error: variances[i].map_or(f64::INFINITY, |v| {
                (s2 * v).max(0.0).sqrt() * setup.dp_dz(i, z[i]).abs()
            }),
        })
        .collect();
    Ok(Solved {
        parameters,
        before,
        after,
        termination: format!(
            "{:?} after {} evaluations",
            report.termination, report.number_of_evaluations
        ),
    })
}

/// Where `identify` writes by default: the snippet beside the telemetry.
pub fn default_out(telemetry: &Path) -> PathBuf {
    telemetry.with_extension("fit.toml")
}
