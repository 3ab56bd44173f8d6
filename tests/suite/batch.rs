//! Batched rollouts (`[mpc] batch = true`, `evompc_model::lanes`): four candidates per
//! call, vectorised sin/cos. They equal the scalar rollouts within 1e-9 relative on every
//! shipped beam configuration, keep the EA's budget accounting, repeat by seed, damp the
//! beam as well as the scalar path (EA, gradient and memetic), and are refused with the file's position where the
//! model has no lanes.

use std::path::Path;

use evompc::config::{Config, ControllerSpec};
use evompc::mpc::planner::{Planner, Schedule, Snapshot};
use evompc::mpc::problem::Evaluation;
use evompc::mpc::Limits;
use evompc::sim::Simulation;
use evompc::RunOptions;

fn text(name: &str) -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name),
    )
    .unwrap()
}

fn batched(name: &str) -> String {
    text(name).replace("[mpc]\n", "[mpc]\nbatch = true\n")
}

fn planner(text: &str) -> (Planner, Snapshot, Config) {
    let cfg = Config::parse(text, Path::new("t.toml")).unwrap();
    let ControllerSpec::Mpc(spec) = cfg.controller() else {
        panic!("an MPC config")
    };
    let p = Planner::new(spec, cfg.timing().sample_period(), 1).unwrap();
    let mut snap = Snapshot::empty();
    snap.x[..cfg.plant().initial.len()].copy_from_slice(&cfg.plant().initial);
    (p, snap, cfg)
}

#[test]
fn a_batch_equals_the_scalar_rollouts_within_1e_9() {
    for name in ["beam-mbpc.toml", "beam-shaper.toml", "beam.toml"] {
        let (mut pl, snap, cfg) = planner(&batched(name));
        let mut out = Schedule::with_capacity(pl.plan_len(), 1);
        // One interval, so the start carries realistic u_prev, τ and committed samples.
        pl.plan(&snap, &Limits::generations(2), &mut out);
        let start = pl.last_start().clone();
        let p = pl.problem_mut();
        assert!(p.batched(), "{name}");
        let g = p.genes();
        let levels = p.blocks()[0].levels as u64;
        let mut lcg = 12345u64;
        let mut genes = vec![0i32; 4 * g];
        let mut worst: f64 = 0.0;
        for round in 0..50 {
            for v in genes.iter_mut() {
                lcg = lcg
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                *v = ((lcg >> 33) % (levels + 1)) as i32;
            }
            let count = 1 + round % 4;
            let mut evs = [Evaluation {
                cost: 0.0,
                mean_abs_error: 0.0,
            }; 4];
            p.rollout_batch(&genes, count, &start, &mut evs);
            for (c, ev) in evs.iter().enumerate().take(count) {
                let s = p.rollout(&genes[c * g..(c + 1) * g], &start, None);
                for (a, b) in [(ev.cost, s.cost), (ev.mean_abs_error, s.mean_abs_error)] {
                    if b.is_finite() {
                        worst = worst.max((a - b).abs() / b.abs().max(1e-300));
                    } else {
                        assert_eq!(a, b, "{name}: a diverged rollout diverges batched too");
                    }
                }
            }
        }
        assert!(worst <= 1e-9, "{name}: worst relative difference {worst:e}");
        let _ = cfg;
    }
}

#[test]
fn a_batched_budget_of_n_plus_k_times_n_minus_s_is_k_generations() {
    let (mut pl, snap, _) = planner(&batched("beam-mbpc.toml"));
    let mut out = Schedule::with_capacity(pl.plan_len(), 1);
    // N = 20, S = 2: 20 + 3·18 rollouts.
    let limits = Limits::generations(1000).with_max_rollouts(Some(74));
    let s = pl.plan(&snap, &limits, &mut out);
    assert_eq!((s.rollouts, s.generations), (74, 3), "{s:?}");
    let s = pl.plan(&snap, &Limits::generations(5), &mut out);
    assert_eq!((s.rollouts, s.generations), (110, 5), "{s:?}");
}

#[test]
fn batched_runs_repeat_and_damp_like_the_scalar_path() {
    let run = |t: &str| {
        let cfg = Config::parse(t, Path::new("t.toml")).unwrap();
        Simulation::new(&cfg)
            .run(&RunOptions {
                duration: Some(10.0),
                keep_rows: true,
                ..RunOptions::default()
            })
            .unwrap()
    };
    for name in ["beam-mbpc.toml", "beam-shaper.toml"] {
        let a = run(&batched(name));
        let b = run(&batched(name));
        assert_eq!(a.rows, b.rows, "{name}: bit-for-bit by seed");
        let s = run(&text(name));
        let (eb, es) = (a.summary.mean_error, s.summary.mean_error);
        assert!(
            (eb - es).abs() <= 0.05 * es,
            "{name}: batched {eb} scalar {es}"
        );
    }
}

#[test]
fn batch_is_refused_for_the_arm_with_the_files_position() {
    let e = Config::parse(&batched("robot-mpc.toml"), Path::new("robot.toml"))
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("robot.toml:") && e.contains("mpc.batch"),
        "{e}"
    );
}
