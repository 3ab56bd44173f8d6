//! The MPC's planner on a thread of its own: [`ThreadLink`] is the servo side of the
//! hand-over (a [`PlanLink`]), [`OptimizerSide`] the optimizer thread's, which plans each
//! snapshot until the deadline the snapshot carries (or for K generations in lock-step)
//! and hands the schedule back.
//!
//! Invariant: the servo side never blocks. Snapshots, plans and spare schedule buffers
//! cross in three wait-free single-producer/single-consumer rings (rtrb: a push or pop is
//! a few atomic loads and stores, never a lock or a syscall), all preallocated. The
//! optimizer waits for work in `thread::park_timeout`; the servo wakes it with
//! `Thread::unpark`, which on Linux is an atomic swap plus at most one `FUTEX_WAKE` and
//! never waits. The optimizer reads a cancel flag before every rollout, so a stop reaches
//! it within one rollout whatever the interval's length; the flag is raised when the
//! servo side is dropped (its loop ended) or when the daemon stops.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::Thread;
use std::time::{Duration, Instant};

use rtrb::{Consumer, Producer, RingBuffer};

use super::planner::{Planner, Schedule, Snapshot};
use super::receding::{PlanLink, PlanMsg};
use super::search::Limits;
use crate::clock::now_ns;

/// Spare schedules that circulate between the threads (with the two the servo's
/// playback holds, no buffer is ever allocated or freed after start-up).
const SPARE_SCHEDULES: usize = 4;

/// How the optimizer thread searches.
#[derive(Debug, Clone, Copy, Default)]
pub struct OptimizerSettings {
    /// Cycles per interval: a cap on the wall clock, the whole budget in lock-step.
    pub generations: Option<u32>,
    /// Test hook: sleep this long (s) before each interval ...
    pub delay: f64,
    /// ... whose boundary is at or after this time (s).
    pub delay_after: f64,
    /// Test hook: panic at the first boundary at or after this time (s).
    pub fail_after: Option<f64>,
    /// How a real-time optimizer shares its CPU (none at normal priority).
    pub duty: Option<super::search::Duty>,
}

/// A retuning for the optimizer thread to take at its next interval boundary: the same
/// `[mpc]` with other tunable numbers (docs/console.md), validated like the file.
#[derive(Debug)]
pub struct Retune {
    /// The console's count of retunings, this one included.
    pub revision: u32,
    /// The `[mpc]` with the new values.
    pub spec: Box<super::MpcSpec>,
    /// `[daemon] max_generations` as retuned.
    pub max_generations: Option<u32>,
}

/// The optimizer thread took a retuning: from the plan of boundary `k` on, the search
/// uses it. The spec comes back so that it is freed off the optimizer thread.
#[derive(Debug)]
pub struct Retuned {
    /// Its revision.
    pub revision: u32,
    /// The first boundary sample planned with it, and its time (s).
    pub k: u64,
    /// Time of that boundary (s).
    pub t: f64,
    /// The retuning, returned.
    pub spec: Box<super::MpcSpec>,
}

/// The optimizer's ends of the console's tuning channel.
pub struct TuningEnds {
    /// Retunings to take.
    pub rx: crossbeam_channel::Receiver<Retune>,
    /// Where to say each was taken.
    pub ack: crossbeam_channel::Sender<Retuned>,
}

/// Why the optimizer thread's loop returned (a panic is the only other way out).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OptimizerExit {
    /// The cancel flag was raised: the daemon is stopping.
    Cancelled,
    /// The servo side is gone: its loop ended.
    HungUp,
}

/// The servo side of the hand-over.
pub struct ThreadLink {
    snaps: Producer<Snapshot>,
    plans: Consumer<PlanMsg>,
    recycle: Producer<Schedule>,
    optimizer: Arc<OnceLock<Thread>>,
    cancel: Arc<AtomicBool>,
    lockstep: bool,
}

/// The optimizer thread's side.
pub struct OptimizerSide {
    planner: Planner,
    snaps: Consumer<Snapshot>,
    plans: Producer<PlanMsg>,
    recycle: Consumer<Schedule>,
    me: Arc<OnceLock<Thread>>,
    cancel: Arc<AtomicBool>,
    settings: OptimizerSettings,
    tuning: Option<TuningEnds>,
    revision: u32,
    /// How much earlier than the snapshot's deadline a retuned margin stops the search.
    margin_shift_ns: i64,
}

/// Both sides for `planner`. `lockstep` makes [`PlanLink::settle`] wait for each plan
/// (a virtual clock over the threaded planner; never on the wall clock).
pub fn link(
    planner: Planner,
    settings: OptimizerSettings,
    lockstep: bool,
) -> (ThreadLink, OptimizerSide) {
    let (snaps_tx, snaps_rx) = RingBuffer::new(1);
    let (plans_tx, plans_rx) = RingBuffer::new(2);
    let (mut recycle_tx, recycle_rx) = RingBuffer::new(2 * SPARE_SCHEDULES);
    let (len, inputs) = (planner.plan_len(), planner.spec().blocks.len());
    for _ in 0..SPARE_SCHEDULES {
        let _ = recycle_tx.push(Schedule::with_capacity(len, inputs));
    }
    let me = Arc::new(OnceLock::new());
    let cancel = Arc::new(AtomicBool::new(false));
    (
        ThreadLink {
            snaps: snaps_tx,
            plans: plans_rx,
            recycle: recycle_tx,
            optimizer: me.clone(),
            cancel: cancel.clone(),
            lockstep,
        },
        OptimizerSide {
            planner,
            snaps: snaps_rx,
            plans: plans_tx,
            recycle: recycle_rx,
            me,
            cancel,
            settings,
            tuning: None,
            revision: 0,
            margin_shift_ns: 0,
        },
    )
}

impl ThreadLink {
    fn wake(&self) {
        if let Some(t) = self.optimizer.get() {
            t.unpark();
        }
    }
}

impl PlanLink for ThreadLink {
    fn submit(&mut self, snap: &Snapshot) -> bool {
        let taken = self.snaps.push(*snap).is_ok();
        self.wake();
        taken && !self.snaps.is_abandoned()
    }
    fn poll(&mut self) -> Option<PlanMsg> {
        self.plans.pop().ok()
    }
    fn recycle(&mut self, schedule: Schedule) {
        // The ring holds every buffer there is, so this never fails (a failure would only
        // free a buffer, never allocate one).
        let _ = self.recycle.push(schedule);
    }
    fn settle(&mut self) {
        if !self.lockstep {
            return;
        }
        while self.plans.is_empty() && !self.plans.is_abandoned() {
            std::thread::sleep(Duration::from_micros(20));
        }
    }
}

impl Drop for ThreadLink {
    fn drop(&mut self) {
        self.cancel.store(true, Ordering::Relaxed);
        self.wake();
    }
}

impl OptimizerSide {
    /// The flag that stops the search (raise it, then [`Thread::unpark`] the thread).
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancel.clone()
    }

    /// The handle slot the thread registers itself in, for unparking it from outside.
    pub fn thread_slot(&self) -> Arc<OnceLock<Thread>> {
        self.me.clone()
    }

    /// Takes retunings from the console at each interval boundary.
    pub fn with_tuning(mut self, ends: TuningEnds) -> Self {
        self.tuning = Some(ends);
        self
    }

    /// Takes every retuning that has arrived, at the boundary of `snap`: all of a
    /// retuning's values change together, between two searches.
    fn take_retunings(&mut self, snap: &Snapshot) {
        let Some(ends) = &self.tuning else { return };
        while let Ok(r) = ends.rx.try_recv() {
            let file_margin = self.planner.spec().deadline_margin;
            self.planner.retune(&r.spec);
            self.settings.generations = r.max_generations;
            self.margin_shift_ns = ((r.spec.deadline_margin - file_margin) * 1e9) as i64;
            self.revision = r.revision;
            let _ = ends.ack.try_send(Retuned {
                revision: r.revision,
                k: snap.k,
                t: snap.t,
                spec: r.spec,
            });
        }
    }

    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// Waits for the next snapshot (the newest, if several queued up).
    fn next_snapshot(&mut self) -> Result<Snapshot, OptimizerExit> {
        loop {
            if self.cancelled() {
                return Err(OptimizerExit::Cancelled);
            }
            if let Ok(s) = self.snaps.pop() {
                return Ok(s);
            }
            if self.snaps.is_abandoned() {
                return Err(OptimizerExit::HungUp);
            }
            // Woken by the servo's unpark; the timeout only bounds a missed wake-up.
            std::thread::park_timeout(Duration::from_millis(50));
        }
    }

    /// Sleeps `secs`, but returns at once when cancelled (test hook).
    fn stall(&self, secs: f64) {
        let until = Instant::now() + Duration::from_secs_f64(secs);
        while !self.cancelled() {
            let now = Instant::now();
            if now >= until {
                break;
            }
            std::thread::park_timeout(until - now);
        }
    }

    /// The optimizer thread's loop: plan every snapshot, hand the schedule back. Returns
    /// when cancelled or when the servo side is gone; a panic is the only other way out.
    pub fn run(mut self) -> OptimizerExit {
        let _ = self.me.set(std::thread::current());
        // Here, not at construction: this thread has its priority and CPUs by now.
        for (i, placed) in self.planner.place_helpers().into_iter().enumerate() {
            match placed {
                Ok(how) => tracing::info!("optimizer island {}: {how}", i + 1),
                Err(why) => tracing::warn!("optimizer island {}: {why}; it runs as it was", i + 1),
            }
        }
        // Instant and CLOCK_MONOTONIC are the same clock on Linux; pair them once.
        let origin = (Instant::now(), now_ns());
        loop {
            let snap = match self.next_snapshot() {
                Ok(s) => s,
                Err(exit) => return exit,
            };
            crate::fault::check(crate::fault::Site::Optimizer);
            let s = self.settings;
            if s.fail_after.is_some_and(|t| snap.t >= t) {
                // The test hook for a dying thread: the supervisor must stop the rig safely.
                panic!("optimizer thread: fail_optimizer_after test hook");
            }
            if s.delay > 0.0 && snap.t >= s.delay_after {
                self.stall(s.delay);
            }
            self.take_retunings(&snap);
            let s = self.settings;
            let shift = self.margin_shift_ns;
            let mut limits = Limits {
                max_generations: s.generations,
                max_rollouts: self.planner.spec().rollout_budget,
                deadline: snap
                    .deadline_ns
                    .map(|d| origin.0 + Duration::from_nanos((d - shift - origin.1).max(0) as u64)),
                cancel: None,
                duty: s.duty,
            };
            limits = limits.with_cancel(self.cancel.clone());
            let mut schedule = self.recycle.pop().unwrap_or_else(|_| {
                Schedule::with_capacity(self.planner.plan_len(), self.planner.spec().blocks.len())
            });
            let status = self.planner.plan(&snap, &limits, &mut schedule);
            if self.cancelled() {
                return OptimizerExit::Cancelled;
            }
            let msg = PlanMsg {
                schedule,
                status,
                k: snap.k,
                fresh_from: snap.k + u64::from(self.planner.spec().interval),
                done_ns: now_ns(),
                revision: self.revision,
            };
            if self.plans.push(msg).is_err() && self.plans.is_abandoned() {
                return OptimizerExit::HungUp;
            }
        }
    }
}
