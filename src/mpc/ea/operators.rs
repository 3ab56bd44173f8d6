//! The genetic operators of one generation: rank selection from the best D, uniform
//! crossover, mutation in ±α(k)·Δx, the adaptation of α, evaluation (in batches where the
//! problem has lanes) and the steady-state merge.

use super::{Adaptation, Ea, Evaluation, Limits, Problem, RandomRegion, RngExt, Start, LANES};

impl Ea {
    pub(super) fn random_gene(&mut self, block: usize) -> i32 {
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

    /// α(k) = 1 − exp(−e²/σ) of the current best: e = Ē* (eq. 17) or, keyed on the
    /// cost, J / W ([`Adaptation`]).
    pub(super) fn update_alpha(&mut self) {
        self.alpha = match self.s.sigma {
            None => 1.0,
            Some(sigma) => {
                let e = match self.s.adaptation {
                    Adaptation::Error => self.err[0],
                    Adaptation::Cost => self.cost[0] / self.tracking_weight,
                };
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
    pub(super) fn merge(&mut self, done: usize) {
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
    pub(super) fn sort_population(&mut self) {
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
pub(super) fn batch_size(batched: bool, left: usize, limits: &Limits, done: u32) -> usize {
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
pub(super) fn evaluate(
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
