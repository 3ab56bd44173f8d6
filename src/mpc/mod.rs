//! The evolutionary MPC: the problem ([`problem`]), the chapter's EA ([`ea`]), the
//! gradient baseline ([`grad`]), one interval's planning ([`planner`]) and the
//! receding-horizon controller with intermittent feedback that runs it in the loop
//! ([`receding`]); here, the validated settings ([`MpcSpec`]), the search [`Limits`] and
//! the built-in optimizers' registrations ([`builtin`], the [`registry`]'s entries).
//! The search itself ([`search`]: limits, status, the optimizer trait) is a leaf that the
//! optimizers and planners import; this module only gathers the validated settings.

pub mod ea;
pub mod grad;
pub mod islands;
pub mod memetic;
pub mod planner;
pub mod problem;
pub mod receding;
pub mod registry;
pub mod sampling;
pub mod search;
pub mod threaded;

use evompc_model::Model;

pub use crate::outer::SafeLaw;

use problem::{Cost, InnerPrediction, InputBlock};
pub use registry::{OptimizerSpec, Optimizers};
pub use search::{Limits, Optimizer, Status};

/// The built-in optimizers, one registration each: the chapter's EA, the gradient
/// baseline, the memetic optimizer, and the sampling planners MPPI and CEM.
pub fn builtin() -> Optimizers {
    use ea::EaSettings;
    use grad::GradSettings;
    use memetic::MemeticSettings;
    use sampling::SamplingSettings;
    Optimizers::empty()
        .with("ea", ea::KEYS, EaSettings::read)
        .with("grad", grad::KEYS, GradSettings::read)
        .with("memetic", memetic::KEYS, MemeticSettings::read)
        .with("mppi", sampling::MPPI_KEYS, SamplingSettings::read_mppi)
        .with("cem", sampling::CEM_KEYS, SamplingSettings::read_cem)
}

/// A validated `[mpc]`.
#[derive(Debug, Clone)]
pub struct MpcSpec {
    /// The prediction model.
    pub model: Box<dyn Model>,
    /// Its longest RK4 sub-step (s).
    pub model_substep: f64,
    /// The optimizer.
    pub optimizer: OptimizerSpec,
    /// Horizon reading.
    pub horizon: HorizonKind,
    /// H: the plan is renewed every T_c = H·T_s.
    pub interval: u32,
    /// K per T_c on the virtual clock.
    pub generations: u32,
    /// Rollouts per T_c at most, on either clock.
    pub rollout_budget: Option<u32>,
    /// Islands searching at once (1: the optimizer alone).
    pub threads: usize,
    /// The optimizer evaluates its candidates in batches (`evompc_model::lanes`).
    pub batch: bool,
    /// How the servo reads the sequence.
    pub setpoint: SetpointKind,
    /// Realignment or output correction.
    pub feedback: FeedbackKind,
    /// Source of every model state at realignment.
    pub realign: Vec<RealignSource>,
    /// The prediction model's state layout: which channel each realigned state reads.
    pub layout: evompc_model::Layout,
    /// Decision blocks.
    pub blocks: Vec<InputBlock>,
    /// The terms J sums over the prediction.
    pub cost: Cost,
    /// The inner loop in the prediction, if any.
    pub inner: Option<InnerPrediction>,
    /// Daemon: stop the search this long before the end of T_c (s).
    pub deadline_margin: f64,
    /// What the servo does when no plan covers a sample.
    pub on_exhausted: ExhaustedAction,
    /// When repeated misses hand control to a declared safe law.
    pub health: PlanHealthSpec,
}

impl MpcSpec {
    /// The problem this spec describes at sample period `ts`, batched as `batch` says:
    /// what a planner (and each of its islands) searches.
    pub fn problem(&self, ts: f64) -> Result<problem::Problem, problem::ProblemError> {
        let mut p = problem::Problem::new(
            self.model.clone(),
            self.model_substep,
            ts,
            self.blocks.clone(),
            self.cost.clone(),
            self.inner.clone(),
        )?;
        p.set_batch(self.batch);
        Ok(p)
    }
}

/// How the horizon relates to the committed samples (experiments.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HorizonKind {
    /// The committed H samples are predicted once; candidates cover N_u samples after.
    #[default]
    Extend,
    /// Candidates cover N_u samples from now; their first H genes are the commitment.
    Pinned,
}

/// How the servo reads the MPC's sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SetpointKind {
    /// The value is held: a torque (law none) or a PD reference r_s.
    #[default]
    Hold,
    /// The value is an acceleration r̈ (the MBPC's φ̈_d); the servo integrates r, ṙ.
    Acceleration,
}

/// How measurements enter the model at each interval.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FeedbackKind {
    /// Realign the model state to the measured/estimated state (section 6.2.1).
    #[default]
    Realign,
    /// A parallel model corrected by the current output error (eq. 21).
    OutputCorrection,
}

/// Where one model state is realigned from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RealignSource {
    /// The driver's position, or its rate (the filter's where the driver has none).
    Measured,
    /// The servo's velocity filter (rates only).
    Filter,
    /// The servo's commanded reference r or ṙ of the PD loop on that coordinate.
    Reference,
    /// The state estimator's state of this index (the state of the same name): the
    /// measured value or the filter's rate while it has no trusted estimate (the model's
    /// own prediction for a state that is neither).
    Estimator(usize),
    /// Not realigned: a state nothing measures or estimates keeps the model's own
    /// prediction from the interval before.
    Predicted,
}

/// What the servo does when no plan covers the current sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ExhaustedAction {
    /// Hold the last setpoint (a PD reference stands still).
    #[default]
    Hold,
    /// Command the plant's safe command (zero torque on a motor).
    ZeroTorque,
}

/// The plan-health policy: after `max_bad_intervals` consecutive intervals without an
/// on-time plan (late, skipped because the optimizer was busy, or exhausted), control
/// passes to `fallback` for the rest of the run and an alarm is raised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanHealthSpec {
    /// Consecutive bad intervals tolerated; `None` disables the policy.
    pub max_bad_intervals: Option<u32>,
    /// The law then in force.
    pub fallback: SafeLaw,
}

impl Default for PlanHealthSpec {
    fn default() -> Self {
        PlanHealthSpec {
            max_bad_intervals: None,
            fallback: SafeLaw::Hold,
        }
    }
}
