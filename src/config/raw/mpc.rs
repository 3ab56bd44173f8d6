//! `[mpc]` as the file says it: the optimizer and its tables, the input blocks and the
//! cost terms.

use std::collections::BTreeMap;

use serde::Deserialize;
use toml::Spanned;

use super::{
    FeedbackKind, Finite, HorizonKind, NonNegative, Positive, Probability, RealignSource,
    SetpointKind,
};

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
    /// `[[mpc.penalty]]`: state-constraint penalties.
    #[serde(default)]
    pub penalty: Vec<Spanned<RawPenalty>>,
}

/// `[mpc.ea]`; defaults are Table 2's.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEa {
    /// N: the population size.
    pub population: Option<u32>,
    /// D: the mating pool, the best D of which parents are drawn.
    pub mating_pool: Option<u32>,
    /// S: the elite kept unchanged into the next generation.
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
    /// What α follows.
    #[serde(default)]
    pub adaptation: super::AdaptationKind,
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
    /// N_u: the samples the block decides.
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
    /// `abs` (|e|, the chapter) or `square`.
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
    /// `abs` (|Δu|) or `square`.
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
