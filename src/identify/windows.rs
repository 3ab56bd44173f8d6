//! The least-squares problem over multiple-shooting windows: the logged run, each
//! window simulated from its start under the logged inputs, the residuals scaled by each
//! output's spread, the Jacobian by differences, and the standard errors' variances.

use std::path::Path;

use evompc_model::{wrap_angle, Layout, Rk4};
use levenberg_marquardt::LeastSquaresProblem;
use lm_nalgebra::{storage::Owned, DMatrix, DVector, Dyn};

use super::IdentifyError;
use crate::config::plants::Registry;
use crate::config::{Config, PlantSpec};

/// The logged run: its times, and the table `evompc plot` reads.
pub(super) struct Log {
    pub(super) t: Vec<f64>,
    pub(super) table: crate::plot::Table,
}

impl Log {
    pub(super) fn read(path: &Path) -> Result<Log, IdentifyError> {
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

    pub(super) fn column(&self, name: &str) -> Option<Vec<f64>> {
        self.table.column(name)
    }
}

/// Everything a residual evaluation needs, set up once.
pub(super) struct Setup<'a> {
    pub(super) cfg: &'a Config,
    pub(super) registry: &'a Registry,
    pub(super) table: String,
    pub(super) base: toml::Table,
    pub(super) names: Vec<String>,
    pub(super) initial: Vec<f64>,
    pub(super) log_t: Vec<f64>,
    pub(super) states: Vec<Option<Vec<f64>>>,
    pub(super) inputs: Vec<Vec<f64>>,
    pub(super) outputs: Vec<usize>,
    pub(super) spread: Vec<f64>,
    pub(super) free: Vec<usize>,
    pub(super) free_guess: Vec<f64>,
    pub(super) starts: Vec<usize>,
    pub(super) window: usize,
    pub(super) periodic: Vec<bool>,
}

impl Setup<'_> {
    pub(super) fn parameters(&self) -> usize {
        self.names.len()
    }

    /// The model with parameter values `p`.
    pub(super) fn model(&self, p: &[f64]) -> Result<PlantSpec, IdentifyError> {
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
    pub(super) fn simulate(&self, spec: &PlantSpec, free: &[f64]) -> Vec<Vec<f64>> {
        let model = spec.build();
        let mut out = vec![vec![f64::NAN; self.log_t.len()]; self.outputs.len()];
        for w in 0..self.starts.len() {
            self.run_window(model.as_ref(), spec.substep, free, w, &mut out);
        }
        out
    }

    /// The last sample of window `w` (inclusive).
    pub(super) fn window_end(&self, w: usize) -> usize {
        (self.starts[w] + self.window).min(self.log_t.len() - 1)
    }

    /// Window `w` simulated from its start into `out` (its samples after the start).
    pub(super) fn run_window(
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
    pub(super) fn window_residuals(&self, sim: &[Vec<f64>], w: usize, r: &mut Vec<f64>) {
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
    pub(super) fn residuals(&self, sim: &[Vec<f64>]) -> Vec<f64> {
        let mut r = Vec::new();
        for w in 0..self.starts.len() {
            self.window_residuals(sim, w, &mut r);
        }
        r
    }

    pub(super) fn rms(&self, sim: &[Vec<f64>]) -> Vec<f64> {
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
    pub(super) fn split(&self, z: &[f64]) -> (Vec<f64>, Vec<f64>) {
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
    pub(super) fn dp_dz(&self, i: usize, z: f64) -> f64 {
        match self.initial[i] {
            0.0 => 1.0,
            p0 => p0 * z.exp(),
        }
    }

    /// The residuals at `z`; `None` where the configuration refuses the trial values or
    /// the model does not simulate to finite values.
    pub(super) fn eval(&self, z: &[f64]) -> Option<Vec<f64>> {
        let (p, free) = self.split(z);
        let spec = self.model(&p).ok()?;
        let r = self.residuals(&self.simulate(&spec, &free));
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    /// [`Setup::eval`] for the LM: a refused trial point is a very bad one (the step is
    /// rejected and the trust region shrinks) rather than the end of the search.
    pub(super) fn eval_or_bad(&self, z: &[f64], len: usize) -> Vec<f64> {
        self.eval(z).unwrap_or_else(|| vec![1e6; len])
    }
}

pub(super) struct Problem<'a> {
    pub(super) setup: &'a Setup<'a>,
    pub(super) z: DVector<f64>,
    pub(super) r: Option<Vec<f64>>,
    pub(super) len: usize,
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
pub(super) fn jacobian(setup: &Setup<'_>, z: &[f64], r0: &[f64]) -> Option<DMatrix<f64>> {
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

/// The diagonal of (JᵀJ)⁻¹, over the columns that move the residuals at all: a
/// parameter the outputs do not depend on (a column of zeros) has no variance (`None`),
/// and is left out so that the others still get theirs.
pub(super) fn variances(j: &DMatrix<f64>) -> Vec<Option<f64>> {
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
pub(super) fn free_guess(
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
