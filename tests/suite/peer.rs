//! PANOC (OpEn) as a peer optimizer in evompc's own loop (`Simulation::with_optimizer`),
//! as `cargo bench --bench peer` runs it: it damps the beam, honours the interval's
//! limits, and a second run with the same seed repeats it.

mod panoc;

use std::path::Path;

use evompc::config::{Config, ControllerSpec};
use evompc::mpc::planner::{OptimizerFactory, Planner, Schedule, Snapshot};
use evompc::mpc::problem::Problem;
use evompc::mpc::{Limits, Optimizer};
use evompc::sim::{Outcome, Simulation};
use evompc::RunOptions;

fn text() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-mbpc.toml"))
        .unwrap()
}

fn panoc(starts: usize) -> OptimizerFactory {
    Box::new(move |p: &Problem| Box::new(panoc::Panoc::new(p, starts, 1)) as Box<dyn Optimizer>)
}

fn panoc_exact(starts: usize) -> OptimizerFactory {
    Box::new(move |p: &Problem| {
        Box::new(panoc::Panoc::new(p, starts, 1).with_exact_gradient(p)) as Box<dyn Optimizer>
    })
}

fn run(text: &str, make: Option<OptimizerFactory>) -> Outcome {
    let cfg = Config::parse(text, Path::new("beam-mbpc.toml")).unwrap();
    let mut sim = Simulation::new(&cfg);
    if let Some(m) = make {
        sim = sim.with_optimizer(m);
    }
    sim.run(&RunOptions {
        duration: Some(4.0),
        keep_rows: true,
        ..RunOptions::default()
    })
    .unwrap()
}

/// A run of mbpc case A with one rollout per interval: the shifted plan kept, hardly
/// control at all; what a damping optimizer must clearly beat.
fn one_rollout_per_interval(t: &str) -> f64 {
    run(
        &t.replace("generations = 8", "generations = 1\nrollout_budget = 1"),
        None,
    )
    .summary
    .mean_error
}

#[test]
fn panoc_damps_the_beam_in_evompcs_loop_and_repeats() {
    let t = text();
    let free = one_rollout_per_interval(&t);
    let a = run(&t, Some(panoc(2)));
    let b = run(&t, Some(panoc(2)));
    assert_eq!(a.rows, b.rows, "same seed, same run");
    assert!(a.plans.intervals >= 99, "{:?}", a.plans);
    assert!(
        a.summary.mean_error < 0.7 * free,
        "PANOC {} against one rollout per interval {free}",
        a.summary.mean_error,
    );
}

#[test]
fn panoc_honours_the_rollout_budget_and_the_iteration_cap() {
    let cfg = Config::parse(&text(), Path::new("beam-mbpc.toml")).unwrap();
    let ControllerSpec::Mpc(spec) = cfg.controller() else {
        panic!("an MPC config")
    };
    let ts = cfg.timing().sample_period();
    let mut planner = Planner::with_optimizer(spec, ts, panoc(4)).unwrap();
    let mut snap = Snapshot::empty();
    snap.x[0] = 0.1;
    let mut out = Schedule::with_capacity(planner.plan_len(), 1);
    let s = planner.plan(
        &snap,
        &Limits::generations(1000).with_max_rollouts(Some(150)),
        &mut out,
    );
    assert!(s.rollouts <= 150 && s.rollouts >= 100, "{s:?}");
    assert!(s.deadline_hit && s.best_cost.is_finite(), "{s:?}");
    snap.k = 1;
    let s = planner.plan(&snap, &Limits::generations(2), &mut out);
    // At most 2 iterations per start, 4 starts.
    assert!(s.generations <= 8 && !s.deadline_hit, "{s:?}");
    assert!(out.len == planner.plan_len());
}

#[test]
fn panoc_with_the_exact_gradient_damps_the_beam_and_charges_each_gradient() {
    let t = text();
    let free = one_rollout_per_interval(&t);
    let a = run(&t, Some(panoc_exact(2)));
    assert!(
        a.summary.mean_error < 0.7 * free,
        "PANOC with the exact gradient {} against one rollout per interval {free}",
        a.summary.mean_error,
    );
    let cfg = Config::parse(&t, Path::new("beam-mbpc.toml")).unwrap();
    let ControllerSpec::Mpc(spec) = cfg.controller() else {
        panic!("an MPC config")
    };
    let mut planner =
        Planner::with_optimizer(spec, cfg.timing().sample_period(), panoc_exact(1)).unwrap();
    let mut snap = Snapshot::empty();
    snap.x[0] = 0.1;
    let mut out = Schedule::with_capacity(planner.plan_len(), 1);
    let s = planner.plan(
        &snap,
        &Limits::generations(1000).with_max_rollouts(Some(150)),
        &mut out,
    );
    assert!(s.rollouts <= 150 && s.deadline_hit, "{s:?}");
    // Five iterations: a gradient is charged 4 rollouts, where differences cost 33.
    snap.k = 1;
    let s = planner.plan(&snap, &Limits::generations(5), &mut out);
    assert!(s.generations <= 5 && !s.deadline_hit, "{s:?}");
    assert!(
        s.rollouts >= 4 && s.rollouts < 5 * 33,
        "5 iterations took {} rollouts",
        s.rollouts
    );
}

/// PANOC on robot Exp 2 (the arm starts at rest on the rectangle's corner, every
/// increment 0): with the scaled, offset variables its first step-size probe reads the
/// slope instead of a kink, so it leaves the start and tracks the rectangle, on the warm
/// start alone and with random starts that keep the committed samples.
#[test]
fn panoc_with_the_exact_gradient_tracks_the_arm() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/robot-mpc.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let cut = text.find("[[mpc.penalty]]").unwrap();
    let tail = cut + text[cut..].find("[run]").unwrap();
    for (starts, iterations) in [(1, 32), (4, 8)] {
        let exp2 = format!("{}{}", &text[..cut], &text[tail..])
            .replace("generations = 10", &format!("generations = {iterations}"));
        let cfg = Config::parse(&exp2, &path).unwrap();
        let make: OptimizerFactory = Box::new(move |p: &Problem| {
            Box::new(
                panoc::Panoc::new(p, starts, 1)
                    .with_exact_gradient(p)
                    .with_scaling(10.0)
                    .with_smoothing(0.5),
            ) as Box<dyn Optimizer>
        });
        let out = Simulation::new(&cfg)
            .with_optimizer(make)
            .run(&RunOptions {
                duration: Some(16.0),
                ..RunOptions::default()
            })
            .unwrap();
        let e = out.summary.mean_error;
        eprintln!("PANOC, {starts} start(s) × {iterations}: tip error {e:.4} m");
        assert!(e < 0.03, "{starts} start(s): tip error {e} m");
    }
}
