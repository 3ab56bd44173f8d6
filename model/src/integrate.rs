//! Classic fourth-order Runge-Kutta with fixed sub-steps and buffers allocated once.
//!
//! The invariant: after [`Rk4::new`] no call allocates, so the integrator may run inside
//! the servo tick (simulated driver) and inside every optimizer rollout.

use crate::Model;

/// RK4 scratch space for one model's state and input dimension.
#[derive(Debug, Clone)]
pub struct Rk4 {
    k1: Vec<f64>,
    k2: Vec<f64>,
    k3: Vec<f64>,
    k4: Vec<f64>,
    tmp: Vec<f64>,
}

impl Rk4 {
    /// Scratch for a state of dimension `n`.
    pub fn new(n: usize) -> Self {
        Rk4 {
            k1: vec![0.0; n],
            k2: vec![0.0; n],
            k3: vec![0.0; n],
            k4: vec![0.0; n],
            tmp: vec![0.0; n],
        }
    }

    /// Scratch sized for `model`.
    pub fn for_model(model: &dyn Model) -> Self {
        Self::new(model.state_dim())
    }

    /// The state dimension this scratch serves.
    pub fn dim(&self) -> usize {
        self.k1.len()
    }

    /// One RK4 step of length `h` with the input held constant. Generic, so a caller
    /// that knows the model's type gets the derivative inlined (`evompc bench optimizer`'s
    /// plain loop); `&dyn Model` works as before.
    pub fn step<M: Model + ?Sized>(&mut self, model: &M, x: &mut [f64], u: &[f64], h: f64) {
        let n = self.k1.len();
        debug_assert_eq!(x.len(), n);
        model.derivative(x, u, &mut self.k1);
        for i in 0..n {
            self.tmp[i] = x[i] + 0.5 * h * self.k1[i];
        }
        model.derivative(&self.tmp, u, &mut self.k2);
        for i in 0..n {
            self.tmp[i] = x[i] + 0.5 * h * self.k2[i];
        }
        model.derivative(&self.tmp, u, &mut self.k3);
        for i in 0..n {
            self.tmp[i] = x[i] + h * self.k3[i];
        }
        model.derivative(&self.tmp, u, &mut self.k4);
        let h6 = h / 6.0;
        for i in 0..n {
            x[i] += h6 * (self.k1[i] + 2.0 * self.k2[i] + 2.0 * self.k3[i] + self.k4[i]);
        }
    }

    /// Advances `x` by `dt` with the input held (zero-order hold), in equal sub-steps of
    /// at most `max_substep`. Returns the number of sub-steps taken.
    pub fn advance<M: Model + ?Sized>(
        &mut self,
        model: &M,
        x: &mut [f64],
        u: &[f64],
        dt: f64,
        max_substep: f64,
    ) -> usize {
        let n = substeps(dt, max_substep);
        if n == 0 {
            return 0;
        }
        let h = dt / n as f64;
        for _ in 0..n {
            self.step(model, x, u, h);
        }
        n
    }
}

/// How many equal sub-steps of at most `max_substep` cover `dt`.
///
/// The small tolerance keeps `0.04 / 0.001` at 40 sub-steps instead of 41 through
/// floating-point noise.
pub fn substeps(dt: f64, max_substep: f64) -> usize {
    if dt <= 0.0 {
        return 0;
    }
    if max_substep <= 0.0 || !max_substep.is_finite() {
        return 1;
    }
    ((dt / max_substep) - 1e-9).ceil().max(1.0) as usize
}

/// One RK4 step of a state of known size `N`, scratch on the stack: with the model's
/// type known too, the compiler unrolls the stage loops and drops every bounds check.
/// The optimizer's hot path; the same arithmetic, in the same order, as [`Rk4::step`].
#[inline]
pub fn rk4_step_fixed<M: Model + ?Sized, const N: usize>(
    model: &M,
    x: &mut [f64; N],
    u: &[f64],
    h: f64,
) {
    let (mut k1, mut k2, mut k3, mut k4, mut tmp) =
        ([0.0; N], [0.0; N], [0.0; N], [0.0; N], [0.0; N]);
    model.derivative(x, u, &mut k1);
    for i in 0..N {
        tmp[i] = x[i] + 0.5 * h * k1[i];
    }
    model.derivative(&tmp, u, &mut k2);
    for i in 0..N {
        tmp[i] = x[i] + 0.5 * h * k2[i];
    }
    model.derivative(&tmp, u, &mut k3);
    for i in 0..N {
        tmp[i] = x[i] + h * k3[i];
    }
    model.derivative(&tmp, u, &mut k4);
    let h6 = h / 6.0;
    for i in 0..N {
        x[i] += h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

/// Reverse mode through RK4 steps, with scratch allocated once: the adjoint of one step
/// from the model's [`Model::derivative_vjp`] at the four stage points.
#[derive(Debug, Clone)]
pub struct Rk4Vjp {
    /// Stage points x + h/2 k1, x + h/2 k2, x + h k3.
    z: [Vec<f64>; 3],
    /// Stage slopes k1, k2, k3.
    k: [Vec<f64>; 3],
    /// Adjoints of k1..k4.
    kb: [Vec<f64>; 4],
    gz: Vec<f64>,
}

impl Rk4Vjp {
    /// Scratch for a state of dimension `n`.
    pub fn new(n: usize) -> Self {
        let v = || vec![0.0; n];
        Rk4Vjp {
            z: [v(), v(), v()],
            k: [v(), v(), v()],
            kb: [v(), v(), v(), v()],
            gz: v(),
        }
    }

    /// One step of length `h` from `x` under `u`, backwards: `lx` holds ∂J/∂x⁺ of the
    /// step's result and is replaced by ∂J/∂x; ∂J/∂u is added to `lu`. The stages are
    /// recomputed from `x` with [`Rk4::step`]'s arithmetic. `false` (and nothing changed
    /// but the scratch) if the model has no vector–Jacobian product.
    pub fn step_back<M: Model + ?Sized>(
        &mut self,
        model: &M,
        x: &[f64],
        u: &[f64],
        h: f64,
        lx: &mut [f64],
        lu: &mut [f64],
    ) -> bool {
        let n = x.len();
        let [z2, z3, z4] = &mut self.z;
        let [k1, k2, k3] = &mut self.k;
        model.derivative(x, u, k1);
        for i in 0..n {
            z2[i] = x[i] + 0.5 * h * k1[i];
        }
        model.derivative(z2, u, k2);
        for i in 0..n {
            z3[i] = x[i] + 0.5 * h * k2[i];
        }
        model.derivative(z3, u, k3);
        for i in 0..n {
            z4[i] = x[i] + h * k3[i];
        }
        let [kb1, kb2, kb3, kb4] = &mut self.kb;
        let h6 = h / 6.0;
        for i in 0..n {
            kb1[i] = h6 * lx[i];
            kb2[i] = 2.0 * h6 * lx[i];
            kb3[i] = 2.0 * h6 * lx[i];
            kb4[i] = h6 * lx[i];
        }
        // lx keeps the identity part of x⁺ = x + …; each stage adds its share.
        let gz = &mut self.gz;
        gz.iter_mut().for_each(|g| *g = 0.0);
        if !model.derivative_vjp(z4, u, kb4, gz, lu) {
            return false;
        }
        for i in 0..n {
            lx[i] += gz[i];
            kb3[i] += h * gz[i];
        }
        gz.iter_mut().for_each(|g| *g = 0.0);
        model.derivative_vjp(z3, u, kb3, gz, lu);
        for i in 0..n {
            lx[i] += gz[i];
            kb2[i] += 0.5 * h * gz[i];
        }
        gz.iter_mut().for_each(|g| *g = 0.0);
        model.derivative_vjp(z2, u, kb2, gz, lu);
        for i in 0..n {
            lx[i] += gz[i];
            kb1[i] += 0.5 * h * gz[i];
        }
        gz.iter_mut().for_each(|g| *g = 0.0);
        model.derivative_vjp(x, u, kb1, gz, lu);
        for i in 0..n {
            lx[i] += gz[i];
        }
        true
    }
}
