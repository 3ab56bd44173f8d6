//! A two-axis ODrive emulator on a pseudo-terminal pair, speaking the ASCII subset of
//! shared/spec/odrive-ascii.md and driving plant 1 in real time: axis 0 is the pendulum
//! motor (its encoder gives φ), axis 1's encoder reads the beam angle θ. Switches inject
//! every fault the driver must survive or report.

#![allow(dead_code)]

use std::f64::consts::TAU;
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use evompc::drivers::odrive::codec::{checksum, LineReader};
use evompc::model::{BeamPendulum, Rk4};
use serialport::{SerialPort, TTYPort};

/// Fault switches; each takes effect at the emulator's next line.
#[derive(Default)]
pub struct Faults {
    /// Ignore everything (no replies, no effect) while set.
    pub stall: AtomicBool,
    /// Ignore this many more queries, then answer again.
    pub stall_queries: AtomicU32,
    /// Close the pty (as if unplugged).
    pub disconnect: AtomicBool,
    /// Answer feedback queries with garbage bytes.
    pub garbage: AtomicBool,
    /// Answer feedback queries with a truncated line (no terminator, no checksum).
    pub truncate: AtomicBool,
    /// Answer feedback with "nan nan".
    pub nan: AtomicBool,
    /// Raise a motor error on axis 0 (the axis drops to idle).
    pub error_flag: AtomicBool,
    /// Stop feeding time to the watchdog check: it expires as on a stalled host.
    pub expire_watchdog: AtomicBool,
    /// Every reply leaves this many µs after its request (a USB board: 100-1000 µs).
    pub reply_delay_us: AtomicU32,
    /// Before every N-th reply, print a line nobody asked for (0: never).
    pub unsolicited_every: AtomicU32,
    /// Hold the next feedback reply back this many ms (and, replies being in order,
    /// everything after it), then clear.
    pub late_once_ms: AtomicU32,
    /// An encoder's noise on every reported position: this many µrad standard deviation
    /// (seeded, so a run's noise repeats), then quantised to 8192 counts per turn.
    pub noise_urad: AtomicU32,
}

/// The running emulator.
pub struct Emulator {
    /// The device path the driver opens.
    pub path: String,
    /// Fault switches.
    pub faults: Arc<Faults>,
    /// Every request line received (checksum stripped), in order.
    pub log: Arc<Mutex<Vec<String>>>,
    /// Every feedback reply sent: the axis asked and the reply text.
    pub answers: Arc<Mutex<Vec<(usize, String)>>>,
    /// For every feedback query, how many replies were still waiting to leave when it
    /// arrived: a host that sends one cycle's queries in one write leaves the first
    /// one's reply in flight when the second arrives; one that waits for each reply never.
    pub in_flight_at_query: Arc<Mutex<Vec<usize>>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Emulator {
    /// Starts an emulator with the beam at `theta0` rad.
    pub fn start(theta0: f64) -> Emulator {
        // A board runs from its own flash, never paged. This process holds the emulator
        // (and the daemons run in-process): lock it in memory as the daemon locks itself,
        // or a kernel that pages out cold code (DAMON pageout, reclaim) stalls either
        // thread for tens of ms at a major fault and the board watchdog fires.
        let _ = evompc::rt::lock_memory();
        let (mut master, slave) = TTYPort::pair().expect("pty pair");
        let path = slave.name().expect("pty name");
        master.set_timeout(Duration::from_micros(250)).unwrap();
        let faults = Arc::new(Faults::default());
        let log = Arc::new(Mutex::new(Vec::new()));
        let answers = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (f, l, s) = (faults.clone(), log.clone(), stop.clone());
        let ans = answers.clone();
        let in_flight_at_query = Arc::new(Mutex::new(Vec::new()));
        let in_flight = in_flight_at_query.clone();
        let handle = std::thread::spawn(move || {
            // A board is not at the mercy of the host's scheduler: run the emulator at a
            // real-time priority where the OS allows (below the servo's 80). The tests run
            // the daemon's optimizer at normal priority beside it, as the host's CPU is
            // not a real board's.
            let _ = evompc::rt::setup_current_thread(Some(70), evompc::config::RtPolicy::Fifo, &[]);
            let mut emu = State::new(theta0);
            // Keep our slave end open so the master never sees a hang-up before the
            // driver opens it.
            let _slave = slave;
            let mut reader = LineReader::default();
            let mut buf = [0u8; 512];
            // Replies wait here until due, in order, as a board's USB stack sends them.
            let mut outbox: std::collections::VecDeque<(Instant, Vec<u8>)> = Default::default();
            let mut replies = 0u32;
            while !s.load(Ordering::Relaxed) {
                while outbox
                    .front()
                    .is_some_and(|(due, _)| *due <= Instant::now())
                {
                    let (_, bytes) = outbox.pop_front().unwrap();
                    let _ = master.write_all(&bytes);
                }
                if f.disconnect.load(Ordering::Relaxed) {
                    return; // drops both ends: the driver's next I/O fails
                }
                emu.advance(&f);
                let n = match master.read(&mut buf) {
                    Ok(n) => n,
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
                    Err(_) => {
                        std::thread::sleep(Duration::from_millis(1));
                        0
                    }
                };
                for &b in &buf[..n] {
                    // The board also ends lines on "!".
                    let b = if b == b'!' { b'\n' } else { b };
                    let reply = if let Some(line) = reader.push(b) {
                        let line = line.to_vec();
                        if feedback_axis(&line).is_some() {
                            in_flight.lock().unwrap().push(outbox.len());
                        }
                        let reply = emu.handle(&line, &f, &l);
                        if let (Some(r), Some(axis)) = (&reply, feedback_axis(&line)) {
                            let text = String::from_utf8_lossy(r);
                            let payload = text.split('*').next().unwrap_or("").trim().to_string();
                            ans.lock().unwrap().push((axis, payload));
                        }
                        reply.map(|r| (r, feedback_axis(&line).is_some()))
                    } else if b == b'\n' && !f.stall.load(Ordering::Relaxed) {
                        // An empty line: the board answers "unknown command".
                        Some((b"unknown command\r\n".to_vec(), false))
                    } else {
                        None
                    };
                    if let Some((bytes, feedback)) = reply {
                        replies += 1;
                        let every = f.unsolicited_every.load(Ordering::Relaxed);
                        let mut due = Instant::now()
                            + Duration::from_micros(u64::from(
                                f.reply_delay_us.load(Ordering::Relaxed),
                            ));
                        if feedback {
                            let late = f.late_once_ms.swap(0, Ordering::Relaxed);
                            due += Duration::from_millis(u64::from(late));
                        }
                        // In order: nothing overtakes a held-back reply.
                        if let Some((last, _)) = outbox.back() {
                            due = due.max(*last);
                        }
                        if every > 0 && replies % every == 0 {
                            outbox.push_back((due, b"debug: encoder index found\r\n".to_vec()));
                        }
                        outbox.push_back((due, bytes));
                    }
                }
                emu.check_watchdog(&f);
            }
        });
        Emulator {
            path,
            faults,
            log,
            answers,
            in_flight_at_query,
            stop,
            handle: Some(handle),
        }
    }

    /// The request lines received so far.
    pub fn requests(&self) -> Vec<String> {
        self.log.lock().unwrap().clone()
    }

    /// The last torque (`c 0 T`) and the last requested state the board received.
    pub fn last_torque_and_state(&self) -> (Option<f64>, Option<u32>) {
        let log = self.requests();
        let t = log
            .iter()
            .rev()
            .find_map(|l| l.strip_prefix("c 0 ").and_then(|v| v.trim().parse().ok()));
        let st = log.iter().rev().find_map(|l| {
            l.strip_prefix("w axis0.requested_state ")
                .and_then(|v| v.trim().parse().ok())
        });
        (t, st)
    }
}

/// The axis of an `f A` request line, checksum included or not.
fn feedback_axis(line: &[u8]) -> Option<usize> {
    let text = std::str::from_utf8(line).ok()?;
    let body = text.split('*').next()?;
    let mut parts = body.split_whitespace();
    (parts.next()? == "f").then_some(())?;
    parts.next()?.parse().ok()
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

struct State {
    plant: BeamPendulum,
    rk: Rk4,
    x: [f64; 4],
    t: Instant,
    torque: f64,
    closed_loop: bool,
    axis_error: [u64; 2],
    motor_error: u64,
    watchdog: bool,
    watchdog_timeout: f64,
    last_feed: Instant,
    rng: u64,
}

impl State {
    fn new(theta0: f64) -> Self {
        let plant = BeamPendulum::default();
        State {
            rk: Rk4::for_model(&plant),
            plant,
            x: [theta0, 0.0, 0.0, 0.0],
            t: Instant::now(),
            torque: 0.0,
            closed_loop: false,
            axis_error: [0; 2],
            motor_error: 0,
            watchdog: false,
            watchdog_timeout: 0.0,
            last_feed: Instant::now(),
            rng: 7,
        }
    }

    /// The board watchdog: checked after the pending input was handled, as a board that
    /// reads its port continuously would (a host stall of this thread is not the
    /// daemon's silence).
    fn check_watchdog(&mut self, f: &Faults) {
        let fed_ago = self.last_feed.elapsed().as_secs_f64();
        let expire = f.expire_watchdog.load(Ordering::Relaxed);
        if self.closed_loop && self.watchdog && (fed_ago > self.watchdog_timeout || expire) {
            self.axis_error[0] |= 0x800;
            self.closed_loop = false;
            self.torque = 0.0;
        }
    }

    fn advance(&mut self, f: &Faults) {
        let now = Instant::now();
        let dt = now.duration_since(self.t).as_secs_f64();
        if dt > 0.0 {
            let u = if self.closed_loop { self.torque } else { 0.0 };
            self.rk.advance(&self.plant, &mut self.x, &[u], dt, 1e-3);
            self.t = now;
        }
        if f.error_flag.load(Ordering::Relaxed) && self.axis_error[0] & 0x40 == 0 {
            self.axis_error[0] |= 0x40;
            self.motor_error = 0x1000;
            self.closed_loop = false;
            self.torque = 0.0;
        }
    }

    /// A standard normal draw (the sum of twelve uniforms, less six) from a fixed seed.
    fn gaussian(&mut self) -> f64 {
        let mut sum = 0.0;
        for _ in 0..12 {
            self.rng = self
                .rng
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            sum += (self.rng >> 11) as f64 / (1u64 << 53) as f64;
        }
        sum - 6.0
    }

    fn respond(text: &str, checked: bool) -> Vec<u8> {
        let mut out = text.as_bytes().to_vec();
        if checked {
            out.extend_from_slice(format!("*{}", checksum(text.as_bytes())).as_bytes());
        }
        out.extend_from_slice(b"\r\n");
        out
    }

    fn handle(&mut self, line: &[u8], f: &Faults, log: &Mutex<Vec<String>>) -> Option<Vec<u8>> {
        let (body, checked) = match line.iter().rposition(|&b| b == b'*') {
            Some(star) => {
                let cks: u32 = std::str::from_utf8(&line[star + 1..]).ok()?.parse().ok()?;
                if cks != u32::from(checksum(&line[..star])) {
                    return None; // dropped silently, no effect
                }
                (&line[..star], true)
            }
            None => (line, false),
        };
        let body = String::from_utf8_lossy(body).to_string();
        // Logged even while stalled: the bytes arrived, the board just does nothing.
        log.lock().unwrap().push(body.clone());
        if f.stall.load(Ordering::Relaxed) {
            return None;
        }
        let parts: Vec<&str> = body.split_whitespace().collect();
        let axis = |i: usize| parts.get(i).and_then(|a| a.parse::<usize>().ok());
        let reply = |t: &str| Some(Self::respond(t, checked));
        match parts.first().copied() {
            None => reply("unknown command"),
            Some("c") => {
                let (Some(a), Some(t)) =
                    (axis(1), parts.get(2).and_then(|v| v.parse::<f64>().ok()))
                else {
                    return reply("invalid command format");
                };
                if a > 1 {
                    return reply(&format!("invalid motor {a}"));
                }
                if a == 0 {
                    self.last_feed = Instant::now();
                    if self.closed_loop {
                        self.torque = t;
                    }
                }
                None
            }
            Some("u") => {
                if axis(1) == Some(0) {
                    self.last_feed = Instant::now();
                }
                None
            }
            Some("f") => {
                let Some(a) = axis(1) else {
                    return reply("invalid command format");
                };
                if a > 1 {
                    return reply(&format!("invalid motor {a}"));
                }
                if f.stall_queries.load(Ordering::Relaxed) > 0 {
                    f.stall_queries.fetch_sub(1, Ordering::Relaxed);
                    return None;
                }
                if f.garbage.load(Ordering::Relaxed) {
                    return Some(b"\x13\xfe0.5 1.0*99\r\n#@!\r\n".to_vec());
                }
                if f.truncate.load(Ordering::Relaxed) {
                    return Some(b"0.12".to_vec());
                }
                if f.nan.load(Ordering::Relaxed) {
                    return reply("nan nan");
                }
                let (pos, vel) = if a == 0 {
                    (self.x[1], self.x[3])
                } else {
                    (self.x[0], self.x[2])
                };
                let sd = f64::from(f.noise_urad.load(Ordering::Relaxed)) * 1e-6;
                let pos = if sd > 0.0 {
                    let q = TAU / 8192.0;
                    ((pos + sd * self.gaussian()) / q).round() * q
                } else {
                    pos
                };
                reply(&format!("{:.6} {:.6}", pos / TAU, vel / TAU))
            }
            Some("r") => {
                let v = match parts.get(1).copied() {
                    Some("vbus_voltage") => "24.000000".to_string(),
                    Some("axis0.current_state") => {
                        (if self.closed_loop { "8" } else { "1" }).to_string()
                    }
                    Some("axis1.current_state") => "1".to_string(),
                    Some("axis0.error") => self.axis_error[0].to_string(),
                    Some("axis1.error") => self.axis_error[1].to_string(),
                    Some("axis0.motor.error") => self.motor_error.to_string(),
                    Some(p) if p.ends_with(".error") => "0".to_string(),
                    Some("axis0.config.enable_watchdog") => (self.watchdog as u8).to_string(),
                    Some(_) => return reply("invalid property"),
                    None => return reply("invalid command format"),
                };
                reply(&v)
            }
            Some("w") => {
                let (Some(p), Some(v)) = (parts.get(1).copied(), parts.get(2)) else {
                    return reply("invalid command format");
                };
                match p {
                    "axis0.requested_state" => {
                        if *v == "8" && self.axis_error[0] == 0 {
                            self.closed_loop = true;
                            self.last_feed = Instant::now();
                        } else {
                            self.closed_loop = false;
                            self.torque = 0.0;
                        }
                    }
                    "axis0.config.enable_watchdog" => self.watchdog = *v == "1",
                    "axis0.config.watchdog_timeout" => {
                        self.watchdog_timeout = v.parse().unwrap_or(0.0)
                    }
                    _ => return reply("invalid property"),
                }
                None
            }
            Some("sc") => {
                self.axis_error = [0; 2];
                self.motor_error = 0;
                None
            }
            Some(_) => reply("unknown command"),
        }
    }
}
