//! The memetic optimizer (`optimizer = "memetic"`): the EA's global search, then the
//! gradient optimizer's projected spectral descent started from several points — the
//! gradient's own heir (its last refined plan, shifted) and the EA's best few distinct
//! candidates; the best refined sequence goes back into the population, so the EA's
//! heredity carries it on as well as the gradient's.
//!
//! Invariant: both halves are allocated in [`Memetic::new`], and a search spends what
//! the limits allow in two shares. On the virtual clock: K generations, then
//! `refine_steps` gradient steps from each starting point. Under a deadline: the EA gets
//! the first 1 − `refine_share` of the time left, the refinement the rest, shared evenly
//! among the starting points still to go. Under a rollout budget: the same split in
//! rollouts.

use std::time::Instant;

use super::ea::{Ea, EaSettings};
use super::grad::{Grad, GradSettings};
use super::problem::{Cost, Problem, Start};
use super::search::{Limits, Optimizer, Status};

/// Most EA candidates one search refines.
pub const MAX_REFINED: u32 = 8;

/// How the search is shared between the EA and the refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemeticSettings {
    /// The EA's settings.
    pub ea: EaSettings,
    /// The refinement's settings.
    pub grad: GradSettings,
    /// Gradient steps from each starting point after the K generations, on the virtual
    /// clock.
    pub refine_steps: u32,
    /// Share of a deadline's time, or of a rollout budget, given to the refinement.
    pub refine_share: f64,
    /// Distinct EA candidates refined, best first (1..=[`MAX_REFINED`]), besides the
    /// gradient's own heir.
    pub refine_best: u32,
}

impl MemeticSettings {
    /// The given halves with the default split: 2 steps from each of the heir and the
    /// EA's best 2, a quarter of the time.
    pub fn new(ea: EaSettings, grad: GradSettings) -> Self {
        MemeticSettings {
            ea,
            grad,
            refine_steps: 2,
            refine_share: 0.25,
            refine_best: 2,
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
    /// A starting point's increments.
    candidate: Vec<f64>,
}

impl Memetic {
    /// A memetic optimizer for `problem`, seeded.
    pub fn new(problem: &Problem, settings: MemeticSettings, seed: u64) -> Result<Self, String> {
        if settings.refine_best == 0 || settings.refine_best > MAX_REFINED {
            return Err(format!("refine_best must be 1..={MAX_REFINED}"));
        }
        settings.grad.check()?;
        Ok(Memetic {
            ea: Ea::new(problem, settings.ea, seed)?,
            grad: Grad::new(problem, settings.grad),
            best: vec![0.0; problem.genes()],
            candidate: vec![0.0; problem.genes()],
            s: settings,
        })
    }

    /// The EA half (its best chromosome holds the refinement when that was better).
    pub fn ea(&self) -> &Ea {
        &self.ea
    }
    /// The EA half, for migration.
    pub fn ea_mut(&mut self) -> &mut Ea {
        &mut self.ea
    }

    /// Up to `refine_best` distinct rows of the EA's population, best first.
    fn starting_rows(&self) -> ([usize; MAX_REFINED as usize], usize) {
        let (pop, g) = (self.ea.population(), self.ea.genes());
        let costs = self.ea.costs();
        let mut rows = [0usize; MAX_REFINED as usize];
        let mut n = 0;
        for r in 0..costs.len() {
            if n == self.s.refine_best as usize || !costs[r].is_finite() {
                break;
            }
            let row = &pop[r * g..(r + 1) * g];
            if rows[..n].iter().all(|&q| &pop[q * g..(q + 1) * g] != row) {
                rows[n] = r;
                n += 1;
            }
        }
        (rows, n)
    }

    /// The refinement's limits for the `i`-th of `n` starting points, `spent` rollouts
    /// of `budget` gone.
    fn share(
        &self,
        limits: &Limits,
        budget: Option<u32>,
        spent: u32,
        i: usize,
        n: usize,
    ) -> Limits {
        let to_go = (n - i) as u32;
        let now = Instant::now();
        Limits {
            // Under a deadline the refinement runs until its share of it; on the
            // virtual clock, for its fixed number of steps.
            max_generations: match limits.deadline {
                Some(_) => None,
                None => Some(self.s.refine_steps),
            },
            max_rollouts: budget.map(|b| b.saturating_sub(spent) / to_go),
            deadline: limits
                .deadline
                .map(|d| now + d.saturating_duration_since(now) / to_go),
            cancel: limits.cancel.clone(),
            duty: limits.duty,
        }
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
        let budget = limits.max_rollouts.map(|b| b.saturating_sub(ea.rollouts));
        let mut out = Status {
            // The EA's share ends at its own cut-off by design; only the refinement
            // runs into the interval's real deadline.
            deadline_hit: false,
            ..ea
        };
        let (rows, n_rows) = self.starting_rows();
        let points = 1 + n_rows;
        let mut spent = 0u32;
        let mut refined = false;
        for i in 0..points {
            if budget.is_some_and(|b| spent >= b) || limits.expired() {
                out.deadline_hit = true;
                break;
            }
            if i > 0 {
                // The heir (i = 0) is where the gradient's own heredity left it.
                self.ea
                    .increments_of(problem, rows[i - 1], &mut self.candidate);
                self.grad.set_solution(problem, start, &self.candidate);
            }
            let g = self.grad.solve(
                problem,
                start,
                &self.share(limits, budget, spent, i, points),
            );
            spent += g.rollouts;
            out.generations += g.generations;
            out.rollouts += g.rollouts;
            out.deadline_hit |= g.deadline_hit && limits.expired();
            let (cost, err) = self.grad.evaluation();
            if cost < out.best_cost {
                self.best.copy_from_slice(self.grad.solution());
                (out.best_cost, out.mean_abs_error) = (cost, err);
                refined = true;
            }
        }
        // Both heredities carry the best: the gradient's next heir and the EA's best.
        self.grad.set_solution(problem, start, &self.best);
        if refined {
            self.ea.adopt(
                problem,
                start,
                &self.best,
                out.best_cost,
                out.mean_abs_error,
            );
        }
        out
    }

    fn best_increments(&self, _problem: &Problem, out: &mut [f64]) {
        out.copy_from_slice(&self.best);
    }
}
