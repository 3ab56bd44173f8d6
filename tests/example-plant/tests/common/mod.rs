//! What the crate's binary tests share: a daemon run stopped by SIGTERM as systemd stops
//! it, stdout and stderr piped.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// `bin run --config CONFIG --telemetry t.csv --stats-json s.json` in `dir`, sent SIGTERM
/// once `t.csv` has `rows` lines; its output after it exited.
pub fn run_until_sigterm(bin: &str, dir: &Path, config: &str, rows: usize) -> Output {
    let child = Command::new(bin)
        .args([
            "run",
            "--config",
            config,
            "--telemetry",
            "t.csv",
            "--stats-json",
            "s.json",
        ])
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while std::fs::read_to_string(dir.join("t.csv")).map_or(0, |s| s.lines().count()) < rows {
        assert!(start.elapsed() < Duration::from_secs(60), "no telemetry");
        std::thread::sleep(Duration::from_millis(50));
    }
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    child.wait_with_output().unwrap()
}
