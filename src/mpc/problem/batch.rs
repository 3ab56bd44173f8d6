//! Four candidates at once, one per lane, with the vectorised sin/cos: every built-in
//! model, one or two inputs, tracked states or derived outputs.

use super::{
    decode_increments, Evaluation, Output, Problem, Start, LANES, MAX_LANE_INPUTS, MAX_LANE_OUTPUTS,
};

impl Problem {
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
        for l in 0..LANES {
            // Unused lanes repeat the first chromosome; their results are dropped.
            let src = if l < count { l } else { 0 };
            decode_increments(
                &self.blocks,
                &self.offsets,
                &genes[src * g..(src + 1) * g],
                &mut self.du_lanes[l * g..(l + 1) * g],
            );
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

    /// The rollouts of the sequences in `du_lanes`, results of the first `count` lanes:
    /// [`Problem::rollout_increments`]'s loop, every quantity one [`Lanes`] wide.
    pub(super) fn batch_lanes(&mut self, count: usize, start: &Start, out: &mut [Evaluation]) {
        let g = self.genes();
        let (m, ny) = (self.blocks.len(), self.y.len());
        let mut x = [[0.0; LANES]; 4];
        for (s, xs) in x.iter_mut().enumerate() {
            *xs = [start.x[s]; LANES];
        }
        let (mut u, mut tau) = (
            [[0.0; LANES]; MAX_LANE_INPUTS],
            [[0.0; LANES]; MAX_LANE_INPUTS],
        );
        for i in 0..m {
            u[i] = [start.u_prev[i]; LANES];
            tau[i] = [start.tau_prev[i]; LANES];
        }
        let mut y = [[0.0; LANES]; MAX_LANE_OUTPUTS];
        let z = [0.0; LANES];
        let (mut track, mut err_sum, mut penalty, mut increments) = (z, z, z, z);
        let mut err_count = 0usize;
        for j in 0..=self.horizon() {
            if j > 0 {
                for i in 0..m {
                    let at = self.offsets[i] + j - 1;
                    for l in 0..LANES {
                        let du = self.du_lanes[l * g + at];
                        u[i][l] += du;
                        for t in &self.cost.increments {
                            if t.input == i {
                                increments[l] += t.weight * t.norm.apply(du);
                            }
                        }
                    }
                }
                self.pred.advance_batch(&mut x, &u[..m], &mut tau[..m]);
            }
            if j < self.cost.from {
                continue;
            }
            if ny > 0 {
                self.pred.outputs_batch(&x, &mut y[..ny]);
            }
            let t = start.t + j as f64 * self.pred.ts;
            err_count += self.sample_cost_lanes(
                (&x, &y),
                t,
                start,
                (&mut track, &mut err_sum, &mut penalty),
            );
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

    /// One predicted sample's cost on every lane, added in: the tracking terms (and the
    /// absolute errors, whose count it returns) and the state penalties.
    #[inline]
    fn sample_cost_lanes(
        &self,
        (x, y): (&[[f64; LANES]; 4], &[[f64; LANES]; MAX_LANE_OUTPUTS]),
        t: f64,
        start: &Start,
        (track, err_sum, penalty): (&mut [f64; LANES], &mut [f64; LANES], &mut [f64; LANES]),
    ) -> usize {
        for (k, term) in self.cost.track.iter().enumerate() {
            let v = match term.output {
                Output::State(i) => &x[i],
                Output::Derived(i) => &y[i],
            };
            let off = start.output_offset.get(k).copied().unwrap_or(0.0);
            let r = term.reference.at(t);
            for l in 0..LANES {
                let mut e = (v[l] + off) - r;
                if term.wrap {
                    e = evompc_model::wrap_angle(e);
                }
                track[l] += term.weight * term.norm.apply(e);
                err_sum[l] += e.abs();
            }
        }
        for p in &self.cost.penalties {
            for l in 0..LANES {
                penalty[l] += p.weight * (x[p.state][l].abs() - p.bound).max(0.0);
            }
        }
        self.cost.track.len()
    }
}
