//! The operator's console: the daemon's live endpoint (`[console]`, off by default).
//!
//! A page with live plots, a stream of telemetry rows (Server-Sent Events), `GET /stats`,
//! the configuration as it stands, and `POST /tune` for a declared subset of keys. The
//! [`hub::Hub`] is fed by the logger thread; the HTTP server runs on threads of its own.
//!
//! Invariant: nothing here touches the servo thread. The logger hands rows to the hub
//! with `try_lock`/`try_send` only, so a slow or vanished client costs dropped rows
//! (counted), never a blocked logger; a retuning reaches the optimizer thread through a
//! bounded channel that it polls between two searches.

pub mod client;
pub mod hub;
pub mod server;
pub mod tune;

pub use crate::config::console::{is_tunable, parse_listen, ConsoleSpec, Listen, TuneLimit};

/// Reads the tuning token: the file must be readable by its owner only (mode 0600 or
/// stricter), so that only the service user can tune.
pub fn read_token(path: &std::path::Path) -> Result<String, String> {
    use std::os::unix::fs::PermissionsExt;
    let meta = std::fs::metadata(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(format!(
            "{}: mode {mode:03o} lets other users read the console token; chmod 600 it",
            path.display()
        ));
    }
    let token = std::fs::read_to_string(path)
        .map_err(|e| format!("{}: {e}", path.display()))?
        .trim()
        .to_string();
    if token.len() < 16 {
        return Err(format!(
            "{}: the token must be at least 16 characters",
            path.display()
        ));
    }
    Ok(token)
}
