//! What a fit gives: the parameters with their standard errors, the outputs' residuals
//! before and after, the TOML snippet a configuration takes, and the figure.

use std::path::Path;

use evompc_model::Model;

use super::windows::Setup;
use crate::figure::{Figure, Panel, Series, Stroke};

/// The fit's outcome: the parameters with their standard errors, the outputs simulated
/// before and after, the solver's termination in words.
pub(super) struct Solved {
    pub(super) parameters: Vec<Fitted>,
    pub(super) before: Vec<Vec<f64>>,
    pub(super) after: Vec<Vec<f64>>,
    pub(super) termination: String,
}

/// One fitted parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Fitted {
    /// Its key in the parameter table.
    pub name: String,
    /// The value the file gave (or the default in effect).
    pub initial: f64,
    /// The fitted value.
    pub value: f64,
    /// Its standard error from the Jacobian at the optimum.
    pub std_error: f64,
}

/// The result of a fit.
#[derive(Debug, Clone)]
pub struct Identification {
    /// `plant` or `model`: the table fitted.
    pub table: String,
    /// The model's name.
    pub model: String,
    /// The fitted parameters.
    pub parameters: Vec<Fitted>,
    /// The compared outputs, each with its unit.
    pub outputs: Vec<(String, String)>,
    /// RMS error of each output over the windows, before and after (its unit).
    pub rms_before: Vec<f64>,
    /// After the fit.
    pub rms_after: Vec<f64>,
    /// Windows and samples per window.
    pub windows: usize,
    /// Samples per window.
    pub window: usize,
    /// Free initial values fitted per window (states the log lacks).
    pub free_states: Vec<String>,
    /// The LM's termination, in words.
    pub termination: String,
    /// Logged and simulated outputs (before, after), for the figure.
    traces: Vec<Trace>,
}

#[derive(Debug, Clone)]
struct Trace {
    t: Vec<f64>,
    logged: Vec<f64>,
    before: Vec<f64>,
    after: Vec<f64>,
}

impl Identification {
    /// The fitted values as a TOML snippet for the configuration.
    pub fn snippet(&self, from: &Path) -> String {
        let mut s = format!(
            "# evompc identify: {} fitted to {} ({} windows of {} samples)\n[{}.params]\n",
            self.model,
            from.display(),
            self.windows,
            self.window,
            self.table
        );
        for p in &self.parameters {
            if p.std_error.is_finite() {
                s.push_str(&format!(
                    "{} = {:e}   # ± {:.3e}\n",
                    p.name, p.value, p.std_error
                ));
            } else {
                s.push_str(&format!(
                    "{} = {:e}   # as given: the compared outputs do not depend on it\n",
                    p.name, p.value
                ));
            }
        }
        s
    }

    /// Logged against simulated outputs, each window started from the log, and the
    /// errors of both models (the curves overlap once a fit is good).
    pub fn figure(&self) -> Figure {
        let mut panels = Vec::new();
        for ((name, unit), tr) in self.outputs.iter().zip(&self.traces) {
            let pts = |v: &[f64]| tr.t.iter().copied().zip(v.iter().copied()).collect();
            let err = |v: &[f64]| {
                tr.t.iter()
                    .zip(v.iter().zip(&tr.logged))
                    .map(|(t, (s, l))| (*t, s - l))
                    .collect()
            };
            let with_unit = |what: &str| {
                if unit.is_empty() {
                    what.to_string()
                } else {
                    format!("{what} ({unit})")
                }
            };
            panels.push(
                Panel::new(
                    format!(
                        "{name}: each {}-sample window simulated from the logged state",
                        self.window
                    ),
                    "t (s)",
                    &with_unit(name),
                )
                .with(Series::line("logged", pts(&tr.logged)))
                .with(Series::line("model as given", pts(&tr.before)).stroked(Stroke::Dashed))
                .with(Series::line("fitted model", pts(&tr.after)).stroked(Stroke::Dashed)),
            );
            panels.push(
                Panel::new(
                    format!("{name}: simulated − logged"),
                    "t (s)",
                    &with_unit(&format!("error in {name}")),
                )
                .with(Series::line("model as given", err(&tr.before)).coloured(1))
                .with(Series::line("fitted model", err(&tr.after)).coloured(2)),
            );
        }
        Figure::stacked(
            format!("evompc identify: {} against the logged run", self.model),
            panels,
        )
    }
}

/// The identification a fit gives: the parameters, the compared outputs with their
/// units and residuals before and after, the windows, and the traces for the figure.
pub(super) fn report(
    table: String,
    model: &dyn Model,
    setup: &Setup<'_>,
    solved: Solved,
) -> Identification {
    let units = model.state_units();
    let names = model.state_names();
    let traces = setup
        .outputs
        .iter()
        .enumerate()
        .map(|(o, &s)| Trace {
            t: setup.log_t.clone(),
            logged: setup.states[s].clone().unwrap_or_default(),
            before: solved.before[o].clone(),
            after: solved.after[o].clone(),
        })
        .collect();
    Identification {
        table,
        model: model.name().to_string(),
        parameters: solved.parameters,
        outputs: setup
            .outputs
            .iter()
            .map(|&s| {
                (
                    names[s].to_string(),
                    units.get(s).map_or(String::new(), |u| u.to_string()),
                )
            })
            .collect(),
        rms_before: setup.rms(&solved.before),
        rms_after: setup.rms(&solved.after),
        windows: setup.starts.len(),
        window: setup.window,
        free_states: setup.free.iter().map(|&s| names[s].to_string()).collect(),
        termination: solved.termination,
        traces,
    }
}
