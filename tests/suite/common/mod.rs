//! Helpers shared by the tests that run the daemon as a process.
// The no-allocation binaries do not link it; the suite's modules each use a subset.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};

/// A fresh path in the test's scratch directory: whatever an earlier run left there is
/// removed (outputs are never overwritten without --force).
pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("daemon");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    let _ = std::fs::remove_file(&path);
    path
}

/// config/beam-lab.toml (the chapter's lab job) with the deadline log moved to scratch and `[daemon]` extras.
pub fn beam_config(name: &str, daemon_extra: &str) -> (PathBuf, PathBuf) {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-lab.toml"))
            .unwrap();
    let log = scratch(&format!("{name}.jsonl"));
    let _ = std::fs::remove_file(&log);
    let text = text.replace(
        "deadline_log = \"deadline-misses.jsonl\"",
        // A cap keeps three concurrent daemons from saturating two cores, and normal
        // scheduling keeps their optimizers from starving the other tests that run
        // beside them (the shipped real-time default is measured by `evompc bench`).
        &format!(
            "deadline_log = \"{}\"\nmax_generations = 400\n{daemon_extra}",
            log.display()
        ),
    );
    let text = text.replace("optimizer_priority = 70", "optimizer_priority = 0");
    let path = scratch(&format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    (path, log)
}

/// [`beam_config`] with a summary line in the log every second.
pub fn beam_config_summarising(name: &str) -> PathBuf {
    let (cfg, _log) = beam_config(name, "");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("summary_interval = 10.0", "summary_interval = 1.0");
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// The text of a shipped configuration, `config/NAME`.
pub fn shipped(name: &str) -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name),
    )
    .unwrap()
}

pub fn evompc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_evompc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// Runs `cmd` to its end and asserts that it succeeded, with its stderr as the message.
pub fn output_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

pub fn read_rows(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let mut r = csv::Reader::from_path(path).unwrap();
    let header = r.headers().unwrap().iter().map(String::from).collect();
    let rows = r
        .records()
        .map(|rec| {
            rec.unwrap()
                .iter()
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    (header, rows)
}

/// A row per T_s sample from t = 0 on, consecutive and without a gap, as the daemon's
/// stats JSON `s` reports: a sample whose ticks an overrun skipped still gets its row,
/// written late and marked in the `late` column (never dropped).
pub fn assert_rows_on_the_grid(
    rows: &[Vec<f64>],
    ts: f64,
    _servo_period: f64,
    s: &serde_json::Value,
) {
    for (k, r) in rows.iter().enumerate() {
        assert!(
            (r[0] - k as f64 * ts).abs() < 1e-9,
            "row {k} is at t = {}, not {} (a sample without its row, or off the T_s grid)",
            r[0],
            k as f64 * ts
        );
    }
    assert_eq!(
        s["telemetry_rows"].as_u64(),
        Some(rows.len() as u64),
        "every row the daemon made is in the file"
    );
}

/// The TID of the daemon's servo thread (it is named `evompc-servo`).
pub fn servo_tid(pid: u32) -> Option<u32> {
    for e in std::fs::read_dir(format!("/proc/{pid}/task")).ok()? {
        let e = e.ok()?;
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        if comm.trim() == "evompc-servo" {
            return e.file_name().to_str()?.parse().ok();
        }
    }
    None
}

/// Whether strace is installed (.ci/run installs it); says so when it is not.
pub fn strace_available() -> bool {
    available("strace", has_command("strace"))
}

/// Whether `cmd` is on the PATH.
pub fn has_command(cmd: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {cmd}")])
        .stdout(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// `present`, for a test that needs `what`: where it is missing the test says SKIPPED on
/// stderr and returns, except under `CI=true`, where it fails, because CI installs every
/// tool and a skip there would report green for a test that never ran.
pub fn available(what: &str, present: bool) -> bool {
    if present {
        return true;
    }
    let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
    assert!(!ci, "{what} is missing under CI=true; .ci/run installs it");
    eprintln!("SKIPPED: {what} is missing (.ci/run installs it)");
    false
}

/// Traces process `pid`'s `calls` (e.g. `futex`) on every thread into `trace` for
/// `seconds`, or until it exits.
pub fn strace_for(pid: u32, seconds: &str, calls: &str, trace: &Path) {
    let status = Command::new("timeout")
        .args(["-s", "INT", seconds, "strace", "--seccomp-bpf", "-f"])
        .args(["-e", &format!("trace={calls}"), "-o"])
        .arg(trace)
        .args(["-p", &pid.to_string()])
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.code().is_some(), "strace ended by a signal");
}

/// The lines of an `strace -f -o FILE` trace made by thread `tid`, and by the others.
pub fn trace_lines(trace: &Path, tid: u32) -> (Vec<String>, Vec<String>) {
    let text = std::fs::read_to_string(trace).unwrap();
    let tid = tid.to_string();
    text.lines()
        .map(String::from)
        .partition(|l| l.split_whitespace().next() == Some(tid.as_str()))
}

/// The FUTEX_WAIT calls (their lines) and the number of FUTEX_WAKE calls that thread
/// `tid` made in an `strace -f -e trace=futex -o FILE` trace.
pub fn futex_calls(trace: &Path, tid: u32) -> (Vec<String>, usize) {
    let (mine, _) = trace_lines(trace, tid);
    let waits = mine
        .iter()
        .filter(|l| l.contains("FUTEX_WAIT"))
        .map(|l| l.to_string())
        .collect();
    let wakes = mine.iter().filter(|l| l.contains("FUTEX_WAKE")).count();
    (waits, wakes)
}

/// `evompc run --config CFG --duration SECONDS`, from the crate root.
pub fn evompc_run(cfg: &Path, seconds: &str) -> Command {
    let mut c = evompc();
    c.args(["run", "--config"])
        .arg(cfg)
        .args(["--duration", seconds]);
    c
}

/// `evompc run` for `seconds` with its statistics to `stats` (and `extra` arguments),
/// stdout and stderr at /dev/null, started.
pub fn spawn_quiet(cfg: &Path, seconds: &str, stats: &Path, extra: &[&std::ffi::OsStr]) -> Child {
    evompc_run(cfg, seconds)
        .arg("--stats-json")
        .arg(stats)
        .args(extra)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

/// Sends `sig` to a child process.
pub fn kill(child: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, sig) };
}

/// The closed loop of the config `text` with `seed`, for `duration` s on the virtual
/// clock, every row kept.
pub fn simulate(text: &str, duration: f64, seed: u64) -> evompc::sim::Outcome {
    let mut cfg = evompc::config::Config::parse(text, Path::new("test.toml")).unwrap();
    cfg.set_seed(seed);
    evompc::sim::Simulation::new(&cfg)
        .run(&evompc::RunOptions {
            duration: Some(duration),
            keep_rows: true,
            ..evompc::RunOptions::default()
        })
        .unwrap()
}

/// A pipe of one page, all but `room` bytes of it taken by one line of junk, whose read
/// end the test keeps unread until the daemon exits: a stderr that takes a few lines and
/// then blocks.
pub fn nearly_full_pipe(room: usize) -> (std::os::fd::OwnedFd, std::os::fd::OwnedFd) {
    use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
    let mut fds = [0; 2];
    // SAFETY: pipe(2) fills two fresh descriptors that we then own; fcntl and write act
    // on them only.
    unsafe {
        assert_eq!(libc::pipe(fds.as_mut_ptr()), 0);
        let (r, w) = (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1]));
        let size = libc::fcntl(w.as_raw_fd(), libc::F_SETPIPE_SZ, 4096);
        assert!(size >= 4096, "F_SETPIPE_SZ: {size}");
        let mut junk = vec![b'x'; size as usize - room];
        *junk.last_mut().unwrap() = b'\n';
        assert_eq!(
            libc::write(w.as_raw_fd(), junk.as_ptr().cast(), junk.len()),
            junk.len() as isize
        );
        (r, w)
    }
}

/// Whether `pid` has SIGTERM blocked (its first instruction has run: the program blocks
/// the stop signals before anything else).
pub fn blocks_sigterm(pid: u32) -> bool {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("SigBlk:"))
        .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
        .is_some_and(|m| m & (1 << (libc::SIGTERM - 1)) != 0)
}

/// Waits until `child` has run its first instruction (it blocks the stop signals there):
/// before it, the process is still inside exec and the loader, where a signal still has
/// its default action and nothing of the program has run.
pub fn wait_for_first_instruction(child: &mut Child) {
    let t0 = std::time::Instant::now();
    while !blocks_sigterm(child.id()) {
        if t0.elapsed() > std::time::Duration::from_secs(5) {
            let _ = child.kill();
            panic!("the stop signals were never blocked");
        }
        std::hint::spin_loop();
    }
}
