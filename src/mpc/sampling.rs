//! The sampling planners, as MuJoCo MPC ships them: `optimizer = "mppi"` (model-predictive
//! path integral: the nominal sequence moves to the exponentially cost-weighted mean of
//! Gaussian perturbations of itself) and `optimizer = "cem"` (cross-entropy: the mean and
//! the per-sample spread are refitted to the elite of each round). Both search the
//! continuous increments Δu inside the same bounds the EA's thresholds enforce
//! ([`Problem::project`]), batch their rollouts when the problem can, and carry the best
//! sequence of an interval into the next one shifted (heredity).
//!
//! Invariant: every buffer is allocated in [`Sampler::new`]; a "generation" is one round
//! of `samples` rollouts; the limits are read before every rollout (or batch of
//! [`LANES`]), so a deadline is overrun by at most one batch; the sequence handed out is
//! the best one evaluated, never an unevaluated mean. The same seed and limits give the
//! same search, bit for bit.

use evompc_model::lanes::LANES;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;

use super::problem::{Evaluation, Problem, ProblemError, Start};
use super::registry::{Key, SettingError, Settings, Table, Tables, MAX_MAGNITUDE, MAX_POPULATION};
use super::search::{Limits, Migrant, Optimizer, Status};

/// Most samples per round.
pub const MAX_SAMPLES: usize = 1024;

/// Which sampling planner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SamplingKind {
    /// Path-integral weights; `temperature` is λ as a fraction of the round's mean cost
    /// above its best, so the weighting does not depend on the cost's scale.
    Mppi {
        /// λ / (mean J − min J).
        temperature: f64,
    },
    /// Cross-entropy: the `elite` best of each round refit the mean and spread, blended
    /// with the old ones by `smoothing`.
    Cem {
        /// Samples the refit uses.
        elite: usize,
        /// Share of the old mean and spread kept at each refit (0: none).
        smoothing: f64,
    },
}

/// A sampling planner's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplingSettings {
    /// MPPI or CEM, with its own numbers.
    pub kind: SamplingKind,
    /// Rollouts per round, the nominal sequence included.
    pub samples: usize,
    /// Spread of the perturbations at the start of an interval, as a fraction of each
    /// block's increment range.
    pub noise: f64,
    /// CEM's floor on the spread, as a fraction of the increment range (MPPI keeps its
    /// spread).
    pub min_noise: f64,
}

impl SamplingSettings {
    /// MPPI with MuJoCo MPC's proportions: 32 samples, 10 % spread.
    pub fn mppi() -> Self {
        SamplingSettings {
            kind: SamplingKind::Mppi { temperature: 0.1 },
            samples: 32,
            noise: 0.1,
            min_noise: 0.002,
        }
    }

    /// CEM: 32 samples, the best 6 refit, a fifth of the old fit kept; a wider first
    /// spread than MPPI's, since the refit narrows it every round (at 10 % it collapses
    /// before the arm's rectangle is found).
    pub fn cem() -> Self {
        SamplingSettings {
            kind: SamplingKind::Cem {
                elite: 6,
                smoothing: 0.2,
            },
            samples: 32,
            noise: 0.3,
            min_noise: 0.002,
        }
    }

    /// The first setting that cannot work, by its key under `[mpc.mppi]` / `[mpc.cem]`.
    pub fn check_field(&self) -> Result<(), (&'static str, String)> {
        if !(2..=MAX_SAMPLES).contains(&self.samples) {
            return Err((
                "samples",
                format!("must be 2..={MAX_SAMPLES}: the nominal and at least one perturbation"),
            ));
        }
        if !(self.noise > 0.0 && self.noise <= 1.0) {
            return Err(("noise", "must be more than 0 and at most 1".into()));
        }
        if !(self.min_noise >= 0.0 && self.min_noise <= self.noise) {
            return Err(("min_noise", "must be at least 0 and at most noise".into()));
        }
        match self.kind {
            SamplingKind::Mppi { temperature }
                if !(temperature > 0.0 && temperature.is_finite()) =>
            {
                Err(("temperature", "must be more than 0".into()))
            }
            SamplingKind::Cem { elite, .. } if !(1..self.samples).contains(&elite) => Err((
                "elite",
                format!("must be 1..{}: fewer than the samples", self.samples),
            )),
            SamplingKind::Cem { smoothing, .. } if !(0.0..1.0).contains(&smoothing) => {
                Err(("smoothing", "must be at least 0 and less than 1".into()))
            }
            _ => Ok(()),
        }
    }
}

/// `[mpc.mppi]`'s keys.
pub const MPPI_KEYS: &[Key] = &[
    Key::integer("samples", 1.0, MAX_POPULATION as f64),
    Key::positive("noise", MAX_MAGNITUDE),
    Key::number("min_noise", 0.0, MAX_MAGNITUDE),
    Key::positive("temperature", MAX_MAGNITUDE),
];

/// `[mpc.cem]`'s keys.
pub const CEM_KEYS: &[Key] = &[
    Key::integer("samples", 1.0, MAX_POPULATION as f64),
    Key::positive("noise", MAX_MAGNITUDE),
    Key::number("min_noise", 0.0, MAX_MAGNITUDE),
    Key::integer("elite", 0.0, MAX_POPULATION as f64),
    Key::number("smoothing", 0.0, MAX_MAGNITUDE),
];

impl SamplingSettings {
    /// `[mpc.mppi]` over the defaults.
    pub fn read_mppi(tables: &dyn Tables) -> Result<Self, SettingError> {
        Self::read(tables, "mppi", SamplingSettings::mppi())
    }

    /// `[mpc.cem]` over the defaults.
    pub fn read_cem(tables: &dyn Tables) -> Result<Self, SettingError> {
        Self::read(tables, "cem", SamplingSettings::cem())
    }

    /// `[mpc.<name>]` over `d`; the other planner's table is refused while this one runs.
    fn read(tables: &dyn Tables, name: &str, d: Self) -> Result<Self, SettingError> {
        let other = if name == "mppi" { "cem" } else { "mppi" };
        if tables.selected() == name && tables.table(other).given() {
            return Err(tables.table(other).error(
                "",
                format!("is read only with optimizer = \"{other}\"; this file runs \"{name}\""),
            ));
        }
        let t = tables.table(name);
        let kind = match d.kind {
            SamplingKind::Mppi { temperature } => SamplingKind::Mppi {
                temperature: t.number("temperature").unwrap_or(temperature),
            },
            SamplingKind::Cem { elite, smoothing } => SamplingKind::Cem {
                elite: t.count("elite").unwrap_or(elite),
                smoothing: t.number("smoothing").unwrap_or(smoothing),
            },
        };
        let s = SamplingSettings {
            kind,
            samples: t.count("samples").unwrap_or(d.samples),
            noise: t.number("noise").unwrap_or(d.noise),
            min_noise: t.number("min_noise").unwrap_or(d.min_noise),
        };
        s.check_field().map_err(|(field, msg)| at(t, field, msg))?;
        Ok(s)
    }
}

/// An error at `field` where the file gives it, else at the table.
fn at(t: &dyn Table, field: &str, msg: String) -> SettingError {
    t.error(if t.has(field) { field } else { "" }, msg)
}

impl Settings for SamplingSettings {
    fn build(&self, problem: &Problem, seed: u64) -> Result<Box<dyn Optimizer>, ProblemError> {
        Ok(Box::new(
            Sampler::new(problem, *self, seed).map_err(ProblemError)?,
        ))
    }
    fn rollouts_per_cycle(&self, _genes: f64) -> f64 {
        self.samples as f64
    }
    /// A round's samples and a handful of vectors of all genes.
    fn memory(&self, genes: f64) -> (f64, &'static str) {
        let key = match self.kind {
            SamplingKind::Mppi { .. } => "mpc.mppi.samples",
            SamplingKind::Cem { .. } => "mpc.cem.samples",
        };
        ((self.samples as f64 + 8.0) * 8.0 * genes, key)
    }
    fn boxed_clone(&self) -> Box<dyn Settings> {
        Box::new(*self)
    }
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

/// A sampling planner and its cache.
#[derive(Debug, Clone)]
pub struct Sampler {
    s: SamplingSettings,
    rng: Pcg64Mcg,
    genes: usize,
    horizon: usize,
    pinned: usize,
    /// The increment range of each gene.
    range: Vec<f64>,
    /// The nominal (mean) sequence and the per-gene spread.
    mean: Vec<f64>,
    spread: Vec<f64>,
    /// One round's samples, row-major, and their evaluations.
    samples: Vec<f64>,
    costs: Vec<f64>,
    errs: Vec<f64>,
    /// Sample indices by cost (CEM's elite) and weights (MPPI).
    order: Vec<usize>,
    weights: Vec<f64>,
    /// The best sequence evaluated this interval.
    best: Vec<f64>,
    best_cost: f64,
    best_err: f64,
    /// Another island's best, evaluated in the next round as one more sample.
    immigrant: Vec<f64>,
    has_immigrant: bool,
}

impl Sampler {
    /// A planner for `problem`, seeded.
    pub fn new(problem: &Problem, settings: SamplingSettings, seed: u64) -> Result<Self, String> {
        settings
            .check_field()
            .map_err(|(k, m)| format!("{k}: {m}"))?;
        let (g, h, n) = (problem.genes(), problem.horizon(), settings.samples);
        let mut range = vec![0.0; g];
        for (b, blk) in problem.blocks().iter().enumerate() {
            range[b * h..(b + 1) * h].fill(blk.du_max - blk.du_min);
        }
        Ok(Sampler {
            spread: range.iter().map(|r| settings.noise * r).collect(),
            s: settings,
            rng: Pcg64Mcg::seed_from_u64(seed),
            genes: g,
            horizon: h,
            pinned: 0,
            range,
            mean: vec![0.0; g],
            samples: vec![0.0; n * g],
            costs: vec![f64::INFINITY; n],
            errs: vec![0.0; n],
            order: (0..n).collect(),
            weights: vec![0.0; n],
            best: vec![0.0; g],
            best_cost: f64::INFINITY,
            best_err: 0.0,
            immigrant: vec![0.0; g],
            has_immigrant: false,
        })
    }

    /// The settings.
    pub fn settings(&self) -> &SamplingSettings {
        &self.s
    }

    /// Fills row `i` of the round: the nominal (row 0), the immigrant (row 1 of the
    /// first round, if any), or the mean's free samples perturbed by the spread;
    /// projected.
    fn draw(&mut self, problem: &Problem, start: &Start, i: usize, first_round: bool) {
        let g = self.genes;
        let row = &mut self.samples[i * g..(i + 1) * g];
        if i == 0 {
            row.copy_from_slice(&self.mean);
        } else if i == 1 && first_round && self.has_immigrant {
            row.copy_from_slice(&self.immigrant);
        } else {
            for v in 0..g {
                // The committed (pinned) samples are not searched.
                row[v] = if v % self.horizon < self.pinned {
                    self.mean[v]
                } else {
                    let e: f64 = StandardNormal.sample(&mut self.rng);
                    self.mean[v] + self.spread[v] * e
                };
            }
        }
        problem.project(row, &start.u_prev, self.pinned);
    }

    /// Evaluates rows `from..to` (at most [`LANES`]) in one batch or one by one.
    fn evaluate(&mut self, problem: &mut Problem, start: &Start, from: usize, to: usize) {
        let g = self.genes;
        if problem.batched() {
            let mut evs = [Evaluation {
                cost: 0.0,
                mean_abs_error: 0.0,
            }; LANES];
            problem.rollout_increments_batch(
                &self.samples[from * g..to * g],
                to - from,
                start,
                &mut evs,
            );
            for (k, ev) in evs[..to - from].iter().enumerate() {
                (self.costs[from + k], self.errs[from + k]) = (ev.cost, ev.mean_abs_error);
            }
        } else {
            for i in from..to {
                let ev = problem.rollout_increments(&self.samples[i * g..(i + 1) * g], start, None);
                (self.costs[i], self.errs[i]) = (ev.cost, ev.mean_abs_error);
            }
        }
        for i in from..to {
            if self.costs[i] < self.best_cost {
                self.best.copy_from_slice(&self.samples[i * g..(i + 1) * g]);
                (self.best_cost, self.best_err) = (self.costs[i], self.errs[i]);
            }
        }
    }

    /// One round: draws and evaluates up to `samples` rows until the limits stop it.
    /// Returns the rows evaluated and whether the limits cut the round.
    fn round(
        &mut self,
        problem: &mut Problem,
        start: &Start,
        limits: &Limits,
        first_round: bool,
        rollouts: &mut u32,
    ) -> (usize, bool) {
        let n = self.s.samples;
        let width = if problem.batched() { LANES } else { 1 };
        let mut done = 0;
        while done < n {
            // The very first rollout always runs, so that a best sequence exists.
            if *rollouts > 0 && limits.spent(*rollouts) {
                return (done, true);
            }
            let room = limits
                .max_rollouts
                .map_or(width, |m| m.saturating_sub(*rollouts).max(1) as usize);
            let to = (done + width.min(room)).min(n);
            for i in done..to {
                self.draw(problem, start, i, first_round);
            }
            self.evaluate(problem, start, done, to);
            *rollouts += (to - done) as u32;
            done = to;
        }
        (done, false)
    }

    /// Moves the mean (and, for CEM, the spread) after a round of `n` rows.
    fn refit(&mut self, problem: &Problem, start: &Start, n: usize) {
        let g = self.genes;
        let finite = |c: f64| c.is_finite();
        self.order[..n].sort_unstable_by(|&a, &b| self.costs[a].total_cmp(&self.costs[b]));
        let j_min = self.costs[self.order[0]];
        if !finite(j_min) {
            return;
        }
        match self.s.kind {
            SamplingKind::Mppi { temperature } => {
                let (mut sum, mut count) = (0.0, 0);
                for &c in self.costs[..n].iter().filter(|c| finite(**c)) {
                    sum += c;
                    count += 1;
                }
                let excess = sum / f64::from(count) - j_min;
                let lambda = (temperature * excess).max(f64::MIN_POSITIVE);
                let mut total = 0.0;
                for i in 0..n {
                    let c = self.costs[i];
                    self.weights[i] = if finite(c) {
                        (-(c - j_min) / lambda).exp()
                    } else {
                        0.0
                    };
                    total += self.weights[i];
                }
                self.mean.fill(0.0);
                for i in 0..n {
                    let w = self.weights[i] / total;
                    if w > 0.0 {
                        for v in 0..g {
                            self.mean[v] += w * self.samples[i * g + v];
                        }
                    }
                }
            }
            SamplingKind::Cem { elite, smoothing } => {
                let e = elite.min(n);
                let e = self.order[..e]
                    .iter()
                    .filter(|&&i| finite(self.costs[i]))
                    .count();
                let floor = self.s.min_noise;
                for v in 0..g {
                    let mut m = 0.0;
                    for &i in &self.order[..e] {
                        m += self.samples[i * g + v];
                    }
                    m /= e as f64;
                    let mut var = 0.0;
                    for &i in &self.order[..e] {
                        let d = self.samples[i * g + v] - m;
                        var += d * d;
                    }
                    let sd = (var / e as f64).sqrt();
                    self.mean[v] = smoothing * self.mean[v] + (1.0 - smoothing) * m;
                    self.spread[v] = (smoothing * self.spread[v] + (1.0 - smoothing) * sd)
                        .max(floor * self.range[v]);
                }
            }
        }
        problem.project(&mut self.mean, &start.u_prev, self.pinned);
    }
}

/// Shifts every block of `seq` left by `k` samples, the tail held (Δu = 0).
fn shift_blocks(seq: &mut [f64], horizon: usize, k: usize) {
    for blk in seq.chunks_exact_mut(horizon) {
        blk.copy_within(k.., 0);
        blk[horizon - k..].fill(0.0);
    }
}

impl Optimizer for Sampler {
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize) {
        let (h, k) = (self.horizon, shift.min(self.horizon));
        self.pinned = pinned.min(h);
        // The nominal of the new interval is the best of the last one, shifted.
        self.mean.copy_from_slice(&self.best);
        shift_blocks(&mut self.mean, h, k);
        problem.project(&mut self.mean, &start.u_prev, self.pinned);
        if self.has_immigrant {
            shift_blocks(&mut self.immigrant, h, k);
        }
        for v in 0..self.genes {
            self.spread[v] = self.s.noise * self.range[v];
        }
        self.best.copy_from_slice(&self.mean);
        self.best_cost = f64::INFINITY;
    }

    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        let (h, p) = (self.horizon, self.pinned);
        for b in 0..problem.inputs() {
            for j in 0..p {
                let du = committed_du[b * p + j];
                self.mean[b * h + j] = du;
                self.immigrant[b * h + j] = du;
            }
        }
        problem.project(&mut self.mean, &start.u_prev, p);
        problem.project(&mut self.immigrant, &start.u_prev, p);
        self.best.copy_from_slice(&self.mean);
    }

    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        let mut rollouts = 0u32;
        let mut rounds = 0u32;
        let cut;
        self.best_cost = f64::INFINITY;
        loop {
            let first = rounds == 0;
            let (n, hit) = self.round(problem, start, limits, first, &mut rollouts);
            if first {
                self.has_immigrant = false;
            }
            if hit {
                cut = true;
                break;
            }
            self.refit(problem, start, n);
            rounds += 1;
            if !limits.more_generations(rounds) {
                cut = limits.max_generations.is_none_or(|k| rounds < k);
                break;
            }
        }
        Status {
            generations: rounds,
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
    /// Another island's best increments: at the next interval they are shifted like this
    /// planner's own and evaluated in its first round.
    fn immigrate(&mut self, m: &Migrant) {
        self.immigrant.copy_from_slice(&m.du);
        self.has_immigrant = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::problem::fixture;

    fn problem(batch: bool) -> Problem {
        let mut p = fixture::theta_abs(vec![fixture::block(16, Some((-40.0, 40.0)))]);
        p.set_batch(batch);
        p
    }

    fn start() -> Start {
        Start {
            x: vec![0.1, 0.0, 0.0, 0.0],
            u_prev: vec![0.0],
            t: 0.0,
            tau_prev: vec![0.0],
            output_offset: vec![0.0],
        }
    }

    #[test]
    fn every_round_keeps_the_best_and_improves_on_holding() {
        // Holding (Δu = 0 throughout) is the nominal of the first round, so the best can
        // only be better.
        for batch in [false, true] {
            for s in [SamplingSettings::mppi(), SamplingSettings::cem()] {
                let mut p = problem(batch);
                let st = start();
                let mut opt = Sampler::new(&p, s, 3).unwrap();
                opt.start_interval(&p, &st, 1, 0);
                let hold = p.rollout_increments(&vec![0.0; p.genes()], &st, None).cost;
                let status = opt.solve(&mut p, &st, &Limits::generations(20));
                assert_eq!(status.generations, 20);
                assert_eq!(status.rollouts, 20 * s.samples as u32);
                assert!(!status.deadline_hit);
                assert!(
                    status.best_cost < hold,
                    "{s:?}: {} vs {hold}",
                    status.best_cost
                );
                let mut du = vec![0.0; p.genes()];
                opt.best_increments(&p, &mut du);
                let again = p.rollout_increments(&du, &st, None).cost;
                assert!((again - status.best_cost).abs() <= 1e-9 * again.abs().max(1.0));
            }
        }
    }

    #[test]
    fn bad_settings_are_refused_by_key() {
        let mut s = SamplingSettings::cem();
        s.kind = SamplingKind::Cem {
            elite: 32,
            smoothing: 0.2,
        };
        assert_eq!(s.check_field().unwrap_err().0, "elite");
        let mut s = SamplingSettings::mppi();
        s.samples = 1;
        assert_eq!(s.check_field().unwrap_err().0, "samples");
        s = SamplingSettings::mppi();
        s.kind = SamplingKind::Mppi { temperature: 0.0 };
        assert_eq!(s.check_field().unwrap_err().0, "temperature");
    }
}
