//! The servo thread: an absolute-deadline loop (next = start + i·T_servo, slept to with
//! `clock_nanosleep(TIMER_ABSTIME)`) around [`ServoCore::tick`]: read the driver, filter,
//! take the setpoint of the sample (zero-order hold per T_s), run the inner law, saturate,
//! write, and push timing and telemetry into the event ring.
//!
//! Invariant: after start-up a tick never allocates, blocks, logs or does I/O other than
//! the driver's own; an overrun counts the missed cycles and skips ahead (it never runs
//! them back to back); every exit path — stop request, driver fault, non-finite command,
//! even a panic — commands the actuator safe within the period it happens in.

use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;

use evompc_drivers::{Command, Driver, Measurement, MAX_AXES};

use super::events::{Event, EventSink, StopReason, TickTimes};
use super::rt::{now_ns, sleep_until_ns};
use crate::outer::Outer;
use crate::servo::Servo;
use crate::telemetry::Recorder;

/// Stop request levels shared with the signal handler.
pub const RUN: u8 = 0;
/// SIGTERM / first SIGINT: stop safely, flush, exit 0.
pub const STOP: u8 = 1;
/// Second SIGINT: stop safely now, exit without waiting for the logger.
pub const STOP_NOW: u8 = 2;

/// What a tick decided.
#[derive(Debug, Clone, PartialEq)]
pub enum Control {
    /// Keep going.
    Continue,
    /// The loop must end; the actuator has been commanded safe.
    Stopped(StopReason),
}

/// The servo loop's state, independent of the thread that runs it (tests drive it with
/// a fake clock).
pub struct ServoCore {
    driver: Box<dyn Driver>,
    servo: Servo,
    outer: Box<dyn Outer>,
    recorder: Recorder,
    events: EventSink,
    ratio: u64,
    period: f64,
    meas: Measurement,
    last_sample: Option<u64>,
    stop: Arc<AtomicU8>,
    heartbeat: Arc<AtomicU64>,
    stopped: bool,
    state: [f64; 2 * MAX_AXES],
    inputs: usize,
    last_times: TickTimes,
    reconnect: Option<Reconnect>,
    last_tick: Option<u64>,
}

/// Reopens the driver after a run-time fault.
pub struct Reconnect {
    /// Opens a fresh driver.
    pub open: Box<dyn FnMut() -> Result<Box<dyn Driver>, evompc_drivers::DriverError> + Send>,
    /// Attempts before giving up.
    pub attempts: u32,
}

impl ServoCore {
    /// Assembles the loop.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        driver: Box<dyn Driver>,
        servo: Servo,
        outer: Box<dyn Outer>,
        recorder: Recorder,
        events: EventSink,
        servo_per_sample: u32,
        period: f64,
        stop: Arc<AtomicU8>,
        heartbeat: Arc<AtomicU64>,
    ) -> Self {
        let inputs = driver.inputs();
        ServoCore {
            driver,
            servo,
            outer,
            recorder,
            events,
            ratio: u64::from(servo_per_sample.max(1)),
            period,
            meas: Measurement::default(),
            last_sample: None,
            stop,
            heartbeat,
            stopped: false,
            state: [0.0; 2 * MAX_AXES],
            inputs,
            last_times: TickTimes::default(),
            reconnect: None,
            last_tick: None,
        }
    }

    /// Reopen and re-arm the driver after a fault instead of ending the run.
    pub fn with_reconnect(mut self, r: Reconnect) -> Self {
        self.reconnect = Some(r);
        self
    }

    /// After a driver fault (already safe-stopped): reopen and re-arm with exponential
    /// backoff, 0.2 s doubling to 5 s. Returns the new tick index to resume at, or `None`
    /// when the attempts are used up or a stop was requested.
    fn try_reconnect(
        &mut self,
        cause: &evompc_drivers::DriverError,
        t_fault: f64,
        start_ns: i64,
        period_ns: i64,
    ) -> Option<u64> {
        self.reconnect.as_ref()?;
        // Close the faulted link first: serial devices are opened exclusively.
        self.driver = Box::new(Unplugged(self.inputs));
        let r = self.reconnect.as_mut()?;
        let mut backoff = std::time::Duration::from_millis(200);
        for attempt in 1..=r.attempts {
            let wake = std::time::Instant::now() + backoff;
            while std::time::Instant::now() < wake {
                if self.stop.load(Ordering::Relaxed) != RUN {
                    return None;
                }
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            backoff = (backoff * 2).min(std::time::Duration::from_secs(5));
            let now_t = (now_ns() - start_ns) as f64 * 1e-9;
            let Ok(mut d) = (r.open)() else { continue };
            if d.arm(now_t).is_err() {
                let _ = d.safe_stop(now_t);
                continue;
            }
            self.driver = d;
            self.stopped = false;
            self.servo.reset_filter();
            let i = ((now_ns() - start_ns) / period_ns + 1).max(0) as u64;
            self.events.push(Event::Reconnected {
                t: t_fault,
                cause: cause.clone(),
                attempts: attempt,
                outage: i as f64 * self.period - t_fault,
            });
            return Some(i);
        }
        None
    }

    /// Arms the driver at time `t`.
    pub fn arm(&mut self, t: f64) -> Result<(), evompc_drivers::DriverError> {
        self.driver.arm(t)
    }

    /// The driver (tests inspect its last command).
    pub fn driver(&self) -> &dyn Driver {
        self.driver.as_ref()
    }

    /// Zero torque and disarm, then report the stop. Idempotent.
    pub fn safe_stop(&mut self, t: f64, reason: StopReason) -> Control {
        if !self.stopped {
            self.stopped = true;
            // A zero command first (a board that ignores idle requests still stops
            // pushing), then the driver's own safe stop.
            let _ = self.driver.write(t, &Command::zero(self.inputs));
            let _ = self.driver.safe_stop(t);
            self.events.push(Event::Stopped {
                t,
                reason: reason.clone(),
                last_command: self.driver.last_command(),
            });
        }
        Control::Stopped(reason)
    }

    /// One servo period at tick index `i` (time `i·T_servo`), woken `wake_ns` late.
    pub fn tick(&mut self, i: u64, wake_ns: i64) -> Control {
        let t = i as f64 * self.period;
        match self.stop.load(Ordering::Relaxed) {
            RUN => {}
            _ => return self.safe_stop(t, StopReason::Signal("SIGTERM/SIGINT")),
        }
        let t0 = now_ns();
        if let Err(e) = self.driver.read(t, &mut self.meas) {
            return self.safe_stop(t, StopReason::Fault(e));
        }
        let t1 = now_ns();
        let k = i / self.ratio;
        let t_sample = k as f64 * self.period * self.ratio as f64;
        let at_sample = self.last_sample != Some(k);
        if at_sample {
            self.last_sample = Some(k);
            let sp = self.outer.sample(k, t_sample, &self.meas, &self.servo);
            self.servo.set_setpoint(sp);
            while let Some(e) = self.outer.take_event() {
                self.events.push(e);
            }
        }
        // More than one period since the last tick after an overrun (or a reconnect).
        let steps = self
            .last_tick
            .map(|l| i.saturating_sub(l).clamp(1, u64::from(u32::MAX)) as u32)
            .unwrap_or(1);
        self.last_tick = Some(i);
        let out = self.servo.tick_after(&self.meas, steps);
        if !out.command.torque[..self.inputs]
            .iter()
            .all(|v| v.is_finite())
        {
            return self.safe_stop(t, StopReason::NonFinite);
        }
        let t2 = now_ns();
        if let Err(e) = self.driver.write(t, &out.command) {
            return self.safe_stop(t, StopReason::Fault(e));
        }
        let t3 = now_ns();
        if at_sample {
            let x: &[f64] = match self.driver.plant_state() {
                Some(x) => x,
                None => {
                    self.recorder
                        .state_from_measurement(&self.meas, &self.servo, &mut self.state);
                    &self.state[..2 * self.meas.dof]
                }
            };
            let (row, _) = self.recorder.row(t_sample, x, &out, self.outer.as_ref());
            self.events.push(Event::Row(row));
        }
        self.last_times = TickTimes {
            wake_ns,
            read_ns: t1 - t0,
            compute_ns: t2 - t1,
            write_ns: t3 - t2,
        };
        self.events.push(Event::Tick(self.last_times));
        self.heartbeat.fetch_add(1, Ordering::Relaxed);
        Control::Continue
    }

    /// The absolute-deadline loop from monotonic time `start_ns` until tick `last_tick`
    /// (inclusive) or a stop. Returns why it ended.
    pub fn run(&mut self, start_ns: i64, last_tick: u64) -> StopReason {
        let period_ns = (self.period * 1e9).round() as i64;
        let mut i: u64 = 0;
        loop {
            let scheduled = start_ns + i as i64 * period_ns;
            sleep_until_ns(scheduled);
            let now = now_ns();
            let late = now - scheduled;
            let mut wake = late;
            if late >= period_ns {
                // Skip the cycles we slept through instead of running them back to back.
                let missed = (late / period_ns) as u64;
                self.events.push(Event::Overrun {
                    t: i as f64 * self.period,
                    tick: i,
                    missed,
                    late_ns: late,
                    times: self.last_times,
                });
                i += missed;
                wake = late - missed as i64 * period_ns;
            }
            if i > last_tick {
                return match self.safe_stop(last_tick as f64 * self.period, StopReason::Duration) {
                    Control::Stopped(r) => r,
                    Control::Continue => StopReason::Duration,
                };
            }
            match self.tick(i, wake) {
                Control::Continue => {}
                Control::Stopped(StopReason::Fault(e)) if self.reconnect.is_some() => {
                    match self.try_reconnect(&e, i as f64 * self.period, start_ns, period_ns) {
                        Some(resume) => {
                            i = resume;
                            continue;
                        }
                        None => return StopReason::Fault(e),
                    }
                }
                Control::Stopped(r) => return r,
            }
            if i == last_tick {
                return match self.safe_stop(i as f64 * self.period, StopReason::Duration) {
                    Control::Stopped(r) => r,
                    Control::Continue => StopReason::Duration,
                };
            }
            i += 1;
        }
    }
}

/// Stands in for a closed driver while a reconnect is attempted: every operation fails
/// as lost, and there is nothing to command.
struct Unplugged(usize);

impl Driver for Unplugged {
    fn name(&self) -> &str {
        "unplugged"
    }
    fn dof(&self) -> usize {
        0
    }
    fn inputs(&self) -> usize {
        self.0
    }
    fn arm(&mut self, _: f64) -> Result<(), evompc_drivers::DriverError> {
        Err(UNPLUGGED)
    }
    fn read(&mut self, _: f64, _: &mut Measurement) -> Result<(), evompc_drivers::DriverError> {
        Err(UNPLUGGED)
    }
    fn write(&mut self, _: f64, _: &Command) -> Result<(), evompc_drivers::DriverError> {
        Err(UNPLUGGED)
    }
    fn safe_stop(&mut self, _: f64) -> Result<(), evompc_drivers::DriverError> {
        Ok(())
    }
    fn health(&self) -> evompc_drivers::Health {
        evompc_drivers::Health::Faulted
    }
    fn last_command(&self) -> Command {
        Command::zero(self.0)
    }
}

const UNPLUGGED: evompc_drivers::DriverError = evompc_drivers::DriverError::new(
    evompc_drivers::ErrorKind::Lost,
    "driver closed for reconnect",
);

impl Drop for ServoCore {
    fn drop(&mut self) {
        // Reached on a panic unwinding out of the servo thread, too: the actuator must not
        // be left driving.
        if !self.stopped {
            let _ = self.driver.write(0.0, &Command::zero(self.inputs));
            let _ = self.driver.safe_stop(0.0);
        }
    }
}
