//! `[driver]` as the file says it: the simulated driver's realism and the ODrive board.

use serde::Deserialize;
use toml::Spanned;

use super::{Finite, NonNegative, Positive};

/// Which driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    /// The simulated driver playing `[plant]`.
    #[default]
    Sim,
    /// An ODrive board over its ASCII protocol.
    Odrive,
}

/// What to use when the configured board cannot be opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Fallback {
    /// Nothing: a missing board is an error.
    #[default]
    None,
    /// The simulated driver, with a loud warning.
    Sim,
}

/// What a driver fault at run time does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum OnFault {
    /// Safe stop, flush, exit non-zero.
    #[default]
    Exit,
    /// Safe stop, then reopen and re-arm with exponential backoff.
    Reconnect,
}

/// `[driver]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDriver {
    /// Which driver.
    #[serde(default)]
    pub kind: DriverKind,
    /// Fallback when the board cannot be opened at start.
    #[serde(default)]
    pub fallback: Fallback,
    /// What a driver fault at run time does.
    pub on_fault: Option<Spanned<OnFault>>,
    /// Reconnect attempts before giving up (with `on_fault = "reconnect"`).
    pub reconnect_attempts: Option<u32>,
    /// What to do when the board's measured round trip does not fit the servo period.
    #[serde(default)]
    pub slow_link: SlowLink,
    /// `[driver.odrive]`.
    pub odrive: Option<Spanned<RawOdrive>>,
    /// `[driver.sim]`: what real hardware adds to the simulated driver.
    pub sim: Option<RawSimRealism>,
}

/// A link too slow for the configured servo period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SlowLink {
    /// Refuse to start (exit 1), naming the round trip and the shortest period that fits.
    #[default]
    Refuse,
    /// Warn once and run at the configured period: the overruns are counted and logged.
    Run,
    /// Run at the shortest period the link allows that divides T_s, the configuration
    /// derived again at that period (or refused if it cannot be).
    SlowDown,
}

/// `[driver.sim]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSimRealism {
    /// Encoder counts per turn.
    pub counts_per_turn: Option<u32>,
    /// Position noise standard deviation (rad).
    pub noise: Option<NonNegative>,
    /// Read latency (s).
    pub latency: Option<NonNegative>,
    /// Board-like velocity estimate with this time constant (s).
    pub board_velocity_tau: Option<Positive>,
}

/// One board-to-plant mapping.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawChannel {
    /// Board axis, 0 or 1.
    pub axis: u8,
    /// +1 or −1 (default +1).
    pub sign: Option<Finite>,
    /// Offset added after scaling (rad, default 0).
    pub offset: Option<Finite>,
    /// Encoder turns per joint turn (default 1).
    pub gear: Option<Positive>,
}

/// `[driver.odrive]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawOdrive {
    /// Serial device.
    pub port: String,
    /// Baud (UART; ignored by USB).
    pub baud: Option<u32>,
    /// Reply timeout (s).
    pub timeout: Option<Positive>,
    /// Board watchdog timeout (s).
    pub watchdog_timeout: Option<Spanned<Positive>>,
    /// Error poll period (s).
    pub error_poll_period: Option<Positive>,
    /// Consecutive timeouts tolerated.
    pub tolerated_timeouts: Option<u32>,
    /// Largest plausible |angle| (rad).
    pub max_angle: Option<Positive>,
    /// The axis receiving the torque.
    pub motor: RawChannel,
    /// One per plant coordinate, in the plant's order.
    pub coordinate: Vec<RawChannel>,
}
