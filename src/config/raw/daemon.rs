//! `[daemon]` as the file says it.

use serde::Deserialize;
use toml::Spanned;

use super::{ExhaustedAction, NonNegative, Positive, RtPolicy, SafeLaw};

/// A SCHED_FIFO priority, 0..=99 (0: normal scheduling).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(try_from = "u8")]
pub struct RtPriority(pub u8);

impl TryFrom<u8> for RtPriority {
    type Error = String;
    fn try_from(v: u8) -> Result<Self, String> {
        if v <= 99 {
            Ok(RtPriority(v))
        } else {
            Err(format!(
                "must be a SCHED_FIFO priority in 0..=99 (0: none), got {v}"
            ))
        }
    }
}

/// `[daemon]`: the real-time run.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDaemon {
    /// SCHED_FIFO priority of the servo thread (1..=99); 0 = normal scheduling.
    pub servo_priority: Option<RtPriority>,
    /// SCHED_FIFO priority of the optimizer thread; 0 = normal scheduling.
    pub optimizer_priority: Option<Spanned<RtPriority>>,
    /// CPU to pin the servo thread to.
    pub servo_cpu: Option<usize>,
    /// CPU to pin the optimizer thread to.
    pub optimizer_cpu: Option<usize>,
    /// `mlockall` at start.
    pub lock_memory: Option<bool>,
    /// Safe action when the plan runs out.
    #[serde(default)]
    pub on_plan_exhausted: ExhaustedAction,
    /// Deadline-miss log (JSON lines).
    pub deadline_log: Option<String>,
    /// Seconds between summary lines in the log.
    pub summary_interval: Option<Positive>,
    /// Cap on generations per interval (the deadline stops the search otherwise).
    pub max_generations: Option<u32>,
    /// Test hook: the optimizer sleeps this long (s) before each interval ...
    pub optimizer_delay: Option<NonNegative>,
    /// ... from this time (s) on.
    pub optimizer_delay_after: Option<NonNegative>,
    /// Test hook: the optimizer thread dies (panics) at the first interval from this
    /// time (s) on, to exercise the safe stop on a dead thread.
    pub fail_optimizer_after: Option<NonNegative>,
    /// Stop after this long (s); default: run until a signal.
    pub duration: Option<Positive>,
    /// Scheduling policy of the optimizer thread when it has a priority.
    #[serde(default)]
    pub optimizer_policy: RtPolicy,
    /// CPUs the optimizer thread may run on (a set; `optimizer_cpu` is one CPU).
    pub optimizer_cpus: Option<Spanned<Vec<usize>>>,
    /// Plan health: consecutive intervals without an on-time plan before the fallback
    /// (0 disables the policy).
    pub max_bad_intervals: Option<u32>,
    /// Plan health: the safe law then in force.
    pub fallback: Option<Spanned<SafeLaw>>,
    /// A gap between two servo ticks longer than this (s) is a stall.
    pub stall_after: Option<Spanned<Positive>>,
    /// A gap longer than this (s) stops the run safely.
    pub stall_stop: Option<Spanned<Positive>>,
    /// Share of each optimizer slice a real-time optimizer may compute (0 < d ≤ 0.9).
    pub optimizer_duty: Option<Spanned<Positive>>,
    /// Length of one optimizer slice (s): computing, then yielding the rest.
    pub optimizer_slice: Option<Spanned<Positive>>,
}
