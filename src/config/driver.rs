//! `[driver]`: the simulated driver or a board, validated into [`DriverSpec`].

use super::{
    raw, Board, ConfigError, DriverKind, DriverSpec, Layout, Model, PlantSpec, RawConfig, SimSpec,
    Source, Spanned,
};

pub(super) fn driver_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    plant_spec: &PlantSpec,
    period: f64,
    seed: u64,
) -> Result<DriverSpec, ConfigError> {
    let r = raw.driver.sim.clone().unwrap_or_default();
    let sim = SimSpec {
        plant: plant_spec.build(),
        options: evompc_drivers::sim::SimOptions {
            max_substep: plant_spec.substep,
            initial: plant_spec.initial.clone(),
        },
        realism: evompc_drivers::sim::Realism {
            counts_per_turn: r.counts_per_turn,
            noise: r.noise.map(|v| v.0).unwrap_or(0.0),
            latency: r.latency.map(|v| v.0).unwrap_or(0.0),
            board_velocity_tau: r.board_velocity_tau.map(|v| v.0),
            seed,
        },
    };
    let board = board(raw, src, plant_spec.build().as_ref(), period)?;
    let reconnect_attempts = match &raw.driver.on_fault {
        Some(f) if matches!(f.get_ref(), raw::OnFault::Reconnect) => {
            if matches!(board, Board::Sim) {
                return Err(src.at(
                    f,
                    "driver.on_fault",
                    "\"reconnect\" needs a board; the simulated driver's faults are final",
                ));
            }
            raw.driver.reconnect_attempts.unwrap_or(20).max(1)
        }
        _ => 0,
    };
    Ok(DriverSpec {
        board,
        sim,
        fallback_to_sim: raw.driver.fallback == raw::Fallback::Sim,
        reconnect_attempts,
        slow_link: match raw.driver.slow_link {
            raw::SlowLink::Refuse => evompc_drivers::SlowLink::Refuse,
            raw::SlowLink::Run => evompc_drivers::SlowLink::Run,
            raw::SlowLink::SlowDown => evompc_drivers::SlowLink::SlowDown,
        },
    })
}

pub(super) fn board(
    raw: &RawConfig,
    src: &Source<'_>,
    plant: &dyn Model,
    period: f64,
) -> Result<Board, ConfigError> {
    match raw.driver.kind {
        DriverKind::Sim => Ok(Board::Sim),
        DriverKind::Odrive => {
            let Some(o) = &raw.driver.odrive else {
                return Err(src.error(
                    None,
                    "driver.odrive",
                    "kind = \"odrive\" needs a [driver.odrive] table",
                ));
            };
            odrive_board(o, src, plant, period).map(Board::Odrive)
        }
    }
}

/// One `[[driver.odrive.coordinate]]` (or the motor) mapped onto a board axis.
fn channel(
    c: &raw::RawChannel,
    o: &Spanned<raw::RawOdrive>,
    src: &Source<'_>,
    key: &str,
) -> Result<evompc_drivers::odrive::ChannelMap, ConfigError> {
    if c.axis > 1 {
        return Err(src.at(o, key, format!("axis must be 0 or 1, got {}", c.axis)));
    }
    let sign = c.sign.map(|v| v.0).unwrap_or(1.0);
    if sign != 1.0 && sign != -1.0 {
        return Err(src.at(o, key, "sign must be 1 or -1"));
    }
    Ok(evompc_drivers::odrive::ChannelMap {
        axis: c.axis,
        sign,
        offset: c.offset.map(|v| v.0).unwrap_or(0.0),
        gear: c.gear.map(|v| v.0).unwrap_or(1.0),
    })
}

/// `[driver.odrive]`: the channel map, the link's timeouts and the board's watchdog,
/// which must outlast what the servo period and the link's timeout allow.
fn odrive_board(
    o: &Spanned<raw::RawOdrive>,
    src: &Source<'_>,
    plant: &dyn Model,
    period: f64,
) -> Result<evompc_drivers::odrive::OdriveOptions, ConfigError> {
    use std::time::Duration;
    let r = o.get_ref();
    let measured = Layout::of(plant).map(|l| l.channels()).unwrap_or(0);
    if r.coordinate.len() != measured {
        let names: Vec<&str> = (0..plant.state_dim())
            .filter(|&s| plant.is_measured(s))
            .map(|s| plant.state_names()[s])
            .collect();
        return Err(src.at(
            o,
            "driver.odrive.coordinate",
            format!(
                "needs one [[driver.odrive.coordinate]] per measured state of the plant ({measured}: {})",
                names.join(", ")
            ),
        ));
    }
    let mut coordinates = Vec::new();
    for (i, c) in r.coordinate.iter().enumerate() {
        coordinates.push(channel(
            c,
            o,
            src,
            &format!("driver.odrive.coordinate[{i}]"),
        )?);
    }
    let timeout = r.timeout.map(|v| v.0).unwrap_or(0.02);
    if timeout > 1.0 {
        return Err(src.key(
            "driver.odrive.timeout",
            format!("must be at most 1 s, got {timeout} s"),
        ));
    }
    for (key, v, max) in [
        (
            "watchdog_timeout",
            r.watchdog_timeout.as_ref().map(|w| w.get_ref().0),
            10.0,
        ),
        ("error_poll_period", r.error_poll_period.map(|v| v.0), 10.0),
        (
            "tolerated_timeouts",
            r.tolerated_timeouts.map(f64::from),
            100.0,
        ),
    ] {
        if let Some(v) = v.filter(|&v| v > max) {
            return Err(src.key(
                &format!("driver.odrive.{key}"),
                format!("must be at most {max}, got {v}"),
            ));
        }
    }
    let watchdog_timeout = watchdog(r, src, timeout, period)?;
    Ok(evompc_drivers::odrive::OdriveOptions {
        port: r.port.clone(),
        baud: r.baud.unwrap_or(115_200),
        timeout: Duration::from_secs_f64(timeout),
        coordinates,
        motor: channel(&r.motor, o, src, "driver.odrive.motor")?,
        watchdog_timeout,
        error_poll_period: r.error_poll_period.map(|v| v.0).unwrap_or(0.1),
        tolerated_timeouts: r.tolerated_timeouts.unwrap_or(1),
        max_angle: r.max_angle.map(|v| v.0).unwrap_or(100.0),
        arm_timeout: Duration::from_secs(2),
    })
}

/// The board's watchdog timeout: given, it must outlast three servo periods plus a
/// timeout and its resync; by default twice that minimum, which always does.
fn watchdog(
    r: &raw::RawOdrive,
    src: &Source<'_>,
    timeout: f64,
    period: f64,
) -> Result<f64, ConfigError> {
    let minimum = evompc_drivers::odrive::minimum_watchdog(timeout, period);
    if let Some(w) = r
        .watchdog_timeout
        .as_ref()
        .filter(|w| w.get_ref().0 < minimum)
    {
        return Err(src.at(
            w,
            "driver.odrive.watchdog_timeout",
            format!("must outlast 3 servo periods plus a timeout and its resync: >= {minimum} s with timeout = {timeout} s"),
        ));
    }
    let watchdog_timeout = r
        .watchdog_timeout
        .as_ref()
        .map(|v| v.get_ref().0)
        .unwrap_or(2.0 * minimum);
    Ok(watchdog_timeout)
}
