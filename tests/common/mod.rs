//! Helpers shared by the tests that run the daemon as a process.
// Each test binary uses its own subset of these.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("daemon");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// config/beam.toml with the deadline log moved to scratch and `[daemon]` extras.
pub fn beam_config(name: &str, daemon_extra: &str) -> (PathBuf, PathBuf) {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam.toml"))
            .unwrap();
    let log = scratch(&format!("{name}.jsonl"));
    let _ = std::fs::remove_file(&log);
    let text = text.replace(
        "deadline_log = \"deadline-misses.jsonl\"",
        // A cap keeps three concurrent daemons from saturating two cores.
        &format!(
            "deadline_log = \"{}\"\nmax_generations = 400\n{daemon_extra}",
            log.display()
        ),
    );
    let path = scratch(&format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    (path, log)
}

pub fn evompc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_evompc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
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

pub fn assert_one_row_per_sample(rows: &[Vec<f64>], ts: f64) {
    for (k, r) in rows.iter().enumerate() {
        assert!(
            (r[0] - k as f64 * ts).abs() < 1e-9,
            "row {k} has t = {}",
            r[0]
        );
    }
}
