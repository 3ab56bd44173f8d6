//! The console's HTTP server: one thread, non-blocking sockets and `poll(2)`, serving the
//! page, the event stream, `/stats`, `/config`, `/schema` and `POST /tune`.
//!
//! Invariant: what a client can make the daemon hold is bounded whatever it sends or
//! withholds. At most [`MAX_CONNECTIONS`] sockets are open (more are closed at accept);
//! a request must arrive whole within [`REQUEST_TIMEOUT`]; a request head over
//! [`MAX_HEAD`] gets 431 and a body over [`MAX_BODY`] gets 413 before any of it is read,
//! so nothing is ever cut and applied; an idle or stalled socket costs a buffer, never a
//! thread or a stack; a stream whose client stops reading is dropped after
//! [`STREAM_STALL`]. The requests are answered on this thread, one at a time, from
//! memory (a tuning is validated here, a few milliseconds).

use std::collections::HashMap;
use std::io::{ErrorKind, Read, Write};
use std::net::TcpListener;
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::net::UnixListener;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};
use serde_json::json;

use super::hub::Hub;
use super::tune::{parse_pairs, Tuner};
use super::{ConsoleSpec, Listen};
use crate::mpc::threaded::Retune;

mod conn;
mod limit;
mod routes;

use conn::{discard, read_request, Conn, Listener, Phase};

/// How long a stream gathers messages before it writes them (the page redraws at about
/// this rate): 20 writes a second per client keep the kernel's share small beside the
/// servo.
const BATCH: Duration = Duration::from_millis(50);
/// Sockets open at once; more are closed as they are accepted.
pub const MAX_CONNECTIONS: usize = 64;
/// Longest request line and headers.
pub const MAX_HEAD: usize = 16 << 10;
/// Longest request body (`POST /tune`).
pub const MAX_BODY: usize = 64 << 10;
/// A request must be whole this long after its connection was accepted.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);
/// A response (or a stream) whose client takes nothing for this long is dropped.
pub const STREAM_STALL: Duration = Duration::from_secs(10);
/// A stream holds at most this much unwritten; past it the hub's own bounded queue
/// fills and drops (counted).
const STREAM_BUFFER: usize = 256 << 10;
/// How long a closing connection's remaining input is read and discarded.
const LINGER: Duration = Duration::from_secs(2);
/// An idle stream gets a comment this often, so a vanished client is noticed.
const KEEP_ALIVE: Duration = Duration::from_millis(500);

const PAGE: &str = include_str!("../page.html");
const UPLOT_JS: &str = include_str!("../assets/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("../assets/uPlot.min.css");

/// What the server answers with.
struct Context {
    hub: Arc<Hub>,
    tuner: Tuner,
    token: Option<String>,
    tune_tx: Option<Sender<Retune>>,
    /// Static facts for the page: the configuration's path, the task, the plant.
    about: serde_json::Value,
    /// `POST /tune` per client.
    tune_limit: limit::TuneLimit,
}

/// A running console; dropping it stops the server (streams get what was queued).
pub struct Console {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    unix_path: Option<std::path::PathBuf>,
}

impl Drop for Console {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if let Some(p) = &self.unix_path {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// Starts serving `spec.listen`. `tune_tx` reaches the optimizer thread (none without
/// an MPC); `token` is the tuning token (read-only without one).
pub fn start(
    spec: &ConsoleSpec,
    hub: Arc<Hub>,
    tuner: Tuner,
    token: Option<String>,
    tune_tx: Option<Sender<Retune>>,
    about: serde_json::Value,
) -> Result<Console, String> {
    let fail = |e: std::io::Error| format!("{}: {e}", spec.listen);
    let (listener, unix_path) = match &spec.listen {
        Listen::Tcp(a) => (Listener::Tcp(TcpListener::bind(a).map_err(fail)?), None),
        Listen::Unix(p) => {
            // A socket left by a run that was killed would make bind fail.
            if std::fs::symlink_metadata(p).is_ok_and(|m| {
                use std::os::unix::fs::FileTypeExt;
                m.file_type().is_socket()
            }) {
                let _ = std::fs::remove_file(p);
            }
            let l = UnixListener::bind(p).map_err(fail)?;
            (Listener::Unix(l), Some(p.clone()))
        }
    };
    match &listener {
        Listener::Tcp(l) => l.set_nonblocking(true),
        Listener::Unix(l) => l.set_nonblocking(true),
    }
    .map_err(fail)?;
    let stop = Arc::new(AtomicBool::new(false));
    let mut ctx = Context {
        hub,
        tuner,
        token,
        tune_tx,
        about,
        tune_limit: limit::TuneLimit::default(),
    };
    let theirs = stop.clone();
    let thread = std::thread::Builder::new()
        .name("evompc-console".into())
        .spawn(move || serve(&listener, &mut ctx, &theirs))
        .map_err(|e| format!("console thread: {e}"))?;
    Ok(Console {
        stop,
        thread: Some(thread),
        unix_path,
    })
}

/// The server's loop: accept, read, answer, stream, until `stop`.
fn serve(listener: &Listener, ctx: &mut Context, stop: &AtomicBool) {
    let mut conns: HashMap<RawFd, Conn> = HashMap::with_capacity(MAX_CONNECTIONS);
    let mut fds: Vec<libc::pollfd> = Vec::with_capacity(MAX_CONNECTIONS + 1);
    while !stop.load(Ordering::Relaxed) {
        crate::fault::check(crate::fault::Site::Console);
        fds.clear();
        fds.push(libc::pollfd {
            fd: listener.fd(),
            events: libc::POLLIN,
            revents: 0,
        });
        for (fd, c) in &conns {
            let mut events = 0;
            if matches!(c.phase, Phase::Reading | Phase::Lingering { .. }) {
                events |= libc::POLLIN;
            }
            if c.pending() > 0 {
                events |= libc::POLLOUT;
            }
            fds.push(libc::pollfd {
                fd: *fd,
                events,
                revents: 0,
            });
        }
        // The streams batch at BATCH, so a wake-up at that rate is all they need.
        // SAFETY: `fds` is a valid array of `fds.len()` pollfd structs for the call.
        let ready = unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, 25) };
        if ready > 0 {
            for p in &fds[1..] {
                if p.revents == 0 {
                    continue;
                }
                let Some(c) = conns.get_mut(&p.fd) else {
                    continue;
                };
                if p.revents & (libc::POLLIN | libc::POLLHUP | libc::POLLERR) != 0 {
                    match c.phase {
                        Phase::Reading => read_request(c, ctx),
                        Phase::Lingering { .. } => discard(c),
                        _ => {}
                    }
                }
                if p.revents & libc::POLLOUT != 0 {
                    c.flush();
                }
                if p.revents & (libc::POLLHUP | libc::POLLERR) != 0 && c.pending() == 0 {
                    c.closed = true;
                }
            }
            if fds[0].revents & libc::POLLIN != 0 {
                accept_all(listener, &mut conns, ctx);
            }
        }
        let now = Instant::now();
        for c in conns.values_mut() {
            tend(c, now);
        }
        conns.retain(|_, c| !c.closed);
    }
    // Stopping: the streams get what the hub still holds for them (the run's last rows),
    // for a moment, then every socket closes.
    let until = Instant::now() + Duration::from_millis(100);
    for c in conns.values_mut() {
        if let Phase::Streaming { rx, .. } = &c.phase {
            while let Ok(m) = rx.try_recv() {
                c.output.extend_from_slice(m.as_bytes());
            }
        }
    }
    while Instant::now() < until && conns.values().any(|c| c.pending() > 0 && !c.closed) {
        for c in conns.values_mut() {
            c.flush();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn accept_all(listener: &Listener, conns: &mut HashMap<RawFd, Conn>, ctx: &Context) {
    loop {
        match listener.accept() {
            Ok(s) => {
                if conns.len() >= MAX_CONNECTIONS || s.set_nonblocking().is_err() {
                    // Closed at once: an idle client holds no more than a backlog slot.
                    ctx.hub.refused_connection();
                    continue;
                }
                conns.insert(s.fd(), Conn::new(s));
            }
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(_) => return,
        }
    }
}

/// Timeouts, and the streams' batches.
fn tend(c: &mut Conn, now: Instant) {
    match &mut c.phase {
        Phase::Reading => {
            if now.duration_since(c.opened) > REQUEST_TIMEOUT {
                c.text(408, "the request did not arrive in time");
                c.flush();
            }
        }
        Phase::Writing => {
            if now.duration_since(c.progress) > STREAM_STALL {
                c.closed = true;
            }
        }
        Phase::Lingering { since } => {
            if now.duration_since(*since) > LINGER {
                c.closed = true;
            }
        }
        Phase::Streaming { rx, batch_from } => {
            let mut gone = false;
            if c.output.len() - c.sent.min(c.output.len()) < STREAM_BUFFER {
                let due = batch_from.is_none_or(|b| now.duration_since(b) >= BATCH);
                if due {
                    loop {
                        match rx.try_recv() {
                            Ok(m) => c.output.extend_from_slice(m.as_bytes()),
                            Err(TryRecvError::Empty) => break,
                            Err(TryRecvError::Disconnected) => {
                                gone = true;
                                break;
                            }
                        }
                        if c.output.len() >= STREAM_BUFFER {
                            break;
                        }
                    }
                    *batch_from = Some(now);
                }
            }
            if c.pending() == 0 && now.duration_since(c.progress) > KEEP_ALIVE {
                c.output.extend_from_slice(b": keep-alive\n\n");
            }
            if c.pending() > 0 {
                c.flush();
            }
            if gone || now.duration_since(c.progress) > STREAM_STALL {
                c.closed = true;
            }
        }
    }
}
