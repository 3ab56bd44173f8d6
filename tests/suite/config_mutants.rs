//! Mutation testing of the configuration layer: the shipped configs, mutated the way a
//! careless user or a corrupted file would (values swapped for extremes, keys deleted,
//! keys added with edge values), must either be rejected with a position or simulate a
//! second to the end with finite telemetry — never panic, hang or exhaust memory.
//!
//! The seed is fixed, so a run is repeatable; `EVOMPC_MUTANTS=N` sets the number of cases
//! (docs/configuration.md gives the command for a long run).

use std::path::Path;
use std::sync::mpsc;
use std::time::Duration;

use evompc::config::{Config, ConfigError};
use evompc::sim::Simulation;
use evompc::RunOptions;
use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, RngSeed, TestCaseError, TestRunner};
use toml::{Table, Value};

const SHIPPED: &[&str] = &[
    "beam.toml",
    "beam-lab.toml",
    "beam-identify.toml",
    "beam-free.toml",
    "beam-mbpc.toml",
    "beam-odrive.toml",
    "beam-pd.toml",
    "beam-shaper.toml",
    "robot-free.toml",
    "robot-mpc.toml",
];

/// Values a careless edit or a corrupted file produces.
fn extreme(i: usize) -> Value {
    const F: &[f64] = &[
        0.0,
        -1.0,
        1e-12,
        1e-9,
        1e-6,
        0.5,
        1.5,
        2.0,
        1e5,
        1e308,
        -1e308,
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    const I: &[i64] = &[
        0,
        1,
        -1,
        2,
        3,
        1000,
        100_000,
        10_000_000,
        100_000_000,
        4_294_967_296,
    ];
    if i < F.len() {
        Value::Float(F[i])
    } else {
        Value::Integer(I[(i - F.len()) % I.len()])
    }
}
const EXTREMES: usize = 24;

/// The words the configs use, for a string swapped for another.
const WORDS: &[&str] = &[
    "beam",
    "beam-reduced",
    "arm",
    "free",
    "pd",
    "mpc",
    "none",
    "ea",
    "grad",
    "extend",
    "pinned",
    "hold",
    "acceleration",
    "filter",
    "measured",
    "reference",
    "rectangle",
    "regulate",
    "theta",
    "phi",
    "x",
    "y",
    "theta_dot",
    "phi_dot",
    "square",
    "abs",
    "sim",
    "odrive",
    "zero-torque",
    "stop",
    "full",
    "adaptive",
    "output-error",
    "",
];

/// Keys a user might add, with the edge values that reach past a check's boundary.
fn addition(i: usize) -> (&'static str, &'static str, Value) {
    let s = |v: &str| Value::String(v.to_string());
    let list: Vec<(&str, &str, Value)> = vec![
        ("task", "kind", s("rectangle")),
        ("task", "kind", s("regulate")),
        ("task", "channel", s("phi")),
        ("model", "substep", Value::Float(1.5)),
        ("plant", "substep", Value::Float(0.05)),
        ("mpc", "deadline_margin", Value::Float(1.0)),
        ("mpc", "horizon", s("pinned")),
        ("mpc", "horizon", s("extend")),
        ("mpc", "interval", Value::Integer(100_000)),
        ("mpc", "interval", Value::Integer(40)),
        ("mpc", "generations", Value::Integer(0)),
        ("mpc", "cost_from", Value::Integer(31)),
        ("mpc", "setpoint", s("acceleration")),
        ("mpc", "predict_inner", Value::Boolean(true)),
        ("mpc", "feedback", s("output-error")),
        ("daemon", "max_generations", Value::Integer(0)),
        ("daemon", "summary_interval", Value::Float(1e-9)),
        ("daemon", "max_bad_intervals", Value::Integer(1)),
        ("daemon", "fallback", s("pd")),
        ("daemon", "fallback", s("stop")),
        ("timing", "servo_period", Value::Float(1e-9)),
        ("timing", "sample_period", Value::Float(1e308)),
        ("servo", "law", s("pd")),
        ("servo", "law", s("none")),
        ("controller", "kind", s("free")),
        ("controller", "kind", s("pd")),
        ("controller", "kind", s("mpc")),
        ("run", "duration", Value::Float(1e9)),
        ("driver", "kind", s("sim")),
        ("plant", "kind", s("beam-reduced")),
        ("model", "kind", s("beam")),
        ("model", "kind", s("arm")),
    ];
    list[i % list.len()].clone()
}

#[derive(Debug, Clone)]
enum Edit {
    /// Replace the n-th leaf with an extreme value.
    Replace(usize, usize),
    /// Delete the n-th leaf.
    Delete(usize),
    /// Add (or overwrite) a key from the catalogue.
    Add(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        4 => (any::<usize>(), 0..EXTREMES).prop_map(|(n, v)| Edit::Replace(n, v)),
        1 => any::<usize>().prop_map(Edit::Delete),
        2 => any::<usize>().prop_map(Edit::Add),
    ]
}

#[derive(Debug, Clone)]
enum Seg {
    Key(String),
    Index(usize),
}

fn leaves(v: &Value, path: &mut Vec<Seg>, out: &mut Vec<Vec<Seg>>) {
    match v {
        Value::Table(t) => {
            for (k, v) in t {
                path.push(Seg::Key(k.clone()));
                leaves(v, path, out);
                path.pop();
            }
        }
        Value::Array(a) => {
            for (i, v) in a.iter().enumerate() {
                path.push(Seg::Index(i));
                leaves(v, path, out);
                path.pop();
            }
        }
        _ => out.push(path.clone()),
    }
}

fn at<'a>(root: &'a mut Value, path: &[Seg]) -> Option<&'a mut Value> {
    let mut v = root;
    for s in path {
        v = match (s, v) {
            (Seg::Key(k), Value::Table(t)) => t.get_mut(k)?,
            (Seg::Index(i), Value::Array(a)) => a.get_mut(*i)?,
            _ => return None,
        };
    }
    Some(v)
}

fn dotted(path: &[Seg]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) if s.is_empty() => s.push_str(k),
            Seg::Key(k) => {
                s.push('.');
                s.push_str(k);
            }
            Seg::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

/// Applies `e` and says what it did, for the failure message.
fn apply(root: &mut Value, e: &Edit) -> String {
    let mut all = Vec::new();
    leaves(root, &mut Vec::new(), &mut all);
    match *e {
        Edit::Replace(n, x) if !all.is_empty() => {
            let path = &all[n % all.len()];
            let mut what = String::new();
            if let Some(v) = at(root, path) {
                *v = match v {
                    Value::String(_) => Value::String(WORDS[x % WORDS.len()].to_string()),
                    Value::Boolean(b) => Value::Boolean(!*b),
                    _ => extreme(x),
                };
                what = v.to_string();
            }
            format!("{} = {what}", dotted(path))
        }
        Edit::Delete(n) if !all.is_empty() => {
            let path = &all[n % all.len()];
            let (last, parent) = path.split_last().unwrap();
            match (at(root, parent), last) {
                (Some(Value::Table(t)), Seg::Key(k)) => {
                    t.remove(k);
                }
                (Some(Value::Array(a)), Seg::Index(i)) => {
                    a.remove(*i);
                }
                _ => {}
            }
            format!("delete {}", dotted(path))
        }
        Edit::Add(n) => {
            let (table, key, value) = addition(n);
            let what = format!("{table}.{key} = {value}");
            if let Value::Table(t) = root {
                let entry = t
                    .entry(table.to_string())
                    .or_insert_with(|| Value::Table(Table::new()));
                if let Value::Table(t) = entry {
                    t.insert(key.to_string(), value);
                }
            }
            what
        }
        _ => String::new(),
    }
}

/// Rejected with a position, or a 1 s simulation that ends with finite telemetry.
pub(crate) fn check(text: &str) -> Result<(), String> {
    let cfg = match Config::parse(text, Path::new("mutant.toml")) {
        Ok(c) => c,
        Err(e @ (ConfigError::Invalid { .. } | ConfigError::Syntax { .. })) => {
            let msg = e.to_string();
            if e.line().is_none_or(|l| l == 0) || !msg.starts_with("mutant.toml:") {
                return Err(format!("rejected without a position: {msg}"));
            }
            if matches!(e, ConfigError::Invalid { .. }) && e.key().is_none_or(str::is_empty) {
                return Err(format!("rejected without a key: {msg}"));
            }
            return Ok(());
        }
        Err(e) => return Err(format!("unexpected error: {e}")),
    };
    let cfg = cfg.detached();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
            let opts = RunOptions {
                duration: Some(1.0),
                keep_rows: true,
                ..RunOptions::default()
            };
            Simulation::new(&cfg).run(&opts).map_err(|e| e.to_string())
        }));
        let _ = tx.send(r);
    });
    // Generous: a mutant that passes validation simulates a second in well under this on
    // a loaded CI machine; one that does not finish at all is the defect sought.
    match rx.recv_timeout(Duration::from_secs(120)) {
        Err(_) => Err("accepted, but a 1 s sim did not end within 120 s".into()),
        Ok(Err(panic)) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            Err(format!("accepted, but the sim panicked: {what}"))
        }
        Ok(Ok(Err(e))) => Err(format!("accepted, but the sim failed: {e}")),
        Ok(Ok(Ok(out))) => {
            if let Some(stop) = out.stopped {
                return Err(format!("accepted, but the sim stopped early: {stop:?}"));
            }
            if out.rows.is_empty() {
                return Err("accepted, but the sim wrote no row".into());
            }
            for row in &out.rows {
                if let Some(i) = row.as_slice().iter().position(|v| !v.is_finite()) {
                    return Err(format!(
                        "accepted, but column {} is not finite: {:?}",
                        out.schema.columns()[i],
                        row.as_slice()
                    ));
                }
            }
            Ok(())
        }
    }
}

fn shipped() -> Vec<Value> {
    SHIPPED
        .iter()
        .map(|name| {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("config")
                .join(name);
            let text = std::fs::read_to_string(&path).unwrap();
            Value::Table(text.parse::<Table>().unwrap())
        })
        .collect()
}

#[test]
fn the_shipped_configs_pass_the_check_unmutated() {
    for (name, v) in SHIPPED.iter().zip(shipped()) {
        let text = toml::to_string(&v).unwrap();
        let cfg = Config::parse(&text, Path::new(name));
        assert!(cfg.is_ok(), "{name}: {}", cfg.unwrap_err());
    }
}

/// Runs `check` on `cases` mutants (fixed seed), failing with the edits and the text.
fn over_mutants(cases: u32, seed: u64, check: impl Fn(&str) -> Result<(), String>) {
    let mut runner = TestRunner::new(PtConfig {
        cases,
        rng_seed: RngSeed::Fixed(seed),
        failure_persistence: None,
        // Each case may simulate a second of an MPC; shrinking a failure re-runs many.
        max_shrink_iters: 200,
        ..PtConfig::default()
    });
    let configs = shipped();
    let strategy = (0..configs.len(), prop::collection::vec(edit(), 1..4));
    runner
        .run(&strategy, |(which, edits)| {
            let mut v = configs[which].clone();
            let edits: Vec<String> = edits.iter().map(|e| apply(&mut v, e)).collect();
            let text = toml::to_string(&v).map_err(|e| TestCaseError::reject(e.to_string()))?;
            check(&text).map_err(|why| {
                TestCaseError::fail(format!("{} {edits:?}: {why}\n{text}", SHIPPED[which]))
            })
        })
        .unwrap();
}

#[test]
fn mutants_of_the_shipped_configs_are_rejected_with_a_position_or_run() {
    let cases = std::env::var("EVOMPC_MUTANTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    over_mutants(cases, 0x5eed_0c0f, check);
}

/// The daemon's half: an accepted mutant also runs in real time (on the simulated
/// driver, half a second) and stops cleanly, never with a panic, a fault or a hang.
fn check_on_the_daemon(text: &str) -> Result<(), String> {
    run_on_the_daemon(text, 0.5)
}

/// [`check_on_the_daemon`] for `seconds`.
pub(crate) fn run_on_the_daemon(text: &str, seconds: f64) -> Result<(), String> {
    use evompc::daemon::{run, ExitCode};
    let Ok(cfg) = Config::parse(text, Path::new("mutant.toml")) else {
        return Ok(()); // the positions of rejections are the other test's
    };
    // Several run one after another on a shared machine: no real-time optimizer.
    let cfg = cfg.detached();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
            let opts = evompc::RunOptions {
                duration: Some(seconds),
                ..Default::default()
            };
            run(&cfg, &opts).map_err(|e| e.to_string())
        }));
        let _ = tx.send(r);
    });
    match rx.recv_timeout(Duration::from_secs(60)) {
        Err(_) => Err(format!(
            "accepted, but a {seconds} s daemon run did not end within 60 s"
        )),
        Ok(Err(_)) => Err("accepted, but the daemon panicked".into()),
        Ok(Ok(Err(e))) => Err(format!("accepted, but the daemon refused to start: {e}")),
        // A plan-health stop (exit 5) is the policy the mutant asked for, not a defect.
        Ok(Ok(Ok(out))) if matches!(out.exit_code, ExitCode::Ok | ExitCode::PlanHealth) => Ok(()),
        Ok(Ok(Ok(out))) => Err(format!(
            "accepted, but the daemon ended with {:?}: {:?}",
            out.exit_code, out.reason
        )),
    }
}

#[test]
fn accepted_mutants_also_run_on_the_daemon() {
    over_mutants(40, 0xda3_0c0f, check_on_the_daemon);
}
