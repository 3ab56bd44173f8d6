//! `[plant]` and `[model]`: a kind from the registry, built from its parameters, and the
//! model's declarations checked for consistency.

use super::{
    BuiltModel, ConfigError, Layout, Model, Params, PlantSpec, RawPlant, Registry, Source,
};

pub(super) fn plant_spec(
    raw: &RawPlant,
    src: &Source<'_>,
    table: &str,
    registry: &Registry,
) -> Result<PlantSpec, ConfigError> {
    let kind = raw.kind.get_ref().as_str();
    let Some(ctor) = registry.get(kind) else {
        let hint = if kind == "custom" {
            "; a plant of your own is registered by name with evompc::App (docs/custom-plant.md)"
        } else {
            ""
        };
        return Err(src.at(
            &raw.kind,
            &format!("{table}.kind"),
            format!(
                "unknown plant kind \"{}\"; this program has {}{hint}",
                ConfigError::quote(kind),
                registry.names().join(", ")
            ),
        ));
    };
    let (name, params) = params_table(raw, src, table, kind)?;
    let params = Params::new(src, format!("{table}.{name}"), kind, params);
    let built = ctor(&params)?;
    let parameters = params.finish()?;
    check_model(built.as_ref(), src, &format!("{table}.kind"))?;
    let mut spec = PlantSpec {
        kind: kind.to_string(),
        model: BuiltModel(built),
        parameters,
        substep: raw.substep.map(|s| s.0).unwrap_or(1e-3),
        initial: Vec::new(),
    };
    spec.initial = initial_state(raw, src, table, spec.build().as_ref())?;
    Ok(spec)
}

/// The built-in plants' older names for `[TABLE.params]`, each with the kinds that may
/// use it (`evompc identify` writes its trial values where the file has them).
pub(crate) const LEGACY_PARAM_TABLES: [(&str, &[&str]); 2] =
    [("beam", &["beam", "beam-reduced"]), ("arm", &["arm"])];

/// The table the parameters are in: `[TABLE.params]`, or one of the built-in plants'
/// older names for it (`[plant.beam]`, `[plant.arm]`), given at most once.
fn params_table<'r>(
    raw: &'r RawPlant,
    src: &Source<'_>,
    table: &str,
    kind: &str,
) -> Result<(&'static str, Option<&'r toml::Table>), ConfigError> {
    let mut given = vec![("params", raw.params.as_ref())];
    for (legacy, owners) in LEGACY_PARAM_TABLES {
        let t = if legacy == "beam" {
            &raw.beam
        } else {
            &raw.arm
        };
        if t.is_some() && !owners.contains(&kind) {
            return Err(src.key(
                &format!("{table}.{legacy}"),
                format!(
                    "given, but {table}.kind is \"{}\"; parameters go in [{table}.params]",
                    ConfigError::quote(kind)
                ),
            ));
        }
        given.push((legacy, t.as_ref()));
    }
    let present: Vec<_> = given.iter().filter(|(_, t)| t.is_some()).collect();
    if present.len() > 1 {
        return Err(src.key(
            &format!("{table}.{}", present[1].0),
            format!("give the parameters once, in [{table}.params]"),
        ));
    }
    let (name, params) = present
        .first()
        .map(|(n, t)| (*n, *t))
        .unwrap_or(("params", None));
    Ok((name, params))
}

/// `[TABLE.initial]`: a value per named state, zero for the others.
fn initial_state(
    raw: &RawPlant,
    src: &Source<'_>,
    table: &str,
    model: &dyn Model,
) -> Result<Vec<f64>, ConfigError> {
    let names = model.state_names();
    let mut initial = vec![0.0; names.len()];
    if let Some(init) = &raw.initial {
        for (name, value) in init.get_ref() {
            match names.iter().position(|n| n == name) {
                Some(i) => initial[i] = value.0,
                None => {
                    return Err(src.at(
                        init,
                        &format!("{table}.initial.{name}"),
                        format!("unknown state; {} has {}", model.name(), names.join(", ")),
                    ))
                }
            }
        }
    }
    Ok(initial)
}

/// What the rest of the program relies on a model to declare consistently: a user's
/// constructor can get it wrong, and then the file that names it is what is refused.
pub(super) fn check_model(m: &dyn Model, src: &Source<'_>, key: &str) -> Result<(), ConfigError> {
    let (n, inputs) = (m.state_dim(), m.input_dim());
    let problem = if n == 0 || inputs == 0 {
        Some(format!(
            "has {n} states and {inputs} inputs; it needs at least one of each"
        ))
    } else if 2 * m.dof() > n {
        Some(format!(
            "has dof = {} but only {n} states: dof is the shorthand for [q, q̇, …]; a plant \
             without rates declares is_measured instead (docs/custom-plant.md)",
            m.dof()
        ))
    } else if let Err(e) = Layout::of(m) {
        Some(e.to_string())
    } else if !m.state_units().is_empty() && m.state_units().len() != n {
        Some(format!(
            "names {n} states but gives {} state units",
            m.state_units().len()
        ))
    } else if !m.input_units().is_empty() && m.input_units().len() != inputs {
        Some(format!(
            "names {inputs} inputs but gives {} input units",
            m.input_units().len()
        ))
    } else if n > 2 * evompc_drivers::MAX_AXES || inputs > evompc_drivers::MAX_AXES {
        Some(format!(
            "has {n} states and {inputs} inputs; at most {} and {} are supported",
            2 * evompc_drivers::MAX_AXES,
            evompc_drivers::MAX_AXES
        ))
    } else {
        None
    };
    match problem {
        Some(p) => Err(src.key(key, format!("the model {} {p}", m.name()))),
        None => Ok(()),
    }
}
