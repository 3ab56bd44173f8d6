//! Validation of `[mpc]` into [`MpcSpec`]: names resolved against the prediction model,
//! the three chapter variants (MBPC, reference shaper, direct torques) checked for the
//! pieces they need.

use evompc_model::{Layout, Model};
use toml::Spanned;

use super::raw::{self, NormKind, RawConfig, RawMpc, RawReference, SetpointKind};
use super::source::{ConfigError, Source};
use crate::mpc::islands::MAX_THREADS;
use crate::mpc::problem::{
    Cost, IncrementTerm, InnerPrediction, InputBlock, Norm, Output, PenaltyTerm, Reference,
    TrackTerm,
};
use crate::mpc::{MpcSpec, OptimizerSpec, RealignSource};
use crate::servo::{LawSpec, ServoSpec};

mod blocks;
mod cost;
mod optimizer;

use blocks::{blocks, realign};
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
    if let Some(why) = optimizer.islands_refused().filter(|_| n > 1) {
        return Err(c.src.at(t, "mpc.threads", why));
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
