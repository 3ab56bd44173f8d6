//! `[console]`, validated: where the console listens, who may tune and which keys.
//!
//! The console itself ([`crate::console`]) is runtime; this is what the file says about
//! it, so that config needs nothing above it.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;

use toml::Spanned;

use super::{ConfigError, Source};

/// Where the console listens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Listen {
    /// A TCP address.
    Tcp(SocketAddr),
    /// A Unix socket path.
    Unix(PathBuf),
}

impl std::fmt::Display for Listen {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Listen::Tcp(a) => write!(f, "http://{a}/"),
            Listen::Unix(p) => write!(f, "unix:{}", p.display()),
        }
    }
}

/// A key that may be tuned at run time, with the limits the file sets.
#[derive(Debug, Clone, PartialEq)]
pub struct TuneLimit {
    /// Dotted key (`mpc.track[0].weight`).
    pub key: String,
    /// Lowest value allowed.
    pub min: f64,
    /// Highest value allowed.
    pub max: f64,
}

/// A validated `[console]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ConsoleSpec {
    /// Where to listen.
    pub listen: Listen,
    /// The token file tuning needs (read-only without one).
    pub token_file: Option<PathBuf>,
    /// Most streaming clients at once.
    pub max_clients: usize,
    /// The keys that may be tuned.
    pub tune: Vec<TuneLimit>,
    /// How long it stays up after the stop (s).
    pub linger: f64,
}

/// The keys that can change while the daemon runs, as patterns (`N` an index): the
/// cost's numbers, σ, the generation cap and the hand-over margin. Everything else
/// shapes buffers, threads or the servo and needs a restart.
pub const TUNABLE: &[&str] = &[
    "mpc.track[N].weight",
    "mpc.track[N].reference",
    "mpc.increment[N].weight",
    "mpc.penalty[N].weight",
    "mpc.ea.sigma",
    "mpc.deadline_margin",
    "daemon.max_generations",
];

/// Whether `key` is one of [`TUNABLE`].
pub fn is_tunable(key: &str) -> bool {
    TUNABLE.iter().any(|p| matches_pattern(p, key))
}

fn matches_pattern(pattern: &str, key: &str) -> bool {
    let Some((head, tail)) = pattern.split_once("[N]") else {
        return pattern == key;
    };
    let Some(rest) = key.strip_prefix(head).and_then(|r| r.strip_prefix('[')) else {
        return false;
    };
    let Some((index, after)) = rest.split_once(']') else {
        return false;
    };
    !index.is_empty() && index.bytes().all(|b| b.is_ascii_digit()) && after == tail
}

/// The number the file gives at `key`, if it gives one.
pub(crate) fn value_at(src: &Source<'_>, key: &str) -> Option<f64> {
    if !src.has(key) {
        return None;
    }
    let span = src.span_of(key)?;
    let text = src.text.get(span)?;
    let v: toml::Value = toml::from_str(&format!("v = {text}"))
        .ok()
        .and_then(|t: toml::Table| t.get("v").cloned())?;
    match v {
        toml::Value::Float(f) => Some(f),
        toml::Value::Integer(i) => Some(i as f64),
        _ => None,
    }
}

/// Where `text` says to listen: a Unix socket path (starting with `/` or `.`) or
/// `host:port`, which must be loopback unless `remote`.
pub fn parse_listen(text: &str, remote: bool) -> Result<Listen, String> {
    let text = text.trim();
    if text.starts_with('/') || text.starts_with('.') {
        return Ok(Listen::Unix(PathBuf::from(text)));
    }
    let addr = text
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .ok_or("must be host:port (127.0.0.1:8642) or a Unix socket path starting with / or .")?;
    if !addr.ip().is_loopback() && !remote {
        return Err(format!(
            "{addr} is not a loopback address, so the console would be reachable from the \
             network; set remote = true in [console] to allow that (tuning still needs the token)"
        ));
    }
    Ok(Listen::Tcp(addr))
}

/// Most streaming clients a console serves at once.
pub const MAX_CLIENTS: u32 = 256;

/// Validates `[console]` against the rest of the file.
pub(crate) fn spec(
    raw: &Spanned<super::raw::RawConsole>,
    src: &Source<'_>,
) -> Result<ConsoleSpec, ConfigError> {
    let r = raw.get_ref();
    let listen = parse_listen(r.listen.get_ref(), r.remote)
        .map_err(|e| src.at(&r.listen, "console.listen", e))?;
    let max_clients = match &r.max_clients {
        None => 32,
        Some(m) if (1..=MAX_CLIENTS).contains(m.get_ref()) => *m.get_ref() as usize,
        Some(m) => {
            return Err(src.at(
                m,
                "console.max_clients",
                format!("must be in 1..={MAX_CLIENTS}"),
            ))
        }
    };
    let linger = match &r.linger {
        None => 1.0,
        Some(l) if (0.0..=30.0).contains(l.get_ref()) => *l.get_ref(),
        Some(l) => return Err(src.at(l, "console.linger", "must be in [0, 30] s")),
    };
    let mut tune = Vec::new();
    for (key, limits) in r.tune.iter().flatten() {
        let at = format!("console.tune.\"{key}\"");
        let err = |msg: String| src.at(limits, &at, msg);
        if !is_tunable(key) {
            return Err(err(format!(
                "`{key}` cannot change while the daemon runs; the tunable keys are {}",
                TUNABLE.join(", ")
            )));
        }
        let [lo, hi] = [limits.get_ref()[0].0, limits.get_ref()[1].0];
        if lo >= hi {
            return Err(err(format!(
                "needs [min, max] with min < max, got [{lo}, {hi}]"
            )));
        }
        let Some(now) = value_at(src, key) else {
            return Err(err(format!(
                "`{key}` is not a number in this file; give it its starting value to tune it"
            )));
        };
        if !(lo..=hi).contains(&now) {
            return Err(err(format!(
                "the file's {key} = {now} is outside [{lo}, {hi}]"
            )));
        }
        tune.push(TuneLimit {
            key: key.clone(),
            min: lo,
            max: hi,
        });
    }
    Ok(ConsoleSpec {
        listen,
        token_file: r.token_file.as_ref().map(|t| PathBuf::from(t.get_ref())),
        max_clients,
        tune,
        linger,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_match_indices_only() {
        assert!(is_tunable("mpc.track[0].weight"));
        assert!(is_tunable("mpc.track[12].reference"));
        assert!(is_tunable("mpc.ea.sigma"));
        assert!(!is_tunable("mpc.track[].weight"));
        assert!(!is_tunable("mpc.track[x].weight"));
        assert!(!is_tunable("mpc.track[0].output"));
        assert!(!is_tunable("mpc.interval"));
        assert!(!is_tunable("timing.servo_period"));
    }
}
