//! What the real-time threads tell the logger: events pushed into a preallocated
//! single-producer ring (rtrb) and drained off the real-time path.
//!
//! Invariant: pushing never blocks or allocates; when the ring is full the event is
//! dropped and counted, so a stalled logger can never stall the servo.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use evompc_drivers::{Command, DriverError};

use crate::telemetry::Row;

/// Durations of one servo tick's phases (ns).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickTimes {
    /// Wake-up latency: actual wake time minus the scheduled one.
    pub wake_ns: i64,
    /// Driver read.
    pub read_ns: i64,
    /// Filters, setpoint, law, saturation (and the MPC's playback).
    pub compute_ns: i64,
    /// Driver write.
    pub write_ns: i64,
}

/// Why the MPC's plan did not take effect as scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissKind {
    /// A plan arrived after its first new sample had started; it was discarded.
    LatePlan,
    /// The optimizer was still busy at an interval boundary; that interval was skipped.
    OptimizerBusy,
    /// No plan covered the sample: the safe action took over.
    PlanExhausted,
}

impl MissKind {
    /// Name used in the deadline-miss log.
    pub fn as_str(self) -> &'static str {
        match self {
            MissKind::LatePlan => "late_plan",
            MissKind::OptimizerBusy => "optimizer_busy",
            MissKind::PlanExhausted => "plan_exhausted",
        }
    }
}

/// Why the servo loop ended.
#[derive(Debug, Clone, PartialEq)]
pub enum StopReason {
    /// The requested duration elapsed.
    Duration,
    /// SIGTERM or SIGINT.
    Signal(&'static str),
    /// The driver failed.
    Fault(DriverError),
    /// The control law produced a non-finite command.
    NonFinite,
    /// Another thread died.
    Internal(&'static str),
}

/// One event from the real-time side.
#[derive(Debug, Clone)]
pub enum Event {
    /// A tick's timing.
    Tick(TickTimes),
    /// A tick woke more than one period late; `missed` cycles were skipped.
    Overrun {
        /// Time since start (s).
        t: f64,
        /// Tick index of the late wake-up.
        tick: u64,
        /// Cycles skipped.
        missed: u64,
        /// Lateness (ns).
        late_ns: i64,
        /// The previous tick's phase times.
        times: TickTimes,
    },
    /// A telemetry row.
    Row(Row),
    /// A plan reached the servo.
    Plan {
        /// Interval boundary sample it was planned at.
        k: u64,
        /// Whether it took effect (else it came late).
        accepted: bool,
        /// Deadline minus arrival (ns); negative when late.
        slack_ns: i64,
        /// Generations done.
        generations: u32,
        /// Rollouts done.
        rollouts: u32,
        /// Best J.
        cost: f64,
    },
    /// A deadline miss of the MPC.
    Miss {
        /// What kind.
        kind: MissKind,
        /// Time since start (s).
        t: f64,
        /// Sample index.
        sample: u64,
        /// Interval index (sample / H).
        interval: u64,
        /// Lateness (ns), where one applies.
        lateness_ns: i64,
        /// Generations of the plan involved.
        generations: u32,
    },
    /// The driver faulted and was reopened and re-armed.
    Reconnected {
        /// Time of the fault (s).
        t: f64,
        /// The fault.
        cause: DriverError,
        /// Attempts it took.
        attempts: u32,
        /// Seconds without control.
        outage: f64,
    },
    /// The servo loop ended; the actuator has been commanded safe.
    Stopped {
        /// Time since start (s).
        t: f64,
        /// Why.
        reason: StopReason,
        /// The last command the driver accepted (zero after a safe stop).
        last_command: Command,
    },
}

/// The producer end with its drop counter.
pub struct EventSink {
    tx: rtrb::Producer<Event>,
    dropped: Arc<AtomicU64>,
}

impl EventSink {
    /// Wraps a ring producer; `dropped` counts events lost to a full ring.
    pub fn new(tx: rtrb::Producer<Event>, dropped: Arc<AtomicU64>) -> Self {
        EventSink { tx, dropped }
    }
    /// Pushes without blocking; counts the event as dropped if the ring is full.
    #[inline]
    pub fn push(&mut self, e: Event) {
        if self.tx.push(e).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}
