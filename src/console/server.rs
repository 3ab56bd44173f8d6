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

const PAGE: &str = include_str!("page.html");
const UPLOT_JS: &str = include_str!("assets/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("assets/uPlot.min.css");

/// What the server answers with.
struct Context {
    hub: Arc<Hub>,
    tuner: Tuner,
    token: Option<String>,
    tune_tx: Option<Sender<Retune>>,
    /// Static facts for the page: the configuration's path, the task, the plant.
    about: serde_json::Value,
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

enum Listener {
    Tcp(TcpListener),
    Unix(UnixListener),
}

impl Listener {
    fn fd(&self) -> RawFd {
        match self {
            Listener::Tcp(l) => l.as_raw_fd(),
            Listener::Unix(l) => l.as_raw_fd(),
        }
    }

    fn accept(&self) -> std::io::Result<Stream> {
        match self {
            Listener::Tcp(l) => l.accept().map(|(s, _)| Stream::Tcp(s)),
            Listener::Unix(l) => l.accept().map(|(s, _)| Stream::Unix(s)),
        }
    }
}

enum Stream {
    Tcp(std::net::TcpStream),
    Unix(std::os::unix::net::UnixStream),
}

impl Stream {
    fn fd(&self) -> RawFd {
        match self {
            Stream::Tcp(s) => s.as_raw_fd(),
            Stream::Unix(s) => s.as_raw_fd(),
        }
    }
    fn set_nonblocking(&self) -> std::io::Result<()> {
        match self {
            Stream::Tcp(s) => s.set_nonblocking(true),
            Stream::Unix(s) => s.set_nonblocking(true),
        }
    }
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Stream::Tcp(s) => s.read(buf),
            Stream::Unix(s) => s.read(buf),
        }
    }
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Stream::Tcp(s) => s.write(buf),
            Stream::Unix(s) => s.write(buf),
        }
    }
    fn shutdown_write(&self) {
        let _ = match self {
            Stream::Tcp(s) => s.shutdown(std::net::Shutdown::Write),
            Stream::Unix(s) => s.shutdown(std::net::Shutdown::Write),
        };
    }
}

/// Where a connection is.
enum Phase {
    /// Gathering the request.
    Reading,
    /// Sending a response, then closing.
    Writing,
    /// The response is out and our side shut: what the client still sends (the rest of
    /// an oversized request) is read and discarded until it closes, so that closing
    /// with unread data does not reset the connection before the client read the answer.
    Lingering { since: Instant },
    /// An event stream: messages from the hub, batched.
    Streaming {
        rx: Receiver<Arc<str>>,
        batch_from: Option<Instant>,
    },
}

struct Conn {
    stream: Stream,
    phase: Phase,
    input: Vec<u8>,
    output: Vec<u8>,
    /// A static body sent after `output` (the page, uPlot).
    body: &'static [u8],
    sent: usize,
    opened: Instant,
    /// Last time the client took bytes (or the connection opened).
    progress: Instant,
    closed: bool,
}

impl Conn {
    fn new(stream: Stream) -> Self {
        let now = Instant::now();
        Conn {
            stream,
            phase: Phase::Reading,
            input: Vec::new(),
            output: Vec::new(),
            body: &[],
            sent: 0,
            opened: now,
            progress: now,
            closed: false,
        }
    }

    fn pending(&self) -> usize {
        self.output.len() + self.body.len() - self.sent
    }

    fn respond(&mut self, code: u16, content_type: &str, body: &[u8]) {
        self.head(code, content_type, body.len(), &[]);
        self.output.extend_from_slice(body);
        self.phase = Phase::Writing;
    }

    fn respond_static(&mut self, content_type: &str, body: &'static str) {
        self.head(200, content_type, body.len(), &[]);
        self.body = body.as_bytes();
        self.phase = Phase::Writing;
    }

    fn head(&mut self, code: u16, content_type: &str, len: usize, extra: &[&str]) {
        use std::fmt::Write as _;
        let mut h = String::with_capacity(160);
        let _ = write!(
            h,
            "HTTP/1.1 {code} {}\r\nContent-Type: {content_type}\r\nContent-Length: {len}\r\n\
             Cache-Control: no-store\r\nConnection: close\r\n",
            reason(code)
        );
        for e in extra {
            h.push_str(e);
            h.push_str("\r\n");
        }
        h.push_str("\r\n");
        self.output.clear();
        self.sent = 0;
        self.output.extend_from_slice(h.as_bytes());
    }

    fn text(&mut self, code: u16, body: &str) {
        self.respond(code, "text/plain; charset=utf-8", body.as_bytes());
    }

    fn json(&mut self, code: u16, v: &serde_json::Value) {
        let body = serde_json::to_string_pretty(v).unwrap_or_default();
        self.respond(code, "application/json", body.as_bytes());
    }

    /// Writes what it can without blocking.
    fn flush(&mut self) {
        while self.pending() > 0 {
            let chunk = if self.sent < self.output.len() {
                &self.output[self.sent..]
            } else {
                &self.body[self.sent - self.output.len()..]
            };
            match self.stream.write(chunk) {
                Ok(0) => {
                    self.closed = true;
                    return;
                }
                Ok(n) => {
                    self.sent += n;
                    self.progress = Instant::now();
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(_) => {
                    self.closed = true;
                    return;
                }
            }
        }
        match self.phase {
            Phase::Writing => {
                self.stream.shutdown_write();
                self.input = Vec::new();
                self.phase = Phase::Lingering {
                    since: Instant::now(),
                };
            }
            Phase::Lingering { .. } => {}
            _ => {
                self.output.clear();
                self.body = &[];
                self.sent = 0;
            }
        }
    }
}

fn reason(code: u16) -> &'static str {
    match code {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        409 => "Conflict",
        411 => "Length Required",
        413 => "Content Too Large",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        501 => "Not Implemented",
        503 => "Service Unavailable",
        _ => "",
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

/// Reads what the socket has without blocking, kept in `c.input` (up to the largest
/// request) if `keep`, else dropped; `false` once the peer closed or failed (the
/// connection is then marked closed).
fn read_available(c: &mut Conn, keep: bool) -> bool {
    let mut buf = [0u8; 8192];
    loop {
        match c.stream.read(&mut buf) {
            Ok(0) => {
                c.closed = true;
                return false;
            }
            Ok(n) if keep => {
                c.input.extend_from_slice(&buf[..n]);
                if c.input.len() > MAX_HEAD + MAX_BODY {
                    return true;
                }
            }
            Ok(_) => {}
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) if e.kind() == ErrorKind::WouldBlock => return true,
            Err(_) => {
                c.closed = true;
                return false;
            }
        }
    }
}

/// Reads and drops what a lingering client still sends; closes at its end.
fn discard(c: &mut Conn) {
    read_available(c, false);
}

/// Reads what is there; answers once the request is whole (or refuses it).
fn read_request(c: &mut Conn, ctx: &mut Context) {
    if !read_available(c, true) {
        return;
    }
    let mut headers = [httparse::EMPTY_HEADER; 32];
    let mut req = httparse::Request::new(&mut headers);
    let head_len = match req.parse(&c.input) {
        Ok(httparse::Status::Complete(n)) => n,
        Ok(httparse::Status::Partial) if c.input.len() <= MAX_HEAD => return,
        Ok(httparse::Status::Partial) | Err(httparse::Error::TooManyHeaders) => {
            c.text(431, "request header fields too large");
            c.flush();
            return;
        }
        Err(_) => {
            c.text(400, "malformed request");
            c.flush();
            return;
        }
    };
    if head_len > MAX_HEAD {
        c.text(431, "request header fields too large");
        c.flush();
        return;
    }
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .map(|h| String::from_utf8_lossy(h.value).trim().to_string())
    };
    if header("Transfer-Encoding").is_some() {
        c.text(501, "chunked bodies are not accepted; send Content-Length");
        c.flush();
        return;
    }
    let length = match header("Content-Length").map(|v| v.parse::<usize>()) {
        None => 0,
        Some(Ok(n)) => n,
        Some(Err(_)) => {
            c.text(400, "Content-Length is not a number");
            c.flush();
            return;
        }
    };
    if length > MAX_BODY {
        c.text(
            413,
            &format!("the body is over {MAX_BODY} bytes and was refused whole"),
        );
        c.flush();
        return;
    }
    if c.input.len() < head_len + length {
        return;
    }
    let method = req.method.unwrap_or("").to_string();
    let path = req
        .path
        .unwrap_or("")
        .split('?')
        .next()
        .unwrap_or("")
        .to_string();
    let auth = header("Authorization");
    let body = c.input[head_len..head_len + length].to_vec();
    c.input = Vec::new();
    answer(c, ctx, &method, &path, auth.as_deref(), &body);
    if c.pending() > 0 {
        c.flush();
    }
}

fn answer(
    c: &mut Conn,
    ctx: &mut Context,
    method: &str,
    path: &str,
    auth: Option<&str>,
    body: &[u8],
) {
    match (method, path) {
        ("GET", "/") => c.respond_static("text/html; charset=utf-8", PAGE),
        ("GET", "/uPlot.js") => c.respond_static("application/javascript", UPLOT_JS),
        ("GET", "/uPlot.css") => c.respond_static("text/css", UPLOT_CSS),
        ("GET", "/events") => stream(c, ctx),
        ("GET", "/stats") => c.json(200, &ctx.hub.stats()),
        ("GET", "/schema") => {
            let values = ctx.tuner.values();
            let tunable: Vec<_> = ctx
                .tuner
                .limits()
                .iter()
                .map(|l| {
                    let v = values.iter().find(|(k, _)| *k == l.key).map(|p| p.1);
                    json!({"key": l.key, "min": l.min, "max": l.max, "value": v})
                })
                .collect();
            let tuning = if ctx.token.is_some() && ctx.tune_tx.is_some() {
                "token"
            } else {
                "read-only"
            };
            let v = json!({
                "columns": ctx.hub.columns(),
                "about": ctx.about,
                "tunable": tunable,
                "tuning": tuning,
            });
            c.json(200, &v);
        }
        ("GET", "/config") => {
            let text = ctx.tuner.text().to_string();
            c.respond(200, "application/toml; charset=utf-8", text.as_bytes());
        }
        ("POST", "/tune") => {
            let (code, v) = tune(ctx, auth, body);
            c.json(code, &v);
        }
        (
            _,
            "/" | "/events" | "/stats" | "/schema" | "/config" | "/tune" | "/uPlot.js"
            | "/uPlot.css",
        ) => c.text(405, "method not allowed"),
        _ => c.text(404, "not found"),
    }
}

/// `POST /tune`: the token, then every change validated as the file, then the hand-over.
fn tune(ctx: &mut Context, auth: Option<&str>, body: &[u8]) -> (u16, serde_json::Value) {
    let refuse = |code: u16, why: &str| (code, json!({"error": why}));
    let Some(token) = &ctx.token else {
        return refuse(
            403,
            "the console is read-only: tuning needs [console] token_file (docs/console.md)",
        );
    };
    let given = auth.unwrap_or("").strip_prefix("Bearer ").unwrap_or("");
    if !same(given.as_bytes(), token.as_bytes()) {
        tracing::warn!("console: a tuning with a wrong or missing token was refused");
        return refuse(401, "wrong or missing token (Authorization: Bearer …)");
    }
    let Some(tx) = &ctx.tune_tx else {
        return refuse(409, "tuning needs controller.kind = \"mpc\"");
    };
    let Ok(body) = std::str::from_utf8(body) else {
        return refuse(400, "the body must be text (KEY=VALUE lines)");
    };
    let pairs = match parse_pairs(body) {
        Ok(p) => p,
        Err(e) => return refuse(400, &e.0),
    };
    let proposal = match ctx.tuner.propose(&pairs) {
        Ok(p) => p,
        Err(e) => return refuse(400, &e.0),
    };
    let changes = proposal.changes.clone();
    match tx.try_send(proposal.retune) {
        Ok(()) => {}
        Err(TrySendError::Full(_)) => {
            return refuse(
                409,
                "a retuning is still waiting for the next interval; try again",
            )
        }
        Err(TrySendError::Disconnected(_)) => return refuse(409, "the optimizer has stopped"),
    }
    let revision = ctx.tuner.commit(proposal.text);
    for c in &changes {
        tracing::info!(
            "console: tuning revision {revision}: {} {} -> {} (takes effect at the next interval)",
            c.key,
            c.old,
            c.new
        );
    }
    ctx.hub.accepted(revision, changes.clone());
    (200, json!({"revision": revision, "changes": changes}))
}

/// Equal in time independent of where they differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// `GET /events`: Server-Sent Events, batched by [`tend`].
fn stream(c: &mut Conn, ctx: &Context) {
    let Some(rx) = ctx.hub.subscribe() else {
        c.text(503, "too many streaming clients ([console] max_clients)");
        return;
    };
    let head = "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\n\
                Connection: close\r\nX-Accel-Buffering: no\r\n\r\n";
    let columns = json!(ctx.hub.columns()).to_string();
    c.output.clear();
    c.sent = 0;
    c.output.extend_from_slice(head.as_bytes());
    c.output
        .extend_from_slice(format!("event: schema\ndata: {columns}\n\n").as_bytes());
    c.phase = Phase::Streaming {
        rx,
        batch_from: None,
    };
}
