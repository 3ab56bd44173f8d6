//! Optimizer throughput per shipped MPC configuration: rollouts per second (one cost
//! evaluation of a chromosome over the horizon) and generations per second (one interval
//! with K generations, heredity included), and the exact gradient beside a plain
//! increments rollout (its cost in rollouts). Run: `cargo bench --bench optimizer`.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use evompc::config::{Config, ControllerSpec};
use evompc::mpc::planner::{Planner, Schedule, Snapshot};
use evompc::mpc::Limits;

const CONFIGS: [&str; 3] = ["beam-mbpc.toml", "beam-shaper.toml", "robot-mpc.toml"];

fn setup(name: &str) -> (Planner, Snapshot) {
    let cfg = Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name),
    )
    .expect("shipped config");
    let ControllerSpec::Mpc(spec) = cfg.controller() else {
        panic!("{name} is not an MPC config")
    };
    let planner = Planner::new(spec, cfg.timing().sample_period(), 1).expect("planner");
    let mut x = [0.0; 8];
    x[..cfg.plant().initial.len()].copy_from_slice(&cfg.plant().initial);
    let mut snap = Snapshot::empty();
    snap.x = x;
    (planner, snap)
}

fn rollouts(c: &mut Criterion) {
    let mut g = c.benchmark_group("rollout");
    g.throughput(Throughput::Elements(1));
    for name in CONFIGS {
        let (mut planner, snap) = setup(name);
        let mut out = Schedule::with_capacity(planner.plan_len(), 4);
        planner.plan(&snap, &Limits::generations(1), &mut out);
        let start = planner.last_start().clone();
        let genes: Vec<i32> = {
            let p = planner.problem_mut();
            let mut v = Vec::new();
            for b in p.blocks() {
                v.extend(std::iter::repeat_n(b.zero_gene(), b.horizon));
            }
            v
        };
        g.bench_function(name, |b| {
            b.iter(|| planner.problem_mut().rollout(&genes, &start, None))
        });
    }
    g.finish();
}

fn generations(c: &mut Criterion) {
    const K: u32 = 10;
    let mut g = c.benchmark_group("interval_10_generations");
    g.throughput(Throughput::Elements(u64::from(K)));
    for name in CONFIGS {
        let (mut planner, mut snap) = setup(name);
        let mut out = Schedule::with_capacity(planner.plan_len(), 4);
        g.bench_function(name, |b| {
            b.iter(|| {
                snap.k += 1;
                planner.plan(&snap, &Limits::generations(K), &mut out)
            })
        });
    }
    g.finish();
}

/// An interval planned against a 500 µs wall-clock deadline: the time per call minus
/// 500 µs is the overrun, which should stay within about one rollout.
fn deadline(c: &mut Criterion) {
    let mut g = c.benchmark_group("interval_deadline_500us");
    for name in CONFIGS {
        let (mut planner, mut snap) = setup(name);
        let mut out = Schedule::with_capacity(planner.plan_len(), 4);
        g.bench_function(name, |b| {
            b.iter(|| {
                snap.k += 1;
                let at = std::time::Instant::now() + std::time::Duration::from_micros(500);
                planner.plan(&snap, &Limits::deadline(at), &mut out)
            })
        });
    }
    g.finish();
}

/// The exact gradient (reverse mode) against one rollout of the same increments.
fn gradient(c: &mut Criterion) {
    let mut g = c.benchmark_group("gradient_vs_rollout");
    for name in CONFIGS {
        let (mut planner, snap) = setup(name);
        let mut out = Schedule::with_capacity(planner.plan_len(), 4);
        planner.plan(&snap, &Limits::generations(1), &mut out);
        let start = planner.last_start().clone();
        let p = planner.problem_mut();
        let du = vec![0.05; p.genes()];
        let mut grad = vec![0.0; p.genes()];
        g.bench_function(format!("{name}/rollout"), |b| {
            b.iter(|| p.rollout_increments(&du, &start, None))
        });
        g.bench_function(format!("{name}/gradient"), |b| {
            b.iter(|| p.gradient(&du, &start, &mut grad))
        });
    }
    g.finish();
}

criterion_group!(benches, rollouts, generations, deadline, gradient);
criterion_main!(benches);
