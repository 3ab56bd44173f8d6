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

use super::signals::StopState;
use crate::events::{Event, StopReason, TickTimes};
use crate::outer::{MissKind, Notice};
use crate::outputs::{OutputError, RecordFile};
use crate::telemetry::{CsvSink, Schema};
use evompc_drivers::LinkCounters;

mod console;
mod files;
mod stats;

use console::{feed_console, Window};
pub use files::LogFiles;
pub use stats::Stats;
use stats::{reason_text, us};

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
    /// The real-time settings the run asked for, for the log's start record (advice on
    /// misses must not recommend what is already set).
    pub settings: Value,
}

/// StopState flags.
#[derive(Debug, Clone)]
pub struct LoggerFlags {
    /// The servo loop has ended: drain and finish.
    pub done: Arc<AtomicBool>,
    /// Abort (second SIGINT) and reopen (SIGHUP) requests.
    pub shared: Arc<StopState>,
    /// Events dropped by a full ring.
    pub dropped: Arc<AtomicU64>,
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

/// Drains `rx` until the servo is done, then returns the statistics.
pub fn logger_loop(
    cfg: LoggerConfig,
    mut out: LogFiles,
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
        "settings": cfg.settings,
    }));
    while !flags.shared.abort.load(Ordering::Relaxed) {
        crate::fault::check(crate::fault::Site::Logger);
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

fn handle(cfg: &LoggerConfig, e: Event, stats: &mut Stats, out: &mut LogFiles) {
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
        Event::Stall {
            t,
            gap_s,
            stopped,
            board_s,
        } => stall(stats, out, t, (gap_s, board_s), stopped),
        Event::Link(c) => stats.link(c),
        Event::Slowed {
            t,
            board_s,
            period_s,
        } => slowed(stats, out, t, board_s, period_s),
        Event::Estimator {
            t,
            fault,
            fallbacks,
        } => {
            stats.estimator_fallbacks = fallbacks;
            stats.estimator_first.get_or_insert(t);
            tracing::warn!(
                "state estimator diverged at t = {t:.3} s ({}; {fallbacks} so far): restarted from the measured state, the velocity filters stand in during its hold-off",
                fault.describe()
            );
            out.record(&json!({"t": t, "kind": "estimator_fallback", "cause": fault.describe(), "count": fallbacks}));
        }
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
    out: &mut LogFiles,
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
        "generations": null,
        "phase": crate::misses::phase_of(
            us(times.read_ns), us(times.compute_ns), us(times.write_ns), 0.5 * cfg.servo_period * 1e6,
        ),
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

/// An MPC deadline miss: counted, logged, warned about (throttled).
fn miss(
    stats: &mut Stats,
    out: &mut LogFiles,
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

fn notice(cfg: &LoggerConfig, n: Notice, stats: &mut Stats, out: &mut LogFiles) {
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

/// A stall: counted, logged with its cause by one rule (the board when the tick before
/// the gap spent most of it waiting on the board, else the scheduler: a hog, SIGSTOP, a
/// VM pause), and recorded.
fn stall(
    stats: &mut Stats,
    out: &mut LogFiles,
    t: f64,
    (gap_s, board_s): (f64, f64),
    stopped: bool,
) {
    stats.stalls += 1;
    stats.longest_stall_s = stats.longest_stall_s.max(gap_s);
    let outcome = if stopped {
        "past [daemon] stall_stop: stopping safely"
    } else {
        "nothing integrated across it; the safe command until the plan is realigned"
    };
    let cause = if board_s >= 0.5 * gap_s {
        format!(
            "the board took {:.1} ms to answer (the tick's read and write)",
            board_s * 1e3
        )
    } else {
        format!("the servo thread was held off for {:.1} ms", gap_s * 1e3)
    };
    tracing::error!("servo stall at t = {t:.3} s: {cause}; {outcome}");
    out.record(
        &json!({"t": t, "kind": "stall", "gap_s": gap_s, "stopped": stopped, "board_s": board_s}),
    );
}

/// The servo period lengthened for a slow board: counted, logged with the figure, recorded.
fn slowed(stats: &mut Stats, out: &mut LogFiles, t: f64, board_s: f64, period_s: f64) {
    stats.slowdowns = (stats.slowdowns.0 + 1, Some(period_s));
    tracing::warn!(
        "the board took {:.1} ms to answer (mean over the last second), more than the servo period allows: \
         from the next sample on T_servo = {:.1} ms, as [driver] slow_link = \"slow-down\" asks",
        board_s * 1e3,
        period_s * 1e3
    );
    out.record(
        &json!({"t": t, "kind": "slow_down", "board_s": board_s, "servo_period_s": period_s}),
    );
}
