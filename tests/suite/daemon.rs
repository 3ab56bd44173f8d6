//! The daemon as a process (`evompc run`) on the simulated driver, in real time: it damps
//! the beam, writes a telemetry row per T_s and a valid stats JSON; an artificially slow
//! optimizer produces deadline misses that are logged, counted and survived; SIGTERM
//! mid-run stops it cleanly with zero torque commanded last.

use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common;
use common::{
    assert_rows_on_the_grid, beam_config, evompc, evompc_run, kill, output_ok, read_rows, scratch,
};

const FREE_10S: f64 = 0.05795;

#[test]
fn daemon_damps_the_beam_in_real_time() {
    let (cfg, log) = beam_config("damp", "");
    let (tel, stats) = (scratch("damp.csv"), scratch("damp.json"));
    output_ok(
        evompc_run(&cfg, "12")
            .args(["--telemetry"])
            .arg(&tel)
            .arg("--stats-json")
            .arg(&stats),
    );
    let (header, rows) = read_rows(&tel);
    assert_eq!(
        &header[..6],
        ["t", "theta", "phi", "theta_dot", "phi_dot", "u"]
    );
    assert!(header.iter().any(|h| h == "alpha") && header.iter().any(|h| h == "generations"));
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert_rows_on_the_grid(&rows, 0.04, 0.001, &s);
    assert!((rows.last().unwrap()[0] - 12.0).abs() < 1e-9, "both ends");
    let first10: Vec<f64> = rows
        .iter()
        .filter(|r| r[0] <= 10.0 + 1e-9)
        .map(|r| r[1].abs())
        .collect();
    let mean = first10.iter().sum::<f64>() / first10.len() as f64;
    eprintln!("daemon: mean |θ| over 10 s = {mean:.5}");
    assert!(mean < 0.5 * FREE_10S, "mean |θ| {mean}");
    assert_eq!(
        s["servo"]["ticks"].as_u64().unwrap() + s["servo"]["missed_cycles"].as_u64().unwrap(),
        12_001
    );
    for phase in [
        "wake_latency_us",
        "read_us",
        "compute_us",
        "write_us",
        "tick_us",
    ] {
        let h = &s["servo"][phase];
        for q in ["p50", "p99", "p999", "max"] {
            assert!(h[q].as_f64().unwrap() >= 0.0, "{phase}.{q}");
        }
    }
    let g = &s["optimizer"]["generations_per_interval"];
    assert!(g["min"].as_u64().unwrap() <= g["median"].as_u64().unwrap());
    assert!(g["median"].as_u64().unwrap() >= 1, "the optimizer ran");
    assert_eq!(s["stop"]["reason"], "duration elapsed");
    assert_eq!(s["stop"]["last_command"], serde_json::json!([0.0]));
    assert_eq!(s["run"]["exit_code"], 0);
    // Every logged miss is a well-formed record (normally there are none or a few).
    if let Ok(text) = std::fs::read_to_string(&log) {
        for line in text.lines() {
            let v: Value = serde_json::from_str(line).unwrap();
            assert!(v["kind"].is_string() && v["t"].is_number());
        }
    }
}

#[test]
fn slow_optimizer_misses_are_logged_counted_and_survived() {
    // Each interval is 80 ms; from t = 1 s on, an optimizer that sleeps 250 ms first is
    // always late. The servo then plays the last plan's 1.28 s tail, then the safe action.
    // 5 s, not 4: under the whole suite's load the servo skips cycles and the late plans
    // that still land stretch the tail; at 4 s it ran out once, or not at all.
    let (cfg, log) = beam_config(
        "slow",
        "optimizer_delay = 0.25\noptimizer_delay_after = 1.0",
    );
    let (tel, stats) = (scratch("slow.csv"), scratch("slow.json"));
    let out = evompc_run(&cfg, "5")
        .args(["--telemetry"])
        .arg(&tel)
        .arg("--stats-json")
        .arg(&stats)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "survived: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("deadline miss"),
        "a human warning: {stderr}"
    );
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let m = &s["misses"];
    eprintln!("slow optimizer misses: {m}");
    assert!(m["late_plan"].as_u64().unwrap() > 0);
    assert!(m["optimizer_busy"].as_u64().unwrap() > 0);
    assert!(
        m["plan_exhausted"].as_u64().unwrap() > 0,
        "the tail ran out, the safe action took over"
    );
    let kinds: Vec<String> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<Value>(l).unwrap()["kind"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    for k in ["late_plan", "optimizer_busy", "plan_exhausted"] {
        assert!(kinds.iter().any(|x| x == k), "{k} logged");
    }
    // The servo never waited: every sample still has its row.
    let (_, rows) = read_rows(&tel);
    assert_rows_on_the_grid(&rows, 0.04, 0.001, &s);
    assert!((rows.last().unwrap()[0] - 5.0).abs() < 1e-9, "both ends");
    // Once the plan is exhausted the reference is held still ("hold"): the last second
    // of φ_d is constant.
    let (header, _) = read_rows(&tel);
    let r = header.iter().position(|h| h == "ref_phi").unwrap();
    let tail: Vec<f64> = rows[101..].iter().map(|row| row[r]).collect();
    assert!(
        tail.iter().all(|v| (v - tail[0]).abs() < 1e-12),
        "φ_d held: {tail:?}"
    );
}

#[test]
fn sigterm_stops_safely_and_keeps_all_telemetry() {
    let (cfg, _log) = beam_config("term", "");
    let (tel, stats) = (scratch("term.csv"), scratch("term.json"));
    let mut child = evompc_run(&cfg, "60")
        .args(["--telemetry"])
        .arg(&tel)
        .arg("--stats-json")
        .arg(&stats)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    kill(&child, libc::SIGTERM);
    let sent = Instant::now();
    let status = child.wait().unwrap();
    assert!(sent.elapsed() < Duration::from_secs(5));
    assert_eq!(status.code(), Some(0));
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert!(
        s["stop"]["reason"].as_str().unwrap().starts_with("signal"),
        "{}",
        s["stop"]
    );
    assert_eq!(
        s["stop"]["last_command"],
        serde_json::json!([0.0]),
        "zero torque commanded last"
    );
    let stop_t = s["stop"]["t"].as_f64().unwrap();
    let (_, rows) = read_rows(&tel);
    assert_rows_on_the_grid(&rows, 0.04, 0.001, &s);
    let last = rows.last().unwrap()[0];
    assert!(
        stop_t - last < 0.04 + 1e-9,
        "telemetry complete up to the stop ({last} vs {stop_t})"
    );
    assert!(rows.len() > 40, "ran about 2.5 s: {} rows", rows.len());
}

#[test]
fn a_broken_config_exits_with_the_setup_code() {
    let bad = scratch("bad.toml");
    std::fs::write(&bad, "[plant]\nkind = \"beam\"\n").unwrap();
    let out = evompc()
        .args(["run", "--config"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad.toml:"));
}

#[test]
fn a_dying_optimizer_thread_stops_the_rig_safely_with_exit_4() {
    let (cfg, _log) = beam_config("panic", "fail_optimizer_after = 1.0");
    let stats = scratch("panic.json");
    let out = evompc_run(&cfg, "10")
        .args(["--stats-json"])
        .arg(&stats)
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(4),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert!(
        s["stop"]["t"].as_f64().unwrap() < 3.0,
        "stopped soon after the death: {}",
        s["stop"]
    );
    assert_eq!(s["stop"]["last_command"], serde_json::json!([0.0]));
    assert!(String::from_utf8_lossy(&out.stderr).contains("optimizer thread panicked"));
}

#[test]
fn sighup_reopens_the_deadline_log() {
    // Misses start at t = 1.5 s; the log is moved away at 1 s, as logrotate does, then
    // SIGHUP: the records after it land in a new file at the configured path.
    let (cfg, log) = beam_config("hup", "optimizer_delay = 0.25\noptimizer_delay_after = 1.5");
    let mut child = evompc_run(&cfg, "4").stderr(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    let rotated = log.with_extension("jsonl.1");
    let _ = std::fs::rename(&log, &rotated);
    kill(&child, libc::SIGHUP);
    assert!(child.wait().unwrap().success());
    let text = std::fs::read_to_string(&log).expect("reopened at the configured path");
    assert!(
        text.lines().any(|l| l.contains("\"kind\":\"late_plan\"")),
        "{text}"
    );
}
