//! `[estimator]`: the velocity filters alone, or an extended Kalman filter on one of the
//! file's models, validated into [`EstimatorSpec`] (noise keys resolved to state names,
//! the model checked against the rig it estimates).

use std::collections::BTreeMap;

use super::raw::{EstimatorKind, EstimatorModel};
use super::{
    raw, BuiltModel, ConfigError, LawSpec, Layout, Model, PlantSpec, RawConfig, ServoSpec, Source,
    Spanned,
};
use crate::servo::estimator::{EkfSpec, EstimatorSpec};

/// Process noise of a rate or an internal state when the file names none (unit²/s): a
/// white acceleration of this density, what a model within a few per cent of its rig
/// leaves unexplained.
pub const PROCESS_NOISE_DEFAULT: f64 = 0.1;
/// Measurement noise of a position when the file names none (unit²): about 0.3 mrad, an
/// encoder of 8192 counts per turn with some noise.
pub const MEASUREMENT_NOISE_DEFAULT: f64 = 1e-7;
/// Default gate on the normalised innovation squared.
pub const GATE_DEFAULT: f64 = 50.0;
/// Default run of ticks outside the gate that is a divergence.
pub const GATE_TICKS_DEFAULT: u32 = 50;
/// Default bound on every variance.
pub const MAX_VARIANCE_DEFAULT: f64 = 1e6;
/// Default hold-off on the filters after a divergence (s).
pub const HOLDOFF_DEFAULT: f64 = 0.5;

pub(super) fn estimator_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    plant: &PlantSpec,
    model: Option<&PlantSpec>,
    servo: &ServoSpec,
    servo_period: f64,
) -> Result<EstimatorSpec, ConfigError> {
    let Some(table) = &raw.estimator else {
        return Ok(EstimatorSpec::Filters);
    };
    let e = table.get_ref();
    if e.kind == EstimatorKind::Filters {
        return ekf_keys_refused(table, src).map(|()| EstimatorSpec::Filters);
    }
    let (spec, m, layout) = ekf_model(table, src, plant, model, servo)?;
    let Noises {
        process_noise,
        measurement_noise,
        initial_variance,
    } = noises(e, src, m.as_ref(), &layout)?;
    let substep = substep(e, src, spec.substep, servo_period)?;
    let holdoff = e
        .holdoff
        .as_ref()
        .map_or(HOLDOFF_DEFAULT, |h| h.get_ref().0);
    Ok(EstimatorSpec::Ekf(EkfSpec {
        model: BuiltModel(m),
        substep,
        process_noise,
        measurement_noise,
        initial_variance,
        gate: e.gate.as_ref().map_or(GATE_DEFAULT, |g| g.get_ref().0),
        gate_ticks: e
            .gate_ticks
            .as_ref()
            .map_or(GATE_TICKS_DEFAULT, |g| *g.get_ref()),
        max_variance: e
            .max_variance
            .as_ref()
            .map_or(MAX_VARIANCE_DEFAULT, |g| g.get_ref().0),
        holdoff_ticks: (holdoff / servo_period).round().min(f64::from(u32::MAX)) as u32,
    }))
}

/// `kind = "filters"` with a setting only the extended Kalman filter reads: refused.
fn ekf_keys_refused(
    table: &Spanned<raw::RawEstimator>,
    src: &Source<'_>,
) -> Result<(), ConfigError> {
    let e = table.get_ref();
    let ekf_only = [
        ("model", e.model.is_some()),
        ("substep", e.substep.is_some()),
        ("process_noise", e.process_noise.is_some()),
        ("measurement_noise", e.measurement_noise.is_some()),
        ("initial_variance", e.initial_variance.is_some()),
        ("gate", e.gate.is_some()),
        ("gate_ticks", e.gate_ticks.is_some()),
        ("max_variance", e.max_variance.is_some()),
        ("holdoff", e.holdoff.is_some()),
    ];
    match ekf_only.iter().find(|(_, given)| *given) {
        Some((key, _)) => Err(src.at(
            table,
            &format!("estimator.{key}"),
            "is a setting of the extended Kalman filter; it needs kind = \"ekf\"",
        )),
        None => Ok(()),
    }
}

/// The model the EKF runs (`[estimator] model`), built, with its layout: it must measure
/// what the rig measures and take the rig's commands.
fn ekf_model<'a>(
    table: &Spanned<raw::RawEstimator>,
    src: &Source<'_>,
    plant: &'a PlantSpec,
    model: Option<&'a PlantSpec>,
    servo: &ServoSpec,
) -> Result<(&'a PlantSpec, Box<dyn Model>, Layout), ConfigError> {
    let e = table.get_ref();
    let which = e.model.as_ref().map(|m| *m.get_ref()).unwrap_or_default();
    let spec = match which {
        EstimatorModel::Plant => plant,
        EstimatorModel::Model => {
            let Some(m) = model else {
                return Err(src.at(table, "estimator.model", "\"model\" needs a [model] table"));
            };
            if !matches!(servo.law, LawSpec::Direct) {
                return Err(src.at(
                    table,
                    "estimator.model",
                    "the prediction model's inputs are the outer setpoints, not the commands the EKF is fed, under servo.law = \"pd\"; use model = \"plant\"",
                ));
            }
            m
        }
    };
    let m = spec.build();
    let rig = plant.build();
    let layout =
        Layout::of(m.as_ref()).map_err(|e| src.at(table, "estimator.model", e.to_string()))?;
    let rig_channels = Layout::of(rig.as_ref()).map(|l| l.channels()).unwrap_or(0);
    if layout.channels() != rig_channels || m.input_dim() != rig.input_dim() {
        return Err(src.at(
            table,
            "estimator.model",
            format!(
                "the model {} measures {} states and has {} inputs, the rig {} and {}: the EKF is fed the rig's measurements and commands",
                m.name(),
                layout.channels(),
                m.input_dim(),
                rig_channels,
                rig.input_dim()
            ),
        ));
    }
    Ok((spec, m, layout))
}

/// Process noise per state, measurement noise per measured state, initial variance per
/// state: each the file's where it names the state, else its default.
struct Noises {
    process_noise: Vec<f64>,
    measurement_noise: Vec<f64>,
    initial_variance: Vec<f64>,
}

fn noises(
    e: &raw::RawEstimator,
    src: &Source<'_>,
    m: &dyn Model,
    layout: &Layout,
) -> Result<Noises, ConfigError> {
    let names = m.state_names();
    let measured_names: Vec<&str> = layout.measured().iter().map(|&s| names[s]).collect();
    let process_noise = per_state(
        src,
        m,
        &plain(&e.process_noise, |v| v.0),
        "process_noise",
        names,
        // A measured state whose rate is a state integrates it exactly; every other state
        // (a rate, a tank's level, an internal lag) is where the model is uncertain.
        &|i| match layout.channel_of(i) {
            Some(c) if layout.rate(c).is_some() => 0.0,
            _ => PROCESS_NOISE_DEFAULT,
        },
    )?;
    let measurement_noise = per_state(
        src,
        m,
        &plain(&e.measurement_noise, |v| v.0),
        "measurement_noise",
        &measured_names,
        &|_| MEASUREMENT_NOISE_DEFAULT,
    )?;
    let initial_variance = per_state(
        src,
        m,
        &plain(&e.initial_variance, |v| v.0),
        "initial_variance",
        names,
        &|i| layout.channel_of(i).map_or(1.0, |c| measurement_noise[c]),
    )?;
    Ok(Noises {
        process_noise,
        measurement_noise,
        initial_variance,
    })
}

/// A value per name of `allowed`: the table's where it names one, `default(i)` else; a
/// name that is not one of them is refused at its key.
fn per_state(
    src: &Source<'_>,
    m: &dyn Model,
    map: &Option<Spanned<BTreeMap<String, f64>>>,
    key: &str,
    allowed: &[&str],
    default: &dyn Fn(usize) -> f64,
) -> Result<Vec<f64>, ConfigError> {
    let mut out: Vec<f64> = (0..allowed.len()).map(default).collect();
    if let Some(map) = map {
        for (name, v) in map.get_ref() {
            let i = allowed.iter().position(|n| n == name).ok_or_else(|| {
                src.at(
                    map,
                    &format!("estimator.{key}.{name}"),
                    format!(
                        "unknown state of {}; use one of {}",
                        m.name(),
                        allowed.join(", ")
                    ),
                )
            })?;
            out[i] = *v;
        }
    }
    Ok(out)
}

/// A table of checked numbers as plain ones, keeping its span for errors.
fn plain<V>(
    m: &Option<Spanned<BTreeMap<String, V>>>,
    value: fn(&V) -> f64,
) -> Option<Spanned<BTreeMap<String, f64>>> {
    m.as_ref().map(|s| {
        Spanned::new(
            s.span(),
            s.get_ref()
                .iter()
                .map(|(k, v)| (k.clone(), value(v)))
                .collect(),
        )
    })
}

/// `[estimator] substep`: the model's own by default, never longer than T_servo, and at
/// most [`super::bounds::MAX_SUBSTEPS`] sub-steps per T_servo (a tiny one would never end).
fn substep(
    e: &raw::RawEstimator,
    src: &Source<'_>,
    model_substep: f64,
    servo_period: f64,
) -> Result<f64, ConfigError> {
    let most = super::bounds::MAX_SUBSTEPS;
    let step = match &e.substep {
        Some(s) if s.get_ref().0 < servo_period / most => {
            return Err(src.at(
                s,
                "estimator.substep",
                format!(
                    "{} s would take more than {most} RK4 sub-steps per T_servo = {servo_period} s; use at least {} s",
                    s.get_ref().0,
                    servo_period / most
                ),
            ))
        }
        Some(s) => s.get_ref().0,
        None => model_substep,
    };
    Ok(step.min(servo_period))
}
