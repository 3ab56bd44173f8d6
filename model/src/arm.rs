//! Plant 2: the two-link planar arm of chapter eq. 27 / Table 10, with the typo fixes of
//! `shared/spec/plants.md` (C2 = +β6 θ̇² sin φ, β5 with l1²), scalar and on lanes (the
//! optimizer's batched rollouts).

use nalgebra::{Matrix2, Vector2};

use crate::lanes::{sin_cos, LaneModel, Lanes, LANES};
use crate::Model;

/// Physical parameters of plant 2 (SI). Defaults are Table 10.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmParams {
    /// Link 1 length (m).
    pub l1: f64,
    /// Link 2 length (m).
    pub l2: f64,
    /// Distance of link 2's centre of mass from joint 2 (m); the chapter's a2.
    pub b2: f64,
    /// Link 1 inertia about its centre of gravity (kg·m²).
    pub i1: f64,
    /// Link 2 inertia about its centre of gravity (kg·m²).
    pub i2: f64,
    /// Hand inertia (kg·m²).
    pub i3: f64,
    /// Link 2 mass (kg).
    pub m2: f64,
    /// Load mass (kg).
    pub m3: f64,
}

impl Default for ArmParams {
    fn default() -> Self {
        ArmParams {
            l1: 0.4,
            l2: 0.25,
            b2: 0.125,
            i1: 1.6,
            i2: 0.43,
            i3: 0.01,
            m2: 15.0,
            m3: 6.0,
        }
    }
}

impl ArmParams {
    /// The lumped coefficients (β4, β5, β6, β7).
    pub fn betas(&self) -> (f64, f64, f64, f64) {
        let b4 = self.i2 + self.m3 * self.l2 * self.l2;
        let b5 = self.i1 + self.l1 * self.l1 * (self.m2 + self.m3);
        let b6 = self.l1 * (self.b2 * self.m2 + self.l2 * self.m3);
        let b7 = self.i3 + b4;
        (b4, b5, b6, b7)
    }

    /// Inertia matrix M(φ).
    pub fn mass_matrix(&self, phi: f64) -> Matrix2<f64> {
        let (_, b5, b6, b7) = self.betas();
        let c = phi.cos();
        Matrix2::new(b5 + 2.0 * b6 * c + b7, b6 * c + b7, b6 * c + b7, b7)
    }

    /// Tip position (x, y) for joint angles (θ, φ).
    pub fn forward_kinematics(&self, theta: f64, phi: f64) -> (f64, f64) {
        let x = self.l1 * theta.cos() + self.l2 * (theta + phi).cos();
        let y = self.l1 * theta.sin() + self.l2 * (theta + phi).sin();
        (x, y)
    }

    /// Joint angles reaching tip (x, y) with the elbow at φ > 0, or `None` if unreachable.
    pub fn inverse_kinematics(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let r2 = x * x + y * y;
        let c = (r2 - self.l1 * self.l1 - self.l2 * self.l2) / (2.0 * self.l1 * self.l2);
        if !(-1.0..=1.0).contains(&c) {
            return None;
        }
        let phi = c.acos();
        let theta = y.atan2(x) - (self.l2 * phi.sin()).atan2(self.l1 + self.l2 * phi.cos());
        Some((theta, phi))
    }
}

/// The two-link arm, state `[θ, φ, θ̇, φ̇]`, inputs the joint torques `u1, u2` (N·m).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TwoLinkArm {
    /// Parameters of this instance.
    pub params: ArmParams,
}

impl TwoLinkArm {
    /// An arm with the given parameters.
    pub fn new(params: ArmParams) -> Self {
        TwoLinkArm { params }
    }

    /// The terms of q̈ = M(φ)⁻¹ (u − C(q, q̇)) that the derivative and its
    /// vector–Jacobian product share.
    #[inline]
    fn dynamics(&self, x: &[f64], u: &[f64]) -> ArmDynamics {
        let (s, c) = x[1].sin_cos();
        self.dynamics_at(s, c, x[2], x[3], u[0], u[1])
    }

    /// [`TwoLinkArm::dynamics`] from sin φ and cos φ, the rates and the torques: the
    /// arithmetic the scalar path and the lanes share.
    #[inline(always)]
    fn dynamics_at(&self, s: f64, c: f64, thd: f64, phd: f64, u1: f64, u2: f64) -> ArmDynamics {
        let (_, b5, b6, b7) = self.params.betas();
        let m11 = b5 + 2.0 * b6 * c + b7;
        let m12 = b6 * c + b7;
        let m22 = b7;
        let c1 = -b6 * phd * (2.0 * thd + phd) * s;
        let c2 = b6 * thd * thd * s;
        let (r1, r2) = (u1 - c1, u2 - c2);
        let det = m11 * m22 - m12 * m12;
        ArmDynamics {
            s,
            c,
            m: [m11, m12, m22],
            det,
            qdd: [(m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det],
        }
    }
}

impl LaneModel for TwoLinkArm {
    #[inline]
    fn derivative_lanes(&self, x: &[Lanes; 4], u: &[Lanes], dx: &mut [Lanes; 4]) {
        let (s, c) = sin_cos(&x[1]);
        for i in 0..LANES {
            let d = self.dynamics_at(s[i], c[i], x[2][i], x[3][i], u[0][i], u[1][i]);
            dx[0][i] = x[2][i];
            dx[1][i] = x[3][i];
            dx[2][i] = d.qdd[0];
            dx[3][i] = d.qdd[1];
        }
    }

    #[inline]
    fn outputs_lanes(&self, x: &[Lanes; 4], out: &mut [Lanes]) {
        let (l1, l2) = (self.params.l1, self.params.l2);
        let mut sum = [0.0; LANES];
        for i in 0..LANES {
            sum[i] = x[0][i] + x[1][i];
        }
        let ((s1, c1), (s12, c12)) = (sin_cos(&x[0]), sin_cos(&sum));
        for i in 0..LANES {
            out[0][i] = l1 * c1[i] + l2 * c12[i];
            out[1][i] = l1 * s1[i] + l2 * s12[i];
        }
    }
}

/// sin φ, cos φ, the inertia entries m11, m12, m22, det M and q̈ at one point.
struct ArmDynamics {
    s: f64,
    c: f64,
    m: [f64; 3],
    det: f64,
    qdd: [f64; 2],
}

impl Model for TwoLinkArm {
    fn name(&self) -> &str {
        "arm"
    }
    fn state_names(&self) -> &[&'static str] {
        &["theta", "phi", "theta_dot", "phi_dot"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["u1", "u2"]
    }
    fn state_units(&self) -> &[&'static str] {
        &["rad", "rad", "rad/s", "rad/s"]
    }
    fn input_units(&self) -> &[&'static str] {
        &["N·m", "N·m"]
    }
    fn dof(&self) -> usize {
        2
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        let d = self.dynamics(x, u);
        dx[0] = x[2];
        dx[1] = x[3];
        dx[2] = d.qdd[0];
        dx[3] = d.qdd[1];
    }
    fn derivative_vjp(
        &self,
        x: &[f64],
        u: &[f64],
        v: &[f64],
        gx: &mut [f64],
        gu: &mut [f64],
    ) -> bool {
        // q̈ = M(φ)⁻¹ (u − C): μ = M⁻¹ w, wᵀ ∂q̈/∂z = μᵀ (∂u/∂z − ∂C/∂z − ∂M/∂z q̈).
        let b6 = self.params.betas().2;
        let (thd, phd) = (x[2], x[3]);
        let ArmDynamics {
            s,
            c,
            m: [m11, m12, m22],
            det,
            qdd: [a, b],
        } = self.dynamics(x, u);
        let (w1, w2) = (v[2], v[3]);
        let mu1 = (m22 * w1 - m12 * w2) / det;
        let mu2 = (m11 * w2 - m12 * w1) / det;
        // ∂C/∂(φ, θ̇, φ̇); nothing depends on θ.
        let dc1 = [
            -b6 * phd * (2.0 * thd + phd) * c,
            -2.0 * b6 * phd * s,
            -b6 * (2.0 * thd + 2.0 * phd) * s,
        ];
        let dc2 = [b6 * thd * thd * c, 2.0 * b6 * thd * s, 0.0];
        // ∂M/∂φ: m11' = −2 β6 sin φ, m12' = −β6 sin φ, m22' = 0.
        let (dm11, dm12) = (-2.0 * b6 * s, -b6 * s);
        gx[1] += -mu1 * (dc1[0] + dm11 * a + dm12 * b) - mu2 * (dc2[0] + dm12 * a);
        gx[2] += v[0] - mu1 * dc1[1] - mu2 * dc2[1];
        gx[3] += v[1] - mu1 * dc1[2] - mu2 * dc2[2];
        gu[0] += mu1;
        gu[1] += mu2;
        true
    }
    fn output_names(&self) -> &[&'static str] {
        &["x", "y"]
    }
    fn output_units(&self) -> &[&'static str] {
        &["m", "m"]
    }
    fn outputs(&self, x: &[f64], out: &mut [f64]) {
        let (px, py) = self.params.forward_kinematics(x[0], x[1]);
        out[0] = px;
        out[1] = py;
    }
    fn outputs_vjp(&self, x: &[f64], v: &[f64], gx: &mut [f64]) -> bool {
        let p = &self.params;
        let (s1, c1) = x[0].sin_cos();
        let (s12, c12) = (x[0] + x[1]).sin_cos();
        // x = l1 cos θ + l2 cos(θ+φ), y = l1 sin θ + l2 sin(θ+φ).
        gx[0] += v[0] * (-p.l1 * s1 - p.l2 * s12) + v[1] * (p.l1 * c1 + p.l2 * c12);
        gx[1] += v[0] * (-p.l2 * s12) + v[1] * (p.l2 * c12);
        true
    }
    fn energy(&self, x: &[f64]) -> Option<f64> {
        let m = self.params.mass_matrix(x[1]);
        let qd = Vector2::new(x[2], x[3]);
        Some(0.5 * qd.dot(&(m * qd)))
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(*self)
    }
    fn builtin(&self) -> Option<crate::Builtin> {
        Some(crate::Builtin::Arm(*self))
    }
}
