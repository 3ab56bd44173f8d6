//! The simulated driver: a plant [`Model`] integrated with RK4 sub-steps in step with the
//! caller's clock, so the servo loop cannot tell it from a board.
//!
//! Invariant: the plant advances only inside [`Driver::read`], from the time of the last
//! read to `now`, under the command in force (zero-order hold), so lock-step experiments
//! and the wall-clock daemon run the same integration.

use evompc_model::{Model, Rk4};

use crate::{Command, Driver, DriverError, ErrorKind, Health, Measurement, MAX_AXES};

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
    rk: Rk4,
    x: Vec<f64>,
    t: f64,
    u: Vec<f64>,
    max_substep: f64,
    armed: bool,
    health: Health,
    last: Command,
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
        if model.dof() > MAX_AXES || model.input_dim() > MAX_AXES || 2 * model.dof() > n {
            return Err(DriverError::with_detail(
                ErrorKind::Setup,
                format!(
                    "model {} has {} coordinates and {} inputs; at most {MAX_AXES} each",
                    model.name(),
                    model.dof(),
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
        Ok(SimDriver {
            rk: Rk4::for_model(model.as_ref()),
            x: opts.initial,
            t: 0.0,
            u: vec![0.0; m],
            max_substep: opts.max_substep,
            armed: false,
            health: Health::Idle,
            last: Command::zero(m),
            model,
        })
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
    fn dof(&self) -> usize {
        self.model.dof()
    }
    fn inputs(&self) -> usize {
        self.model.input_dim()
    }
    fn arm(&mut self, now: f64) -> Result<(), DriverError> {
        self.advance_to(now);
        self.armed = true;
        self.health = Health::Armed;
        Ok(())
    }
    fn read(&mut self, now: f64, out: &mut Measurement) -> Result<(), DriverError> {
        self.advance_to(now);
        let dof = self.model.dof();
        out.t = self.t;
        out.dof = dof;
        out.pos[..dof].copy_from_slice(&self.x[..dof]);
        out.vel[..dof].copy_from_slice(&self.x[dof..2 * dof]);
        out.vel_valid = true;
        if !out.is_finite() {
            self.health = Health::Faulted;
            return Err(DriverError::new(
                ErrorKind::BadData,
                "simulated plant state is not finite",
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
        self.u.iter_mut().for_each(|v| *v = 0.0);
        self.last = Command::zero(self.u.len());
        self.armed = false;
        self.health = Health::Idle;
        Ok(())
    }
    fn health(&self) -> Health {
        self.health
    }
    fn plant_state(&self) -> Option<&[f64]> {
        Some(&self.x)
    }
    fn last_command(&self) -> Command {
        self.last
    }
}
