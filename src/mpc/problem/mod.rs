//! The MPC problem, independent of the optimizer: a prediction model (optionally closed by
//! the inner loop, sampled at T_s and held, as the reference shaper needs), decision
//! blocks (one per input: ΔU±, U±, L, N_u), and a cost built from terms.
//!
//! Invariant: a [`Problem`] owns every buffer a rollout needs, allocated in
//! [`Problem::new`]; [`Problem::rollout`] never allocates.

use evompc_model::integrate::{rk4_step_fixed, substeps};
use evompc_model::lanes::{
    rk4_step_lanes, LaneModel, Lanes, LANES, MAX_LANE_INPUTS, MAX_LANE_OUTPUTS,
};
use evompc_model::{Builtin, Model, Rk4, Rk4Vjp};

use crate::servo::{saturate, PdSpec};
use crate::task::rectangle;

mod batch;
mod cost;
mod gradient;
mod predictor;

use cost::norm_slope;
pub use cost::{Cost, IncrementTerm, InputBlock, Norm, Output, PenaltyTerm, Reference, TrackTerm};
pub use predictor::InnerPrediction;
use predictor::{Piece, Predictor};

/// Whether a problem on `model` has the batched path: a built-in model (they all have
/// lanes, on four states) with at most [`MAX_LANE_INPUTS`] inputs and
/// [`MAX_LANE_OUTPUTS`] derived outputs. A user's model runs the scalar path.
pub fn lanes_exist(model: &dyn Model) -> bool {
    model.builtin().is_some()
        && model.input_dim() <= MAX_LANE_INPUTS
        && model.output_names().len() <= MAX_LANE_OUTPUTS
}

/// The increments Δu of the chromosome `genes`, block after block, into `du`.
fn decode_increments(blocks: &[InputBlock], offsets: &[usize], genes: &[i32], du: &mut [f64]) {
    for (b, &off) in blocks.iter().zip(offsets) {
        for j in off..off + b.horizon {
            du[j] = b.decode(genes[j]);
        }
    }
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

/// A problem that cannot be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("MPC problem: {0}")]
pub struct ProblemError(pub String);

/// The blocks, the cost terms and the inner loop against the model: checked once, so
/// that rollouts need not.
fn check_dimensions(
    model: &dyn Model,
    blocks: &[InputBlock],
    cost: &Cost,
    inner: Option<&InnerPrediction>,
) -> Result<(), ProblemError> {
    let (n_in, n) = (model.input_dim(), model.state_dim());
    if blocks.is_empty() {
        return Err(ProblemError("no decision blocks".into()));
    }
    if inner.is_none() && blocks.len() != n_in {
        return Err(ProblemError(format!(
            "{} decision blocks for a model with {n_in} inputs",
            blocks.len()
        )));
    }
    if let Some(inner) = inner {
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
    Ok(())
}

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
        check_dimensions(model.as_ref(), &blocks, &cost, inner.as_ref())?;
        let (n_in, n) = (model.input_dim(), model.state_dim());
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
        let mut ok = evompc_model::has_derivative_vjp(model);
        if self
            .cost
            .track
            .iter()
            .any(|t| matches!(t.output, Output::Derived(_)))
        {
            let (zx, zy) = (vec![0.0; n], vec![0.0; model.output_names().len()]);
            ok &= model.outputs_vjp(&zx, &zy, &mut vec![0.0; n]);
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

    /// W: the tracking terms' weights summed over the samples the cost counts
    /// (`cost_from` to N_u), so that J / W is Ē* for a cost of unit-weight |e| terms alone
    /// and grows by each penalty's and increment term's share; 1 if nothing is tracked.
    pub fn tracking_weight(&self) -> f64 {
        self.cost.tracking_weight(self.horizon())
    }

    /// Whether [`Problem::gradient`] is exact (reverse mode through the model's
    /// vector–Jacobian products) rather than unavailable.
    pub fn has_exact_gradient(&self) -> bool {
        self.adjoint.is_some()
    }

    /// Whether rollouts can be batched ([`Problem::rollout_batch`]): [`lanes_exist`] for
    /// this problem's model (one block per input, checked by [`Problem::new`]).
    pub fn batchable(&self) -> bool {
        lanes_exist(self.pred.model.as_ref())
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
        decode_increments(&self.blocks, &self.offsets, genes, &mut du);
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

    /// J = Σ|θ|.
    pub(crate) fn theta_abs_cost() -> Cost {
        Cost {
            track: vec![TrackTerm {
                output: Output::State(0),
                reference: Reference::Constant(0.0),
                weight: 1.0,
                norm: Norm::Abs,
                wrap: false,
            }],
            ..Cost::default()
        }
    }

    /// The problem over `blocks`.
    pub(crate) fn theta_abs(blocks: Vec<InputBlock>) -> Problem {
        let cost = theta_abs_cost();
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
