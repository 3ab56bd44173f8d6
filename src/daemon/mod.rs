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
pub mod link_watch;
pub mod logger;
pub mod panics;
pub mod servo;
pub mod signals;
mod start;
pub mod supervisor;
mod threads;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use evompc_drivers::DriverError;
use serde_json::{json, Value};

use crate::app::RunOptions;
use crate::app::{self, AssembleError, Assembly, Overrides, Planning};
use crate::clock::{now_ns, Clock};
use crate::config::Config;
use crate::control::ControlLoop;
use crate::events::{RingSink, StopReason};
use crate::mpc::threaded::{OptimizerExit, OptimizerSettings, OptimizerSide};
use crate::rt::{self, RtPolicy};
use crate::telemetry::Summary;
use logger::{LoggerConfig, LoggerFlags, Stats};
use signals::{SignalThread, StopState, STOP_NOW};
use start::{open_and_assemble, open_console, ConsoleFeeds};
use supervisor::{Reconnector, Watchdog, Watched};
use threads::{start_threads, Running};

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
    shared: &Arc<StopState>,
) -> Result<RunOutcome, DaemonError> {
    for w in cfg.warnings() {
        tracing::warn!("{w}");
    }
    let preempt_rt = rt::kernel_is_preempt_rt();
    if !preempt_rt {
        tracing::info!("kernel is not PREEMPT_RT: expect wake-up latencies of tens of µs and occasional ms outliers");
    }
    let (mut files, token) = open_outputs(cfg, opts)?;
    let mlocked =
        cfg.daemon.lock_memory && rt::lock_memory().map_err(|w| tracing::warn!("{w}")).is_ok();
    let dropped = Arc::new(AtomicU64::new(0));
    let (slowed, mut a, rx) =
        open_and_assemble(cfg, &dropped).inspect_err(|_| files.discard_created())?;
    // The configuration derived again at the link's period, where the link asked for it.
    let cfg = slowed.as_ref().unwrap_or(cfg);
    let interval = a.interval;
    let outputs = logger::LogFiles::new(
        files.telemetry.take(),
        files.miss_log.take(),
        &a.schema,
        shared.clone(),
    );
    let console = open_console(cfg, &mut a, token).inspect_err(|_| files.discard_created())?;
    let feeds = console.as_ref().map(|c| (c.hub.clone(), c.retuned.clone()));
    let mut run = start_threads(cfg, opts, a, (rx, outputs, feeds), shared, &dropped)
        .inspect_err(|_| files.discard_created())?;
    let watch = panics::watch(shared);
    let ctx = Finish {
        cfg,
        shared,
        console: console.as_ref(),
        dropped: &dropped,
        settings: json!({
            "config": cfg.path.display().to_string(),
            "servo_period_us": cfg.timing.servo_period * 1e6,
            "sample_period_us": cfg.timing.sample_period() * 1e6,
            "interval_samples": interval,
            "preempt_rt": preempt_rt,
            "mlockall": mlocked,
        }),
    };
    let finished = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        finish(&ctx, &mut run, &mut files)
    }));
    let out = finished.unwrap_or_else(|_| Ok(recover(&ctx, &mut run, &mut files)));
    drop(watch);
    drop(console);
    out
}

/// What the end of a run needs besides its threads.
struct Finish<'a> {
    cfg: &'a Config,
    shared: &'a Arc<StopState>,
    console: Option<&'a start::ConsoleParts>,
    dropped: &'a AtomicU64,
    settings: Value,
}

/// The run from the servo's word that it armed to its statistics: supervision, the stop,
/// the statistics document and the console's last word.
fn finish(
    ctx: &Finish<'_>,
    run: &mut Running,
    files: &mut crate::outputs::Opened,
) -> Result<RunOutcome, DaemonError> {
    let (cfg, shared) = (ctx.cfg, ctx.shared);
    let start_ns = wait_armed(cfg, run, shared).inspect_err(|_| files.discard_created())?;
    if let Some(at) = start_ns {
        crate::fault::armed(at);
    }
    let internal = supervise(cfg, run, shared, start_ns);
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let (reason, summary) = shutdown(&mut run.threads, shared, &run.flags);
    let reason = match (internal, reason) {
        (Some(why), StopReason::Signal(_)) => StopReason::Internal(why),
        (_, r) => r,
    };
    let exit_code = exit_code(&reason, shared);
    let mut settings = ctx.settings.clone();
    settings["rt"] = Value::Object(run.threads.rt.clone());
    settings["exit_code"] = json!(exit_code as u8);
    let dropped = ctx.dropped.load(Ordering::Relaxed);
    let mut stats = stats_document(&mut run.threads, &summary, dropped, settings);
    if let Some(p) = panics::first_panic() {
        stats["panic"] = json!(p);
    }
    if let Some(c) = ctx.console {
        let live = c.hub.stats();
        stats["console"] = live["console"].clone();
        stats["tuning"] = live["tuning"].clone();
    }
    let written = match files.stats.as_mut() {
        Some(f) => f.write(&serde_json::to_string_pretty(&stats).unwrap_or_default()),
        None => Ok(()),
    };
    if let Some(c) = ctx.console {
        // The stop is the stream's last event, and /stats serves the final figures while
        // the console lingers: an open page shows why the run ended, not "disconnected".
        c.hub.publish(&stats);
        c.hub.event(
            "stopped",
            &json!({
                "reason": stats["stop"]["reason"],
                "exit_code": exit_code as u8,
                "t": stats["last_row_t"],
            })
            .to_string(),
        );
        if let Some(spec) = &cfg.console {
            linger(spec.linger, &reason, shared);
        }
    }
    written?;
    Ok(RunOutcome {
        reason,
        exit_code,
        stats,
    })
}

/// The main thread panicked while the run went on (the hook has requested the stop):
/// the threads are stopped and joined as on any stop, so the servo's safe stop and the
/// telemetry's flush happen, and a statistics document says what happened.
fn recover(ctx: &Finish<'_>, run: &mut Running, files: &mut crate::outputs::Opened) -> RunOutcome {
    ctx.shared.request_internal_stop();
    let reason = StopReason::Internal("the main thread panicked");
    let exit_code = ExitCode::Internal;
    let summary = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        shutdown(&mut run.threads, ctx.shared, &run.flags).1
    }))
    .unwrap_or_default();
    let mut settings = ctx.settings.clone();
    settings["exit_code"] = json!(exit_code as u8);
    let dropped = ctx.dropped.load(Ordering::Relaxed);
    let mut stats = stats_document(&mut run.threads, &summary, dropped, settings);
    stats["panic"] = json!(panics::first_panic().unwrap_or_else(|| "main thread".into()));
    if let Some(f) = files.stats.as_mut() {
        let _ = f.write(&serde_json::to_string_pretty(&stats).unwrap_or_default());
    }
    RunOutcome {
        reason,
        exit_code,
        stats,
    }
}

/// The console's linger after the stop event, for readers of a finished run. It is never
/// a reason to hold a stop: a run stopped by a signal lingers only long enough for the
/// stop event to reach the open pages, and a signal during the linger ends it at once.
fn linger(seconds: f64, reason: &StopReason, shared: &StopState) {
    let seconds = match reason {
        StopReason::Signal(_) => seconds.min(SIGNALLED_LINGER),
        _ => seconds,
    };
    let seen = shared.signals.load(Ordering::Relaxed);
    let until = std::time::Instant::now() + Duration::from_secs_f64(seconds.clamp(0.0, 3600.0));
    while std::time::Instant::now() < until && shared.signals.load(Ordering::Relaxed) == seen {
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A console's linger after a stop asked for by a signal (s): the streams batch at 50 ms,
/// so this lets an open page receive the stop event.
const SIGNALLED_LINGER: f64 = 0.2;

/// Every output, opened before the driver (a bad path must not arm the rig first), and
/// the console's token, checked then too.
fn open_outputs(
    cfg: &Config,
    opts: &RunOptions,
) -> Result<(crate::outputs::Opened, Option<String>), DaemonError> {
    let mut files = crate::outputs::preflight(&crate::outputs::Request {
        config: cfg.path.clone(),
        telemetry: opts.telemetry.clone().or_else(|| cfg.telemetry.clone()),
        stats: opts.stats_json.clone(),
        miss_log: cfg.daemon.deadline_log.clone(),
        force: opts.force,
    })?;
    let rows = opts.duration.unwrap_or(UNBOUNDED_RUN_ROOM) / cfg.timing.sample_period();
    let model = cfg.plant().build();
    let row = ROW_BYTES_PER_VALUE * (2 * model.state_dim() + 2 * model.input_dim() + 16) as f64;
    let need = ((rows + 1.0) * row).min(u64::MAX as f64) as u64;
    let what = match opts.duration {
        Some(d) => format!("the {} s run's rows", crate::readable::sig(d, 4)),
        None => format!("a run without a duration's first {UNBOUNDED_RUN_ROOM} s of rows"),
    };
    if let Some(t) = files.telemetry.as_mut() {
        t.ensure_room(need, &what)
            .inspect_err(|_| files.discard_created())?;
    }
    if let Some(m) = files.miss_log.as_mut() {
        m.ensure_room(MISS_LOG_ROOM, "its first records")
            .inspect_err(|_| files.discard_created())?;
    }
    let token = cfg
        .console
        .as_ref()
        .and_then(|c| c.token_file.as_ref())
        .map(|p| crate::console::read_token(p))
        .transpose()
        .map_err(|e| DaemonError::Io(format!("console token: {e}")))
        .inspect_err(|_| files.discard_created())?;
    Ok((files, token))
}

/// A run without a duration must have room for this long of telemetry (s) to start.
const UNBOUNDED_RUN_ROOM: f64 = 60.0;
/// Bytes a telemetry value takes at most, with its comma.
const ROW_BYTES_PER_VALUE: f64 = 24.0;
/// Room a deadline-miss log needs to start (bytes).
const MISS_LOG_ROOM: u64 = 64 * 1024;

/// The servo's word that the rig is armed: its start time, or `None` when a stop came
/// first. A driver that cannot arm stops the threads and is the error.
fn wait_armed(
    cfg: &Config,
    run: &mut Running,
    shared: &Arc<StopState>,
) -> Result<Option<i64>, DaemonError> {
    match run.armed.recv() {
        Ok(Ok(start)) => {
            tracing::info!(
                "armed: servo at {:.3} ms, T_s = {:.3} ms",
                cfg.timing.servo_period * 1e3,
                cfg.timing.sample_period() * 1e3
            );
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
            Ok(Some(start))
        }
        Ok(Err(e)) => {
            shutdown(&mut run.threads, shared, &run.flags);
            Err(DaemonError::Driver(e))
        }
        Err(_) => Ok(None),
    }
}

/// The main thread while the servo runs; returns the name of a thread that died.
fn supervise(
    cfg: &Config,
    run: &mut Running,
    shared: &StopState,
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
        crate::fault::check(crate::fault::Site::Main);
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
fn shutdown(threads: &mut Threads, shared: &StopState, flags: &LoggerFlags) -> ServoResult {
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

fn exit_code(reason: &StopReason, shared: &StopState) -> ExitCode {
    if shared.stop.load(Ordering::Relaxed) == STOP_NOW {
        return ExitCode::Interrupted;
    }
    match reason {
        StopReason::Duration | StopReason::Signal(_) => ExitCode::Ok,
        StopReason::Fault(_) | StopReason::NonFinite | StopReason::SlowLink { .. } => {
            ExitCode::Fault
        }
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
            let (lines, undelivered) = crate::logging::log_lines_dropped(Duration::from_millis(50));
            doc["log_lines"] = json!(lines);
            doc["log_lines_dropped"] = json!(undelivered);
            doc
        }
        None => json!({"run": run, "control": control, "error": "logger thread died"}),
    }
}
