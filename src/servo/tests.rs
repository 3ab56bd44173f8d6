//! The servo's unit tests: the PD law, the filters, the rate limit and the reference
//! across skipped cycles, and the recovery after a gap.

use super::*;

fn spec(law: LawSpec, torque: Option<f64>, rate: Option<f64>) -> ServoSpec {
    ServoSpec {
        law,
        filter: FilterSpec::from_tau(0.1, 0.001),
        velocity: VelocitySource::Filter,
        u_min: vec![torque.map_or(f64::NEG_INFINITY, |t| -t)],
        u_max: vec![torque.unwrap_or(f64::INFINITY)],
        rate_limit: vec![rate],
        safe: vec![0.0],
        estimator: estimator::EstimatorSpec::Filters,
    }
}

fn meas(pos: [f64; 2], vel: [f64; 2]) -> Measurement {
    let mut m = Measurement {
        channels: 2,
        vel_valid: [true; MAX_AXES],
        ..Measurement::default()
    };
    m.pos[..2].copy_from_slice(&pos);
    m.vel[..2].copy_from_slice(&vel);
    m
}

#[test]
fn filter_from_tau_has_unit_dc_gain() {
    for (tau, t) in [(0.1, 0.025), (0.1, 0.001), (0.05, 0.04)] {
        let f = FilterSpec::from_tau(tau, t);
        assert!((f.b * t / (1.0 - f.a) - 1.0).abs() < 1e-12);
    }
    // The chapter's a = 0.78 is the 0.1 s filter discretised at 0.025 s.
    assert!((FilterSpec::from_tau(0.1, 0.025).a - 0.78).abs() < 0.002);
}

#[test]
fn filter_tracks_a_ramp_slope() {
    let t = 0.001;
    let mut f = VelocityFilter::new(FilterSpec::from_tau(0.1, t), t);
    let mut v = 0.0;
    for k in 0..5000 {
        v = f.update(&[0.3 + 2.0 * k as f64 * t])[0];
    }
    assert!((v - 2.0).abs() < 1e-9, "{v}");
}

#[test]
fn skipped_cycles_do_not_spike_the_filter_or_lag_the_reference() {
    let t = 0.001;
    let mut f = VelocityFilter::new(FilterSpec::from_tau(0.1, t), t);
    let mut x = 0.0;
    for _ in 0..3000 {
        x += 2.0 * t;
        f.update(&[x]);
    }
    // Three cycles skipped: the next sample is 4 ms on, the rate still 2 rad/s.
    x += 4.0 * 2.0 * t;
    let v = f.update_after(&[x], 4)[0];
    assert!((v - 2.0).abs() < 1e-6, "{v}");

    let pd = PdSpec {
        channel: 1,
        kp: 0.0,
        kd: 0.0,
        velocity: VelocitySource::Measured,
    };
    let mut s = Servo::new(
        &spec(LawSpec::Pd(vec![pd]), None, None),
        t,
        1,
        ReferenceMode::Acceleration,
    );
    let mut sp = [0.0; MAX_AXES];
    sp[0] = 2.0;
    s.set_setpoint(Setpoint::Values(sp));
    let m = meas([0.0; 2], [0.0; 2]);
    s.tick(&m);
    // 10 ms pass in one late tick: the reference is where 11 ms of 2 rad/s² put it.
    let out = s.tick_after(&m, 10);
    let tt: f64 = 0.010;
    assert!(
        (out.reference[0] - 0.5 * 2.0 * tt * tt).abs() < 1e-12,
        "{}",
        out.reference[0]
    );
}

#[test]
fn pd_law_and_saturation() {
    let pd = PdSpec {
        channel: 1,
        kp: 5.0,
        kd: 0.6,
        velocity: VelocitySource::Measured,
    };
    let mut s = Servo::new(
        &spec(LawSpec::Pd(vec![pd]), None, None),
        0.001,
        1,
        ReferenceMode::Hold,
    );
    let mut sp = [0.0; MAX_AXES];
    sp[0] = 0.2;
    s.set_setpoint(Setpoint::Values(sp));
    let out = s.tick(&meas([0.0, 0.1], [0.0, 0.5]));
    let expect = 5.0 * (0.2 - 0.1) + 0.6 * (0.0 - 0.5);
    assert!((out.command.torque[0] - expect).abs() < 1e-12);

    let mut s = Servo::new(
        &spec(LawSpec::Direct, Some(0.2), None),
        0.001,
        1,
        ReferenceMode::Hold,
    );
    sp[0] = -3.0;
    s.set_setpoint(Setpoint::Values(sp));
    assert_eq!(s.tick(&meas([0.0; 2], [0.0; 2])).command.torque[0], -0.2);
}

/// A servo at 1 ms whose command, limited to 10 per second, ramps towards 1.
fn ramping() -> (Servo, Measurement) {
    let mut s = Servo::new(
        &spec(LawSpec::Direct, None, Some(10.0)),
        0.001,
        1,
        ReferenceMode::Hold,
    );
    let mut sp = [0.0; MAX_AXES];
    sp[0] = 1.0;
    s.set_setpoint(Setpoint::Values(sp));
    (s, meas([0.0; 2], [0.0; 2]))
}

#[test]
fn rate_limit_ramps_and_off_stops_at_once() {
    let (mut s, m) = ramping();
    let u: Vec<f64> = (0..5).map(|_| s.tick(&m).command.torque[0]).collect();
    for (k, v) in u.iter().enumerate() {
        assert!((v - 0.01 * (k + 1) as f64).abs() < 1e-12, "{u:?}");
    }
    s.set_setpoint(Setpoint::Off);
    assert_eq!(s.tick(&m).command.torque[0], 0.0);
}

#[test]
fn after_skipped_cycles_the_rate_limit_allows_the_time_that_passed() {
    // 10 N·m/s at 1 ms: 0.01 per tick; a tick after 4 ms (three cycles skipped, or a
    // stride of four on a slow board) may move 0.04, no more.
    let (mut s, m) = ramping();
    assert!((s.tick(&m).command.torque[0] - 0.01).abs() < 1e-12);
    let after = s.tick_after(&m, 4).command.torque[0];
    assert!((after - 0.05).abs() < 1e-12, "{after}");
    let next = s.tick(&m).command.torque[0];
    assert!((next - 0.06).abs() < 1e-12, "{next}");
}

#[test]
fn freeze_stops_an_accelerating_reference() {
    let pd = PdSpec {
        channel: 1,
        kp: 0.0,
        kd: 0.0,
        velocity: VelocitySource::Measured,
    };
    let mut s = Servo::new(
        &spec(LawSpec::Pd(vec![pd]), None, None),
        0.001,
        1,
        ReferenceMode::Acceleration,
    );
    let mut sp = [0.0; MAX_AXES];
    sp[0] = 5.0;
    s.set_setpoint(Setpoint::Values(sp));
    let m = meas([0.0; 2], [0.0; 2]);
    for _ in 0..10 {
        s.tick(&m);
    }
    s.set_setpoint(Setpoint::Freeze);
    let a = s.tick(&m);
    let b = s.tick(&m);
    assert_eq!(a.reference[0], b.reference[0]);
    assert_eq!(b.reference_rate[0], 0.0);
    assert!(a.reference[0] > 0.0);
}

#[test]
fn acceleration_reference_integrates_exactly() {
    let pd = PdSpec {
        channel: 1,
        kp: 0.0,
        kd: 0.0,
        velocity: VelocitySource::Measured,
    };
    let mut s = Servo::new(
        &spec(LawSpec::Pd(vec![pd]), None, None),
        0.001,
        1,
        ReferenceMode::Acceleration,
    );
    let mut sp = [0.0; MAX_AXES];
    sp[0] = 2.0;
    s.set_setpoint(Setpoint::Values(sp));
    let m = meas([0.0; 2], [0.0; 2]);
    let mut last = None;
    for _ in 0..=40 {
        last = Some(s.tick(&m));
    }
    // The 41st tick reports the reference at t = 40 ms: r = a t²/2, ṙ = a t.
    let out = last.unwrap();
    assert!((out.reference[0] - 0.5 * 2.0 * 0.04f64.powi(2)).abs() < 1e-12);
    assert!((out.reference_rate[0] - 2.0 * 0.04).abs() < 1e-12);
}
