//! The supervisor, on the main thread while the daemon runs: it feeds systemd's watchdog
//! only while the servo provably makes progress, tells a thread's death (a panic) from
//! its orderly exit, and after a driver fault closes the faulted link, reopens and
//! re-arms the board with backoff (0.2 s doubling to 5 s) and hands it back to the servo
//! through a ring — all the slow, blocking work that must not run on the servo thread.
//!
//! Invariant: only a panic, or a thread that returns while the run goes on, is reported
//! as a death; an exit the daemon asked for (a stop, the servo's end) never is.

use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use evompc_drivers::{Driver, DriverError, DriverSpec};
use rtrb::{Consumer, Producer, RingBuffer};

use super::servo::{ReconnectEnds, Reopened};
use super::signals::StopState;

/// The supervisor's ends of the reconnect rings.
pub struct Reconnector {
    retired: Consumer<Box<dyn Driver>>,
    install: Producer<Reopened>,
    attempts: u32,
    state: Option<Reopening>,
}

struct Reopening {
    attempt: u32,
    next: Instant,
    backoff: Duration,
}

/// Both ends of the reconnect rings, for a driver that reconnects `attempts` times.
pub fn reconnect_rings(attempts: u32) -> (ReconnectEnds, Reconnector) {
    let (retire, retired) = RingBuffer::new(1);
    let (install_tx, install_rx) = RingBuffer::new(1);
    (
        ReconnectEnds {
            retire,
            install: install_rx,
        },
        Reconnector {
            retired,
            install: install_tx,
            attempts,
            state: None,
        },
    )
}

impl Reconnector {
    /// The raw rings, for a caller that reopens drivers itself (tests).
    pub fn into_rings(self) -> (Consumer<Box<dyn Driver>>, Producer<Reopened>) {
        (self.retired, self.install)
    }

    /// One step: take a faulted driver, or make the next attempt when it is due.
    /// `now_t` is the loop's time for arming.
    pub fn step(&mut self, spec: &DriverSpec, now_t: f64, stopping: bool) {
        if let Ok(old) = self.retired.pop() {
            // Closing first: serial devices are opened exclusively.
            drop(old);
            self.state = Some(Reopening {
                attempt: 0,
                next: Instant::now() + Duration::from_millis(200),
                backoff: Duration::from_millis(200),
            });
        }
        let Some(st) = self.state.as_mut() else {
            return;
        };
        if stopping || Instant::now() < st.next {
            return;
        }
        st.attempt += 1;
        let result = match evompc_drivers::reopen(spec) {
            Some(Ok(mut d)) => match d.arm(now_t) {
                Ok(()) => Ok(d),
                Err(e) => {
                    let _ = d.safe_stop(now_t);
                    Err(e)
                }
            },
            Some(Err(e)) => Err(e),
            None => Err(DriverError::new(
                evompc_drivers::ErrorKind::Setup,
                "this driver does not reconnect",
            )),
        };
        match result {
            Ok(d) => {
                let _ = self.install.push(Reopened::Driver(d, st.attempt));
                self.state = None;
            }
            Err(e) if st.attempt >= self.attempts => {
                let _ = self.install.push(Reopened::GaveUp(e));
                self.state = None;
            }
            Err(e) => {
                tracing::warn!("reconnect attempt {} failed: {e}", st.attempt);
                st.backoff = (st.backoff * 2).min(Duration::from_secs(5));
                st.next = Instant::now() + st.backoff;
            }
        }
    }
}

/// A watched thread panicked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{0} thread panicked")]
pub struct Panicked(pub &'static str);

/// A thread the supervisor watches.
pub struct Watched<T> {
    /// For messages.
    pub name: &'static str,
    handle: Option<JoinHandle<T>>,
    result: Option<T>,
}

impl<T> Watched<T> {
    /// Watches `handle`.
    pub fn new(name: &'static str, handle: JoinHandle<T>) -> Self {
        Watched {
            name,
            handle: Some(handle),
            result: None,
        }
    }

    /// Joins the thread if it has ended: `Err` if it panicked.
    pub fn poll(&mut self) -> Result<(), Panicked> {
        if self.handle.as_ref().is_some_and(|h| h.is_finished()) {
            return self.join();
        }
        Ok(())
    }

    /// Waits for the thread: `Err` if it panicked.
    pub fn join(&mut self) -> Result<(), Panicked> {
        match self.handle.take().map(|h| h.join()) {
            Some(Ok(v)) => {
                self.result = Some(v);
                Ok(())
            }
            Some(Err(_)) => Err(Panicked(self.name)),
            None => Ok(()),
        }
    }

    /// Whether it has been joined.
    pub fn ended(&self) -> bool {
        self.handle.is_none()
    }

    /// What it returned, once joined.
    pub fn take(&mut self) -> Option<T> {
        self.result.take()
    }
}

/// Feeds systemd's watchdog only while the servo's heartbeat keeps advancing, and says
/// so while it does not: a servo thread held off for longer than `[daemon] stall_after`
/// gets no ping (systemd then kills and restarts the unit, whose start arms nothing
/// before the board is safe) and one warning from this thread, which may still run.
pub struct Watchdog {
    every: Option<Duration>,
    stall_after: Duration,
    beat: u64,
    beat_changed: Instant,
    last_ping: Instant,
    warned: bool,
}

impl Watchdog {
    /// From `WATCHDOG_USEC`, if systemd set it; a heartbeat older than `stall_after` is
    /// a stall.
    pub fn from_env(stall_after: Duration) -> Self {
        Self::new(sd_notify::watchdog_enabled().map(|wd| wd / 2), stall_after)
    }

    /// Pings every `every` (none: no watchdog) while the heartbeat is younger than
    /// `stall_after`.
    pub fn new(every: Option<Duration>, stall_after: Duration) -> Self {
        Watchdog {
            every,
            // The supervisor looks every 20 ms: a shorter bound would see stalls that are not.
            stall_after: stall_after.max(Duration::from_millis(40)),
            beat: 0,
            beat_changed: Instant::now(),
            last_ping: Instant::now(),
            warned: false,
        }
    }

    /// Looks at the heartbeat; pings if due and the servo is not stalled. Returns whether
    /// it pinged.
    pub fn step(&mut self, heartbeat: &AtomicU64) -> bool {
        let beat = heartbeat.load(Ordering::Relaxed);
        let now = Instant::now();
        if beat != self.beat {
            self.beat = beat;
            self.beat_changed = now;
            if std::mem::take(&mut self.warned) {
                tracing::warn!("servo thread ticking again");
            }
        }
        let quiet = now.saturating_duration_since(self.beat_changed);
        let stalled = beat > 0 && quiet > self.stall_after;
        if stalled && !self.warned {
            self.warned = true;
            tracing::error!(
                "servo thread has not ticked for {} ms (stalled): the board's watchdog is the rig's guard until it resumes{}",
                quiet.as_millis(),
                if self.every.is_some() { "; systemd's watchdog is no longer fed" } else { "" }
            );
        }
        let Some(every) = self.every else {
            return false;
        };
        if !stalled && now.saturating_duration_since(self.last_ping) >= every {
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
            self.last_ping = now;
            return true;
        }
        false
    }

    /// Whether the last look found the servo stalled.
    pub fn stalled(&self) -> bool {
        self.warned
    }
}

/// Requests a safe stop for a dead thread; returns the reason to report.
pub fn thread_died(shared: &StopState, why: &'static str) -> &'static str {
    tracing::error!("{why}; stopping safely");
    shared.request_stop();
    why
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_watchdog_is_fed_only_while_the_servo_ticks() {
        let beat = AtomicU64::new(1);
        let mut wd = Watchdog::new(Some(Duration::ZERO), Duration::from_millis(40));
        let mut pings = 0;
        for _ in 0..5 {
            beat.fetch_add(1, Ordering::Relaxed);
            pings += usize::from(wd.step(&beat));
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(pings, 5, "a ticking servo feeds it at every look");
        std::thread::sleep(Duration::from_millis(60));
        assert!(
            !wd.step(&beat),
            "a heartbeat older than stall_after gets no ping"
        );
        assert!(wd.stalled());
        assert!(!wd.step(&beat));
        beat.fetch_add(1, Ordering::Relaxed);
        assert!(wd.step(&beat), "fed again once it ticks");
        assert!(!wd.stalled());
    }
}
