//! What the control loop reports: [`Event`]s pushed into an [`EventSink`]. The daemon's
//! sink is a preallocated single-producer ring (rtrb) drained by the logger thread off the
//! real-time path; the simulator's consumes them inline.
//!
//! Invariant: events are fixed-size values, and [`RingSink::push`] never blocks or
//! allocates; when the ring is full the event is dropped and counted, so a stalled logger
//! can never stall the servo.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use evompc_drivers::{Command, DriverError};

use crate::outer::Notice;
use crate::servo::estimator::EstimatorFault;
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
    /// The plan-health policy's declared safe law was "stop".
    PlanHealth,
    /// An output (telemetry, deadline log) could not be written, e.g. a full disk.
    Output,
    /// The servo thread was held off for this long (s), past `[daemon] stall_stop`.
    Stall(f64),
    /// The board no longer answers within the servo period (`[driver] slow_link`
    /// refuses it, or no longer period fits).
    SlowLink {
        /// Its mean time per tick over the last window (s).
        board_s: f64,
        /// The servo period then in force (s).
        period_s: f64,
    },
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
    /// The servo thread was held off for longer than `[daemon] stall_after`: nothing was
    /// integrated across the gap, and the safe command is in force until the outer
    /// controller is realigned (or, past `stall_stop`, the run stops).
    Stall {
        /// Time of the tick that found the gap (s).
        t: f64,
        /// The gap since the previous tick (s).
        gap_s: f64,
        /// Whether it was past the stop bound.
        stopped: bool,
        /// How long the tick before the gap waited on the board (its read and write, s):
        /// most of the gap when a slow board, not the scheduler, made it.
        board_s: f64,
    },
    /// The board's time no longer fit the servo period: from the next sample boundary the
    /// servo runs at `period_s` (`[driver] slow_link = "slow-down"`).
    Slowed {
        /// Time of the tick that decided it (s).
        t: f64,
        /// The board's mean time per tick over the last window (s).
        board_s: f64,
        /// The new servo period (s).
        period_s: f64,
    },
    /// A telemetry row.
    Row(Row),
    /// What the outer controller reported (plans, misses, a plan-health alarm).
    Notice(Notice),
    /// The driver faulted at run time; the actuator was commanded safe and the link was
    /// handed to the supervisor to reopen.
    Fault {
        /// Time of the fault (s).
        t: f64,
        /// The fault.
        cause: DriverError,
    },
    /// The driver faulted and was reopened and re-armed.
    Reconnected {
        /// Time control resumed (s).
        t: f64,
        /// Attempts it took.
        attempts: u32,
        /// Seconds without control.
        outage: f64,
    },
    /// The state estimator diverged: it restarted from the measurement, and the filters
    /// stand in for it during its hold-off.
    Estimator {
        /// Time of the tick that found it (s).
        t: f64,
        /// Why.
        fault: EstimatorFault,
        /// Divergences so far in the run.
        fallbacks: u64,
    },
    /// A serial board's link counters, about once a second and at the end.
    Link(evompc_drivers::LinkCounters),
    /// The servo loop ended; the actuator has been commanded safe.
    Stopped {
        /// Time since start (s).
        t: f64,
        /// Why it stopped.
        reason: StopReason,
        /// The last command the driver accepted (zero after a safe stop).
        last_command: Command,
    },
}

/// Where the loop's events go.
pub trait EventSink: Send {
    /// Takes one event. Must not block or allocate.
    fn push(&mut self, e: Event);
}

/// The daemon's sink: the producer end of the event ring, with its drop counter.
pub struct RingSink {
    tx: rtrb::Producer<Event>,
    dropped: Arc<AtomicU64>,
}

impl RingSink {
    /// Wraps a ring producer; `dropped` counts events lost to a full ring.
    pub fn new(tx: rtrb::Producer<Event>, dropped: Arc<AtomicU64>) -> Self {
        RingSink { tx, dropped }
    }
}

impl EventSink for RingSink {
    /// Pushes without blocking; counts the event as dropped if the ring is full.
    #[inline]
    fn push(&mut self, e: Event) {
        if self.tx.push(e).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}
