//! The receding-horizon controller with intermittent feedback (section 6.2.1, Note 3 and
//! experiments.md): every T_c = H·T_s it realigns the model to the measurement, plans
//! around the H committed samples (`extend` or `pinned`), runs the optimizer, and
//! schedules the best sequence; between boundaries it plays the schedule sample by sample.
//!
//! The planning step ([`Planner`]) is separate from the playback ([`Schedule`]) so that
//! the simulator runs them back to back on the virtual clock while the daemon runs the
//! planner on its optimizer thread.
//!
//! Invariant: after construction, neither planning nor playback allocates.

use evompc_drivers::{Measurement, MAX_AXES};

use super::ea::Ea;
use super::grad::Grad;
use super::problem::{Output, Problem, ProblemError, Start};
use super::{Limits, Optimizer, Status};
use crate::config::{
    Config, FeedbackKind, HorizonKind, MpcSpec, OptimizerSpec, RealignSource, SetpointKind,
};
use crate::outer::Outer;
use crate::servo::{ReferenceMode, Servo, Setpoint};
use crate::telemetry::Row;

/// Absolute setpoints for consecutive samples from `start` on.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Absolute sample index of the first value.
    pub start: u64,
    /// Number of valid samples.
    pub len: usize,
    /// Inputs per sample.
    pub inputs: usize,
    /// Row-major values, `inputs` per sample (capacity fixed at construction).
    pub values: Vec<f64>,
}

impl Schedule {
    /// An empty schedule with room for `capacity` samples of `inputs` values.
    pub fn with_capacity(capacity: usize, inputs: usize) -> Self {
        Schedule {
            start: 0,
            len: 0,
            inputs,
            values: vec![0.0; capacity * inputs],
        }
    }
    /// The values for absolute sample `k`, if the schedule covers it.
    pub fn at(&self, k: u64) -> Option<&[f64]> {
        if k < self.start {
            return None;
        }
        let j = (k - self.start) as usize;
        (j < self.len).then(|| &self.values[j * self.inputs..(j + 1) * self.inputs])
    }
    /// The last sample this schedule covers (exclusive).
    pub fn end(&self) -> u64 {
        self.start + self.len as u64
    }
}

/// The state the realignment reads at an interval boundary.
#[derive(Debug, Clone, Copy)]
pub struct Snapshot {
    /// Absolute sample index of the boundary.
    pub k: u64,
    /// Its time (s).
    pub t: f64,
    /// Realigned model state (entries past the state dimension unused).
    pub x: [f64; 2 * MAX_AXES],
    /// Setpoint in force just before the boundary (the base of eq. 10).
    pub u_prev: [f64; MAX_AXES],
    /// Inner-loop torques just before the boundary.
    pub tau_prev: [f64; MAX_AXES],
    /// Committed setpoints for the H samples from the boundary on.
    pub committed: [[f64; MAX_AXES]; MAX_COMMIT],
}

impl Snapshot {
    /// A zeroed snapshot (the buffer the servo fills at each boundary).
    pub fn empty() -> Self {
        Snapshot {
            k: 0,
            t: 0.0,
            x: [0.0; 2 * MAX_AXES],
            u_prev: [0.0; MAX_AXES],
            tau_prev: [0.0; MAX_AXES],
            committed: [[0.0; MAX_AXES]; MAX_COMMIT],
        }
    }
}

/// Most samples a commitment (H) may span.
pub const MAX_COMMIT: usize = 64;

/// Takes the realignment snapshot: the model state from the measurement, the servo's
/// filters and commanded references, as `spec.realign` says.
pub fn realign(spec: &MpcSpec, meas: &Measurement, servo: &Servo, x: &mut [f64]) {
    let dof = meas.dof;
    for (s, src) in spec.realign.iter().enumerate() {
        if s >= 2 * dof {
            break;
        }
        let coord = s % dof;
        let is_rate = s >= dof;
        x[s] = match (src, is_rate) {
            (RealignSource::Measured, false) => meas.pos[coord],
            (RealignSource::Measured, true) => {
                servo.rate(meas, coord, crate::config::VelocitySource::Measured)
            }
            (RealignSource::Filter, _) => servo.filtered_rates()[coord],
            (RealignSource::Reference, rate) => {
                let (r, r_dot) = servo.reference_of_channel(coord);
                if rate {
                    r_dot
                } else {
                    r
                }
            }
        };
    }
}

/// One interval's planning: problem, optimizer, and the state carried between intervals.
pub struct Planner {
    spec: MpcSpec,
    problem: Problem,
    opt: Box<dyn Optimizer>,
    start: Start,
    committed: Vec<f64>,
    du: Vec<f64>,
    parallel: Start,
    parallel_started: bool,
    y: Vec<f64>,
    y_meas: Vec<f64>,
    committed_du: Vec<f64>,
    last_k: Option<u64>,
}

impl std::fmt::Debug for Planner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

impl Planner {
    /// A planner for `spec` at sample period `ts`, optimizer seeded with `seed`.
    pub fn new(spec: &MpcSpec, ts: f64, seed: u64) -> Result<Self, ProblemError> {
        let model = spec.model.build();
        if model.state_dim() > 2 * MAX_AXES || spec.interval as usize > MAX_COMMIT {
            return Err(ProblemError(format!(
                "at most {} states and H <= {MAX_COMMIT} are supported",
                2 * MAX_AXES
            )));
        }
        let n = model.state_dim();
        let outputs = model.output_names().len();
        let m = model.input_dim();
        let problem = Problem::new(
            model,
            spec.model.substep,
            ts,
            spec.blocks.clone(),
            spec.cost.clone(),
            spec.inner.clone(),
        )?;
        let opt: Box<dyn Optimizer> = match &spec.optimizer {
            OptimizerSpec::Ea(s) => Box::new(Ea::new(&problem, *s, seed).map_err(ProblemError)?),
            OptimizerSpec::Grad(s) => Box::new(Grad::new(&problem, *s)),
        };
        let tracks = spec.cost.track.len();
        Ok(Planner {
            start: Start {
                x: vec![0.0; n],
                u_prev: vec![0.0; m],
                t: 0.0,
                tau_prev: vec![0.0; m],
                output_offset: vec![0.0; tracks],
            },
            committed: vec![0.0; spec.interval as usize * m],
            du: vec![0.0; problem.genes()],
            parallel: Start {
                x: vec![0.0; n],
                u_prev: vec![0.0; m],
                t: 0.0,
                tau_prev: vec![0.0; m],
                output_offset: Vec::new(),
            },
            parallel_started: false,
            y: vec![0.0; outputs],
            y_meas: vec![0.0; outputs],
            committed_du: vec![0.0; spec.interval as usize * m],
            last_k: None,
            opt,
            problem,
            spec: spec.clone(),
        })
    }

    /// The spec.
    pub fn spec(&self) -> &MpcSpec {
        &self.spec
    }

    /// The problem (for traces and tests).
    pub fn problem_mut(&mut self) -> &mut Problem {
        &mut self.problem
    }

    /// The start of the last planned candidates (after the commitment for `extend`).
    pub fn last_start(&self) -> &Start {
        &self.start
    }

    /// Samples a plan needs room for.
    pub fn plan_len(&self) -> usize {
        self.problem.horizon()
    }

    /// Plans one interval from `snap`; writes the new schedule into `out`.
    pub fn plan(&mut self, snap: &Snapshot, limits: &Limits, out: &mut Schedule) -> Status {
        let m = self.problem.inputs();
        let n = self.start.x.len();
        let h = self.spec.interval as usize;
        for j in 0..h {
            self.committed[j * m..(j + 1) * m].copy_from_slice(&snap.committed[j][..m]);
        }
        self.start.u_prev.copy_from_slice(&snap.u_prev[..m]);
        self.start.tau_prev.copy_from_slice(&snap.tau_prev[..m]);
        self.start.t = snap.t;
        match self.spec.feedback {
            FeedbackKind::Realign => {
                self.start.x.copy_from_slice(&snap.x[..n]);
                self.start.output_offset.iter_mut().for_each(|e| *e = 0.0);
            }
            FeedbackKind::OutputCorrection => self.correct_outputs(snap),
        }
        // Heredity shifts by the samples since the last planned interval: H normally, more
        // when the daemon skipped an interval because the optimizer was still busy.
        let shift = self
            .last_k
            .map(|k0| snap.k.saturating_sub(k0) as usize)
            .unwrap_or(h);
        self.last_k = Some(snap.k);
        let pinned = match self.spec.horizon {
            HorizonKind::Extend => {
                self.problem
                    .predict_committed(&mut self.start, &self.committed);
                0
            }
            HorizonKind::Pinned => h,
        };
        self.opt
            .start_interval(&self.problem, &self.start, shift, pinned);
        if pinned > 0 {
            for i in 0..m {
                let mut prev = self.start.u_prev[i];
                for j in 0..h {
                    let v = self.committed[j * m + i];
                    self.committed_du[i * h + j] = v - prev;
                    prev = v;
                }
            }
            self.opt.pin(&self.problem, &self.start, &self.committed_du);
        }
        let status = self.opt.solve(&mut self.problem, &self.start, limits);
        self.opt.best_increments(&self.problem, &mut self.du);
        let nu = self.problem.horizon();
        for i in 0..m {
            let mut u = self.start.u_prev[i];
            for j in 0..nu {
                u += self.du[self.problem.offset(i) + j];
                out.values[j * m + i] = u;
            }
        }
        out.inputs = m;
        out.len = nu;
        out.start = match self.spec.horizon {
            HorizonKind::Extend => snap.k + h as u64,
            HorizonKind::Pinned => snap.k,
        };
        status
    }

    /// eq. 21: the model runs in parallel (never reset); the current output error is
    /// added to every predicted output.
    fn correct_outputs(&mut self, snap: &Snapshot) {
        let n = self.parallel.x.len();
        if !self.parallel_started {
            self.parallel.x.copy_from_slice(&snap.x[..n]);
            self.parallel_started = true;
        }
        self.start.x.copy_from_slice(&self.parallel.x);
        let model = self.problem.model();
        if !self.y.is_empty() {
            model.outputs(&self.parallel.x, &mut self.y);
            model.outputs(&snap.x[..n], &mut self.y_meas);
        }
        for (k, t) in self.problem.cost().track.iter().enumerate() {
            self.start.output_offset[k] = match t.output {
                Output::State(i) => snap.x[i] - self.parallel.x[i],
                Output::Derived(i) => self.y_meas[i] - self.y[i],
            };
        }
        // Advance the parallel model through the samples this interval will apply.
        self.parallel.u_prev.copy_from_slice(&self.start.u_prev);
        self.parallel.tau_prev.copy_from_slice(&self.start.tau_prev);
        self.parallel.t = snap.t;
        self.problem
            .predict_committed(&mut self.parallel, &self.committed);
    }
}

/// The servo side of the MPC: which schedule is in force at each sample, and what is
/// committed for the next interval. Plans arrive as whole [`Schedule`] buffers that are
/// swapped in (never copied or allocated).
#[derive(Debug, Clone)]
pub struct Playback {
    active: Schedule,
    pending: Schedule,
    has_pending: bool,
    last_sp: [f64; MAX_AXES],
    inputs: usize,
}

impl Playback {
    /// Playback for plans of up to `capacity` samples of `inputs` values; until the first
    /// plan the setpoint is held at zero.
    pub fn new(capacity: usize, inputs: usize) -> Self {
        Playback {
            active: Schedule::with_capacity(capacity, inputs),
            pending: Schedule::with_capacity(capacity, inputs),
            has_pending: false,
            last_sp: [0.0; MAX_AXES],
            inputs,
        }
    }

    /// Promotes the pending plan once sample `k` reaches its start.
    pub fn advance(&mut self, k: u64) {
        if self.has_pending && k >= self.pending.start {
            std::mem::swap(&mut self.active, &mut self.pending);
            self.has_pending = false;
        }
    }

    /// The planned value for sample `k`, if a plan covers it.
    pub fn planned(&self, k: u64) -> Option<[f64; MAX_AXES]> {
        let src = if self.has_pending && k >= self.pending.start {
            self.pending.at(k)
        } else {
            self.active.at(k)
        }?;
        let mut v = self.last_sp;
        v[..self.inputs].copy_from_slice(src);
        Some(v)
    }

    /// The value for sample `k`: planned, else the last one held.
    pub fn value_at(&self, k: u64) -> [f64; MAX_AXES] {
        self.planned(k).unwrap_or(self.last_sp)
    }

    /// Records the setpoint actually applied at the current sample.
    pub fn applied(&mut self, sp: [f64; MAX_AXES]) {
        self.last_sp = sp;
    }

    /// The setpoint applied last.
    pub fn last(&self) -> [f64; MAX_AXES] {
        self.last_sp
    }

    /// Fills a snapshot's base input and its `h` committed samples from sample `k` on.
    pub fn commit(&self, k: u64, h: usize, snap: &mut Snapshot) {
        snap.u_prev = self.last_sp;
        for j in 0..h.min(MAX_COMMIT) {
            snap.committed[j] = self.value_at(k + j as u64);
        }
    }

    /// Installs `plan` by swapping buffers; `plan` then holds the buffer to recycle.
    pub fn install(&mut self, plan: &mut Schedule, now_k: u64) {
        std::mem::swap(&mut self.pending, plan);
        self.has_pending = true;
        self.advance(now_k);
    }

    /// The end (exclusive) of the sample range the plans cover.
    pub fn covered_until(&self) -> u64 {
        let a = self.active.end();
        if self.has_pending {
            a.max(self.pending.end())
        } else {
            a
        }
    }
}

/// The MPC as an outer controller on the virtual clock: at each interval boundary it
/// plans with K cycles (the chapter's "K generations per T_c") and schedules the result.
pub struct MpcController {
    planner: Planner,
    generations: u32,
    playback: Playback,
    scratch: Schedule,
    inputs: usize,
    status: Option<Status>,
    snap: Snapshot,
}

impl MpcController {
    /// The controller a configuration describes.
    pub fn new(cfg: &Config, spec: &MpcSpec) -> Result<Self, ProblemError> {
        let planner = Planner::new(spec, cfg.timing.sample_period(), cfg.seed)?;
        let inputs = spec.blocks.len();
        let cap = planner.plan_len();
        Ok(MpcController {
            generations: spec.generations,
            playback: Playback::new(cap, inputs),
            scratch: Schedule::with_capacity(cap, inputs),
            inputs,
            status: None,
            snap: Snapshot::empty(),
            planner,
        })
    }

    /// The status of the last planning step.
    pub fn status(&self) -> Option<Status> {
        self.status
    }

    /// The planner (for experiments that trace predictions).
    pub fn planner_mut(&mut self) -> &mut Planner {
        &mut self.planner
    }
}

/// The MPC's telemetry columns: α, J, generations, then the setpoint(s).
pub fn status_columns(inputs: usize) -> Vec<String> {
    let mut c = vec![
        "alpha".to_string(),
        "cost".to_string(),
        "generations".to_string(),
    ];
    if inputs == 1 {
        c.push("setpoint".into());
    } else {
        c.extend((1..=inputs).map(|i| format!("setpoint{i}")));
    }
    c
}

/// The values of [`status_columns`].
pub fn status_values(status: Option<Status>, setpoint: &[f64], row: &mut Row) {
    row.push(status.map(|s| s.alpha).unwrap_or(f64::NAN));
    row.push(status.map(|s| s.best_cost).unwrap_or(f64::NAN));
    row.push(status.map(|s| f64::from(s.generations)).unwrap_or(0.0));
    setpoint.iter().for_each(|v| row.push(*v));
}

impl Outer for MpcController {
    fn reference_mode(&self) -> ReferenceMode {
        match self.planner.spec.setpoint {
            SetpointKind::Hold => ReferenceMode::Hold,
            SetpointKind::Acceleration => ReferenceMode::Acceleration,
        }
    }

    fn sample(&mut self, k: u64, t: f64, meas: &Measurement, servo: &Servo) -> Setpoint {
        self.playback.advance(k);
        let h = u64::from(self.planner.spec.interval);
        if k % h == 0 {
            self.snap.k = k;
            self.snap.t = t;
            realign(&self.planner.spec, meas, servo, &mut self.snap.x);
            self.snap.tau_prev = servo.last_command();
            self.playback.commit(k, h as usize, &mut self.snap);
            let limits = Limits::generations(self.generations);
            let status = self.planner.plan(&self.snap, &limits, &mut self.scratch);
            self.status = Some(status);
            self.playback.install(&mut self.scratch, k);
        }
        let v = self.playback.value_at(k);
        self.playback.applied(v);
        Setpoint::Values(v)
    }

    fn columns(&self) -> Vec<String> {
        let mut c = vec![
            "alpha".to_string(),
            "cost".to_string(),
            "generations".to_string(),
        ];
        if self.inputs == 1 {
            c.push("setpoint".into());
        } else {
            c.extend((1..=self.inputs).map(|i| format!("setpoint{i}")));
        }
        c
    }

    fn values(&self, row: &mut Row) {
        status_values(self.status, &self.playback.last()[..self.inputs], row);
    }
}
