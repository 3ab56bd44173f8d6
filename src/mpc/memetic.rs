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
use super::problem::{Cost, InputBlock, Problem, ProblemError, Start};
use super::registry::{Key, SettingError, Settings, Tables};
use super::search::{Limits, Migrant, Optimizer, Status};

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

/// `[mpc.memetic]`'s keys (the halves read `[mpc.ea]` and `[mpc.grad]`).
pub const KEYS: &[Key] = &[
    Key::integer("refine_steps", 0.0, 1e6),
    Key::number("refine_share", 0.0, 1.0),
    Key::integer("refine_best", 0.0, super::registry::MAX_POPULATION as f64),
];

impl MemeticSettings {
    /// `[mpc.memetic]`, `[mpc.ea]` and `[mpc.grad]` over the defaults.
    pub fn read(tables: &dyn Tables) -> Result<Self, SettingError> {
        let mut m = MemeticSettings::new(EaSettings::read(tables)?, GradSettings::read(tables)?);
        let t = tables.table("memetic");
        m.refine_steps = t
            .number("refine_steps")
            .map_or(m.refine_steps, |v| v as u32);
        m.refine_share = t.number("refine_share").unwrap_or(m.refine_share);
        m.refine_best = t.number("refine_best").map_or(m.refine_best, |v| v as u32);
        if m.refine_steps == 0 {
            return Err(t.error(
                "refine_steps",
                "must be at least 1: with none the memetic optimizer is the EA".into(),
            ));
        }
        if m.refine_best == 0 || m.refine_best > MAX_REFINED {
            return Err(t.error(
                "refine_best",
                format!("must be 1..={MAX_REFINED}: the EA candidates refined besides the gradient's heir"),
            ));
        }
        if !(m.refine_share > 0.0 && m.refine_share < 1.0) {
            return Err(t.error(
                "refine_share",
                "must be more than 0 and less than 1: the EA and the refinement both need a share"
                    .into(),
            ));
        }
        Ok(m)
    }
}

impl Settings for MemeticSettings {
    fn build(&self, problem: &Problem, seed: u64) -> Result<Box<dyn Optimizer>, ProblemError> {
        Ok(Box::new(
            Memetic::new(problem, *self, seed).map_err(ProblemError)?,
        ))
    }
    /// An upper bound: as if every generation were followed by the refinement's steps.
    fn rollouts_per_cycle(&self, genes: f64) -> f64 {
        self.ea.population as f64
            + f64::from(1 + self.refine_best)
                * f64::from(self.refine_steps)
                * self.grad.step_rollouts(genes)
    }
    fn memory(&self, genes: f64) -> (f64, &'static str) {
        let (ea, key) = self.ea.memory(genes);
        (ea + self.grad.memory(genes).0, key)
    }
    fn check_blocks(&self, blocks: &[InputBlock]) -> Result<(), (String, String)> {
        self.ea.check_levels(blocks)
    }
    fn sigma(&self) -> Option<f64> {
        self.ea.sigma
    }
    fn set_sigma(&mut self, sigma: Option<f64>) {
        self.ea.sigma = sigma;
    }
    fn boxed_clone(&self) -> Box<dyn Settings> {
        Box::new(*self)
    }
    fn as_any(&self) -> &dyn std::any::Any {
        self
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
    // Islands of the memetic optimizer migrate through its EA half.
    fn emigrate(&self, problem: &Problem, m: &mut Migrant) {
        Optimizer::emigrate(&self.ea, problem, m);
    }
    fn immigrate(&mut self, m: &Migrant) {
        self.ea.immigrate(&m.genes);
    }
}
