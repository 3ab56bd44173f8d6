//! The anytime optimizer under a wall-clock deadline: it returns within the deadline plus
//! about one rollout, over many calls. The bound asserted is deliberately generous (the
//! machines are shared); `cargo bench --bench optimizer` reports the real overrun.

use std::path::Path;
use std::time::{Duration, Instant};

use evompc::config::{Config, ControllerSpec};
use evompc::mpc::planner::{Planner, Schedule, Snapshot};
use evompc::mpc::Limits;

/// The optimizers every test here runs: every registered one.
fn optimizers() -> Vec<String> {
    evompc::mpc::builtin()
        .names()
        .into_iter()
        .map(String::from)
        .collect()
}

fn planner_with(name: &str, optimizer: &str) -> (Planner, Snapshot) {
    planner_on(name, optimizer, true)
}

/// [`planner_with`], on the scalar path when `!batched` (the beams run batched by
/// default).
fn planner_on(name: &str, optimizer: &str, batched: bool) -> (Planner, Snapshot) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("config")
        .join(name);
    let mut text = std::fs::read_to_string(&path).unwrap().replace(
        "optimizer = \"ea\"",
        &format!("optimizer = \"{optimizer}\""),
    );
    if !batched {
        text = text.replace("[mpc]\n", "[mpc]\nbatch = false\n");
        assert!(text.contains("batch = false"), "{name} has an [mpc] table");
    }
    let cfg = Config::parse(&text, &path).unwrap();
    let ControllerSpec::Mpc(spec) = cfg.controller() else {
        panic!("not an MPC config")
    };
    let planner = Planner::new(spec, cfg.timing().sample_period(), 1).unwrap();
    let mut x = [0.0; 8];
    x[..4].copy_from_slice(&cfg.plant().initial);
    let mut snap = Snapshot::empty();
    snap.x = x;
    (planner, snap)
}

#[test]
fn deadline_is_overrun_by_at_most_about_one_batch() {
    for (name, opt) in ["beam-mbpc.toml", "beam-shaper.toml", "robot-mpc.toml"]
        .into_iter()
        .flat_map(|n| optimizers().into_iter().map(move |o| (n, o)))
    {
        let opt = opt.as_str();
        let (mut p, mut snap) = planner_with(name, opt);
        let mut out = Schedule::with_capacity(p.plan_len(), 4);
        // Time one rollout's worth: a full interval with a known count of rollouts.
        let t0 = Instant::now();
        let st = p.plan(&snap, &Limits::generations(20), &mut out);
        let per_rollout = t0.elapsed() / st.rollouts;
        let budget = Duration::from_micros(500);
        let mut worst = Duration::ZERO;
        for k in 0..50u64 {
            snap.k = k;
            let start = Instant::now();
            let st = p.plan(&snap, &Limits::deadline(start + budget), &mut out);
            let over = start.elapsed().saturating_sub(budget);
            worst = worst.max(over);
            assert!(st.best_cost.is_finite());
            assert!(st.rollouts >= 1);
        }
        eprintln!(
            "{name} {opt}: one rollout ≈ {per_rollout:?}, worst overrun {worst:?} over 50 calls"
        );
        // The unit between two reads of the clock: a batch of 4 lanes, or one exact
        // gradient (3 rollouts' charge, up to 3.5 in time); generous beyond it, since a
        // loaded machine may preempt us for a few ms.
        assert!(
            worst < per_rollout * 5 + Duration::from_millis(20),
            "{name} {opt}: overrun {worst:?}"
        );
    }
}

/// A rollout budget is a hard cap for every optimizer, on the batched and the scalar
/// path, and every optimizer spends it nearly all when the generations allow more. The
/// budget is read in the same call as the deadline and the cancel flag
/// (`Limits::spent`), so this is the deterministic proof that every optimizer reads its
/// limits before every evaluation unit.
#[test]
fn every_optimizer_honours_its_rollout_budget() {
    let paths = [
        ("beam-mbpc.toml", true),
        ("beam-mbpc.toml", false),
        ("beam-shaper.toml", true),
        ("beam-shaper.toml", false),
        ("robot-mpc.toml", false),
    ];
    for (name, batched) in paths {
        for opt in optimizers() {
            let opt = opt.as_str();
            let (mut p, mut snap) = planner_on(name, opt, batched);
            let mut out = Schedule::with_capacity(p.plan_len(), 4);
            for (k, budget) in [(0u64, 1u32), (1, 2), (2, 37), (3, 101), (4, 400)] {
                snap.k = k;
                let limits = Limits::generations(100_000).with_max_rollouts(Some(budget));
                let st = p.plan(&snap, &limits, &mut out);
                assert!(
                    (1..=budget).contains(&st.rollouts),
                    "{name} {opt}: {} rollouts against a budget of {budget}",
                    st.rollouts
                );
                assert!(st.best_cost.is_finite());
                // The gradient optimizer (alone or as the memetic refinement) may stop
                // short where no descent is left.
                if !matches!(opt, "grad" | "memetic") && budget > 8 {
                    assert!(
                        st.rollouts + 8 >= budget,
                        "{name} {opt}: only {} of {budget} rollouts spent",
                        st.rollouts
                    );
                }
            }
        }
    }
}
