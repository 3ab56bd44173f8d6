//! Plant models and the fixed-step integrator, shared by the simulated driver (which plays
//! the plant) and the predictor inside the MPC (which plays the model).
//!
//! Both sides depend on this crate and on nothing else of evompc, so there is no cycle:
//! `evompc-drivers` integrates a [`Model`] as the "real" plant, `evompc` integrates another
//! instance (possibly with other parameters: that is how model mismatch is configured) as
//! the prediction model.
//!
//! A model is a continuous-time ODE `ẋ = f(x, u)`. It declares per state whether a
//! sensor measures it and which state is its rate ([`Model::is_measured`],
//! [`Model::rate_of`]), so first-order (a tank's level), mixed and second-order plants are
//! all laid out as they are; [`Layout`] is that declaration checked. The second-order
//! shorthand `[q, q̇, internal…]` with [`Model::dof`] coordinates is the default.
//! Users add their own plant by implementing [`Model`] in their own crate; see
//! `docs/custom-plant.md`.

pub mod arm;
pub mod beam;
pub mod integrate;
pub mod lanes;
pub mod layout;
pub mod linear;

pub use arm::{ArmParams, TwoLinkArm};
pub use beam::{BeamParams, BeamPendulum, BeamReduced};
pub use integrate::{Rk4, Rk4Vjp};
pub use layout::{Layout, LayoutError, MAX_CHANNELS};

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
    /// The second-order shorthand: `x[..dof]` are measured coordinates and
    /// `x[dof..2*dof]` their rates (what [`Model::is_measured`] and [`Model::rate_of`]
    /// default to). A model that declares those itself leaves it at 0.
    fn dof(&self) -> usize {
        0
    }
    /// Whether a sensor measures state `s` (a driver reads one channel per measured state,
    /// in state order). Default: `s < dof()`.
    fn is_measured(&self, s: usize) -> bool {
        s < self.dof()
    }
    /// The state that is the rate of measured state `s`, if the model has one (the
    /// velocity filters estimate it, a PD differentiates with it, realignment sets it).
    /// Default: `dof() + s` for a coordinate, none otherwise.
    fn rate_of(&self, s: usize) -> Option<usize> {
        (s < self.dof()).then(|| self.dof() + s)
    }
    /// The command that is safe on input `i` when nothing controls the plant: faults,
    /// stops and fallbacks hold it. 0 by default (no torque, no flow); a heater may hold
    /// a warm value.
    fn safe_input(&self, _i: usize) -> f64 {
        0.0
    }
    /// Writes `f(x, u)` into `dx`. Slices have exactly the state and input dimensions.
    /// Must not allocate: it runs inside the optimizer's rollouts.
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]);
    /// Names of derived outputs (e.g. the arm's tip position); empty by default.
    fn output_names(&self) -> &[&'static str] {
        &[]
    }
    /// Writes the derived outputs named by [`Model::output_names`] into `out`.
    fn outputs(&self, _x: &[f64], _out: &mut [f64]) {}
    /// The vector–Jacobian product of the derivative at `(x, u)`: adds `vᵀ ∂f/∂x` to `gx`
    /// and `vᵀ ∂f/∂u` to `gu` (`v` has the state dimension) and returns `true`; a model
    /// without it returns `false`, and the optimizers then difference its rollouts
    /// instead. A friction sign or another kink contributes its zero subgradient. Must
    /// not allocate.
    fn derivative_vjp(
        &self,
        _x: &[f64],
        _u: &[f64],
        _v: &[f64],
        _gx: &mut [f64],
        _gu: &mut [f64],
    ) -> bool {
        false
    }
    /// The vector–Jacobian product of [`Model::outputs`] at `x`: adds `vᵀ ∂y/∂x` to `gx`
    /// and returns `true`, or `false` without it (the default, also right for a model with
    /// no derived outputs only if nothing tracks one). Must not allocate.
    fn outputs_vjp(&self, _x: &[f64], _v: &[f64], _gx: &mut [f64]) -> bool {
        false
    }
    /// Units of the state entries, in order (`"rad"`, `"m"`, `"rad/s"`…), for summaries
    /// and errors; empty (no unit printed) by default.
    fn state_units(&self) -> &[&'static str] {
        &[]
    }
    /// Units of the inputs, in order (`"N·m"`, `"N"`…); empty by default.
    fn input_units(&self) -> &[&'static str] {
        &[]
    }
    /// Units of the derived outputs, in order (`"m"` for the arm's tip); empty by default.
    fn output_units(&self) -> &[&'static str] {
        &[]
    }
    /// Whether state `i` is an angle that wraps (a pendulum that may turn over): an error
    /// on it is then measured to the nearest turn, wrapped to (−π, π], in the MPC's cost
    /// and in the task's error. `false` for every state by default; the built-in plants
    /// keep it so (their angles stay within a turn).
    fn is_periodic(&self, _state: usize) -> bool {
        false
    }
    /// Total mechanical energy, where the model defines one (used to check integrators).
    fn energy(&self, _x: &[f64]) -> Option<f64> {
        None
    }
    /// A boxed copy, so that a configured model can be handed to several owners.
    fn boxed_clone(&self) -> Box<dyn Model>;
    /// The built-in model this is, as a concrete value, so that a hot loop (the
    /// optimizer's rollouts) can call it without dynamic dispatch. `None` for a user's
    /// model, which then goes through the trait object. Hidden from the documentation: a
    /// model of one's own leaves it at its default, and the enum is evompc's own.
    #[doc(hidden)]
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

#[doc(hidden)]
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

/// A model as a configuration holds it: a box with an equality. Models carry none of
/// their own; two are equal when they are the same built-in model by value, or have the
/// same name (a configuration compares the parameters beside it).
#[derive(Debug, Clone)]
pub struct BuiltModel(pub Box<dyn Model>);

impl PartialEq for BuiltModel {
    fn eq(&self, other: &Self) -> bool {
        self.0.builtin() == other.0.builtin() && self.0.name() == other.0.name()
    }
}

/// Whether `model` gives vector–Jacobian products of its derivative
/// ([`Model::derivative_vjp`]), probed once at a zero state and input. Allocates: for
/// set-up, not for a hot loop.
pub fn has_derivative_vjp(model: &dyn Model) -> bool {
    let (n, m) = (model.state_dim(), model.input_dim());
    let (zx, zu) = (vec![0.0; n], vec![0.0; m]);
    let (mut gx, mut gu) = (vec![0.0; n], vec![0.0; m]);
    model.derivative_vjp(&zx, &zu, &zx, &mut gx, &mut gu)
}

/// `e` wrapped to (−π, π]: the error on a periodic state ([`Model::is_periodic`]).
#[inline]
pub fn wrap_angle(e: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = (e + PI).rem_euclid(TAU) - PI;
    if r <= -PI {
        PI
    } else {
        r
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

#[cfg(test)]
mod tests {
    use super::wrap_angle;
    use std::f64::consts::{FRAC_PI_2, PI, TAU};

    #[test]
    fn wrap_angle_lands_in_minus_pi_exclusive_to_pi_inclusive() {
        assert_eq!(wrap_angle(0.0), 0.0);
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * FRAC_PI_2) + FRAC_PI_2).abs() < 1e-12);
        assert!((wrap_angle(TAU + 0.1) - 0.1).abs() < 1e-12);
        assert!((wrap_angle(-5.0 * TAU - 0.2) + 0.2).abs() < 1e-9);
        for k in -1000..1000 {
            let w = wrap_angle(f64::from(k) * 0.37);
            assert!(w > -PI && w <= PI, "{k}: {w}");
        }
    }
}
