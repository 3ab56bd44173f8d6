//! What the reliability battery found after arming, each held: a panic in any thread
//! stops the rig safely with exit 4 and complete statistics; a SIGTERM in the first
//! milliseconds after exec is a clean stop; a console's linger ends at a signal; a
//! restart onto an output that cannot take a row fails before arming; every log line a
//! full stderr did not take is counted; a tuning flood gets 429.

use std::io::Read;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::{beam_config, evompc_run, kill, read_rows, scratch};

fn stats(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}: {text}", path.display()))
}

/// Waits for `child` at most `within`; kills it and fails if it is still running.
fn wait_within(
    child: &mut std::process::Child,
    within: Duration,
    what: &str,
) -> std::process::ExitStatus {
    let until = Instant::now() + within;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > until {
            let _ = child.kill();
            panic!("{what}: still running after {within:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_panic_in_any_thread_after_arming_stops_safely_with_exit_4() {
    if !cfg!(debug_assertions) {
        eprintln!("SKIPPED: fault injection exists only in builds with debug assertions");
        return;
    }
    for site in ["main", "logger", "optimizer", "console"] {
        let (cfg, _log) = beam_config(&format!("panic-{site}"), "");
        let sock = scratch(&format!("panic-{site}.sock"));
        let (csv, st) = (
            scratch(&format!("panic-{site}.csv")),
            scratch(&format!("panic-{site}.json")),
        );
        let mut child = evompc_run(&cfg, "30")
            .arg("--telemetry")
            .arg(&csv)
            .arg("--stats-json")
            .arg(&st)
            .arg("--console")
            .arg(&sock)
            .env("EVOMPC_INJECT_PANIC", format!("{site}@1.0"))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let status = wait_within(&mut child, Duration::from_secs(20), site);
        let mut err = String::new();
        child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        assert_eq!(status.code(), Some(4), "{site}: {status}\n{err}");
        assert!(
            err.contains("internal error") && err.contains("injected panic"),
            "{site}: the log names the panic:\n{err}"
        );
        let doc = stats(&st);
        assert_eq!(doc["run"]["exit_code"], 4, "{site}: {doc}");
        assert!(
            doc["panic"]
                .as_str()
                .unwrap_or("")
                .contains("injected panic"),
            "{site}: {doc}"
        );
        let (_, rows) = read_rows(&csv);
        assert!(rows.len() > 10, "{site}: {} rows", rows.len());
        if site != "logger" {
            // The logger that records the stop is alive: the stop is its last word.
            assert_eq!(doc["stop"]["last_command"][0], 0.0, "{site}: {doc}");
            assert!(
                doc["stop"]["reason"]
                    .as_str()
                    .unwrap_or("")
                    .contains("internal"),
                "{site}: {doc}"
            );
        }
    }
}

/// Whether `pid` has SIGTERM blocked (its first instruction has run: the program blocks
/// the stop signals before anything else).
fn blocks_sigterm(pid: u32) -> bool {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("SigBlk:"))
        .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
        .is_some_and(|m| m & (1 << (libc::SIGTERM - 1)) != 0)
}

#[test]
fn a_sigterm_from_the_programs_first_instruction_on_is_a_clean_stop() {
    // Before the program's first instruction the process is still inside exec and the
    // dynamic loader (about a millisecond): nothing of it runs there, nothing is armed.
    let (cfg, _log) = beam_config("early-sigterm", "");
    for i in 0..12 {
        let mut child = evompc_run(&cfg, "30")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        while !blocks_sigterm(child.id()) {
            if t0.elapsed() > Duration::from_secs(5) {
                let _ = child.kill();
                panic!("the stop signals were never blocked");
            }
            std::hint::spin_loop();
        }
        // From then on, 0 to 5.5 ms later in 0.5 ms steps: clap, the configuration, the
        // threads' start.
        std::thread::sleep(Duration::from_micros(500 * i));
        kill(&child, libc::SIGTERM);
        let status = wait_within(&mut child, Duration::from_secs(10), "early SIGTERM");
        assert_eq!(
            (status.code(), status.signal()),
            (Some(0), None),
            "SIGTERM {} µs after the first instruction: {status}",
            500 * i
        );
    }
}

/// A 1 s run whose console lingers 30 s.
fn lingering(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let (cfg, _log) = beam_config(name, "");
    let sock = scratch(&format!("{name}.sock"));
    let text = std::fs::read_to_string(&cfg).unwrap()
        + &format!(
            "\n[console]\nlisten = \"{}\"\nlinger = 30\n",
            sock.display()
        );
    std::fs::write(&cfg, text).unwrap();
    (cfg, sock)
}

#[test]
fn a_signal_ends_the_consoles_linger_at_once() {
    let (cfg, sock) = lingering("linger");
    // Ended by its duration: it lingers, and a SIGTERM then ends the linger.
    let mut child = evompc_run(&cfg, "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    assert!(child.try_wait().unwrap().is_none(), "no linger at all");
    assert!(sock.exists(), "the console is not serving its linger");
    kill(&child, libc::SIGTERM);
    let sent = Instant::now();
    let status = wait_within(&mut child, Duration::from_secs(5), "SIGTERM in the linger");
    assert!(
        sent.elapsed() < Duration::from_secs(1),
        "{:?}",
        sent.elapsed()
    );
    assert_eq!(status.code(), Some(0));
    // Stopped by a SIGTERM: no 30 s linger after it.
    let mut child = evompc_run(&cfg, "30")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    kill(&child, libc::SIGTERM);
    let sent = Instant::now();
    let status = wait_within(&mut child, Duration::from_secs(5), "SIGTERM with a linger");
    assert!(
        sent.elapsed() < Duration::from_secs(1),
        "{:?}",
        sent.elapsed()
    );
    assert_eq!(status.code(), Some(0));
}

#[test]
fn a_restart_onto_an_output_that_cannot_take_a_row_fails_before_arming() {
    let (cfg, _log) = beam_config("no-room", "");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let text: String = text
        .lines()
        .filter(|l| !l.starts_with("deadline_log"))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&cfg, text).unwrap();
    let csv = scratch("no-room.csv");
    let mut c = evompc_run(&cfg, "5");
    c.arg("--telemetry").arg(&csv).stderr(Stdio::piped());
    // SAFETY: setrlimit between fork and exec only touches this child. The file may grow
    // to 200 bytes: a header, never a row.
    unsafe {
        c.pre_exec(|| {
            let r = libc::rlimit {
                rlim_cur: 200,
                rlim_max: 200,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("cannot take a row"), "{err}");
    assert!(!err.contains("armed"), "armed before refusing:\n{err}");
    assert!(!csv.exists(), "the refused run left its telemetry behind");
}

/// A pipe of one page, all but `room` bytes of it taken by one line of junk, whose read
/// end the test keeps unread until the daemon exits: a stderr that takes a few lines and
/// then blocks.
fn nearly_full_pipe(room: usize) -> (std::os::fd::OwnedFd, std::os::fd::OwnedFd) {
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

#[test]
fn every_log_line_a_full_stderr_did_not_take_is_counted() {
    let (cfg, _log) = beam_config("lost-lines", "");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("summary_interval = 10.0", "summary_interval = 1.0");
    std::fs::write(&cfg, text).unwrap();
    let st = scratch("lost-lines.json");
    let (read_end, write_end) = nearly_full_pipe(300);
    let mut child = evompc_run(&cfg, "3")
        .arg("--stats-json")
        .arg(&st)
        .stdout(Stdio::null())
        .stderr(Stdio::from(write_end))
        .spawn()
        .unwrap();
    let status = wait_within(&mut child, Duration::from_secs(20), "full stderr");
    assert_eq!(status.code(), Some(0));
    let mut received = String::new();
    // SAFETY: set the read end non-blocking; the daemon (the only writer) has exited.
    unsafe {
        use std::os::fd::AsRawFd;
        let fd = read_end.as_raw_fd();
        libc::fcntl(
            fd,
            libc::F_SETFL,
            libc::fcntl(fd, libc::F_GETFL) | libc::O_NONBLOCK,
        );
    }
    let _ = std::fs::File::from(read_end).read_to_string(&mut received);
    // Less the line of junk.
    let received = received.lines().count() as u64 - 1;
    let doc = stats(&st);
    let (lines, dropped) = (
        doc["log_lines"].as_u64().unwrap(),
        doc["log_lines_dropped"].as_u64().unwrap(),
    );
    assert!(
        dropped > 0,
        "the pipe never filled: {lines} lines, {received} received"
    );
    assert!(
        received >= lines - dropped,
        "{lines} lines logged, {dropped} counted as not delivered, but only {received} arrived"
    );
}

#[test]
fn a_tuning_flood_is_refused_with_429_past_a_small_rate() {
    use evompc::console::client::request;
    use evompc::console::Listen;
    let (cfg, _log) = beam_config("tune-flood", "");
    let (sock, token) = (scratch("tune-flood.sock"), scratch("tune-flood.token"));
    std::fs::write(&token, "flood-token-0123456789").unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
    let text = std::fs::read_to_string(&cfg).unwrap()
        + &format!(
            "\n[console]\nlisten = \"{}\"\ntoken_file = \"{}\"\n\n[console.tune]\n\"mpc.ea.sigma\" = [-1.0, 1.0]\n",
            sock.display(),
            token.display()
        );
    std::fs::write(&cfg, text).unwrap();
    let mut child = evompc_run(&cfg, "30")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let to = Listen::Unix(sock.clone());
    let t0 = Instant::now();
    while request(&to, "GET", "/stats", None, "").is_err() {
        assert!(t0.elapsed() < Duration::from_secs(20), "no console");
        std::thread::sleep(Duration::from_millis(50));
    }
    let codes: Vec<u16> = (0..30)
        .map(|i| {
            let body = format!("mpc.ea.sigma = {}\n", 0.001 + 1e-5 * i as f64);
            request(&to, "POST", "/tune", Some("flood-token-0123456789"), &body)
                .unwrap()
                .status
        })
        .collect();
    kill(&child, libc::SIGTERM);
    let _ = wait_within(&mut child, Duration::from_secs(10), "flooded daemon");
    let limited = codes.iter().filter(|&&c| c == 429).count();
    assert!(codes[..10].iter().all(|&c| c != 429), "{codes:?}");
    assert!(limited >= 15, "{codes:?}");
}
