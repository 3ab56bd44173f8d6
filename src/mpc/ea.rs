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
use super::search::{Limits, Optimizer, Status};

/// Where the random chromosomes of each interval are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RandomRegion {
    /// Uniformly in L0 ± α·L0 (experiments.md: α scales the whole search region).
    Adaptive,
    /// Uniformly in 0..=L (leaves the late chattering the chapter's Fig. 5 removes).
    Full,
}

/// The EA's parameters (Tables 2, 8, 11).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EaSettings {
    /// Population size N.
    pub population: usize,
    /// Mating pool D: parents are drawn from the best D.
    pub mating_pool: usize,
    /// Elite S: the best S pass unchanged.
    pub elite: usize,
    /// Heirs S': the best S' are shifted into the next interval.
    pub heirs: usize,
    /// Per-gene mutation probability p_m.
    pub p_mutation: f64,
    /// Per-gene crossover (swap) probability p_c.
    pub p_crossover: f64,
    /// Largest mutation step Δx (genes).
    pub mutation_range: u32,
    /// σ of the adaptive range; `None` keeps α = 1.
    pub sigma: Option<f64>,
    /// Where random chromosomes come from.
    pub random_region: RandomRegion,
}

impl EaSettings {
    /// Table 2's settings (N = 20, D = 6, S = 2, S' = 4, p_m = 0.1, p_c = 0.8, Δx = 1000).
    pub fn chapter(sigma: Option<f64>) -> Self {
        EaSettings {
            population: 20,
            mating_pool: 6,
            elite: 2,
            heirs: 4,
            p_mutation: 0.1,
            p_crossover: 0.8,
            mutation_range: 1000,
            sigma,
            random_region: RandomRegion::Adaptive,
        }
    }

    /// Checks the settings are consistent (S < N, 1 ≤ D ≤ N, S' ≤ N, probabilities).
    pub fn check(&self) -> Result<(), String> {
        self.check_field().map_err(|(_, msg)| msg)
    }

    /// [`EaSettings::check`], naming the `[mpc.ea]` key at fault.
    pub fn check_field(&self) -> Result<(), (&'static str, String)> {
        let n = self.population;
        if n < 2 {
            return Err(("population", "population must be at least 2".into()));
        }
        if self.elite >= n {
            return Err((
                "elite",
                format!("elite S = {} must be below N = {n}", self.elite),
            ));
        }
        if self.mating_pool == 0 || self.mating_pool > n {
            return Err((
                "mating_pool",
                format!("mating pool D = {} must be in 1..=N", self.mating_pool),
            ));
        }
        if self.heirs > n {
            return Err((
                "heirs",
                format!("heirs S' = {} must be at most N = {n}", self.heirs),
            ));
        }
        for (key, p) in [
            ("p_mutation", self.p_mutation),
            ("p_crossover", self.p_crossover),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err((key, "probabilities must be in [0, 1]".into()));
            }
        }
        if let Some(s) = self.sigma {
            if s.is_nan() || s <= 0.0 {
                return Err(("sigma", "sigma must be > 0".into()));
            }
        }
        Ok(())
    }
}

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

    fn random_gene(&mut self, block: usize) -> i32 {
        let l = self.levels[block];
        let l0 = self.zero[block];
        match self.s.random_region {
            RandomRegion::Full => self.rng.random_range(0..=l),
            RandomRegion::Adaptive => {
                // α = 1 before the first interval has been solved.
                let a = if self.initialised { self.alpha } else { 1.0 };
                let half = (a * f64::from(l0.min(l - l0))).round() as i32;
                self.rng.random_range(l0 - half..=l0 + half)
            }
        }
    }

    /// Prepares the population of a new computation interval: the best S' of the last
    /// interval shifted left by `shift` genes per block (tail L0, "control held"), the
    /// rest random; the first `pinned` genes of every block copied from the best heir
    /// (the committed values) so they are never searched.
    pub fn start_interval(
        &mut self,
        problem: &Problem,
        start: &Start,
        shift: usize,
        pinned: usize,
    ) {
        let (g, n, h) = (self.genes, self.s.population, self.horizon);
        self.pinned = pinned.min(h);
        let mut heirs = if self.initialised {
            self.s.heirs.min(n)
        } else {
            0
        };
        if std::mem::take(&mut self.has_immigrant) && self.initialised {
            // After this island's own heirs, so that its best stays first and an
            // island model of one is the plain EA, bit for bit.
            let slot = heirs.min(n - 1);
            self.pop[slot * g..(slot + 1) * g].copy_from_slice(&self.immigrant);
            heirs = slot + 1;
        }
        for c in 0..heirs {
            let row = &mut self.pop[c * g..(c + 1) * g];
            for b in 0..self.blocks {
                let blk = &mut row[b * h..(b + 1) * h];
                let k = shift.min(h);
                blk.copy_within(k.., 0);
                for v in &mut blk[h - k..] {
                    *v = self.zero[b];
                }
            }
        }
        for c in heirs..n {
            for b in 0..self.blocks {
                for j in 0..h {
                    let v = if j < self.pinned {
                        if heirs > 0 {
                            self.pop[b * h + j]
                        } else {
                            self.zero[b]
                        }
                    } else {
                        self.random_gene(b)
                    };
                    self.pop[c * g + b * h + j] = v;
                }
            }
        }
        if heirs == 0 {
            // The first interval commits "hold": its pinned genes decode to Δu = 0.
            for c in 0..n {
                for b in 0..self.blocks {
                    for j in 0..self.pinned {
                        self.pop[c * g + b * h + j] = self.zero[b];
                    }
                }
            }
        }
        for c in 0..n {
            problem.repair(
                &mut self.pop[c * g..(c + 1) * g],
                &start.u_prev,
                self.pinned,
            );
            self.cost[c] = f64::INFINITY;
        }
        self.initialised = true;
    }

    /// Receives another island's best chromosome (the island model's migration): at the
    /// next [`Ea::start_interval`] it is shifted like this island's heirs and kept as
    /// one more of them, replacing the worst heir when every place is one.
    pub fn immigrate(&mut self, genes: &[i32]) {
        self.immigrant.copy_from_slice(genes);
        self.has_immigrant = true;
    }

    /// Encodes the committed increments into the pinned genes of every chromosome, then
    /// re-applies the thresholds: every heir was shifted from its own sequence, so its
    /// free genes must be repaired against the commitment, not against its old first genes.
    pub fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        let (g, h, p) = (self.genes, self.horizon, self.pinned);
        if p == 0 {
            return;
        }
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in 0..p {
                let du = committed_du[b * p + j];
                let gene = ((du - blk.du_min) / blk.resolution()).round();
                let gene = gene.clamp(0.0, f64::from(blk.levels)) as i32;
                for c in 0..self.s.population {
                    self.pop[c * g + b * h + j] = gene;
                }
            }
        }
        for c in 0..self.s.population {
            problem.repair(&mut self.pop[c * g..(c + 1) * g], &start.u_prev, p);
        }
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

    /// Makes the increments `du` (a refined solution found elsewhere, with its cost
    /// and Ē*) the best chromosome, quantised to the genes' grid and repaired, so that
    /// heredity carries it into the next interval. The pinned genes stay as they are.
    pub(crate) fn adopt(
        &mut self,
        problem: &Problem,
        start: &Start,
        du: &[f64],
        cost: f64,
        err: f64,
    ) {
        let h = self.horizon;
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in self.pinned.min(h)..h {
                let x = ((du[b * h + j] - blk.du_min) / blk.resolution()).round();
                self.pop[b * h + j] = x.clamp(0.0, f64::from(blk.levels)) as i32;
            }
        }
        problem.repair(&mut self.pop[..self.genes], &start.u_prev, self.pinned);
        self.cost[0] = cost;
        self.err[0] = err;
    }

    /// α(k) = 1 − exp(−Ē*²/σ) of the current best (eq. 17).
    fn update_alpha(&mut self) {
        self.alpha = match self.s.sigma {
            None => 1.0,
            Some(sigma) => {
                let e = self.err[0];
                if self.cost[0].is_finite() {
                    1.0 - (-(e * e) / sigma).exp()
                } else {
                    1.0
                }
            }
        };
    }

    /// One round of selection, crossover and mutation into `children`.
    pub(crate) fn breed(&mut self, problem: &Problem, start: &Start) {
        let g = self.genes;
        let kids = self.s.population - self.s.elite;
        let d = self.s.mating_pool.min(self.s.population);
        let step = (self.alpha * f64::from(self.s.mutation_range)).round() as i32;
        let h = self.horizon;
        let mut c = 0;
        while c < kids {
            let p1 = self.rng.random_range(0..d);
            let p2 = if d > 1 {
                // Two distinct parents: a parent mated with itself only mutates.
                let q = self.rng.random_range(0..d - 1);
                if q >= p1 {
                    q + 1
                } else {
                    q
                }
            } else {
                p1
            };
            let pair = (kids - c).min(2);
            self.children[c * g..(c + 1) * g].copy_from_slice(&self.pop[p1 * g..(p1 + 1) * g]);
            if pair == 2 {
                self.children[(c + 1) * g..(c + 2) * g]
                    .copy_from_slice(&self.pop[p2 * g..(p2 + 1) * g]);
            }
            for k in 0..g {
                if k % h < self.pinned {
                    continue;
                }
                if self.rng.random_bool(self.s.p_crossover) {
                    if pair == 2 {
                        self.children.swap(c * g + k, (c + 1) * g + k);
                    } else {
                        self.children[c * g + k] = self.pop[p2 * g + k];
                    }
                }
            }
            for child in c..c + pair {
                for k in 0..g {
                    if k % h < self.pinned {
                        continue;
                    }
                    if self.rng.random_bool(self.s.p_mutation) && step > 0 {
                        self.children[child * g + k] += self.rng.random_range(-step..=step);
                    }
                }
                problem.repair(
                    &mut self.children[child * g..(child + 1) * g],
                    &start.u_prev,
                    self.pinned,
                );
            }
            c += pair;
        }
    }

    /// Elite S + the `done` evaluated children, re-ranked.
    fn merge(&mut self, done: usize) {
        let (g, n) = (self.genes, self.s.population);
        // Children take the last places so that, when a deadline cut the round short, the
        // best of the previous non-elite ranks survive in the places they did not fill.
        for c in 0..done {
            let dst = n - done + c;
            self.pop[dst * g..(dst + 1) * g].copy_from_slice(&self.children[c * g..(c + 1) * g]);
            self.cost[dst] = self.child_cost[c];
            self.err[dst] = self.child_err[c];
        }
        self.sort_population();
    }

    /// Sorts the population by cost, ties by position, in place through the scratch
    /// buffers (`sort_unstable_by` does not allocate; the tie-break keeps it deterministic).
    fn sort_population(&mut self) {
        let g = self.genes;
        for (i, o) in self.order.iter_mut().enumerate() {
            *o = i;
        }
        let cost = &self.cost;
        self.order
            .sort_unstable_by(|&a, &b| cost[a].total_cmp(&cost[b]).then(a.cmp(&b)));
        for (dst, &src) in self.order.iter().enumerate() {
            self.scratch[dst * g..(dst + 1) * g].copy_from_slice(&self.pop[src * g..(src + 1) * g]);
            self.scratch_cost[dst] = self.cost[src];
            self.scratch_err[dst] = self.err[src];
        }
        std::mem::swap(&mut self.pop, &mut self.scratch);
        std::mem::swap(&mut self.cost, &mut self.scratch_cost);
        std::mem::swap(&mut self.err, &mut self.scratch_err);
    }
}

/// Chromosomes to evaluate at once: up to [`LANES`] when batched, never past the
/// rollout budget.
#[inline]
fn batch_size(batched: bool, left: usize, limits: &Limits, done: u32) -> usize {
    if !batched {
        return 1;
    }
    let budget = limits
        .max_rollouts
        .map_or(LANES, |m| m.saturating_sub(done) as usize);
    left.min(LANES).min(budget).max(1)
}

/// Evaluates `k` chromosomes (`rows`, one after the other) into `cost[..k]`, `err[..k]`:
/// one rollout, or one batch of lanes.
#[inline]
fn evaluate(
    problem: &mut Problem,
    rows: &[i32],
    k: usize,
    start: &Start,
    cost: &mut [f64],
    err: &mut [f64],
) {
    if k == 1 && !problem.batched() {
        let ev = problem.rollout(rows, start, None);
        (cost[0], err[0]) = (ev.cost, ev.mean_abs_error);
        return;
    }
    let mut evs = [Evaluation {
        cost: 0.0,
        mean_abs_error: 0.0,
    }; LANES];
    problem.rollout_batch(rows, k, start, &mut evs);
    for (i, ev) in evs.iter().take(k).enumerate() {
        (cost[i], err[i]) = (ev.cost, ev.mean_abs_error);
    }
}

impl Optimizer for Ea {
    fn retune(&mut self, _cost: &Cost, sigma: Option<f64>) {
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::problem::{fixture, InputBlock};
    use proptest::prelude::*;

    fn block(u: Option<(f64, f64)>) -> InputBlock {
        fixture::block(8, u)
    }

    fn problem(blocks: Vec<InputBlock>) -> Problem {
        fixture::theta_abs(blocks)
    }

    fn start(u_prev: f64) -> Start {
        Start {
            x: vec![0.1, 0.0, 0.0, 0.0],
            u_prev: vec![u_prev],
            t: 0.0,
            tau_prev: vec![0.0],
            output_offset: vec![0.0],
        }
    }

    /// An EA whose population has been evaluated once (sorted, α set).
    fn evaluated(settings: EaSettings, p: &mut Problem, st: &Start, seed: u64) -> Ea {
        let mut ea = Ea::new(p, settings, seed).unwrap();
        ea.start_interval(p, st, 1, 0);
        ea.solve(p, st, &Limits::generations(0));
        ea
    }

    fn decoded_within_bounds(p: &Problem, genes: &[i32], u_prev: f64, lo: f64, hi: f64) -> bool {
        let b = p.blocks()[0];
        let mut u = u_prev;
        genes.iter().all(|&g| {
            let du = b.decode(g);
            u += du;
            (0..=b.levels as i32).contains(&g)
                && du >= b.du_min - 1e-9
                && du <= b.du_max + 1e-9
                && u >= lo - 1e-9
                && u <= hi + 1e-9
        })
    }

    proptest! {
        // Regressions are kept beside this file (src/mpc/ea.proptest-regressions).
        #![proptest_config(ProptestConfig {
            cases: 64,
            failure_persistence: Some(Box::new(
                proptest::test_runner::FileFailurePersistence::SourceParallel(
                    "proptest-regressions",
                ),
            )),
            ..ProptestConfig::default()
        })]

        #[test]
        fn genes_stay_inside_rate_and_amplitude_bounds(
            seed in any::<u64>(),
            u_prev in -3.0f64..3.0,
            p_m in 0.0f64..=1.0,
            p_c in 0.0f64..=1.0,
            range in 0u32..6000,
        ) {
            let mut p = problem(vec![block(Some((-3.0, 3.0)))]);
            let st = start(u_prev);
            let s = EaSettings { p_mutation: p_m, p_crossover: p_c, mutation_range: range, ..EaSettings::chapter(None) };
            let mut ea = evaluated(s, &mut p, &st, seed);
            for c in 0..s.population {
                prop_assert!(decoded_within_bounds(&p, &ea.population()[c * 8..(c + 1) * 8], u_prev, -3.0, 3.0));
            }
            for _ in 0..3 {
                ea.breed(&p, &st);
                for c in 0..s.population - s.elite {
                    prop_assert!(decoded_within_bounds(&p, &ea.children()[c * 8..(c + 1) * 8], u_prev, -3.0, 3.0));
                }
            }
        }

        #[test]
        fn pinning_a_commitment_keeps_every_heir_inside_the_bounds(
            seed in any::<u64>(),
            du in proptest::collection::vec(-0.33f64..0.33, 3),
        ) {
            let mut p = problem(vec![block(Some((-1.0, 1.0)))]);
            let st = start(0.0);
            let mut ea = evaluated(EaSettings::chapter(None), &mut p, &st, seed);
            ea.solve(&mut p, &st, &Limits::generations(3));
            ea.start_interval(&p, &st, 2, 3);
            ea.pin(&p, &st, &du);
            let b = p.blocks()[0];
            for c in 0..20 {
                let row = &ea.population()[c * 8..(c + 1) * 8];
                prop_assert!(decoded_within_bounds(&p, row, 0.0, -1.0, 1.0));
                for j in 0..3 {
                    prop_assert!((b.decode(row[j]) - du[j]).abs() <= b.resolution() / 2.0 + 1e-12);
                }
            }
        }

        #[test]
        fn heredity_shifts_by_exactly_h_genes(seed in any::<u64>(), h in 1usize..8) {
            let mut p = problem(vec![block(None)]);
            let st = start(0.0);
            let s = EaSettings::chapter(Some(0.001));
            let mut ea = evaluated(s, &mut p, &st, seed);
            let before: Vec<i32> = ea.population()[..s.heirs * 8].to_vec();
            ea.start_interval(&p, &st, h, 0);
            let l0 = p.blocks()[0].zero_gene();
            for c in 0..s.heirs {
                let old = &before[c * 8..(c + 1) * 8];
                let new = &ea.population()[c * 8..(c + 1) * 8];
                prop_assert_eq!(&new[..8 - h], &old[h..]);
                prop_assert!(new[8 - h..].iter().all(|&g| g == l0));
            }
        }

        #[test]
        fn elitism_never_loses_the_best(seed in any::<u64>()) {
            let mut p = problem(vec![block(None)]);
            let st = start(0.0);
            let mut ea = Ea::new(&p, EaSettings::chapter(Some(0.001)), seed).unwrap();
            ea.start_interval(&p, &st, 1, 0);
            let mut best = f64::INFINITY;
            for _ in 0..12 {
                let status = ea.solve(&mut p, &st, &Limits::generations(1));
                prop_assert!(status.best_cost <= best);
                best = status.best_cost;
            }
        }
    }

    #[test]
    fn without_crossover_and_mutation_children_copy_parents_from_the_best_d() {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let s = EaSettings {
            p_mutation: 0.0,
            p_crossover: 0.0,
            ..EaSettings::chapter(None)
        };
        let mut ea = evaluated(s, &mut p, &st, 7);
        let g = ea.genes();
        let pool: Vec<&[i32]> = (0..s.mating_pool)
            .map(|c| &ea.population()[c * g..(c + 1) * g])
            .collect();
        let pool: Vec<Vec<i32>> = pool.into_iter().map(|c| c.to_vec()).collect();
        ea.breed(&p, &st);
        for c in 0..s.population - s.elite {
            let child = &ea.children()[c * g..(c + 1) * g];
            assert!(
                pool.iter().any(|par| par == child),
                "child {c} is not a copy of a best-D parent"
            );
        }
    }

    #[test]
    fn crossover_takes_every_gene_from_the_best_d() {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let s = EaSettings {
            p_mutation: 0.0,
            p_crossover: 0.5,
            ..EaSettings::chapter(None)
        };
        let mut ea = evaluated(s, &mut p, &st, 11);
        let g = ea.genes();
        let pool: Vec<Vec<i32>> = (0..s.mating_pool)
            .map(|c| ea.population()[c * g..(c + 1) * g].to_vec())
            .collect();
        for _ in 0..20 {
            ea.breed(&p, &st);
            for c in 0..s.population - s.elite {
                for k in 0..g {
                    let v = ea.children()[c * g + k];
                    assert!(
                        pool.iter().any(|par| par[k] == v),
                        "gene {k} of child {c} from outside the best D"
                    );
                }
            }
        }
    }

    #[test]
    fn huge_sigma_shrinks_the_mutation_range_to_zero() {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let s = EaSettings {
            p_mutation: 1.0,
            p_crossover: 0.0,
            sigma: Some(1e12),
            ..EaSettings::chapter(None)
        };
        let mut ea = evaluated(s, &mut p, &st, 3);
        assert!(ea.alpha() < 1e-9, "alpha {}", ea.alpha());
        let g = ea.genes();
        let pool: Vec<Vec<i32>> = (0..s.mating_pool)
            .map(|c| ea.population()[c * g..(c + 1) * g].to_vec())
            .collect();
        ea.breed(&p, &st);
        for c in 0..s.population - s.elite {
            assert!(pool
                .iter()
                .any(|par| par[..] == ea.children()[c * g..(c + 1) * g]));
        }
        // And with a small σ the same error gives α near 1.
        let s = EaSettings {
            sigma: Some(1e-6),
            ..s
        };
        let ea = evaluated(s, &mut p, &st, 3);
        assert!(ea.alpha() > 0.99, "alpha {}", ea.alpha());
    }

    #[test]
    fn pinned_genes_are_never_searched() {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
        ea.start_interval(&p, &st, 2, 3);
        let g = ea.genes();
        let first: Vec<i32> = ea.population()[..3].to_vec();
        for c in 0..20 {
            assert_eq!(&ea.population()[c * g..c * g + 3], &first[..]);
        }
        ea.solve(&mut p, &st, &Limits::generations(5));
        for c in 0..20 {
            assert_eq!(&ea.population()[c * g..c * g + 3], &first[..]);
        }
    }

    #[test]
    fn deadline_stops_within_one_rollout() {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
        ea.start_interval(&p, &st, 1, 0);
        let past = std::time::Instant::now();
        let status = ea.solve(&mut p, &st, &Limits::deadline(past));
        // An expired deadline still yields one evaluated, usable best.
        assert_eq!(status.rollouts, 1);
        assert!(status.deadline_hit);
        assert!(status.best_cost.is_finite());
    }

    #[test]
    fn a_rollout_budget_stops_mid_generation() {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
        ea.start_interval(&p, &st, 1, 0);
        // 20 for the inherited population, one generation of 18 children, 9 of the next.
        let limits = Limits::generations(100).with_max_rollouts(Some(47));
        let status = ea.solve(&mut p, &st, &limits);
        assert_eq!((status.rollouts, status.generations), (47, 1));
        assert!(status.best_cost.is_finite());
        // A budget of exactly N + K·(N − S) is K generations, random draws and all.
        let mut run = |limits: Limits| {
            let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
            ea.start_interval(&p, &st, 1, 0);
            let status = ea.solve(&mut p, &st, &limits);
            (status.rollouts, status.best_cost, ea.population().to_vec())
        };
        let by_budget = run(Limits::generations(100).with_max_rollouts(Some(20 + 3 * 18)));
        assert_eq!(by_budget, run(Limits::generations(3)));
    }
}
