//! The EA's settings: Table 2's N, D, S, S', p_m, p_c, Δx, σ, the random region of the
//! heirs' tails and what α adapts to, with the checks a file's values go through.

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
