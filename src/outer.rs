//! The outer controller: what the servo's setpoint is at each T_s sample.
//!
//! The servo runs the inner law every T_servo; at each T_s boundary the loop asks the
//! [`Outer`] controller for the setpoint to hold until the next one. `free`, `pd` and
//! `excitation` (a random binary signal for `evompc identify`) are here; the MPC (`mpc::receding::MpcOuter`) implements the same trait. What a
//! controller wants logged it reports as a [`Notice`], which the loop forwards.

use evompc_drivers::{Measurement, MAX_AXES};

use crate::servo::{ReferenceMode, Servo, Setpoint};

/// The safe outer law the plan-health policy falls back to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SafeLaw {
    /// Hold the PD references still (a direct law holds its last values).
    #[default]
    Hold,
    /// The inner PD loops alone, regulating to a reference of zero (needs a PD law).
    Pd,
    /// The plant's safe command (zero torque on a motor; `"safe"` in a file).
    ZeroTorque,
    /// Stop the run safely (the safe command, disarm) with its own exit code.
    Stop,
}

impl SafeLaw {
    /// Name in logs and the stats JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            SafeLaw::Hold => "hold",
            SafeLaw::Pd => "pd",
            SafeLaw::ZeroTorque => "zero-torque",
            SafeLaw::Stop => "stop",
        }
    }
}

/// Why the MPC's plan did not take effect as scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissKind {
    /// A plan arrived after its first new sample had been played; it was discarded.
    LatePlan,
    /// The optimizer was still busy at an interval boundary; that interval was skipped.
    OptimizerBusy,
    /// No plan covered the sample: the safe action took over.
    PlanExhausted,
}

impl MissKind {
    /// Name used in the deadline-miss log.
    pub fn as_str(self) -> &'static str {
        match self {
            MissKind::LatePlan => "late_plan",
            MissKind::OptimizerBusy => "optimizer_busy",
            MissKind::PlanExhausted => "plan_exhausted",
        }
    }
}

/// Something an outer controller reports; fixed-size, so it can travel through the
/// preallocated event ring.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Notice {
    /// A plan reached the servo.
    Plan {
        /// Interval boundary sample it was planned at.
        k: u64,
        /// Whether it took effect (else it came late).
        accepted: bool,
        /// Deadline minus arrival (ns); negative when late; 0 on the virtual clock.
        slack_ns: i64,
        /// Generations done.
        generations: u32,
        /// Rollouts done.
        rollouts: u32,
        /// Best J.
        cost: f64,
    },
    /// A deadline miss of the MPC.
    Miss {
        /// What kind.
        kind: MissKind,
        /// Time since start (s).
        t: f64,
        /// Sample index.
        sample: u64,
        /// Interval index (sample / H).
        interval: u64,
        /// Lateness (ns), where one applies.
        lateness_ns: i64,
        /// Generations of the plan involved.
        generations: u32,
    },
    /// The plan-health policy handed control to a safe law (an alarm).
    Fallback {
        /// Time (s).
        t: f64,
        /// Sample index.
        sample: u64,
        /// Consecutive intervals without an on-time plan.
        bad_intervals: u32,
        /// The law now in force.
        law: SafeLaw,
    },
}

/// An outer controller, called once per T_s.
pub trait Outer: Send {
    /// How the servo interprets this controller's setpoints.
    fn reference_mode(&self) -> ReferenceMode {
        ReferenceMode::Hold
    }
    /// The loop starts on the wall clock: sample 0 is at monotonic time `origin_ns`.
    /// Never called on the virtual clock.
    fn start(&mut self, _origin_ns: i64) {}
    /// The setpoint for sample `k` at time `t`, given the measurement and the servo's
    /// state (filtered rates, references) at that instant. Must not allocate.
    fn sample(&mut self, k: u64, t: f64, meas: &Measurement, servo: &Servo) -> Setpoint;
    /// Whether the controller asks the loop to stop safely (the plan-health "stop").
    fn halt(&self) -> bool {
        false
    }
    /// Names of extra telemetry columns this controller reports.
    fn columns(&self) -> Vec<String> {
        Vec::new()
    }
    /// Pushes the values of the extra columns for the last sample, in
    /// [`Outer::columns`] order. Must not allocate (it runs in the servo tick).
    fn values(&self, _push: &mut dyn FnMut(f64)) {}
    /// A notice to log; the loop drains these after every sample.
    fn take_notice(&mut self) -> Option<Notice> {
        None
    }
    /// The loop lost its timeline at sample `k` (the servo was stalled, or the link was
    /// reopened): whatever was planned before is stale. A controller that plans drops it
    /// and reports [`Outer::synced`] false until it has a plan realigned after `k`.
    fn resync(&mut self, _k: u64) {}
    /// Whether the setpoints are again based on a state measured after the last
    /// [`Outer::resync`]; until then the loop commands the safe command.
    fn synced(&self) -> bool {
        true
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

/// `[controller] kind = "excitation"`: a pseudo-random binary signal on every input, for
/// a run to identify a model from.
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationSpec {
    /// The level the signal steps around: torques, or the PD loops' references.
    pub offset: Vec<f64>,
    /// Its amplitude per input (the signal is offset ± amplitude).
    pub amplitude: Vec<f64>,
    /// Samples each level is held at least; every hold the sign is drawn afresh.
    pub hold: u64,
    /// Seed of the sign sequence (the run's seed).
    pub seed: u64,
}

/// A random binary signal: each input's sign is drawn every `hold` samples, from a
/// generator seeded by the run, so the run is repeatable.
#[derive(Debug)]
pub struct Excitation {
    spec: ExcitationSpec,
    state: u64,
    values: [f64; MAX_AXES],
}

impl Excitation {
    /// The signal `spec` describes, at its first sample.
    pub fn new(spec: &ExcitationSpec) -> Self {
        Excitation {
            spec: spec.clone(),
            state: spec.seed ^ 0x9E37_79B9_7F4A_7C15,
            values: [0.0; MAX_AXES],
        }
    }

    /// splitmix64: a new sign bit per input and hold, without allocation.
    fn next(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

impl Outer for Excitation {
    fn sample(&mut self, k: u64, _: f64, _: &Measurement, _: &Servo) -> Setpoint {
        if k % self.spec.hold.max(1) == 0 {
            for i in 0..self.spec.amplitude.len().min(MAX_AXES) {
                let sign = if self.next() >> 63 == 1 { 1.0 } else { -1.0 };
                let offset = self.spec.offset.get(i).copied().unwrap_or(0.0);
                self.values[i] = offset + sign * self.spec.amplitude[i];
            }
        }
        Setpoint::Values(self.values)
    }
}
