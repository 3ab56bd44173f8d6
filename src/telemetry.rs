//! Telemetry rows (one per T_s sample) and the CSV writer.
//!
//! A [`Row`] is a fixed-size `Copy` value so that the daemon can pass rows from the servo
//! thread through a preallocated ring without allocating; the [`Schema`] (column names)
//! is built once at start-up.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Most columns a row can carry.
pub const MAX_COLUMNS: usize = 32;

/// One telemetry sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Number of valid values.
    pub n: usize,
    /// Values in schema order.
    pub values: [f64; MAX_COLUMNS],
}

impl Default for Row {
    fn default() -> Self {
        Row {
            n: 0,
            values: [0.0; MAX_COLUMNS],
        }
    }
}

impl Row {
    /// Appends a value; silently ignores values past [`MAX_COLUMNS`] (the schema builder
    /// rejects such schemas up front).
    #[inline]
    pub fn push(&mut self, v: f64) {
        if self.n < MAX_COLUMNS {
            self.values[self.n] = v;
            self.n += 1;
        }
    }
    /// The valid values.
    pub fn as_slice(&self) -> &[f64] {
        &self.values[..self.n]
    }
}

/// Column names of a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schema {
    columns: Vec<String>,
}

/// The schema has more columns than a [`Row`] holds.
#[derive(Debug, thiserror::Error)]
#[error("telemetry needs {0} columns, at most {MAX_COLUMNS} are supported")]
pub struct TooManyColumns(pub usize);

impl Schema {
    /// A schema of the given columns.
    pub fn new(columns: Vec<String>) -> Result<Self, TooManyColumns> {
        if columns.len() > MAX_COLUMNS {
            return Err(TooManyColumns(columns.len()));
        }
        Ok(Schema { columns })
    }
    /// Column names.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }
    /// Index of a column by name.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }
}

/// Failure to write telemetry.
#[derive(Debug, thiserror::Error)]
#[error("telemetry {path}: {source}")]
pub struct TelemetryError {
    /// The file.
    pub path: PathBuf,
    /// Why.
    #[source]
    pub source: csv::Error,
}

/// Writes rows to a CSV file with a header.
pub struct CsvSink {
    path: PathBuf,
    writer: csv::Writer<BufWriter<File>>,
}

impl CsvSink {
    /// Creates (truncates) `path` and writes the header.
    pub fn create(path: &Path, schema: &Schema) -> Result<Self, TelemetryError> {
        let err = |source| TelemetryError {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(|e| err(e.into()))?;
        let mut writer = csv::Writer::from_writer(BufWriter::new(file));
        writer.write_record(schema.columns()).map_err(err)?;
        Ok(CsvSink {
            path: path.to_path_buf(),
            writer,
        })
    }

    /// Appends one row. Rust's `{}` for f64 is the shortest text that round-trips, so a
    /// CSV read back gives exactly the values the run produced.
    pub fn write(&mut self, row: &Row) -> Result<(), TelemetryError> {
        self.writer
            .write_record(row.as_slice().iter().map(|v| v.to_string()))
            .map_err(|source| TelemetryError {
                path: self.path.clone(),
                source,
            })
    }

    /// Flushes buffered rows through to the file (csv's flush also flushes the
    /// underlying writer).
    pub fn flush(&mut self) -> Result<(), TelemetryError> {
        self.writer.flush().map_err(|e| TelemetryError {
            path: self.path.clone(),
            source: e.into(),
        })
    }
}
