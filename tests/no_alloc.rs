//! The servo thread allocates nothing after start-up and never waits on the optimizer.
//! A counting global allocator counts the allocations made by the thread that runs the
//! daemon's own servo loop (`daemon::servo::run`); the optimizer and the event consumer
//! are free to allocate. The run covers plan hand-overs, a driver fault and a reconnect.

#[path = "counting/mod.rs"]
mod counting;

use counting::Counting;

use std::cell::Cell;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use evompc::app::{self, Overrides, Planning};
use evompc::clock::{now_ns, Clock};
use evompc::config::Config;
use evompc::daemon::servo::{self, Reopened};
use evompc::daemon::signals::StopState;
use evompc::daemon::supervisor::reconnect_rings;
use evompc::events::{Event, RingSink, StopReason};
use evompc::mpc::threaded::OptimizerSettings;
use evompc::outer::Notice;
use evompc_drivers::Driver;

thread_local! {
    // Per thread, so tests running in parallel do not see each other's counts.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

fn bump() {
    if COUNTING.with(|c| c.get()) {
        COUNT.with(|n| n.set(n.get() + 1));
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting(bump);

fn config(name: &str) -> Config {
    Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name),
    )
    .unwrap()
}

#[derive(Default)]
struct Seen {
    plans_accepted: u64,
    faults: u64,
    reconnects: u64,
}

/// What the run did and how many allocations (and frees) the servo thread made.
struct Counted {
    allocations: u64,
    reason: StopReason,
    seen: Seen,
}

/// Runs `name` for `seconds` through the daemon's servo loop on its real schedule with
/// the optimizer thread live (or stalled: it never takes a snapshot). With `fault_at`,
/// the simulated link goes away then and the test, standing in for the supervisor,
/// closes it and hands back a fresh armed driver.
fn run_counted(
    name: &str,
    seconds: f64,
    stalled_optimizer: bool,
    fault_at: Option<f64>,
) -> Counted {
    let cfg = config(name);
    let sim = cfg.driver().sim.open().unwrap();
    let faults = sim.faults();
    let dropped = Arc::new(AtomicU64::new(0));
    let (tx, mut events) = rtrb::RingBuffer::new(1 << 15);
    let a = app::assemble(
        &cfg,
        Box::new(sim),
        Overrides::default(),
        RingSink::new(tx, dropped),
        Clock::Monotonic,
        Planning::Threaded {
            settings: OptimizerSettings::default(),
            lockstep: false,
        },
    )
    .unwrap();
    let mut control = a.control;
    // The worst optimizer holds its ends but never reads a snapshot.
    let (optimizer, stalled) = match (a.optimizer, stalled_optimizer) {
        (Some(side), false) => (Some(std::thread::spawn(move || side.run())), None),
        (side, _) => (None, side),
    };
    let done = Arc::new(AtomicBool::new(false));
    let d = done.clone();
    let drainer = std::thread::spawn(move || {
        let mut seen = Seen::default();
        while !d.load(Ordering::Relaxed) || !events.is_empty() {
            while let Ok(e) = events.pop() {
                match e {
                    Event::Notice(Notice::Plan { accepted: true, .. }) => seen.plans_accepted += 1,
                    Event::Fault { .. } => seen.faults += 1,
                    Event::Reconnected { .. } => seen.reconnects += 1,
                    _ => {}
                }
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        seen
    });
    let (mut ends, supervisor_side) = reconnect_rings(1);
    let spare = cfg.driver().sim.clone();
    let start = now_ns() + 2_000_000;
    let (mut retired, mut install) = supervisor_side.into_rings();
    let supervisor = fault_at.map(|at| {
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs_f64(at + 0.002));
            faults.disconnect.store(true, Ordering::Relaxed);
            loop {
                if let Ok(old) = retired.pop() {
                    drop(old);
                    let mut d = spare.open().unwrap();
                    d.arm((now_ns() - start) as f64 * 1e-9).unwrap();
                    let d: Box<dyn Driver> = Box::new(d);
                    let _ = install.push(Reopened::Driver(d, 1));
                    return;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    });
    control.arm(0.0).unwrap();
    control.start(start);
    let shared = StopState::default();
    let heartbeat = AtomicU64::new(0);
    let last_tick = (seconds / cfg.timing().servo_period).round() as u64;
    let mut watch = watch_as_on_a_board(&cfg);
    COUNT.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
    let reason = servo::run(
        &mut control,
        start,
        last_tick,
        &shared,
        &heartbeat,
        Some(&mut ends),
        &mut watch,
    );
    COUNTING.with(|c| c.set(false));
    let allocations = COUNT.with(|n| n.get());
    drop(control);
    drop(stalled);
    if let Some(t) = optimizer {
        t.join().unwrap();
    }
    if let Some(s) = supervisor {
        s.join().unwrap();
    }
    done.store(true, Ordering::Relaxed);
    let seen = drainer.join().unwrap();
    Counted {
        allocations,
        reason,
        seen,
    }
}

#[test]
fn servo_loop_does_not_allocate_with_the_mpc_across_a_fault_and_a_reconnect() {
    // 3 s at 1 ms: 37 or 75 intervals, plans received, swapped in and played; the link is
    // lost at 1.5 s and comes back. The default job steps an EKF every tick.
    for name in ["beam.toml", "beam-lab.toml"] {
        let c = run_counted(name, 3.0, false, Some(1.5));
        assert_eq!(c.reason, StopReason::Duration, "{name}");
        assert_eq!(
            c.allocations, 0,
            "{name}: allocations or frees on the servo thread"
        );
        assert!(
            c.seen.plans_accepted > 10,
            "{name}: the plan hand-over was exercised ({} plans)",
            c.seen.plans_accepted
        );
        assert_eq!((c.seen.faults, c.seen.reconnects), (1, 1), "{name}");
    }
}

#[test]
fn servo_loop_does_not_allocate_with_pd_or_free() {
    // These run the servo at T_s = 40 ms: 2 s are 50 ticks.
    for name in ["beam-pd.toml", "beam-free.toml"] {
        let c = run_counted(name, 2.0, false, None);
        assert_eq!(c.reason, StopReason::Duration, "{name}");
        assert_eq!(c.allocations, 0, "{name}");
    }
}

#[test]
fn servo_never_waits_on_a_stalled_optimizer() {
    // If any tick blocked on the optimizer this would hang; the timeout below fails it.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let c = run_counted("beam.toml", 1.0, true, None);
        let _ = tx.send(c);
    });
    let c = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("servo ticks completed without waiting for the optimizer");
    assert_eq!(c.allocations, 0);
    assert_eq!(
        c.seen.plans_accepted, 0,
        "a stalled optimizer delivers nothing"
    );
}

#[test]
fn the_counter_does_see_allocations() {
    COUNTING.with(|c| c.set(true));
    let before = COUNT.with(|n| n.get());
    let b = std::hint::black_box(Box::new([0u8; 64]));
    let after = COUNT.with(|n| n.get());
    COUNTING.with(|c| c.set(false));
    drop(b);
    assert!(after > before);
}

/// An ODrive that answers at once in memory, for counting the driver's own allocations:
/// feedback, the error poll, the fence. The 1001st feedback reply is held back until the
/// next write, as a late reply comes.
#[derive(Default)]
struct InstantBoard {
    out: std::collections::VecDeque<u8>,
    feedback: u32,
    held: Vec<u8>,
}

impl InstantBoard {
    fn reply(&mut self, text: &str) {
        let cks = evompc::drivers::odrive::codec::checksum(text.as_bytes());
        self.out.extend(format!("{text}*{cks}\r\n").bytes());
    }
}

impl evompc::drivers::odrive::Link for InstantBoard {
    fn write_all(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        // The board is not the driver: its own allocations are not counted.
        let counting = COUNTING.with(|c| c.replace(false));
        self.answer(bytes);
        COUNTING.with(|c| c.set(counting));
        Ok(())
    }
    fn read_some(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = buf.len().min(self.out.len());
        for (i, b) in self.out.drain(..n).enumerate() {
            buf[i] = b;
        }
        Ok(n)
    }
    fn set_timeout(&mut self, _t: Duration) -> std::io::Result<()> {
        Ok(())
    }
    fn discard_input(&mut self) -> std::io::Result<()> {
        self.out.clear();
        Ok(())
    }
}

impl InstantBoard {
    fn answer(&mut self, bytes: &[u8]) {
        let held = std::mem::take(&mut self.held);
        self.out.extend(held);
        for line in bytes.split(|&b| b == b'\n').filter(|l| !l.is_empty()) {
            let text = String::from_utf8_lossy(line);
            let body = text.split('*').next().unwrap_or("").trim().to_string();
            if body.starts_with("f ") {
                self.feedback += 1;
                if self.feedback == 1001 {
                    let cks = evompc::drivers::odrive::codec::checksum(b"0.010000 0.000000");
                    self.held = format!("0.010000 0.000000*{cks}\r\n").into_bytes();
                } else {
                    self.reply("0.010000 0.000000");
                }
            } else if body.ends_with(".current_state") {
                self.reply("8");
            } else if body.starts_with("r axis") || body == "r vbus_voltage" {
                self.reply("0");
            } else if body.starts_with("r ") {
                self.reply("invalid property");
            }
        }
    }
}

#[test]
fn the_odrive_cycle_and_safe_stop_do_not_allocate_pipelined_or_across_a_late_reply() {
    use evompc::drivers::odrive::{ChannelMap, OdriveDriver, OdriveOptions};
    use evompc_drivers::{Command, Measurement};
    let ch = ChannelMap::direct;
    let opts = OdriveOptions {
        port: "memory".into(),
        baud: 115_200,
        timeout: Duration::from_millis(2),
        coordinates: vec![ch(1), ch(0)],
        motor: ch(0),
        watchdog_timeout: 0.05,
        error_poll_period: 0.01,
        tolerated_timeouts: 1,
        max_angle: 100.0,
        arm_timeout: Duration::from_secs(1),
    };
    let mut d = OdriveDriver::with_link(InstantBoard::default(), opts).unwrap();
    d.arm(0.0).unwrap();
    let mut m = Measurement::default();
    let cmd = Command::zero(1);
    d.read(0.0, &mut m).unwrap();
    COUNTING.with(|c| c.set(true));
    let before = COUNT.with(|n| n.get());
    for i in 1..2000 {
        let t = i as f64 * 1e-3;
        d.read(t, &mut m).unwrap();
        d.write(t, &cmd).unwrap();
    }
    // The safe stop is on the real-time path too: every way out of a tick goes through it.
    d.safe_stop(2.0).unwrap();
    let after = COUNT.with(|n| n.get());
    COUNTING.with(|c| c.set(false));
    assert_eq!(
        after - before,
        0,
        "the pipelined cycle or the safe stop allocated"
    );
    let c = d.counters();
    assert_eq!((c.timeouts, c.late), (1, 1), "{c:?}");
    assert!(c.held >= 1, "{c:?}");
}

/// The optimizer thread may allocate, but its search does not: after `Planner::new`,
/// intervals of 100 generations (or gradient steps) each allocate nothing, for every
/// shipped MPC configuration and every optimizer.
#[test]
fn the_optimizers_do_not_allocate_over_a_hundred_generations() {
    use evompc::config::ControllerSpec;
    use evompc::mpc::planner::{Planner, Schedule, Snapshot};
    use evompc::mpc::Limits;
    for name in [
        "beam-mbpc.toml",
        "beam-shaper.toml",
        "robot-mpc.toml",
        "beam.toml",
        "beam-lab.toml",
    ] {
        for (optimizer, batch) in [
            ("ea", false),
            ("grad", false),
            ("memetic", false),
            ("ea", true),
            ("grad", true),
            ("memetic", true),
            ("mppi", false),
            ("cem", false),
            ("mppi", true),
            ("cem", true),
        ] {
            let text = std::fs::read_to_string(
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("config")
                    .join(name),
            )
            .unwrap()
            .replace(
                "optimizer = \"ea\"",
                &format!("optimizer = \"{optimizer}\"\nbatch = {batch}"),
            );
            let cfg = Config::parse(&text, Path::new(name)).unwrap();
            let ControllerSpec::Mpc(spec) = cfg.controller() else {
                panic!("{name} has no MPC");
            };
            let ts = cfg.timing().sample_period();
            let mut planner = Planner::new(spec, ts, 7).unwrap();
            let mut snap = Snapshot::empty();
            snap.x[..cfg.plant().initial.len()].copy_from_slice(&cfg.plant().initial);
            let mut out = Schedule::with_capacity(planner.plan_len(), spec.blocks.len());
            let limits = Limits::generations(100);
            COUNT.with(|n| n.set(0));
            COUNTING.with(|c| c.set(true));
            let mut generations = 0;
            for i in 0..5u64 {
                snap.k = i * u64::from(spec.interval);
                snap.t = snap.k as f64 * ts;
                generations += planner.plan(&snap, &limits, &mut out).generations;
            }
            COUNTING.with(|c| c.set(false));
            // The memetic optimizer adds 2 refinement steps from each of up to 3 points to
            // the 100 generations; the gradient optimizer stops early where no descent is
            // left.
            let expected = match optimizer {
                "memetic" => 500..=530,
                "grad" => 5..=500,
                _ => 500..=500,
            };
            assert!(
                expected.contains(&generations),
                "{name} {optimizer}: {generations} cycles in 5 intervals of 100"
            );
            assert_eq!(
                COUNT.with(|n| n.get()),
                0,
                "{name} {optimizer} (batch {batch}): allocations during the search"
            );
        }
    }
}

#[test]
fn the_exact_gradient_does_not_allocate() {
    use evompc::config::ControllerSpec;
    use evompc::mpc::problem::Start;
    for name in [
        "beam-mbpc.toml",
        "beam-shaper.toml",
        "robot-mpc.toml",
        "beam.toml",
        "beam-lab.toml",
    ] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name);
        let cfg = Config::load(&path).unwrap();
        let ControllerSpec::Mpc(spec) = cfg.controller() else {
            panic!("{name} has no MPC");
        };
        let mut p = spec.problem(cfg.timing().sample_period()).unwrap();
        let n = p.model().state_dim();
        let start = Start {
            x: vec![0.05; n],
            u_prev: vec![0.0; p.inputs()],
            t: 0.0,
            tau_prev: vec![0.0; p.model().input_dim()],
            output_offset: vec![0.0; spec.cost.track.len()],
        };
        let du = vec![0.1; p.genes()];
        let mut grad = vec![0.0; p.genes()];
        COUNT.with(|n| n.set(0));
        COUNTING.with(|c| c.set(true));
        for _ in 0..10 {
            p.gradient(&du, &start, &mut grad).unwrap();
        }
        COUNTING.with(|c| c.set(false));
        assert_eq!(
            COUNT.with(|n| n.get()),
            0,
            "{name}: allocations in the gradient"
        );
        assert!(
            grad.iter().any(|g| *g != 0.0),
            "{name}: a gradient was computed"
        );
    }
}

/// The board's time watched as on a real board (the simulated driver's always fits).
fn watch_as_on_a_board(cfg: &evompc::config::Config) -> evompc::daemon::link_watch::LinkWatch {
    evompc::daemon::link_watch::LinkWatch::new(
        evompc::drivers::SlowLink::SlowDown,
        cfg.timing().servo_period,
        u64::from(cfg.timing().servo_per_sample),
        10,
    )
}
