//! [`App`]: evompc's whole command line over a set of plants.

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};

use super::args::Cli;
use super::{errln, report, reserve_standard_fds, run, StdoutError};
use crate::config::plants::Registry;
use crate::config::{ConfigError, Params};
use crate::logging::{flush_logs, init_logging};
use crate::model::Model;

/// What a subcommand that panicked ends with (exit 4); the panic's own message is above it.
const INTERNAL: &str = "internal error: the command panicked (a bug: the message above says where)";

/// A program with evompc's whole command line (run, sim, check-config, probe, latency,
/// bench, experiment, …) over a set of plants: the chapter's, and any a lab registers.
///
/// ```no_run
/// use evompc::config::{ConfigError, Params};
/// use evompc::model::Model;
///
/// #[derive(Debug, Clone)]
/// struct Rig { gain: f64 }
///
/// impl Model for Rig {
///     fn name(&self) -> &str { "rig" }
///     fn state_names(&self) -> &[&'static str] { &["x", "x_dot"] }
///     fn input_names(&self) -> &[&'static str] { &["force"] }
///     fn dof(&self) -> usize { 1 }
///     fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
///         dx[0] = x[1];
///         dx[1] = self.gain * u[0];
///     }
///     fn boxed_clone(&self) -> Box<dyn Model> { Box::new(self.clone()) }
/// }
///
/// fn main() -> std::process::ExitCode {
///     evompc::App::new()
///         .plant("my-rig", |p: &Params| -> Result<Rig, ConfigError> {
///             Ok(Rig { gain: p.positive("gain", 1.0)? })
///         })
///         .run()
/// }
/// ```
#[derive(Debug, Clone)]
pub struct App {
    registry: Registry,
}

impl Default for App {
    fn default() -> Self {
        App::new()
    }
}

impl App {
    /// The built-in plants ([`Registry::builtin`]).
    pub fn new() -> Self {
        App {
            registry: Registry::builtin(),
        }
    }

    /// Registers a plant: `[plant] kind = "name"` (or `[model] kind`) is then built by
    /// `ctor` from the file's `[plant.params]` (`[model.params]`) table.
    pub fn plant<M, F>(mut self, name: &str, ctor: F) -> Self
    where
        M: Model + 'static,
        F: Fn(&Params<'_>) -> Result<M, ConfigError> + Send + Sync + 'static,
    {
        self.registry = self.registry.with(name, ctor);
        self
    }

    /// The plants registered so far.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// Parses the process's command line and runs it; errors are printed here and
    /// mapped to exit codes (docs/daemon.md lists them).
    pub fn run(self) -> ExitCode {
        self.run_from(std::env::args_os())
    }

    /// [`App::run`] with the given arguments (the first is the program's name).
    pub fn run_from<I, T>(self, args: I) -> ExitCode
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        // First of all: a stop signal from here on waits for the daemon's signal thread
        // instead of killing a process that may be about to arm a rig.
        let blocked = crate::daemon::signals::block_stop_signals();
        let stdout_closed = reserve_standard_fds();
        // A file-size limit (RLIMIT_FSIZE) must fail the write (EFBIG), which the outputs
        // handle, not kill the process with the actuator driving.
        // SAFETY: setting a signal's disposition to SIG_IGN before any thread exists.
        unsafe {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        }
        // Usage and errors under the binary's own name (a lab's `tanks`, not `evompc`).
        let matches = Cli::command()
            .bin_name(super::program())
            .get_matches_from(args);
        let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
        // Only the daemon handles them; every other subcommand ends on them as it always did.
        // The daemon's stay blocked to the end: one that comes after the signal thread has
        // gone must not kill a process that is returning its exit code.
        let _daemon_keeps_them_blocked = match cli.command {
            super::args::Command::Run(_) => Some(blocked),
            _ => {
                blocked.restore();
                None
            }
        };
        init_logging();
        // The daemon writes its answers to files and its log to stderr; every other
        // subcommand's answer is its standard output.
        let needs_stdout = !matches!(cli.command, super::args::Command::Run(_));
        let result = if stdout_closed && needs_stdout {
            let closed = std::io::Error::new(std::io::ErrorKind::BrokenPipe, "it is closed");
            Err(anyhow::Error::new(StdoutError(closed)))
        } else {
            // A panic is a bug; it still ends with a documented code (4, internal error)
            // and its message, never Rust's 101.
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(cli, &self.registry)))
                .unwrap_or_else(|_| Err(anyhow::anyhow!(INTERNAL)))
        };
        let result = result.and_then(|code| {
            use std::io::Write;
            std::io::stdout().flush().map_err(StdoutError)?;
            Ok(code)
        });
        let code = match result {
            Ok(code) => ExitCode::from(code),
            Err(e) if e.downcast_ref::<StdoutError>().is_some() => {
                errln(&format!("{}: error: {e}", super::program()));
                ExitCode::from(crate::daemon::ExitCode::Output as u8)
            }
            Err(e) if e.to_string() == INTERNAL => {
                errln(&format!("{}: error: {INTERNAL}", super::program()));
                ExitCode::from(crate::daemon::ExitCode::Internal as u8)
            }
            Err(e) => {
                errln(&format!("{}: error: {}", super::program(), report(&e)));
                ExitCode::from(2)
            }
        };
        flush_logs(std::time::Duration::from_millis(50));
        code
    }
}
