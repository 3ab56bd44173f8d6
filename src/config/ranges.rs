//! Every numeric key's range, declared once in [`RANGES`] and checked here, on the
//! file's own document, before anything else reads a value: physical bounds and what the
//! code can represent (a duration fits `Duration`, a count its integer, a gain is finite
//! and far from overflow). The checks that relate keys to each other (`bounds`,
//! `daemon`, …) come after, on values this pass has already bounded.
//!
//! Invariant: a number the file gives at a key of [`RANGES`] is finite, of its kind
//! (integer or not) and inside its range, or the file is refused at that value's line
//! and column with the range in words; docs/configuration.md shows [`markdown`]'s table.

use std::borrow::Cow;
use std::ops::Range;

use toml::de::{DeTable, DeValue};

use super::bounds::{
    MAX_ANGLE, MAX_HORIZON, MAX_LEVELS, MAX_MAGNITUDE, MAX_RUN_DURATION, MAX_SAMPLE_PERIOD,
    MAX_SERVO_PERIOD, MAX_SIM_DURATION, MIN_SERVO_PERIOD, SUMMARY_INTERVAL,
};
use super::daemon::{MAX_OPTIMIZER_DUTY, MAX_OPTIMIZER_SLICE};
use super::source::{ConfigError, Source};

/// One key's range. `key` is a dotted path in which `[]` is any element of an array and
/// `*` any key of a table.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyRange {
    /// The key, e.g. `mpc.input[].horizon`.
    pub key: Cow<'static, str>,
    /// Least value.
    pub min: f64,
    /// Whether `min` itself is excluded (a period must be > 0).
    pub above_min: bool,
    /// Largest value.
    pub max: f64,
    /// Whether only integers are taken.
    pub integer: bool,
    /// The unit, for the words (`s`, or empty).
    pub unit: &'static str,
}

const M: f64 = MAX_MAGNITUDE;
/// Largest CPU number a pinning may name.
const MAX_CPU: f64 = 1023.0;
/// Longest time constant or hold (s).
const LONG: f64 = MAX_SIM_DURATION;

const fn num(key: &'static str, min: f64, max: f64, unit: &'static str) -> KeyRange {
    KeyRange {
        key: Cow::Borrowed(key),
        min,
        above_min: false,
        max,
        integer: false,
        unit,
    }
}

/// A number > 0 and ≤ `max`.
const fn pos(key: &'static str, max: f64, unit: &'static str) -> KeyRange {
    KeyRange {
        key: Cow::Borrowed(key),
        min: 0.0,
        above_min: true,
        max,
        integer: false,
        unit,
    }
}

const fn int(key: &'static str, min: f64, max: f64) -> KeyRange {
    KeyRange {
        key: Cow::Borrowed(key),
        min,
        above_min: false,
        max,
        integer: true,
        unit: "",
    }
}

/// Every numeric key of a configuration and its range (the parameters in
/// `[plant.params]` are the plant's own: its constructor bounds each).
pub const RANGES: &[KeyRange] = &[
    pos("plant.substep", MAX_SAMPLE_PERIOD, "s"),
    num("plant.initial.*", -M, M, ""),
    pos("model.substep", MAX_SAMPLE_PERIOD, "s"),
    num("model.initial.*", -M, M, ""),
    num(
        "timing.servo_period",
        MIN_SERVO_PERIOD,
        MAX_SERVO_PERIOD,
        "s",
    ),
    num(
        "timing.sample_period",
        MIN_SERVO_PERIOD,
        MAX_SAMPLE_PERIOD,
        "s",
    ),
    num("servo.pd[].kp", -M, M, ""),
    num("servo.pd[].kd", -M, M, ""),
    pos("servo.velocity.tau", LONG, "s"),
    num("servo.velocity.a", -M, M, ""),
    num("servo.velocity.b", -M, M, ""),
    pos("servo.limits.torque[]", M, ""),
    pos("servo.limits.rate[]", M, ""),
    num("servo.limits.*.min", -M, M, ""),
    num("servo.limits.*.max", -M, M, ""),
    pos("servo.limits.*.amplitude", M, ""),
    pos("servo.limits.*.rate", M, ""),
    pos("estimator.substep", MAX_SAMPLE_PERIOD, "s"),
    num("estimator.process_noise.*", 0.0, M, ""),
    pos("estimator.measurement_noise.*", M, ""),
    pos("estimator.initial_variance.*", M, ""),
    pos("estimator.gate", M, ""),
    int("estimator.gate_ticks", 1.0, 1e6),
    pos("estimator.max_variance", M * M, ""),
    num("estimator.holdoff", 0.0, LONG, "s"),
    int(
        "console.max_clients",
        1.0,
        super::console::MAX_CLIENTS as f64,
    ),
    num("console.linger", 0.0, 30.0, "s"),
    num("console.tune.*[]", -M, M, ""),
    num("controller.reference[]", -M, M, ""),
    pos("controller.amplitude[]", M, ""),
    pos("controller.hold", LONG, "s"),
    num("task.target", -M, M, ""),
    pos("run.duration", MAX_SIM_DURATION, "s"),
    int("run.seed", 0.0, i64::MAX as f64),
    int("mpc.interval", 1.0, 64.0),
    int("mpc.generations", 1.0, 1e6),
    int("mpc.rollout_budget", 1.0, 1e9),
    int("mpc.threads", 1.0, 64.0),
    int("mpc.cost_from", 0.0, MAX_HORIZON as f64),
    num("mpc.deadline_margin", 0.0, 64.0 * MAX_SAMPLE_PERIOD, "s"),
    int("mpc.input[].horizon", 1.0, MAX_HORIZON as f64),
    num("mpc.input[].du[]", -M, M, ""),
    num("mpc.input[].u[]", -M, M, ""),
    int("mpc.input[].levels", 1.0, MAX_LEVELS as f64),
    num("mpc.track[].reference", -M, M, ""),
    num("mpc.track[].weight", 0.0, M, ""),
    int("mpc.increment[].input", 0.0, 63.0),
    num("mpc.increment[].weight", 0.0, M, ""),
    num("mpc.penalty[].bound", 0.0, M, ""),
    num("mpc.penalty[].weight", 0.0, M, ""),
    int("daemon.servo_priority", 0.0, 99.0),
    int("daemon.optimizer_priority", 0.0, 99.0),
    int("daemon.servo_cpu", 0.0, MAX_CPU),
    int("daemon.optimizer_cpu", 0.0, MAX_CPU),
    int("daemon.optimizer_cpus[]", 0.0, MAX_CPU),
    num(
        "daemon.summary_interval",
        SUMMARY_INTERVAL.0,
        SUMMARY_INTERVAL.1,
        "s",
    ),
    int("daemon.max_generations", 1.0, 1e9),
    num("daemon.optimizer_delay", 0.0, MAX_SIM_DURATION, "s"),
    num("daemon.optimizer_delay_after", 0.0, MAX_SIM_DURATION, "s"),
    num("daemon.fail_optimizer_after", 0.0, MAX_SIM_DURATION, "s"),
    pos("daemon.duration", MAX_RUN_DURATION, "s"),
    int("daemon.max_bad_intervals", 0.0, 1e6),
    pos("daemon.stall_after", LONG, "s"),
    pos("daemon.stall_stop", LONG, "s"),
    pos("daemon.optimizer_duty", MAX_OPTIMIZER_DUTY, ""),
    pos("daemon.optimizer_slice", MAX_OPTIMIZER_SLICE, "s"),
    int("driver.reconnect_attempts", 0.0, 1e6),
    int("driver.sim.counts_per_turn", 1.0, 2_147_483_648.0),
    num("driver.sim.noise", 0.0, MAX_ANGLE, "rad"),
    num("driver.sim.latency", 0.0, MAX_SERVO_PERIOD, "s"),
    pos("driver.sim.board_velocity_tau", LONG, "s"),
    int("driver.odrive.baud", 1200.0, 12e6),
    pos("driver.odrive.timeout", 10.0, "s"),
    pos("driver.odrive.watchdog_timeout", 60.0, "s"),
    pos("driver.odrive.error_poll_period", LONG, "s"),
    int("driver.odrive.tolerated_timeouts", 0.0, 1e6),
    pos("driver.odrive.max_angle", M, ""),
    int("driver.odrive.motor.axis", 0.0, 1.0),
    num("driver.odrive.motor.sign", -M, M, ""),
    num("driver.odrive.motor.offset", -M, M, ""),
    pos("driver.odrive.motor.gear", M, ""),
    int("driver.odrive.coordinate[].axis", 0.0, 1.0),
    num("driver.odrive.coordinate[].sign", -M, M, ""),
    num("driver.odrive.coordinate[].offset", -M, M, ""),
    pos("driver.odrive.coordinate[].gear", M, ""),
];

impl KeyRange {
    /// The range in words: `an integer in [1, 64]`, `a number > 0 and ≤ 3600 s`.
    pub fn words(&self) -> String {
        let g = crate::readable::exact;
        let unit = if self.unit.is_empty() {
            String::new()
        } else {
            format!(" {}", self.unit)
        };
        let what = if self.integer {
            "an integer"
        } else {
            "a number"
        };
        if self.above_min {
            format!("{what} > {} and ≤ {}{unit}", g(self.min), g(self.max))
        } else {
            format!("{what} in [{}, {}]{unit}", g(self.min), g(self.max))
        }
    }

    /// What `v` is against this range: `None` for a value that is not a number, else
    /// accepted, or refused with the range in words and the value as the file wrote it.
    pub(crate) fn refusal(&self, v: &DeValue<'_>) -> Option<Result<(), String>> {
        let (value, is_integer) = number(v)?;
        if self.holds(value) && (is_integer || !self.integer) {
            return Some(Ok(()));
        }
        let shown = match v {
            DeValue::Integer(i) => i.to_string(),
            DeValue::Float(f) => f.as_str().to_string(),
            _ => String::new(),
        };
        let finite = if value.is_finite() { "" } else { "finite: " };
        Some(Err(format!(
            "must be {finite}{}, got {}",
            self.words(),
            ConfigError::quote(&shown)
        )))
    }

    fn holds(&self, v: f64) -> bool {
        let low = if self.above_min {
            v > self.min
        } else {
            v >= self.min
        };
        v.is_finite() && low && v <= self.max
    }
}

/// A number as the file wrote it: `Some((value, is_integer))`, `None` for any other value.
pub(crate) fn number(v: &DeValue<'_>) -> Option<(f64, bool)> {
    match v {
        DeValue::Integer(i) => {
            // Beyond i64 the deserializer refuses it itself; here it only has to be huge.
            let v = i64::from_str_radix(i.as_str(), i.radix())
                .map(|v| v as f64)
                .unwrap_or(f64::MAX);
            Some((v, true))
        }
        DeValue::Float(f) => Some((f.as_str().parse().unwrap_or(f64::NAN), false)),
        _ => None,
    }
}

/// Every numeric key: [`RANGES`], and each of `optimizers`' own (`mpc.<name>.<key>`,
/// checked where their tables are read) after `[mpc]`'s.
pub fn all(optimizers: &crate::mpc::Optimizers) -> Vec<KeyRange> {
    let own = optimizers.iter().flat_map(|o| {
        o.keys.iter().filter_map(move |k| {
            Some(KeyRange {
                key: Cow::Owned(format!("mpc.{}.{}", o.name, k.name)),
                ..super::mpc::key_range(k)?
            })
        })
    });
    let at = RANGES
        .iter()
        .position(|r| r.key.starts_with("mpc.input"))
        .unwrap_or(RANGES.len());
    RANGES[..at]
        .iter()
        .cloned()
        .chain(own)
        .chain(RANGES[at..].iter().cloned())
        .collect()
}

/// Checks every key of [`RANGES`] that the file gives.
pub(super) fn check(src: &Source<'_>) -> Result<(), ConfigError> {
    let Some(doc) = src.document() else {
        return Ok(()); // a syntax error: the parser reports it
    };
    for r in RANGES {
        let parts: Vec<&str> = r.key.split('.').collect();
        walk_table(doc, &parts, String::new(), &mut |key, span, v| {
            // A wrong type (`None`): the deserializer names it.
            match r.refusal(v) {
                Some(Err(message)) => Err(src.error(Some(span), &key, message)),
                _ => Ok(()),
            }
        })?;
    }
    Ok(())
}

type Visit<'v> = dyn FnMut(String, Range<usize>, &DeValue<'_>) -> Result<(), ConfigError> + 'v;

fn join(path: &str, key: &str) -> String {
    let key = if key.contains('.') || key.is_empty() {
        format!("\"{key}\"")
    } else {
        key.to_string()
    };
    if path.is_empty() {
        key
    } else {
        format!("{path}.{key}")
    }
}

fn walk_table(
    t: &DeTable<'_>,
    parts: &[&str],
    path: String,
    visit: &mut Visit<'_>,
) -> Result<(), ConfigError> {
    let Some((part, rest)) = parts.split_first() else {
        return Ok(());
    };
    let (name, arrays) = match part.find('[') {
        Some(i) => (&part[..i], part[i..].matches("[]").count()),
        None => (*part, 0),
    };
    for (k, v) in t.iter() {
        if name == "*" || k.get_ref() == name {
            let here = join(&path, k.get_ref());
            walk_value(v.get_ref(), v.span(), arrays, rest, here, visit)?;
        }
    }
    Ok(())
}

fn walk_value(
    v: &DeValue<'_>,
    span: Range<usize>,
    arrays: usize,
    rest: &[&str],
    path: String,
    visit: &mut Visit<'_>,
) -> Result<(), ConfigError> {
    if arrays > 0 {
        if let DeValue::Array(a) = v {
            for (i, e) in a.iter().enumerate() {
                let here = format!("{path}[{i}]");
                walk_value(e.get_ref(), e.span(), arrays - 1, rest, here, visit)?;
            }
        }
        return Ok(());
    }
    match (rest.is_empty(), v) {
        (true, _) => visit(path, span, v),
        (false, DeValue::Table(t)) => walk_table(t, rest, path, visit),
        _ => Ok(()),
    }
}

/// The reference's table of ranges, one row per key, in [`RANGES`] order.
pub fn markdown() -> String {
    let mut out = String::from("| key | range |\n|---|---|\n");
    for r in all(&crate::mpc::builtin()) {
        out.push_str(&format!("| `{}` | {} |\n", r.key, r.words()));
    }
    out
}
