//! The tuning endpoint's rate limit: a token bucket per client address (a Unix socket's
//! clients share one), so that a client posting tunings as fast as it can gets 429 past
//! [`TUNE_BURST`] and [`TUNE_RATE`] a second, and its flood cannot reach the optimizer's
//! intervals (and through them the servo's figures).

use std::collections::HashMap;
use std::net::IpAddr;
use std::time::Instant;

/// Tunings a client may post at once.
pub const TUNE_BURST: f64 = 10.0;
/// Tunings a second a client may post in the long run.
pub const TUNE_RATE: f64 = 4.0;
/// Clients remembered; past it the ones whose bucket has refilled are forgotten.
const MAX_CLIENTS: usize = 256;

/// Who posts: a TCP peer's address, or `None` for the Unix socket.
pub(super) type Client = Option<IpAddr>;

#[derive(Debug, Default)]
pub(super) struct TuneLimit {
    buckets: HashMap<Client, (f64, Instant)>,
}

impl TuneLimit {
    /// Takes one tuning from `client`'s bucket: `Err(seconds)` until the next one is
    /// allowed when it is empty.
    pub(super) fn take(&mut self, client: Client, now: Instant) -> Result<(), f64> {
        if self.buckets.len() >= MAX_CLIENTS {
            self.buckets.retain(|_, (tokens, at)| {
                *tokens + now.duration_since(*at).as_secs_f64() * TUNE_RATE < TUNE_BURST
            });
        }
        let (tokens, at) = self.buckets.entry(client).or_insert((TUNE_BURST, now));
        *tokens = (*tokens + now.duration_since(*at).as_secs_f64() * TUNE_RATE).min(TUNE_BURST);
        *at = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err((1.0 - *tokens) / TUNE_RATE)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_burst_passes_then_the_rate_holds_per_client() {
        let mut l = TuneLimit::default();
        let t0 = Instant::now();
        let a: Client = Some("10.0.0.1".parse().unwrap());
        for _ in 0..10 {
            assert!(l.take(a, t0).is_ok());
        }
        let wait = l.take(a, t0).unwrap_err();
        assert!((wait - 0.25).abs() < 1e-9, "{wait}");
        // Another client is not held by the first one's flood.
        assert!(l.take(None, t0).is_ok());
        assert!(l.take(a, t0 + Duration::from_millis(250)).is_ok());
        assert!(l.take(a, t0 + Duration::from_millis(250)).is_err());
    }
}
