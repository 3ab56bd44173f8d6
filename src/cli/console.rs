//! `evompc status` and `evompc tune`: a running daemon's console, from the terminal.

use anyhow::Context;

use super::args::TuneArgs;
use crate::config::plants::Registry;
use crate::config::Config;

/// `evompc status`: `/schema` and `/stats` of a running console, as a few lines.
pub(super) fn status(connect: &str) -> anyhow::Result<u8> {
    use crate::console::client::{parse_address, request};
    let to = parse_address(connect).map_err(anyhow::Error::msg)?;
    let get = |path: &str| -> anyhow::Result<serde_json::Value> {
        let r = request(&to, "GET", path, None, "").map_err(anyhow::Error::msg)?;
        anyhow::ensure!(r.status == 200, "{to}{path}: HTTP {}: {}", r.status, r.body);
        Ok(serde_json::from_str(&r.body)?)
    };
    let schema = get("/schema")?;
    let s = get("/stats")?;
    out!("{}", status_text(&to.to_string(), &schema, &s));
    Ok(0)
}

/// The status lines of a console's `/schema` and `/stats`.
pub fn status_text(at: &str, schema: &serde_json::Value, s: &serde_json::Value) -> String {
    let f = |v: &serde_json::Value| v.as_f64().map(|x| format!("{x:.1}")).unwrap_or("–".into());
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or(0);
    let a = &schema["about"];
    let state = match s["stop"]["reason"].as_str() {
        Some(r) => format!("stopped: {r}"),
        None if n(&s["servo"]["ticks"]) > 0 => "running".into(),
        None => "starting".into(),
    };
    let (sv, o, m) = (&s["servo"], &s["optimizer"], &s["misses"]);
    let mut out = format!(
        "{at}: {} (plant {}), {state}, t = {} s, {} rows
",
        a["config"].as_str().unwrap_or("?"),
        a["plant"].as_str().unwrap_or("?"),
        f(&s["last_row_t"]),
        n(&s["telemetry_rows"]),
    );
    out += &format!(
        "servo: {} ticks, wake p99 {} µs, tick p99 {} µs, {} overruns
",
        n(&sv["ticks"]),
        f(&sv["wake_latency_us"]["p99"]),
        f(&sv["tick_us"]["p99"]),
        n(&sv["overruns"])
    );
    out += &format!(
        "optimizer: {}/{} plans on time, generations/interval median {}, slack min {} µs
",
        n(&o["plans_on_time"]),
        n(&o["plans"]),
        n(&o["generations_per_interval"]["median"]),
        f(&o["slack_at_handover_us"]["min"])
    );
    out += &format!(
        "misses: {} ({} late, {} busy, {} exhausted, {} overruns); faults {}, reconnects {}, events dropped {}
",
        n(&m["total"]),
        n(&m["late_plan"]),
        n(&m["optimizer_busy"]),
        n(&m["plan_exhausted"]),
        n(&m["overrun"]),
        n(&s["driver_faults"]),
        n(&s["reconnects"]),
        n(&s["events_dropped"])
    );
    let t = &s["tuning"];
    let values: Vec<String> = t["values"]
        .as_object()
        .map(|o| o.iter().map(|(k, v)| format!("{k} = {v}")).collect())
        .unwrap_or_default();
    out += &format!(
        "tuning ({}): revision {} in force{}
",
        schema["tuning"].as_str().unwrap_or("?"),
        n(&t["applied_revision"]),
        if values.is_empty() {
            String::new()
        } else {
            format!(": {}", values.join(", "))
        }
    );
    out += &format!(
        "console: {} clients, {} messages dropped for slow clients
",
        n(&s["console"]["clients"]),
        n(&s["console"]["messages_dropped"])
    );
    out
}

/// `evompc tune`.
pub(super) fn tune(a: TuneArgs, plants: &Registry) -> anyhow::Result<u8> {
    tune_with(
        &a.connect,
        a.token_file.as_deref(),
        a.save.as_deref(),
        &a.changes,
        plants,
    )
}

/// The changes to `POST /tune`, or `--save` of `GET /config`.
fn tune_with(
    connect: &str,
    token_file: Option<&std::path::Path>,
    save: Option<&std::path::Path>,
    changes: &[String],
    plants: &Registry,
) -> anyhow::Result<u8> {
    use crate::console::client::{parse_address, request};
    let to = parse_address(connect).map_err(anyhow::Error::msg)?;
    if !changes.is_empty() {
        let token = match token_file {
            Some(p) => std::fs::read_to_string(p)
                .with_context(|| format!("reading {}", p.display()))?
                .trim()
                .to_string(),
            None => std::env::var("EVOMPC_CONSOLE_TOKEN").unwrap_or_default(),
        };
        if token.is_empty() {
            anyhow::bail!(
                "no token: give --token-file FILE (the daemon's [console] token_file) or set \
                 EVOMPC_CONSOLE_TOKEN; nothing was sent"
            );
        }
        // A read-only console refuses every change: say so instead of its 401.
        if let Ok(r) = request(&to, "GET", "/schema", None, "") {
            let v: serde_json::Value = serde_json::from_str(&r.body).unwrap_or_default();
            if r.status == 200 && v["tuning"].as_str().is_some_and(|t| t != "token") {
                anyhow::bail!(
                    "the console at {connect} is read-only (its configuration has no [console] \
                     token_file); nothing was sent"
                );
            }
        }
        let r = request(&to, "POST", "/tune", Some(&token), &changes.join("\n"))
            .map_err(anyhow::Error::msg)?;
        let v: serde_json::Value = serde_json::from_str(&r.body).unwrap_or_default();
        if r.status != 200 {
            let why = v["error"].as_str().unwrap_or(&r.body).to_string();
            anyhow::bail!("refused (HTTP {}): {why}", r.status);
        }
        for c in v["changes"].as_array().into_iter().flatten() {
            let num = |v: &serde_json::Value| v.as_f64().map(|x| x.to_string()).unwrap_or_default();
            outln!(
                "{}: {} -> {} (revision {}, from the next interval)",
                c["key"].as_str().unwrap_or("?"),
                num(&c["old"]),
                num(&c["new"]),
                v["revision"]
            );
        }
    }
    if let Some(path) = save {
        let r = request(&to, "GET", "/config", None, "").map_err(anyhow::Error::msg)?;
        anyhow::ensure!(r.status == 200, "{to}/config: HTTP {}", r.status);
        // What is saved is a configuration this program accepts as it is.
        Config::parse_with(&r.body, path, plants)?;
        // Whole or not at all: written beside the target, then renamed over it.
        let tmp = path.with_extension("toml.tmp");
        std::fs::write(&tmp, r.body.as_bytes())
            .and_then(|()| std::fs::rename(&tmp, path))
            .with_context(|| format!("writing {}", path.display()))?;
        outln!("saved {}", path.display());
    }
    Ok(0)
}
