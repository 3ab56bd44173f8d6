//! The real-time daemon, `evompc run`: a servo thread at T_servo on absolute deadlines, an
//! optimizer thread running the EA until each interval's deadline, a logger thread, a
//! signal thread, and the supervising main thread (systemd readiness and watchdog).
//!
//! Invariant: the servo thread owns the driver and is the only thread that commands it;
//! every way out of the daemon — duration, SIGTERM/SIGINT, a driver fault, a panic in any
//! thread — passes through its safe stop (zero torque, disarm) before the process exits,
//! and telemetry is flushed afterwards. Exit codes are listed in [`ExitCode`].

pub mod bench;
pub mod events;
pub mod latency;
pub mod logger;
pub mod mpc;
pub mod rt;
pub mod servo;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use evompc_drivers::sim::{SimDriver, SimOptions};
use evompc_drivers::{Driver, DriverError};
use serde_json::json;

use crate::config::{Config, ControllerSpec, DriverSpec};
use crate::mpc::controller::Planner;
use crate::outer::{self, Outer};
use crate::servo::Servo;
use crate::telemetry::Recorder;
use events::{Event, EventSink, StopReason};
use logger::{LoggerConfig, LoggerFlags};
use servo::{ServoCore, RUN, STOP, STOP_NOW};

/// Process exit codes of `evompc run` (documented in docs/daemon.md; systemd's
/// `Restart=on-failure` restarts on every non-zero one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ExitCode {
    /// Clean stop: duration elapsed, or SIGTERM / first SIGINT.
    Ok = 0,
    /// Could not start: configuration, driver set-up, files.
    Setup = 1,
    /// The driver faulted, or the law produced a non-finite command, at run time.
    Fault = 3,
    /// A thread panicked or died.
    Internal = 4,
    /// Second SIGINT: stopped at once, telemetry not fully drained.
    Interrupted = 130,
}

/// Why the daemon could not run.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The driver could not be set up or armed.
    #[error("driver: {0}")]
    Driver(#[from] DriverError),
    /// The MPC could not be set up.
    #[error(transparent)]
    Mpc(#[from] crate::mpc::problem::ProblemError),
    /// Telemetry schema.
    #[error(transparent)]
    Schema(#[from] crate::telemetry::TooManyColumns),
    /// A file.
    #[error("{0}")]
    Io(String),
    /// A thread could not be started.
    #[error("cannot start thread: {0}")]
    Thread(std::io::Error),
}

impl DaemonError {
    /// The exit code for this error.
    pub fn exit_code(&self) -> ExitCode {
        ExitCode::Setup
    }
}

/// Options of one daemon run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Stop after this long (s); run until a signal otherwise.
    pub duration: Option<f64>,
    /// Telemetry CSV.
    pub telemetry: Option<PathBuf>,
    /// Statistics JSON written at exit.
    pub stats_json: Option<PathBuf>,
}

/// How a run ended.
#[derive(Debug)]
pub struct RunOutcome {
    /// Why the servo stopped.
    pub reason: StopReason,
    /// The process exit code.
    pub exit_code: ExitCode,
    /// The statistics document.
    pub stats: serde_json::Value,
}

fn sim_driver(cfg: &Config) -> Result<Box<dyn Driver>, DaemonError> {
    let mut realism = cfg.sim_realism.clone();
    realism.seed = cfg.seed;
    Ok(Box::new(
        SimDriver::new(
            cfg.plant.build(),
            SimOptions {
                max_substep: cfg.plant.substep,
                initial: cfg.plant.initial.clone(),
            },
        )?
        .with_realism(realism)?,
    ))
}

fn build_driver(cfg: &Config) -> Result<Box<dyn Driver>, DaemonError> {
    match &cfg.driver {
        DriverSpec::Sim => sim_driver(cfg),
        DriverSpec::Odrive {
            options,
            fallback_to_sim,
        } => match evompc_drivers::odrive::open(options.clone()) {
            Ok(d) => Ok(Box::new(d)),
            Err(e) if *fallback_to_sim => {
                tracing::error!(
                    "{e}; FALLING BACK TO THE SIMULATED DRIVER as [driver] fallback = \"sim\" asks: no hardware is being controlled"
                );
                sim_driver(cfg)
            }
            Err(e) => Err(e.into()),
        },
    }
}

/// The daemon's parts before any thread starts: the servo loop, the optimizer side (for
/// the MPC), the event ring's consumer and the shared flags.
pub struct Assembly {
    /// The servo loop.
    pub core: ServoCore,
    /// The optimizer's planner, channel ends and timing, for `controller = "mpc"`.
    pub optimizer: Option<(Planner, mpc::OptimizerLinks, mpc::OptimizerTiming)>,
    /// The logger's end of the event ring.
    pub events: rtrb::Consumer<Event>,
    /// Telemetry columns.
    pub schema: crate::telemetry::Schema,
    /// Stop request (see [`servo::STOP`]).
    pub stop: Arc<AtomicU8>,
    /// Incremented by every completed servo tick.
    pub heartbeat: Arc<AtomicU64>,
    /// Events lost to a full ring.
    pub dropped: Arc<AtomicU64>,
    /// H (samples per interval), 1 without MPC.
    pub interval: u64,
}

/// Builds the daemon's parts from a configuration (no thread, no real-time set-up).
pub fn assemble(cfg: &Config) -> Result<Assembly, DaemonError> {
    let d = &cfg.daemon;
    let driver = build_driver(cfg)?;
    let inputs = driver.inputs();
    let period = cfg.timing.servo_period;
    let ts = cfg.timing.sample_period();

    let stop = Arc::new(AtomicU8::new(RUN));
    let heartbeat = Arc::new(AtomicU64::new(0));
    let dropped = Arc::new(AtomicU64::new(0));

    // The outer controller, and for the MPC the optimizer side.
    let mut optimizer = None;
    let (outer, interval): (Box<dyn Outer>, u64) = match &cfg.controller {
        ControllerSpec::Mpc(spec) => {
            let planner = Planner::new(spec, ts, cfg.seed)?;
            let plan_len = planner.plan_len();
            let (links, opt_links) = mpc::links(plan_len, spec.blocks.len());
            let timing = mpc::OptimizerTiming {
                ts,
                h: u64::from(spec.interval),
                margin: spec.deadline_margin,
                max_generations: d.max_generations,
                delay: d.optimizer_delay,
                delay_after: d.optimizer_delay_after,
                fail_after: d.fail_optimizer_after,
            };
            optimizer = Some((planner, opt_links, timing));
            (
                Box::new(mpc::AsyncMpc::new(
                    spec,
                    ts,
                    links,
                    plan_len,
                    d.on_plan_exhausted,
                )),
                u64::from(spec.interval),
            )
        }
        _ => (outer::from_config(cfg)?, 1),
    };
    let plant_model = cfg.plant.build();
    let recorder = Recorder::new(plant_model.as_ref(), cfg, outer.as_ref())?;
    let schema = recorder.schema().clone();
    let servo = Servo::new(&cfg.servo, period, inputs, outer.reference_mode());
    let (tx, rx) = rtrb::RingBuffer::new(1 << 15);
    let core = ServoCore::new(
        driver,
        servo,
        outer,
        recorder,
        EventSink::new(tx, dropped.clone()),
        cfg.timing.servo_per_sample,
        period,
        stop.clone(),
        heartbeat.clone(),
    );
    let core = match (&cfg.driver, cfg.reconnect_attempts) {
        (DriverSpec::Odrive { options, .. }, n) if n > 0 => {
            let opts = options.clone();
            core.with_reconnect(servo::Reconnect {
                open: Box::new(move || {
                    evompc_drivers::odrive::open(opts.clone())
                        .map(|d| Box::new(d) as Box<dyn Driver>)
                }),
                attempts: n,
            })
        }
        _ => core,
    };
    Ok(Assembly {
        core,
        optimizer,
        events: rx,
        schema,
        stop,
        heartbeat,
        dropped,
        interval,
    })
}

/// Runs the daemon until the duration elapses, a signal arrives, or a fault.
pub fn run(cfg: &Config, opts: &RunOptions) -> Result<RunOutcome, DaemonError> {
    let d = &cfg.daemon;
    let preempt_rt = rt::kernel_is_preempt_rt();
    if !preempt_rt {
        tracing::info!("kernel is not PREEMPT_RT: expect wake-up latencies of tens of µs and occasional ms outliers");
    }
    let mut mlocked = false;
    if d.lock_memory {
        match rt::lock_memory() {
            Ok(()) => mlocked = true,
            Err(w) => tracing::warn!("{w}"),
        }
    }
    let period = cfg.timing.servo_period;
    let ts = cfg.timing.sample_period();
    let Assembly {
        mut core,
        optimizer,
        events: rx,
        schema,
        stop,
        heartbeat,
        dropped,
        interval,
    } = assemble(cfg)?;
    let flags = LoggerFlags {
        done: Arc::new(AtomicBool::new(false)),
        abort: Arc::new(AtomicBool::new(false)),
        reopen: Arc::new(AtomicBool::new(false)),
        dropped: dropped.clone(),
    };

    // Signals: SIGTERM/SIGINT stop safely; a second SIGINT stops at once; SIGHUP reopens.
    let mut signals = signal_hook::iterator::Signals::new([
        signal_hook::consts::SIGTERM,
        signal_hook::consts::SIGINT,
        signal_hook::consts::SIGHUP,
    ])
    .map_err(|e| DaemonError::Io(format!("cannot install signal handlers: {e}")))?;
    let sig_handle = signals.handle();
    let sig_stop = stop.clone();
    let sig_reopen = flags.reopen.clone();
    let sig_abort = flags.abort.clone();
    let signal_thread = std::thread::Builder::new()
        .name("evompc-signals".into())
        .spawn(move || {
            for sig in signals.forever() {
                match sig {
                    signal_hook::consts::SIGHUP => sig_reopen.store(true, Ordering::Relaxed),
                    signal_hook::consts::SIGINT if sig_stop.load(Ordering::Relaxed) != RUN => {
                        sig_stop.store(STOP_NOW, Ordering::Relaxed);
                        sig_abort.store(true, Ordering::Relaxed);
                    }
                    _ => {
                        let _ = sig_stop.compare_exchange(
                            RUN,
                            STOP,
                            Ordering::Relaxed,
                            Ordering::Relaxed,
                        );
                    }
                }
            }
        })
        .map_err(DaemonError::Thread)?;

    let logger_cfg = LoggerConfig {
        telemetry: opts.telemetry.clone().or_else(|| cfg.telemetry.clone()),
        schema,
        deadline_log: d.deadline_log.clone(),
        summary_interval: d.summary_interval,
        servo_period: period,
        interval,
        sample_period: ts,
    };
    let logger_flags = flags.clone();
    let logger = std::thread::Builder::new()
        .name("evompc-logger".into())
        .spawn(move || logger::logger_loop(logger_cfg, rx, logger_flags))
        .map_err(DaemonError::Thread)?;

    let mut rt_reports = serde_json::Map::new();
    let (rt_tx, rt_rx) = crossbeam_channel::bounded::<(&'static str, rt::RtReport)>(2);
    let optimizer_thread = match optimizer {
        Some((planner, links, timing)) => {
            let (prio, cpu, tx, stop) = (
                d.optimizer_priority,
                d.optimizer_cpu,
                rt_tx.clone(),
                stop.clone(),
            );
            Some(
                std::thread::Builder::new()
                    .name("evompc-optimizer".into())
                    .spawn(move || {
                        let _ = tx.send(("optimizer", rt::setup_current_thread(prio, cpu)));
                        mpc::optimizer_loop(planner, links, timing, stop);
                    })
                    .map_err(DaemonError::Thread)?,
            )
        }
        None => None,
    };

    let last_tick = match opts.duration {
        Some(s) => ((s / period) + 1e-9).floor() as u64,
        None => u64::MAX,
    };
    let (armed_tx, armed_rx) = crossbeam_channel::bounded::<Result<(), DriverError>>(1);
    let (prio, cpu) = (d.servo_priority, d.servo_cpu);
    let servo_thread = std::thread::Builder::new()
        .name("evompc-servo".into())
        .spawn(move || {
            let _ = rt_tx.send(("servo", rt::setup_current_thread(prio, cpu)));
            if let Err(e) = core.arm(0.0) {
                let _ = armed_tx.send(Err(e));
                return StopReason::Internal("driver could not be armed");
            }
            // Start on a whole millisecond a little ahead, so the first sleep is real.
            let start = (rt::now_ns() / 1_000_000 + 2) * 1_000_000;
            mpc::START_NS.store(start, Ordering::Relaxed);
            let _ = armed_tx.send(Ok(()));
            core.run(start, last_tick)
        })
        .map_err(DaemonError::Thread)?;

    for _ in 0..2 {
        if let Ok((who, report)) = rt_rx.recv_timeout(Duration::from_secs(2)) {
            for w in &report.warnings {
                tracing::warn!("{who} thread: {w}");
            }
            rt_reports.insert(
                who.to_string(),
                serde_json::to_value(&report).unwrap_or_default(),
            );
        } else if optimizer_thread.is_none() {
            break;
        }
    }
    match armed_rx.recv() {
        Ok(Ok(())) => {
            tracing::info!(
                "armed: servo at {:.3} ms, T_s = {:.3} ms",
                period * 1e3,
                ts * 1e3
            );
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        }
        Ok(Err(e)) => {
            let _ = servo_thread.join();
            stop.store(STOP, Ordering::Relaxed);
            flags.done.store(true, Ordering::Release);
            let _ = logger.join();
            sig_handle.close();
            let _ = signal_thread.join();
            return Err(DaemonError::Driver(e));
        }
        Err(_) => {}
    }

    // Supervise: watchdog pings only while the servo provably makes progress.
    let watchdog = sd_notify::watchdog_enabled();
    let mut last_beat = heartbeat.load(Ordering::Relaxed);
    let mut last_ping = Instant::now();
    let mut internal: Option<&'static str> = None;
    while !servo_thread.is_finished() {
        std::thread::sleep(Duration::from_millis(20));
        if let Some(wd) = watchdog {
            if last_ping.elapsed() >= wd / 2 {
                let beat = heartbeat.load(Ordering::Relaxed);
                if beat != last_beat {
                    let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                    last_beat = beat;
                }
                last_ping = Instant::now();
            }
        }
        if internal.is_none() {
            if optimizer_thread.as_ref().is_some_and(|t| t.is_finished()) {
                internal = Some("optimizer thread died");
            } else if logger.is_finished() {
                internal = Some("logger thread died");
            }
            if let Some(why) = internal {
                tracing::error!("{why}; stopping safely");
                let _ = stop.compare_exchange(RUN, STOP, Ordering::Relaxed, Ordering::Relaxed);
            }
        }
    }
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let mut reason = match servo_thread.join() {
        Ok(r) => r,
        // ServoCore's Drop has already commanded the actuator safe.
        Err(_) => StopReason::Internal("servo thread panicked"),
    };
    if let (Some(why), StopReason::Signal(_)) = (internal, &reason) {
        reason = StopReason::Internal(why);
    }
    if let Some(t) = optimizer_thread {
        stop.store(stop.load(Ordering::Relaxed).max(STOP), Ordering::Relaxed);
        let _ = t.join();
    }
    flags.done.store(true, Ordering::Release);
    let interrupted = stop.load(Ordering::Relaxed) == STOP_NOW;
    let stats = match logger.join() {
        Ok(Ok(s)) => Some(s),
        Ok(Err(e)) => {
            tracing::error!("logger: {e}");
            None
        }
        Err(_) => None,
    };
    sig_handle.close();
    let _ = signal_thread.join();

    let exit_code = if interrupted {
        ExitCode::Interrupted
    } else {
        match &reason {
            StopReason::Duration | StopReason::Signal(_) => ExitCode::Ok,
            StopReason::Fault(_) | StopReason::NonFinite => ExitCode::Fault,
            StopReason::Internal(_) => ExitCode::Internal,
        }
    };
    let extra = json!({
        "config": cfg.path.display().to_string(),
        "servo_period_us": period * 1e6,
        "sample_period_us": ts * 1e6,
        "interval_samples": interval,
        "preempt_rt": preempt_rt,
        "mlockall": mlocked,
        "rt": rt_reports,
        "exit_code": exit_code as u8,
    });
    let doc = match &stats {
        Some(s) => s.to_json(dropped.load(Ordering::Relaxed), extra),
        None => json!({"run": extra, "error": "logger failed"}),
    };
    if let Some(p) = &opts.stats_json {
        let text = serde_json::to_string_pretty(&doc).unwrap_or_default();
        std::fs::write(p, text).map_err(|e| DaemonError::Io(format!("{}: {e}", p.display())))?;
    }
    Ok(RunOutcome {
        reason,
        exit_code,
        stats: doc,
    })
}
