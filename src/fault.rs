//! Test-only fault injection: `EVOMPC_INJECT_PANIC=SITE@SECONDS` makes the named thread
//! (`main`, `logger`, `optimizer` or `console`) panic at its first check that many seconds
//! after the rig was armed, so the tests can prove that a panic anywhere ends in a safe
//! stop. It exists only where debug assertions are compiled in (the dev and test builds):
//! a release daemon reads no such variable and its checks compile to nothing.

use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::OnceLock;

/// A thread that can be made to panic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Site {
    /// The supervising main thread of `evompc run`.
    Main,
    /// The logger thread.
    Logger,
    /// The optimizer thread.
    Optimizer,
    /// The console's server thread.
    Console,
}

impl Site {
    fn parse(s: &str) -> Option<Site> {
        Some(match s {
            "main" => Site::Main,
            "logger" => Site::Logger,
            "optimizer" => Site::Optimizer,
            "console" => Site::Console,
            _ => return None,
        })
    }
}

/// The environment variable.
pub const VARIABLE: &str = "EVOMPC_INJECT_PANIC";

static PLAN: OnceLock<Option<(Site, i64)>> = OnceLock::new();
static ARMED_AT_NS: AtomicI64 = AtomicI64::new(i64::MAX);

/// The run was armed at `at_ns` (monotonic): the injection's clock starts. Reads the
/// variable here, on the main thread, so that no check allocates.
pub fn armed(at_ns: i64) {
    if cfg!(debug_assertions) {
        PLAN.get_or_init(|| {
            let v = std::env::var(VARIABLE).ok()?;
            let (site, after) = v.split_once('@')?;
            let after: f64 = after.trim_end_matches('s').parse().ok()?;
            Some((Site::parse(site)?, (after.clamp(0.0, 1e6) * 1e9) as i64))
        });
        ARMED_AT_NS.store(at_ns, Ordering::Relaxed);
    }
}

/// Panics if the variable names `site` and its time has come.
pub fn check(site: Site) {
    if !cfg!(debug_assertions) {
        return;
    }
    let Some(Some((s, after))) = PLAN.get() else {
        return;
    };
    let armed = ARMED_AT_NS.load(Ordering::Relaxed);
    if *s == site && armed != i64::MAX && crate::clock::now_ns() - armed >= *after {
        panic!("injected panic ({VARIABLE}) in the {site:?} thread");
    }
}
