//! The EA's settings: Table 2's N, D, S, S', p_m, p_c, Δx, σ, the random region of the
//! heirs' tails and what α adapts to, with the checks a file's values go through; and its
//! registration's parts: the keys of `[mpc.ea]`, their reader, what the program asks of
//! the settings.

use crate::mpc::problem::{InputBlock, Problem, ProblemError};
use crate::mpc::registry::{
    Key, SettingError, Settings, Tables, MAX_LEVELS, MAX_MAGNITUDE, MAX_POPULATION,
};
use crate::mpc::search::Optimizer;

/// Where the random chromosomes of each interval are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RandomRegion {
    /// Uniformly in L0 ± α·L0 (experiments.md: α scales the whole search region).
    Adaptive,
    /// Uniformly in 0..=L (leaves the late chattering the chapter's Fig. 5 removes).
    Full,
}

/// What the mutation range α(k) = 1 − exp(−e²/σ) is keyed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Adaptation {
    /// e = Ē*, the best's mean predicted output error (eq. 17, the chapter's law; what
    /// the reproduction runs). Near a still output α is near 0, also while a state
    /// penalty dominates the cost.
    Error,
    /// e = J / W, the best's whole predicted cost per unit of tracking weight (W = the
    /// tracking terms' weights times the cost's samples): Ē* where only |e| terms cost,
    /// plus each penalty's and increment term's share, so that the search opens up again
    /// while a bound is broken.
    Cost,
}

/// The EA's parameters (Tables 2, 8, 11).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EaSettings {
    /// Population size N.
    pub population: usize,
    /// Mating pool D: parents are drawn from the best D.
    pub mating_pool: usize,
    /// Elite S: the best S pass unchanged.
    pub elite: usize,
    /// Heirs S': the best S' are shifted into the next interval.
    pub heirs: usize,
    /// Per-gene mutation probability p_m.
    pub p_mutation: f64,
    /// Per-gene crossover (swap) probability p_c.
    pub p_crossover: f64,
    /// Largest mutation step Δx (genes).
    pub mutation_range: u32,
    /// σ of the adaptive range; `None` keeps α = 1.
    pub sigma: Option<f64>,
    /// Where random chromosomes come from.
    pub random_region: RandomRegion,
    /// What α(k) follows.
    pub adaptation: Adaptation,
}

impl EaSettings {
    /// Table 2's settings (N = 20, D = 6, S = 2, S' = 4, p_m = 0.1, p_c = 0.8, Δx = 1000).
    pub fn chapter(sigma: Option<f64>) -> Self {
        EaSettings {
            population: 20,
            mating_pool: 6,
            elite: 2,
            heirs: 4,
            p_mutation: 0.1,
            p_crossover: 0.8,
            mutation_range: 1000,
            sigma,
            random_region: RandomRegion::Adaptive,
            adaptation: Adaptation::Error,
        }
    }

    /// Checks the settings are consistent (S < N, 1 ≤ D ≤ N, S' ≤ N, probabilities).
    pub fn check(&self) -> Result<(), String> {
        self.check_field().map_err(|(_, msg)| msg)
    }

    /// [`EaSettings::check`], naming the `[mpc.ea]` key at fault.
    pub fn check_field(&self) -> Result<(), (&'static str, String)> {
        let n = self.population;
        if n < 2 {
            return Err(("population", "population must be at least 2".into()));
        }
        if self.elite >= n {
            return Err((
                "elite",
                format!("elite S = {} must be below N = {n}", self.elite),
            ));
        }
        if self.mating_pool == 0 || self.mating_pool > n {
            return Err((
                "mating_pool",
                format!("mating pool D = {} must be in 1..=N", self.mating_pool),
            ));
        }
        if self.heirs > n {
            return Err((
                "heirs",
                format!("heirs S' = {} must be at most N = {n}", self.heirs),
            ));
        }
        for (key, p) in [
            ("p_mutation", self.p_mutation),
            ("p_crossover", self.p_crossover),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err((key, "probabilities must be in [0, 1]".into()));
            }
        }
        if let Some(s) = self.sigma {
            if s.is_nan() || s <= 0.0 {
                return Err(("sigma", "sigma must be > 0".into()));
            }
        }
        Ok(())
    }
}

/// `[mpc.ea]`'s keys; Table 2's values where the file leaves one out.
pub const KEYS: &[Key] = &[
    Key::integer("population", 1.0, MAX_POPULATION as f64),
    Key::integer("mating_pool", 0.0, MAX_POPULATION as f64),
    Key::integer("elite", 0.0, MAX_POPULATION as f64),
    Key::integer("heirs", 0.0, MAX_POPULATION as f64),
    Key::number("p_mutation", 0.0, 1.0),
    Key::number("p_crossover", 0.0, 1.0),
    Key::integer("mutation_range", 0.0, MAX_LEVELS as f64),
    Key::positive("sigma", MAX_MAGNITUDE),
    Key::choice("random_region", &["adaptive", "full"]),
    Key::choice("adaptation", &["error", "cost"]),
];

impl EaSettings {
    /// `[mpc.ea]` over Table 2's settings.
    pub fn read(tables: &dyn Tables) -> Result<Self, SettingError> {
        let t = tables.table("ea");
        let d = EaSettings::chapter(None);
        let s = EaSettings {
            population: t.count("population").unwrap_or(d.population),
            mating_pool: t.count("mating_pool").unwrap_or(d.mating_pool),
            elite: t.count("elite").unwrap_or(d.elite),
            heirs: t.count("heirs").unwrap_or(d.heirs),
            p_mutation: t.number("p_mutation").unwrap_or(d.p_mutation),
            p_crossover: t.number("p_crossover").unwrap_or(d.p_crossover),
            mutation_range: t
                .number("mutation_range")
                .map_or(d.mutation_range, |v| v as u32),
            sigma: t.number("sigma"),
            random_region: match t.word("random_region") {
                Some("full") => RandomRegion::Full,
                _ => RandomRegion::Adaptive,
            },
            adaptation: match t.word("adaptation") {
                Some("cost") => Adaptation::Cost,
                _ => Adaptation::Error,
            },
        };
        // At the key at fault where the file gives it (a default that no longer fits,
        // e.g. elite against a smaller population, is blamed on the table).
        s.check_field()
            .map_err(|(field, msg)| t.error(if t.has(field) { field } else { "" }, msg))?;
        Ok(s)
    }

    /// Bytes of a search of `genes` genes: three gene arrays (population, offspring,
    /// scratch) of i32, plus costs.
    pub fn memory_bytes(&self, genes: f64) -> f64 {
        self.population as f64 * (3.0 * 4.0 * genes + 6.0 * 8.0)
    }

    /// Δx against the L levels of each block.
    pub fn check_levels(&self, blocks: &[InputBlock]) -> Result<(), (String, String)> {
        match blocks.iter().find(|b| self.mutation_range > b.levels) {
            Some(b) => Err((
                "mpc.ea.mutation_range".into(),
                format!(
                    "Δx = {} exceeds the L = {} levels of an input",
                    self.mutation_range, b.levels
                ),
            )),
            None => Ok(()),
        }
    }
}

impl Settings for EaSettings {
    fn build(&self, problem: &Problem, seed: u64) -> Result<Box<dyn Optimizer>, ProblemError> {
        Ok(Box::new(
            super::Ea::new(problem, *self, seed).map_err(ProblemError)?,
        ))
    }
    fn rollouts_per_cycle(&self, _genes: f64) -> f64 {
        self.population as f64
    }
    fn memory(&self, genes: f64) -> (f64, &'static str) {
        (self.memory_bytes(genes), "mpc.ea.population")
    }
    fn check_blocks(&self, blocks: &[InputBlock]) -> Result<(), (String, String)> {
        self.check_levels(blocks)
    }
    fn sigma(&self) -> Option<f64> {
        self.sigma
    }
    fn set_sigma(&mut self, sigma: Option<f64>) {
        self.sigma = sigma;
    }
    fn boxed_clone(&self) -> Box<dyn Settings> {
        Box::new(*self)
    }
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
