//! The simulated driver: a plant [`Model`] integrated with RK4 sub-steps in step with the
//! caller's clock, so the servo loop cannot tell it from a board.
//!
//! Invariant: the plant advances only inside [`Driver::read`], from the time of the last
//! read to `now`, under the command in force (zero-order hold), so lock-step experiments
//! and the wall-clock daemon run the same integration.

use std::f64::consts::TAU;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use evompc_model::{Layout, Model, Rk4};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64Mcg;

use crate::{Command, Driver, DriverError, ErrorKind, Measurement, MAX_AXES};

/// What real hardware adds to a measurement; all off by default.
#[derive(Debug, Clone, PartialEq)]
pub struct Realism {
    /// Encoder counts per turn (positions are quantised to whole counts).
    pub counts_per_turn: Option<u32>,
    /// Standard deviation of additive position noise (rad).
    pub noise: f64,
    /// Time a read takes, like a serial round trip (s).
    pub latency: f64,
    /// Report a board-like velocity estimate (a first-order filter of the quantised,
    /// noisy position with this time constant, s) instead of the true rates.
    pub board_velocity_tau: Option<f64>,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for Realism {
    fn default() -> Self {
        Realism {
            counts_per_turn: None,
            noise: 0.0,
            latency: 0.0,
            board_velocity_tau: None,
            seed: 1,
        }
    }
}

/// Faults a test can inject into a running simulated driver.
#[derive(Debug, Default)]
pub struct SimFaults {
    /// Reads time out.
    pub stall: AtomicBool,
    /// The device is gone.
    pub disconnect: AtomicBool,
    /// Reads return malformed data.
    pub garbage: AtomicBool,
    /// Positions read as NaN.
    pub nan: AtomicBool,
}

/// How the simulated plant is set up.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Longest RK4 sub-step (s); the default 1 ms keeps the stiff beam stable.
    pub max_substep: f64,
    /// Initial state, of the model's state dimension.
    pub initial: Vec<f64>,
}

/// A simulated rig.
#[derive(Debug)]
pub struct SimDriver {
    model: Box<dyn Model>,
    layout: Layout,
    rk: Rk4,
    x: Vec<f64>,
    t: f64,
    u: Vec<f64>,
    max_substep: f64,
    armed: bool,
    last: Command,
    realism: Realism,
    rng: Pcg64Mcg,
    noise: Option<Normal<f64>>,
    est_prev: [f64; MAX_AXES],
    est_vel: [f64; MAX_AXES],
    est_t: Option<f64>,
    faults: Arc<SimFaults>,
}

impl SimDriver {
    /// A simulated rig playing `model` from `opts.initial`.
    pub fn new(model: Box<dyn Model>, opts: SimOptions) -> Result<Self, DriverError> {
        let n = model.state_dim();
        if opts.initial.len() != n {
            return Err(DriverError::with_detail(
                ErrorKind::Setup,
                format!(
                    "initial state has {} entries, model {} has {n}",
                    opts.initial.len(),
                    model.name()
                ),
            ));
        }
        let layout = Layout::of(model.as_ref()).map_err(|e| {
            DriverError::with_detail(ErrorKind::Setup, format!("model {} {e}", model.name()))
        })?;
        if model.input_dim() > MAX_AXES {
            return Err(DriverError::with_detail(
                ErrorKind::Setup,
                format!(
                    "model {} has {} inputs; at most {MAX_AXES}",
                    model.name(),
                    model.input_dim()
                ),
            ));
        }
        if !(opts.max_substep > 0.0 && opts.max_substep.is_finite()) {
            return Err(DriverError::new(
                ErrorKind::Setup,
                "sub-step must be positive",
            ));
        }
        let m = model.input_dim();
        let safe = Command::safe(model.as_ref());
        Ok(SimDriver {
            rk: Rk4::for_model(model.as_ref()),
            x: opts.initial,
            t: 0.0,
            max_substep: opts.max_substep,
            armed: false,
            last: safe,
            u: safe.torque[..m].to_vec(),
            layout,
            model,
            rng: Pcg64Mcg::seed_from_u64(1),
            noise: None,
            realism: Realism::default(),
            est_prev: [0.0; MAX_AXES],
            est_vel: [0.0; MAX_AXES],
            est_t: None,
            faults: Arc::new(SimFaults::default()),
        })
    }

    /// Adds what real hardware does to every measurement.
    pub fn with_realism(mut self, r: Realism) -> Result<Self, DriverError> {
        if !(r.noise >= 0.0 && r.latency >= 0.0) || r.board_velocity_tau.is_some_and(|t| t <= 0.0) {
            return Err(DriverError::new(
                ErrorKind::Setup,
                "noise, latency and tau must be >= 0",
            ));
        }
        self.rng = Pcg64Mcg::seed_from_u64(r.seed);
        self.noise = if r.noise > 0.0 {
            Normal::new(0.0, r.noise).ok()
        } else {
            None
        };
        self.realism = r;
        Ok(self)
    }

    /// The fault switches of this driver (shared: flip them from another thread).
    pub fn faults(&self) -> Arc<SimFaults> {
        self.faults.clone()
    }

    /// Quantisation, noise and the board-like velocity estimate, in place.
    fn degrade(&mut self, out: &mut Measurement) {
        let dof = out.channels;
        if let Some(cpt) = self.realism.counts_per_turn {
            let step = TAU / f64::from(cpt.max(1));
            for p in &mut out.pos[..dof] {
                *p = (*p / step).round() * step;
            }
        }
        if let Some(n) = &self.noise {
            for p in &mut out.pos[..dof] {
                *p += n.sample(&mut self.rng);
            }
        }
        if let Some(tau) = self.realism.board_velocity_tau {
            if let Some(t0) = self.est_t {
                let dt = out.t - t0;
                if dt > 0.0 {
                    let a = (-dt / tau).exp();
                    for i in 0..dof {
                        self.est_vel[i] =
                            a * self.est_vel[i] + (1.0 - a) * (out.pos[i] - self.est_prev[i]) / dt;
                    }
                }
            }
            self.est_prev[..dof].copy_from_slice(&out.pos[..dof]);
            self.est_t = Some(out.t);
            out.vel[..dof].copy_from_slice(&self.est_vel[..dof]);
            // The board estimates every channel's rate, a level's too.
            out.vel_valid[..dof].iter_mut().for_each(|v| *v = true);
        }
    }

    /// The plant being simulated.
    pub fn model(&self) -> &dyn Model {
        self.model.as_ref()
    }

    /// The plant's time (s): the `now` of the last read.
    pub fn time(&self) -> f64 {
        self.t
    }

    fn advance_to(&mut self, now: f64) {
        let dt = now - self.t;
        if dt > 0.0 {
            self.rk.advance(
                self.model.as_ref(),
                &mut self.x,
                &self.u,
                dt,
                self.max_substep,
            );
            self.t = now;
        }
    }
}

impl Driver for SimDriver {
    fn name(&self) -> &str {
        "sim"
    }
    fn channels(&self) -> usize {
        self.layout.channels()
    }
    fn inputs(&self) -> usize {
        self.model.input_dim()
    }
    fn arm(&mut self, now: f64) -> Result<(), DriverError> {
        self.advance_to(now);
        self.armed = true;
        Ok(())
    }
    fn read(&mut self, now: f64, out: &mut Measurement) -> Result<(), DriverError> {
        if self.faults.disconnect.load(Ordering::Relaxed) {
            return Err(DriverError::new(
                ErrorKind::Lost,
                "simulated device disconnected",
            ));
        }
        if self.faults.stall.load(Ordering::Relaxed) {
            return Err(DriverError::new(
                ErrorKind::Timeout,
                "simulated device stalled",
            ));
        }
        if self.faults.garbage.load(Ordering::Relaxed) {
            return Err(DriverError::new(
                ErrorKind::BadData,
                "simulated device sent garbage",
            ));
        }
        if self.realism.latency > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(self.realism.latency));
        }
        self.advance_to(now);
        let l = self.layout;
        out.t = self.t;
        out.channels = l.channels();
        // A state without a declared rate has none to report: its consumers difference
        // it (their filters).
        out.vel_valid = [false; MAX_AXES];
        for c in 0..l.channels() {
            out.pos[c] = self.x[l.state(c)];
            (out.vel[c], out.vel_valid[c]) = match l.rate(c) {
                Some(r) => (self.x[r], true),
                None => (0.0, false),
            };
        }
        self.degrade(out);
        if self.faults.nan.load(Ordering::Relaxed) {
            out.pos[0] = f64::NAN;
        }
        if !out.is_finite() {
            return Err(DriverError::new(
                ErrorKind::BadData,
                "measurement is NaN or not finite",
            ));
        }
        Ok(())
    }
    fn write(&mut self, now: f64, cmd: &Command) -> Result<(), DriverError> {
        if !self.armed {
            return Err(DriverError::new(ErrorKind::NotArmed, "write before arm"));
        }
        // Integrate up to `now` under the old command first, so the new one starts exactly
        // at `now` even if the caller skipped a read.
        self.advance_to(now);
        let m = self.u.len();
        if cmd.n != m {
            return Err(DriverError::new(
                ErrorKind::BadData,
                "command has the wrong number of actuators",
            ));
        }
        if !cmd.torque[..m].iter().all(|v| v.is_finite()) {
            return Err(DriverError::new(
                ErrorKind::BadData,
                "command is not finite",
            ));
        }
        self.u.copy_from_slice(&cmd.torque[..m]);
        self.last = *cmd;
        Ok(())
    }
    fn safe_stop(&mut self, now: f64) -> Result<(), DriverError> {
        self.advance_to(now);
        let safe = Command::safe(self.model.as_ref());
        let m = self.u.len();
        self.u.copy_from_slice(&safe.torque[..m]);
        self.last = safe;
        self.armed = false;
        Ok(())
    }
    fn plant_state(&self) -> Option<&[f64]> {
        Some(&self.x)
    }
    fn last_command(&self) -> Command {
        self.last
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evompc_model::BeamPendulum;

    fn driver() -> SimDriver {
        SimDriver::new(
            Box::new(BeamPendulum::default()),
            SimOptions {
                max_substep: 1e-3,
                initial: vec![0.1, 0.0, 0.0, 0.0],
            },
        )
        .unwrap()
    }

    #[test]
    fn quantisation_and_noise() {
        let mut d = driver()
            .with_realism(Realism {
                counts_per_turn: Some(4096),
                ..Realism::default()
            })
            .unwrap();
        let mut m = Measurement::default();
        d.read(0.0, &mut m).unwrap();
        let step = TAU / 4096.0;
        assert!(((m.pos[0] / step) - (m.pos[0] / step).round()).abs() < 1e-9);
        assert!((m.pos[0] - 0.1).abs() <= step / 2.0);

        let mut d = driver()
            .with_realism(Realism {
                noise: 1e-3,
                seed: 7,
                ..Realism::default()
            })
            .unwrap();
        let samples: Vec<f64> = (0..2000)
            .map(|_| {
                d.read(0.0, &mut m).unwrap();
                m.pos[0] - 0.1
            })
            .collect();
        let mean = samples.iter().sum::<f64>() / samples.len() as f64;
        let sd =
            (samples.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / samples.len() as f64).sqrt();
        assert!(
            mean.abs() < 2e-4 && (sd - 1e-3).abs() < 2e-4,
            "mean {mean}, sd {sd}"
        );
    }

    #[test]
    fn board_like_velocity_follows_the_true_rate() {
        let mut d = driver()
            .with_realism(Realism {
                counts_per_turn: Some(8192),
                board_velocity_tau: Some(0.005),
                ..Realism::default()
            })
            .unwrap();
        d.arm(0.0).unwrap();
        let mut m = Measurement::default();
        let (mut sum, mut n) = (0.0, 0);
        for k in 0..2000 {
            d.read(k as f64 * 1e-3, &mut m).unwrap();
            if k > 200 {
                let truth = d.plant_state().unwrap()[2];
                sum += (m.vel[0] - truth).abs();
                n += 1;
            }
        }
        // The beam's rate swings ±0.58 rad/s; the estimate carries quantisation ripple
        // (one count per ms is 0.77 rad/s before the 5 ms filter) but follows on average.
        let mean = sum / n as f64;
        assert!(mean < 0.06, "mean error {mean}");
    }

    #[test]
    fn injected_faults_have_their_kinds() {
        let mut d = driver();
        let f = d.faults();
        let mut m = Measurement::default();
        d.read(0.0, &mut m).unwrap();
        for (flag, kind) in [
            (&f.stall, ErrorKind::Timeout),
            (&f.disconnect, ErrorKind::Lost),
            (&f.garbage, ErrorKind::BadData),
            (&f.nan, ErrorKind::BadData),
        ] {
            flag.store(true, Ordering::Relaxed);
            assert_eq!(d.read(0.001, &mut m).unwrap_err().kind(), kind);
            flag.store(false, Ordering::Relaxed);
        }
        d.read(0.002, &mut m).unwrap();
    }
}
