//! The state estimator as the loop runs it: on the default job its rates beat the filters'
//! through a noisy encoder, and a model that is not the rig is caught, handed to the
//! filters and counted, in the simulator and in the daemon's stats and log.

use crate::common::{evompc, scratch, shipped, simulate};

fn rms(rows: &[Vec<f64>], a: usize, b: usize) -> f64 {
    (rows.iter().map(|r| (r[a] - r[b]).powi(2)).sum::<f64>() / rows.len() as f64).sqrt()
}

#[test]
fn on_the_default_job_the_ekf_rates_beat_the_filters_threefold_through_a_noisy_encoder() {
    let text = shipped("beam.toml").replace(
        "[daemon]",
        "[driver.sim]\ncounts_per_turn = 8192\nnoise = 0.0002\n\n[daemon]",
    );
    let out = simulate(&text, 10.0, 1);
    assert_eq!(out.estimator_fallbacks, 0);
    let col = |n: &str| {
        out.schema
            .index(n)
            .unwrap_or_else(|| panic!("no column {n}"))
    };
    let rows: Vec<Vec<f64>> = out.rows.iter().map(|r| r.as_slice().to_vec()).collect();
    for rate in ["theta_dot", "phi_dot"] {
        let truth = col(rate);
        let ekf = rms(&rows, col(&format!("est_{rate}")), truth);
        let filt = rms(&rows, col(&format!("filt_{rate}")), truth);
        assert!(
            3.0 * ekf < filt,
            "{rate}: EKF rms {ekf} against the filters' {filt}"
        );
    }
}

/// config/beam-identify.toml with an EKF on a [model] 2.4 times as stiff as the rig.
fn wrong_model() -> String {
    shipped("beam-identify.toml").replace(
        "[timing]",
        "[model]\nkind = \"beam\"\nparams = { K1 = 60.0 }\n\n\
         [estimator]\nkind = \"ekf\"\nmodel = \"model\"\n\
         process_noise = { theta_dot = 1e-6, phi_dot = 1e-6 }\n\n[timing]",
    )
}

#[test]
fn a_model_that_is_not_the_rig_falls_back_to_the_filters_and_is_counted() {
    let out = simulate(&wrong_model(), 10.0, 1);
    assert!(out.stopped.is_none(), "{:?}", out.stopped);
    assert!(
        out.estimator_fallbacks >= 1,
        "the wrong model was never caught"
    );
}

#[test]
fn the_daemon_logs_and_counts_an_estimator_divergence() {
    let cfg = scratch("estimator-wrong.toml");
    std::fs::write(&cfg, wrong_model()).unwrap();
    let stats = scratch("estimator-wrong.json");
    let out = evompc()
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--duration", "3", "--stats-json"])
        .arg(&stats)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("state estimator diverged"), "{stderr}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert!(
        s["estimator"]["fallbacks"].as_u64().unwrap() >= 1,
        "{}",
        s["estimator"]
    );
    assert!(s["estimator"]["first_t"].as_f64().is_some());
}
