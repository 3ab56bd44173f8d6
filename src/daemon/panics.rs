//! The daemon's panic hook. While a run is watched, a panic in any of its threads is
//! logged with its thread, place and message, makes the stop that follows an internal
//! error (exit 4) and requests it at once: the servo commands the safe input at its next
//! tick, then the usual stop flushes telemetry and statistics. The main thread's own
//! panics are caught in `run_with`, which finishes the same stop.
//!
//! A panic belongs to the daemon when its thread is one of the daemon's (named
//! `evompc-…`) or the binary's main thread: a panic of another thread of an embedding
//! program (a test's assertion) is left to the previous hook, and every run watched when
//! a daemon thread panics is stopped (one process, one rig, as a rule).
//!
//! Invariant: outside a watched run, and for threads that are not the daemon's, the
//! previous hook (Rust's message on stderr) runs unchanged.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Once, Weak};

use super::signals::StopState;

type Hook = Box<dyn Fn(&std::panic::PanicHookInfo<'_>) + Sync + Send + 'static>;

type Runs = Vec<(u64, Weak<StopState>)>;

static WATCHED: Mutex<Runs> = Mutex::new(Vec::new());
static NEXT: AtomicU64 = AtomicU64::new(0);
static FIRST: Mutex<Option<String>> = Mutex::new(None);
static INSTALL: Once = Once::new();

/// Watches a run until dropped.
#[must_use]
pub struct Watch(u64);

impl Drop for Watch {
    fn drop(&mut self) {
        let mut runs = WATCHED.lock().unwrap_or_else(|e| e.into_inner());
        runs.retain(|(id, _)| *id != self.0);
    }
}

/// Watches the run whose threads share `shared`: from now on a panic in any thread
/// stops it safely.
pub fn watch(shared: &Arc<StopState>) -> Watch {
    INSTALL.call_once(|| {
        let previous: Hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !on_panic(info) {
                previous(info);
            }
        }));
    });
    let id = NEXT.fetch_add(1, Ordering::Relaxed);
    let mut runs = WATCHED.lock().unwrap_or_else(|e| e.into_inner());
    if runs.is_empty() {
        *FIRST.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
    runs.push((id, Arc::downgrade(shared)));
    Watch(id)
}

/// The first panic of the watched run, in words.
pub fn first_panic() -> Option<String> {
    FIRST.lock().unwrap_or_else(|e| e.into_inner()).clone()
}

/// Handles a panic of a watched run; false when no run is watched.
fn on_panic(info: &std::panic::PanicHookInfo<'_>) -> bool {
    let thread = std::thread::current();
    let name = thread.name().unwrap_or("");
    if !(name.starts_with("evompc-") || name == "main") {
        return false;
    }
    // try_lock: a panic while the lock is held must not deadlock the hook.
    let runs: Vec<Arc<StopState>> = match WATCHED.try_lock() {
        Ok(w) => w.iter().filter_map(|(_, r)| r.upgrade()).collect(),
        Err(_) => Vec::new(),
    };
    if runs.is_empty() {
        return false;
    }
    for shared in &runs {
        shared.request_internal_stop();
    }
    let payload = info.payload();
    let message = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into());
    let place = info
        .location()
        .map(|l| format!(" at {}:{}", l.file(), l.line()))
        .unwrap_or_default();
    let line = format!(
        "thread '{}' panicked{place}: {message}",
        thread.name().unwrap_or("unnamed")
    );
    tracing::error!("internal error: {line}; stopping safely (exit 4)");
    if let Ok(mut first) = FIRST.try_lock() {
        first.get_or_insert(line);
    }
    true
}
