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

use evompc_model::{wrap_angle, Layout, Rk4};
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use lm_nalgebra::{storage::Owned, DMatrix, DVector, Dyn};

use crate::config::plants::Registry;
use crate::config::{Config, ConfigError, PlantSpec};
use crate::figure::{Figure, Panel, Series, Stroke};

pub mod guard;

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

/// The logged run: its times, and the table `evompc plot` reads.
struct Log {
    t: Vec<f64>,
    table: crate::plot::Table,
}

impl Log {
    fn read(path: &Path) -> Result<Log, IdentifyError> {
        let bad = |message: String| IdentifyError::Telemetry {
            path: path.display().to_string(),
            message,
        };
        let table = crate::plot::Table::read(path)?;
        let t = table.column("t").ok_or_else(|| bad("no column t".into()))?;
        if t.len() < 3 {
            return Err(bad(format!("{} rows; a fit needs more", t.len())));
        }
        Ok(Log { t, table })
    }

    fn column(&self, name: &str) -> Option<Vec<f64>> {
        self.table.column(name)
    }
}

/// Everything a residual evaluation needs, set up once.
struct Setup<'a> {
    cfg: &'a Config,
    registry: &'a Registry,
    table: String,
    base: toml::Table,
    names: Vec<String>,
    initial: Vec<f64>,
    log_t: Vec<f64>,
    states: Vec<Option<Vec<f64>>>,
    inputs: Vec<Vec<f64>>,
    outputs: Vec<usize>,
    spread: Vec<f64>,
    free: Vec<usize>,
    free_guess: Vec<f64>,
    starts: Vec<usize>,
    window: usize,
    periodic: Vec<bool>,
}

impl Setup<'_> {
    fn parameters(&self) -> usize {
        self.names.len()
    }

    /// The model with parameter values `p`.
    fn model(&self, p: &[f64]) -> Result<PlantSpec, IdentifyError> {
        let mut t = self.base.clone();
        let params = t
            .get_mut(&self.table)
            .and_then(|v| v.as_table_mut())
            .map(|tab| {
                tab.entry("params")
                    .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            })
            .and_then(|v| v.as_table_mut())
            .ok_or_else(|| IdentifyError::Invalid(format!("no [{}] table", self.table)))?;
        for (n, v) in self.names.iter().zip(p) {
            params.insert(n.clone(), toml::Value::Float(*v));
        }
        let text = toml::to_string(&t).map_err(|e| IdentifyError::Invalid(e.to_string()))?;
        let cfg = Config::parse_with(&text, self.cfg.path(), self.registry)?;
        let spec = if self.table == "model" {
            cfg.model().cloned()
        } else {
            Some(cfg.plant().clone())
        };
        spec.ok_or_else(|| IdentifyError::Invalid(format!("no [{}] table", self.table)))
    }

    /// Simulated outputs at every sample after the first, each window simulated from its
    /// start, for parameters `p` and free initial values `free`.
    fn simulate(&self, spec: &PlantSpec, free: &[f64]) -> Vec<Vec<f64>> {
        let model = spec.build();
        let mut out = vec![vec![f64::NAN; self.log_t.len()]; self.outputs.len()];
        for w in 0..self.starts.len() {
            self.run_window(model.as_ref(), spec.substep, free, w, &mut out);
        }
        out
    }

    /// The last sample of window `w` (inclusive).
    fn window_end(&self, w: usize) -> usize {
        (self.starts[w] + self.window).min(self.log_t.len() - 1)
    }

    /// Window `w` simulated from its start into `out` (its samples after the start).
    fn run_window(
        &self,
        model: &dyn evompc_model::Model,
        substep: f64,
        free: &[f64],
        w: usize,
        out: &mut [Vec<f64>],
    ) {
        let mut rk = Rk4::for_model(model);
        let mut x = vec![0.0; model.state_dim()];
        let mut u = vec![0.0; model.input_dim()];
        let k0 = self.starts[w];
        for (s, col) in self.states.iter().enumerate() {
            if let Some(c) = col {
                x[s] = c[k0];
            }
        }
        for (j, &s) in self.free.iter().enumerate() {
            x[s] = free[w * self.free.len() + j];
        }
        // The start is not written: it is the previous window's last sample, whose
        // simulated value is compared there.
        for k in k0..self.window_end(w) {
            for (i, c) in self.inputs.iter().enumerate() {
                u[i] = c[k];
            }
            rk.advance(
                model,
                &mut x,
                &u,
                self.log_t[k + 1] - self.log_t[k],
                substep,
            );
            for (o, &s) in self.outputs.iter().enumerate() {
                out[o][k + 1] = x[s];
            }
        }
    }

    /// Scaled residuals of window `w`'s simulated outputs (its start left out).
    fn window_residuals(&self, sim: &[Vec<f64>], w: usize, r: &mut Vec<f64>) {
        for k in self.starts[w] + 1..=self.window_end(w) {
            for (o, &s) in self.outputs.iter().enumerate() {
                let logged = self.states[s].as_ref().map_or(f64::NAN, |c| c[k]);
                let e = sim[o][k] - logged;
                let e = if self.periodic[s] { wrap_angle(e) } else { e };
                r.push(e / self.spread[o]);
            }
        }
    }

    /// Scaled residuals of every window, in window order.
    fn residuals(&self, sim: &[Vec<f64>]) -> Vec<f64> {
        let mut r = Vec::new();
        for w in 0..self.starts.len() {
            self.window_residuals(sim, w, &mut r);
        }
        r
    }

    fn rms(&self, sim: &[Vec<f64>]) -> Vec<f64> {
        let r = self.residuals(sim);
        let m = self.outputs.len();
        (0..m)
            .map(|o| {
                let v: Vec<f64> = r
                    .iter()
                    .skip(o)
                    .step_by(m)
                    .map(|e| e * self.spread[o])
                    .collect();
                (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt()
            })
            .collect()
    }

    /// Parameters and free initial values from the decision vector. A parameter the
    /// file gives as nonzero moves by factors (p₀·eᶻ), so it keeps its sign and the step
    /// is relative; one given as zero moves additively.
    fn split(&self, z: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let np = self.parameters();
        let p = (0..np)
            .map(|i| match self.initial[i] {
                0.0 => z[i],
                p0 => p0 * z[i].exp(),
            })
            .collect();
        (p, z[np..].to_vec())
    }

    /// d p / d z at `z`, to carry the standard errors back to the parameters.
    fn dp_dz(&self, i: usize, z: f64) -> f64 {
        match self.initial[i] {
            0.0 => 1.0,
            p0 => p0 * z.exp(),
        }
    }

    /// The residuals at `z`; `None` where the configuration refuses the trial values or
    /// the model does not simulate to finite values.
    fn eval(&self, z: &[f64]) -> Option<Vec<f64>> {
        let (p, free) = self.split(z);
        let spec = self.model(&p).ok()?;
        let r = self.residuals(&self.simulate(&spec, &free));
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    /// [`Setup::eval`] for the LM: a refused trial point is a very bad one (the step is
    /// rejected and the trust region shrinks) rather than the end of the search.
    fn eval_or_bad(&self, z: &[f64], len: usize) -> Vec<f64> {
        self.eval(z).unwrap_or_else(|| vec![1e6; len])
    }
}

struct Problem<'a> {
    setup: &'a Setup<'a>,
    z: DVector<f64>,
    r: Option<Vec<f64>>,
    len: usize,
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Problem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, z: &DVector<f64>) {
        self.z.copy_from(z);
        self.r = Some(self.setup.eval_or_bad(self.z.as_slice(), self.len));
    }

    fn params(&self) -> DVector<f64> {
        self.z.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        self.r.as_ref().map(|r| DVector::from_column_slice(r))
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let r0 = self.r.as_ref()?;
        jacobian(self.setup, self.z.as_slice(), r0)
    }
}

/// Forward differences of the residuals in every decision variable. A window's free
/// initial values move only that window's residuals, so their columns are differenced
/// on that window alone (a long run has many windows).
fn jacobian(setup: &Setup<'_>, z: &[f64], r0: &[f64]) -> Option<DMatrix<f64>> {
    let mut j = DMatrix::zeros(r0.len(), z.len());
    let mut zp = z.to_vec();
    let np = setup.parameters();
    for c in 0..np {
        let h = 1e-6 * z[c].abs().max(1e-3);
        zp[c] = z[c] + h;
        let r = setup.eval_or_bad(&zp, r0.len());
        zp[c] = z[c];
        for (i, (a, b)) in r.iter().zip(r0).enumerate() {
            j[(i, c)] = (a - b) / h;
        }
    }
    if setup.free.is_empty() {
        return Some(j);
    }
    let (p, mut free) = setup.split(z);
    let spec = setup.model(&p).ok()?;
    let model = spec.build();
    let mut sim = vec![vec![f64::NAN; setup.log_t.len()]; setup.outputs.len()];
    let mut row = 0;
    let mut r = Vec::new();
    for w in 0..setup.starts.len() {
        let rows = (setup.window_end(w) - setup.starts[w]) * setup.outputs.len();
        for f in 0..setup.free.len() {
            let c = w * setup.free.len() + f;
            let h = 1e-6 * free[c].abs().max(1e-3);
            let keep = free[c];
            free[c] = keep + h;
            setup.run_window(model.as_ref(), spec.substep, &free, w, &mut sim);
            free[c] = keep;
            r.clear();
            setup.window_residuals(&sim, w, &mut r);
            for (i, v) in r.iter().enumerate() {
                j[(row + i, np + c)] = (v - r0[row + i]) / h;
            }
        }
        row += rows;
    }
    Some(j)
}

/// Fits `req` to the run logged in `telemetry`, on the models `cfg` names.
pub fn identify(
    cfg: &Config,
    registry: &Registry,
    telemetry: &Path,
    req: &IdentifyRequest,
) -> Result<Identification, IdentifyError> {
    let invalid = |m: String| IdentifyError::Invalid(m);
    if req.fit.is_empty() {
        return Err(invalid("--fit names no parameter".into()));
    }
    if req.window < 1 {
        return Err(invalid("--window must be at least 1 sample".into()));
    }
    guard::once_each(&req.fit)?;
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
    let mut initial = Vec::new();
    for n in &names {
        let v = spec
            .parameters
            .iter()
            .find(|(k, _)| k == n)
            .map(|(_, v)| *v)
            .ok_or_else(|| {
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
                // At the table the parameter would be in (its kind where it has none).
                let name = cfg.path().display().to_string();
                let src = crate::config::Source::new(&name, cfg.text());
                let params = format!("{table}.params");
                let at = if src.has(&params) {
                    params
                } else {
                    format!("{table}.kind")
                };
                IdentifyError::Config(src.key(&at, message))
            })?;
        initial.push(v);
    }
    let model = spec.build();
    guard::log_size(telemetry)?;
    let log = Log::read(telemetry)?;
    let mapped = |name: &str| -> String {
        req.columns
            .iter()
            .find(|(m, _)| m == name)
            .map_or(name.to_string(), |(_, c)| c.clone())
    };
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
    let layout =
        Layout::of(model.as_ref()).map_err(|e| invalid(format!("{} {e}", model.name())))?;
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
        names.len() + free.len() * starts.len(),
    )?;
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
    if let Some(t) = base.get_mut(&table).and_then(|t| t.as_table_mut()) {
        for (legacy, _) in crate::config::LEGACY_PARAM_TABLES {
            if let Some(v) = t.remove(legacy) {
                t.insert("params".into(), v);
            }
        }
    }
    let periodic = (0..model.state_dim())
        .map(|s| model.is_periodic(s))
        .collect();
    let setup = Setup {
        cfg,
        registry,
        table: table.clone(),
        base,
        names: names.clone(),
        initial: initial.clone(),
        log_t: log.t.clone(),
        states,
        inputs,
        outputs: outputs.clone(),
        spread,
        free: free.clone(),
        free_guess,
        starts: starts.clone(),
        window: req.window,
        periodic,
    };
    let mut z0 = vec![0.0; names.len()];
    z0.extend_from_slice(&setup.free_guess);
    // The configuration with the values as given must validate (its error is the
    // user's to read) before any trial value is.
    let before_spec = setup.model(&initial)?;
    let r0 = setup.eval(&z0).ok_or_else(|| {
        invalid("the model as given does not simulate the log to finite values".into())
    })?;
    let before = setup.simulate(&before_spec, &setup.free_guess);
    let problem = Problem {
        setup: &setup,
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
    let jac = jacobian(&setup, &z, &r);
    let dofs = r.len().saturating_sub(z.len()).max(1) as f64;
    let s2 = r.iter().map(|e| e * e).sum::<f64>() / dofs;
    let variances = jac
        .map(|j| variances(&j))
        .unwrap_or_else(|| vec![None; z.len()]);
    let parameters = names
        .iter()
        .enumerate()
        .map(|(i, n)| Fitted {
            name: n.clone(),
            initial: initial[i],
            value: p[i],
            std_error: variances[i].map_or(f64::INFINITY, |v| {
                (s2 * v).max(0.0).sqrt() * setup.dp_dz(i, z[i]).abs()
            }),
        })
        .collect();
    let units = model.state_units();
    let traces = outputs
        .iter()
        .enumerate()
        .map(|(o, &s)| Trace {
            t: log.t.clone(),
            logged: setup.states[s].clone().unwrap_or_default(),
            before: before[o].clone(),
            after: after[o].clone(),
        })
        .collect();
    Ok(Identification {
        table,
        model: model.name().to_string(),
        parameters,
        outputs: outputs
            .iter()
            .map(|&s| {
                (
                    model.state_names()[s].to_string(),
                    units.get(s).map_or(String::new(), |u| u.to_string()),
                )
            })
            .collect(),
        rms_before: setup.rms(&before),
        rms_after: setup.rms(&after),
        windows: starts.len(),
        window: req.window,
        free_states: free
            .iter()
            .map(|&s| model.state_names()[s].to_string())
            .collect(),
        termination: format!(
            "{:?} after {} evaluations",
            report.termination, report.number_of_evaluations
        ),
        traces,
    })
}

/// The diagonal of (JᵀJ)⁻¹, over the columns that move the residuals at all: a
/// parameter the outputs do not depend on (a column of zeros) has no variance (`None`),
/// and is left out so that the others still get theirs.
fn variances(j: &DMatrix<f64>) -> Vec<Option<f64>> {
    let norms: Vec<f64> = (0..j.ncols()).map(|c| j.column(c).norm()).collect();
    let top = norms.iter().copied().fold(0.0, f64::max);
    let keep: Vec<usize> = (0..j.ncols()).filter(|&c| norms[c] > 1e-9 * top).collect();
    let jk = j.select_columns(keep.iter());
    let inv = (jk.transpose() * &jk).try_inverse();
    let mut out = vec![None; j.ncols()];
    if let Some(inv) = inv {
        for (a, &c) in keep.iter().enumerate() {
            out[c] = Some(inv[(a, a)]);
        }
    }
    out
}

/// A first guess of the free initial values: the logged value where there is one, a rate
/// whose coordinate is logged from the coordinate's central difference, else zero.
fn free_guess(
    log: &Log,
    states: &[Option<Vec<f64>>],
    free: &[usize],
    starts: &[usize],
    layout: &Layout,
) -> Vec<f64> {
    let mut g = Vec::with_capacity(free.len() * starts.len());
    let n = log.t.len();
    for &k in starts {
        for &s in free {
            let coordinate = layout
                .rate_channel(s)
                .and_then(|c| states[layout.state(c)].as_ref());
            let v = match (&states[s], coordinate) {
                // An unmeasured state a board logs as NaN is guessed like a missing one.
                (Some(c), _) if c[k].is_finite() => c[k],
                (_, Some(q)) => {
                    let (a, b) = (k.saturating_sub(1), (k + 1).min(n - 1));
                    (q[b] - q[a]) / (log.t[b] - log.t[a])
                }
                (_, None) => 0.0,
            };
            g.push(v);
        }
    }
    g
}

/// Where `identify` writes by default: the snippet beside the telemetry.
pub fn default_out(telemetry: &Path) -> PathBuf {
    telemetry.with_extension("fit.toml")
}
