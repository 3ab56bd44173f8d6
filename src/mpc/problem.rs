//! The MPC problem, independent of the optimizer: a prediction model (optionally closed by
//! the inner loop, sampled at T_s and held, as the reference shaper needs), decision
//! blocks (one per input: ΔU±, U±, L, N_u), and a cost built from terms.
//!
//! Invariant: a [`Problem`] owns every buffer a rollout needs, allocated in
//! [`Problem::new`]; [`Problem::rollout`] never allocates.

use evompc_model::integrate::{rk4_step_fixed, substeps};
use evompc_model::lanes::{rk4_step_lanes, LaneModel, Lanes, LANES};
use evompc_model::{Builtin, Model, Rk4, Rk4Vjp};

use crate::servo::{saturate, PdSpec};
use crate::task::rectangle;

/// One decision block: the increments of one input over its horizon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputBlock {
    /// Samples in the block, N_u.
    pub horizon: usize,
    /// Smallest increment per sample, ΔU⁻.
    pub du_min: f64,
    /// Largest increment per sample, ΔU⁺.
    pub du_max: f64,
    /// Amplitude bounds U⁻, U⁺ (eq. 14/17), if any.
    pub u_bounds: Option<(f64, f64)>,
    /// Quantisation L: genes are integers 0..=L.
    pub levels: u32,
}

impl InputBlock {
    /// Increment resolution Δ_U = |ΔU⁺ − ΔU⁻| / L.
    pub fn resolution(&self) -> f64 {
        (self.du_max - self.du_min).abs() / f64::from(self.levels)
    }
    /// The gene that decodes to the increment closest to zero (L0); L/2 for symmetric
    /// bounds, as the chapter assumes.
    pub fn zero_gene(&self) -> i32 {
        let g = (-self.du_min / self.resolution()).round();
        g.clamp(0.0, f64::from(self.levels)) as i32
    }
    /// Decodes a gene (eq. 9/12).
    #[inline]
    pub fn decode(&self, gene: i32) -> f64 {
        self.du_min + self.resolution() * f64::from(gene)
    }
}

/// What a tracked output is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    /// A model state by index.
    State(usize),
    /// A derived model output by index (e.g. the arm's tip x, y).
    Derived(usize),
}

/// What a tracked output should follow.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference {
    /// A constant.
    Constant(f64),
    /// The x coordinate of plant 2's rectangle at the sample's absolute time.
    RectangleX,
    /// The y coordinate of plant 2's rectangle.
    RectangleY,
}

impl Reference {
    /// The reference at absolute time `t`.
    #[inline]
    pub fn at(&self, t: f64) -> f64 {
        match *self {
            Reference::Constant(c) => c,
            Reference::RectangleX => rectangle(t).0,
            Reference::RectangleY => rectangle(t).1,
        }
    }
}

/// How an error is weighed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Norm {
    /// |e| (the chapter's choice throughout).
    Abs,
    /// e² (eq. 1).
    Square,
}

impl Norm {
    #[inline]
    fn apply(self, e: f64) -> f64 {
        match self {
            Norm::Abs => e.abs(),
            Norm::Square => e * e,
        }
    }
}

/// d‖e‖/de: sign(e) for |e| (0 at the kink; e/δ within `width` δ of it), 2e for e².
#[inline]
fn norm_slope(norm: Norm, e: f64, width: f64) -> f64 {
    match norm {
        Norm::Abs if width > 0.0 => (e / width).clamp(-1.0, 1.0),
        Norm::Abs if e > 0.0 => 1.0,
        Norm::Abs if e < 0.0 => -1.0,
        Norm::Abs => 0.0,
        Norm::Square => 2.0 * e,
    }
}

/// α_i Σ_j ‖ŷ_i − r_i‖.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackTerm {
    /// The output.
    pub output: Output,
    /// Its reference.
    pub reference: Reference,
    /// Weight α_i.
    pub weight: f64,
    /// Norm.
    pub norm: Norm,
    /// Whether the error is wrapped to (−π, π] (a periodic state of the model).
    pub wrap: bool,
}

/// β_i Σ_j ‖Δu_i‖.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IncrementTerm {
    /// The decision block.
    pub input: usize,
    /// Weight β_i.
    pub weight: f64,
    /// Norm.
    pub norm: Norm,
}

/// γ_i Σ_j max(h_i, 0) with h_i = |x_state| − bound (eq. 23 / 35).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PenaltyTerm {
    /// Model state index.
    pub state: usize,
    /// Bound on its magnitude.
    pub bound: f64,
    /// Weight γ_i.
    pub weight: f64,
}

/// The cost J = Σ tracking + Σ increments + J1.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cost {
    /// Tracking terms.
    pub track: Vec<TrackTerm>,
    /// Increment terms.
    pub increments: Vec<IncrementTerm>,
    /// State-constraint penalties.
    pub penalties: Vec<PenaltyTerm>,
    /// First prediction sample j that the sums include (0 for the beam's Σ_{j=0}, 1 for
    /// the robot's Σ_{j=1}).
    pub from: usize,
}

/// The inner loop inside the prediction (reference shaper): the PD laws on the model's
/// own states, sampled at T_s and held, then amplitude and rate saturation.
#[derive(Debug, Clone, PartialEq)]
pub struct InnerPrediction {
    /// One PD per model input.
    pub pd: Vec<PdSpec>,
    /// |τ_i| bounds.
    pub torque_limit: Vec<f64>,
    /// |Δτ_i| bounds per T_s.
    pub step_limit: Vec<f64>,
}

/// The result of one rollout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation {
    /// Total cost J.
    pub cost: f64,
    /// Ē*: mean absolute tracking error over the cost's samples (eq. 16), unweighted.
    pub mean_abs_error: f64,
}

/// Where a prediction starts.
#[derive(Debug, Clone, PartialEq)]
pub struct Start {
    /// Model state at the first decision sample.
    pub x: Vec<f64>,
    /// Absolute input applied just before it (the base of eq. 10).
    pub u_prev: Vec<f64>,
    /// Absolute time of the first decision sample (s).
    pub t: f64,
    /// Previous inner-loop torques (for the predicted rate saturation).
    pub tau_prev: Vec<f64>,
    /// Output-error correction e(k) of eq. 21, one per tracking term (zeros if off).
    pub output_offset: Vec<f64>,
}

/// The prediction model with its integrator and the inner loop closed around it.
#[derive(Debug)]
struct Predictor {
    model: Box<dyn Model>,
    /// The same model by value when it is a built-in one: the rollouts' RK4 stages then
    /// call it directly, on a fixed-size state, instead of through the box.
    builtin: Option<Builtin>,
    rk: Rk4,
    substep: f64,
    ts: f64,
    /// RK4 sub-steps per T_s and their length, as `Rk4::advance` would derive them.
    steps: usize,
    h: f64,
    inner: Option<InnerPrediction>,
    model_in: Vec<f64>,
}

/// `steps` RK4 steps of `h` on a 4-state model of known type: the arithmetic of
/// `Rk4::advance`, so a rollout gives the same bits either way.
#[inline]
fn advance_fixed<M: Model>(m: &M, x: &mut [f64], u: &[f64], steps: usize, h: f64) {
    let x: &mut [f64; 4] = x.try_into().expect("built-in models have 4 states");
    for _ in 0..steps {
        rk4_step_fixed(m, x, u, h);
    }
}

/// `steps` RK4 steps of `h` on every lane: [`advance_fixed`] batched.
#[inline]
fn advance_lanes<M: LaneModel>(m: &M, x: &mut [Lanes; 4], u: &Lanes, steps: usize, h: f64) {
    for _ in 0..steps {
        rk4_step_lanes(m, x, u, h);
    }
}

impl InnerPrediction {
    /// Input `i`'s torque from setpoint `sp`, the model state `x` (positions then rates,
    /// `dof` each) and the previous torque: the PD on the model's own rates (it has no
    /// sensor noise), held within the rate and amplitude limits; and which piece of
    /// that saturation is in force.
    #[inline]
    fn torque(&self, i: usize, sp: f64, x: &[f64], tau_prev: f64, dof: usize) -> (f64, Piece) {
        let pd = &self.pd[i];
        let raw = pd.kp * (sp - x[pd.channel]) - pd.kd * x[dof + pd.channel];
        let stepped = saturate(
            raw,
            tau_prev - self.step_limit[i],
            tau_prev + self.step_limit[i],
        );
        let t = saturate(stepped, -self.torque_limit[i], self.torque_limit[i]);
        let piece = if t != stepped {
            Piece::Amplitude
        } else if stepped != raw {
            Piece::Rate
        } else {
            Piece::Law
        };
        (t, piece)
    }
}

impl Predictor {
    /// Whether [`Predictor::advance_batch`] can run: a built-in beam (one input, four
    /// states) with or without the inner loop.
    fn batchable(&self) -> bool {
        matches!(
            self.builtin,
            Some(Builtin::BeamReduced(_)) | Some(Builtin::Beam(_))
        )
    }

    /// [`Predictor::advance`] on [`LANES`] states at once (one input per lane).
    fn advance_batch(&self, x: &mut [Lanes; 4], sp: &Lanes, tau: &mut Lanes) {
        let mut u = *sp;
        if let Some(inner) = &self.inner {
            let (pd, dof) = (&inner.pd[0], self.model.dof());
            for l in 0..LANES {
                let raw = pd.kp * (sp[l] - x[pd.channel][l]) - pd.kd * x[dof + pd.channel][l];
                let stepped = saturate(
                    raw,
                    tau[l] - inner.step_limit[0],
                    tau[l] + inner.step_limit[0],
                );
                let t = saturate(stepped, -inner.torque_limit[0], inner.torque_limit[0]);
                tau[l] = t;
                u[l] = t;
            }
        }
        match &self.builtin {
            Some(Builtin::BeamReduced(m)) => advance_lanes(m, x, &u, self.steps, self.h),
            Some(Builtin::Beam(m)) => advance_lanes(m, x, &u, self.steps, self.h),
            // Refused by `batchable`.
            _ => {}
        }
    }

    /// Advances `x` one T_s under setpoint `sp` (the model input, or the inner loop's
    /// reference); `tau` carries the inner loop's last torques for its rate limit.
    fn advance(&mut self, x: &mut [f64], sp: &[f64], tau: &mut [f64]) {
        match &self.inner {
            None => self.model_in.copy_from_slice(sp),
            Some(inner) => {
                let dof = self.model.dof();
                for i in 0..inner.pd.len() {
                    let (t, _) = inner.torque(i, sp[i], x, tau[i], dof);
                    tau[i] = t;
                    self.model_in[i] = t;
                }
            }
        }
        let (u, steps, h) = (&self.model_in[..], self.steps, self.h);
        match &self.builtin {
            Some(Builtin::BeamReduced(m)) => advance_fixed(m, x, u, steps, h),
            Some(Builtin::Beam(m)) => advance_fixed(m, x, u, steps, h),
            Some(Builtin::Arm(m)) => advance_fixed(m, x, u, steps, h),
            None => {
                self.rk
                    .advance(self.model.as_ref(), x, u, self.ts, self.substep);
            }
        }
    }
}

/// The MPC problem.
#[derive(Debug)]
pub struct Problem {
    pred: Predictor,
    blocks: Vec<InputBlock>,
    offsets: Vec<usize>,
    cost: Cost,
    // Scratch, allocated once.
    x: Vec<f64>,
    u: Vec<f64>,
    tau: Vec<f64>,
    y: Vec<f64>,
    du: Vec<f64>,
    /// [`LANES`] decoded chromosomes, lane after lane, for [`Problem::rollout_batch`].
    du_lanes: Vec<f64>,
    /// Whether the EA evaluates in batches (`[mpc] batch`, where the model allows).
    batch: bool,
    /// Reverse mode's scratch, where the model has a vector–Jacobian product.
    adjoint: Option<Adjoint>,
    /// The current gradient's smoothing width of |e| (0: the subgradient).
    kink_width: f64,
}

/// What [`Problem::gradient`] keeps between its forward and backward passes, sized once.
#[derive(Debug)]
struct Adjoint {
    rk: Rk4Vjp,
    /// The state at the start of every RK4 sub-step, and after the last.
    traj: Vec<f64>,
    /// The model's input over each sample.
    model_in: Vec<f64>,
    /// Per sample and input, which piece of the inner loop's saturations was in force.
    piece: Vec<Piece>,
    /// ∂J/∂u(j), the absolute inputs, per sample.
    du_of_u: Vec<f64>,
    lx: Vec<f64>,
    lmin: Vec<f64>,
    ltau: Vec<f64>,
    ly: Vec<f64>,
}

/// The piece of the predicted inner loop's saturated PD in force (its subgradient).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Piece {
    /// The PD's own value.
    Law,
    /// Held to the previous torque ± the rate limit.
    Rate,
    /// At the amplitude limit.
    Amplitude,
}

/// A problem that cannot be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("MPC problem: {0}")]
pub struct ProblemError(pub String);

impl Problem {
    /// Sets up a problem; checks dimensions once so rollouts need not.
    pub fn new(
        model: Box<dyn Model>,
        substep: f64,
        ts: f64,
        blocks: Vec<InputBlock>,
        cost: Cost,
        inner: Option<InnerPrediction>,
    ) -> Result<Self, ProblemError> {
        let n_in = model.input_dim();
        if blocks.is_empty() {
            return Err(ProblemError("no decision blocks".into()));
        }
        if inner.is_none() && blocks.len() != n_in {
            return Err(ProblemError(format!(
                "{} decision blocks for a model with {n_in} inputs",
                blocks.len()
            )));
        }
        if let Some(inner) = &inner {
            if inner.pd.len() != n_in || blocks.len() != n_in {
                return Err(ProblemError(format!(
                    "the inner loop needs one PD and one block per model input ({n_in})"
                )));
            }
        }
        let h = blocks[0].horizon;
        if blocks.iter().any(|b| b.horizon != h || b.horizon == 0) {
            return Err(ProblemError(
                "all blocks need the same horizon N_u > 0".into(),
            ));
        }
        if blocks.iter().any(|b| b.levels < 2 || b.du_max <= b.du_min) {
            return Err(ProblemError("each block needs L >= 2 and ΔU⁻ < ΔU⁺".into()));
        }
        let n = model.state_dim();
        for t in &cost.track {
            let ok = match t.output {
                Output::State(i) => i < n,
                Output::Derived(i) => i < model.output_names().len(),
            };
            if !ok {
                return Err(ProblemError("tracked output outside the model".into()));
            }
        }
        if cost.penalties.iter().any(|p| p.state >= n)
            || cost.increments.iter().any(|t| t.input >= blocks.len())
        {
            return Err(ProblemError(
                "penalty or increment term outside the model".into(),
            ));
        }
        let mut offsets = Vec::with_capacity(blocks.len());
        let mut acc = 0;
        for b in &blocks {
            offsets.push(acc);
            acc += b.horizon;
        }
        let outputs = model.output_names().len();
        Ok(Problem {
            pred: Predictor {
                rk: Rk4::for_model(model.as_ref()),
                model_in: vec![0.0; n_in],
                builtin: model.builtin().filter(|_| model.state_dim() == 4),
                model,
                substep,
                ts,
                steps: substeps(ts, substep),
                h: ts / substeps(ts, substep).max(1) as f64,
                inner,
            },
            x: vec![0.0; n],
            u: vec![0.0; blocks.len()],
            tau: vec![0.0; n_in],
            y: vec![0.0; outputs],
            du: vec![0.0; acc],
            du_lanes: vec![0.0; LANES * acc],
            batch: false,
            adjoint: None,
            kink_width: 0.0,
            blocks,
            offsets,
            cost,
        }
        .with_adjoint())
    }

    /// Reverse mode's scratch, if the model (and, for a tracked derived output, its
    /// outputs) has vector–Jacobian products: probed once on a zero state.
    fn with_adjoint(mut self) -> Self {
        let model = self.pred.model.as_ref();
        let (n, m) = (model.state_dim(), model.input_dim());
        let (zx, zu) = (vec![0.0; n], vec![0.0; m]);
        let (mut gx, mut gu) = (vec![0.0; n], vec![0.0; m]);
        let mut ok = model.derivative_vjp(&zx, &zu, &zx, &mut gx, &mut gu);
        if self
            .cost
            .track
            .iter()
            .any(|t| matches!(t.output, Output::Derived(_)))
        {
            let zy = vec![0.0; model.output_names().len()];
            ok &= model.outputs_vjp(&zx, &zy, &mut gx);
        }
        if ok {
            let (h, steps) = (self.horizon(), self.pred.steps.max(1));
            self.adjoint = Some(Adjoint {
                rk: Rk4Vjp::new(n),
                traj: vec![0.0; (h * steps + 1) * n],
                model_in: vec![0.0; h * m],
                piece: vec![Piece::Law; h * m],
                du_of_u: vec![0.0; h * self.blocks.len()],
                lx: vec![0.0; n],
                lmin: vec![0.0; m],
                ltau: vec![0.0; m],
                ly: vec![0.0; model.output_names().len()],
            });
        }
        self
    }

    /// Whether [`Problem::gradient`] is exact (reverse mode through the model's
    /// vector–Jacobian products) rather than unavailable.
    pub fn has_exact_gradient(&self) -> bool {
        self.adjoint.is_some()
    }

    /// Whether rollouts can be batched ([`Problem::rollout_batch`]): a built-in beam
    /// model (one input) and tracked outputs that are model states.
    pub fn batchable(&self) -> bool {
        self.pred.batchable()
            && self.blocks.len() == 1
            && self
                .cost
                .track
                .iter()
                .all(|t| matches!(t.output, Output::State(_)))
    }

    /// Asks the EA to evaluate in batches of [`LANES`] (`[mpc] batch`); it does where
    /// [`Problem::batchable`] holds.
    pub fn set_batch(&mut self, on: bool) {
        self.batch = on;
    }

    /// Whether the EA evaluates in batches.
    pub fn batched(&self) -> bool {
        self.batch && self.batchable()
    }

    /// The decision blocks.
    pub fn blocks(&self) -> &[InputBlock] {
        &self.blocks
    }
    /// Total genes of a chromosome.
    pub fn genes(&self) -> usize {
        self.blocks.iter().map(|b| b.horizon).sum()
    }
    /// Samples per block, N_u.
    pub fn horizon(&self) -> usize {
        self.blocks[0].horizon
    }
    /// Offset of block `i`'s genes in a chromosome (eq. 11).
    pub fn offset(&self, i: usize) -> usize {
        self.offsets[i]
    }
    /// The sample period T_s.
    pub fn sample_period(&self) -> f64 {
        self.pred.ts
    }
    /// The prediction model.
    pub fn model(&self) -> &dyn Model {
        self.pred.model.as_ref()
    }
    /// Replaces the cost's numbers (weights, references) with those of `cost`, which
    /// has the same terms (a retuning from the console).
    pub fn set_cost(&mut self, cost: &Cost) {
        // `clone_from` keeps the vectors' buffers: same terms, new numbers, no allocation.
        self.cost.clone_from(cost);
    }

    /// The cost terms.
    pub fn cost(&self) -> &Cost {
        &self.cost
    }
    /// Number of model inputs (= blocks).
    pub fn inputs(&self) -> usize {
        self.blocks.len()
    }

    /// Applies the thresholds of eq. 13-14 (16-17) in place: genes clipped to 0..=L, then
    /// each gene lowered or raised so the accumulated input stays inside U±, starting from
    /// `u_prev`. Genes before `pinned` are left as they are (they are committed).
    pub fn repair(&self, genes: &mut [i32], u_prev: &[f64], pinned: usize) {
        for (i, b) in self.blocks.iter().enumerate() {
            let off = self.offsets[i];
            let res = b.resolution();
            let l0 = b.zero_gene();
            let mut u = u_prev[i];
            for j in 0..b.horizon {
                let g = &mut genes[off + j];
                if j >= pinned {
                    *g = (*g).clamp(0, b.levels as i32);
                    if let Some((lo, hi)) = b.u_bounds {
                        let du = b.decode(*g);
                        // eq. 14: int() truncates toward zero, which keeps u inside.
                        if u + du > hi {
                            *g = l0 + ((hi - u) / res) as i32;
                        } else if u + du < lo {
                            *g = l0 + ((lo - u) / res) as i32;
                        }
                        *g = (*g).clamp(0, b.levels as i32);
                    }
                }
                u += b.decode(*g);
            }
        }
    }

    /// Decodes a chromosome into absolute inputs, `out[j * inputs + i]` = u_i(j).
    pub fn decode_into(&self, genes: &[i32], u_prev: &[f64], out: &mut [f64]) {
        let m = self.blocks.len();
        for (i, b) in self.blocks.iter().enumerate() {
            let mut u = u_prev[i];
            for j in 0..b.horizon {
                u += b.decode(genes[self.offsets[i] + j]);
                out[j * m + i] = u;
            }
        }
    }

    /// Predicts `x` forward through already-committed absolute setpoints (row-major,
    /// `inputs` per sample), updating `start` in place: its state, base input, time and
    /// inner torques then describe the first sample after the commitment.
    pub fn predict_committed(&mut self, start: &mut Start, committed: &[f64]) {
        let m = self.blocks.len();
        for sp in committed.chunks_exact(m) {
            self.pred.advance(&mut start.x, sp, &mut start.tau_prev);
            start.u_prev.copy_from_slice(sp);
            start.t += self.pred.ts;
        }
    }

    /// Projects continuous increments onto the feasible set in place, sample by sample:
    /// ΔU⁻ ≤ Δu ≤ ΔU⁺ and U⁻ ≤ u ≤ U⁺ (the gradient baseline's projection; the same
    /// bounds the EA's thresholds enforce). The first `pinned` samples are left alone.
    pub fn project(&self, du: &mut [f64], u_prev: &[f64], pinned: usize) {
        for (i, b) in self.blocks.iter().enumerate() {
            let off = self.offsets[i];
            let mut u = u_prev[i];
            for j in 0..b.horizon {
                let d = &mut du[off + j];
                if j >= pinned {
                    let (mut lo, mut hi) = (b.du_min, b.du_max);
                    if let Some((ulo, uhi)) = b.u_bounds {
                        lo = lo.max(ulo - u);
                        hi = hi.min(uhi - u);
                    }
                    // If u is already outside U± the rate bound wins: move back toward it.
                    *d = if lo <= hi {
                        d.clamp(lo, hi)
                    } else {
                        d.clamp(b.du_min, b.du_max)
                    };
                }
                u += *d;
            }
        }
    }

    /// Evaluates one chromosome from `start`; if `trace` is given, writes every predicted
    /// state (N_u + 1 rows of the state dimension) into it. Never allocates.
    pub fn rollout(
        &mut self,
        genes: &[i32],
        start: &Start,
        trace: Option<&mut [f64]>,
    ) -> Evaluation {
        let mut du = std::mem::take(&mut self.du);
        for (i, b) in self.blocks.iter().enumerate() {
            let off = self.offsets[i];
            for j in 0..b.horizon {
                du[off + j] = b.decode(genes[off + j]);
            }
        }
        let ev = self.rollout_increments(&du, start, trace);
        self.du = du;
        ev
    }

    /// Evaluates a sequence of increments Δu (block after block) from `start`.
    pub fn rollout_increments(
        &mut self,
        du_all: &[f64],
        start: &Start,
        mut trace: Option<&mut [f64]>,
    ) -> Evaluation {
        let n = self.x.len();
        let m = self.blocks.len();
        self.x.copy_from_slice(&start.x);
        self.u.copy_from_slice(&start.u_prev);
        self.tau.copy_from_slice(&start.tau_prev);
        let horizon = self.horizon();
        let mut track = 0.0;
        let mut err_sum = 0.0;
        let mut err_count = 0usize;
        let mut penalty = 0.0;
        let mut increments = 0.0;
        for j in 0..=horizon {
            if j > 0 {
                for i in 0..m {
                    let du = du_all[self.offsets[i] + j - 1];
                    self.u[i] += du;
                    for t in &self.cost.increments {
                        if t.input == i {
                            increments += t.weight * t.norm.apply(du);
                        }
                    }
                }
                self.pred.advance(&mut self.x, &self.u, &mut self.tau);
            }
            if let Some(tr) = trace.as_deref_mut() {
                tr[j * n..(j + 1) * n].copy_from_slice(&self.x);
            }
            if j < self.cost.from {
                continue;
            }
            if !self.y.is_empty() {
                self.pred.model.outputs(&self.x, &mut self.y);
            }
            let t = start.t + j as f64 * self.pred.ts;
            for (k, term) in self.cost.track.iter().enumerate() {
                let e = self.error(term, k, &self.x, start, t);
                track += term.weight * term.norm.apply(e);
                err_sum += e.abs();
                err_count += 1;
            }
            for p in &self.cost.penalties {
                penalty += p.weight * (self.x[p.state].abs() - p.bound).max(0.0);
            }
        }
        let mut cost = track + increments + penalty;
        // A diverged prediction must rank last, never first (NaN compares as unordered).
        if !cost.is_finite() {
            cost = f64::INFINITY;
        }
        Evaluation {
            cost,
            mean_abs_error: if err_count > 0 {
                err_sum / err_count as f64
            } else {
                0.0
            },
        }
    }

    /// J of the increments `du_all` (block after block) from `start`, and its gradient
    /// ∂J/∂Δu into `grad` by reverse mode: one forward pass that keeps every RK4
    /// sub-step's state, then one backward pass through the cost terms, the RK4 stages
    /// (the model's vector–Jacobian products), the predicted inner loop and the
    /// accumulation u(j) = u(j−1) + Δu(j). At a kink (|e| = 0, a penalty's bound, a
    /// saturation's corner, a friction sign) it takes one one-sided derivative, a
    /// subgradient. `None` if the model has no vector–Jacobian product
    /// ([`Problem::has_exact_gradient`]). Never allocates.
    pub fn gradient(
        &mut self,
        du_all: &[f64],
        start: &Start,
        grad: &mut [f64],
    ) -> Option<Evaluation> {
        self.gradient_smoothed(du_all, start, grad, 0.0)
    }

    /// [`Problem::gradient`] with the tracking terms' |e| rounded off for the derivative
    /// only: within δ = `smoothing` × Ē* of zero the slope is e/δ (Huber's), so that at
    /// an optimum of |·| terms, where many errors sit on their kinks, the direction still
    /// descends. The evaluation returned is the true cost's.
    pub fn gradient_smoothed(
        &mut self,
        du_all: &[f64],
        start: &Start,
        grad: &mut [f64],
        smoothing: f64,
    ) -> Option<Evaluation> {
        let mut adj = self.adjoint.take()?;
        let ev = self.gradient_with(&mut adj, du_all, start, grad, smoothing);
        self.adjoint = Some(adj);
        Some(ev)
    }

    fn gradient_with(
        &mut self,
        adj: &mut Adjoint,
        du_all: &[f64],
        start: &Start,
        grad: &mut [f64],
        smoothing: f64,
    ) -> Evaluation {
        let ev = self.forward_keep(adj, du_all, start);
        self.kink_width = smoothing * ev.mean_abs_error;
        grad.iter_mut().for_each(|g| *g = 0.0);
        if !ev.cost.is_finite() {
            return ev;
        }
        let (n, m) = (self.x.len(), self.blocks.len());
        let (horizon, steps, h) = (self.horizon(), self.pred.steps.max(1), self.pred.h);
        let dof = self.pred.model.dof();
        adj.lx.iter_mut().for_each(|v| *v = 0.0);
        adj.ltau.iter_mut().for_each(|v| *v = 0.0);
        for j in (1..=horizon).rev() {
            if j >= self.cost.from {
                let at = j * steps * n;
                let x = &adj.traj[at..at + n];
                self.cost_state_gradient(x, start, j, &mut adj.lx, &mut adj.ly);
            }
            adj.lmin.iter_mut().for_each(|v| *v = 0.0);
            let min = &adj.model_in[(j - 1) * m..j * m];
            for s in (0..steps).rev() {
                let at = ((j - 1) * steps + s) * n;
                adj.rk.step_back(
                    self.pred.model.as_ref(),
                    &adj.traj[at..at + n],
                    min,
                    h,
                    &mut adj.lx,
                    &mut adj.lmin,
                );
            }
            let lu = &mut adj.du_of_u[(j - 1) * m..j * m];
            match &self.pred.inner {
                None => lu.copy_from_slice(&adj.lmin),
                Some(inner) => {
                    // τ(j) = sat(PD(sp, x(j−1)), τ(j−1)); the next sample's rate limit reads
                    // τ(j) back, whose adjoint `ltau` carries.
                    for (i, pd) in inner.pd.iter().enumerate() {
                        let lt = adj.lmin[i] + adj.ltau[i];
                        let (lsp, lprev) = match adj.piece[(j - 1) * m + i] {
                            Piece::Law => {
                                adj.lx[pd.channel] -= pd.kp * lt;
                                adj.lx[dof + pd.channel] -= pd.kd * lt;
                                (pd.kp * lt, 0.0)
                            }
                            Piece::Rate => (0.0, lt),
                            Piece::Amplitude => (0.0, 0.0),
                        };
                        lu[i] = lsp;
                        adj.ltau[i] = lprev;
                    }
                }
            }
        }
        // u(j) = u_prev + Σ_{k ≤ j} Δu(k): ∂J/∂Δu(k) = Σ_{j ≥ k} ∂J/∂u(j), plus the
        // increment terms.
        for (i, b) in self.blocks.iter().enumerate() {
            let off = self.offsets[i];
            let mut suffix = 0.0;
            for j in (0..b.horizon).rev() {
                suffix += adj.du_of_u[j * m + i];
                let du = du_all[off + j];
                let mut g = suffix;
                for t in self.cost.increments.iter().filter(|t| t.input == i) {
                    g += t.weight * norm_slope(t.norm, du, 0.0);
                }
                grad[off + j] = g;
            }
        }
        ev
    }

    /// [`Problem::rollout_increments`]'s J, keeping what the backward pass needs.
    fn forward_keep(&mut self, adj: &mut Adjoint, du_all: &[f64], start: &Start) -> Evaluation {
        let (n, m) = (self.x.len(), self.blocks.len());
        let (horizon, steps, h) = (self.horizon(), self.pred.steps.max(1), self.pred.h);
        self.x.copy_from_slice(&start.x);
        self.u.copy_from_slice(&start.u_prev);
        self.tau.copy_from_slice(&start.tau_prev);
        adj.traj[..n].copy_from_slice(&self.x);
        let mut cost = 0.0;
        let mut err = (0.0, 0usize);
        if self.cost.from == 0 {
            cost += self.cost_at(&start.x, start, 0, &mut err);
        }
        for j in 1..=horizon {
            for i in 0..m {
                let du = du_all[self.offsets[i] + j - 1];
                self.u[i] += du;
                for t in self.cost.increments.iter().filter(|t| t.input == i) {
                    cost += t.weight * t.norm.apply(du);
                }
            }
            let min = &mut adj.model_in[(j - 1) * m..j * m];
            match &self.pred.inner {
                None => min.copy_from_slice(&self.u),
                Some(inner) => {
                    let dof = self.pred.model.dof();
                    for i in 0..inner.pd.len() {
                        let (t, piece) = inner.torque(i, self.u[i], &self.x, self.tau[i], dof);
                        adj.piece[(j - 1) * m + i] = piece;
                        self.tau[i] = t;
                        min[i] = t;
                    }
                }
            }
            for s in 0..steps {
                self.pred
                    .rk
                    .step(self.pred.model.as_ref(), &mut self.x, min, h);
                let at = ((j - 1) * steps + s + 1) * n;
                adj.traj[at..at + n].copy_from_slice(&self.x);
            }
            if j >= self.cost.from {
                let x = std::mem::take(&mut self.x);
                cost += self.cost_at(&x, start, j, &mut err);
                self.x = x;
            }
        }
        if !cost.is_finite() {
            cost = f64::INFINITY;
        }
        Evaluation {
            cost,
            mean_abs_error: if err.1 > 0 { err.0 / err.1 as f64 } else { 0.0 },
        }
    }

    /// The tracking and penalty terms at prediction sample `j`, state `x`; adds |e| to
    /// `err` for Ē*.
    fn cost_at(&mut self, x: &[f64], start: &Start, j: usize, err: &mut (f64, usize)) -> f64 {
        if !self.y.is_empty() {
            self.pred.model.outputs(x, &mut self.y);
        }
        let t = start.t + j as f64 * self.pred.ts;
        let mut c = 0.0;
        for (k, term) in self.cost.track.iter().enumerate() {
            let e = self.error(term, k, x, start, t);
            c += term.weight * term.norm.apply(e);
            err.0 += e.abs();
            err.1 += 1;
        }
        for p in &self.cost.penalties {
            c += p.weight * (x[p.state].abs() - p.bound).max(0.0);
        }
        c
    }

    /// A tracking term's error at state `x` (outputs in `self.y`), time `t`.
    fn error(&self, term: &TrackTerm, k: usize, x: &[f64], start: &Start, t: f64) -> f64 {
        let yv = match term.output {
            Output::State(i) => x[i],
            Output::Derived(i) => self.y[i],
        } + start.output_offset.get(k).copied().unwrap_or(0.0);
        let e = yv - term.reference.at(t);
        if term.wrap {
            evompc_model::wrap_angle(e)
        } else {
            e
        }
    }

    /// Adds ∂(tracking + penalties at sample j)/∂x to `lx`.
    fn cost_state_gradient(
        &mut self,
        x: &[f64],
        start: &Start,
        j: usize,
        lx: &mut [f64],
        ly: &mut [f64],
    ) {
        if !self.y.is_empty() {
            self.pred.model.outputs(x, &mut self.y);
        }
        let t = start.t + j as f64 * self.pred.ts;
        ly.iter_mut().for_each(|v| *v = 0.0);
        let mut derived = false;
        for (k, term) in self.cost.track.iter().enumerate() {
            // wrap() has slope 1 wherever it is continuous.
            let e = self.error(term, k, x, start, t);
            let slope = term.weight * norm_slope(term.norm, e, self.kink_width);
            match term.output {
                Output::State(i) => lx[i] += slope,
                Output::Derived(i) => {
                    ly[i] += slope;
                    derived = true;
                }
            }
        }
        if derived {
            self.pred.model.outputs_vjp(x, ly, lx);
        }
        for p in &self.cost.penalties {
            let v = x[p.state];
            if v.abs() > p.bound {
                lx[p.state] += p.weight * v.signum();
            }
        }
    }

    /// Evaluates `count` (1..=[`LANES`]) consecutive chromosomes of `genes` at once, one
    /// per lane, into `out[..count]`. The lanes do [`Problem::rollout`]'s arithmetic in its
    /// order, with the vectorised sin/cos of `evompc_model::lanes`: costs equal the scalar
    /// ones to about 1e-12 relative (tested). Needs [`Problem::batchable`]. Never allocates.
    pub fn rollout_batch(
        &mut self,
        genes: &[i32],
        count: usize,
        start: &Start,
        out: &mut [Evaluation],
    ) {
        debug_assert!(self.batchable() && (1..=LANES).contains(&count));
        let g = self.genes();
        let b = self.blocks[0];
        for l in 0..LANES {
            // Unused lanes repeat the first chromosome; their results are dropped.
            let src = if l < count { l } else { 0 };
            for j in 0..g {
                self.du_lanes[l * g + j] = b.decode(genes[src * g + j]);
            }
        }
        self.batch_lanes(count, start, out);
    }

    /// [`Problem::rollout_increments`] of `count` (1..=[`LANES`]) consecutive sequences of
    /// `du` at once: the gradient's finite differences batched. Needs
    /// [`Problem::batchable`]. Never allocates.
    pub fn rollout_increments_batch(
        &mut self,
        du: &[f64],
        count: usize,
        start: &Start,
        out: &mut [Evaluation],
    ) {
        debug_assert!(self.batchable() && (1..=LANES).contains(&count));
        let g = self.genes();
        for l in 0..LANES {
            let src = if l < count { l } else { 0 };
            self.du_lanes[l * g..(l + 1) * g].copy_from_slice(&du[src * g..(src + 1) * g]);
        }
        self.batch_lanes(count, start, out);
    }

    /// One increments sequence: through the lanes when batched, so that every rollout of
    /// a batched search takes the same arithmetic.
    pub fn rollout_increments_one(&mut self, du: &[f64], start: &Start) -> Evaluation {
        if !self.batched() {
            return self.rollout_increments(du, start, None);
        }
        let mut ev = [Evaluation {
            cost: 0.0,
            mean_abs_error: 0.0,
        }; 1];
        self.rollout_increments_batch(du, 1, start, &mut ev);
        ev[0]
    }

    /// The rollouts of the sequences in `du_lanes`, results of the first `count` lanes.
    fn batch_lanes(&mut self, count: usize, start: &Start, out: &mut [Evaluation]) {
        let g = self.genes();
        let mut x = [[0.0; LANES]; 4];
        for (s, xs) in x.iter_mut().enumerate() {
            *xs = [start.x[s]; LANES];
        }
        let mut u = [start.u_prev[0]; LANES];
        let mut tau = [start.tau_prev[0]; LANES];
        let z = [0.0; LANES];
        let (mut track, mut err_sum, mut penalty, mut increments) = (z, z, z, z);
        let mut err_count = 0usize;
        for j in 0..=g {
            if j > 0 {
                for l in 0..LANES {
                    let du = self.du_lanes[l * g + j - 1];
                    u[l] += du;
                    for t in &self.cost.increments {
                        increments[l] += t.weight * t.norm.apply(du);
                    }
                }
                self.pred.advance_batch(&mut x, &u, &mut tau);
            }
            if j < self.cost.from {
                continue;
            }
            let t = start.t + j as f64 * self.pred.ts;
            for (k, term) in self.cost.track.iter().enumerate() {
                let Output::State(i) = term.output else {
                    continue;
                };
                let off = start.output_offset.get(k).copied().unwrap_or(0.0);
                let r = term.reference.at(t);
                for l in 0..LANES {
                    let mut e = (x[i][l] + off) - r;
                    if term.wrap {
                        e = evompc_model::wrap_angle(e);
                    }
                    track[l] += term.weight * term.norm.apply(e);
                    err_sum[l] += e.abs();
                }
                err_count += 1;
            }
            for p in &self.cost.penalties {
                for l in 0..LANES {
                    penalty[l] += p.weight * (x[p.state][l].abs() - p.bound).max(0.0);
                }
            }
        }
        for (l, ev) in out.iter_mut().enumerate().take(count) {
            let cost = track[l] + increments[l] + penalty[l];
            *ev = Evaluation {
                cost: if cost.is_finite() {
                    cost
                } else {
                    f64::INFINITY
                },
                mean_abs_error: if err_count > 0 {
                    err_sum[l] / err_count as f64
                } else {
                    0.0
                },
            };
        }
    }
}

/// The optimizers' unit tests' problem: the reduced beam at T_s = 0.04 with one RK4 step
/// per sample, J = Σ|θ|, one φ̈_d block of ΔU± = ±8 in 4000 levels.
#[cfg(test)]
pub(crate) mod fixture {
    use super::{Cost, InputBlock, Norm, Output, Problem, Reference, TrackTerm};
    use evompc_model::BeamReduced;

    /// The φ̈_d block over `horizon` samples, with amplitude bounds `u_bounds`.
    pub(crate) fn block(horizon: usize, u_bounds: Option<(f64, f64)>) -> InputBlock {
        InputBlock {
            horizon,
            du_min: -8.0,
            du_max: 8.0,
            u_bounds,
            levels: 4000,
        }
    }

    /// The problem over `blocks`.
    pub(crate) fn theta_abs(blocks: Vec<InputBlock>) -> Problem {
        let cost = Cost {
            track: vec![TrackTerm {
                output: Output::State(0),
                reference: Reference::Constant(0.0),
                weight: 1.0,
                norm: Norm::Abs,
                wrap: false,
            }],
            ..Cost::default()
        };
        Problem::new(
            Box::new(BeamReduced::default()),
            0.04,
            0.04,
            blocks,
            cost,
            None,
        )
        .expect("the fixture is a valid problem")
    }
}
