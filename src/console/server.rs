//! The console's HTTP server (tiny_http) on threads of its own: the page, the event
//! stream, `/stats`, `/config`, `/schema` and `POST /tune`.
//!
//! Invariant: a request is answered on a short-lived thread of its own (at most
//! [`MAX_REQUESTS`] at once, the rest get 503), so a client that never reads blocks only
//! its own thread; a stream's thread ends when its client goes away or the daemon stops.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{RecvTimeoutError, Sender, TrySendError};
use serde_json::json;
use tiny_http::{Header, Method, Request, Response, Server};

use super::hub::Hub;
use super::tune::{parse_pairs, Tuner};
use super::{ConsoleSpec, Listen};
use crate::mpc::threaded::Retune;

/// How long a stream gathers messages before it writes them (the page redraws at about
/// this rate).
const BATCH: Duration = Duration::from_millis(50);

/// Requests handled at once.
pub const MAX_REQUESTS: usize = 64;

const PAGE: &str = include_str!("page.html");
const UPLOT_JS: &str = include_str!("assets/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("assets/uPlot.min.css");

/// What the request threads share.
struct Context {
    hub: Arc<Hub>,
    tuner: Mutex<Tuner>,
    token: Option<String>,
    tune_tx: Option<Sender<Retune>>,
    stop: Arc<AtomicBool>,
    busy: AtomicUsize,
    /// Static facts for the page: the configuration's path, the task, the plant.
    about: serde_json::Value,
}

/// A running console; dropping it stops the server and its streams.
pub struct Console {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    server: Arc<Server>,
    unix_path: Option<std::path::PathBuf>,
}

impl Drop for Console {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.server.unblock();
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
    let (server, unix_path) = match &spec.listen {
        Listen::Tcp(a) => (
            Server::http(a).map_err(|e| format!("{}: {e}", spec.listen))?,
            None,
        ),
        Listen::Unix(p) => {
            // A socket left by a run that was killed would make bind fail.
            if std::fs::symlink_metadata(p).is_ok_and(|m| {
                use std::os::unix::fs::FileTypeExt;
                m.file_type().is_socket()
            }) {
                let _ = std::fs::remove_file(p);
            }
            let s = Server::http_unix(p).map_err(|e| format!("{}: {e}", spec.listen))?;
            (s, Some(p.clone()))
        }
    };
    let server = Arc::new(server);
    let stop = Arc::new(AtomicBool::new(false));
    let ctx = Arc::new(Context {
        hub,
        tuner: Mutex::new(tuner),
        token,
        tune_tx,
        stop: stop.clone(),
        busy: AtomicUsize::new(0),
        about,
    });
    let theirs = server.clone();
    let thread = std::thread::Builder::new()
        .name("evompc-console".into())
        .spawn(move || accept(&theirs, &ctx))
        .map_err(|e| format!("console thread: {e}"))?;
    Ok(Console {
        stop,
        thread: Some(thread),
        server,
        unix_path,
    })
}

fn accept(server: &Server, ctx: &Arc<Context>) {
    while !ctx.stop.load(Ordering::Relaxed) {
        let req = match server.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(r)) => r,
            Ok(None) => continue,
            Err(_) => break,
        };
        if ctx.busy.fetch_add(1, Ordering::AcqRel) >= MAX_REQUESTS {
            ctx.busy.fetch_sub(1, Ordering::AcqRel);
            let _ = req.respond(text(503, "busy: too many requests at once"));
            continue;
        }
        let c = ctx.clone();
        let spawned = std::thread::Builder::new()
            .name("evompc-console-req".into())
            .spawn(move || {
                handle(&c, req);
                c.busy.fetch_sub(1, Ordering::AcqRel);
            });
        if spawned.is_err() {
            ctx.busy.fetch_sub(1, Ordering::AcqRel);
        }
    }
}

fn header(name: &str, value: &str) -> Header {
    Header::from_bytes(name.as_bytes(), value.as_bytes()).expect("ASCII header")
}

fn text(code: u16, body: &str) -> Response<std::io::Cursor<Vec<u8>>> {
    Response::from_string(body)
        .with_status_code(code)
        .with_header(header("Content-Type", "text/plain; charset=utf-8"))
}

fn json_response(code: u16, v: &serde_json::Value) -> Response<std::io::Cursor<Vec<u8>>> {
    Response::from_string(serde_json::to_string_pretty(v).unwrap_or_default())
        .with_status_code(code)
        .with_header(header("Content-Type", "application/json"))
        .with_header(header("Cache-Control", "no-store"))
}

fn handle(ctx: &Context, mut req: Request) {
    let path = req.url().split('?').next().unwrap_or("").to_string();
    let r = match (req.method(), path.as_str()) {
        (Method::Get, "/") => Response::from_string(PAGE)
            .with_header(header("Content-Type", "text/html; charset=utf-8")),
        (Method::Get, "/uPlot.js") => Response::from_string(UPLOT_JS)
            .with_header(header("Content-Type", "application/javascript")),
        (Method::Get, "/uPlot.css") => {
            Response::from_string(UPLOT_CSS).with_header(header("Content-Type", "text/css"))
        }
        (Method::Get, "/events") => return stream(ctx, req),
        (Method::Get, "/stats") => json_response(200, &ctx.hub.stats()),
        (Method::Get, "/schema") => {
            let (limits, values) = match ctx.tuner.lock() {
                Ok(t) => (t.limits().to_vec(), t.values()),
                Err(_) => (Vec::new(), Vec::new()),
            };
            let tunable: Vec<_> = limits
                .iter()
                .map(|l| {
                    let v = values.iter().find(|(k, _)| *k == l.key).map(|p| p.1);
                    json!({"key": l.key, "min": l.min, "max": l.max, "value": v})
                })
                .collect();
            json_response(
                200,
                &json!({
                    "columns": ctx.hub.columns(),
                    "about": ctx.about,
                    "tunable": tunable,
                    "tuning": if ctx.token.is_some() && ctx.tune_tx.is_some() { "token" } else { "read-only" },
                }),
            )
        }
        (Method::Get, "/config") => match ctx.tuner.lock() {
            Ok(t) => Response::from_string(t.text())
                .with_header(header("Content-Type", "application/toml; charset=utf-8")),
            Err(_) => text(500, "the tuner is unavailable"),
        },
        (Method::Post, "/tune") => {
            let (code, v) = tune(ctx, &mut req);
            json_response(code, &v)
        }
        (
            _,
            "/" | "/events" | "/stats" | "/schema" | "/config" | "/tune" | "/uPlot.js"
            | "/uPlot.css",
        ) => text(405, "method not allowed"),
        _ => text(404, "not found"),
    };
    let _ = req.respond(r);
}

/// `POST /tune`: the token, then every change validated as the file, then the hand-over.
fn tune(ctx: &Context, req: &mut Request) -> (u16, serde_json::Value) {
    let refuse = |code: u16, why: &str| (code, json!({"error": why}));
    let Some(token) = &ctx.token else {
        return refuse(
            403,
            "the console is read-only: tuning needs [console] token_file (docs/console.md)",
        );
    };
    let given = req
        .headers()
        .iter()
        .find(|h| h.field.equiv("Authorization"))
        .map(|h| h.value.as_str().trim().to_string())
        .unwrap_or_default();
    let given = given.strip_prefix("Bearer ").unwrap_or("");
    if !same(given.as_bytes(), token.as_bytes()) {
        tracing::warn!("console: a tuning with a wrong or missing token was refused");
        return refuse(401, "wrong or missing token (Authorization: Bearer …)");
    }
    let Some(tx) = &ctx.tune_tx else {
        return refuse(409, "tuning needs controller.kind = \"mpc\"");
    };
    let mut body = String::new();
    let mut reader: &mut dyn std::io::Read = req.as_reader();
    if std::io::Read::read_to_string(&mut std::io::Read::take(&mut reader, 64 << 10), &mut body)
        .is_err()
    {
        return refuse(400, "the body must be text (KEY=VALUE lines)");
    }
    let pairs = match parse_pairs(&body) {
        Ok(p) => p,
        Err(e) => return refuse(400, &e.0),
    };
    let Ok(mut tuner) = ctx.tuner.lock() else {
        return refuse(500, "the tuner is unavailable");
    };
    let proposal = match tuner.propose(&pairs) {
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
    let revision = tuner.commit(proposal.text);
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

/// `GET /events`: Server-Sent Events, written and flushed one by one on this thread.
fn stream(ctx: &Context, req: Request) {
    let Some(rx) = ctx.hub.subscribe() else {
        let _ = req.respond(text(
            503,
            "too many streaming clients ([console] max_clients)",
        ));
        return;
    };
    let mut w = std::io::BufWriter::with_capacity(64 << 10, req.into_writer());
    let head = "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\n\
                Connection: close\r\nX-Accel-Buffering: no\r\n\r\n";
    let columns = json!(ctx.hub.columns()).to_string();
    if w.write_all(head.as_bytes())
        .and_then(|()| write!(w, "event: schema\ndata: {columns}\n\n"))
        .and_then(|()| w.flush())
        .is_err()
    {
        return;
    }
    loop {
        match rx.recv_timeout(Duration::from_millis(500)) {
            Ok(msg) => {
                // Everything that arrives within BATCH goes out in one write: 20 writes a
                // second per client instead of one per message keeps the kernel's share
                // (socket writes, wake-ups) small beside the servo.
                let until = std::time::Instant::now() + BATCH;
                let mut ok = w.write_all(msg.as_bytes()).is_ok();
                while ok {
                    let left = until.saturating_duration_since(std::time::Instant::now());
                    match rx.recv_timeout(left) {
                        Ok(more) => ok = w.write_all(more.as_bytes()).is_ok(),
                        Err(_) => break,
                    }
                }
                if !ok || w.flush().is_err() {
                    return;
                }
            }
            Err(RecvTimeoutError::Timeout) => {
                if ctx.stop.load(Ordering::Relaxed)
                    || w.write_all(b": keep-alive\n\n")
                        .and_then(|()| w.flush())
                        .is_err()
                {
                    return;
                }
            }
            Err(RecvTimeoutError::Disconnected) => return,
        }
    }
}
