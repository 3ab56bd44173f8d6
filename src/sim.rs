//! The closed loop on a virtual clock: driver → servo → driver every T_servo, the outer
//! controller every T_s, a telemetry row every T_s, as fast as the CPU allows.
//!
//! Invariant: time is an integer tick count times T_servo (no accumulated float drift),
//! and the loop is a pure function of the configuration and the seed, so every run of an
//! experiment is repeatable bit for bit.

use std::path::PathBuf;

use evompc_drivers::sim::{SimDriver, SimOptions};
use evompc_drivers::{Driver, DriverError, Measurement};
use evompc_model::Model;

use crate::config::{Config, TaskSpec};
use crate::outer::{self, Outer};
use crate::servo::Servo;
use crate::telemetry::{CsvSink, Recorder, Row, Schema, TelemetryError, TooManyColumns};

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
    /// The schema is too wide.
    #[error(transparent)]
    Schema(#[from] TooManyColumns),
    /// Options out of range.
    #[error("{0}")]
    Invalid(String),
    /// The MPC could not be set up.
    #[error(transparent)]
    Mpc(#[from] crate::mpc::problem::ProblemError),
}

/// Statistics of a run over the samples k = 0..N at T_s, both ends included.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Number of samples (N + 1).
    pub samples: usize,
    /// Simulated time (s).
    pub duration: f64,
    /// Mean of the task error (rad for regulation, m for the rectangle).
    pub mean_error: f64,
    /// Largest task error.
    pub max_error: f64,
    /// Mean |u_i| (N·m), per actuator.
    pub mean_abs_u: Vec<f64>,
    /// Largest u_i (N·m).
    pub max_u: Vec<f64>,
    /// Smallest u_i (N·m).
    pub min_u: Vec<f64>,
    /// Largest |u_i(k) − u_i(k−1)| between samples (N·m).
    pub max_du: Vec<f64>,
    /// Largest |q̇_i| over the samples (rad/s).
    pub max_abs_rate: Vec<f64>,
}

/// Accumulates a [`Summary`] sample by sample.
#[derive(Debug, Clone)]
struct Stats {
    n: usize,
    sum_err: f64,
    max_err: f64,
    sum_abs_u: Vec<f64>,
    max_u: Vec<f64>,
    min_u: Vec<f64>,
    max_du: Vec<f64>,
    last_u: Vec<f64>,
    has_last_u: bool,
    max_rate: Vec<f64>,
}

impl Stats {
    fn new(inputs: usize, dof: usize) -> Self {
        Stats {
            n: 0,
            sum_err: 0.0,
            max_err: 0.0,
            sum_abs_u: vec![0.0; inputs],
            max_u: vec![f64::NEG_INFINITY; inputs],
            min_u: vec![f64::INFINITY; inputs],
            max_du: vec![0.0; inputs],
            last_u: vec![0.0; inputs],
            has_last_u: false,
            max_rate: vec![0.0; dof],
        }
    }

    fn add(&mut self, err: f64, u: &[f64], rates: &[f64]) {
        self.n += 1;
        self.sum_err += err;
        self.max_err = self.max_err.max(err);
        for (i, &v) in u.iter().enumerate() {
            self.sum_abs_u[i] += v.abs();
            self.max_u[i] = self.max_u[i].max(v);
            self.min_u[i] = self.min_u[i].min(v);
            if self.has_last_u {
                self.max_du[i] = self.max_du[i].max((v - self.last_u[i]).abs());
            }
        }
        self.last_u.copy_from_slice(u);
        self.has_last_u = true;
        for (m, r) in self.max_rate.iter_mut().zip(rates) {
            *m = m.max(r.abs());
        }
    }

    fn finish(self, duration: f64) -> Summary {
        let n = self.n.max(1) as f64;
        Summary {
            samples: self.n,
            duration,
            mean_error: self.sum_err / n,
            max_error: self.max_err,
            mean_abs_u: self.sum_abs_u.iter().map(|s| s / n).collect(),
            max_u: self.max_u,
            min_u: self.min_u,
            max_du: self.max_du,
            max_abs_rate: self.max_rate,
        }
    }
}

/// Options of one simulated run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Simulated time (s).
    pub duration: f64,
    /// Telemetry CSV path, if any.
    pub telemetry: Option<PathBuf>,
    /// Keep every telemetry row in memory (for tests and experiments).
    pub keep_rows: bool,
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Statistics.
    pub summary: Summary,
    /// Column names.
    pub schema: Schema,
    /// The rows, if `keep_rows` was set.
    pub rows: Vec<Row>,
}

/// A closed loop ready to run on the virtual clock.
pub struct Simulation {
    cfg: Config,
    plant: Box<dyn Model>,
    initial: Vec<f64>,
    outer: Box<dyn Outer>,
}

impl Simulation {
    /// The loop a configuration describes, with its `[plant]` as the simulated rig.
    pub fn new(cfg: &Config) -> Result<Self, SimError> {
        Ok(Simulation {
            plant: cfg.plant.build(),
            initial: cfg.plant.initial.clone(),
            outer: outer::from_config(cfg)?,
            cfg: cfg.clone(),
        })
    }

    /// Replaces the simulated plant with a model of the caller's own, from `initial`.
    /// This is how a user's crate runs its own plant without editing evompc.
    pub fn with_plant(mut self, plant: Box<dyn Model>, initial: Vec<f64>) -> Self {
        self.plant = plant;
        self.initial = initial;
        self
    }

    /// Replaces the outer controller.
    pub fn with_outer(mut self, outer: Box<dyn Outer>) -> Self {
        self.outer = outer;
        self
    }

    /// Runs for `opts.duration` simulated seconds.
    pub fn run(self, opts: &RunOptions) -> Result<Outcome, SimError> {
        let Simulation {
            cfg,
            plant,
            initial,
            mut outer,
        } = self;
        if !(opts.duration >= 0.0 && opts.duration.is_finite()) {
            return Err(SimError::Invalid(format!(
                "duration must be a finite number >= 0, got {}",
                opts.duration
            )));
        }
        let inputs = plant.input_dim();
        let dof = plant.dof();
        if let TaskSpec::Regulate { channel, .. } = cfg.task {
            if channel >= plant.state_dim() {
                return Err(SimError::Invalid(format!(
                    "task channel {channel} is outside the plant state"
                )));
            }
        }
        let recorder = Recorder::new(plant.as_ref(), &cfg, outer.as_ref())?;
        let schema = recorder.schema().clone();
        let mut driver = SimDriver::new(
            plant,
            SimOptions {
                max_substep: cfg.plant.substep,
                initial,
            },
        )
        .and_then(|d| {
            let mut realism = cfg.sim_realism.clone();
            realism.seed = cfg.seed;
            d.with_realism(realism)
        })
        .map_err(|source| SimError::Driver {
            name: "sim".into(),
            t: 0.0,
            source,
        })?;
        let mut servo = Servo::new(
            &cfg.servo,
            cfg.timing.servo_period,
            inputs,
            outer.reference_mode(),
        );
        let mut sink = match &opts.telemetry {
            Some(p) => Some(CsvSink::create(p, &schema)?),
            None => None,
        };
        let derr = |t: f64, source| SimError::Driver {
            name: "sim".into(),
            t,
            source,
        };

        let period = cfg.timing.servo_period;
        let ratio = u64::from(cfg.timing.servo_per_sample);
        let ts = cfg.timing.sample_period();
        let samples = (opts.duration / ts + 1e-9).floor() as u64;
        let ticks = samples * ratio;
        let mut stats = Stats::new(inputs, dof);
        let mut rows = Vec::new();
        let mut meas = Measurement::default();
        driver.arm(0.0).map_err(|e| derr(0.0, e))?;
        for i in 0..=ticks {
            let t = i as f64 * period;
            driver.read(t, &mut meas).map_err(|e| derr(t, e))?;
            let at_sample = i % ratio == 0;
            if at_sample {
                let sp = outer.sample(i / ratio, t, &meas, &servo);
                servo.set_setpoint(sp);
            }
            let tick = servo.tick(&meas);
            driver.write(t, &tick.command).map_err(|e| derr(t, e))?;
            if at_sample {
                let x = driver.plant_state().unwrap_or(&[]);
                let (row, err) = recorder.row(t, x, &tick, outer.as_ref());
                stats.add(err, &tick.command.torque[..inputs], &x[dof..2 * dof]);
                if let Some(s) = sink.as_mut() {
                    s.write(&row)?;
                }
                if opts.keep_rows {
                    rows.push(row);
                }
            }
        }
        driver
            .safe_stop(ticks as f64 * period)
            .map_err(|e| derr(ticks as f64 * period, e))?;
        if let Some(s) = sink.as_mut() {
            s.flush()?;
        }
        Ok(Outcome {
            summary: stats.finish(samples as f64 * ts),
            schema,
            rows,
        })
    }
}
