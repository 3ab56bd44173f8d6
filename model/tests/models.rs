//! Physics checks of the plant models and the integrator: energy conservation without
//! damping, RK4's fourth order, and the arm's kinematics and inertia matrix.

use evompc_model::{ArmParams, BeamParams, BeamPendulum, Model, Rk4, TwoLinkArm};

fn integrate(model: &dyn Model, x0: &[f64], u: &[f64], t: f64, h: f64) -> Vec<f64> {
    let mut x = x0.to_vec();
    let mut rk = Rk4::for_model(model);
    rk.advance(model, &mut x, u, t, h);
    x
}

fn undamped_beam() -> BeamPendulum {
    BeamPendulum::new(BeamParams {
        c1d: 0.0,
        c2d: 0.0,
        c_cou: 0.0,
        ..BeamParams::default()
    })
}

fn max_relative_energy_drift(model: &dyn Model, x0: &[f64], u: &[f64], t: f64, h: f64) -> f64 {
    let e0 = model.energy(x0).unwrap();
    assert!(e0 > 0.0);
    let mut x = x0.to_vec();
    let mut rk = Rk4::for_model(model);
    let steps = (t / h).round() as usize;
    let mut worst: f64 = 0.0;
    for _ in 0..steps {
        rk.step(model, &mut x, u, h);
        let e = model.energy(&x).unwrap();
        worst = worst.max(((e - e0) / e0).abs());
    }
    worst
}

#[test]
fn beam_energy_is_conserved_without_damping() {
    let beam = undamped_beam();
    // A large-ish excursion so the nonlinear coupling terms matter.
    let drift = max_relative_energy_drift(&beam, &[0.1, 0.5, 0.0, 2.0], &[0.0], 10.0, 1e-3);
    eprintln!("beam: max relative energy drift over 10 s {drift:e}");
    assert!(drift < 1e-6, "relative energy drift {drift:e}");
}

#[test]
fn arm_energy_is_conserved() {
    let arm = TwoLinkArm::default();
    let drift = max_relative_energy_drift(&arm, &[0.3, 1.0, 0.8, -0.6], &[0.0, 0.0], 10.0, 1e-3);
    eprintln!("arm: max relative energy drift over 10 s {drift:e}");
    assert!(drift < 1e-6, "relative energy drift {drift:e}");
}

#[test]
fn rk4_global_error_is_fourth_order() {
    let beam = BeamPendulum::default();
    let x0 = [0.1, 0.2, 0.0, 0.0];
    let t = 1.0;
    let reference = integrate(&beam, &x0, &[0.01], t, 2.5e-4 / 8.0);
    let err = |h: f64| {
        let x = integrate(&beam, &x0, &[0.01], t, h);
        x.iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    let (e1, e2) = (err(4e-3), err(2e-3));
    let ratio = e1 / e2;
    eprintln!("RK4 global error: h = 4 ms {e1:e}, h = 2 ms {e2:e}, ratio {ratio:.2}");
    assert!(
        (13.0..19.0).contains(&ratio),
        "error ratio {ratio} (errors {e1:e}, {e2:e})"
    );
}

#[test]
fn arm_forward_kinematics_of_first_corner() {
    let p = ArmParams::default();
    let (theta, phi) = p.inverse_kinematics(0.42, -0.21).expect("corner reachable");
    assert!(phi > 0.0, "elbow with phi > 0");
    let (x, y) = p.forward_kinematics(theta, phi);
    assert!(
        (x - 0.42).abs() < 1e-12 && (y + 0.21).abs() < 1e-12,
        "({x}, {y})"
    );
    // Independent check of the closed form: both links' geometry.
    let r = (0.42f64.powi(2) + 0.21f64.powi(2)).sqrt();
    let cos_phi = (r * r - 0.4f64.powi(2) - 0.25f64.powi(2)) / (2.0 * 0.4 * 0.25);
    assert!((phi.cos() - cos_phi).abs() < 1e-12);
    // All four corners are inside the reachable annulus.
    for (cx, cy) in [(0.42, -0.21), (-0.42, -0.21), (-0.42, 0.21), (0.42, 0.21)] {
        assert!(p.inverse_kinematics(cx, cy).is_some());
    }
}

#[test]
fn arm_betas_match_spec() {
    let (b4, b5, b6, b7) = ArmParams::default().betas();
    for (got, want) in [(b4, 0.805), (b5, 4.96), (b6, 1.35), (b7, 0.815)] {
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    }
}

#[test]
fn mass_matrices_are_symmetric_positive_definite() {
    let arm = ArmParams::default();
    let beam = BeamParams::default();
    for i in 0..=720 {
        let phi = -2.0 * std::f64::consts::PI + i as f64 * std::f64::consts::PI / 180.0;
        for m in [arm.mass_matrix(phi), beam.mass_matrix(phi)] {
            assert_eq!(m[(0, 1)], m[(1, 0)], "symmetric at phi={phi}");
            let eig = m.symmetric_eigenvalues();
            assert!(
                eig.iter().all(|&l| l > 0.0),
                "eigenvalues {eig} at phi={phi}"
            );
        }
    }
}

#[test]
fn the_reduced_model_is_the_full_models_first_row_given_its_pendulum_acceleration() {
    // Eq. 6 is eq. 4's first row with φ̈ made the input: fed the full model's own φ̈, the
    // reduced model's θ̈ is the full model's, at any state and torque (the Coulomb
    // friction and the centripetal terms included, since both take them from eq. 4).
    use evompc_model::BeamReduced;
    let (full, reduced) = (BeamPendulum::default(), BeamReduced::default());
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let mut uniform = |lo: f64, hi: f64| {
        seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        lo + (hi - lo) * ((seed >> 11) as f64 / (1u64 << 53) as f64)
    };
    for _ in 0..1000 {
        let x = [
            uniform(-0.3, 0.3),
            uniform(-3.0, 3.0),
            uniform(-5.0, 5.0),
            uniform(-20.0, 20.0),
        ];
        let u = uniform(-0.2, 0.2);
        let (mut df, mut dr) = ([0.0; 4], [0.0; 4]);
        full.derivative(&x, &[u], &mut df);
        reduced.derivative(&x, &[df[3]], &mut dr);
        assert_eq!(dr[..2], df[..2], "the rates at {x:?}");
        assert_eq!(dr[3], df[3], "φ̈ is the input at {x:?}");
        assert!(
            (dr[2] - df[2]).abs() <= 1e-12 * (1.0 + df[2].abs()),
            "θ̈ at {x:?}, u = {u}: reduced {} against full {}",
            dr[2],
            df[2]
        );
    }
}

/// vᵀ ∂(RK4 step)/∂(x, u) by central differences.
fn step_vjp_by_differences(
    m: &dyn Model,
    x: &[f64],
    u: &[f64],
    h: f64,
    v: &[f64],
) -> (Vec<f64>, Vec<f64>) {
    let mut rk = Rk4::for_model(m);
    let mut f = |x: &[f64], u: &[f64]| {
        let mut y = x.to_vec();
        rk.step(m, &mut y, u, h);
        y.iter().zip(v).map(|(a, b)| a * b).sum::<f64>()
    };
    let eps = 1e-6;
    let mut gx = vec![0.0; x.len()];
    for i in 0..x.len() {
        let (mut a, mut b) = (x.to_vec(), x.to_vec());
        a[i] += eps;
        b[i] -= eps;
        gx[i] = (f(&a, u) - f(&b, u)) / (2.0 * eps);
    }
    let mut gu = vec![0.0; u.len()];
    for i in 0..u.len() {
        let (mut a, mut b) = (u.to_vec(), u.to_vec());
        a[i] += eps;
        b[i] -= eps;
        gu[i] = (f(x, &a) - f(x, &b)) / (2.0 * eps);
    }
    (gx, gu)
}

fn assert_close(what: &str, exact: &[f64], diff: &[f64]) {
    for (i, (e, d)) in exact.iter().zip(diff).enumerate() {
        let scale = e.abs().max(d.abs()).max(1e-3);
        assert!(
            (e - d).abs() <= 1e-6 * scale,
            "{what}[{i}]: exact {e}, central differences {d}"
        );
    }
}

#[test]
fn the_step_vjp_of_every_built_in_model_equals_central_differences() {
    use evompc_model::{BeamReduced, Rk4Vjp};
    let beam = BeamParams {
        c_cou: 0.01,
        ..BeamParams::default()
    };
    let models: Vec<(Box<dyn Model>, f64)> = vec![
        (Box::new(BeamPendulum::new(beam)), 0.001),
        (Box::new(BeamReduced::new(BeamParams::default())), 0.04),
        (Box::new(TwoLinkArm::new(ArmParams::default())), 0.02),
    ];
    let points: [[f64; 4]; 3] = [
        [0.1, 0.3, -0.4, 0.7],
        [-0.05, -1.2, 0.9, -0.3],
        [0.02, 2.5, 0.2, 1.1],
    ];
    let v = [0.3, -1.1, 0.7, 0.45];
    for (m, h) in &models {
        for x in &points {
            let u: Vec<f64> = (0..m.input_dim()).map(|i| 0.2 - 0.35 * i as f64).collect();
            let mut lx = v.to_vec();
            let mut lu = vec![0.0; u.len()];
            let mut vjp = Rk4Vjp::new(4);
            assert!(vjp.step_back(m.as_ref(), x, &u, *h, &mut lx, &mut lu));
            let (gx, gu) = step_vjp_by_differences(m.as_ref(), x, &u, *h, &v);
            assert_close(&format!("{} ∂/∂x at {x:?}", m.name()), &lx, &gx);
            assert_close(&format!("{} ∂/∂u at {x:?}", m.name()), &lu, &gu);
        }
    }
    // The arm's tip, a derived output.
    let arm = TwoLinkArm::new(ArmParams::default());
    let x = [0.4, 0.9, 0.0, 0.0];
    let mut g = [0.0; 4];
    assert!(arm.outputs_vjp(&x, &[0.6, -0.8], &mut g));
    let y = |x: &[f64]| {
        let mut o = [0.0; 2];
        arm.outputs(x, &mut o);
        0.6 * o[0] - 0.8 * o[1]
    };
    let eps = 1e-6;
    let mut d = [0.0; 4];
    for i in 0..4 {
        let (mut a, mut b) = (x, x);
        a[i] += eps;
        b[i] -= eps;
        d[i] = (y(&a) - y(&b)) / (2.0 * eps);
    }
    assert_close("arm tip", &g, &d);
}
