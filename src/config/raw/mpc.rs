//! `[mpc]` as the file says it: the optimizer's name, the input blocks and the cost
//! terms (an optimizer's own table is its registration's: `config::mpc::optimizer`).

use std::collections::BTreeMap;

use serde::Deserialize;
use toml::Spanned;

use super::{FeedbackKind, Finite, HorizonKind, NonNegative, RealignSource, SetpointKind};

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
    /// Which optimizer, by its registered name (the EA where absent); its table
    /// `[mpc.<name>]` is read by its registration, not here.
    pub optimizer: Option<Spanned<String>>,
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
