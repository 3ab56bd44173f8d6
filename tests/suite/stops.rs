//! Stopping the daemon the way systemd and users do, and what must never block it: 50
//! SIGTERMs at random moments (from the first milliseconds after the program's first
//! instruction on, with stdout and stderr
//! piped, closed or at /dev/null) all exit 0 with zero torque last and the telemetry
//! complete; a 5 s sample period still stops within 200 ms; a starved optimizer trips the
//! plan-health fallback; the servo thread never waits on a futex; two daemons in one
//! process do not share a clock origin.

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common;
use common::{
    assert_rows_on_the_grid, beam_config, evompc, evompc_run, futex_calls, kill, read_rows,
    scratch, servo_tid, spawn_quiet, strace_available,
};

fn stats(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[derive(Clone, Copy, Debug)]
enum Outputs {
    Piped,
    Closed,
    DevNull,
}

/// Deterministic moments (s after spawn): ten in the first 100 ms (start-up, arming),
/// the rest spread over 2.5 s, so every phase of T_c = 80 ms is hit.
fn moments() -> Vec<f64> {
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..50)
        .map(|i| {
            if i < 10 {
                0.1 * next()
            } else {
                0.1 + 2.4 * next()
            }
        })
        .collect()
}

#[test]
fn fifty_sigterms_at_random_moments_all_stop_safely_with_exit_0() {
    let (cfg, _log) = beam_config("storm", "");
    for (i, at) in moments().into_iter().enumerate() {
        let outputs = [Outputs::Piped, Outputs::Closed, Outputs::DevNull][i % 3];
        let (tel, st) = (
            scratch(&format!("storm{i}.csv")),
            scratch(&format!("storm{i}.json")),
        );
        let _ = std::fs::remove_file(&tel);
        let _ = std::fs::remove_file(&st);
        let mut cmd = evompc();
        cmd.args(["run", "--config"])
            .arg(&cfg)
            .args(["--duration", "30", "--telemetry"])
            .arg(&tel)
            .arg("--stats-json")
            .arg(&st);
        match outputs {
            Outputs::Piped => {
                cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
            }
            Outputs::DevNull => {
                cmd.stdout(Stdio::null()).stderr(Stdio::null());
            }
            Outputs::Closed => {
                // SAFETY: close(2) of the child's own stdout/stderr between fork and exec.
                unsafe {
                    cmd.pre_exec(|| {
                        libc::close(1);
                        libc::close(2);
                        Ok(())
                    });
                }
            }
        }
        let mut child = cmd.spawn().unwrap();
        // From the program's first instruction (docs/daemon.md: a signal inside exec
        // itself, before any of the program runs, keeps its default action; a loaded
        // machine can keep a process there for over 10 ms).
        common::wait_for_first_instruction(&mut child);
        std::thread::sleep(Duration::from_secs_f64(at));
        kill(&child, libc::SIGTERM);
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        let what = format!("run {i}: SIGTERM at {at:.3} s, {outputs:?}: {stderr}");
        assert_eq!(out.status.code(), Some(0), "{what}");
        assert!(
            !stderr.contains("died") && !stderr.contains("panicked"),
            "{what}"
        );
        let s = stats(&st);
        assert!(
            s["stop"]["reason"].as_str().unwrap().starts_with("signal"),
            "{what}: {}",
            s["stop"]
        );
        assert_eq!(s["run"]["exit_code"], 0, "{what}");
        if let Some(t_stop) = s["stop"]["t"].as_f64() {
            // Armed: zero torque last, and a row for every sample up to the stop.
            assert_eq!(
                s["stop"]["last_command"],
                serde_json::json!([0.0]),
                "{what}"
            );
            let (header, rows) = read_rows(&tel);
            assert_eq!(header[0], "t", "{what}: the CSV holds telemetry only");
            assert_rows_on_the_grid(&rows, 0.04, 0.001, &s);
            let last = rows.last().map(|r| r[0]).unwrap_or(0.0);
            // A sample whose ticks an overrun skipped was never played and has no row;
            // only then may the rows end more than one sample before the stop.
            let skipped = s["servo"]["missed_cycles"].as_u64().unwrap_or(0) > 0;
            let allowed = if skipped { 2.0 * 0.04 } else { 0.04 };
            assert!(
                t_stop - last < allowed + 1e-9,
                "{what}: rows end at {last}, stop at {t_stop}"
            );
        }
    }
}

#[test]
fn a_stop_does_not_wait_for_a_long_interval() {
    // T_s = 5 s, H = 2: the optimizer searches for ~10 s per interval; it must see the stop
    // within a rollout, not at the end of its interval.
    let (cfg, _log) = beam_config("long", "");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("sample_period = 0.04", "sample_period = 5.0")
        .replace("max_generations = 400\n", "");
    std::fs::write(&cfg, text).unwrap();
    let child = evompc_run(&cfg, "60")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    kill(&child, libc::SIGTERM);
    let sent = Instant::now();
    let out = child.wait_with_output().unwrap();
    let took = sent.elapsed();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        took < Duration::from_millis(200),
        "exit {took:?} after SIGTERM"
    );
}

fn starved(name: &str, fallback: &str) -> (std::process::Output, Value, std::path::PathBuf) {
    // From t = 1 s on the optimizer sleeps 250 ms per interval of 80 ms: every plan late.
    let (cfg, log) = beam_config(
        name,
        &format!(
            "optimizer_delay = 0.25\noptimizer_delay_after = 1.0\nmax_bad_intervals = 4\nfallback = \"{fallback}\""
        ),
    );
    let (tel, st) = (
        scratch(&format!("{name}.csv")),
        scratch(&format!("{name}.json")),
    );
    let out = evompc_run(&cfg, "4")
        .args(["--telemetry"])
        .arg(&tel)
        .arg("--stats-json")
        .arg(&st)
        .output()
        .unwrap();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        text.lines()
            .any(|l| l.contains("\"kind\":\"plan_health_fallback\"")),
        "the miss log records the alarm: {text}"
    );
    (out, stats(&st), tel)
}

#[test]
fn a_starved_optimizer_hands_control_to_the_inner_pd() {
    let (out, s, tel) = starved("health-pd", "pd");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("ALARM plan health"), "{stderr}");
    let h = &s["plan_health"];
    assert_eq!(h["fallbacks"], 1);
    assert_eq!(h["law"], "pd");
    assert_eq!(h["bad_intervals"], 4);
    let t_alarm = h["t"].as_f64().unwrap();
    assert!((1.0..2.0).contains(&t_alarm), "alarm at {t_alarm}");
    // From the alarm on, the PD regulates φ to zero: its reference is exactly 0.
    let (header, rows) = read_rows(&tel);
    let r = header.iter().position(|h| h == "ref_phi").unwrap();
    let after: Vec<&Vec<f64>> = rows.iter().filter(|row| row[0] >= t_alarm).collect();
    assert!(after.len() > 50);
    assert!(
        after.iter().all(|row| row[r] == 0.0),
        "ref_phi after the alarm"
    );
    assert!(rows.iter().any(|row| row[0] < t_alarm && row[r] != 0.0));
}

#[test]
fn a_starved_optimizer_with_fallback_stop_ends_the_run_with_exit_5() {
    let (out, s, _) = starved("health-stop", "stop");
    assert_eq!(
        out.status.code(),
        Some(5),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(s["plan_health"]["law"], "stop");
    assert!(s["stop"]["reason"]
        .as_str()
        .unwrap()
        .contains("plan health"));
    assert_eq!(s["stop"]["last_command"], serde_json::json!([0.0]));
    assert!(s["stop"]["t"].as_f64().unwrap() < 2.0);
    assert_eq!(s["run"]["exit_code"], 5);
}

#[test]
fn the_servo_thread_never_waits_on_a_futex() {
    if !strace_available() {
        return;
    }
    let (cfg, _log) = beam_config("futex", "");
    let mut child = evompc_run(&cfg, "8").stderr(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let tid = servo_tid(child.id()).expect("the servo thread is named evompc-servo");
    // Steady state: 2.5 s of hand-overs (about 30 plans) under the tracer.
    let trace = scratch("futex.trace");
    common::strace_for(child.id(), "2.5", "futex", &trace);
    assert!(child.wait().unwrap().success());
    let (waits, wakes) = futex_calls(&trace, tid);
    assert!(waits.is_empty(), "the servo thread waited: {waits:?}");
    assert!(
        wakes > 5,
        "the servo woke the optimizer at hand-overs ({wakes} wakes)"
    );
}

#[test]
fn two_daemons_in_one_process_keep_their_own_clocks() {
    use evompc::config::Config;
    use evompc::daemon::{run, ExitCode};
    use evompc::RunOptions;
    // No generation cap: each optimizer searches until its own deadline, so a shared
    // clock origin would make the first daemon's plans all late.
    let configs: Vec<Config> = ["twin-a", "twin-b"]
        .iter()
        .map(|n| {
            let (p, _) = beam_config(n, "");
            let text = std::fs::read_to_string(&p)
                .unwrap()
                .replace("max_generations = 400\n", "");
            std::fs::write(&p, text).unwrap();
            Config::load(&p).unwrap()
        })
        .collect();
    let outs: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = configs
            .iter()
            .enumerate()
            .map(|(i, cfg)| {
                s.spawn(move || {
                    std::thread::sleep(Duration::from_millis(700 * i as u64));
                    run(
                        cfg,
                        &RunOptions {
                            duration: Some(3.0),
                            ..RunOptions::default()
                        },
                    )
                    .unwrap()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (i, o) in outs.iter().enumerate() {
        assert_eq!(o.exit_code, ExitCode::Ok, "daemon {i}: {:?}", o.reason);
        let plans = o.stats["optimizer"]["plans"].as_u64().unwrap();
        let on_time = o.stats["optimizer"]["plans_on_time"].as_u64().unwrap();
        assert!(plans >= 30, "daemon {i}: {plans} plans");
        assert!(
            on_time * 10 >= plans * 8,
            "daemon {i}: {on_time} of {plans} plans on time"
        );
        assert_eq!(o.stats["telemetry_rows"].as_u64(), Some(76), "daemon {i}");
    }
}

#[test]
fn sigquit_and_sigusr_stop_safely_like_sigterm() {
    // Their default action would kill the daemon with the actuator still driving.
    let (cfg, _log) = beam_config("sigquit", "");
    for (i, sig) in [libc::SIGQUIT, libc::SIGUSR1, libc::SIGUSR2]
        .into_iter()
        .enumerate()
    {
        let st = scratch(&format!("sigquit{i}.json"));
        let child = evompc_run(&cfg, "30")
            .arg("--stats-json")
            .arg(&st)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(1200));
        kill(&child, sig);
        let out = child.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(0), "signal {sig}");
        let s = stats(&st);
        assert!(s["stop"]["reason"].as_str().unwrap().starts_with("signal"));
        assert_eq!(
            s["stop"]["last_command"],
            serde_json::json!([0.0]),
            "signal {sig}"
        );
    }
}

/// A pipe of 4 KiB, already full, whose read end nobody reads: what a daemon's stderr is
/// when the process that started it stopped reading.
fn full_pipe() -> (std::os::fd::OwnedFd, std::os::fd::OwnedFd) {
    common::nearly_full_pipe(0)
}

#[test]
fn a_daemon_whose_stderr_is_a_full_pipe_still_stops_within_200_ms() {
    // A summary line every second and the start-up lines: every write would block.
    let cfg = common::beam_config_summarising("fullpipe");
    // The same 2 s run with stderr at /dev/null, from spawn to exit: what a duration stop
    // takes with nothing in its way.
    let spawned = Instant::now();
    let st = scratch("fullpipe-free.json");
    let mut free = spawn_quiet(&cfg, "2.0", &st, &[]);
    assert!(free.wait().unwrap().success());
    let unhindered = spawned.elapsed();
    for stop in ["SIGTERM", "duration", "second SIGINT"] {
        let (_read_end, write_end) = full_pipe();
        let st = scratch("fullpipe.json");
        let seconds = if stop == "duration" { "2.0" } else { "30" };
        let mut child = evompc_run(&cfg, seconds)
            .arg("--stats-json")
            .arg(&st)
            .stdout(Stdio::null())
            .stderr(Stdio::from(write_end))
            .spawn()
            .unwrap();
        let spawned = Instant::now();
        if stop != "duration" {
            std::thread::sleep(Duration::from_millis(2500));
        }
        let sent = Instant::now();
        match stop {
            "SIGTERM" => kill(&child, libc::SIGTERM),
            "second SIGINT" => {
                kill(&child, libc::SIGINT);
                kill(&child, libc::SIGINT);
            }
            _ => {}
        }
        let deadline = sent + Duration::from_secs(5);
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break Some(s);
            }
            if Instant::now() > deadline {
                break None;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        let took = sent.elapsed();
        let Some(status) = status else {
            let _ = child.kill();
            panic!("{stop}: still running 5 s later with a full stderr");
        };
        if stop == "duration" {
            let run = spawned.elapsed();
            assert!(
                run < unhindered + Duration::from_millis(200),
                "a 2 s run took {run:?} with a full stderr, {unhindered:?} without"
            );
        } else {
            assert!(
                took < Duration::from_millis(200),
                "{stop}: exit {took:?} after the stop"
            );
        }
        assert!(matches!(status.code(), Some(0 | 130)), "{stop}: {status}");
        if stop != "second SIGINT" {
            let s = stats(&st);
            assert!(
                s["log_lines_dropped"].is_u64(),
                "the stats say how many lines stderr did not take: {s}"
            );
        }
    }
}

#[test]
fn the_stop_reason_names_the_signal_that_asked_for_it() {
    let (cfg, _log) = beam_config("signame", "");
    for (sig, name) in [
        (libc::SIGQUIT, "SIGQUIT"),
        (libc::SIGUSR1, "SIGUSR1"),
        (libc::SIGUSR2, "SIGUSR2"),
        (libc::SIGTERM, "SIGTERM"),
    ] {
        let st = scratch(&format!("signame-{name}.json"));
        let mut child = spawn_quiet(&cfg, "30", &st, &[]);
        std::thread::sleep(Duration::from_millis(800));
        kill(&child, sig);
        assert_eq!(child.wait().unwrap().code(), Some(0), "{name}");
        let s = stats(&st);
        assert_eq!(s["stop"]["reason"], format!("signal {name}"), "{s}");
    }
}

#[test]
fn under_systemd_every_log_line_carries_its_syslog_priority() {
    let (cfg, _log) = beam_config("journal", "");
    let out = evompc_run(&cfg, "0.5")
        .env("JOURNAL_STREAM", "8:12345")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.lines().count() >= 2, "{err}");
    for l in err.lines() {
        assert!(
            ["<3>", "<4>", "<6>", "<7>"]
                .iter()
                .any(|p| l.starts_with(p)),
            "a line the journal would file without its priority: {l}"
        );
    }
    assert!(err.contains("<6>servo stopped at t = 0.500 s"), "{err}");
}
