//! The state estimator that runs beside the velocity filters at the servo rate: an
//! extended Kalman filter on a model of the plant, fed with the measured positions and
//! the command applied over the last period. Its estimate feeds the PD's rates and the
//! MPC's realignment where the file asks for `"estimator"`.
//!
//! The filter distrusts itself: an innovation that stays outside its gate, a covariance
//! past its bound or a non-finite value is a divergence. It then restarts from the
//! measured positions and the filters' rates, and for a hold-off period every consumer
//! reads the filters instead, so a wrong model costs the rig the filters' lag, never a
//! lunge. Each divergence raises an alarm the loop reports ([`Ekf::take_alarm`]).
//!
//! Invariant: after [`Ekf::new`] nothing here allocates. The matrices are fixed-size
//! (nalgebra, `MAX_STATES` square), a smaller model using their top-left corner; the rest
//! stays zero because its rows of the transition are the identity and carry no noise.

use evompc_drivers::{Measurement, MAX_AXES};
use evompc_model::{has_derivative_vjp, wrap_angle, BuiltModel, Layout, Model, Rk4};
use nalgebra::{SMatrix, SVector};

/// Most states an estimated model may have (the configuration caps models at this).
pub const MAX_STATES: usize = 2 * MAX_AXES;

type Mat = SMatrix<f64, MAX_STATES, MAX_STATES>;
type Vect = SVector<f64, MAX_STATES>;
type Gain = SMatrix<f64, MAX_STATES, MAX_AXES>;
type Square = SMatrix<f64, MAX_AXES, MAX_AXES>;

/// Which estimator `[estimator] kind` selects.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum EstimatorSpec {
    /// The dirty-derivative filters alone (the chapter's set-up): "estimator" sources read
    /// the measured positions and the filtered rates.
    #[default]
    Filters,
    /// An extended Kalman filter.
    Ekf(EkfSpec),
}

/// The extended Kalman filter's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EkfSpec {
    /// The model it predicts with; its first `dof` states are the measured coordinates.
    pub model: BuiltModel,
    /// Longest RK4 sub-step (s) of the prediction.
    pub substep: f64,
    /// Continuous-time process noise spectral density per state (unit²/s).
    pub process_noise: Vec<f64>,
    /// Measurement noise variance per measured coordinate (unit²).
    pub measurement_noise: Vec<f64>,
    /// Initial variance per state (unit²), also the covariance a restart begins with.
    pub initial_variance: Vec<f64>,
    /// Bound on the normalised innovation squared νᵀS⁻¹ν.
    pub gate: f64,
    /// Consecutive ticks outside the gate that make a divergence.
    pub gate_ticks: u32,
    /// Bound on every variance of the covariance.
    pub max_variance: f64,
    /// Servo ticks the consumers read the filters after a divergence.
    pub holdoff_ticks: u32,
}

/// Why the estimator was found diverged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimatorFault {
    /// The innovation stayed outside its gate.
    Innovation,
    /// A variance passed its bound.
    Covariance,
    /// The estimate or its covariance stopped being finite.
    NonFinite,
}

impl EstimatorFault {
    /// The words for a log line.
    pub fn describe(self) -> &'static str {
        match self {
            EstimatorFault::Innovation => "its innovation stayed outside the gate",
            EstimatorFault::Covariance => "a variance passed [estimator] max_variance",
            EstimatorFault::NonFinite => "its estimate stopped being finite",
        }
    }
}

/// An extended Kalman filter on a [`Model`], stepped once per servo tick.
#[derive(Debug, Clone)]
pub struct Ekf {
    model: Box<dyn Model>,
    rk: Rk4,
    n: usize,
    m: usize,
    substep: f64,
    exact: bool,
    periodic: [bool; MAX_AXES],
    q: Vect,
    r: [f64; MAX_AXES],
    p0: Vect,
    gate: f64,
    gate_ticks: u32,
    max_variance: f64,
    holdoff_ticks: u32,
    layout: Layout,
    x: Vect,
    p: Mat,
    primed: bool,
    outside: u32,
    holdoff: u32,
    fallbacks: u64,
    alarm: Option<EstimatorFault>,
    nis: f64,
}

impl Ekf {
    /// A filter for `spec`, not yet primed (the first tick starts it from the
    /// measurement). The model's coordinates are the measured ones (the configuration
    /// checks that they are the rig's).
    pub fn new(spec: &EkfSpec) -> Self {
        let model = spec.model.0.boxed_clone();
        let n = model.state_dim().min(MAX_STATES);
        // The configuration checked the layout; a model that fails it measures nothing.
        let layout = Layout::of(model.as_ref()).unwrap_or(Layout::second_order(0));
        let m = layout.channels().min(MAX_AXES);
        let mut q = Vect::zeros();
        let mut p0 = Vect::zeros();
        for i in 0..n {
            q[i] = spec.process_noise.get(i).copied().unwrap_or(0.0);
            p0[i] = spec.initial_variance.get(i).copied().unwrap_or(1.0);
        }
        let mut r = [1.0; MAX_AXES];
        let mut periodic = [false; MAX_AXES];
        for i in 0..m {
            r[i] = spec.measurement_noise.get(i).copied().unwrap_or(1e-6);
            periodic[i] = model.is_periodic(layout.state(i));
        }
        let exact = has_derivative_vjp(model.as_ref());
        Ekf {
            layout,
            rk: Rk4::for_model(model.as_ref()),
            model,
            n,
            m,
            substep: spec.substep,
            exact,
            periodic,
            q,
            r,
            p0,
            gate: spec.gate,
            gate_ticks: spec.gate_ticks,
            max_variance: spec.max_variance,
            holdoff_ticks: spec.holdoff_ticks,
            x: Vect::zeros(),
            p: Mat::zeros(),
            primed: false,
            outside: 0,
            holdoff: 0,
            fallbacks: 0,
            alarm: None,
            nis: 0.0,
        }
    }

    /// Whether the Jacobians come from the model's own derivative (vector–Jacobian
    /// products) rather than forward differences.
    pub fn exact_jacobian(&self) -> bool {
        self.exact
    }

    /// Forgets the estimate: the next tick starts again from the measurement (after a
    /// stall or a reconnect nothing is propagated across the gap).
    pub fn reset(&mut self) {
        self.primed = false;
        self.outside = 0;
    }

    /// One servo tick, `dt` seconds after the previous one, under the command `u` that
    /// was in force over it; `rates` are the velocity filters' rates, for a (re)start.
    /// Never allocates.
    pub fn step(&mut self, meas: &Measurement, u: &[f64], rates: &[f64; MAX_AXES], dt: f64) {
        if self.holdoff > 0 {
            self.holdoff -= 1;
        }
        if !self.primed {
            self.restart(meas, rates);
            return;
        }
        self.predict(u, dt);
        self.correct(meas);
        if let Some(fault) = self.diverged() {
            self.fallbacks += 1;
            self.alarm = Some(fault);
            self.holdoff = self.holdoff_ticks;
            self.restart(meas, rates);
        }
    }

    /// The estimate of state `i`, or `None` while the consumers are to read the filters
    /// (before the first tick, and for the hold-off after a divergence).
    pub fn state(&self, i: usize) -> Option<f64> {
        (self.primed && self.holdoff == 0 && i < self.n).then(|| self.x[i])
    }

    /// The estimate of channel `c`'s declared rate, as [`Ekf::state`]; `None` where the
    /// model declares none.
    pub fn rate(&self, c: usize) -> Option<f64> {
        self.state(self.layout.rate(c)?)
    }

    /// The raw estimate (even in a hold-off), for telemetry.
    pub fn estimate(&self) -> &[f64] {
        &self.x.as_slice()[..self.n]
    }

    /// Divergences so far.
    pub fn fallbacks(&self) -> u64 {
        self.fallbacks
    }

    /// The divergence found since the last call, if any.
    pub fn take_alarm(&mut self) -> Option<EstimatorFault> {
        self.alarm.take()
    }

    fn restart(&mut self, meas: &Measurement, rates: &[f64; MAX_AXES]) {
        self.x = Vect::zeros();
        for c in 0..self.m.min(meas.channels) {
            self.x[self.layout.state(c)] = meas.pos[c];
            if let Some(r) = self.layout.rate(c) {
                self.x[r] = rates[c];
            }
        }
        self.p = Mat::from_diagonal(&self.p0);
        self.outside = 0;
        self.nis = 0.0;
        self.primed = true;
    }

    /// x ← RK4(x, u, dt); P ← F P Fᵀ + Q dt with F = I + A dt + (A dt)²/2.
    fn predict(&mut self, u: &[f64], dt: f64) {
        let a = self.jacobian(u) * dt;
        let f = Mat::identity() + a + a * a * 0.5;
        let ni = self.model.input_dim().min(MAX_AXES);
        let x = &mut self.x.as_mut_slice()[..self.n];
        self.rk
            .advance(self.model.as_ref(), x, &u[..ni], dt, self.substep);
        self.p = f * self.p * f.transpose() + Mat::from_diagonal(&(self.q * dt));
    }

    /// The measured positions: x ← x + K ν, Joseph-form covariance.
    fn correct(&mut self, meas: &Measurement) {
        let (n, m) = (self.n, self.m);
        let mut nu = SVector::<f64, MAX_AXES>::zeros();
        let mut s = Square::identity();
        let mut pht = Gain::zeros();
        let l = self.layout;
        for c in 0..m {
            let e = meas.pos[c] - self.x[l.state(c)];
            nu[c] = if self.periodic[c] { wrap_angle(e) } else { e };
            for d in 0..m {
                s[(c, d)] = self.p[(l.state(c), l.state(d))];
            }
            s[(c, c)] += self.r[c];
            for i in 0..n {
                pht[(i, c)] = self.p[(i, l.state(c))];
            }
        }
        let Some(s_inv) = s.try_inverse() else {
            self.nis = f64::INFINITY;
            return;
        };
        let k = pht * s_inv;
        self.nis = (nu.transpose() * s_inv * nu)[(0, 0)];
        self.x += k * nu;
        let mut ikh = Mat::identity();
        for i in 0..n {
            for c in 0..m {
                ikh[(i, l.state(c))] -= k[(i, c)];
            }
        }
        let mut krk = Mat::zeros();
        for i in 0..n {
            for j in 0..n {
                krk[(i, j)] = (0..m).map(|c| k[(i, c)] * self.r[c] * k[(j, c)]).sum();
            }
        }
        let p = ikh * self.p * ikh.transpose() + krk;
        self.p = (p + p.transpose()) * 0.5;
    }

    fn diverged(&mut self) -> Option<EstimatorFault> {
        let finite = self.x.iter().all(|v| v.is_finite()) && self.p.iter().all(|v| v.is_finite());
        if !finite || !self.nis.is_finite() {
            return Some(EstimatorFault::NonFinite);
        }
        if (0..self.n).any(|i| self.p[(i, i)] > self.max_variance) {
            return Some(EstimatorFault::Covariance);
        }
        if self.nis > self.gate {
            self.outside += 1;
        } else {
            self.outside = 0;
        }
        (self.outside > self.gate_ticks).then_some(EstimatorFault::Innovation)
    }

    /// ∂f/∂x at the current estimate: row by row from the model's vector–Jacobian
    /// products where it has them, column by column by forward differences otherwise.
    fn jacobian(&self, u: &[f64]) -> Mat {
        let n = self.n;
        let x = &self.x.as_slice()[..n];
        let mut a = Mat::zeros();
        let mut gu = [0.0; MAX_AXES];
        let ni = self.model.input_dim().min(MAX_AXES);
        if self.exact {
            let mut v = [0.0; MAX_STATES];
            let mut gx = [0.0; MAX_STATES];
            for i in 0..n {
                v[..n].fill(0.0);
                v[i] = 1.0;
                gx[..n].fill(0.0);
                self.model
                    .derivative_vjp(x, &u[..ni], &v[..n], &mut gx[..n], &mut gu[..ni]);
                for j in 0..n {
                    a[(i, j)] = gx[j];
                }
            }
            return a;
        }
        let mut f0 = [0.0; MAX_STATES];
        let mut f1 = [0.0; MAX_STATES];
        let mut xp = [0.0; MAX_STATES];
        xp[..n].copy_from_slice(x);
        self.model.derivative(x, &u[..ni], &mut f0[..n]);
        for j in 0..n {
            let h = 1e-6 * x[j].abs().max(1.0);
            xp[j] = x[j] + h;
            self.model.derivative(&xp[..n], &u[..ni], &mut f1[..n]);
            xp[j] = x[j];
            for i in 0..n {
                a[(i, j)] = (f1[i] - f0[i]) / h;
            }
        }
        a
    }
}

#[cfg(test)]
mod tests;
