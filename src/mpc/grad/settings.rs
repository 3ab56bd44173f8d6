//! The gradient optimizer's settings (`[mpc.grad]`): the step, the differences, the
//! nonmonotone memory, with their checks; and its registration's parts: the keys of the
//! table, their reader, what the program asks of the settings.

use crate::mpc::problem::{Problem, ProblemError};
use crate::mpc::registry::{Key, SettingError, Settings, Tables, MAX_MAGNITUDE};
use crate::mpc::search::Optimizer;

/// Longest nonmonotone memory.
pub const MAX_MEMORY: usize = 16;

/// How the derivatives are taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Derivatives {
    /// Exact (reverse mode) where the model provides its vector–Jacobian product,
    /// forward differences otherwise.
    #[default]
    Auto,
    /// Forward differences always (for comparison with the exact gradient).
    Differences,
}

/// Step-size and difference settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradSettings {
    /// Forward-difference step, as a fraction of each block's increment range.
    pub fd_step: f64,
    /// First trial step of an interval, as a fraction of the increment range along the
    /// normalised (max-norm) descent direction; later steps are spectral.
    pub initial_step: f64,
    /// Step shrink factor per backtrack.
    pub shrink: f64,
    /// Backtracks per cycle.
    pub max_backtracks: u32,
    /// Armijo sufficient-decrease constant.
    pub armijo: f64,
    /// Steps of memory of the nonmonotone acceptance (1: monotone).
    pub memory: u32,
    /// Exact or differenced derivatives.
    pub derivatives: Derivatives,
    /// The exact gradient's rounding of the tracking terms' |e|, as a fraction of Ē*
    /// ([`Problem::gradient_smoothed`]; 0: the plain subgradient).
    pub smoothing: f64,
}

impl Default for GradSettings {
    fn default() -> Self {
        GradSettings {
            fd_step: 1e-4,
            initial_step: 0.5,
            shrink: 0.5,
            max_backtracks: 8,
            armijo: 1e-4,
            memory: 5,
            derivatives: Derivatives::Auto,
            smoothing: 0.5,
        }
    }
}

impl GradSettings {
    /// Whether the settings are usable.
    pub fn check(&self) -> Result<(), String> {
        if self.memory == 0 || self.memory as usize > MAX_MEMORY {
            return Err(format!("memory must be 1..={MAX_MEMORY}"));
        }
        Ok(())
    }
}

/// `[mpc.grad]`'s keys.
pub const KEYS: &[Key] = &[
    Key::positive("fd_step", 1.0),
    Key::positive("initial_step", MAX_MAGNITUDE),
    Key::number("shrink", 0.0, 1.0),
    Key::integer("max_backtracks", 0.0, 100.0),
    Key::integer("memory", 0.0, 1000.0),
    Key::number("smoothing", 0.0, MAX_MAGNITUDE),
    Key::choice("derivatives", &["auto", "differences"]),
];

impl GradSettings {
    /// `[mpc.grad]` over the defaults.
    pub fn read(tables: &dyn Tables) -> Result<Self, SettingError> {
        let t = tables.table("grad");
        let d = GradSettings::default();
        let g = GradSettings {
            fd_step: t.number("fd_step").unwrap_or(d.fd_step),
            initial_step: t.number("initial_step").unwrap_or(d.initial_step),
            shrink: t.number("shrink").unwrap_or(d.shrink),
            max_backtracks: t
                .number("max_backtracks")
                .map_or(d.max_backtracks, |v| v as u32),
            memory: t.number("memory").map_or(d.memory, |v| v as u32),
            smoothing: t.number("smoothing").unwrap_or(d.smoothing),
            derivatives: match t.word("derivatives") {
                Some("differences") => Derivatives::Differences,
                _ => Derivatives::Auto,
            },
            ..d
        };
        g.check().map_err(|m| t.error("memory", m))?;
        Ok(g)
    }

    /// Rollouts of one step for `genes` decision variables: forward differences, one
    /// rollout per variable, plus the line search.
    pub fn step_rollouts(&self, genes: f64) -> f64 {
        genes + 2.0 + f64::from(self.max_backtracks)
    }
}

impl Settings for GradSettings {
    fn build(&self, problem: &Problem, _seed: u64) -> Result<Box<dyn Optimizer>, ProblemError> {
        Ok(Box::new(super::Grad::new(problem, *self)))
    }
    fn no_islands(&self) -> Option<&'static str> {
        Some("the gradient optimizer is deterministic, so every island would find the same point")
    }
    fn rollouts_per_cycle(&self, genes: f64) -> f64 {
        self.step_rollouts(genes)
    }
    fn memory(&self, genes: f64) -> (f64, &'static str) {
        // A handful of f64 vectors of all genes.
        (8.0 * 8.0 * genes, "mpc.input[0].horizon")
    }
    fn boxed_clone(&self) -> Box<dyn Settings> {
        Box::new(*self)
    }
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
