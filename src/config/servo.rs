//! `[servo]`: the inner law, the velocity source and filters, the limits, validated into
//! [`ServoSpec`].

use super::*;

pub(super) fn servo_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
    servo_period: f64,
) -> Result<ServoSpec, ConfigError> {
    let (velocity, filter) = velocity_spec(raw, src, servo_period)?;
    let law = law_spec(raw, src, model, velocity)?;
    let (torque_limit, rate_limit) = limits_spec(raw, src, model)?;
    Ok(ServoSpec {
        law,
        filter,
        velocity,
        torque_limit,
        rate_limit,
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
    let dof = model.dof();
    let names = model.state_names();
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
            let mut loops = Vec::with_capacity(inputs);
            for (i, pd) in raw.servo.pd.iter().enumerate() {
                let p = pd.get_ref();
                let channel = names[..dof]
                    .iter()
                    .position(|n| *n == p.channel)
                    .ok_or_else(|| {
                        src.at(
                            pd,
                            &format!("servo.pd[{i}].channel"),
                            format!(
                                "\"{}\" is not a coordinate of {}; use one of {}",
                                p.channel,
                                model.name(),
                                names[..dof].join(", ")
                            ),
                        )
                    })?;
                loops.push(PdSpec {
                    channel,
                    kp: p.kp.0,
                    kd: p.kd.0,
                    velocity: p.velocity.map_or(velocity, VelocitySource::from),
                });
            }
            LawSpec::Pd(loops)
        }
    };
    Ok(law)
}

/// `[servo.limits]`: amplitude and rate bounds, one per actuator, as arrays in actuator
/// order or as one table per input named like the plant names it.
#[allow(clippy::type_complexity)]
pub(super) fn limits_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
) -> Result<(Vec<Option<f64>>, Vec<Option<f64>>), ConfigError> {
    let names = model.input_names();
    let n = names.len();
    let described: Vec<String> = (0..n)
        .map(|i| match model.input_units().get(i) {
            Some(u) if !u.is_empty() => format!("{} in {u}", names[i]),
            _ => names[i].to_string(),
        })
        .collect();
    let per_input = |v: &Option<Spanned<Vec<raw::Positive>>>,
                     key: &str|
     -> Result<Vec<Option<f64>>, ConfigError> {
        match v {
            None => Ok(vec![None; n]),
            Some(s) if s.get_ref().len() == n => {
                Ok(s.get_ref().iter().map(|p| Some(p.0)).collect())
            }
            Some(s) => Err(src.at(
                s,
                key,
                format!(
                    "needs {n} entries (one per actuator: {}), got {}",
                    described.join(", "),
                    s.get_ref().len()
                ),
            )),
        }
    };
    let Some(l) = &raw.servo.limits else {
        return Ok((vec![None; n], vec![None; n]));
    };
    let mut amplitude = per_input(&l.torque, "servo.limits.torque")?;
    let mut rate = per_input(&l.rate, "servo.limits.rate")?;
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
        let Some(table) = value.as_table() else {
            return Err(src.key(
                &key,
                format!("must be a table like {name} = {{ amplitude = …, rate = … }}"),
            ));
        };
        let p = Params::new(src, key.clone(), name, Some(table));
        for (slot, field) in [(&mut amplitude[i], "amplitude"), (&mut rate[i], "rate")] {
            *slot = p.optional(field)?;
            if let Some(v) = *slot {
                if !(v > 0.0 && v <= MAX_MAGNITUDE) {
                    return Err(p.error(
                        field,
                        format!("must be > 0 and at most {MAX_MAGNITUDE:e}, got {v}"),
                    ));
                }
            }
        }
        p.finish()?;
    }
    Ok((amplitude, rate))
}
