//! Where an experiment's progress goes: a bar on a terminal ([`Bar`]), plain lines in a
//! batch job's log ([`Lines`]), and what one experiment's run did ([`RunReport`]).

use std::path::PathBuf;
use std::time::Instant;

use super::report::Written;

/// Progress and notes on stderr; a stderr that is gone is no reason to panic.
macro_rules! eprintln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

/// Where progress goes: a bar on a terminal, plain lines otherwise.
pub trait Progress: Send {
    /// An experiment starts with `todo` of its `total` runs to do.
    fn start(&mut self, name: &str, todo: usize, total: usize);
    /// `done` of `todo` finished.
    fn advance(&mut self, done: usize, todo: usize);
    /// It ended.
    fn finish(&mut self, report: &RunReport);
}

/// What one experiment's run did.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The experiment.
    pub name: String,
    /// Runs done now.
    pub ran: usize,
    /// Runs kept from an earlier, interrupted run (`--resume`).
    pub kept: usize,
    /// Runs of this shard.
    pub shard_jobs: usize,
    /// Runs of the whole experiment.
    pub total: usize,
    /// Stopped by a signal before every run was done.
    pub interrupted: bool,
    /// The partial file.
    pub partial: PathBuf,
    /// The tables and figures, for an unsharded run.
    pub written: Option<Written>,
    /// Wall time (s).
    pub wall_s: f64,
}

/// Plain progress lines (not a terminal, e.g. a batch job's log): at each further tenth
/// done (at most one a second), after 30 s without one, and at the end.
#[derive(Default)]
pub struct Lines {
    name: String,
    started: Option<Instant>,
    last: Option<Instant>,
    last_tenth: usize,
}

impl Progress for Lines {
    fn start(&mut self, name: &str, todo: usize, total: usize) {
        self.name = name.to_string();
        self.started = Some(Instant::now());
        self.last = self.started;
        self.last_tenth = 0;
        eprintln!("{name}: {todo} runs to do (of {total})");
    }
    fn advance(&mut self, done: usize, todo: usize) {
        let tenth = done * 10 / todo.max(1);
        let now = Instant::now();
        let since = self
            .last
            .map_or(f64::INFINITY, |l| now.duration_since(l).as_secs_f64());
        if (tenth > self.last_tenth && since >= 1.0) || since >= 30.0 || done == todo {
            self.last_tenth = tenth;
            self.last = Some(now);
            let el = self
                .started
                .map(|s| now.duration_since(s).as_secs_f64())
                .unwrap_or(0.0);
            let eta = el / done.max(1) as f64 * (todo - done) as f64;
            eprintln!(
                "{}: {done}/{todo} runs, {el:.0} s elapsed, about {eta:.0} s to go",
                self.name
            );
        }
    }
    fn finish(&mut self, r: &RunReport) {
        finish_line(r);
    }
}

/// A progress bar with an ETA (a terminal).
pub struct Bar(Option<indicatif::ProgressBar>);

impl Bar {
    /// A bar on stderr.
    pub fn new() -> Self {
        Bar(None)
    }
}

impl Default for Bar {
    fn default() -> Self {
        Bar::new()
    }
}

impl Progress for Bar {
    fn start(&mut self, name: &str, todo: usize, _total: usize) {
        let b = indicatif::ProgressBar::new(todo as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{prefix:>16} [{bar:30}] {pos}/{len} runs  {elapsed_precise}  ETA {eta}",
        ) {
            b.set_style(style.progress_chars("=> "));
        }
        b.set_prefix(name.to_string());
        self.0 = Some(b);
    }
    fn advance(&mut self, done: usize, _todo: usize) {
        if let Some(b) = &self.0 {
            b.set_position(done as u64);
        }
    }
    fn finish(&mut self, r: &RunReport) {
        if let Some(b) = self.0.take() {
            b.finish_and_clear();
        }
        finish_line(r);
    }
}

fn finish_line(r: &RunReport) {
    let state = if r.interrupted { "interrupted" } else { "done" };
    eprintln!(
        "{}: {state}: {} runs in {:.1} s{}; records in {}",
        r.name,
        r.ran,
        r.wall_s,
        if r.kept > 0 {
            format!(" ({} kept from before)", r.kept)
        } else {
            String::new()
        },
        r.partial.display()
    );
    if let Some(w) = &r.written {
        eprintln!(
            "{}: {} of {} table rows{}",
            r.name,
            w.rows,
            w.expected_rows,
            if w.figures_incomplete {
                ", figures incomplete"
            } else {
                ""
            }
        );
    }
}
