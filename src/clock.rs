//! The clocks a loop runs on: [`Clock::Monotonic`] (the daemon: `CLOCK_MONOTONIC`, and
//! absolute sleeps with `clock_nanosleep(TIMER_ABSTIME)`) and [`Clock::Virtual`] (the
//! simulator: time is the tick index times T_servo, and phase timings read zero so that a
//! run is a pure function of its configuration and seed).

/// Which clock a loop reads for its phase timings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clock {
    /// The wall clock (monotonic).
    Monotonic,
    /// Simulated time: no wall-clock input at all.
    Virtual,
}

impl Clock {
    /// Now, in nanoseconds (always 0 on the virtual clock).
    #[inline]
    pub fn now_ns(self) -> i64 {
        match self {
            Clock::Monotonic => now_ns(),
            Clock::Virtual => 0,
        }
    }
}

/// Monotonic time in nanoseconds since an arbitrary origin (CLOCK_MONOTONIC).
#[inline]
pub fn now_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    // time_t and c_long are 32-bit on some targets: the casts are not no-ops there.
    #[allow(clippy::unnecessary_cast)]
    let ns = ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64;
    ns
}

/// Sleeps until the absolute monotonic time `deadline_ns`, resuming after signals.
#[inline]
pub fn sleep_until_ns(deadline_ns: i64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        // EINTR: a signal arrived; the deadline is absolute, so sleeping again is exact.
        if rc != libc::EINTR {
            break;
        }
    }
}
