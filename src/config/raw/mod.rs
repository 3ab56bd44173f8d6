//! The raw configuration: what the TOML file says, parsed by serde, nothing inferred.
//!
//! Every struct denies unknown keys and every leaf that has a range is a checked newtype,
//! so the TOML deserializer itself reports unknown keys, wrong types and out-of-range
//! values with the line and key. Checks that relate several keys happen in
//! [`super::Config::from_raw`], which gets the positions it needs from [`Spanned`].

use std::collections::BTreeMap;

use serde::Deserialize;
use toml::Spanned;

/// A domain enum's TOML spelling: a serde twin of `$domain` with the same variants (and
/// serde attributes such as aliases) and the conversion to it, so that the domain carries
/// no serde and the file's words live only here.
macro_rules! spelled {
    ($(#[$doc:meta])* $name:ident => $($domain:ident)::+
        { $($(#[$vattr:meta])* $v:ident),+ $(,)? } $(default $d:ident)?) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
        #[serde(rename_all = "kebab-case")]
        pub enum $name {
            $($(#[$vattr])* $v),+
        }

        impl From<$name> for $($domain)::+ {
            fn from(r: $name) -> Self {
                match r {
                    $($name::$v => Self::$v),+
                }
            }
        }

        $(impl Default for $name {
            fn default() -> Self {
                $name::$d
            }
        })?
    };
}

spelled!(
    /// `[mpc] horizon`.
    HorizonKind => crate::mpc::HorizonKind { Extend, Pinned } default Extend
);
spelled!(
    /// `[mpc] setpoint`.
    SetpointKind => crate::mpc::SetpointKind { Hold, Acceleration } default Hold
);
spelled!(
    /// `[mpc] feedback`.
    FeedbackKind => crate::mpc::FeedbackKind { Realign, OutputCorrection } default Realign
);
/// A source in `[mpc] realign` (the estimator's needs the state's index there, so the
/// conversion is `config::mpc`'s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RealignSource {
    /// The driver's position or rate.
    Measured,
    /// The velocity filter.
    Filter,
    /// The PD's commanded reference.
    Reference,
    /// The state estimator.
    Estimator,
}
spelled!(
    /// `[daemon] on_plan_exhausted`.
    ExhaustedAction => crate::mpc::ExhaustedAction {
        Hold,
        /// The plant's safe command (`"safe"`; the name is a motor's).
        #[serde(alias = "safe")]
        ZeroTorque
    } default Hold
);
spelled!(
    /// `[daemon] fallback`.
    SafeLaw => crate::outer::SafeLaw {
        Hold,
        Pd,
        /// The plant's safe command (`"safe"`; the name is a motor's).
        #[serde(alias = "safe")]
        ZeroTorque,
        Stop
    }
);
spelled!(
    /// `[servo.velocity] source`.
    VelocitySource => crate::servo::VelocitySource {
        #[serde(alias = "plant", alias = "board")]
        Measured,
        Filter,
        Estimator,
    }
);
spelled!(
    /// `[daemon] optimizer_policy`.
    RtPolicy => crate::rt::RtPolicy { Fifo, Rr } default Fifo
);

macro_rules! checked_f64 {
    ($(#[$doc:meta])* $name:ident, $ok:expr, $what:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
        #[serde(try_from = "f64")]
        pub struct $name(pub f64);

        impl TryFrom<f64> for $name {
            type Error = String;
            fn try_from(v: f64) -> Result<Self, String> {
                let ok: fn(f64) -> bool = $ok;
                if v.is_finite() && ok(v) {
                    Ok($name(v))
                } else {
                    Err(format!(concat!("must be ", $what, ", got {}"), v))
                }
            }
        }
    };
}

checked_f64!(
    /// A finite number > 0.
    Positive, |v| v > 0.0, "a finite number > 0"
);
checked_f64!(
    /// A finite number ≥ 0.
    NonNegative, |v| v >= 0.0, "a finite number >= 0"
);
checked_f64!(
    /// Any finite number.
    Finite, |_| true, "finite"
);

mod daemon;
mod driver;
mod mpc;

pub use daemon::RawDaemon;
pub use driver::{DriverKind, Fallback, OnFault, RawChannel, RawDriver, RawOdrive, SlowLink};
pub use mpc::{NormKind, RawInput, RawInputRef, RawMpc, RawReference};

/// The whole file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConfig {
    /// The simulated plant (used by `driver = "sim"`).
    pub plant: RawPlant,
    /// The prediction model of the MPC.
    pub model: Option<RawPlant>,
    /// Servo and sample periods.
    pub timing: RawTiming,
    /// The inner loop.
    #[serde(default)]
    pub servo: RawServo,
    /// The outer controller.
    pub controller: RawController,
    /// The control task: what the error is measured against.
    pub task: Option<RawTask>,
    /// The driver.
    #[serde(default)]
    pub driver: RawDriver,
    /// Log and telemetry paths.
    #[serde(default)]
    pub logging: RawLogging,
    /// Run length and seed.
    #[serde(default)]
    pub run: RawRun,
    /// The MPC (`controller.kind = "mpc"`).
    pub mpc: Option<Spanned<RawMpc>>,
    /// The real-time daemon.
    #[serde(default)]
    pub daemon: RawDaemon,
    /// The operator's console (off without the table).
    pub console: Option<Spanned<RawConsole>>,
    /// The state estimator beside the velocity filters.
    pub estimator: Option<Spanned<RawEstimator>>,
}

/// `[estimator] kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum EstimatorKind {
    /// The velocity filters alone.
    #[default]
    Filters,
    /// An extended Kalman filter.
    Ekf,
}

/// `[estimator] model`: which of the file's models the filter predicts with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum EstimatorModel {
    /// `[plant]`: the file's full model of the rig.
    #[default]
    Plant,
    /// `[model]`: the MPC's prediction model.
    Model,
}

/// `[estimator]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEstimator {
    /// Filters or an EKF.
    #[serde(default)]
    pub kind: EstimatorKind,
    /// The model the EKF predicts with.
    pub model: Option<Spanned<EstimatorModel>>,
    /// Longest RK4 sub-step of its prediction (s).
    pub substep: Option<Spanned<Positive>>,
    /// Process noise spectral density per state name (unit²/s).
    pub process_noise: Option<Spanned<BTreeMap<String, NonNegative>>>,
    /// Measurement noise variance per coordinate name (unit²).
    pub measurement_noise: Option<Spanned<BTreeMap<String, Positive>>>,
    /// Initial variance per state name (unit²).
    pub initial_variance: Option<Spanned<BTreeMap<String, Positive>>>,
    /// Bound on the normalised innovation squared.
    pub gate: Option<Spanned<Positive>>,
    /// Consecutive ticks outside the gate that make a divergence.
    pub gate_ticks: Option<Spanned<u32>>,
    /// Bound on every variance.
    pub max_variance: Option<Spanned<Positive>>,
    /// Seconds the consumers read the filters after a divergence.
    pub holdoff: Option<Spanned<NonNegative>>,
}

/// `[console]`: the daemon's live endpoint.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConsole {
    /// `host:port`, or a Unix socket path (starting with `/` or `.`).
    pub listen: Spanned<String>,
    /// Listen on an address other than loopback.
    #[serde(default)]
    pub remote: bool,
    /// File holding the token that tuning needs; without it the console is read-only.
    pub token_file: Option<Spanned<String>>,
    /// Most streaming clients at once.
    pub max_clients: Option<Spanned<u32>>,
    /// How long the console stays up after the run stopped (s), so that open pages get
    /// the stop and the final figures.
    pub linger: Option<Spanned<f64>>,
    /// The keys that may be tuned, each with its limits `[min, max]`.
    pub tune: Option<BTreeMap<String, Spanned<[Finite; 2]>>>,
}

/// `[plant]` or `[model]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPlant {
    /// Which registered plant ([`super::plants::Registry`]).
    pub kind: Spanned<String>,
    /// Longest RK4 sub-step (s).
    pub substep: Option<Positive>,
    /// Initial state by state name; unnamed entries start at 0.
    pub initial: Option<Spanned<BTreeMap<String, Finite>>>,
    /// The parameters handed to the plant's constructor.
    pub params: Option<toml::Table>,
    /// The beams' parameters under their older table name (`[plant.beam]`).
    pub beam: Option<toml::Table>,
    /// The arm's parameters under their older table name (`[plant.arm]`).
    pub arm: Option<toml::Table>,
}

/// `[timing]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTiming {
    /// T_servo (s).
    pub servo_period: Positive,
    /// T_s (s), an integer multiple of T_servo; defaults to T_servo.
    pub sample_period: Option<Spanned<Positive>>,
}

/// The inner law.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum LawKind {
    /// The setpoint is the torque.
    #[default]
    None,
    /// One PD per actuator on a measured coordinate.
    Pd,
}

/// `[servo]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawServo {
    /// The inner law.
    #[serde(default)]
    pub law: LawKind,
    /// `[[servo.pd]]`, one per actuator, in actuator order.
    #[serde(default)]
    pub pd: Vec<Spanned<RawPd>>,
    /// The velocity filters.
    pub velocity: Option<RawVelocity>,
    /// Actuator limits.
    pub limits: Option<RawLimits>,
}

/// `[[servo.pd]]`: τ = kp (r − y) + kd (ṙ − ẏ).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPd {
    /// The measured state y, by name ("theta", "phi", "h2").
    pub channel: Spanned<String>,
    /// Proportional gain (N·m/rad).
    pub kp: Finite,
    /// Derivative gain (N·m·s/rad).
    pub kd: Finite,
    /// Where ẏ comes from; defaults to `[servo.velocity].source`.
    pub velocity: Option<VelocitySource>,
}

/// `[servo.velocity]`: v(k) = a v(k−1) + b (x(k) − x(k−1)).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawVelocity {
    /// Default source for the loops.
    pub source: Option<VelocitySource>,
    /// Filter time constant τf (s); a = exp(−T/τf), b = (1 − a)/T.
    pub tau: Option<Positive>,
    /// Explicit filter pole a (with b).
    pub a: Option<Spanned<Finite>>,
    /// Explicit filter gain b (with a).
    pub b: Option<Spanned<Finite>>,
}

/// `[servo.limits]`, per actuator: arrays in actuator order, or one table per input by
/// the plant's input name (`force = { amplitude = 15.0, rate = 500.0 }`).
#[derive(Debug, Deserialize)]
pub struct RawLimits {
    /// |u_i| ≤ torque_i (the input's unit; N·m for the built-in plants).
    pub torque: Option<Spanned<Vec<Positive>>>,
    /// |du_i/dt| ≤ rate_i (the input's unit per second).
    pub rate: Option<Spanned<Vec<Positive>>>,
    /// Every other key: an input's name (checked against the plant, so a misspelt key is
    /// still an error).
    #[serde(flatten)]
    pub by_input: BTreeMap<String, toml::Value>,
}

/// Which outer controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// Zero torque.
    Free,
    /// The inner law with a constant reference.
    Pd,
    /// The evolutionary MPC of `[mpc]`.
    Mpc,
    /// A random binary signal on the inputs, to identify a model from the run.
    Excitation,
}

/// `[controller]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawController {
    /// Which controller.
    pub kind: Spanned<ControllerKind>,
    /// Constant references of the PD loops (rad), for `kind = "pd"`; default 0. For
    /// `kind = "excitation"`, the level the signal steps around.
    pub reference: Option<Spanned<Vec<Finite>>>,
    /// `kind = "excitation"`: the signal's amplitude per input.
    pub amplitude: Option<Spanned<Vec<Positive>>>,
    /// `kind = "excitation"`: the least time a level is held (s), a multiple of T_s.
    pub hold: Option<Spanned<Positive>>,
}

/// The control task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TaskKind {
    /// Drive one coordinate to a target.
    Regulate,
    /// Plant 2's rectangle (plants.md, eq. 28 corrected).
    Rectangle,
}

/// `[task]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTask {
    /// Which task.
    pub kind: TaskKind,
    /// For `regulate`: the coordinate, by state name.
    pub channel: Option<Spanned<String>>,
    /// For `regulate`: the target (rad).
    pub target: Option<Finite>,
}

/// `[logging]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawLogging {
    /// Telemetry CSV path (the command line's `--telemetry` wins).
    pub telemetry: Option<String>,
}

/// `[run]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRun {
    /// Run length (s) when the command line gives none.
    pub duration: Option<Positive>,
    /// Seed of every random choice (EA, sensor noise).
    pub seed: Option<u64>,
}
