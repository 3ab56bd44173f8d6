//! Tuning without a restart: `KEY=VALUE` changes validated exactly like the file.
//!
//! Invariant: a change is written into the configuration's own text at the key's
//! position and the whole text is validated again with the same registry, so a value
//! the file would refuse is refused with the file's error text; only keys that
//! `[console.tune]` lists (a subset of [`crate::config::console::TUNABLE`]) change, within its limits.

use std::path::PathBuf;

use super::hub::Change;
use crate::config::console::{value_at, TuneLimit, TUNABLE};
use crate::config::plants::Registry;
use crate::config::{Config, ConfigError, Source};
use crate::mpc::threaded::Retune;

/// Why a tuning was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub String);

/// The configuration as tuned so far.
pub struct Tuner {
    path: PathBuf,
    registry: Registry,
    text: String,
    limits: Vec<TuneLimit>,
    revision: u32,
}

impl Tuner {
    /// Starts from the running configuration.
    pub fn new(cfg: &Config) -> Self {
        Tuner {
            path: cfg.path.clone(),
            registry: cfg.registry.clone(),
            text: cfg.text.to_string(),
            limits: cfg
                .console
                .as_ref()
                .map(|c| c.tune.clone())
                .unwrap_or_default(),
            revision: 0,
        }
    }

    /// The configuration text with every accepted change (`tune --save`).
    pub fn text(&self) -> &str {
        &self.text
    }

    /// The tunable keys with their values now.
    pub fn values(&self) -> Vec<(String, f64)> {
        let name = self.path.display().to_string();
        let src = Source::new(&name, &self.text);
        self.limits
            .iter()
            .filter_map(|l| value_at(&src, &l.key).map(|v| (l.key.clone(), v)))
            .collect()
    }

    /// The limits, for the page's controls.
    pub fn limits(&self) -> &[TuneLimit] {
        &self.limits
    }

    /// Validates `changes` (`KEY=VALUE` each) against the configuration as it stands:
    /// the retuning for the optimizer, the changes, and the text they make, which
    /// [`Tuner::commit`] keeps once the optimizer has the retuning.
    pub fn propose(&self, changes: &[(String, String)]) -> Result<Proposal, Refused> {
        if changes.is_empty() {
            return Err(Refused("no KEY=VALUE given".into()));
        }
        let name = self.path.display().to_string();
        let mut text = self.text.clone();
        let mut out = Vec::new();
        for (key, value) in changes {
            let Some(limit) = self.limits.iter().find(|l| l.key == *key) else {
                let why = if super::is_tunable(key) {
                    format!(
                        "`{key}` is not enabled for tuning: list it in [console.tune] of {name} \
                         with its limits, e.g. \"{key}\" = [min, max]"
                    )
                } else {
                    format!(
                        "`{key}` cannot change while the daemon runs (restart with the edited file); \
                         the tunable keys are {}",
                        TUNABLE.join(", ")
                    )
                };
                return Err(Refused(why));
            };
            let new: f64 = value.trim().parse().map_err(|_| {
                Refused(format!(
                    "`{key}`: must be a number, got `{}`",
                    ConfigError::quote(value)
                ))
            })?;
            if !(limit.min..=limit.max).contains(&new) {
                return Err(Refused(format!(
                    "`{key}`: must be within [{}, {}] ([console.tune] of {name}), got {new}",
                    limit.min, limit.max
                )));
            }
            let src = Source::new(&name, &text);
            let (Some(old), Some(span)) = (value_at(&src, key), src.span_of(key)) else {
                return Err(Refused(format!("`{key}` is no longer in the file")));
            };
            // A change to the value in force is no change: it must not make a revision.
            if new == old {
                return Err(Refused(format!(
                    "`{key}` is already {old}: nothing to change"
                )));
            }
            // An integer key keeps integer syntax, so the file's own type check applies.
            let literal = if text[span.clone()].contains(['.', 'e', 'E']) || new.fract() != 0.0 {
                format!("{new:?}")
            } else {
                format!("{}", new as i64)
            };
            text = format!("{}{literal}{}", &text[..span.start], &text[span.end..]);
            out.push(Change {
                key: key.clone(),
                old,
                new,
            });
        }
        let cfg = Config::parse_with(&text, &self.path, &self.registry)
            .map_err(|e| Refused(ConfigError::clean_message(&e.to_string())))?;
        let crate::config::ControllerSpec::Mpc(spec) = &cfg.controller else {
            return Err(Refused("tuning needs controller.kind = \"mpc\"".into()));
        };
        Ok(Proposal {
            retune: Retune {
                revision: self.revision + 1,
                spec: spec.clone(),
                max_generations: cfg.daemon.max_generations,
            },
            changes: out,
            text,
        })
    }

    /// Keeps a proposal's text as the configuration now; returns its revision.
    pub fn commit(&mut self, text: String) -> u32 {
        self.revision += 1;
        self.text = text;
        self.revision
    }
}

/// A validated retuning, not yet taken.
pub struct Proposal {
    /// For the optimizer thread.
    pub retune: Retune,
    /// What changes.
    pub changes: Vec<Change>,
    /// The configuration text with the changes.
    pub text: String,
}

/// `KEY=VALUE` lines (or `&`-separated pairs) into pairs; blank lines and `#` comments
/// are skipped.
pub fn parse_pairs(body: &str) -> Result<Vec<(String, String)>, Refused> {
    body.split(['\n', '&'])
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            l.split_once('=')
                .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
                .ok_or_else(|| Refused(format!("`{}`: expected KEY=VALUE", ConfigError::quote(l))))
        })
        .collect()
}
