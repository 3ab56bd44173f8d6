//! The state layout a model declares: which entries a sensor measures (the channels a
//! driver reads, in state order) and which entry is the rate of which.
//!
//! A model says it per state through [`Model::is_measured`] and [`Model::rate_of`]; the
//! second-order shorthand `[q, q̇, internal…]` of [`Model::dof`] is their default. The
//! rest of evompc never indexes a state by `dof` arithmetic: it asks a [`Layout`], built
//! once at set-up (a plain `Copy` value, so the servo tick and the rollouts carry it
//! without allocating).
//!
//! Invariant of a built layout: every channel is a distinct state, a declared rate is a
//! distinct state that is not itself measured, and no state is the rate of two channels.

use crate::Model;

/// The most measured states a layout holds (the drivers exchange as many per tick).
pub const MAX_CHANNELS: usize = 4;

/// The measured channels of a model and their declared rates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    n: usize,
    state: [usize; MAX_CHANNELS],
    rate: [Option<usize>; MAX_CHANNELS],
}

/// Why a model's declared layout cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    /// More measured states than a driver exchanges.
    #[error("measures {0} states; at most {MAX_CHANNELS} are supported")]
    TooManyChannels(usize),
    /// `rate_of` names a state that does not exist, the state itself or a measured one.
    #[error("declares {rate} as the rate of {state}, which is not a separate unmeasured state")]
    BadRate {
        /// The measured state's name.
        state: String,
        /// What it declared (a name, or an index out of range).
        rate: String,
    },
    /// Two measured states declare the same rate.
    #[error("declares {0} as the rate of two states")]
    SharedRate(String),
}

impl Layout {
    /// The layout `model` declares, checked.
    pub fn of(model: &dyn Model) -> Result<Layout, LayoutError> {
        let names = model.state_names();
        let n_states = names.len();
        let measured: Vec<usize> = (0..n_states).filter(|&s| model.is_measured(s)).collect();
        if measured.len() > MAX_CHANNELS {
            return Err(LayoutError::TooManyChannels(measured.len()));
        }
        let mut l = Layout {
            n: measured.len(),
            state: [0; MAX_CHANNELS],
            rate: [None; MAX_CHANNELS],
        };
        for (c, &s) in measured.iter().enumerate() {
            l.state[c] = s;
            let rate = model.rate_of(s);
            if let Some(r) = rate {
                if r >= n_states || r == s || model.is_measured(r) {
                    return Err(LayoutError::BadRate {
                        state: names[s].to_string(),
                        rate: names
                            .get(r)
                            .map_or_else(|| format!("state {r}"), |n| n.to_string()),
                    });
                }
                if l.rate[..c].contains(&Some(r)) {
                    return Err(LayoutError::SharedRate(names[r].to_string()));
                }
            }
            l.rate[c] = rate;
        }
        Ok(l)
    }

    /// The second-order layout `[q, q̇, …]` with `dof` coordinates (tests and defaults).
    pub fn second_order(dof: usize) -> Layout {
        let n = dof.min(MAX_CHANNELS);
        let mut l = Layout {
            n,
            state: [0; MAX_CHANNELS],
            rate: [None; MAX_CHANNELS],
        };
        for c in 0..n {
            l.state[c] = c;
            l.rate[c] = Some(n + c);
        }
        l
    }

    /// How many states a sensor measures: the channels of a measurement.
    pub fn channels(&self) -> usize {
        self.n
    }

    /// The state measured on channel `c`.
    #[inline]
    pub fn state(&self, c: usize) -> usize {
        self.state[c]
    }

    /// The state that is channel `c`'s rate, where the model declares one.
    #[inline]
    pub fn rate(&self, c: usize) -> Option<usize> {
        self.rate[c]
    }

    /// The channel that measures `state`, if a sensor does.
    pub fn channel_of(&self, state: usize) -> Option<usize> {
        self.state[..self.n].iter().position(|&s| s == state)
    }

    /// The channel whose declared rate `state` is, if it is one.
    pub fn rate_channel(&self, state: usize) -> Option<usize> {
        self.rate[..self.n].iter().position(|&r| r == Some(state))
    }

    /// The measured states, in channel order.
    pub fn measured(&self) -> &[usize] {
        &self.state[..self.n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone)]
    struct Mixed;
    impl Model for Mixed {
        fn name(&self) -> &str {
            "mixed"
        }
        fn state_names(&self) -> &[&'static str] {
            &["level", "angle", "lag", "angle_dot"]
        }
        fn input_names(&self) -> &[&'static str] {
            &["u"]
        }
        fn is_measured(&self, s: usize) -> bool {
            s < 2
        }
        fn rate_of(&self, s: usize) -> Option<usize> {
            (s == 1).then_some(3)
        }
        fn derivative(&self, _: &[f64], _: &[f64], dx: &mut [f64]) {
            dx.fill(0.0);
        }
        fn boxed_clone(&self) -> Box<dyn Model> {
            Box::new(self.clone())
        }
    }

    #[test]
    fn a_mixed_order_model_declares_its_channels_and_the_one_rate() {
        let l = Layout::of(&Mixed).unwrap();
        assert_eq!(l.measured(), &[0, 1]);
        assert_eq!((l.rate(0), l.rate(1)), (None, Some(3)));
        assert_eq!((l.channel_of(1), l.channel_of(2)), (Some(1), None));
        assert_eq!((l.rate_channel(3), l.rate_channel(2)), (Some(1), None));
    }

    #[test]
    fn the_default_is_the_second_order_layout_of_dof() {
        let beam = crate::BeamPendulum::new(crate::BeamParams::default());
        assert_eq!(Layout::of(&beam).unwrap(), Layout::second_order(2));
    }
}
