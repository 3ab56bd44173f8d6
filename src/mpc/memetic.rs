//! The memetic optimizer (`optimizer = "memetic"`): the EA's global search, then the
//! gradient baseline's projected steepest descent started from the EA's best candidate;
//! the refined sequence goes back into the population, so heredity carries it on.
//!
//! Invariant: both halves are allocated in [`Memetic::new`], and a search spends what
//! the limits allow in two shares. On the virtual clock: K generations, then
//! `refine_steps` gradient steps. Under a deadline: the EA gets the first
//! 1 − `refine_share` of the time left, the refinement the rest. Under a rollout budget:
//! the same split in rollouts.

use std::time::Instant;

use super::ea::{Ea, EaSettings};
use super::grad::{Grad, GradSettings};
use super::problem::{Cost, Problem, Start};
use super::search::{Limits, Optimizer, Status};

/// How the search is shared between the EA and the refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemeticSettings {
    /// The EA's settings.
    pub ea: EaSettings,
    /// The refinement's settings.
    pub grad: GradSettings,
    /// Gradient steps after the K generations, on the virtual clock.
    pub refine_steps: u32,
    /// Share of a deadline's time, or of a rollout budget, given to the refinement.
    pub refine_share: f64,
}

impl MemeticSettings {
    /// The given halves with the default split: 2 steps, a quarter of the time.
    pub fn new(ea: EaSettings, grad: GradSettings) -> Self {
        MemeticSettings {
            ea,
            grad,
            refine_steps: 2,
            refine_share: 0.25,
        }
    }
}

/// The optimizer's state.
pub struct Memetic {
    s: MemeticSettings,
    ea: Ea,
    grad: Grad,
    /// The best increments of the last search.
    best: Vec<f64>,
}

impl Memetic {
    /// A memetic optimizer for `problem`, seeded.
    pub fn new(problem: &Problem, settings: MemeticSettings, seed: u64) -> Result<Self, String> {
        Ok(Memetic {
            ea: Ea::new(problem, settings.ea, seed)?,
            grad: Grad::new(problem, settings.grad),
            best: vec![0.0; problem.genes()],
            s: settings,
        })
    }
}

impl Memetic {
    /// The EA half (its best chromosome holds the refinement when that was better).
    pub fn ea(&self) -> &Ea {
        &self.ea
    }
    /// The EA half, for migration.
    pub fn ea_mut(&mut self) -> &mut Ea {
        &mut self.ea
    }
}

impl Optimizer for Memetic {
    fn retune(&mut self, cost: &Cost, sigma: Option<f64>) {
        self.ea.retune(cost, sigma);
    }
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize) {
        self.ea.start_interval(problem, start, shift, pinned);
        self.grad.start_interval(problem, start, shift, pinned);
    }

    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        self.ea.pin(problem, start, committed_du);
        self.grad.pin(problem, start, committed_du);
    }

    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        let share = self.s.refine_share;
        let now = Instant::now();
        let ea_limits = Limits {
            max_generations: limits.max_generations,
            max_rollouts: limits
                .max_rollouts
                .map(|b| ((1.0 - share) * f64::from(b)).ceil().max(1.0) as u32),
            deadline: limits
                .deadline
                .map(|d| now + d.saturating_duration_since(now).mul_f64(1.0 - share)),
            cancel: limits.cancel.clone(),
            duty: limits.duty,
        };
        let ea = self.ea.solve(problem, start, &ea_limits);
        self.ea.best_increments(problem, &mut self.best);
        let left = limits.max_rollouts.map(|b| b.saturating_sub(ea.rollouts));
        if left == Some(0) || limits.expired() {
            return ea;
        }
        self.grad.set_solution(problem, start, &self.best);
        let grad_limits = Limits {
            // Under a deadline the refinement runs until it; on the virtual clock, for
            // its fixed number of steps.
            max_generations: match limits.deadline {
                Some(_) => None,
                None => Some(self.s.refine_steps),
            },
            max_rollouts: left,
            deadline: limits.deadline,
            cancel: limits.cancel.clone(),
            duty: limits.duty,
        };
        let g = self.grad.solve(problem, start, &grad_limits);
        let (cost, err) = self.grad.evaluation();
        let refined = cost < ea.best_cost;
        if refined {
            self.best.copy_from_slice(self.grad.solution());
            self.ea.adopt(problem, start, &self.best, cost, err);
        }
        Status {
            generations: ea.generations + g.generations,
            rollouts: ea.rollouts + g.rollouts,
            best_cost: if refined { cost } else { ea.best_cost },
            mean_abs_error: if refined { err } else { ea.mean_abs_error },
            alpha: ea.alpha,
            // The EA's share ends at its own cut-off by design; only the refinement
            // runs into the interval's real deadline.
            deadline_hit: g.deadline_hit,
        }
    }

    fn best_increments(&self, _problem: &Problem, out: &mut [f64]) {
        out.copy_from_slice(&self.best);
    }
}
