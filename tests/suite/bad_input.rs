//! Bad outputs, bad files and bad command-line values, tried the way a careless user or a
//! faulty machine would: each is refused before the driver is armed (exit 1, or 2 for
//! the command line), with the path, and a disk that fills mid-run keeps every complete
//! row and a complete statistics document.

use crate::common;

use std::os::unix::process::CommandExt;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{beam_config, evompc, evompc_run, scratch};

fn output(mut c: Command) -> Output {
    c.stdin(Stdio::null()).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Refused with exit 1 naming `path`, before anything was armed.
fn refused_before_arming(o: &Output, path: &str, needle: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains(path) && err.contains(needle), "{err}");
    assert!(!err.contains("armed:"), "armed before refusing: {err}");
}

#[test]
fn an_output_in_a_missing_directory_is_refused_before_arming() {
    let (cfg, _) = beam_config("bad_dir", "");
    let mut c = evompc_run(&cfg, "5");
    c.args(["--telemetry", "/nonexistent/t.csv"]);
    refused_before_arming(&output(c), "/nonexistent/t.csv", "directory does not exist");

    let mut c = evompc_run(&cfg, "5");
    c.args(["--stats-json", "/nonexistent/s.json"]);
    let started = Instant::now();
    refused_before_arming(
        &output(c),
        "/nonexistent/s.json",
        "directory does not exist",
    );
    assert!(
        started.elapsed() < Duration::from_secs(4),
        "found only after the run"
    );

    let text = std::fs::read_to_string(&cfg).unwrap();
    let log = text
        .lines()
        .find(|l| l.starts_with("deadline_log"))
        .unwrap()
        .to_string();
    std::fs::write(
        &cfg,
        text.replace(&log, "deadline_log = \"/nonexistent/m.jsonl\""),
    )
    .unwrap();
    refused_before_arming(
        &output(evompc_run(&cfg, "5")),
        "/nonexistent/m.jsonl",
        "directory does not exist",
    );
}

#[test]
fn outputs_may_not_alias_each_other_or_the_config() {
    let (cfg, _) = beam_config("alias", "");
    let before = std::fs::read(&cfg).unwrap();
    let mut c = evompc_run(&cfg, "5");
    c.arg("--telemetry").arg(&cfg);
    refused_before_arming(&output(c), &cfg.display().to_string(), "configuration file");
    assert_eq!(
        std::fs::read(&cfg).unwrap(),
        before,
        "the config was touched"
    );

    let both = scratch("alias-both.out");
    let mut c = evompc_run(&cfg, "5");
    c.arg("--telemetry")
        .arg(&both)
        .arg("--stats-json")
        .arg(&both);
    refused_before_arming(
        &output(c),
        &both.display().to_string(),
        "also the telemetry",
    );
    assert!(!both.exists(), "a refused run left a file behind");
}

#[test]
fn an_existing_output_is_kept_unless_forced_and_run_numbers_never_collide() {
    let (cfg, _) = beam_config("existing", "");
    let csv = scratch("existing.csv");
    std::fs::write(&csv, "the previous run\n").unwrap();
    let mut c = evompc_run(&cfg, "1");
    c.arg("--telemetry").arg(&csv);
    refused_before_arming(&output(c), &csv.display().to_string(), "--force");
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), "the previous run\n");

    let mut c = evompc_run(&cfg, "1");
    c.arg("--telemetry").arg(&csv).arg("--force");
    let o = output(c);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(std::fs::read_to_string(&csv).unwrap().starts_with("t,"));

    let dir = csv.parent().unwrap();
    for n in ["0001", "0002"] {
        let _ = std::fs::remove_file(dir.join(format!("numbered-{n}.csv")));
    }
    for _ in 0..2 {
        let mut c = evompc_run(&cfg, "1");
        c.arg("--telemetry").arg(dir.join("numbered-{run}.csv"));
        let o = output(c);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    }
    for n in ["0001", "0002"] {
        let f = dir.join(format!("numbered-{n}.csv"));
        assert!(
            std::fs::read_to_string(&f).unwrap().starts_with("t,"),
            "{f:?}"
        );
    }
}

#[test]
fn a_full_disk_keeps_whole_rows_and_a_complete_stats_document() {
    let (cfg, log) = beam_config("full_disk", "");
    // Without a miss log the telemetry is the file that fills: on a machine that
    // overruns a lot, the log would otherwise reach the limit first.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let line = format!("deadline_log = \"{}\"\n", log.display());
    assert!(text.contains(&line));
    std::fs::write(&cfg, text.replace(&line, "")).unwrap();
    let csv = scratch("full_disk.csv");
    let stats = scratch("full_disk.json");
    let limit: u64 = 24 * 1024;
    let mut c = evompc_run(&cfg, "30");
    c.arg("--telemetry")
        .arg(&csv)
        .arg("--stats-json")
        .arg(&stats);
    // SAFETY: setrlimit between fork and exec only touches this child.
    unsafe {
        c.pre_exec(move || {
            let r = libc::rlimit {
                rlim_cur: limit,
                rlim_max: limit,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let started = Instant::now();
    let o = output(c);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(6), "{err}");
    assert!(
        started.elapsed() < Duration::from_secs(25),
        "the run went on"
    );
    assert!(
        err.contains(&csv.display().to_string()) && err.contains("filled up"),
        "{err}"
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.ends_with('\n'), "the CSV ends mid-row");
    let mut lines = text.lines();
    let columns = lines.next().unwrap().split(',').count();
    let rows: Vec<&str> = lines.collect();
    assert!(rows.len() > 10, "{} rows", rows.len());
    for r in &rows {
        assert_eq!(r.split(',').count(), columns, "a cut row: {r}");
        assert!(r.split(',').all(|v| v.parse::<f64>().is_ok()), "{r}");
    }
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let output_error = doc["output_error"].as_str().unwrap();
    assert!(output_error.contains(&csv.display().to_string()), "{doc}");
    // The statistics describe the file, not what was queued for it.
    assert_eq!(
        doc["telemetry_rows"].as_u64(),
        Some(rows.len() as u64),
        "{doc}"
    );
    let last_t: f64 = rows
        .last()
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(doc["last_row_t"].as_f64(), Some(last_t), "{doc}");
    assert!(doc["servo"]["ticks"].as_u64().unwrap() > 1000, "{doc}");
    assert_eq!(doc["run"]["exit_code"], 6);
    assert!(doc["stop"]["reason"].as_str().unwrap().contains("output"));
    assert_eq!(doc["stop"]["last_command"][0], 0.0, "{doc}");
}

#[test]
fn check_config_refuses_devices_fifos_and_huge_files() {
    let fifo = scratch("config.fifo");
    let c_path = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo with a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c_path.as_ptr(), 0o600) }, 0);
    let huge = scratch("huge.toml");
    std::fs::write(&huge, "#".repeat(2 << 20)).unwrap();
    for (path, needle) in [
        ("/dev/zero".into(), "not a regular file"),
        (fifo.display().to_string(), "not a regular file"),
        (huge.display().to_string(), "larger than 1024 KiB"),
    ] {
        let mut c = evompc();
        c.arg("check-config").arg(&path);
        let started = Instant::now();
        let o = output(c);
        assert!(started.elapsed() < Duration::from_secs(5), "{path}: hung");
        assert_eq!(o.status.code(), Some(2), "{path}");
        assert!(stderr(&o).contains(needle), "{path}: {}", stderr(&o));
    }
}

#[test]
fn command_line_values_are_bounded() {
    for args in [
        &["sim", "--config", "config/beam.toml", "--duration", "1e9"][..],
        &["sim", "--config", "config/beam.toml", "--duration", "0"],
        &["run", "--config", "config/beam.toml", "--duration", "0s"],
        &["latency", "--period", "0", "--duration", "1s"],
        &["latency", "--period", "1ms", "--priority", "200"],
    ] {
        let mut c = evompc();
        c.args(args);
        let o = output(c);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("invalid value"),
            "{args:?}: {}",
            stderr(&o)
        );
    }
}

#[test]
fn messages_are_short_escaped_plain_and_say_each_cause_once() {
    let bad = scratch("rtl.toml");
    let value = format!("ab\u{202e}cd{}", "x".repeat(10 << 20));
    std::fs::write(
        &bad,
        format!(
            "[plant]\nkind = \"{}\"\n\n[timing]\nservo_period = 0.001\n\n[controller]\nkind = \"free\"\n",
            &value[..1000]
        ),
    )
    .unwrap();
    let mut c = evompc();
    c.arg("check-config").arg(&bad);
    let err = stderr(&output(c));
    assert!(
        err.contains("\\u{202e}") && !err.contains('\u{202e}'),
        "{err}"
    );
    assert!(err.len() < 600, "{} bytes echoed", err.len());

    let mut c = evompc();
    c.args(["check-config", "/nonexistent/evompc.toml"]);
    let err = stderr(&output(c));
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");

    // Logs to a pipe carry no colour codes.
    let (cfg, _) = beam_config("plain", "");
    let o = output(evompc_run(&cfg, "0.5"));
    let err = stderr(&o);
    assert!(err.contains("armed:"), "{err}");
    assert!(!err.contains('\u{1b}'), "ANSI codes in a pipe: {err:?}");
}
