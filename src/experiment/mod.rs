//! `evompc experiment`: the chapter's tables and figures as commands
//! (`shared/spec/experiments.md`), on one machine or split across many.
//!
//! An experiment is a [`Plan`]: cells (one configuration each, run `runs` times with
//! seeds S, S+1, …), trace runs for the figures, the tables that reduce the cells' runs to
//! rows, and the figures. Every run is `evompc sim` (the daemon's loop on the virtual
//! clock) of a configuration derived from a shipped one, so a table is exactly as
//! repeatable as one simulation.
//!
//! Invariant: a run's record depends only on its job (configuration, duration, seed),
//! never on the thread or shard that ran it, and the reports are computed from the
//! records in job order; so the CSV is the same bytes for any `--threads`, and `merge`
//! of any set of shards covering every job gives the files an unsharded run gives. The
//! one exception is `ts_over_tr`, a measured CPU time.

mod plans;
mod progress;
pub mod report;
mod runner;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use plans::grid::{GridDef, NAME as GRID};
pub use progress::{Bar, Lines, Progress, RunReport};

/// Why an experiment could not run or merge.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// No experiment of that name.
    #[error("no experiment `{0}`; `evompc experiment --list` names them")]
    Unknown(String),
    /// A bad option.
    #[error("{0}")]
    Invalid(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A partial file is not what merge expects.
    #[error("{path}:{line}: {message}")]
    Partial {
        /// The file.
        path: PathBuf,
        /// Its line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A run failed (a derived configuration was refused, or the simulation stopped with
    /// an error): a defect of the experiment's definition, reported with its job.
    #[error("{experiment} job {job} ({cell}): {message}")]
    Run {
        /// The experiment asked for.
        experiment: String,
        /// Job index.
        job: usize,
        /// The cell's labels.
        cell: String,
        /// What happened.
        message: String,
    },
    /// A figure could not be drawn.
    #[error(transparent)]
    Figure(#[from] crate::figure::FigureError),
    /// The thread pool could not be built.
    #[error("thread pool: {0}")]
    Pool(String),
}

impl ExperimentError {
    fn io(path: &Path, source: std::io::Error) -> Self {
        ExperimentError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// The I-th of N disjoint slices of an experiment's runs (1-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// Which slice, 1..=count.
    pub index: usize,
    /// How many slices.
    pub count: usize,
}

impl Shard {
    /// Every run.
    pub const WHOLE: Shard = Shard { index: 1, count: 1 };

    /// Whether job `j` belongs to this slice (round robin, so every slice gets a share of
    /// every cell's cost).
    pub fn owns(&self, j: usize) -> bool {
        j % self.count == self.index - 1
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("`{s}`: a shard is I/N with 1 ≤ I ≤ N, e.g. 2/8");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if index == 0 || count == 0 || index > count || count > 100_000 {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// What the user chose.
#[derive(Debug, Clone)]
pub struct ExperimentOptions {
    /// Output directory (created if missing).
    pub out: PathBuf,
    /// Runs per cell instead of the spec's.
    pub runs: Option<u32>,
    /// Seed of run 0; run i uses seed + i.
    pub seed: u64,
    /// Worker threads (default: every core).
    pub threads: Option<usize>,
    /// The slice of the runs to do.
    pub shard: Shard,
    /// Cap on every run's simulated time (a quick look; the tables are then not the
    /// spec's).
    pub duration: Option<f64>,
    /// Overwrite existing outputs.
    pub force: bool,
    /// Keep the finished runs of an interrupted run of the same experiment and do only
    /// the others.
    pub resume: bool,
    /// The plants the configurations may name.
    pub plants: crate::config::plants::Registry,
    /// `experiment grid`: the configuration and the keys to vary.
    pub grid: Option<GridDef>,
}

impl Default for ExperimentOptions {
    fn default() -> Self {
        ExperimentOptions {
            out: PathBuf::from("results"),
            runs: None,
            seed: 1,
            threads: None,
            shard: Shard::WHOLE,
            duration: None,
            force: false,
            resume: false,
            plants: crate::config::plants::Registry::builtin(),
            grid: None,
        }
    }
}

/// The experiments, in the order `all` runs them, with one line each.
pub fn list() -> Vec<(&'static str, &'static str)> {
    plans::SUITE.iter().map(|d| (d.name, d.about)).collect()
}

/// The parameters a plan is built from; recorded in every partial file so that `merge`
/// rebuilds the same plan.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlanSettings {
    /// Runs per cell (None: the spec's).
    pub runs: Option<u32>,
    /// Seed of run 0.
    pub seed: u64,
    /// Cap on simulated time per run.
    pub duration: Option<f64>,
}

/// One configuration of a table, run `runs` times.
#[derive(Debug, Clone)]
pub struct Cell {
    /// Which table of the plan its row goes to.
    pub table: usize,
    /// Its coordinates in the table, e.g. `[("K", "8"), ("H", "1")]`.
    pub labels: Vec<(String, String)>,
    /// The configuration (TOML).
    pub config: String,
    /// Simulated seconds per run.
    pub duration: f64,
    /// How many runs, seeds seed … seed + runs − 1.
    pub runs: u32,
}

impl Cell {
    /// The value of a label.
    pub fn label(&self, name: &str) -> &str {
        self.labels
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v.as_str())
            .unwrap_or("")
    }
    fn describe(&self) -> String {
        self.labels
            .iter()
            .map(|(n, v)| format!("{n}={v}"))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// A run whose telemetry a figure draws.
#[derive(Debug, Clone)]
pub struct TraceJob {
    /// Name the figures look it up by.
    pub id: &'static str,
    /// The configuration (TOML).
    pub config: String,
    /// Simulated seconds.
    pub duration: f64,
}

/// What one run produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// Job index in the plan.
    pub job: usize,
    /// Its seed.
    pub seed: u64,
    /// ē: mean task error over the samples.
    pub mean_e: f64,
    /// Largest task error.
    pub max_e: f64,
    /// Mean |u_i| (SI units).
    pub mean_abs_u: Vec<f64>,
    /// Largest u_i.
    pub max_u: Vec<f64>,
    /// Smallest u_i.
    pub min_u: Vec<f64>,
    /// Largest |Δu_i| between samples.
    pub max_du: Vec<f64>,
    /// Largest |q̇_i|.
    pub max_rate: Vec<f64>,
    /// Computation intervals planned.
    pub intervals: u64,
    /// Generations (or gradient steps) over the run.
    pub generations: u64,
    /// Rollouts over the run.
    pub rollouts: u64,
    /// CPU time of the run on its thread (s).
    pub cpu_s: f64,
    /// Simulated time (s).
    pub duration: f64,
    /// Why the run ended early, if it did.
    pub stopped: Option<String>,
    /// Telemetry, for a trace job.
    pub trace: Option<Trace>,
}

impl RunRecord {
    /// Rollouts per computation interval T_c.
    pub fn rollouts_per_tc(&self) -> f64 {
        self.rollouts as f64 / self.intervals.max(1) as f64
    }
    /// Generations per computation interval T_c.
    pub fn generations_per_tc(&self) -> f64 {
        self.generations as f64 / self.intervals.max(1) as f64
    }
}

/// A run's telemetry: column names and rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    /// Column names.
    pub columns: Vec<String>,
    /// Rows, one per T_s.
    pub rows: Vec<Vec<f64>>,
}

impl Trace {
    /// A column's values (empty if absent).
    pub fn column(&self, name: &str) -> Vec<f64> {
        match self.columns.iter().position(|c| c == name) {
            Some(i) => self.rows.iter().map(|r| r[i]).collect(),
            None => Vec::new(),
        }
    }
    /// A column against t.
    pub fn series(&self, name: &str) -> Vec<(f64, f64)> {
        self.column("t")
            .into_iter()
            .zip(self.column(name))
            .collect()
    }
}

/// A table's shape: file stem, title, columns, and the function that reduces one cell's
/// runs to a row.
pub struct TableSpec {
    /// `DIR/{stem}.csv`.
    pub stem: String,
    /// Heading in the Markdown file.
    pub title: String,
    /// Columns: the spec's, in order, then extra ones.
    pub columns: Vec<String>,
    /// One row from a cell and its records (in run order).
    pub row: fn(&Cell, &[&RunRecord]) -> Vec<report::Field>,
}

/// An experiment, ready to run.
pub struct Plan {
    /// Its name.
    pub name: &'static str,
    /// The parameters it was built from.
    pub params: PlanSettings,
    /// The cells.
    pub cells: Vec<Cell>,
    /// The trace runs.
    pub traces: Vec<TraceJob>,
    /// The tables.
    pub tables: Vec<TableSpec>,
    /// Draws the figures from the traces and the table records.
    pub figures: fn(&Plan, &Results) -> Vec<(String, crate::figure::Figure)>,
    /// The plants its configurations may name (a lab's own binary registers its own).
    pub plants: crate::config::plants::Registry,
    /// What `experiment grid` was asked for (`None` for the chapter's plans).
    pub grid: Option<GridDef>,
}

/// One unit of work: a cell's run or a trace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Job {
    /// Run `run` of cell `cell`.
    Run {
        /// Cell index.
        cell: usize,
        /// Run index (seed = S + run).
        run: u32,
    },
    /// Trace `trace`.
    Trace {
        /// Trace index.
        trace: usize,
    },
}

impl Plan {
    /// Every job, in their fixed order: the cells' runs, then the traces.
    pub fn jobs(&self) -> Vec<Job> {
        let mut j: Vec<Job> = self
            .cells
            .iter()
            .enumerate()
            .flat_map(|(c, cell)| (0..cell.runs).map(move |run| Job::Run { cell: c, run }))
            .collect();
        j.extend((0..self.traces.len()).map(|trace| Job::Trace { trace }));
        j
    }

    /// A hash of everything that determines the records (FNV-1a), so that partials of
    /// another plan, version or seed are refused by `merge` and `--resume`.
    pub fn fingerprint(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for b in bytes {
                h ^= u64::from(*b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        eat(self.name.as_bytes());
        eat(env!("CARGO_PKG_VERSION").as_bytes());
        for job in self.jobs() {
            let (config, duration, seed) = self.job_input(job);
            eat(config.as_bytes());
            eat(&duration.to_bits().to_le_bytes());
            eat(&seed.to_le_bytes());
        }
        format!("{h:016x}")
    }

    /// A job's configuration, duration and seed.
    pub fn job_input(&self, job: Job) -> (&str, f64, u64) {
        match job {
            Job::Run { cell, run } => {
                let c = &self.cells[cell];
                (&c.config, c.duration, self.params.seed + u64::from(run))
            }
            Job::Trace { trace } => {
                let t = &self.traces[trace];
                (&t.config, t.duration, self.params.seed)
            }
        }
    }

    fn describe(&self, job: Job) -> String {
        match job {
            Job::Run { cell, run } => format!("{} run {run}", self.cells[cell].describe()),
            Job::Trace { trace } => format!("trace {}", self.traces[trace].id),
        }
    }
}

/// The records of a plan's jobs, by job index (None: not run).
pub struct Results {
    /// By job index.
    pub records: Vec<Option<RunRecord>>,
    jobs: Vec<Job>,
}

impl Results {
    fn new(plan: &Plan, records: Vec<RunRecord>) -> Self {
        let jobs = plan.jobs();
        let mut by_job = vec![None; jobs.len()];
        for r in records {
            if r.job < by_job.len() && by_job[r.job].is_none() {
                let j = r.job;
                by_job[j] = Some(r);
            }
        }
        Results {
            records: by_job,
            jobs,
        }
    }

    /// The trace of that id, if it ran.
    pub fn trace(&self, plan: &Plan, id: &str) -> Option<&Trace> {
        let t = plan.traces.iter().position(|t| t.id == id)?;
        let j = self
            .jobs
            .iter()
            .position(|j| *j == Job::Trace { trace: t })?;
        self.records[j].as_ref()?.trace.as_ref()
    }

    /// The records of a cell in run order, if every run of it is done.
    pub fn cell(&self, cell: usize) -> Option<Vec<&RunRecord>> {
        let v: Vec<Option<&RunRecord>> = self
            .jobs
            .iter()
            .zip(&self.records)
            .filter(|(j, _)| matches!(j, Job::Run { cell: c, .. } if *c == cell))
            .map(|(_, r)| r.as_ref())
            .collect();
        v.into_iter().collect()
    }

    /// Jobs not yet run.
    pub fn missing(&self) -> usize {
        self.records.iter().filter(|r| r.is_none()).count()
    }

    /// Trace jobs not yet run.
    pub fn missing_traces(&self) -> usize {
        self.jobs
            .iter()
            .zip(&self.records)
            .filter(|(j, r)| r.is_none() && matches!(j, Job::Trace { .. }))
            .count()
    }
}

/// Builds the plan of experiment `name` (`grid` from its definition, with `plants`).
pub fn plan(
    name: &str,
    params: PlanSettings,
    grid: Option<&GridDef>,
    plants: &crate::config::plants::Registry,
) -> Result<Plan, ExperimentError> {
    if name == plans::grid::NAME {
        let def = grid.ok_or_else(|| {
            ExperimentError::Invalid(
                "experiment grid needs --config FILE and at least one --set KEY=V1,V2,…".into(),
            )
        })?;
        return plans::grid::plan(def, params, plants);
    }
    let def = plans::SUITE
        .iter()
        .find(|d| d.name == name)
        .ok_or_else(|| ExperimentError::Unknown(name.to_string()))?;
    Ok((def.build)(params))
}

/// Runs experiment `name` (or `all`), reporting progress to `progress`.
pub fn run(
    name: &str,
    opts: &ExperimentOptions,
    progress: &mut dyn Progress,
) -> Result<Vec<RunReport>, ExperimentError> {
    let names: Vec<&str> = if name == "all" {
        plans::SUITE.iter().map(|d| d.name).collect()
    } else {
        vec![name]
    };
    let params = PlanSettings {
        runs: opts.runs,
        seed: opts.seed,
        duration: opts.duration,
    };
    if let Some(r) = opts.runs {
        if r == 0 || r > 10_000 {
            return Err(ExperimentError::Invalid(format!(
                "--runs {r}: must be from 1 to 10000"
            )));
        }
    }
    if let Some(d) = opts.duration {
        if !(d > 0.0 && d <= crate::config::MAX_SIM_DURATION) {
            return Err(ExperimentError::Invalid(format!(
                "--duration {d}: must be in (0, {}] s",
                crate::config::MAX_SIM_DURATION
            )));
        }
    }
    // Every name is checked before anything runs.
    let plans = names
        .iter()
        .map(|n| plan(n, params, opts.grid.as_ref(), &opts.plants))
        .collect::<Result<Vec<_>, _>>()?;
    std::fs::create_dir_all(&opts.out).map_err(|e| ExperimentError::io(&opts.out, e))?;
    let stop = runner::StopFlag::install();
    let mut reports = Vec::new();
    for p in &plans {
        let r = runner::execute(p, opts, &stop, progress)?;
        let interrupted = r.interrupted;
        reports.push(r);
        if interrupted {
            break;
        }
    }
    Ok(reports)
}

/// Combines the partial files of `dirs` into the experiment's CSV, MD and figures in
/// `out`; the names of the experiments merged. A grid's configurations may name the
/// plants of `plants`.
pub fn merge(
    dirs: &[PathBuf],
    out: &Path,
    plants: &crate::config::plants::Registry,
) -> Result<Vec<String>, ExperimentError> {
    runner::merge(dirs, out, plants)
}
