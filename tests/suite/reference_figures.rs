//! The plant model against the figures of shared/spec/plants.md and the chapter's Table 9
//! (Free and PD rows), through the shipped configurations and the simulator.

use std::path::Path;

use evompc::config::Config;
use evompc::sim::Simulation;
use evompc::telemetry::Summary;
use evompc::RunOptions;

fn run(config: &str, duration: f64) -> Summary {
    let cfg = Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join(config)).unwrap();
    Simulation::new(&cfg)
        .run(&RunOptions {
            duration: Some(duration),
            ..RunOptions::default()
        })
        .unwrap()
        .summary
}

fn assert_rel(got: f64, want: f64, tol: f64, what: &str) {
    let rel = (got - want).abs() / want.abs();
    assert!(
        rel <= tol,
        "{what}: got {got}, want {want} ± {}%",
        tol * 100.0
    );
}

#[test]
fn free_response_mean_abs_theta() {
    let s15 = run("config/beam-free.toml", 15.0);
    assert_eq!(s15.samples, 376, "k = 0..N, both ends included");
    assert_rel(s15.mean_error, 0.05533, 0.003, "free, 15 s");
    let s10 = run("config/beam-free.toml", 10.0);
    assert_eq!(s10.samples, 251);
    assert_rel(s10.mean_error, 0.05795, 0.003, "free, 10 s");
    assert_eq!(s15.max_u[0], 0.0);
    assert_eq!(s15.min_u[0], 0.0);
}

#[test]
fn table9_inner_pd() {
    let s = run("config/beam-pd.toml", 15.0);
    assert_rel(s.mean_error, 0.02470, 0.01, "PD mean |θ|");
    // u in N·cm, as Table 9 prints it.
    assert_rel(100.0 * s.max_u[0], 21.85, 0.02, "PD max u");
    assert_rel(100.0 * s.min_u[0], -20.37, 0.02, "PD min u");
    assert_rel(100.0 * s.mean_abs_u[0], 5.76, 0.02, "PD mean |u|");
}

#[test]
fn robot_free_stays_at_rest_on_the_first_corner() {
    let cfg =
        Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/robot-free.toml")).unwrap();
    let out = Simulation::new(&cfg)
        .run(&RunOptions {
            duration: Some(1.0),
            keep_rows: true,
            ..RunOptions::default()
        })
        .unwrap();
    let x = out.schema.index("x").unwrap();
    let y = out.schema.index("y").unwrap();
    let xr = out.schema.index("x_ref").unwrap();
    for row in &out.rows {
        let v = row.as_slice();
        // No torque, no gravity, at rest: the tip does not move.
        assert!((v[x] - 0.42).abs() < 1e-9 && (v[y] + 0.21).abs() < 1e-9);
    }
    // The reference moves away along −x at 0.21 m/s.
    let last = out.rows.last().unwrap().as_slice();
    assert!((last[xr] - (0.42 - 0.21)).abs() < 1e-9);
}

/// The figures `evompc sim` prints for every shipped MPC configuration (seed 1, each
/// config's own duration), pinned to the last printed digit: any change to the loop, the
/// hand-over or the EA that moves a result shows here.
#[test]
fn mpc_figures_are_unchanged_to_the_printed_digit() {
    // (config, duration, mean |error|, max |error|, mean |u| per actuator in N·m)
    let cases: [(&str, f64, &str, &str, &[&str]); 5] = [
        (
            "config/beam-mbpc.toml",
            10.0,
            "0.01620",
            "0.10000",
            &["5.16186"],
        ),
        (
            "config/beam-shaper.toml",
            15.0,
            "0.01861",
            "0.10000",
            &["0.09954"],
        ),
        (
            "config/robot-mpc.toml",
            16.0,
            "0.00564",
            "0.03924",
            &["1.54033", "0.58867"],
        ),
        ("config/beam.toml", 10.0, "0.01603", "0.10000", &["0.13041"]),
        (
            "config/beam-lab.toml",
            10.0,
            "0.04497",
            "0.10000",
            &["0.06412"],
        ),
    ];
    for (config, duration, mean, max, mean_u) in cases {
        let s = run(config, duration);
        assert_eq!(
            format!("{:.5}", s.mean_error),
            mean,
            "{config}: mean |error|"
        );
        assert_eq!(format!("{:.5}", s.max_error), max, "{config}: max |error|");
        let got: Vec<String> = s.mean_abs_u.iter().map(|u| format!("{u:.5}")).collect();
        assert_eq!(got, mean_u, "{config}: mean |u|");
    }
}
