//! `evompc misses`: a deadline-miss log (`[daemon] deadline_log`, JSON lines) read back
//! for tuning: counts per kind and per phase, the worst cases, lateness histograms, and
//! what the figures point to changing.
//!
//! Invariant: the summary is a pure function of the file's records; a line that is not
//! a record (a torn last line after a crash) is counted and skipped, never fatal.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

use serde_json::Value;

use crate::figure::{Figure, Panel, Series, Stroke};

/// Where a miss came from.
pub const PHASES: [&str; 5] = ["wake", "read", "compute", "write", "plan"];

/// Lateness histogram bucket upper bounds (µs); the last bucket is open.
pub const BUCKETS_US: [f64; 8] = [50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0];

/// One miss, as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Miss {
    /// Time in the run (s).
    pub t: f64,
    /// `overrun`, `late_plan`, `optimizer_busy`, `plan_exhausted`.
    pub kind: String,
    /// One of [`PHASES`].
    pub phase: &'static str,
    /// How late (µs), where the record says.
    pub lateness_us: Option<f64>,
    /// The MPC interval it fell in.
    pub interval: Option<u64>,
    /// Generations the plan had, for plan misses.
    pub generations: Option<u64>,
}

/// A whole log, summarised.
#[derive(Debug, Default)]
pub struct Summary {
    /// T_servo (µs), from the log's start record (logs of older runs have none).
    pub servo_period_us: Option<f64>,
    /// Every miss, in file order.
    pub misses: Vec<Miss>,
    /// Records of other kinds (faults, reconnects, fallbacks, tunings), by kind.
    pub events: BTreeMap<String, u64>,
    /// Lines that were not records.
    pub unreadable: u64,
    /// The real-time settings the run asked for (the start record's `settings`; null in
    /// logs of older runs).
    pub settings: Value,
}

/// The phase an overrun is charged to: the previous tick's slowest phase if that phase
/// alone took a good part of the period, else the wake-up itself (the thread ran late).
fn overrun_phase(r: &Value, period_us: Option<f64>) -> &'static str {
    let f = |k: &str| r[k].as_f64().unwrap_or(0.0);
    let threshold = period_us.map_or(f("lateness_us").max(1.0), |p| 0.5 * p);
    phase_of(f("read_us"), f("compute_us"), f("write_us"), threshold)
}

/// The phase to blame for an overrun whose tick before took `read`, `compute` and
/// `write` µs: the slowest if it alone took `threshold` µs (half the servo period), else
/// the wake-up. The daemon's log and this reader use the one rule, so a 1 µs read is
/// never called the cause.
pub fn phase_of(read: f64, compute: f64, write: f64, threshold: f64) -> &'static str {
    let worst = read.max(compute).max(write);
    if worst < threshold {
        "wake"
    } else if worst == read {
        "read"
    } else if worst == compute {
        "compute"
    } else {
        "write"
    }
}

/// Reads the log's text.
pub fn summarise(text: &str) -> Summary {
    let mut s = Summary::default();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let Ok(r) = serde_json::from_str::<Value>(line) else {
            s.unreadable += 1;
            continue;
        };
        let kind = r["kind"].as_str().unwrap_or("").to_string();
        let phase = match kind.as_str() {
            "start" => {
                s.servo_period_us = r["servo_period_us"].as_f64();
                s.settings = r["settings"].clone();
                continue;
            }
            "overrun" => overrun_phase(&r, s.servo_period_us),
            "late_plan" | "optimizer_busy" | "plan_exhausted" => "plan",
            "" => {
                s.unreadable += 1;
                continue;
            }
            _ => {
                *s.events.entry(kind).or_default() += 1;
                continue;
            }
        };
        s.misses.push(Miss {
            t: r["t"].as_f64().unwrap_or(f64::NAN),
            kind,
            phase,
            lateness_us: r["lateness_us"].as_f64(),
            interval: r["interval"].as_u64(),
            generations: r["generations"].as_u64(),
        });
    }
    s
}

impl Summary {
    /// Misses per kind.
    pub fn per_kind(&self) -> BTreeMap<&str, u64> {
        let mut m = BTreeMap::new();
        for x in &self.misses {
            *m.entry(x.kind.as_str()).or_default() += 1;
        }
        m
    }

    /// Misses per phase, in [`PHASES`] order.
    pub fn per_phase(&self) -> Vec<(&'static str, u64)> {
        PHASES
            .iter()
            .map(|p| {
                (
                    *p,
                    self.misses.iter().filter(|m| m.phase == *p).count() as u64,
                )
            })
            .collect()
    }

    /// Counts per [`BUCKETS_US`] bucket (one more for the open end) of a phase.
    pub fn histogram(&self, phase: &str) -> Vec<u64> {
        let mut h = vec![0; BUCKETS_US.len() + 1];
        for l in self
            .misses
            .iter()
            .filter(|m| m.phase == phase)
            .filter_map(|m| m.lateness_us)
        {
            let i = BUCKETS_US
                .iter()
                .position(|b| l.abs() < *b)
                .unwrap_or(BUCKETS_US.len());
            h[i] += 1;
        }
        h
    }

    /// The `n` latest-by-lateness misses.
    pub fn worst(&self, n: usize) -> Vec<&Miss> {
        let mut v: Vec<&Miss> = self
            .misses
            .iter()
            .filter(|m| m.lateness_us.is_some())
            .collect();
        v.sort_by(|a, b| {
            let l = |m: &Miss| m.lateness_us.unwrap_or(0.0).abs();
            l(b).total_cmp(&l(a))
        });
        v.truncate(n);
        v
    }

    /// What the figures point to changing, one line each; empty without misses.
    pub fn advice(&self) -> Vec<String> {
        let kinds = self.per_kind();
        let phases: BTreeMap<_, _> = self.per_phase().into_iter().collect();
        let k = |name: &str| kinds.get(name).copied().unwrap_or(0);
        let mut out = Vec::new();
        if phases["wake"] > 0 {
            out.push(self.wake_advice(phases["wake"]));
        }
        if phases["read"] + phases["write"] > 0 {
            out.push(format!(
                "{} overrun(s) followed a slow driver read or write: the link is the limit. \
                 Check it with `evompc probe`, raise the baud rate, or lengthen [timing] \
                 servo_period ([driver] slow_link = \"slow-down\" picks the shortest that fits).",
                phases["read"] + phases["write"]
            ));
        }
        if phases["compute"] > 0 {
            out.push(format!(
                "{} overrun(s) followed a slow servo law: lengthen servo_period or move other \
                 work off the servo's CPU.",
                phases["compute"]
            ));
        }
        if k("late_plan") > 0 {
            out.push(self.late_plan_advice(k("late_plan")));
        }
        if k("optimizer_busy") > 0 {
            out.push(format!(
                "{} interval(s) were skipped with the optimizer still busy: it is starved of CPU \
                 or the interval is too short. Set optimizer_cpus and optimizer_priority, or \
                 lengthen T_c ([mpc] interval).",
                k("optimizer_busy")
            ));
        }
        if k("plan_exhausted") > 0 {
            out.push(format!(
                "{} sample(s) had no plan: make the horizon N_u at least twice H so a late plan's \
                 predecessor still covers them, and fix the late plans above.",
                k("plan_exhausted")
            ));
        }
        out
    }

    /// For `n` overruns that woke late: what the run did not already ask for; what it did
    /// ask for, it may not have been granted (the stats JSON's `rt` says).
    fn wake_advice(&self, n: u64) -> String {
        let set = &self.settings;
        let mut todo = Vec::new();
        let mut done = Vec::new();
        match set["servo_priority"].as_u64() {
            Some(p) if p > 0 => done.push(format!("servo_priority = {p}")),
            _ => {
                todo.push("give it [daemon] servo_priority (SCHED_FIFO, CAP_SYS_NICE)".to_string())
            }
        }
        match set["servo_cpu"].as_u64() {
            Some(c) => done.push(format!("servo_cpu = {c}")),
            None => todo.push(
                "pin it with servo_cpu to a CPU the optimizer does not use (optimizer_cpus)"
                    .to_string(),
            ),
        }
        match set["lock_memory"].as_bool() {
            Some(true) => done.push("lock_memory = true".to_string()),
            _ => todo.push("set lock_memory = true".to_string()),
        }
        todo.push(
            "on a busy machine use a PREEMPT_RT kernel or a longer [timing] servo_period"
                .to_string(),
        );
        let already = if done.is_empty() {
            String::new()
        } else {
            format!(
                " The run already asked for {}: check that it was granted (the stats \
                 JSON's rt).",
                done.join(", ")
            )
        };
        format!(
            "{n} overrun(s) woke late with a short tick: the servo thread was not scheduled \
             on time.{already} Then: {}.",
            todo.join("; ")
        )
    }

    /// For `n` late plans, with the median generations they ran.
    fn late_plan_advice(&self, n: u64) -> String {
        let mut gens: Vec<u64> = self
            .misses
            .iter()
            .filter(|m| m.kind == "late_plan")
            .filter_map(|m| m.generations)
            .collect();
        gens.sort_unstable();
        let median = gens.get(gens.len() / 2).copied();
        format!(
            "{n} plan(s) arrived after their deadline{}: raise [mpc] deadline_margin (the \
             hand-over slack), cap [daemon] max_generations, or give the optimizer its own \
             CPU (optimizer_cpus) and a real-time optimizer_priority.",
            median
                .map(|g| format!(" (median {g} generations)"))
                .unwrap_or_default()
        )
    }

    /// The summary as text.
    pub fn text(&self, name: &str) -> String {
        let mut o = String::new();
        let period = self
            .servo_period_us
            .map(|p| format!(", T_servo = {p} µs"))
            .unwrap_or_default();
        let _ = writeln!(o, "{name}: {} misses{period}", self.misses.len());
        let kinds = self.per_kind();
        if !kinds.is_empty() {
            let list: Vec<String> = kinds.iter().map(|(k, n)| format!("{k} {n}")).collect();
            let _ = writeln!(o, "per kind:  {}", list.join(", "));
            let list: Vec<String> = self
                .per_phase()
                .iter()
                .map(|(p, n)| format!("{p} {n}"))
                .collect();
            let _ = writeln!(o, "per phase: {}", list.join(", "));
        }
        if !self.events.is_empty() {
            let list: Vec<String> = self
                .events
                .iter()
                .map(|(k, n)| format!("{k} {n}"))
                .collect();
            let _ = writeln!(o, "other records: {}", list.join(", "));
        }
        if self.unreadable > 0 {
            let _ = writeln!(o, "unreadable lines skipped: {}", self.unreadable);
        }
        let worst = self.worst(5);
        if !worst.is_empty() {
            let _ = writeln!(o, "worst:");
            for m in worst {
                let _ = writeln!(
                    o,
                    "  t = {:>9.3} s  {:<15} {:<8} {:>10.1} µs late{}",
                    m.t,
                    m.kind,
                    m.phase,
                    m.lateness_us.unwrap_or(0.0),
                    m.interval
                        .map(|i| format!("  (interval {i})"))
                        .unwrap_or_default()
                );
            }
        }
        for (phase, n) in self.per_phase() {
            if n == 0 {
                continue;
            }
            let h = self.histogram(phase);
            if h.iter().all(|&c| c == 0) {
                continue;
            }
            let _ = writeln!(o, "lateness, {phase}:");
            let top = *h.iter().max().unwrap_or(&1);
            for (i, c) in h.iter().enumerate() {
                let lo = if i == 0 { 0.0 } else { BUCKETS_US[i - 1] };
                let range = match BUCKETS_US.get(i) {
                    Some(hi) => format!("{lo:>6.0}–{hi:<6.0}"),
                    None => format!("{lo:>6.0}+      "),
                };
                let bar = "#".repeat(((*c as f64 / top.max(1) as f64) * 40.0).ceil() as usize);
                let _ = writeln!(o, "  {range} µs {c:>6} {bar}");
            }
        }
        let advice = self.advice();
        if advice.is_empty() {
            let _ = writeln!(o, "no misses: nothing points to a change");
        } else {
            let _ = writeln!(o, "what to change:");
            for a in advice {
                let _ = writeln!(o, "  - {a}");
            }
        }
        o
    }

    /// Lateness against time per phase, and the histograms, as a PNG.
    pub fn plot(&self, out: &Path) -> Result<(), crate::figure::FigureError> {
        let mut over_time = Panel::new("Lateness of each miss", "t (s)", "lateness (µs)");
        let mut hist = Panel::new("Lateness histogram", "lateness up to (µs)", "misses");
        hist.log_x = true;
        for (i, (phase, n)) in self.per_phase().into_iter().enumerate() {
            if n == 0 {
                continue;
            }
            let pts: Vec<(f64, f64)> = self
                .misses
                .iter()
                .filter(|m| m.phase == phase)
                .filter_map(|m| m.lateness_us.map(|l| (m.t, l.abs())))
                .collect();
            // Each miss is an event of its own: points, never a line joining two.
            over_time = over_time.with(
                Series::line(format!("{phase} ({n})"), pts)
                    .stroked(Stroke::Points)
                    .coloured(i),
            );
            let h = self.histogram(phase);
            let mut bounds: Vec<f64> = BUCKETS_US.to_vec();
            bounds.push(2.0 * BUCKETS_US[BUCKETS_US.len() - 1]);
            let pts = bounds
                .iter()
                .zip(&h)
                .map(|(b, c)| (*b, *c as f64))
                .collect();
            // Counts per bucket: bars, not a line joining buckets.
            hist = hist.with(Series::line(phase, pts).stroked(Stroke::Bars).coloured(i));
        }
        Figure {
            title: "Deadline misses".into(),
            panels: vec![over_time, hist],
            columns: 2,
        }
        .save(out)
    }
}

/// Why `evompc misses` could not finish.
#[derive(Debug, thiserror::Error)]
pub enum MissesError {
    /// The log could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The log's path.
        path: String,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The figure could not be written.
    #[error("{path}: {message}")]
    Plot {
        /// The figure's path.
        path: String,
        /// What the plotting library said.
        message: String,
    },
}

/// `evompc misses FILE [--plot OUT]`.
pub fn run(file: &Path, plot: Option<&Path>) -> Result<String, MissesError> {
    let text = std::fs::read_to_string(file).map_err(|source| MissesError::Read {
        path: file.display().to_string(),
        source,
    })?;
    let s = summarise(&text);
    if let Some(p) = plot {
        s.plot(p).map_err(|e| MissesError::Plot {
            path: p.display().to_string(),
            message: e.message,
        })?;
    }
    Ok(s.text(&file.display().to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    const LOG: &str = r#"{"t":0.0,"kind":"start","servo_period_us":1000.0,"sample_period_us":40000.0,"interval_samples":2}
{"t":0.5,"kind":"overrun","tick":500,"sample":12,"interval":6,"lateness_us":1800.0,"missed_cycles":1,"phase":"read","read_us":20.0,"compute_us":5.0,"write_us":4.0}
{"t":0.9,"kind":"overrun","tick":900,"sample":22,"interval":11,"lateness_us":700.0,"missed_cycles":0,"phase":"read","read_us":900.0,"compute_us":5.0,"write_us":4.0}
{"t":1.6,"kind":"late_plan","sample":40,"interval":20,"lateness_us":3200.0,"generations":80}
{"t":1.68,"kind":"late_plan","sample":42,"interval":21,"lateness_us":150.0,"generations":90}
{"t":2.0,"kind":"tune","revision":1,"changes":[]}
{"t":2.1,"kind":"plan_exhausted","sample":52,"interval":26,"lateness_us":0.0,"generations":0}
{"t":2.2,"kind":"overr"#;

    #[test]
    fn a_log_is_counted_per_kind_and_phase_with_its_worst_cases() {
        let s = summarise(LOG);
        assert_eq!(s.servo_period_us, Some(1000.0));
        assert_eq!(s.unreadable, 1, "the torn last line");
        assert_eq!(s.events.get("tune"), Some(&1));
        let kinds = s.per_kind();
        assert_eq!(kinds["overrun"], 2);
        assert_eq!(kinds["late_plan"], 2);
        assert_eq!(kinds["plan_exhausted"], 1);
        // A short tick that woke late is the scheduler's; a 900 µs read is the link's.
        assert_eq!(
            s.per_phase(),
            [
                ("wake", 1),
                ("read", 1),
                ("compute", 0),
                ("write", 0),
                ("plan", 3)
            ]
        );
        let worst = s.worst(2);
        assert_eq!((worst[0].t, worst[1].t), (1.6, 0.5));
        assert_eq!(s.histogram("plan"), [1, 0, 1, 0, 0, 0, 1, 0, 0]);
        let advice = s.advice().join("\n");
        for hint in [
            "servo_priority",
            "evompc probe",
            "deadline_margin",
            "median 90",
            "N_u",
        ] {
            assert!(advice.contains(hint), "{hint}: {advice}");
        }
        let text = s.text("m.jsonl");
        assert!(
            text.starts_with("m.jsonl: 5 misses, T_servo = 1000 µs"),
            "{text}"
        );
    }

    #[test]
    fn advice_on_a_late_wake_names_only_what_the_run_did_not_ask_for() {
        let log = LOG.replacen(
            "\"interval_samples\":2}",
            "\"interval_samples\":2,\"settings\":{\"servo_priority\":80,\"servo_cpu\":1,\"optimizer_cpus\":[0],\"lock_memory\":true}}",
            1,
        );
        let s = summarise(&log);
        let wake = s
            .advice()
            .into_iter()
            .find(|a| a.contains("woke late"))
            .unwrap();
        assert!(
            wake.contains(
                "already asked for servo_priority = 80, servo_cpu = 1, lock_memory = true"
            ),
            "{wake}"
        );
        assert!(!wake.contains("give it [daemon] servo_priority"), "{wake}");
        assert!(wake.contains("PREEMPT_RT"), "{wake}");
    }

    #[test]
    fn no_misses_points_to_nothing() {
        let s = summarise("{\"t\":0.0,\"kind\":\"start\",\"servo_period_us\":1000.0}\n");
        assert!(s.advice().is_empty());
        assert!(s.text("m").contains("nothing points to a change"));
    }
}
