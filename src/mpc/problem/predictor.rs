//! The prediction model as the rollout steps it: fixed RK4 sub-steps per sample, on
//! lanes where the model has them, closed by the predicted inner PD when asked.

use super::{
    rk4_step_fixed, rk4_step_lanes, saturate, Builtin, LaneModel, Lanes, Model, PdSpec, Rk4, LANES,
    MAX_LANE_INPUTS,
};

/// The inner loop inside the prediction (reference shaper): the PD laws on the model's
/// own states, sampled at T_s and held, then amplitude and rate saturation.
#[derive(Debug, Clone, PartialEq)]
pub struct InnerPrediction {
    /// One PD per model input.
    pub pd: Vec<PdSpec>,
    /// Each loop's measured state and its declared rate in the model's state (none: the
    /// loop has kd = 0, checked by the configuration).
    pub states: Vec<(usize, Option<usize>)>,
    /// Lowest τ_i.
    pub u_min: Vec<f64>,
    /// Highest τ_i.
    pub u_max: Vec<f64>,
    /// |Δτ_i| bounds per T_s.
    pub step_limit: Vec<f64>,
}

/// The prediction model with its integrator and the inner loop closed around it.
#[derive(Debug)]
pub(super) struct Predictor {
    pub(super) model: Box<dyn Model>,
    /// The same model by value when it is a built-in one: the rollouts' RK4 stages then
    /// call it directly, on a fixed-size state, instead of through the box.
    pub(super) builtin: Option<Builtin>,
    pub(super) rk: Rk4,
    pub(super) substep: f64,
    pub(super) ts: f64,
    /// RK4 sub-steps per T_s and their length, as `Rk4::advance` would derive them.
    pub(super) steps: usize,
    pub(super) h: f64,
    pub(super) inner: Option<InnerPrediction>,
    pub(super) model_in: Vec<f64>,
}

/// `steps` RK4 steps of `h` on a 4-state model of known type: the arithmetic of
/// `Rk4::advance`, so a rollout gives the same bits either way.
#[inline]
pub(super) fn advance_fixed<M: Model>(m: &M, x: &mut [f64], u: &[f64], steps: usize, h: f64) {
    let x: &mut [f64; 4] = x.try_into().expect("built-in models have 4 states");
    for _ in 0..steps {
        rk4_step_fixed(m, x, u, h);
    }
}

/// `steps` RK4 steps of `h` on every lane: [`advance_fixed`] batched.
#[inline]
pub(super) fn advance_lanes<M: LaneModel>(
    m: &M,
    x: &mut [Lanes; 4],
    u: &[Lanes],
    steps: usize,
    h: f64,
) {
    for _ in 0..steps {
        rk4_step_lanes(m, x, u, h);
    }
}

impl InnerPrediction {
    /// Input `i`'s torque from setpoint `sp`, the model state `x` and the previous
    /// torque: the PD on the model's own rates (it has no sensor noise), held within the
    /// rate and amplitude limits; and which piece of that saturation is in force.
    #[inline]
    pub(super) fn torque(&self, i: usize, sp: f64, x: &[f64], tau_prev: f64) -> (f64, Piece) {
        let (q, qd) = self.states[i];
        self.torque_at(i, sp, x[q], qd.map_or(0.0, |r| x[r]), tau_prev)
    }

    /// [`InnerPrediction::torque`] from the PD channel's position `q` and rate `qd`: the
    /// arithmetic the scalar path and the lanes share.
    #[inline(always)]
    pub(super) fn torque_at(
        &self,
        i: usize,
        sp: f64,
        q: f64,
        qd: f64,
        tau_prev: f64,
    ) -> (f64, Piece) {
        let pd = &self.pd[i];
        let raw = pd.kp * (sp - q) - pd.kd * qd;
        let stepped = saturate(
            raw,
            tau_prev - self.step_limit[i],
            tau_prev + self.step_limit[i],
        );
        let t = saturate(stepped, self.u_min[i], self.u_max[i]);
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
    /// [`Predictor::advance`] on [`LANES`] states at once: `sp[i]` and `tau[i]` are input
    /// `i`'s setpoint and last torque on every lane.
    pub(super) fn advance_batch(&self, x: &mut [Lanes; 4], sp: &[Lanes], tau: &mut [Lanes]) {
        let inputs = sp.len();
        let mut u = [[0.0; LANES]; MAX_LANE_INPUTS];
        u[..inputs].copy_from_slice(sp);
        if let Some(inner) = &self.inner {
            for (i, &(q, qd)) in inner.states.iter().enumerate() {
                let zero = [0.0; LANES];
                let (q, qd) = (&x[q], qd.map_or(&zero, |r| &x[r]));
                for l in 0..LANES {
                    let (t, _) = inner.torque_at(i, sp[i][l], q[l], qd[l], tau[i][l]);
                    tau[i][l] = t;
                    u[i][l] = t;
                }
            }
        }
        let (u, steps, h) = (&u[..inputs], self.steps, self.h);
        match &self.builtin {
            Some(Builtin::BeamReduced(m)) => advance_lanes(m, x, u, steps, h),
            Some(Builtin::Beam(m)) => advance_lanes(m, x, u, steps, h),
            Some(Builtin::Arm(m)) => advance_lanes(m, x, u, steps, h),
            // Refused by `lanes_exist`.
            None => {}
        }
    }

    /// The model's derived outputs on every lane, output `k` into `y[k]`.
    pub(super) fn outputs_batch(&self, x: &[Lanes; 4], y: &mut [Lanes]) {
        match &self.builtin {
            Some(Builtin::BeamReduced(m)) => m.outputs_lanes(x, y),
            Some(Builtin::Beam(m)) => m.outputs_lanes(x, y),
            Some(Builtin::Arm(m)) => m.outputs_lanes(x, y),
            None => {}
        }
    }

    /// Advances `x` one T_s under setpoint `sp` (the model input, or the inner loop's
    /// reference); `tau` carries the inner loop's last torques for its rate limit.
    pub(super) fn advance(&mut self, x: &mut [f64], sp: &[f64], tau: &mut [f64]) {
        match &self.inner {
            None => self.model_in.copy_from_slice(sp),
            Some(inner) => {
                for i in 0..inner.pd.len() {
                    let (t, _) = inner.torque(i, sp[i], x, tau[i]);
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

/// The piece of the predicted inner loop's saturated PD in force (its subgradient).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Piece {
    /// The PD's own value.
    Law,
    /// Held to the previous torque ± the rate limit.
    Rate,
    /// At the amplitude limit.
    Amplitude,
}
