//! The receding-horizon controller with intermittent feedback, as the servo sees it: every
//! T_c = H·T_s it takes the realignment [`Snapshot`], commits the H samples in force, hands
//! the snapshot to a planner through a [`PlanLink`], and between boundaries plays the
//! schedule sample by sample. [`MpcOuter`] is the only implementation of that boundary;
//! the simulator gives it an [`InlineLink`] (plan at once, K generations, virtual clock),
//! the daemon a link to its optimizer thread (deadline-bounded, wall clock).
//!
//! Invariant: after construction nothing here allocates, blocks or does I/O; plans
//! arrive as whole [`Schedule`] buffers that are swapped in and recycled. A plan whose
//! first new sample has already been played is a deadline miss and is discarded: the
//! servo keeps playing the previous plan's tail, then the configured safe action; after
//! too many bad intervals in a row the plan-health policy hands control to a safe law.

use evompc_drivers::{Measurement, MAX_AXES};

use super::planner::{realign, Planner, Schedule, Snapshot, MAX_COMMIT};
use super::search::{Limits, Status};
use super::{ExhaustedAction, MpcSpec, PlanHealthSpec, SafeLaw, SetpointKind};
use crate::outer::{MissKind, Notice, Outer};
use crate::servo::{ReferenceMode, Servo, Setpoint};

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
    /// it arrives before this sample is played.
    pub fresh_from: u64,
    /// Monotonic time (ns) the planner handed it over (0 on the virtual clock).
    pub done_ns: i64,
    /// The tuning revision the planner searched with (0: the file's values).
    pub revision: u32,
}

/// How the servo side reaches a planner. Every method returns at once: the servo thread
/// calls them inside its tick.
pub trait PlanLink: Send {
    /// Hands over a boundary's snapshot; `false` if the planner cannot take it now (still
    /// busy with the previous one, or gone).
    fn submit(&mut self, snap: &Snapshot) -> bool;
    /// A finished plan, if one is in.
    fn poll(&mut self) -> Option<PlanMsg>;
    /// Returns a schedule buffer for reuse.
    fn recycle(&mut self, schedule: Schedule);
    /// Lock-step runs only (a virtual clock over a threaded planner): waits until the
    /// plan of the last submitted snapshot is in. Real-time links return at once.
    fn settle(&mut self) {}
}

/// Plans on the calling thread at submission, with K cycles: the virtual clock's planner.
pub struct InlineLink {
    planner: Planner,
    limits: Limits,
    spare: Option<Schedule>,
    ready: Option<PlanMsg>,
}

impl InlineLink {
    /// Plans with `generations` cycles per interval.
    pub fn new(planner: Planner, generations: u32) -> Self {
        let spare = Schedule::with_capacity(planner.plan_len(), planner.spec().blocks.len());
        let limits =
            Limits::generations(generations).with_max_rollouts(planner.spec().rollout_budget);
        InlineLink {
            planner,
            limits,
            spare: Some(spare),
            ready: None,
        }
    }

    /// The planner (experiments trace its predictions).
    pub fn planner_mut(&mut self) -> &mut Planner {
        &mut self.planner
    }
}

impl PlanLink for InlineLink {
    fn submit(&mut self, snap: &Snapshot) -> bool {
        let mut schedule = self.spare.take().unwrap_or_else(|| {
            Schedule::with_capacity(self.planner.plan_len(), self.planner.spec().blocks.len())
        });
        let status = self.planner.plan(snap, &self.limits, &mut schedule);
        self.ready = Some(PlanMsg {
            schedule,
            status,
            k: snap.k,
            fresh_from: snap.k + u64::from(self.planner.spec().interval),
            done_ns: 0,
            revision: 0,
        });
        true
    }
    fn poll(&mut self) -> Option<PlanMsg> {
        self.ready.take()
    }
    fn recycle(&mut self, schedule: Schedule) {
        self.spare = Some(schedule);
    }
}

/// The servo side of the MPC: which schedule is in force at each sample, and what is
/// committed for the next interval. Plans arrive as whole [`Schedule`] buffers that are
/// swapped in (never copied or allocated).
#[derive(Debug, Clone)]
pub struct Playback {
    active: Schedule,
    pending: Schedule,
    has_pending: bool,
    last_sp: [f64; MAX_AXES],
    inputs: usize,
}

impl Playback {
    /// Playback for plans of up to `capacity` samples of `inputs` values; until the first
    /// plan the setpoint is held at zero.
    pub fn new(capacity: usize, inputs: usize) -> Self {
        Playback {
            active: Schedule::with_capacity(capacity, inputs),
            pending: Schedule::with_capacity(capacity, inputs),
            has_pending: false,
            last_sp: [0.0; MAX_AXES],
            inputs,
        }
    }

    /// Promotes the pending plan once sample `k` reaches its start.
    pub fn advance(&mut self, k: u64) {
        if self.has_pending && k >= self.pending.start {
            std::mem::swap(&mut self.active, &mut self.pending);
            self.has_pending = false;
        }
    }

    /// The planned value for sample `k`, if a plan covers it.
    pub fn planned(&self, k: u64) -> Option<[f64; MAX_AXES]> {
        let src = if self.has_pending && k >= self.pending.start {
            self.pending.at(k)
        } else {
            self.active.at(k)
        }?;
        let mut v = self.last_sp;
        v[..self.inputs].copy_from_slice(src);
        Some(v)
    }

    /// The value for sample `k`: planned, else the last one held.
    pub fn value_at(&self, k: u64) -> [f64; MAX_AXES] {
        self.planned(k).unwrap_or(self.last_sp)
    }

    /// Records the setpoint actually applied at the current sample.
    pub fn applied(&mut self, sp: [f64; MAX_AXES]) {
        self.last_sp = sp;
    }

    /// The setpoint applied last.
    pub fn last(&self) -> [f64; MAX_AXES] {
        self.last_sp
    }

    /// Fills a snapshot's base input and its `h` committed samples from sample `k` on.
    pub fn commit(&self, k: u64, h: usize, snap: &mut Snapshot) {
        snap.u_prev = self.last_sp;
        for j in 0..h.min(MAX_COMMIT) {
            snap.committed[j] = self.value_at(k + j as u64);
        }
    }

    /// Installs `plan` by swapping buffers; `plan` then holds the buffer to recycle.
    pub fn install(&mut self, plan: &mut Schedule, now_k: u64) {
        std::mem::swap(&mut self.pending, plan);
        self.has_pending = true;
        self.advance(now_k);
    }

    /// Forgets every plan (they were made for a timeline that a stall broke); the
    /// values held from now on are `held`.
    pub fn clear(&mut self, held: [f64; MAX_AXES]) {
        self.active.len = 0;
        self.pending.len = 0;
        self.has_pending = false;
        self.last_sp = held;
    }

    /// The end (exclusive) of the sample range the plans cover.
    pub fn covered_until(&self) -> u64 {
        let a = self.active.end();
        if self.has_pending {
            a.max(self.pending.end())
        } else {
            a
        }
    }
}

/// Counts consecutive intervals without an on-time plan and decides the fallback.
#[derive(Debug, Clone)]
struct Health {
    spec: PlanHealthSpec,
    bad: u32,
    fresh_plan: bool,
    fallen_back: Option<SafeLaw>,
}

impl Health {
    /// Called at every boundary after the first: was the interval that just ended served
    /// by a plan that arrived in time? Returns the law to fall back to, once.
    fn interval_ended(&mut self) -> Option<SafeLaw> {
        if std::mem::take(&mut self.fresh_plan) {
            self.bad = 0;
        } else {
            self.bad = self.bad.saturating_add(1);
        }
        match self.spec.max_bad_intervals {
            Some(max) if self.bad >= max && self.fallen_back.is_none() => {
                self.fallen_back = Some(self.spec.fallback);
                self.fallen_back
            }
            _ => None,
        }
    }
}

/// The MPC as an outer controller: the interval boundary, playback, misses and plan
/// health, over any [`PlanLink`].
pub struct MpcOuter {
    spec: MpcSpec,
    h: u64,
    ts: f64,
    link: Box<dyn PlanLink>,
    playback: Playback,
    snap: Snapshot,
    status: Option<Status>,
    applied_k: Option<u64>,
    first_start: Option<u64>,
    exhausted: bool,
    last_boundary: Option<u64>,
    origin_ns: Option<i64>,
    health: Health,
    queue: [Option<Notice>; 4],
    inputs: usize,
    /// The tuning revision of the plan in force, and whether telemetry carries it.
    revision: u32,
    revision_column: bool,
    /// Set by [`Outer::resync`] at this sample: no plan made at an earlier boundary is
    /// taken, and the servo commands the safe command until one made later is in.
    resync_at: Option<u64>,
}

impl MpcOuter {
    /// The controller for `spec` at sample period `ts`, planning through `link`; plans
    /// hold up to `plan_len` samples.
    pub fn new(spec: &MpcSpec, ts: f64, plan_len: usize, link: Box<dyn PlanLink>) -> Self {
        let inputs = spec.blocks.len();
        MpcOuter {
            h: u64::from(spec.interval),
            ts,
            link,
            playback: Playback::new(plan_len, inputs),
            snap: Snapshot::empty(),
            status: None,
            applied_k: None,
            first_start: None,
            exhausted: false,
            last_boundary: None,
            origin_ns: None,
            health: Health {
                spec: spec.health,
                bad: 0,
                fresh_plan: false,
                fallen_back: None,
            },
            queue: Default::default(),
            inputs,
            revision: 0,
            revision_column: false,
            resync_at: None,
            spec: spec.clone(),
        }
    }

    /// Telemetry gets a `tuning` column: the console's revision of the tunable keys the
    /// plan in force was searched with (0: the file's values), so a retuning shows in
    /// the rows from the interval it took effect in.
    pub fn with_revision_column(mut self) -> Self {
        self.revision_column = true;
        self
    }

    /// The status of the plan in force.
    pub fn status(&self) -> Option<Status> {
        self.status
    }

    fn emit(&mut self, n: Notice) {
        if let Some(slot) = self.queue.iter_mut().find(|s| s.is_none()) {
            *slot = Some(n);
        }
    }

    fn miss(&mut self, kind: MissKind, k: u64, lateness_ns: i64, generations: u32) {
        self.emit(Notice::Miss {
            kind,
            t: k as f64 * self.ts,
            sample: k,
            interval: k / self.h,
            lateness_ns,
            generations,
        });
    }

    fn receive(&mut self, k: u64) {
        while let Some(mut msg) = self.link.poll() {
            let slack_ns = self
                .origin_ns
                .map(|o| o + (msg.fresh_from as f64 * self.ts * 1e9) as i64 - msg.done_ns)
                .unwrap_or(0);
            // A plan searched from a state measured before a stall is as stale as a late one.
            let stale = self.resync_at.is_some_and(|r| msg.k < r);
            let on_time = !stale && self.applied_k.is_none_or(|a| msg.fresh_from > a);
            self.emit(Notice::Plan {
                k: msg.k,
                accepted: on_time,
                slack_ns,
                generations: msg.status.generations,
                rollouts: msg.status.rollouts,
                cost: msg.status.best_cost,
            });
            if on_time {
                self.first_start.get_or_insert(msg.schedule.start);
                self.playback.install(&mut msg.schedule, k);
                self.status = Some(msg.status);
                self.revision = msg.revision;
                self.health.fresh_plan = true;
                self.resync_at = None;
            } else {
                self.miss(MissKind::LatePlan, k, -slack_ns, msg.status.generations);
            }
            self.link.recycle(msg.schedule);
        }
    }

    /// Realigns, commits and hands the snapshot over; returns whether it was taken.
    fn boundary(&mut self, k: u64, t: f64, meas: &Measurement, servo: &Servo) -> bool {
        if k > 0 {
            if let Some(law) = self.health.interval_ended() {
                self.emit(Notice::Fallback {
                    t,
                    sample: k,
                    bad_intervals: self.health.bad,
                    law,
                });
                return false;
            }
        }
        self.snap.k = k;
        self.snap.t = t;
        realign(&self.spec, meas, servo, &mut self.snap.x);
        self.snap.tau_prev = servo.last_command();
        self.playback.commit(k, self.h as usize, &mut self.snap);
        self.snap.deadline_ns = self.origin_ns.map(|o| {
            o + (((k + self.h) as f64 * self.ts - self.spec.deadline_margin) * 1e9) as i64
        });
        let taken = self.link.submit(&self.snap);
        if !taken {
            self.miss(MissKind::OptimizerBusy, k, 0, 0);
        }
        taken
    }

    fn fallback_setpoint(law: SafeLaw) -> Setpoint {
        match law {
            SafeLaw::Hold => Setpoint::Freeze,
            SafeLaw::Pd => Setpoint::Regulate([0.0; MAX_AXES]),
            SafeLaw::ZeroTorque | SafeLaw::Stop => Setpoint::Off,
        }
    }
}

impl Outer for MpcOuter {
    fn reference_mode(&self) -> ReferenceMode {
        match self.spec.setpoint {
            SetpointKind::Hold => ReferenceMode::Hold,
            SetpointKind::Acceleration => ReferenceMode::Acceleration,
        }
    }

    fn start(&mut self, origin_ns: i64) {
        self.origin_ns = Some(origin_ns);
    }

    fn sample(&mut self, k: u64, t: f64, meas: &Measurement, servo: &Servo) -> Setpoint {
        if let Some(law) = self.health.fallen_back {
            return Self::fallback_setpoint(law);
        }
        self.receive(k);
        self.playback.advance(k);
        let kc = k / self.h;
        if self.last_boundary != Some(kc) {
            self.last_boundary = Some(kc);
            if self.boundary(k, t, meas, servo) {
                // On the virtual clock the plan is in by now; in real time this finds
                // nothing yet and the plan is picked up at a later sample.
                self.link.settle();
                self.receive(k);
            }
            if let Some(law) = self.health.fallen_back {
                return Self::fallback_setpoint(law);
            }
        }
        self.applied_k = Some(k);
        if self.resync_at.is_some() {
            return Setpoint::Off;
        }
        match self.playback.planned(k) {
            Some(v) => {
                self.exhausted = false;
                self.playback.applied(v);
                Setpoint::Values(v)
            }
            // Samples before the first plan's start are the first interval's commitment.
            None if self.first_start.is_some_and(|s| k >= s) => {
                if !self.exhausted {
                    // Logged once per stretch, counted per stretch by the logger's stats.
                    let g = self.status.map(|s| s.generations).unwrap_or(0);
                    self.miss(MissKind::PlanExhausted, k, 0, g);
                }
                self.exhausted = true;
                match self.spec.on_exhausted {
                    ExhaustedAction::Hold => Setpoint::Freeze,
                    ExhaustedAction::ZeroTorque => Setpoint::Off,
                }
            }
            // Before the first plan: hold the initial setpoint.
            None => Setpoint::Values(self.playback.value_at(k)),
        }
    }

    fn halt(&self) -> bool {
        self.health.fallen_back == Some(SafeLaw::Stop)
    }

    fn columns(&self) -> Vec<String> {
        let mut c = vec![
            "alpha".to_string(),
            "cost".to_string(),
            "generations".to_string(),
            "rollouts".to_string(),
        ];
        if self.inputs == 1 {
            c.push("setpoint".into());
        } else {
            c.extend((1..=self.inputs).map(|i| format!("setpoint{i}")));
        }
        if self.revision_column {
            c.push("tuning".into());
        }
        c
    }

    fn values(&self, push: &mut dyn FnMut(f64)) {
        let s = self.status;
        push(s.map(|s| s.alpha).unwrap_or(f64::NAN));
        push(s.map(|s| s.best_cost).unwrap_or(f64::NAN));
        push(s.map(|s| f64::from(s.generations)).unwrap_or(0.0));
        push(s.map(|s| f64::from(s.rollouts)).unwrap_or(0.0));
        let sp = self.playback.last();
        sp[..self.inputs.min(MAX_AXES)]
            .iter()
            .for_each(|v| push(*v));
        if self.revision_column {
            push(f64::from(self.revision));
        }
    }

    fn take_notice(&mut self) -> Option<Notice> {
        self.queue.iter_mut().find_map(|s| s.take())
    }

    fn resync(&mut self, k: u64) {
        self.resync_at = Some(k);
        self.applied_k = Some(k);
        // An acceleration plan restarts from rest (φ̈_d = 0 committed); a held reference
        // stays where it was.
        let held = match self.spec.setpoint {
            SetpointKind::Acceleration => [0.0; MAX_AXES],
            SetpointKind::Hold => self.playback.last(),
        };
        self.playback.clear(held);
        self.exhausted = false;
        // The stall has a bound of its own; it does not also count against plan health.
        self.health.bad = 0;
        self.health.fresh_plan = false;
    }

    fn synced(&self) -> bool {
        self.resync_at.is_none()
    }
}
