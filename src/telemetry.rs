//! Telemetry rows (one per T_s sample) and the CSV writer.
//!
//! A [`Row`] is a fixed-size `Copy` value so that the daemon can pass rows from the servo
//! thread through a preallocated ring without allocating; the [`Schema`] (column names)
//! is built once at start-up.

use std::fs::File;

use evompc_drivers::{Measurement, MAX_AXES};
use evompc_model::Model;

use crate::config::{Config, LawSpec, TaskSpec};
use crate::outer::Outer;
use crate::servo::{Servo, TickOutput};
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

/// Builds the schema of a run and one [`Row`] per T_s sample, the same way for the
/// simulator and the daemon: `t`, the plant states, the torques, derived outputs, the
/// task's reference outputs, the PD references followed, then the outer controller's
/// columns.
pub struct Recorder {
    schema: Schema,
    model: Box<dyn Model>,
    task: TaskSpec,
    inputs: usize,
    outputs: usize,
    dof: usize,
    pd_loops: usize,
}

impl Recorder {
    /// The recorder for `plant` under `cfg`, with the outer controller's extra columns.
    pub fn new(plant: &dyn Model, cfg: &Config, outer: &dyn Outer) -> Result<Self, TooManyColumns> {
        let inputs = plant.input_dim();
        let mut columns: Vec<String> = vec!["t".into()];
        columns.extend(plant.state_names().iter().map(|s| s.to_string()));
        if inputs == 1 {
            columns.push("u".into());
        } else {
            columns.extend(plant.input_names().iter().map(|s| s.to_string()));
        }
        columns.extend(plant.output_names().iter().map(|s| s.to_string()));
        if cfg.task.reference_outputs(0.0).is_some() {
            columns.extend(["x_ref".to_string(), "y_ref".to_string()]);
        }
        // The PD references the servo actually followed (φ_d of the MBPC, r_s of the
        // shaper), so a run shows command and response side by side.
        let pd_loops = match &cfg.servo.law {
            LawSpec::Pd(loops) => {
                for p in loops {
                    columns.push(format!("ref_{}", plant.state_names()[p.channel]));
                }
                loops.len()
            }
            LawSpec::Direct => 0,
        };
        columns.extend(outer.columns());
        Ok(Recorder {
            schema: Schema::new(columns)?,
            outputs: plant.output_names().len().min(2 * MAX_AXES),
            dof: plant.dof(),
            model: plant.boxed_clone(),
            task: cfg.task.clone(),
            inputs,
            pd_loops,
        })
    }

    /// The column names.
    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    /// The plant state to record when the driver has no simulated plant: the measured
    /// positions and the servo's rates.
    pub fn state_from_measurement(
        &self,
        meas: &Measurement,
        servo: &Servo,
        out: &mut [f64; 2 * MAX_AXES],
    ) {
        for c in 0..self.dof.min(MAX_AXES) {
            out[c] = meas.pos[c];
            out[self.dof + c] = servo.rate(meas, c, crate::config::VelocitySource::Measured);
        }
    }

    /// One row at time `t` for plant state `x`; also returns the task error. Never
    /// allocates.
    pub fn row(&self, t: f64, x: &[f64], tick: &TickOutput, outer: &dyn Outer) -> (Row, f64) {
        let mut y = [0.0; 2 * MAX_AXES];
        self.model.outputs(x, &mut y[..self.outputs]);
        let err = self.task.error(t, x, &y[..self.outputs]);
        let mut row = Row::default();
        row.push(t);
        x.iter().for_each(|v| row.push(*v));
        tick.command.torque[..self.inputs]
            .iter()
            .for_each(|v| row.push(*v));
        y[..self.outputs].iter().for_each(|v| row.push(*v));
        if let Some((xr, yr)) = self.task.reference_outputs(t) {
            row.push(xr);
            row.push(yr);
        }
        tick.reference[..self.pd_loops]
            .iter()
            .for_each(|v| row.push(*v));
        outer.values(&mut row);
        (row, err)
    }
}
