//! The ranges that keep a structurally valid [`Config`] meaningful and finite: periods,
//! RK4 sub-steps against the model's fastest pole, horizons against H, the search's
//! margin against T_c, sizes against [`MEMORY_BUDGET`] and the simulator's work against
//! [`WORK_BUDGET`], magnitudes that cannot overflow.
//!
//! Invariant: a [`Config`] that passes [`check`] can be simulated and run without a
//! panic, a hang or an allocation beyond the budget; docs/configuration.md lists the same
//! ranges, key by key.

use evompc_model::linear::{fastest_pole, input_jacobian, RK4_STABLE_STEP};

use super::source::{ConfigError, Source};
use super::{Config, ControllerSpec, PlantSpec};
use crate::mpc::planner::MAX_COMMIT;
use crate::mpc::{HorizonKind, MpcSpec};
use crate::servo::LawSpec;
use crate::task::TaskSpec;

/// Shortest servo period (s): below it Linux cannot wake a thread on time.
pub const MIN_SERVO_PERIOD: f64 = 1e-4;
/// Longest servo period (s).
pub const MAX_SERVO_PERIOD: f64 = 1.0;
/// Longest sample period T_s (s).
pub const MAX_SAMPLE_PERIOD: f64 = 10.0;
/// Most RK4 sub-steps per period (plant: per T_servo; model: per T_s).
pub const MAX_SUBSTEPS: f64 = 1000.0;
/// Largest magnitude of a physical number (parameters, states, references, bounds,
/// gains, weights): squares and sums of such numbers stay far from overflow. The
/// optimizers' tables share it, and the population's and the levels' limits.
pub use crate::mpc::registry::{MAX_LEVELS, MAX_MAGNITUDE};
/// Largest initial angle of a built-in plant (rad): a turn either way.
pub const MAX_ANGLE: f64 = std::f64::consts::TAU;
/// Largest initial rate of a built-in plant (rad/s).
pub const MAX_RATE: f64 = 100.0;
/// Bytes the optimizer's population and rollout buffers may take (they are mlocked).
pub const MEMORY_BUDGET: f64 = 256.0 * 1024.0 * 1024.0;
/// RK4 steps of the prediction model per simulated second on the virtual clock (K
/// generations of N rollouts per T_c): about 5 s of CPU per simulated second in a release
/// build, 600 times what the shipped configs need.
pub const WORK_BUDGET: f64 = 1e8;
/// Longest simulated run (s).
pub const MAX_SIM_DURATION: f64 = 3600.0;
/// Longest daemon run given as a number (s); without one it runs until a signal.
pub const MAX_RUN_DURATION: f64 = 1e9;
/// Shortest and longest summary interval (s).
pub const SUMMARY_INTERVAL: (f64, f64) = (1.0, 86_400.0);
/// Largest N_u.
pub const MAX_HORIZON: usize = 10_000;

/// Checks every range of `cfg`; errors point at the key in `src`.
pub(super) fn check(cfg: &Config, src: &Source<'_>) -> Result<(), ConfigError> {
    let t_servo = cfg.timing.servo_period;
    let ts = cfg.timing.sample_period();
    check_plant(&cfg.plant, src, "plant", t_servo, "T_servo")?;
    if let Some(model) = &cfg.model {
        check_plant(model, src, "model", ts, "T_s")?;
    }
    check_servo(cfg, src)?;
    match &cfg.controller {
        ControllerSpec::Free => {}
        ControllerSpec::Excitation(e) => {
            for (i, (o, a)) in e.offset.iter().zip(&e.amplitude).enumerate() {
                let extreme = o.abs() + a;
                if !within(extreme, MAX_MAGNITUDE) {
                    return Err(src.key(
                        &format!("controller.amplitude[{i}]"),
                        format!(
                            "the signal reaches {extreme}; it must stay within ±{MAX_MAGNITUDE:e}"
                        ),
                    ));
                }
            }
        }
        ControllerSpec::Pd { reference } => {
            let plant = cfg.plant.build();
            let loops = match &cfg.servo.law {
                crate::servo::LawSpec::Pd(l) => l.clone(),
                crate::servo::LawSpec::Direct => Vec::new(),
            };
            for (i, r) in reference.iter().enumerate() {
                let channel = loops.get(i).map(|l| l.channel).unwrap_or(0);
                let (limit, unit) = state_limit(plant.as_ref(), channel);
                if !within(*r, limit) {
                    return Err(src.key(
                        &format!("controller.reference[{i}]"),
                        format!("must be within ±{limit}{unit}, got {r}"),
                    ));
                }
            }
        }
        ControllerSpec::Mpc(m) => check_mpc(m, cfg, src)?,
    }
    check_task(cfg, src)?;
    // The durations', the daemon's and the simulated driver's own ranges are
    // `ranges::RANGES`'; what is left here relates them to the periods.
    check_sim_driver(cfg, src)
}

/// The largest magnitude state `i` of `model` may start at or be regulated to, by its
/// unit: an angle within a turn either way, an angular rate within 100 rad/s, anything
/// else within [`MAX_MAGNITUDE`]; with the unit as a message prints it (" rad").
fn state_limit(model: &dyn evompc_model::Model, i: usize) -> (f64, String) {
    match model.state_units().get(i).copied() {
        Some("rad") => (MAX_ANGLE, " rad".into()),
        Some("rad/s") => (MAX_RATE, " rad/s".into()),
        Some(u) if !u.is_empty() => (MAX_MAGNITUDE, format!(" {u}")),
        _ => (MAX_MAGNITUDE, String::new()),
    }
}

/// |v| ≤ limit, false for NaN.
fn within(v: f64, limit: f64) -> bool {
    v.abs() <= limit
}

fn magnitudes(src: &Source<'_>, key: &str, values: &[f64]) -> Result<(), ConfigError> {
    for (i, v) in values.iter().enumerate() {
        magnitude(src, &format!("{key}[{i}]"), *v)?;
    }
    Ok(())
}

fn magnitude(src: &Source<'_>, key: &str, v: f64) -> Result<(), ConfigError> {
    if within(v, MAX_MAGNITUDE) {
        Ok(())
    } else {
        Err(src.key(
            key,
            format!("must be finite with |value| <= {MAX_MAGNITUDE:e}, got {v}"),
        ))
    }
}

/// The sub-step that `advance` really takes over `period`.
fn effective_step(period: f64, substep: f64) -> f64 {
    period / (period / substep).ceil().max(1.0)
}

/// Sub-steps, parameters and the initial state of `[plant]` or `[model]`.
fn check_plant(
    p: &PlantSpec,
    src: &Source<'_>,
    table: &str,
    period: f64,
    period_name: &str,
) -> Result<(), ConfigError> {
    let model = p.build();
    let names = model.state_names();
    for (i, v) in p.initial.iter().enumerate() {
        let key = format!("{table}.initial.{}", names[i]);
        let (limit, unit) = state_limit(model.as_ref(), i);
        if !within(*v, limit) {
            return Err(src.key(
                &key,
                format!("must be within ±{limit}{unit} (a state the rig can be in), got {v}"),
            ));
        }
    }
    let key = format!("{table}.substep");
    if period / p.substep > MAX_SUBSTEPS {
        return Err(src.key(
            &key,
            format!(
                "{} s would take more than {MAX_SUBSTEPS} RK4 sub-steps per {period_name} = {period} s; use at least {} s",
                p.substep,
                period / MAX_SUBSTEPS
            ),
        ));
    }
    let h = effective_step(period, p.substep);
    let zero = vec![0.0; model.state_dim()];
    let u0 = vec![0.0; model.input_dim()];
    // Name the point by its values: a √h outflow's pole at h = 0 is the one at rest,
    // whether or not the file starts there.
    let point = |x: &[f64]| -> String {
        let values: Vec<String> = names
            .iter()
            .zip(x)
            .map(|(n, v)| format!("{n} = {v}"))
            .collect();
        values.join(", ")
    };
    let at_rest = format!("rest ({})", point(&zero));
    let at_initial = if p.initial == zero {
        format!("rest, the initial state ({})", point(&zero))
    } else {
        format!("the initial state ({})", point(&p.initial))
    };
    for (x, at) in [(&p.initial, at_initial), (&zero, at_rest)] {
        let Some(pole) = fastest_pole(model.as_ref(), x, &u0) else {
            return Err(src.key(
                &format!("{table}.initial"),
                format!("{}'s dynamics are not finite at {at}", model.name()),
            ));
        };
        if pole * h > RK4_STABLE_STEP {
            return Err(src.key(
                &key,
                format!(
                    "RK4 steps of {h} s (the longest that divides {period_name} = {period} s) diverge: \
                     {}'s fastest pole at {at} is {} 1/s, so the sub-step must be at most {} s",
                    model.name(),
                    crate::readable::sig(pole, 4),
                    crate::readable::sig(RK4_STABLE_STEP / pole, 4)
                ),
            ));
        }
    }
    Ok(())
}

fn check_servo(cfg: &Config, src: &Source<'_>) -> Result<(), ConfigError> {
    let s = &cfg.servo;
    if let LawSpec::Pd(loops) = &s.law {
        for (i, l) in loops.iter().enumerate() {
            for (name, v) in [("kp", l.kp), ("kd", l.kd)] {
                let key = format!("servo.pd[{i}].{name}");
                if v < 0.0 {
                    return Err(src.key(
                        &key,
                        format!("must be >= 0, got {v} (the law is τ = kp (r − y) + kd (ṙ − ẏ); an actuator mounted the other way is a driver sign = -1)"),
                    ));
                }
                magnitude(src, &key, v)?;
            }
        }
    }
    if let LawSpec::Pd(loops) = &s.law {
        check_pd_stability(cfg, loops, src)?;
    }
    if s.filter.a.abs() >= 1.0 {
        return Err(src.key(
            "servo.velocity.a",
            format!("the filter pole must satisfy |a| < 1, got {}", s.filter.a),
        ));
    }
    magnitude(
        src,
        "servo.velocity.b",
        s.filter.b * cfg.timing.servo_period,
    )?;
    let given: Vec<f64> = s.rate_limit.iter().map(|l| l.unwrap_or(0.0)).collect();
    magnitudes(src, "servo.limits.rate", &given)?;
    Ok(())
}

/// A PD loop sampled at T_servo with a zero-order hold diverges when its gains are too
/// high for the actuator's authority b = ∂q̈/∂u: on q̈ = b u the loop's transition matrix
/// has an eigenvalue outside the unit circle. A torque limit bounds the loop instead.
fn check_pd_stability(
    cfg: &Config,
    loops: &[crate::servo::PdSpec],
    src: &Source<'_>,
) -> Result<(), ConfigError> {
    let model = cfg.plant.build();
    let u0 = vec![0.0; model.input_dim()];
    let Some(b) = input_jacobian(model.as_ref(), &cfg.plant.initial, &u0) else {
        return Ok(());
    };
    let t = cfg.timing.servo_period;
    for (i, l) in loops.iter().enumerate() {
        let bounded = cfg.servo.u_min.get(i).is_some_and(|v| v.is_finite())
            && cfg.servo.u_max.get(i).is_some_and(|v| v.is_finite());
        if bounded {
            continue;
        }
        let Ok(layout) = evompc_model::Layout::of(model.as_ref()) else {
            return Ok(());
        };
        let q = layout.state(l.channel);
        let (gain, order) = match layout.rate(l.channel) {
            Some(r) => (b[(r, i)], "s²"),
            None => (b[(q, i)], "s"),
        };
        let radius = match layout.rate(l.channel) {
            Some(_) => {
                let (p, d) = (l.kp * gain * t * t / 2.0, l.kd * gain * t);
                // [[1 − p, T(1 − d/2)], [−2p/T, 1 − d]]: trace and determinant of the loop.
                let trace = 2.0 - p - d;
                let det = (1.0 - p) * (1.0 - d) + p * (2.0 - d);
                let disc = trace * trace - 4.0 * det;
                if disc >= 0.0 {
                    (trace.abs() + disc.sqrt()) / 2.0
                } else {
                    det.sqrt()
                }
            }
            // A first-order channel ẏ = b u under a P law: y(k+1) = (1 − kp b T) y(k).
            None => (1.0 - l.kp * gain * t).abs(),
        };
        if radius.is_nan() || radius > 1.0 + 1e-9 {
            // In the plant's own units: rad/(N·m·s²) for the beam, m/(N·s²) for a cart.
            let unit = |units: &[&'static str], k: usize| units.get(k).copied().unwrap_or("1");
            let authority = format!(
                "{}/({}·{order})",
                unit(model.state_units(), q),
                unit(model.input_units(), i)
            );
            return Err(src.key(
                &format!("servo.pd[{i}].kp"),
                format!(
                    "kp = {}, kd = {} at T_servo = {t} s diverge on {} (authority {gain:.3} {authority} \
                     of {} on its {}): lower the gains, shorten servo_period, or limit the input \
                     both ways in [servo.limits]",
                    l.kp,
                    l.kd,
                    model.name(),
                    model.input_names()[i],
                    model.state_names()[q]
                ),
            ));
        }
    }
    Ok(())
}

fn check_task(cfg: &Config, src: &Source<'_>) -> Result<(), ConfigError> {
    match cfg.task {
        TaskSpec::Rectangle => {
            let model = cfg.plant.build();
            if !model.output_names().starts_with(&["x", "y"]) {
                return Err(src.key(
                    "task.kind",
                    format!(
                        "\"rectangle\" tracks a tip position, and {} has no outputs x, y (the arm has); use \"regulate\"",
                        model.name()
                    ),
                ));
            }
            Ok(())
        }
        TaskSpec::Regulate { target, .. } => magnitude(src, "task.target", target),
    }
}

fn check_mpc(m: &MpcSpec, cfg: &Config, src: &Source<'_>) -> Result<(), ConfigError> {
    let ts = cfg.timing.sample_period();
    let h = m.interval as usize;
    let tc = ts * h as f64;
    if h > MAX_COMMIT {
        return Err(src.key(
            "mpc.interval",
            format!("H must be at most {MAX_COMMIT}, got {h}"),
        ));
    }
    let model = m.model.as_ref();
    if model.state_dim() > 2 * evompc_drivers::MAX_AXES {
        return Err(src.key(
            "model.kind",
            format!(
                "the prediction model has {} states; at most {} are supported",
                model.state_dim(),
                2 * evompc_drivers::MAX_AXES
            ),
        ));
    }
    if m.generations == 0 {
        return Err(src.key(
            "mpc.generations",
            "K must be at least 1: with none the plan is the previous one, shifted, forever",
        ));
    }
    if m.rollout_budget == Some(0) {
        return Err(src.key(
            "mpc.rollout_budget",
            "must be at least 1: a search needs one rollout to hold a best sequence",
        ));
    }
    if m.deadline_margin > 0.5 * tc {
        return Err(src.key(
            "mpc.deadline_margin",
            format!(
                "must be at most half of T_c = {tc} s, got {} s: the search needs the rest",
                m.deadline_margin
            ),
        ));
    }
    let nu = m.blocks[0].horizon;
    if nu > MAX_HORIZON {
        return Err(src.key(
            "mpc.input[0].horizon",
            format!("N_u must be at most {MAX_HORIZON}, got {nu}"),
        ));
    }
    if m.horizon == HorizonKind::Extend && nu < h {
        return Err(src.key(
            "mpc.input[0].horizon",
            format!(
                "N_u = {nu} is shorter than H = {h}: with horizon = \"extend\" a plan must cover the next interval, or the servo runs out of it every T_c"
            ),
        ));
    }
    check_mpc_numbers(m, src)?;
    check_mpc_search(m, ts, src)
}

/// Every number of the blocks and the cost terms within [`MAX_MAGNITUDE`], and L within
/// [`MAX_LEVELS`].
fn check_mpc_numbers(m: &MpcSpec, src: &Source<'_>) -> Result<(), ConfigError> {
    for (i, b) in m.blocks.iter().enumerate() {
        magnitudes(src, &format!("mpc.input[{i}].du"), &[b.du_min, b.du_max])?;
        if let Some((lo, hi)) = b.u_bounds {
            magnitudes(src, &format!("mpc.input[{i}].u"), &[lo, hi])?;
        }
        if b.levels > MAX_LEVELS {
            return Err(src.key(
                &format!("mpc.input[{i}].levels"),
                format!("L must be at most {MAX_LEVELS}, got {}", b.levels),
            ));
        }
    }
    for (i, t) in m.cost.track.iter().enumerate() {
        if let crate::mpc::problem::Reference::Constant(r) = t.reference {
            magnitude(src, &format!("mpc.track[{i}].reference"), r)?;
        }
        magnitude(src, &format!("mpc.track[{i}].weight"), t.weight)?;
    }
    for (i, t) in m.cost.increments.iter().enumerate() {
        magnitude(src, &format!("mpc.increment[{i}].weight"), t.weight)?;
    }
    for (i, p) in m.cost.penalties.iter().enumerate() {
        magnitude(src, &format!("mpc.penalty[{i}].bound"), p.bound)?;
        magnitude(src, &format!("mpc.penalty[{i}].weight"), p.weight)?;
    }
    Ok(())
}

/// The optimizer's settings against the blocks, and the search's memory and work
/// against their budgets.
fn check_mpc_search(m: &MpcSpec, ts: f64, src: &Source<'_>) -> Result<(), ConfigError> {
    let tc = ts * m.interval as f64;
    let settings = &m.optimizer.settings;
    settings
        .check_blocks(&m.blocks)
        .map_err(|(key, msg)| src.key(&key, msg))?;
    let (candidates, rollout) = (candidates(m), rollout_len(m));
    let (bytes, key) = settings.memory(genes(m));
    // Every island has all of it.
    let bytes = bytes * m.threads as f64;
    if bytes > MEMORY_BUDGET {
        return Err(src.key(
            key,
            format!(
                "the search would need about {:.0} MiB (population × N_u × inputs genes), over the budget of {:.0} MiB",
                bytes / 1048576.0,
                MEMORY_BUDGET / 1048576.0
            ),
        ));
    }
    let substeps = (ts / m.model_substep).ceil();
    let work = sim_work(m, ts);
    if work > WORK_BUDGET {
        return Err(src.key(
            "mpc.generations",
            format!(
                "K = {} generations of {candidates} rollouts of {rollout} samples × {substeps} RK4 steps per T_c = {tc} s is {work:.2e} steps per simulated second, over the budget of {WORK_BUDGET:.0e}: lower K, N, N_u or raise model.substep",
                m.generations
            ),
        ));
    }
    Ok(())
}

fn check_sim_driver(cfg: &Config, src: &Source<'_>) -> Result<(), ConfigError> {
    let r = &cfg.driver.sim.realism;
    let t = cfg.timing.servo_period;
    if r.latency > 0.5 * t {
        return Err(src.key(
            "driver.sim.latency",
            format!(
                "must be at most half of T_servo = {t} s, got {} s: each read waits this long",
                r.latency
            ),
        ));
    }
    Ok(())
}

/// Rollouts per cycle of the optimizer (a generation, a step).
fn candidates(m: &MpcSpec) -> f64 {
    m.optimizer.settings.rollouts_per_cycle(genes(m))
}

/// Decision variables: N_u samples of every input.
fn genes(m: &MpcSpec) -> f64 {
    m.blocks[0].horizon as f64 * m.blocks.len() as f64
}

/// Samples one rollout predicts.
fn rollout_len(m: &MpcSpec) -> f64 {
    (m.blocks[0].horizon + m.interval as usize) as f64
}

/// RK4 steps of the prediction model per simulated second on the virtual clock.
fn sim_work(m: &MpcSpec, ts: f64) -> f64 {
    // A rollout budget caps an interval's rollouts whatever K allows.
    // Every island runs K generations; a budget is shared among them.
    let rollouts = (f64::from(m.generations) * candidates(m) * m.threads as f64)
        .min(m.rollout_budget.map_or(f64::INFINITY, f64::from));
    rollouts * rollout_len(m) * (ts / m.model_substep).ceil() / (ts * f64::from(m.interval))
}
