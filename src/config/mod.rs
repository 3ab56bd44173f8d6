//! Configuration: a TOML file parsed into `raw::RawConfig` (what the file says) and
//! validated into [`Config`] (what the program runs), in the manner of ripgrep's
//! lowargs → hiargs.
//!
//! Invariant: a [`Config`] is internally consistent (periods divide, dimensions match the
//! model, names resolve), so nothing downstream re-checks it; every rejection names the
//! file, the line and the key.

mod bounds;
pub mod console;
mod daemon;
mod driver;
mod estimator;
mod mpc;
mod params;
mod plant;
pub mod plants;
pub mod ranges;
pub(crate) mod raw;
mod read;
mod servo;
mod source;
mod task;

pub use bounds::{MAX_MAGNITUDE, MAX_RUN_DURATION, MAX_SIM_DURATION};
use daemon::{check_rt_budget, check_rt_optimizer, daemon_spec, plan_health};
pub use daemon::{
    DaemonSpec, MAX_OPTIMIZER_DUTY, MAX_OPTIMIZER_SLICE, OPTIMIZER_DUTY_DEFAULT,
    OPTIMIZER_SLICE_DEFAULT, RT_RUNTIME_SHARE, SERVO_RT_SHARE, STALL_AFTER_PERIODS,
    STALL_STOP_DEFAULT,
};
use driver::driver_spec;
pub use estimator::{
    GATE_DEFAULT, GATE_TICKS_DEFAULT, HOLDOFF_DEFAULT, MAX_VARIANCE_DEFAULT,
    MEASUREMENT_NOISE_DEFAULT, PROCESS_NOISE_DEFAULT,
};
pub use params::Params;
use plant::plant_spec;
pub(crate) use plant::LEGACY_PARAM_TABLES;
use read::{parse_raw, read_bounded};
use servo::servo_spec;
pub use source::ConfigError;
pub(crate) use source::Source;
use task::task_spec;

use std::path::{Path, PathBuf};

use evompc_model::{Layout, Model};
use toml::Spanned;

pub use crate::rt::RtPolicy;
use raw::{ControllerKind, DriverKind, LawKind, RawConfig, RawPlant, TaskKind};

use plants::Registry;

use crate::mpc::{MpcSpec, SafeLaw};
use crate::servo::{FilterSpec, LawSpec, PdSpec, ServoSpec, VelocitySource};
use crate::task::TaskSpec;
use evompc_drivers::{Board, DriverSpec, SimSpec};

pub use evompc_model::BuiltModel;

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
        /// The constant reference of each PD loop.
        reference: Vec<f64>,
    },
    /// The evolutionary MPC.
    Mpc(Box<MpcSpec>),
    /// A random binary signal on the inputs (runs to identify a model from).
    Excitation(crate::outer::ExcitationSpec),
}

/// A validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Where it was read from.
    pub(crate) path: PathBuf,
    /// The text it was read from, to derive it again at another servo period.
    pub(crate) text: std::sync::Arc<str>,
    /// The simulated plant.
    pub(crate) plant: PlantSpec,
    /// The prediction model (MPC).
    pub(crate) model: Option<PlantSpec>,
    /// The servo and sample periods.
    pub(crate) timing: Timing,
    /// Inner loop.
    pub(crate) servo: ServoSpec,
    /// Outer controller.
    pub(crate) controller: ControllerSpec,
    /// Control task.
    pub(crate) task: TaskSpec,
    /// The simulated rig or a board, and its reconnect policy.
    pub(crate) driver: DriverSpec,
    /// Telemetry CSV path from the file.
    pub(crate) telemetry: Option<PathBuf>,
    /// Default run length (s).
    pub(crate) duration: Option<f64>,
    /// The seed of every random choice (run i of an experiment adds i).
    pub(crate) seed: u64,
    /// The real-time daemon.
    pub(crate) daemon: DaemonSpec,
    /// `[daemon] duration`: stop the daemon after this long (s).
    pub(crate) daemon_duration: Option<f64>,
    /// The plants it was validated against, to validate it again (at another period).
    pub(crate) registry: Registry,
    /// The operator's console, if `[console]` is given.
    pub(crate) console: Option<console::ConsoleSpec>,
    /// What validation found questionable, `file:line:col: key …: why` each.
    pub(crate) warnings: Vec<String>,
}

impl Config {
    /// Where it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What validation found questionable but valid (`file:line:col: key …: why`):
    /// `check-config` prints them, `sim` and `run` log them at start.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// The text it was read from.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// The simulated plant (the simulated driver integrates it).
    pub fn plant(&self) -> &PlantSpec {
        &self.plant
    }

    /// The prediction model of an MPC, where `[model]` gives one.
    pub fn model(&self) -> Option<&PlantSpec> {
        self.model.as_ref()
    }

    /// The servo and sample periods.
    pub fn timing(&self) -> &Timing {
        &self.timing
    }

    /// The inner loop.
    pub fn servo(&self) -> &ServoSpec {
        &self.servo
    }

    /// The outer controller.
    pub fn controller(&self) -> &ControllerSpec {
        &self.controller
    }

    /// What the loop regulates or tracks.
    pub fn task(&self) -> &TaskSpec {
        &self.task
    }

    /// The driver: the simulated rig or a board.
    pub fn driver(&self) -> &DriverSpec {
        &self.driver
    }

    /// The telemetry CSV the file names, if any.
    pub fn telemetry(&self) -> Option<&std::path::Path> {
        self.telemetry.as_deref()
    }

    /// The run length the file gives (s), if any.
    pub fn duration(&self) -> Option<f64> {
        self.duration
    }

    /// The seed of every random choice.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The real-time daemon's settings.
    pub fn daemon(&self) -> &DaemonSpec {
        &self.daemon
    }

    /// `[daemon] duration`: how long the daemon runs (s), if given.
    pub fn daemon_duration(&self) -> Option<f64> {
        self.daemon_duration
    }

    /// The plants it was validated against.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// The operator's console, if `[console]` is given.
    pub fn console(&self) -> Option<&console::ConsoleSpec> {
        self.console.as_ref()
    }

    /// The same configuration made safe to run many of in one process, one after another:
    /// the simulated driver without reconnects, no telemetry or deadline-miss log, no
    /// real-time optimizer. For tests that run generated configurations.
    #[doc(hidden)]
    pub fn detached(mut self) -> Config {
        self.driver.board = evompc_drivers::Board::Sim;
        self.driver.reconnect_attempts = 0;
        self.telemetry = None;
        self.daemon.deadline_log = None;
        self.daemon.optimizer_priority = None;
        self
    }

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
        let src = Source::new(&name, text).with_optimizers(registry.optimizers());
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
        let mut servo = servo_spec(&raw, src, plant_model.as_ref(), timing.servo_period)?;
        servo.estimator = estimator::estimator_spec(
            &raw,
            src,
            &plant,
            model.as_ref(),
            &servo,
            timing.servo_period,
        )?;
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
            warnings: Vec::new(),
        };
        bounds::check(&cfg, src)?;
        check_rt_optimizer(src, &cfg.daemon, &cfg.controller, &cfg.timing)?;
        check_rt_budget(src, &cfg.daemon, &cfg.controller)?;
        let mut cfg = cfg;
        cfg.console = raw
            .console
            .as_ref()
            .map(|c| console::spec(c, src))
            .transpose()?;
        cfg.warnings = src.warnings();
        Ok(cfg)
    }
}

/// Largest configuration file read (bytes).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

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
        ControllerKind::Excitation => excitation_spec(raw, src, plant, servo, timing)?,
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
            spec.on_exhausted = raw.daemon.on_plan_exhausted.into();
            spec.health = health;
            ControllerSpec::Mpc(Box::new(spec))
        }
    })
}

/// `kind = "excitation"`: amplitudes per input, the level, the hold in samples.
fn excitation_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    plant: &PlantSpec,
    servo: &ServoSpec,
    timing: &Timing,
) -> Result<ControllerSpec, ConfigError> {
    let c = &raw.controller;
    let inputs = plant.build().input_dim();
    let Some(amplitude) = &c.amplitude else {
        return Err(src.at(
            &c.kind,
            "controller.amplitude",
            format!("\"excitation\" needs amplitude = [...], one per input ({inputs})"),
        ));
    };
    if amplitude.get_ref().len() != inputs {
        return Err(src.at(
            amplitude,
            "controller.amplitude",
            format!(
                "needs {inputs} entries, one per input, got {}",
                amplitude.get_ref().len()
            ),
        ));
    }
    let offset = match (&c.reference, &servo.law) {
        (None, _) => vec![0.0; inputs],
        (Some(r), _) if r.get_ref().len() == inputs => r.get_ref().iter().map(|v| v.0).collect(),
        (Some(r), _) => {
            return Err(src.at(
                r,
                "controller.reference",
                format!(
                    "needs {inputs} entries, one per input, got {}",
                    r.get_ref().len()
                ),
            ))
        }
    };
    let ts = timing.sample_period();
    let hold = match &c.hold {
        None => 5,
        Some(h) => {
            let n = h.get_ref().0 / ts;
            if (n - n.round()).abs() > 1e-6 || n.round() < 1.0 {
                return Err(src.at(
                    h,
                    "controller.hold",
                    format!("must be a multiple of T_s = {ts} s, got {}", h.get_ref().0),
                ));
            }
            n.round() as u64
        }
    };
    Ok(ControllerSpec::Excitation(crate::outer::ExcitationSpec {
        offset,
        amplitude: amplitude.get_ref().iter().map(|a| a.0).collect(),
        hold,
        seed: raw.run.seed.unwrap_or(1),
    }))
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
