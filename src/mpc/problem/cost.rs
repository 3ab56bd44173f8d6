//! The decision blocks and the cost terms a problem is built from: what a candidate is
//! (integer-coded increments per input) and what it is scored on.

use super::rectangle;

/// One decision block: the increments of one input over its horizon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputBlock {
    /// Samples in the block, N_u.
    pub horizon: usize,
    /// Smallest increment per sample, ΔU⁻.
    pub du_min: f64,
    /// Largest increment per sample, ΔU⁺.
    pub du_max: f64,
    /// Amplitude bounds U⁻, U⁺ (eq. 14/17), if any.
    pub u_bounds: Option<(f64, f64)>,
    /// Quantisation L: genes are integers 0..=L.
    pub levels: u32,
}

impl InputBlock {
    /// Increment resolution Δ_U = |ΔU⁺ − ΔU⁻| / L.
    pub fn resolution(&self) -> f64 {
        (self.du_max - self.du_min).abs() / f64::from(self.levels)
    }
    /// The gene that decodes to the increment closest to zero (L0); L/2 for symmetric
    /// bounds, as the chapter assumes.
    pub fn zero_gene(&self) -> i32 {
        let g = (-self.du_min / self.resolution()).round();
        g.clamp(0.0, f64::from(self.levels)) as i32
    }
    /// Decodes a gene (eq. 9/12).
    #[inline]
    pub fn decode(&self, gene: i32) -> f64 {
        self.du_min + self.resolution() * f64::from(gene)
    }
}

/// What a tracked output is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    /// A model state by index.
    State(usize),
    /// A derived model output by index (e.g. the arm's tip x, y).
    Derived(usize),
}

/// What a tracked output should follow.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference {
    /// A constant.
    Constant(f64),
    /// The x coordinate of plant 2's rectangle at the sample's absolute time.
    RectangleX,
    /// The y coordinate of plant 2's rectangle.
    RectangleY,
}

impl Reference {
    /// The reference at absolute time `t`.
    #[inline]
    pub fn at(&self, t: f64) -> f64 {
        match *self {
            Reference::Constant(c) => c,
            Reference::RectangleX => rectangle(t).0,
            Reference::RectangleY => rectangle(t).1,
        }
    }
}

/// How an error is weighed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Norm {
    /// |e| (the chapter's choice throughout).
    Abs,
    /// e² (eq. 1).
    Square,
}

impl Norm {
    #[inline]
    pub(super) fn apply(self, e: f64) -> f64 {
        match self {
            Norm::Abs => e.abs(),
            Norm::Square => e * e,
        }
    }
}

/// d‖e‖/de: sign(e) for |e| (0 at the kink; e/δ within `width` δ of it), 2e for e².
#[inline]
pub(super) fn norm_slope(norm: Norm, e: f64, width: f64) -> f64 {
    match norm {
        Norm::Abs if width > 0.0 => (e / width).clamp(-1.0, 1.0),
        Norm::Abs if e > 0.0 => 1.0,
        Norm::Abs if e < 0.0 => -1.0,
        Norm::Abs => 0.0,
        Norm::Square => 2.0 * e,
    }
}

/// α_i Σ_j ‖ŷ_i − r_i‖.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackTerm {
    /// The output.
    pub output: Output,
    /// Its reference.
    pub reference: Reference,
    /// Weight α_i.
    pub weight: f64,
    /// How the error is weighed: |e| (the chapter) or e².
    pub norm: Norm,
    /// Whether the error is wrapped to (−π, π] (a periodic state of the model).
    pub wrap: bool,
}

/// β_i Σ_j ‖Δu_i‖.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IncrementTerm {
    /// The decision block.
    pub input: usize,
    /// Weight β_i.
    pub weight: f64,
    /// How the increment is weighed: |Δu| or Δu².
    pub norm: Norm,
}

/// γ_i Σ_j max(h_i, 0) with h_i = |x_state| − bound (eq. 23 / 35).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PenaltyTerm {
    /// Model state index.
    pub state: usize,
    /// Bound on its magnitude.
    pub bound: f64,
    /// Weight γ_i.
    pub weight: f64,
}

/// The cost J = Σ tracking + Σ increments + J1.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cost {
    /// Tracking terms.
    pub track: Vec<TrackTerm>,
    /// Increment terms.
    pub increments: Vec<IncrementTerm>,
    /// State-constraint penalties.
    pub penalties: Vec<PenaltyTerm>,
    /// First prediction sample j that the sums include (0 for the beam's Σ_{j=0}, 1 for
    /// the robot's Σ_{j=1}).
    pub from: usize,
}

impl Cost {
    /// W over `horizon` samples: the tracking terms' weights summed over the samples the
    /// cost counts (`from` to `horizon`); 1 if nothing is tracked.
    pub fn tracking_weight(&self, horizon: usize) -> f64 {
        let samples = (horizon + 1).saturating_sub(self.from) as f64;
        let w: f64 = self.track.iter().map(|t| t.weight).sum::<f64>() * samples;
        if w > 0.0 {
            w
        } else {
            1.0
        }
    }
}
