//! One interval's search, independent of the optimizer: the [`Limits`] it runs under
//! (generations, a wall-clock deadline, a cancel flag), the [`Status`] it reports, and
//! the [`Optimizer`] trait the EA and the gradient baseline implement (OpEn's shape: a
//! problem, a cache allocated once, `solve` under limits).
//!
//! Invariant: optimizers are anytime — after at least one rollout they hold a best
//! sequence with a known cost — and read the limits ([`Limits::spent`]) before every
//! evaluation unit (a rollout, a batch of lanes, an exact gradient), so a deadline or a
//! cancel is overrun by at most one unit.

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::problem::{Cost, Problem, Start};

/// When a search stops: after `max_generations` cycles, at `deadline`, when `cancel` is
/// raised, or whichever comes first.
#[derive(Debug, Clone, Default)]
pub struct Limits {
    /// Generations (EA) or gradient steps (baseline) per interval.
    pub max_generations: Option<u32>,
    /// Rollouts per interval: an equal-budget comparison of optimizers whose cycles cost
    /// different numbers of rollouts (experiments.md: "compare at equal rollout budgets").
    pub max_rollouts: Option<u32>,
    /// Wall-clock deadline.
    pub deadline: Option<Instant>,
    /// Raised to abandon the search (the daemon is stopping). Read before every rollout,
    /// like the deadline, so a stop is seen within one rollout.
    pub cancel: Option<Arc<AtomicBool>>,
    /// A real-time search shares its CPU: see [`Duty`].
    pub duty: Option<Duty>,
}

/// How a real-time search shares its CPU: it computes for at most `run` of every slice,
/// then sleeps for `rest`, so that normal-priority work on the same CPU (the kernel
/// threads that carry a serial board's replies, the board's own tools) waits at most
/// `run`, and the kernel's RT throttling (95 % of a CPU per second) can never fire. The
/// check rides on the limits' clock read before every rollout, per thread (each island
/// worker keeps its own slice).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Duty {
    /// Longest stretch of computing.
    pub run: Duration,
    /// The sleep after it.
    pub rest: Duration,
}

impl Duty {
    /// `share` of every `slice` (share in (0, 1)).
    pub fn new(share: f64, slice: f64) -> Self {
        let run = (slice * share).max(1e-5);
        Duty {
            run: Duration::from_secs_f64(run),
            rest: Duration::from_secs_f64((slice - run).max(0.0)),
        }
    }
}

std::thread_local! {
    /// When this thread's current slice of computing began.
    static SLICE_START: Cell<Option<Instant>> = const { Cell::new(None) };
}

impl Limits {
    /// A fixed number of cycles (experiments: deterministic).
    pub fn generations(k: u32) -> Self {
        Limits {
            max_generations: Some(k),
            ..Limits::default()
        }
    }
    /// A wall-clock deadline (the daemon).
    pub fn deadline(at: Instant) -> Self {
        Limits {
            deadline: Some(at),
            ..Limits::default()
        }
    }
    /// Adds a cap on cycles.
    pub fn with_max_generations(mut self, k: u32) -> Self {
        self.max_generations = Some(k);
        self
    }
    /// Adds a cap on rollouts.
    pub fn with_max_rollouts(mut self, n: Option<u32>) -> Self {
        self.max_rollouts = n;
        self
    }
    /// Adds a cancel flag.
    pub fn with_cancel(mut self, flag: Arc<AtomicBool>) -> Self {
        self.cancel = Some(flag);
        self
    }
    /// Whether the deadline has passed or the search was cancelled. With a [`Duty`], a
    /// thread that has computed for its whole `run` first sleeps its `rest` (never past
    /// the deadline).
    #[inline]
    pub fn expired(&self) -> bool {
        let cancelled = || {
            self.cancel
                .as_ref()
                .is_some_and(|c| c.load(Ordering::Relaxed))
        };
        if cancelled() {
            return true;
        }
        if self.deadline.is_none() && self.duty.is_none() {
            return false;
        }
        let mut now = Instant::now();
        if let Some(duty) = self.duty {
            now = Self::share_cpu(duty, now, self.deadline);
            if cancelled() {
                return true;
            }
        }
        self.deadline.is_some_and(|d| now >= d)
    }

    /// Sleeps the rest of a slice once its run is used up; returns the time after.
    #[cold]
    fn yield_slice(duty: Duty, now: Instant, deadline: Option<Instant>) -> Instant {
        let rest = match deadline {
            Some(d) => duty.rest.min(d.saturating_duration_since(now)),
            None => duty.rest,
        };
        if !rest.is_zero() {
            std::thread::sleep(rest);
        }
        let after = Instant::now();
        SLICE_START.with(|s| s.set(Some(after)));
        after
    }

    #[inline]
    fn share_cpu(duty: Duty, now: Instant, deadline: Option<Instant>) -> Instant {
        let start = SLICE_START.with(|s| match s.get() {
            // A slice older than a whole slice means the thread slept or waited for work
            // in between: it begins a fresh one.
            Some(t) if now.saturating_duration_since(t) < duty.run + duty.rest => t,
            _ => {
                s.set(Some(now));
                now
            }
        });
        if now.saturating_duration_since(start) >= duty.run {
            Self::yield_slice(duty, now, deadline)
        } else {
            now
        }
    }
    /// Whether the search must stop before its next rollout, `done` rollouts in: the
    /// deadline, a cancel or the rollout budget.
    #[inline]
    pub fn spent(&self, done: u32) -> bool {
        self.max_rollouts.is_some_and(|m| done >= m) || self.expired()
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
    /// Whether the deadline (or the rollout budget) cut the search.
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
    /// Gives the optimizer's helper threads, if it has any, the calling thread's
    /// priority and CPUs (called once, on the thread that will run the searches);
    /// one line per helper says what it got or why not.
    fn place_helpers(&mut self) -> Vec<Result<String, String>> {
        Vec::new()
    }
    /// Takes a retuned cost (the same terms, other weights or references) into every
    /// copy of the problem it keeps besides the caller's, and the EA's σ, between two
    /// intervals (the operator's console). Nothing is allocated: the terms keep their
    /// shape.
    fn retune(&mut self, _cost: &Cost, _sigma: Option<f64>) {}
    /// Islands: copies this optimizer's best into `m` (as increments, and as genes where
    /// it keeps them on a grid, so that another island of its kind takes them exactly).
    fn emigrate(&self, problem: &Problem, m: &mut Migrant) {
        self.best_increments(problem, &mut m.du);
    }
    /// Islands: takes the best of all islands as one more heir of the next interval.
    /// An optimizer whose settings allow islands implements it.
    fn immigrate(&mut self, _m: &Migrant) {}
    /// The concrete optimizer, for a test that inspects it.
    fn as_any(&self) -> Option<&dyn std::any::Any> {
        None
    }
}

/// What migrates between islands: the best island's best, allocated once.
#[derive(Debug, Clone, Default)]
pub struct Migrant {
    /// As genes, for an optimizer on a grid (the EA's integers).
    pub genes: Vec<i32>,
    /// As increments Δu, block after block.
    pub du: Vec<f64>,
}
