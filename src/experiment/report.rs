//! The experiment's files: `NAME.csv` (and any further tables), `NAME.md`, the figures,
//! each written to a temporary name and renamed, so an interrupted write never leaves a
//! half file under the real name.
//!
//! Invariant: a CSV holds only complete rows (a cell appears once all of its runs are
//! in), numbers in Rust's shortest round-trip form; the same records give the same bytes.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{ExperimentError, Plan, Results, RunRecord};

/// One value of a table row.
#[derive(Debug, Clone, PartialEq)]
pub enum Field {
    /// Text (a case, a method).
    Text(String),
    /// An integer.
    Int(i64),
    /// A number.
    Num(f64),
}

impl Field {
    fn csv(&self) -> String {
        match self {
            Field::Text(s) => s.clone(),
            Field::Int(i) => i.to_string(),
            Field::Num(v) => format!("{v}"),
        }
    }
    fn md(&self) -> String {
        match self {
            Field::Text(s) => s.clone(),
            Field::Int(i) => i.to_string(),
            Field::Num(v) => significant(*v, 4),
        }
    }
}

/// `v` with `digits` significant digits (the tables' readable form).
pub fn significant(v: f64, digits: usize) -> String {
    crate::readable::sig(v, digits)
}

/// Mean of a slice (0 for none).
pub fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Sample standard deviation (n − 1; 0 for fewer than two values).
pub fn std(v: &[f64]) -> f64 {
    // Identical values (the deterministic gradient baseline) give exactly 0, not the
    // rounding noise of their mean.
    if v.len() < 2 || v.iter().all(|x| *x == v[0]) {
        return 0.0;
    }
    let m = mean(v);
    (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

/// The mean over runs of one value per run.
pub fn over(runs: &[&RunRecord], f: impl Fn(&RunRecord) -> f64) -> f64 {
    mean(&runs.iter().map(|r| f(r)).collect::<Vec<_>>())
}

/// Writes `bytes` to `path` through a temporary file in the same directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ExperimentError> {
    let tmp = temp_name(path);
    std::fs::write(&tmp, bytes).map_err(|e| ExperimentError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| ExperimentError::io(path, e))
}

/// `x.tmp.png` for `x.png`: the extension stays last, since the PNG encoder picks the
/// format by it.
fn temp_name(path: &Path) -> PathBuf {
    let stem = path.file_stem().unwrap_or_default().to_string_lossy();
    match path.extension() {
        Some(ext) => path.with_file_name(format!("{stem}.tmp.{}", ext.to_string_lossy())),
        None => path.with_file_name(format!("{stem}.tmp")),
    }
}

/// The rows of table `t`: one per cell whose runs are all done.
fn rows(plan: &Plan, results: &Results, t: usize) -> Vec<Vec<Field>> {
    plan.cells
        .iter()
        .enumerate()
        .filter(|(_, c)| c.table == t)
        .filter_map(|(i, c)| results.cell(i).map(|runs| (plan.tables[t].row)(c, &runs)))
        .collect()
}

/// What [`write`] produced.
#[derive(Debug, Clone, Default)]
pub struct Written {
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Table rows written, over all tables.
    pub rows: usize,
    /// Rows the tables would have when complete.
    pub expected_rows: usize,
    /// Some figure was left out because its trace did not run (an interrupted run).
    pub figures_incomplete: bool,
}

/// Writes every table as CSV, all of them in one Markdown file, and the figures.
pub fn write(plan: &Plan, results: &Results, dir: &Path) -> Result<Written, ExperimentError> {
    let mut w = Written::default();
    let mut md = preamble(plan);
    for t in 0..plan.tables.len() {
        write_table(plan, results, t, dir, &mut w, &mut md)?;
    }
    let figures = (plan.figures)(plan, results);
    if !figures.is_empty() {
        md.push_str("\n## Figures\n\n");
    }
    for (file, fig) in &figures {
        let path = dir.join(file);
        let tmp = temp_name(&path);
        fig.save(&tmp)?;
        std::fs::rename(&tmp, &path).map_err(|e| ExperimentError::io(&path, e))?;
        let _ = writeln!(md, "![{}]({file})\n", fig.title);
        w.files.push(path);
    }
    w.figures_incomplete = results.missing_traces() > 0;
    let path = dir.join(format!("{}.md", plan.name));
    write_atomic(&path, md.as_bytes())?;
    w.files.push(path);
    Ok(w)
}

/// Table `t` as CSV in `dir`, and its section of the Markdown.
fn write_table(
    plan: &Plan,
    results: &Results,
    t: usize,
    dir: &Path,
    w: &mut Written,
    md: &mut String,
) -> Result<(), ExperimentError> {
    let spec = &plan.tables[t];
    let rows = rows(plan, results, t);
    w.rows += rows.len();
    w.expected_rows += plan.cells.iter().filter(|c| c.table == t).count();
    let mut csv = spec.columns.join(",");
    csv.push('\n');
    for r in &rows {
        csv.push_str(&r.iter().map(Field::csv).collect::<Vec<_>>().join(","));
        csv.push('\n');
    }
    let path = dir.join(format!("{}.csv", spec.stem));
    write_atomic(&path, csv.as_bytes())?;
    w.files.push(path);

    let _ = write!(md, "\n## {}\n\n", spec.title);
    let _ = writeln!(md, "| {} |", spec.columns.join(" | "));
    let _ = writeln!(
        md,
        "|{}",
        spec.columns.iter().map(|_| "---|").collect::<String>()
    );
    for r in &rows {
        let _ = writeln!(
            md,
            "| {} |",
            r.iter().map(Field::md).collect::<Vec<_>>().join(" | ")
        );
    }
    let stopped: usize = plan
        .cells
        .iter()
        .enumerate()
        .filter(|(_, c)| c.table == t)
        .filter_map(|(i, _)| results.cell(i))
        .flatten()
        .filter(|r| r.stopped.is_some())
        .count();
    if stopped > 0 {
        let _ = writeln!(
            md,
            "\n{stopped} run(s) of this table stopped early (see the runs file)."
        );
    }
    Ok(())
}

/// The Markdown's title and what generated it.
fn preamble(plan: &Plan) -> String {
    match &plan.grid {
        Some(g) => format!(
            "# {}\n\nGenerated by `experiment grid --config {}` (seed {}, {} runs per cell, \
         {} s each). ē is the task's error in the unit of its channel, |u| the first \
         input's in its own; each row is the mean over the seeds (std_e their spread, \
         max_e the worst).\n",
            plan.name,
            g.config,
            plan.params.seed,
            plan.cells.first().map_or(0, |c| c.runs),
            plan.cells.first().map_or(0.0, |c| c.duration),
        ),
        None => format!(
            "# {}\n\nGenerated by `evompc experiment {}` (seed {}, {} per cell{}). \
         `shared/spec/experiments.md` defines the columns; units are those of the spec \
         (ē in rad for the beam, m for the arm; u in N·cm for the beam).\n",
            plan.name,
            plan.name,
            plan.params.seed,
            match plan.params.runs {
                Some(r) => format!("{r} runs"),
                None => "the spec's runs".into(),
            },
            match plan.params.duration {
                Some(d) => format!(", runs cut to {d} s: not the spec's tables"),
                None => String::new(),
            }
        ),
    }
}
