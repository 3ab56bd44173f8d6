//! What each request gets: the page and its assets, `/stats`, `/schema`, `/config`,
//! `POST /tune` and the event stream.

use super::conn::{Conn, Phase};
use super::{json, limit, parse_pairs, Context, TrySendError, PAGE, UPLOT_CSS, UPLOT_JS};

pub(super) fn answer(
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
            if let Err(wait) = ctx.tune_limit.take(c.client, std::time::Instant::now()) {
                let v = json!({"error": format!(
                    "too many tunings from this client: at most {} a second (after a burst of {}); try again in {:.1} s",
                    limit::TUNE_RATE, limit::TUNE_BURST, wait
                )});
                return c.json(429, &v);
            }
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
pub(super) fn tune(ctx: &mut Context, auth: Option<&str>, body: &[u8]) -> (u16, serde_json::Value) {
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
pub(super) fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// `GET /events`: Server-Sent Events, batched by [`tend`].
pub(super) fn stream(c: &mut Conn, ctx: &Context) {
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
