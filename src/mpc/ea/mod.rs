//! The chapter's genetic algorithm (sections 5.1, 6.1, 12.1 and the normative operators of
//! experiments.md): integer genes 0..=L, steady-state elitism (best S kept), rank
//! selection of two parents from the best D, uniform crossover, mutation by a uniform
//! integer in ±α(k)·Δx with α(k) = 1 − exp(−Ē*²/σ), the thresholds of eq. 13-14, and
//! receding-horizon heredity (best S' shifted by H genes, tail L0, the rest random).
//!
//! Invariant: after [`Ea::new`] nothing allocates — population, children, costs and the
//! ordering scratch are sized once for the problem (OpEn's cache pattern). With the same
//! seed and the same generation limit, a run is bit-for-bit repeatable.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use evompc_model::lanes::LANES;

use super::problem::{Cost, Evaluation, Problem, Start};
use super::search::{Limits, Migrant, Optimizer, Status};

mod heredity;
mod operators;
mod settings;
#[cfg(test)]
mod tests;

use operators::{batch_size, evaluate};
pub use settings::{Adaptation, EaSettings, RandomRegion, KEYS};

/// The EA and its cache.
#[derive(Debug, Clone)]
pub struct Ea {
    s: EaSettings,
    rng: Pcg64Mcg,
    genes: usize,
    horizon: usize,
    blocks: usize,
    levels: Vec<i32>,
    zero: Vec<i32>,
    /// N chromosomes, row-major, kept sorted by cost after every evaluation round.
    pop: Vec<i32>,
    cost: Vec<f64>,
    err: Vec<f64>,
    children: Vec<i32>,
    child_cost: Vec<f64>,
    child_err: Vec<f64>,
    scratch: Vec<i32>,
    scratch_cost: Vec<f64>,
    scratch_err: Vec<f64>,
    order: Vec<usize>,
    /// Another island's best chromosome, kept as one more heir at the next interval.
    immigrant: Vec<i32>,
    has_immigrant: bool,
    /// Genes at the front of each block that are committed (pinned horizon).
    pinned: usize,
    alpha: f64,
    /// W of [`Adaptation::Cost`]: [`Problem::tracking_weight`].
    tracking_weight: f64,
    initialised: bool,
}

impl Ea {
    /// An EA for `problem`, seeded.
    pub fn new(problem: &Problem, settings: EaSettings, seed: u64) -> Result<Self, String> {
        settings.check()?;
        let g = problem.genes();
        let n = settings.population;
        let kids = n - settings.elite;
        Ok(Ea {
            s: settings,
            rng: Pcg64Mcg::seed_from_u64(seed),
            genes: g,
            horizon: problem.horizon(),
            blocks: problem.inputs(),
            levels: problem.blocks().iter().map(|b| b.levels as i32).collect(),
            zero: problem.blocks().iter().map(|b| b.zero_gene()).collect(),
            pop: vec![0; n * g],
            cost: vec![f64::INFINITY; n],
            err: vec![0.0; n],
            children: vec![0; kids * g],
            child_cost: vec![f64::INFINITY; kids],
            child_err: vec![0.0; kids],
            scratch: vec![0; n * g],
            scratch_cost: vec![0.0; n],
            scratch_err: vec![0.0; n],
            order: (0..n).collect(),
            immigrant: vec![0; g],
            has_immigrant: false,
            pinned: 0,
            alpha: 1.0,
            tracking_weight: problem.tracking_weight(),
            initialised: false,
        })
    }

    /// The settings.
    pub fn settings(&self) -> &EaSettings {
        &self.s
    }

    /// The current mutation scale α.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// The best chromosome so far.
    pub fn best(&self) -> &[i32] {
        &self.pop[..self.genes]
    }

    /// The population, best first (row-major, `genes()` per chromosome).
    pub fn population(&self) -> &[i32] {
        &self.pop
    }

    /// Costs of the population, best first.
    pub fn costs(&self) -> &[f64] {
        &self.cost
    }

    /// The increments chromosome `row` of the population (best first) decodes to.
    pub fn increments_of(&self, problem: &Problem, row: usize, out: &mut [f64]) {
        let (g, h) = (self.genes, self.horizon);
        let genes = &self.pop[row * g..(row + 1) * g];
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in 0..h {
                out[b * h + j] = blk.decode(genes[b * h + j]);
            }
        }
    }

    /// Genes per chromosome.
    pub fn genes(&self) -> usize {
        self.genes
    }

    /// The children of the last breeding round.
    pub fn children(&self) -> &[i32] {
        &self.children
    }

    /// Runs one interval's search: evaluates the inherited population, then generations
    /// until `limits` say stop. The clock is checked before every rollout, so a deadline
    /// is overrun by at most one rollout; at least one rollout always runs so that a best
    /// sequence with a known cost exists.
    pub fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        let (g, n) = (self.genes, self.s.population);
        let mut rollouts = 0u32;
        let mut cut = false;
        let batched = problem.batched();
        let mut c = 0;
        while c < n {
            if rollouts > 0 && limits.spent(rollouts) {
                cut = true;
                break;
            }
            let k = batch_size(batched, n - c, limits, rollouts);
            let rows = &self.pop[c * g..(c + k) * g];
            evaluate(
                problem,
                rows,
                k,
                start,
                &mut self.cost[c..],
                &mut self.err[c..],
            );
            rollouts += k as u32;
            c += k;
        }
        self.sort_population();
        self.update_alpha();
        let mut generations = 0u32;
        // A spent budget ends the search before breeding, so that a budget of exactly
        // N + K·(N − S) rollouts draws the same random numbers as K generations.
        while !cut && limits.more_generations(generations) && !limits.spent(rollouts) {
            self.breed(problem, start);
            let kids = n - self.s.elite;
            let mut done = 0;
            while done < kids {
                if limits.spent(rollouts) {
                    cut = true;
                    break;
                }
                let k = batch_size(batched, kids - done, limits, rollouts);
                let rows = &self.children[done * g..(done + k) * g];
                let (cost, err) = (&mut self.child_cost[done..], &mut self.child_err[done..]);
                evaluate(problem, rows, k, start, cost, err);
                rollouts += k as u32;
                done += k;
            }
            self.merge(done);
            self.update_alpha();
            if !cut {
                generations += 1;
            }
        }
        Status {
            generations,
            rollouts,
            best_cost: self.cost[0],
            mean_abs_error: self.err[0],
            alpha: self.alpha,
            deadline_hit: cut,
        }
    }
}

impl Optimizer for Ea {
    fn retune(&mut self, cost: &Cost, sigma: Option<f64>) {
        // A retuned tracking weight moves W.
        self.tracking_weight = cost.tracking_weight(self.horizon);
        // α(k) follows the new σ from the next generation on (eq. 14).
        self.s.sigma = sigma;
    }
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize) {
        Ea::start_interval(self, problem, start, shift, pinned);
    }
    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        Ea::pin(self, problem, start, committed_du);
    }
    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        Ea::solve(self, problem, start, limits)
    }
    fn best_increments(&self, problem: &Problem, out: &mut [f64]) {
        self.increments_of(problem, 0, out);
    }
    fn emigrate(&self, _problem: &Problem, m: &mut Migrant) {
        m.genes.copy_from_slice(self.best());
    }
    fn immigrate(&mut self, m: &Migrant) {
        Ea::immigrate(self, &m.genes);
    }
    fn as_any(&self) -> Option<&dyn std::any::Any> {
        Some(self)
    }
}
