//! The control loop's tick, the one implementation that the simulator and the daemon
//! share: read the driver, take the outer controller's setpoint at each T_s sample
//! (zero-order hold), run the servo's inner law, refuse a non-finite command, write, and
//! report a telemetry row per sample and the tick's phase times as [`Event`]s.
//!
//! What differs between the two is outside: the simulator calls [`ControlLoop::tick`]
//! for consecutive tick indices on the [`Clock::Virtual`] clock; the daemon's servo
//! thread calls it on absolute deadlines of the [`Clock::Monotonic`] clock and may skip
//! indices after an overrun (the tick accounts for the time that really passed).
//!
//! Invariant: after [`ControlLoop::new`] a tick never allocates, blocks, logs or does I/O
//! other than the driver's own; every way out of the loop ([`ControlLoop::finish`], a
//! fault, a non-finite command, a plan-health stop, even a panic through `Drop`)
//! commands the actuator safe within the tick it happens in.

use evompc_drivers::{Driver, DriverError, Measurement, MAX_AXES};

use crate::clock::Clock;
use crate::events::{Event, EventSink, StopReason, TickTimes};
use crate::outer::Outer;
use crate::servo::Servo;
use crate::telemetry::{Recorder, Summary, SummaryStats};

/// What a tick decided.
#[derive(Debug, Clone, PartialEq)]
pub enum Control {
    /// Keep going.
    Continue,
    /// The driver failed; the actuator has been commanded safe. The caller either ends
    /// the run ([`ControlLoop::finish`]) or hands the link over for a reconnect
    /// ([`ControlLoop::take_driver`]).
    Fault(DriverError),
    /// The loop must end for this reason; the actuator has been commanded safe.
    Stop(StopReason),
}

/// How the loop treats a gap between two ticks, when the servo thread was held off (a
/// higher-priority hog, `SIGSTOP`, a VM pause) for longer than an ordinary overrun.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StallSpec {
    /// A gap of more than this many servo periods is a stall: nothing is integrated
    /// across it, and the loop commands the safe command until the state is re-read and
    /// the outer controller is realigned ([`Outer::synced`]).
    pub after_ticks: u64,
    /// A gap of more than this many periods ends the run with a safe stop.
    pub stop_ticks: Option<u64>,
}

impl StallSpec {
    /// No stall detection: the virtual clock never skips a tick.
    pub const NEVER: StallSpec = StallSpec {
        after_ticks: u64::MAX,
        stop_ticks: None,
    };
}

/// The parts of a closed loop, assembled once by the composition root (`app`).
pub struct ControlLoop<E: EventSink> {
    driver: Option<Box<dyn Driver>>,
    servo: Servo,
    outer: Box<dyn Outer>,
    recorder: Recorder,
    events: E,
    clock: Clock,
    ratio: u64,
    period: f64,
    inputs: usize,
    meas: Measurement,
    state: [f64; 2 * MAX_AXES],
    last_sample: Option<u64>,
    last_tick: Option<u64>,
    last_times: TickTimes,
    safe: bool,
    summary: SummaryStats,
    stall: StallSpec,
    /// Since a stall or a reconnect: the safe command until the outer controller is
    /// realigned to a state read after it.
    recovering: bool,
}

impl<E: EventSink> ControlLoop<E> {
    /// A loop at `period` seconds per tick, `servo_per_sample` ticks per T_s.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        driver: Box<dyn Driver>,
        servo: Servo,
        outer: Box<dyn Outer>,
        recorder: Recorder,
        events: E,
        clock: Clock,
        period: f64,
        servo_per_sample: u32,
    ) -> Self {
        let inputs = driver.inputs();
        let summary = SummaryStats::new(inputs, recorder.layout());
        ControlLoop {
            driver: Some(driver),
            servo,
            outer,
            recorder,
            events,
            clock,
            ratio: u64::from(servo_per_sample.max(1)),
            period,
            inputs,
            meas: Measurement::default(),
            state: [0.0; 2 * MAX_AXES],
            last_sample: None,
            last_tick: None,
            last_times: TickTimes::default(),
            safe: true,
            summary,
            stall: StallSpec::NEVER,
            recovering: false,
        }
    }

    /// Detects stalls as `stall` says (the daemon's wall clock).
    pub fn with_stall(mut self, stall: StallSpec) -> Self {
        self.stall = stall;
        self
    }

    /// On the wall clock: tick 0 is at monotonic time `origin_ns` (the outer controller
    /// derives its deadlines from it).
    pub fn start(&mut self, origin_ns: i64) {
        self.outer.start(origin_ns);
    }

    /// Arms the driver at time `t`.
    pub fn arm(&mut self, t: f64) -> Result<(), DriverError> {
        let d = self.driver.as_mut().ok_or(UNPLUGGED)?;
        d.arm(t)?;
        self.safe = false;
        Ok(())
    }

    /// The last sample index played, if any.
    pub fn last_sample(&self) -> Option<u64> {
        self.last_sample
    }

    /// The servo period (s).
    pub fn period(&self) -> f64 {
        self.period
    }

    /// Servo periods per sample.
    pub fn ratio(&self) -> u64 {
        self.ratio
    }

    /// The driver, if the loop has one (tests inspect its last command).
    pub fn driver(&self) -> Option<&dyn Driver> {
        self.driver.as_deref()
    }

    /// The phase times of the last tick (the deadline-miss log reports them on overrun).
    pub fn last_times(&self) -> TickTimes {
        self.last_times
    }

    /// Pushes an event from the loop's runner (overruns, reconnects).
    pub fn report(&mut self, e: Event) {
        self.events.push(e);
    }

    /// Task error and torque statistics over the samples so far, spanning `duration`.
    pub fn summary(&self, duration: f64) -> Summary {
        self.summary.finish(duration)
    }

    /// The event sink (the simulator reads its rows back).
    pub fn sink_mut(&mut self) -> &mut E {
        &mut self.events
    }

    /// The plant's safe command, then the driver's own safe stop. Idempotent; errors are ignored
    /// because there is nothing safer left to do.
    fn command_safe(&mut self, t: f64) {
        if self.safe {
            return;
        }
        self.safe = true;
        if let Some(d) = self.driver.as_mut() {
            // The safe command first (a board that ignores idle requests still stops
            // pushing), then the driver's own safe stop.
            let _ = d.write(t, &self.servo.safe_command());
            let _ = d.safe_stop(t);
        }
    }

    /// Reports the board's link counters, if it has a link.
    pub fn report_link(&mut self) {
        if let Some(c) = self.driver.as_ref().and_then(|d| d.link_counters()) {
            self.events.push(Event::Link(c));
        }
    }

    /// Ends the run at time `t`: actuator safe, then the stop reported.
    pub fn finish(&mut self, t: f64, reason: StopReason) -> StopReason {
        self.command_safe(t);
        self.report_link();
        let last_command = self
            .driver
            .as_ref()
            .map(|d| d.last_command())
            .unwrap_or(self.servo.safe_command());
        self.events.push(Event::Stopped {
            t,
            reason: reason.clone(),
            last_command,
        });
        reason
    }

    /// Takes the faulted driver out of the loop (already commanded safe) so that another
    /// thread can close and reopen it; the loop then has no link until
    /// [`ControlLoop::install_driver`].
    pub fn take_driver(&mut self) -> Option<Box<dyn Driver>> {
        self.command_safe(0.0);
        self.driver.take()
    }

    /// Installs a reopened, armed driver; the velocity filters start afresh, and the loop
    /// recovers as after a stall: nothing integrated across the outage, the safe command
    /// until the outer controller is realigned.
    pub fn install_driver(&mut self, d: Box<dyn Driver>) {
        self.driver = Some(d);
        self.servo.reset_filter();
        self.safe = false;
        self.recovering = true;
        self.last_tick = None;
        if let Some(k) = self.last_sample {
            self.outer.resync(k + 1);
        }
    }

    /// Rows for samples `from..to`, from the state read at time `t` (late by the
    /// difference to each sample's own time), with `out` as the tick's output.
    fn rows(&mut self, from: u64, to: u64, t: f64, out: &crate::servo::TickOutput) {
        let Some(driver) = self.driver.as_ref() else {
            return;
        };
        let x: &[f64] = match driver.plant_state() {
            Some(x) => x,
            None => {
                let n =
                    self.recorder
                        .state_from_measurement(&self.meas, &self.servo, &mut self.state);
                &self.state[..n]
            }
        };
        for j in from..to {
            let tj = (j * self.ratio) as f64 * self.period;
            let (row, err) =
                self.recorder
                    .row(tj, t - tj, x, out, &self.servo, self.outer.as_ref());
            self.summary.add(err, &out.command.torque[..self.inputs], x);
            self.events.push(Event::Row(row));
        }
    }

    /// A gap of `gap` ticks before sample `k`: past `stall.after_ticks` it is a stall,
    /// logged, with the outer controller resynchronised; past `stall.stop_ticks` it
    /// stops the run safely, the gap's samples still getting their rows (late, the safe
    /// command). The tick's answer when it stops.
    fn on_gap(&mut self, gap: u64, k: u64, t: f64) -> Option<Control> {
        if gap <= self.stall.after_ticks {
            return None;
        }
        let stalled = gap as f64 * self.period;
        let board_s = (self.last_times.read_ns + self.last_times.write_ns) as f64 * 1e-9;
        if self.stall.stop_ticks.is_some_and(|s| gap > s) {
            self.command_safe(t);
            let out = self.servo.tick_recovering(&self.meas, 1);
            if let Some(p) = self.last_sample {
                self.last_sample = Some(k);
                self.rows(p + 1, k + 1, t, &out);
            }
            self.events.push(Event::Stall {
                t,
                gap_s: stalled,
                stopped: true,
                board_s,
            });
            return Some(Control::Stop(StopReason::Stall(stalled)));
        }
        self.events.push(Event::Stall {
            t,
            gap_s: stalled,
            stopped: false,
            board_s,
        });
        self.recovering = true;
        self.outer.resync(k);
        None
    }

    /// Opens sample `k`: the outer controller's setpoint for it, its notices forwarded.
    /// True when the plan-health policy halts the run (the safe command is then in force).
    fn open_sample(&mut self, k: u64, t_sample: f64, t: f64) -> bool {
        self.last_sample = Some(k);
        let sp = self.outer.sample(k, t_sample, &self.meas, &self.servo);
        self.servo.set_setpoint(sp);
        while let Some(n) = self.outer.take_notice() {
            self.events.push(Event::Notice(n));
        }
        if self.outer.halt() {
            self.command_safe(t);
            return true;
        }
        false
    }

    /// One servo period at tick index `i` (time `i·T_servo`), woken `wake_ns` late.
    pub fn tick(&mut self, i: u64, wake_ns: i64) -> Control {
        let t = i as f64 * self.period;
        let Some(driver) = self.driver.as_mut() else {
            return Control::Fault(UNPLUGGED);
        };
        let t0 = self.clock.now_ns();
        if let Err(e) = driver.read(t, &mut self.meas) {
            self.command_safe(t);
            return Control::Fault(e);
        }
        let t1 = self.clock.now_ns();
        let gap = self.last_tick.map(|l| i.saturating_sub(l)).unwrap_or(1);
        let k = i / self.ratio;
        if let Some(stop) = self.on_gap(gap, k, t) {
            return stop;
        }
        // A sample's nominal time: the tick that opens it may be a later one after an
        // overrun skipped cycles; with consecutive ticks this is exactly `t`.
        let t_sample = (k * self.ratio) as f64 * self.period;
        let at_sample = self.last_sample != Some(k);
        // More than one period since the last tick after an overrun (or a reconnect).
        let steps = gap.clamp(1, u64::from(u32::MAX)) as u32;
        self.last_tick = Some(i);
        // While recovering, the references come from the state just read (before the outer
        // controller realigns to them) and the command is the safe one.
        let recovering_out = self
            .recovering
            .then(|| self.servo.tick_recovering(&self.meas, steps));
        let skipped_from = self.last_sample.map(|p| p + 1).filter(|&p| p < k);
        if at_sample && self.open_sample(k, t_sample, t) {
            return Control::Stop(StopReason::PlanHealth);
        }
        let out = match recovering_out {
            Some(out) => {
                if self.outer.synced() {
                    self.recovering = false;
                }
                out
            }
            None => self.servo.tick_after(&self.meas, steps),
        };
        if let Some((fault, fallbacks)) = self.servo.take_estimator_alarm() {
            self.events.push(Event::Estimator {
                t,
                fault,
                fallbacks,
            });
        }
        if !out.command.torque[..self.inputs]
            .iter()
            .all(|v| v.is_finite())
        {
            self.command_safe(t);
            return Control::Stop(StopReason::NonFinite);
        }
        let t2 = self.clock.now_ns();
        let Some(driver) = self.driver.as_mut() else {
            return Control::Fault(UNPLUGGED);
        };
        if let Err(e) = driver.write(t, &out.command) {
            self.command_safe(t);
            return Control::Fault(e);
        }
        let t3 = self.clock.now_ns();
        if at_sample {
            // Samples an overrun or a stall skipped still get their rows: written now,
            // from the state read now, and marked late by how much.
            self.rows(skipped_from.unwrap_or(k), k + 1, t, &out);
        }
        self.last_times = TickTimes {
            wake_ns,
            read_ns: t1 - t0,
            compute_ns: t2 - t1,
            write_ns: t3 - t2,
        };
        self.events.push(Event::Tick(self.last_times));
        Control::Continue
    }
}

/// The loop's answer while it has no driver (between a fault and a reconnect).
const UNPLUGGED: DriverError = DriverError::new(
    evompc_drivers::ErrorKind::Lost,
    "no driver: the link is being reopened",
);

impl<E: EventSink> Drop for ControlLoop<E> {
    fn drop(&mut self) {
        // Reached on a panic unwinding out of the servo thread, too: the actuator must not
        // be left driving.
        self.command_safe(0.0);
    }
}
