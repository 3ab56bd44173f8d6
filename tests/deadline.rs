//! The anytime optimizer under a wall-clock deadline: it returns within the deadline plus
//! about one rollout, over many calls. The bound asserted is deliberately generous (the
//! machines are shared); `cargo bench --bench optimizer` reports the real overrun.

use std::path::Path;
use std::time::{Duration, Instant};

use evompc::config::{Config, ControllerSpec};
use evompc::mpc::planner::{Planner, Schedule, Snapshot};
use evompc::mpc::Limits;

fn planner(name: &str) -> (Planner, Snapshot) {
    let cfg = Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name),
    )
    .unwrap();
    let ControllerSpec::Mpc(spec) = &cfg.controller else {
        panic!("not an MPC config")
    };
    let planner = Planner::new(spec, cfg.timing.sample_period(), 1).unwrap();
    let mut x = [0.0; 8];
    x[..4].copy_from_slice(&cfg.plant.initial);
    let mut snap = Snapshot::empty();
    snap.x = x;
    (planner, snap)
}

#[test]
fn deadline_is_overrun_by_at_most_about_one_rollout() {
    for name in ["beam-mbpc.toml", "beam-shaper.toml", "robot-mpc.toml"] {
        let (mut p, mut snap) = planner(name);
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
        eprintln!("{name}: one rollout ≈ {per_rollout:?}, worst overrun {worst:?} over 50 calls");
        // Generous: a loaded machine may preempt us for a few ms.
        assert!(
            worst < per_rollout * 2 + Duration::from_millis(20),
            "{name}: overrun {worst:?}"
        );
    }
}
