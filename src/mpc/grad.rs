//! The gradient baseline of experiments.md: projected steepest descent on the same
//! problem, derivatives by forward differences (one perturbed rollout per decision
//! variable, the base rollout reused), a backtracking (Armijo) step, and the same warm
//! start as the EA (the previous solution shifted, tail held).
//!
//! Invariant: like the EA, all buffers are allocated in [`Grad::new`]; a "cycle" is one
//! gradient step, the unit the chapter's Tables 6 and 13 compare against EA generations.

use evompc_model::lanes::LANES;

use super::problem::{Evaluation, Problem, Start};
use super::search::{Limits, Optimizer, Status};

/// Step-size and difference settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradSettings {
    /// Forward-difference step, as a fraction of each block's increment range.
    pub fd_step: f64,
    /// First trial step, as a fraction of the increment range along the normalised
    /// (max-norm) descent direction.
    pub initial_step: f64,
    /// Step shrink factor per backtrack.
    pub shrink: f64,
    /// Backtracks per cycle.
    pub max_backtracks: u32,
    /// Armijo sufficient-decrease constant.
    pub armijo: f64,
}

impl Default for GradSettings {
    fn default() -> Self {
        GradSettings {
            fd_step: 1e-4,
            initial_step: 0.5,
            shrink: 0.5,
            max_backtracks: 8,
            armijo: 1e-4,
        }
    }
}

/// The baseline's state.
#[derive(Debug, Clone)]
pub struct Grad {
    s: GradSettings,
    z: Vec<f64>,
    trial: Vec<f64>,
    /// [`LANES`] difference points, for batched rollouts.
    lanes: Vec<f64>,
    grad: Vec<f64>,
    range: Vec<f64>,
    horizon: usize,
    pinned: usize,
    cost: f64,
    err: f64,
}

impl Grad {
    /// A baseline for `problem`.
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
            s: settings,
            z: vec![0.0; g],
            trial: vec![0.0; g],
            lanes: vec![0.0; LANES * g],
            grad: vec![0.0; g],
            range,
            horizon: h,
            pinned: 0,
            cost: f64::INFINITY,
            err: 0.0,
        }
    }

    /// The current solution's increments.
    pub fn solution(&self) -> &[f64] {
        &self.z
    }

    /// Starts the next `solve` from `du` (projected onto the bounds) instead of the
    /// warm start: the memetic optimizer hands over the EA's best this way.
    pub(crate) fn set_solution(&mut self, problem: &Problem, start: &Start, du: &[f64]) {
        self.z.copy_from_slice(du);
        problem.project(&mut self.z, &start.u_prev, self.pinned);
        self.cost = f64::INFINITY;
    }

    /// J and Ē* of the current solution, after a `solve`.
    pub(crate) fn evaluation(&self) -> (f64, f64) {
        (self.cost, self.err)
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
        for b in 0..problem.inputs() {
            let blk = &mut self.z[b * h..(b + 1) * h];
            blk.copy_within(k.., 0);
            for v in &mut blk[h - k..] {
                *v = 0.0;
            }
        }
        self.pinned = pinned.min(h);
        problem.project(&mut self.z, &start.u_prev, self.pinned);
        self.cost = f64::INFINITY;
    }

    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        let (h, p) = (self.horizon, self.pinned);
        for b in 0..problem.inputs() {
            for j in 0..p {
                self.z[b * h + j] = committed_du[b * p + j];
            }
        }
        problem.project(&mut self.z, &start.u_prev, p);
    }

    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        let h = self.horizon;
        let g = self.z.len();
        let ev = problem.rollout_increments_one(&self.z, start);
        let mut rollouts = 1u32;
        self.cost = ev.cost;
        self.err = ev.mean_abs_error;
        let mut cycles = 0u32;
        let mut cut = false;
        let mut evs = [Evaluation {
            cost: 0.0,
            mean_abs_error: 0.0,
        }; LANES];
        let batched = problem.batched();
        'cycles: while limits.more_generations(cycles) {
            // Forward differences, reusing the base rollout; up to LANES at a time.
            let mut v = 0;
            while v < g {
                if limits.spent(rollouts) {
                    cut = true;
                    break 'cycles;
                }
                let room = if batched {
                    limits
                        .max_rollouts
                        .map_or(LANES, |m| m.saturating_sub(rollouts) as usize)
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
                rollouts += k as u32;
                for i in 0..k {
                    if deltas[i] != 0.0 && evs[i].cost.is_finite() {
                        self.grad[vars[i]] = (evs[i].cost - self.cost) / deltas[i];
                    }
                }
            }
            let gmax = self.grad.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if gmax == 0.0 || !gmax.is_finite() {
                cycles += 1;
                continue;
            }
            let mut t = self.s.initial_step;
            for _ in 0..=self.s.max_backtracks {
                if limits.spent(rollouts) {
                    cut = true;
                    break 'cycles;
                }
                for v in 0..g {
                    self.trial[v] = self.z[v] - t * self.range[v] * self.grad[v] / gmax;
                }
                problem.project(&mut self.trial, &start.u_prev, self.pinned);
                let decrease: f64 = (0..g)
                    .map(|v| self.grad[v] * (self.trial[v] - self.z[v]))
                    .sum();
                let ev = problem.rollout_increments_one(&self.trial, start);
                rollouts += 1;
                if ev.cost <= self.cost + self.s.armijo * decrease {
                    self.z.copy_from_slice(&self.trial);
                    self.cost = ev.cost;
                    self.err = ev.mean_abs_error;
                    break;
                }
                t *= self.s.shrink;
            }
            cycles += 1;
        }
        Status {
            generations: cycles,
            rollouts,
            best_cost: self.cost,
            mean_abs_error: self.err,
            alpha: 1.0,
            deadline_hit: cut,
        }
    }

    fn best_increments(&self, _problem: &Problem, out: &mut [f64]) {
        out.copy_from_slice(&self.z);
    }
}
