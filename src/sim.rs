//! `evompc sim`: the control loop ([`crate::control`]) on the virtual clock, as fast as
//! the CPU allows, with telemetry and a [`Summary`].
//!
//! Invariant: time is an integer tick count times T_servo (no accumulated float drift) and
//! nothing reads the wall clock, so a run is a pure function of the configuration and the
//! seed: every run of an experiment is repeatable bit for bit, and with
//! [`RunOptions::threaded`] the daemon's optimizer thread and hand-over, run in lock-step,
//! give the same telemetry to the byte.

use evompc_drivers::DriverError;
use evompc_model::Model;

use crate::app::RunOptions;
use crate::app::{self, AssembleError, Overrides, Planning};
use crate::clock::Clock;
use crate::config::Config;
use crate::control::{Control, ControlLoop};
use crate::events::{Event, EventSink, StopReason};
use crate::mpc::threaded::OptimizerSettings;
use crate::outer::{Notice, Outer};
use crate::telemetry::{CsvSink, Row, Schema, Summary, TelemetryError};

/// Why a simulation stopped early.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The driver failed.
    #[error("driver {name} at t = {t:.4} s: {source}")]
    Driver {
        /// The driver.
        name: String,
        /// Virtual time of the failure.
        t: f64,
        /// What went wrong.
        #[source]
        source: DriverError,
    },
    /// The telemetry could not be written.
    #[error(transparent)]
    Telemetry(#[from] TelemetryError),
    /// Options out of range.
    #[error("{0}")]
    Invalid(String),
    /// The loop could not be built.
    #[error(transparent)]
    Assemble(#[from] AssembleError),
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The task error and input statistics of the run.
    pub summary: Summary,
    /// Column names.
    pub schema: Schema,
    /// The rows, if `keep_rows` was set.
    pub rows: Vec<Row>,
    /// Why the loop ended before the duration, if it did (a non-finite command, a
    /// plan-health stop).
    pub stopped: Option<StopReason>,
    /// What the optimizer spent (all zero without MPC).
    pub plans: PlanTally,
    /// Divergences of the state estimator (`[estimator] kind = "ekf"`), each a hold-off
    /// on the filters.
    pub estimator_fallbacks: u64,
}

/// The optimizer's work over a run: the unit the chapter's Tables 6 and 13 compare.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanTally {
    /// Plans received (one per computation interval T_c).
    pub intervals: u64,
    /// Generations (EA) or gradient steps, summed over the intervals.
    pub generations: u64,
    /// Rollouts (cost evaluations), summed over the intervals.
    pub rollouts: u64,
}

impl PlanTally {
    /// Mean rollouts per computation interval.
    pub fn rollouts_per_interval(&self) -> f64 {
        self.rollouts as f64 / self.intervals.max(1) as f64
    }
    /// Mean generations per computation interval.
    pub fn generations_per_interval(&self) -> f64 {
        self.generations as f64 / self.intervals.max(1) as f64
    }
}

/// The simulator's event sink: rows to the CSV and, if asked, to memory; timings ignored.
struct InlineSink {
    csv: Option<CsvSink>,
    rows: Option<Vec<Row>>,
    error: Option<TelemetryError>,
    plans: PlanTally,
    estimator_fallbacks: u64,
}

impl EventSink for InlineSink {
    fn push(&mut self, e: Event) {
        if let Event::Estimator { fallbacks, .. } = e {
            self.estimator_fallbacks = fallbacks;
        }
        if let Event::Notice(Notice::Plan {
            generations,
            rollouts,
            ..
        }) = e
        {
            self.plans.intervals += 1;
            self.plans.generations += u64::from(generations);
            self.plans.rollouts += u64::from(rollouts);
        }
        if let Event::Row(row) = e {
            if let (Some(s), None) = (self.csv.as_mut(), &self.error) {
                if let Err(err) = s.write(&row) {
                    self.error = Some(err);
                }
            }
            if let Some(r) = self.rows.as_mut() {
                r.push(row);
            }
        }
    }
}

/// A closed loop ready to run on the virtual clock.
pub struct Simulation {
    cfg: Config,
    overrides: Overrides,
}

impl Simulation {
    /// The loop a configuration describes, with its `[plant]` as the simulated rig.
    pub fn new(cfg: &Config) -> Self {
        Simulation {
            cfg: cfg.clone(),
            overrides: Overrides::default(),
        }
    }

    /// Replaces the simulated plant with a model of the caller's own, from `initial`.
    /// This is how a user's crate runs its own plant without editing evompc.
    pub fn with_plant(mut self, plant: Box<dyn Model>, initial: Vec<f64>) -> Self {
        self.overrides.plant = Some((plant, initial));
        self
    }

    /// Replaces the outer controller.
    pub fn with_outer(mut self, outer: Box<dyn Outer>) -> Self {
        self.overrides.outer = Some(outer);
        self
    }

    /// Replaces the MPC's optimizer with one `make` builds for the problem: a peer
    /// method on the same loop and clock (`tests/benches/peer.rs`).
    pub fn with_optimizer(mut self, make: crate::mpc::planner::OptimizerFactory) -> Self {
        self.overrides.optimizer = Some(make);
        self
    }

    /// Runs for `opts.duration` simulated seconds.
    pub fn run(self, opts: &RunOptions) -> Result<Outcome, SimError> {
        let Simulation { cfg, overrides } = self;
        let duration = opts.duration.or(cfg.duration).unwrap_or(10.0);
        if !(duration > 0.0 && duration <= crate::config::MAX_SIM_DURATION) {
            return Err(SimError::Invalid(format!(
                "duration must be in (0, {}] s of simulated time, got {duration}",
                crate::config::MAX_SIM_DURATION
            )));
        }
        let derr = |t: f64, source| SimError::Driver {
            name: "sim".into(),
            t,
            source,
        };
        let mut files = crate::outputs::preflight(&crate::outputs::Request {
            config: cfg.path.clone(),
            telemetry: opts.telemetry.clone().or_else(|| cfg.telemetry.clone()),
            force: opts.force,
            ..Default::default()
        })?;
        let driver = app::sim_driver(&cfg, overrides.plant.as_ref()).map_err(|e| derr(0.0, e))?;
        let planning = planning(&cfg, opts.threaded);
        // The schema is known only once the loop is assembled; the sink opens the CSV then.
        let sink = InlineSink {
            csv: None,
            rows: opts.keep_rows.then(Vec::new),
            error: None,
            plans: PlanTally::default(),
            estimator_fallbacks: 0,
        };
        let a = app::assemble(&cfg, driver, overrides, sink, Clock::Virtual, planning)?;
        let mut control = a.control;
        if let Some(f) = files.telemetry.take() {
            control.sink_mut().csv = Some(CsvSink::new(f, &a.schema)?);
        }
        let optimizer = a
            .optimizer
            .map(|side| std::thread::spawn(move || side.run()));

        let ts = cfg.timing.sample_period();
        let samples = (duration / ts + 1e-9).floor() as u64;
        control.arm(0.0).map_err(|e| derr(0.0, e))?;
        let stopped = run_ticks(
            &mut control,
            samples * u64::from(cfg.timing.servo_per_sample),
        )?;
        let summary = control.summary(samples as f64 * ts);
        let sink = control.sink_mut();
        if let Some(s) = sink.csv.as_mut() {
            s.flush()?;
        }
        let rows = sink.rows.take().unwrap_or_default();
        let plans = sink.plans;
        let estimator_fallbacks = sink.estimator_fallbacks;
        drop(control);
        if let Some(t) = optimizer {
            // The link was dropped with the loop, which cancels the optimizer.
            let _ = t.join();
        }
        Ok(Outcome {
            summary,
            schema: a.schema,
            rows,
            stopped,
            plans,
            estimator_fallbacks,
        })
    }
}

/// Inline on the virtual clock, or (asked for) the daemon's optimizer thread in
/// lock-step with K generations.
fn planning(cfg: &Config, threaded: bool) -> Planning {
    match (&cfg.controller, threaded) {
        (crate::config::ControllerSpec::Mpc(m), true) => Planning::Threaded {
            settings: OptimizerSettings {
                generations: Some(m.generations),
                ..OptimizerSettings::default()
            },
            lockstep: true,
        },
        _ => Planning::Inline,
    }
}

/// Ticks `0..=ticks` on the virtual clock; the stop reason if the loop ended early.
fn run_ticks(
    control: &mut ControlLoop<InlineSink>,
    ticks: u64,
) -> Result<Option<StopReason>, SimError> {
    let period = control.period();
    for i in 0..=ticks {
        let t = i as f64 * period;
        match control.tick(i, 0) {
            Control::Continue => {}
            Control::Fault(source) => {
                return Err(SimError::Driver {
                    name: "sim".into(),
                    t,
                    source,
                })
            }
            Control::Stop(r) => return Ok(Some(control.finish(t, r))),
        }
        if let Some(e) = control.sink_mut().error.take() {
            return Err(e.into());
        }
    }
    control.finish(ticks as f64 * period, StopReason::Duration);
    Ok(None)
}
