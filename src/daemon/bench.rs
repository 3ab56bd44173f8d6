//! `evompc bench`: the daemon's real-time figures beside cyclictest's, in the same run at
//! the same priority — the servo's wake-up latency (p50/p99/max), its tick time, and the
//! optimizer's generations per T_c. A benchmark, never a test: the numbers depend on the
//! machine and its load.

use std::path::PathBuf;
use std::process::{Command, Stdio};

use serde_json::{json, Value};

use super::{run, DaemonError, RunOptions};
use crate::config::Config;

/// cyclictest's latency distribution (µs).
#[derive(Debug, Clone, PartialEq)]
pub struct Cyclic {
    /// The median (µs).
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// The largest (µs).
    pub max: f64,
    /// How many were measured.
    pub count: u64,
}

/// Parses `cyclictest -q -h N` output: histogram lines `USEC COUNT`, then `# Max
/// Latencies: M` (overflows beyond the histogram only count toward the max).
pub fn parse_cyclictest(text: &str) -> Option<Cyclic> {
    let mut buckets = Vec::new();
    let mut max = None;
    let mut total = None;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            max = rest
                .split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok());
        } else if let Some(rest) = line.strip_prefix("# Total:") {
            total = rest
                .split_whitespace()
                .next()
                .and_then(|v| v.parse::<u64>().ok());
        } else if !line.starts_with('#') {
            let mut it = line.split_whitespace();
            if let (Some(a), Some(b)) = (it.next(), it.next()) {
                if let (Ok(us), Ok(n)) = (a.parse::<u64>(), b.parse::<u64>()) {
                    buckets.push((us, n));
                }
            }
        }
    }
    let count = total.unwrap_or_else(|| buckets.iter().map(|b| b.1).sum());
    if count == 0 {
        return None;
    }
    let quantile = |q: f64| {
        let target = (q * count as f64).ceil() as u64;
        let mut acc = 0;
        for &(us, n) in &buckets {
            acc += n;
            if acc >= target {
                return us as f64;
            }
        }
        max.unwrap_or(f64::NAN)
    };
    Some(Cyclic {
        p50: quantile(0.5),
        p99: quantile(0.99),
        max: max?,
        count,
    })
}

/// Runs the daemon on `cfg` for `duration` s with cyclictest beside it at the servo's
/// priority and period; prints and returns the report. With `console_clients` > 0 the
/// console is on (on a Unix socket unless the file gives `[console]`) with that many
/// streaming readers and one client that never reads, to measure what they cost.
pub fn bench(
    cfg: &Config,
    duration: f64,
    out: Option<PathBuf>,
    console_clients: usize,
) -> Result<Value, DaemonError> {
    let mut cfg = cfg.clone();
    let readers = if console_clients > 0 {
        let sock = std::env::temp_dir().join(format!("evompc-bench-{}.sock", std::process::id()));
        let spec = cfg.console.get_or_insert(crate::console::ConsoleSpec {
            listen: crate::console::Listen::Unix(sock),
            token_file: None,
            max_clients: console_clients + 1,
            tune: Vec::new(),
            linger: 0.0,
        });
        spec.max_clients = spec.max_clients.max(console_clients + 1);
        Some(readers(&spec.listen, console_clients))
    } else {
        None
    };
    let cfg = &cfg;
    let cyclic = spawn_cyclictest(cfg, duration);
    let outcome = run(
        cfg,
        &RunOptions {
            duration: Some(duration),
            ..RunOptions::default()
        },
    )?;
    let console = readers.map(|handles| {
        let rows: Vec<u64> = handles.into_iter().filter_map(|h| h.join().ok()).collect();
        json!({
            "readers": rows.len(),
            "stalled_clients": 1,
            "rows_per_reader_min": rows.iter().min(),
            "rows_written": outcome.stats["telemetry_rows"],
            "messages_dropped_for_slow_clients": outcome.stats["console"]["messages_dropped"],
        })
    });
    let cyclic = match cyclic {
        Ok(child) => child
            .wait_with_output()
            .ok()
            .and_then(|o| parse_cyclictest(&String::from_utf8_lossy(&o.stdout))),
        Err(e) => {
            tracing::warn!("cyclictest not available ({e}); install rt-tests to compare");
            None
        }
    };
    let mut report = report(cfg, duration, &outcome.stats, cyclic.as_ref());
    report["events_dropped"] = outcome.stats["events_dropped"].clone();
    report["console"] = console.unwrap_or(Value::Null);
    if let Some(p) = out {
        std::fs::write(
            &p,
            serde_json::to_string_pretty(&report).unwrap_or_default(),
        )
        .map_err(|e| DaemonError::Io(format!("{}: {e}", p.display())))?;
    }
    Ok(report)
}

/// `n` clients that read the event stream to its end (counting rows) and one that
/// connects and never reads; each keeps trying until the console is up.
fn readers(at: &crate::console::Listen, n: usize) -> Vec<std::thread::JoinHandle<u64>> {
    use std::io::{BufRead, Write};
    const WAIT: std::time::Duration = std::time::Duration::from_secs(5);
    let connect = |at: &crate::console::Listen| -> Option<Box<dyn std::io::Read + Send>> {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while std::time::Instant::now() < deadline {
            let req = b"GET /events HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n";
            let s: Option<Box<dyn std::io::Read + Send>> = match at {
                // The read timeout ends a reader whose stream is not closed at the stop,
                // so the benchmark never waits for one.
                crate::console::Listen::Unix(p) => std::os::unix::net::UnixStream::connect(p)
                    .and_then(|mut s| s.write_all(req).map(|()| s))
                    .and_then(|s| s.set_read_timeout(Some(WAIT)).map(|()| s))
                    .ok()
                    .map(|s| Box::new(s) as _),
                crate::console::Listen::Tcp(a) => std::net::TcpStream::connect(a)
                    .and_then(|mut s| s.write_all(req).map(|()| s))
                    .and_then(|s| s.set_read_timeout(Some(WAIT)).map(|()| s))
                    .ok()
                    .map(|s| Box::new(s) as _),
            };
            if s.is_some() {
                return s;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        None
    };
    let mut handles = Vec::new();
    for i in 0..=n {
        let at = at.clone();
        handles.push(std::thread::spawn(move || {
            let Some(s) = connect(&at) else { return 0 };
            if i == n {
                // The stalled client: holds its connection and reads nothing.
                let _keep = s;
                std::thread::park();
                return 0;
            }
            std::io::BufReader::new(s)
                .lines()
                .map_while(Result::ok)
                .filter(|l| l == "event: row")
                .count() as u64
        }));
    }
    // The stalled client's thread is left parked; the others end with the run.
    let stalled = handles.pop();
    std::mem::forget(stalled);
    handles
}

fn spawn_cyclictest(cfg: &Config, duration: f64) -> std::io::Result<std::process::Child> {
    Command::new("cyclictest")
        .args(["-m", "-q", "-t", "1", "-h", "5000"])
        .arg(format!("-p{}", cfg.daemon.servo_priority.unwrap_or(0)))
        .arg(format!(
            "-i{}",
            (cfg.timing.servo_period * 1e6).round() as u64
        ))
        .arg(format!("-D{}s", duration.ceil() as u64))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
}

/// The report document from the daemon's stats and cyclictest's figures.
fn report(cfg: &Config, duration: f64, s: &Value, cyclic: Option<&Cyclic>) -> Value {
    json!({
        "config": cfg.path.display().to_string(),
        "duration_s": duration,
        "servo_period_us": (cfg.timing.servo_period * 1e6).round() as u64,
        "priority": cfg.daemon.servo_priority.unwrap_or(0),
        "evompc_wake_latency_us": s["servo"]["wake_latency_us"],
        "cyclictest_latency_us": cyclic.map(|c| json!({"p50": c.p50, "p99": c.p99, "max": c.max, "count": c.count})),
        "tick_us": s["servo"]["tick_us"],
        "read_us": s["servo"]["read_us"],
        "compute_us": s["servo"]["compute_us"],
        "write_us": s["servo"]["write_us"],
        "overruns": s["servo"]["overruns"],
        "generations_per_interval": s["optimizer"]["generations_per_interval"],
        "interval_ms": s["run"]["sample_period_us"].as_f64().unwrap_or(0.0) * s["run"]["interval_samples"].as_f64().unwrap_or(1.0) / 1000.0,
        "slack_at_handover_us": s["optimizer"]["slack_at_handover_us"],
        "misses": s["misses"],
        "preempt_rt": s["run"]["preempt_rt"],
        "optimizer_rt": s["run"]["rt"]["optimizer"],
    })
}

/// The report as the table `evompc bench daemon` prints.
pub fn text(report: &Value) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let f = |v: &Value, k: &str| {
        v[k].as_f64()
            .map(|x| format!("{x:.1}"))
            .unwrap_or_else(|| "-".into())
    };
    let _ = writeln!(out, "{:<34} {:>8} {:>8} {:>8}", "", "p50", "p99", "max");
    for (name, key) in [
        ("evompc servo wake latency (µs)", "evompc_wake_latency_us"),
        ("cyclictest, same run (µs)", "cyclictest_latency_us"),
        ("servo tick read+compute+write (µs)", "tick_us"),
    ] {
        let v = &report[key];
        let _ = writeln!(
            out,
            "{name:<34} {:>8} {:>8} {:>8}",
            f(v, "p50"),
            f(v, "p99"),
            f(v, "max")
        );
    }
    let g = &report["generations_per_interval"];
    let _ = writeln!(
        out,
        "optimizer generations per T_c ({} ms): min {} median {} max {}; overruns {}",
        report["interval_ms"], g["min"], g["median"], g["max"], report["overruns"]
    );
    let _ = writeln!(
        out,
        "misses {}; events dropped by the servo's ring {}",
        report["misses"]["total"], report["events_dropped"]
    );
    let c = &report["console"];
    if !c.is_null() {
        let _ = writeln!(
            out,
            "console: {} readers (fewest rows {} of {}) and {} stalled; {} messages dropped for slow clients",
            c["readers"],
            c["rows_per_reader_min"],
            c["rows_written"],
            c["stalled_clients"],
            c["messages_dropped_for_slow_clients"]
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_cyclictest_histograms() {
        let text = "# /dev/cpu_dma_latency set to 0us\n000008 000001\n000009 000097\n000030 000001\n000100 000001\n# Total: 000000100\n# Min Latencies: 00008\n# Avg Latencies: 00010\n# Max Latencies: 00587\n";
        let c = parse_cyclictest(text).unwrap();
        assert_eq!(c.count, 100);
        assert_eq!(c.p50, 9.0);
        assert_eq!(c.p99, 30.0);
        assert_eq!(c.max, 587.0);
        assert!(parse_cyclictest("# Total: 000000000\n").is_none());
    }
}
