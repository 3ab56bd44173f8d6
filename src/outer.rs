//! The outer controller: what the servo's setpoint is at each T_s sample.
//!
//! The servo runs the inner law every T_servo; at each T_s boundary the loop asks the
//! [`Outer`] controller for the setpoint to hold until the next one. `free` and `pd` are
//! here; the MPC implements the same trait.

use evompc_drivers::{Measurement, MAX_AXES};

use crate::config::{Config, ControllerSpec};
use crate::mpc::controller::MpcController;
use crate::mpc::problem::ProblemError;
use crate::servo::{ReferenceMode, Servo, Setpoint};
use crate::telemetry::Row;

/// An outer controller, called once per T_s.
pub trait Outer: Send {
    /// How the servo interprets this controller's setpoints.
    fn reference_mode(&self) -> ReferenceMode {
        ReferenceMode::Hold
    }
    /// The setpoint for sample `k` at time `t`, given the measurement and the servo's
    /// state (filtered rates, references) at that instant.
    fn sample(&mut self, k: u64, t: f64, meas: &Measurement, servo: &Servo) -> Setpoint;
    /// Names of extra telemetry columns this controller reports.
    fn columns(&self) -> Vec<String> {
        Vec::new()
    }
    /// Appends the values of the extra columns for the last sample, in
    /// [`Outer::columns`] order. Must not allocate (it runs in the servo tick).
    fn values(&self, _row: &mut Row) {}
    /// An event the controller wants logged (the daemon's deadline misses); the servo
    /// loop drains these after every sample.
    fn take_event(&mut self) -> Option<crate::daemon::events::Event> {
        None
    }
}

/// Zero torque.
#[derive(Debug, Default)]
pub struct Free;

impl Outer for Free {
    fn sample(&mut self, _: u64, _: f64, _: &Measurement, _: &Servo) -> Setpoint {
        Setpoint::Off
    }
}

/// Constant references for the PD loops.
#[derive(Debug)]
pub struct ConstantReference {
    values: [f64; MAX_AXES],
}

impl ConstantReference {
    /// Holds `reference` (one value per loop).
    pub fn new(reference: &[f64]) -> Self {
        let mut values = [0.0; MAX_AXES];
        let n = reference.len().min(MAX_AXES);
        values[..n].copy_from_slice(&reference[..n]);
        ConstantReference { values }
    }
}

impl Outer for ConstantReference {
    fn sample(&mut self, _: u64, _: f64, _: &Measurement, _: &Servo) -> Setpoint {
        Setpoint::Values(self.values)
    }
}

/// The outer controller a configuration asks for.
pub fn from_config(cfg: &Config) -> Result<Box<dyn Outer>, ProblemError> {
    Ok(match &cfg.controller {
        ControllerSpec::Free => Box::new(Free),
        ControllerSpec::Pd { reference } => Box::new(ConstantReference::new(reference)),
        ControllerSpec::Mpc(spec) => Box::new(MpcController::new(cfg, spec)?),
    })
}
