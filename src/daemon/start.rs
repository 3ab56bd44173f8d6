//! Start-up before the threads: the driver opened and checked against the servo period,
//! the loop assembled for the threaded planner, the console opened.

use super::{
    app, json, Arc, Assembly, AtomicU64, Clock, Config, DaemonError, DriverError, Duration,
    OptimizerSettings, Overrides, Planning, RingSink,
};

/// Says once, before arming, what the board's round trip allows. A servo period it
/// cannot keep is refused, run anyway, or replaced by the shortest period the link allows
/// that divides T_s, as `[driver] slow_link` says; the last returns the configuration
/// derived again at that period.
pub(super) fn check_link(cfg: &Config, rtt: Duration) -> Result<Option<Config>, DaemonError> {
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
            let n = room_to_slow((ts / shortest + 1e-9).floor());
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

/// The servo periods per sample at start: at most `n`, and a multiple of 2 or 3 where
/// `n` allows, so the link watch has a longer period that divides T_s to move to if the
/// board slows further as it runs (a prime count, say 23, would leave it only T_s itself,
/// beyond the stall bound, and a load spike would stop the run).
fn room_to_slow(n: f64) -> f64 {
    if n <= 3.0 {
        return n;
    }
    let mut m = n;
    while m % 2.0 != 0.0 && m % 3.0 != 0.0 {
        m -= 1.0;
    }
    m
}

/// Opens the driver and assembles the loop with the threaded planner; returns the loop
/// and the logger's end of the event ring.
#[allow(clippy::type_complexity)]
pub(super) fn open_and_assemble(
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
pub(super) fn assemble_threaded(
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
pub(super) fn stall_spec(cfg: &Config) -> crate::control::StallSpec {
    let ticks = |s: f64| (s / cfg.timing.servo_period).floor() as u64;
    crate::control::StallSpec {
        after_ticks: ticks(cfg.daemon.stall_after).max(2),
        stop_ticks: Some(ticks(cfg.daemon.stall_stop)),
    }
}

/// What the logger feeds the console with, and hears retunings from.
pub(super) type ConsoleFeeds = (
    Arc<crate::console::hub::Hub>,
    crossbeam_channel::Receiver<crate::mpc::threaded::Retuned>,
);

/// The console's running parts.
pub(super) struct ConsoleParts {
    pub(super) hub: Arc<crate::console::hub::Hub>,
    pub(super) retuned: crossbeam_channel::Receiver<crate::mpc::threaded::Retuned>,
    pub(super) _server: crate::console::server::Console,
}

/// Starts `[console]`, if configured: the hub, the tuning channel into the optimizer
/// thread, and the server.
pub(super) fn open_console(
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
    let about = about_the_run(cfg, &a.schema);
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

/// The static facts an open page shows: the run's identity (a page that reconnects to
/// another run starts afresh), the configuration, the plant, what is tracked and every
/// column's unit.
fn about_the_run(cfg: &Config, schema: &crate::telemetry::Schema) -> serde_json::Value {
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
    // A run's identity: a page that reconnects to another run starts afresh.
    let run_id = format!(
        "{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    );
    json!({
        "run": run_id,
        "config": cfg.path.display().to_string(),
        "plant": plant.name(),
        "tracked": tracked,
        "tracked_unit": unit,
        "inputs": plant.input_names(),
        "input_unit": plant.input_units().first().copied().unwrap_or(""),
        // Each telemetry column's unit, in column order (the CSV's units sidecar).
        "units": schema.units(),
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_start_up_count_leaves_the_watch_a_longer_period_to_go_to() {
        for (n, want) in [
            (23.0, 22.0),
            (25.0, 24.0),
            (24.0, 24.0),
            (21.0, 21.0),
            (5.0, 4.0),
        ] {
            assert_eq!(super::room_to_slow(n), want, "{n}");
        }
        for n in [0.0, 1.0, 2.0, 3.0] {
            assert_eq!(super::room_to_slow(n), n);
        }
    }
}
