//! Batched evaluation: [`LANES`] rollouts of one model side by side, one array element
//! per candidate (structure of arrays), so that the compiler turns every arithmetic step
//! into vector instructions; a sin/cos that vectorises too ([`sin_cos`]), since libm's
//! `sincos` is a call per value and took 40 % of a rollout; the built-in beams'
//! and the arm's derivatives and the arm's tip position on lanes ([`LaneModel`]); and the
//! RK4 step over lanes ([`rk4_step_lanes`]).
//!
//! Invariant: lane `i` of every function here is the scalar function on lane `i`'s
//! inputs, with the same arithmetic in the same order, except that [`sin_cos`] replaces
//! libm's: its absolute error against `f64::sin_cos` is at most 2ε (4.4e-16) for
//! |x| ≤ 1e5 (a test sweeps 320 000 points), so a batched rollout follows the scalar one
//! to about 1e-12 over hundreds of steps (tested on both beams).

// The constants are written with every digit they were derived with; each rounds to the
// intended double.
#![allow(clippy::excessive_precision)]

use crate::beam::{BeamPendulum, BeamReduced};

/// Candidates evaluated at once: 4 f64 fill one AVX register or two SSE2 ones.
pub const LANES: usize = 4;

/// One value per lane.
pub type Lanes = [f64; LANES];

// π/2 in three parts (33 + 33 + 53 bits): k·P1 and k·P2 are exact for |k| < 2^20, so
// r = x − k·π/2 keeps its accuracy for |x| up to about 1.6e6.
const P1: f64 = 1.570_796_326_734_125_614_17;
const P2: f64 = 6.077_100_506_303_965_976_6e-11;
const P3: f64 = 2.022_266_248_795_950_631_54e-21;
const TWO_OVER_PI: f64 = std::f64::consts::FRAC_2_PI;
// Adding and subtracting 1.5·2^52 rounds to the nearest integer without a call.
const ROUND: f64 = 6_755_399_441_055_744.0;

// Minimax polynomials of sin and cos on [−π/4, π/4] (the classic fdlibm coefficients).
const S: [f64; 6] = [
    -1.666_666_666_666_663_243_48e-1,
    8.333_333_333_322_489_461_24e-3,
    -1.984_126_982_985_794_931_34e-4,
    2.755_731_370_707_006_767_89e-6,
    -2.505_076_025_340_686_341_95e-8,
    1.589_690_995_211_550_102_21e-10,
];
const C: [f64; 6] = [
    4.166_666_666_666_660_190_37e-2,
    -1.388_888_888_887_410_957_49e-3,
    2.480_158_728_947_672_941_78e-5,
    -2.755_731_435_139_066_330_35e-7,
    2.087_572_321_298_174_827_90e-9,
    -1.135_964_755_778_819_482_65e-11,
];

/// sin and cos of every lane, branch-free: the quadrant comes from the rounding trick's
/// own bits and picks and signs the polynomials by bit masks, so that the loop has no
/// call, no branch and no float-to-integer conversion and vectorises.
#[inline(always)]
pub fn sin_cos(x: &Lanes) -> (Lanes, Lanes) {
    let (mut s, mut c) = ([0.0; LANES], [0.0; LANES]);
    for i in 0..LANES {
        let shifted = x[i] * TWO_OVER_PI + ROUND;
        // The low mantissa bits of 1.5·2^52 + k are k's two's complement: k mod 4.
        let q = shifted.to_bits() & 3;
        let k = shifted - ROUND;
        let r = ((x[i] - k * P1) - k * P2) - k * P3;
        let z = r * r;
        let ps = r + r * z * (S[0] + z * (S[1] + z * (S[2] + z * (S[3] + z * (S[4] + z * S[5])))));
        let pc = 1.0 - 0.5 * z
            + z * z * (C[0] + z * (C[1] + z * (C[2] + z * (C[3] + z * (C[4] + z * C[5])))));
        // Odd quadrants swap the two; sin is negative in quadrants 2, 3, cos in 1, 2.
        let swap = 0u64.wrapping_sub(q & 1);
        let (ps, pc) = (ps.to_bits(), pc.to_bits());
        let a = (ps & !swap) | (pc & swap);
        let b = (pc & !swap) | (ps & swap);
        s[i] = f64::from_bits(a ^ ((q >> 1) << 63));
        c[i] = f64::from_bits(b ^ (((q ^ (q >> 1)) & 1) << 63));
    }
    (s, c)
}

/// Most inputs a model on lanes takes (the arm's two torques).
pub const MAX_LANE_INPUTS: usize = 2;

/// Most derived outputs a model on lanes gives (the arm's tip x, y).
pub const MAX_LANE_OUTPUTS: usize = 2;

/// A model whose derivative (and derived outputs) can run on lanes of 4-state vectors.
pub trait LaneModel {
    /// ẋ for every lane; `u[i]` is input `i` of every lane.
    fn derivative_lanes(&self, x: &[Lanes; 4], u: &[Lanes], dx: &mut [Lanes; 4]);
    /// [`crate::Model::outputs`] of every lane, output `k` into `out[k]`; a model without
    /// derived outputs leaves it at this default.
    #[inline]
    fn outputs_lanes(&self, _x: &[Lanes; 4], _out: &mut [Lanes]) {}
}

impl LaneModel for BeamReduced {
    #[inline]
    fn derivative_lanes(&self, x: &[Lanes; 4], u: &[Lanes], dx: &mut [Lanes; 4]) {
        let (s, c) = sin_cos(&x[1]);
        let u = &u[0];
        for i in 0..LANES {
            dx[0][i] = x[2][i];
            dx[1][i] = x[3][i];
            dx[2][i] = self.theta_accel(x[0][i], s[i], c[i], x[2][i], x[3][i], u[i]);
            dx[3][i] = u[i];
        }
    }
}

impl LaneModel for BeamPendulum {
    #[inline]
    fn derivative_lanes(&self, x: &[Lanes; 4], u: &[Lanes], dx: &mut [Lanes; 4]) {
        let (s, c) = sin_cos(&x[1]);
        let u = &u[0];
        for i in 0..LANES {
            let (a, b) = self.accelerations(x[0][i], s[i], c[i], x[2][i], x[3][i], u[i]);
            dx[0][i] = x[2][i];
            dx[1][i] = x[3][i];
            dx[2][i] = a;
            dx[3][i] = b;
        }
    }
}

/// One RK4 step of length `h` on every lane, input held: `rk4_step_fixed`'s arithmetic.
#[inline]
pub fn rk4_step_lanes<M: LaneModel>(m: &M, x: &mut [Lanes; 4], u: &[Lanes], h: f64) {
    let z = [[0.0; LANES]; 4];
    let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (z, z, z, z, z);
    m.derivative_lanes(x, u, &mut k1);
    for s in 0..4 {
        for i in 0..LANES {
            tmp[s][i] = x[s][i] + 0.5 * h * k1[s][i];
        }
    }
    m.derivative_lanes(&tmp, u, &mut k2);
    for s in 0..4 {
        for i in 0..LANES {
            tmp[s][i] = x[s][i] + 0.5 * h * k2[s][i];
        }
    }
    m.derivative_lanes(&tmp, u, &mut k3);
    for s in 0..4 {
        for i in 0..LANES {
            tmp[s][i] = x[s][i] + h * k3[s][i];
        }
    }
    m.derivative_lanes(&tmp, u, &mut k4);
    let h6 = h / 6.0;
    for s in 0..4 {
        for i in 0..LANES {
            x[s][i] += h6 * (k1[s][i] + 2.0 * k2[s][i] + 2.0 * k3[s][i] + k4[s][i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::integrate::rk4_step_fixed;

    #[test]
    fn sin_cos_is_within_two_epsilon_of_libm_up_to_1e5() {
        let mut worst: f64 = 0.0;
        let mut x = -1e5;
        while x < 1e5 {
            let v = [x, x * 1e-3, x * 1e-5 + 0.3, -x * 7e-4];
            let (s, c) = sin_cos(&v);
            for i in 0..LANES {
                let (es, ec) = v[i].sin_cos();
                worst = worst.max((s[i] - es).abs()).max((c[i] - ec).abs());
            }
            x += 0.618_033_988_7;
        }
        assert!(
            worst <= 2.0 * f64::EPSILON,
            "worst absolute error {worst:e}"
        );
    }

    #[test]
    fn sin_cos_keeps_the_quadrants_and_special_points() {
        use std::f64::consts::{FRAC_PI_2, PI};
        for (x, s, c) in [
            (0.0, 0.0, 1.0),
            (FRAC_PI_2, 1.0, 0.0),
            (PI, 0.0, -1.0),
            (-FRAC_PI_2, -1.0, 0.0),
            (3.0 * FRAC_PI_2, -1.0, 0.0),
        ] {
            let (ls, lc) = sin_cos(&[x; LANES]);
            assert!(
                (ls[0] - s).abs() < 1e-15 && (lc[0] - c).abs() < 1e-15,
                "{x}"
            );
        }
    }

    /// 200 RK4 steps on lanes against the scalar ones, inputs `u[i]` per lane, and the
    /// derived outputs at the end.
    fn lanes_match_scalar<M: LaneModel + crate::Model>(m: &M, u: &[Lanes]) {
        let starts = [
            [0.1, 0.0, 0.0, 0.0],
            [-0.05, 0.7, 1.0, -2.0],
            [0.02, -2.9, -0.3, 4.0],
            [0.0, 10.0, 0.5, 0.5],
        ];
        let mut xl = [[0.0; LANES]; 4];
        for (i, s) in starts.iter().enumerate() {
            for k in 0..4 {
                xl[k][i] = s[k];
            }
        }
        let mut xs = starts;
        let mut ui = vec![0.0; u.len()];
        for _ in 0..200 {
            rk4_step_lanes(m, &mut xl, u, 0.01);
            for (i, x) in xs.iter_mut().enumerate() {
                for (k, uk) in ui.iter_mut().enumerate() {
                    *uk = u[k][i];
                }
                rk4_step_fixed(m, x, &ui, 0.01);
            }
        }
        let outputs = m.output_names().len();
        let mut yl = [[0.0; LANES]; MAX_LANE_OUTPUTS];
        m.outputs_lanes(&xl, &mut yl[..outputs]);
        let mut ys = vec![0.0; outputs];
        for (i, x) in xs.iter().enumerate() {
            for k in 0..4 {
                let d = (xl[k][i] - x[k]).abs();
                assert!(d <= 1e-12 * x[k].abs().max(1.0), "lane {i} state {k}: {d}");
            }
            m.outputs(x, &mut ys);
            for (k, y) in ys.iter().enumerate() {
                let d = (yl[k][i] - y).abs();
                assert!(d <= 1e-12 * y.abs().max(1.0), "lane {i} output {k}: {d}");
            }
        }
    }

    #[test]
    fn lanes_follow_the_scalar_models_within_1e_12_over_200_steps() {
        lanes_match_scalar(&BeamReduced::default(), &[[0.3, -4.0, 8.0, 0.0]]);
        lanes_match_scalar(&BeamPendulum::default(), &[[0.3, -4.0, 8.0, 0.0]]);
        lanes_match_scalar(
            &crate::TwoLinkArm::default(),
            &[[0.3, -4.0, 8.0, 0.0], [1.0, 0.2, -2.0, 0.0]],
        );
    }
}
