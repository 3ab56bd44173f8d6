//! The crane's own binary, run the way docs/custom-plant.md says, with stdout and stderr
//! piped as under systemd. The page is the script: every code block on it is either one of
//! this crate's files (compared byte for byte), commands (run, each must succeed), or
//! the output of a command (compared with what the binary prints now).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_crane");
const TANKS: &str = env!("CARGO_BIN_EXE_tanks");
const CRATE: &str = env!("CARGO_MANIFEST_DIR");

/// A fresh directory with the crate's configuration files, as a user's checkout has them.
fn workdir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("crane-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["crane.toml", "crane-free.toml", "tanks.toml"] {
        std::fs::copy(Path::new(CRATE).join(f), dir.join(f)).unwrap();
    }
    dir
}

fn crane(dir: &Path, args: &[&str]) -> Output {
    run_bin(BIN, dir, args)
}

/// One of the crate's binaries in `dir`, stdin closed, stdout and stderr piped.
fn run_bin(bin: &str, dir: &Path, args: &[&str]) -> Output {
    Command::new(bin)
        .args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .output()
        .expect("the crane binary starts")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// The page's fenced blocks, each with the HTML comment just before it, if any.
fn blocks(page: &str) -> Vec<(Option<String>, String, String)> {
    let mut out = Vec::new();
    let mut lines = page.lines();
    let mut last_comment = None;
    while let Some(line) = lines.next() {
        if let Some(lang) = line.strip_prefix("```") {
            let mut body = String::new();
            for l in lines.by_ref() {
                if l == "```" {
                    break;
                }
                body.push_str(l);
                body.push('\n');
            }
            out.push((last_comment.take(), lang.to_string(), body));
        } else if line.starts_with("<!--") {
            last_comment = Some(line.to_string());
        } else if !line.trim().is_empty() {
            last_comment = None;
        }
    }
    out
}

#[test]
fn every_block_of_the_guide_is_this_crate_its_commands_and_their_output() {
    let page = std::fs::read_to_string(Path::new(CRATE).join("../../docs/custom-plant.md"))
        .expect("docs/custom-plant.md");
    let dir = workdir("guide");
    let (mut files, mut commands, mut outputs) = (0, 0, 0);
    for (comment, lang, body) in blocks(&page) {
        let tag = comment.as_deref().unwrap_or("");
        if let Some(path) = tag
            .strip_prefix("<!-- file: ")
            .and_then(|t| t.strip_suffix(" -->"))
        {
            let file = Path::new(CRATE).join("../..").join(path);
            let on_disk = std::fs::read_to_string(&file).unwrap_or_default();
            assert_eq!(
                body, on_disk,
                "docs/custom-plant.md's copy of {path} differs"
            );
            files += 1;
        } else if let Some(args) = tag
            .strip_prefix("<!-- output of: ")
            .and_then(|t| t.strip_suffix(" -->"))
        {
            let args: Vec<&str> = args.split_whitespace().collect();
            // `tanks …` is the crate's second binary; anything else is the crane's.
            let out = match args.split_first() {
                Some((&"tanks", rest)) => run_bin(TANKS, &dir, rest),
                _ => crane(&dir, &args),
            };
            assert!(out.status.success(), "{args:?}: {}", text(&out.stderr));
            assert_eq!(text(&out.stdout), body, "the page's output of {args:?}");
            outputs += 1;
        } else if lang == "sh" {
            for line in body.lines() {
                if line.starts_with("cargo new") {
                    continue; // creating the crate, which this one already is
                }
                let (bin, args) = match line.strip_prefix("cargo run --release --bin tanks -- ") {
                    Some(args) => (TANKS, args),
                    None => (
                        BIN,
                        line.strip_prefix("cargo run --release -- ")
                            .unwrap_or_else(|| panic!("a command the test cannot run: {line}")),
                    ),
                };
                let args: Vec<&str> = args.split_whitespace().collect();
                let out = run_bin(bin, &dir, &args);
                assert!(
                    out.status.success(),
                    "`{line}` failed ({}): {}",
                    out.status,
                    text(&out.stderr)
                );
                commands += 1;
            }
        } else {
            panic!("a ```{lang} block that no test checks:\n{body}");
        }
    }
    assert_eq!((files, outputs), (9, 5), "blocks of the page");
    assert!(commands >= 10, "{commands} commands");

    // What the page's `run` left behind: a whole telemetry file in the plant's names,
    // and statistics with every plan on time.
    let csv = std::fs::read_to_string(dir.join("crane.csv")).unwrap();
    let mut rows = csv.lines();
    assert_eq!(
        rows.next(),
        Some("t,x,phi,x_dot,phi_dot,force,alpha,cost,generations,rollouts,setpoint,late")
    );
    let rows: Vec<&str> = rows.collect();
    assert!(
        rows.len() >= 90,
        "{} rows over 2 s at T_s = 20 ms",
        rows.len()
    );
    assert!(
        rows.iter().all(|r| r.split(',').count() == 12),
        "whole rows"
    );
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("crane-stats.json")).unwrap())
            .unwrap();
    let plans = &stats["optimizer"];
    assert!(
        plans["plans"].as_u64().unwrap_or(0) >= 40,
        "plans in 2 s at T_c = 40 ms: {plans}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_parameter_is_refused_at_its_line_and_column_with_the_key() {
    let dir = workdir("bad");
    let good = std::fs::read_to_string(dir.join("crane.toml")).unwrap();
    let line = good
        .lines()
        .position(|l| l.starts_with("length = 0.6"))
        .unwrap()
        + 1;
    for (from, to, expect) in [
        (
            "length = 0.6  ",
            "length = 9.0  ",
            format!("bad.toml:{line}:10: key `plant.params.length`: must be in [0.05, 5], got 9"),
        ),
        (
            "length = 0.6  ",
            "length = \"long\"",
            format!("bad.toml:{line}:10: key `plant.params.length`: must be in [0.05, 5], got string"),
        ),
        (
            "length = 0.6  ",
            "lenght = 0.6  ",
            format!(
                "bad.toml:{line}:10: key `plant.params.lenght`: unknown parameter; crane takes \
                 cart_mass, load_mass, length, cart_friction, swing_damping"
            ),
        ),
        (
            "load_mass = 0.5  ",
            "load_mass = 50.0 ",
            "key `plant.params.load_mass`: more than 20 times the cart's: not a crane".to_string(),
        ),
        (
            "channel = \"phi\"",
            "# no channel",
            "key `task.channel`: name the coordinate to regulate: `channel = \"…\"` in [task], one of x, phi".to_string(),
        ),
        (
            "force = { amplitude = 15.0 }",
            "forse = { amplitude = 15.0 }",
            "key `servo.limits.forse`: unknown key: [servo.limits] takes torque, rate, or a table per input of crane (force)".to_string(),
        ),
    ] {
        assert!(good.contains(from), "{from}");
        std::fs::write(dir.join("bad.toml"), good.replacen(from, to, 1)).unwrap();
        // The daemon's "could not start" is exit 1 (docs/daemon.md), the tools' errors 2.
        for (sub, code) in [
            (&["check-config", "bad.toml"][..], 2),
            (&["sim", "--config", "bad.toml"], 2),
            (&["run", "--config", "bad.toml", "--duration", "1"], 1),
        ] {
            let out = crane(&dir, sub);
            let err = text(&out.stderr);
            assert_eq!(out.status.code(), Some(code), "{sub:?} with {to}: {err}");
            assert!(err.contains(&expect), "{sub:?} with {to}:\n{err}\nwanted: {expect}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_daemon_stops_safely_on_sigterm_and_keeps_its_telemetry() {
    let dir = workdir("term");
    // Until the daemon has written rows for half a second of control.
    let out = common::run_until_sigterm(BIN, &dir, "crane.toml", 25);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("actuator commanded safe"), "{err}");
    let csv = std::fs::read_to_string(dir.join("t.csv")).unwrap();
    assert!(csv.ends_with('\n'), "the last row is whole");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("s.json")).unwrap()).unwrap();
    assert_eq!(
        stats["telemetry_rows"].as_u64(),
        Some(csv.lines().count() as u64 - 1),
        "every row counted was written"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// crane-free.toml driven by a random binary force, with `params` in [plant.params].
fn excited(params: &str) -> String {
    std::fs::read_to_string(Path::new(CRATE).join("crane-free.toml"))
        .unwrap()
        .replace("length = 0.6\n", &format!("length = 0.6\n{params}"))
        .replace(
            "kind = \"free\"",
            "kind = \"excitation\"\namplitude = [2.0]\nhold = 0.1",
        )
}

#[test]
fn the_crane_binary_identifies_its_own_plant_and_estimates_it_without_a_jacobian() {
    let dir = workdir("identify");
    std::fs::write(dir.join("true.toml"), excited("cart_friction = 0.5\n")).unwrap();
    let out = crane(
        &dir,
        &["sim", "--config", "true.toml", "--telemetry", "run.csv"],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    // The friction is a guess 60 % too high, the length 25 % off.
    let wrong = excited("cart_friction = 0.8\n").replace("length = 0.6\n", "length = 0.75\n");
    std::fs::write(dir.join("wrong.toml"), wrong).unwrap();
    let out = crane(
        &dir,
        &[
            "identify",
            "--config",
            "wrong.toml",
            "--telemetry",
            "run.csv",
            "--fit",
            "length,cart_friction",
            "--free",
            "x_dot,phi_dot",
            "--out",
            "fit.toml",
        ],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let fit = std::fs::read_to_string(dir.join("fit.toml")).unwrap();
    assert!(fit.contains("[plant.params]\n"), "{fit}");
    for (key, truth) in [("length", 0.6), ("cart_friction", 0.5)] {
        let v: f64 = fit
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{key} = ")))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in\n{fit}"));
        assert!(
            (v - truth).abs() <= 0.02 * truth,
            "{key} = {v}\n{}",
            text(&out.stdout)
        );
    }
    // The crane has no vector–Jacobian product: its EKF differences the derivative.
    let ekf = excited("").replace(
        "[controller]",
        "[estimator]\nkind = \"ekf\"\n\n[controller]",
    );
    std::fs::write(dir.join("ekf.toml"), ekf).unwrap();
    let out = crane(
        &dir,
        &["sim", "--config", "ekf.toml", "--telemetry", "ekf.csv"],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let csv = std::fs::read_to_string(dir.join("ekf.csv")).unwrap();
    let mut lines = csv.lines();
    let h: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| h.iter().position(|c| *c == n).unwrap();
    let (truth, est, filt) = (col("phi_dot"), col("est_phi_dot"), col("filt_phi_dot"));
    let (mut se, mut sf) = (0.0, 0.0);
    for line in lines {
        let v: Vec<f64> = line.split(',').map(|f| f.parse().unwrap()).collect();
        se += (v[est] - v[truth]).powi(2);
        sf += (v[filt] - v[truth]).powi(2);
    }
    assert!(
        3.0 * se.sqrt() < sf.sqrt(),
        "EKF {se} against the filters' {sf}"
    );
}

/// `crane experiment grid …` in `dir` with `extra` flags; its stdout.
fn grid(dir: &Path, out: &str, extra: &[&str]) -> String {
    let mut args = vec![
        "experiment",
        "grid",
        "--config",
        "crane.toml",
        "--set",
        "mpc.interval=1,2",
        "--set",
        "mpc.generations=4,8",
        "--runs",
        "2",
        "--duration",
        "2",
        "--threads",
        "2",
        "--out",
        out,
    ];
    args.extend_from_slice(extra);
    let o = crane(dir, &args);
    assert!(o.status.success(), "{args:?}: {}", text(&o.stderr));
    text(&o.stdout)
}

#[test]
fn a_grid_over_the_crane_is_repeatable_by_seed_and_merges_from_shards_to_the_same_bytes() {
    let dir = workdir("grid");
    grid(&dir, "whole", &[]);
    grid(&dir, "again", &[]);
    let read = |d: &str, f: &str| std::fs::read(dir.join(d).join(f)).unwrap();
    let csv = String::from_utf8(read("whole", "grid.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("mpc.interval,mpc.generations,runs,mean_e,std_e,max_e,mean_abs_u,rollouts_per_tc")
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 4, "2 × 2 cells:\n{csv}");
    let keys: Vec<(&str, &str)> = rows.iter().map(|r| (r[0], r[1])).collect();
    assert_eq!(keys, [("1", "4"), ("1", "8"), ("2", "4"), ("2", "8")]);
    // Same seeds, same bytes.
    for f in ["grid.csv", "grid.md"] {
        assert_eq!(read("whole", f), read("again", f), "{f}");
    }
    // More generations per interval search better: the cells differ.
    assert_ne!(rows[0][3], rows[1][3], "{csv}");
    // The figure of the metric against the first key.
    let png = read("whole", "grid-mean_e.png");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // Three shards, merged: the records of an unsharded run, the same table.
    for i in 1..=3 {
        grid(&dir, "shards", &["--shard", &format!("{i}/3")]);
    }
    let o = crane(&dir, &["merge", "shards", "--out", "merged"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    for f in ["grid.csv", "grid.md"] {
        assert_eq!(read("merged", f), read("whole", f), "{f}");
    }
    let records = |d: &str| -> Vec<String> {
        let mut v: Vec<String> = Vec::new();
        for e in std::fs::read_dir(dir.join(d)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "jsonl") {
                let t = std::fs::read_to_string(&p).unwrap();
                v.extend(t.lines().skip(1).map(|l| {
                    let mut r: serde_json::Value = serde_json::from_str(l).unwrap();
                    r["cpu_s"] = serde_json::Value::Null;
                    r.to_string()
                }));
            }
        }
        v.sort();
        v
    };
    assert_eq!(records("shards"), records("whole"), "every run's record");

    // A --set the file would refuse is refused before anything runs, with its words.
    let o = crane(
        &dir,
        &[
            "experiment",
            "grid",
            "--config",
            "crane.toml",
            "--set",
            "mpc.interval=0",
            "--out",
            "bad",
        ],
    );
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.starts_with("crane: error: mpc.interval=0: "), "{err}");
    assert!(
        err.contains("must be an integer in [1, 64], got 0"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
