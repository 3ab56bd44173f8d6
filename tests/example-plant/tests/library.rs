//! The crane from Rust instead of the command line: the same registry, configuration and
//! simulator the `crane` binary uses.

use std::path::Path;

use evompc::config::Config;
use evompc::plants::Registry;
use evompc::sim::Simulation;
use evompc::RunOptions;

/// Mean |phi| over the file's 10 s, on the virtual clock (the same every run).
fn mean_swing(file: &str, plants: &Registry) -> f64 {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(file);
    let cfg = Config::load_with(&path, plants).expect("a valid configuration");
    let outcome = Simulation::new(&cfg)
        .run(&RunOptions::default())
        .expect("the simulation runs");
    outcome.summary.mean_error
}

#[test]
fn the_mpc_damps_the_swing_at_least_four_times_better_than_the_free_response() {
    let plants = Registry::builtin().with("crane", crane::Crane::from_params);
    let free = mean_swing("crane-free.toml", &plants);
    let mpc = mean_swing("crane.toml", &plants);
    println!("mean |phi|: free {free:.5} rad, MPC {mpc:.5} rad");
    assert!(mpc < free / 4.0, "MPC {mpc} rad against free {free} rad");
}
