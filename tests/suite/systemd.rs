//! The systemd unit: `systemd-analyze verify` accepts it without a single warning, and it
//! carries the directives the daemon relies on. `.ci/run` installs systemd-analyze where
//! it is missing, so in CI this never skips.

use std::path::Path;
use std::process::Command;

fn unit() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/evompc.service"))
        .unwrap()
}

#[test]
fn unit_has_the_required_directives() {
    let u = unit();
    for d in [
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "User=evompc",
        "AmbientCapabilities=CAP_SYS_NICE",
        "LimitRTPRIO=",
        "LimitMEMLOCK=",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "ProtectHome=yes",
        "PrivateTmp=yes",
        "ReadWritePaths=",
        "DeviceAllow=",
        "PrivateNetwork=yes",
        "RestrictAddressFamilies=AF_UNIX",
        "SystemCallFilter=@system-service",
        "MemoryDenyWriteExecute=yes",
    ] {
        assert!(u.lines().any(|l| l.starts_with(d)), "missing {d}");
    }
    // The servo needs SCHED_FIFO and the board a device node.
    for d in [
        "RestrictRealtime=yes",
        "PrivateDevices=yes",
        "PrivateUsers=yes",
    ] {
        assert!(
            !u.lines().any(|l| l.starts_with(d)),
            "{d} would break the rig"
        );
    }
    // A restart must not truncate the previous run's files.
    assert!(u.contains("--telemetry /var/lib/evompc/telemetry-{run}.csv"));
    assert!(u.contains("ExecStart=/usr/local/bin/evompc run --config /etc/evompc/beam.toml"));
}

#[test]
fn systemd_analyze_verify_accepts_the_unit() {
    let Some(path) = unit_for_analyze() else {
        return;
    };
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.trim().is_empty(), "systemd-analyze warned: {stderr}");
}

#[test]
fn the_units_exposure_is_at_most_one() {
    let Some(path) = unit_for_analyze() else {
        return;
    };
    let out = Command::new("systemd-analyze")
        .args(["security", "--offline=yes", "--no-pager"])
        .arg(&path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let score: f64 = text
        .lines()
        .find_map(|l| l.split("Overall exposure level for evompc.service:").nth(1))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no exposure level in: {text}"));
    assert!(score <= 1.0, "exposure {score} > 1.0:\n{text}");
}

/// The unit with ExecStart pointing at the binary just built (verify checks that it
/// exists), or `None` where systemd-analyze is missing outside CI.
fn unit_for_analyze() -> Option<std::path::PathBuf> {
    let Ok(probe) = Command::new("systemd-analyze").arg("--version").output() else {
        crate::common::available("systemd-analyze", false);
        return None;
    };
    assert!(probe.status.success());
    // verify checks that ExecStart's binary exists: point it at the one just built.
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("systemd");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("evompc.service");
    std::fs::write(
        &path,
        unit().replace("/usr/local/bin/evompc", env!("CARGO_BIN_EXE_evompc")),
    )
    .unwrap();
    Some(path)
}
