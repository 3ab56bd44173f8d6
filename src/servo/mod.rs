//! The inner loop that runs every servo period: velocity filters, the setpoint held from
//! the outer controller (zero-order hold per T_s), the inner law, then amplitude and rate
//! saturation.
//!
//! Beside the filters, where `[estimator]` asks for one, an extended Kalman filter
//! ([`estimator`]) estimates the state at the same rate.
//!
//! Invariant: after [`Servo::new`] a [`Servo::tick`] never allocates, blocks, or does I/O;
//! it is the real-time hot path of the daemon and the same code the simulator runs.

pub mod estimator;

use evompc_drivers::{Command, Measurement, MAX_AXES};

use estimator::{Ekf, EstimatorFault, EstimatorSpec};

/// Where a loop's rate comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VelocitySource {
    /// The driver's own rate (the board's estimate; the simulated plant's true rate).
    Measured,
    /// The dirty-derivative filter of eq. 26-27 on the measured position.
    Filter,
    /// The state estimator (`[estimator]`): the extended Kalman filter's rate, the
    /// filter's before it has one and while it recovers from a divergence.
    Estimator,
}

/// One inner PD loop, on actuator `i` for the `i`-th entry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PdSpec {
    /// Index of the measured coordinate.
    pub channel: usize,
    /// Proportional gain.
    pub kp: f64,
    /// Derivative gain.
    pub kd: f64,
    /// Where the rate comes from.
    pub velocity: VelocitySource,
}

/// The inner law.
#[derive(Debug, Clone, PartialEq)]
pub enum LawSpec {
    /// The setpoint is the torque.
    Direct,
    /// One PD per actuator.
    Pd(Vec<PdSpec>),
}

/// The dirty-derivative filter coefficients at the servo period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterSpec {
    /// Pole a.
    pub a: f64,
    /// Gain b (1/s).
    pub b: f64,
    /// The time constant, when the filter was given by one (so it can be re-discretised
    /// for a longer step after an overrun).
    pub tau: Option<f64>,
}

impl FilterSpec {
    /// The filter s/(τ s + 1) discretised at period `t`: a = exp(−T/τ), b = (1 − a)/T.
    pub fn from_tau(tau: f64, t: f64) -> Self {
        let a = (-t / tau).exp();
        FilterSpec {
            a,
            b: (1.0 - a) / t,
            tau: Some(tau),
        }
    }
}

/// Servo loop settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ServoSpec {
    /// The inner law.
    pub law: LawSpec,
    /// Velocity filter.
    pub filter: FilterSpec,
    /// Default velocity source.
    pub velocity: VelocitySource,
    /// Lowest command per actuator, in the input's unit (−∞ without a bound).
    pub u_min: Vec<f64>,
    /// Highest command per actuator (+∞ without a bound).
    pub u_max: Vec<f64>,
    /// |du_i/dt| bounds (the input's unit per second), one per actuator.
    pub rate_limit: Vec<Option<f64>>,
    /// The plant's safe command per actuator ([`evompc_model::Model::safe_input`]):
    /// what a free servo, a recovery, a fault and a stop command.
    pub safe: Vec<f64>,
    /// The state estimator beside the filters.
    pub estimator: EstimatorSpec,
}

/// The dirty-derivative filter v(k) = a·v(k−1) + b·(x(k) − x(k−1)) on every coordinate.
#[derive(Debug, Clone)]
pub struct VelocityFilter {
    a: f64,
    b: f64,
    tau: Option<f64>,
    period: f64,
    prev: [f64; MAX_AXES],
    v: [f64; MAX_AXES],
    primed: bool,
}

impl VelocityFilter {
    /// A filter with the given coefficients for steps of `period`, at rest.
    pub fn new(spec: FilterSpec, period: f64) -> Self {
        VelocityFilter {
            a: spec.a,
            b: spec.b,
            tau: spec.tau,
            period,
            prev: [0.0; MAX_AXES],
            v: [0.0; MAX_AXES],
            primed: false,
        }
    }

    /// Feeds one sample of the positions; returns the filtered rates.
    pub fn update(&mut self, pos: &[f64]) -> &[f64; MAX_AXES] {
        self.update_after(pos, 1)
    }

    /// Feeds a sample taken `steps` periods after the previous one (more than one after
    /// an overrun skipped cycles): a time-constant filter is re-discretised for the longer
    /// step, so the estimate does not spike by the number of skipped cycles.
    pub fn update_after(&mut self, pos: &[f64], steps: u32) -> &[f64; MAX_AXES] {
        let (a, b) = match (self.tau, steps) {
            (Some(tau), s) if s > 1 => {
                let dt = self.period * f64::from(s);
                let a = (-dt / tau).exp();
                (a, (1.0 - a) / dt)
            }
            _ => (self.a, self.b),
        };
        let n = pos.len().min(MAX_AXES);
        if !self.primed {
            // The first sample has no predecessor; starting from it (not from 0) avoids a
            // spurious velocity kick when the rig is not at the origin.
            self.prev[..n].copy_from_slice(&pos[..n]);
            self.primed = true;
        }
        for i in 0..n {
            self.v[i] = a * self.v[i] + b * (pos[i] - self.prev[i]);
            self.prev[i] = pos[i];
        }
        &self.v
    }

    /// The current estimates.
    pub fn rates(&self) -> &[f64; MAX_AXES] {
        &self.v
    }
}

/// How the setpoint of a PD loop evolves between outer samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceMode {
    /// The setpoint is the reference r, held; ṙ = 0 (the reference shaper, a fixed PD).
    Hold,
    /// The setpoint is r̈, held; r and ṙ are integrated at the servo rate (the MBPC's φ̈_d).
    Acceleration,
}

/// What the outer controller asks of the servo for the current sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Zero torque (free response, or a safe state).
    Off,
    /// One value per actuator: the torque for a direct law, the reference (or its
    /// acceleration) for a PD law.
    Values([f64; MAX_AXES]),
    /// Hold where we are: a PD loop keeps its reference r still (ṙ = 0, no further
    /// integration); a direct law keeps its last values. The daemon's "hold" safe action.
    Freeze,
    /// The PD loops regulate to these references (ṙ = 0) whatever the reference mode: the
    /// inner PD alone, the plan-health "pd" fallback. A direct law commands zero.
    Regulate([f64; MAX_AXES]),
}

/// What one tick produced, for telemetry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOutput {
    /// The saturated command sent to the driver.
    pub command: Command,
    /// The PD references r in force during this tick.
    pub reference: [f64; MAX_AXES],
    /// The PD reference rates ṙ in force during this tick.
    pub reference_rate: [f64; MAX_AXES],
}

/// The servo loop's state.
#[derive(Debug, Clone)]
pub struct Servo {
    period: f64,
    inputs: usize,
    law: LawSpec,
    mode: ReferenceMode,
    filter: VelocityFilter,
    ekf: Option<Ekf>,
    u_min: [f64; MAX_AXES],
    u_max: [f64; MAX_AXES],
    rate_limit: [f64; MAX_AXES],
    safe: Command,
    setpoint: Setpoint,
    r: [f64; MAX_AXES],
    r_dot: [f64; MAX_AXES],
    last_u: [f64; MAX_AXES],
    last_values: [f64; MAX_AXES],
    accel: [f64; MAX_AXES],
}

impl Servo {
    /// A servo for `inputs` actuators at `period` seconds.
    pub fn new(spec: &ServoSpec, period: f64, inputs: usize, mode: ReferenceMode) -> Self {
        let lim = |v: &[Option<f64>]| {
            let mut out = [f64::INFINITY; MAX_AXES];
            for (o, l) in out.iter_mut().zip(v) {
                *o = l.unwrap_or(f64::INFINITY);
            }
            out
        };
        let bound = |v: &[f64], default: f64| {
            let mut out = [default; MAX_AXES];
            out.iter_mut().zip(v).for_each(|(o, l)| *o = *l);
            out
        };
        let mut safe = Command::zero(inputs.min(MAX_AXES));
        safe.torque
            .iter_mut()
            .zip(&spec.safe)
            .for_each(|(o, v)| *o = *v);
        Servo {
            period,
            inputs,
            law: spec.law.clone(),
            mode,
            filter: VelocityFilter::new(spec.filter, period),
            ekf: match &spec.estimator {
                EstimatorSpec::Filters => None,
                EstimatorSpec::Ekf(e) => Some(Ekf::new(e)),
            },
            u_min: bound(&spec.u_min, f64::NEG_INFINITY),
            u_max: bound(&spec.u_max, f64::INFINITY),
            rate_limit: lim(&spec.rate_limit),
            safe,
            setpoint: Setpoint::Off,
            r: [0.0; MAX_AXES],
            r_dot: [0.0; MAX_AXES],
            last_u: safe.torque,
            last_values: [0.0; MAX_AXES],
            accel: [0.0; MAX_AXES],
        }
    }

    /// The plant's safe command on every actuator (zero torque on a motor).
    pub fn safe_command(&self) -> Command {
        self.safe
    }

    /// Forgets the velocity filters' history (after a reconnect the next sample must not
    /// be differenced against a stale one).
    pub fn reset_filter(&mut self) {
        self.filter.primed = false;
        self.filter.v = [0.0; MAX_AXES];
        if let Some(e) = self.ekf.as_mut() {
            e.reset();
        }
    }

    /// Sets the setpoint held from the next tick on (the zero-order hold of the outer loop).
    pub fn set_setpoint(&mut self, sp: Setpoint) {
        self.setpoint = sp;
    }

    /// The setpoint in force.
    pub fn setpoint(&self) -> Setpoint {
        self.setpoint
    }

    /// Re-initialises the integrated PD references (r, ṙ), e.g. to the measured pendulum
    /// state when the MBPC starts.
    pub fn set_reference_state(&mut self, r: &[f64], r_dot: &[f64]) {
        let n = r.len().min(MAX_AXES);
        self.r[..n].copy_from_slice(&r[..n]);
        let n = r_dot.len().min(MAX_AXES);
        self.r_dot[..n].copy_from_slice(&r_dot[..n]);
    }

    /// The PD reference (r, ṙ) of the loop on coordinate `channel`, or zeros if no loop
    /// acts on it.
    pub fn reference_of_channel(&self, channel: usize) -> (f64, f64) {
        match &self.law {
            LawSpec::Pd(loops) => loops
                .iter()
                .position(|p| p.channel == channel)
                .map(|i| (self.r[i], self.r_dot[i]))
                .unwrap_or((0.0, 0.0)),
            LawSpec::Direct => (0.0, 0.0),
        }
    }

    /// The command of the last tick (after saturation).
    pub fn last_command(&self) -> [f64; MAX_AXES] {
        self.last_u
    }

    /// The filtered rates of the last tick.
    pub fn filtered_rates(&self) -> &[f64; MAX_AXES] {
        self.filter.rates()
    }

    /// The servo period (s).
    pub fn period(&self) -> f64 {
        self.period
    }

    /// The extended Kalman filter, where `[estimator] kind = "ekf"`.
    pub fn ekf(&self) -> Option<&Ekf> {
        self.ekf.as_ref()
    }

    /// The estimator's state `i` where it has a trusted one (see [`Ekf::state`]).
    pub fn estimate(&self, i: usize) -> Option<f64> {
        self.ekf.as_ref().and_then(|e| e.state(i))
    }

    /// The estimator's divergence found since the last call, with the count so far.
    pub fn take_estimator_alarm(&mut self) -> Option<(EstimatorFault, u64)> {
        let e = self.ekf.as_mut()?;
        e.take_alarm().map(|f| (f, e.fallbacks()))
    }

    /// A coordinate's rate from the configured source; the filter stands in where the
    /// driver provides no rates of its own.
    pub fn rate(&self, meas: &Measurement, channel: usize, source: VelocitySource) -> f64 {
        match source {
            VelocitySource::Measured if meas.vel_valid[channel] => meas.vel[channel],
            VelocitySource::Estimator => match self.ekf.as_ref().and_then(|e| e.rate(channel)) {
                Some(v) => v,
                None => self.filter.rates()[channel],
            },
            _ => self.filter.rates()[channel],
        }
    }

    /// One servo period: filter, law, saturation. Never allocates.
    pub fn tick(&mut self, meas: &Measurement) -> TickOutput {
        self.tick_after(meas, 1)
    }

    /// A tick `steps` periods after the previous one (the daemon passes more than one
    /// after an overrun): the filters, the rate limit and the integrated reference all
    /// account for the time that really passed. Never allocates.
    pub fn tick_after(&mut self, meas: &Measurement, steps: u32) -> TickOutput {
        let steps = steps.max(1);
        let dt = self.period * f64::from(steps);
        let channels = meas.channels.min(MAX_AXES);
        self.filter.update_after(&meas.pos[..channels], steps);
        let n = self.inputs;
        if let Some(e) = self.ekf.as_mut() {
            // The command of the last tick is the one that was in force since it.
            e.step(meas, &self.last_u[..n], self.filter.rates(), dt);
        }
        if steps > 1 && self.mode == ReferenceMode::Acceleration {
            // The skipped periods ran under the previous acceleration (zero-order hold).
            let t = self.period * f64::from(steps - 1);
            for i in 0..n {
                self.r[i] += self.r_dot[i] * t + 0.5 * self.accel[i] * t * t;
                self.r_dot[i] += self.accel[i] * t;
            }
        }
        // Neither a frozen nor a regulated reference follows the outer controller's values.
        let frozen = matches!(self.setpoint, Setpoint::Freeze | Setpoint::Regulate(_));
        let values = self.setpoint_values();
        let raw = self.law_output(meas, values, frozen);
        let mut command = self.safe;
        for i in 0..n {
            let max_step = self.rate_limit[i] * dt;
            let stepped = saturate(raw[i], self.last_u[i] - max_step, self.last_u[i] + max_step);
            let u = saturate(stepped, self.u_min[i], self.u_max[i]);
            command.torque[i] = u;
        }
        // A free (Off) servo commands the safe command at once: the rate limit must not
        // delay a stop.
        if values.is_none() {
            command = self.safe;
        }
        self.last_u = command.torque;
        let out = TickOutput {
            command,
            reference: self.r,
            reference_rate: self.r_dot,
        };
        if let (Some(v), ReferenceMode::Acceleration, false) = (values, self.mode, frozen) {
            // Integrate the reference over this tick with the held acceleration (exact for
            // a double integrator, so it equals the model's RK4 of φ̈_d).
            // Integrate over this tick's own period (skipped ones were integrated above).
            let t = self.period;
            for i in 0..n {
                self.r[i] += self.r_dot[i] * t + 0.5 * v[i] * t * t;
                self.r_dot[i] += v[i] * t;
            }
            self.accel = v;
        } else {
            self.accel = [0.0; MAX_AXES];
        }
        out
    }

    /// The outer controller's values this tick reads, with the references they reset:
    /// `None` for a free servo (and a direct law regulating).
    fn setpoint_values(&mut self) -> Option<[f64; MAX_AXES]> {
        let n = self.inputs;
        match self.setpoint {
            Setpoint::Off => None,
            Setpoint::Regulate(r) => {
                if matches!(self.law, LawSpec::Direct) {
                    None
                } else {
                    self.r[..n].copy_from_slice(&r[..n]);
                    self.r_dot[..n].iter_mut().for_each(|x| *x = 0.0);
                    Some(r)
                }
            }
            Setpoint::Values(v) => {
                self.last_values = v;
                Some(v)
            }
            Setpoint::Freeze => {
                self.r_dot[..n].iter_mut().for_each(|x| *x = 0.0);
                Some(self.last_values)
            }
        }
    }

    /// The law's unsaturated command for `values` (zeros without any).
    fn law_output(
        &mut self,
        meas: &Measurement,
        values: Option<[f64; MAX_AXES]>,
        frozen: bool,
    ) -> [f64; MAX_AXES] {
        let n = self.inputs;
        let mut raw = [0.0; MAX_AXES];
        if let Some(v) = values {
            match &self.law {
                LawSpec::Direct => raw[..n].copy_from_slice(&v[..n]),
                LawSpec::Pd(loops) => {
                    if self.mode == ReferenceMode::Hold && !frozen {
                        self.r[..n].copy_from_slice(&v[..n]);
                        self.r_dot[..n].iter_mut().for_each(|x| *x = 0.0);
                    }
                    for (i, pd) in loops.iter().enumerate().take(n) {
                        raw[i] = self.pd(meas, pd, i);
                    }
                }
            }
        }
        raw
    }

    /// A tick while the loop recovers from a stall or a reconnect: the command is the
    /// plant's safe command and each PD reference is re-derived from the measured state, so
    /// that nothing integrated across the gap survives and the law takes over from where
    /// the rig really is once the outer controller has a realigned plan. `steps` as for
    /// [`Servo::tick_after`] (only the filter uses it). Never allocates.
    pub fn tick_recovering(&mut self, meas: &Measurement, steps: u32) -> TickOutput {
        let channels = meas.channels.min(MAX_AXES);
        self.filter
            .update_after(&meas.pos[..channels], steps.max(1));
        let n = self.inputs;
        if let Some(e) = self.ekf.as_mut() {
            // Nothing is propagated across the gap: the estimate restarts from this reading.
            e.reset();
            e.step(
                meas,
                &self.safe.torque[..n],
                self.filter.rates(),
                self.period,
            );
        }
        if let LawSpec::Pd(loops) = &self.law {
            for (i, pd) in loops.iter().enumerate().take(n) {
                self.r[i] = meas.pos[pd.channel];
                self.r_dot[i] = self.rate(meas, pd.channel, pd.velocity);
            }
        }
        self.accel = [0.0; MAX_AXES];
        self.last_u = self.safe.torque;
        TickOutput {
            command: self.safe,
            reference: self.r,
            reference_rate: self.r_dot,
        }
    }

    fn pd(&self, meas: &Measurement, pd: &PdSpec, i: usize) -> f64 {
        let y = meas.pos[pd.channel];
        let y_dot = self.rate(meas, pd.channel, pd.velocity);
        pd.kp * (self.r[i] - y) + pd.kd * (self.r_dot[i] - y_dot)
    }
}

/// `v` limited to [lo, hi]. Unlike `f64::clamp` it never panics: a NaN anywhere comes
/// out as NaN (or `v`), for the caller's non-finite guard to see, since a diverging
/// prediction or a faulty reading must end in a safe stop, not an abort.
pub(crate) fn saturate(v: f64, lo: f64, hi: f64) -> f64 {
    if v < lo {
        lo
    } else if v > hi {
        hi
    } else {
        v
    }
}

#[cfg(test)]
mod tests;
