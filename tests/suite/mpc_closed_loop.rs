//! The evolutionary MPC in the closed loop on the simulator: the three chapter variants
//! through their shipped configurations, the robot's constraint experiments, the gradient
//! optimizer and the sampling planners on the same configurations, and repeatability by
//! seed.

use std::path::Path;

use evompc::config::Config;
use evompc::sim::Outcome;

use crate::common::shipped;
use crate::common::simulate as run_text;

fn column(out: &Outcome, name: &str) -> Vec<f64> {
    let i = out
        .schema
        .index(name)
        .unwrap_or_else(|| panic!("no column {name}"));
    out.rows.iter().map(|r| r.as_slice()[i]).collect()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn max_step(v: &[f64]) -> f64 {
    v.windows(2).fold(0.0, |m, w| m.max((w[1] - w[0]).abs()))
}

const FREE_10S: f64 = 0.05795;
const PD_15S: f64 = 0.02470;

#[test]
fn mbpc_case_a_damps_the_beam_and_alpha_falls() {
    let out = run_text(&shipped("beam-mbpc.toml"), 10.0, 1);
    let e = out.summary.mean_error;
    eprintln!(
        "MBPC case A, K = 8, H = 1: mean |θ| over 10 s = {e:.5} ({:.2}× free)",
        e / FREE_10S
    );
    assert!(e <= 0.4 * FREE_10S, "mean |θ| {e}");
    let alpha = column(&out, "alpha");
    let first: f64 = alpha[..25].iter().sum::<f64>() / 25.0;
    let last: f64 = alpha[alpha.len() - 25..].iter().sum::<f64>() / 25.0;
    assert!(first > 0.5, "α starts large ({first})");
    assert!(last < 0.05, "α falls toward 0 as the beam settles ({last})");
    let gens = column(&out, "generations");
    assert!(gens.iter().all(|&g| g == 8.0));
}

#[test]
fn shaper_beats_the_inner_pd_alone() {
    let out = run_text(&shipped("beam-shaper.toml"), 15.0, 1);
    let e = out.summary.mean_error;
    eprintln!("shaper H = 2: mean |θ| over 15 s = {e:.5} (PD alone {PD_15S})");
    assert!(e < PD_15S, "mean |θ| {e}");
    // The saturation holds in the plant: |u| ≤ 0.2 N·m.
    assert!(max_abs(&column(&out, "u")) <= 0.2 + 1e-12);
    // The shaped reference stays inside R± and moves by at most ΔR± per sample.
    let rs = column(&out, "setpoint");
    assert!(max_abs(&rs) <= 0.4 + 1e-9);
    assert!(max_step(&rs) <= 0.01 + 1e-9);
}

fn robot_exp2() -> String {
    let text = shipped("robot-mpc.toml");
    let cut = text
        .find("[[mpc.penalty]]")
        .expect("robot config has penalties");
    let tail = text[cut..].find("[run]").map(|i| cut + i).unwrap();
    format!("{}{}", &text[..cut], &text[tail..])
}

#[test]
fn robot_exp2_respects_torque_and_rate_bounds() {
    let out = run_text(&robot_exp2(), 16.0, 1);
    let (u1, u2) = (column(&out, "u1"), column(&out, "u2"));
    eprintln!(
        "robot Exp 2: mean tip error {:.4} m, |u1| {:.3}, |u2| {:.3}, |Δu1| {:.3}, |Δu2| {:.3}, |θ̇| {:.3}, |φ̇| {:.3}",
        out.summary.mean_error,
        max_abs(&u1),
        max_abs(&u2),
        max_step(&u1),
        max_step(&u2),
        out.summary.max_abs_rate[0],
        out.summary.max_abs_rate[1]
    );
    assert!(max_abs(&u1) <= 10.0 + 1e-9 && max_abs(&u2) <= 2.0 + 1e-9);
    assert!(max_step(&u1) <= 3.0 + 1e-9 && max_step(&u2) <= 0.3 + 1e-9);
    assert!(
        out.summary.mean_error < 0.05,
        "tracks the rectangle: {}",
        out.summary.mean_error
    );
}

#[test]
fn robot_exp3_keeps_joint_rates_near_the_penalty_bound() {
    let out = run_text(&shipped("robot-mpc.toml"), 16.0, 1);
    let (th, ph) = (out.summary.max_abs_rate[0], out.summary.max_abs_rate[1]);
    eprintln!(
        "robot Exp 3: mean tip error {:.4} m, max |θ̇| {th:.4}, max |φ̇| {ph:.4} rad/s",
        out.summary.mean_error
    );
    assert!(th <= 0.9 * 1.05 && ph <= 0.9 * 1.05, "rates {th}, {ph}");
    let exp2 = run_text(&robot_exp2(), 16.0, 1);
    let worst2 = exp2.summary.max_abs_rate[0].max(exp2.summary.max_abs_rate[1]);
    assert!(
        worst2 > 0.9 * 1.05,
        "without the penalty the rates exceed the bound ({worst2})"
    );
}

#[test]
fn robot_exp1_without_amplitude_bounds_tracks_closer() {
    let text = shipped("robot-mpc.toml");
    let exp1 = robot_exp2()
        .replace("du = [-3.0, 3.0]\nu = [-10.0, 10.0]", "du = [-6.0, 6.0]")
        .replace("du = [-0.3, 0.3]\nu = [-2.0, 2.0]", "du = [-2.0, 2.0]");
    assert_ne!(exp1, text);
    let e1 = run_text(&exp1, 16.0, 1);
    let e2 = run_text(&robot_exp2(), 16.0, 1);
    eprintln!(
        "robot Exp 1 mean tip error {:.4} m, Exp 2 {:.4} m",
        e1.summary.mean_error, e2.summary.mean_error
    );
    assert!(
        max_abs(&column(&e1, "u2")) > 2.0,
        "Exp 1 exceeds Exp 2's torque bound"
    );
    assert!(e1.summary.mean_error < e2.summary.mean_error);
}

#[test]
fn same_seed_same_telemetry_other_seed_other_sequence() {
    let text = shipped("beam-mbpc.toml");
    let a = run_text(&text, 4.0, 42);
    let b = run_text(&text, 4.0, 42);
    assert_eq!(a.rows, b.rows, "bit-for-bit repeatable");
    let c = run_text(&text, 4.0, 43);
    assert_ne!(column(&a, "setpoint"), column(&c, "setpoint"));
}

#[test]
fn gradient_baseline_runs_on_the_same_configs() {
    for (name, duration) in [
        ("beam-mbpc.toml", 10.0),
        ("beam-shaper.toml", 15.0),
        ("robot-mpc.toml", 16.0),
    ] {
        let text = shipped(name).replace("optimizer = \"ea\"", "optimizer = \"grad\"");
        let out = run_text(&text, duration, 1);
        eprintln!("grad on {name}: mean error {:.5}", out.summary.mean_error);
        assert!(out.summary.mean_error.is_finite());
        assert!(column(&out, "cost").iter().all(|c| c.is_finite()));
        // It stops where no descent is left: on the shaper the predicted PD saturates,
        // and a saturated torque has no slope in r_s, so most intervals keep their heir.
        let gens = column(&out, "generations");
        let stepped = gens.iter().filter(|&&g| g >= 1.0).count();
        let want = if name == "beam-shaper.toml" {
            1
        } else {
            gens.len() / 2 + 1
        };
        assert!(stepped >= want, "{name}: gradient steps in {stepped} rows");
    }
    // On the MBPC it still damps the beam well below the free response.
    let text = shipped("beam-mbpc.toml").replace("optimizer = \"ea\"", "optimizer = \"grad\"");
    assert!(run_text(&text, 10.0, 1).summary.mean_error < 0.5 * FREE_10S);
}

#[test]
fn mismatch_case_b_still_damps() {
    let text = shipped("beam-mbpc.toml").replace(
        "substep = 0.04            # one RK4",
        "beam = { m = 0.091 }\nsubstep = 0.04            # one RK4",
    );
    let cfg = Config::parse(&text, Path::new("b.toml")).unwrap();
    let m = cfg
        .model()
        .as_ref()
        .unwrap()
        .parameters
        .iter()
        .find(|(n, _)| n == "m");
    assert_eq!(m.map(|p| p.1), Some(0.091));
    let out = run_text(&text, 10.0, 1);
    eprintln!("MBPC case B: mean |θ| {:.5}", out.summary.mean_error);
    assert!(out.summary.mean_error < 0.5 * FREE_10S);
}

#[test]
fn output_error_correction_instead_of_realignment() {
    // eq. 21: a parallel model, never realigned, corrected by the current output error.
    // Without mismatch (case A) the parallel model stays on the plant and still damps it;
    // with the mismatch of case B the correction keeps it usable.
    let a = shipped("beam-mbpc.toml").replace(
        "cost_from = 0",
        "cost_from = 0\nfeedback = \"output-correction\"",
    );
    let out = run_text(&a, 10.0, 1);
    eprintln!(
        "output correction, case A: mean |θ| {:.5}",
        out.summary.mean_error
    );
    assert!(out.summary.mean_error <= 0.4 * FREE_10S);
    let b = a.replace(
        "substep = 0.04            # one RK4",
        "beam = { m = 0.091 }\nsubstep = 0.04            # one RK4",
    );
    let out = run_text(&b, 10.0, 1);
    eprintln!(
        "output correction, case B: mean |θ| {:.5}",
        out.summary.mean_error
    );
    assert!(out.summary.mean_error < FREE_10S);
}

/// One interval planned by the EA alone and by the memetic optimizer from the same seed:
/// the memetic one's EA phase is the same search, and it keeps the refinement only if it
/// is better, so its best cost is never higher.
#[test]
fn memetic_is_never_worse_than_its_ea_and_damps_the_beam() {
    use evompc::config::ControllerSpec;
    use evompc::mpc::planner::{Planner, Schedule, Snapshot};
    use evompc::mpc::Limits;
    let base = shipped("beam-mbpc.toml");
    let plan = |optimizer: &str, k: u64| {
        let text = base.replace(
            "optimizer = \"ea\"",
            &format!("optimizer = \"{optimizer}\""),
        );
        let cfg = Config::parse(&text, Path::new("m.toml")).unwrap();
        let ControllerSpec::Mpc(spec) = cfg.controller() else {
            panic!()
        };
        let mut planner = Planner::new(spec, 0.04, k).unwrap();
        let mut snap = Snapshot::empty();
        snap.x[0] = 0.1;
        let mut out = Schedule::with_capacity(planner.plan_len(), 1);
        planner.plan(&snap, &Limits::generations(8), &mut out)
    };
    let mut improved = 0;
    for seed in 1..=10 {
        let (ea, memetic) = (plan("ea", seed), plan("memetic", seed));
        assert!(
            memetic.best_cost <= ea.best_cost,
            "seed {seed}: {memetic:?} against {ea:?}"
        );
        // 2 steps from each of up to 3 starting points: the heir and the EA's best 2.
        assert!(memetic.rollouts > ea.rollouts);
        assert!((ea.generations + 2..=ea.generations + 6).contains(&memetic.generations));
        improved += usize::from(memetic.best_cost < ea.best_cost);
    }
    assert!(
        improved >= 5,
        "the refinement improves on the EA in {improved} of 10 intervals"
    );
    let text = base.replace("optimizer = \"ea\"", "optimizer = \"memetic\"");
    let out = run_text(&text, 10.0, 1);
    assert!(
        out.summary.mean_error <= 0.4 * FREE_10S,
        "mean |θ| {}",
        out.summary.mean_error
    );
}

#[test]
fn islands_repeat_by_seed_and_thread_count_and_one_island_is_the_ea() {
    let base = shipped("beam-mbpc.toml");
    let with = |t: u32| base.replace("[mpc]\n", &format!("[mpc]\nthreads = {t}\n"));
    assert_ne!(with(2), base, "the key went in");
    let plain = run_text(&base, 4.0, 3);
    let one = run_text(&with(1), 4.0, 3);
    assert_eq!(plain.rows, one.rows, "one island is the plain EA");
    let a = run_text(&with(2), 4.0, 3);
    let b = run_text(&with(2), 4.0, 3);
    assert_eq!(a.rows, b.rows, "two islands repeat by seed");
    assert_ne!(a.rows, plain.rows, "the second island changes the search");
    // Each island runs K generations: the work per interval doubles.
    let (g1, g2) = (
        plain.plans.generations_per_interval(),
        a.plans.generations_per_interval(),
    );
    assert!((g2 - 2.0 * g1).abs() < 1e-9, "{g1} {g2}");
    let err = |o: &Outcome| {
        let e = column(o, "theta");
        e.iter().map(|v| v.abs()).sum::<f64>() / e.len() as f64
    };
    // The best of two islands damps at least as well, with slack for one seed's luck.
    assert!(err(&a) < 1.1 * err(&plain), "{} {}", err(&a), err(&plain));
}

#[test]
fn islands_refuse_the_gradient_baseline() {
    let text = shipped("beam-mbpc.toml")
        .replace("optimizer = \"ea\"", "optimizer = \"grad\"")
        .replace("[mpc]\n", "[mpc]\nthreads = 2\n");
    let e = Config::parse(&text, Path::new("grad.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("mpc.threads") && e.contains("grad.toml:"), "{e}");
}

/// The sampling planners in the chapter's loops: on the reference shaper they damp the
/// beam below the inner PD alone, inside the saturation; on the arm they track the
/// rectangle inside every torque and rate bound (Exp 2) and hold the joint-rate penalty
/// (Exp 3); a seed repeats its run bit for bit and another seed gives another one.
#[test]
fn mppi_and_cem_damp_the_beam_and_keep_the_arms_bounds() {
    for opt in ["mppi", "cem"] {
        let with =
            |text: String| text.replace("optimizer = \"ea\"", &format!("optimizer = \"{opt}\""));
        let shaper = with(shipped("beam-shaper.toml"));
        let out = run_text(&shaper, 15.0, 1);
        let e = out.summary.mean_error;
        eprintln!("{opt} on the shaper: mean |θ| {e:.5} (PD alone {PD_15S})");
        assert!(e < PD_15S, "{opt}: mean |θ| {e}");
        assert!(max_abs(&column(&out, "u")) <= 0.2 + 1e-12);
        let rs = column(&out, "setpoint");
        assert!(max_abs(&rs) <= 0.4 + 1e-9 && max_step(&rs) <= 0.01 + 1e-9);

        let out = run_text(&with(robot_exp2()), 16.0, 1);
        let (u1, u2) = (column(&out, "u1"), column(&out, "u2"));
        eprintln!(
            "{opt} on robot Exp 2: mean tip error {:.4} m",
            out.summary.mean_error
        );
        assert!(max_abs(&u1) <= 10.0 + 1e-9 && max_abs(&u2) <= 2.0 + 1e-9);
        assert!(max_step(&u1) <= 3.0 + 1e-9 && max_step(&u2) <= 0.3 + 1e-9);
        assert!(
            out.summary.mean_error < 0.05,
            "{opt}: tip error {}",
            out.summary.mean_error
        );

        assert_holds_exp3(&run_text(&with(shipped("robot-mpc.toml")), 16.0, 1), opt);

        let mbpc = with(shipped("beam-mbpc.toml"));
        let (a, b, c) = (
            run_text(&mbpc, 4.0, 42),
            run_text(&mbpc, 4.0, 42),
            run_text(&mbpc, 4.0, 43),
        );
        assert_eq!(a.rows, b.rows, "{opt}: bit-for-bit repeatable");
        assert_ne!(
            column(&a, "setpoint"),
            column(&c, "setpoint"),
            "{opt}: the seed matters"
        );
    }
}

/// The gradient optimizer with exact derivatives against the same optimizer with forward
/// differences, at the same number of steps on the MBPC: both damp the beam, and the
/// exact one spends a fraction of the rollouts.
#[test]
fn the_exact_gradient_buys_the_same_steps_for_fewer_rollouts() {
    let grad = shipped("beam-mbpc.toml").replace("optimizer = \"ea\"", "optimizer = \"grad\"");
    let exact = run_text(&grad, 10.0, 1);
    let differenced = run_text(
        &format!("{grad}\n[mpc.grad]\nderivatives = \"differences\"\n"),
        10.0,
        1,
    );
    let total = |o: &Outcome| column(o, "rollouts").iter().sum::<f64>();
    eprintln!(
        "grad exact: mean |θ| {:.5}, {} rollouts; differences: {:.5}, {} rollouts",
        exact.summary.mean_error,
        total(&exact),
        differenced.summary.mean_error,
        total(&differenced)
    );
    for o in [&exact, &differenced] {
        assert!(o.summary.mean_error <= 0.4 * FREE_10S);
    }
    assert!(total(&exact) < 0.5 * total(&differenced));
}

/// Robot Exp 2 by `who`: the tip within 3 cm of the rectangle on average, every torque
/// and torque-rate bound of eq. 29-30 held.
fn assert_tracks_exp2(out: &Outcome, who: &str) {
    let (u1, u2) = (column(out, "u1"), column(out, "u2"));
    let e = out.summary.mean_error;
    eprintln!("{who} on robot Exp 2: mean tip error {e:.4} m");
    assert!(e < 0.03, "{who}: tip error {e} m");
    assert!(
        max_abs(&u1) <= 10.0 + 1e-9 && max_abs(&u2) <= 2.0 + 1e-9,
        "{who}"
    );
    assert!(
        max_step(&u1) <= 3.0 + 1e-9 && max_step(&u2) <= 0.3 + 1e-9,
        "{who}"
    );
}

/// Robot Exp 3 by `who`: both joint rates within 5 % of the penalty's bound, 0.9 rad/s.
fn assert_holds_exp3(out: &Outcome, who: &str) {
    let (th, ph) = (out.summary.max_abs_rate[0], out.summary.max_abs_rate[1]);
    eprintln!("{who} on robot Exp 3: max |θ̇| {th:.4}, max |φ̇| {ph:.4} rad/s");
    assert!(
        th <= 0.9 * 1.05 && ph <= 0.9 * 1.05,
        "{who}: rates {th}, {ph}"
    );
}

/// The gradient at one and two steps per interval on robot Exp 2, exact and differenced:
/// it tracks the rectangle inside every torque and rate bound. Each variable's step is
/// scaled by its own increment range (u1's is ten times u2's); without that the first
/// steps drove u1 into its bound and the tip 0.4 m off the rectangle.
#[test]
fn the_gradient_tracks_the_arm_with_one_or_two_steps_per_interval() {
    let grad = robot_exp2().replace("optimizer = \"ea\"", "optimizer = \"grad\"");
    for k in [1, 2] {
        for derivatives in ["exact", "differences"] {
            let mut text = grad.replace("generations = 10", &format!("generations = {k}"));
            if derivatives == "differences" {
                text.push_str("\n[mpc.grad]\nderivatives = \"differences\"\n");
            }
            let out = run_text(&text, 16.0, 1);
            assert_tracks_exp2(&out, &format!("grad ({derivatives}), {k} per T_c"));
        }
    }
}

/// The gradient (its defaults: exact derivatives) and the memetic optimizer on the arm:
/// robot Exp 2 tracks inside every torque and rate bound, Exp 3 holds the joint-rate
/// penalty's bound within 5 %.
#[test]
fn the_gradient_and_memetic_optimizers_keep_the_arms_bounds() {
    for opt in ["grad", "memetic"] {
        let with =
            |text: String| text.replace("optimizer = \"ea\"", &format!("optimizer = \"{opt}\""));
        let out = run_text(&with(robot_exp2()), 16.0, 1);
        assert_tracks_exp2(&out, opt);
        assert_holds_exp3(&run_text(&with(shipped("robot-mpc.toml")), 16.0, 1), opt);
    }
}
