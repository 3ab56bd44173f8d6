//! One loop on two clocks: the daemon's threaded path — the optimizer thread, the ring
//! hand-over, the servo side of the interval boundary — run in lock-step on the virtual
//! clock (K generations per interval, the clock stepping on only once each plan is in)
//! writes telemetry byte-identical to `evompc sim` with the inline planner.

use std::path::Path;

use evompc::config::Config;
use evompc::sim::Simulation;
use evompc::RunOptions;

use crate::common;
use common::{evompc, output_ok, scratch};

fn assert_threaded_equals_inline(name: &str, duration: f64) {
    let config = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("config")
        .join(name);
    let inline = scratch(&format!("{name}.inline.csv"));
    output_ok(
        evompc()
            .args(["sim", "--config"])
            .arg(&config)
            .args(["--duration", &duration.to_string(), "--telemetry"])
            .arg(&inline),
    );

    let threaded = scratch(&format!("{name}.threaded.csv"));
    let cfg = Config::load(&config).unwrap();
    let outcome = Simulation::new(&cfg)
        .run(&RunOptions {
            duration: Some(duration),
            telemetry: Some(threaded.clone()),
            threaded: true,
            ..RunOptions::default()
        })
        .unwrap();
    let a = std::fs::read(&inline).unwrap();
    let b = std::fs::read(&threaded).unwrap();
    let rows = a.iter().filter(|&&c| c == b'\n').count();
    assert!(rows > 50, "{name}: {rows} rows");
    assert!(
        outcome.schema.index("generations").is_some(),
        "{name} runs the MPC"
    );
    assert!(a == b, "{name}: threaded telemetry differs from evompc sim");
}

#[test]
fn mbpc_extend_horizon_through_the_optimizer_thread() {
    assert_threaded_equals_inline("beam-mbpc.toml", 4.0);
}

#[test]
fn lab_job_through_the_optimizer_thread() {
    assert_threaded_equals_inline("beam.toml", 4.0);
    assert_threaded_equals_inline("beam-lab.toml", 4.0);
}

#[test]
fn reference_shaper_through_the_optimizer_thread() {
    assert_threaded_equals_inline("beam-shaper.toml", 4.0);
}

#[test]
fn robot_pinned_horizon_through_the_optimizer_thread() {
    assert_threaded_equals_inline("robot-mpc.toml", 4.0);
}
