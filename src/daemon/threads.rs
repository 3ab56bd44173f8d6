//! The daemon's threads started: servo, optimizer and logger, each placed (priority, CPUs)
//! by itself and reporting what it got.

use super::{
    logger, now_ns, rt, servo, supervisor, Arc, Assembly, AtomicBool, AtomicU64, Config,
    ConsoleFeeds, ControlLoop, DaemonError, DriverError, Duration, LoggerConfig, LoggerFlags,
    OptimizerExit, OptimizerSide, Reconnector, RingSink, RtPolicy, RunOptions, ServoResult,
    StopReason, StopState, Threads, Watched,
};

/// A started daemon: its threads and what the supervisor needs.
pub(super) struct Running {
    pub(super) threads: Threads,
    pub(super) flags: LoggerFlags,
    pub(super) heartbeat: Arc<AtomicU64>,
    pub(super) reconnector: Option<Reconnector>,
    pub(super) armed: crossbeam_channel::Receiver<Result<i64, DriverError>>,
}

pub(super) fn start_threads(
    cfg: &Config,
    opts: &RunOptions,
    a: Assembly<RingSink>,
    (rx, outputs, console): (
        rtrb::Consumer<crate::events::Event>,
        logger::LogFiles,
        Option<ConsoleFeeds>,
    ),
    shared: &Arc<StopState>,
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
        settings: serde_json::json!({
            "servo_priority": cfg.daemon.servo_priority,
            "servo_cpu": cfg.daemon.servo_cpu,
            "optimizer_cpus": cfg.daemon.optimizer_cpus,
            "lock_memory": cfg.daemon.lock_memory,
        }),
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

pub(super) fn spawn_optimizer(
    cfg: &Config,
    side: OptimizerSide,
    shared: &StopState,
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
pub(super) fn spawn_servo(
    cfg: &Config,
    opts: &RunOptions,
    mut control: ControlLoop<RingSink>,
    shared: Arc<StopState>,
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
    let mut watch = link_watch(cfg);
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
                &mut watch,
            );
            summary(&control, r)
        })
        .map_err(DaemonError::Thread)
}

pub(super) fn collect_rt_reports(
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

/// The watch over the board's time: a board with a link (not the simulated driver) under
/// its `slow_link` policy, stretching at most to T_s and to the stall bound.
fn link_watch(cfg: &Config) -> super::link_watch::LinkWatch {
    let policy = match cfg.driver.board {
        evompc_drivers::Board::Sim => evompc_drivers::SlowLink::Run,
        _ => cfg.driver.slow_link,
    };
    let ratio = u64::from(cfg.timing.servo_per_sample);
    let stall = (cfg.daemon.stall_after / cfg.timing.servo_period).floor() as u64;
    super::link_watch::LinkWatch::new(policy, cfg.timing.servo_period, ratio, stall.max(1))
}
