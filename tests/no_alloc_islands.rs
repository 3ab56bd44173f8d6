//! The island model allocates nothing after construction, on any of its threads: a
//! counting global allocator counts every thread's allocations while the planner runs
//! 100 generations per interval. This binary holds this one test, so that nothing else
//! runs while the process-wide count is on.

#[path = "counting/mod.rs"]
mod counting;

use counting::Counting;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use evompc::config::{Config, ControllerSpec};
use evompc::mpc::planner::{Planner, Schedule, Snapshot};
use evompc::mpc::Limits;

static COUNTING: AtomicBool = AtomicBool::new(false);
static COUNT: AtomicU64 = AtomicU64::new(0);

fn bump() {
    if COUNTING.load(Ordering::Relaxed) {
        COUNT.fetch_add(1, Ordering::Relaxed);
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting(bump);

#[test]
fn islands_do_not_allocate_over_a_hundred_generations() {
    for name in ["beam-mbpc.toml", "beam-shaper.toml", "robot-mpc.toml"] {
        // Every registered optimizer that runs on islands.
        let optimizers = evompc::mpc::builtin();
        for optimizer in optimizers.names() {
            let text = std::fs::read_to_string(
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("config")
                    .join(name),
            )
            .unwrap()
            .replace(
                "optimizer = \"ea\"",
                // Batched where the model has lanes: both evaluation paths on islands.
                &format!(
                    "optimizer = \"{optimizer}\"\nthreads = 2\nbatch = {}",
                    name != "robot-mpc.toml"
                ),
            );
            let cfg = match Config::parse(&text, Path::new(name)) {
                Ok(cfg) => cfg,
                // Refused for islands: the registration says the optimizer cannot.
                Err(e) if e.to_string().contains("islands need") => continue,
                Err(e) => panic!("{name} {optimizer}: {e}"),
            };
            let ControllerSpec::Mpc(spec) = cfg.controller() else {
                panic!("{name} has no MPC");
            };
            assert_eq!(spec.threads, 2, "{name}: the key reached the spec");
            let ts = cfg.timing().sample_period();
            let mut planner = Planner::new(spec, ts, 7).unwrap();
            let mut snap = Snapshot::empty();
            snap.x[..cfg.plant().initial.len()].copy_from_slice(&cfg.plant().initial);
            let mut out = Schedule::with_capacity(planner.plan_len(), spec.blocks.len());
            let limits = Limits::generations(100);
            COUNT.store(0, Ordering::Relaxed);
            COUNTING.store(true, Ordering::Relaxed);
            let mut generations = 0;
            for i in 0..5u64 {
                snap.k = i * u64::from(spec.interval);
                snap.t = snap.k as f64 * ts;
                generations += planner.plan(&snap, &limits, &mut out).generations;
            }
            COUNTING.store(false, Ordering::Relaxed);
            // Two islands, each 100 generations (rounds, for the samplers), the memetic
            // ones + 2 refinement steps from each of up to 3 starting points.
            // Two islands, each at least 100 cycles (the memetic ones count their
            // refinement steps besides).
            assert!(
                (1000..=if optimizer == "memetic" { 1060 } else { 1000 }).contains(&generations),
                "{name} {optimizer}: {generations} generations"
            );
            assert_eq!(
                COUNT.load(Ordering::Relaxed),
                0,
                "{name} {optimizer}: allocations during the search, on any thread"
            );
        }
    }
}
