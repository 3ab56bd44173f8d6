//! The servo thread held off (`SIGSTOP`, a higher-priority hog, a VM pause) is a stall,
//! not a command: after it the loop integrates nothing across the gap, commands the safe
//! command until the plan is realigned to the state read after it, and logs and counts
//! it; past `[daemon] stall_stop` it stops safely with exit 7.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;

use crate::common;
use common::{beam_config, kill, read_rows, scratch, spawn_quiet};

fn stats(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The lab job with a torque rating (the limits a stalled loop must still respect).
fn config(name: &str, daemon_extra: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let (cfg, log) = beam_config(name, daemon_extra);
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "[servo.velocity]",
        "[servo.limits]\ntorque = [0.5]\nrate = [100.0]\n\n[servo.velocity]",
    );
    std::fs::write(&cfg, text).unwrap();
    (cfg, log)
}

/// Runs the daemon for `seconds`, stops it with SIGSTOP for `held` from `at` on;
/// returns the exit code.
fn run_with_stop(cfg: &Path, seconds: &str, at: f64, held: f64, tel: &Path, st: &Path) -> i32 {
    let child = spawn_quiet(
        cfg,
        seconds,
        st,
        &["--telemetry".as_ref(), tel.as_os_str(), "--force".as_ref()],
    );
    std::thread::sleep(Duration::from_secs_f64(at));
    kill(&child, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs_f64(held));
    kill(&child, libc::SIGCONT);
    let mut child = child;
    child.wait().unwrap().code().unwrap_or(-1)
}

fn log_kinds(log: &Path, kind: &str) -> Vec<Value> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["kind"] == kind)
        .collect()
}

#[test]
fn a_three_second_sigstop_is_a_stall_the_loop_recovers_from_without_a_lunge() {
    let (cfg, log) = config("stall-recover", "stall_stop = 10.0");
    let (tel, st) = (scratch("stall-recover.csv"), scratch("stall-recover.json"));
    let code = run_with_stop(&cfg, "9", 3.0, 3.0, &tel, &st);
    assert_eq!(code, 0, "the configured outcome is recovery");
    let s = stats(&st);
    assert_eq!(s["stalls"]["count"], 1, "{s}");
    assert!(s["stalls"]["longest_s"].as_f64().unwrap() > 2.5, "{s}");
    let stalls = log_kinds(&log, "stall");
    assert_eq!(stalls.len(), 1, "one stall record in the miss log");
    assert_eq!(stalls[0]["stopped"], false);

    let (h, rows) = read_rows(&tel);
    let col = |n: &str| h.iter().position(|c| c == n).unwrap();
    let (t, u, phi, r, late) = (col("t"), col("u"), col("phi"), col("ref_phi"), col("late"));
    // Every sample has its row, the stalled ones written late and marked.
    for (k, row) in rows.iter().enumerate() {
        assert!(
            (row[t] - k as f64 * 0.04).abs() < 1e-9,
            "row {k} is at t = {}",
            row[t]
        );
    }
    assert_eq!(s["telemetry_rows"].as_u64(), Some(rows.len() as u64));
    assert!(
        rows.iter().filter(|row| row[late] > 1.0).count() > 20,
        "the samples of the stall are marked late"
    );
    for w in rows.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        assert!(
            b[u].abs() <= 0.5 + 1e-12,
            "command outside the limit at t = {}",
            b[t]
        );
        // The reference follows the state across the gap: it never jumps further than
        // the pendulum itself moved.
        let jump = (b[r] - a[r]).abs() - (b[phi] - a[phi]).abs();
        assert!(jump < 0.3, "reference jumped by {jump} rad at t = {}", b[t]);
        assert!(
            (b[r] - b[phi]).abs() < 1.0,
            "the reference ran away from the pendulum at t = {}",
            b[t]
        );
    }
    // Control resumed: plans are in force again after the stall.
    let gens = col("generations");
    assert!(
        rows.iter().any(|row| row[t] > 7.0 && row[gens] > 0.0),
        "the MPC planned again after the stall"
    );
}

#[test]
fn a_stall_past_stall_stop_stops_safely_with_exit_7() {
    let (cfg, log) = config("stall-stop", "stall_stop = 0.5");
    let (tel, st) = (scratch("stall-stop.csv"), scratch("stall-stop.json"));
    let code = run_with_stop(&cfg, "9", 2.0, 1.5, &tel, &st);
    assert_eq!(code, 7, "a stall past stall_stop has its own exit code");
    let s = stats(&st);
    assert_eq!(s["stalls"]["count"], 1, "{s}");
    let last = s["stop"]["last_command"].as_array().unwrap();
    assert!(last.iter().all(|v| v.as_f64() == Some(0.0)), "{s}");
    assert!(
        s["stop"]["reason"].as_str().unwrap().contains("held off"),
        "{s}"
    );
    assert_eq!(log_kinds(&log, "stall")[0]["stopped"], true);
    let (_, rows) = read_rows(&tel);
    assert_eq!(s["telemetry_rows"].as_u64(), Some(rows.len() as u64));
    let end = rows.last().unwrap()[0];
    assert!(end > 3.0, "the rows run to the stop (last at t = {end})");
}
