//! The composition root: the one place that turns a validated [`Config`] into the parts
//! of a running loop — driver, servo, outer controller, recorder, and for a threaded MPC
//! the optimizer thread's side — for `evompc sim` and `evompc run` alike.
//!
//! Invariant: nothing else builds these parts from a configuration, so the simulator and
//! the daemon cannot drift apart; everything a run allocates is allocated here.

use std::path::PathBuf;

use evompc_drivers::{Driver, DriverError};
use evompc_model::Model;

use crate::clock::Clock;
use crate::config::{Config, ControllerSpec};
use crate::control::ControlLoop;
use crate::events::EventSink;
use crate::mpc::planner::Planner;
use crate::mpc::problem::ProblemError;
use crate::mpc::receding::{InlineLink, MpcOuter, PlanLink};
use crate::mpc::threaded::{self, OptimizerSettings, OptimizerSide};
use crate::outer::{ConstantReference, Excitation, Free, Outer};
use crate::servo::Servo;
use crate::task::TaskSpec;
use crate::telemetry::{Recorder, Schema, TooManyColumns};

/// Why a loop could not be assembled.
#[derive(Debug, thiserror::Error)]
pub enum AssembleError {
    /// The MPC could not be set up.
    #[error(transparent)]
    Mpc(#[from] ProblemError),
    /// Telemetry schema.
    #[error(transparent)]
    Schema(#[from] TooManyColumns),
    /// The configuration does not fit the plant it runs on.
    #[error("{0}")]
    Invalid(String),
}

/// Options of one run, for `sim` and `run` alike.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// How long: simulated seconds for the simulator (default: the config's
    /// `[run] duration`, else 10 s), wall-clock seconds for the daemon (default: until a
    /// signal).
    pub duration: Option<f64>,
    /// Telemetry CSV (default: the config's `[logging] telemetry`).
    pub telemetry: Option<PathBuf>,
    /// The daemon's statistics JSON, written at exit.
    pub stats_json: Option<PathBuf>,
    /// Simulator: keep every telemetry row in memory (tests and experiments).
    pub keep_rows: bool,
    /// Overwrite existing telemetry and statistics files (otherwise an existing file is
    /// an error, found before anything runs).
    pub force: bool,
    /// Simulator: plan on an optimizer thread through the daemon's hand-over, the virtual
    /// clock waiting for each plan (K generations), instead of inline.
    pub threaded: bool,
}

/// Where the MPC plans.
#[derive(Debug, Clone, Copy)]
pub enum Planning {
    /// On the loop's own thread, K generations per interval (the virtual clock).
    Inline,
    /// On an optimizer thread: the returned [`OptimizerSide`] is to be run there.
    Threaded {
        /// The search's settings.
        settings: OptimizerSettings,
        /// Wait for each plan before the loop moves on (a virtual clock only).
        lockstep: bool,
    },
}

/// A loop ready to arm.
pub struct Assembly<E: EventSink> {
    /// The loop.
    pub control: ControlLoop<E>,
    /// The optimizer thread's work, for a threaded MPC.
    pub optimizer: Option<OptimizerSide>,
    /// Telemetry columns.
    pub schema: Schema,
    /// H (samples per interval), 1 without MPC.
    pub interval: u64,
}

/// What can stand in for parts of the configuration (a user's own plant or controller).
#[derive(Default)]
pub struct Overrides {
    /// The simulated plant's model and initial state, instead of `[plant]`.
    pub plant: Option<(Box<dyn Model>, Vec<f64>)>,
    /// The outer controller, instead of `[controller]`.
    pub outer: Option<Box<dyn Outer>>,
    /// The MPC's optimizer, instead of `[mpc] optimizer` (a peer method).
    pub optimizer: Option<crate::mpc::planner::OptimizerFactory>,
}

/// The simulated driver of `cfg`, with the plant override if any.
pub fn sim_driver(
    cfg: &Config,
    plant: Option<&(Box<dyn Model>, Vec<f64>)>,
) -> Result<Box<dyn Driver>, DriverError> {
    let mut spec = cfg.driver.sim.clone();
    if let Some((model, initial)) = plant {
        spec.plant = model.clone();
        spec.options.initial = initial.clone();
    }
    Ok(Box::new(spec.open()?))
}

/// Builds the loop of `cfg` around `driver`.
pub fn assemble<E: EventSink>(
    cfg: &Config,
    driver: Box<dyn Driver>,
    overrides: Overrides,
    events: E,
    clock: Clock,
    planning: Planning,
) -> Result<Assembly<E>, AssembleError> {
    let plant = match &overrides.plant {
        Some((m, _)) => m.clone(),
        None => cfg.plant.build(),
    };
    if let TaskSpec::Regulate { channel, .. } = cfg.task {
        if channel >= plant.state_dim() {
            return Err(AssembleError::Invalid(format!(
                "task channel {channel} is outside the plant state"
            )));
        }
    }
    let ts = cfg.timing.sample_period();
    let mut optimizer = None;
    let mut interval = 1;
    let outer: Box<dyn Outer> = match (overrides.outer, &cfg.controller) {
        (Some(o), _) => o,
        (None, ControllerSpec::Free) => Box::new(Free),
        (None, ControllerSpec::Pd { reference }) => Box::new(ConstantReference::new(reference)),
        (None, ControllerSpec::Excitation(spec)) => Box::new(Excitation::new(spec)),
        (None, ControllerSpec::Mpc(spec)) => {
            interval = u64::from(spec.interval);
            let planner = match overrides.optimizer {
                Some(make) => Planner::with_optimizer(spec, ts, make)?,
                None => Planner::new(spec, ts, cfg.seed)?,
            };
            let plan_len = planner.plan_len();
            let link: Box<dyn PlanLink> = match planning {
                Planning::Inline => Box::new(InlineLink::new(planner, spec.generations)),
                Planning::Threaded { settings, lockstep } => {
                    let (link, side) = threaded::link(planner, settings, lockstep);
                    optimizer = Some(side);
                    Box::new(link)
                }
            };
            let outer = MpcOuter::new(spec, ts, plan_len, link);
            match cfg.console {
                Some(_) => Box::new(outer.with_revision_column()),
                None => Box::new(outer),
            }
        }
    };
    let recorder = Recorder::new(plant.as_ref(), &cfg.task, &cfg.servo, outer.as_ref())?;
    // Only the wall clock is ever late.
    let recorder = match clock {
        Clock::Monotonic => recorder.with_late_column()?,
        Clock::Virtual => recorder,
    };
    let schema = recorder.schema().clone();
    let servo = Servo::new(
        &cfg.servo,
        cfg.timing.servo_period,
        driver.inputs(),
        outer.reference_mode(),
    );
    let control = ControlLoop::new(
        driver,
        servo,
        outer,
        recorder,
        events,
        clock,
        cfg.timing.servo_period,
        cfg.timing.servo_per_sample,
    );
    Ok(Assembly {
        control,
        optimizer,
        schema,
        interval,
    })
}
