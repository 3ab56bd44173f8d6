//! A plant defined outside evompc, exactly as a user's own crate would: implement
//! `evompc::model::Model`, hand it to the simulator, get telemetry with its names.
//! docs/custom-plant.md walks through the same code.

use std::path::Path;

use evompc::config::Config;
use evompc::model::Model;
use evompc::sim::{RunOptions, Simulation};

/// A cart on a spring: x = [p, v], input a force. Energy ½ k p² + ½ m v².
#[derive(Debug, Clone)]
struct SpringCart {
    mass: f64,
    stiffness: f64,
    damping: f64,
}

impl Model for SpringCart {
    fn name(&self) -> &str {
        "spring-cart"
    }
    fn state_names(&self) -> &[&'static str] {
        &["p", "v"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["force"]
    }
    fn dof(&self) -> usize {
        1
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = x[1];
        dx[1] = (u[0] - self.stiffness * x[0] - self.damping * x[1]) / self.mass;
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}

const CONFIG: &str = r#"
[plant]
kind = "custom"          # the model handed to Config::parse_with_plant
initial = { p = 0.5 }

[timing]
servo_period = 0.001
sample_period = 0.01

[servo]
law = "pd"

[[servo.pd]]
channel = "p"
kp = 40.0
kd = 6.0
velocity = "measured"

[controller]
kind = "pd"
reference = [0.0]
"#;

#[test]
fn custom_kind_without_a_model_is_a_config_error() {
    let err = Config::parse(CONFIG, Path::new("cart.toml")).unwrap_err();
    assert_eq!(err.key(), Some("plant.kind"), "{err}");
    assert_eq!(err.line(), Some(3), "{err}");
}

#[test]
fn a_users_plant_runs_in_the_closed_loop() {
    let cart = SpringCart {
        mass: 1.0,
        stiffness: 10.0,
        damping: 0.0,
    };
    let cfg =
        Config::parse_with_plant(CONFIG, Path::new("cart.toml"), Some(Box::new(cart.clone())))
            .unwrap();
    assert_eq!(cfg.plant.initial, vec![0.5, 0.0]);
    let free = Simulation::new(&cfg)
        .with_outer(Box::new(evompc::outer::Free))
        .run(&RunOptions {
            duration: Some(5.0),
            keep_rows: true,
            ..RunOptions::default()
        })
        .unwrap();
    // The same model can also replace a configured plant directly.
    let pd = Simulation::new(&cfg)
        .with_plant(Box::new(cart), vec![0.5, 0.0])
        .run(&RunOptions {
            duration: Some(5.0),
            keep_rows: true,
            ..RunOptions::default()
        })
        .unwrap();
    assert_eq!(pd.schema.columns(), ["t", "p", "v", "u", "ref_p"]);
    assert_eq!(pd.rows.len(), 501);
    // Undamped and free, the cart keeps oscillating with amplitude 0.5 ...
    let tail_max = |o: &evompc::sim::Outcome| {
        o.rows[400..]
            .iter()
            .map(|r| r.as_slice()[1].abs())
            .fold(0.0, f64::max)
    };
    assert!(tail_max(&free) > 0.45);
    // ... while the PD brings it to rest.
    assert!(tail_max(&pd) < 1e-3, "{}", tail_max(&pd));
}

/// Two carts on springs, coupled: x = [p1, p2, v1, v2], one force on the first.
#[derive(Debug, Clone)]
struct TwoCarts;

impl Model for TwoCarts {
    fn name(&self) -> &str {
        "two-carts"
    }
    fn state_names(&self) -> &[&'static str] {
        &["p1", "p2", "v1", "v2"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["force"]
    }
    fn dof(&self) -> usize {
        2
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = x[2];
        dx[1] = x[3];
        dx[2] = u[0] - 2.0 * x[0] + x[1];
        dx[3] = x[0] - x[1];
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}

#[test]
fn a_custom_plant_with_two_coordinates_must_name_the_regulated_one() {
    let base = CONFIG
        .replace("initial = { p = 0.5 }", "initial = { p1 = 0.5 }")
        .replace("channel = \"p\"", "channel = \"p1\"");
    let parse =
        |t: &str| Config::parse_with_plant(t, Path::new("carts.toml"), Some(Box::new(TwoCarts)));
    // No [task], and a [task] without a channel: both refused, naming the candidates.
    for text in [
        base.clone(),
        format!("{base}\n[task]\nkind = \"regulate\"\n"),
    ] {
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.starts_with("carts.toml") && e.contains("task") && e.contains("p1, p2"),
            "{e}"
        );
    }
    let named = format!("{base}\n[task]\nkind = \"regulate\"\nchannel = \"p2\"\n");
    let cfg = parse(&named).unwrap();
    assert!(
        matches!(
            cfg.task,
            evompc::task::TaskSpec::Regulate { channel: 1, .. }
        ),
        "{:?}",
        cfg.task
    );
}
