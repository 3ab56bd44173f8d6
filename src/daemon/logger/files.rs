//! The logger's files: telemetry CSV and deadline-miss log, each failing on its own (the
//! failure kept for the statistics, the run stopped safely) and reopened on SIGHUP.

use super::{Arc, CsvSink, OutputError, RecordFile, Schema, StopState, Throttle, Value};

/// The logger's files, opened by [`crate::outputs::preflight`], and its warning throttle.
///
/// A file that cannot be written (a full disk) is closed on its last complete record, the
/// failure kept for the statistics, and a safe stop requested: the run goes on no longer
/// than it can be recorded, and every other output keeps being written.
pub struct LogFiles {
    pub(super) csv: Option<CsvSink>,
    pub(super) log: Option<RecordFile>,
    pub(super) throttle: Throttle,
    pub(super) failure: Option<String>,
    pub(super) shared: Arc<StopState>,
    /// The telemetry file's rows and last `t` as last seen on disk (none without one).
    pub(super) on_disk: Option<(u64, Option<f64>)>,
}

impl Drop for LogFiles {
    fn drop(&mut self) {
        // A logger that panicked still leaves its queued rows on disk, each whole.
        if std::thread::panicking() {
            self.flush();
        }
    }
}

impl LogFiles {
    /// The outputs of a run; `schema` heads the telemetry.
    pub fn new(
        telemetry: Option<RecordFile>,
        log: Option<RecordFile>,
        schema: &Schema,
        shared: Arc<StopState>,
    ) -> Self {
        let mut out = LogFiles {
            csv: None,
            log,
            throttle: Throttle {
                last: None,
                suppressed: 0,
            },
            failure: None,
            shared,
            on_disk: None,
        };
        if let Some(t) = telemetry {
            match CsvSink::new(t, schema) {
                Ok(c) => out.csv = Some(c),
                Err(e) => out.fail(e),
            }
        }
        out
    }

    pub(super) fn fail(&mut self, e: OutputError) {
        tracing::error!("{e}; stopping the run safely");
        self.failure.get_or_insert_with(|| e.to_string());
        self.shared.request_output_stop();
    }

    pub(super) fn row(&mut self, row: &crate::telemetry::Row) {
        let r = use_output(&mut self.csv, |c| {
            let r = c.write(row);
            self.on_disk = Some(c.on_disk());
            r
        });
        self.check(r);
    }

    /// Appends a record to the deadline-miss log, if there is one.
    pub(super) fn record(&mut self, v: &Value) {
        let line = format!("{v}\n");
        let r = use_output(&mut self.log, |l| l.record(line.as_bytes()));
        self.check(r);
    }

    pub(super) fn flush(&mut self) {
        let r = use_output(&mut self.csv, |c| {
            let r = c.flush();
            self.on_disk = Some(c.on_disk());
            r
        });
        self.check(r);
        let r = use_output(&mut self.log, RecordFile::flush);
        self.check(r);
    }

    /// SIGHUP: the miss log was moved away (logrotate); start a new one at its path.
    pub(super) fn reopen(&mut self) {
        let r = use_output(&mut self.log, RecordFile::reopen);
        self.check(r);
        if let Some(l) = &self.log {
            tracing::info!("reopened {}", l.path().display());
        }
    }

    pub(super) fn check(&mut self, r: Result<(), OutputError>) {
        if let Err(e) = r {
            self.fail(e);
        }
    }
}

/// Runs `op` on the output in `slot`, if it is still open; one that fails is closed.
pub(super) fn use_output<T>(
    slot: &mut Option<T>,
    op: impl FnOnce(&mut T) -> Result<(), OutputError>,
) -> Result<(), OutputError> {
    match slot.as_mut().map(op) {
        Some(Err(e)) => {
            *slot = None;
            Err(e)
        }
        _ => Ok(()),
    }
}
