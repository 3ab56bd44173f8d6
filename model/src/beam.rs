//! Plant 1: the flexible beam with a tip pendulum (chapter eq. 4-5 and 24), full and
//! reduced (eq. 6), with the parameters and corrections of `shared/spec/plants.md`.

use nalgebra::{Matrix2, Vector2};

use crate::{sgn, Model};

/// Physical parameters of plant 1 (SI). Defaults are Table 1 / Table 7.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamParams {
    /// Beam tip mass M (kg).
    pub big_m: f64,
    /// Pendulum mass m (kg).
    pub m: f64,
    /// Beam length L (m).
    pub big_l: f64,
    /// Pendulum length l (m).
    pub l: f64,
    /// Beam stiffness K1 (N·m/rad).
    pub k1: f64,
    /// Beam damping C1 (N·m·s/rad).
    pub c1d: f64,
    /// Pendulum damping C2 (N·m·s/rad).
    pub c2d: f64,
    /// Coulomb friction on the motor, Ccou (N·m). Zero in the chapter's model.
    pub c_cou: f64,
}

impl Default for BeamParams {
    fn default() -> Self {
        BeamParams {
            big_m: 0.689,
            m: 0.070,
            big_l: 1.000,
            l: 0.086,
            k1: 25.3,
            c1d: 0.008,
            c2d: 0.050,
            c_cou: 0.0,
        }
    }
}

impl BeamParams {
    /// Inertia matrix B(φ) of eq. 5.
    pub fn mass_matrix(&self, phi: f64) -> Matrix2<f64> {
        let (b11, b12, b22) = self.mass_entries(phi.cos());
        Matrix2::new(b11, b12, b12, b22)
    }

    #[inline]
    pub(crate) fn mass_entries(&self, cos_phi: f64) -> (f64, f64, f64) {
        let p = self;
        let mll = p.m * p.l * p.big_l;
        let ml2 = p.m * p.l * p.l;
        let b11 = (p.big_m + p.m) * p.big_l * p.big_l + ml2 - 2.0 * mll * cos_phi;
        let b12 = ml2 - mll * cos_phi;
        (b11, b12, ml2)
    }

    /// First row of C(q, q̇): Coriolis, stiffness and beam damping.
    #[inline]
    pub(crate) fn c1(&self, theta: f64, sin_phi: f64, theta_dot: f64, phi_dot: f64) -> f64 {
        let mll = self.m * self.l * self.big_l;
        2.0 * mll * phi_dot * theta_dot * sin_phi
            + mll * phi_dot * phi_dot * sin_phi
            + self.k1 * theta
            + self.c1d * theta_dot
    }

    /// ∂C1/∂(θ, φ, θ̇, φ̇), given sin φ and cos φ.
    #[inline]
    fn c1_partials(&self, s: f64, c: f64, thd: f64, phd: f64) -> [f64; 4] {
        let mll = self.m * self.l * self.big_l;
        [
            self.k1,
            (2.0 * mll * phd * thd + mll * phd * phd) * c,
            2.0 * mll * phd * s + self.c1d,
            2.0 * mll * thd * s + 2.0 * mll * phd * s,
        ]
    }
}

/// The full plant 1, state `[θ, φ, θ̇, φ̇]`, input the motor torque τ (N·m).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BeamPendulum {
    /// Parameters of this instance.
    pub params: BeamParams,
}

impl BeamPendulum {
    /// θ̈, φ̈ from the state with sin φ, cos φ given (shared by the scalar derivative and
    /// the lanes of `lanes.rs`, so both do the same arithmetic).
    #[inline]
    pub(crate) fn accelerations(
        &self,
        theta: f64,
        s: f64,
        c: f64,
        thd: f64,
        phd: f64,
        u: f64,
    ) -> (f64, f64) {
        let p = &self.params;
        let (b11, b12, b22) = p.mass_entries(c);
        let mll = p.m * p.l * p.big_l;
        let c1 = p.c1(theta, s, thd, phd);
        let c2 = -mll * thd * thd * s + p.c2d * phd + p.c_cou * sgn(phd);
        let (r1, r2) = (-c1, u - c2);
        // B is symmetric positive definite for every φ (a test checks it), so the closed
        // form 2x2 solve never divides by zero; it is also the cheapest in a rollout.
        let det = b11 * b22 - b12 * b12;
        ((b22 * r1 - b12 * r2) / det, (b11 * r2 - b12 * r1) / det)
    }

    /// A plant with the given parameters.
    pub fn new(params: BeamParams) -> Self {
        BeamPendulum { params }
    }
}

pub(crate) const BEAM_STATES: [&str; 4] = ["theta", "phi", "theta_dot", "phi_dot"];
const BEAM_UNITS: [&str; 4] = ["rad", "rad", "rad/s", "rad/s"];

impl Model for BeamPendulum {
    fn name(&self) -> &str {
        "beam"
    }
    fn state_names(&self) -> &[&'static str] {
        &BEAM_STATES
    }
    fn input_names(&self) -> &[&'static str] {
        &["u"]
    }
    fn state_units(&self) -> &[&'static str] {
        &BEAM_UNITS
    }
    fn input_units(&self) -> &[&'static str] {
        &["N·m"]
    }
    fn dof(&self) -> usize {
        2
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        let (s, c) = x[1].sin_cos();
        let (a, b) = self.accelerations(x[0], s, c, x[2], x[3], u[0]);
        dx[0] = x[2];
        dx[1] = x[3];
        dx[2] = a;
        dx[3] = b;
    }
    fn derivative_vjp(
        &self,
        x: &[f64],
        u: &[f64],
        v: &[f64],
        gx: &mut [f64],
        gu: &mut [f64],
    ) -> bool {
        // q̈ = B(φ)⁻¹ (τ − C): for an adjoint w of q̈, μ = B⁻¹ w (B is symmetric) and
        // wᵀ ∂q̈/∂z = μᵀ (∂τ/∂z − ∂C/∂z − ∂B/∂z q̈).
        let p = &self.params;
        let (s, c) = x[1].sin_cos();
        let (a, b) = self.accelerations(x[0], s, c, x[2], x[3], u[0]);
        let (b11, b12, b22) = p.mass_entries(c);
        let mll = p.m * p.l * p.big_l;
        let det = b11 * b22 - b12 * b12;
        let (w1, w2) = (v[2], v[3]);
        let mu1 = (b22 * w1 - b12 * w2) / det;
        let mu2 = (b11 * w2 - b12 * w1) / det;
        let dc1 = p.c1_partials(s, c, x[2], x[3]);
        // C2 = −mll θ̇² sin φ + C2d φ̇ + Ccou sgn(φ̇); the sign's subgradient is zero.
        let dc2 = [0.0, -mll * x[2] * x[2] * c, -2.0 * mll * x[2] * s, p.c2d];
        // ∂B/∂φ: b11' = 2 mll sin φ, b12' = mll sin φ, b22' = 0.
        let (db11, db12) = (2.0 * mll * s, mll * s);
        // dx[0] = θ̇ and dx[1] = φ̇ pass their adjoints to the rates.
        gx[0] += -mu1 * dc1[0] - mu2 * dc2[0];
        gx[1] += -mu1 * (dc1[1] + db11 * a + db12 * b) - mu2 * (dc2[1] + db12 * a);
        gx[2] += v[0] - mu1 * dc1[2] - mu2 * dc2[2];
        gx[3] += v[1] - mu1 * dc1[3] - mu2 * dc2[3];
        gu[0] += mu2;
        true
    }
    fn energy(&self, x: &[f64]) -> Option<f64> {
        let b = self.params.mass_matrix(x[1]);
        let qd = Vector2::new(x[2], x[3]);
        Some(0.5 * qd.dot(&(b * qd)) + 0.5 * self.params.k1 * x[0] * x[0])
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(*self)
    }
    fn builtin(&self) -> Option<crate::Builtin> {
        Some(crate::Builtin::Beam(*self))
    }
}

/// The reduced plant 1 of eq. 6, the MBPC prediction model: the pendulum is assumed to
/// track φ_d exactly. State `[θ, φ_d, θ̇, φ̇_d]` (named like the full plant's so that
/// telemetry columns line up), input φ̈_d (rad/s²).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BeamReduced {
    /// Parameters of this instance.
    pub params: BeamParams,
}

impl BeamReduced {
    /// θ̈ from the state and the input φ̈_d, with sin φ, cos φ given (shared with the
    /// lanes of `lanes.rs`).
    #[inline]
    pub(crate) fn theta_accel(
        &self,
        theta: f64,
        s: f64,
        c: f64,
        thd: f64,
        phd: f64,
        u: f64,
    ) -> f64 {
        let p = &self.params;
        let (b11, b12, _) = p.mass_entries(c);
        let c1 = p.c1(theta, s, thd, phd);
        -(b12 * u + c1) / b11
    }

    /// A reduced model with the given parameters.
    pub fn new(params: BeamParams) -> Self {
        BeamReduced { params }
    }
}

impl Model for BeamReduced {
    fn name(&self) -> &str {
        "beam-reduced"
    }
    fn state_names(&self) -> &[&'static str] {
        &BEAM_STATES
    }
    fn input_names(&self) -> &[&'static str] {
        &["phi_dd"]
    }
    fn state_units(&self) -> &[&'static str] {
        &BEAM_UNITS
    }
    fn input_units(&self) -> &[&'static str] {
        &["rad/s²"]
    }
    fn dof(&self) -> usize {
        2
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        let (s, c) = x[1].sin_cos();
        dx[0] = x[2];
        dx[1] = x[3];
        dx[2] = self.theta_accel(x[0], s, c, x[2], x[3], u[0]);
        dx[3] = u[0];
    }
    fn derivative_vjp(
        &self,
        x: &[f64],
        u: &[f64],
        v: &[f64],
        gx: &mut [f64],
        gu: &mut [f64],
    ) -> bool {
        // b11 θ̈ = −C1 − b12 φ̈_d: with μ = w / b11 for the adjoint w of θ̈,
        // w ∂θ̈/∂z = −μ (∂C1/∂z + ∂b12/∂z φ̈_d + ∂b11/∂z θ̈).
        let p = &self.params;
        let (s, c) = x[1].sin_cos();
        let a = self.theta_accel(x[0], s, c, x[2], x[3], u[0]);
        let (b11, b12, _) = p.mass_entries(c);
        let mll = p.m * p.l * p.big_l;
        let mu = v[2] / b11;
        let dc1 = p.c1_partials(s, c, x[2], x[3]);
        let (db11, db12) = (2.0 * mll * s, mll * s);
        gx[0] += -mu * dc1[0];
        gx[1] += -mu * (dc1[1] + db12 * u[0] + db11 * a);
        gx[2] += v[0] - mu * dc1[2];
        gx[3] += v[1] - mu * dc1[3];
        gu[0] += -mu * b12 + v[3];
        true
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(*self)
    }
    fn builtin(&self) -> Option<crate::Builtin> {
        Some(crate::Builtin::BeamReduced(*self))
    }
}
