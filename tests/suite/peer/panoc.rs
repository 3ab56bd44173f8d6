//! PANOC (crate `optimization_engine`, OpEn) as an evompc [`Optimizer`], for the peer
//! benchmark and the quality-versus-time sweep: the same `Problem`, decision variables
//! the increments Δu in the box ΔU±, amplitude bounds by the same projection the
//! gradient baseline uses, the cost J of that projection. OpEn needs a gradient: forward
//! differences on the `Problem` (one rollout per decision variable, the gradient
//! baseline's own kind), or with [`Panoc::with_exact_gradient`] the problem's exact one
//! (`Problem::gradient`, reverse mode), charged [`GRADIENT_ROLLOUTS`] rollouts like any
//! evompc optimizer would be. Starts: the previous solution shifted (warm start), then
//! `starts - 1` uniform random points (the committed samples kept). PANOC searches the
//! increments scaled by their ranges and, with [`Panoc::with_offset`], offset: the same
//! problem in variables its first step-size probe can read.
//!
//! Invariant: the limits are honoured like evompc's optimizers do: `max_generations`
//! is PANOC iterations per start, `max_rollouts` counts every cost evaluation, a deadline
//! or a cancel ends the search; the best point seen is kept.

use std::cell::{Cell, RefCell};
use std::time::Instant;

use evompc::mpc::problem::{Problem, Start};
use evompc::mpc::{Limits, Optimizer, Status};
use optimization_engine::constraints::Rectangle;
use optimization_engine::panoc::{PANOCCache, PANOCOptimizer};
use optimization_engine::{Problem as OpenProblem, SolverError};

/// What one exact gradient is charged against a rollout budget: it measured 2.2 to 3.5
/// rollouts on the shipped configurations (`cargo bench --bench optimizer --
/// gradient_vs_rollout`); the next whole number above.
pub const GRADIENT_ROLLOUTS: u32 = 4;

/// PANOC with `starts` starting points per interval.
pub struct Panoc {
    starts: usize,
    exact: bool,
    smoothing: f64,
    offset: f64,
    /// What each variable is divided by (1, or its range with [`Panoc::with_scaling`]).
    scale: Vec<f64>,
    z: Vec<f64>,
    u: Vec<f64>,
    best: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    range: Vec<f64>,
    trial: RefCell<Vec<f64>>,
    cache: PANOCCache,
    horizon: usize,
    pinned: usize,
    rng: u64,
    best_cost: f64,
    best_err: f64,
}

impl Panoc {
    /// PANOC for `problem`, `starts` starts per interval, random starts from `seed`.
    pub fn new(problem: &Problem, starts: usize, seed: u64) -> Self {
        let g = problem.genes();
        let h = problem.horizon();
        let (mut lo, mut hi) = (vec![0.0; g], vec![0.0; g]);
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in 0..h {
                lo[b * h + j] = blk.du_min;
                hi[b * h + j] = blk.du_max;
            }
        }
        let range = lo.iter().zip(&hi).map(|(l, h)| h - l).collect();
        Panoc {
            starts: starts.max(1),
            exact: false,
            smoothing: 0.0,
            offset: 0.0,
            scale: vec![1.0; g],
            z: vec![0.0; g],
            u: vec![0.0; g],
            best: vec![0.0; g],
            lo,
            hi,
            range,
            trial: RefCell::new(vec![0.0; g]),
            // L-BFGS memory 5 and tolerance 1e-6: OpEn's defaults in its examples.
            cache: PANOCCache::new(g, 1e-6, 5),
            horizon: h,
            pinned: 0,
            rng: seed ^ 0x2545_f491_4f6c_dd1d,
            best_cost: f64::INFINITY,
            best_err: 0.0,
        }
    }

    /// The same solver given the problem's exact gradient, where the model has one.
    pub fn with_exact_gradient(mut self, problem: &Problem) -> Self {
        self.exact = problem.has_exact_gradient();
        self
    }

    /// The exact gradient with the tracking terms' |e| rounded off within `smoothing` × Ē*
    /// ([`Problem::gradient_smoothed`], evompc's gradient uses 0.5); 0, the plain
    /// subgradient, is the default.
    pub fn with_smoothing(mut self, smoothing: f64) -> Self {
        self.smoothing = smoothing;
        self
    }

    /// PANOC searches w = Δu / range + `offset` instead of Δu: each variable on the scale
    /// of its own increment range, as evompc's gradient steps (the arm's two torques'
    /// ranges differ tenfold), and away from 0. OpEn estimates the first
    /// Lipschitz constant from a probe of max(1e-6 |w|, 1e-12) per variable; at w = 0 (a
    /// still plan, every interval of an arm at rest) that is 1e-12, where a subgradient
    /// jump at a kink of the cost (|e| = 0, a clipped amplitude) reads as L ≈ 1e10, so
    /// γ ≈ 1e-10 and the fixed-point residual is under tolerance at iteration 0:
    /// "converged" on the start it was given, interval after interval. Around 10 the
    /// probe is 1e-5, a step the cost's slope can be read from.
    pub fn with_scaling(mut self, offset: f64) -> Self {
        self.scale.copy_from_slice(&self.range);
        self.offset = offset;
        self
    }

    fn uniform(&mut self) -> f64 {
        self.rng = self
            .rng
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.rng >> 11) as f64 / (1u64 << 53) as f64
    }
}

impl Optimizer for Panoc {
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize) {
        let h = self.horizon;
        let k = shift.min(h);
        for b in 0..problem.inputs() {
            let blk = &mut self.best[b * h..(b + 1) * h];
            blk.copy_within(k.., 0);
            blk[h - k..].fill(0.0);
        }
        self.pinned = pinned.min(h);
        problem.project(&mut self.best, &start.u_prev, self.pinned);
        self.best_cost = f64::INFINITY;
    }

    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        let (h, p) = (self.horizon, self.pinned);
        for b in 0..problem.inputs() {
            for j in 0..p {
                self.best[b * h + j] = committed_du[b * p + j];
            }
        }
        problem.project(&mut self.best, &start.u_prev, p);
    }

    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        let iters = limits.max_generations.unwrap_or(u32::MAX) as usize;
        let pinned = self.pinned;
        let rollouts = Cell::new(0u32);
        let mut iterations = 0u32;
        let mut cut = false;
        for s in 0..self.starts {
            if s > 0 && limits.spent(rollouts.get()) {
                cut = true;
                break;
            }
            if s == 0 {
                self.z.copy_from_slice(&self.best);
            } else {
                // Random everywhere but on the committed (pinned) samples.
                for v in 0..self.z.len() {
                    self.z[v] = if v % self.horizon < pinned {
                        self.best[v]
                    } else {
                        self.lo[v] + self.uniform() * self.range[v]
                    };
                }
                problem.project(&mut self.z, &start.u_prev, pinned);
            }
            // The pinned samples are fixed: a box of zero width around them.
            let (mut lo, mut hi) = (self.lo.clone(), self.hi.clone());
            for b in 0..problem.inputs() {
                for j in 0..pinned {
                    let v = b * self.horizon + j;
                    (lo[v], hi[v]) = (self.z[v], self.z[v]);
                }
            }
            let (off, scale) = (self.offset, &self.scale);
            for v in 0..lo.len() {
                (lo[v], hi[v]) = (lo[v] / scale[v] + off, hi[v] / scale[v] + off);
            }
            let problem_cell = RefCell::new(&mut *problem);
            let seen = RefCell::new((f64::INFINITY, 0.0, vec![0.0; self.z.len()]));
            let range = &self.range;
            let eval = |z: &[f64]| -> Result<f64, SolverError> {
                if rollouts.get() > 0 && limits.spent(rollouts.get()) {
                    return Err(SolverError::Cost("the interval's limits are spent"));
                }
                let mut t = self.trial.borrow_mut();
                unscale(z, scale, off, &mut t);
                let mut p = problem_cell.borrow_mut();
                p.project(&mut t, &start.u_prev, pinned);
                let ev = p.rollout_increments(&t, start, None);
                rollouts.set(rollouts.get() + 1);
                let mut best = seen.borrow_mut();
                if ev.cost < best.0 {
                    best.0 = ev.cost;
                    best.1 = ev.mean_abs_error;
                    best.2.copy_from_slice(&t);
                }
                Ok(ev.cost)
            };
            let cost = |z: &[f64], c: &mut f64| -> Result<(), SolverError> {
                *c = eval(z)?;
                Ok(())
            };
            let exact = self.exact;
            let smoothing = self.smoothing;
            let gradient = |z: &[f64], g: &mut [f64]| -> Result<(), SolverError> {
                if exact {
                    if rollouts.get() > 0 && limits.spent(rollouts.get() + GRADIENT_ROLLOUTS - 1) {
                        return Err(SolverError::Cost("the interval's limits are spent"));
                    }
                    let mut t = self.trial.borrow_mut();
                    unscale(z, scale, off, &mut t);
                    let mut p = problem_cell.borrow_mut();
                    p.project(&mut t, &start.u_prev, pinned);
                    let ev = p
                        .gradient_smoothed(&t, start, g, smoothing)
                        .expect("an exact gradient");
                    rollouts.set(rollouts.get() + GRADIENT_ROLLOUTS);
                    let mut best = seen.borrow_mut();
                    if ev.cost < best.0 {
                        best.0 = ev.cost;
                        best.1 = ev.mean_abs_error;
                        best.2.copy_from_slice(&t);
                    }
                    // The cost is J of the projection: where it clipped (and on the
                    // pinned samples) z has no effect.
                    for v in 0..z.len() {
                        if v % self.horizon < pinned || t[v] != (z[v] - off) * scale[v] {
                            g[v] = 0.0;
                        }
                        g[v] *= scale[v];
                    }
                    return Ok(());
                }
                let base = eval(z)?;
                let mut zz = z.to_vec();
                for v in 0..z.len() {
                    g[v] = 0.0;
                    if v % self.horizon < pinned {
                        continue;
                    }
                    let step = 1e-4 * range[v] / scale[v];
                    zz[v] = z[v] + step;
                    g[v] = (eval(&zz)? - base) / step;
                    zz[v] = z[v];
                }
                Ok(())
            };
            let bounds = Rectangle::new(Some(&lo), Some(&hi));
            let open = OpenProblem::new(&bounds, gradient, cost);
            let mut solver = PANOCOptimizer::new(open, &mut self.cache).with_max_iter(iters);
            if let Some(d) = limits.deadline {
                solver = solver.with_max_duration(d.saturating_duration_since(Instant::now()));
            }
            let mut u = std::mem::take(&mut self.u);
            for v in 0..u.len() {
                u[v] = self.z[v] / self.scale[v] + off;
            }
            match solver.solve(&mut u) {
                Ok(st) => iterations += st.iterations() as u32,
                Err(_) => cut = true,
            }
            self.u = u;
            let (c, e, z) = seen.into_inner();
            if c < self.best_cost {
                self.best_cost = c;
                self.best_err = e;
                self.best.copy_from_slice(&z);
            }
        }
        Status {
            generations: iterations,
            rollouts: rollouts.get(),
            best_cost: self.best_cost,
            mean_abs_error: self.best_err,
            alpha: 1.0,
            deadline_hit: cut || limits.expired(),
        }
    }

    fn best_increments(&self, _problem: &Problem, out: &mut [f64]) {
        out.copy_from_slice(&self.best);
    }
}

/// The increments of the point `w` scaled by `scale` and offset by `off`.
fn unscale(w: &[f64], scale: &[f64], off: f64, out: &mut [f64]) {
    for v in 0..w.len() {
        out[v] = (w[v] - off) * scale[v];
    }
}
