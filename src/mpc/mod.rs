//! The evolutionary MPC: the problem ([`problem`]), the chapter's EA ([`ea`]), the
//! gradient baseline ([`grad`]) and the receding-horizon controller with intermittent
//! feedback that runs them in the loop ([`controller`]).
//!
//! Both optimizers share one shape (OpEn's): a problem with its rollout buffers, an
//! optimizer whose cache is allocated once, [`Limits`] on generations and wall time, and a
//! [`Status`] out. Both are anytime: they always hold a best-so-far sequence.

pub mod controller;
pub mod ea;
pub mod grad;
pub mod problem;

use std::time::Instant;

use problem::{Problem, Start};

/// When a search stops: after `max_generations` cycles, at `deadline`, or whichever
/// comes first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Generations (EA) or gradient steps (baseline) per interval.
    pub max_generations: Option<u32>,
    /// Wall-clock deadline.
    pub deadline: Option<Instant>,
}

impl Limits {
    /// A fixed number of cycles (experiments: deterministic).
    pub fn generations(k: u32) -> Self {
        Limits {
            max_generations: Some(k),
            deadline: None,
        }
    }
    /// A wall-clock deadline (the daemon).
    pub fn deadline(at: Instant) -> Self {
        Limits {
            max_generations: None,
            deadline: Some(at),
        }
    }
    /// Adds a cap on cycles.
    pub fn with_max_generations(mut self, k: u32) -> Self {
        self.max_generations = Some(k);
        self
    }
    /// Whether the deadline has passed.
    #[inline]
    pub fn expired(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }
    /// Whether another cycle may start after `done`.
    #[inline]
    pub fn more_generations(&self, done: u32) -> bool {
        // Without any limit the search would never end: treat it as zero cycles.
        let cap = match (self.max_generations, self.deadline) {
            (Some(k), _) => done < k,
            (None, Some(_)) => true,
            (None, None) => false,
        };
        cap && !self.expired()
    }
}

/// What one interval's search did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Status {
    /// Completed cycles (generations or gradient steps).
    pub generations: u32,
    /// Rollouts (cost evaluations) spent.
    pub rollouts: u32,
    /// J of the best sequence.
    pub best_cost: f64,
    /// Ē* of the best sequence (eq. 16).
    pub mean_abs_error: f64,
    /// The mutation scale α after the search (1 for the gradient baseline).
    pub alpha: f64,
    /// Whether the deadline cut the search.
    pub deadline_hit: bool,
}

/// An optimizer the controller can drive: one interval at a time, with heredity.
pub trait Optimizer: Send {
    /// Prepares the search of a new interval: shift the previous solution by `shift`
    /// samples (heredity / warm start) and pin its first `pinned` samples.
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize);
    /// Overwrites the pinned samples of every candidate with the increments actually
    /// committed (block after block, `pinned` values each), so that the search is
    /// consistent with what the servo plays even if an earlier plan was discarded.
    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]);
    /// Searches until `limits`.
    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status;
    /// The best sequence's increments Δu, block after block (`problem.genes()` values).
    fn best_increments(&self, problem: &Problem, out: &mut [f64]);
}

impl Optimizer for ea::Ea {
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize) {
        ea::Ea::start_interval(self, problem, start, shift, pinned);
    }
    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        ea::Ea::pin(self, problem, start, committed_du);
    }
    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        ea::Ea::solve(self, problem, start, limits)
    }
    fn best_increments(&self, problem: &Problem, out: &mut [f64]) {
        let h = problem.horizon();
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in 0..h {
                out[b * h + j] = blk.decode(self.best()[b * h + j]);
            }
        }
    }
}
