//! The optimizer registry: every optimizer a configuration can name in `[mpc]
//! optimizer`, each one [`Registration`] (its name, the keys of its `[mpc.<name>]` table
//! with their ranges, and the reader that turns the tables into its [`Settings`]).
//! [`Settings`] is what the rest of the program asks of an optimizer: to build it for a
//! problem, whether it runs on islands, what it costs in memory and rollouts, its σ.
//!
//! Invariant: nothing outside an optimizer's own file matches over kinds of optimizer;
//! the planner, the islands, the budgets, `[mpc] threads` and the console's retuning ask
//! the [`Settings`] of the one the file names, found here by name. The built-in
//! optimizers are registrations like any other ([`super::builtin`]), so a lab's own is
//! one file and one [`Optimizers::with`] line.

use std::any::Any;
use std::fmt::Debug;
use std::sync::Arc;

use super::problem::{InputBlock, Problem, ProblemError};
use super::search::Optimizer;

/// Most candidates an optimizer may keep per interval (a population, samples).
pub const MAX_POPULATION: usize = 100_000;
/// Most levels L of an input's grid.
pub const MAX_LEVELS: u32 = 1_000_000;
/// Largest magnitude of a gain, weight or scale (far from overflow in a rollout).
pub const MAX_MAGNITUDE: f64 = 1e6;

/// The values a key of an optimizer's table takes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    /// A number in [min, max] (above `min` if `above_min`); `unit` for the words.
    Number {
        /// Least value.
        min: f64,
        /// Whether `min` itself is excluded.
        above_min: bool,
        /// Largest value.
        max: f64,
        /// The unit (`s`, or empty).
        unit: &'static str,
    },
    /// An integer in [min, max].
    Integer {
        /// Least value.
        min: f64,
        /// Largest value.
        max: f64,
    },
    /// One of these words (the first is the default).
    Choice(&'static [&'static str]),
    /// `true` or `false`.
    Flag,
}

/// One key of an optimizer's table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Key {
    /// Its name in the table (`population`).
    pub name: &'static str,
    /// What it takes.
    pub kind: Kind,
}

impl Key {
    /// A number in [min, max].
    pub const fn number(name: &'static str, min: f64, max: f64) -> Self {
        let kind = Kind::Number {
            min,
            above_min: false,
            max,
            unit: "",
        };
        Key { name, kind }
    }
    /// A number > 0 and ≤ max.
    pub const fn positive(name: &'static str, max: f64) -> Self {
        let kind = Kind::Number {
            min: 0.0,
            above_min: true,
            max,
            unit: "",
        };
        Key { name, kind }
    }
    /// An integer in [min, max].
    pub const fn integer(name: &'static str, min: f64, max: f64) -> Self {
        Key {
            name,
            kind: Kind::Integer { min, max },
        }
    }
    /// One of `words`, the first the default.
    pub const fn choice(name: &'static str, words: &'static [&'static str]) -> Self {
        Key {
            name,
            kind: Kind::Choice(words),
        }
    }
}

/// A setting the reader refused: the configuration positions it at its key.
#[derive(Debug)]
pub struct SettingError(pub Box<dyn std::error::Error + Send + Sync>);

/// One `[mpc.<name>]` table as the file gives it. Every value has already been checked
/// against its [`Key`] (type and range, at its line), so the getters cannot fail; a key
/// the file leaves out reads as `None`.
pub trait Table {
    /// Whether the file gives the table at all.
    fn given(&self) -> bool;
    /// Whether the file gives `key`.
    fn has(&self, key: &str) -> bool;
    /// A number (an integer is the same number).
    fn number(&self, key: &str) -> Option<f64>;
    /// A word of a [`Kind::Choice`].
    fn word(&self, key: &str) -> Option<&str>;
    /// A switch.
    fn flag(&self, key: &str) -> Option<bool>;
    /// An error at `key` (positioned at the table where the file leaves the key out;
    /// `""` names the table itself), for a check of the reader's own, such as one
    /// relating two keys.
    fn error(&self, key: &str, message: String) -> SettingError;

    /// A count: an integer key.
    fn count(&self, key: &str) -> Option<usize> {
        self.number(key).map(|v| v as usize)
    }
}

/// The optimizer tables of `[mpc]`: the named optimizer's own and any other it reads (the
/// memetic optimizer reads `[mpc.ea]` and `[mpc.grad]`).
pub trait Tables {
    /// The optimizer the file names.
    fn selected(&self) -> &str;
    /// `[mpc.<name>]` (empty where the file does not give it).
    fn table(&self, name: &str) -> &dyn Table;
}

/// An optimizer's validated settings: what the program asks of it.
pub trait Settings: Debug + Send + Sync + 'static {
    /// The optimizer for `problem`, its random draws seeded with `seed`.
    fn build(&self, problem: &Problem, seed: u64) -> Result<Box<dyn Optimizer>, ProblemError>;
    /// Why islands cannot run it (`[mpc] threads` > 1 is refused with this), or `None`
    /// when they can: its [`Optimizer::emigrate`] and [`Optimizer::immigrate`] carry the
    /// best between islands.
    fn no_islands(&self) -> Option<&'static str> {
        None
    }
    /// Rollouts one of its cycles (a generation, a step) costs at most, for a problem of
    /// `genes` decision variables: the work budget's figure.
    fn rollouts_per_cycle(&self, genes: f64) -> f64;
    /// Bytes its search keeps for `genes` decision variables, and the key the memory
    /// budget blames when it is over (every island keeps as much).
    fn memory(&self, genes: f64) -> (f64, &'static str);
    /// The settings against the decision blocks: the key at fault and why.
    fn check_blocks(&self, _blocks: &[InputBlock]) -> Result<(), (String, String)> {
        Ok(())
    }
    /// σ of an adaptive mutation range, if it has one (the console retunes it).
    fn sigma(&self) -> Option<f64> {
        None
    }
    /// Takes a retuned σ.
    fn set_sigma(&mut self, _sigma: Option<f64>) {}
    /// A copy.
    fn boxed_clone(&self) -> Box<dyn Settings>;
    /// The concrete settings, for a caller that knows them (a test, a benchmark).
    fn as_any(&self) -> &dyn Any;
}

/// The optimizer `[mpc] optimizer` names, with its settings.
#[derive(Debug)]
pub struct OptimizerSpec {
    /// The registered name.
    pub name: String,
    /// Its settings.
    pub settings: Box<dyn Settings>,
}

impl Clone for OptimizerSpec {
    fn clone(&self) -> Self {
        OptimizerSpec {
            name: self.name.clone(),
            settings: self.settings.boxed_clone(),
        }
    }
}

impl OptimizerSpec {
    /// The settings as `T`, where they are one.
    pub fn get<T: 'static>(&self) -> Option<&T> {
        self.settings.as_any().downcast_ref()
    }

    /// Why this optimizer cannot run on islands, in words, or `None` when it can.
    pub fn islands_refused(&self) -> Option<String> {
        let why = self.settings.no_islands()?;
        Some(format!("islands need a randomised optimizer: {why}"))
    }
}

/// Reads an optimizer's settings from the tables of `[mpc]`.
pub type Reader = dyn Fn(&dyn Tables) -> Result<Box<dyn Settings>, SettingError> + Send + Sync;

/// One registered optimizer.
#[derive(Clone)]
pub struct Registration {
    /// The name a configuration gives in `[mpc] optimizer`, and its table's (`[mpc.pso]`).
    pub name: String,
    /// The keys of its table.
    pub keys: &'static [Key],
    /// Its reader.
    pub read: Arc<Reader>,
}

impl Debug for Registration {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Registration")
            .field("name", &self.name)
            .field("keys", &self.keys)
            .finish_non_exhaustive()
    }
}

/// The optimizers a program knows.
#[derive(Debug, Clone, Default)]
pub struct Optimizers {
    entries: Vec<Registration>,
}

impl Optimizers {
    /// No optimizers at all.
    pub fn empty() -> Self {
        Optimizers::default()
    }

    /// Registers `name` with the keys of its table and its reader. A name registered
    /// again replaces the earlier entry (a lab may shadow a built-in optimizer).
    pub fn with<S, F>(mut self, name: &str, keys: &'static [Key], read: F) -> Self
    where
        S: Settings,
        F: Fn(&dyn Tables) -> Result<S, SettingError> + Send + Sync + 'static,
    {
        let read: Arc<Reader> =
            Arc::new(move |t: &dyn Tables| read(t).map(|s| Box::new(s) as Box<dyn Settings>));
        let entry = Registration {
            name: name.to_string(),
            keys,
            read,
        };
        match self.entries.iter_mut().find(|e| e.name == name) {
            Some(e) => *e = entry,
            None => self.entries.push(entry),
        }
        self
    }

    /// The optimizer registered as `name`.
    pub fn get(&self, name: &str) -> Option<&Registration> {
        self.entries.iter().find(|e| e.name == name)
    }

    /// Every registration, in registration order.
    pub fn iter(&self) -> impl Iterator<Item = &Registration> {
        self.entries.iter()
    }

    /// The registered names, in registration order.
    pub fn names(&self) -> Vec<&str> {
        self.entries.iter().map(|e| e.name.as_str()).collect()
    }
}
