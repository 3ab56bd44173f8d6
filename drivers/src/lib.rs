//! The hardware abstraction of evompc and every driver behind it.
//!
//! The servo loop sees only [`Driver`]: arm, read timestamped measurements, write torque
//! commands, safe-stop. Errors carry an [`ErrorKind`] the loop acts on
//! without parsing text. Only this crate knows about serial ports; the simulated driver
//! ([`sim::SimDriver`]) is a first-class backend that integrates a plant [`Model`] in step
//! with the caller's clock, so the whole daemon runs without hardware.
//!
//! Which board a configuration names is a [`DriverSpec`]; [`open`] is the one place that
//! turns it into a running [`Driver`], so no other crate names a board.
//!
//! Invariant: `read`, `write` and `safe_stop` never allocate on their success path, so
//! they may run inside the real-time servo tick.

pub mod odrive;
pub mod sim;

use std::borrow::Cow;

pub use evompc_model::Model;

/// The most coordinates or actuators a driver exchanges per tick. Fixed so that
/// measurements and commands are plain `Copy` values the servo tick never allocates for.
pub const MAX_AXES: usize = evompc_model::MAX_CHANNELS;

/// One timestamped sample of the rig: the value of every measured state (the model's
/// [`evompc_model::Layout`] channels, in state order) and, where the source provides
/// them, their rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Time of the sample on the caller's clock (s).
    pub t: f64,
    /// Number of valid channels in `pos` / `vel`.
    pub channels: usize,
    /// The measured values (rad for an encoder, m for a level gauge…).
    pub pos: [f64; MAX_AXES],
    /// Their rates, valid only on the channels `vel_valid` marks.
    pub vel: [f64; MAX_AXES],
    /// Per channel, whether the source measured or estimated its rate itself (a board's
    /// estimate, the simulated plant's true rate); false for a state without a rate.
    pub vel_valid: [bool; MAX_AXES],
}

impl Default for Measurement {
    fn default() -> Self {
        Measurement {
            t: 0.0,
            channels: 0,
            pos: [0.0; MAX_AXES],
            vel: [0.0; MAX_AXES],
            vel_valid: [false; MAX_AXES],
        }
    }
}

impl Measurement {
    /// True when every valid position (and rate, if valid) is a finite number.
    pub fn is_finite(&self) -> bool {
        let n = self.channels.min(MAX_AXES);
        self.pos[..n].iter().all(|v| v.is_finite())
            && (0..n).all(|c| !self.vel_valid[c] || self.vel[c].is_finite())
    }
}

/// A command for every actuator, in the input's unit (N·m for a motor).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Number of valid actuators in `torque`.
    pub n: usize,
    /// The commanded values (named `torque` for the motors it began with).
    pub torque: [f64; MAX_AXES],
}

impl Command {
    /// Zero on `n` actuators (no torque, no flow: the safe command of most plants).
    pub fn zero(n: usize) -> Self {
        Command {
            n,
            torque: [0.0; MAX_AXES],
        }
    }

    /// `model`'s declared safe command ([`Model::safe_input`]) on each of its inputs.
    pub fn safe(model: &dyn Model) -> Self {
        let mut c = Command::zero(model.input_dim().min(MAX_AXES));
        for (i, v) in c.torque[..c.n].iter_mut().enumerate() {
            *v = model.safe_input(i);
        }
        c
    }
}

/// What went wrong, in the terms the servo loop acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// A reply did not come in time; the link may recover.
    Timeout,
    /// The device is gone (unplugged, EIO, closed).
    Lost,
    /// The board reports a fault of its own (error flags, watchdog expiry).
    BoardFault,
    /// The data read is malformed, not a number, or out of range.
    BadData,
    /// The driver cannot be set up as configured (missing device, permission, bad mapping).
    Setup,
    /// The driver was used out of order (e.g. a write before arming).
    NotArmed,
}

/// A driver failure: its kind and a human-readable cause.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind:?}: {detail}")]
pub struct DriverError {
    kind: ErrorKind,
    detail: Cow<'static, str>,
}

impl DriverError {
    /// An error with a static cause (no allocation: usable on the real-time path).
    pub const fn new(kind: ErrorKind, detail: &'static str) -> Self {
        DriverError {
            kind,
            detail: Cow::Borrowed(detail),
        }
    }
    /// An error with a formatted cause (set-up and slow paths only).
    pub fn with_detail(kind: ErrorKind, detail: impl Into<String>) -> Self {
        DriverError {
            kind,
            detail: Cow::Owned(detail.into()),
        }
    }
    /// What kind of failure this is.
    pub fn kind(&self) -> ErrorKind {
        self.kind
    }
    /// The cause, for logs.
    pub fn detail(&self) -> &str {
        &self.detail
    }
}

/// A rig: sensors and actuators behind one link.
///
/// Times are seconds on the caller's clock (virtual in experiments, monotonic in the
/// daemon); a driver may use them to integrate a simulated plant or to timestamp samples.
pub trait Driver: Send {
    /// Short name for logs ("sim", "odrive /dev/ttyACM0").
    fn name(&self) -> &str;
    /// Number of channels (measured states) this driver reads.
    fn channels(&self) -> usize;
    /// Number of actuators this driver commands.
    fn inputs(&self) -> usize;
    /// Powers the actuators so that writes take effect.
    fn arm(&mut self, now: f64) -> Result<(), DriverError>;
    /// Reads the rig at `now` into `out`.
    fn read(&mut self, now: f64, out: &mut Measurement) -> Result<(), DriverError>;
    /// Commands torques from `now` on (held until the next write).
    fn write(&mut self, now: f64, cmd: &Command) -> Result<(), DriverError>;
    /// The safe command (zero torque on a motor board; the model's declared safe command
    /// on the simulated plant), then idle. Must be safe to call in any state, repeatedly.
    fn safe_stop(&mut self, now: f64) -> Result<(), DriverError>;
    /// The simulated plant's true state, where there is one (telemetry of experiments).
    fn plant_state(&self) -> Option<&[f64]> {
        None
    }
    /// The last command that actually reached the actuators (for tests and audits).
    fn last_command(&self) -> Command;
    /// A serial board's link counters since it was opened; `None` for a driver without a
    /// link.
    fn link_counters(&self) -> Option<LinkCounters> {
        None
    }
}

/// The simulated rig a configuration describes: the plant model, its integration and its
/// realism (also what `fallback = "sim"` falls back to).
#[derive(Debug, Clone)]
pub struct SimSpec {
    /// The plant model.
    pub plant: Box<dyn Model>,
    /// Sub-step and initial state.
    pub options: sim::SimOptions,
    /// Quantisation, noise, latency, board-like velocity.
    pub realism: sim::Realism,
}

impl SimSpec {
    /// A fresh simulated driver.
    pub fn open(&self) -> Result<sim::SimDriver, DriverError> {
        sim::SimDriver::new(self.plant.clone(), self.options.clone())?
            .with_realism(self.realism.clone())
    }
}

/// Counters of link trouble (reported, never fatal by themselves).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounters {
    /// Queries sent.
    pub queries: u64,
    /// Replies that timed out.
    pub timeouts: u64,
    /// Lines with a bad checksum or not text.
    pub garbage: u64,
    /// Unchecksummed or unexpected lines (debug output, late error replies).
    pub stray: u64,
    /// Error replies from the board.
    pub error_replies: u64,
    /// Resynchronisations (fences after a timeout, and the LF-wait-flush at arming).
    pub resyncs: u64,
    /// Late replies discarded behind a fence.
    pub late: u64,
    /// Cycles that reused the previous sample while a late reply was awaited.
    pub held: u64,
}

impl std::ops::Add for LinkCounters {
    type Output = LinkCounters;
    fn add(self, b: LinkCounters) -> LinkCounters {
        LinkCounters {
            queries: self.queries + b.queries,
            timeouts: self.timeouts + b.timeouts,
            garbage: self.garbage + b.garbage,
            stray: self.stray + b.stray,
            error_replies: self.error_replies + b.error_replies,
            resyncs: self.resyncs + b.resyncs,
            late: self.late + b.late,
            held: self.held + b.held,
        }
    }
}

/// What the daemon does with a board whose cycle round trip does not fit the servo
/// period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SlowLink {
    /// Refuse to start.
    #[default]
    Refuse,
    /// Warn once and run at the configured period.
    Run,
    /// Run at the shortest period the link allows that divides T_s.
    SlowDown,
}

/// Which board drives the rig.
#[derive(Debug, Clone)]
pub enum Board {
    /// The simulated driver playing [`DriverSpec::sim`].
    Sim,
    /// An ODrive over its ASCII protocol.
    Odrive(odrive::OdriveOptions),
}

/// The driver a configuration asks for.
#[derive(Debug, Clone)]
pub struct DriverSpec {
    /// The board.
    pub board: Board,
    /// The simulated rig (the board for [`Board::Sim`]; the fallback otherwise).
    pub sim: SimSpec,
    /// Use the simulated driver if the board cannot be opened at start.
    pub fallback_to_sim: bool,
    /// Reopen attempts after a run-time fault (0: a fault ends the run). Only boards
    /// reconnect; a simulated fault is final.
    pub reconnect_attempts: u32,
    /// What to do when the board's round trip does not fit the servo period.
    pub slow_link: SlowLink,
}

/// A driver just opened, and why it is the simulated one if the board was asked for.
pub struct Opened {
    /// The driver.
    pub driver: Box<dyn Driver>,
    /// The board's error, when `fallback_to_sim` replaced it with the simulated driver.
    pub fell_back: Option<DriverError>,
    /// A board's measured round trip (one cycle's queries written at once, their replies
    /// back), the median of [`odrive::ROUND_TRIP_SAMPLES`].
    pub round_trip: Option<std::time::Duration>,
}

/// The shortest servo period a link with this round trip fits: the read phase may take
/// at most two thirds of the period (the law and the write need the rest), rounded up to
/// 100 µs.
pub fn shortest_period(round_trip: std::time::Duration) -> f64 {
    (round_trip.as_secs_f64() * 1.5 * 1e4).ceil() / 1e4
}

/// Opens the driver `spec` names (not armed).
pub fn open(spec: &DriverSpec) -> Result<Opened, DriverError> {
    match &spec.board {
        Board::Sim => Ok(Opened {
            driver: Box::new(spec.sim.open()?),
            fell_back: None,
            round_trip: None,
        }),
        Board::Odrive(o) => {
            match odrive::open(o.clone()).and_then(|mut d| d.round_trip().map(|rtt| (d, rtt))) {
                Ok((d, rtt)) => Ok(Opened {
                    driver: Box::new(d),
                    fell_back: None,
                    round_trip: Some(rtt),
                }),
                Err(e) if spec.fallback_to_sim => Ok(Opened {
                    driver: Box::new(spec.sim.open()?),
                    fell_back: Some(e),
                    round_trip: None,
                }),
                Err(e) => Err(e),
            }
        }
    }
}

/// Reopens the board after a run-time fault (never falls back to the simulator), or
/// `None` when this driver does not reconnect.
pub fn reopen(spec: &DriverSpec) -> Option<Result<Box<dyn Driver>, DriverError>> {
    match &spec.board {
        Board::Sim => None,
        Board::Odrive(o) => Some(odrive::open(o.clone()).map(|d| Box::new(d) as Box<dyn Driver>)),
    }
}

/// Checks the link to the board: a human-readable report, or `None` for the simulator.
pub fn probe(spec: &DriverSpec) -> Result<Option<String>, DriverError> {
    match &spec.board {
        Board::Sim => Ok(None),
        Board::Odrive(o) => odrive::open(o.clone())?.probe().map(Some),
    }
}
