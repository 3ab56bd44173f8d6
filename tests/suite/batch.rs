//! Batched rollouts (`[mpc] batch = true`, `evompc_model::lanes`): four candidates per
//! call, vectorised sin/cos. They equal the scalar rollouts within 1e-9 relative on every
//! shipped MPC configuration (the beams and the arm), keep the EA's budget accounting,
//! repeat by seed, damp the beam and track the arm as well as the scalar path, and are
//! refused with the file's position where the model has no lanes (a user's model).

use std::path::Path;

use evompc::config::{Config, ControllerSpec};
use evompc::mpc::planner::{Planner, Schedule, Snapshot};
use evompc::mpc::problem::Evaluation;
use evompc::mpc::Limits;

use crate::common::shipped;

fn batched(name: &str) -> String {
    shipped(name).replace("[mpc]\n", "[mpc]\nbatch = true\n")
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

/// The shipped files' seed.
fn run(text: &str, duration: f64) -> evompc::sim::Outcome {
    crate::common::simulate(text, duration, 1)
}

#[test]
fn a_batch_equals_the_scalar_rollouts_within_1e_9() {
    for name in [
        "beam-mbpc.toml",
        "beam-shaper.toml",
        "beam.toml",
        "beam-lab.toml",
        "robot-mpc.toml",
    ] {
        let (mut pl, snap, cfg) = planner(&batched(name));
        // Room for the arm's two inputs.
        let mut out = Schedule::with_capacity(pl.plan_len(), 2);
        // One interval, so the start carries realistic u_prev, τ and committed samples.
        pl.plan(&snap, &Limits::generations(2), &mut out);
        let start = pl.last_start().clone();
        let p = pl.problem_mut();
        assert!(p.batched(), "{name}");
        let g = p.genes();
        // Each gene within its own block's levels.
        let levels: Vec<u64> = p
            .blocks()
            .iter()
            .flat_map(|b| std::iter::repeat_n(b.levels as u64, b.horizon))
            .collect();
        let mut lcg = 12345u64;
        let mut genes = vec![0i32; 4 * g];
        let mut worst: f64 = 0.0;
        for round in 0..50 {
            for (i, v) in genes.iter_mut().enumerate() {
                lcg = lcg
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                *v = ((lcg >> 33) % (levels[i % g] + 1)) as i32;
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
    let run = |t: &str| run(t, 10.0);
    for name in ["beam-mbpc.toml", "beam-shaper.toml"] {
        let a = run(&batched(name));
        let b = run(&batched(name));
        assert_eq!(a.rows, b.rows, "{name}: bit-for-bit by seed");
        let s = run(&shipped(name));
        let (eb, es) = (a.summary.mean_error, s.summary.mean_error);
        assert!(
            (eb - es).abs() <= 0.05 * es,
            "{name}: batched {eb} scalar {es}"
        );
    }
}

/// The arm's batched closed loop (the default now) against its scalar one, robot Exp 3:
/// the same tracking within 5 %, inside the torque bounds, bit for bit by seed.
#[test]
fn the_arm_tracks_on_the_batched_path_like_the_scalar_one() {
    let run = |t: &str| run(t, 16.0);
    let (a, b) = (
        run(&batched("robot-mpc.toml")),
        run(&shipped("robot-mpc.toml")),
    );
    assert_eq!(a.rows, b.rows, "batch is the arm's default");
    let s = run(&shipped("robot-mpc.toml").replace("[mpc]\n", "[mpc]\nbatch = false\n"));
    let (eb, es) = (a.summary.mean_error, s.summary.mean_error);
    assert!((eb - es).abs() <= 0.05 * es, "batched {eb} scalar {es}");
    let u1 = a.schema.index("u1").unwrap();
    assert!(a.rows.iter().all(|r| r.as_slice()[u1].abs() <= 10.0 + 1e-9));
}

#[test]
fn batch_is_refused_for_a_users_model_with_the_files_position() {
    let text =
        "[plant]\nkind = \"custom\"\ninitial = { p = 0.5 }\n\n[model]\nkind = \"custom\"\n\n\
        [timing]\nservo_period = 0.01\nsample_period = 0.01\n\n\
        [servo]\nlaw = \"none\"\n\n[servo.velocity]\nsource = \"measured\"\n\n\
        [controller]\nkind = \"mpc\"\n\n[mpc]\nbatch = true\ngenerations = 2\n\n\
        [[mpc.input]]\nhorizon = 10\ndu = [-1.0, 1.0]\n\n\
        [[mpc.track]]\noutput = \"p\"\nreference = 0.0\n";
    // A user's model (the custom-plant tests' spring cart) has no lanes.
    let cart = crate::custom_plant::SpringCart {
        mass: 1.0,
        stiffness: 10.0,
        damping: 0.5,
    };
    let parse =
        |t: &str| Config::parse_with_plant(t, Path::new("cart.toml"), Some(Box::new(cart.clone())));
    let e = parse(text).unwrap_err().to_string();
    let line = 1 + text.lines().position(|l| l == "batch = true").unwrap();
    assert!(
        e.starts_with(&format!("cart.toml:{line}:"))
            && e.contains("mpc.batch")
            && e.contains("built-in"),
        "{e}"
    );
    // Left out, the same file runs the scalar path.
    let cfg = parse(&text.replace("batch = true\n", "")).unwrap();
    let ControllerSpec::Mpc(spec) = cfg.controller() else {
        panic!("an MPC config")
    };
    let p = spec.problem(cfg.timing().sample_period()).unwrap();
    assert!(!p.batchable() && !p.batched());
}
