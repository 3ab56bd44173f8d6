//! Linearisation of a model about a point: the Jacobian ∂f/∂x by finite differences and
//! its fastest pole (spectral radius). The configuration checks RK4 sub-steps against
//! it: with |λ|·h ≤ [`RK4_STABLE_STEP`] every mode of the linearisation stays inside
//! RK4's stability region, where a longer step makes the integration blow up.

use nalgebra::DMatrix;

use crate::Model;

/// Largest |λ|·h kept: RK4's stability region reaches 2.78 along the negative real axis
/// and 2.83 along the imaginary one, so 2.5 leaves a margin for every direction between.
pub const RK4_STABLE_STEP: f64 = 2.5;

/// ∂f/∂x at (x, u), or `None` where f is not finite.
///
/// One-sided differences taken just off the point (every state nudged up by its own step
/// first), so a Coulomb term's sign switch at zero rate does not show up as a pole.
pub fn jacobian(model: &dyn Model, x: &[f64], u: &[f64]) -> Option<DMatrix<f64>> {
    let n = model.state_dim();
    if x.len() != n || u.len() != model.input_dim() {
        return None;
    }
    let base: Vec<f64> = x.iter().map(|&v| v + step(v)).collect();
    let mut xp = base.clone();
    forward_differences(model, &base, u, n, |c, fp| {
        let h = step(base[c]);
        xp[c] = base[c] + h;
        model.derivative(&xp, u, fp);
        xp[c] = base[c];
        h
    })
}

/// ∂f/∂u at (x, u), one column per input, or `None` where f is not finite.
pub fn input_jacobian(model: &dyn Model, x: &[f64], u: &[f64]) -> Option<DMatrix<f64>> {
    let m = model.input_dim();
    if x.len() != model.state_dim() || u.len() != m {
        return None;
    }
    let mut up = u.to_vec();
    forward_differences(model, x, u, m, |c, fp| {
        let h = step(u[c]);
        up[c] = u[c] + h;
        model.derivative(x, &up, fp);
        up[c] = u[c];
        h
    })
}

/// The difference step for a variable of value `v`.
fn step(v: f64) -> f64 {
    1e-6 * v.abs().max(1.0)
}

/// `cols` columns (f(point with column c nudged) − f(x, u)) / h, where `nudged(c, fp)`
/// evaluates f there into `fp` and returns h; `None` if anything is not finite.
fn forward_differences(
    model: &dyn Model,
    x: &[f64],
    u: &[f64],
    cols: usize,
    mut nudged: impl FnMut(usize, &mut [f64]) -> f64,
) -> Option<DMatrix<f64>> {
    let n = model.state_dim();
    let mut f0 = vec![0.0; n];
    model.derivative(x, u, &mut f0);
    if f0.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut fp = vec![0.0; n];
    let mut j = DMatrix::zeros(n, cols);
    for c in 0..cols {
        let h = nudged(c, &mut fp);
        for r in 0..n {
            let d = (fp[r] - f0[r]) / h;
            if !d.is_finite() {
                return None;
            }
            j[(r, c)] = d;
        }
    }
    Some(j)
}

/// The largest |λ| of the Jacobian at (x, u) (1/s), or `None` where f is not finite.
pub fn fastest_pole(model: &dyn Model, x: &[f64], u: &[f64]) -> Option<f64> {
    let j = jacobian(model, x, u)?;
    let radius = j
        .complex_eigenvalues()
        .iter()
        .map(|l| l.norm())
        .fold(0.0_f64, f64::max);
    radius.is_finite().then_some(radius)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ArmParams, BeamParams, BeamPendulum, BeamReduced, TwoLinkArm};

    #[test]
    fn a_linear_oscillator_has_its_natural_frequency_as_fastest_pole() {
        // ẍ = −ω² x: poles ±iω.
        #[derive(Debug, Clone)]
        struct Osc;
        impl Model for Osc {
            fn name(&self) -> &str {
                "osc"
            }
            fn state_names(&self) -> &[&'static str] {
                &["x", "x_dot"]
            }
            fn input_names(&self) -> &[&'static str] {
                &["u"]
            }
            fn dof(&self) -> usize {
                1
            }
            fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
                dx[0] = x[1];
                dx[1] = -400.0 * x[0] + u[0];
            }
            fn boxed_clone(&self) -> Box<dyn Model> {
                Box::new(self.clone())
            }
        }
        let p = fastest_pole(&Osc, &[0.0, 0.0], &[0.0]).unwrap();
        assert!((p - 20.0).abs() < 1e-3, "{p}");
    }

    #[test]
    fn the_chapter_plants_have_finite_poles() {
        let z = [0.0; 4];
        for (m, u) in [
            (
                Box::new(BeamPendulum::new(BeamParams::default())) as Box<dyn Model>,
                1,
            ),
            (Box::new(BeamReduced::new(BeamParams::default())), 1),
            (Box::new(TwoLinkArm::new(ArmParams::default())), 2),
        ] {
            let p = fastest_pole(m.as_ref(), &z, &vec![0.0; u]).unwrap();
            let b = input_jacobian(m.as_ref(), &z, &vec![0.0; u]).unwrap();
            eprintln!("{}: {p} {b}", m.name());
            assert!(p > 0.0 && p < 1e4, "{}: {p}", m.name());
        }
    }
}
