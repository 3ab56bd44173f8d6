//! What `identify` refuses before it fits: a repeated `--fit` key, a model state the log
//! lacks (unless it is fitted per window with `--free`), a non-finite value in a column
//! the fit reads (named by line and column), and a problem too large for memory (its
//! size stated in words, before anything of that size is allocated).

use std::path::Path;

use super::IdentifyError;

/// Most bytes the fit's matrices may take: the dense Jacobian (residuals × unknowns) and
/// the copies Levenberg–Marquardt makes of it.
pub const MEMORY_LIMIT: f64 = 2.0 * 1024.0 * 1024.0 * 1024.0;

/// Copies of the Jacobian the solver holds at once (itself, its QR, the trial step's).
const JACOBIAN_COPIES: f64 = 3.0;

/// Largest telemetry file read (bytes): its table is held in memory.
pub const MAX_LOG_BYTES: u64 = 1 << 30;

/// `--fit` names each parameter once.
pub(super) fn once_each(fit: &[String]) -> Result<(), IdentifyError> {
    for (i, k) in fit.iter().enumerate() {
        if fit[..i].contains(k) {
            return Err(IdentifyError::Invalid(format!(
                "--fit {k}: named twice; name each parameter once"
            )));
        }
    }
    Ok(())
}

/// The telemetry is a file of a size whose table fits in memory.
pub(super) fn log_size(path: &Path) -> Result<(), IdentifyError> {
    let Ok(meta) = std::fs::metadata(path) else {
        return Ok(()); // the reader says why it cannot be read
    };
    if meta.len() > MAX_LOG_BYTES {
        return Err(IdentifyError::Telemetry {
            path: path.display().to_string(),
            message: format!(
                "{} is larger than the {} that identify reads; cut the run to the part to fit from",
                bytes(meta.len() as f64),
                bytes(MAX_LOG_BYTES as f64)
            ),
        });
    }
    Ok(())
}

/// Each model state without a column is one `--free` names; otherwise the refusal
/// names the columns the log has.
pub(super) fn states_present(
    path: &Path,
    names: &[&str],
    columns: &[Option<Vec<f64>>],
    free: &[String],
    found: &[String],
    mapped: impl Fn(&str) -> String,
) -> Result<(), IdentifyError> {
    for (s, c) in names.iter().zip(columns) {
        if c.is_none() && !free.iter().any(|f| f == s) {
            return Err(IdentifyError::Telemetry {
                path: path.display().to_string(),
                message: format!(
                    "no column {} for the state {s}; the log has {}. Map it with --column {s}=COLUMN, \
                     or fit its value at each window's start with --free {s}",
                    mapped(s),
                    found.join(", ")
                ),
            });
        }
    }
    Ok(())
}

/// Every value of the named columns is finite; the first that is not is named by its line
/// in the file (the header is line 1) and its column.
pub(super) fn finite(path: &Path, columns: &[(&str, &[f64])]) -> Result<(), IdentifyError> {
    for (name, values) in columns {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(IdentifyError::Telemetry {
                path: path.display().to_string(),
                message: format!(
                    "line {}, column {name}: {} is not a number the fit can use; \
                     cut the run before it, or leave the column out of the fit",
                    i + 2,
                    values[i]
                ),
            });
        }
    }
    Ok(())
}

/// The dense problem fits in [`MEMORY_LIMIT`].
pub(super) fn problem_size(residuals: usize, unknowns: usize) -> Result<(), IdentifyError> {
    let need = residuals as f64 * unknowns as f64 * 8.0 * JACOBIAN_COPIES;
    if need > MEMORY_LIMIT {
        return Err(IdentifyError::Invalid(format!(
            "the fit has {residuals} residuals and {unknowns} unknowns: its dense Jacobian would take \
             {} of memory, more than the {} identify allows; fit a shorter part of the run, \
             longer windows (--window), or fewer --free states",
            bytes(need),
            bytes(MEMORY_LIMIT)
        )));
    }
    Ok(())
}

/// A size in words (`3.0 TiB`).
fn bytes(b: f64) -> String {
    let units = ["bytes", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut v = b;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{v:.0} {}", units[0])
    } else {
        format!("{v:.1} {}", units[u])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_read_as_words() {
        assert_eq!(bytes(512.0), "512 bytes");
        assert_eq!(bytes(3.0 * 1024.0f64.powi(4)), "3.0 TiB");
        let e = problem_size(4_000_000, 800_000).unwrap_err().to_string();
        assert!(e.contains("TiB") && e.contains("4000000 residuals"), "{e}");
        assert!(problem_size(10_000, 400).is_ok());
    }
}
