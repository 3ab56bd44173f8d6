//! The logger thread: drains the event ring off the real-time path, writes telemetry and
//! the deadline-miss log, keeps the timing histograms, prints throttled warnings and a
//! periodic summary, and produces the final statistics (`--stats-json`).
//!
//! Invariant: it never runs at real-time priority and nothing on the real-time side ever
//! waits for it; if it falls behind, events are dropped and counted, never queued up.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde_json::{json, Value};

use super::signals::Shared;
use crate::events::{Event, StopReason, TickTimes};
use crate::outer::{MissKind, Notice};
use crate::outputs::{OutputError, RecordFile};
use crate::telemetry::{CsvSink, Schema};
use evompc_drivers::LinkCounters;

/// What the logger needs to know of the run.
#[derive(Debug, Clone)]
pub struct LoggerConfig {
    /// The telemetry's columns.
    pub schema: Schema,
    /// Seconds between summary lines.
    pub summary_interval: f64,
    /// T_servo (s).
    pub servo_period: f64,
    /// H (samples per interval), for interval indices of overruns.
    pub interval: u64,
    /// T_s (s).
    pub sample_period: f64,
    /// The operator's console, fed with rows, plans and timing as they come.
    pub console: Option<Arc<crate::console::hub::Hub>>,
    /// Retunings the optimizer took, to log and to show.
    pub retuned: Option<crossbeam_channel::Receiver<crate::mpc::threaded::Retuned>>,
}

/// Shared flags.
#[derive(Debug, Clone)]
pub struct LoggerFlags {
    /// The servo loop has ended: drain and finish.
    pub done: Arc<AtomicBool>,
    /// Abort (second SIGINT) and reopen (SIGHUP) requests.
    pub shared: Arc<Shared>,
    /// Events dropped by a full ring.
    pub dropped: Arc<AtomicU64>,
}

fn hist() -> Histogram<u64> {
    // 1 ns .. 100 s at 3 significant digits.
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid histogram bounds")
}

fn record(h: &mut Histogram<u64>, ns: i64) {
    let _ = h.record(ns.max(1) as u64);
}

fn summary_us(h: &Histogram<u64>) -> Value {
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
    wake: Histogram<u64>,
    read: Histogram<u64>,
    compute: Histogram<u64>,
    write: Histogram<u64>,
    tick: Histogram<u64>,
    ticks: u64,
    overruns: u64,
    missed_cycles: u64,
    rows: u64,
    last_row_t: Option<f64>,
    plans: u64,
    plans_accepted: u64,
    generations: Vec<u32>,
    slack_ns: Vec<i64>,
    misses_late: u64,
    misses_busy: u64,
    misses_exhausted: u64,
    stop: Option<(f64, StopReason, Vec<f64>)>,
    reconnects: u64,
    faults: u64,
    /// Stalls detected, and the longest gap (s).
    stalls: u64,
    longest_stall_s: f64,
    fallback: Option<(f64, u32, &'static str)>,
    output_error: Option<String>,
    /// The current link's counters, and the sum over links replaced by a reconnect.
    link: Option<LinkCounters>,
    link_before: LinkCounters,
}

impl Stats {
    fn new() -> Self {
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
            output_error: None,
            link: None,
            link_before: LinkCounters::default(),
        }
    }

    fn link(&mut self, c: LinkCounters) {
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

    fn tick(&mut self, t: &TickTimes) {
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

    fn one_line(&self) -> String {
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
            })),
            "stalls": {
                "count": self.stalls,
                "longest_s": (self.stalls > 0).then_some(self.longest_stall_s),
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
fn us(ns: i64) -> f64 {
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
    }
}

/// At most one warning a second, with the count of those held back.
struct Throttle {
    last: Option<Instant>,
    suppressed: u64,
}

impl Throttle {
    fn warn(&mut self, msg: impl FnOnce() -> String) {
        let now = Instant::now();
        match self.last {
            Some(t) if now.duration_since(t) < Duration::from_secs(1) => self.suppressed += 1,
            _ => {
                if self.suppressed > 0 {
                    tracing::warn!(
                        "{} ({} similar warnings suppressed)",
                        msg(),
                        self.suppressed
                    );
                } else {
                    tracing::warn!("{}", msg());
                }
                self.last = Some(now);
                self.suppressed = 0;
            }
        }
    }
}

/// The logger's files, opened by [`crate::outputs::preflight`], and its warning throttle.
///
/// A file that cannot be written (a full disk) is closed on its last complete record, the
/// failure kept for the statistics, and a safe stop requested: the run goes on no longer
/// than it can be recorded, and every other output keeps being written.
pub struct Outputs {
    csv: Option<CsvSink>,
    log: Option<RecordFile>,
    throttle: Throttle,
    failure: Option<String>,
    shared: Arc<Shared>,
    /// The telemetry file's rows and last `t` as last seen on disk (none without one).
    on_disk: Option<(u64, Option<f64>)>,
}

impl Outputs {
    /// The outputs of a run; `schema` heads the telemetry.
    pub fn new(
        telemetry: Option<RecordFile>,
        log: Option<RecordFile>,
        schema: &Schema,
        shared: Arc<Shared>,
    ) -> Self {
        let mut out = Outputs {
            csv: None,
            log,
            throttle: Throttle {
                last: None,
                suppressed: 0,
            },
            failure: None,
            shared,
            on_disk: None,
        };
        if let Some(t) = telemetry {
            match CsvSink::new(t, schema) {
                Ok(c) => out.csv = Some(c),
                Err(e) => out.fail(e),
            }
        }
        out
    }

    fn fail(&mut self, e: OutputError) {
        tracing::error!("{e}; stopping the run safely");
        self.failure.get_or_insert_with(|| e.to_string());
        self.shared.request_output_stop();
    }

    fn row(&mut self, row: &crate::telemetry::Row) {
        let r = use_output(&mut self.csv, |c| {
            let r = c.write(row);
            self.on_disk = Some(c.on_disk());
            r
        });
        self.check(r);
    }

    /// Appends a record to the deadline-miss log, if there is one.
    fn record(&mut self, v: &Value) {
        let line = format!("{v}\n");
        let r = use_output(&mut self.log, |l| l.record(line.as_bytes()));
        self.check(r);
    }

    fn flush(&mut self) {
        let r = use_output(&mut self.csv, |c| {
            let r = c.flush();
            self.on_disk = Some(c.on_disk());
            r
        });
        self.check(r);
        let r = use_output(&mut self.log, RecordFile::flush);
        self.check(r);
    }

    /// SIGHUP: the miss log was moved away (logrotate); start a new one at its path.
    fn reopen(&mut self) {
        let r = use_output(&mut self.log, RecordFile::reopen);
        self.check(r);
        if let Some(l) = &self.log {
            tracing::info!("reopened {}", l.path().display());
        }
    }

    fn check(&mut self, r: Result<(), OutputError>) {
        if let Err(e) = r {
            self.fail(e);
        }
    }
}

/// Runs `op` on the output in `slot`, if it is still open; one that fails is closed.
fn use_output<T>(
    slot: &mut Option<T>,
    op: impl FnOnce(&mut T) -> Result<(), OutputError>,
) -> Result<(), OutputError> {
    match slot.as_mut().map(op) {
        Some(Err(e)) => {
            *slot = None;
            Err(e)
        }
        _ => Ok(()),
    }
}

/// What the console's timing plot shows: the worst wake latency and tick of each window.
#[derive(Default)]
struct Window {
    wake_max_ns: i64,
    tick_max_ns: i64,
    ticks: u64,
}

/// How often the console gets a timing point and fresh statistics.
const CONSOLE_TIMING: Duration = Duration::from_millis(250);
const CONSOLE_STATS: Duration = Duration::from_millis(500);

/// Feeds the console, if there is one: timing points, statistics, retunings taken.
fn feed_console(
    cfg: &LoggerConfig,
    stats: &Stats,
    window: &mut Window,
    out: &mut Outputs,
    (last_timing, last_stats): (&mut Instant, &mut Instant),
    dropped: u64,
) {
    let Some(hub) = &cfg.console else { return };
    if last_timing.elapsed() >= CONSOLE_TIMING {
        if window.ticks > 0 {
            hub.event(
                "timing",
                &json!({
                    "t": stats.last_row_t.unwrap_or(0.0),
                    "wake_max_us": us(window.wake_max_ns),
                    "tick_max_us": us(window.tick_max_ns),
                    "misses": stats.deadline_misses(),
                })
                .to_string(),
            );
        }
        *window = Window::default();
        *last_timing = Instant::now();
    }
    if last_stats.elapsed() >= CONSOLE_STATS {
        hub.publish(&stats.to_json(dropped, json!({"live": true})));
        *last_stats = Instant::now();
    }
    let Some(rx) = &cfg.retuned else { return };
    while let Ok(r) = rx.try_recv() {
        let changes = hub.applied(r.revision, r.t);
        let list: Vec<String> = changes
            .iter()
            .map(|c| format!("{} {} -> {}", c.key, c.old, c.new))
            .collect();
        tracing::info!(
            "tuning revision {} in force from t = {:.3} s (interval {}): {}",
            r.revision,
            r.t,
            r.k / cfg.interval.max(1),
            list.join(", ")
        );
        let record = json!({
            "t": r.t, "kind": "tune", "revision": r.revision,
            "sample": r.k, "interval": r.k / cfg.interval.max(1), "changes": changes,
        });
        out.record(&record);
        hub.event("tune", &record.to_string());
    }
}

/// Drains `rx` until the servo is done, then returns the statistics.
pub fn logger_loop(
    cfg: LoggerConfig,
    mut out: Outputs,
    mut rx: rtrb::Consumer<Event>,
    flags: LoggerFlags,
) -> Stats {
    let mut stats = Stats::new();
    let summary_every = Duration::from_secs_f64(cfg.summary_interval);
    let mut last_summary = Instant::now();
    let mut last_flush = Instant::now();
    let (mut last_timing, mut last_stats) = (Instant::now(), Instant::now());
    let mut window = Window::default();
    // The periods a reader of the log (`evompc misses`) needs to judge each miss.
    out.record(&json!({
        "t": 0.0, "kind": "start", "servo_period_us": cfg.servo_period * 1e6,
        "sample_period_us": cfg.sample_period * 1e6, "interval_samples": cfg.interval,
    }));
    while !flags.shared.abort.load(Ordering::Relaxed) {
        if flags.shared.reopen.swap(false, Ordering::Relaxed) {
            out.reopen();
        }
        let done = flags.done.load(Ordering::Acquire);
        let mut n = 0;
        while let Ok(e) = rx.pop() {
            n += 1;
            if let Event::Tick(t) = &e {
                window.wake_max_ns = window.wake_max_ns.max(t.wake_ns);
                window.tick_max_ns = window
                    .tick_max_ns
                    .max(t.read_ns + t.compute_ns + t.write_ns);
                window.ticks += 1;
            }
            handle(&cfg, e, &mut stats, &mut out);
        }
        feed_console(
            &cfg,
            &stats,
            &mut window,
            &mut out,
            (&mut last_timing, &mut last_stats),
            flags.dropped.load(Ordering::Relaxed),
        );
        if last_summary.elapsed() >= summary_every {
            tracing::info!("{}", stats.one_line());
            last_summary = Instant::now();
        }
        if last_flush.elapsed() >= Duration::from_secs(1) {
            // Bounded data loss on a crash: at most a second of telemetry.
            out.flush();
            last_flush = Instant::now();
        }
        if done && n == 0 {
            break;
        }
        if n == 0 {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    out.flush();
    stats.output_error = out.failure.take();
    // With a telemetry file the counts are the file's: a row lost to a full disk is not
    // reported as written.
    if let Some((rows, last_t)) = out.on_disk {
        stats.rows = rows;
        stats.last_row_t = last_t;
    }
    tracing::info!("{}", stats.one_line());
    let dropped = flags.dropped.load(Ordering::Relaxed);
    if dropped > 0 {
        tracing::warn!("{dropped} events were dropped because the logger fell behind");
    }
    stats
}

fn handle(cfg: &LoggerConfig, e: Event, stats: &mut Stats, out: &mut Outputs) {
    match e {
        Event::Tick(t) => stats.tick(&t),
        Event::Row(row) => {
            stats.rows += 1;
            stats.last_row_t = row.as_slice().first().copied();
            out.row(&row);
            if let Some(hub) = &cfg.console {
                hub.row(&row);
            }
        }
        Event::Overrun {
            t,
            tick,
            missed,
            late_ns,
            times,
        } => overrun(cfg, stats, out, (t, tick, missed, late_ns), times),
        Event::Notice(n) => notice(cfg, n, stats, out),
        Event::Fault { t, cause } => {
            stats.faults += 1;
            tracing::error!("driver fault at t = {t:.3} s: {cause}; actuator commanded safe; reopening the link");
            out.record(&json!({"t": t, "kind": "driver_fault", "cause": cause.to_string()}));
        }
        Event::Stall { t, gap_s, stopped } => {
            stats.stalls += 1;
            stats.longest_stall_s = stats.longest_stall_s.max(gap_s);
            let outcome = if stopped {
                "past [daemon] stall_stop: stopping safely"
            } else {
                "nothing integrated across it; zero torque until the plan is realigned"
            };
            tracing::error!(
                "servo stall at t = {t:.3} s: the servo thread was held off for {:.1} ms; {outcome}",
                gap_s * 1e3
            );
            out.record(&json!({"t": t, "kind": "stall", "gap_s": gap_s, "stopped": stopped}));
        }
        Event::Link(c) => stats.link(c),
        Event::Reconnected {
            t,
            attempts,
            outage,
        } => {
            stats.reconnects += 1;
            tracing::warn!("reconnected and re-armed at t = {t:.3} s after {attempts} attempt(s), {outage:.2} s without control");
            out.record(
                &json!({"t": t, "kind": "reconnect", "attempts": attempts, "outage_s": outage}),
            );
        }
        Event::Stopped {
            t,
            reason,
            last_command,
        } => {
            let log = |r: &StopReason| {
                format!(
                    "servo stopped at t = {t:.3} s: {}; actuator commanded safe",
                    reason_text(r)
                )
            };
            match &reason {
                StopReason::Duration | StopReason::Signal(_) => tracing::info!("{}", log(&reason)),
                _ => tracing::error!("{}", log(&reason)),
            }
            stats.stop = Some((t, reason, last_command.torque[..last_command.n].to_vec()));
        }
    }
}

/// A servo overrun: counted, logged with the previous tick's phase times, warned about.
fn overrun(
    cfg: &LoggerConfig,
    stats: &mut Stats,
    out: &mut Outputs,
    (t, tick, missed, late_ns): (f64, u64, u64, i64),
    times: TickTimes,
) {
    stats.overruns += 1;
    stats.missed_cycles += missed;
    let sample = (t / cfg.sample_period).floor() as u64;
    out.record(&json!({
        "t": t, "kind": "overrun", "tick": tick, "sample": sample,
        "interval": sample / cfg.interval.max(1),
        "lateness_us": us(late_ns), "missed_cycles": missed,
        "generations": null, "phase": slowest_phase(&times),
        "read_us": us(times.read_ns), "compute_us": us(times.compute_ns), "write_us": us(times.write_ns),
    }));
    out.throttle.warn(|| {
        format!(
            "servo overrun at t = {t:.3} s: woke {:.0} µs late, {missed} cycle(s) of {:.0} µs skipped",
            us(late_ns),
            cfg.servo_period * 1e6
        )
    });
}

/// The phase of the tick before an overrun that took longest: where to look first.
fn slowest_phase(t: &TickTimes) -> &'static str {
    if t.read_ns >= t.compute_ns && t.read_ns >= t.write_ns {
        "read"
    } else if t.compute_ns >= t.write_ns {
        "compute"
    } else {
        "write"
    }
}

/// An MPC deadline miss: counted, logged, warned about (throttled).
fn miss(
    stats: &mut Stats,
    out: &mut Outputs,
    kind: MissKind,
    (t, sample, interval): (f64, u64, u64),
    lateness_ns: i64,
    generations: u32,
) {
    match kind {
        MissKind::LatePlan => stats.misses_late += 1,
        MissKind::OptimizerBusy => stats.misses_busy += 1,
        MissKind::PlanExhausted => stats.misses_exhausted += 1,
    }
    out.record(&json!({
        "t": t, "kind": kind.as_str(), "sample": sample, "interval": interval,
        "lateness_us": us(lateness_ns), "missed_cycles": null,
        "generations": generations,
        "read_us": null, "compute_us": null, "write_us": null,
    }));
    out.throttle.warn(|| match kind {
                MissKind::LatePlan => format!(
                    "deadline miss at t = {t:.3} s (interval {interval}): plan {:.0} µs late after {generations} generations; playing the previous plan's tail",
                    us(lateness_ns)
                ),
                MissKind::OptimizerBusy => format!(
                    "deadline miss at t = {t:.3} s (interval {interval}): optimizer still busy, interval skipped"
                ),
                MissKind::PlanExhausted => format!(
                    "deadline miss at t = {t:.3} s (interval {interval}): no plan covers this sample; safe action in force"
                ),
            });
}

fn notice(cfg: &LoggerConfig, n: Notice, stats: &mut Stats, out: &mut Outputs) {
    match n {
        Notice::Plan {
            k,
            accepted,
            slack_ns,
            generations,
            ..
        } => {
            if let Some(hub) = &cfg.console {
                hub.event(
                    "plan",
                    &json!({
                        "t": k as f64 * cfg.sample_period, "slack_us": us(slack_ns),
                        "generations": generations, "accepted": accepted,
                    })
                    .to_string(),
                );
            }
            stats.plans += 1;
            if accepted {
                stats.plans_accepted += 1;
            }
            stats.generations.push(generations);
            stats.slack_ns.push(slack_ns);
        }
        Notice::Miss {
            kind,
            t,
            sample,
            interval,
            lateness_ns,
            generations,
        } => miss(
            stats,
            out,
            kind,
            (t, sample, interval),
            lateness_ns,
            generations,
        ),
        Notice::Fallback {
            t,
            sample,
            bad_intervals,
            law,
        } => {
            stats.fallback = Some((t, bad_intervals, law.as_str()));
            tracing::error!(
                "ALARM plan health: {bad_intervals} consecutive intervals without an on-time plan at t = {t:.3} s; the MPC is off, safe law \"{}\" in force for the rest of the run",
                law.as_str()
            );
            out.record(&json!({
                "t": t, "kind": "plan_health_fallback", "sample": sample,
                "interval": sample / cfg.interval.max(1),
                "bad_intervals": bad_intervals, "law": law.as_str(),
            }));
        }
    }
}
