//! `evompc probe` against the pty emulator prints what a user needs to check the link.

use crate::support;

use std::path::Path;
use std::process::Command;

#[test]
fn probe_reports_errors_voltage_feedback_and_round_trip() {
    let emu = support::Emulator::start(0.1);
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-odrive.toml"),
    )
    .unwrap()
    .replace("/dev/ttyACM0", &emu.path);
    let cfg = Path::new(env!("CARGO_TARGET_TMPDIR")).join("probe.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_evompc"))
        .arg("probe")
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("vbus_voltage: 24.00 V"), "{stdout}");
    assert!(stdout.contains("axis0: error 0x0"), "{stdout}");
    assert!(stdout.contains("round trip"), "{stdout}");
    // One feedback line: two numbers (the free pendulum is already swinging a little).
    let fb = stdout
        .lines()
        .find_map(|l| l.strip_prefix("f 0: "))
        .expect("feedback line");
    let nums: Vec<f64> = fb
        .split_whitespace()
        .take(2)
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(nums.len(), 2);
    assert!(nums[0].abs() < 0.05, "φ near 0 turns: {fb}");
}
