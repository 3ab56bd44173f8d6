//! Where the log lines go: the journal under systemd, else stderr through a bounded
//! queue and a writer thread of its own, so that a stderr nobody drains (a full pipe)
//! costs dropped lines, counted, and never a blocked logger or a stop that cannot finish.

/// Logs to stderr through a bounded queue and a writer thread. Under systemd (stderr
/// connected to the journal: JOURNAL_STREAM is set) each line is the message behind a
/// syslog priority prefix (`<3>` for an error), which the journal turns into the entry's
/// priority and stamps itself; elsewhere it is a timestamped line, coloured at a
/// terminal. [`crate::App::run`] calls it; a program that drives `daemon::run_with`
/// itself calls it first, or the daemon's log goes nowhere. A second call does nothing.
pub fn init_logging() {
    use tracing_subscriber::prelude::*;
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // Lines go through a bounded queue to a writer thread of their own: a stderr pipe (or
    // a journal) that nobody drains costs dropped lines (counted), never a blocked logger
    // or a stop that cannot finish. The journal's native socket would block the caller.
    let (writer, guard) = tracing_appender::non_blocking::NonBlockingBuilder::default()
        .lossy(true)
        .buffered_lines_limit(LOG_QUEUE_LINES)
        .thread_name("evompc-stderr")
        .finish(Delivered(std::io::stderr()));
    let writer = Submitted(writer);
    let installed = if std::env::var_os("JOURNAL_STREAM").is_some() {
        tracing_subscriber::registry()
            .with(filter)
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(writer)
                    .with_ansi(false)
                    .event_format(JournalLine),
            )
            .try_init()
    } else {
        // Colour only for a person at a terminal who has not opted out (no-color.org): a
        // file or a pipe gets plain text.
        use std::io::IsTerminal;
        let ansi = std::io::stderr().is_terminal()
            && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
        tracing_subscriber::registry()
            .with(filter)
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(writer)
                    .with_ansi(ansi)
                    .with_target(false),
            )
            .try_init()
    }
    .is_ok();
    if installed {
        let _ = LOG_WRITER.set(std::sync::Mutex::new(Some(guard)));
    }
}

/// A line for the journal's stream: `<priority>message fields`, no timestamp (the journal
/// stamps each entry) and no level word (the priority carries it).
struct JournalLine;

impl<S, N> tracing_subscriber::fmt::FormatEvent<S, N> for JournalLine
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut writer: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        use tracing::Level;
        // sd-daemon(3) priorities: err, warning, info, debug.
        let priority = match *event.metadata().level() {
            Level::ERROR => 3,
            Level::WARN => 4,
            Level::INFO => 6,
            Level::DEBUG | Level::TRACE => 7,
        };
        write!(writer, "<{priority}>")?;
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

/// Lines handed to the stderr queue and lines stderr took: the difference is every line
/// not delivered (dropped at a full queue, failed, or still queued), whatever the cause.
static SUBMITTED: AtomicU64 = AtomicU64::new(0);
static DELIVERED: AtomicU64 = AtomicU64::new(0);

fn lines(buf: &[u8]) -> u64 {
    buf.iter().filter(|&&b| b == b'\n').count() as u64
}

/// The queue's side: counts the lines handed to it.
#[derive(Clone)]
struct Submitted(tracing_appender::non_blocking::NonBlocking);

impl std::io::Write for Submitted {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // The queue takes a whole formatted event or drops it whole (and says it took it).
        let n = self.0.write(buf)?;
        SUBMITTED.fetch_add(lines(&buf[..n]), Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Submitted {
    type Writer = Submitted;
    fn make_writer(&'a self) -> Self::Writer {
        self.clone()
    }
}

/// The writer thread's side: counts the lines stderr took.
struct Delivered(std::io::Stderr);

impl std::io::Write for Delivered {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.0.write(buf)?;
        DELIVERED.fetch_add(lines(&buf[..n]), Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()
    }
}

/// Lines the stderr writer holds before it drops new ones.
const LOG_QUEUE_LINES: usize = 4096;

type LogWriter = tracing_appender::non_blocking::WorkerGuard;

static LOG_WRITER: std::sync::OnceLock<std::sync::Mutex<Option<LogWriter>>> =
    std::sync::OnceLock::new();

/// Log lines written so far, and those of them not delivered to stderr: dropped at a full
/// queue, failed, or still waiting in the queue after up to `within` for the writer to
/// catch up (a stderr that nobody reads never takes them).
pub fn log_lines_dropped(within: std::time::Duration) -> (u64, u64) {
    let until = std::time::Instant::now() + within;
    loop {
        let (s, d) = (
            SUBMITTED.load(Ordering::Relaxed),
            DELIVERED.load(Ordering::Relaxed),
        );
        if d >= s || std::time::Instant::now() >= until {
            return (s, s.saturating_sub(d));
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

use std::sync::atomic::{AtomicU64, Ordering};

/// Lets the stderr writer finish the queued lines for at most `within`: an exit never
/// waits longer on a pipe that nobody reads.
pub fn flush_logs(within: std::time::Duration) {
    let Some(writer) = LOG_WRITER.get().and_then(|m| m.lock().ok()?.take()) else {
        return;
    };
    let (tx, rx) = std::sync::mpsc::channel();
    let spawned = std::thread::Builder::new()
        .name("evompc-flush".into())
        .spawn(move || {
            // The guard's drop waits for the writer to take the queue.
            drop(writer);
            let _ = tx.send(());
        });
    if spawned.is_ok() {
        let _ = rx.recv_timeout(within);
    }
}
