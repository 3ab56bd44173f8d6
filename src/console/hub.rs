//! The hub between the logger thread and the console's clients: the streaming clients'
//! queues, the latest statistics, and the tuning state that `/stats` shows.
//!
//! Invariant: the logger's side ([`Hub::row`], [`Hub::publish`], [`Hub::event`]) never
//! waits: it takes the clients' list with `try_lock` and queues with `try_send`; a full
//! queue drops the message and counts it, a closed one removes its client.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use serde_json::{json, Value};

use crate::telemetry::Row;

/// Messages a client may fall behind by before the newest are dropped for it.
pub const CLIENT_QUEUE: usize = 512;

/// One change of a retuning: a key, its old and its new value.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Change {
    /// Dotted key.
    pub key: String,
    /// Value before.
    pub old: f64,
    /// Value after.
    pub new: f64,
}

/// A retuning the console accepted: pending until the optimizer takes it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Revision {
    /// Its number (1, 2, …).
    pub revision: u32,
    /// The changes.
    pub changes: Vec<Change>,
    /// When the optimizer took it: boundary time (s), or none while pending.
    pub applied_t: Option<f64>,
}

#[derive(Debug, Default)]
struct Tuning {
    /// Every tunable key with its value now (the last accepted revision's).
    values: Vec<(String, f64)>,
    history: Vec<Revision>,
}

/// What the logger feeds and the clients read.
#[derive(Debug)]
pub struct Hub {
    columns: Vec<String>,
    clients: Mutex<Vec<Sender<Arc<str>>>>,
    max_clients: usize,
    /// Messages dropped for clients that did not keep up.
    dropped: AtomicU64,
    /// Messages not offered at all because a client was being added at that instant.
    skipped: AtomicU64,
    served: AtomicU64,
    refused: AtomicU64,
    stats: Mutex<Arc<str>>,
    tuning: Mutex<Tuning>,
}

impl Hub {
    /// A hub for rows of `columns`, serving at most `max_clients` streams; `tunable` are
    /// the tunable keys with their values in the file.
    pub fn new(columns: Vec<String>, max_clients: usize, tunable: Vec<(String, f64)>) -> Self {
        Hub {
            columns,
            clients: Mutex::new(Vec::with_capacity(max_clients)),
            max_clients,
            dropped: AtomicU64::new(0),
            skipped: AtomicU64::new(0),
            served: AtomicU64::new(0),
            refused: AtomicU64::new(0),
            stats: Mutex::new(Arc::from("{}")),
            tuning: Mutex::new(Tuning {
                values: tunable,
                history: Vec::new(),
            }),
        }
    }

    /// The telemetry's columns.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// The server closed a connection at accept: it had as many open as it takes.
    pub fn refused_connection(&self) {
        self.refused.fetch_add(1, Ordering::Relaxed);
    }

    /// A new streaming client, or none when `max_clients` are connected.
    pub fn subscribe(&self) -> Option<Receiver<Arc<str>>> {
        let mut clients = self.clients.lock().ok()?;
        if clients.len() >= self.max_clients {
            return None;
        }
        let (tx, rx) = crossbeam_channel::bounded(CLIENT_QUEUE);
        clients.push(tx);
        self.served.fetch_add(1, Ordering::Relaxed);
        Some(rx)
    }

    /// Offers one Server-Sent Event to every client (logger thread; never waits).
    pub fn event(&self, name: &str, data: &str) {
        let Ok(mut clients) = self.clients.try_lock() else {
            self.skipped.fetch_add(1, Ordering::Relaxed);
            return;
        };
        if clients.is_empty() {
            return;
        }
        let msg: Arc<str> = Arc::from(format!("event: {name}\ndata: {data}\n\n"));
        clients.retain(|c| match c.try_send(msg.clone()) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        });
    }

    /// Offers a telemetry row (a JSON array in the columns' order).
    pub fn row(&self, row: &Row) {
        if self
            .clients
            .try_lock()
            .map(|c| c.is_empty())
            .unwrap_or(false)
        {
            return;
        }
        // JSON has no NaN: a value not yet defined (α before the first plan) is null.
        let values: Vec<Value> = row
            .as_slice()
            .iter()
            .map(|v| if v.is_finite() { json!(v) } else { Value::Null })
            .collect();
        self.event("row", &Value::Array(values).to_string());
    }

    /// The statistics as they stand (logger thread; skipped if a reader holds them).
    pub fn publish(&self, stats: &Value) {
        if let Ok(mut s) = self.stats.try_lock() {
            *s = Arc::from(stats.to_string());
        }
    }

    /// The last statistics published, with the console's own figures and the tuning.
    pub fn stats(&self) -> Value {
        let text = self
            .stats
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|_| Arc::from("{}"));
        let mut v: Value = serde_json::from_str(&text).unwrap_or_else(|_| json!({}));
        let clients = self.clients.lock().map(|c| c.len()).unwrap_or(0);
        v["console"] = json!({
            "clients": clients,
            "streams_served": self.served.load(Ordering::Relaxed),
            "connections_refused": self.refused.load(Ordering::Relaxed),
            "messages_dropped": self.dropped.load(Ordering::Relaxed),
            "messages_skipped": self.skipped.load(Ordering::Relaxed),
        });
        if let Ok(t) = self.tuning.lock() {
            let values: serde_json::Map<String, Value> = t
                .values
                .iter()
                .map(|(k, v)| (k.clone(), json!(v)))
                .collect();
            let applied = t
                .history
                .iter()
                .rev()
                .find(|r| r.applied_t.is_some())
                .map(|r| r.revision)
                .unwrap_or(0);
            v["tuning"] = json!({
                "revision": t.history.last().map(|r| r.revision).unwrap_or(0),
                "applied_revision": applied,
                "values": values,
                "history": t.history,
            });
        }
        v
    }

    /// A retuning accepted by the console, pending until the optimizer takes it.
    pub fn accepted(&self, revision: u32, changes: Vec<Change>) {
        if let Ok(mut t) = self.tuning.lock() {
            for c in &changes {
                match t.values.iter_mut().find(|(k, _)| *k == c.key) {
                    Some(slot) => slot.1 = c.new,
                    None => t.values.push((c.key.clone(), c.new)),
                }
            }
            t.history.push(Revision {
                revision,
                changes,
                applied_t: None,
            });
        }
    }

    /// The optimizer took `revision` at the boundary at `t`; returns its changes.
    pub fn applied(&self, revision: u32, t: f64) -> Vec<Change> {
        let Ok(mut tuning) = self.tuning.lock() else {
            return Vec::new();
        };
        match tuning.history.iter_mut().find(|r| r.revision == revision) {
            Some(r) => {
                r.applied_t = Some(t);
                r.changes.clone()
            }
            None => Vec::new(),
        }
    }

    /// Messages dropped for clients that fell behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_that_never_reads_loses_the_newest_messages_and_blocks_nothing() {
        let hub = Hub::new(vec!["t".into(), "x".into()], 2, Vec::new());
        let stalled = hub.subscribe().unwrap();
        let reader = hub.subscribe().unwrap();
        assert!(hub.subscribe().is_none(), "max_clients");
        let mut row = Row::default();
        row.push(0.0);
        row.push(f64::NAN);
        for i in 0..(CLIENT_QUEUE + 100) {
            hub.row(&row);
            if i % 2 == 0 {
                while reader.try_recv().is_ok() {}
            }
        }
        assert_eq!(stalled.len(), CLIENT_QUEUE);
        assert_eq!(hub.dropped(), 100);
        assert_eq!(
            stalled.recv().unwrap().as_ref(),
            "event: row\ndata: [0.0,null]\n\n"
        );
        drop(stalled);
        hub.row(&row);
        assert!(
            hub.subscribe().is_some(),
            "a gone client's place is free again"
        );
    }
}
