//! A real-time optimizer shares its CPU: a normal-priority process beside the default
//! job (what a serial board's replies go through) keeps answering within milliseconds,
//! the kernel's RT throttling never freezes the servo, and a configuration whose real-time
//! threads would exceed the kernel's budget is refused.

use std::io::{Read, Write};
use std::os::fd::{FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use crate::common;
use common::{evompc, evompc_run, scratch, spawn_quiet};

/// The shipped default job, real-time optimizer included, with its miss log in scratch.
fn shipped_beam(name: &str, extra: &[(&str, &str)]) -> (PathBuf, PathBuf) {
    let mut text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-lab.toml"))
            .unwrap();
    let log = scratch(&format!("{name}.jsonl"));
    text = text.replace(
        "deadline_log = \"deadline-misses.jsonl\"",
        &format!("deadline_log = \"{}\"", log.display()),
    );
    for (from, to) in extra {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, to);
    }
    let cfg = scratch(&format!("{name}.toml"));
    std::fs::write(&cfg, text).unwrap();
    (cfg, log)
}

/// A pty whose other end is `cat` in raw mode: a normal-priority process that answers
/// every byte, through the kernel's tty layer as a serial board's replies come.
struct Echo {
    master: std::fs::File,
    child: std::process::Child,
}

impl Echo {
    fn start() -> Echo {
        let (mut m, mut s) = (0, 0);
        // SAFETY: openpty fills two fresh descriptors that we then own; tcgetattr and
        // tcsetattr act on the slave only.
        let (master, slave) = unsafe {
            assert_eq!(
                libc::openpty(
                    &mut m,
                    &mut s,
                    std::ptr::null_mut(),
                    std::ptr::null(),
                    std::ptr::null()
                ),
                0
            );
            let mut t: libc::termios = std::mem::zeroed();
            libc::tcgetattr(s, &mut t);
            libc::cfmakeraw(&mut t);
            libc::tcsetattr(s, libc::TCSANOW, &t);
            (OwnedFd::from_raw_fd(m), OwnedFd::from_raw_fd(s))
        };
        let out = slave.try_clone().unwrap();
        let child = std::process::Command::new("cat")
            .stdin(Stdio::from(slave))
            .stdout(Stdio::from(out))
            .spawn()
            .unwrap();
        Echo {
            master: std::fs::File::from(master),
            child,
        }
    }

    /// Round trips (ms) of one byte, one a millisecond, for `secs`.
    fn round_trips(&mut self, secs: f64) -> Vec<f64> {
        let mut rtt = Vec::new();
        let end = Instant::now() + Duration::from_secs_f64(secs);
        let mut b = [0u8; 16];
        while Instant::now() < end {
            let t = Instant::now();
            self.master.write_all(b"x").unwrap();
            let n = self.master.read(&mut b).unwrap();
            assert_eq!(n, 1);
            rtt.push(t.elapsed().as_secs_f64() * 1e3);
            std::thread::sleep(Duration::from_millis(1));
        }
        rtt.sort_by(f64::total_cmp);
        rtt
    }
}

impl Drop for Echo {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn p99(sorted: &[f64]) -> f64 {
    sorted[(sorted.len() as f64 * 0.99) as usize]
}

#[test]
fn a_normal_priority_process_answers_within_5_ms_beside_the_default_job() {
    let mut echo = Echo::start();
    // The host's own latency first, so that a noisy machine is not blamed on the daemon.
    let alone = echo.round_trips(1.5);
    let (cfg, _log) = shipped_beam("beside", &[]);
    let st = scratch("beside.json");
    let mut daemon = spawn_quiet(&cfg, "7", &st, &[]);
    std::thread::sleep(Duration::from_millis(800));
    let beside = echo.round_trips(5.0);
    assert!(daemon.wait().unwrap().success());
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&st).unwrap()).unwrap();
    let rt = &s["run"]["rt"]["optimizer"];
    eprintln!(
        "echo round trip p99: {:.3} ms alone, {:.3} ms beside the daemon (optimizer {rt})",
        p99(&alone),
        p99(&beside)
    );
    assert!(
        p99(&beside) < 5.0 + p99(&alone),
        "p99 {:.3} ms beside the daemon, {:.3} ms alone",
        p99(&beside),
        p99(&alone)
    );
    assert_eq!(
        s["optimizer"]["plans_on_time"], s["optimizer"]["plans"],
        "and the plans stay on time: {}",
        s["optimizer"]
    );
}

#[test]
fn a_long_interval_at_real_time_priority_never_trips_rt_throttling() {
    // T_c = 10 s with a 1 s margin: a search that computed through the interval would use
    // the kernel's whole RT budget and freeze the servo ~50 ms every second.
    let (cfg, log) = shipped_beam(
        "throttle",
        &[
            ("sample_period = 0.04", "sample_period = 5.0"),
            ("deadline_margin = 0.008", "deadline_margin = 1.0"),
        ],
    );
    let st = scratch("throttle.json");
    let out = evompc_run(&cfg, "6")
        .arg("--stats-json")
        .arg(&st)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let long: Vec<serde_json::Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "overrun" && v["lateness_us"].as_f64().unwrap_or(0.0) > 20e3)
        .collect();
    assert!(
        long.len() <= 1,
        "{} freezes of more than 20 ms in 6 s: {long:?}",
        long.len()
    );
}

#[test]
fn a_configuration_over_the_kernels_rt_budget_is_refused() {
    for (extra, why) in [
        ("optimizer_duty = 0.9", "daemon.optimizer_duty"),
        (
            "optimizer_cpu = 1\n[mpc]\nthreads = 2",
            "daemon.optimizer_duty",
        ),
        ("optimizer_slice = 0.5", "daemon.optimizer_slice"),
    ] {
        let (cfg, _) = shipped_beam("budget", &[]);
        let text = std::fs::read_to_string(&cfg).unwrap();
        let text = match extra.split_once("\n[mpc]\n") {
            Some((daemon, mpc)) => text
                .replace(
                    "summary_interval = 10.0",
                    &format!("summary_interval = 10.0\n{daemon}"),
                )
                .replace("[mpc]\n", &format!("[mpc]\n{mpc}\n")),
            None => text.replace(
                "summary_interval = 10.0",
                &format!("summary_interval = 10.0\n{extra}"),
            ),
        };
        std::fs::write(&cfg, text).unwrap();
        let out = evompc().arg("check-config").arg(&cfg).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra}: {err}");
        assert!(err.contains(why), "{extra}: {err}");
    }
}
