//! Validation of `[mpc]` into [`MpcSpec`]: names resolved against the prediction model,
//! the three chapter variants (MBPC, reference shaper, direct torques) checked for the
//! pieces they need.

use evompc_model::{Layout, Model};
use toml::Spanned;

use super::raw::{self, HorizonKind, NormKind, RawConfig, RawMpc, RawReference, SetpointKind};
use super::source::{ConfigError, Source};
use crate::mpc::islands::MAX_THREADS;
use crate::mpc::problem::{
    Cost, IncrementTerm, InnerPrediction, InputBlock, Norm, Output, PenaltyTerm, Reference,
    TrackTerm,
};
use crate::mpc::{MpcSpec, OptimizerSpec, RealignSource};
use crate::servo::estimator::EstimatorSpec;
use crate::servo::{LawSpec, ServoSpec, VelocitySource};

mod cost;
mod optimizer;

use cost::cost;
use optimizer::optimizer;
pub(crate) use optimizer::{key_range, take_tables};

/// What every part of `[mpc]` is validated against.
struct Ctx<'a> {
    src: &'a Source<'a>,
    mpc: &'a RawMpc,
    span: &'a Spanned<RawMpc>,
    model: &'a dyn Model,
    /// The prediction model's layout, checked once for every part that reads it.
    layout: Layout,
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
    let layout = Layout::of(m.as_ref()).map_err(|e| src.key("model", e.to_string()))?;
    let plant_channels = Layout::of(plant).map(|l| l.channels()).unwrap_or(0);
    if layout.channels() != plant_channels {
        return Err(src.at(
            mpc_s,
            "model.kind",
            format!(
                "the prediction model measures {} states, the plant {plant_channels}: realignment \
                 reads the model's from the plant's channels, one for one",
                layout.channels()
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
        layout,
    };
    let blocks = blocks(&c, interval, servo)?;
    let cost = cost(&c, blocks.len(), blocks[0].horizon)?;
    let inner = inner(&c, servo, ts)?;
    let realign = realign(&c, servo)?;
    let optimizer = optimizer(&c)?;
    let threads = threads(&c, &optimizer)?;
    let batch = batch(&c)?;
    Ok(MpcSpec {
        model: m.clone(),
        model_substep,
        optimizer,
        horizon: mpc.horizon.into(),
        interval,
        generations,
        rollout_budget: mpc.rollout_budget,
        threads,
        batch,
        setpoint: mpc.setpoint.into(),
        feedback: mpc.feedback.into(),
        realign,
        layout,
        blocks,
        cost,
        inner,
        deadline_margin: mpc.deadline_margin.map(|d| d.0).unwrap_or(0.002),
        // Set from `[daemon]` by the caller.
        on_exhausted: Default::default(),
        health: Default::default(),
    })
}

/// `[mpc] threads`: islands, which need a randomised optimizer.
fn threads(c: &Ctx<'_>, optimizer: &OptimizerSpec) -> Result<usize, ConfigError> {
    let Some(t) = &c.mpc.threads else {
        return Ok(1);
    };
    let n = *t.get_ref() as usize;
    if !(1..=MAX_THREADS).contains(&n) {
        return Err(c
            .src
            .at(t, "mpc.threads", format!("must be in 1..={MAX_THREADS}")));
    }
    if let Some(why) = optimizer.settings.no_islands().filter(|_| n > 1) {
        return Err(c.src.at(
            t,
            "mpc.threads",
            format!("islands need a randomised optimizer: {why}"),
        ));
    }
    Ok(n)
}

/// `[mpc] batch`: the fast path wherever it exists (every built-in model), unless the
/// file asks for the scalar one.
fn batch(c: &Ctx<'_>) -> Result<bool, ConfigError> {
    let lanes = crate::mpc::problem::lanes_exist(c.model);
    match &c.mpc.batch {
        None => Ok(lanes),
        Some(b) if *b.get_ref() && !lanes => Err(c.src.at(
            b,
            "mpc.batch",
            "batched rollouts exist for the built-in models (beam, beam-reduced, arm); \
             this prediction model has none: leave batch out",
        )),
        Some(b) => Ok(*b.get_ref()),
    }
}

/// `[[mpc.input]]`: one decision block per model input.
fn blocks(c: &Ctx<'_>, interval: u32, servo: &ServoSpec) -> Result<Vec<InputBlock>, ConfigError> {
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
            // With the plan as the command itself, the servo's limits are the thresholds
            // the plan must respect: a one-sided input (a pump) is never planned below 0.
            None if matches!(servo.law, LawSpec::Direct) => {
                let (lo, hi) = (servo.u_min[i], servo.u_max[i]);
                (lo.is_finite() || hi.is_finite()).then(|| {
                    (
                        if lo.is_finite() {
                            lo
                        } else {
                            -crate::config::MAX_MAGNITUDE
                        },
                        if hi.is_finite() {
                            hi
                        } else {
                            crate::config::MAX_MAGNITUDE
                        },
                    )
                })
            }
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
        let layout = c.layout;
        let mut states = Vec::with_capacity(loops.len());
        for (i, pd) in loops.iter().enumerate() {
            let (q, qd) = (layout.state(pd.channel), layout.rate(pd.channel));
            if qd.is_none() && pd.kd != 0.0 {
                return Err(src.key(
                    &format!("servo.pd[{i}].kd"),
                    format!(
                        "predict_inner runs this loop on the model's own rates, and {} declares \
                         none for \"{}\": set kd = 0 (a P loop) or declare its rate",
                        m.name(),
                        m.state_names()[q]
                    ),
                ));
            }
            states.push((q, qd));
        }
        Some(InnerPrediction {
            pd: loops.clone(),
            states,
            u_min: servo.u_min.clone(),
            u_max: servo.u_max.clone(),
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

/// `realign`: where each model state comes from at an interval boundary. A measured
/// state comes from its channel, a declared rate from that channel's rate, any other
/// state from the estimator's state of the same name or, without one, from the model's
/// own prediction (the parallel model carried from interval to interval).
fn realign(c: &Ctx<'_>, servo: &ServoSpec) -> Result<Vec<RealignSource>, ConfigError> {
    let (src, mpc, m) = (c.src, c.mpc, c.model);
    let names = m.state_names();
    let layout = c.layout;
    let pd_loops = match &servo.law {
        LawSpec::Pd(l) => Some(l),
        LawSpec::Direct => None,
    };
    // The estimator's state of the same name, where there is an estimator with states.
    let estimated = |s: usize| -> Option<usize> {
        match &servo.estimator {
            EstimatorSpec::Filters => None,
            EstimatorSpec::Ekf(e) => e.model.0.state_names().iter().position(|n| *n == names[s]),
        }
    };
    let measured = |s: usize| layout.channel_of(s).is_some();
    let is_rate = |s: usize| layout.rate_channel(s).is_some();
    let by_estimator = |s: usize| match estimated(s) {
        Some(i) => RealignSource::Estimator(i),
        None if measured(s) => RealignSource::Measured,
        None if is_rate(s) => RealignSource::Filter,
        None => RealignSource::Predicted,
    };
    let mut realign: Vec<RealignSource> = (0..names.len())
        .map(|s| {
            if measured(s) {
                RealignSource::Measured
            } else if is_rate(s) {
                match servo.velocity {
                    VelocitySource::Measured => RealignSource::Measured,
                    VelocitySource::Filter => RealignSource::Filter,
                    VelocitySource::Estimator => by_estimator(s),
                }
            } else {
                match estimated(s) {
                    Some(i) => RealignSource::Estimator(i),
                    None => RealignSource::Predicted,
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
            let internal = !measured(s) && !is_rate(s);
            let source = match source {
                raw::RealignSource::Measured
                | raw::RealignSource::Filter
                | raw::RealignSource::Reference
                    if internal =>
                {
                    let what = match estimated(s) {
                        Some(_) => "use \"estimator\"",
                        None => "it can only be estimated: [estimator] kind = \"ekf\" with it",
                    };
                    return Err(src.at(
                        map,
                        &key,
                        format!(
                            "{} neither measures \"{name}\" nor declares it a measured state's \
                             rate; {what}",
                            m.name()
                        ),
                    ));
                }
                raw::RealignSource::Measured => RealignSource::Measured,
                raw::RealignSource::Filter => RealignSource::Filter,
                raw::RealignSource::Reference => RealignSource::Reference,
                raw::RealignSource::Estimator => match (&servo.estimator, estimated(s)) {
                    (EstimatorSpec::Ekf(e), None) => {
                        return Err(src.at(
                            map,
                            &key,
                            format!(
                                "the estimator's model {} has no state \"{name}\"; it has {}",
                                e.model.0.name(),
                                e.model.0.state_names().join(", ")
                            ),
                        ))
                    }
                    (EstimatorSpec::Filters, _) if internal => {
                        return Err(src.at(
                            map,
                            &key,
                            format!(
                                "\"{name}\" is not measured: \"estimator\" needs [estimator] \
                                 kind = \"ekf\""
                            ),
                        ))
                    }
                    _ => by_estimator(s),
                },
            };
            if source == RealignSource::Filter && measured(s) {
                return Err(src.at(
                    map,
                    &key,
                    "\"filter\" gives rates; a measured state is \"measured\" or \"reference\"",
                ));
            }
            if source == RealignSource::Reference {
                let coord = layout.channel_of(s).or(layout.rate_channel(s));
                let has = pd_loops.is_some_and(|l| l.iter().any(|p| Some(p.channel) == coord));
                if !has {
                    return Err(src.at(
                        map,
                        &key,
                        "\"reference\" needs a [[servo.pd]] loop on this state",
                    ));
                }
            }
            realign[s] = source;
        }
    }
    let realigns =
        crate::mpc::FeedbackKind::from(mpc.feedback) == crate::mpc::FeedbackKind::Realign;
    if realigns
        && realign
            .iter()
            .all(|r| matches!(r, RealignSource::Predicted))
    {
        src.warn(
            "model.kind",
            format!(
                "the prediction model {} measures no state and nothing estimates one: the MPC is \
                 never realigned and runs open loop on its own prediction (declare is_measured, \
                 or add [estimator] kind = \"ekf\")",
                m.name()
            ),
        );
    }
    Ok(realign)
}
