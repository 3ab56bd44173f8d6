//! The run's statistics as the logger keeps them: timing histograms, counters per kind,
//! the stop record, the periodic summary line and the stats JSON.

use super::{json, Histogram, LinkCounters, StopReason, TickTimes, Value};

pub(super) fn hist() -> Histogram<u64> {
    // 1 ns .. 100 s at 3 significant digits.
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid histogram bounds")
}

pub(super) fn record(h: &mut Histogram<u64>, ns: i64) {
    let _ = h.record(ns.max(1) as u64);
}

pub(super) fn summary_us(h: &Histogram<u64>) -> Value {
    if h.is_empty() {
        return json!(null);
    }
    let us = |v: u64| v as f64 / 1000.0;
    json!({
        "p50": us(h.value_at_quantile(0.50)),
        "p99": us(h.value_at_quantile(0.99)),
        "p999": us(h.value_at_quantile(0.999)),
        "max": us(h.max()),
        "mean": h.mean() / 1000.0,
        "count": h.len(),
    })
}

/// Everything the logger accumulates.
pub struct Stats {
    pub(super) wake: Histogram<u64>,
    pub(super) read: Histogram<u64>,
    pub(super) compute: Histogram<u64>,
    pub(super) write: Histogram<u64>,
    pub(super) tick: Histogram<u64>,
    pub(super) ticks: u64,
    pub(super) overruns: u64,
    pub(super) missed_cycles: u64,
    pub(super) rows: u64,
    pub(super) last_row_t: Option<f64>,
    pub(super) plans: u64,
    pub(super) plans_accepted: u64,
    pub(super) generations: Vec<u32>,
    pub(super) slack_ns: Vec<i64>,
    pub(super) misses_late: u64,
    pub(super) misses_busy: u64,
    pub(super) misses_exhausted: u64,
    pub(super) stop: Option<(f64, StopReason, Vec<f64>)>,
    pub(super) reconnects: u64,
    pub(super) faults: u64,
    /// Stalls detected, and the longest gap (s).
    pub(super) stalls: u64,
    pub(super) longest_stall_s: f64,
    pub(super) fallback: Option<(f64, u32, &'static str)>,
    /// Divergences of the state estimator, and the first one's time (s).
    pub(super) estimator_fallbacks: u64,
    pub(super) estimator_first: Option<f64>,
    pub(super) output_error: Option<String>,
    /// The current link's counters, and the sum over links replaced by a reconnect.
    pub(super) link: Option<LinkCounters>,
    pub(super) link_before: LinkCounters,
    /// Servo periods lengthened for a slow board, and the last period (s).
    pub(super) slowdowns: (u64, Option<f64>),
}

impl Stats {
    pub(super) fn new() -> Self {
        Stats {
            wake: hist(),
            read: hist(),
            compute: hist(),
            write: hist(),
            tick: hist(),
            ticks: 0,
            overruns: 0,
            missed_cycles: 0,
            rows: 0,
            last_row_t: None,
            plans: 0,
            plans_accepted: 0,
            generations: Vec::new(),
            slack_ns: Vec::new(),
            misses_late: 0,
            misses_busy: 0,
            misses_exhausted: 0,
            stop: None,
            reconnects: 0,
            faults: 0,
            stalls: 0,
            longest_stall_s: 0.0,
            fallback: None,
            estimator_fallbacks: 0,
            estimator_first: None,
            output_error: None,
            link: None,
            link_before: LinkCounters::default(),
            slowdowns: (0, None),
        }
    }

    pub(super) fn link(&mut self, c: LinkCounters) {
        // A reconnect opens a new link whose counters start again from zero.
        if let Some(prev) = self.link.filter(|p| c.queries < p.queries) {
            self.link_before = self.link_before + prev;
        }
        self.link = Some(c);
    }

    /// Link counters over the whole run, if the driver has a link.
    pub fn link_total(&self) -> Option<LinkCounters> {
        self.link.map(|c| self.link_before + c)
    }

    pub(super) fn tick(&mut self, t: &TickTimes) {
        self.ticks += 1;
        record(&mut self.wake, t.wake_ns);
        record(&mut self.read, t.read_ns);
        record(&mut self.compute, t.compute_ns);
        record(&mut self.write, t.write_ns);
        record(&mut self.tick, t.read_ns + t.compute_ns + t.write_ns);
    }

    /// Deadline misses of every kind, overruns included.
    pub fn deadline_misses(&self) -> u64 {
        self.overruns + self.misses_late + self.misses_busy + self.misses_exhausted
    }

    /// Telemetry rows written.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Servo overruns.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// The output that could not be written, if one failed.
    pub fn output_error(&self) -> Option<&str> {
        self.output_error.as_deref()
    }

    /// Why the servo stopped and the last command, if it reported.
    pub fn stop(&self) -> Option<&(f64, StopReason, Vec<f64>)> {
        self.stop.as_ref()
    }

    pub(super) fn one_line(&self) -> String {
        let p99 = |h: &Histogram<u64>| {
            if h.is_empty() {
                0.0
            } else {
                h.value_at_quantile(0.99) as f64 / 1000.0
            }
        };
        let mut g = self.generations.clone();
        g.sort_unstable();
        let med = g.get(g.len() / 2).copied().unwrap_or(0);
        let link = match self.link_total() {
            Some(c) => format!(
                "; link: round trip p99 {:.0} µs, {} timeouts, {} late replies, {} unsolicited lines, {} resyncs",
                p99(&self.read),
                c.timeouts,
                c.late,
                c.stray,
                c.resyncs
            ),
            None => String::new(),
        };
        format!(
            "servo: {} ticks, wake p99 {:.1} µs, tick p99 {:.1} µs, {} overruns ({} cycles missed); \
             optimizer: {}/{} plans on time, generations/interval median {}; misses: {} late, {} busy, {} exhausted{link}",
            self.ticks,
            p99(&self.wake),
            p99(&self.tick),
            self.overruns,
            self.missed_cycles,
            self.plans_accepted,
            self.plans,
            med,
            self.misses_late,
            self.misses_busy,
            self.misses_exhausted,
        )
    }

    /// The `--stats-json` document (fields are documented in docs/daemon.md).
    pub fn to_json(&self, dropped: u64, extra: Value) -> Value {
        let mut g = self.generations.clone();
        g.sort_unstable();
        let mut s = self.slack_ns.clone();
        s.sort_unstable();
        let gens = if g.is_empty() {
            json!(null)
        } else {
            json!({"min": g[0], "median": g[g.len() / 2], "max": g[g.len() - 1], "count": g.len()})
        };
        let slack = if s.is_empty() {
            json!(null)
        } else {
            json!({"min": us(s[0]), "p50": us(s[s.len() / 2]), "max": us(s[s.len() - 1])})
        };
        let (stop_t, reason, last) = match &self.stop {
            Some((t, r, l)) => (json!(t), json!(reason_text(r)), json!(l)),
            None => (json!(null), json!(null), json!(null)),
        };
        json!({
            "servo": {
                "ticks": self.ticks,
                "overruns": self.overruns,
                "missed_cycles": self.missed_cycles,
                "wake_latency_us": summary_us(&self.wake),
                "read_us": summary_us(&self.read),
                "compute_us": summary_us(&self.compute),
                "write_us": summary_us(&self.write),
                "tick_us": summary_us(&self.tick),
            },
            "optimizer": {
                "plans": self.plans,
                "plans_on_time": self.plans_accepted,
                "generations_per_interval": gens,
                "slack_at_handover_us": slack,
            },
            "misses": {
                "total": self.deadline_misses(),
                "overrun": self.overruns,
                "late_plan": self.misses_late,
                "optimizer_busy": self.misses_busy,
                "plan_exhausted": self.misses_exhausted,
            },
            "plan_health": {
                "fallbacks": u64::from(self.fallback.is_some()),
                "t": self.fallback.map(|f| f.0),
                "bad_intervals": self.fallback.map(|f| f.1),
                "law": self.fallback.map(|f| f.2),
            },
            "link": self.link_total().map(|c| json!({
                "round_trip_us": summary_us(&self.read),
                "queries": c.queries,
                "timeouts": c.timeouts,
                "late_replies": c.late,
                "unsolicited_lines": c.stray,
                "garbage_lines": c.garbage,
                "error_replies": c.error_replies,
                "resyncs": c.resyncs,
                "held_cycles": c.held,
                "slowdowns": self.slowdowns.0,
                "servo_period_us": self.slowdowns.1.map(|p| p * 1e6),
            })),
            "stalls": {
                "count": self.stalls,
                "longest_s": (self.stalls > 0).then_some(self.longest_stall_s),
            },
            "estimator": {
                "fallbacks": self.estimator_fallbacks,
                "first_t": self.estimator_first,
            },
            "driver_faults": self.faults,
            "reconnects": self.reconnects,
            "telemetry_rows": self.rows,
            "last_row_t": self.last_row_t,
            "events_dropped": dropped,
            "stop": {"t": stop_t, "reason": reason, "last_command": last},
            "output_error": self.output_error,
            "run": extra,
        })
    }
}

/// Nanoseconds in µs, for the logs.
pub(super) fn us(ns: i64) -> f64 {
    ns as f64 / 1000.0
}

/// A human-readable stop reason.
pub fn reason_text(r: &StopReason) -> String {
    match r {
        StopReason::Duration => "duration elapsed".into(),
        StopReason::Signal(s) => format!("signal {s}"),
        StopReason::Fault(e) => format!("driver fault: {e}"),
        StopReason::NonFinite => "non-finite command".into(),
        StopReason::Internal(s) => format!("internal: {s}"),
        StopReason::PlanHealth => "plan health: the fallback law is \"stop\"".into(),
        StopReason::Output => "an output could not be written (see output_error)".into(),
        StopReason::Stall(s) => {
            format!("the servo thread was held off for {s:.3} s, past [daemon] stall_stop")
        }
        StopReason::SlowLink { board_s, period_s } => format!(
            "the board took {:.1} ms to answer (mean over the last second), more than a servo period of {:.1} ms allows ([driver] slow_link)",
            board_s * 1e3,
            period_s * 1e3
        ),
    }
}
