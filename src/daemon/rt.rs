//! Real-time set-up and the absolute-deadline clock: SCHED_FIFO priorities, CPU pinning,
//! `mlockall`, PREEMPT_RT detection, and `clock_nanosleep(CLOCK_MONOTONIC,
//! TIMER_ABSTIME)`.
//!
//! Invariant: every set-up step is optional and never fatal. A step that fails returns a
//! one-line reason that the caller logs once as a warning; the daemon then runs degraded
//! (normal scheduling, unpinned, pageable) rather than not at all.

use std::time::Duration;

use thread_priority::unix::{
    set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
    ThreadSchedulePolicy,
};
use thread_priority::{ThreadPriority, ThreadPriorityValue};

/// What the real-time set-up achieved, reported in the stats JSON.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct RtReport {
    /// The SCHED_FIFO priority in force, if one was set.
    pub priority: Option<u8>,
    /// The CPU the thread is pinned to, if it was pinned.
    pub cpu: Option<usize>,
    /// Why a requested step did not happen.
    pub warnings: Vec<String>,
}

/// Puts the calling thread on SCHED_FIFO at `priority` (1..=99) and pins it to `cpu`.
pub fn setup_current_thread(priority: Option<u8>, cpu: Option<usize>) -> RtReport {
    let mut report = RtReport::default();
    if let Some(p) = priority {
        let result = ThreadPriorityValue::try_from(p)
            .map_err(|e| e.to_string())
            .and_then(|v| {
                set_thread_priority_and_policy(
                    thread_native_id(),
                    ThreadPriority::Crossplatform(v),
                    ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
                )
                .map_err(|e| format!("{e:?}"))
            });
        match result {
            Ok(()) => report.priority = Some(p),
            Err(e) => report.warnings.push(format!(
                "SCHED_FIFO priority {p} refused ({e}); running at normal priority \
                 (grant CAP_SYS_NICE and LimitRTPRIO, see docs/daemon.md)"
            )),
        }
    }
    if let Some(c) = cpu {
        let ids = core_affinity::get_core_ids().unwrap_or_default();
        match ids.into_iter().find(|id| id.id == c) {
            Some(id) if core_affinity::set_for_current(id) => report.cpu = Some(c),
            Some(_) => report
                .warnings
                .push(format!("pinning to CPU {c} refused; running unpinned")),
            None => report
                .warnings
                .push(format!("CPU {c} does not exist here; running unpinned")),
        }
    }
    report
}

/// Locks all current and future pages in memory, so a page fault never stalls the servo.
pub fn lock_memory() -> Result<(), String> {
    // SAFETY: mlockall takes flags only and has no memory-safety preconditions.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(format!(
            "mlockall failed ({}); memory stays pageable (raise LimitMEMLOCK)",
            std::io::Error::last_os_error()
        ))
    }
}

/// Whether the running kernel is PREEMPT_RT.
pub fn kernel_is_preempt_rt() -> bool {
    if let Ok(v) = std::fs::read_to_string("/sys/kernel/realtime") {
        if v.trim() == "1" {
            return true;
        }
    }
    std::fs::read_to_string("/proc/sys/kernel/version")
        .map(|v| v.contains("PREEMPT_RT"))
        .unwrap_or(false)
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

/// A period from nanoseconds, for printing.
pub fn dur(ns: i64) -> Duration {
    Duration::from_nanos(ns.max(0) as u64)
}
