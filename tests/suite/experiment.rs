//! `evompc experiment`, `merge` and `plot` as a user runs them: each experiment's smoke
//! version writes the spec's columns, its Markdown and valid PNGs; the CSV is the same
//! bytes for any thread count and for merged shards; Ctrl-C keeps only complete rows and
//! `--resume` finishes the same table; and the chapter's robust trends hold on a few runs.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::evompc;

/// A fresh directory in the test's scratch space.
fn dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("experiment")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn experiment(name: &str, out: &Path, extra: &[&str]) -> Command {
    let mut c = evompc();
    c.args(["experiment", name, "--out"])
        .arg(out)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

fn ok(mut c: Command) {
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{:?}: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The spec's columns (shared/spec/experiments.md), in order, and the figures it names.
const SPEC: &[(&str, &str, &[&str])] = &[
    (
        "free-pd",
        "controller,T,mean_e,mean_abs_u_ncm,max_u_ncm,min_u_ncm",
        &["free-pd.png"],
    ),
    (
        "mbpc-grid",
        "case,K,H,runs,mean_e,std_e",
        &["mbpc-grid-adaptation.png", "mbpc-grid-realignment.png"],
    ),
    (
        "lab",
        "H,K,runs,mean_e,std_e",
        &["lab-theta.png", "lab-prediction-error.png", "lab-pendulum.png"],
    ),
    (
        "shaper-beam",
        "H,mean_e,std_e,mean_abs_u_ncm,max_u_ncm,min_u_ncm,ts_over_tr,gen_per_ts",
        &["shaper-beam-response.png", "shaper-beam-reference.png"],
    ),
    (
        "robot",
        "exp,e_mean,e_max,u1_max,u2_max,du1_max,du2_max,th1dot_max,th2dot_max,ts_over_tr,gen_per_ts",
        &[
            "robot-exp1-tracking.png",
            "robot-exp1-inputs.png",
            "robot-exp2-tracking.png",
            "robot-exp2-inputs.png",
            "robot-exp3-tracking.png",
            "robot-exp3-inputs.png",
        ],
    ),
    (
        "ea-vs-grad-beam",
        "method,cycles,mean_e,std_e,sims_per_tc,ts_over_tr",
        &["ea-vs-grad-beam.png"],
    ),
    (
        "ea-vs-grad-robot",
        "method,cycles,mean_e,std_e,sims_per_tc,ts_over_tr",
        &["ea-vs-grad-robot.png"],
    ),
];

/// Header and rows of a results CSV; text cells stay text.
fn table(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header = r.headers().unwrap().iter().map(String::from).collect();
    let rows = r
        .records()
        .map(|rec| rec.unwrap().iter().map(String::from).collect())
        .collect();
    (header, rows)
}

fn column(path: &Path, name: &str) -> Vec<String> {
    let (h, rows) = table(path);
    let i = h.iter().position(|c| c == name).unwrap();
    rows.iter().map(|r| r[i].clone()).collect()
}

fn assert_png(path: &Path) {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut reader = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .unwrap_or_else(|e| panic!("{}: not a PNG: {e}", path.display()));
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert!(
        info.width >= 400 && info.height >= 300,
        "{}",
        path.display()
    );
    // Not a blank canvas: axes, curves and text make many distinct pixels.
    let distinct: std::collections::HashSet<&[u8]> = buf.chunks(3).collect();
    assert!(distinct.len() > 20, "{} looks empty", path.display());
}

#[test]
fn every_experiment_smoke_writes_the_spec_columns_markdown_and_figures() {
    let out = dir("smoke");
    ok(experiment(
        "all",
        &out,
        &["--runs", "2", "--duration", "1.5"],
    ));
    for (name, columns, figures) in SPEC {
        let csv = out.join(format!("{name}.csv"));
        let (header, rows) = table(&csv);
        let spec: Vec<&str> = columns.split(',').collect();
        assert_eq!(
            &header[..spec.len()],
            &spec[..],
            "{name}: the spec's columns first"
        );
        assert!(!rows.is_empty(), "{name}: rows");
        for r in &rows {
            assert_eq!(r.len(), header.len());
            for (v, h) in r.iter().zip(&header) {
                if let Ok(x) = v.parse::<f64>() {
                    assert!(x.is_finite(), "{name}: {h} = {v}");
                } else {
                    assert!(
                        ["controller", "case", "method", "pendulum_bounds"].contains(&h.as_str()),
                        "{name}: {h} = {v} is not a number"
                    );
                }
            }
        }
        let md = std::fs::read_to_string(out.join(format!("{name}.md"))).unwrap();
        assert!(
            md.contains(&format!("| {} |", spec.join(" | "))),
            "{name}.md table"
        );
        for f in *figures {
            assert_png(&out.join(f));
            assert!(md.contains(&format!("]({f})")), "{name}.md shows {f}");
        }
    }
    // The equal-budget tables of the comparisons.
    for name in ["ea-vs-grad-beam", "ea-vs-grad-robot"] {
        let (h, rows) = table(&out.join(format!("{name}-budget.csv")));
        assert_eq!(&h[..3], ["method", "budget", "mean_e"]);
        assert_eq!(rows.len(), 18, "ea, grad and memetic at six budgets");
    }
    // Nothing is left under a temporary name.
    for e in std::fs::read_dir(&out).unwrap() {
        let n = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!n.contains(".tmp"), "{n}");
    }
    // A second run refuses to overwrite without --force.
    let again = experiment("free-pd", &out, &["--runs", "1"])
        .output()
        .unwrap();
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
}

#[test]
fn the_csv_is_the_same_bytes_for_any_thread_count_and_for_merged_shards() {
    let args = ["--runs", "2", "--duration", "2"];
    let one = dir("threads1");
    let two = dir("threads2");
    ok(experiment(
        "mbpc-grid",
        &one,
        &[&args[..], &["--threads", "1"]].concat(),
    ));
    ok(experiment(
        "mbpc-grid",
        &two,
        &[&args[..], &["--threads", "2"]].concat(),
    ));
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_eq!(read(&one, "mbpc-grid.csv"), read(&two, "mbpc-grid.csv"));

    let shards: Vec<PathBuf> = (1..=3).map(|i| dir(&format!("shard{i}"))).collect();
    for (i, d) in shards.iter().enumerate() {
        let shard = format!("{}/3", i + 1);
        ok(experiment(
            "mbpc-grid",
            d,
            &[&args[..], &["--shard", &shard]].concat(),
        ));
        assert!(
            !d.join("mbpc-grid.csv").exists(),
            "a shard writes only its partial"
        );
        assert!(d
            .join(format!("mbpc-grid.part-{}-of-3.jsonl", i + 1))
            .exists());
    }
    // Two shards are not the whole experiment.
    let merged = dir("merged");
    let partial = evompc()
        .arg("merge")
        .args(&shards[..2])
        .arg("--out")
        .arg(&merged)
        .output()
        .unwrap();
    assert_eq!(partial.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&partial.stderr).contains("missing"));
    let mut m = evompc();
    m.arg("merge").args(&shards).arg("--out").arg(&merged);
    ok(m);
    for f in [
        "mbpc-grid.csv",
        "mbpc-grid-adaptation.png",
        "mbpc-grid-realignment.png",
    ] {
        assert_eq!(read(&one, f), read(&merged, f), "{f}");
    }
    let md = |d: &Path| std::fs::read_to_string(d.join("mbpc-grid.md")).unwrap();
    assert_eq!(md(&one), md(&merged));
}

#[test]
fn with_a_timing_column_only_the_measured_time_differs() {
    let args = ["--runs", "2", "--duration", "1"];
    let one = dir("robot1");
    let two = dir("robot2");
    ok(experiment(
        "robot",
        &one,
        &[&args[..], &["--threads", "1"]].concat(),
    ));
    ok(experiment(
        "robot",
        &two,
        &[&args[..], &["--threads", "2"]].concat(),
    ));
    let masked = |d: &Path| {
        let (h, rows) = table(&d.join("robot.csv"));
        let t = h.iter().position(|c| c == "ts_over_tr").unwrap();
        rows.into_iter()
            .map(|mut r| {
                assert!(
                    r[t].parse::<f64>().unwrap() > 0.0,
                    "a measured, positive time"
                );
                r[t].clear();
                r
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(masked(&one), masked(&two));
}

#[test]
fn ctrl_c_keeps_complete_rows_and_resume_finishes_the_same_table() {
    let d = dir("interrupt");
    let mut child = experiment(
        "mbpc-grid",
        &d,
        &["--runs", "4", "--duration", "3", "--threads", "2"],
    )
    .spawn()
    .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    common::kill(&child, libc::SIGINT);
    let status = child.wait().unwrap();
    assert_eq!(
        status.code(),
        Some(130),
        "an interrupted experiment says so"
    );
    let (header, rows) = table(&d.join("mbpc-grid.csv"));
    assert_eq!(header.len(), 7);
    assert!(
        rows.len() < 60,
        "stopped before the end ({} rows)",
        rows.len()
    );
    for r in &rows {
        assert_eq!(r.len(), 7);
        assert_eq!(r[3], "4", "a row only once all its runs are in");
        assert!(r[4].parse::<f64>().unwrap().is_finite());
    }
    let runs = std::fs::read_to_string(d.join("mbpc-grid.runs.jsonl")).unwrap();
    let kept = runs.lines().count() - 1;
    assert!(kept > 0, "finished runs are kept");
    for l in runs.lines() {
        serde_json::from_str::<serde_json::Value>(l).expect("whole records");
    }
    // A hard kill mid-write leaves a torn last line; resuming skips it.
    use std::io::Write as _;
    std::fs::OpenOptions::new()
        .append(true)
        .open(d.join("mbpc-grid.runs.jsonl"))
        .unwrap()
        .write_all(b"{\"job\":3,\"se")
        .unwrap();
    // Resuming runs only the rest and gives the table an uninterrupted run gives.
    let resumed = experiment(
        "mbpc-grid",
        &d,
        &["--runs", "4", "--duration", "3", "--resume"],
    )
    .output()
    .unwrap();
    assert!(resumed.status.success());
    let log = String::from_utf8_lossy(&resumed.stderr);
    assert!(log.contains(&format!("({kept} kept from before)")), "{log}");
    let fresh = dir("uninterrupted");
    ok(experiment(
        "mbpc-grid",
        &fresh,
        &["--runs", "4", "--duration", "3"],
    ));
    assert_eq!(
        std::fs::read(d.join("mbpc-grid.csv")).unwrap(),
        std::fs::read(fresh.join("mbpc-grid.csv")).unwrap()
    );
}

fn value(path: &Path, key: &[(&str, &str)], col: &str) -> f64 {
    let (h, rows) = table(path);
    let idx = |n: &str| h.iter().position(|c| c == n).unwrap();
    let row = rows
        .iter()
        .find(|r| key.iter().all(|(k, v)| r[idx(k)] == *v))
        .unwrap_or_else(|| panic!("no row {key:?} in {}", path.display()));
    row[idx(col)].parse().unwrap()
}

#[test]
fn the_chapters_robust_trends_hold_on_a_few_runs() {
    let d = dir("trends");
    ok(experiment("mbpc-grid", &d, &["--runs", "3"]));
    let grid = d.join("mbpc-grid.csv");
    let e = |k: &str, h: &str| value(&grid, &[("case", "A"), ("K", k), ("H", h)], "mean_e");
    // More generations per interval help (H = 1), a longer interval hurts (K = 8).
    assert!(
        e("32", "1") < 0.95 * e("1", "1"),
        "K=32 {} K=1 {}",
        e("32", "1"),
        e("1", "1")
    );
    assert!(
        e("8", "16") > 1.1 * e("8", "1"),
        "H=16 {} H=1 {}",
        e("8", "16"),
        e("8", "1")
    );

    ok(experiment("free-pd", &d, &[]));
    ok(experiment("shaper-beam", &d, &["--runs", "3"]));
    let pd = value(
        &d.join("free-pd.csv"),
        &[("controller", "pd"), ("T", "15")],
        "mean_e",
    );
    for h in ["1", "2"] {
        let s = value(&d.join("shaper-beam.csv"), &[("H", h)], "mean_e");
        assert!(s < 0.9 * pd, "shaper H={h}: {s} against the PD alone {pd}");
    }

    ok(experiment("robot", &d, &["--runs", "2"]));
    let robot = d.join("robot.csv");
    for c in ["th1dot_max", "th2dot_max"] {
        let v = value(&robot, &[("exp", "3")], c);
        // A penalty, not a hard bound: a small excursion past 0.9 rad/s is allowed.
        assert!(v <= 0.9 * 1.1, "Exp 3 {c} = {v}");
        assert!(
            v < value(&robot, &[("exp", "1")], c),
            "the penalty lowers {c}"
        );
    }
    // Exp 2 and 3 keep the torque bounds of eq. 29-30.
    for exp in ["2", "3"] {
        assert!(value(&robot, &[("exp", exp)], "u1_max") <= 10.0 + 1e-9);
        assert!(value(&robot, &[("exp", exp)], "u2_max") <= 2.0 + 1e-9);
    }
    let _ = column(&robot, "exp");
}

#[test]
fn plot_draws_any_telemetry_and_names_a_missing_column() {
    let d = dir("plot");
    let csv = d.join("t.csv");
    ok({
        let mut c = evompc();
        c.args([
            "sim",
            "--config",
            "config/robot-mpc.toml",
            "--duration",
            "1",
            "--telemetry",
        ])
        .arg(&csv)
        .stdout(Stdio::null());
        c
    });
    let png = d.join("t.png");
    ok({
        let mut c = evompc();
        c.arg("plot")
            .arg(&csv)
            .arg("--out")
            .arg(&png)
            .args(["--columns", "x+x_ref,u1,u2"]);
        c
    });
    assert_png(&png);
    let all = d.join("all.png");
    ok({
        let mut c = evompc();
        c.arg("plot").arg(&csv).arg("--out").arg(&all);
        c
    });
    assert_png(&all);
    let bad = evompc()
        .arg("plot")
        .arg(&csv)
        .arg("--out")
        .arg(d.join("bad.png"))
        .args(["--columns", "torque"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("no column `torque`") && err.contains("u1"),
        "{err}"
    );
}
