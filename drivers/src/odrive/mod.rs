//! The ODrive ASCII serial driver (firmware 0.5.x subset, shared/spec/odrive-ascii.md).
//!
//! Per servo period: `c` (torque, feeds the board watchdog) on the motor axis and one `f`
//! per measured coordinate; `axisN.error` is polled at a low rate. One query is outstanding
//! at a time, with a read timeout; lines with a bad checksum, stray lines and error replies
//! are counted; after a timeout or garbage the link is resynchronised (LF, wait, flush).
//! Units: q = sign·2π·turns/gear + offset per coordinate, torque to the motor = sign·τ/gear.
//!
//! Invariant: the success path of `read`/`write` formats into stack buffers and parses in
//! place — no allocation; only fault paths build owned error texts.

pub mod codec;

use std::f64::consts::TAU;
use std::io;
use std::time::{Duration, Instant};

use codec::{parse_feedback, parse_reply, Line, LineReader, Reply};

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
    /// Resynchronisations.
    pub resyncs: u64,
}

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
    counters: LinkCounters,
    consecutive_timeouts: u32,
    last_meas: Measurement,
    have_meas: bool,
    last_poll: f64,
    armed: bool,
    last: Command,
}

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
            counters: LinkCounters::default(),
            consecutive_timeouts: 0,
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

    fn send(&mut self, args: std::fmt::Arguments<'_>) -> Result<(), DriverError> {
        let bytes = self
            .line
            .request(args)
            .map_err(|_| DriverError::new(ErrorKind::Setup, "request too long"))?;
        self.link
            .write_all(bytes)
            .map_err(|e| lost(e, &self.opts.port))
    }

    /// The next complete line from the board, or `None` at `deadline`.
    fn next_line(&mut self, deadline: Instant) -> Result<bool, DriverError> {
        loop {
            while self.rx_start < self.rx_end {
                let b = self.rx[self.rx_start];
                self.rx_start += 1;
                if let Some(l) = self.reader.push(b) {
                    self.reply[..l.len()].copy_from_slice(l);
                    self.reply_len = l.len();
                    return Ok(true);
                }
            }
            if Instant::now() >= deadline {
                return Ok(false);
            }
            let n = self
                .link
                .read_some(&mut self.rx)
                .map_err(|e| lost(e, &self.opts.port))?;
            self.rx_start = 0;
            self.rx_end = n;
        }
    }

    /// LF, wait, flush: the board answers the empty line with "unknown command", which
    /// the flush discards along with whatever half line was pending. The watchdog is fed
    /// first (`u`, which has no reply): a query that timed out has already cost one
    /// timeout without a command, and the wait must not add a second.
    fn resync(&mut self) -> Result<(), DriverError> {
        self.counters.resyncs += 1;
        self.link
            .write_all(b"\n")
            .map_err(|e| lost(e, &self.opts.port))?;
        if self.armed {
            let m = self.opts.motor.axis;
            self.send(format_args!("u {m}"))?;
        }
        std::thread::sleep(self.opts.timeout);
        self.link
            .discard_input()
            .map_err(|e| lost(e, &self.opts.port))?;
        self.reader.reset();
        self.rx_start = 0;
        self.rx_end = 0;
        Ok(())
    }

    /// Sends a query and waits for its checksummed reply; the payload is left in
    /// `self.reply`. A timeout resynchronises and reports `Timeout`.
    fn query(&mut self, args: std::fmt::Arguments<'_>) -> Result<(), DriverError> {
        self.counters.queries += 1;
        self.send(args)?;
        let deadline = Instant::now() + self.opts.timeout;
        loop {
            if !self.next_line(deadline)? {
                self.counters.timeouts += 1;
                self.resync()?;
                return Err(DriverError::new(
                    ErrorKind::Timeout,
                    "no reply from the board in time",
                ));
            }
            match parse_reply(&self.reply[..self.reply_len]) {
                Ok(Reply::Value {
                    text,
                    checked: true,
                }) => {
                    let n = text.len();
                    let start = text.as_ptr() as usize - self.reply.as_ptr() as usize;
                    self.reply.copy_within(start..start + n, 0);
                    self.reply_len = n;
                    return Ok(());
                }
                Ok(Reply::Error {
                    error,
                    checked: true,
                }) => {
                    self.counters.error_replies += 1;
                    return Err(DriverError::with_detail(
                        ErrorKind::BadData,
                        format!("board replied \"{}\"", error.text()),
                    ));
                }
                // Setters are silent, so an unchecksummed line is debug output or the
                // error reply of an earlier command: count it and keep waiting.
                Ok(_) => self.counters.stray += 1,
                Err(_) => self.counters.garbage += 1,
            }
        }
    }

    fn reply_text(&self) -> &str {
        std::str::from_utf8(&self.reply[..self.reply_len]).unwrap_or("")
    }

    fn read_property(&mut self, args: std::fmt::Arguments<'_>) -> Result<f64, DriverError> {
        self.query(args)?;
        self.reply_text()
            .trim()
            .parse::<f64>()
            .map_err(|_| DriverError::new(ErrorKind::BadData, "property reply is not a number"))
    }

    fn check_errors(&mut self) -> Result<(), DriverError> {
        let m = self.opts.motor.axis;
        let err = self.read_property(format_args!("r axis{m}.error"))? as u64;
        if err == 0 {
            return Ok(());
        }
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
        Err(DriverError::with_detail(
            ErrorKind::BoardFault,
            format!("board {what}: axis{m}.error = 0x{err:x} (motor 0x{:x}, encoder 0x{:x}, controller 0x{:x})", motor as u64, encoder as u64, controller as u64),
        ))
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
        lines.push(format!("link: {:?}", self.counters));
        Ok(lines.join("\n"))
    }
}

impl<L: Link> Driver for OdriveDriver<L> {
    fn name(&self) -> &str {
        &self.name
    }
    fn dof(&self) -> usize {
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
        let n = self.opts.coordinates.len();
        let mut m = Measurement {
            t: now,
            dof: n,
            vel_valid: true,
            ..Measurement::default()
        };
        for i in 0..n {
            let c = self.opts.coordinates[i];
            match self.query(format_args!("f {}", c.axis)) {
                Ok(()) => {}
                Err(e) if e.kind() == ErrorKind::Timeout => {
                    self.consecutive_timeouts += 1;
                    if self.consecutive_timeouts <= self.opts.tolerated_timeouts && self.have_meas {
                        // One late reply: reuse the last sample rather than stop the rig.
                        *out = self.last_meas;
                        out.t = now;
                        return Ok(());
                    }
                    let c = self.counters;
                    return Err(DriverError::with_detail(
                        ErrorKind::Lost,
                        format!(
                            "board stopped replying: {} consecutive timeouts ({} garbage and {} stray lines, {} resyncs so far)",
                            self.consecutive_timeouts, c.garbage, c.stray, c.resyncs
                        ),
                    ));
                }
                Err(e) => {
                    return Err(e);
                }
            }
            let Some((turns, vel)) = parse_feedback(self.reply_text()) else {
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
        self.consecutive_timeouts = 0;
        if now - self.last_poll >= self.opts.error_poll_period {
            self.last_poll = now;
            self.check_errors()?;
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
}
