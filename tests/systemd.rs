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
    ] {
        assert!(u.lines().any(|l| l.starts_with(d)), "missing {d}");
    }
    assert!(u.contains("ExecStart=/usr/local/bin/evompc run --config /etc/evompc/beam.toml"));
}

#[test]
fn systemd_analyze_verify_accepts_the_unit() {
    let Ok(probe) = Command::new("systemd-analyze").arg("--version").output() else {
        eprintln!("SKIPPED: systemd-analyze is not installed (CI installs it)");
        if std::env::var_os("CI").is_some() {
            panic!("systemd-analyze must be installed in CI");
        }
        return;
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
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.trim().is_empty(), "systemd-analyze warned: {stderr}");
}
