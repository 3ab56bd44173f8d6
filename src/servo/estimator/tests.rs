//! The EKF's unit tests: it beats the filters on quantised encoders, its two Jacobians
//! agree, and a model that is not the plant is caught by the guard and handed to the
//! filters for the hold-off.

use super::*;
use crate::servo::{FilterSpec, VelocityFilter};
use evompc_model::{BeamParams, BeamPendulum, Rk4};

const T: f64 = 0.001;

fn spec(model: BeamPendulum) -> EkfSpec {
    EkfSpec {
        model: BuiltModel(Box::new(model)),
        substep: T,
        process_noise: vec![0.0, 0.0, 1.0, 1.0],
        measurement_noise: vec![1e-7, 1e-7],
        initial_variance: vec![1e-7, 1e-7, 1.0, 1.0],
        gate: 50.0,
        gate_ticks: 50,
        max_variance: 1e6,
        holdoff_ticks: 200,
    }
}

/// Positions quantised to an encoder of 8192 counts per turn.
fn quantised(x: &[f64]) -> Measurement {
    let q = std::f64::consts::TAU / 8192.0;
    let mut m = Measurement {
        channels: 2,
        ..Measurement::default()
    };
    m.pos[0] = (x[0] / q).round() * q;
    m.pos[1] = (x[1] / q).round() * q;
    m
}

struct Run {
    ekf_rms: [f64; 2],
    filter_rms: [f64; 2],
    ekf: Ekf,
}

/// `seconds` of the beam under a swept torque, the EKF on `model` and the 0.1 s filter of
/// eq. 26-27 both fed the quantised positions; RMS rate errors over the last half.
fn run(model: BeamPendulum, seconds: f64) -> Run {
    let plant = BeamPendulum::new(BeamParams::default());
    let mut rk = Rk4::for_model(&plant);
    let mut x = [0.1, 0.0, 0.0, 0.0];
    let mut ekf = Ekf::new(&spec(model));
    let mut filter = VelocityFilter::new(FilterSpec::from_tau(0.1, T), T);
    let (mut se, mut sf, mut n) = ([0.0; 2], [0.0; 2], 0.0);
    let ticks = (seconds / T) as usize;
    let mut u = [0.0];
    for k in 0..ticks {
        let m = quantised(&x);
        let rates = *filter.update(&m.pos[..2]);
        ekf.step(&m, &u, &rates, T);
        if k > ticks / 2 {
            for c in 0..2 {
                se[c] += (ekf.estimate()[2 + c] - x[2 + c]).powi(2);
                sf[c] += (rates[c] - x[2 + c]).powi(2);
            }
            n += 1.0;
        }
        let t = k as f64 * T;
        u[0] = 0.05 * (2.0 * t).sin() + 0.03 * (11.0 * t).sin();
        rk.step(&plant, &mut x, &u, T);
    }
    Run {
        ekf_rms: se.map(|s| (s / n).sqrt()),
        filter_rms: sf.map(|s| (s / n).sqrt()),
        ekf,
    }
}

#[test]
fn on_quantised_encoders_the_ekf_rates_are_several_times_closer_than_the_filters() {
    let r = run(BeamPendulum::new(BeamParams::default()), 6.0);
    for c in 0..2 {
        assert!(
            r.ekf_rms[c] * 3.0 < r.filter_rms[c],
            "coordinate {c}: EKF rms {} vs filter rms {}",
            r.ekf_rms[c],
            r.filter_rms[c]
        );
    }
    assert_eq!(r.ekf.fallbacks(), 0);
    assert!(r.ekf.exact_jacobian());
}

#[test]
fn forward_differences_give_the_exact_jacobian() {
    let mut ekf = Ekf::new(&spec(BeamPendulum::new(BeamParams::default())));
    ekf.x = Vect::from_column_slice(&[0.05, 0.4, -0.3, 1.2, 0.0, 0.0, 0.0, 0.0]);
    let u = [0.07];
    let exact = ekf.jacobian(&u);
    ekf.exact = false;
    let diff = ekf.jacobian(&u);
    let scale = exact.amax().max(1.0);
    assert!(
        (exact - diff).amax() < 1e-5 * scale,
        "exact\n{exact}\ndifferences\n{diff}"
    );
}

#[test]
fn a_model_that_is_not_the_plant_falls_back_to_the_filters_with_an_alarm() {
    // A beam four times as stiff: its θ swings at twice the frequency, the innovation
    // leaves the gate and stays out.
    let wrong = BeamPendulum::new(BeamParams {
        k1: 4.0 * 25.3,
        ..BeamParams::default()
    });
    let mut s = spec(wrong);
    s.process_noise = vec![0.0, 0.0, 1e-6, 1e-6];
    let plant = BeamPendulum::new(BeamParams::default());
    let mut rk = Rk4::for_model(&plant);
    let mut x = [0.1, 0.0, 0.0, 0.0];
    let mut ekf = Ekf::new(&s);
    let rates = [0.0; MAX_AXES];
    let mut first = None;
    for k in 0..3000 {
        let m = quantised(&x);
        ekf.step(&m, &[0.0], &rates, T);
        if let Some(f) = ekf.take_alarm() {
            assert_eq!(f, EstimatorFault::Innovation);
            first.get_or_insert(k);
            // In the hold-off the consumers read the filters.
            assert_eq!(ekf.rate(0), None);
            assert!(ekf.take_alarm().is_none(), "an alarm is taken once");
        }
        rk.step(&plant, &mut x, &[0.0], T);
    }
    assert!(first.is_some(), "the wrong model was never caught");
    assert!(ekf.fallbacks() >= 1);
}

#[test]
fn a_non_finite_reading_restarts_the_filter_instead_of_poisoning_it() {
    let mut ekf = Ekf::new(&spec(BeamPendulum::new(BeamParams::default())));
    let rates = [0.0; MAX_AXES];
    let mut m = quantised(&[0.1, 0.0]);
    ekf.step(&m, &[0.0], &rates, T);
    m.pos[0] = f64::NAN;
    ekf.step(&m, &[0.0], &rates, T);
    assert_eq!(ekf.take_alarm(), Some(EstimatorFault::NonFinite));
    assert_eq!(ekf.state(2), None);
    m.pos[0] = 0.1;
    for _ in 0..300 {
        ekf.step(&m, &[0.0], &rates, T);
    }
    assert!(ekf.state(2).is_some_and(f64::is_finite));
}

#[test]
fn from_a_wrong_initial_state_the_estimate_converges_to_the_one_started_right() {
    let plant = BeamPendulum::new(BeamParams::default());
    let mut rk = Rk4::for_model(&plant);
    let mut x = [0.1, 0.0, 0.0, 0.0];
    let model = || BeamPendulum::new(BeamParams::default());
    let (mut right, mut wrong) = (Ekf::new(&spec(model())), Ekf::new(&spec(model())));
    let rates = [0.0; MAX_AXES];
    right.step(&quantised(&x), &[0.0], &rates, T);
    wrong.step(&quantised(&x), &[0.0], &rates, T);
    // Started 20 mrad and 0.5 rad/s off on the beam, 1 rad/s off on the pendulum.
    wrong.x[0] += 0.02;
    wrong.x[2] += 0.5;
    wrong.x[3] -= 1.0;
    let apart = |a: &Ekf, b: &Ekf| (0..4).map(|i| (a.x[i] - b.x[i]).abs()).fold(0.0, f64::max);
    let first = apart(&right, &wrong);
    for _ in 0..2000 {
        rk.step(&plant, &mut x, &[0.0], T);
        let m = quantised(&x);
        right.step(&m, &[0.0], &rates, T);
        wrong.step(&m, &[0.0], &rates, T);
    }
    // Both see the same quantised readings: the wrong start is forgotten, and what is
    // left is the encoder's error, the same for both.
    let last = apart(&right, &wrong);
    assert!(
        last < 1e-4 * first,
        "estimates {first} apart at start, {last} after 2 s"
    );
    let rate_error = (right.x[2] - x[2]).abs().max((right.x[3] - x[3]).abs());
    assert!(
        rate_error < 0.05,
        "the estimate itself is off by {rate_error} rad/s"
    );
    assert_eq!(wrong.fallbacks(), 0, "converging is not diverging");
}

#[test]
fn an_encoder_that_slips_trips_the_gate_and_hands_over_to_the_filters() {
    let plant = BeamPendulum::new(BeamParams::default());
    let mut rk = Rk4::for_model(&plant);
    let mut x = [0.1, 0.0, 0.0, 0.0];
    let mut ekf = Ekf::new(&spec(BeamPendulum::new(BeamParams::default())));
    let rates = [0.0; MAX_AXES];
    let mut tripped = None;
    for k in 0..2000 {
        let mut m = quantised(&x);
        if k >= 1000 {
            // The beam's encoder jumps by 0.3 rad and keeps reading 0.3 rad off, and every
            // fifth reading is a spike besides: the model cannot follow either.
            m.pos[0] += 0.3 + if k % 5 == 0 { 0.5 } else { 0.0 };
        }
        ekf.step(&m, &[0.0], &rates, T);
        if let Some(f) = ekf.take_alarm() {
            tripped.get_or_insert((k, f));
        }
        if k < 1000 {
            assert!(ekf.rate(0).is_some(), "trusted before the slip (tick {k})");
        }
        rk.step(&plant, &mut x, &[0.0], T);
    }
    let (k, fault) = tripped.expect("the corrupted encoder was never caught");
    assert_eq!(fault, EstimatorFault::Innovation);
    assert!((1000..1200).contains(&k), "caught at tick {k}");
}
