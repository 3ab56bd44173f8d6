//! Telemetry: rows (one per T_s sample), the [`Recorder`] that builds them, the CSV writer,
//! and the run [`Summary`] (mean and max task error, torque statistics).
//!
//! A [`Row`] is a fixed-size `Copy` value so that the daemon can pass rows from the servo
//! thread through a preallocated ring without allocating; the [`Schema`] (column names)
//! is built once at start-up.

use std::path::{Path, PathBuf};

use evompc_drivers::{Measurement, MAX_AXES};
use evompc_model::{Layout, Model};

use crate::outer::Outer;
use crate::outputs::RecordFile;
use crate::servo::estimator::EstimatorSpec;
use crate::servo::{LawSpec, ReferenceMode, Servo, ServoSpec, TickOutput, VelocitySource};
use crate::task::TaskSpec;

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
    /// Each column's unit ("" where it has none: a count, a cost).
    units: Vec<String>,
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
        let units = vec![String::new(); columns.len()];
        Ok(Schema { columns, units })
    }
    /// The same columns with their units, in column order.
    pub fn with_units(mut self, units: Vec<String>) -> Self {
        self.units = units;
        self.units.resize(self.columns.len(), String::new());
        self
    }
    /// Column names.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }
    /// Column units, in column order ("" for none).
    pub fn units(&self) -> &[String] {
        &self.units
    }
    /// The units sidecar of telemetry file `csv`: `run.csv` → `run.units.json`.
    pub fn units_path(csv: &Path) -> PathBuf {
        csv.with_extension("units.json")
    }
    /// The sidecar's text: `{"columns": [{"name": "t", "unit": "s"}, …]}`.
    pub fn units_json(&self) -> String {
        let columns: Vec<serde_json::Value> = self
            .columns
            .iter()
            .zip(&self.units)
            .map(|(n, u)| serde_json::json!({ "name": n, "unit": u }))
            .collect();
        serde_json::json!({ "columns": columns }).to_string()
    }
    /// Index of a column by name.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }
}

/// Failure to write telemetry.
pub type TelemetryError = crate::outputs::OutputError;

/// Writes rows to a CSV file with a header, whole rows only: a write that fails (a full
/// disk) leaves the file ending on its last complete row.
pub struct CsvSink {
    out: RecordFile,
    line: String,
    /// `t` of the last row queued, and of the last row on disk.
    queued_t: Option<f64>,
    disk_t: Option<f64>,
}

impl CsvSink {
    /// Writes the header to `out`, a fresh file from [`crate::outputs::preflight`].
    pub fn new(mut out: RecordFile, schema: &Schema) -> Result<Self, TelemetryError> {
        // Column names come from model state names, which may need CSV quoting.
        let mut header = csv::Writer::from_writer(Vec::new());
        let bytes = header
            .write_record(schema.columns())
            .map_err(|e| e.to_string())
            .and_then(|()| header.into_inner().map_err(|e| e.to_string()))
            .map_err(|e| crate::outputs::OutputError {
                role: crate::outputs::Role::Telemetry,
                path: out.path().to_path_buf(),
                message: format!("cannot format the header: {e}"),
            })?;
        out.record(&bytes)?;
        // The units beside the file, for `plot`, the console and a reader's own tools: a
        // CSV header has no place for them that every reader skips.
        let sidecar = Schema::units_path(out.path());
        std::fs::write(&sidecar, schema.units_json()).map_err(|e| crate::outputs::OutputError {
            role: crate::outputs::Role::Telemetry,
            path: sidecar.clone(),
            message: format!("cannot write the units: {e}"),
        })?;
        Ok(CsvSink {
            out,
            line: String::with_capacity(512),
            queued_t: None,
            disk_t: None,
        })
    }

    /// Appends one row. Rust's `{}` for f64 is the shortest text that round-trips, so a
    /// CSV read back gives exactly the values the run produced; numbers need no quoting.
    pub fn write(&mut self, row: &Row) -> Result<(), TelemetryError> {
        use std::fmt::Write;
        self.line.clear();
        for (i, v) in row.as_slice().iter().enumerate() {
            if i > 0 {
                self.line.push(',');
            }
            let _ = write!(self.line, "{v}");
        }
        self.line.push('\n');
        self.out.record(self.line.as_bytes())?;
        self.queued_t = row.as_slice().first().copied();
        if self.out.records_queued() == 0 {
            self.disk_t = self.queued_t;
        }
        Ok(())
    }

    /// Writes buffered rows through to the file.
    pub fn flush(&mut self) -> Result<(), TelemetryError> {
        self.out.flush()?;
        self.disk_t = self.queued_t;
        Ok(())
    }

    /// Rows on disk (the header not counted), and the `t` of the last one: what a
    /// reader of the file finds, whatever was queued or lost to a full disk.
    pub fn on_disk(&self) -> (u64, Option<f64>) {
        (self.out.records_on_disk().saturating_sub(1), self.disk_t)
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
    layout: Layout,
    pd_loops: usize,
    /// Whether the rows carry the EKF's estimate and the filters' rates.
    estimated: bool,
    late_column: bool,
}

impl Recorder {
    /// The recorder for `plant` under the task and the servo's law, with the outer
    /// controller's extra columns. With an extended Kalman filter the rows also carry its
    /// estimate (`est_` and the state's name) and the velocity filters' rates (`filt_`),
    /// so that one run compares both against the plant's true state.
    pub fn new(
        plant: &dyn Model,
        task: &TaskSpec,
        servo: &ServoSpec,
        outer: &dyn Outer,
    ) -> Result<Self, TooManyColumns> {
        let law = &servo.law;
        let inputs = plant.input_dim();
        // The configuration checked the layout; a model that fails it here records as
        // one without measured states.
        let layout = Layout::of(plant).unwrap_or(Layout::second_order(0));
        let mut columns: Vec<String> = vec!["t".into()];
        columns.extend(plant.state_names().iter().map(|s| s.to_string()));
        // Inputs by the plant's own names: `u` for the beam's torque, `force` on a cart.
        columns.extend(plant.input_names().iter().map(|s| s.to_string()));
        columns.extend(plant.output_names().iter().map(|s| s.to_string()));
        if task.reference_outputs(0.0).is_some() {
            columns.extend(["x_ref".to_string(), "y_ref".to_string()]);
        }
        // The PD references the servo actually followed (φ_d of the MBPC, r_s of the
        // shaper), so a run shows command and response side by side.
        let pd_loops = match law {
            LawSpec::Pd(loops) => {
                for p in loops {
                    columns.push(format!(
                        "ref_{}",
                        plant.state_names()[layout.state(p.channel)]
                    ));
                }
                loops.len()
            }
            LawSpec::Direct => 0,
        };
        let estimated = match &servo.estimator {
            EstimatorSpec::Filters => false,
            EstimatorSpec::Ekf(e) => {
                let m = &e.model.0;
                columns.extend(m.state_names().iter().map(|n| format!("est_{n}")));
                // One filtered rate per measured state: its declared rate's name, or the
                // state's own with `_rate` where the model declares none.
                let names = plant.state_names();
                columns.extend((0..layout.channels()).map(|c| match layout.rate(c) {
                    Some(r) => format!("filt_{}", names[r]),
                    None => format!("filt_{}_rate", names[layout.state(c)]),
                }));
                true
            }
        };
        columns.extend(outer.columns());
        Ok(Recorder {
            estimated,
            schema: {
                let units = columns
                    .iter()
                    .map(|c| {
                        setpoint_unit(c, plant, law, outer.reference_mode(), &layout)
                            .unwrap_or_else(|| column_unit(c, plant))
                    })
                    .collect();
                Schema::new(columns)?.with_units(units)
            },
            outputs: plant.output_names().len().min(2 * MAX_AXES),
            layout,
            model: plant.boxed_clone(),
            task: task.clone(),
            inputs,
            pd_loops,
            late_column: false,
        })
    }

    /// Rows get a last column `late`: how long after its nominal time (s) the row's state
    /// was read. It is 0 but after an overrun or a stall, whose skipped samples still get
    /// rows, written late (the wall clock; the virtual clock is never late).
    pub fn with_late_column(mut self) -> Result<Self, TooManyColumns> {
        let mut columns = self.schema.columns.clone();
        columns.push("late".into());
        let mut units = self.schema.units.clone();
        units.push("s".into());
        self.schema = Schema::new(columns)?.with_units(units);
        self.late_column = true;
        Ok(self)
    }

    /// The plant's state layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The column names.
    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    /// The plant state to record when the driver has no simulated plant (a board): the
    /// measured states, their declared rates from the servo, and the estimator's value
    /// for every other state (NaN without an estimator: nothing measures it). Returns the
    /// state dimension.
    pub fn state_from_measurement(
        &self,
        meas: &Measurement,
        servo: &Servo,
        out: &mut [f64; 2 * MAX_AXES],
    ) -> usize {
        let n = self.model.state_dim().min(2 * MAX_AXES);
        for (i, o) in out[..n].iter_mut().enumerate() {
            *o = servo.estimate(i).unwrap_or(f64::NAN);
        }
        let l = &self.layout;
        for c in 0..l.channels().min(meas.channels) {
            out[l.state(c)] = meas.pos[c];
            if let Some(r) = l.rate(c) {
                out[r] = servo.rate(meas, c, VelocitySource::Measured);
            }
        }
        n
    }

    /// One row at time `t` for plant state `x`, read `late` seconds after `t`; also
    /// returns the task error. Never allocates.
    pub fn row(
        &self,
        t: f64,
        late: f64,
        x: &[f64],
        tick: &TickOutput,
        servo: &Servo,
        outer: &dyn Outer,
    ) -> (Row, f64) {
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
        if let (Some(e), true) = (servo.ekf(), self.estimated) {
            e.estimate().iter().for_each(|v| row.push(*v));
            let channels = self.layout.channels().min(MAX_AXES);
            servo.filtered_rates()[..channels]
                .iter()
                .for_each(|v| row.push(*v));
        }
        outer.values(&mut |v| row.push(v));
        if self.late_column {
            row.push(late);
        }
        (row, err)
    }
}

/// Statistics of a run over the samples k = 0..N at T_s, both ends included.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Summary {
    /// Number of samples (N + 1).
    pub samples: usize,
    /// Simulated time (s).
    pub duration: f64,
    /// Mean of the task error (rad for regulation, m for the rectangle).
    pub mean_error: f64,
    /// Largest task error.
    pub max_error: f64,
    /// Mean |u_i| (N·m), per actuator.
    pub mean_abs_u: Vec<f64>,
    /// Largest u_i (N·m).
    pub max_u: Vec<f64>,
    /// Smallest u_i (N·m).
    pub min_u: Vec<f64>,
    /// Largest |u_i(k) − u_i(k−1)| between samples (N·m).
    pub max_du: Vec<f64>,
    /// Largest |rate| of each measured state with a declared rate, in channel order.
    pub max_abs_rate: Vec<f64>,
}

/// The unit of telemetry column `c` of a run on `plant`: the plant's own for its states,
/// inputs and outputs, and for the references, estimates and filtered rates of a state.
/// The unit of an MPC's `setpoint` (or `setpointN`) column: the planned value is the
/// reference of PD loop N in its coordinate's unit, or that reference's acceleration
/// where the servo integrates it (the MBPC's φ̈_d), or, with no inner law, input N.
fn setpoint_unit(
    c: &str,
    plant: &dyn Model,
    law: &LawSpec,
    mode: ReferenceMode,
    layout: &Layout,
) -> Option<String> {
    let n = c.strip_prefix("setpoint")?;
    let i = if n.is_empty() {
        0
    } else {
        n.parse::<usize>().ok()?.checked_sub(1)?
    };
    let unit = match law {
        LawSpec::Pd(loops) => plant.state_units().get(layout.state(loops.get(i)?.channel)),
        LawSpec::Direct => plant.input_units().get(i),
    };
    let unit = unit.copied().unwrap_or("");
    Some(match (law, mode) {
        (LawSpec::Pd(_), ReferenceMode::Acceleration) if !unit.is_empty() => format!("{unit}/s²"),
        _ => unit.to_string(),
    })
}

fn column_unit(c: &str, plant: &dyn Model) -> String {
    let of = |names: &[&'static str], units: &[&'static str], n: &str| -> Option<String> {
        let i = names.iter().position(|m| *m == n)?;
        Some(units.get(i).copied().unwrap_or("").to_string())
    };
    let state = |n: &str| of(plant.state_names(), plant.state_units(), n);
    let direct = state(c)
        .or_else(|| of(plant.input_names(), plant.input_units(), c))
        .or_else(|| of(plant.output_names(), plant.output_units(), c));
    if let Some(u) = direct {
        return u;
    }
    match c {
        "t" | "late" => return "s".into(),
        "x_ref" | "y_ref" => return "m".into(),
        _ => {}
    }
    if let Some(n) = c
        .strip_prefix("filt_")
        .and_then(|n| n.strip_suffix("_rate"))
    {
        if let Some(u) = state(n) {
            return if u.is_empty() { u } else { format!("{u}/s") };
        }
    }
    ["ref_", "est_", "filt_"]
        .iter()
        .find_map(|p| c.strip_prefix(p).and_then(state))
        .unwrap_or_default()
}

/// Accumulates a [`Summary`] sample by sample (buffers sized once).
#[derive(Debug, Clone)]
pub struct SummaryStats {
    n: usize,
    sum_err: f64,
    max_err: f64,
    sum_abs_u: Vec<f64>,
    max_u: Vec<f64>,
    min_u: Vec<f64>,
    max_du: Vec<f64>,
    last_u: Vec<f64>,
    has_last_u: bool,
    max_rate: Vec<f64>,
    rate_states: Vec<usize>,
}

impl SummaryStats {
    /// Empty statistics for `inputs` actuators and the declared rates of `layout`.
    pub fn new(inputs: usize, layout: &Layout) -> Self {
        let rate_states: Vec<usize> = (0..layout.channels())
            .filter_map(|c| layout.rate(c))
            .collect();
        SummaryStats {
            n: 0,
            sum_err: 0.0,
            max_err: 0.0,
            sum_abs_u: vec![0.0; inputs],
            max_u: vec![f64::NEG_INFINITY; inputs],
            min_u: vec![f64::INFINITY; inputs],
            max_du: vec![0.0; inputs],
            last_u: vec![0.0; inputs],
            has_last_u: false,
            max_rate: vec![0.0; rate_states.len()],
            rate_states,
        }
    }

    /// Adds one sample of command `u` and state `x`. Never allocates.
    pub fn add(&mut self, err: f64, u: &[f64], x: &[f64]) {
        self.n += 1;
        self.sum_err += err;
        self.max_err = self.max_err.max(err);
        for (i, &v) in u.iter().enumerate() {
            self.sum_abs_u[i] += v.abs();
            self.max_u[i] = self.max_u[i].max(v);
            self.min_u[i] = self.min_u[i].min(v);
            if self.has_last_u {
                self.max_du[i] = self.max_du[i].max((v - self.last_u[i]).abs());
            }
        }
        self.last_u.copy_from_slice(u);
        self.has_last_u = true;
        for (m, &r) in self.max_rate.iter_mut().zip(&self.rate_states) {
            if let Some(v) = x.get(r).filter(|v| v.is_finite()) {
                *m = m.max(v.abs());
            }
        }
    }

    /// The summary of the samples so far.
    pub fn finish(&self, duration: f64) -> Summary {
        let n = self.n.max(1) as f64;
        Summary {
            samples: self.n,
            duration,
            mean_error: self.sum_err / n,
            max_error: self.max_err,
            mean_abs_u: self.sum_abs_u.iter().map(|s| s / n).collect(),
            max_u: self.max_u.clone(),
            min_u: self.min_u.clone(),
            max_du: self.max_du.clone(),
            max_abs_rate: self.max_rate.clone(),
        }
    }
}
