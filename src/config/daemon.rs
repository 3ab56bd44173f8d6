//! `[daemon]`: priorities, CPUs, the deadline-miss log, stall bounds, the optimizer's
//! real-time duty, and the plan-health policy, validated into [`DaemonSpec`].

use super::{
    raw, Board, ConfigError, ControllerSpec, DriverSpec, LawSpec, PathBuf, RawConfig, RtPolicy,
    SafeLaw, ServoSpec, Source, Timing,
};

/// The real-time daemon's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonSpec {
    /// SCHED_FIFO priority of the servo thread, if any.
    pub servo_priority: Option<u8>,
    /// Real-time priority of the optimizer thread, if any (below the servo's).
    pub optimizer_priority: Option<u8>,
    /// Its policy.
    pub optimizer_policy: RtPolicy,
    /// CPU pinning of the servo thread.
    pub servo_cpu: Option<usize>,
    /// CPUs the optimizer thread may run on (empty: any).
    pub optimizer_cpus: Vec<usize>,
    /// `mlockall` at start.
    pub lock_memory: bool,
    /// Deadline-miss log path.
    pub deadline_log: Option<PathBuf>,
    /// Seconds between summary lines.
    pub summary_interval: f64,
    /// Cap on generations per interval.
    pub max_generations: Option<u32>,
    /// Test hook: optimizer sleep before each interval (s) ...
    pub optimizer_delay: f64,
    /// ... for intervals from this time (s) on.
    pub optimizer_delay_after: f64,
    /// Test hook: the optimizer thread dies at this time (s).
    pub fail_optimizer_after: Option<f64>,
    /// A gap between two servo ticks longer than this (s) is a stall.
    pub stall_after: f64,
    /// A gap longer than this (s) stops the run safely (exit 7).
    pub stall_stop: f64,
    /// A real-time optimizer computes at most this share of every slice, then sleeps for
    /// the rest, so normal-priority work on its CPU (the board's tty and USB kernel
    /// threads among it) waits at most one slice.
    pub optimizer_duty: f64,
    /// The slice (s).
    pub optimizer_slice: f64,
}

/// Servo periods in the default stall bound.
pub const STALL_AFTER_PERIODS: f64 = 10.0;

/// Default gap that stops the run (s).
pub const STALL_STOP_DEFAULT: f64 = 1.0;

/// Default share of each slice a real-time optimizer computes.
pub const OPTIMIZER_DUTY_DEFAULT: f64 = 0.75;

/// Default optimizer slice (s).
pub const OPTIMIZER_SLICE_DEFAULT: f64 = 0.002;

pub(super) fn daemon_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    timing: &Timing,
    driver: &DriverSpec,
) -> Result<DaemonSpec, ConfigError> {
    let d = &raw.daemon;
    let (stall_after, stall_stop) = stall_bounds(d, src, timing, driver)?;
    let (optimizer_duty, optimizer_slice) = optimizer_slices(d, src, timing.servo_period)?;
    // 0 means "no real-time priority", which is also the default.
    let servo_priority = d.servo_priority.map(|v| v.0).filter(|&v| v > 0);
    // Measured under load (docs/daemon.md): at normal priority a starved optimizer had 32
    // of 659 plans on time, at SCHED_FIFO below the servo 741 of 750. So by default it
    // runs 10 below the servo; `optimizer_priority = 0` asks for normal scheduling.
    let optimizer_priority = match &d.optimizer_priority {
        Some(p) => Some(p.get_ref().0).filter(|&v| v > 0),
        None => servo_priority
            .map(|s| s.saturating_sub(10))
            .filter(|&v| v > 0),
    };
    if let (Some(o), Some(s), Some(span)) =
        (optimizer_priority, servo_priority, &d.optimizer_priority)
    {
        if o >= s {
            return Err(src.at(
                span,
                "daemon.optimizer_priority",
                format!("must be below servo_priority ({s}): the servo preempts the optimizer, never the reverse"),
            ));
        }
    }
    let mut optimizer_cpus: Vec<usize> = d.optimizer_cpu.into_iter().collect();
    if let Some(set) = &d.optimizer_cpus {
        if d.optimizer_cpu.is_some() {
            return Err(src.at(
                set,
                "daemon.optimizer_cpus",
                "give optimizer_cpu or optimizer_cpus, not both",
            ));
        }
        if set.get_ref().is_empty() {
            return Err(src.at(set, "daemon.optimizer_cpus", "needs at least one CPU"));
        }
        optimizer_cpus = set.get_ref().clone();
    }
    Ok(DaemonSpec {
        servo_priority,
        optimizer_priority,
        optimizer_policy: d.optimizer_policy.into(),
        servo_cpu: d.servo_cpu,
        optimizer_cpus,
        lock_memory: d.lock_memory.unwrap_or(true),
        deadline_log: d.deadline_log.as_ref().map(PathBuf::from),
        summary_interval: d.summary_interval.map(|v| v.0).unwrap_or(10.0),
        max_generations: d.max_generations,
        optimizer_delay: d.optimizer_delay.map(|v| v.0).unwrap_or(0.0),
        optimizer_delay_after: d.optimizer_delay_after.map(|v| v.0).unwrap_or(0.0),
        fail_optimizer_after: d.fail_optimizer_after.map(|v| v.0),
        stall_after,
        stall_stop,
        optimizer_duty,
        optimizer_slice,
    })
}

/// `stall_after` and `stall_stop`: a stall must be told from an ordinary overrun (more
/// than two periods), and seen before the board's own watchdog trips, or the first thing
/// the rig knows of it is a motor cut by the board. By default it is ten servo periods or
/// half a sample period, whichever is longer: a shorter gap cannot skip a sample, so the
/// outer loop's timeline holds, and the servo accounts for it as for any overrun.
pub(super) fn stall_bounds(
    d: &raw::RawDaemon,
    src: &Source<'_>,
    timing: &Timing,
    driver: &DriverSpec,
) -> Result<(f64, f64), ConfigError> {
    let servo_period = timing.servo_period;
    let watchdog = match &driver.board {
        Board::Odrive(o) => Some(o.watchdog_timeout),
        Board::Sim => None,
    };
    let default = (STALL_AFTER_PERIODS * servo_period).max(0.5 * timing.sample_period());
    let default = watchdog.map_or(default, |w| default.min(0.5 * w));
    let after = match &d.stall_after {
        Some(v) => {
            let a = v.get_ref().0;
            if a < 2.0 * servo_period {
                return Err(src.at(
                    v,
                    "daemon.stall_after",
                    format!("must be at least two servo periods ({} s), got {a} s: a shorter gap is an ordinary overrun", 2.0 * servo_period),
                ));
            }
            if let Some(w) = watchdog.filter(|&w| a >= w) {
                return Err(src.at(
                    v,
                    "daemon.stall_after",
                    format!("must be below the board's watchdog_timeout ({w} s), got {a} s: the board would cut the motor before the daemon saw the stall"),
                ));
            }
            a
        }
        None => default.max(2.0 * servo_period),
    };
    let stop = match &d.stall_stop {
        Some(v) if v.get_ref().0 <= after => {
            return Err(src.at(
                v,
                "daemon.stall_stop",
                format!(
                    "must be longer than stall_after ({after} s), got {} s",
                    v.get_ref().0
                ),
            ))
        }
        Some(v) => v.get_ref().0,
        None => STALL_STOP_DEFAULT.max(2.0 * after),
    };
    Ok((after, stop))
}

/// `optimizer_duty` and `optimizer_slice`: how a real-time optimizer shares its CPU.
pub(super) fn optimizer_slices(
    d: &raw::RawDaemon,
    src: &Source<'_>,
    servo_period: f64,
) -> Result<(f64, f64), ConfigError> {
    let duty = match &d.optimizer_duty {
        Some(v) if v.get_ref().0 > MAX_OPTIMIZER_DUTY => {
            return Err(src.at(
                v,
                "daemon.optimizer_duty",
                format!(
                    "must be in (0, {MAX_OPTIMIZER_DUTY}], got {}: {}",
                    v.get_ref().0,
                    RT_BUDGET_WHY
                ),
            ))
        }
        Some(v) => v.get_ref().0,
        None => OPTIMIZER_DUTY_DEFAULT,
    };
    let slice = match &d.optimizer_slice {
        Some(v) if !(servo_period..=MAX_OPTIMIZER_SLICE).contains(&v.get_ref().0) => {
            return Err(src.at(
                v,
                "daemon.optimizer_slice",
                format!(
                    "must be between the servo period ({servo_period} s) and {MAX_OPTIMIZER_SLICE} s, got {} s: \
                     normal-priority work on the optimizer's CPU (the board's tty and USB) waits up to one slice",
                    v.get_ref().0
                ),
            ))
        }
        Some(v) => v.get_ref().0,
        None => OPTIMIZER_SLICE_DEFAULT.max(servo_period),
    };
    Ok((duty, slice))
}

/// Largest share of its CPU a real-time optimizer thread may take: with the servo's
/// share, inside the kernel's RT budget.
pub const MAX_OPTIMIZER_DUTY: f64 = RT_RUNTIME_SHARE - SERVO_RT_SHARE;

/// Longest optimizer slice (s).
pub const MAX_OPTIMIZER_SLICE: f64 = 0.01;

const RT_BUDGET_WHY: &str = "Linux gives real-time threads at most sched_rt_runtime_us (95 %) of a CPU per second and then freezes all of them, the servo too; the optimizer must leave the servo and the kernel room on its CPU";

/// A real-time optimizer runs until each deadline, and Linux lets real-time threads have
/// at most `sched_rt_runtime_us` (95 % by default) of a CPU per second before it freezes
/// every real-time thread on that CPU — the servo's too, if it shares it — for the rest of
/// the second. So at a real-time priority the search must leave a tenth of every T_c idle.
pub(super) fn check_rt_optimizer(
    src: &Source<'_>,
    daemon: &DaemonSpec,
    controller: &ControllerSpec,
    timing: &Timing,
) -> Result<(), ConfigError> {
    let (Some(prio), ControllerSpec::Mpc(m)) = (daemon.optimizer_priority, controller) else {
        return Ok(());
    };
    let tc = timing.sample_period() * f64::from(m.interval);
    if m.deadline_margin >= 0.1 * tc - 1e-12 {
        return Ok(());
    }
    let msg = format!(
        "with the optimizer at real-time priority {prio}, must be at least 10 % of T_c = {tc} s \
         ({} s), got {} s: a search that fills its CPU trips the kernel's RT throttling, which \
         freezes the servo too; raise it, or set [daemon] optimizer_priority = 0",
        0.1 * tc,
        m.deadline_margin
    );
    Err(src.key("mpc.deadline_margin", msg))
}

/// The real-time budget of a CPU: Linux's default `sched_rt_runtime_us` /
/// `sched_rt_period_us`. Past it every real-time thread on the CPU is frozen for the rest
/// of the second, the servo with them.
pub const RT_RUNTIME_SHARE: f64 = 0.95;

/// What the servo's ticks may take of a CPU beside an optimizer (measured p99 tick is
/// about 2 % of a 1 ms period; this leaves room for a slow driver).
pub const SERVO_RT_SHARE: f64 = 0.1;

/// A real-time optimizer computes at most `optimizer_duty` of each slice per thread; with
/// islands, as many threads share the optimizer's CPUs. Their share plus the servo's must
/// stay inside the kernel's RT budget on every CPU, or RT throttling freezes the servo.
pub(super) fn check_rt_budget(
    src: &Source<'_>,
    daemon: &DaemonSpec,
    controller: &ControllerSpec,
) -> Result<(), ConfigError> {
    let (Some(_), ControllerSpec::Mpc(m)) = (daemon.optimizer_priority, controller) else {
        return Ok(());
    };
    let threads = m.threads.max(1);
    let per_cpu = match daemon.optimizer_cpus.len() {
        0 => 1,
        cpus => threads.div_ceil(cpus),
    };
    let load = per_cpu as f64 * daemon.optimizer_duty + SERVO_RT_SHARE;
    if load <= RT_RUNTIME_SHARE + 1e-12 {
        return Ok(());
    }
    let msg = format!(
        "{per_cpu} real-time optimizer thread(s) per CPU at duty {} plus the servo's {SERVO_RT_SHARE} \
         take {load:.2} of a CPU, over the kernel's RT budget of {RT_RUNTIME_SHARE}: RT throttling would \
         freeze the servo; lower optimizer_duty, give more optimizer_cpus or fewer [mpc] threads",
        daemon.optimizer_duty
    );
    Err(src.key("daemon.optimizer_duty", msg))
}

/// `[daemon] max_bad_intervals` and `fallback`: the MPC's plan-health policy.
pub(super) fn plan_health(
    raw: &RawConfig,
    src: &Source<'_>,
    servo: &ServoSpec,
) -> Result<crate::mpc::PlanHealthSpec, ConfigError> {
    let d = &raw.daemon;
    let fallback = d
        .fallback
        .as_ref()
        .map(|f| SafeLaw::from(*f.get_ref()))
        .unwrap_or_default();
    if let (Some(f), LawSpec::Direct) = (&d.fallback, &servo.law) {
        if SafeLaw::from(*f.get_ref()) == SafeLaw::Pd {
            return Err(src.at(f, "daemon.fallback", "\"pd\" needs servo.law = \"pd\""));
        }
    }
    Ok(crate::mpc::PlanHealthSpec {
        max_bad_intervals: d.max_bad_intervals.filter(|&n| n > 0),
        fallback,
    })
}
