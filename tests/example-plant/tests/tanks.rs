//! The two tanks of docs/custom-plant.md, section 8: a first-order plant (levels, no
//! rates) with a one-sided input (a pump), from Rust and through its own binary.

use std::path::{Path, PathBuf};
use std::process::Command;

use evompc::config::Config;
use evompc::plants::Registry;
use evompc::sim::Simulation;
use evompc::RunOptions;

mod common;

const TANKS: &str = env!("CARGO_BIN_EXE_tanks");
const CRATE: &str = env!("CARGO_MANIFEST_DIR");
const Q_MAX: f64 = 1.0e-4;

fn plants() -> Registry {
    Registry::builtin().with("tanks", crane::tanks::Tanks::from_params)
}

fn shipped() -> String {
    std::fs::read_to_string(Path::new(CRATE).join("tanks.toml")).unwrap()
}

/// The columns `names` of a simulated run of `text`, one vector per column.
fn simulate(text: &str, names: &[&str]) -> Vec<Vec<f64>> {
    let cfg = Config::parse_with(text, Path::new("tanks.toml"), &plants()).expect("valid");
    let out = Simulation::new(&cfg)
        .run(&RunOptions {
            keep_rows: true,
            ..RunOptions::default()
        })
        .expect("the simulation runs");
    names
        .iter()
        .map(|n| {
            let i = out
                .schema
                .index(n)
                .unwrap_or_else(|| panic!("no column {n}"));
            out.rows.iter().map(|r| r.as_slice()[i]).collect()
        })
        .collect()
}

#[test]
fn the_mpc_holds_the_lower_tank_from_the_measured_levels_and_never_pumps_backwards() {
    let cols = simulate(&shipped(), &["h2", "q"]);
    let (h2, q) = (&cols[0], &cols[1]);
    let half = &h2[h2.len() / 2..];
    let mean_error = half.iter().map(|h| (h - 0.20).abs()).sum::<f64>() / half.len() as f64;
    println!("mean |h2 - 0.20| over the last half: {mean_error:.3e} m");
    assert!(mean_error <= 0.01 * 0.20, "{mean_error} m off");
    let (lo, hi) = q
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(*v), h.max(*v))
        });
    assert!(lo >= 0.0 && hi <= Q_MAX, "q in [{lo}, {hi}]");
    // It used the whole range: a limit that was never reached tests nothing.
    assert!(
        hi >= 0.999 * Q_MAX,
        "the pump never ran at its capacity ({hi})"
    );
}

#[test]
fn a_pd_on_the_pump_never_commands_outside_its_limits() {
    // Started above the setpoint the PD asks for a negative flow, below it for more
    // than the pump gives: both are held at the limits.
    for (h0, wants) in [(0.35, "below 0"), (0.0, "above the capacity")] {
        let text = shipped()
            .replace(
                "initial = { h1 = 0.02, h2 = 0.02 }",
                &format!("initial = {{ h1 = {h0}, h2 = {h0} }}"),
            )
            .replace(
                "law = \"none\"                   # the plan is the pump's flow itself",
                "law = \"pd\"\n\n[[servo.pd]]\nchannel = \"h2\"\nkp = 0.01\nkd = 0.0",
            )
            .replace("kind = \"mpc\"\n", "kind = \"pd\"\nreference = [0.2]\n")
            .replace("duration = 300.0", "duration = 60.0");
        let text = text[..text.find("[mpc]").unwrap()].to_string() + "[run]\nduration = 60.0\n";
        let cols = simulate(&text, &["q", "h2"]);
        let q = &cols[0];
        assert!(
            q.iter().all(|v| (0.0..=Q_MAX).contains(v)),
            "{wants}: {q:?}"
        );
        let at_limit = q.iter().filter(|v| **v == 0.0 || **v == Q_MAX).count();
        assert!(at_limit > 10, "{wants}: the PD was never held at a limit");
    }
}

fn workdir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tanks-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("tanks.toml"), shipped()).unwrap();
    dir
}

#[test]
fn sigterm_ends_on_the_safe_command_and_the_errors_carry_the_binary_name() {
    let dir = workdir("term");
    // Rows for a second and a half: the pump is running by then.
    let out = common::run_until_sigterm(TANKS, &dir, "tanks.toml", 4);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("s.json")).unwrap()).unwrap();
    assert_eq!(
        stats["stop"]["last_command"][0].as_f64(),
        Some(0.0),
        "{stats}"
    );
    // The units went beside the telemetry.
    let units = std::fs::read_to_string(dir.join("t.units.json")).unwrap();
    assert!(units.contains(r#"{"name":"q","unit":"m^3/s"}"#), "{units}");

    // A file without the required orifices, refused under the binary's own name.
    std::fs::write(
        dir.join("bad.toml"),
        shipped().replace("a2 = 2.0e-5\n\n[model]", "\n[model]"),
    )
    .unwrap();
    let out = Command::new(TANKS)
        .args(["check-config", "bad.toml"])
        .current_dir(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.starts_with("tanks: error: bad.toml:")
            && err.contains("key `plant.params.a2`: missing"),
        "{err}"
    );
    assert!(!err.contains("evompc:"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_summary_of_a_flow_of_order_1e_4_keeps_its_digits() {
    let dir = workdir("summary");
    let out = Command::new(TANKS)
        .args(["sim", "--config", "tanks.toml", "--telemetry", "s.csv"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with("q: mean |u| = "))
        .expect(&text);
    let printed = line["q: mean |u| = ".len()..]
        .split_whitespace()
        .next()
        .unwrap();
    let digits = printed
        .split(['e', 'E'])
        .next()
        .unwrap()
        .chars()
        .filter(char::is_ascii_digit)
        .collect::<String>()
        .trim_start_matches('0')
        .len();
    assert!(
        digits >= 3,
        "{printed}: {digits} significant digits in {line}"
    );
    // And it is the run's mean, to those digits.
    let csv = std::fs::read_to_string(dir.join("s.csv")).unwrap();
    let mut rows = csv.lines();
    let q_col = rows
        .next()
        .unwrap()
        .split(',')
        .position(|c| c == "q")
        .unwrap();
    let q: Vec<f64> = rows
        .map(|r| r.split(',').nth(q_col).unwrap().parse().unwrap())
        .collect();
    let mean = q.iter().map(|v| v.abs()).sum::<f64>() / q.len() as f64;
    let shown: f64 = printed.parse().unwrap();
    assert!(
        (shown - mean).abs() <= 1e-3 * mean,
        "{shown} against {mean}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
