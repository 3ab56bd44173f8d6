//! The raw configuration: what the TOML file says, parsed by serde, nothing inferred.
//!
//! Every struct denies unknown keys and every leaf that has a range is a checked newtype,
//! so the TOML deserializer itself reports unknown keys, wrong types and out-of-range
//! values with the line and key. Checks that relate several keys happen in
//! [`super::Config::from_raw`], which gets the positions it needs from [`Spanned`].

use std::collections::BTreeMap;

use serde::Deserialize;
use toml::Spanned;

pub use crate::mpc::{
    ExhaustedAction, FeedbackKind, HorizonKind, RealignSource, SafeLaw, SetpointKind,
};
pub use crate::servo::VelocitySource;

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
    /// A probability in [0, 1].
    Probability, |v| (0.0..=1.0).contains(&v), "in [0, 1]"
);
checked_f64!(
    /// Any finite number.
    Finite, |_| true, "finite"
);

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
    /// The keys that may be tuned, each with its limits `[min, max]`.
    pub tune: Option<BTreeMap<String, Spanned<[Finite; 2]>>>,
}

/// `[plant]` or `[model]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPlant {
    /// Which registered plant ([`crate::plants::Registry`]).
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
    /// The measured coordinate y, by state name ("theta", "phi").
    pub channel: String,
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
}

/// `[controller]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawController {
    /// Which controller.
    pub kind: Spanned<ControllerKind>,
    /// Constant references of the PD loops (rad), for `kind = "pd"`; default 0.
    pub reference: Option<Spanned<Vec<Finite>>>,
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

/// Which driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    /// The simulated driver playing `[plant]`.
    #[default]
    Sim,
    /// An ODrive board over its ASCII protocol.
    Odrive,
}

/// What to use when the configured board cannot be opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Fallback {
    /// Nothing: a missing board is an error.
    #[default]
    None,
    /// The simulated driver, with a loud warning.
    Sim,
}

/// What a driver fault at run time does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum OnFault {
    /// Safe stop, flush, exit non-zero.
    #[default]
    Exit,
    /// Safe stop, then reopen and re-arm with exponential backoff.
    Reconnect,
}

/// `[driver]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDriver {
    /// Which driver.
    #[serde(default)]
    pub kind: DriverKind,
    /// Fallback when the board cannot be opened at start.
    #[serde(default)]
    pub fallback: Fallback,
    /// What a driver fault at run time does.
    pub on_fault: Option<Spanned<OnFault>>,
    /// Reconnect attempts before giving up (with `on_fault = "reconnect"`).
    pub reconnect_attempts: Option<u32>,
    /// What to do when the board's measured round trip does not fit the servo period.
    #[serde(default)]
    pub slow_link: SlowLink,
    /// `[driver.odrive]`.
    pub odrive: Option<Spanned<RawOdrive>>,
    /// `[driver.sim]`: what real hardware adds to the simulated driver.
    pub sim: Option<RawSimRealism>,
}

/// A link too slow for the configured servo period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SlowLink {
    /// Refuse to start (exit 1), naming the round trip and the shortest period that fits.
    #[default]
    Refuse,
    /// Warn once and run at the configured period: the overruns are counted and logged.
    Run,
    /// Run at the shortest period the link allows that divides T_s, the configuration
    /// derived again at that period (or refused if it cannot be).
    SlowDown,
}

/// `[driver.sim]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSimRealism {
    /// Encoder counts per turn.
    pub counts_per_turn: Option<u32>,
    /// Position noise standard deviation (rad).
    pub noise: Option<NonNegative>,
    /// Read latency (s).
    pub latency: Option<NonNegative>,
    /// Board-like velocity estimate with this time constant (s).
    pub board_velocity_tau: Option<Positive>,
}

/// One board-to-plant mapping.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawChannel {
    /// Board axis, 0 or 1.
    pub axis: u8,
    /// +1 or −1 (default +1).
    pub sign: Option<Finite>,
    /// Offset added after scaling (rad, default 0).
    pub offset: Option<Finite>,
    /// Encoder turns per joint turn (default 1).
    pub gear: Option<Positive>,
}

/// `[driver.odrive]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawOdrive {
    /// Serial device.
    pub port: String,
    /// Baud (UART; ignored by USB).
    pub baud: Option<u32>,
    /// Reply timeout (s).
    pub timeout: Option<Positive>,
    /// Board watchdog timeout (s).
    pub watchdog_timeout: Option<Spanned<Positive>>,
    /// Error poll period (s).
    pub error_poll_period: Option<Positive>,
    /// Consecutive timeouts tolerated.
    pub tolerated_timeouts: Option<u32>,
    /// Largest plausible |angle| (rad).
    pub max_angle: Option<Positive>,
    /// The axis receiving the torque.
    pub motor: RawChannel,
    /// One per plant coordinate, in the plant's order.
    pub coordinate: Vec<RawChannel>,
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

/// Which optimizer runs in the MPC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizerKind {
    /// The chapter's EA.
    #[default]
    Ea,
    /// The projected-gradient baseline.
    Grad,
    /// The EA with gradient refinement of its best candidates.
    Memetic,
    /// Model-predictive path integral (sampling).
    Mppi,
    /// The cross-entropy method (sampling).
    Cem,
}

/// How random chromosomes are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RandomRegionKind {
    /// L0 ± α·L0.
    #[default]
    Adaptive,
    /// 0..=L.
    Full,
}

/// Error norm of a cost term.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum NormKind {
    /// |e|.
    #[default]
    Abs,
    /// e².
    Square,
}

/// `[mpc]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawMpc {
    /// Which optimizer.
    #[serde(default)]
    pub optimizer: OptimizerKind,
    /// Horizon reading.
    #[serde(default)]
    pub horizon: HorizonKind,
    /// H: T_c = H·T_s.
    pub interval: Option<Spanned<u32>>,
    /// K: generations (or gradient steps) per T_c on the virtual clock.
    pub generations: Option<Spanned<u32>>,
    /// At most this many rollouts per T_c (an equal-budget comparison).
    pub rollout_budget: Option<u32>,
    /// Islands searching at once (the island model; 1: the optimizer alone).
    pub threads: Option<Spanned<u32>>,
    /// Evaluate the EA's candidates in batches with the vectorised sin/cos.
    pub batch: Option<Spanned<bool>>,
    /// How the servo reads the sequence.
    #[serde(default)]
    pub setpoint: SetpointKind,
    /// First prediction sample included in the cost sums.
    pub cost_from: Option<u32>,
    /// Close the inner PD (with saturation) around the model in the prediction.
    #[serde(default)]
    pub predict_inner: bool,
    /// Realignment or output-error correction.
    #[serde(default)]
    pub feedback: FeedbackKind,
    /// Realignment source per model state.
    pub realign: Option<Spanned<BTreeMap<String, RealignSource>>>,
    /// Wall-clock margin before the end of T_c at which the daemon stops the search (s).
    pub deadline_margin: Option<NonNegative>,
    /// EA settings.
    pub ea: Option<RawEa>,
    /// Gradient settings.
    pub grad: Option<RawGrad>,
    /// Memetic settings.
    pub memetic: Option<RawMemetic>,
    /// MPPI settings.
    pub mppi: Option<RawSampling>,
    /// CEM settings.
    pub cem: Option<RawSampling>,
    /// One block per model input.
    #[serde(default)]
    pub input: Vec<Spanned<RawInput>>,
    /// Tracking terms.
    #[serde(default)]
    pub track: Vec<Spanned<RawTrack>>,
    /// Increment terms.
    #[serde(default)]
    pub increment: Vec<Spanned<RawIncrement>>,
    /// Penalties.
    #[serde(default)]
    pub penalty: Vec<Spanned<RawPenalty>>,
}

/// `[mpc.ea]`; defaults are Table 2's.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEa {
    /// N.
    pub population: Option<u32>,
    /// D.
    pub mating_pool: Option<u32>,
    /// S.
    pub elite: Option<u32>,
    /// S'.
    pub heirs: Option<u32>,
    /// p_m.
    pub p_mutation: Option<Probability>,
    /// p_c.
    pub p_crossover: Option<Probability>,
    /// Δx.
    pub mutation_range: Option<u32>,
    /// σ; omit for α = 1.
    pub sigma: Option<Positive>,
    /// Random chromosomes' region.
    #[serde(default)]
    pub random_region: RandomRegionKind,
}

/// `[mpc.grad]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawGrad {
    /// Forward-difference step (fraction of the increment range).
    pub fd_step: Option<Positive>,
    /// First trial step (fraction of the increment range).
    pub initial_step: Option<Positive>,
    /// Backtracking shrink factor.
    pub shrink: Option<Probability>,
    /// Backtracks per step.
    pub max_backtracks: Option<u32>,
    /// Steps of memory of the nonmonotone acceptance (1: monotone).
    pub memory: Option<u32>,
    /// Rounding of |e| in the exact gradient, as a fraction of Ē* (0: subgradient).
    pub smoothing: Option<NonNegative>,
    /// `auto` (exact where the model can) or `differences`.
    #[serde(default)]
    pub derivatives: DerivativesKind,
}

/// How the gradient optimizer takes its derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DerivativesKind {
    /// Exact where the model has a vector–Jacobian product, differences otherwise.
    #[default]
    Auto,
    /// Forward differences always.
    Differences,
}

/// `[mpc.memetic]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawMemetic {
    /// Gradient steps after the K generations, on the virtual clock.
    pub refine_steps: Option<u32>,
    /// Share of a deadline or rollout budget given to the refinement.
    pub refine_share: Option<Probability>,
    /// Distinct EA candidates refined besides the gradient's own heir.
    pub refine_best: Option<u32>,
}

/// `[mpc.mppi]` or `[mpc.cem]`; each key only where its planner reads it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSampling {
    /// Rollouts per round.
    pub samples: Option<u32>,
    /// Initial spread (fraction of the increment range).
    pub noise: Option<Positive>,
    /// CEM's floor on the spread (fraction of the increment range).
    pub min_noise: Option<NonNegative>,
    /// MPPI: λ as a fraction of the round's mean excess cost.
    pub temperature: Option<Positive>,
    /// CEM: samples in the refit.
    pub elite: Option<u32>,
    /// CEM: share of the old fit kept.
    pub smoothing: Option<NonNegative>,
}

/// `[[mpc.input]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawInput {
    /// N_u.
    pub horizon: u32,
    /// [ΔU⁻, ΔU⁺] per sample.
    pub du: [Finite; 2],
    /// [U⁻, U⁺], optional.
    pub u: Option<[Finite; 2]>,
    /// L (default 4000).
    pub levels: Option<u32>,
    /// The model input this block is, by name: checked against the model's order.
    pub name: Option<String>,
}

/// A model input, by index or by the model's name for it.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum RawInputRef {
    /// Position in the model's inputs.
    Index(u32),
    /// The model's name for it (`"force"`).
    Name(String),
}

/// A reference: a number or a named signal.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum RawReference {
    /// A constant.
    Value(f64),
    /// `rectangle-x` or `rectangle-y`.
    Named(String),
}

/// `[[mpc.track]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTrack {
    /// A model state or derived output name.
    pub output: String,
    /// Its reference (default 0).
    pub reference: Option<RawReference>,
    /// α_i (default 1).
    pub weight: Option<NonNegative>,
    /// Norm.
    #[serde(default)]
    pub norm: NormKind,
}

/// `[[mpc.increment]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawIncrement {
    /// The decision block: the model input's index or name.
    pub input: RawInputRef,
    /// β_i.
    pub weight: NonNegative,
    /// Norm.
    #[serde(default)]
    pub norm: NormKind,
}

/// `[[mpc.penalty]]`: γ Σ max(|x| − bound, 0).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPenalty {
    /// Model state name.
    pub state: String,
    /// Bound on its magnitude.
    pub bound: NonNegative,
    /// γ (default 1).
    pub weight: Option<NonNegative>,
}

/// A SCHED_FIFO priority, 0..=99 (0: normal scheduling).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(try_from = "u8")]
pub struct RtPriority(pub u8);

impl TryFrom<u8> for RtPriority {
    type Error = String;
    fn try_from(v: u8) -> Result<Self, String> {
        if v <= 99 {
            Ok(RtPriority(v))
        } else {
            Err(format!(
                "must be a SCHED_FIFO priority in 0..=99 (0: none), got {v}"
            ))
        }
    }
}

/// `[daemon]`: the real-time run.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDaemon {
    /// SCHED_FIFO priority of the servo thread (1..=99); 0 = normal scheduling.
    pub servo_priority: Option<RtPriority>,
    /// SCHED_FIFO priority of the optimizer thread; 0 = normal scheduling.
    pub optimizer_priority: Option<Spanned<RtPriority>>,
    /// CPU to pin the servo thread to.
    pub servo_cpu: Option<usize>,
    /// CPU to pin the optimizer thread to.
    pub optimizer_cpu: Option<usize>,
    /// `mlockall` at start.
    pub lock_memory: Option<bool>,
    /// Safe action when the plan runs out.
    #[serde(default)]
    pub on_plan_exhausted: ExhaustedAction,
    /// Deadline-miss log (JSON lines).
    pub deadline_log: Option<String>,
    /// Seconds between summary lines in the log.
    pub summary_interval: Option<Positive>,
    /// Cap on generations per interval (the deadline stops the search otherwise).
    pub max_generations: Option<u32>,
    /// Test hook: the optimizer sleeps this long (s) before each interval ...
    pub optimizer_delay: Option<NonNegative>,
    /// ... from this time (s) on.
    pub optimizer_delay_after: Option<NonNegative>,
    /// Test hook: the optimizer thread dies (panics) at the first interval from this
    /// time (s) on, to exercise the safe stop on a dead thread.
    pub fail_optimizer_after: Option<NonNegative>,
    /// Stop after this long (s); default: run until a signal.
    pub duration: Option<Positive>,
    /// Scheduling policy of the optimizer thread when it has a priority.
    #[serde(default)]
    pub optimizer_policy: RtPolicy,
    /// CPUs the optimizer thread may run on (a set; `optimizer_cpu` is one CPU).
    pub optimizer_cpus: Option<Spanned<Vec<usize>>>,
    /// Plan health: consecutive intervals without an on-time plan before the fallback
    /// (0 disables the policy).
    pub max_bad_intervals: Option<u32>,
    /// Plan health: the safe law then in force.
    pub fallback: Option<Spanned<SafeLaw>>,
    /// A gap between two servo ticks longer than this (s) is a stall.
    pub stall_after: Option<Spanned<Positive>>,
    /// A gap longer than this (s) stops the run safely.
    pub stall_stop: Option<Spanned<Positive>>,
    /// Share of each optimizer slice a real-time optimizer may compute (0 < d ≤ 0.9).
    pub optimizer_duty: Option<Spanned<Positive>>,
    /// Length of one optimizer slice (s): computing, then yielding the rest.
    pub optimizer_slice: Option<Spanned<Positive>>,
}

/// A real-time scheduling policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RtPolicy {
    /// SCHED_FIFO.
    #[default]
    Fifo,
    /// SCHED_RR.
    Rr,
}
