//! `evompc plot`: any run's telemetry CSV (daemon or simulator) as a PNG, one panel per
//! requested column (or group of columns joined by `+`) against time.
//!
//! Invariant: the CSV is read as written by [`crate::telemetry`] (a header, then numbers);
//! a missing column or a malformed row is an error naming the file and the line.

use std::path::{Path, PathBuf};

use crate::figure::{Figure, FigureError, Panel, Series};

/// Why a plot could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The CSV could not be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: csv::Error,
    },
    /// A value is not a number.
    #[error("{path}:{line}: column `{column}`: `{value}` is not a number")]
    Value {
        /// The file.
        path: PathBuf,
        /// Line (1-based, the header is line 1).
        line: u64,
        /// The column asked for.
        column: String,
        /// The text found.
        value: String,
    },
    /// A requested column is not in the file.
    #[error("{path}: no column `{column}`; the file has: {available}")]
    Column {
        /// The file.
        path: PathBuf,
        /// The column asked for.
        column: String,
        /// The columns it has.
        available: String,
    },
    /// The figure could not be drawn.
    #[error(transparent)]
    Figure(#[from] FigureError),
}

/// A telemetry table: column names and rows of numbers.
#[derive(Debug, Clone, Default)]
pub struct Table {
    /// Column names.
    pub columns: Vec<String>,
    /// The values, one row per sample.
    pub rows: Vec<Vec<f64>>,
    /// Each column's unit from the run's `*.units.json` sidecar (empty without one).
    pub units: Vec<String>,
}

impl Table {
    /// Reads a CSV of numbers with a header.
    pub fn read(path: &Path) -> Result<Table, PlotError> {
        let rerr = |source| PlotError::Read {
            path: path.to_path_buf(),
            source,
        };
        let mut r = csv::Reader::from_path(path).map_err(rerr)?;
        let columns: Vec<String> = r
            .headers()
            .map_err(rerr)?
            .iter()
            .map(String::from)
            .collect();
        let mut rows = Vec::new();
        for rec in r.records() {
            let rec = rec.map_err(rerr)?;
            let line = rec.position().map(|p| p.line()).unwrap_or(0);
            let mut row = Vec::with_capacity(rec.len());
            for (i, v) in rec.iter().enumerate() {
                row.push(v.trim().parse::<f64>().map_err(|_| PlotError::Value {
                    path: path.to_path_buf(),
                    line,
                    column: columns.get(i).cloned().unwrap_or_default(),
                    value: v.chars().take(40).collect(),
                })?);
            }
            rows.push(row);
        }
        let units = read_units(path, &columns);
        Ok(Table {
            columns,
            rows,
            units,
        })
    }

    /// The unit of `column`: the sidecar's, else the built-in plants' by name.
    pub fn unit(&self, column: &str) -> String {
        self.columns
            .iter()
            .position(|c| c == column)
            .and_then(|i| self.units.get(i))
            .filter(|u| !u.is_empty())
            .cloned()
            .unwrap_or_else(|| unit_of(column).to_string())
    }

    /// The values of a column, if it exists.
    pub fn column(&self, name: &str) -> Option<Vec<f64>> {
        let i = self.columns.iter().position(|c| c == name)?;
        Some(self.rows.iter().map(|r| r[i]).collect())
    }
}

/// The units the sidecar of telemetry `csv` gives its columns, in `columns` order; ""
/// for a column it does not name, and for all without a readable sidecar (a log from
/// before there were sidecars, or another program's CSV).
fn read_units(csv: &Path, columns: &[String]) -> Vec<String> {
    let sidecar = crate::telemetry::Schema::units_path(csv);
    let named: Vec<(String, String)> = std::fs::read_to_string(sidecar)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| {
            let cols = v.get("columns")?.as_array()?.clone();
            Some(
                cols.iter()
                    .filter_map(|c| {
                        Some((
                            c.get("name")?.as_str()?.to_string(),
                            c.get("unit")?.as_str()?.to_string(),
                        ))
                    })
                    .collect(),
            )
        })
        .unwrap_or_default();
    columns
        .iter()
        .map(|c| {
            named
                .iter()
                .find(|(n, _)| n == c)
                .map(|(_, u)| u.clone())
                .unwrap_or_default()
        })
        .collect()
}

/// The unit of a built-in plant's telemetry column, from its name (SI, as the telemetry
/// writes it): for logs without a units sidecar.
pub fn unit_of(column: &str) -> &'static str {
    match column {
        "t" => "s",
        "theta" | "phi" | "ref_theta" | "ref_phi" => "rad",
        "theta_dot" | "phi_dot" => "rad/s",
        "u" | "u1" | "u2" => "N·m",
        "phi_dd" => "rad/s²",
        "x" | "y" | "x_ref" | "y_ref" => "m",
        _ => "",
    }
}

fn axis_label(table: &Table, names: &[&str]) -> String {
    let unit = table.unit(names[0]);
    let same = names.iter().all(|n| table.unit(n) == unit);
    match (unit.is_empty() || !same, names.len()) {
        (true, _) => names.join(", "),
        (false, _) => format!("{} ({unit})", names.join(", ")),
    }
}

/// Plots `columns` of the telemetry at `input` into `out`; without columns, every
/// column but `t`. A column spec `a+b` draws a and b in one panel.
pub fn plot(input: &Path, out: &Path, columns: &[String]) -> Result<(), PlotError> {
    let table = Table::read(input)?;
    let specs: Vec<String> = if columns.is_empty() {
        table
            .columns
            .iter()
            .filter(|c| *c != "t")
            .cloned()
            .collect()
    } else {
        columns.to_vec()
    };
    let t = table
        .column("t")
        .unwrap_or_else(|| (0..table.rows.len()).map(|i| i as f64).collect());
    let x_label = if table.column("t").is_some() {
        "t (s)"
    } else {
        "row"
    };
    let mut panels = Vec::new();
    for spec in &specs {
        let names: Vec<&str> = spec.split('+').map(str::trim).collect();
        let mut panel = Panel::new(
            spec.replace('+', ", "),
            x_label,
            &axis_label(&table, &names),
        );
        for n in &names {
            let v = table.column(n).ok_or_else(|| PlotError::Column {
                path: input.to_path_buf(),
                column: (*n).to_string(),
                available: table.columns.join(", "),
            })?;
            let label = if names.len() > 1 { *n } else { "" };
            panel = panel.with(Series::line(label, t.iter().copied().zip(v).collect()));
        }
        panels.push(panel);
    }
    // What the figure shows, not only where it came from: the run's span and length.
    let name = input
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    let span = match (t.first(), t.last()) {
        (Some(a), Some(b)) => format!(
            ", t = {} to {} s",
            crate::readable::exact(*a),
            crate::readable::exact(*b)
        ),
        _ => String::new(),
    };
    let title = format!("Telemetry of {name}: {} samples{span}", table.rows.len());
    let cols = if panels.len() > 4 { 2 } else { 1 };
    Figure {
        title,
        panels,
        columns: cols,
    }
    .save(out)?;
    Ok(())
}
