//! The command line: [`App`], which gives a program the whole command line over its set
//! of plants, the clap definitions (`args`) and one module per subcommand, with `run`
//! a plain dispatch. `main.rs` is `App::new().run()`; a user's binary registers its
//! plants first.
//!
//! Invariant: every subcommand reads configurations through the app's registry, so a
//! registered plant gets the same logging, errors and exit codes as the built-in ones.

use std::process::ExitCode;

use crate::config::plants::Registry;
use crate::config::Config;

/// `println!` that returns the error instead of panicking on a closed or full stdout.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*).map_err($crate::cli::StdoutError)?
    }};
}

/// `print!` that returns the error instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*).map_err($crate::cli::StdoutError)?
    }};
}

mod app;
mod args;
mod bench;
mod check;
mod console;
mod daemon;
mod experiment;
mod records;
mod sim;

pub use app::App;
use args::{Cli, Command};

/// A parent may start us with stdin, stdout or stderr closed; the next file we open would
/// then take that descriptor, and log lines would land in the telemetry. Each closed one
/// is pointed at /dev/null first. Whether stdout was closed: a subcommand whose output is
/// its answer then says it cannot give it, instead of answering into /dev/null.
fn reserve_standard_fds() -> bool {
    let mut stdout_closed = STDOUT_CLOSED_AT_LOAD.load(std::sync::atomic::Ordering::Relaxed);
    for fd in 0..3 {
        // SAFETY: F_GETFD only queries the descriptor; open() with a static C string
        // returns the lowest free descriptor, which is `fd` when `fd` is closed.
        unsafe {
            if libc::fcntl(fd, libc::F_GETFD) == -1 {
                stdout_closed |= fd == 1;
                libc::open(c"/dev/null".as_ptr(), libc::O_RDWR);
            }
        }
    }
    stdout_closed
}

static STDOUT_CLOSED_AT_LOAD: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

/// What a binary does before anything else, from a constructor that runs before Rust's
/// runtime (which points a closed stdout at /dev/null, hiding that it was closed) and
/// before `main`: blocks the daemon's stop signals, and notes whether stdout was closed.
/// `evompc`'s own binary calls it; a lab's binary may.
pub fn at_load() {
    // SAFETY: F_GETFD only queries the descriptor.
    let closed = unsafe { libc::fcntl(1, libc::F_GETFD) } == -1;
    STDOUT_CLOSED_AT_LOAD.store(closed, std::sync::atomic::Ordering::Relaxed);
    let _ = crate::daemon::signals::block_stop_signals();
}

/// Standard output could not be written (a closed pipe, a full disk): the subcommand
/// ends with this message and exit code 6, never a panic.
#[derive(Debug, thiserror::Error)]
#[error("cannot write to standard output: {0}")]
pub struct StdoutError(#[source] pub std::io::Error);

/// A line on stderr; a stderr that is gone is no reason to panic.
/// The name this program was started as (`evompc`, or a lab's own binary such as
/// `tanks`), for its messages.
pub fn program() -> String {
    std::env::args_os()
        .next()
        .as_deref()
        .map(std::path::Path::new)
        .and_then(|p| p.file_stem())
        .map(|s| s.to_string_lossy().into_owned())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "evompc".into())
}

fn errln(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// The `evompc` binary: the built-in plants only.
pub fn main() -> ExitCode {
    App::new().run()
}

/// An error and its causes on one line, each cause once: most errors here already say
/// their cause, and `{:#}` would repeat it (`… (os error 2): … (os error 2)`).
fn report(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    crate::config::ConfigError::clean_message(&out)
}

fn run(cli: Cli, plants: &Registry) -> anyhow::Result<u8> {
    match cli.command {
        Command::Run(a) => daemon::command(a, plants),
        Command::Latency(a) => bench::latency(a),
        Command::Sim(a) => sim::command(a, plants),
        Command::Bench { which } => bench::run(which, plants),
        Command::Probe { config } => check::probe(&config, &Config::load_with(&config, plants)?),
        Command::CheckConfig { file } => {
            check::check_config(&file, &Config::load_with(&file, plants)?)
        }
        Command::Status { connect } => console::status(&connect),
        Command::Tune(a) => console::tune(a, plants),
        Command::Misses { file, plot } => records::misses(&file, plot.as_deref()),
        Command::Plants => check::plants(plants),
        Command::Experiment(a) => experiment::command(a, plants),
        Command::Merge { dirs, out } => experiment::merge(&dirs, out, plants),
        Command::Plot(a) => records::plot(&a.telemetry, &a.out, &a.columns),
        Command::Identify(a) => records::identify(a, plants),
    }
}
