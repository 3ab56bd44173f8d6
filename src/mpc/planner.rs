//! One interval's planning (section 6.2.1, Note 3 and experiments.md): from the
//! realignment [`Snapshot`] taken at a T_c = H·T_s boundary, plan around the H committed
//! samples (`extend` or `pinned`), run the optimizer, and write the best sequence into a
//! [`Schedule`]. Where the planning runs (inline on the virtual clock, or on the daemon's
//! optimizer thread) is the business of [`super::receding`].
//!
//! Invariant: after [`Planner::new`], [`Planner::plan`] never allocates.

use evompc_drivers::{Measurement, MAX_AXES};

use super::islands::Islands;
use super::problem::{Output, Problem, ProblemError, Start};
use super::search::{Limits, Optimizer, Status};
use super::{FeedbackKind, HorizonKind, MpcSpec, RealignSource};
use crate::servo::{Servo, VelocitySource};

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
    /// Monotonic time (ns) by which a plan must be handed back, for a planner that runs
    /// on the wall clock; `None` on the virtual clock, where K generations bound the
    /// search. Each snapshot carries its own, so no clock origin is shared between runs.
    pub deadline_ns: Option<i64>,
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
            deadline_ns: None,
        }
    }
}

/// Most samples a commitment (H) may span.
pub const MAX_COMMIT: usize = 64;

/// Takes the realignment snapshot: the model state from the measurement, the servo's
/// filters and commanded references, as `spec.realign` says. A state with no value
/// this boundary (one that is predicted, or estimated while the estimator has no trusted
/// value and nothing measures it) is NaN: the planner keeps its own prediction there.
pub fn realign(spec: &MpcSpec, meas: &Measurement, servo: &Servo, x: &mut [f64]) {
    let l = &spec.layout;
    for (s, src) in spec.realign.iter().enumerate() {
        let (coord, is_rate) = match (l.channel_of(s), l.rate_channel(s)) {
            (Some(c), _) => (c, false),
            (None, Some(c)) => (c, true),
            (None, None) => {
                x[s] = match src {
                    RealignSource::Estimator(i) => servo.estimate(*i).unwrap_or(f64::NAN),
                    _ => f64::NAN,
                };
                continue;
            }
        };
        if coord >= meas.channels {
            x[s] = f64::NAN;
            continue;
        }
        x[s] = match (src, is_rate) {
            (RealignSource::Measured, false) => meas.pos[coord],
            (RealignSource::Measured, true) => servo.rate(meas, coord, VelocitySource::Measured),
            (RealignSource::Filter, _) => servo.filtered_rates()[coord],
            (RealignSource::Estimator(i), rate) => match (servo.estimate(*i), rate) {
                (Some(v), _) => v,
                (None, true) => servo.filtered_rates()[coord],
                (None, false) => meas.pos[coord],
            },
            (RealignSource::Reference, rate) => {
                let (r, r_dot) = servo.reference_of_channel(coord);
                if rate {
                    r_dot
                } else {
                    r
                }
            }
            (RealignSource::Predicted, _) => f64::NAN,
        };
    }
}

/// The optimizer `[mpc]` asks for, as islands when `threads` > 1.
fn configured(
    spec: &MpcSpec,
    problem: &Problem,
    start: &Start,
    seed: u64,
    ts: f64,
) -> Result<Box<dyn Optimizer>, ProblemError> {
    let settings = &spec.optimizer.settings;
    if spec.threads == 1 {
        return settings.build(problem, seed);
    }
    if let Some(why) = spec.optimizer.islands_refused() {
        return Err(ProblemError(why));
    }
    let members = (0..spec.threads)
        .map(|i| settings.build(problem, island_seed(seed, i)))
        .collect::<Result<Vec<_>, _>>()?;
    let problems = (1..spec.threads)
        .map(|_| spec.problem(ts))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Box::new(
        Islands::new(members, problems, start).map_err(ProblemError)?,
    ))
}

/// Builds an optimizer for a problem (see [`Planner::with_optimizer`]).
pub type OptimizerFactory = Box<dyn FnOnce(&Problem) -> Box<dyn Optimizer> + Send>;

/// Island `i`'s seed: island 0 keeps the run's, so one island is the plain optimizer.
fn island_seed(seed: u64, i: usize) -> u64 {
    seed.wrapping_add((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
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
        Self::build(spec, ts, seed, None)
    }

    /// A planner whose optimizer `make` builds for the problem instead of `[mpc]
    /// optimizer`: a peer method (tests/benches/peer.rs runs PANOC this way) in the same
    /// loop, on the same clock.
    pub fn with_optimizer(
        spec: &MpcSpec,
        ts: f64,
        make: OptimizerFactory,
    ) -> Result<Self, ProblemError> {
        Self::build(spec, ts, 0, Some(make))
    }

    fn build(
        spec: &MpcSpec,
        ts: f64,
        seed: u64,
        make: Option<OptimizerFactory>,
    ) -> Result<Self, ProblemError> {
        let model = spec.model.clone();
        if model.state_dim() > 2 * MAX_AXES || spec.interval as usize > MAX_COMMIT {
            return Err(ProblemError(format!(
                "at most {} states and H <= {MAX_COMMIT} are supported",
                2 * MAX_AXES
            )));
        }
        let n = model.state_dim();
        let outputs = model.output_names().len();
        let m = model.input_dim();
        let problem = spec.problem(ts)?;
        let tracks = spec.cost.track.len();
        let start = Start {
            x: vec![0.0; n],
            u_prev: vec![0.0; m],
            t: 0.0,
            tau_prev: vec![0.0; m],
            output_offset: vec![0.0; tracks],
        };
        let opt = match make {
            Some(f) => f(&problem),
            None => configured(spec, &problem, &start, seed, ts)?,
        };
        Ok(Planner {
            start,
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

    /// Gives the optimizer's helper threads (islands) the calling thread's priority and
    /// CPUs; call once from the thread that will plan.
    pub fn place_helpers(&mut self) -> Vec<Result<String, String>> {
        self.opt.place_helpers()
    }

    /// The spec.
    pub fn spec(&self) -> &MpcSpec {
        &self.spec
    }

    /// Takes the tunable numbers of `spec` (the same `[mpc]` with other cost weights,
    /// references or σ) for the searches from now on: the operator's
    /// console retunes between two intervals. The cost's terms keep their shape, so
    /// nothing is allocated.
    pub fn retune(&mut self, spec: &MpcSpec) {
        // The deadline margin stays the file's here: the snapshots' deadlines are
        // computed with it, and the optimizer thread moves them by the difference.
        self.spec.cost.clone_from(&spec.cost);
        self.problem.set_cost(&spec.cost);
        let sigma = spec.optimizer.settings.sigma();
        self.spec.optimizer.settings.set_sigma(sigma);
        self.opt.retune(&spec.cost, sigma);
    }

    /// Puts the committed samples back into the plan where the optimizer holds them
    /// otherwise, and re-projects the rest. An optimizer on a grid (the EA's genes, also
    /// inside the memetic optimizer) holds a committed increment off its grid rounded to
    /// the nearest level, and repairs its free samples against that path: the published
    /// inputs then crossed an amplitude bound by up to half a level (the arm's u1 at
    /// −10.0005 N·m). On-grid commitments, the EA's own, come back within rounding and
    /// are left alone, bit for bit.
    fn restore_committed(&mut self, pinned: usize) {
        let h = pinned;
        let mut off_grid = false;
        for i in 0..self.problem.inputs() {
            let off = self.problem.offset(i);
            for j in 0..h {
                let (held, committed) = (self.du[off + j], self.committed_du[i * h + j]);
                off_grid |= (held - committed).abs() > 1e-9 * committed.abs().max(1.0);
            }
        }
        if !off_grid {
            return;
        }
        for i in 0..self.problem.inputs() {
            let off = self.problem.offset(i);
            for j in 0..h {
                self.du[off + j] = self.committed_du[i * h + j];
            }
        }
        self.problem
            .project(&mut self.du, &self.start.u_prev, pinned);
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
                // A state without a value this boundary keeps the prediction the last
                // plan made for it (the committed samples carried it here).
                for (x, &v) in self.start.x.iter_mut().zip(&snap.x[..n]) {
                    if v.is_finite() {
                        *x = v;
                    }
                }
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
        if pinned > 0 {
            self.restore_committed(pinned);
        }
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
            for (x, &v) in self.parallel.x.iter_mut().zip(&snap.x[..n]) {
                if v.is_finite() {
                    *x = v;
                }
            }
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
