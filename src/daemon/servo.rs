//! The servo thread's loop: absolute deadlines (next = start + i·T_servo, slept to with
//! `clock_nanosleep(TIMER_ABSTIME)`) around [`ControlLoop::tick`], overrun detection that
//! counts the missed cycles and skips ahead, the stop request, and the servo's half of a
//! reconnect: after a fault it hands the link to the supervisor through a ring and keeps
//! its period, commanding nothing, until a reopened and armed driver comes back; and the
//! board's time watched as it runs ([`LinkWatch`]), which may lengthen the period from a
//! sample boundary (every `stride` configured periods a tick, each integrating them all)
//! or stop the run safely.
//!
//! Invariant: after start-up nothing here allocates, blocks, logs or does I/O beyond the
//! driver's own; every exit returns through [`ControlLoop::finish`] (actuator safe).

use std::sync::atomic::{AtomicU64, Ordering};

use evompc_drivers::{Driver, DriverError};
use rtrb::{Consumer, Producer};

use super::link_watch::{LinkWatch, Verdict};
use super::signals::{StopState, RUN};
use crate::clock::{now_ns, sleep_until_ns};
use crate::control::{Control, ControlLoop};
use crate::events::{Event, RingSink, StopReason};

/// What the supervisor sends back after a fault.
pub enum Reopened {
    /// A reopened, armed driver after this many attempts.
    Driver(Box<dyn Driver>, u32),
    /// The attempts are used up; the last error.
    GaveUp(DriverError),
}

/// The servo's ends of the reconnect rings.
pub struct ReconnectEnds {
    /// Faulted drivers out, to be closed off the real-time thread.
    pub retire: Producer<Box<dyn Driver>>,
    /// Reopened drivers in.
    pub install: Consumer<Reopened>,
}

/// Runs ticks `0..=last_tick` from monotonic time `start_ns` until a stop; returns why
/// it ended (the actuator has been commanded safe).
pub fn run(
    control: &mut ControlLoop<RingSink>,
    start_ns: i64,
    last_tick: u64,
    shared: &StopState,
    heartbeat: &AtomicU64,
    mut reconnect: Option<&mut ReconnectEnds>,
    watch: &mut LinkWatch,
) -> StopReason {
    let period = control.period();
    let period_ns = (period * 1e9).round() as i64;
    let ticks_per_second = ((1.0 / period).round() as u64).max(1);
    let ratio = control.ratio();
    let mut i: u64 = 0;
    let mut next_link_report = 0;
    let mut pending_stride: Option<u64> = None;
    let mut fault_t: Option<f64> = None;
    loop {
        let scheduled = start_ns + i as i64 * period_ns;
        sleep_until_ns(scheduled);
        let wake = skip_overrun(control, &mut i, now_ns() - scheduled, period_ns, last_tick);
        let t = i.min(last_tick) as f64 * period;
        if shared.stop.load(Ordering::Relaxed) != RUN {
            return control.finish(t, shared.stop_reason());
        }
        if i > last_tick {
            return control.finish(t, StopReason::Duration);
        }
        if let (Some(t0), Some(r)) = (fault_t, reconnect.as_deref_mut()) {
            match r.install.pop() {
                Ok(Reopened::Driver(d, attempts)) => {
                    control.install_driver(d);
                    control.report(Event::Reconnected {
                        t,
                        attempts,
                        outage: t - t0,
                    });
                    fault_t = None;
                }
                Ok(Reopened::GaveUp(e)) => return control.finish(t, StopReason::Fault(e)),
                Err(_) => {
                    // No link: nothing to command, but the period is kept.
                    heartbeat.fetch_add(1, Ordering::Relaxed);
                    i += 1;
                    continue;
                }
            }
        }
        match control.tick(i, wake) {
            Control::Continue => {}
            Control::Fault(e) => {
                let Some(r) = reconnect.as_deref_mut() else {
                    return control.finish(t, StopReason::Fault(e));
                };
                control.report(Event::Fault { t, cause: e });
                if let Some(d) = control.take_driver() {
                    // Capacity for the one outstanding fault: this never fails.
                    let _ = r.retire.push(d);
                }
                fault_t = Some(t);
            }
            Control::Stop(r) => return control.finish(t, r),
        }
        heartbeat.fetch_add(1, Ordering::Relaxed);
        if i >= next_link_report {
            control.report_link();
            next_link_report = i + ticks_per_second;
        }
        if let Some(r) = watch_board(control, watch, t, &mut pending_stride) {
            return control.finish(t, r);
        }
        if i >= last_tick {
            return control.finish(t, StopReason::Duration);
        }
        i = next_tick(i, watch, &mut pending_stride, ratio).min(last_tick);
    }
}

/// The board's time of the tick just run, to the watch: a stride it decides is pending
/// until the next sample boundary; a stop is the reason to finish with.
fn watch_board(
    control: &mut ControlLoop<RingSink>,
    watch: &mut LinkWatch,
    t: f64,
    pending: &mut Option<u64>,
) -> Option<StopReason> {
    let times = control.last_times();
    let period = control.period();
    match watch.observe(times.read_ns + times.write_ns) {
        Verdict::Fits => None,
        Verdict::SlowDown { board_s, stride } => {
            let period_s = period * stride as f64;
            control.report(Event::Slowed {
                t,
                board_s,
                period_s,
            });
            *pending = Some(stride);
            None
        }
        Verdict::Stop { board_s } => {
            let period_s = period * watch.stride() as f64;
            Some(StopReason::SlowLink { board_s, period_s })
        }
    }
}

/// The tick after `i`: the next on the stride's grid, the stride decided last taking
/// effect from the next sample boundary (so every sample still opens on its own tick).
fn next_tick(i: u64, watch: &mut LinkWatch, pending: &mut Option<u64>, ratio: u64) -> u64 {
    let stride = watch.stride();
    let next = (i / stride + 1) * stride;
    if let Some(s) = *pending {
        let boundary = (i / ratio + 1) * ratio;
        if next >= boundary {
            watch.set_stride(s);
            *pending = None;
            return boundary;
        }
    }
    next
}

/// A wake-up `late` ns after tick `i`'s deadline: a whole period or more late skips the
/// cycles slept through (never past the last one, so the run's final sample is always
/// played and recorded, late if need be) and reports the overrun. How late the tick
/// that runs now woke.
fn skip_overrun(
    control: &mut ControlLoop<RingSink>,
    i: &mut u64,
    late: i64,
    period_ns: i64,
    last_tick: u64,
) -> i64 {
    if late < period_ns {
        return late;
    }
    let missed = ((late / period_ns) as u64).min(last_tick.saturating_sub(*i));
    control.report(Event::Overrun {
        t: *i as f64 * control.period(),
        tick: *i,
        missed,
        late_ns: late,
        times: control.last_times(),
    });
    *i += missed;
    late - missed as i64 * period_ns
}
