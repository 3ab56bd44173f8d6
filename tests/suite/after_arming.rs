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

use crate::common::{
    beam_config, evompc_run, kill, nearly_full_pipe, read_rows, scratch, wait_for_first_instruction,
};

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
        wait_for_first_instruction(&mut child);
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
    sigterm_ends_it_at_once(&mut child, "SIGTERM in the linger");
    // Stopped by a SIGTERM: no 30 s linger after it.
    let mut child = evompc_run(&cfg, "30")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    sigterm_ends_it_at_once(&mut child, "SIGTERM with a linger");
}

/// A SIGTERM to `child` ends it with exit 0 within a second.
fn sigterm_ends_it_at_once(child: &mut std::process::Child, what: &str) {
    kill(child, libc::SIGTERM);
    let sent = Instant::now();
    let status = wait_within(child, Duration::from_secs(5), what);
    assert!(
        sent.elapsed() < Duration::from_secs(1),
        "{what}: {:?}",
        sent.elapsed()
    );
    assert_eq!(status.code(), Some(0), "{what}");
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

#[test]
fn every_log_line_a_full_stderr_did_not_take_is_counted() {
    let cfg = crate::common::beam_config_summarising("lost-lines");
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

#[test]
fn a_subcommand_whose_stdout_is_closed_says_so_with_exit_6() {
    let mut c = crate::common::evompc();
    c.arg("plants").stderr(Stdio::piped());
    // SAFETY: close(2) of the child's own stdout between fork and exec.
    unsafe {
        c.pre_exec(|| {
            libc::close(1);
            Ok(())
        });
    }
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(6), "{err}");
    assert!(err.contains("cannot write to standard output"), "{err}");
}
