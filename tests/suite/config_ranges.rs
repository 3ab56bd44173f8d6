//! Each way a structurally valid file could panic, hang, exhaust memory or run uselessly
//! is rejected before anything runs, at the key's line, with the key.

use std::path::Path;

use evompc::config::Config;

use crate::common::shipped;

/// `text` is rejected at the first line that starts with `at`, naming `key`.
fn rejected(text: &str, at: &str, key: &str, needle: &str) {
    let line = text
        .lines()
        .position(|l| l.trim_start().starts_with(at))
        .unwrap_or_else(|| panic!("no line starts with {at:?}"))
        + 1;
    let err = Config::parse(text, Path::new("bad.toml")).expect_err("must be rejected");
    let msg = err.to_string();
    assert_eq!(err.key(), Some(key), "{msg}");
    assert_eq!(err.line(), Some(line), "{msg}");
    assert!(msg.starts_with(&format!("bad.toml:{line}:")), "{msg}");
    assert!(msg.contains(needle), "{msg}");
}

fn replace(text: &str, from: &str, to: &str) -> String {
    assert!(text.contains(from), "{from:?} not in the file");
    text.replacen(from, to, 1)
}

#[test]
fn a_rectangle_task_needs_a_plant_with_a_tip() {
    let text = shipped("beam-free.toml") + "\n[task]\nkind = \"rectangle\"\n";
    rejected(
        &text,
        "kind = \"rectangle\"",
        "task.kind",
        "no outputs x, y",
    );
}

#[test]
fn a_sub_step_beyond_the_fastest_pole_is_refused() {
    let text = replace(
        &shipped("beam-shaper.toml"),
        "substep = 0.02",
        "substep = 1.5",
    );
    rejected(&text, "substep = 1.5", "model.substep", "fastest pole");
    let text = replace(
        &shipped("beam-lab.toml"),
        "substep = 0.001",
        "substep = 1e-12",
    );
    rejected(
        &text,
        "substep = 1e-12",
        "plant.substep",
        "sub-steps per T_servo",
    );
}

#[test]
fn a_search_with_no_time_or_no_generations_is_refused() {
    let lab = shipped("beam-lab.toml");
    let text = replace(&lab, "deadline_margin = 0.008", "deadline_margin = 0.08");
    rejected(
        &text,
        "deadline_margin",
        "mpc.deadline_margin",
        "half of T_c",
    );
    let text = replace(&lab, "generations = 1 ", "generations = 0 ");
    rejected(
        &text,
        "generations = 0",
        "mpc.generations",
        "an integer in [1, 1e6]",
    );
    let text = replace(&lab, "summary_interval = 10.0", "max_generations = 0");
    rejected(
        &text,
        "max_generations",
        "daemon.max_generations",
        "an integer in [1, 1e9]",
    );
}

#[test]
fn an_extended_horizon_must_cover_the_interval() {
    let text = replace(&shipped("beam-lab.toml"), "horizon = 32", "horizon = 1");
    rejected(
        &text,
        "horizon = 1",
        "mpc.input[0].horizon",
        "shorter than H = 2",
    );
}

#[test]
fn references_and_periods_must_be_finite_and_in_range() {
    let lab = shipped("beam-lab.toml");
    let text = replace(&lab, "reference = 0.0", "reference = nan");
    rejected(&text, "reference = nan", "mpc.track[0].reference", "finite");
    let text = replace(&lab, "servo_period = 0.001", "servo_period = 1e-9");
    rejected(
        &text,
        "servo_period",
        "timing.servo_period",
        "in [0.0001, 1] s",
    );
    let text = replace(&lab, "sample_period = 0.04", "sample_period = 1e308");
    rejected(
        &text,
        "sample_period",
        "timing.sample_period",
        "in [0.0001, 10] s",
    );
    let text = replace(&lab, "summary_interval = 10.0", "summary_interval = 1e-9");
    rejected(
        &text,
        "summary_interval",
        "daemon.summary_interval",
        "[1, 86400]",
    );
}

#[test]
fn sizes_beyond_the_memory_budget_are_refused() {
    let lab = shipped("beam-lab.toml");
    let text = replace(&lab, "population = 20", "population = 10000000");
    rejected(
        &text,
        "population",
        "mpc.ea.population",
        "an integer in [1, 100000]",
    );
    let text = replace(&lab, "population = 20", "population = 3000");
    let text = replace(&text, "horizon = 32", "horizon = 10000");
    rejected(
        &text,
        "population",
        "mpc.ea.population",
        "over the budget of 256 MiB",
    );
    let text = replace(&lab, "horizon = 32", "horizon = 100000000");
    rejected(
        &text,
        "horizon = 100000000",
        "mpc.input[0].horizon",
        "an integer in [1, 10000]",
    );
    let text = replace(&lab, "interval = 2 ", "interval = 100000 ");
    rejected(
        &text,
        "interval = 100000",
        "mpc.interval",
        "an integer in [1, 64]",
    );
}

#[test]
fn a_simulation_beyond_the_work_budget_is_refused() {
    let text = replace(
        &shipped("beam-lab.toml"),
        "generations = 1 ",
        "generations = 20000 ",
    );
    rejected(
        &text,
        "generations = 20000",
        "mpc.generations",
        "steps per simulated second",
    );
}

#[test]
fn a_pd_loop_that_diverges_at_its_sampling_rate_is_refused() {
    let text = replace(&shipped("beam-pd.toml"), "kp = 2.0", "kp = 100000");
    rejected(&text, "kp = 100000", "servo.pd[0].kp", "diverge");
    // A torque limit bounds the same loop: accepted.
    let limited = text.replace(
        "[controller]",
        "[servo.limits]\ntorque = [0.2]\n\n[controller]",
    );
    Config::parse(&limited, Path::new("ok.toml")).unwrap();
}

#[test]
fn states_and_latencies_beyond_the_rig_are_refused() {
    let text = replace(&shipped("beam-free.toml"), "theta = 0.1", "theta = 1000");
    rejected(
        &text,
        "initial",
        "plant.initial.theta",
        "a state the rig can be in",
    );
    let text = shipped("beam-free.toml") + "\n[driver.sim]\nlatency = 0.03\n";
    rejected(&text, "latency", "driver.sim.latency", "half of T_servo");
}

#[test]
fn a_long_run_is_refused_with_its_bound() {
    let text = replace(
        &shipped("beam-free.toml"),
        "duration = 15.0",
        "duration = 1e9",
    );
    rejected(&text, "duration", "run.duration", "≤ 3600 s");
}
