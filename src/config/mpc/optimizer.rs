//! `[mpc] optimizer` and its tables (`[mpc.ea]`, `[mpc.grad]`, `[mpc.memetic]`,
//! `[mpc.mppi]`, `[mpc.cem]`), validated into an `OptimizerSpec`.

use super::{
    ConfigError, Ctx, Derivatives, DerivativesKind, EaSettings, GradSettings, MemeticSettings,
    OptimizerKind, OptimizerSpec, RandomRegion, RandomRegionKind, SamplingKind, SamplingSettings,
    MAX_REFINED,
};

/// The optimizer and its settings.
pub(super) fn optimizer(c: &Ctx<'_>) -> Result<OptimizerSpec, ConfigError> {
    Ok(match c.mpc.optimizer {
        OptimizerKind::Ea => OptimizerSpec::Ea(ea_settings(c)?),
        OptimizerKind::Grad => OptimizerSpec::Grad(grad_settings(c)?),
        OptimizerKind::Memetic => {
            let mut m = MemeticSettings::new(ea_settings(c)?, grad_settings(c)?);
            if let Some(r) = &c.mpc.memetic {
                if let Some(v) = r.refine_steps {
                    m.refine_steps = v;
                }
                if let Some(v) = r.refine_share {
                    m.refine_share = v.0;
                }
                if let Some(v) = r.refine_best {
                    m.refine_best = v;
                }
            }
            if m.refine_steps == 0 {
                return Err(c.src.key(
                    "mpc.memetic.refine_steps",
                    "must be at least 1: with none the memetic optimizer is the EA",
                ));
            }
            if m.refine_best == 0 || m.refine_best > MAX_REFINED {
                return Err(c.src.key(
                    "mpc.memetic.refine_best",
                    format!("must be 1..={MAX_REFINED}: the EA candidates refined besides the gradient's heir"),
                ));
            }
            if !(m.refine_share > 0.0 && m.refine_share < 1.0) {
                return Err(c.src.key(
                    "mpc.memetic.refine_share",
                    "must be more than 0 and less than 1: the EA and the refinement both need a share",
                ));
            }
            OptimizerSpec::Memetic(m)
        }
        OptimizerKind::Mppi => OptimizerSpec::Sampling(sampling_settings(c, "mppi")?),
        OptimizerKind::Cem => OptimizerSpec::Sampling(sampling_settings(c, "cem")?),
    })
}

/// `[mpc.mppi]` or `[mpc.cem]` over the defaults; a key the other planner reads is
/// refused by name.
pub(super) fn sampling_settings(c: &Ctx<'_>, table: &str) -> Result<SamplingSettings, ConfigError> {
    let mppi = table == "mppi";
    let (mut s, raw, other) = if mppi {
        (SamplingSettings::mppi(), &c.mpc.mppi, "cem")
    } else {
        (SamplingSettings::cem(), &c.mpc.cem, "mppi")
    };
    let other_raw = if mppi { &c.mpc.cem } else { &c.mpc.mppi };
    if other_raw.is_some() {
        return Err(c.src.at(
            c.span,
            &format!("mpc.{other}"),
            format!("is read only with optimizer = \"{other}\"; this file runs \"{table}\""),
        ));
    }
    if let Some(r) = raw {
        let wrong = if mppi {
            [
                ("elite", r.elite.is_some()),
                ("smoothing", r.smoothing.is_some()),
            ]
        } else {
            [("temperature", r.temperature.is_some()), ("", false)]
        };
        if let Some((k, _)) = wrong.iter().find(|(_, set)| *set) {
            return Err(c.src.key(
                &format!("mpc.{table}.{k}"),
                format!("is a setting of the other sampling planner, not of {table}"),
            ));
        }
        if let Some(v) = r.samples {
            s.samples = v as usize;
        }
        if let Some(v) = r.noise {
            s.noise = v.0;
        }
        if let Some(v) = r.min_noise {
            s.min_noise = v.0;
        }
        s.kind = match s.kind {
            SamplingKind::Mppi { temperature } => SamplingKind::Mppi {
                temperature: r.temperature.map_or(temperature, |v| v.0),
            },
            SamplingKind::Cem { elite, smoothing } => SamplingKind::Cem {
                elite: r.elite.map_or(elite, |v| v as usize),
                smoothing: r.smoothing.map_or(smoothing, |v| v.0),
            },
        };
    }
    s.check_field().map_err(|(field, msg)| {
        let key = format!("mpc.{table}.{field}");
        if c.src.has(&key) {
            c.src.key(&key, msg)
        } else {
            c.src.at(c.span, &format!("mpc.{table}"), msg)
        }
    })?;
    Ok(s)
}

/// `[mpc.ea]` over the chapter's defaults.
pub(super) fn ea_settings(c: &Ctx<'_>) -> Result<EaSettings, ConfigError> {
    let (src, mpc, mpc_s) = (c.src, c.mpc, c.span);
    let mut s = EaSettings::chapter(None);
    if let Some(e) = &mpc.ea {
        let set = |dst: &mut usize, v: Option<u32>| {
            if let Some(v) = v {
                *dst = v as usize;
            }
        };
        set(&mut s.population, e.population);
        set(&mut s.mating_pool, e.mating_pool);
        set(&mut s.elite, e.elite);
        set(&mut s.heirs, e.heirs);
        if let Some(p) = e.p_mutation {
            s.p_mutation = p.0;
        }
        if let Some(p) = e.p_crossover {
            s.p_crossover = p.0;
        }
        if let Some(d) = e.mutation_range {
            s.mutation_range = d;
        }
        s.sigma = e.sigma.map(|v| v.0);
        s.random_region = match e.random_region {
            RandomRegionKind::Adaptive => RandomRegion::Adaptive,
            RandomRegionKind::Full => RandomRegion::Full,
        };
        s.adaptation = e.adaptation.into();
    }
    s.check_field().map_err(|(field, msg)| {
        // At the key at fault where the file gives it (a default that no longer fits,
        // e.g. elite against a smaller population, is blamed on the table).
        let key = format!("mpc.ea.{field}");
        if src.has(&key) {
            src.key(&key, msg)
        } else {
            src.at(mpc_s, "mpc.ea", msg)
        }
    })?;
    Ok(s)
}

/// `[mpc.grad]` over the defaults.
pub(super) fn grad_settings(c: &Ctx<'_>) -> Result<GradSettings, ConfigError> {
    let mpc = c.mpc;
    let mut g = GradSettings::default();
    if let Some(r) = &mpc.grad {
        if let Some(v) = r.fd_step {
            g.fd_step = v.0;
        }
        if let Some(v) = r.initial_step {
            g.initial_step = v.0;
        }
        if let Some(v) = r.shrink {
            g.shrink = v.0;
        }
        if let Some(v) = r.max_backtracks {
            g.max_backtracks = v;
        }
        if let Some(v) = r.memory {
            g.memory = v;
        }
        if let Some(v) = r.smoothing {
            g.smoothing = v.0;
        }
        g.derivatives = match r.derivatives {
            DerivativesKind::Auto => Derivatives::Auto,
            DerivativesKind::Differences => Derivatives::Differences,
        };
    }
    g.check().map_err(|m| c.src.key("mpc.grad.memory", m))?;
    Ok(g)
}
