//! Opt-in tests against a real ODrive (the serialport-rs way): built only with the
//! `hardware-tests` feature, and run only when `EVOMPC_TEST_PORT` names the board's port.
//! The rig must be safe to move: the motor is armed at zero torque.
//!
//!     EVOMPC_TEST_PORT=/dev/ttyACM0 cargo test --features hardware-tests --test hardware -- --test-threads=1
//!
//! Axis 0 is the motor and φ, axis 1 reads θ (docs/hardware.md); `EVOMPC_TEST_AXES=0`
//! reads axis 0 only, for a board with one encoder.
#![cfg(feature = "hardware-tests")]

use std::time::{Duration, Instant};

use evompc::drivers::odrive::{self, ChannelMap, OdriveOptions};
use evompc::drivers::{Command, Driver, ErrorKind, Measurement};

fn options() -> Option<OdriveOptions> {
    let Ok(port) = std::env::var("EVOMPC_TEST_PORT") else {
        eprintln!("SKIPPED: set EVOMPC_TEST_PORT to the board's serial port");
        return None;
    };
    let ch = ChannelMap::direct;
    let coordinates = match std::env::var("EVOMPC_TEST_AXES").as_deref() {
        Ok("0") => vec![ch(0)],
        _ => vec![ch(1), ch(0)],
    };
    Some(OdriveOptions {
        port,
        baud: 115_200,
        timeout: Duration::from_millis(20),
        coordinates,
        motor: ch(0),
        watchdog_timeout: 0.1,
        error_poll_period: 0.1,
        tolerated_timeouts: 1,
        max_angle: 1e6,
        arm_timeout: Duration::from_secs(3),
    })
}

#[test]
fn probe_reports_the_board_and_a_cycle_round_trip() {
    let Some(o) = options() else { return };
    let report = odrive::open(o).unwrap().probe().unwrap();
    eprintln!("{report}");
    assert!(report.contains("vbus_voltage"), "{report}");
    assert!(report.contains("shortest servo period"), "{report}");
}

#[test]
fn arms_holds_zero_torque_for_2_s_and_disarms() {
    let Some(o) = options() else { return };
    let mut d = odrive::open(o.clone()).unwrap();
    d.arm(0.0).unwrap();
    let start = Instant::now();
    let (mut m, zero) = (Measurement::default(), Command::zero(1));
    let mut cycles = 0u32;
    while start.elapsed() < Duration::from_secs(2) {
        let t = start.elapsed().as_secs_f64();
        d.read(t, &mut m).unwrap();
        d.write(t, &zero).unwrap();
        cycles += 1;
        std::thread::sleep(Duration::from_millis(1));
    }
    d.safe_stop(2.0).unwrap();
    let c = d.counters();
    eprintln!("{cycles} cycles, {c:?}");
    assert_eq!(c.timeouts, 0, "{c:?}");
    drop(d);
    // Idle again, no error flags.
    let report = odrive::open(o).unwrap().probe().unwrap();
    assert!(
        report.contains("axis0: error 0x0, current_state 1"),
        "{report}"
    );
}

#[test]
fn the_board_watchdog_stops_a_silent_host_and_the_driver_reports_it() {
    let Some(o) = options() else { return };
    let mut d = odrive::open(o.clone()).unwrap();
    d.arm(0.0).unwrap();
    let mut m = Measurement::default();
    d.read(0.0, &mut m).unwrap();
    // Silence: no torque command, so nothing feeds the watchdog (0.1 s).
    std::thread::sleep(Duration::from_millis(300));
    let mut seen = None;
    for i in 0..20 {
        if let Err(e) = d.read(0.5 + f64::from(i) * 0.1, &mut m) {
            seen = Some(e);
            break;
        }
    }
    let _ = d.safe_stop(3.0);
    let e = seen.expect("the error poll reports the expired watchdog");
    assert_eq!(e.kind(), ErrorKind::BoardFault, "{e}");
    assert!(e.to_string().contains("watchdog expired"), "{e}");
}
