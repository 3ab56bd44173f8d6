//! The daemon through the real serial path against the pty ODrive emulator: the closed
//! loop damps the beam as on the simulated driver, and every fault ends with zero torque
//! then idle commanded, an error naming the cause, and no telemetry row lost before it.

use crate::support;

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::Duration;

use evompc::config::Config;
use evompc::daemon::{run, ExitCode};
use evompc::events::StopReason;
use evompc::RunOptions;
use evompc_drivers::ErrorKind;
use support::Emulator;

use crate::common;
use common::{futex_calls, output_ok, servo_tid, strace_available, trace_lines};

/// One emulator-backed daemon at a time: they are real-time and share two cores.
static SERIAL: Mutex<()> = Mutex::new(());

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("odrive");
    std::fs::create_dir_all(&dir).unwrap();
    // Fresh: outputs are never overwritten without --force.
    let path = dir.join(name);
    let _ = std::fs::remove_file(&path);
    path
}

/// The board watchdog of these tests is 250 ms, not a lab's 50-60 ms, and they tolerate
/// 4 timeouts (the link may be silent (4 + 2) × 20 ms), not the shipped 1 (60 ms): a
/// shared CI machine can hold the emulator off for over 60 ms while the servo waits for a
/// fence, and hold a real-time thread off for 10-50 ms (`evompc latency` alone shows
/// wake-ups past 10 ms there), which a board would rightly answer with its watchdog. A lab PC
/// must meet the shipped value (qualify it with `evompc latency`); these tests check
/// the protocol and the fault handling.
const DRIVER: &str = r#"
[driver]
kind = "odrive"

[driver.odrive]
port = "PORT"
timeout = 0.02
watchdog_timeout = 0.25
error_poll_period = 0.1
tolerated_timeouts = 4

[driver.odrive.motor]
axis = 0

[[driver.odrive.coordinate]]
axis = 1

[[driver.odrive.coordinate]]
axis = 0
"#;

/// config/beam-lab.toml (the lab job) with the given driver section and daemon extras.
fn lab_config(driver: &str, extra_daemon: &str) -> Config {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-lab.toml"))
            .unwrap();
    let text = text
        .replace(
            "deadline_log = \"deadline-misses.jsonl\"",
            &format!("max_generations = 300\n{extra_daemon}"),
        )
        // The emulated board shares this host's CPUs; a real one does not.
        .replace("optimizer_priority = 70", "optimizer_priority = 0");
    Config::parse(&format!("{text}\n{driver}"), Path::new("lab-odrive.toml")).unwrap()
}

/// A light job for fault tests: the pendulum PD (eq. 28) holding φ at 0, 1 ms servo.
/// `[driver]` keys for tests whose subject is not the link's speed: the start-up round
/// trip check measures this shared VM's pty, whose median has been seen at 0.9-1.2 ms
/// under load (50 µs when quiet). Refusing a slow link has its own test.
const ANY_LINK: &str = "slow_link = \"run\"";

fn pd_config(port: &str) -> Config {
    pd_config_with(port, "")
}

/// [`pd_config`] with extra `[driver]` keys.
fn pd_config_with(port: &str, driver_extra: &str) -> Config {
    Config::parse(
        &pd_config_text(port, driver_extra),
        Path::new("pd-odrive.toml"),
    )
    .unwrap()
}

/// The text of [`pd_config_with`].
fn pd_config_text(port: &str, driver_extra: &str) -> String {
    format!(
        r#"
[plant]
kind = "beam"
initial = {{ theta = 0.1 }}

[timing]
servo_period = 0.001
sample_period = 0.04

[servo]
law = "pd"

[[servo.pd]]
channel = "phi"
kp = 5.0
kd = 0.6
velocity = "board"

# As config/beam-odrive.toml: a board's motor has a rating. At 1 kHz these gains leave
# the φ loop under 1 ms of delay margin (kd·T·authority = 1.26), which this shared VM's
# scheduling stalls (5-7 ms seen by cyclictest) exceed: unbounded, the swing grows past
# max_angle and a test of a fault ends on bad data first.
[servo.limits]
torque = [0.5]

[controller]
kind = "pd"

[daemon]
servo_priority = 80
lock_memory = true
{}"#,
        driver(port, driver_extra)
    )
}

/// [`DRIVER`] on `port`, with extra `[driver]` keys.
fn driver(port: &str, extra: &str) -> String {
    DRIVER
        .replace("PORT", port)
        .replace("kind = \"odrive\"", &format!("kind = \"odrive\"\n{extra}"))
}

fn rows(path: &Path) -> Vec<Vec<f64>> {
    let mut r = csv::Reader::from_path(path).unwrap();
    r.records()
        .map(|rec| {
            rec.unwrap()
                .iter()
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

/// A row per T_s (40 ms) from 0 to `end`, strictly increasing, the last sample played. A
/// sample whose every tick fell inside a tolerated outage (a timeout and its resync, on
/// a VM that also stalls; see DRIVER) was never played, so it has no row: a few may be
/// missing, no more.
fn assert_rows_to_the_end(r: &[Vec<f64>], end: f64) {
    let expected = (end / 0.04).round() as usize + 1;
    assert!(
        r.len() + 4 >= expected && r.len() <= expected,
        "{} rows of {expected}",
        r.len()
    );
    assert!(r.windows(2).all(|w| w[1][0] > w[0][0]));
    assert!(r
        .iter()
        .all(|row| ((row[0] / 0.04).round() * 0.04 - row[0]).abs() < 1e-9));
    assert!(
        (r.last().unwrap()[0] - end).abs() < 1e-9,
        "the last sample is played"
    );
}

fn mean_abs_theta_15s(path: &Path) -> f64 {
    let r = rows(path);
    r.iter().map(|row| row[1].abs()).sum::<f64>() / r.len() as f64
}

fn mean_abs_theta_10s(path: &Path) -> f64 {
    let r = rows(path);
    let v: Vec<f64> = r
        .iter()
        .filter(|row| row[0] <= 10.0 + 1e-9)
        .map(|row| row[1].abs())
        .collect();
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn closed_loop_through_the_serial_path_damps_like_the_simulated_driver() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    let tel = scratch("loop-odrive.csv");
    // Its subject is the damping through the serial path, not the link's speed.
    let cfg = lab_config(&driver(&emu.path, ANY_LINK), "");
    let out = run(
        &cfg,
        &RunOptions {
            duration: Some(12.0),
            telemetry: Some(tel.clone()),
            stats_json: None,
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    let e_odrive = mean_abs_theta_10s(&tel);

    let tel_sim = scratch("loop-sim.csv");
    let cfg = lab_config("", "");
    let out_sim = run(
        &cfg,
        &RunOptions {
            duration: Some(12.0),
            telemetry: Some(tel_sim.clone()),
            stats_json: None,
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert_eq!(out_sim.exit_code, ExitCode::Ok);
    let e_sim = mean_abs_theta_10s(&tel_sim);
    eprintln!(
        "mean |θ| over 10 s: odrive/pty {e_odrive:.5}, simulated driver {e_sim:.5}; stats {}",
        out.stats["servo"]["read_us"]
    );
    // Both are wall-clock runs whose optimizer gets what the host leaves it; a loaded
    // host has put them 11 % apart. A wrong sign, axis or stale sample on the serial
    // path is a factor, not a quarter.
    assert!(
        (e_odrive - e_sim).abs() <= 0.25 * e_sim,
        "odrive {e_odrive} vs sim {e_sim}"
    );
    let (t, st) = emu.last_torque_and_state();
    assert_eq!(
        (t, st),
        (Some(0.0), Some(1)),
        "zero torque, then idle, at the end"
    );
}

struct FaultRun {
    reason: StopReason,
    exit: ExitCode,
    rows: Vec<Vec<f64>>,
    stop_t: f64,
    emu: Emulator,
}

/// Runs the PD job for up to 6 s, injecting `fault` after 1 s.
fn with_fault(name: &str, fault: impl FnOnce(&Emulator) + Send) -> FaultRun {
    let emu = Emulator::start(0.1);
    let tel = scratch(&format!("{name}.csv"));
    let cfg = pd_config_with(&emu.path, ANY_LINK);
    let out = std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(1000));
            fault(&emu);
        });
        run(
            &cfg,
            &RunOptions {
                duration: Some(6.0),
                telemetry: Some(tel.clone()),
                stats_json: None,
                ..RunOptions::default()
            },
        )
        .unwrap()
    });
    let stop_t = out.stats["stop"]["t"].as_f64().unwrap();
    FaultRun {
        reason: out.reason,
        exit: out.exit_code,
        rows: rows(&tel),
        stop_t,
        emu,
    }
}

fn assert_safe_fault(r: &FaultRun, kind: ErrorKind, needle: &str) {
    assert_safe_fault_reaching(r, kind, needle, kind != ErrorKind::Lost)
}

/// `board_hears_us`: whether commands still reach the board after the fault (not after
/// an unplug), so the zero-then-idle sequence can be checked on its side.
fn assert_safe_fault_reaching(r: &FaultRun, kind: ErrorKind, needle: &str, board_hears_us: bool) {
    match &r.reason {
        StopReason::Fault(e) => {
            assert_eq!(e.kind(), kind, "{e}");
            assert!(e.to_string().contains(needle), "cause named: {e}");
        }
        other => panic!("expected a driver fault, got {other:?}"),
    }
    assert_eq!(r.exit, ExitCode::Fault);
    assert!(
        r.stop_t > 0.9 && r.stop_t < 5.0,
        "stopped at the fault ({})",
        r.stop_t
    );
    // No telemetry row before the fault is lost.
    for (k, row) in r.rows.iter().enumerate() {
        assert!(
            (row[0] - k as f64 * 0.04).abs() < 1e-9,
            "row {k} at {}",
            row[0]
        );
    }
    // Every sample before the one whose read failed has its row.
    let last = r.rows.last().unwrap()[0];
    assert!(
        r.stop_t - last < 2.0 * 0.04 + 1e-9,
        "rows up to the fault ({last} vs {})",
        r.stop_t
    );
    // The last torque the board received was zero and it was then told to idle (unless
    // the link was gone, when nothing can reach it and the board watchdog stops it).
    if board_hears_us {
        assert_eq!(r.emu.last_torque_and_state(), (Some(0.0), Some(1)));
        let log = r.emu.requests();
        let last_c = log.iter().rposition(|l| l.starts_with("c 0 ")).unwrap();
        let last_idle = log
            .iter()
            .rposition(|l| l == "w axis0.requested_state 1")
            .unwrap();
        assert!(last_idle > last_c, "idle after the zero torque");
    }
}

#[test]
fn fault_device_unplugged() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("unplug", |e| {
        e.faults.disconnect.store(true, Ordering::Relaxed)
    });
    assert_safe_fault(&r, ErrorKind::Lost, "lost");
}

#[test]
fn fault_one_timeout_is_survived() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("timeout-once", |e| {
        e.faults.stall_queries.store(1, Ordering::Relaxed)
    });
    assert_eq!(
        r.reason,
        StopReason::Duration,
        "one late reply reuses the last sample"
    );
    assert_eq!(r.exit, ExitCode::Ok);
    assert_rows_to_the_end(&r.rows, 6.0);
}

#[test]
fn fault_repeated_timeouts() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("stall", |e| e.faults.stall.store(true, Ordering::Relaxed));
    // The stalled board ignores what it is sent (its watchdog stops the motor), but the
    // driver still sent zero torque, then idle: the emulator logs what arrived.
    assert_safe_fault_reaching(&r, ErrorKind::Lost, "stopped replying", true);
}

#[test]
fn fault_garbage_lines() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("garbage", |e| {
        e.faults.garbage.store(true, Ordering::Relaxed)
    });
    match &r.reason {
        StopReason::Fault(e) => assert!(e.to_string().contains("garbage"), "{e}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(r.exit, ExitCode::Fault);
}

#[test]
fn fault_truncated_lines() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("truncated", |e| {
        e.faults.truncate.store(true, Ordering::Relaxed)
    });
    assert!(
        matches!(&r.reason, StopReason::Fault(e) if e.kind() == ErrorKind::Lost),
        "{:?}",
        r.reason
    );
}

#[test]
fn fault_board_error_flag() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("error-flag", |e| {
        e.faults.error_flag.store(true, Ordering::Relaxed)
    });
    assert_safe_fault(&r, ErrorKind::BoardFault, "axis error");
}

#[test]
fn fault_watchdog_expiry() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("watchdog", |e| {
        e.faults.expire_watchdog.store(true, Ordering::Relaxed)
    });
    assert_safe_fault(&r, ErrorKind::BoardFault, "watchdog expired");
}

#[test]
fn fault_nan_measurement() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let r = with_fault("nan", |e| e.faults.nan.store(true, Ordering::Relaxed));
    assert_safe_fault(&r, ErrorKind::BadData, "NaN");
}

#[test]
fn missing_device_at_start_names_the_port_and_never_falls_back_silently() {
    let cfg = pd_config("/dev/evompc-no-such-device");
    let err = run(
        &cfg,
        &RunOptions {
            duration: Some(1.0),
            ..RunOptions::default()
        },
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("/dev/evompc-no-such-device"), "{msg}");
    assert_eq!(err.exit_code(), ExitCode::Setup);
    // With the fallback asked for (loudly logged), the simulated driver runs instead.
    let cfg = pd_config_with("/dev/evompc-no-such-device", "fallback = \"sim\"\n");
    let out = run(
        &cfg,
        &RunOptions {
            duration: Some(0.5),
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert_eq!(out.exit_code, ExitCode::Ok);
}

#[test]
fn permission_denied_names_the_fix() {
    let e = serialport::Error::new(
        serialport::ErrorKind::Io(std::io::ErrorKind::PermissionDenied),
        "Permission denied",
    );
    let d = evompc::drivers::odrive::open_error("/dev/ttyACM0", &e);
    assert_eq!(d.kind(), ErrorKind::Setup);
    assert!(d
        .to_string()
        .contains("permission denied opening /dev/ttyACM0"));
    assert!(d.to_string().contains("dialout"));
}

#[test]
fn reconnects_and_rearms_with_backoff_when_configured() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    let tel = scratch("reconnect.csv");
    let cfg = pd_config_with(
        &emu.path,
        &format!("on_fault = \"reconnect\"\nreconnect_attempts = 20\n{ANY_LINK}"),
    );
    assert_eq!(cfg.driver().reconnect_attempts, 20);
    let out = std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(1000));
            emu.faults.stall.store(true, Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(1500));
            emu.faults.stall.store(false, Ordering::Relaxed);
        });
        run(
            &cfg,
            &RunOptions {
                duration: Some(5.0),
                telemetry: Some(tel.clone()),
                stats_json: None,
                ..RunOptions::default()
            },
        )
        .unwrap()
    });
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    assert!(
        out.stats["reconnects"].as_u64().unwrap() >= 1,
        "{}",
        out.stats
    );
    let log = emu.requests();
    let arms = log
        .iter()
        .filter(|l| *l == "w axis0.requested_state 8")
        .count();
    assert!(arms >= 2, "re-armed ({arms} arm requests)");
    // Zero torque and idle were sent at the fault, before the re-arm.
    let first_idle = log
        .iter()
        .position(|l| l == "w axis0.requested_state 1")
        .unwrap();
    let rearm = log
        .iter()
        .rposition(|l| l == "w axis0.requested_state 8")
        .unwrap();
    assert!(first_idle < rearm);
    assert_eq!(log[first_idle - 1], "c 0 0.000000");
    // Telemetry resumed after the outage.
    let r = rows(&tel);
    assert!(
        r.last().unwrap()[0] > 4.5,
        "ran to the end: {}",
        r.last().unwrap()[0]
    );
}

#[test]
fn the_shipped_odrive_config_drives_the_emulator() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-odrive.toml"),
    )
    .unwrap()
    .replace("/dev/ttyACM0", &emu.path)
    .replace(
        "deadline_log = \"deadline-misses.jsonl\"",
        "max_generations = 300",
    )
    // The emulated board shares this host's CPUs; a real one does not.
    .replace("optimizer_priority = 70", "optimizer_priority = 0")
    // See DRIVER: a shared machine's stalls would trip a 50 ms board watchdog, and two
    // 1 ms round trips per 1 ms cycle over the pty leave no room for a stall between two
    // queries.
    .replace("watchdog_timeout = 0.05 ", "watchdog_timeout = 0.25 ")
    .replace("tolerated_timeouts = 1 ", "tolerated_timeouts = 3 ");
    let cfg_path = scratch("beam-odrive.toml");
    std::fs::write(&cfg_path, text).unwrap();
    let tel = scratch("beam-odrive.csv");
    output_ok(
        std::process::Command::new(env!("CARGO_BIN_EXE_evompc"))
            .args(["run", "--duration", "8", "--config"])
            .arg(&cfg_path)
            .arg("--telemetry")
            .arg(&tel),
    );
    let r = rows(&tel);
    assert_rows_to_the_end(&r, 8.0);
    // Damped: the last two seconds swing far less than the first.
    let amp = |a: f64, b: f64| {
        r.iter()
            .filter(|row| row[0] >= a && row[0] < b)
            .map(|row| row[1].abs())
            .fold(0.0, f64::max)
    };
    let (early, late) = (amp(0.0, 2.0), amp(6.0, 8.0));
    eprintln!("beam-odrive.toml through the pty: max |θ| {early:.4} early, {late:.4} late");
    assert!(late < 0.3 * early);
    assert_eq!(emu.last_torque_and_state(), (Some(0.0), Some(1)));
}

#[test]
fn permission_denied_on_open_names_the_port_and_the_fix() {
    // Root may open anything; run the probe as `nobody`, to whom a root-owned pty slave
    // (mode 620, group tty) is closed.
    let root = unsafe { libc::geteuid() } == 0;
    if !common::available(
        "root and runuser (to test as an unprivileged user)",
        root && common::has_command("runuser"),
    ) {
        return;
    }
    let emu = Emulator::start(0.1);
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-odrive.toml"),
    )
    .unwrap()
    .replace("/dev/ttyACM0", &emu.path);
    let dir = std::env::temp_dir().join(format!("evompc-perm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("odrive.toml");
    std::fs::write(&cfg, text).unwrap();
    let _ = std::process::Command::new("chmod")
        .arg("-R")
        .arg("a+rX")
        .arg(&dir)
        .status();
    let out = std::process::Command::new("runuser")
        .args(["-u", "nobody", "--"])
        .arg(env!("CARGO_BIN_EXE_evompc"))
        .args(["probe", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if stderr.contains("Permission denied")
        && stderr.contains("evompc")
        && !stderr.contains(&emu.path)
    {
        common::available(
            &format!("a binary `nobody` may run (stderr: {stderr})"),
            false,
        );
        return;
    }
    assert!(!out.status.success());
    assert!(
        stderr.contains(&format!("permission denied opening {}", emu.path)),
        "{stderr}"
    );
    assert!(stderr.contains("dialout"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_watchdog_shorter_than_a_timeout_and_resync_is_refused() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-odrive.toml"),
    )
    .unwrap()
    .replace("watchdog_timeout = 0.05 ", "watchdog_timeout = 0.02 ");
    let err = Config::parse(&text, Path::new("beam-odrive.toml")).unwrap_err();
    assert_eq!(err.key(), Some("driver.odrive.watchdog_timeout"), "{err}");
    assert!(err.to_string().contains("resync"), "{err}");
}

#[test]
fn the_servo_thread_never_waits_on_a_futex_across_a_reconnect() {
    if !strace_available() {
        return;
    }
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    let cfg = scratch("futex-reconnect.toml");
    let text = pd_config_text(
        &emu.path,
        &format!("on_fault = \"reconnect\"\nreconnect_attempts = 20\n{ANY_LINK}"),
    );
    std::fs::write(&cfg, text).unwrap();
    let stats = scratch("futex-reconnect.json");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_evompc"))
        .args(["run", "--duration", "6", "--config"])
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let tid = servo_tid(child.id()).expect("the servo thread is named evompc-servo");
    let trace = scratch("futex-reconnect.trace");
    let mut tracer = std::process::Command::new("timeout")
        .args(["-s", "INT", "4", "strace", "--seccomp-bpf", "-f"])
        .args(["-e", "trace=futex,openat", "-o"])
        .arg(&trace)
        .args(["-p", &child.id().to_string()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // The link stalls for 1.5 s under the tracer: a fault, the hand-off to the
    // supervisor, the servo keeping its period without a link, the reopened link back.
    std::thread::sleep(Duration::from_millis(700));
    emu.faults.stall.store(true, Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(1500));
    emu.faults.stall.store(false, Ordering::Relaxed);
    tracer.wait().unwrap();
    assert!(child.wait().unwrap().success());
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert!(s["reconnects"].as_u64().unwrap() >= 1, "{}", s);
    let (waits, _) = futex_calls(&trace, tid);
    assert!(waits.is_empty(), "the servo thread waited: {waits:?}");
    // The reconnect happened under the tracer, and off the servo thread: another thread
    // opened the port again; the servo opened nothing.
    let (servo, others) = trace_lines(&trace, tid);
    let opens_port = |l: &String| l.contains("openat") && l.contains(emu.path.as_str());
    assert!(
        others.iter().any(opens_port),
        "the port was reopened while traced"
    );
    assert!(!servo.iter().any(|l| l.contains("openat")), "{servo:?}");
}

/// config/beam-shaper.toml (the reference shaper over the θ PD, T_servo = T_s = 40 ms) on
/// the emulated board: the beam job with the most margin below half the free response
/// (0.34 of it on the simulated driver, where the PD alone is at 0.45).
fn beam_shaper_on_board(port: &str) -> Config {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-shaper.toml"),
    )
    .unwrap();
    let text = format!(
        "{text}\n[daemon]\nservo_priority = 80\nlock_memory = true\noptimizer_priority = 0\n{}",
        DRIVER.replace("PORT", port)
    );
    Config::parse(&text, Path::new("beam-shaper-odrive.toml")).unwrap()
}

/// The text of [`beam_pd_on_board`].
fn beam_pd_text(port: &str) -> String {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-pd.toml"))
            .unwrap();
    format!(
        "{text}\n[daemon]\nservo_priority = 80\nlock_memory = true\n{}",
        DRIVER.replace("PORT", port)
    )
}

/// [`beam_shaper_on_board`] for the chapter's 15 s, telemetry to `name`; it must end
/// cleanly.
fn beam_shaper_for_15s(emu: &Emulator, name: &str) -> (evompc::daemon::RunOutcome, PathBuf) {
    let tel = scratch(name);
    let out = run(
        &beam_shaper_on_board(&emu.path),
        &RunOptions {
            duration: Some(15.0),
            telemetry: Some(tel.clone()),
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    (out, tel)
}

/// Mean |θ| over the first 15 s (the chapter's run) of the free beam, on the simulated
/// driver's clock.
fn free_mean_abs_theta_15s() -> f64 {
    let cfg =
        Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-free.toml")).unwrap();
    let out = evompc::sim::Simulation::new(&cfg)
        .run(&evompc::RunOptions {
            duration: Some(15.0),
            keep_rows: true,
            ..Default::default()
        })
        .unwrap();
    let v: Vec<f64> = out.rows.iter().map(|r| r.as_slice()[1].abs()).collect();
    v.iter().sum::<f64>() / v.len() as f64
}

/// Every θ and φ in the telemetry is a value the board sent for that axis: no reply was
/// ever taken for another query.
fn assert_measurements_come_from_their_own_axis(emu: &Emulator, rows: &[Vec<f64>]) {
    let answers = emu.answers.lock().unwrap().clone();
    let sent = |axis: usize| -> Vec<f64> {
        answers
            .iter()
            .filter(|(a, _)| *a == axis)
            .filter_map(|(_, text)| text.split_whitespace().next()?.parse::<f64>().ok())
            .map(|turns| turns * std::f64::consts::TAU)
            .collect()
    };
    let (axis1, axis0) = (sent(1), sent(0));
    for r in rows {
        let (theta, phi) = (r[1], r[2]);
        assert!(
            axis1.iter().any(|v| (v - theta).abs() < 1e-9),
            "θ = {theta} at t = {} was never sent for axis 1",
            r[0]
        );
        assert!(
            axis0.iter().any(|v| (v - phi).abs() < 1e-9),
            "φ = {phi} at t = {} was never sent for axis 0",
            r[0]
        );
    }
}

#[test]
fn with_1ms_replies_the_beam_job_damps_at_a_period_the_link_allows() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    emu.faults.reply_delay_us.store(1000, Ordering::Relaxed);
    let (out, tel) = beam_shaper_for_15s(&emu, "rtt-1ms.csv");
    let damped = mean_abs_theta_15s(&tel);
    let free = free_mean_abs_theta_15s();
    eprintln!(
        "1 ms replies at 40 ms: mean |θ| {damped:.5} (free {free:.5}); read {}; overruns {}",
        out.stats["servo"]["read_us"], out.stats["servo"]["overruns"]
    );
    assert!(damped < 0.5 * free, "{damped} vs free {free}");
    // One round trip per cycle, not one per query: the second query of a cycle reaches
    // the board while the first one's reply (1 ms away) is still in flight. Counted on
    // the board's side, so a loaded host's slow reads cannot blur it.
    let in_flight = emu.in_flight_at_query.lock().unwrap().clone();
    let pipelined = in_flight.iter().filter(|&&n| n >= 1).count();
    eprintln!(
        "{pipelined} of {} queries arrived with a reply in flight",
        in_flight.len()
    );
    assert!(
        3 * pipelined >= in_flight.len(),
        "{pipelined} of {} queries arrived with a reply in flight",
        in_flight.len()
    );
    // No overrun from the link; this shared VM now and then stalls a thread for up to
    // ~50 ms (see DRIVER), which one 40 ms period cannot absorb: at most one such.
    let overruns = out.stats["servo"]["overruns"].as_u64().unwrap();
    assert!(overruns <= 1, "{}", out.stats["servo"]);
    assert_measurements_come_from_their_own_axis(&emu, &rows(&tel));
}

#[test]
fn at_1ms_a_link_with_1ms_replies_is_refused_naming_the_round_trip_and_the_period_that_fits() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    emu.faults.reply_delay_us.store(1000, Ordering::Relaxed);
    let err = run(&pd_config(&emu.path), &RunOptions::default()).unwrap_err();
    let msg = err.to_string();
    assert_eq!(err.exit_code(), ExitCode::Setup, "{msg}");
    assert!(
        msg.contains("round trip") && msg.contains(&emu.path),
        "{msg}"
    );
    let shortest: f64 = msg
        .split("the shortest servo period this link allows is ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no shortest period in: {msg}"));
    assert!((1.5..10.0).contains(&shortest), "{shortest} ms: {msg}");
    // Nothing was armed: the board never heard a closed-loop request.
    assert!(!emu
        .requests()
        .iter()
        .any(|l| l.starts_with("w axis0.requested_state 8")));
}

#[test]
fn unsolicited_lines_and_1ms_replies_cost_nothing() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    emu.faults.reply_delay_us.store(1000, Ordering::Relaxed);
    emu.faults.unsolicited_every.store(40, Ordering::Relaxed);
    let (out, tel) = beam_shaper_for_15s(&emu, "unsolicited.csv");
    let damped = mean_abs_theta_15s(&tel);
    assert!(damped < 0.5 * free_mean_abs_theta_15s(), "{damped}");
    assert_measurements_come_from_their_own_axis(&emu, &rows(&tel));
    // The board printed one line nobody asked for per 40 replies: each counted, skipped.
    let link = &out.stats["link"];
    let (queries, skipped) = (
        link["queries"].as_u64().unwrap(),
        link["unsolicited_lines"].as_u64().unwrap(),
    );
    assert!(skipped > 0 && skipped.abs_diff(queries / 40) <= 2, "{link}");
    assert_eq!(link["timeouts"], 0, "{link}");
}

#[test]
fn one_reply_50ms_late_is_survived_and_never_answers_another_query() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    let tel = scratch("late-once.csv");
    // A reply 50 ms late, inside the 120 ms the link may be silent here (see DRIVER).
    let cfg = pd_config_with(&emu.path, ANY_LINK);
    let out = run_switching(&cfg, 4.0, Some(&tel), || {
        emu.faults.late_once_ms.store(50, Ordering::Relaxed)
    });
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    let r = rows(&tel);
    assert_rows_to_the_end(&r, 4.0);
    assert_measurements_come_from_their_own_axis(&emu, &r);
    // Counted: the timeout, the late replies discarded behind the fence, the cycles held
    // on the previous sample meanwhile.
    let link = &out.stats["link"];
    assert!(link["timeouts"].as_u64().unwrap() >= 1, "{link}");
    assert!(link["late_replies"].as_u64().unwrap() >= 1, "{link}");
    assert!(link["held_cycles"].as_u64().unwrap() >= 1, "{link}");
}

#[test]
fn slow_down_runs_at_the_shortest_period_the_link_allows_that_divides_t_s() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    emu.faults.reply_delay_us.store(1000, Ordering::Relaxed);
    // The θ PD of beam-pd.toml asked for at 1 ms, which a 1 ms reply cannot keep.
    let text = beam_pd_text(&emu.path)
        .replace("servo_period = 0.04 ", "servo_period = 0.001 ")
        .replace(
            "kind = \"odrive\"",
            "kind = \"odrive\"\nslow_link = \"slow-down\"",
        );
    let cfg = Config::parse(&text, Path::new("slow-down.toml")).unwrap();
    assert_eq!(cfg.timing().servo_period, 0.001);
    let tel = scratch("slow-down.csv");
    let out = run(
        &cfg,
        &RunOptions {
            duration: Some(3.0),
            telemetry: Some(tel.clone()),
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    let period_us = out.stats["run"]["servo_period_us"].as_f64().unwrap();
    let per_sample = 40_000.0 / period_us;
    assert!(period_us >= 1500.0, "{period_us} µs");
    assert!(
        (per_sample - per_sample.round()).abs() < 1e-6,
        "{period_us} µs does not divide T_s"
    );
    assert_eq!(out.stats["run"]["sample_period_us"], 40_000.0);
    assert_rows_to_the_end(&rows(&tel), 3.0);

    // Explicit filter coefficients belong to one period: refused, naming the key.
    let fixed = text.replace(
        "[controller]",
        "[servo.velocity]\na = 0.99\nb = 10.0\n\n[controller]",
    );
    let cfg = Config::parse(&fixed, Path::new("slow-down-ab.toml")).unwrap();
    let err = run(&cfg, &RunOptions::default()).unwrap_err().to_string();
    assert!(
        err.contains("servo.velocity.a") && err.contains("refusing to start"),
        "{err}"
    );
}

#[test]
fn a_port_that_is_not_a_serial_device_says_so() {
    let text = pd_config_text("/dev/null", "");
    let cfg = Config::parse(&text, Path::new("null.toml")).unwrap();
    let err = evompc::drivers::probe(cfg.driver())
        .unwrap_err()
        .to_string();
    assert!(err.contains("/dev/null is not a serial port"), "{err}");
    assert!(!err.contains("typewriter"), "{err}");
}

#[test]
fn identify_recovers_the_beam_from_a_run_through_the_serial_path_and_a_noisy_encoder() {
    use evompc::identify::{identify, IdentifyRequest};
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    // 0.2 mrad of noise on both encoders, then 8192 counts per turn.
    emu.faults.noise_urad.store(200, Ordering::Relaxed);
    let tel = scratch("identify-odrive.csv");
    let text = format!(
        "{}\n{}",
        common::shipped("beam-identify.toml"),
        driver(&emu.path, ANY_LINK)
    );
    let cfg = Config::parse(&text, Path::new("identify-odrive.toml")).unwrap();
    let out = run(
        &cfg,
        &RunOptions {
            duration: Some(10.0),
            telemetry: Some(tel.clone()),
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    // The logged positions are the board's; its rates are not trusted.
    let wrong = text.replace(
        "initial = { theta = 0.1 }",
        "initial = { theta = 0.1 }\nparams = { K1 = 20.0, C1d = 0.011, C2d = 0.035 }",
    );
    let cfg = Config::parse(&wrong, Path::new("identify-odrive.toml")).unwrap();
    let req = IdentifyRequest {
        fit: ["K1", "C1d", "C2d"].map(String::from).to_vec(),
        columns: vec![],
        outputs: vec![],
        free: ["theta", "phi", "theta_dot", "phi_dot"]
            .map(String::from)
            .to_vec(),
        window: 100,
    };
    let id = identify(&cfg, &evompc::Registry::builtin(), &tel, &req).unwrap();
    eprintln!("{}", id.snippet(&tel));
    for (p, truth) in id.parameters.iter().zip([25.3, 0.008, 0.05]) {
        let rel = (p.value - truth).abs() / truth;
        // K1 and C2d within 5 %; the beam's damping, weakly excited in 10 s, within
        // three of its own standard errors.
        let ok = rel <= 0.05 || (p.name == "C1d" && (p.value - truth).abs() <= 3.0 * p.std_error);
        assert!(
            ok,
            "{}: {} ± {} against {truth}",
            p.name, p.value, p.std_error
        );
    }
}

/// The θ PD of beam-pd.toml at T_servo = 1 ms on a board that answers at once, under
/// `slow_link = POLICY`, whose replies take 2.5 ms from 1.5 s on, for 6 s.
fn turns_slow(policy: &str) -> (evompc::daemon::RunOutcome, PathBuf) {
    turns_slower(policy, 0, 2500)
}

/// [`turns_slow`] on a board whose replies take `from_us` at start and `to_us` from 1.5 s.
fn turns_slower(policy: &str, from_us: u32, to_us: u32) -> (evompc::daemon::RunOutcome, PathBuf) {
    let emu = Emulator::start(0.1);
    emu.faults.reply_delay_us.store(from_us, Ordering::Relaxed);
    let text = beam_pd_text(&emu.path)
        .replace("servo_period = 0.04 ", "servo_period = 0.001 ")
        .replace(
            "kind = \"odrive\"",
            &format!("kind = \"odrive\"\nslow_link = \"{policy}\""),
        );
    let cfg = Config::parse(&text, Path::new("turns-slow.toml")).unwrap();
    let tel = scratch(&format!("turns-slow-{policy}-{from_us}-{to_us}.csv"));
    let out = run_switching(&cfg, 6.0, Some(&tel), || {
        emu.faults.reply_delay_us.store(to_us, Ordering::Relaxed)
    });
    (out, tel)
}

/// `cfg` run for `seconds` (telemetry to `tel`), with `switch` thrown 1.5 s in: a fault
/// that arrives while the rig runs.
fn run_switching(
    cfg: &Config,
    seconds: f64,
    tel: Option<&Path>,
    switch: impl FnOnce() + Send,
) -> evompc::daemon::RunOutcome {
    std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(1500));
            switch();
        });
        run(
            cfg,
            &RunOptions {
                duration: Some(seconds),
                telemetry: tel.map(Path::to_path_buf),
                ..RunOptions::default()
            },
        )
        .unwrap()
    })
}

#[test]
fn a_board_that_turns_slow_mid_run_gets_a_longer_period_from_a_sample_boundary() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (out, tel) = turns_slow("slow-down");
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    let link = &out.stats["link"];
    eprintln!("slow-down: link {link}; servo {}", out.stats["servo"]);
    assert!(link["slowdowns"].as_u64().unwrap() >= 1, "{link}");
    // 2.5 ms fits two thirds of 4 ms, the shortest period that divides T_s = 40 ms.
    let period = link["servo_period_us"].as_f64().unwrap();
    assert!((4000.0..=10_000.0).contains(&period), "{link}");
    assert_rows_to_the_end(&rows(&tel), 6.0);
}

#[test]
fn a_board_slowed_down_at_start_that_slows_further_is_slowed_again_not_stopped() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // 1 ms replies give T_s/n at start with n a multiple of 2 or 3 (never a prime such as
    // 23, which no stride under the stall bound divides); 2 ms replies later no longer fit
    // two thirds of that period, but fit a multiple of it.
    let (out, tel) = turns_slower("slow-down", 1000, 2000);
    eprintln!("{}; link {}", out.stats["run"], out.stats["link"]);
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    let start_us = out.stats["run"]["servo_period_us"].as_f64().unwrap();
    let n = (40_000.0 / start_us).round() as u64;
    assert!(n % 2 == 0 || n % 3 == 0, "T_s/{n} at start");
    let link = &out.stats["link"];
    assert!(link["slowdowns"].as_u64().unwrap() >= 1, "{link}");
    let period = link["servo_period_us"].as_f64().unwrap();
    assert!(period >= 2.0 * start_us - 1e-6, "{link}");
    assert_rows_to_the_end(&rows(&tel), 6.0);
}

#[test]
fn a_board_that_turns_slow_mid_run_under_refuse_stops_safely_with_the_figure() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (out, tel) = turns_slow("refuse");
    assert_eq!(out.exit_code, ExitCode::Fault, "{:?}", out.reason);
    let reason = out.stats["stop"]["reason"].as_str().unwrap().to_string();
    eprintln!("refuse: {reason} at t = {}", out.stats["stop"]["t"]);
    assert!(
        reason.contains("the board took") && reason.contains("ms to answer"),
        "{reason}"
    );
    assert_eq!(out.stats["stop"]["last_command"][0], 0.0, "{}", out.stats);
    // Within about a second of the board turning slow, not at the end of the run.
    let last_t = rows(&tel).last().unwrap()[0];
    assert!((1.5..4.0).contains(&last_t), "stopped at t = {last_t}");
}

#[test]
fn a_stall_the_board_caused_is_named_as_the_boards() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let emu = Emulator::start(0.1);
    let log = scratch("board-stall.jsonl");
    let text = pd_config_text(&emu.path, ANY_LINK).replace(
        "lock_memory = true\n",
        &format!(
            "lock_memory = true\nstall_after = 0.005\ndeadline_log = \"{}\"\n",
            log.display()
        ),
    );
    let cfg = Config::parse(&text, Path::new("board-stall.toml")).unwrap();
    // Past the 20 ms timeout: the tick waits that long on the board.
    let out = run_switching(&cfg, 3.0, None, || {
        emu.faults.late_once_ms.store(50, Ordering::Relaxed)
    });
    assert_eq!(out.exit_code, ExitCode::Ok, "{:?}", out.reason);
    let stalls: Vec<serde_json::Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|r| r["kind"] == "stall")
        .collect();
    let by_board = stalls
        .iter()
        .find(|r| r["board_s"].as_f64().unwrap_or(0.0) >= 0.5 * r["gap_s"].as_f64().unwrap_or(1.0));
    assert!(by_board.is_some(), "no stall the board made: {stalls:?}");
}
