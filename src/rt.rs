//! Real-time set-up: SCHED_FIFO/SCHED_RR priorities, CPU pinning (one CPU or a set),
//! `mlockall`, PREEMPT_RT detection. The clock itself is [`crate::clock`].
//!
//! A leaf: the daemon's threads and the optimizer's islands both place themselves with
//! it, so it imports nothing of the crate.
//!
//! Invariant: every set-up step is optional and never fatal. A step that fails returns a
//! one-line reason that the caller logs once as a warning; the daemon then runs degraded
//! (normal scheduling, unpinned, pageable) rather than not at all.

use thread_priority::unix::{
    set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
    ThreadSchedulePolicy,
};
use thread_priority::{ThreadPriority, ThreadPriorityValue};

/// A real-time scheduling policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RtPolicy {
    /// SCHED_FIFO: runs until it blocks or a higher priority preempts it.
    #[default]
    Fifo,
    /// SCHED_RR: SCHED_FIFO with a time slice among equal priorities.
    Rr,
}

/// What the real-time set-up achieved, reported in the stats JSON.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct RtReport {
    /// The real-time priority in force, if one was set.
    pub priority: Option<u8>,
    /// Its policy ("fifo" or "rr").
    pub policy: Option<&'static str>,
    /// The CPUs the thread may run on, if it was pinned.
    pub cpus: Vec<usize>,
    /// Why a requested step did not happen.
    pub warnings: Vec<String>,
}

/// Puts the calling thread on `policy` at `priority` (1..=99) and restricts it to `cpus`
/// (all CPUs if empty).
pub fn setup_current_thread(priority: Option<u8>, policy: RtPolicy, cpus: &[usize]) -> RtReport {
    let mut report = RtReport::default();
    let (rt_policy, name) = match policy {
        RtPolicy::Fifo => (RealtimeThreadSchedulePolicy::Fifo, "SCHED_FIFO"),
        RtPolicy::Rr => (RealtimeThreadSchedulePolicy::RoundRobin, "SCHED_RR"),
    };
    if let Some(p) = priority {
        let result = ThreadPriorityValue::try_from(p)
            .map_err(|e| e.to_string())
            .and_then(|v| {
                set_thread_priority_and_policy(
                    thread_native_id(),
                    ThreadPriority::Crossplatform(v),
                    ThreadSchedulePolicy::Realtime(rt_policy),
                )
                .map_err(|e| format!("{e:?}"))
            });
        match result {
            Ok(()) => {
                report.priority = Some(p);
                report.policy = Some(if name == "SCHED_RR" { "rr" } else { "fifo" });
            }
            Err(e) => report.warnings.push(format!(
                "{name} priority {p} refused ({e}); running at normal priority \
                 (grant CAP_SYS_NICE and LimitRTPRIO, see docs/daemon.md)"
            )),
        }
    }
    if !cpus.is_empty() {
        match pin(cpus) {
            Ok(()) => report.cpus = cpus.to_vec(),
            Err(w) => report.warnings.push(w),
        }
    }
    report
}

fn pin(cpus: &[usize]) -> Result<(), String> {
    let present = core_affinity::get_core_ids().unwrap_or_default();
    if let Some(c) = cpus.iter().find(|c| !present.iter().any(|id| id.id == **c)) {
        return Err(format!("CPU {c} does not exist here; running unpinned"));
    }
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET write inside it, and
    // sched_setaffinity reads exactly size_of::<cpu_set_t>() bytes of it.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(format!(
            "pinning to CPUs {cpus:?} refused ({}); running unpinned",
            std::io::Error::last_os_error()
        ))
    }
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
    // uname, not /proc/sys/kernel/version: the unit's ProcSubset=pid hides /proc/sys.
    // SAFETY: uname fills the zeroed struct it is given; its fields are NUL-terminated.
    unsafe {
        let mut u: libc::utsname = std::mem::zeroed();
        if libc::uname(&mut u) != 0 {
            return false;
        }
        std::ffi::CStr::from_ptr(u.version.as_ptr())
            .to_string_lossy()
            .contains("PREEMPT_RT")
    }
}

/// The calling thread's scheduling: policy, priority and the CPUs it may run on, so that
/// helper threads (the optimizer's islands) can be given the same.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Placement {
    policy: libc::c_int,
    priority: libc::c_int,
    /// The CPUs the thread may run on.
    pub cpus: Vec<usize>,
}

/// Reads the calling thread's [`Placement`].
pub fn current_placement() -> Placement {
    // SAFETY: sched_getscheduler/sched_getparam/sched_getaffinity on the calling thread
    // (pid 0) write only into the zeroed plain-data structs they are given.
    unsafe {
        let policy = libc::sched_getscheduler(0).max(libc::SCHED_OTHER);
        let mut param: libc::sched_param = std::mem::zeroed();
        let priority = if libc::sched_getparam(0, &mut param) == 0 {
            param.sched_priority
        } else {
            0
        };
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        let mut cpus = Vec::new();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0 {
            for c in 0..libc::CPU_SETSIZE as usize {
                if libc::CPU_ISSET(c, &set) {
                    cpus.push(c);
                }
            }
        }
        Placement {
            policy,
            priority,
            cpus,
        }
    }
}

/// Gives the calling thread `like`'s policy and priority and pins it to `cpu`. Returns
/// what it did, or why a step was refused (the thread then keeps what it had).
pub fn place_current_thread(like: &Placement, cpu: Option<usize>) -> Result<String, String> {
    let mut done = Vec::new();
    if like.policy != libc::SCHED_OTHER {
        let param = libc::sched_param {
            sched_priority: like.priority,
        };
        // SAFETY: sched_setscheduler on the calling thread reads the param it is given.
        if unsafe { libc::sched_setscheduler(0, like.policy, &param) } != 0 {
            return Err(format!(
                "real-time priority {} refused ({})",
                like.priority,
                std::io::Error::last_os_error()
            ));
        }
        done.push(format!("priority {}", like.priority));
    }
    if let Some(c) = cpu {
        pin(&[c])?;
        done.push(format!("CPU {c}"));
    }
    Ok(if done.is_empty() {
        "normal scheduling, unpinned".into()
    } else {
        done.join(", ")
    })
}
