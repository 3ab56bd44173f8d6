//! The plant registry: every model a configuration can name in `[plant] kind` and
//! `[model] kind`, each with the constructor that builds it from its `[… .params]` table;
//! with it, the optimizers it may name in `[mpc] optimizer` ([`crate::mpc::registry`]).
//!
//! Invariant: the chapter's plants are entries like any other (registered by
//! [`Registry::builtin`] through the same [`Registry::with`] a user calls), so the
//! configuration, the simulator, the daemon and the CLI treat a user's plant exactly as
//! they treat the beam.

use std::sync::Arc;

use evompc_model::{ArmParams, BeamParams, BeamPendulum, BeamReduced, Model, TwoLinkArm};

use super::{ConfigError, Params, Source};
use crate::mpc::registry::{Key, SettingError, Settings, Tables};
use crate::mpc::Optimizers;

/// What builds one registered plant from its parameters.
pub type Constructor =
    dyn Fn(&Params<'_>) -> Result<Box<dyn Model>, ConfigError> + Send + Sync + 'static;

/// Each parameter a constructor read, with the value in effect.
pub type Parameters = Vec<(String, f64)>;

/// A registered plant as its constructor builds it from an empty table.
#[derive(Debug)]
pub struct Defaults {
    /// The model.
    pub model: Box<dyn Model>,
    /// Its parameters, each at its default (NaN: required, no default).
    pub parameters: Parameters,
}

/// The plants a program knows, by the name a configuration gives in `kind`, and the
/// optimizers, by the name it gives in `[mpc] optimizer`.
#[derive(Clone)]
pub struct Registry {
    entries: Vec<(String, Arc<Constructor>)>,
    optimizers: Optimizers,
}

impl Default for Registry {
    fn default() -> Self {
        Registry {
            entries: Vec::new(),
            optimizers: crate::mpc::builtin(),
        }
    }
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.names()).finish()
    }
}

impl Registry {
    /// No plants at all (and the built-in optimizers).
    pub fn empty() -> Self {
        Registry::default()
    }

    /// Registers the optimizer `name`: the keys of its `[mpc.<name>]` table and the
    /// reader that turns the tables into its settings (docs/mpc.md, "Your own
    /// optimizer"). A name registered again replaces the earlier entry.
    pub fn with_optimizer<S, F>(mut self, name: &str, keys: &'static [Key], read: F) -> Self
    where
        S: Settings,
        F: Fn(&dyn Tables) -> Result<S, SettingError> + Send + Sync + 'static,
    {
        self.optimizers = self.optimizers.with(name, keys, read);
        self
    }

    /// The optimizers a configuration may name.
    pub fn optimizers(&self) -> &Optimizers {
        &self.optimizers
    }

    /// The chapter's plants: `beam` (plant 1, eq. 4-5), `beam-reduced` (eq. 6, input
    /// φ̈_d) and `arm` (plant 2). Their parameters are Table 1's and Table 10's names.
    pub fn builtin() -> Self {
        Registry::empty()
            .with("beam", |p| Ok(BeamPendulum::new(beam_params(p)?)))
            .with("beam-reduced", |p| Ok(BeamReduced::new(beam_params(p)?)))
            .with("arm", |p| Ok(TwoLinkArm::new(arm_params(p)?)))
    }

    /// Registers `name`, built by `ctor` from the `[plant.params]` (or `[model.params]`)
    /// table. A name registered again replaces the earlier entry, so a lab may shadow a
    /// built-in plant with its own variant.
    pub fn with<M, F>(mut self, name: &str, ctor: F) -> Self
    where
        M: Model + 'static,
        F: Fn(&Params<'_>) -> Result<M, ConfigError> + Send + Sync + 'static,
    {
        self.insert(
            name,
            Arc::new(move |p: &Params<'_>| Ok(Box::new(ctor(p)?) as Box<dyn Model>)),
        );
        self
    }

    /// Registers a fixed model under `name`; it takes no parameters.
    pub fn with_model(mut self, name: &str, model: Box<dyn Model>) -> Self {
        self.insert(
            name,
            Arc::new(move |_: &Params<'_>| Ok(model.boxed_clone())),
        );
        self
    }

    fn insert(&mut self, name: &str, ctor: Arc<Constructor>) {
        match self.entries.iter_mut().find(|(n, _)| n == name) {
            Some(entry) => entry.1 = ctor,
            None => self.entries.push((name.to_string(), ctor)),
        }
    }

    /// The registered names, in registration order.
    pub fn names(&self) -> Vec<&str> {
        self.entries.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// The model `name` builds from an empty parameter table, and the parameters it read
    /// (each at its default; a required one, which has none, as NaN): what `plants`
    /// prints. An error only where the constructor refuses its own defaults.
    pub fn defaults(&self, name: &str) -> Option<Result<Defaults, ConfigError>> {
        let ctor = self.get(name)?;
        let src = Source::new("(defaults)", "");
        // A required parameter has no value to build with: placeholders of several
        // scales, until one passes the constructor's own checks (an orifice below its
        // tank's area); the first error is the answer if none does.
        let mut first = None;
        for placeholder in [1.0, 0.1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 10.0, 100.0] {
            let params =
                Params::new(&src, "plant.params".into(), name, None).describing(placeholder);
            let built = ctor(&params).and_then(|model| {
                Ok(Defaults {
                    model,
                    parameters: params.finish()?,
                })
            });
            match built {
                Ok(d) => return Some(Ok(d)),
                Err(e) => {
                    first.get_or_insert(e);
                }
            }
        }
        first.map(Err)
    }

    /// The constructor of `name`.
    pub(crate) fn get(&self, name: &str) -> Option<&Constructor> {
        self.entries
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, c)| c.as_ref())
    }
}

/// Plant 1's parameters (Table 1); those left out keep the chapter's values.
fn beam_params(p: &Params<'_>) -> Result<BeamParams, ConfigError> {
    let d = BeamParams::default();
    Ok(BeamParams {
        big_m: bounded(p, "M", d.big_m, true)?,
        m: bounded(p, "m", d.m, true)?,
        big_l: bounded(p, "L", d.big_l, true)?,
        l: bounded(p, "l", d.l, true)?,
        k1: bounded(p, "K1", d.k1, false)?,
        c1d: bounded(p, "C1d", d.c1d, false)?,
        c2d: bounded(p, "C2d", d.c2d, false)?,
        c_cou: bounded(p, "Ccou", d.c_cou, false)?,
    })
}

/// Plant 2's parameters (Table 10).
fn arm_params(p: &Params<'_>) -> Result<ArmParams, ConfigError> {
    let d = ArmParams::default();
    Ok(ArmParams {
        l1: bounded(p, "l1", d.l1, true)?,
        l2: bounded(p, "l2", d.l2, true)?,
        b2: bounded(p, "b2", d.b2, false)?,
        i1: bounded(p, "I1", d.i1, false)?,
        i2: bounded(p, "I2", d.i2, false)?,
        i3: bounded(p, "I3", d.i3, false)?,
        m2: bounded(p, "m2", d.m2, false)?,
        m3: bounded(p, "m3", d.m3, false)?,
    })
}

/// A physical parameter of a built-in plant: > 0 (or ≥ 0) and at most 10⁶, beyond which
/// the chapter's models are no longer a lab rig and the integrator's checks lose meaning.
fn bounded(p: &Params<'_>, name: &str, default: f64, positive: bool) -> Result<f64, ConfigError> {
    let v = if positive {
        p.positive(name, default)?
    } else {
        p.non_negative(name, default)?
    };
    let max = super::MAX_MAGNITUDE;
    if v > max {
        return Err(p.error(
            name,
            format!("must be finite with |value| <= {max:e}, got {v}"),
        ));
    }
    Ok(v)
}
