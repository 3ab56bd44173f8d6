//! `[[mpc.track]]`, `[[mpc.increment]]` and `[[mpc.penalty]]`, validated into the cost.

use super::{
    ConfigError, Cost, Ctx, IncrementTerm, Norm, NormKind, Output, PenaltyTerm, RawReference,
    Reference, TrackTerm,
};

pub(super) fn norm(n: NormKind) -> Norm {
    match n {
        NormKind::Abs => Norm::Abs,
        NormKind::Square => Norm::Square,
    }
}

/// `[[mpc.track]]`: the tracked outputs and their references.
pub(super) fn track(c: &Ctx<'_>) -> Result<Vec<TrackTerm>, ConfigError> {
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
pub(super) fn cost(c: &Ctx<'_>, inputs: usize, horizon_len: usize) -> Result<Cost, ConfigError> {
    let (src, mpc, mpc_s, m) = (c.src, c.mpc, c.span, c.model);
    let names = m.state_names();
    let track = track(c)?;
    let mut increments = Vec::new();
    for (i, t) in mpc.increment.iter().enumerate() {
        let r = t.get_ref();
        let key = format!("mpc.increment[{i}].input");
        let input = match &r.input {
            crate::config::raw::RawInputRef::Index(k) if (*k as usize) < inputs => *k as usize,
            crate::config::raw::RawInputRef::Index(k) => {
                return Err(src.at(t, &key, format!("no input {k}; {} has {inputs}", m.name())))
            }
            crate::config::raw::RawInputRef::Name(n) => {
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
