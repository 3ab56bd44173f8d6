//! The ODrive ASCII serial driver (firmware 0.5.x subset, shared/spec/odrive-ascii.md).
//!
//! Per servo period, one round trip: every query of the cycle (one `f` per measured
//! coordinate, `axisN.error` at a low rate) goes out in one write and the replies are
//! matched to them in order; then `c` (torque, which feeds the board watchdog) on the
//! motor axis, which needs no reply. The board handles lines in order, so in-order
//! matching is exact as long as no reply is late: after a timeout the driver writes a
//! fence, a checksummed read of a property that does not exist, whose `invalid property`
//! reply nothing else can produce, and every checksummed line before that reply is a late
//! answer to an earlier query, discarded and counted, never taken for another coordinate.
//! Unchecksummed lines (debug prints, since every request is checksummed) are skipped while
//! the replies are awaited. No wait and no flush on the cycle's path: a timeout costs the
//! cycle its timeout and nothing more, and the torque command that feeds the watchdog goes
//! out every cycle.
//! Units: q = sign·2π·turns/gear + offset per coordinate, torque to the motor = sign·τ/gear.
//!
//! Invariant: the success path of `read`/`write` formats into stack buffers and parses in
//! place — no allocation; only fault paths build owned error texts.

pub mod codec;
mod wire;

use std::f64::consts::TAU;
use std::io;
use std::time::{Duration, Instant};

use codec::{parse_feedback, BoardError, Line, LineReader};

use crate::{Command, Driver, DriverError, ErrorKind, Measurement, MAX_AXES};

/// A byte link to the board.
pub trait Link: Send {
    /// Writes every byte.
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Reads what is available, waiting at most the link's timeout; `Ok(0)` on timeout.
    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize>;
    /// Sets the read timeout.
    fn set_timeout(&mut self, t: Duration) -> io::Result<()>;
    /// Drops unread input.
    fn discard_input(&mut self) -> io::Result<()>;
}

impl Link for Box<dyn serialport::SerialPort> {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        io::Write::write_all(self, bytes)
    }
    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match io::Read::read(self, buf) {
            Ok(0) => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "device closed",
            )),
            Ok(n) => Ok(n),
            Err(e)
                if e.kind() == io::ErrorKind::TimedOut || e.kind() == io::ErrorKind::WouldBlock =>
            {
                Ok(0)
            }
            Err(e) => Err(e),
        }
    }
    fn set_timeout(&mut self, t: Duration) -> io::Result<()> {
        serialport::SerialPort::set_timeout(self.as_mut(), t).map_err(io::Error::other)
    }
    fn discard_input(&mut self) -> io::Result<()> {
        self.clear(serialport::ClearBuffer::Input)
            .map_err(io::Error::other)
    }
}

/// How one board quantity maps to a plant quantity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelMap {
    /// Board axis (0 or 1).
    pub axis: u8,
    /// +1 or −1.
    pub sign: f64,
    /// Added after scaling (rad).
    pub offset: f64,
    /// Turns of the encoder per turn of the joint.
    pub gear: f64,
}

impl ChannelMap {
    /// Board axis `axis` as the joint itself: sign +1, no offset, no gear.
    pub fn direct(axis: u8) -> Self {
        ChannelMap {
            axis,
            sign: 1.0,
            offset: 0.0,
            gear: 1.0,
        }
    }
    /// Board turns → joint radians.
    pub fn angle(&self, turns: f64) -> f64 {
        self.sign * TAU * turns / self.gear + self.offset
    }
    /// Board turns/s → joint rad/s.
    pub fn rate(&self, turns_per_s: f64) -> f64 {
        self.sign * TAU * turns_per_s / self.gear
    }
    /// Joint torque → motor torque.
    pub fn motor_torque(&self, joint: f64) -> f64 {
        self.sign * joint / self.gear
    }
}

/// The shortest board watchdog (s) that a tolerated timeout cannot trip: one timeout plus
/// half of it for the resync, plus the servo periods around it.
pub fn minimum_watchdog(timeout: f64, servo_period: f64) -> f64 {
    1.5 * timeout + 3.0 * servo_period
}

/// Driver settings (from `[driver.odrive]`).
#[derive(Debug, Clone, PartialEq)]
pub struct OdriveOptions {
    /// Serial device.
    pub port: String,
    /// Baud rate (ignored by USB CDC-ACM).
    pub baud: u32,
    /// Read timeout per query.
    pub timeout: Duration,
    /// One map per plant coordinate, in the plant's order (beam: θ, φ).
    pub coordinates: Vec<ChannelMap>,
    /// The axis that receives the torque.
    pub motor: ChannelMap,
    /// Board watchdog timeout (s); at least 3 servo periods.
    pub watchdog_timeout: f64,
    /// Seconds between `axisN.error` polls.
    pub error_poll_period: f64,
    /// Consecutive read timeouts tolerated (the last sample is reused) before the link
    /// counts as lost.
    pub tolerated_timeouts: u32,
    /// |q| beyond this is bad data (rad).
    pub max_angle: f64,
    /// How long arming may take.
    pub arm_timeout: Duration,
}

pub use crate::LinkCounters;

/// The ODrive driver over a link.
pub struct OdriveDriver<L: Link> {
    link: L,
    opts: OdriveOptions,
    name: String,
    line: Line,
    reader: LineReader,
    rx: [u8; 512],
    rx_start: usize,
    rx_end: usize,
    reply: [u8; codec::MAX_LINE],
    reply_len: usize,
    /// The requests of one exchange, written at once.
    tx: [u8; TX_BYTES],
    tx_len: usize,
    /// The value replies of the last exchange, in request order.
    replies: [[u8; codec::MAX_LINE]; MAX_PENDING],
    reply_lens: [usize; MAX_PENDING],
    /// Fences written whose reply has not come back yet.
    fences: u32,
    /// When the current outage began (the query that timed out was written).
    outage_since: Option<Instant>,
    counters: LinkCounters,
    last_meas: Measurement,
    have_meas: bool,
    last_poll: f64,
    armed: bool,
    last: Command,
}

/// Queries in one exchange: a feedback query per coordinate and the error poll.
const MAX_PENDING: usize = MAX_AXES + 1;
const TX_BYTES: usize = 512;
/// Exchanges timed by [`OdriveDriver::round_trip`].
pub const ROUND_TRIP_SAMPLES: usize = 20;

/// The fence: a checksummed read of a property no firmware has.
const FENCE: &str = "r evompc_fence";

fn lost(e: io::Error, port: &str) -> DriverError {
    DriverError::with_detail(ErrorKind::Lost, format!("{port}: device lost ({e})"))
}

/// Opens the serial device named in `opts`.
pub fn open(
    opts: OdriveOptions,
) -> Result<OdriveDriver<Box<dyn serialport::SerialPort>>, DriverError> {
    let port = serialport::new(&opts.port, opts.baud)
        .timeout(opts.timeout)
        .open()
        .map_err(|e| open_error(&opts.port, &e))?;
    OdriveDriver::with_link(port, opts)
}

/// The serial ports present (without libudev, serialport scans /sys).
fn present_ports() -> String {
    match serialport::available_ports() {
        Ok(p) if !p.is_empty() => p
            .iter()
            .map(|p| p.port_name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        _ => "none".to_string(),
    }
}

/// Turns an open failure into a clear error naming the port and the likely fix.
pub fn open_error(port: &str, e: &serialport::Error) -> DriverError {
    let detail = match e.kind() {
        serialport::ErrorKind::NoDevice | serialport::ErrorKind::Io(io::ErrorKind::NotFound) => format!(
            "no device at {port}: is the board plugged in and the path right? (serial ports present: {})",
            present_ports()
        ),
        serialport::ErrorKind::Io(io::ErrorKind::PermissionDenied) => format!(
            "permission denied opening {port}: add the user to the device's group (dialout) or install the udev rule of docs/hardware.md"
        ),
        // ENOTTY from the termios calls: a file or device that is not a serial port.
        _ if e.to_string().contains("Not a typewriter") => format!(
            "{port} is not a serial port (it does not take terminal settings): is this the board's tty? (serial ports present: {})",
            present_ports()
        ),
        _ => format!("cannot open {port}: {e}"),
    };
    DriverError::with_detail(ErrorKind::Setup, detail)
}

impl<L: Link> OdriveDriver<L> {
    /// A driver on an already open link.
    pub fn with_link(mut link: L, opts: OdriveOptions) -> Result<Self, DriverError> {
        if opts.coordinates.is_empty() || opts.coordinates.len() > MAX_AXES {
            return Err(DriverError::new(
                ErrorKind::Setup,
                "the board must map 1..=4 coordinates",
            ));
        }
        if opts
            .coordinates
            .iter()
            .chain([&opts.motor])
            .any(|c| c.axis > 1 || c.gear == 0.0)
        {
            return Err(DriverError::new(
                ErrorKind::Setup,
                "axes are 0 or 1 and gear ratios non-zero",
            ));
        }
        link.set_timeout(opts.timeout)
            .map_err(|e| lost(e, &opts.port))?;
        Ok(OdriveDriver {
            name: format!("odrive {}", opts.port),
            link,
            line: Line::default(),
            reader: LineReader::default(),
            rx: [0; 512],
            rx_start: 0,
            rx_end: 0,
            reply: [0; codec::MAX_LINE],
            reply_len: 0,
            tx: [0; TX_BYTES],
            tx_len: 0,
            replies: [[0; codec::MAX_LINE]; MAX_PENDING],
            reply_lens: [0; MAX_PENDING],
            fences: 0,
            outage_since: None,
            counters: LinkCounters::default(),
            last_meas: Measurement::default(),
            have_meas: false,
            last_poll: f64::NEG_INFINITY,
            armed: false,
            last: Command::zero(1),
            opts,
        })
    }

    /// Link counters so far.
    pub fn counters(&self) -> LinkCounters {
        self.counters
    }

    fn check_errors(&mut self) -> Result<(), DriverError> {
        let m = self.opts.motor.axis;
        let err = self.read_property(format_args!("r axis{m}.error"))? as u64;
        if err == 0 {
            return Ok(());
        }
        Err(self.fault_details(err))
    }

    /// The board's sub-errors for the log, once `axisN.error` reads `err` ≠ 0.
    fn fault_details(&mut self, err: u64) -> DriverError {
        let m = self.opts.motor.axis;
        // Fault path: gather the sub-errors for the log.
        let motor = self
            .read_property(format_args!("r axis{m}.motor.error"))
            .unwrap_or(f64::NAN);
        let encoder = self
            .read_property(format_args!("r axis{m}.encoder.error"))
            .unwrap_or(f64::NAN);
        let controller = self
            .read_property(format_args!("r axis{m}.controller.error"))
            .unwrap_or(f64::NAN);
        let what = if err & 0x800 != 0 {
            "watchdog expired"
        } else {
            "axis error"
        };
        DriverError::with_detail(
            ErrorKind::BoardFault,
            format!("board {what}: axis{m}.error = 0x{err:x} (motor 0x{:x}, encoder 0x{:x}, controller 0x{:x})", motor as u64, encoder as u64, controller as u64),
        )
    }

    /// The median of [`ROUND_TRIP_SAMPLES`] cycle exchanges (every coordinate's feedback
    /// query written at once, all replies back), on a freshly resynchronised link: what
    /// each servo cycle's read costs. The median, not the longest: one host stall must not
    /// decide the period (it is an overrun, counted at run time).
    pub fn round_trip(&mut self) -> Result<Duration, DriverError> {
        self.resync()?;
        let mut times = [Duration::ZERO; ROUND_TRIP_SAMPLES];
        for slot in &mut times {
            self.tx_len = 0;
            for i in 0..self.opts.coordinates.len() {
                let axis = self.opts.coordinates[i].axis;
                self.stage(format_args!("f {axis}"))?;
            }
            let t = Instant::now();
            self.exchange(self.opts.coordinates.len()).map_err(|e| {
                DriverError::with_detail(
                    e.kind(),
                    format!("{}: measuring the round trip: {e}", self.opts.port),
                )
            })?;
            *slot = t.elapsed();
        }
        times.sort_unstable();
        Ok(times[ROUND_TRIP_SAMPLES / 2])
    }

    /// Firmware errors, bus voltage, one feedback line and the round-trip time: `evompc
    /// probe`.
    pub fn probe(&mut self) -> Result<String, DriverError> {
        self.resync()?;
        let m = self.opts.motor.axis;
        let vbus = self.read_property(format_args!("r vbus_voltage"))?;
        let mut lines = vec![format!("vbus_voltage: {vbus:.2} V")];
        for a in 0..2u8 {
            let e = self.read_property(format_args!("r axis{a}.error"))? as u64;
            let s = self.read_property(format_args!("r axis{a}.current_state"))?;
            lines.push(format!("axis{a}: error 0x{e:x}, current_state {s}"));
        }
        let t = Instant::now();
        self.query(format_args!("f {m}"))?;
        let rtt = t.elapsed();
        lines.push(format!(
            "f {m}: {} (round trip {:.0} µs)",
            self.reply_text(),
            rtt.as_secs_f64() * 1e6
        ));
        let rtt = self.round_trip()?;
        lines.push(format!(
            "cycle round trip ({} queries in one write, median of {ROUND_TRIP_SAMPLES}): {:.0} µs; shortest servo period that fits: {:.1} ms",
            self.opts.coordinates.len(),
            rtt.as_secs_f64() * 1e6,
            crate::shortest_period(rtt) * 1e3
        ));
        lines.push(format!("link: {:?}", self.counters));
        Ok(lines.join("\n"))
    }
}

impl<L: Link> Driver for OdriveDriver<L> {
    fn name(&self) -> &str {
        &self.name
    }
    fn channels(&self) -> usize {
        self.opts.coordinates.len()
    }
    fn inputs(&self) -> usize {
        1
    }
    fn arm(&mut self, _now: f64) -> Result<(), DriverError> {
        self.resync()?;
        let m = self.opts.motor.axis;
        // Every axis we read must answer before the motor is powered.
        for c in self.opts.coordinates.clone() {
            self.query(format_args!("f {}", c.axis))?;
        }
        self.send(format_args!("sc"))?;
        let wd = self.opts.watchdog_timeout;
        self.send(format_args!("w axis{m}.config.watchdog_timeout {wd:.6}"))?;
        self.send(format_args!("w axis{m}.config.enable_watchdog 1"))?;
        self.send(format_args!("u {m}"))?;
        self.send(format_args!("w axis{m}.requested_state 8"))?;
        let until = Instant::now() + self.opts.arm_timeout;
        loop {
            self.send(format_args!("u {m}"))?;
            let state = self.read_property(format_args!("r axis{m}.current_state"))?;
            if state == 8.0 {
                break;
            }
            if Instant::now() >= until {
                let _ = self.safe_stop(0.0);
                return Err(DriverError::with_detail(
                    ErrorKind::BoardFault,
                    format!("axis{m} did not enter closed loop (current_state {state})"),
                ));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        self.check_errors()?;
        self.armed = true;
        Ok(())
    }
    fn read(&mut self, now: f64, out: &mut Measurement) -> Result<(), DriverError> {
        // A late reply is still owed: ask nothing new (its answer would queue behind the
        // late one and come back stale), keep the period on the previous sample.
        if self.fences > 0 && !self.drain_to_fence()? {
            return self.hold(now, out);
        }
        let n = self.opts.coordinates.len();
        self.tx_len = 0;
        for i in 0..n {
            let axis = self.opts.coordinates[i].axis;
            self.stage(format_args!("f {axis}"))?;
        }
        let poll = now - self.last_poll >= self.opts.error_poll_period;
        if poll {
            let m = self.opts.motor.axis;
            self.stage(format_args!("r axis{m}.error"))?;
        }
        let asked = Instant::now();
        match self.exchange(n + usize::from(poll)) {
            Ok(()) => {}
            Err(e) if e.kind() == ErrorKind::Timeout => {
                self.outage_since.get_or_insert(asked);
                return self.hold(now, out);
            }
            Err(e) => return Err(e),
        }
        self.outage_since = None;
        let mut m = Measurement {
            t: now,
            channels: n,
            vel_valid: [true; MAX_AXES],
            ..Measurement::default()
        };
        for i in 0..n {
            let c = self.opts.coordinates[i];
            let Some((turns, vel)) = parse_feedback(self.reply_at(i)) else {
                return Err(DriverError::new(
                    ErrorKind::BadData,
                    "feedback reply is not \"POS VEL\"",
                ));
            };
            let (q, qd) = (c.angle(turns), c.rate(vel));
            if !q.is_finite() || !qd.is_finite() || q.abs() > self.opts.max_angle {
                return Err(DriverError::new(
                    ErrorKind::BadData,
                    "measurement is NaN or out of range",
                ));
            }
            m.pos[i] = q;
            m.vel[i] = qd;
        }
        if poll {
            self.last_poll = now;
            let Ok(err) = self.reply_at(n).trim().parse::<f64>() else {
                return Err(DriverError::new(
                    ErrorKind::BadData,
                    "axis error reply is not a number",
                ));
            };
            if err != 0.0 {
                return Err(self.fault_details(err as u64));
            }
        }
        self.last_meas = m;
        self.have_meas = true;
        *out = m;
        Ok(())
    }
    fn write(&mut self, _now: f64, cmd: &Command) -> Result<(), DriverError> {
        if !self.armed {
            return Err(DriverError::new(ErrorKind::NotArmed, "write before arm"));
        }
        let t = cmd.torque[0];
        if !t.is_finite() {
            return Err(DriverError::new(
                ErrorKind::BadData,
                "command is not finite",
            ));
        }
        let m = self.opts.motor;
        self.send(format_args!("c {} {:.6}", m.axis, m.motor_torque(t)))?;
        self.last = *cmd;
        Ok(())
    }
    fn safe_stop(&mut self, _now: f64) -> Result<(), DriverError> {
        let m = self.opts.motor.axis;
        self.armed = false;
        let a = self.send(format_args!("c {m} 0.000000"));
        let b = self.send(format_args!("w axis{m}.requested_state 1"));
        if a.is_ok() {
            self.last = Command::zero(1);
        }
        a.and(b)
    }
    fn last_command(&self) -> Command {
        self.last
    }
    fn link_counters(&self) -> Option<LinkCounters> {
        Some(self.counters)
    }
}
