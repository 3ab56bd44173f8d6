//! The MPC problem's exact gradient (reverse mode through the cost terms, the RK4 stages
//! and the predicted inner loop) equals central differences of its rollouts, on every
//! shipped MPC configuration (every built-in model) and on a problem with every cost
//! term: |e| and e², increments in both norms, penalties, a wrapped error, a derived
//! output.

use std::path::Path;

use evompc::config::{Config, ControllerSpec};
use evompc::model::{BeamParams, BeamReduced, Model};
use evompc::mpc::problem::{
    Cost, IncrementTerm, InputBlock, Norm, Output, PenaltyTerm, Problem, Reference, Start,
    TrackTerm,
};

/// A deterministic sequence in [lo, hi).
fn uniform(seed: &mut u64, lo: f64, hi: f64) -> f64 {
    *seed ^= *seed << 13;
    *seed ^= *seed >> 7;
    *seed ^= *seed << 17;
    lo + (hi - lo) * ((*seed >> 11) as f64 / (1u64 << 53) as f64)
}

/// Compares the exact gradient with central differences at `points` random increments
/// sequences inside the blocks' bounds.
fn check(problem: &mut Problem, start: &Start, what: &str, points: usize) {
    assert!(
        problem.has_exact_gradient(),
        "{what}: built-in models have one"
    );
    let g = problem.genes();
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let mut grad = vec![0.0; g];
    let (mut checked, mut worst) = (0usize, 0.0f64);
    for _ in 0..points {
        let mut du = vec![0.0; g];
        for (i, b) in problem.blocks().iter().enumerate() {
            let off = problem.offset(i);
            for j in 0..b.horizon {
                // Away from the increments' own kink at 0 and within the bounds.
                du[off + j] = 0.5 * uniform(&mut seed, b.du_min, b.du_max);
            }
        }
        let ev = problem.gradient(&du, start, &mut grad).unwrap();
        let plain = problem.rollout_increments(&du, start, None);
        assert!(
            (ev.cost - plain.cost).abs() <= 1e-9 * plain.cost.abs().max(1.0),
            "{what}: J {} from the gradient's pass, {} from a rollout",
            ev.cost,
            plain.cost
        );
        for v in 0..g {
            let h = 1e-6 * (1.0 + du[v].abs());
            let (mut a, mut b) = (du.clone(), du.clone());
            a[v] += h;
            b[v] -= h;
            let ja = problem.rollout_increments(&a, start, None).cost;
            let jb = problem.rollout_increments(&b, start, None).cost;
            let fd = (ja - jb) / (2.0 * h);
            // One-sided slopes that differ across the step: a kink (|e| = 0, a bound, a
            // saturation corner) lies inside it; a subgradient is right there.
            let right = (ja - ev.cost) / h;
            let left = (ev.cost - jb) / h;
            if (right - left).abs() > 1e-3 * right.abs().max(left.abs()).max(1e-3) {
                continue;
            }
            let err = (grad[v] - fd).abs() / fd.abs().max(grad[v].abs()).max(1e-2);
            worst = worst.max(err);
            assert!(
                err <= 1e-6,
                "{what}: ∂J/∂Δu[{v}] exact {} against central differences {fd}",
                grad[v]
            );
            checked += 1;
        }
    }
    assert!(
        checked * 10 >= points * g * 9,
        "{what}: only {checked} of {} entries away from kinks",
        points * g
    );
    eprintln!("{what}: {checked} entries, worst relative error {worst:.2e}");
}

fn shipped(name: &str) -> (Problem, Start) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("config")
        .join(name);
    let cfg = Config::load(&path).unwrap();
    let ControllerSpec::Mpc(spec) = cfg.controller() else {
        panic!("{name} is an MPC configuration");
    };
    let problem = spec.problem(cfg.timing().sample_period()).unwrap();
    let model = problem.model();
    let n = model.state_dim();
    let mut x: Vec<f64> = cfg.plant().initial.clone();
    x.resize(n, 0.0);
    // A state away from rest, so that every term is alive.
    for (i, v) in x.iter_mut().enumerate() {
        *v += 0.05 * (i as f64 + 1.0);
    }
    let inputs = model.input_dim();
    let start = Start {
        x,
        u_prev: vec![0.1; problem.inputs()],
        t: 0.3,
        tau_prev: vec![0.0; inputs],
        output_offset: vec![0.0; spec.cost.track.len()],
    };
    (problem, start)
}

#[test]
fn the_exact_gradient_equals_central_differences_on_every_shipped_mpc_configuration() {
    for name in [
        "beam-mbpc.toml",
        "beam.toml",
        "beam-lab.toml",
        "beam-shaper.toml",
        "robot-mpc.toml",
    ] {
        let (mut p, start) = shipped(name);
        check(&mut p, &start, name, 3);
    }
}

#[test]
fn the_exact_gradient_covers_every_cost_term() {
    let model: Box<dyn Model> = Box::new(BeamReduced::new(BeamParams::default()));
    let block = InputBlock {
        horizon: 12,
        du_min: -8.0,
        du_max: 8.0,
        u_bounds: None,
        levels: 1000,
    };
    let cost = Cost {
        track: vec![
            TrackTerm {
                output: Output::State(0),
                reference: Reference::Constant(0.02),
                weight: 1.5,
                norm: Norm::Square,
                wrap: false,
            },
            TrackTerm {
                output: Output::State(1),
                reference: Reference::Constant(3.0),
                weight: 0.2,
                norm: Norm::Abs,
                wrap: true,
            },
        ],
        increments: vec![
            IncrementTerm {
                input: 0,
                weight: 0.01,
                norm: Norm::Square,
            },
            IncrementTerm {
                input: 0,
                weight: 0.002,
                norm: Norm::Abs,
            },
        ],
        penalties: vec![PenaltyTerm {
            state: 3,
            bound: 0.5,
            weight: 2.0,
        }],
        from: 1,
    };
    let mut p = Problem::new(model, 0.01, 0.04, vec![block], cost, None).unwrap();
    let start = Start {
        x: vec![0.08, 2.9, -0.3, 0.9],
        u_prev: vec![0.5],
        t: 0.0,
        tau_prev: vec![0.0],
        output_offset: vec![0.0, 0.001],
    };
    check(
        &mut p,
        &start,
        "every cost term, reduced beam, 4 RK4 sub-steps per T_s",
        4,
    );
}
