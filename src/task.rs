//! The control task: the reference each output should follow and the error measure the
//! summaries and the MPC's Ē* use.

/// What the control error is measured against.
#[derive(Debug, Clone, PartialEq)]
pub enum TaskSpec {
    /// `|x[channel] − target|`, wrapped to (−π, π] for a periodic state.
    Regulate {
        /// State index.
        channel: usize,
        /// Target value.
        target: f64,
        /// Whether the state is an angle that wraps (`Model::is_periodic`).
        wrap: bool,
    },
    /// Plant 2's rectangular tip reference; the error is the Euclidean tip error.
    Rectangle,
}

/// Plant 2's rectangle (plants.md): centred on the base, 0.84 m × 0.42 m, clockwise from
/// (0.42, −0.21), 4 s a side; it repeats every 16 s.
// Never inlined: inlined into a rollout, its `frem` was hoisted out of the match on the
// reference and ran, as a call to fmod, for every sample of a constant reference too
// (3-4 % of a rollout in the profile).
#[inline(never)]
pub fn rectangle(t: f64) -> (f64, f64) {
    let t = t.rem_euclid(16.0);
    if t < 4.0 {
        (0.42 - 0.21 * t, -0.21)
    } else if t < 8.0 {
        (-0.42, -0.21 + 0.105 * (t - 4.0))
    } else if t < 12.0 {
        (-0.42 + 0.21 * (t - 8.0), 0.21)
    } else {
        (0.42, 0.21 - 0.105 * (t - 12.0))
    }
}

impl TaskSpec {
    /// The scalar error at time `t` for state `x` with derived outputs `y`
    /// (`|x_i − target|`, or the Euclidean tip error of the rectangle).
    pub fn error(&self, t: f64, x: &[f64], y: &[f64]) -> f64 {
        match *self {
            TaskSpec::Regulate {
                channel,
                target,
                wrap,
            } => {
                let e = x[channel] - target;
                if wrap {
                    evompc_model::wrap_angle(e).abs()
                } else {
                    e.abs()
                }
            }
            TaskSpec::Rectangle => {
                let (xr, yr) = rectangle(t);
                ((y[0] - xr).powi(2) + (y[1] - yr).powi(2)).sqrt()
            }
        }
    }

    /// The reference outputs at `t`, for telemetry (`x_ref, y_ref` of the rectangle).
    pub fn reference_outputs(&self, t: f64) -> Option<(f64, f64)> {
        match self {
            TaskSpec::Rectangle => Some(rectangle(t)),
            TaskSpec::Regulate { .. } => None,
        }
    }
}
