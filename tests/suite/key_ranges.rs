//! Every numeric key has its range (`evompc::config::ranges::RANGES`): the schema has no
//! numeric key without one, the reference shows each, and at and beyond every bound
//! (tiny, huge, negative, NaN, ±inf, the wrong type) a value is refused at its line and
//! key, or what `check-config` accepts runs a 1 s `sim` and a 1 s `run` without a panic.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Mutex;

use evompc::config::ranges::{self, markdown, KeyRange};
use evompc::config::{Config, ConfigError};
use toml::{Table, Value};

use crate::common::shipped;
use crate::config_mutants::{check, run_on_the_daemon};

const BEGIN: &str =
    "<!-- ranges:begin (generated from config::ranges::RANGES; EVOMPC_BLESS=1 rewrites it) -->\n";
const END: &str = "<!-- ranges:end -->\n";

#[test]
fn the_reference_shows_every_keys_range() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/configuration.md");
    let doc = std::fs::read_to_string(&path).unwrap();
    let (Some(b), Some(e)) = (doc.find(BEGIN), doc.find(END)) else {
        panic!("docs/configuration.md has no ranges block");
    };
    let want = format!("{BEGIN}{}{END}", markdown());
    let have = &doc[b..e + END.len()];
    if have != want && std::env::var_os("EVOMPC_BLESS").is_some() {
        std::fs::write(&path, doc.replacen(have, &want, 1)).unwrap();
        return;
    }
    assert_eq!(
        have, want,
        "docs/configuration.md is stale: EVOMPC_BLESS=1 rewrites it"
    );
}

/// The base configuration a key is tried in: one whose run reads it.
fn base_for(key: &str) -> Table {
    let file = match key.split('.').next().unwrap() {
        _ if key.starts_with("servo.pd") || key.starts_with("servo.velocity.") => "beam-lab.toml",
        _ if key.starts_with("daemon.") || key.starts_with("console.") => "beam-lab.toml",
        _ if key.starts_with("controller.amplitude") || key.starts_with("controller.hold") => {
            "beam-identify.toml"
        }
        "controller" | "task" => "beam-pd.toml",
        "driver" if key.starts_with("driver.odrive") => "beam-odrive.toml",
        _ => "beam.toml",
    };
    let mut t: Table = shipped(file).parse().unwrap();
    let optimizers = evompc::mpc::builtin();
    let optimizer = optimizers
        .names()
        .into_iter()
        .find(|o| key.starts_with(&format!("mpc.{o}.")));
    if let Some(o) = optimizer {
        t["mpc"]["optimizer"] = Value::String(o.into());
    }
    if key.starts_with("servo.limits.*") {
        // Limits by input name stand instead of the array form.
        t["servo"]["limits"] =
            toml::from_str("u = { min = -0.5, max = 0.5, rate = 50.0 }").unwrap();
    }
    if key.starts_with("console.") {
        let sock = Path::new(env!("CARGO_TARGET_TMPDIR")).join("ranges-console.sock");
        let console = format!(
            "listen = \"{}\"\nlinger = 0\n[tune]\n\"mpc.ea.sigma\" = [0.0, 1.0]\n",
            sock.display()
        );
        t.insert(
            "console".into(),
            Value::Table(toml::from_str(&console).unwrap()),
        );
    }
    if key.starts_with("mpc.increment") {
        t["mpc"].as_table_mut().unwrap().insert(
            "increment".into(),
            toml::from_str::<Table>("x = [{ input = 0, weight = 0.1 }]").unwrap()["x"].clone(),
        );
    }
    // A cap keeps the optimizers of the daemon runs light on a shared machine.
    if !key.starts_with("daemon.max_generations") {
        let d = t
            .entry("daemon")
            .or_insert_with(|| Value::Table(Table::new()));
        d.as_table_mut()
            .unwrap()
            .insert("max_generations".into(), Value::Integer(20));
    }
    t
}

/// The name a `*` stands for in `key`.
fn wildcard(key: &str) -> &'static str {
    match key {
        k if k.starts_with("servo.limits") => "u",
        k if k.starts_with("console.tune") => "mpc.ea.sigma",
        k if k.contains("process_noise") => "theta_dot",
        _ => "theta",
    }
}

/// Sets the value at `key` (`[]` as the first element, `*` as [`wildcard`]), making the
/// tables and arrays on the way; returns the key as the error would name it.
fn set(root: &mut Table, key: &str, v: Value) -> String {
    let star = wildcard(key);
    let parts: Vec<(String, usize)> = key
        .split('.')
        .map(|p| {
            (
                p.trim_end_matches("[]").replace('*', star),
                p.matches("[]").count(),
            )
        })
        .collect();
    let concrete: Vec<String> = parts
        .iter()
        .map(|(n, a)| {
            let n = if n.contains('.') {
                format!("\"{n}\"")
            } else {
                n.clone()
            };
            n + &"[0]".repeat(*a)
        })
        .collect();
    set_in(root, &parts, &v);
    concrete.join(".")
}

fn set_in(t: &mut Table, parts: &[(String, usize)], v: &Value) {
    let ((name, arrays), rest) = parts.split_first().unwrap();
    let fresh = || {
        if rest.is_empty() {
            v.clone()
        } else {
            Value::Table(Table::new())
        }
    };
    let mut here = t.entry(name.clone()).or_insert_with(|| {
        if *arrays > 0 {
            Value::Array(vec![])
        } else {
            fresh()
        }
    });
    for _ in 0..*arrays {
        if !here.is_array() {
            *here = Value::Array(vec![]);
        }
        let a = here.as_array_mut().unwrap();
        if a.is_empty() {
            a.push(fresh());
        }
        here = &mut a[0];
    }
    match here {
        _ if rest.is_empty() => *here = v.clone(),
        Value::Table(inner) => set_in(inner, rest, v),
        other => {
            *other = Value::Table(Table::new());
            set_in(other.as_table_mut().unwrap(), rest, v);
        }
    }
}

/// Values at and beyond the range's bounds, and each marked whether it is in range.
fn probes(r: &KeyRange) -> Vec<(Value, bool)> {
    let v = |x: f64| {
        if r.integer && x.abs() < 9e18 && x.fract() == 0.0 {
            Value::Integer(x as i64)
        } else {
            Value::Float(x)
        }
    };
    let tiny = if r.integer {
        r.min + 1.0
    } else {
        r.min + f64::MIN_POSITIVE.max(r.min.abs() * 1e-12)
    };
    let mut out = vec![
        (v(r.max), true),
        (v(tiny), tiny <= r.max),
        (v(r.max * 2.0 + 1.0), false),
        (v(r.min - 1.0), false),
        (Value::Float(f64::NAN), false),
        (Value::Float(f64::INFINITY), false),
        (Value::Float(f64::NEG_INFINITY), false),
        (Value::Float(1e308), r.max >= 1e308),
        (Value::Float(-1e308), false),
    ];
    out.push((v(r.min), !r.above_min));
    out.push((Value::String("x".into()), false));
    if r.integer {
        out.push((Value::Float(r.min + 0.5), false));
    }
    out
}

/// What went wrong with one probe, if anything.
fn try_probe(r: &KeyRange, value: Value, in_range: bool) -> Option<String> {
    let mut t = base_for(&r.key);
    let concrete = set(&mut t, &r.key, value.clone());
    let text = toml::to_string(&t).unwrap();
    let what = format!("{concrete} = {value}");
    match Config::parse(&text, Path::new("probe.toml")) {
        Err(e @ ConfigError::Invalid { .. }) if value.is_str() => {
            // A wrong type is refused at a position, by the deserializer's own path or by
            // the check that reads the key (a name where a number may also stand).
            let msg = e.to_string();
            let first = concrete.split('.').next().unwrap_or_default();
            let named = e.key().is_some_and(|k| k.starts_with(first)) && e.line().is_some();
            (!named).then(|| format!("{what}: {msg}"))
        }
        Err(e @ ConfigError::Invalid { .. }) => {
            let msg = e.to_string();
            if !in_range && e.key() != Some(concrete.as_str()) {
                return Some(format!("{what}: refused at another key: {msg}"));
            }
            if !in_range && !msg.contains("must be") {
                return Some(format!("{what}: refused without its range: {msg}"));
            }
            None
        }
        Err(e) => Some(format!("{what}: {e}")),
        Ok(_) if !in_range => Some(format!("{what}: accepted out of range")),
        Ok(_) => {
            let ran = check(&text).err().or_else(|| {
                // The test hook that kills the optimizer ends the run with exit 4 by
                // design (a_panic_in_any_thread… proves that stop safe).
                if r.key == "daemon.fail_optimizer_after" {
                    return None;
                }
                // The ODrive job has no board here: only a refusal to open it is fine.
                run_on_the_daemon(&text, 1.0).err().filter(|e| {
                    !(r.key.starts_with("driver.odrive") && e.contains("refused to start"))
                })
            });
            ran.map(|e| format!("{what}: {e}"))
        }
    }
}

#[test]
fn every_key_at_and_beyond_its_bounds_is_refused_by_name_or_runs() {
    let all = ranges::all(&evompc::mpc::builtin());
    let cases: Vec<(&KeyRange, Value, bool)> = all
        .iter()
        .flat_map(|r| probes(r).into_iter().map(move |(v, ok)| (r, v, ok)))
        .collect();
    let next = Mutex::new(cases.into_iter());
    let failures = Mutex::new(Vec::new());
    // Two at a time: each daemon run is a second of wall time, mostly asleep, and the
    // suite's timing tests run beside this one. At nice 19 (inherited by the runs each
    // worker starts), so that this background load is never what a latency test
    // measures.
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                // SAFETY: sets this thread's own nice value; no memory is involved.
                unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as u32, 19) };
                loop {
                    let Some((r, v, ok)) = next.lock().unwrap().next() else {
                        return;
                    };
                    if let Some(f) = try_probe(r, v, ok) {
                        failures.lock().unwrap().push(f);
                    }
                }
            });
        }
    });
    let failures = failures.into_inner().unwrap();
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// The fields a table of the schema takes, from the deserializer's own refusal of an
/// unknown one (`expected one of `a`, `b``).
fn fields_of(base: &Table, table: &str) -> Vec<String> {
    let mut t = base.clone();
    set(
        &mut t,
        &format!("{table}.zz_unknown_probe"),
        Value::Integer(1),
    );
    let e = Config::parse(&toml::to_string(&t).unwrap(), Path::new("probe.toml"))
        .expect_err("an unknown key is refused")
        .to_string();
    let Some(list) = e
        .split("expected one of ")
        .nth(1)
        .or(e.split("expected ").nth(1))
    else {
        return vec![];
    };
    list.split('`')
        .skip(1)
        .step_by(2)
        .map(String::from)
        .collect()
}

/// What the deserializer expects at `key`: a string there is refused as
/// "invalid type: string …, expected WHAT".
fn expected_at(base: &Table, key: &str) -> String {
    let mut t = base.clone();
    set(&mut t, key, Value::String("x".into()));
    match Config::parse(&toml::to_string(&t).unwrap(), Path::new("probe.toml")) {
        Err(e) => e
            .to_string()
            .split("expected ")
            .nth(1)
            .unwrap_or("")
            .to_string(),
        Ok(_) => String::new(),
    }
}

fn is_number(expected: &str) -> bool {
    [
        "f64", "u8", "u32", "u64", "usize", "integer", "float", "number", "i64",
    ]
    .iter()
    .any(|n| expected.contains(n))
}

/// Whether the deserializer wants a number at `key`, or a list of numbers.
fn wants_a_number(base: &Table, key: &str) -> bool {
    let at = expected_at(base, key);
    let list = ["sequence", "array", "list"].iter().any(|w| at.contains(w));
    is_number(&at) || (list && is_number(&expected_at(base, &format!("{key}[]"))))
}

#[test]
fn every_numeric_key_of_the_schema_has_a_range() {
    let all = ranges::all(&evompc::mpc::builtin());
    let known: BTreeSet<&str> = all.iter().map(|r| r.key.as_ref()).collect();
    // The tables of the schema, each probed in a configuration that has it.
    let tables = [
        "plant",
        "model",
        "timing",
        "servo",
        "servo.pd[]",
        "servo.velocity",
        "estimator",
        "controller",
        "task",
        "run",
        "mpc",
        "mpc.input[]",
        "mpc.track[]",
        "mpc.increment[]",
        "mpc.penalty[]",
        "daemon",
        "driver",
        "driver.sim",
        "driver.odrive",
        "driver.odrive.motor",
        "driver.odrive.coordinate[]",
        "console",
    ];
    // And every registered optimizer's table.
    let optimizers: Vec<String> = evompc::mpc::builtin()
        .names()
        .iter()
        .map(|n| format!("mpc.{n}"))
        .collect();
    let mut missing = Vec::new();
    for table in tables
        .iter()
        .copied()
        .chain(optimizers.iter().map(String::as_str))
    {
        let base = base_for(&format!("{table}.x"));
        let fields = fields_of(&base, table);
        assert!(
            !fields.is_empty(),
            "{table}: no field list from the deserializer"
        );
        for f in fields {
            let key = format!("{table}.{f}");
            let with_arrays = [key.clone(), format!("{key}[]")];
            if with_arrays.iter().any(|k| known.contains(k.as_str())) {
                continue;
            }
            if wants_a_number(&base, &key) {
                missing.push(key);
            }
        }
    }
    assert!(
        missing.is_empty(),
        "numeric keys without a range: {missing:?}"
    );
}
