//! `[plant.params]` / `[model.params]`: the table a registered plant's constructor reads
//! its parameters from ([`super::plants::Registry`]).
//!
//! Invariant: every read is one line in the constructor and fails with the same
//! `file:line:col: key …` error as the rest of the file; every key the file gives is read
//! by the constructor or refused as unknown, so a misspelt parameter never silently keeps
//! its default.

use std::cell::RefCell;
use std::ops::RangeInclusive;

use super::source::{ConfigError, Source};

/// The parameters of one plant, as the configuration file gives them.
///
/// A constructor reads each parameter with a default (or [`Params::required`]); the value
/// is checked at once and an error points at it in the file:
///
/// ```
/// use evompc::config::{ConfigError, Params};
///
/// struct Cart { mass: f64, friction: f64 }
///
/// fn from_params(p: &Params) -> Result<Cart, ConfigError> {
///     Ok(Cart {
///         mass: p.positive("mass", 1.0)?,          // kg
///         friction: p.non_negative("friction", 0.5)?, // N·s/m
///     })
/// }
/// ```
pub struct Params<'a> {
    src: &'a Source<'a>,
    /// Where the table is in the file (`plant.params`).
    prefix: String,
    /// The registered kind, for messages.
    plant: &'a str,
    table: Option<&'a toml::Table>,
    /// Each parameter read so far, with the value in effect.
    read: RefCell<Vec<(String, f64)>>,
    /// Every name asked for, given or not: what an unknown key's error offers instead.
    asked: RefCell<Vec<String>>,
    /// Building only to describe the plant (`plants`): a required parameter reads as
    /// this placeholder and is recorded as NaN, so the plant still names its states.
    describing: Option<f64>,
}

impl<'a> Params<'a> {
    pub(crate) fn new(
        src: &'a Source<'a>,
        prefix: String,
        plant: &'a str,
        table: Option<&'a toml::Table>,
    ) -> Self {
        Params {
            src,
            prefix,
            plant,
            table,
            read: RefCell::new(Vec::new()),
            asked: RefCell::new(Vec::new()),
            describing: None,
        }
    }

    /// Parameters for describing a plant from its defaults: a required one reads as
    /// `placeholder` and is listed with a NaN value (what `plants` shows as "required").
    pub(crate) fn describing(mut self, placeholder: f64) -> Self {
        self.describing = Some(placeholder);
        self
    }

    /// The registered kind these parameters are for (`[plant] kind`).
    pub fn plant(&self) -> &str {
        self.plant
    }

    /// The dotted key of parameter `name` in the file (`plant.params.mass`).
    pub fn key(&self, name: &str) -> String {
        format!("{}.{name}", self.prefix)
    }

    /// An error at parameter `name` (at its value when the file gives it, else at the
    /// table), for a check of the constructor's own, e.g. one relating two parameters.
    pub fn error(&self, name: &str, message: impl Into<String>) -> ConfigError {
        self.src.key(&self.key(name), message)
    }

    /// A finite number, or `default` when the file leaves it out. Integers are accepted.
    pub fn number(&self, name: &str, default: f64) -> Result<f64, ConfigError> {
        self.checked(name, Some(default), |_| true, "a finite number")
    }

    /// A finite number the file must give.
    pub fn required(&self, name: &str) -> Result<f64, ConfigError> {
        self.checked(name, None, |_| true, "a finite number")
    }

    /// A finite number if the file gives one.
    pub fn optional(&self, name: &str) -> Result<Option<f64>, ConfigError> {
        self.ask(name);
        match self.table.and_then(|t| t.get(name)) {
            None => Ok(None),
            Some(_) => self.required(name).map(Some),
        }
    }

    /// A finite number > 0, or `default`.
    pub fn positive(&self, name: &str, default: f64) -> Result<f64, ConfigError> {
        self.checked(name, Some(default), |v| v > 0.0, "a finite number > 0")
    }

    /// A finite number ≥ 0, or `default`.
    pub fn non_negative(&self, name: &str, default: f64) -> Result<f64, ConfigError> {
        self.checked(name, Some(default), |v| v >= 0.0, "a finite number >= 0")
    }

    /// A number in `range`, or `default`.
    pub fn in_range(
        &self,
        name: &str,
        default: f64,
        range: RangeInclusive<f64>,
    ) -> Result<f64, ConfigError> {
        use crate::readable::exact;
        let what = format!("in [{}, {}]", exact(*range.start()), exact(*range.end()));
        self.checked(name, Some(default), |v| range.contains(&v), &what)
    }

    /// A true/false switch, or `default`.
    pub fn flag(&self, name: &str, default: bool) -> Result<bool, ConfigError> {
        self.ask(name);
        let v = match self.table.and_then(|t| t.get(name)) {
            None => default,
            Some(toml::Value::Boolean(b)) => *b,
            Some(other) => {
                return Err(self.error(
                    name,
                    format!("must be true or false, got {}", other.type_str()),
                ))
            }
        };
        self.read
            .borrow_mut()
            .push((name.to_string(), f64::from(u8::from(v))));
        Ok(v)
    }

    fn checked(
        &self,
        name: &str,
        default: Option<f64>,
        ok: impl Fn(f64) -> bool,
        what: &str,
    ) -> Result<f64, ConfigError> {
        self.ask(name);
        let v = match (self.table.and_then(|t| t.get(name)), default) {
            (None, Some(d)) => d,
            (None, None) if self.describing.is_some() => {
                self.read.borrow_mut().push((name.to_string(), f64::NAN));
                return Ok(self.describing.unwrap_or(1.0));
            }
            (None, None) => {
                return Err(self.error(
                    name,
                    format!(
                        "missing: {} needs `{name} = …` in [{}]",
                        self.plant, self.prefix
                    ),
                ))
            }
            (Some(toml::Value::Float(f)), _) => *f,
            // An integer parameter (`mass = 2`) is the same number.
            (Some(toml::Value::Integer(i)), _) => *i as f64,
            (Some(other), _) => {
                return Err(self.error(name, format!("must be {what}, got {}", other.type_str())))
            }
        };
        if !(v.is_finite() && ok(v)) {
            return Err(self.error(
                name,
                format!("must be {what}, got {}", crate::readable::exact(v)),
            ));
        }
        self.read.borrow_mut().push((name.to_string(), v));
        Ok(v)
    }

    fn ask(&self, name: &str) {
        let mut asked = self.asked.borrow_mut();
        if !asked.iter().any(|a| a == name) {
            asked.push(name.to_string());
        }
    }

    /// After the constructor: every key of the table must have been read.
    pub(crate) fn finish(self) -> Result<Vec<(String, f64)>, ConfigError> {
        let read = self.read.take();
        let asked = self.asked.take();
        if let Some(t) = self.table {
            if let Some(unknown) = t.keys().find(|k| !asked.contains(k)) {
                let offer = if asked.is_empty() {
                    format!("{} takes no parameters", self.plant)
                } else {
                    format!("{} takes {}", self.plant, asked.join(", "))
                };
                return Err(self
                    .src
                    .key(&self.key(unknown), format!("unknown parameter; {offer}")));
            }
        }
        Ok(read)
    }
}
