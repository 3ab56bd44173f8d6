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
        }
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
        let at_sample = self.last_sample != Some(k);
        if at_sample {
            self.last_sample = Some(k);
            let sp = self.outer.sample(
                k,
                k as f64 * self.period * self.ratio as f64,
                &self.meas,
                &self.servo,
            );
            self.servo.set_setpoint(sp);
            while let Some(e) = self.outer.take_event() {
                self.events.push(e);
            }
        }
        let out = self.servo.tick(&self.meas);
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
            let (row, _) = self.recorder.row(
                k as f64 * self.period * self.ratio as f64,
                x,
                &out,
                self.outer.as_ref(),
            );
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
