//! Validation of `[mpc]` into [`MpcSpec`]: names resolved against the prediction model,
//! the three chapter variants (MBPC, reference shaper, direct torques) checked for the
//! pieces they need.

use evompc_model::Model;
use toml::Spanned;

use super::raw::{
    DerivativesKind, HorizonKind, NormKind, OptimizerKind, RandomRegionKind, RawConfig, RawMpc,
    RawReference, RealignSource, SetpointKind,
};
use super::source::{ConfigError, Source};
use crate::mpc::ea::{EaSettings, RandomRegion};
use crate::mpc::grad::{Derivatives, GradSettings};
use crate::mpc::islands::MAX_THREADS;
use crate::mpc::memetic::{MemeticSettings, MAX_REFINED};
use crate::mpc::problem::{
    Cost, IncrementTerm, InnerPrediction, InputBlock, Norm, Output, PenaltyTerm, Reference,
    TrackTerm,
};
use crate::mpc::sampling::{SamplingKind, SamplingSettings};
use crate::mpc::{MpcSpec, OptimizerSpec};
use crate::servo::{LawSpec, ServoSpec, VelocitySource};

fn norm(n: NormKind) -> Norm {
    match n {
        NormKind::Abs => Norm::Abs,
        NormKind::Square => Norm::Square,
    }
}
/// What every part of `[mpc]` is validated against.
struct Ctx<'a> {
    src: &'a Source<'a>,
    mpc: &'a RawMpc,
    span: &'a Spanned<RawMpc>,
    model: &'a dyn Model,
}

pub(super) fn mpc_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: Option<(Box<dyn Model>, f64)>,
    plant: &dyn Model,
    servo: &ServoSpec,
    ts: f64,
    kind_span: &Spanned<super::ControllerKind>,
) -> Result<MpcSpec, ConfigError> {
    let Some(mpc_s) = &raw.mpc else {
        return Err(src.at(kind_span, "controller.kind", "\"mpc\" needs an [mpc] table"));
    };
    let mpc: &RawMpc = mpc_s.get_ref();
    let Some((m, model_substep)) = model else {
        return Err(src.at(
            kind_span,
            "controller.kind",
            "\"mpc\" needs a [model] table (the prediction model)",
        ));
    };
    let dof = m.dof();
    if dof != plant.dof() {
        return Err(src.at(
            mpc_s,
            "model.kind",
            format!(
                "the prediction model has {dof} coordinates, the plant {}: realignment needs the same",
                plant.dof()
            ),
        ));
    }
    let interval = match &mpc.interval {
        None => 1,
        Some(h) if *h.get_ref() >= 1 => *h.get_ref(),
        Some(h) => return Err(src.at(h, "mpc.interval", "H must be >= 1")),
    };
    let generations = mpc.generations.as_ref().map(|k| *k.get_ref()).unwrap_or(8);
    let c = Ctx {
        src,
        mpc,
        span: mpc_s,
        model: m.as_ref(),
    };
    let blocks = blocks(&c, interval)?;
    let cost = cost(&c, blocks.len(), blocks[0].horizon)?;
    let inner = inner(&c, servo, ts)?;
    let realign = realign(&c, servo)?;
    let optimizer = optimizer(&c)?;
    let threads = match &mpc.threads {
        None => 1,
        Some(t) => {
            let n = *t.get_ref() as usize;
            if !(1..=MAX_THREADS).contains(&n) {
                return Err(src.at(t, "mpc.threads", format!("must be in 1..={MAX_THREADS}")));
            }
            if n > 1 && matches!(optimizer, OptimizerSpec::Grad(_)) {
                return Err(src.at(
                    t,
                    "mpc.threads",
                    "islands need a randomised optimizer (ea, memetic, mppi or cem): the \
                     gradient optimizer is deterministic, so every island would find the \
                     same point",
                ));
            }
            n
        }
    };

    let lanes = matches!(
        m.builtin(),
        Some(evompc_model::Builtin::Beam(_)) | Some(evompc_model::Builtin::BeamReduced(_))
    ) && blocks.len() == 1
        && cost
            .track
            .iter()
            .all(|t| matches!(t.output, Output::State(_)));
    // The fast path wherever it exists, unless the file asks for the scalar one.
    let batch = match &mpc.batch {
        None => lanes,
        Some(b) if *b.get_ref() => {
            if !lanes {
                return Err(src.at(
                    b,
                    "mpc.batch",
                    "batched rollouts exist for the built-in beam models (one input, tracked \
                     states); this prediction model has none: leave batch out",
                ));
            }
            true
        }
        _ => false,
    };

    Ok(MpcSpec {
        model: m.clone(),
        model_substep,
        optimizer,
        horizon: mpc.horizon,
        interval,
        generations,
        rollout_budget: mpc.rollout_budget,
        threads,
        batch,
        setpoint: mpc.setpoint,
        feedback: mpc.feedback,
        realign,
        blocks,
        cost,
        inner,
        deadline_margin: mpc.deadline_margin.map(|d| d.0).unwrap_or(0.002),
        // Set from `[daemon]` by the caller.
        on_exhausted: Default::default(),
        health: Default::default(),
    })
}

/// `[[mpc.input]]`: one decision block per model input.
fn blocks(c: &Ctx<'_>, interval: u32) -> Result<Vec<InputBlock>, ConfigError> {
    let (src, mpc, mpc_s, m) = (c.src, c.mpc, c.span, c.model);
    if mpc.input.len() != m.input_dim() {
        return Err(src.at(
            mpc_s,
            "mpc.input",
            format!(
                "needs one [[mpc.input]] per model input ({} for {}: {}), got {}",
                m.input_dim(),
                m.name(),
                m.input_names().join(", "),
                mpc.input.len()
            ),
        ));
    }
    let mut blocks = Vec::new();
    for (i, inp) in mpc.input.iter().enumerate() {
        let r = inp.get_ref();
        let key = format!("mpc.input[{i}]");
        if let Some(name) = r.name.as_deref().filter(|n| *n != m.input_names()[i]) {
            return Err(src.at(
                inp,
                &format!("{key}.name"),
                format!(
                    "block {i} is {}'s input \"{}\", not \"{}\" (blocks follow the model's inputs: {})",
                    m.name(),
                    m.input_names()[i],
                    super::ConfigError::quote(name),
                    m.input_names().join(", ")
                ),
            ));
        }
        let (du_min, du_max) = (r.du[0].0, r.du[1].0);
        if du_min >= du_max {
            return Err(src.at(inp, &format!("{key}.du"), "needs ΔU⁻ < ΔU⁺"));
        }
        let u_bounds = match &r.u {
            Some([lo, hi]) if lo.0 < hi.0 => Some((lo.0, hi.0)),
            Some(_) => return Err(src.at(inp, &format!("{key}.u"), "needs U⁻ < U⁺")),
            None => None,
        };
        let levels = r.levels.unwrap_or(4000);
        if levels < 2 {
            return Err(src.at(inp, &format!("{key}.levels"), "L must be >= 2"));
        }
        if r.horizon == 0 {
            return Err(src.at(inp, &format!("{key}.horizon"), "N_u must be >= 1"));
        }
        if blocks
            .first()
            .is_some_and(|b: &InputBlock| b.horizon != r.horizon as usize)
        {
            return Err(src.at(
                inp,
                &format!("{key}.horizon"),
                "every input needs the same N_u (Note 2)",
            ));
        }
        blocks.push(InputBlock {
            horizon: r.horizon as usize,
            du_min,
            du_max,
            u_bounds,
            levels,
        });
    }
    let horizon_len = blocks[0].horizon;
    if mpc.horizon == HorizonKind::Pinned && horizon_len <= interval as usize {
        return Err(src.at(
            mpc_s,
            "mpc.horizon",
            format!("\"pinned\" needs N_u > H (N_u = {horizon_len}, H = {interval})"),
        ));
    }
    Ok(blocks)
}

/// `[[mpc.track]]`: the tracked outputs and their references.
fn track(c: &Ctx<'_>) -> Result<Vec<TrackTerm>, ConfigError> {
    let (src, mpc, mpc_s, m) = (c.src, c.mpc, c.span, c.model);
    let names = m.state_names();
    let outputs = m.output_names();
    let mut track = Vec::new();
    for (i, t) in mpc.track.iter().enumerate() {
        let r = t.get_ref();
        let output = if let Some(s) = names.iter().position(|n| *n == r.output) {
            Output::State(s)
        } else if let Some(o) = outputs.iter().position(|n| *n == r.output) {
            Output::Derived(o)
        } else {
            let mut all: Vec<&str> = names.to_vec();
            all.extend(outputs);
            return Err(src.at(
                t,
                &format!("mpc.track[{i}].output"),
                format!(
                    "\"{}\" is not a state or output of {}; use one of {}",
                    r.output,
                    m.name(),
                    all.join(", ")
                ),
            ));
        };
        let reference = match &r.reference {
            None => Reference::Constant(0.0),
            Some(RawReference::Value(v)) => Reference::Constant(*v),
            Some(RawReference::Named(n)) if n == "rectangle-x" => Reference::RectangleX,
            Some(RawReference::Named(n)) if n == "rectangle-y" => Reference::RectangleY,
            Some(RawReference::Named(n)) => {
                return Err(src.at(
                    t,
                    &format!("mpc.track[{i}].reference"),
                    format!("\"{n}\": use a number, \"rectangle-x\" or \"rectangle-y\""),
                ))
            }
        };
        track.push(TrackTerm {
            output,
            reference,
            weight: r.weight.map(|w| w.0).unwrap_or(1.0),
            norm: norm(r.norm),
            wrap: matches!(output, Output::State(s) if m.is_periodic(s)),
        });
    }
    if track.is_empty() {
        return Err(src.at(mpc_s, "mpc.track", "needs at least one [[mpc.track]] term"));
    }
    Ok(track)
}

/// The cost: tracking, increment and penalty terms.
fn cost(c: &Ctx<'_>, inputs: usize, horizon_len: usize) -> Result<Cost, ConfigError> {
    let (src, mpc, mpc_s, m) = (c.src, c.mpc, c.span, c.model);
    let names = m.state_names();
    let track = track(c)?;
    let mut increments = Vec::new();
    for (i, t) in mpc.increment.iter().enumerate() {
        let r = t.get_ref();
        let key = format!("mpc.increment[{i}].input");
        let input = match &r.input {
            super::raw::RawInputRef::Index(k) if (*k as usize) < inputs => *k as usize,
            super::raw::RawInputRef::Index(k) => {
                return Err(src.at(t, &key, format!("no input {k}; {} has {inputs}", m.name())))
            }
            super::raw::RawInputRef::Name(n) => {
                m.input_names().iter().position(|x| x == n).ok_or_else(|| {
                    src.at(
                        t,
                        &key,
                        format!(
                            "\"{}\" is not an input of {}; use one of {}",
                            super::ConfigError::quote(n),
                            m.name(),
                            m.input_names().join(", ")
                        ),
                    )
                })?
            }
        };
        increments.push(IncrementTerm {
            input,
            weight: r.weight.0,
            norm: norm(r.norm),
        });
    }
    let mut penalties = Vec::new();
    for (i, p) in mpc.penalty.iter().enumerate() {
        let r = p.get_ref();
        let state = names.iter().position(|n| *n == r.state).ok_or_else(|| {
            src.at(
                p,
                &format!("mpc.penalty[{i}].state"),
                format!(
                    "\"{}\" is not a state of {}; use one of {}",
                    r.state,
                    m.name(),
                    names.join(", ")
                ),
            )
        })?;
        penalties.push(PenaltyTerm {
            state,
            bound: r.bound.0,
            weight: r.weight.map(|w| w.0).unwrap_or(1.0),
        });
    }
    let cost = Cost {
        track,
        increments,
        penalties,
        from: mpc.cost_from.unwrap_or(0) as usize,
    };
    if cost.from > horizon_len {
        return Err(src.at(mpc_s, "mpc.cost_from", "must not exceed N_u"));
    }
    Ok(cost)
}

/// `predict_inner`: the servo's PD loops inside the prediction (the reference shaper).
fn inner(c: &Ctx<'_>, servo: &ServoSpec, ts: f64) -> Result<Option<InnerPrediction>, ConfigError> {
    let (src, mpc, mpc_s, m) = (c.src, c.mpc, c.span, c.model);
    let pd_loops = match &servo.law {
        LawSpec::Pd(l) => Some(l),
        LawSpec::Direct => None,
    };
    if mpc.setpoint == SetpointKind::Acceleration && pd_loops.is_none() {
        return Err(src.at(
            mpc_s,
            "mpc.setpoint",
            "\"acceleration\" needs servo.law = \"pd\"",
        ));
    }
    let inner = if mpc.predict_inner {
        let Some(loops) = pd_loops else {
            return Err(src.at(mpc_s, "mpc.predict_inner", "needs servo.law = \"pd\""));
        };
        if loops.len() != m.input_dim() {
            return Err(src.at(
                mpc_s,
                "mpc.predict_inner",
                "needs one PD loop per model input",
            ));
        }
        Some(InnerPrediction {
            pd: loops.clone(),
            torque_limit: servo
                .torque_limit
                .iter()
                .map(|l| l.unwrap_or(f64::INFINITY))
                .collect(),
            step_limit: servo
                .rate_limit
                .iter()
                .map(|l| l.map(|r| r * ts).unwrap_or(f64::INFINITY))
                .collect(),
        })
    } else {
        None
    };
    Ok(inner)
}

/// `realign`: where each model state comes from at an interval boundary.
fn realign(c: &Ctx<'_>, servo: &ServoSpec) -> Result<Vec<RealignSource>, ConfigError> {
    let (src, mpc, m) = (c.src, c.mpc, c.model);
    let names = m.state_names();
    let dof = m.dof();
    let pd_loops = match &servo.law {
        LawSpec::Pd(l) => Some(l),
        LawSpec::Direct => None,
    };
    let mut realign: Vec<RealignSource> = (0..names.len())
        .map(|s| {
            if s < dof {
                RealignSource::Measured
            } else {
                match servo.velocity {
                    VelocitySource::Measured => RealignSource::Measured,
                    VelocitySource::Filter => RealignSource::Filter,
                }
            }
        })
        .collect();
    if let Some(map) = &mpc.realign {
        for (name, source) in map.get_ref() {
            let key = format!("mpc.realign.{name}");
            let s = names.iter().position(|n| n == name).ok_or_else(|| {
                src.at(
                    map,
                    &key,
                    format!("unknown state; {} has {}", m.name(), names.join(", ")),
                )
            })?;
            if s >= 2 * dof {
                return Err(src.at(
                    map,
                    &key,
                    "only coordinates and their rates can be realigned",
                ));
            }
            if *source == RealignSource::Filter && s < dof {
                return Err(src.at(
                    map,
                    &key,
                    "\"filter\" gives rates; positions are \"measured\" or \"reference\"",
                ));
            }
            if *source == RealignSource::Reference {
                let coord = s % dof;
                let has = pd_loops.is_some_and(|l| l.iter().any(|p| p.channel == coord));
                if !has {
                    return Err(src.at(
                        map,
                        &key,
                        "\"reference\" needs a [[servo.pd]] loop on this coordinate",
                    ));
                }
            }
            realign[s] = *source;
        }
    }
    Ok(realign)
}

/// The optimizer and its settings.
fn optimizer(c: &Ctx<'_>) -> Result<OptimizerSpec, ConfigError> {
    Ok(match c.mpc.optimizer {
        OptimizerKind::Ea => OptimizerSpec::Ea(ea_settings(c)?),
        OptimizerKind::Grad => OptimizerSpec::Grad(grad_settings(c)?),
        OptimizerKind::Memetic => {
            let mut m = MemeticSettings::new(ea_settings(c)?, grad_settings(c)?);
            if let Some(r) = &c.mpc.memetic {
                if let Some(v) = r.refine_steps {
                    m.refine_steps = v;
                }
                if let Some(v) = r.refine_share {
                    m.refine_share = v.0;
                }
                if let Some(v) = r.refine_best {
                    m.refine_best = v;
                }
            }
            if m.refine_steps == 0 {
                return Err(c.src.key(
                    "mpc.memetic.refine_steps",
                    "must be at least 1: with none the memetic optimizer is the EA",
                ));
            }
            if m.refine_best == 0 || m.refine_best > MAX_REFINED {
                return Err(c.src.key(
                    "mpc.memetic.refine_best",
                    format!("must be 1..={MAX_REFINED}: the EA candidates refined besides the gradient's heir"),
                ));
            }
            if !(m.refine_share > 0.0 && m.refine_share < 1.0) {
                return Err(c.src.key(
                    "mpc.memetic.refine_share",
                    "must be more than 0 and less than 1: the EA and the refinement both need a share",
                ));
            }
            OptimizerSpec::Memetic(m)
        }
        OptimizerKind::Mppi => OptimizerSpec::Sampling(sampling_settings(c, "mppi")?),
        OptimizerKind::Cem => OptimizerSpec::Sampling(sampling_settings(c, "cem")?),
    })
}

/// `[mpc.mppi]` or `[mpc.cem]` over the defaults; a key the other planner reads is
/// refused by name.
fn sampling_settings(c: &Ctx<'_>, table: &str) -> Result<SamplingSettings, ConfigError> {
    let mppi = table == "mppi";
    let (mut s, raw, other) = if mppi {
        (SamplingSettings::mppi(), &c.mpc.mppi, "cem")
    } else {
        (SamplingSettings::cem(), &c.mpc.cem, "mppi")
    };
    let other_raw = if mppi { &c.mpc.cem } else { &c.mpc.mppi };
    if other_raw.is_some() {
        return Err(c.src.at(
            c.span,
            &format!("mpc.{other}"),
            format!("is read only with optimizer = \"{other}\"; this file runs \"{table}\""),
        ));
    }
    if let Some(r) = raw {
        let wrong = if mppi {
            [
                ("elite", r.elite.is_some()),
                ("smoothing", r.smoothing.is_some()),
            ]
        } else {
            [("temperature", r.temperature.is_some()), ("", false)]
        };
        if let Some((k, _)) = wrong.iter().find(|(_, set)| *set) {
            return Err(c.src.key(
                &format!("mpc.{table}.{k}"),
                format!("is a setting of the other sampling planner, not of {table}"),
            ));
        }
        if let Some(v) = r.samples {
            s.samples = v as usize;
        }
        if let Some(v) = r.noise {
            s.noise = v.0;
        }
        if let Some(v) = r.min_noise {
            s.min_noise = v.0;
        }
        s.kind = match s.kind {
            SamplingKind::Mppi { temperature } => SamplingKind::Mppi {
                temperature: r.temperature.map_or(temperature, |v| v.0),
            },
            SamplingKind::Cem { elite, smoothing } => SamplingKind::Cem {
                elite: r.elite.map_or(elite, |v| v as usize),
                smoothing: r.smoothing.map_or(smoothing, |v| v.0),
            },
        };
    }
    s.check_field().map_err(|(field, msg)| {
        let key = format!("mpc.{table}.{field}");
        if c.src.has(&key) {
            c.src.key(&key, msg)
        } else {
            c.src.at(c.span, &format!("mpc.{table}"), msg)
        }
    })?;
    Ok(s)
}

/// `[mpc.ea]` over the chapter's defaults.
fn ea_settings(c: &Ctx<'_>) -> Result<EaSettings, ConfigError> {
    let (src, mpc, mpc_s) = (c.src, c.mpc, c.span);
    let mut s = EaSettings::chapter(None);
    if let Some(e) = &mpc.ea {
        let set = |dst: &mut usize, v: Option<u32>| {
            if let Some(v) = v {
                *dst = v as usize;
            }
        };
        set(&mut s.population, e.population);
        set(&mut s.mating_pool, e.mating_pool);
        set(&mut s.elite, e.elite);
        set(&mut s.heirs, e.heirs);
        if let Some(p) = e.p_mutation {
            s.p_mutation = p.0;
        }
        if let Some(p) = e.p_crossover {
            s.p_crossover = p.0;
        }
        if let Some(d) = e.mutation_range {
            s.mutation_range = d;
        }
        s.sigma = e.sigma.map(|v| v.0);
        s.random_region = match e.random_region {
            RandomRegionKind::Adaptive => RandomRegion::Adaptive,
            RandomRegionKind::Full => RandomRegion::Full,
        };
    }
    s.check_field().map_err(|(field, msg)| {
        // At the key at fault where the file gives it (a default that no longer fits,
        // e.g. elite against a smaller population, is blamed on the table).
        let key = format!("mpc.ea.{field}");
        if src.has(&key) {
            src.key(&key, msg)
        } else {
            src.at(mpc_s, "mpc.ea", msg)
        }
    })?;
    Ok(s)
}

/// `[mpc.grad]` over the defaults.
fn grad_settings(c: &Ctx<'_>) -> Result<GradSettings, ConfigError> {
    let mpc = c.mpc;
    let mut g = GradSettings::default();
    if let Some(r) = &mpc.grad {
        if let Some(v) = r.fd_step {
            g.fd_step = v.0;
        }
        if let Some(v) = r.initial_step {
            g.initial_step = v.0;
        }
        if let Some(v) = r.shrink {
            g.shrink = v.0;
        }
        if let Some(v) = r.max_backtracks {
            g.max_backtracks = v;
        }
        if let Some(v) = r.memory {
            g.memory = v;
        }
        if let Some(v) = r.smoothing {
            g.smoothing = v.0;
        }
        g.derivatives = match r.derivatives {
            DerivativesKind::Auto => Derivatives::Auto,
            DerivativesKind::Differences => Derivatives::Differences,
        };
    }
    g.check().map_err(|m| c.src.key("mpc.grad.memory", m))?;
    Ok(g)
}
