//! `evompc run`: the daemon.

use std::path::PathBuf;

use anyhow::Context;

use super::args::RunArgs;
use super::errln;
use crate::app::RunOptions;
use crate::config::plants::Registry;
use crate::config::Config;

/// `evompc run`.
pub(super) fn command(a: RunArgs, plants: &Registry) -> anyhow::Result<u8> {
    run(
        &a.config,
        plants,
        a.duration,
        (a.telemetry, a.stats_json),
        (a.force, a.console.as_deref()),
    )
}

/// `evompc run`: the signal handlers go in first, so that a signal at any moment of
/// start-up is a safe stop (exit 0), never the default action.
fn run(
    config: &std::path::Path,
    plants: &Registry,
    duration: Option<f64>,
    (telemetry, stats_json): (Option<PathBuf>, Option<PathBuf>),
    (force, console): (bool, Option<&str>),
) -> anyhow::Result<u8> {
    use crate::daemon::{signals::SignalThread, ExitCode};
    let signals = SignalThread::install().context("installing signal handlers")?;
    let loaded = Config::load_with(config, plants)
        .map_err(|e| e.to_string())
        .and_then(|mut cfg| {
            if let Some(at) = console {
                let remote = false;
                let listen = crate::console::parse_listen(at, remote)
                    .map_err(|e| format!("--console: {e}"))?;
                let spec = cfg.console.get_or_insert(crate::console::ConsoleSpec {
                    listen: listen.clone(),
                    token_file: None,
                    max_clients: 32,
                    tune: Vec::new(),
                    linger: 1.0,
                });
                spec.listen = listen;
            }
            Ok(cfg)
        });
    let code = match loaded {
        Err(e) => {
            errln(&format!(
                "{}: error: {}",
                super::program(),
                crate::config::ConfigError::clean_message(&e.to_string())
            ));
            ExitCode::Setup
        }
        Ok(cfg) => {
            let opts = RunOptions {
                duration: duration.or(cfg.duration_for_daemon()),
                telemetry,
                stats_json,
                force,
                ..RunOptions::default()
            };
            match crate::daemon::run_with(&cfg, &opts, &signals.shared) {
                Ok(out) => out.exit_code,
                Err(e) => {
                    errln(&format!(
                        "{}: error: {}",
                        super::program(),
                        crate::config::ConfigError::clean_message(&e.to_string())
                    ));
                    e.exit_code()
                }
            }
        }
    };
    signals.close();
    Ok(code as u8)
}
