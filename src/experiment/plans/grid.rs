//! `experiment grid`: any configuration, any plant, the cartesian product of the values
//! of a few keys × seeds, through the same runner, progress, resume, shards and merge as
//! the chapter's plans; one table and one figure of a chosen metric against the first key.
//!
//! Invariant: the grid's definition (the configuration's text, the keys and their values,
//! the metric) is recorded in every partial file, so `merge` and `--resume` rebuild the
//! same plan; each cell's configuration is the file with its keys set, validated with the
//! program's own plants before anything runs.

use serde::{Deserialize, Serialize};

use super::{
    cols, int_label, mean, mean_errors, std, Cell, Config, Field, Figure, Panel, Plan,
    PlanSettings, Results, RunRecord, Series, Stroke, Table, TableSpec, Value,
};
use crate::config::plants::Registry;
use crate::experiment::ExperimentError;

/// The experiment's name on the command line.
pub const NAME: &str = "grid";

/// The metrics a grid's figure can draw, as the table names them; `cpu_s`, a measured
/// time, only in the figure (the table is the same bytes on any machine).
pub const METRICS: &[&str] = &["mean_e", "max_e", "mean_abs_u", "rollouts_per_tc", "cpu_s"];

/// What `experiment grid` was asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridDef {
    /// The configuration file, as given (for messages and the figure's title).
    pub config: String,
    /// Its text when the grid was made.
    pub text: String,
    /// Each `--set KEY=V1,V2,…`, in order: the key and its values as written.
    pub sets: Vec<(String, Vec<String>)>,
    /// The metric the figure draws against the first key.
    pub metric: String,
}

impl GridDef {
    /// Parses `KEY=V1,V2,…` arguments; a key given twice or without values is refused.
    pub fn new(
        config: &str,
        text: String,
        sets: &[String],
        metric: &str,
    ) -> Result<GridDef, ExperimentError> {
        let bad = |m: String| ExperimentError::Invalid(m);
        if !METRICS.contains(&metric) {
            return Err(bad(format!(
                "--metric {metric}: one of {}",
                METRICS.join(", ")
            )));
        }
        if sets.is_empty() {
            return Err(bad(
                "experiment grid needs at least one --set KEY=V1,V2,…".into()
            ));
        }
        let mut out: Vec<(String, Vec<String>)> = Vec::new();
        for s in sets {
            let (key, values) = s
                .split_once('=')
                .ok_or_else(|| bad(format!("--set {s}: KEY=V1,V2,… (e.g. mpc.interval=1,2,4)")))?;
            let key = key.trim().to_string();
            let values: Vec<String> = values
                .split(',')
                .map(|v| v.trim().to_string())
                .filter(|v| !v.is_empty())
                .collect();
            if key.is_empty() || values.is_empty() {
                return Err(bad(format!(
                    "--set {s}: KEY=V1,V2,… with at least one value"
                )));
            }
            if out.iter().any(|(k, _)| *k == key) {
                return Err(bad(format!("--set {key} is given twice")));
            }
            out.push((key, values));
        }
        Ok(GridDef {
            config: config.to_string(),
            text,
            sets: out,
            metric: metric.to_string(),
        })
    }

    /// Every combination of the keys' values, the first key varying slowest.
    fn combinations(&self) -> Vec<Vec<(String, String)>> {
        let mut all = vec![Vec::new()];
        for (key, values) in &self.sets {
            all = all
                .into_iter()
                .flat_map(|prefix: Vec<(String, String)>| {
                    values.iter().map(move |v| {
                        let mut c = prefix.clone();
                        c.push((key.clone(), v.clone()));
                        c
                    })
                })
                .collect();
        }
        all
    }
}

/// A value as written on the command line: a TOML number, boolean, array or quoted
/// string, else the text itself as a string (`optimizer=ea,grad`).
fn literal(v: &str) -> Value {
    toml::from_str::<Table>(&format!("v = {v}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| Value::String(v.to_string()))
}

/// `key` (`a.b`, `mpc.input[0].horizon`) set to `value` in `t`; the tables on the way
/// are made where missing, an array element must exist.
fn set(t: &mut Table, key: &str, value: Value) -> Result<(), String> {
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = t;
    for (depth, part) in parts.iter().enumerate() {
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => {
                let i = rest
                    .strip_suffix(']')
                    .and_then(|i| i.parse::<usize>().ok())
                    .ok_or_else(|| format!("`{part}`: an index is NAME[N]"))?;
                (n, Some(i))
            }
            None => (*part, None),
        };
        let last = depth + 1 == parts.len();
        if last && index.is_none() {
            cur.insert(name.to_string(), value);
            return Ok(());
        }
        let slot = cur
            .entry(name.to_string())
            .or_insert_with(|| Value::Table(Table::new()));
        let slot = match index {
            Some(i) => {
                let items = slot
                    .as_array_mut()
                    .ok_or_else(|| format!("`{name}` is not an array of tables"))?;
                let len = items.len();
                items
                    .get_mut(i)
                    .ok_or_else(|| format!("`{name}` has {len} entries, no [{i}]"))?
            }
            None => slot,
        };
        if last {
            *slot = value;
            return Ok(());
        }
        cur = slot
            .as_table_mut()
            .ok_or_else(|| format!("`{part}` is not a table"))?;
    }
    Ok(())
}

/// The grid's plan: one cell per combination, `--runs` seeds each (default 5), each
/// run as long as `--duration` or the file's `[run] duration`.
pub(in crate::experiment) fn plan(
    def: &GridDef,
    p: PlanSettings,
    plants: &Registry,
) -> Result<Plan, ExperimentError> {
    let bad = |m: String| ExperimentError::Invalid(m);
    let base = Config::parse_with(&def.text, std::path::Path::new(&def.config), plants)
        .map_err(|e| bad(e.to_string()))?;
    let duration = p.duration.or(base.duration).ok_or_else(|| {
        bad(format!(
            "{}: no [run] duration; give --duration SECONDS",
            def.config
        ))
    })?;
    let table: Table =
        toml::from_str(&def.text).map_err(|e| bad(format!("{}: {e}", def.config)))?;
    let runs = p.runs.unwrap_or(5);
    let mut cells = Vec::new();
    for combo in def.combinations() {
        let mut t = table.clone();
        for (key, value) in &combo {
            set(&mut t, key, literal(value)).map_err(|e| bad(format!("--set {key}: {e}")))?;
        }
        let text = toml::to_string(&t).map_err(|e| bad(e.to_string()))?;
        let labels = combo
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(" ");
        // Every cell is checked before anything runs: a value the file would refuse is
        // refused with the file's words and the --set that made it.
        Config::parse_with(&text, std::path::Path::new(&def.config), plants).map_err(|e| {
            bad(format!(
                "{labels}: {}",
                crate::config::ConfigError::clean_message(&e.to_string())
            ))
        })?;
        cells.push(Cell {
            table: 0,
            labels: combo,
            config: text,
            duration,
            runs,
        });
    }
    let mut columns: Vec<String> = def.sets.iter().map(|(k, _)| k.clone()).collect();
    columns.extend(cols(&[
        "runs",
        "mean_e",
        "std_e",
        "max_e",
        "mean_abs_u",
        "rollouts_per_tc",
    ]));
    Ok(Plan {
        plants: plants.clone(),
        grid: Some(def.clone()),
        name: NAME,
        params: p,
        cells,
        traces: Vec::new(),
        tables: vec![TableSpec {
            stem: NAME.into(),
            title: format!(
                "{} over {}: the task error ē and the effort by cell, {runs} seeds each",
                def.config,
                def.sets
                    .iter()
                    .map(|(k, v)| format!("{k} ∈ {{{}}}", v.join(", ")))
                    .collect::<Vec<_>>()
                    .join(" × ")
            ),
            columns,
            row: grid_row,
        }],
        figures: grid_figures,
    })
}

/// The value of `metric` for each run.
fn metric_of(metric: &str, r: &RunRecord) -> f64 {
    match metric {
        "max_e" => r.max_e,
        "mean_abs_u" => r.mean_abs_u.first().copied().unwrap_or(0.0),
        "rollouts_per_tc" => r.rollouts_per_tc(),
        "cpu_s" => r.cpu_s,
        _ => r.mean_e,
    }
}

fn grid_row(c: &Cell, runs: &[&RunRecord]) -> Vec<Field> {
    let mut row: Vec<Field> = c
        .labels
        .iter()
        .map(|(_, v)| match v.parse::<f64>() {
            Ok(x) if v.contains(['.', 'e', 'E']) => Field::Num(x),
            _ => int_label(v),
        })
        .collect();
    let e = mean_errors(runs);
    let over = |m: &str| -> Vec<f64> { runs.iter().map(|r| metric_of(m, r)).collect() };
    row.extend([
        Field::Int(runs.len() as i64),
        Field::Num(mean(&e)),
        Field::Num(std(&e)),
        Field::Num(over("max_e").into_iter().fold(0.0, f64::max)),
        Field::Num(mean(&over("mean_abs_u"))),
        Field::Num(mean(&over("rollouts_per_tc"))),
    ]);
    row
}

/// The metric (mean over the seeds, ± one standard deviation) against the first key,
/// one series per combination of the other keys.
fn grid_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    let Some(def) = &plan.grid else {
        return Vec::new();
    };
    let first = &def.sets[0];
    let numeric = first.1.iter().all(|v| v.parse::<f64>().is_ok());
    let x_of = |v: &str, i: usize| {
        if numeric {
            v.parse().unwrap_or(0.0)
        } else {
            i as f64
        }
    };
    // One line per combination of the other keys: its name, the means, mean ∓ s.d.
    type Line = (String, Vec<(f64, f64)>, Vec<(f64, f64)>, Vec<(f64, f64)>);
    let mut series: Vec<Line> = Vec::new();
    for (c, cell) in plan.cells.iter().enumerate() {
        let Some(runs) = res.cell(c) else { continue };
        let values: Vec<f64> = runs.iter().map(|r| metric_of(&def.metric, r)).collect();
        let (m, s) = (mean(&values), std(&values));
        let rest = cell.labels[1..]
            .iter()
            .map(|(k, v)| format!("{k} = {v}"))
            .collect::<Vec<_>>()
            .join(", ");
        let i = first
            .1
            .iter()
            .position(|v| *v == cell.labels[0].1)
            .unwrap_or(0);
        let x = x_of(&cell.labels[0].1, i);
        let at = match series.iter().position(|(n, ..)| *n == rest) {
            Some(at) => at,
            None => {
                series.push((rest, Vec::new(), Vec::new(), Vec::new()));
                series.len() - 1
            }
        };
        series[at].1.push((x, m));
        series[at].2.push((x, m - s));
        series[at].3.push((x, m + s));
    }
    let x_label = if numeric {
        first.0.clone()
    } else {
        format!("{} ({})", first.0, first.1.join(", "))
    };
    let mut panel = Panel::new(
        format!(
            "{} against {} (mean of the seeds, ± one s.d. dashed)",
            def.metric, first.0
        ),
        &x_label,
        &def.metric,
    );
    for (i, (name, m, lo, hi)) in series.into_iter().enumerate() {
        let label = if name.is_empty() {
            def.metric.clone()
        } else {
            name
        };
        panel = panel
            .with(Series::line(label, m).coloured(i).stroked(Stroke::Marked))
            .with(Series::line("", lo).coloured(i).stroked(Stroke::Dashed))
            .with(Series::line("", hi).coloured(i).stroked(Stroke::Dashed));
    }
    vec![(
        format!("{NAME}-{}.png", def.metric),
        Figure {
            title: format!("{}: {}", def.config, def.metric),
            panels: vec![panel],
            columns: 1,
        },
    )]
}
