//! Configuration: a TOML file parsed into [`raw::RawConfig`] (what the file says) and
//! validated into [`Config`] (what the program runs), in the manner of ripgrep's
//! lowargs → hiargs.
//!
//! Invariant: a [`Config`] is internally consistent (periods divide, dimensions match the
//! model, names resolve), so nothing downstream re-checks it; every rejection names the
//! file, the line and the key.

mod bounds;
mod mpc;
mod params;
pub(crate) mod raw;
mod source;

pub use bounds::{MAX_MAGNITUDE, MAX_RUN_DURATION, MAX_SIM_DURATION};
pub use params::Params;
pub use source::ConfigError;
pub(crate) use source::Source;

use std::path::{Path, PathBuf};

use evompc_model::Model;
use toml::Spanned;

pub use raw::RtPolicy;
use raw::{ControllerKind, DriverKind, LawKind, RawConfig, RawPlant, TaskKind};

use crate::plants::Registry;

use crate::mpc::{MpcSpec, SafeLaw};
use crate::servo::{FilterSpec, LawSpec, PdSpec, ServoSpec, VelocitySource};
use crate::task::TaskSpec;
use evompc_drivers::{Board, DriverSpec, SimSpec};

/// The model a [`PlantSpec`] built through the registry. Models carry no equality of their
/// own: two are equal when they are the same built-in model by value, or have the same
/// name (the parameters are compared beside it, in [`PlantSpec::parameters`]).
#[derive(Debug, Clone)]
pub struct BuiltModel(pub Box<dyn Model>);

impl PartialEq for BuiltModel {
    fn eq(&self, other: &Self) -> bool {
        self.0.builtin() == other.0.builtin() && self.0.name() == other.0.name()
    }
}

/// The prediction or simulated plant, fully specified.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantSpec {
    /// The registered kind (`[plant] kind`).
    pub kind: String,
    /// The model its constructor built from the parameters.
    pub model: BuiltModel,
    /// Every parameter the constructor read, with the value in effect (defaults included).
    pub parameters: Vec<(String, f64)>,
    /// Longest RK4 sub-step (s).
    pub substep: f64,
    /// Initial state, in the model's state order.
    pub initial: Vec<f64>,
}

impl PlantSpec {
    /// The model this spec describes.
    pub fn build(&self) -> Box<dyn Model> {
        self.model.0.boxed_clone()
    }

    /// The built-in model it is, by value.
    pub fn builtin(&self) -> Option<evompc_model::Builtin> {
        self.model.0.builtin()
    }
}

/// T_servo and T_s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// Servo period T_servo (s).
    pub servo_period: f64,
    /// T_s / T_servo, an integer ≥ 1.
    pub servo_per_sample: u32,
}

impl Timing {
    /// The MPC sample period T_s (s).
    pub fn sample_period(&self) -> f64 {
        self.servo_period * f64::from(self.servo_per_sample)
    }
}

/// The outer controller.
#[derive(Debug, Clone)]
pub enum ControllerSpec {
    /// Zero torque throughout.
    Free,
    /// The inner PD loops with constant references (rad), one per loop.
    Pd {
        /// References.
        reference: Vec<f64>,
    },
    /// The evolutionary MPC.
    Mpc(Box<MpcSpec>),
}

/// The real-time daemon's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonSpec {
    /// SCHED_FIFO priority of the servo thread, if any.
    pub servo_priority: Option<u8>,
    /// Real-time priority of the optimizer thread, if any (below the servo's).
    pub optimizer_priority: Option<u8>,
    /// Its policy.
    pub optimizer_policy: RtPolicy,
    /// CPU pinning of the servo thread.
    pub servo_cpu: Option<usize>,
    /// CPUs the optimizer thread may run on (empty: any).
    pub optimizer_cpus: Vec<usize>,
    /// `mlockall` at start.
    pub lock_memory: bool,
    /// Deadline-miss log path.
    pub deadline_log: Option<PathBuf>,
    /// Seconds between summary lines.
    pub summary_interval: f64,
    /// Cap on generations per interval.
    pub max_generations: Option<u32>,
    /// Test hook: optimizer sleep before each interval (s) ...
    pub optimizer_delay: f64,
    /// ... for intervals from this time (s) on.
    pub optimizer_delay_after: f64,
    /// Test hook: the optimizer thread dies at this time (s).
    pub fail_optimizer_after: Option<f64>,
    /// A gap between two servo ticks longer than this (s) is a stall.
    pub stall_after: f64,
    /// A gap longer than this (s) stops the run safely (exit 7).
    pub stall_stop: f64,
    /// A real-time optimizer computes at most this share of every slice, then sleeps for
    /// the rest, so normal-priority work on its CPU (the board's tty and USB kernel
    /// threads among it) waits at most one slice.
    pub optimizer_duty: f64,
    /// The slice (s).
    pub optimizer_slice: f64,
}

/// Servo periods in the default stall bound.
pub const STALL_AFTER_PERIODS: f64 = 10.0;
/// Default gap that stops the run (s).
pub const STALL_STOP_DEFAULT: f64 = 1.0;
/// Default share of each slice a real-time optimizer computes.
pub const OPTIMIZER_DUTY_DEFAULT: f64 = 0.75;
/// Default optimizer slice (s).
pub const OPTIMIZER_SLICE_DEFAULT: f64 = 0.002;

/// A validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Where it was read from.
    pub path: PathBuf,
    /// The text it was read from, to derive it again at another servo period.
    pub text: std::sync::Arc<str>,
    /// The simulated plant.
    pub plant: PlantSpec,
    /// The prediction model (MPC).
    pub model: Option<PlantSpec>,
    /// Periods.
    pub timing: Timing,
    /// Inner loop.
    pub servo: ServoSpec,
    /// Outer controller.
    pub controller: ControllerSpec,
    /// Control task.
    pub task: TaskSpec,
    /// Driver.
    pub driver: DriverSpec,
    /// Telemetry CSV path from the file.
    pub telemetry: Option<PathBuf>,
    /// Default run length (s).
    pub duration: Option<f64>,
    /// Seed.
    pub seed: u64,
    /// The real-time daemon.
    pub daemon: DaemonSpec,
    /// `[daemon] duration`: stop the daemon after this long (s).
    pub daemon_duration: Option<f64>,
    /// The plants it was validated against, to validate it again (at another period).
    pub registry: Registry,
    /// The operator's console, if `[console]` is given.
    pub console: Option<crate::console::ConsoleSpec>,
}

impl Config {
    /// The daemon's default run length: `[run] duration` if the file sets one explicitly
    /// for the daemon, else run until a signal.
    pub fn duration_for_daemon(&self) -> Option<f64> {
        self.daemon_duration
    }

    /// Sets the seed of every random choice: the optimizer's and the simulated rig's.
    pub fn set_seed(&mut self, seed: u64) {
        self.seed = seed;
        self.driver.sim.realism.seed = seed;
    }

    /// The same file validated again with `[timing] servo_period = t`: every quantity
    /// derived from the period (the velocity filters from their `tau`, T_s / T_servo, the
    /// board watchdog's minimum) derived anew and every check run again, errors at the
    /// file's own lines. Explicit filter coefficients `a`, `b` belong to one period and
    /// are refused.
    pub fn with_servo_period(&self, t: f64) -> Result<Config, ConfigError> {
        let name = self.path.display().to_string();
        let src = Source::new(&name, &self.text);
        if src.has("servo.velocity.a") {
            return Err(src.key(
                "servo.velocity.a",
                format!(
                    "explicit filter coefficients are for T_servo = {} s and cannot follow a servo period of {t} s; give tau instead",
                    self.timing.servo_period
                ),
            ));
        }
        let Some(span) = src.span_of("timing.servo_period") else {
            return Err(src.key("timing.servo_period", "not found"));
        };
        let text = format!("{}{t}{}", &self.text[..span.start], &self.text[span.end..]);
        Self::parse_with(&text, &self.path, &self.registry)
    }

    /// Reads and validates a configuration file of the built-in plants: a regular file of
    /// at most [`MAX_CONFIG_BYTES`], so that `/dev/zero` or a FIFO with no writer is an
    /// error, not a memory exhaustion or a wait forever.
    pub fn load(path: impl AsRef<Path>) -> Result<Config, ConfigError> {
        Self::load_with(path, &Registry::builtin())
    }

    /// [`Config::load`] with the plants of `registry` (a user's own among them).
    pub fn load_with(path: impl AsRef<Path>, registry: &Registry) -> Result<Config, ConfigError> {
        let path = path.as_ref();
        let text = read_bounded(path)?;
        Self::parse_with(&text, path, registry)
    }

    /// Validates configuration text of the built-in plants; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        Self::parse_with(text, path, &Registry::builtin())
    }

    /// Validates configuration text whose `[plant] kind` and `[model] kind` are names
    /// of `registry`; state names, PD channels and the task are checked against the
    /// models the registered constructors build.
    pub fn parse_with(text: &str, path: &Path, registry: &Registry) -> Result<Config, ConfigError> {
        let name = path.display().to_string();
        let src = Source::new(&name, text);
        let raw = parse_raw(&src)?;
        Self::from_raw(raw, &src, path, registry)
    }

    /// Validates configuration text in which `kind = "custom"` (in `[plant]` and/or
    /// `[model]`) stands for `custom`, a model built by the caller (it takes no
    /// parameters from the file). [`Config::parse_with`] and a [`Registry`] entry are the
    /// general way (docs/custom-plant.md).
    pub fn parse_with_plant(
        text: &str,
        path: &Path,
        custom: Option<Box<dyn Model>>,
    ) -> Result<Config, ConfigError> {
        let mut registry = Registry::builtin();
        if let Some(m) = custom {
            registry = registry.with_model("custom", m);
        }
        Self::parse_with(text, path, &registry)
    }

    fn from_raw(
        raw: RawConfig,
        src: &Source<'_>,
        path: &Path,
        registry: &Registry,
    ) -> Result<Config, ConfigError> {
        let mut plant = plant_spec(&raw.plant, src, "plant", registry)?;
        let model = raw
            .model
            .as_ref()
            .map(|m| plant_spec(m, src, "model", registry))
            .transpose()?;
        let plant_model = plant.build();
        let timing = timing_spec(&raw, src)?;
        let servo = servo_spec(&raw, src, plant_model.as_ref(), timing.servo_period)?;
        // Validated whatever the controller: a `[daemon]` key is wrong or right on its own.
        let health = plan_health(&raw, src, &servo)?;
        let controller =
            controller_spec(&raw, src, model.as_ref(), &plant, &servo, &timing, health)?;
        let task = task_spec(&raw, src, plant_model.as_ref())?;
        if let (Some(evompc_model::Builtin::Arm(arm)), None, TaskSpec::Rectangle) =
            (plant.builtin(), &raw.plant.initial, &task)
        {
            // Start at rest on the first corner, elbow φ > 0 (plants.md).
            let (x0, y0) = crate::task::rectangle(0.0);
            if let Some((th, ph)) = arm.params.inverse_kinematics(x0, y0) {
                plant.initial = vec![th, ph, 0.0, 0.0];
            }
        }
        let seed = raw.run.seed.unwrap_or(1);
        let driver = driver_spec(&raw, src, &plant, timing.servo_period, seed)?;
        let daemon = daemon_spec(&raw, src, &timing, &driver)?;
        let cfg = Config {
            path: path.to_path_buf(),
            text: src.text.into(),
            driver,
            daemon,
            plant,
            model,
            timing,
            servo,
            controller,
            task,
            telemetry: raw.logging.telemetry.map(PathBuf::from),
            duration: raw.run.duration.map(|d| d.0),
            seed,
            daemon_duration: raw.daemon.duration.map(|d| d.0),
            registry: registry.clone(),
            console: None,
        };
        bounds::check(&cfg, src)?;
        check_rt_optimizer(src, &cfg.daemon, &cfg.controller, &cfg.timing)?;
        check_rt_budget(src, &cfg.daemon, &cfg.controller)?;
        let mut cfg = cfg;
        cfg.console = raw
            .console
            .as_ref()
            .map(|c| crate::console::spec(c, src))
            .transpose()?;
        Ok(cfg)
    }
}

/// Largest configuration file read (bytes).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

fn read_bounded(path: &Path) -> Result<String, ConfigError> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| ConfigError::Io {
        path: path.display().to_string(),
        source,
    };
    let unreadable = |reason: String| ConfigError::Unreadable {
        path: path.display().to_string(),
        reason,
    };
    // O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer.
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if !meta.is_file() {
        return Err(unreadable(
            "not a regular file (a device, FIFO or directory)".into(),
        ));
    }
    let mut bytes = Vec::new();
    file.take(MAX_CONFIG_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > MAX_CONFIG_BYTES {
        return Err(unreadable(format!(
            "larger than {} KiB; a configuration is a few KiB",
            MAX_CONFIG_BYTES / 1024
        )));
    }
    String::from_utf8(bytes).map_err(|e| {
        unreadable(format!(
            "not UTF-8 text (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        ))
    })
}

fn timing_spec(raw: &RawConfig, src: &Source<'_>) -> Result<Timing, ConfigError> {
    use bounds::{MAX_SAMPLE_PERIOD, MAX_SERVO_PERIOD, MIN_SERVO_PERIOD};
    let servo_period = raw.timing.servo_period.0;
    if !(MIN_SERVO_PERIOD..=MAX_SERVO_PERIOD).contains(&servo_period) {
        return Err(src.key(
            "timing.servo_period",
            format!("must be in [{MIN_SERVO_PERIOD}, {MAX_SERVO_PERIOD}] s, got {servo_period} s: below 100 µs no Linux thread wakes on time"),
        ));
    }
    let servo_per_sample = match &raw.timing.sample_period {
        None => 1,
        Some(ts) if ts.get_ref().0 > MAX_SAMPLE_PERIOD => {
            return Err(src.at(
                ts,
                "timing.sample_period",
                format!(
                    "must be at most {MAX_SAMPLE_PERIOD} s, got {} s",
                    ts.get_ref().0
                ),
            ))
        }
        Some(ts) => {
            let ratio = ts.get_ref().0 / servo_period;
            let n = ratio.round();
            if n < 1.0 || (ratio - n).abs() > 1e-6 * n {
                return Err(src.at(
                    ts,
                    "timing.sample_period",
                    format!(
                        "must be an integer multiple of timing.servo_period ({servo_period} s), got {} s",
                        ts.get_ref().0
                    ),
                ));
            }
            n as u32
        }
    };
    Ok(Timing {
        servo_period,
        servo_per_sample,
    })
}

fn controller_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: Option<&PlantSpec>,
    plant: &PlantSpec,
    servo: &ServoSpec,
    timing: &Timing,
    health: crate::mpc::PlanHealthSpec,
) -> Result<ControllerSpec, ConfigError> {
    Ok(match raw.controller.kind.get_ref() {
        ControllerKind::Free => ControllerSpec::Free,
        ControllerKind::Pd => ControllerSpec::Pd {
            reference: pd_reference(raw, src, servo)?,
        },
        ControllerKind::Mpc => {
            let mut spec = mpc::mpc_spec(
                raw,
                src,
                model.map(|m| (m.build(), m.substep)),
                plant.build().as_ref(),
                servo,
                timing.sample_period(),
                &raw.controller.kind,
            )?;
            spec.on_exhausted = raw.daemon.on_plan_exhausted;
            spec.health = health;
            ControllerSpec::Mpc(Box::new(spec))
        }
    })
}

/// `[controller] reference` of `kind = "pd"`: one constant per PD loop.
fn pd_reference(
    raw: &RawConfig,
    src: &Source<'_>,
    servo: &ServoSpec,
) -> Result<Vec<f64>, ConfigError> {
    let loops = match &servo.law {
        LawSpec::Pd(l) => l.len(),
        LawSpec::Direct => {
            return Err(src.at(
                &raw.controller.kind,
                "controller.kind",
                "\"pd\" needs servo.law = \"pd\" with [[servo.pd]] loops",
            ))
        }
    };
    match &raw.controller.reference {
        None => Ok(vec![0.0; loops]),
        Some(r) if r.get_ref().len() == loops => Ok(r.get_ref().iter().map(|v| v.0).collect()),
        Some(r) => Err(src.at(
            r,
            "controller.reference",
            format!(
                "needs {loops} entries (one per [[servo.pd]]), got {}",
                r.get_ref().len()
            ),
        )),
    }
}

fn driver_spec(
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

fn board(
    raw: &RawConfig,
    src: &Source<'_>,
    plant: &dyn Model,
    period: f64,
) -> Result<Board, ConfigError> {
    use evompc_drivers::odrive::{self, ChannelMap, OdriveOptions};
    use std::time::Duration;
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
            let r = o.get_ref();
            let map = |c: &raw::RawChannel, key: &str| -> Result<ChannelMap, ConfigError> {
                if c.axis > 1 {
                    return Err(src.at(o, key, format!("axis must be 0 or 1, got {}", c.axis)));
                }
                let sign = c.sign.map(|v| v.0).unwrap_or(1.0);
                if sign != 1.0 && sign != -1.0 {
                    return Err(src.at(o, key, "sign must be 1 or -1"));
                }
                Ok(ChannelMap {
                    axis: c.axis,
                    sign,
                    offset: c.offset.map(|v| v.0).unwrap_or(0.0),
                    gear: c.gear.map(|v| v.0).unwrap_or(1.0),
                })
            };
            if r.coordinate.len() != plant.dof() {
                return Err(src.at(
                    o,
                    "driver.odrive.coordinate",
                    format!(
                        "needs one [[driver.odrive.coordinate]] per plant coordinate ({}: {})",
                        plant.dof(),
                        plant.state_names()[..plant.dof()].join(", ")
                    ),
                ));
            }
            let mut coordinates = Vec::new();
            for (i, c) in r.coordinate.iter().enumerate() {
                coordinates.push(map(c, &format!("driver.odrive.coordinate[{i}]"))?);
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
            let minimum = odrive::minimum_watchdog(timeout, period);
            // The default (twice the minimum) is always long enough; a given value may not be.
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
            Ok(Board::Odrive(OdriveOptions {
                port: r.port.clone(),
                baud: r.baud.unwrap_or(115_200),
                timeout: Duration::from_secs_f64(timeout),
                coordinates,
                motor: map(&r.motor, "driver.odrive.motor")?,
                watchdog_timeout,
                error_poll_period: r.error_poll_period.map(|v| v.0).unwrap_or(0.1),
                tolerated_timeouts: r.tolerated_timeouts.unwrap_or(1),
                max_angle: r.max_angle.map(|v| v.0).unwrap_or(100.0),
                arm_timeout: Duration::from_secs(2),
            }))
        }
    }
}

fn daemon_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    timing: &Timing,
    driver: &DriverSpec,
) -> Result<DaemonSpec, ConfigError> {
    let d = &raw.daemon;
    let (stall_after, stall_stop) = stall_bounds(d, src, timing, driver)?;
    let (optimizer_duty, optimizer_slice) = optimizer_slices(d, src, timing.servo_period)?;
    // 0 means "no real-time priority", which is also the default.
    let servo_priority = d.servo_priority.map(|v| v.0).filter(|&v| v > 0);
    // Measured under load (docs/daemon.md): at normal priority a starved optimizer had 32
    // of 659 plans on time, at SCHED_FIFO below the servo 741 of 750. So by default it
    // runs 10 below the servo; `optimizer_priority = 0` asks for normal scheduling.
    let optimizer_priority = match &d.optimizer_priority {
        Some(p) => Some(p.get_ref().0).filter(|&v| v > 0),
        None => servo_priority
            .map(|s| s.saturating_sub(10))
            .filter(|&v| v > 0),
    };
    if let (Some(o), Some(s), Some(span)) =
        (optimizer_priority, servo_priority, &d.optimizer_priority)
    {
        if o >= s {
            return Err(src.at(
                span,
                "daemon.optimizer_priority",
                format!("must be below servo_priority ({s}): the servo preempts the optimizer, never the reverse"),
            ));
        }
    }
    let mut optimizer_cpus: Vec<usize> = d.optimizer_cpu.into_iter().collect();
    if let Some(set) = &d.optimizer_cpus {
        if d.optimizer_cpu.is_some() {
            return Err(src.at(
                set,
                "daemon.optimizer_cpus",
                "give optimizer_cpu or optimizer_cpus, not both",
            ));
        }
        if set.get_ref().is_empty() {
            return Err(src.at(set, "daemon.optimizer_cpus", "needs at least one CPU"));
        }
        optimizer_cpus = set.get_ref().clone();
    }
    Ok(DaemonSpec {
        servo_priority,
        optimizer_priority,
        optimizer_policy: d.optimizer_policy,
        servo_cpu: d.servo_cpu,
        optimizer_cpus,
        lock_memory: d.lock_memory.unwrap_or(true),
        deadline_log: d.deadline_log.as_ref().map(PathBuf::from),
        summary_interval: d.summary_interval.map(|v| v.0).unwrap_or(10.0),
        max_generations: d.max_generations,
        optimizer_delay: d.optimizer_delay.map(|v| v.0).unwrap_or(0.0),
        optimizer_delay_after: d.optimizer_delay_after.map(|v| v.0).unwrap_or(0.0),
        fail_optimizer_after: d.fail_optimizer_after.map(|v| v.0),
        stall_after,
        stall_stop,
        optimizer_duty,
        optimizer_slice,
    })
}

/// `stall_after` and `stall_stop`: a stall must be told from an ordinary overrun (more
/// than two periods), and seen before the board's own watchdog trips, or the first thing
/// the rig knows of it is a motor cut by the board. By default it is ten servo periods or
/// half a sample period, whichever is longer: a shorter gap cannot skip a sample, so the
/// outer loop's timeline holds, and the servo accounts for it as for any overrun.
fn stall_bounds(
    d: &raw::RawDaemon,
    src: &Source<'_>,
    timing: &Timing,
    driver: &DriverSpec,
) -> Result<(f64, f64), ConfigError> {
    let servo_period = timing.servo_period;
    let watchdog = match &driver.board {
        Board::Odrive(o) => Some(o.watchdog_timeout),
        Board::Sim => None,
    };
    let default = (STALL_AFTER_PERIODS * servo_period).max(0.5 * timing.sample_period());
    let default = watchdog.map_or(default, |w| default.min(0.5 * w));
    let after = match &d.stall_after {
        Some(v) => {
            let a = v.get_ref().0;
            if a < 2.0 * servo_period {
                return Err(src.at(
                    v,
                    "daemon.stall_after",
                    format!("must be at least two servo periods ({} s), got {a} s: a shorter gap is an ordinary overrun", 2.0 * servo_period),
                ));
            }
            if let Some(w) = watchdog.filter(|&w| a >= w) {
                return Err(src.at(
                    v,
                    "daemon.stall_after",
                    format!("must be below the board's watchdog_timeout ({w} s), got {a} s: the board would cut the motor before the daemon saw the stall"),
                ));
            }
            a
        }
        None => default.max(2.0 * servo_period),
    };
    let stop = match &d.stall_stop {
        Some(v) if v.get_ref().0 <= after => {
            return Err(src.at(
                v,
                "daemon.stall_stop",
                format!(
                    "must be longer than stall_after ({after} s), got {} s",
                    v.get_ref().0
                ),
            ))
        }
        Some(v) => v.get_ref().0,
        None => STALL_STOP_DEFAULT.max(2.0 * after),
    };
    Ok((after, stop))
}

/// `optimizer_duty` and `optimizer_slice`: how a real-time optimizer shares its CPU.
fn optimizer_slices(
    d: &raw::RawDaemon,
    src: &Source<'_>,
    servo_period: f64,
) -> Result<(f64, f64), ConfigError> {
    let duty = match &d.optimizer_duty {
        Some(v) if v.get_ref().0 > MAX_OPTIMIZER_DUTY => {
            return Err(src.at(
                v,
                "daemon.optimizer_duty",
                format!(
                    "must be in (0, {MAX_OPTIMIZER_DUTY}], got {}: {}",
                    v.get_ref().0,
                    RT_BUDGET_WHY
                ),
            ))
        }
        Some(v) => v.get_ref().0,
        None => OPTIMIZER_DUTY_DEFAULT,
    };
    let slice = match &d.optimizer_slice {
        Some(v) if !(servo_period..=MAX_OPTIMIZER_SLICE).contains(&v.get_ref().0) => {
            return Err(src.at(
                v,
                "daemon.optimizer_slice",
                format!(
                    "must be between the servo period ({servo_period} s) and {MAX_OPTIMIZER_SLICE} s, got {} s: \
                     normal-priority work on the optimizer's CPU (the board's tty and USB) waits up to one slice",
                    v.get_ref().0
                ),
            ))
        }
        Some(v) => v.get_ref().0,
        None => OPTIMIZER_SLICE_DEFAULT.max(servo_period),
    };
    Ok((duty, slice))
}

/// Largest share of its CPU a real-time optimizer thread may take: with the servo's
/// share, inside the kernel's RT budget.
pub const MAX_OPTIMIZER_DUTY: f64 = RT_RUNTIME_SHARE - SERVO_RT_SHARE;
/// Longest optimizer slice (s).
pub const MAX_OPTIMIZER_SLICE: f64 = 0.01;
const RT_BUDGET_WHY: &str = "Linux gives real-time threads at most sched_rt_runtime_us (95 %) of a CPU per second and then freezes all of them, the servo too; the optimizer must leave the servo and the kernel room on its CPU";

/// A real-time optimizer runs until each deadline, and Linux lets real-time threads have
/// at most `sched_rt_runtime_us` (95 % by default) of a CPU per second before it freezes
/// every real-time thread on that CPU — the servo's too, if it shares it — for the rest of
/// the second. So at a real-time priority the search must leave a tenth of every T_c idle.
fn check_rt_optimizer(
    src: &Source<'_>,
    daemon: &DaemonSpec,
    controller: &ControllerSpec,
    timing: &Timing,
) -> Result<(), ConfigError> {
    let (Some(prio), ControllerSpec::Mpc(m)) = (daemon.optimizer_priority, controller) else {
        return Ok(());
    };
    let tc = timing.sample_period() * f64::from(m.interval);
    if m.deadline_margin >= 0.1 * tc - 1e-12 {
        return Ok(());
    }
    let msg = format!(
        "with the optimizer at real-time priority {prio}, must be at least 10 % of T_c = {tc} s \
         ({} s), got {} s: a search that fills its CPU trips the kernel's RT throttling, which \
         freezes the servo too; raise it, or set [daemon] optimizer_priority = 0",
        0.1 * tc,
        m.deadline_margin
    );
    Err(src.key("mpc.deadline_margin", msg))
}

/// The real-time budget of a CPU: Linux's default `sched_rt_runtime_us` /
/// `sched_rt_period_us`. Past it every real-time thread on the CPU is frozen for the rest
/// of the second, the servo with them.
pub const RT_RUNTIME_SHARE: f64 = 0.95;
/// What the servo's ticks may take of a CPU beside an optimizer (measured p99 tick is
/// about 2 % of a 1 ms period; this leaves room for a slow driver).
pub const SERVO_RT_SHARE: f64 = 0.1;

/// A real-time optimizer computes at most `optimizer_duty` of each slice per thread; with
/// islands, as many threads share the optimizer's CPUs. Their share plus the servo's must
/// stay inside the kernel's RT budget on every CPU, or RT throttling freezes the servo.
fn check_rt_budget(
    src: &Source<'_>,
    daemon: &DaemonSpec,
    controller: &ControllerSpec,
) -> Result<(), ConfigError> {
    let (Some(_), ControllerSpec::Mpc(m)) = (daemon.optimizer_priority, controller) else {
        return Ok(());
    };
    let threads = m.threads.max(1);
    let per_cpu = match daemon.optimizer_cpus.len() {
        0 => 1,
        cpus => threads.div_ceil(cpus),
    };
    let load = per_cpu as f64 * daemon.optimizer_duty + SERVO_RT_SHARE;
    if load <= RT_RUNTIME_SHARE + 1e-12 {
        return Ok(());
    }
    let msg = format!(
        "{per_cpu} real-time optimizer thread(s) per CPU at duty {} plus the servo's {SERVO_RT_SHARE} \
         take {load:.2} of a CPU, over the kernel's RT budget of {RT_RUNTIME_SHARE}: RT throttling would \
         freeze the servo; lower optimizer_duty, give more optimizer_cpus or fewer [mpc] threads",
        daemon.optimizer_duty
    );
    Err(src.key("daemon.optimizer_duty", msg))
}

/// `[daemon] max_bad_intervals` and `fallback`: the MPC's plan-health policy.
fn plan_health(
    raw: &RawConfig,
    src: &Source<'_>,
    servo: &ServoSpec,
) -> Result<crate::mpc::PlanHealthSpec, ConfigError> {
    let d = &raw.daemon;
    let fallback = d
        .fallback
        .as_ref()
        .map(|f| *f.get_ref())
        .unwrap_or_default();
    if let (Some(f), LawSpec::Direct) = (&d.fallback, &servo.law) {
        if *f.get_ref() == SafeLaw::Pd {
            return Err(src.at(f, "daemon.fallback", "\"pd\" needs servo.law = \"pd\""));
        }
    }
    Ok(crate::mpc::PlanHealthSpec {
        max_bad_intervals: d.max_bad_intervals.filter(|&n| n > 0),
        fallback,
    })
}

fn parse_raw(src: &Source<'_>) -> Result<RawConfig, ConfigError> {
    let de = toml::Deserializer::parse(src.text).map_err(|e| src.syntax(e.span(), e.message()))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        // `Spanned` wraps values in a private field that would otherwise show in the path.
        let path = e
            .path()
            .to_string()
            .replace(".$__serde_spanned_private_value", "")
            .replace("$__serde_spanned_private_value", "");
        let inner = e.into_inner();
        let message = inner.message().to_string();
        // serde reports a missing key against its parent table: name the key itself.
        let key = match message.strip_prefix("missing field `") {
            Some(rest) => {
                let field = rest.split('`').next().unwrap_or(rest);
                if path == "." || path.is_empty() {
                    field.to_string()
                } else {
                    format!("{path}.{field}")
                }
            }
            None => path,
        };
        // A value that fails its own check (a range-checked newtype inside a table) comes
        // back with the table's span from toml: point at the key itself when the file has it.
        let span = if src.has(&key) {
            src.span_of(&key)
        } else {
            inner.span()
        };
        src.error(span, &key, message)
    })
}

fn plant_spec(
    raw: &RawPlant,
    src: &Source<'_>,
    table: &str,
    registry: &Registry,
) -> Result<PlantSpec, ConfigError> {
    let kind = raw.kind.get_ref().as_str();
    let Some(ctor) = registry.get(kind) else {
        let hint = if kind == "custom" {
            "; a plant of your own is registered by name with evompc::App (docs/custom-plant.md)"
        } else {
            ""
        };
        return Err(src.at(
            &raw.kind,
            &format!("{table}.kind"),
            format!(
                "unknown plant kind \"{}\"; this program has {}{hint}",
                ConfigError::quote(kind),
                registry.names().join(", ")
            ),
        ));
    };
    // `[plant.beam]` / `[plant.arm]` are the built-in plants' older names for the table.
    let mut given = vec![("params", raw.params.as_ref())];
    for (legacy, owners) in [
        ("beam", &["beam", "beam-reduced"][..]),
        ("arm", &["arm"][..]),
    ] {
        let t = if legacy == "beam" {
            &raw.beam
        } else {
            &raw.arm
        };
        if t.is_some() && !owners.contains(&kind) {
            return Err(src.key(
                &format!("{table}.{legacy}"),
                format!(
                    "given, but {table}.kind is \"{}\"; parameters go in [{table}.params]",
                    ConfigError::quote(kind)
                ),
            ));
        }
        given.push((legacy, t.as_ref()));
    }
    let present: Vec<_> = given.iter().filter(|(_, t)| t.is_some()).collect();
    if present.len() > 1 {
        return Err(src.key(
            &format!("{table}.{}", present[1].0),
            format!("give the parameters once, in [{table}.params]"),
        ));
    }
    let (name, params) = present
        .first()
        .map(|(n, t)| (*n, *t))
        .unwrap_or(("params", None));
    let params = Params::new(src, format!("{table}.{name}"), kind, params);
    let built = ctor(&params)?;
    let parameters = params.finish()?;
    check_model(built.as_ref(), src, &format!("{table}.kind"))?;
    let mut spec = PlantSpec {
        kind: kind.to_string(),
        model: BuiltModel(built),
        parameters,
        substep: raw.substep.map(|s| s.0).unwrap_or(1e-3),
        initial: Vec::new(),
    };
    let model = spec.build();
    let names = model.state_names();
    let mut initial = vec![0.0; names.len()];
    if let Some(init) = &raw.initial {
        for (name, value) in init.get_ref() {
            match names.iter().position(|n| n == name) {
                Some(i) => initial[i] = value.0,
                None => {
                    return Err(src.at(
                        init,
                        &format!("{table}.initial.{name}"),
                        format!("unknown state; {} has {}", model.name(), names.join(", ")),
                    ))
                }
            }
        }
    }
    spec.initial = initial;
    Ok(spec)
}

/// What the rest of the program relies on a model to declare consistently: a user's
/// constructor can get it wrong, and then the file that names it is what is refused.
fn check_model(m: &dyn Model, src: &Source<'_>, key: &str) -> Result<(), ConfigError> {
    let (n, inputs, dof) = (m.state_dim(), m.input_dim(), m.dof());
    let problem = if n == 0 || inputs == 0 {
        Some(format!(
            "has {n} states and {inputs} inputs; it needs at least one of each"
        ))
    } else if 2 * dof > n {
        Some(format!(
            "has dof = {dof} but only {n} states; the state is [q, q̇, …]"
        ))
    } else if !m.state_units().is_empty() && m.state_units().len() != n {
        Some(format!(
            "names {n} states but gives {} state units",
            m.state_units().len()
        ))
    } else if !m.input_units().is_empty() && m.input_units().len() != inputs {
        Some(format!(
            "names {inputs} inputs but gives {} input units",
            m.input_units().len()
        ))
    } else if n > 2 * evompc_drivers::MAX_AXES || inputs > evompc_drivers::MAX_AXES {
        Some(format!(
            "has {n} states and {inputs} inputs; at most {} and {} are supported",
            2 * evompc_drivers::MAX_AXES,
            evompc_drivers::MAX_AXES
        ))
    } else {
        None
    };
    match problem {
        Some(p) => Err(src.key(key, format!("the model {} {p}", m.name()))),
        None => Ok(()),
    }
}

fn servo_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
    servo_period: f64,
) -> Result<ServoSpec, ConfigError> {
    let (velocity, filter) = velocity_spec(raw, src, servo_period)?;
    let law = law_spec(raw, src, model, velocity)?;
    let (torque_limit, rate_limit) = limits_spec(raw, src, model)?;
    Ok(ServoSpec {
        law,
        filter,
        velocity,
        torque_limit,
        rate_limit,
    })
}

/// `[servo.velocity]`: the default rate source and the filter at T_servo.
fn velocity_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    servo_period: f64,
) -> Result<(VelocitySource, FilterSpec), ConfigError> {
    let (velocity, filter) = match &raw.servo.velocity {
        None => (
            VelocitySource::Filter,
            FilterSpec::from_tau(0.1, servo_period),
        ),
        Some(v) => {
            let source = v.source.unwrap_or(VelocitySource::Filter);
            let filter = match (&v.a, &v.b, v.tau) {
                (Some(a), Some(b), None) => FilterSpec {
                    a: a.get_ref().0,
                    b: b.get_ref().0,
                    tau: None,
                },
                (None, None, tau) => {
                    FilterSpec::from_tau(tau.map(|t| t.0).unwrap_or(0.1), servo_period)
                }
                (Some(a), _, _) => {
                    return Err(src.at(a, "servo.velocity.a", "give either tau, or both a and b"))
                }
                (None, Some(b), _) => {
                    return Err(src.at(b, "servo.velocity.b", "give either tau, or both a and b"))
                }
            };
            (source, filter)
        }
    };
    Ok((velocity, filter))
}

/// `servo.law` and its `[[servo.pd]]` loops, channels resolved against the model.
fn law_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
    velocity: VelocitySource,
) -> Result<LawSpec, ConfigError> {
    let inputs = model.input_dim();
    let dof = model.dof();
    let names = model.state_names();
    let law = match raw.servo.law {
        LawKind::None => LawSpec::Direct,
        LawKind::Pd => {
            if raw.servo.pd.len() != inputs {
                let msg = format!(
                    "servo.law = \"pd\" needs one [[servo.pd]] per actuator ({inputs} for {}), got {}",
                    model.name(),
                    raw.servo.pd.len()
                );
                return Err(match raw.servo.pd.first() {
                    Some(first) => src.at(first, "servo.pd", msg),
                    None => src.error(None, "servo.pd", msg),
                });
            }
            let mut loops = Vec::with_capacity(inputs);
            for (i, pd) in raw.servo.pd.iter().enumerate() {
                let p = pd.get_ref();
                let channel = names[..dof]
                    .iter()
                    .position(|n| *n == p.channel)
                    .ok_or_else(|| {
                        src.at(
                            pd,
                            &format!("servo.pd[{i}].channel"),
                            format!(
                                "\"{}\" is not a coordinate of {}; use one of {}",
                                p.channel,
                                model.name(),
                                names[..dof].join(", ")
                            ),
                        )
                    })?;
                loops.push(PdSpec {
                    channel,
                    kp: p.kp.0,
                    kd: p.kd.0,
                    velocity: p.velocity.unwrap_or(velocity),
                });
            }
            LawSpec::Pd(loops)
        }
    };
    Ok(law)
}

/// `[servo.limits]`: amplitude and rate bounds, one per actuator, as arrays in actuator
/// order or as one table per input named like the plant names it.
#[allow(clippy::type_complexity)]
fn limits_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
) -> Result<(Vec<Option<f64>>, Vec<Option<f64>>), ConfigError> {
    let names = model.input_names();
    let n = names.len();
    let described: Vec<String> = (0..n)
        .map(|i| match model.input_units().get(i) {
            Some(u) if !u.is_empty() => format!("{} in {u}", names[i]),
            _ => names[i].to_string(),
        })
        .collect();
    let per_input = |v: &Option<Spanned<Vec<raw::Positive>>>,
                     key: &str|
     -> Result<Vec<Option<f64>>, ConfigError> {
        match v {
            None => Ok(vec![None; n]),
            Some(s) if s.get_ref().len() == n => {
                Ok(s.get_ref().iter().map(|p| Some(p.0)).collect())
            }
            Some(s) => Err(src.at(
                s,
                key,
                format!(
                    "needs {n} entries (one per actuator: {}), got {}",
                    described.join(", "),
                    s.get_ref().len()
                ),
            )),
        }
    };
    let Some(l) = &raw.servo.limits else {
        return Ok((vec![None; n], vec![None; n]));
    };
    let mut amplitude = per_input(&l.torque, "servo.limits.torque")?;
    let mut rate = per_input(&l.rate, "servo.limits.rate")?;
    for (name, value) in &l.by_input {
        let key = format!("servo.limits.{name}");
        let Some(i) = names.iter().position(|n| n == name) else {
            return Err(src.key(
                &key,
                format!(
                    "unknown key: [servo.limits] takes torque, rate, or a table per input of {} ({})",
                    model.name(),
                    names.join(", ")
                ),
            ));
        };
        if l.torque.is_some() || l.rate.is_some() {
            return Err(src.key(
                &key,
                "give the limits either as arrays (torque, rate) or per input, not both",
            ));
        }
        let Some(table) = value.as_table() else {
            return Err(src.key(
                &key,
                format!("must be a table like {name} = {{ amplitude = …, rate = … }}"),
            ));
        };
        let p = Params::new(src, key.clone(), name, Some(table));
        for (slot, field) in [(&mut amplitude[i], "amplitude"), (&mut rate[i], "rate")] {
            *slot = p.optional(field)?;
            if let Some(v) = *slot {
                if !(v > 0.0 && v <= MAX_MAGNITUDE) {
                    return Err(p.error(
                        field,
                        format!("must be > 0 and at most {MAX_MAGNITUDE:e}, got {v}"),
                    ));
                }
            }
        }
        p.finish()?;
    }
    Ok((amplitude, rate))
}

fn task_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
) -> Result<TaskSpec, ConfigError> {
    let names = model.state_names();
    // A built-in plant's task is the chapter's (θ for the beams, the rectangle for the
    // arm). A custom plant declares none: with more than one coordinate, which one is
    // regulated changes what every figure means, so it must be named.
    let candidates = &names[..model.dof().min(names.len())];
    let unnamed = |key: &str| {
        src.key(
            key,
            format!(
                "name the coordinate to regulate: `channel = \"…\"` in [task], one of {} \
                 (a custom plant with {} coordinates has no default)",
                candidates.join(", "),
                candidates.len()
            ),
        )
    };
    let builtin = model.builtin();
    let custom = builtin.is_none();
    let Some(task) = &raw.task else {
        if custom && candidates.len() > 1 {
            return Err(unnamed("task"));
        }
        return Ok(match builtin {
            Some(evompc_model::Builtin::Arm(_)) => TaskSpec::Rectangle,
            _ => TaskSpec::Regulate {
                channel: 0,
                target: 0.0,
                wrap: model.is_periodic(0),
            },
        });
    };
    match task.kind {
        TaskKind::Regulate => {
            let channel = match &task.channel {
                None if custom && candidates.len() > 1 => return Err(unnamed("task.channel")),
                None => 0,
                Some(c) => names.iter().position(|n| n == c.get_ref()).ok_or_else(|| {
                    src.at(
                        c,
                        "task.channel",
                        format!("unknown state; use one of {}", names.join(", ")),
                    )
                })?,
            };
            Ok(TaskSpec::Regulate {
                wrap: model.is_periodic(channel),
                channel,
                target: task.target.map(|t| t.0).unwrap_or(0.0),
            })
        }
        TaskKind::Rectangle => Ok(TaskSpec::Rectangle),
    }
}
