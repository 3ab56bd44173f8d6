//! Plant models and the fixed-step integrator, shared by the simulated driver (which plays
//! the plant) and the predictor inside the MPC (which plays the model).
//!
//! Both sides depend on this crate and on nothing else of evompc, so there is no cycle:
//! `evompc-drivers` integrates a [`Model`] as the "real" plant, `evompc` integrates another
//! instance (possibly with other parameters: that is how model mismatch is configured) as
//! the prediction model.
//!
//! A model is a continuous-time ODE `ẋ = f(x, u)` whose state is laid out as
//! `[q, q̇]`: the first [`Model::dof`] entries are the generalised coordinates (what an
//! encoder measures), the next `dof` their rates. Any further entries are internal states.
//! Users add their own plant by implementing [`Model`] in their own crate; see
//! `docs/custom-plant.md`.

pub mod arm;
pub mod beam;
pub mod integrate;
pub mod lanes;
pub mod linear;

pub use arm::{ArmParams, TwoLinkArm};
pub use beam::{BeamParams, BeamPendulum, BeamReduced};
pub use integrate::Rk4;

use std::fmt::Debug;

/// A continuous-time plant or prediction model `ẋ = f(x, u)`.
///
/// Implementations must be pure functions of `(x, u)` (no interior state) so that the same
/// model can be shared by many rollouts and threads; anything stateful (filters, integrator
/// buffers) lives outside, preallocated by the caller.
pub trait Model: Send + Sync + Debug {
    /// Short human name, used in logs and telemetry headers.
    fn name(&self) -> &str;
    /// Names of the state entries, in order; its length is the state dimension.
    /// The telemetry CSV uses these as column names.
    fn state_names(&self) -> &[&'static str];
    /// Names of the inputs, in order; its length is the input dimension.
    fn input_names(&self) -> &[&'static str];
    /// Number of generalised coordinates: `x[..dof]` are positions and `x[dof..2*dof]` their
    /// rates. Must satisfy `2 * dof <= state_dim`.
    fn dof(&self) -> usize;
    /// Writes `f(x, u)` into `dx`. Slices have exactly the state and input dimensions.
    /// Must not allocate: it runs inside the optimizer's rollouts.
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]);
    /// Names of derived outputs (e.g. the arm's tip position); empty by default.
    fn output_names(&self) -> &[&'static str] {
        &[]
    }
    /// Writes the derived outputs named by [`Model::output_names`] into `out`.
    fn outputs(&self, _x: &[f64], _out: &mut [f64]) {}
    /// Total mechanical energy, where the model defines one (used to check integrators).
    fn energy(&self, _x: &[f64]) -> Option<f64> {
        None
    }
    /// A boxed copy, so that a configured model can be handed to several owners.
    fn boxed_clone(&self) -> Box<dyn Model>;
    /// The built-in model this is, as a concrete value, so that a hot loop (the
    /// optimizer's rollouts) can call it without dynamic dispatch. `None` for a user's
    /// model, which then goes through the trait object.
    fn builtin(&self) -> Option<Builtin> {
        None
    }

    /// State dimension.
    fn state_dim(&self) -> usize {
        self.state_names().len()
    }
    /// Input dimension.
    fn input_dim(&self) -> usize {
        self.input_names().len()
    }
}

/// The built-in models by value (they are small and `Copy`): see [`Model::builtin`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Builtin {
    /// Plant 1, full.
    Beam(BeamPendulum),
    /// Plant 1, reduced.
    BeamReduced(BeamReduced),
    /// Plant 2.
    Arm(TwoLinkArm),
}

impl Clone for Box<dyn Model> {
    fn clone(&self) -> Self {
        self.boxed_clone()
    }
}

/// The sign function with `sgn(0) = 0`, as Coulomb friction needs (no torque at rest).
#[inline]
pub fn sgn(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}
