//! `evompc bench optimizer`: how close the optimizer's rollouts come to the machine's
//! limit. In one run it times a plain rollout loop of the configuration's prediction
//! model (a concrete type, no EA, no dynamic dispatch: the shape of
//! `shared/bench/rollout_limit.c`), one rollout of the MPC's `Problem` alone, and the
//! EA's rollouts inside full intervals of K generations; optionally the C reference
//! binary before and after.
//!
//! Invariant: a figure is a rate measured over at least the requested time on the
//! calling thread(s); nothing here is asserted by a test, since these machines are
//! shared (speed targets live in benchmarks, never in timed tests).

use std::path::{Path, PathBuf};
use std::time::Instant;

use evompc_model::integrate::rk4_step_fixed;
use evompc_model::{Builtin, Model};
use serde_json::{json, Value};

use crate::config::{Config, ControllerSpec, PlantSpec};
use crate::mpc::planner::{Planner, Schedule, Snapshot};
use crate::mpc::problem::Evaluation;
use crate::mpc::Limits;
use evompc_model::lanes::LANES;

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum PerfError {
    /// The configuration has no MPC.
    #[error(
        "{0}: `evompc bench optimizer` needs a configuration with [controller] kind = \"mpc\""
    )]
    NotMpc(PathBuf),
    /// The MPC could not be set up.
    #[error(transparent)]
    Problem(#[from] crate::mpc::problem::ProblemError),
    /// The C reference could not be run or read.
    #[error("reference {path}: {message}")]
    Reference {
        /// The binary.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Seconds per measured figure.
    pub seconds: f64,
    /// Islands searching at once (`[mpc] threads`).
    pub threads: usize,
    /// Generations per interval (default: the configuration's K).
    pub generations: Option<u32>,
    /// `rollout_limit` built from `shared/bench/rollout_limit.c`, run before and after.
    pub reference: Option<PathBuf>,
}

/// The benchmark's inputs: a fixed linear congruential sequence, so every run (and both
/// loops) rolls out the same varied inputs.
struct Lcg(u64);

impl Lcg {
    fn new() -> Self {
        Lcg(0x9e37_79b9_7f4a_7c15)
    }
    /// The next value in `0..n`.
    fn below(&mut self, n: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1);
        (self.0 >> 33) % n
    }
}

/// A deterministic table of increments inside each block's ΔU± (64 sequences, like the C
/// loop's), so both loops roll out comparable, varied inputs.
fn increments(spec: &crate::mpc::MpcSpec) -> Vec<f64> {
    let horizon = spec.blocks[0].horizon;
    let m = spec.blocks.len();
    let mut rng = Lcg::new();
    let mut v = Vec::with_capacity(64 * horizon * m);
    for _ in 0..64 * horizon {
        for b in &spec.blocks {
            let r = rng.below(4001) as f64 / 4000.0;
            v.push(b.du_min + r * (b.du_max - b.du_min));
        }
    }
    v
}

/// A planner of `mpc` with a snapshot of the plant's initial state and a schedule for
/// its plans.
fn planner_at_start(
    cfg: &Config,
    mpc: &crate::mpc::MpcSpec,
    seed: u64,
) -> Result<(Planner, Snapshot, Schedule), PerfError> {
    let planner = Planner::new(mpc, cfg.timing.sample_period(), seed)?;
    let mut snap = Snapshot::empty();
    snap.x[..cfg.plant.initial.len()].copy_from_slice(&cfg.plant.initial);
    let out = Schedule::with_capacity(planner.plan_len(), mpc.blocks.len());
    Ok((planner, snap, out))
}

/// Rolls out `horizon` samples of `model` from `x0` per sequence of `table`, cost Σ|x₀|,
/// for at least `seconds`: rollouts per second and a checksum that keeps the work alive.
/// The state is a fixed-size array ([`rk4_step_fixed`]): what a loop written for this
/// model alone gets, like the C reference.
#[allow(clippy::too_many_arguments)]
fn plain_loop<M: Model + ?Sized, const N: usize>(
    model: &M,
    x0: &[f64],
    ts: f64,
    substep: f64,
    horizon: usize,
    inputs: usize,
    table: &[f64],
    seconds: f64,
) -> (f64, f64) {
    let steps = evompc_model::integrate::substeps(ts, substep).max(1);
    let h = ts / steps as f64;
    let mut x0a = [0.0; N];
    // A model with internal states beyond the plant's starts them at zero.
    let k = N.min(x0.len());
    x0a[..k].copy_from_slice(&x0[..k]);
    let mut u = [0.0; 4];
    let mut checksum = 0.0;
    let mut done = 0u64;
    let start = Instant::now();
    let seq = horizon * inputs;
    loop {
        for r in 0..1000u64 {
            let mut x = x0a;
            u = [0.0; 4];
            let d = &table[(r as usize % 64) * seq..][..seq];
            let mut j_cost = 0.0;
            for j in 0..horizon {
                for i in 0..inputs {
                    u[i] += d[j * inputs + i];
                }
                for _ in 0..steps {
                    rk4_step_fixed(model, &mut x, &u[..inputs], h);
                }
                j_cost += x[0].abs();
            }
            checksum += j_cost;
        }
        done += 1000;
        let el = start.elapsed().as_secs_f64();
        if el >= seconds {
            std::hint::black_box(u);
            return (done as f64 / el, checksum);
        }
    }
}

/// The plain loop on the concrete type the spec names.
fn plain(spec: &PlantSpec, mpc: &crate::mpc::MpcSpec, x0: &[f64], ts: f64, s: f64) -> f64 {
    let table = increments(mpc);
    let (h, m) = (mpc.blocks[0].horizon, mpc.blocks.len());
    let sub = mpc.model_substep;
    let (rate, checksum) = match spec.builtin() {
        Some(Builtin::BeamReduced(b)) => plain_loop::<_, 4>(&b, x0, ts, sub, h, m, &table, s),
        Some(Builtin::Beam(b)) => plain_loop::<_, 4>(&b, x0, ts, sub, h, m, &table, s),
        Some(Builtin::Arm(a)) => plain_loop::<_, 4>(&a, x0, ts, sub, h, m, &table, s),
        // A custom model has no concrete type here: its loop goes through the box.
        None => {
            let model: &dyn Model = &*mpc.model;
            // The configuration check caps the state at 2·MAX_AXES = 8.
            match model.state_dim() {
                1 => plain_loop::<_, 1>(model, x0, ts, sub, h, m, &table, s),
                2 => plain_loop::<_, 2>(model, x0, ts, sub, h, m, &table, s),
                3 => plain_loop::<_, 3>(model, x0, ts, sub, h, m, &table, s),
                4 => plain_loop::<_, 4>(model, x0, ts, sub, h, m, &table, s),
                5 => plain_loop::<_, 5>(model, x0, ts, sub, h, m, &table, s),
                6 => plain_loop::<_, 6>(model, x0, ts, sub, h, m, &table, s),
                7 => plain_loop::<_, 7>(model, x0, ts, sub, h, m, &table, s),
                _ => plain_loop::<_, 8>(model, x0, ts, sub, h, m, &table, s),
            }
        }
    };
    std::hint::black_box(checksum);
    rate
}

struct EaFigures {
    /// All islands'.
    rollouts_per_s: f64,
    generations_per_s: f64,
    intervals: u64,
}

/// Plans interval after interval with K generations (on every island) for `seconds`.
fn ea_loop(
    cfg: &Config,
    mpc: &crate::mpc::MpcSpec,
    k: u32,
    seed: u64,
    seconds: f64,
) -> Result<EaFigures, PerfError> {
    let (mut planner, mut snap, mut out) = planner_at_start(cfg, mpc, seed)?;
    let limits = Limits::generations(k);
    let (mut rollouts, mut generations, mut intervals) = (0u64, 0u64, 0u64);
    // One interval first: the population's first evaluation is not steady state.
    planner.plan(&snap, &limits, &mut out);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        snap.k += u64::from(mpc.interval);
        snap.t = snap.k as f64 * cfg.timing.sample_period();
        let st = planner.plan(&snap, &limits, &mut out);
        rollouts += u64::from(st.rollouts);
        generations += u64::from(st.generations);
        intervals += 1;
    }
    let el = start.elapsed().as_secs_f64();
    Ok(EaFigures {
        rollouts_per_s: rollouts as f64 / el,
        generations_per_s: generations as f64 / el,
        intervals,
    })
}

/// `Problem::rollout` (or, `batched`, `Problem::rollout_batch` of [`LANES`] at a
/// time) over fixed chromosomes, repeated: the MPC's rollout outside the EA (its cost
/// function, thresholds and dispatch included). Rollouts per second.
fn problem_loop(
    cfg: &Config,
    mpc: &crate::mpc::MpcSpec,
    seconds: f64,
    batched: bool,
) -> Result<f64, PerfError> {
    let (mut planner, snap, mut out) = planner_at_start(cfg, mpc, 1)?;
    planner.plan(&snap, &Limits::generations(1), &mut out);
    let start_state = planner.last_start().clone();
    // 64 chromosomes uniform over 0..=L, cycled: the plain loop's kind of input.
    let g = planner.problem_mut().genes();
    let mut rng = Lcg::new();
    let genes: Vec<i32> = (0..64 * g)
        .map(|i| {
            let b = mpc.blocks[(i % g) / mpc.blocks[0].horizon.max(1)];
            rng.below(u64::from(b.levels) + 1) as i32
        })
        .collect();
    let p = planner.problem_mut();
    let per_call = if batched { LANES } else { 1 };
    let mut evs = [Evaluation {
        cost: 0.0,
        mean_abs_error: 0.0,
    }; LANES];
    let mut done = 0u64;
    let mut acc = 0.0;
    let start = Instant::now();
    loop {
        for r in 0..1000 / per_call {
            let c = &genes[((r * per_call) % 64) * g..][..per_call * g];
            if batched {
                p.rollout_batch(c, LANES, &start_state, &mut evs);
                acc += evs[0].cost;
            } else {
                acc += p.rollout(c, &start_state, None).cost;
            }
        }
        done += (1000 / per_call * per_call) as u64;
        let el = start.elapsed().as_secs_f64();
        if el >= seconds {
            std::hint::black_box(acc);
            return Ok(done as f64 / el);
        }
    }
}

/// Runs the C reference with enough rollouts for about `seconds`; its rollouts per second.
fn reference(path: &Path, seconds: f64) -> Result<f64, PerfError> {
    let run = |n: u64| -> Result<f64, PerfError> {
        let out = std::process::Command::new(path)
            .arg(n.to_string())
            .output()
            .map_err(|e| PerfError::Reference {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let text = String::from_utf8_lossy(&out.stdout);
        text.split_whitespace()
            .find_map(|w| w.strip_prefix("rollouts_per_s="))
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| PerfError::Reference {
                path: path.to_path_buf(),
                message: format!("no rollouts_per_s= in its output: {}", text.trim()),
            })
    };
    let probe = run(20_000)?;
    run(((probe * seconds) as u64).max(20_000))
}

/// The batched figures (raw rollouts per second, and inside the EA's generations)
/// wherever the model has lanes, whatever `[mpc] batch` says.
fn batched_figures(
    cfg: &Config,
    scalar: &crate::mpc::MpcSpec,
    k: u32,
    s: f64,
) -> Result<(Option<f64>, Option<EaFigures>), PerfError> {
    let mut batched = scalar.clone();
    batched.batch = true;
    let batchable = Planner::new(&batched, cfg.timing.sample_period(), 1)?
        .problem_mut()
        .batchable();
    if !batchable {
        return Ok((None, None));
    }
    let b = problem_loop(cfg, &batched, s, true)?;
    Ok((Some(b), Some(ea_loop(cfg, &batched, k, 1, s)?)))
}

/// Whether the problem's gradient is exact or differenced (the gradient and memetic
/// optimizers, and PANOC in the peer benchmark, pay for it accordingly).
fn gradient_kind(mpc: &crate::mpc::MpcSpec, ts: f64) -> Result<&'static str, PerfError> {
    Ok(if mpc.problem(ts)?.has_exact_gradient() {
        "exact"
    } else {
        "differences"
    })
}

/// Runs the benchmark on `cfg`; the report as JSON (also printed as text by the caller).
pub fn optimizer(cfg: &Config, opts: &BenchOptions) -> Result<Value, PerfError> {
    let ControllerSpec::Mpc(mpc) = &cfg.controller else {
        return Err(PerfError::NotMpc(cfg.path.clone()));
    };
    let model_spec = cfg.model.clone().unwrap_or_else(|| cfg.plant.clone());
    let k = opts.generations.unwrap_or(mpc.generations);
    let s = opts.seconds;
    // The C loop is the reduced beam's; beside another model its figure means nothing.
    let reference_path = opts
        .reference
        .as_deref()
        .filter(|_| matches!(model_spec.builtin(), Some(Builtin::BeamReduced(_))));
    let c_before = reference_path.map(|p| reference(p, s)).transpose()?;
    let x0: Vec<f64> = cfg.plant.initial.clone();
    // Both paths whatever the file says; the `ea_*` figures are the one the file runs.
    let runs_batched = mpc.batch;
    let mut scalar = (**mpc).clone();
    scalar.batch = false;
    let mpc = &scalar.clone();
    let plain_rps = plain(&model_spec, mpc, &x0, cfg.timing.sample_period(), s);
    let problem_rps = problem_loop(cfg, &scalar, s, false)?;
    let threads = opts.threads.max(1);
    // More threads are the island model, as `[mpc] threads` runs it.
    scalar.threads = threads;
    let f = ea_loop(cfg, &scalar, k, 1, s)?;
    let (ea_rps, gps, intervals) = (f.rollouts_per_s, f.generations_per_s, f.intervals);
    let (batch_rps, ea_batched) = batched_figures(cfg, &scalar, k, s)?;
    // The C loop before and after, averaged: the machine's speed drifts.
    let c_after = reference_path.map(|p| reference(p, s)).transpose()?;
    let c = c_before.zip(c_after).map(|(a, b)| 0.5 * (a + b));
    let scalar_per_core = ea_rps / threads as f64;
    let (ea_rps, gps, intervals) = match (&ea_batched, runs_batched) {
        (Some(b), true) => (b.rollouts_per_s, b.generations_per_s, b.intervals),
        _ => (ea_rps, gps, intervals),
    };
    let per_core = ea_rps / threads as f64;
    // The share of an interval not spent in rollouts: selection, crossover, mutation,
    // repair, sorting (per rollout: 1/ea − 1/problem, over 1/ea).
    let bookkeeping = (1.0 - scalar_per_core / problem_rps).max(0.0);
    let ea_b = ea_batched
        .as_ref()
        .map(|f| f.rollouts_per_s / threads as f64);
    let bookkeeping_b = ea_b.zip(batch_rps).map(|(e, b)| (1.0 - e / b).max(0.0));
    let steps = mpc.blocks[0].horizon
        * evompc_model::integrate::substeps(cfg.timing.sample_period(), mpc.model_substep);
    Ok(json!({
        "config": cfg.path.display().to_string(),
        "model": model_spec.build().name(),
        "horizon": mpc.blocks[0].horizon,
        "inputs": mpc.blocks.len(),
        "rk4_steps_per_rollout": steps,
        "generations_per_interval": k,
        "threads": threads,
        "seconds_per_figure": s,
        "plain_rollouts_per_s": plain_rps,
        "problem_rollouts_per_s": problem_rps,
        // The evaluation the file's `[mpc] batch` (default: batched where possible) runs.
        "path": if runs_batched && ea_batched.is_some() { "batched" } else { "scalar" },
        "ea_rollouts_per_s": ea_rps,
        "ea_scalar_rollouts_per_s_per_thread": scalar_per_core,
        "ea_scalar_generations_per_s": f.generations_per_s,
        "ea_scalar_over_c": c.map(|c| scalar_per_core / c),
        "gradient": gradient_kind(mpc, cfg.timing.sample_period())?,
        "ea_rollouts_per_s_per_thread": per_core,
        "ratio": scalar_per_core / plain_rps,
        "generations_per_s": gps,
        "intervals": intervals,
        "ms_per_interval": 1e3 * s / intervals.max(1) as f64,
        "bookkeeping_fraction": bookkeeping,
        "c_rollouts_per_s": c,
        "ea_over_c": c.map(|c| per_core / c),
        "batch_rollouts_per_s": batch_rps,
        "ea_batched_rollouts_per_s_per_thread": ea_b,
        "ea_batched_generations_per_s": ea_batched.as_ref().map(|f| f.generations_per_s),
        "ea_batched_over_plain": ea_b.map(|e| e / plain_rps),
        "ea_batched_over_c": ea_b.zip(c).map(|(e, c)| e / c),
        "batched_bookkeeping_fraction": bookkeeping_b,
        "plain_over_c": c.map(|c| plain_rps / c),
    }))
}

/// The report as lines for a person.
pub fn text(v: &Value) -> String {
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let mut s = format!(
        "{} ({}, N_u = {}, {} RK4 steps per rollout), K = {}, {} thread(s):\n",
        v["config"].as_str().unwrap_or(""),
        v["model"].as_str().unwrap_or(""),
        v["horizon"],
        v["rk4_steps_per_rollout"],
        v["generations_per_interval"],
        v["threads"]
    );
    s += &format!(
        "  plain loop (concrete model)   {:>12.0} rollouts/s  {:.2} µs each\n",
        f("plain_rollouts_per_s"),
        1e6 / f("plain_rollouts_per_s")
    );
    s += &format!(
        "  Problem::rollout alone        {:>12.0} rollouts/s  {:.2} µs each\n",
        f("problem_rollouts_per_s"),
        1e6 / f("problem_rollouts_per_s")
    );
    s += &format!(
        "  EA inside generations, scalar {:>12.0} rollouts/s per thread  {:.2} µs each  ({:.0} generations/s in all)\n",
        f("ea_scalar_rollouts_per_s_per_thread"),
        1e6 / f("ea_scalar_rollouts_per_s_per_thread"),
        f("ea_scalar_generations_per_s")
    );
    s += &format!(
        "  EA / plain loop               {:.2}×;  bookkeeping {:.0} % of an interval\n",
        f("ratio"),
        100.0 * f("bookkeeping_fraction")
    );
    if let Some(b) = v["batch_rollouts_per_s"].as_f64() {
        s += &format!(
            "  batched, {} lanes: rollout_batch {:>9.0} rollouts/s; EA {:.0} rollouts/s per thread ({:.2} µs), {:.2}× the plain loop; bookkeeping {:.0} %\n",
            LANES,
            b,
            f("ea_batched_rollouts_per_s_per_thread"),
            1e6 / f("ea_batched_rollouts_per_s_per_thread"),
            f("ea_batched_over_plain"),
            100.0 * f("batched_bookkeeping_fraction")
        );
    }
    s += &format!(
        "  the file runs the {} path: EA {:.0} rollouts/s per thread\n",
        v["path"].as_str().unwrap_or("?"),
        f("ea_rollouts_per_s_per_thread")
    );
    if let Some(c) = v["c_rollouts_per_s"].as_f64() {
        s += &format!(
            "  C reference (mean of before and after) {:.0} rollouts/s: EA scalar {:.2}×, plain {:.2}×\n",
            c,
            f("ea_scalar_over_c"),
            f("plain_over_c")
        );
        if let Some(e) = v["ea_batched_over_c"].as_f64() {
            s += &format!("  batched EA / C reference {e:.2}×\n");
        }
    }
    s
}
