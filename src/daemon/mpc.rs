//! The MPC split across threads: [`AsyncMpc`] is the servo side (an [`Outer`] that plays
//! the schedule, takes the realignment snapshot at each T_c boundary and hands it over),
//! [`optimizer_loop`] the optimizer side (plans each snapshot until the interval's deadline
//! minus a margin and hands the schedule back).
//!
//! Invariant: the servo side only ever uses `try_send`/`try_recv` on bounded channels of
//! preallocated values (snapshots are `Copy`; schedules are buffers that circulate and
//! are swapped, never allocated), so it never waits on the optimizer. A plan whose first
//! new sample has already started is a deadline miss and is discarded: the servo keeps
//! playing the previous plan's tail, then the configured safe action.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use evompc_drivers::{Measurement, MAX_AXES};

use super::events::{Event, MissKind};
use super::rt::now_ns;
use crate::config::{ExhaustedAction, MpcSpec, SetpointKind};
use crate::mpc::controller::{
    realign, status_columns, status_values, Planner, Playback, Schedule, Snapshot,
};
use crate::mpc::{Limits, Status};
use crate::outer::Outer;
use crate::servo::{ReferenceMode, Servo, Setpoint};
use crate::telemetry::Row;

/// A planned schedule on its way to the servo.
#[derive(Debug)]
pub struct PlanMsg {
    /// The schedule buffer.
    pub schedule: Schedule,
    /// What the search did.
    pub status: Status,
    /// Boundary sample the plan was made at.
    pub k: u64,
    /// First sample of the plan that was not already committed: the plan is on time iff
    /// it arrives before this sample starts.
    pub fresh_from: u64,
    /// Monotonic time (ns) the optimizer handed it over.
    pub done_ns: i64,
}

/// Channels between the two sides.
pub struct Links {
    /// Servo → optimizer: snapshots.
    pub snap_tx: Sender<Snapshot>,
    /// Optimizer → servo: plans.
    pub plan_rx: Receiver<PlanMsg>,
    /// Servo → optimizer: schedule buffers to reuse.
    pub recycle_tx: Sender<Schedule>,
}

/// The optimizer side's channel ends.
pub struct OptimizerLinks {
    /// Snapshots in.
    pub snap_rx: Receiver<Snapshot>,
    /// Plans out.
    pub plan_tx: Sender<PlanMsg>,
    /// Buffers back.
    pub recycle_rx: Receiver<Schedule>,
}

/// Creates the channels and the circulating schedule buffers.
pub fn links(plan_len: usize, inputs: usize) -> (Links, OptimizerLinks) {
    let (snap_tx, snap_rx) = crossbeam_channel::bounded(1);
    let (plan_tx, plan_rx) = crossbeam_channel::bounded(2);
    let (recycle_tx, recycle_rx) = crossbeam_channel::bounded(8);
    for _ in 0..4 {
        let _ = recycle_tx.try_send(Schedule::with_capacity(plan_len, inputs));
    }
    (
        Links {
            snap_tx,
            plan_rx,
            recycle_tx,
        },
        OptimizerLinks {
            snap_rx,
            plan_tx,
            recycle_rx,
        },
    )
}

/// The servo side of the MPC.
pub struct AsyncMpc {
    spec: MpcSpec,
    h: u64,
    links: Links,
    playback: Playback,
    snap: Snapshot,
    status: Option<Status>,
    applied_k: Option<u64>,
    had_plan: bool,
    exhausted: bool,
    on_exhausted: ExhaustedAction,
    last_boundary: Option<u64>,
    ts: f64,
    queue: [Option<Event>; 4],
    inputs: usize,
}

impl AsyncMpc {
    /// The servo side for `spec` at sample period `ts`.
    pub fn new(
        spec: &MpcSpec,
        ts: f64,
        links: Links,
        plan_len: usize,
        on_exhausted: ExhaustedAction,
    ) -> Self {
        let inputs = spec.blocks.len();
        AsyncMpc {
            h: u64::from(spec.interval),
            spec: spec.clone(),
            links,
            playback: Playback::new(plan_len, inputs),
            snap: Snapshot::empty(),
            status: None,
            applied_k: None,
            had_plan: false,
            exhausted: false,
            on_exhausted,
            last_boundary: None,
            ts,
            queue: Default::default(),
            inputs,
        }
    }

    fn emit(&mut self, e: Event) {
        if let Some(slot) = self.queue.iter_mut().find(|s| s.is_none()) {
            *slot = Some(e);
        }
    }

    fn miss(&mut self, kind: MissKind, k: u64, lateness_ns: i64, generations: u32) {
        let interval = k / self.h;
        self.emit(Event::Miss {
            kind,
            t: k as f64 * self.ts,
            sample: k,
            interval,
            lateness_ns,
            generations,
        });
    }

    fn receive_plans(&mut self, k: u64, start_ns: i64) {
        // Empty or disconnected alike: nothing to install now.
        while let Ok(mut msg) = self.links.plan_rx.try_recv() {
            let due_ns = start_ns + (msg.fresh_from as f64 * self.ts * 1e9) as i64;
            // Slack is measured at hand-over, not at this (later) sample tick.
            let slack = due_ns - msg.done_ns;
            let on_time = self.applied_k.is_none_or(|a| msg.fresh_from > a);
            self.emit(Event::Plan {
                k: msg.k,
                accepted: on_time,
                slack_ns: slack,
                generations: msg.status.generations,
                rollouts: msg.status.rollouts,
                cost: msg.status.best_cost,
            });
            if on_time {
                self.playback.install(&mut msg.schedule, k);
                self.status = Some(msg.status);
                self.had_plan = true;
            } else {
                self.miss(MissKind::LatePlan, k, -slack, msg.status.generations);
            }
            // Return whichever buffer is now spare; if the pool is full it is dropped here
            // (deallocation, not allocation, and only when buffers were over-provisioned).
            let _ = self.links.recycle_tx.try_send(msg.schedule);
        }
    }

    /// Wall-clock origin of sample 0, shared with the optimizer for its deadlines.
    fn start_ns(&self) -> i64 {
        START_NS.load(Ordering::Relaxed)
    }
}

/// Monotonic time (ns) of sample 0; set once when the servo loop starts.
pub static START_NS: std::sync::atomic::AtomicI64 = std::sync::atomic::AtomicI64::new(0);

impl Outer for AsyncMpc {
    fn reference_mode(&self) -> ReferenceMode {
        match self.spec.setpoint {
            SetpointKind::Hold => ReferenceMode::Hold,
            SetpointKind::Acceleration => ReferenceMode::Acceleration,
        }
    }

    fn sample(&mut self, k: u64, t: f64, meas: &Measurement, servo: &Servo) -> Setpoint {
        let start_ns = self.start_ns();
        self.receive_plans(k, start_ns);
        self.playback.advance(k);
        let kc = k / self.h;
        if self.last_boundary != Some(kc) {
            self.last_boundary = Some(kc);
            self.snap.k = k;
            self.snap.t = t;
            realign(&self.spec, meas, servo, &mut self.snap.x);
            self.snap.tau_prev = servo.last_command();
            self.playback.commit(k, self.h as usize, &mut self.snap);
            match self.links.snap_tx.try_send(self.snap) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => self.miss(MissKind::OptimizerBusy, k, 0, 0),
                Err(TrySendError::Disconnected(_)) => self.miss(MissKind::OptimizerBusy, k, 0, 0),
            }
        }
        self.applied_k = Some(k);
        match self.playback.planned(k) {
            Some(v) => {
                self.exhausted = false;
                self.playback.applied(v);
                Setpoint::Values(v)
            }
            None if self.had_plan => {
                if !self.exhausted {
                    // Logged once per stretch, counted per sample by the logger's stats.
                    let g = self.status.map(|s| s.generations).unwrap_or(0);
                    self.miss(MissKind::PlanExhausted, k, 0, g);
                }
                self.exhausted = true;
                match self.on_exhausted {
                    ExhaustedAction::Hold => Setpoint::Freeze,
                    ExhaustedAction::ZeroTorque => Setpoint::Off,
                }
            }
            // Before the first plan: hold the initial setpoint (the commitment of the first
            // interval is "hold", exactly as on the virtual clock).
            None => Setpoint::Values(self.playback.value_at(k)),
        }
    }

    fn columns(&self) -> Vec<String> {
        status_columns(self.inputs)
    }

    fn values(&self, row: &mut Row) {
        let sp = self.playback.last();
        status_values(self.status, &sp[..self.inputs.min(MAX_AXES)], row);
    }

    fn take_event(&mut self) -> Option<Event> {
        self.queue.iter_mut().find_map(|s| s.take())
    }
}

/// Settings of the optimizer thread.
#[derive(Debug, Clone, Copy)]
pub struct OptimizerTiming {
    /// T_s (s).
    pub ts: f64,
    /// H.
    pub h: u64,
    /// Stop this long before the interval's end (s).
    pub margin: f64,
    /// Generation cap per interval.
    pub max_generations: Option<u32>,
    /// Test hook: sleep before each interval (s) ...
    pub delay: f64,
    /// ... whose boundary is at or after this time (s).
    pub delay_after: f64,
    /// Test hook: die at the first boundary at or after this time (s).
    pub fail_after: Option<f64>,
}

/// The optimizer thread's loop: plan every snapshot until its deadline, hand it over.
/// Returns when the servo side hangs up or `stop` is raised.
pub fn optimizer_loop(
    mut planner: Planner,
    links: OptimizerLinks,
    timing: OptimizerTiming,
    stop: Arc<AtomicU8>,
) {
    // The Instant and the raw monotonic clock are the same clock on Linux; pair them once.
    let origin_instant = Instant::now();
    let origin_ns = now_ns();
    let plan_len = planner.plan_len();
    while let Ok(mut snap) = links.snap_rx.recv() {
        // Plan for the newest boundary only.
        while let Ok(s) = links.snap_rx.try_recv() {
            snap = s;
        }
        if stop.load(Ordering::Relaxed) != 0 {
            break;
        }
        if timing.fail_after.is_some_and(|t| snap.t >= t) {
            // The test hook for a dying thread: the supervisor must stop the rig safely.
            panic!("optimizer thread: fail_optimizer_after test hook");
        }
        if timing.delay > 0.0 && snap.t >= timing.delay_after {
            std::thread::sleep(Duration::from_secs_f64(timing.delay));
        }
        let start_ns = START_NS.load(Ordering::Relaxed);
        let fresh_from = snap.k + timing.h;
        let deadline_ns = start_ns + ((fresh_from as f64 * timing.ts - timing.margin) * 1e9) as i64;
        let deadline =
            origin_instant + Duration::from_nanos((deadline_ns - origin_ns).max(0) as u64);
        let mut limits = Limits::deadline(deadline);
        if let Some(k) = timing.max_generations {
            limits = limits.with_max_generations(k);
        }
        let mut buf = links
            .recycle_rx
            .try_recv()
            .unwrap_or_else(|_| Schedule::with_capacity(plan_len, MAX_AXES));
        let status = planner.plan(&snap, &limits, &mut buf);
        let msg = PlanMsg {
            schedule: buf,
            status,
            k: snap.k,
            fresh_from,
            done_ns: now_ns(),
        };
        if links.plan_tx.send(msg).is_err() {
            break;
        }
    }
}
