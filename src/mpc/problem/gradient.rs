//! ∂J/∂Δu by reverse mode: a forward pass that keeps every RK4 sub-step, then a backward
//! pass through the cost terms, the RK4 stages, the predicted inner loop and the
//! accumulation of the increments.

use super::{norm_slope, Adjoint, Evaluation, Output, Piece, Problem, Start, TrackTerm};

impl Problem {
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

    pub(super) fn gradient_with(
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
                        let (q, qd) = inner.states[i];
                        let (lsp, lprev) = match adj.piece[(j - 1) * m + i] {
                            Piece::Law => {
                                adj.lx[q] -= pd.kp * lt;
                                if let Some(r) = qd {
                                    adj.lx[r] -= pd.kd * lt;
                                }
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
    pub(super) fn forward_keep(
        &mut self,
        adj: &mut Adjoint,
        du_all: &[f64],
        start: &Start,
    ) -> Evaluation {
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
                    for i in 0..inner.pd.len() {
                        let (t, piece) = inner.torque(i, self.u[i], &self.x, self.tau[i]);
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
    pub(super) fn cost_at(
        &mut self,
        x: &[f64],
        start: &Start,
        j: usize,
        err: &mut (f64, usize),
    ) -> f64 {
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
    pub(super) fn error(
        &self,
        term: &TrackTerm,
        k: usize,
        x: &[f64],
        start: &Start,
        t: f64,
    ) -> f64 {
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
    pub(super) fn cost_state_gradient(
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
}
