//! What the logger hands the console's hub: rows as they come, the statistics and timing
//! windows at their own rates, never waiting.

use super::{json, us, Duration, Instant, LogFiles, LoggerConfig, Stats};

/// What the console's timing plot shows: the worst wake latency and tick of each window.
#[derive(Default)]
pub(super) struct Window {
    pub(super) wake_max_ns: i64,
    pub(super) tick_max_ns: i64,
    pub(super) ticks: u64,
}

/// How often the console gets a timing point and fresh statistics.
pub(super) const CONSOLE_TIMING: Duration = Duration::from_millis(250);

pub(super) const CONSOLE_STATS: Duration = Duration::from_millis(500);

/// Feeds the console, if there is one: timing points, statistics, retunings taken.
pub(super) fn feed_console(
    cfg: &LoggerConfig,
    stats: &Stats,
    window: &mut Window,
    out: &mut LogFiles,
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
