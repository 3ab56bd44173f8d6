//! The binary as a user runs it: `evompc sim` writing telemetry, `evompc check-config` on
//! good and broken files.

use crate::common;
use common::{evompc, output_ok};
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli");
    std::fs::create_dir_all(&dir).unwrap();
    // Fresh: outputs are never overwritten without --force.
    let path = dir.join(name);
    let _ = std::fs::remove_file(&path);
    path
}

fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let mut r = csv::Reader::from_path(path).unwrap();
    let header = r.headers().unwrap().iter().map(String::from).collect();
    let rows = r
        .records()
        .map(|rec| rec.unwrap().iter().map(|v| v.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

#[test]
fn sim_writes_telemetry_whose_theta_gives_the_free_figure() {
    let out = scratch("free.csv");
    let status = output_ok(
        evompc()
            .args([
                "sim",
                "--config",
                "config/beam-free.toml",
                "--duration",
                "15",
                "--telemetry",
            ])
            .arg(&out),
    );
    let stdout = String::from_utf8_lossy(&status.stdout);
    assert!(stdout.contains("mean |error| = 0.0553"), "{stdout}");
    let (header, rows) = read_csv(&out);
    assert_eq!(header, ["t", "theta", "phi", "theta_dot", "phi_dot", "u"]);
    assert_eq!(rows.len(), 376);
    for (k, row) in rows.iter().enumerate() {
        assert!(
            (row[0] - k as f64 * 0.04).abs() < 1e-9,
            "row {k} at t = {}",
            row[0]
        );
    }
    let mean = rows.iter().map(|r| r[1].abs()).sum::<f64>() / rows.len() as f64;
    assert!((mean - 0.05533).abs() < 0.05533 * 0.003, "mean |θ| {mean}");
}

#[test]
fn sim_telemetry_of_the_arm_has_tip_and_reference_columns() {
    let out = scratch("robot.csv");
    let status = evompc()
        .args([
            "sim",
            "--config",
            "config/robot-free.toml",
            "--duration",
            "1",
            "--telemetry",
        ])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let (header, rows) = read_csv(&out);
    assert_eq!(
        header,
        [
            "t",
            "theta",
            "phi",
            "theta_dot",
            "phi_dot",
            "u1",
            "u2",
            "x",
            "y",
            "x_ref",
            "y_ref"
        ]
    );
    assert_eq!(rows.len(), 51);
}

#[test]
fn check_config_accepts_every_shipped_config() {
    for entry in std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("config")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let out = evompc().arg("check-config").arg(&path).output().unwrap();
            assert!(
                out.status.success(),
                "{}: {}",
                path.display(),
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

#[test]
fn check_config_rejects_a_broken_file_with_line_and_key() {
    let bad = scratch("bad.toml");
    std::fs::write(
        &bad,
        "[plant]\nkind = \"beam\"\n\n[timing]\nservo_period = -0.001\n\n[controller]\nkind = \"free\"\n",
    )
    .unwrap();
    let out = evompc().arg("check-config").arg(&bad).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml:5:"), "{err}");
    assert!(err.contains("timing.servo_period"), "{err}");
}

#[test]
fn bench_optimizer_prints_one_json_object_last_on_stdout() {
    // The report's text, and the object on its last line.
    let bench = |config: &str, extra: &[&str]| {
        let out = output_ok(
            evompc()
                .args(["bench", "optimizer", "--config", config, "--seconds", "0.2"])
                .args(extra)
                .args(["--json", "-"]),
        );
        let text = String::from_utf8(out.stdout).unwrap();
        let last = text.lines().last().unwrap().to_string();
        let v: serde_json::Value = serde_json::from_str(&last).unwrap();
        (text, last, v)
    };
    // Every key a finite positive number.
    let positive = |v: &serde_json::Value, last: &str, keys: &[&str]| {
        for key in keys {
            let x = v[key].as_f64().unwrap_or_else(|| panic!("{key} in {last}"));
            assert!(x.is_finite() && x > 0.0, "{key} = {x}");
        }
    };
    let (_, last, v) = bench("config/robot-mpc.toml", &["--threads", "2"]);
    let scalar = [
        "plain_rollouts_per_s",
        "ea_rollouts_per_s",
        "ratio",
        "generations_per_s",
    ];
    positive(&v, &last, &scalar);
    assert_eq!(v["horizon"], 12);
    assert_eq!(v["threads"], 2);
    assert_eq!(
        v["gradient"], "exact",
        "the arm has vector-Jacobian products"
    );
    // The arm has lanes too (two inputs, the tip on lanes), beside the scalar figures.
    positive(
        &v,
        &last,
        &[
            "batch_rollouts_per_s",
            "ea_batched_rollouts_per_s_per_thread",
        ],
    );
    // A beam has them, beside the scalar ones.
    let (text, last, b) = bench("config/beam-mbpc.toml", &[]);
    positive(
        &b,
        &last,
        &[
            "batch_rollouts_per_s",
            "ea_batched_rollouts_per_s_per_thread",
            "ea_batched_over_plain",
            "ms_per_interval",
        ],
    );
    assert!(text.contains("batched, 4 lanes"), "{text}");
    // The headline figure is the path the file runs: batched by default on a beam, the
    // scalar one beside it.
    assert_eq!(b["path"], "batched", "{last}");
    assert_eq!(
        b["ea_rollouts_per_s_per_thread"], b["ea_batched_rollouts_per_s_per_thread"],
        "{last}"
    );
    positive(&b, &last, &["ea_scalar_rollouts_per_s_per_thread"]);
    assert_eq!(v["path"], "batched", "the arm runs the batched path");
    // Without an MPC there is nothing to measure, and the error says so.
    let free = evompc()
        .args(["bench", "optimizer", "--config", "config/beam-free.toml"])
        .output()
        .unwrap();
    assert_eq!(free.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&free.stderr).contains("needs a configuration with"));
}

#[test]
fn sim_summaries_name_each_input_in_the_plants_own_units() {
    let summary = |config: &str| {
        let out = output_ok(evompc().args(["sim", "--config", config, "--duration", "1"]));
        String::from_utf8(out.stdout).unwrap()
    };
    // The reduced beam's input is an acceleration, never a torque.
    let mbpc = summary("config/beam-mbpc.toml");
    assert!(
        mbpc.contains("phi_dd: mean |u| = ") && mbpc.contains(" rad/s²"),
        "{mbpc}"
    );
    assert!(!mbpc.contains("N·m"), "{mbpc}");
    assert!(
        mbpc.contains("mean |error| = ") && mbpc.contains(" rad "),
        "{mbpc}"
    );
    // A torque keeps the chapter's N·cm beside N·m; the arm's error is in metres.
    let pd = summary("config/beam-pd.toml");
    assert!(
        pd.contains("u: mean |u| = ") && pd.contains(" N·m (") && pd.contains(" N·cm)"),
        "{pd}"
    );
    let arm = summary("config/robot-mpc.toml");
    assert!(
        arm.contains("u1: ") && arm.contains("u2: ") && arm.contains(" m   max |error|"),
        "{arm}"
    );
}

/// `CMD | true`: a stdout whose reader has gone.
fn with_closed_stdout(args: &[&str]) -> std::process::Output {
    use std::os::fd::{FromRawFd, OwnedFd};
    let mut fds = [0; 2];
    // SAFETY: pipe(2) fills two fresh descriptors; the read end is closed at once.
    let write_end = unsafe {
        assert_eq!(libc::pipe(fds.as_mut_ptr()), 0);
        drop(OwnedFd::from_raw_fd(fds[0]));
        OwnedFd::from_raw_fd(fds[1])
    };
    evompc()
        .args(args)
        .stdout(std::process::Stdio::from(write_end))
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap()
}

#[test]
fn a_closed_or_full_stdout_ends_a_subcommand_with_a_message_and_exit_6() {
    for args in [
        &["check-config", "config/beam.toml"][..],
        &["plants"][..],
        &[
            "sim",
            "--config",
            "config/beam-free.toml",
            "--duration",
            "1",
        ][..],
    ] {
        let out = with_closed_stdout(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(6), "{args:?}: {err}");
        assert!(
            err.contains("cannot write to standard output") && !err.contains("panicked"),
            "{args:?}: {err}"
        );
    }
    let full = std::fs::File::options()
        .write(true)
        .open("/dev/full")
        .unwrap();
    let out = evompc()
        .args([
            "sim",
            "--config",
            "config/beam-free.toml",
            "--duration",
            "1",
        ])
        .stdout(full)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(6), "{err}");
    assert!(err.contains("No space left"), "{err}");
}

#[test]
fn probe_of_a_missing_device_says_so_with_the_set_up_exit_code() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-odrive.toml"),
    )
    .unwrap()
    .replace("/dev/ttyACM0", "/dev/evompc-no-such-board");
    let cfg = scratch("no-board.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = evompc()
        .arg("probe")
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("evompc-no-such-board"), "{err}");
}

#[test]
fn a_value_that_fails_its_check_inside_a_table_is_reported_at_its_key() {
    let cfg = scratch("population.toml");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-mbpc.toml"),
    )
    .unwrap();
    let text = text.replacen("population = 20", "population = 0", 1);
    let line = text
        .lines()
        .position(|l| l.starts_with("population = 0"))
        .expect("the config sets population")
        + 1;
    std::fs::write(&cfg, text).unwrap();
    let out = evompc().arg("check-config").arg(&cfg).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("population.toml:{line}:")) && err.contains("mpc.ea.population"),
        "line {line} expected: {err}"
    );
}

#[test]
fn the_units_beside_the_telemetry_give_each_setpoint_its_planned_coordinates_unit() {
    // Under an inner PD the plan is the PD's reference (rad), or its acceleration where
    // the servo integrates it (the lab job's φ̈_d); with no inner law, the input itself
    // (the arm's torques, N·m).
    for (config, expected) in [
        ("config/beam-shaper.toml", vec![("setpoint", "rad")]),
        ("config/beam-lab.toml", vec![("setpoint", "rad/s²")]),
        (
            "config/robot-mpc.toml",
            vec![("setpoint1", "N·m"), ("setpoint2", "N·m")],
        ),
    ] {
        let name = Path::new(config).file_stem().unwrap().to_str().unwrap();
        let out = scratch(&format!("{name}-units.csv"));
        let status = evompc()
            .args(["sim", "--config", config, "--duration", "0.1", "--force"])
            .arg("--telemetry")
            .arg(&out)
            .status()
            .unwrap();
        assert!(status.success(), "{config}");
        let units: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.with_extension("units.json")).unwrap(),
        )
        .unwrap();
        for (column, unit) in expected {
            let found = units["columns"]
                .as_array()
                .unwrap()
                .iter()
                .find(|c| c["name"] == column)
                .unwrap_or_else(|| panic!("{config}: no column {column}: {units}"));
            assert_eq!(found["unit"], unit, "{config}: {column}");
        }
    }
}
