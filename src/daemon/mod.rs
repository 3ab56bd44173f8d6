//! The real-time daemon, `evompc run`: the control loop ([`crate::control`]) on a servo
//! thread at T_servo on absolute deadlines, the MPC's optimizer on a thread of its own
//! ([`crate::mpc::threaded`]), a logger thread, a signal thread, and the supervising main
//! thread (systemd readiness and watchdog, thread deaths, reconnects).
//!
//! Invariant: the servo thread owns the driver while it runs and is the only thread that
//! commands it; every way out of the daemon — duration, a signal, a driver fault, a
//! plan-health stop, a panic in any thread — passes through the loop's safe stop (zero
//! torque, disarm) before the process exits, and telemetry is flushed afterwards. Exit
//! codes are listed in [`ExitCode`].

pub mod bench;
pub mod latency;
pub mod logger;
pub mod rt;
pub mod servo;
pub mod signals;
pub mod supervisor;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use evompc_drivers::DriverError;
use serde_json::{json, Value};

pub use crate::app::RunOptions;
use crate::app::{self, AssembleError, Assembly, Overrides, Planning};
use crate::clock::{now_ns, Clock};
use crate::config::{Config, RtPolicy};
use crate::control::ControlLoop;
use crate::events::{RingSink, StopReason};
use crate::mpc::threaded::{OptimizerExit, OptimizerSettings, OptimizerSide};
use crate::telemetry::Summary;
use logger::{LoggerConfig, LoggerFlags, Stats};
use signals::{Shared, SignalThread, STOP_NOW};
use supervisor::{Reconnector, Watchdog, Watched};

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
    /// A thread panicked.
    Internal = 4,
    /// The plan-health policy stopped the run (its fallback law is "stop").
    PlanHealth = 5,
    /// An output could not be written during the run (a full disk): stopped safely.
    Output = 6,
    /// The servo thread was held off past `[daemon] stall_stop`: stopped safely.
    Stall = 7,
    /// Second SIGINT: stopped at once, telemetry not fully drained.
    Interrupted = 130,
}

/// Why the daemon could not run.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The driver could not be set up or armed.
    #[error("driver: {0}")]
    Driver(#[from] DriverError),
    /// The loop could not be built.
    #[error(transparent)]
    Assemble(#[from] AssembleError),
    /// A file.
    #[error("{0}")]
    Io(String),
    /// An output cannot be used (found before the driver is opened).
    #[error(transparent)]
    Output(#[from] crate::outputs::OutputError),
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

/// How a run ended.
#[derive(Debug)]
pub struct RunOutcome {
    /// Why the servo stopped.
    pub reason: StopReason,
    /// The process exit code.
    pub exit_code: ExitCode,
    /// The statistics document.
    pub stats: Value,
}

/// What the servo thread returns.
type ServoResult = (StopReason, Summary);

/// The running threads.
struct Threads {
    servo: Watched<ServoResult>,
    optimizer: Option<Watched<OptimizerExit>>,
    logger: Watched<Stats>,
    rt: serde_json::Map<String, Value>,
}

/// Runs the daemon with its own signal handlers until the duration elapses, a signal
/// arrives, or a fault.
pub fn run(cfg: &Config, opts: &RunOptions) -> Result<RunOutcome, DaemonError> {
    let signals = SignalThread::install()
        .map_err(|e| DaemonError::Io(format!("cannot install signal handlers: {e}")))?;
    let out = run_with(cfg, opts, &signals.shared);
    signals.close();
    out
}

/// Runs the daemon with stop requests coming through `shared` (the command line
/// installs the signal handlers before it reads the configuration).
pub fn run_with(
    cfg: &Config,
    opts: &RunOptions,
    shared: &Arc<Shared>,
) -> Result<RunOutcome, DaemonError> {
    let preempt_rt = rt::kernel_is_preempt_rt();
    if !preempt_rt {
        tracing::info!("kernel is not PREEMPT_RT: expect wake-up latencies of tens of µs and occasional ms outliers");
    }
    // Every output is opened before the driver: a bad path must not arm the rig first.
    let mut files = crate::outputs::preflight(&crate::outputs::Request {
        config: cfg.path.clone(),
        telemetry: opts.telemetry.clone().or_else(|| cfg.telemetry.clone()),
        stats: opts.stats_json.clone(),
        miss_log: cfg.daemon.deadline_log.clone(),
        force: opts.force,
    })?;
    // The console's token is checked before the driver is opened, like every file.
    let token = cfg
        .console
        .as_ref()
        .and_then(|c| c.token_file.as_ref())
        .map(|p| crate::console::read_token(p))
        .transpose()
        .map_err(|e| DaemonError::Io(format!("console token: {e}")))
        .inspect_err(|_| files.discard_created())?;
    let mlocked =
        cfg.daemon.lock_memory && rt::lock_memory().map_err(|w| tracing::warn!("{w}")).is_ok();
    let dropped = Arc::new(AtomicU64::new(0));
    let (slowed, mut a, rx) =
        open_and_assemble(cfg, &dropped).inspect_err(|_| files.discard_created())?;
    // The configuration derived again at the link's period, where the link asked for it.
    let cfg = slowed.as_ref().unwrap_or(cfg);
    let interval = a.interval;
    let outputs = logger::Outputs::new(
        files.telemetry.take(),
        files.miss_log.take(),
        &a.schema,
        shared.clone(),
    );
    let console = open_console(cfg, &mut a, token).inspect_err(|_| files.discard_created())?;
    let feeds = console.as_ref().map(|c| (c.hub.clone(), c.retuned.clone()));
    let mut run = start_threads(cfg, opts, a, (rx, outputs, feeds), shared, &dropped)
        .inspect_err(|_| files.discard_created())?;
    let start_ns = match run.armed.recv() {
        Ok(Ok(start)) => {
            tracing::info!(
                "armed: servo at {:.3} ms, T_s = {:.3} ms",
                cfg.timing.servo_period * 1e3,
                cfg.timing.sample_period() * 1e3
            );
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
            Some(start)
        }
        Ok(Err(e)) => {
            shutdown(&mut run.threads, shared, &run.flags);
            files.discard_created();
            return Err(DaemonError::Driver(e));
        }
        // Stopped before arming.
        Err(_) => None,
    };
    let internal = supervise(cfg, &mut run, shared, start_ns);
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let (reason, summary) = shutdown(&mut run.threads, shared, &run.flags);
    let reason = match (internal, reason) {
        (Some(why), StopReason::Signal(_)) => StopReason::Internal(why),
        (_, r) => r,
    };
    let exit_code = exit_code(&reason, shared);
    let settings = json!({
        "config": cfg.path.display().to_string(),
        "servo_period_us": cfg.timing.servo_period * 1e6,
        "sample_period_us": cfg.timing.sample_period() * 1e6,
        "interval_samples": interval,
        "preempt_rt": preempt_rt,
        "mlockall": mlocked,
        "rt": run.threads.rt,
        "exit_code": exit_code as u8,
    });
    let dropped = dropped.load(Ordering::Relaxed);
    let mut stats = stats_document(&mut run.threads, &summary, dropped, settings);
    if let Some(c) = &console {
        let live = c.hub.stats();
        stats["console"] = live["console"].clone();
        stats["tuning"] = live["tuning"].clone();
    }
    drop(console);
    if let Some(f) = files.stats.as_mut() {
        let text = serde_json::to_string_pretty(&stats).unwrap_or_default();
        f.write(&text)?;
    }
    Ok(RunOutcome {
        reason,
        exit_code,
        stats,
    })
}

/// Says once, before arming, what the board's round trip allows. A servo period it
/// cannot keep is refused, run anyway, or replaced by the shortest period the link allows
/// that divides T_s, as `[driver] slow_link` says; the last returns the configuration
/// derived again at that period.
fn check_link(cfg: &Config, rtt: Duration) -> Result<Option<Config>, DaemonError> {
    use evompc_drivers::SlowLink;
    let shortest = evompc_drivers::shortest_period(rtt);
    let period = cfg.timing.servo_period;
    let port = match &cfg.driver.board {
        evompc_drivers::Board::Odrive(o) => o.port.as_str(),
        evompc_drivers::Board::Sim => "sim",
    };
    let measured = format!(
        "board on {port}: round trip {:.0} µs (one cycle's queries in one write, median of {})",
        rtt.as_secs_f64() * 1e6,
        evompc_drivers::odrive::ROUND_TRIP_SAMPLES
    );
    if shortest <= period {
        tracing::info!(
            "{measured}: fits T_servo = {:.1} ms (shortest {:.1} ms)",
            period * 1e3,
            shortest * 1e3
        );
        return Ok(None);
    }
    let msg = format!(
        "{measured} does not fit T_servo = {:.1} ms: the shortest servo period this link allows is {:.1} ms",
        period * 1e3,
        shortest * 1e3
    );
    let refuse = |why: String| {
        Err(DaemonError::Driver(DriverError::with_detail(
            evompc_drivers::ErrorKind::Setup,
            why,
        )))
    };
    match cfg.driver.slow_link {
        SlowLink::Refuse => refuse(format!(
            "{msg}; refusing to start: raise [timing] servo_period (keeping sample_period a multiple), speed up the link (docs/hardware.md), or set [driver] slow_link = \"slow-down\" or \"run\""
        )),
        SlowLink::Run => {
            tracing::warn!("{msg}; running anyway as [driver] slow_link = \"run\" asks: expect an overrun every cycle");
            Ok(None)
        }
        SlowLink::SlowDown => {
            let ts = cfg.timing.sample_period();
            let n = (ts / shortest + 1e-9).floor();
            if n < 1.0 {
                return refuse(format!(
                    "{msg}, longer than T_s = {:.1} ms; refusing to start",
                    ts * 1e3
                ));
            }
            let slower = ts / n;
            match cfg.with_servo_period(slower) {
                Ok(mut c) => {
                    // Derived from the file's text: what the command line set on top
                    // (`run --console`) is carried over.
                    c.console = cfg.console.clone();
                    tracing::warn!(
                        "{msg}; running at T_servo = {:.3} ms (T_s / {n}) as [driver] slow_link = \"slow-down\" asks, the configuration derived again at that period (velocity filters from their tau)",
                        slower * 1e3
                    );
                    Ok(Some(c))
                }
                Err(e) => refuse(format!(
                    "{msg}; the configuration does not hold at T_servo = {:.3} ms: {e}; refusing to start",
                    slower * 1e3
                )),
            }
        }
    }
}

/// Opens the driver and assembles the loop with the threaded planner; returns the loop
/// and the logger's end of the event ring.
#[allow(clippy::type_complexity)]
fn open_and_assemble(
    cfg: &Config,
    dropped: &Arc<AtomicU64>,
) -> Result<
    (
        Option<Config>,
        Assembly<RingSink>,
        rtrb::Consumer<crate::events::Event>,
    ),
    DaemonError,
> {
    let mut opened = evompc_drivers::open(&cfg.driver)?;
    if let Some(e) = &opened.fell_back {
        tracing::error!("{e}; FALLING BACK TO THE SIMULATED DRIVER as [driver] fallback = \"sim\" asks: no hardware is being controlled");
    }
    let slowed = match opened.round_trip {
        Some(rtt) => check_link(cfg, rtt)?,
        None => None,
    };
    if let Some(slow) = &slowed {
        // The board's watchdog and the driver's options follow the new period: reopen.
        drop(opened);
        opened = evompc_drivers::open(&slow.driver)?;
    }
    let (a, rx) = assemble_threaded(slowed.as_ref().unwrap_or(cfg), opened.driver, dropped)?;
    Ok((slowed, a, rx))
}

/// The daemon's loop: the threaded planner on the monotonic clock.
fn assemble_threaded(
    cfg: &Config,
    driver: Box<dyn evompc_drivers::Driver>,
    dropped: &Arc<AtomicU64>,
) -> Result<(Assembly<RingSink>, rtrb::Consumer<crate::events::Event>), DaemonError> {
    let (tx, rx) = rtrb::RingBuffer::new(1 << 15);
    let d = &cfg.daemon;
    let settings = OptimizerSettings {
        generations: d.max_generations,
        delay: d.optimizer_delay,
        delay_after: d.optimizer_delay_after,
        fail_after: d.fail_optimizer_after,
        // At normal priority the kernel shares the CPU; a real-time search must itself.
        duty: d
            .optimizer_priority
            .map(|_| crate::mpc::search::Duty::new(d.optimizer_duty, d.optimizer_slice)),
    };
    let mut a = app::assemble(
        cfg,
        driver,
        Overrides::default(),
        RingSink::new(tx, dropped.clone()),
        Clock::Monotonic,
        Planning::Threaded {
            settings,
            lockstep: false,
        },
    )?;
    a.control = a.control.with_stall(stall_spec(cfg));
    Ok((a, rx))
}

/// `[daemon] stall_after`/`stall_stop` in servo periods.
fn stall_spec(cfg: &Config) -> crate::control::StallSpec {
    let ticks = |s: f64| (s / cfg.timing.servo_period).floor() as u64;
    crate::control::StallSpec {
        after_ticks: ticks(cfg.daemon.stall_after).max(2),
        stop_ticks: Some(ticks(cfg.daemon.stall_stop)),
    }
}

/// What the logger feeds the console with, and hears retunings from.
type ConsoleFeeds = (
    Arc<crate::console::hub::Hub>,
    crossbeam_channel::Receiver<crate::mpc::threaded::Retuned>,
);

/// The console's running parts.
struct ConsoleParts {
    hub: Arc<crate::console::hub::Hub>,
    retuned: crossbeam_channel::Receiver<crate::mpc::threaded::Retuned>,
    _server: crate::console::server::Console,
}

/// Starts `[console]`, if configured: the hub, the tuning channel into the optimizer
/// thread, and the server.
fn open_console(
    cfg: &Config,
    a: &mut Assembly<RingSink>,
    token: Option<String>,
) -> Result<Option<ConsoleParts>, DaemonError> {
    use crate::console::{hub::Hub, server, tune::Tuner};
    let Some(spec) = &cfg.console else {
        return Ok(None);
    };
    let tuner = Tuner::new(cfg);
    let hub = Arc::new(Hub::new(
        a.schema.columns().to_vec(),
        spec.max_clients,
        tuner.values(),
    ));
    let (tune_tx, tune_rx) = crossbeam_channel::bounded(1);
    let (ack_tx, ack_rx) = crossbeam_channel::bounded(8);
    let tunes = a.optimizer.is_some();
    a.optimizer = a.optimizer.take().map(|side| {
        side.with_tuning(crate::mpc::threaded::TuningEnds {
            rx: tune_rx,
            ack: ack_tx,
        })
    });
    let plant = cfg.plant.build();
    let (tracked, unit) = match cfg.task {
        crate::task::TaskSpec::Regulate { channel, .. } => (
            vec![plant.state_names()[channel].to_string()],
            plant
                .state_units()
                .get(channel)
                .copied()
                .unwrap_or("")
                .to_string(),
        ),
        crate::task::TaskSpec::Rectangle => (vec!["x".into(), "y".into()], "m".into()),
    };
    let about = json!({
        "config": cfg.path.display().to_string(),
        "plant": plant.name(),
        "tracked": tracked,
        "tracked_unit": unit,
        "inputs": plant.input_names(),
        "input_unit": plant.input_units().first().copied().unwrap_or(""),
    });
    let read_only = token.is_none() || !tunes;
    let server = server::start(
        spec,
        hub.clone(),
        tuner,
        token,
        tunes.then_some(tune_tx),
        about,
    )
    .map_err(|e| DaemonError::Io(format!("console: {e}")))?;
    tracing::info!(
        "console at {} ({})",
        spec.listen,
        if read_only {
            "read-only"
        } else {
            "tuning with the token"
        }
    );
    Ok(Some(ConsoleParts {
        hub,
        retuned: ack_rx,
        _server: server,
    }))
}

/// A started daemon: its threads and what the supervisor needs.
struct Running {
    threads: Threads,
    flags: LoggerFlags,
    heartbeat: Arc<AtomicU64>,
    reconnector: Option<Reconnector>,
    armed: crossbeam_channel::Receiver<Result<i64, DriverError>>,
}

fn start_threads(
    cfg: &Config,
    opts: &RunOptions,
    a: Assembly<RingSink>,
    (rx, outputs, console): (
        rtrb::Consumer<crate::events::Event>,
        logger::Outputs,
        Option<ConsoleFeeds>,
    ),
    shared: &Arc<Shared>,
    dropped: &Arc<AtomicU64>,
) -> Result<Running, DaemonError> {
    let (console, retuned) = match console {
        Some((hub, rx)) => (Some(hub), Some(rx)),
        None => (None, None),
    };
    let flags = LoggerFlags {
        done: Arc::new(AtomicBool::new(false)),
        shared: shared.clone(),
        dropped: dropped.clone(),
    };
    let logger_cfg = LoggerConfig {
        schema: a.schema.clone(),
        summary_interval: cfg.daemon.summary_interval,
        servo_period: cfg.timing.servo_period,
        interval: a.interval,
        sample_period: cfg.timing.sample_period(),
        console,
        retuned,
    };
    let logger_flags = flags.clone();
    let logger = std::thread::Builder::new()
        .name("evompc-logger".into())
        .spawn(move || logger::logger_loop(logger_cfg, outputs, rx, logger_flags))
        .map_err(DaemonError::Thread)?;
    let (reconnect_ends, reconnector) = match cfg.driver.reconnect_attempts {
        0 => (None, None),
        n => {
            let (ends, r) = supervisor::reconnect_rings(n);
            (Some(ends), Some(r))
        }
    };
    let (rt_tx, rt_rx) = crossbeam_channel::bounded::<(&'static str, rt::RtReport)>(2);
    let optimizer = a
        .optimizer
        .map(|side| spawn_optimizer(cfg, side, shared, rt_tx.clone()))
        .transpose()?;
    let (armed_tx, armed) = crossbeam_channel::bounded::<Result<i64, DriverError>>(1);
    let heartbeat = Arc::new(AtomicU64::new(0));
    let servo = spawn_servo(
        cfg,
        opts,
        a.control,
        shared.clone(),
        heartbeat.clone(),
        reconnect_ends,
        rt_tx,
        armed_tx,
    )?;
    let mut threads = Threads {
        servo: Watched::new("servo", servo),
        optimizer: optimizer.map(|o| Watched::new("optimizer", o)),
        logger: Watched::new("logger", logger),
        rt: serde_json::Map::new(),
    };
    collect_rt_reports(&rt_rx, &mut threads);
    Ok(Running {
        threads,
        flags,
        heartbeat,
        reconnector,
        armed,
    })
}

fn spawn_optimizer(
    cfg: &Config,
    side: OptimizerSide,
    shared: &Shared,
    rt_tx: crossbeam_channel::Sender<(&'static str, rt::RtReport)>,
) -> Result<std::thread::JoinHandle<OptimizerExit>, DaemonError> {
    shared.set_optimizer(side.cancel_flag(), side.thread_slot());
    let d = &cfg.daemon;
    let (prio, policy, cpus) = (
        d.optimizer_priority,
        d.optimizer_policy,
        d.optimizer_cpus.clone(),
    );
    std::thread::Builder::new()
        .name("evompc-optimizer".into())
        .spawn(move || {
            let _ = rt_tx.send(("optimizer", rt::setup_current_thread(prio, policy, &cpus)));
            side.run()
        })
        .map_err(DaemonError::Thread)
}

#[allow(clippy::too_many_arguments)]
fn spawn_servo(
    cfg: &Config,
    opts: &RunOptions,
    mut control: ControlLoop<RingSink>,
    shared: Arc<Shared>,
    heartbeat: Arc<AtomicU64>,
    mut reconnect: Option<servo::ReconnectEnds>,
    rt_tx: crossbeam_channel::Sender<(&'static str, rt::RtReport)>,
    armed_tx: crossbeam_channel::Sender<Result<i64, DriverError>>,
) -> Result<std::thread::JoinHandle<ServoResult>, DaemonError> {
    let period = cfg.timing.servo_period;
    let ts = cfg.timing.sample_period();
    let last_tick = match opts.duration {
        Some(s) => ((s / period) + 1e-9).floor() as u64,
        None => u64::MAX,
    };
    let (prio, cpus) = (cfg.daemon.servo_priority, cfg.daemon.servo_cpu);
    std::thread::Builder::new()
        .name("evompc-servo".into())
        .spawn(move || {
            let cpus: Vec<usize> = cpus.into_iter().collect();
            let _ = rt_tx.send((
                "servo",
                rt::setup_current_thread(prio, RtPolicy::Fifo, &cpus),
            ));
            drop(rt_tx);
            let summary = |c: &ControlLoop<RingSink>, reason| {
                let samples = c.last_sample().unwrap_or(0);
                (reason, c.summary(samples as f64 * ts))
            };
            if shared.stopping() {
                let r = control.finish(0.0, shared.stop_reason());
                return summary(&control, r);
            }
            if let Err(e) = control.arm(0.0) {
                let _ = armed_tx.send(Err(e));
                return summary(&control, StopReason::Internal("driver could not be armed"));
            }
            // Start on a whole millisecond a little ahead, so the first sleep is real.
            let start = (now_ns() / 1_000_000 + 2) * 1_000_000;
            control.start(start);
            let _ = armed_tx.send(Ok(start));
            let r = servo::run(
                &mut control,
                start,
                last_tick,
                &shared,
                &heartbeat,
                reconnect.as_mut(),
            );
            summary(&control, r)
        })
        .map_err(DaemonError::Thread)
}

fn collect_rt_reports(
    rx: &crossbeam_channel::Receiver<(&'static str, rt::RtReport)>,
    threads: &mut Threads,
) {
    let expected = 1 + usize::from(threads.optimizer.is_some());
    for _ in 0..expected {
        let Ok((who, report)) = rx.recv_timeout(Duration::from_secs(2)) else {
            break;
        };
        for w in &report.warnings {
            tracing::warn!("{who} thread: {w}");
        }
        threads.rt.insert(
            who.to_string(),
            serde_json::to_value(&report).unwrap_or_default(),
        );
    }
}

/// The main thread while the servo runs; returns the name of a thread that died.
fn supervise(
    cfg: &Config,
    run: &mut Running,
    shared: &Shared,
    start_ns: Option<i64>,
) -> Option<&'static str> {
    let Running {
        threads,
        heartbeat,
        reconnector,
        ..
    } = run;
    let mut watchdog = Watchdog::from_env(Duration::from_secs_f64(cfg.daemon.stall_after));
    let mut internal = None;
    while !threads.servo.ended() {
        std::thread::sleep(Duration::from_millis(20));
        watchdog.step(heartbeat.as_ref());
        if let (Some(r), Some(start)) = (reconnector.as_mut(), start_ns) {
            r.step(
                &cfg.driver,
                (now_ns() - start) as f64 * 1e-9,
                shared.stopping(),
            );
        }
        if internal.is_none() {
            let optimizer_died = threads
                .optimizer
                .as_mut()
                .is_some_and(|o| o.poll().is_err());
            if optimizer_died {
                internal = Some(supervisor::thread_died(shared, "optimizer thread panicked"));
            } else if threads.logger.poll().is_err()
                || (threads.logger.ended() && !shared.stopping())
            {
                internal = Some(supervisor::thread_died(shared, "logger thread died"));
            }
        }
        if threads.servo.poll().is_err() {
            // The loop's Drop has already commanded the actuator safe.
            internal.get_or_insert("servo thread panicked");
        }
    }
    internal
}

/// Stops and joins every thread; returns the servo's stop reason and summary.
fn shutdown(threads: &mut Threads, shared: &Shared, flags: &LoggerFlags) -> ServoResult {
    let servo = match threads.servo.join() {
        Ok(()) => threads.servo.take(),
        Err(_) => None,
    };
    let result = servo.unwrap_or_else(|| {
        (
            StopReason::Internal("servo thread panicked"),
            Summary::default(),
        )
    });
    shared.cancel_optimizer();
    if let Some(o) = threads.optimizer.as_mut() {
        let _ = o.join();
    }
    flags.done.store(true, Ordering::Release);
    let _ = threads.logger.join();
    result
}

fn exit_code(reason: &StopReason, shared: &Shared) -> ExitCode {
    if shared.stop.load(Ordering::Relaxed) == STOP_NOW {
        return ExitCode::Interrupted;
    }
    match reason {
        StopReason::Duration | StopReason::Signal(_) => ExitCode::Ok,
        StopReason::Fault(_) | StopReason::NonFinite => ExitCode::Fault,
        StopReason::PlanHealth => ExitCode::PlanHealth,
        StopReason::Output => ExitCode::Output,
        StopReason::Stall(_) => ExitCode::Stall,
        StopReason::Internal(_) => ExitCode::Internal,
    }
}

fn stats_document(threads: &mut Threads, summary: &Summary, dropped: u64, run: Value) -> Value {
    let control = json!({
        "samples": summary.samples,
        "mean_error": summary.mean_error,
        "max_error": summary.max_error,
        "mean_abs_u": summary.mean_abs_u,
    });
    match threads.logger.take() {
        Some(s) => {
            let mut doc = s.to_json(dropped, run);
            doc["control"] = control;
            doc["log_lines_dropped"] = json!(crate::logging::log_lines_dropped());
            doc
        }
        None => json!({"run": run, "control": control, "error": "logger thread died"}),
    }
}
