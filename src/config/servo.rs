//! `[servo]`: the inner law, the velocity source and filters, the limits, validated into
//! [`ServoSpec`].

use super::{
    raw, ConfigError, FilterSpec, LawKind, LawSpec, Layout, Model, Params, PdSpec, RawConfig,
    ServoSpec, Source, Spanned, VelocitySource,
};

pub(super) fn servo_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
    servo_period: f64,
) -> Result<ServoSpec, ConfigError> {
    let (velocity, filter) = velocity_spec(raw, src, servo_period)?;
    let law = law_spec(raw, src, model, velocity)?;
    let limits = limits_spec(raw, src, model)?;
    let safe: Vec<f64> = (0..model.input_dim())
        .map(|i| model.safe_input(i))
        .collect();
    for (i, &v) in safe.iter().enumerate() {
        if !(v.is_finite() && v >= limits.min[i] && v <= limits.max[i]) {
            return Err(src.key(
                &format!("servo.limits.{}", model.input_names()[i]),
                format!(
                    "the safe command of {} ({} = {v}, which faults and stops hold) must lie \
                     within the limits [{}, {}]",
                    model.name(),
                    model.input_names()[i],
                    limits.min[i],
                    limits.max[i]
                ),
            ));
        }
    }
    Ok(ServoSpec {
        law,
        filter,
        velocity,
        u_min: limits.min,
        u_max: limits.max,
        rate_limit: limits.rate,
        safe,
        estimator: crate::servo::estimator::EstimatorSpec::Filters,
    })
}

/// `[servo.velocity]`: the default rate source and the filter at T_servo.
pub(super) fn velocity_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    servo_period: f64,
) -> Result<(VelocitySource, FilterSpec), ConfigError> {
    let (velocity, filter) = match &raw.servo.velocity {
        None => (
            VelocitySource::Filter,
            FilterSpec::from_tau(0.1, servo_period),
        ),
        Some(v) => {
            let source = v
                .source
                .map_or(VelocitySource::Filter, VelocitySource::from);
            let filter = match (&v.a, &v.b, v.tau) {
                (Some(a), Some(b), None) => FilterSpec {
                    a: a.get_ref().0,
                    b: b.get_ref().0,
                    tau: None,
                },
                (None, None, tau) => {
                    FilterSpec::from_tau(tau.map(|t| t.0).unwrap_or(0.1), servo_period)
                }
                (Some(a), _, _) => {
                    return Err(src.at(a, "servo.velocity.a", "give either tau, or both a and b"))
                }
                (None, Some(b), _) => {
                    return Err(src.at(b, "servo.velocity.b", "give either tau, or both a and b"))
                }
            };
            (source, filter)
        }
    };
    Ok((velocity, filter))
}

/// `servo.law` and its `[[servo.pd]]` loops, channels resolved against the model.
pub(super) fn law_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
    velocity: VelocitySource,
) -> Result<LawSpec, ConfigError> {
    let inputs = model.input_dim();
    let names = model.state_names();
    let layout = Layout::of(model).map_err(|e| src.key("plant.kind", e.to_string()))?;
    let measured: Vec<&str> = layout.measured().iter().map(|&s| names[s]).collect();
    let law = match raw.servo.law {
        LawKind::None => LawSpec::Direct,
        LawKind::Pd => {
            if raw.servo.pd.len() != inputs {
                let msg = format!(
                    "servo.law = \"pd\" needs one [[servo.pd]] per actuator ({inputs} for {}), got {}",
                    model.name(),
                    raw.servo.pd.len()
                );
                return Err(match raw.servo.pd.first() {
                    Some(first) => src.at(first, "servo.pd", msg),
                    None => src.error(None, "servo.pd", msg),
                });
            }
            let loops = raw
                .servo
                .pd
                .iter()
                .enumerate()
                .map(|(i, pd)| pd_loop(i, pd, src, model, (&layout, &measured), velocity))
                .collect::<Result<Vec<_>, _>>()?;
            LawSpec::Pd(loops)
        }
    };
    Ok(law)
}

/// `[[servo.pd]]` number `i`: its channel (a measured state of `model`) and velocity
/// source; a derivative gain on a channel without a declared rate is said to use the
/// filter's.
fn pd_loop(
    i: usize,
    pd: &Spanned<raw::RawPd>,
    src: &Source<'_>,
    model: &dyn Model,
    (layout, measured): (&Layout, &[&str]),
    velocity: VelocitySource,
) -> Result<PdSpec, ConfigError> {
    let names = model.state_names();
    let p = pd.get_ref();
    let key = format!("servo.pd[{i}].channel");
    let channel = measured
        .iter()
        .position(|n| *n == p.channel.get_ref())
        .ok_or_else(|| {
            let why = if names.contains(&p.channel.get_ref().as_str()) {
                "is not measured"
            } else {
                "is not a state"
            };
            let candidates = if measured.is_empty() {
                "it measures none (a PD needs a measured state: the model's \
                 is_measured)"
                    .to_string()
            } else {
                format!("use one of {}", measured.join(", "))
            };
            src.error(
                Some(p.channel.span()),
                &key,
                format!(
                    "\"{}\" {why} of {}; {candidates}",
                    p.channel.get_ref(),
                    model.name(),
                ),
            )
        })?;
    let velocity = p.velocity.map_or(velocity, VelocitySource::from);
    if layout.rate(channel).is_none() && velocity == VelocitySource::Measured && p.kd.0 != 0.0 {
        // Without a declared rate the driver reports none: the filter stands in, which is
        // what "measured" falls back to anyway; say it once here.
        src.warn(
            &key,
            format!(
                "{} declares no rate of \"{}\": its derivative is the velocity filter's",
                model.name(),
                p.channel.get_ref()
            ),
        );
    }
    Ok(PdSpec {
        channel,
        kp: p.kp.0,
        kd: p.kd.0,
        velocity,
    })
}

/// The actuator limits of `[servo.limits]`, one entry per input.
pub(super) struct Limits {
    /// Lowest command (−∞ without a bound).
    pub(super) min: Vec<f64>,
    /// Highest command (+∞ without a bound).
    pub(super) max: Vec<f64>,
    /// |du/dt| bound.
    pub(super) rate: Vec<Option<f64>>,
}

/// `[servo.limits]`: amplitude (symmetric) or min/max (one-sided, asymmetric) and rate
/// bounds, one per actuator, as arrays in actuator order or as one table per input named
/// like the plant names it.
pub(super) fn limits_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
) -> Result<Limits, ConfigError> {
    let names = model.input_names();
    let n = names.len();
    let mut out = Limits {
        min: vec![f64::NEG_INFINITY; n],
        max: vec![f64::INFINITY; n],
        rate: vec![None; n],
    };
    let Some(l) = &raw.servo.limits else {
        return Ok(out);
    };
    for (i, a) in per_input(&l.torque, "servo.limits.torque", src, model)?
        .into_iter()
        .enumerate()
    {
        if let Some(a) = a {
            (out.min[i], out.max[i]) = (-a, a);
        }
    }
    out.rate = per_input(&l.rate, "servo.limits.rate", src, model)?;
    for (name, value) in &l.by_input {
        let key = format!("servo.limits.{name}");
        let Some(i) = names.iter().position(|n| n == name) else {
            return Err(src.key(
                &key,
                format!(
                    "unknown key: [servo.limits] takes torque, rate, or a table per input of {} ({})",
                    model.name(),
                    names.join(", ")
                ),
            ));
        };
        if l.torque.is_some() || l.rate.is_some() {
            return Err(src.key(
                &key,
                "give the limits either as arrays (torque, rate) or per input, not both",
            ));
        }
        (out.min[i], out.max[i], out.rate[i]) = input_limits(src, &key, name, value)?;
    }
    Ok(out)
}

/// An array of `[servo.limits]`: one bound per actuator, in actuator order.
fn per_input(
    v: &Option<Spanned<Vec<raw::Positive>>>,
    key: &str,
    src: &Source<'_>,
    model: &dyn Model,
) -> Result<Vec<Option<f64>>, ConfigError> {
    let names = model.input_names();
    let n = names.len();
    match v {
        None => Ok(vec![None; n]),
        Some(s) if s.get_ref().len() == n => Ok(s.get_ref().iter().map(|p| Some(p.0)).collect()),
        Some(s) => {
            let described: Vec<String> = (0..n)
                .map(|i| match model.input_units().get(i) {
                    Some(u) if !u.is_empty() => format!("{} in {u}", names[i]),
                    _ => names[i].to_string(),
                })
                .collect();
            Err(src.at(
                s,
                key,
                format!(
                    "needs {n} entries (one per actuator: {}), got {}",
                    described.join(", "),
                    s.get_ref().len()
                ),
            ))
        }
    }
}

/// One input's table, `NAME = { amplitude, rate }` or `{ min, max, rate }`: its lowest
/// and highest command and its rate bound. Each number's own range is `ranges::RANGES`'.
fn input_limits(
    src: &Source<'_>,
    key: &str,
    name: &str,
    value: &toml::Value,
) -> Result<(f64, f64, Option<f64>), ConfigError> {
    let Some(table) = value.as_table() else {
        return Err(src.key(
            key,
            format!(
                "must be a table like {name} = {{ amplitude = …, rate = … }} or \
                 {name} = {{ min = …, max = …, rate = … }}"
            ),
        ));
    };
    let p = Params::new(src, key.to_string(), name, Some(table));
    let amplitude = p.optional("amplitude")?;
    let rate = p.optional("rate")?;
    let (lo, hi) = (p.optional("min")?, p.optional("max")?);
    let (min, max) = match (amplitude, lo, hi) {
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) => {
            return Err(p.error(
                "amplitude",
                "give either amplitude (|u| ≤ amplitude) or min/max, not both",
            ))
        }
        (Some(a), None, None) => (-a, a),
        (None, lo, hi) => {
            let (min, max) = (lo.unwrap_or(f64::NEG_INFINITY), hi.unwrap_or(f64::INFINITY));
            if min >= max {
                return Err(p.error("max", format!("needs min < max, got [{min}, {max}]")));
            }
            (min, max)
        }
    };
    p.finish()?;
    Ok((min, max, rate))
}
