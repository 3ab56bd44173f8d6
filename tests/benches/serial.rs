//! Serial time per servo cycle over a pseudo-terminal: one cycle is what the servo does
//! with an ODrive every period — `f` on each of the two measured axes, written at once
//! (one round trip), and a `c` torque command. Measured with the emulator answering at
//! once and with every reply 1 ms late, as a USB board may: one round trip per cycle shows
//! as a cycle of about 1 ms, not 2. Run: `cargo bench --bench serial`.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

#[path = "../suite/support/mod.rs"]
mod support;

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use evompc::drivers::odrive::{self, ChannelMap, OdriveOptions};
use evompc::drivers::{Command, Driver, Measurement};

fn cycle(c: &mut Criterion) {
    cycle_with_delay(c, "odrive_servo_cycle_over_pty", 0);
    cycle_with_delay(c, "odrive_servo_cycle_over_pty_1ms_replies", 1000);
}

fn cycle_with_delay(c: &mut Criterion, name: &str, delay_us: u32) {
    let emu = support::Emulator::start(0.1);
    emu.faults
        .reply_delay_us
        .store(delay_us, std::sync::atomic::Ordering::Relaxed);
    let ch = ChannelMap::direct;
    let mut d = odrive::open(OdriveOptions {
        port: emu.path.clone(),
        baud: 115_200,
        timeout: Duration::from_millis(20),
        coordinates: vec![ch(1), ch(0)],
        motor: ch(0),
        watchdog_timeout: 0.5,
        error_poll_period: 0.1,
        tolerated_timeouts: 1,
        max_angle: 100.0,
        arm_timeout: Duration::from_secs(2),
    })
    .expect("open the emulator's pty");
    d.arm(0.0).expect("arm");
    let mut m = Measurement::default();
    let mut cmd = Command::zero(1);
    let mut t = 0.0;
    c.bench_function(name, |b| {
        b.iter(|| {
            t += 0.001;
            d.read(t, &mut m).expect("read");
            cmd.torque[0] = 0.0;
            d.write(t, &cmd).expect("write");
        })
    });
    let _ = d.safe_stop(t);
}

criterion_group!(benches, cycle);
criterion_main!(benches);
