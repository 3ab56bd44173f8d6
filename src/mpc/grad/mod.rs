//! The gradient optimizer (`optimizer = "grad"`), the baseline of experiments.md and the
//! memetic optimizer's refinement: spectral projected gradient on the same problem. The
//! derivatives are exact where the model has a vector–Jacobian product
//! ([`Problem::gradient`], reverse mode, about [`GRADIENT_ROLLOUTS`] rollouts) and forward
//! differences otherwise (one rollout per decision variable, the base rollout reused).
//! The step length is Barzilai–Borwein's, accepted by a nonmonotone Armijo backtrack:
//! the cost's |e| terms are kinked, and a monotone steepest descent zigzags to a halt on
//! them where a spectral step with a few intervals of memory keeps going. Each variable
//! steps in proportion to its block's increment range (the metric diag(range), the
//! EA's own coding of a gene): the arm's u1 range is ten times u2's, and an unscaled
//! step drove u1 into its bound and the tip 0.4 m off the rectangle at one or two
//! steps per interval.
//!
//! Invariant: every buffer is allocated in [`Grad::new`]; a "cycle" is one gradient step,
//! the unit the chapter's Tables 6 and 13 compare against EA generations; the solution
//! handed out is the best point evaluated, never the last trial.

use evompc_model::lanes::LANES;

use super::problem::{Evaluation, Problem, Start};
use super::search::{Limits, Optimizer, Status};

/// What one exact gradient is charged, in rollouts, against a rollout budget and in the
/// status: a forward pass that keeps every stage and a backward pass, 2.2–3.5 rollouts of
/// time by `cargo bench --bench optimizer -- gradient_vs_rollout`.
pub const GRADIENT_ROLLOUTS: u32 = 3;

mod settings;

pub use settings::{Derivatives, GradSettings, KEYS, MAX_MEMORY};

/// The optimizer's state.
#[derive(Debug, Clone)]
pub struct Grad {
    s: GradSettings,
    exact: bool,
    /// The current iterate, its cost and gradient.
    z: Vec<f64>,
    cost: f64,
    err: f64,
    grad: Vec<f64>,
    /// The trial point and, when it was evaluated with its gradient, that gradient.
    trial: Vec<f64>,
    trial_grad: Vec<f64>,
    /// The best point evaluated this interval.
    best: Vec<f64>,
    best_cost: f64,
    best_err: f64,
    /// [`LANES`] difference points, for batched rollouts.
    lanes: Vec<f64>,
    range: Vec<f64>,
    horizon: usize,
    pinned: usize,
    history: [f64; MAX_MEMORY],
    /// The last step length accepted, the first guess of the next step without a
    /// spectral one (consecutive intervals' problems are alike).
    carried: Option<f64>,
}

/// Why a gradient could not be had.
enum Cut {
    /// The limits ran out.
    Limits,
    /// No descent is left from this point (stationary on the feasible set, or its cost
    /// is not finite).
    Stuck,
    /// Every backtrack of the step was rejected: it was too long.
    Rejected,
}

impl Grad {
    /// An optimizer for `problem`.
    pub fn new(problem: &Problem, settings: GradSettings) -> Self {
        let g = problem.genes();
        let h = problem.horizon();
        let mut range = vec![0.0; g];
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in 0..h {
                range[b * h + j] = blk.du_max - blk.du_min;
            }
        }
        Grad {
            exact: problem.has_exact_gradient() && settings.derivatives == Derivatives::Auto,
            s: settings,
            z: vec![0.0; g],
            cost: f64::INFINITY,
            err: 0.0,
            grad: vec![0.0; g],
            trial: vec![0.0; g],
            trial_grad: vec![0.0; g],
            best: vec![0.0; g],
            best_cost: f64::INFINITY,
            best_err: 0.0,
            lanes: vec![0.0; LANES * g],
            range,
            horizon: h,
            pinned: 0,
            history: [f64::NEG_INFINITY; MAX_MEMORY],
            carried: None,
        }
    }

    /// Whether the derivatives are exact (reverse mode) rather than differenced.
    pub fn exact(&self) -> bool {
        self.exact
    }

    /// The best solution's increments.
    pub fn solution(&self) -> &[f64] {
        &self.best
    }

    /// Starts the next `solve` from `du` (projected onto the bounds) instead of the
    /// current solution: the memetic optimizer hands over the EA's candidates this way.
    pub(crate) fn set_solution(&mut self, problem: &Problem, start: &Start, du: &[f64]) {
        self.z.copy_from_slice(du);
        problem.project(&mut self.z, &start.u_prev, self.pinned);
        self.best.copy_from_slice(&self.z);
        self.cost = f64::INFINITY;
        self.best_cost = f64::INFINITY;
    }

    /// J and Ē* of the best solution, after a `solve`.
    pub(crate) fn evaluation(&self) -> (f64, f64) {
        (self.best_cost, self.best_err)
    }

    fn note_best(&mut self) {
        if self.cost < self.best_cost {
            self.best.copy_from_slice(&self.z);
            (self.best_cost, self.best_err) = (self.cost, self.err);
        }
    }

    /// The cost, Ē* and gradient at `self.z`, `rollouts` counting what it spent.
    fn gradient_at_z(
        &mut self,
        problem: &mut Problem,
        start: &Start,
        limits: &Limits,
        base: Option<Evaluation>,
        rollouts: &mut u32,
    ) -> Result<(), Cut> {
        if self.exact {
            let shape = (self.s.smoothing, self.horizon, self.pinned);
            let ev = exact_gradient(
                problem,
                start,
                limits,
                &self.z,
                &mut self.grad,
                shape,
                rollouts,
            )?;
            (self.cost, self.err) = (ev.cost, ev.mean_abs_error);
        } else {
            let ev = match base {
                Some(ev) => ev,
                None => {
                    if limits.spent(*rollouts) {
                        return Err(Cut::Limits);
                    }
                    *rollouts += 1;
                    problem.rollout_increments_one(&self.z, start)
                }
            };
            (self.cost, self.err) = (ev.cost, ev.mean_abs_error);
            if self.cost.is_finite() {
                self.differences(problem, start, limits, rollouts)?;
            }
        }
        if self.cost.is_finite() {
            Ok(())
        } else {
            Err(Cut::Stuck)
        }
    }

    /// Forward differences around `self.z` (cost known), up to [`LANES`] at a time.
    fn differences(
        &mut self,
        problem: &mut Problem,
        start: &Start,
        limits: &Limits,
        rollouts: &mut u32,
    ) -> Result<(), Cut> {
        let (g, h) = (self.z.len(), self.horizon);
        let mut evs = [Evaluation {
            cost: 0.0,
            mean_abs_error: 0.0,
        }; LANES];
        let batched = problem.batched();
        let mut v = 0;
        while v < g {
            if limits.spent(*rollouts) {
                return Err(Cut::Limits);
            }
            let room = if batched {
                limits
                    .max_rollouts
                    .map_or(LANES, |m| m.saturating_sub(*rollouts) as usize)
                    .clamp(1, LANES)
            } else {
                1
            };
            let (mut vars, mut deltas, mut k) = ([0usize; LANES], [0.0; LANES], 0);
            while v < g && k < room {
                self.grad[v] = 0.0;
                if v % h >= self.pinned {
                    let row = &mut self.lanes[k * g..(k + 1) * g];
                    deltas[k] = fd_point(
                        &self.s,
                        &self.z,
                        &self.range,
                        problem,
                        start,
                        self.pinned,
                        v,
                        row,
                    );
                    vars[k] = v;
                    k += 1;
                }
                v += 1;
            }
            if k == 0 {
                continue;
            }
            if batched {
                problem.rollout_increments_batch(&self.lanes[..k * g], k, start, &mut evs);
            } else {
                evs[0] = problem.rollout_increments(&self.lanes[..g], start, None);
            }
            *rollouts += k as u32;
            for i in 0..k {
                if deltas[i] != 0.0 && evs[i].cost.is_finite() {
                    self.grad[vars[i]] = (evs[i].cost - self.cost) / deltas[i];
                }
            }
        }
        Ok(())
    }

    /// The step length λ along −diag(range)·∇J: Barzilai–Borwein's s·diag(range)⁻¹·s / s·y
    /// after an accepted step (`prev` holds them); otherwise `fallback` (the last step
    /// taken, carried over intervals) or, at the very first, the length that moves the
    /// variable of the steepest slope by `initial_step` of its range. Never more than
    /// moves any variable by its whole range.
    fn step_length(&self, prev: Option<(f64, f64)>, fallback: Option<f64>) -> f64 {
        let steepest = self.grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        let most = 1.0 / steepest;
        let l = match (prev, fallback) {
            (Some((ss, sy)), _) if sy > 0.0 => ss / sy,
            (_, Some(l)) => l,
            _ => self.s.initial_step / steepest,
        };
        l.min(most)
    }

    /// The cost at `self.trial`, with its gradient into `trial_grad` if `with_gradient`,
    /// when the limits leave room for the charge.
    fn evaluate_trial(
        &mut self,
        problem: &mut Problem,
        start: &Start,
        limits: &Limits,
        with_gradient: bool,
        rollouts: &mut u32,
    ) -> Result<Evaluation, Cut> {
        if with_gradient {
            let shape = (self.s.smoothing, self.horizon, self.pinned);
            return exact_gradient(
                problem,
                start,
                limits,
                &self.trial,
                &mut self.trial_grad,
                shape,
                rollouts,
            );
        }
        if limits.spent(*rollouts) {
            return Err(Cut::Limits);
        }
        *rollouts += 1;
        Ok(problem.rollout_increments_one(&self.trial, start))
    }

    /// One step from `self.z` (cost and gradient known): the projected spectral step,
    /// backtracked until it is accepted against the worst of the last `memory` costs.
    /// Returns s·s, s·y and the length of the accepted step, or why none was.
    fn step(
        &mut self,
        problem: &mut Problem,
        start: &Start,
        limits: &Limits,
        lambda: f64,
        cycle: usize,
        rollouts: &mut u32,
    ) -> Result<(f64, f64, f64), Cut> {
        let g = self.z.len();
        for v in 0..g {
            let r = self.range[v];
            self.trial[v] = self.z[v] - lambda * r * self.grad[v];
        }
        problem.project(&mut self.trial, &start.u_prev, self.pinned);
        // The projected direction d = P(z − λ·diag(range)·∇J) − z, kept in `lanes`' first
        // row.
        let (d, _) = self.lanes.split_at_mut(g);
        let mut slope = 0.0;
        for v in 0..g {
            d[v] = self.trial[v] - self.z[v];
            slope += self.grad[v] * d[v];
        }
        if slope >= 0.0 {
            return Err(Cut::Stuck);
        }
        let memory = (self.s.memory as usize).min(cycle + 1);
        let reference = self.history[..memory]
            .iter()
            .fold(f64::NEG_INFINITY, |m, &c| m.max(c));
        let mut t = 1.0;
        for backtrack in 0..=self.s.max_backtracks {
            if backtrack > 0 {
                for v in 0..g {
                    self.trial[v] = self.z[v] + t * self.lanes[v];
                }
                problem.project(&mut self.trial, &start.u_prev, self.pinned);
            }
            // The first trial is usually taken: evaluate it with its gradient at once.
            let with_gradient = backtrack == 0 && self.exact;
            let ev = self.evaluate_trial(problem, start, limits, with_gradient, rollouts)?;
            if ev.cost <= reference + self.s.armijo * t * slope {
                let (mut ss, mut sy) = (0.0, 0.0);
                // s·y needs the new gradient: taken here unless the trial brought it.
                std::mem::swap(&mut self.z, &mut self.trial);
                if with_gradient {
                    std::mem::swap(&mut self.grad, &mut self.trial_grad);
                    (self.cost, self.err) = (ev.cost, ev.mean_abs_error);
                } else {
                    self.trial_grad.copy_from_slice(&self.grad);
                    if let Err(e) = self.gradient_at_z(problem, start, limits, Some(ev), rollouts) {
                        // The point is still the better one: keep it as a candidate.
                        (self.cost, self.err) = (ev.cost, ev.mean_abs_error);
                        self.note_best();
                        return Err(e);
                    }
                }
                for v in 0..g {
                    let s = self.z[v] - self.trial[v];
                    ss += s * s / self.range[v];
                    sy += s * (self.grad[v] - self.trial_grad[v]);
                }
                self.note_best();
                return Ok((ss, sy, t * lambda));
            }
            t *= self.s.shrink;
        }
        Err(Cut::Rejected)
    }
}

/// The exact (smoothed) gradient at `point` into `grad`, if the limits leave room for
/// its charge; `shape` is the smoothing, the horizon and the pinned samples, whose
/// derivatives are zeroed.
fn exact_gradient(
    problem: &mut Problem,
    start: &Start,
    limits: &Limits,
    point: &[f64],
    grad: &mut [f64],
    (smoothing, horizon, pinned): (f64, usize, usize),
    rollouts: &mut u32,
) -> Result<Evaluation, Cut> {
    let over = limits
        .max_rollouts
        .is_some_and(|m| *rollouts + GRADIENT_ROLLOUTS > m);
    if over || limits.expired() {
        return Err(Cut::Limits);
    }
    let ev = problem
        .gradient_smoothed(point, start, grad, smoothing)
        .expect("an exact gradient was promised by the problem");
    *rollouts += GRADIENT_ROLLOUTS;
    mask_pinned(grad, horizon, pinned);
    Ok(ev)
}

/// Zeroes the derivatives of the committed (pinned) samples: they are not searched.
fn mask_pinned(grad: &mut [f64], horizon: usize, pinned: usize) {
    for blk in grad.chunks_exact_mut(horizon) {
        blk[..pinned].iter_mut().for_each(|g| *g = 0.0);
    }
}

/// The forward-difference point of variable `v` into `row`: z with z_v stepped and the
/// whole sequence projected; backwards where the bound cut the step. Returns the step
/// actually taken.
#[allow(clippy::too_many_arguments)]
#[inline]
fn fd_point(
    s: &GradSettings,
    z: &[f64],
    range: &[f64],
    problem: &Problem,
    start: &Start,
    pinned: usize,
    v: usize,
    row: &mut [f64],
) -> f64 {
    let step = s.fd_step * range[v];
    row.copy_from_slice(z);
    row[v] += step;
    problem.project(row, &start.u_prev, pinned);
    let actual = row[v] - z[v];
    if actual.abs() > 0.5 * step {
        return actual;
    }
    // At the upper bound: difference backwards instead.
    row[v] = z[v] - step;
    problem.project(row, &start.u_prev, pinned);
    row[v] - z[v]
}

impl Optimizer for Grad {
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize) {
        let h = self.horizon;
        let k = shift.min(h);
        self.z.copy_from_slice(&self.best);
        for b in 0..problem.inputs() {
            let blk = &mut self.z[b * h..(b + 1) * h];
            blk.copy_within(k.., 0);
            for v in &mut blk[h - k..] {
                *v = 0.0;
            }
        }
        self.pinned = pinned.min(h);
        problem.project(&mut self.z, &start.u_prev, self.pinned);
        self.best.copy_from_slice(&self.z);
        self.cost = f64::INFINITY;
        self.best_cost = f64::INFINITY;
    }

    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        let (h, p) = (self.horizon, self.pinned);
        for b in 0..problem.inputs() {
            for j in 0..p {
                self.z[b * h + j] = committed_du[b * p + j];
            }
        }
        problem.project(&mut self.z, &start.u_prev, p);
        self.best.copy_from_slice(&self.z);
    }

    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        let mut rollouts = 0u32;
        let mut cycles = 0u32;
        // At least the starting point's cost, so that a best sequence is known; a budget
        // too small for one exact gradient buys that cost alone.
        let small = limits.max_rollouts.is_some_and(|m| m < GRADIENT_ROLLOUTS);
        let first = if small {
            rollouts += 1;
            let ev = problem.rollout_increments_one(&self.z, start);
            (self.cost, self.err) = (ev.cost, ev.mean_abs_error);
            Err(Cut::Limits)
        } else if self.exact {
            self.gradient_at_z(problem, start, &Limits::default(), None, &mut rollouts)
        } else {
            rollouts += 1;
            let ev = problem.rollout_increments_one(&self.z, start);
            self.gradient_at_z(problem, start, limits, Some(ev), &mut rollouts)
        };
        (self.best_cost, self.best_err) = (f64::INFINITY, 0.0);
        self.note_best();
        let mut cut = matches!(first, Err(Cut::Limits));
        if first.is_ok() {
            self.history[0] = self.cost;
            let mut prev = None;
            // Each interval opens with the long first step: on these kinked, nonconvex
            // costs a long step that is accepted often lands in a better basin.
            self.carried = None;
            while limits.more_generations(cycles) {
                let lambda = self.step_length(prev, self.carried);
                if !(lambda.is_finite() && lambda > 0.0) {
                    break;
                }
                match self.step(
                    problem,
                    start,
                    limits,
                    lambda,
                    cycles as usize,
                    &mut rollouts,
                ) {
                    Ok((ss, sy, taken)) => {
                        prev = Some((ss, sy));
                        self.carried = Some(taken);
                    }
                    Err(Cut::Limits) => {
                        cut = true;
                        break;
                    }
                    Err(Cut::Rejected) => {
                        // Shorter than the shortest backtrack, from the same point.
                        let shortest = self.s.shrink.powi(self.s.max_backtracks as i32 + 1);
                        prev = None;
                        self.carried = Some(lambda * shortest);
                        if lambda * shortest < f64::EPSILON * self.step_length(None, None) {
                            break;
                        }
                    }
                    Err(Cut::Stuck) => break,
                }
                cycles += 1;
                self.history[cycles as usize % self.s.memory as usize] = self.cost;
            }
        }
        // The next interval inherits the best point, not the last iterate.
        self.z.copy_from_slice(&self.best);
        Status {
            generations: cycles,
            rollouts,
            best_cost: self.best_cost,
            mean_abs_error: self.best_err,
            alpha: 1.0,
            deadline_hit: cut,
        }
    }

    fn best_increments(&self, _problem: &Problem, out: &mut [f64]) {
        out.copy_from_slice(&self.best);
    }
}
