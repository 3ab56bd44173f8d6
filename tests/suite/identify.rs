//! `evompc identify` recovers known parameters from simulated runs of
//! config/beam-identify.toml (10 s of a random binary torque): positions alone, exact
//! and with an encoder's quantisation and noise; and a request that does not fit the
//! model is refused by name.

use std::path::Path;

use evompc::config::Config;
use evompc::identify::{identify, IdentifyRequest};
use evompc::Registry;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use crate::common::{evompc, output_ok, read_rows, scratch};

const TRUE: [(&str, f64); 3] = [("K1", 25.3), ("C1d", 0.008), ("C2d", 0.05)];

/// config/beam-identify.toml with other parameters.
fn free_beam(params: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-identify.toml"))
        .unwrap()
        .replace(
            "initial = { theta = 0.1 }",
            &format!("initial = {{ theta = 0.1 }}\nparams = {{ {params} }}"),
        )
}

/// 10 s of the true beam under the excitation, logged by `evompc sim`.
fn logged_run(name: &str) -> std::path::PathBuf {
    let cfg = scratch(&format!("{name}-true.toml"));
    std::fs::write(&cfg, free_beam("K1 = 25.3, C1d = 0.008, C2d = 0.05")).unwrap();
    let csv = scratch(&format!("{name}.csv"));
    output_ok(
        evompc()
            .args(["sim", "--config"])
            .arg(&cfg)
            .args(["--duration", "10", "--telemetry"])
            .arg(&csv),
    );
    csv
}

/// The fit from a configuration 20-40 % off, with every state of each window's start
/// fitted (the logged values only a first guess): the positions are compared.
fn fit(name: &str, csv: &Path, window: usize) -> Vec<(String, f64, f64)> {
    let text = free_beam("K1 = 20.0, C1d = 0.011, C2d = 0.035");
    let cfg = Config::parse(&text, Path::new(&format!("{name}.toml"))).unwrap();
    let req = IdentifyRequest {
        fit: TRUE.iter().map(|(k, _)| k.to_string()).collect(),
        columns: vec![],
        outputs: vec![],
        free: ["theta", "phi", "theta_dot", "phi_dot"]
            .map(String::from)
            .to_vec(),
        window,
    };
    let id = identify(&cfg, &Registry::builtin(), csv, &req).unwrap();
    assert!(
        id.rms_after.iter().zip(&id.rms_before).all(|(a, b)| a < b),
        "the fit did not lower the residual: {:?} -> {:?}",
        id.rms_before,
        id.rms_after
    );
    for p in &id.parameters {
        assert!(p.std_error.is_finite() && p.std_error > 0.0, "{p:?}");
    }
    id.parameters
        .iter()
        .map(|p| (p.name.clone(), p.value, p.std_error))
        .collect()
}

/// Each parameter within `tolerance` of the truth, or (`sigmas`) within that many of its
/// own standard errors where the run does not determine it that well.
fn assert_within(got: &[(String, f64, f64)], tolerance: f64, sigmas: Option<f64>) {
    for ((name, v, se), (k, truth)) in got.iter().zip(TRUE) {
        assert_eq!(name, k);
        let rel = (v - truth).abs() / truth;
        let ok = rel <= tolerance || sigmas.is_some_and(|n| (v - truth).abs() <= n * se);
        assert!(
            ok,
            "{name}: {v} ± {se} against {truth} ({:.2} %)",
            100.0 * rel
        );
    }
}

#[test]
fn identify_recovers_the_beams_stiffness_and_dampings_from_its_positions() {
    let csv = logged_run("identify-exact");
    assert_within(&fit("exact", &csv, 10), 0.02, None);
}

#[test]
fn identify_recovers_them_within_five_percent_through_a_noisy_encoder() {
    let csv = logged_run("identify-noisy");
    // The positions as an encoder of 8192 counts per turn with 0.2 mrad of noise reads
    // them; the rates are not trusted anyway.
    let (header, rows) = read_rows(&csv);
    let q = std::f64::consts::TAU / 8192.0;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let noise = Normal::new(0.0, 2e-4).unwrap();
    let noisy = scratch("identify-noisy-encoder.csv");
    let mut w = csv::Writer::from_path(&noisy).unwrap();
    w.write_record(&header).unwrap();
    for r in rows {
        let mut r = r;
        for c in [1, 2] {
            r[c] = ((r[c] + noise.sample(&mut rng)) / q).round() * q;
        }
        w.write_record(r.iter().map(|v| v.to_string())).unwrap();
    }
    w.flush().unwrap();
    drop(w);
    // The beam's damping decays its swing by a tenth in these 10 s: through this noise
    // it is known to a few per cent only, and must then lie within three of its
    // standard errors; the stiffness and the pendulum's damping within 5 %.
    let got = fit("noisy", &noisy, 100);
    assert_within(&got, 0.05, Some(3.0));
    for (name, v, _) in &got {
        if name != "C1d" {
            let truth = TRUE.iter().find(|(k, _)| k == name).unwrap().1;
            assert!((v - truth).abs() <= 0.05 * truth, "{name}: {v}");
        }
    }
}

#[test]
fn identify_names_what_it_cannot_fit() {
    let csv = logged_run("identify-refusals");
    let cfg = Config::parse(&free_beam("K1 = 20.0"), Path::new("identify.toml")).unwrap();
    let req = |fit: &str, column: Option<(&str, &str)>| IdentifyRequest {
        fit: vec![fit.into()],
        columns: column
            .map(|(a, b)| vec![(a.into(), b.into())])
            .unwrap_or_default(),
        outputs: vec![],
        free: vec![],
        window: 10,
    };
    let err = |r: IdentifyRequest| {
        identify(&cfg, &Registry::builtin(), &csv, &r)
            .unwrap_err()
            .to_string()
    };
    let e = err(req("K2", None));
    assert!(e.contains("has no parameter K2") && e.contains("K1"), "{e}");
    // Where it would be: the file's [plant.params] (line 14 of the excitation job).
    let line = free_beam("K1 = 20.0")
        .lines()
        .position(|l| l.starts_with("params = "))
        .unwrap()
        + 1;
    assert!(e.starts_with(&format!("identify.toml:{line}:")), "{e}");
    let e = err(req("model.params.K1", None));
    assert!(e.contains("no [model]"), "{e}");
    let e = err(req("K1", Some(("u", "torque"))));
    assert!(e.contains("no column torque for the input u"), "{e}");
}

#[test]
fn identify_writes_the_snippet_and_the_figure_from_the_command_line() {
    let csv = logged_run("identify-cli");
    let cfg = scratch("identify-cli-wrong.toml");
    std::fs::write(&cfg, free_beam("K1 = 22.0")).unwrap();
    let (out, png) = (
        scratch("identify-cli.fit.toml"),
        scratch("identify-cli.png"),
    );
    let o = output_ok(
        evompc()
            .args(["identify", "--config"])
            .arg(&cfg)
            .arg("--telemetry")
            .arg(&csv)
            .args(["--fit", "K1", "--out"])
            .arg(&out)
            .arg("--plot")
            .arg(&png),
    );
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("residual RMS of theta"), "{text}");
    let snippet = std::fs::read_to_string(&out).unwrap();
    assert!(snippet.contains("[plant.params]"), "{snippet}");
    let k1: f64 = snippet
        .lines()
        .find_map(|l| l.strip_prefix("K1 = "))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!((k1 - 25.3).abs() < 0.01 * 25.3, "{snippet}");
    // The snippet is valid TOML a configuration can take.
    toml::from_str::<toml::Table>(&snippet).unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);
}

#[test]
fn identify_is_repeatable_and_says_which_parameter_the_outputs_do_not_depend_on() {
    let csv = logged_run("identify-repeat");
    let once = fit("repeat", &csv, 10);
    assert_eq!(
        once,
        fit("repeat", &csv, 10),
        "the same log gives the same fit"
    );
    // The reduced beam's θ does not depend on the pendulum's damping C2d: its Jacobian
    // column is zero, and it gets no number.
    let lab = scratch("identify-lab.csv");
    let cfg_path = scratch("identify-lab.toml");
    std::fs::write(&cfg_path, crate::common::shipped("beam-lab.toml")).unwrap();
    output_ok(
        evompc()
            .args(["sim", "--config"])
            .arg(&cfg_path)
            .args(["--duration", "10", "--telemetry"])
            .arg(&lab),
    );
    let cfg = Config::load(&cfg_path).unwrap();
    let req = IdentifyRequest {
        fit: vec!["K1".into(), "C2d".into()],
        columns: vec![
            ("phi_dd".into(), "setpoint".into()),
            ("phi".into(), "ref_phi".into()),
        ],
        outputs: vec!["theta".into()],
        free: vec!["phi_dot".into()],
        window: 10,
    };
    let id = identify(&cfg, &Registry::builtin(), &lab, &req).unwrap();
    let c2d = &id.parameters[1];
    assert_eq!(c2d.name, "C2d");
    assert!(c2d.std_error.is_infinite(), "{c2d:?}");
    assert_eq!(c2d.value, c2d.initial, "{c2d:?}");
    assert!(id.parameters[0].std_error.is_finite());
    assert!(
        id.snippet(&lab)
            .contains("C2d = 5e-2   # as given: the compared outputs do not depend on it"),
        "{}",
        id.snippet(&lab)
    );
}

/// `evompc identify` on `cfg` and `csv` with `args` after them.
fn identify_cli(cfg: &Path, csv: &Path, args: &[&str]) -> std::process::Output {
    evompc()
        .args(["identify", "--config"])
        .arg(cfg)
        .arg("--telemetry")
        .arg(csv)
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn identify_never_writes_over_its_inputs() {
    let csv = logged_run("identify-alias");
    let cfg = scratch("identify-alias.toml");
    std::fs::write(&cfg, free_beam("K1 = 22.0")).unwrap();
    let (cfg_text, csv_text) = (std::fs::read(&cfg).unwrap(), std::fs::read(&csv).unwrap());
    let (link, hard) = (
        scratch("identify-alias-link.csv"),
        scratch("identify-alias-hard.toml"),
    );
    std::os::unix::fs::symlink(&csv, &link).unwrap();
    std::fs::hard_link(&cfg, &hard).unwrap();
    for (flag, out) in [
        ("--out", csv.clone()),
        ("--out", cfg.clone()),
        ("--out", link.clone()),
        ("--plot", hard.clone()),
    ] {
        let o = identify_cli(&cfg, &csv, &["--fit", "K1", flag, out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{flag} {}: {err}", out.display());
        assert!(err.contains("would be overwritten"), "{err}");
        assert_eq!(
            std::fs::read(&cfg).unwrap(),
            cfg_text,
            "the configuration changed"
        );
        assert_eq!(
            std::fs::read(&csv).unwrap(),
            csv_text,
            "the telemetry changed"
        );
    }
}

/// `csv` rewritten by `edit` over its lines (the header is line 0).
fn edited(
    csv: &Path,
    name: &str,
    edit: impl Fn(usize, &str) -> Option<String>,
) -> std::path::PathBuf {
    let text = std::fs::read_to_string(csv).unwrap();
    let out: String = text
        .lines()
        .enumerate()
        .filter_map(|(i, l)| edit(i, l))
        .map(|l| l + "\n")
        .collect();
    let path = scratch(name);
    std::fs::write(&path, out).unwrap();
    path
}

#[test]
fn identify_refuses_at_once_what_it_cannot_fit_from() {
    let csv = logged_run("identify-bad-logs");
    let cfg = scratch("identify-bad-logs.toml");
    std::fs::write(&cfg, free_beam("K1 = 22.0")).unwrap();
    let header: Vec<String> = std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .split(',')
        .map(String::from)
        .collect();
    let refused = |csv: &Path, args: &[&str], needles: &[&str]| {
        let started = std::time::Instant::now();
        let o = identify_cli(&cfg, csv, args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        for n in needles {
            assert!(err.contains(n), "{args:?}: no {n:?} in {err}");
        }
        assert!(
            started.elapsed() < std::time::Duration::from_secs(10),
            "{args:?}: not at once"
        );
    };
    refused(&csv, &["--fit", "K1,K1"], &["--fit K1: named twice"]);
    // A state column missing: refused, with the columns the log has.
    let phi = header.iter().position(|c| c == "phi").unwrap();
    let no_phi = edited(&csv, "identify-no-phi.csv", |_, l| {
        let cells: Vec<&str> = l.split(',').collect();
        Some(
            cells
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != phi)
                .map(|(_, c)| *c)
                .collect::<Vec<_>>()
                .join(","),
        )
    });
    refused(
        &no_phi,
        &["--fit", "K1"],
        &["no column phi for the state phi", "theta_dot", "--free phi"],
    );
    // One NaN: named by its line and column.
    let theta = header.iter().position(|c| c == "theta").unwrap();
    let nan = edited(&csv, "identify-nan.csv", |i, l| {
        if i != 300 {
            return Some(l.to_string());
        }
        let mut cells: Vec<String> = l.split(',').map(String::from).collect();
        cells[theta] = "NaN".into();
        Some(cells.join(","))
    });
    refused(&nan, &["--fit", "K1"], &["line 301, column theta", "NaN"]);
}

#[test]
fn identify_refuses_a_problem_too_large_for_memory_with_its_size_in_words() {
    let cfg = scratch("identify-long.toml");
    std::fs::write(&cfg, free_beam("K1 = 22.0")).unwrap();
    // 200 000 rows, a window per sample and four free states: a 7 TiB dense Jacobian.
    let rows: String = (0..200_000)
        .map(|i| {
            format!(
                "{},{},0,0,0,0\n",
                i as f64 * 0.01,
                0.1 * (i as f64 * 0.01).cos()
            )
        })
        .collect();
    let long = scratch("identify-long.csv");
    std::fs::write(&long, format!("t,theta,phi,theta_dot,phi_dot,u\n{rows}")).unwrap();
    let started = std::time::Instant::now();
    let o = identify_cli(
        &cfg,
        &long,
        &[
            "--fit",
            "K1",
            "--window",
            "1",
            "--free",
            "theta,phi,theta_dot,phi_dot",
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("TiB") && err.contains("more than the 2.0 GiB"),
        "{err}"
    );
    assert!(
        started.elapsed() < std::time::Duration::from_secs(20),
        "not at once"
    );
}
