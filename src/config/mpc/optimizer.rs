//! `[mpc] optimizer` and the optimizers' tables (`[mpc.<name>]`), for any registered
//! optimizer ([`crate::mpc::registry`]): the tables taken out of the document before
//! serde reads it, every key the file gives checked against its registration (known,
//! of its kind, in its range, at its line), and the named optimizer's reader run over
//! them into an [`OptimizerSpec`].
//!
//! Invariant: a key in an optimizer's table is one its registration declares, with a
//! value of its kind and range, whether or not that optimizer runs, or the file is
//! refused at that key; the reader's own checks come out positioned the same way.

use toml::de::{DeTable, DeValue};

use super::{ConfigError, Ctx, OptimizerSpec};
use crate::config::ranges::{number, KeyRange};
use crate::config::source::Source;
use crate::mpc::registry::{Key, Kind, Optimizers, SettingError, Table, Tables};

/// The optimizer the file names (the EA where it names none), its settings read.
pub(super) fn optimizer(c: &Ctx<'_>) -> Result<OptimizerSpec, ConfigError> {
    let src = c.src;
    let name = c
        .mpc
        .optimizer
        .as_ref()
        .map_or("ea", |n| n.get_ref().as_str());
    let Some(entry) = src.optimizers().get(name) else {
        return Err(src.key(
            "mpc.optimizer",
            format!(
                "unknown optimizer `{}`: the registered ones are {}",
                ConfigError::quote(name),
                src.optimizers().names().join(", ")
            ),
        ));
    };
    let tables = DocTables::new(src, name);
    let settings = (entry.read)(&tables).map_err(|e| positioned(src, name, e))?;
    Ok(OptimizerSpec {
        name: name.to_string(),
        settings,
    })
}

/// A reader's error as the configuration's: the tables here make only [`ConfigError`]s.
fn positioned(src: &Source<'_>, name: &str, e: SettingError) -> ConfigError {
    match e.0.downcast::<ConfigError>() {
        Ok(c) => *c,
        Err(other) => src.key(&format!("mpc.{name}"), other.to_string()),
    }
}

/// Takes every registered optimizer's table out of `[mpc]` (serde's schema does not
/// know them), checking each against its registration first.
pub(crate) fn take_tables(src: &Source<'_>, doc: &mut DeTable<'_>) -> Result<(), ConfigError> {
    let Some(DeValue::Table(mpc)) = doc.get_mut("mpc").map(|v| v.get_mut()) else {
        return Ok(());
    };
    for entry in src.optimizers().iter() {
        let Some(table) = mpc.get(entry.name.as_str()) else {
            continue;
        };
        let key = format!("mpc.{}", entry.name);
        let DeValue::Table(t) = table.get_ref() else {
            return Err(src.error(
                Some(table.span()),
                &key,
                format!("must be a table, got {}", table.get_ref().type_str()),
            ));
        };
        check_table(src, &key, t, entry.keys)?;
        mpc.remove(entry.name.as_str());
    }
    Ok(())
}

/// Every key of `t` (the table at `prefix`) against `keys`.
fn check_table(
    src: &Source<'_>,
    prefix: &str,
    t: &DeTable<'_>,
    keys: &[Key],
) -> Result<(), ConfigError> {
    for (k, v) in t.iter() {
        let name: &str = k.get_ref();
        let full = format!("{prefix}.{name}");
        let Some(key) = keys.iter().find(|key| key.name == name) else {
            let known: Vec<&str> = keys.iter().map(|k| k.name).collect();
            return Err(src.error(
                Some(k.span()),
                &full,
                format!(
                    "unknown field `{}`, expected {}",
                    ConfigError::quote(name),
                    expected(&known)
                ),
            ));
        };
        check_value(key, v.get_ref())
            .map_err(|message| src.error(Some(v.span()), &full, message))?;
    }
    Ok(())
}

/// Why `v` is not a value of `key`, if it is not.
fn check_value(key: &Key, v: &DeValue<'_>) -> Result<(), String> {
    if let Some(range) = key_range(key) {
        return range
            .refusal(v)
            .unwrap_or_else(|| Err(format!("must be {}, got {}", range.words(), v.type_str())));
    }
    match key.kind {
        Kind::Choice(words) => match v.as_str() {
            Some(w) if words.contains(&w) => Ok(()),
            Some(w) => Err(format!(
                "unknown variant `{}`, expected {}",
                ConfigError::quote(w),
                expected(words)
            )),
            None => Err(format!(
                "invalid type: {}, expected {}",
                v.type_str(),
                expected(words)
            )),
        },
        Kind::Flag => match v.as_bool() {
            Some(_) => Ok(()),
            None => Err(format!("must be true or false, got {}", v.type_str())),
        },
        Kind::Number { .. } | Kind::Integer { .. } => Ok(()),
    }
}

/// serde's words for what was expected: `` `a` ``, `` `a` or `b` ``, `` one of `a`, `b`, `c` ``.
fn expected(words: &[&str]) -> String {
    let quoted: Vec<String> = words.iter().map(|w| format!("`{w}`")).collect();
    match quoted.as_slice() {
        [one] => one.clone(),
        [a, b] => format!("{a} or {b}"),
        _ => format!("one of {}", quoted.join(", ")),
    }
}

/// A numeric key's range in the words and checks of [`crate::config::ranges`] (`None`
/// for a word or a switch).
pub(crate) fn key_range(key: &Key) -> Option<KeyRange> {
    let (min, above_min, max, integer, unit) = match key.kind {
        Kind::Number {
            min,
            above_min,
            max,
            unit,
        } => (min, above_min, max, false, unit),
        Kind::Integer { min, max } => (min, false, max, true, ""),
        Kind::Choice(_) | Kind::Flag => return None,
    };
    Some(KeyRange {
        key: key.name.into(),
        min,
        above_min,
        max,
        integer,
        unit,
    })
}

/// The optimizer tables of the file's `[mpc]`, read from its spanned document.
struct DocTables<'s> {
    selected: &'s str,
    views: Vec<View<'s>>,
    none: View<'s>,
}

impl<'s> DocTables<'s> {
    fn new(src: &'s Source<'s>, selected: &'s str) -> Self {
        let mpc = src
            .document()
            .and_then(|d| d.get("mpc"))
            .and_then(|m| m.get_ref().as_table());
        let views = src
            .optimizers()
            .iter()
            .map(|e| View {
                src,
                prefix: format!("mpc.{}", e.name),
                table: mpc
                    .and_then(|m| m.get(e.name.as_str()))
                    .and_then(|t| t.get_ref().as_table()),
            })
            .collect();
        let none = View {
            src,
            prefix: "mpc".into(),
            table: None,
        };
        DocTables {
            selected,
            views,
            none,
        }
    }
}

impl Tables for DocTables<'_> {
    fn selected(&self) -> &str {
        self.selected
    }
    fn table(&self, name: &str) -> &dyn Table {
        let registered = |o: &Optimizers| o.iter().position(|e| e.name == name);
        match registered(self.none.src.optimizers()) {
            Some(i) => &self.views[i],
            None => &self.none,
        }
    }
}

/// One optimizer's table, as the file gives it.
struct View<'s> {
    src: &'s Source<'s>,
    prefix: String,
    table: Option<&'s DeTable<'s>>,
}

impl View<'_> {
    fn value(&self, key: &str) -> Option<&DeValue<'_>> {
        self.table.and_then(|t| t.get(key)).map(|v| v.get_ref())
    }
}

impl Table for View<'_> {
    fn given(&self) -> bool {
        self.table.is_some()
    }
    fn has(&self, key: &str) -> bool {
        self.value(key).is_some()
    }
    fn number(&self, key: &str) -> Option<f64> {
        self.value(key).and_then(number).map(|(v, _)| v)
    }
    fn word(&self, key: &str) -> Option<&str> {
        self.value(key).and_then(DeValue::as_str)
    }
    fn flag(&self, key: &str) -> Option<bool> {
        self.value(key).and_then(DeValue::as_bool)
    }
    fn error(&self, key: &str, message: String) -> SettingError {
        let at = if key.is_empty() {
            self.prefix.clone()
        } else {
            format!("{}.{key}", self.prefix)
        };
        SettingError(Box::new(self.src.key(&at, message)))
    }
}
