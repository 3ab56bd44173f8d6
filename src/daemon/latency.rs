//! `evompc latency`: the servo's timing loop alone (absolute deadlines, the same sleep and
//! real-time set-up), recording how late each wake-up is, so a lab PC can be qualified the
//! way cyclictest does before a rig is connected.

use hdrhistogram::Histogram;
use serde_json::{json, Value};

use crate::clock::{now_ns, sleep_until_ns};
use crate::rt::RtPolicy;
use crate::rt::{self, RtReport};

/// The result of a latency run.
pub struct LatencyReport {
    /// Loop period (s).
    pub period: f64,
    /// Wake-up latencies (ns).
    pub hist: Histogram<u64>,
    /// Cycles that woke a whole period or more late.
    pub overruns: u64,
    /// What the real-time set-up achieved.
    pub rt: RtReport,
    /// Whether the kernel is PREEMPT_RT.
    pub preempt_rt: bool,
}

/// Runs the loop for `duration` seconds at `period`.
pub fn measure(period: f64, duration: f64, priority: u8, cpu: Option<usize>) -> LatencyReport {
    let _ = rt::lock_memory();
    let report = rt::setup_current_thread(
        (priority > 0).then_some(priority),
        RtPolicy::Fifo,
        &cpu.into_iter().collect::<Vec<_>>(),
    );
    for w in &report.warnings {
        tracing::warn!("{w}");
    }
    let mut hist = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds");
    let period_ns = ((period * 1e9).round() as i64).max(1);
    let cycles = ((duration / period).floor() as u64).max(1);
    let start = now_ns() + 1_000_000;
    let mut overruns = 0;
    let mut i = 0u64;
    while i < cycles {
        let at = start + i as i64 * period_ns;
        sleep_until_ns(at);
        let late = now_ns() - at;
        let _ = hist.record(late.max(1) as u64);
        if late >= period_ns {
            overruns += 1;
            i += (late / period_ns) as u64;
        }
        i += 1;
    }
    LatencyReport {
        period,
        hist,
        overruns,
        rt: report,
        preempt_rt: rt::kernel_is_preempt_rt(),
    }
}

impl LatencyReport {
    fn us(&self, q: f64) -> f64 {
        self.hist.value_at_quantile(q) as f64 / 1000.0
    }

    /// A human-readable table and histogram.
    pub fn text(&self) -> String {
        let mut s = format!(
            "period {:.0} µs, {} cycles, priority {}, cpu {}, PREEMPT_RT {}\n",
            self.period * 1e6,
            self.hist.len(),
            self.rt
                .priority
                .map(|p| p.to_string())
                .unwrap_or_else(|| "none (SCHED_OTHER)".into()),
            match self.rt.cpus.as_slice() {
                [] => "unpinned".to_string(),
                c => format!("{c:?}"),
            },
            if self.preempt_rt { "yes" } else { "no" },
        );
        s += &format!(
            "wake latency µs: min {:.1}  p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  (overruns {})\n",
            self.hist.min() as f64 / 1000.0,
            self.us(0.5),
            self.us(0.99),
            self.us(0.999),
            self.hist.max() as f64 / 1000.0,
            self.overruns
        );
        s += "histogram (µs upper bound: count)\n";
        let mut lo = 0u64;
        for hi in [
            5u64,
            10,
            20,
            50,
            100,
            200,
            500,
            1000,
            2000,
            5000,
            10000,
            u64::MAX,
        ] {
            let n = self
                .hist
                .count_between(lo * 1000, hi.saturating_mul(1000).saturating_sub(1));
            if n > 0 {
                let label = if hi == u64::MAX {
                    "  more".to_string()
                } else {
                    format!("{hi:>6}")
                };
                s += &format!("  {label}: {n}\n");
            }
            lo = hi;
            if hi == u64::MAX {
                break;
            }
        }
        s
    }

    /// The same numbers as JSON.
    pub fn json(&self) -> Value {
        json!({
            "period_us": self.period * 1e6,
            "cycles": self.hist.len(),
            "priority": self.rt.priority,
            "cpus": self.rt.cpus,
            "preempt_rt": self.preempt_rt,
            "wake_latency_us": {
                "min": self.hist.min() as f64 / 1000.0,
                "p50": self.us(0.5), "p99": self.us(0.99), "p999": self.us(0.999),
                "max": self.hist.max() as f64 / 1000.0,
            },
            "overruns": self.overruns,
            "warnings": self.rt.warnings,
        })
    }
}
