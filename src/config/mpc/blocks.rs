//! `[[mpc.input]]` and `[mpc] realign`: the decision blocks, one per model input, and
//! where each model state comes from at an interval boundary.

use toml::Spanned;

use super::raw::{self, HorizonKind, RawInput};
use super::{ConfigError, Ctx, InputBlock, RealignSource};
use crate::servo::estimator::EstimatorSpec;
use crate::servo::{LawSpec, ServoSpec, VelocitySource};

/// `[[mpc.input]]`: one decision block per model input.
pub(super) fn blocks(
    c: &Ctx<'_>,
    interval: u32,
    servo: &ServoSpec,
) -> Result<Vec<InputBlock>, ConfigError> {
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
    let mut blocks: Vec<InputBlock> = Vec::new();
    for (i, inp) in mpc.input.iter().enumerate() {
        let b = block(c, i, inp, servo)?;
        if blocks
            .first()
            .is_some_and(|first| first.horizon != b.horizon)
        {
            return Err(src.at(
                inp,
                &format!("mpc.input[{i}].horizon"),
                "every input needs the same N_u (Note 2)",
            ));
        }
        blocks.push(b);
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

/// Block `i`, checked on its own.
fn block(
    c: &Ctx<'_>,
    i: usize,
    inp: &Spanned<RawInput>,
    servo: &ServoSpec,
) -> Result<InputBlock, ConfigError> {
    let (src, m) = (c.src, c.model);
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
                ConfigError::quote(name),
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
        None if matches!(servo.law, LawSpec::Direct) => servo_bounds(servo, i),
        None => None,
    };
    let levels = r.levels.unwrap_or(4000);
    if levels < 2 {
        return Err(src.at(inp, &format!("{key}.levels"), "L must be >= 2"));
    }
    if r.horizon == 0 {
        return Err(src.at(inp, &format!("{key}.horizon"), "N_u must be >= 1"));
    }
    Ok(InputBlock {
        horizon: r.horizon as usize,
        du_min,
        du_max,
        u_bounds,
        levels,
    })
}

/// The servo's limits on input `i` as thresholds, an open side at the largest magnitude.
fn servo_bounds(servo: &ServoSpec, i: usize) -> Option<(f64, f64)> {
    let (lo, hi) = (servo.u_min[i], servo.u_max[i]);
    let max = crate::config::MAX_MAGNITUDE;
    (lo.is_finite() || hi.is_finite()).then(|| {
        (
            if lo.is_finite() { lo } else { -max },
            if hi.is_finite() { hi } else { max },
        )
    })
}

/// What `realign` is checked against: the model's states, measured or rates, and the
/// estimator's.
struct States<'a> {
    c: &'a Ctx<'a>,
    servo: &'a ServoSpec,
    names: Vec<&'a str>,
}

impl States<'_> {
    /// The estimator's state of the same name, where there is an estimator with states.
    fn estimated(&self, s: usize) -> Option<usize> {
        match &self.servo.estimator {
            EstimatorSpec::Filters => None,
            EstimatorSpec::Ekf(e) => {
                let names = e.model.0.state_names();
                names.iter().position(|n| *n == self.names[s])
            }
        }
    }
    fn measured(&self, s: usize) -> bool {
        self.c.layout.channel_of(s).is_some()
    }
    fn is_rate(&self, s: usize) -> bool {
        self.c.layout.rate_channel(s).is_some()
    }
    fn by_estimator(&self, s: usize) -> RealignSource {
        match self.estimated(s) {
            Some(i) => RealignSource::Estimator(i),
            None if self.measured(s) => RealignSource::Measured,
            None if self.is_rate(s) => RealignSource::Filter,
            None => RealignSource::Predicted,
        }
    }

    /// State `s`'s source where the file says nothing.
    fn default_source(&self, s: usize) -> RealignSource {
        if self.measured(s) {
            RealignSource::Measured
        } else if self.is_rate(s) {
            match self.servo.velocity {
                VelocitySource::Measured => RealignSource::Measured,
                VelocitySource::Filter => RealignSource::Filter,
                VelocitySource::Estimator => self.by_estimator(s),
            }
        } else {
            match self.estimated(s) {
                Some(i) => RealignSource::Estimator(i),
                None => RealignSource::Predicted,
            }
        }
    }
}

/// `realign`: where each model state comes from at an interval boundary. A measured
/// state comes from its channel, a declared rate from that channel's rate, any other
/// state from the estimator's state of the same name or, without one, from the model's
/// own prediction (the parallel model carried from interval to interval).
pub(super) fn realign(c: &Ctx<'_>, servo: &ServoSpec) -> Result<Vec<RealignSource>, ConfigError> {
    let m = c.model;
    let states = States {
        c,
        servo,
        names: m.state_names().to_vec(),
    };
    let mut realign: Vec<RealignSource> = (0..states.names.len())
        .map(|s| states.default_source(s))
        .collect();
    if let Some(map) = &c.mpc.realign {
        for (name, source) in map.get_ref() {
            let (s, source) = chosen(&states, map, name, *source)?;
            realign[s] = source;
        }
    }
    let realigns =
        crate::mpc::FeedbackKind::from(c.mpc.feedback) == crate::mpc::FeedbackKind::Realign;
    if realigns
        && realign
            .iter()
            .all(|r| matches!(r, RealignSource::Predicted))
    {
        c.src.warn(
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

/// The file's source for the state `name`: its index and the source, checked.
fn chosen<T>(
    st: &States<'_>,
    map: &Spanned<T>,
    name: &str,
    source: raw::RealignSource,
) -> Result<(usize, RealignSource), ConfigError> {
    let (src, m) = (st.c.src, st.c.model);
    let key = format!("mpc.realign.{name}");
    let err = |msg: String| src.at(map, &key, msg);
    let s = st.names.iter().position(|n| *n == name).ok_or_else(|| {
        err(format!(
            "unknown state; {} has {}",
            m.name(),
            st.names.join(", ")
        ))
    })?;
    let internal = !st.measured(s) && !st.is_rate(s);
    let source = match source {
        raw::RealignSource::Measured
        | raw::RealignSource::Filter
        | raw::RealignSource::Reference
            if internal =>
        {
            let what = match st.estimated(s) {
                Some(_) => "use \"estimator\"",
                None => "it can only be estimated: [estimator] kind = \"ekf\" with it",
            };
            return Err(err(format!(
                "{} neither measures \"{name}\" nor declares it a measured state's rate; {what}",
                m.name()
            )));
        }
        raw::RealignSource::Measured => RealignSource::Measured,
        raw::RealignSource::Filter => RealignSource::Filter,
        raw::RealignSource::Reference => RealignSource::Reference,
        raw::RealignSource::Estimator => match (&st.servo.estimator, st.estimated(s)) {
            (EstimatorSpec::Ekf(e), None) => {
                return Err(err(format!(
                    "the estimator's model {} has no state \"{name}\"; it has {}",
                    e.model.0.name(),
                    e.model.0.state_names().join(", ")
                )))
            }
            (EstimatorSpec::Filters, _) if internal => {
                return Err(err(format!(
                    "\"{name}\" is not measured: \"estimator\" needs [estimator] kind = \"ekf\""
                )))
            }
            _ => st.by_estimator(s),
        },
    };
    if source == RealignSource::Filter && st.measured(s) {
        return Err(err(
            "\"filter\" gives rates; a measured state is \"measured\" or \"reference\"".into(),
        ));
    }
    if source == RealignSource::Reference {
        let layout = &st.c.layout;
        let coord = layout.channel_of(s).or(layout.rate_channel(s));
        let has = match &st.servo.law {
            LawSpec::Pd(l) => l.iter().any(|p| Some(p.channel) == coord),
            LawSpec::Direct => false,
        };
        if !has {
            return Err(err(
                "\"reference\" needs a [[servo.pd]] loop on this state".into()
            ));
        }
    }
    Ok((s, source))
}
