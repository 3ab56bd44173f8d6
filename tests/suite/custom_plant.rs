//! A plant defined outside evompc, as a user's own crate would: implement
//! `evompc::model::Model`, register it (or hand it over with `Config::parse_with_plant`),
//! and get the configuration checks, the closed loop and telemetry in its own names.
//! The whole walk-through with its own binary is docs/custom-plant.md, run by
//! tests/example-plant.

use std::path::Path;

use evompc::config::Config;
use evompc::model::Model;
use evompc::sim::Simulation;
use evompc::RunOptions;

/// A cart on a spring: x = [p, v], input a force. Energy ½ k p² + ½ m v².
#[derive(Debug, Clone)]
pub(crate) struct SpringCart {
    pub(crate) mass: f64,
    pub(crate) stiffness: f64,
    pub(crate) damping: f64,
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
    assert_eq!(cfg.plant().initial, vec![0.5, 0.0]);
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
    assert_eq!(pd.schema.columns(), ["t", "p", "v", "force", "ref_p"]);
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
            cfg.task(),
            evompc::task::TaskSpec::Regulate { channel: 1, .. }
        ),
        "{:?}",
        cfg.task()
    );
}

/// A pendulum that may turn over: x = [θ, ω], θ periodic.
#[derive(Debug, Clone)]
struct Pendulum;

impl Model for Pendulum {
    fn name(&self) -> &str {
        "pendulum"
    }
    fn state_names(&self) -> &[&'static str] {
        &["angle", "rate"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["torque"]
    }
    fn dof(&self) -> usize {
        1
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = x[1];
        dx[1] = -9.81 * x[0].sin() - 0.2 * x[1] + u[0];
    }
    fn is_periodic(&self, state: usize) -> bool {
        state == 0
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}

#[test]
fn a_periodic_angle_is_measured_to_the_nearest_turn_in_the_summary_and_the_cost() {
    use evompc::mpc::problem::{
        Cost, InputBlock, Norm, Output, Problem, Reference, Start, TrackTerm,
    };
    use std::f64::consts::TAU;
    // One turn and a bit: the pendulum hangs 0.1 rad from its target, not 6.18.
    let text = format!(
        "[plant]\nkind = \"custom\"\nsubstep = 0.001\ninitial = {{ angle = {} }}\n\n\
         [timing]\nservo_period = 0.01\nsample_period = 0.01\n\n[controller]\nkind = \"free\"\n",
        TAU + 0.1
    );
    let cfg =
        Config::parse_with_plant(&text, Path::new("p.toml"), Some(Box::new(Pendulum))).unwrap();
    assert!(
        matches!(
            cfg.task(),
            evompc::task::TaskSpec::Regulate {
                channel: 0,
                wrap: true,
                ..
            }
        ),
        "{:?}",
        cfg.task()
    );
    let out = Simulation::new(&cfg)
        .run(&RunOptions {
            duration: Some(2.0),
            ..RunOptions::default()
        })
        .unwrap();
    assert!(
        out.summary.mean_error < 0.1 && out.summary.max_error <= 0.1 + 1e-9,
        "{:?}",
        out.summary
    );
    // The MPC's cost: a start one turn away costs what the start itself costs.
    let term = |wrap| TrackTerm {
        output: Output::State(0),
        reference: Reference::Constant(0.0),
        weight: 1.0,
        norm: Norm::Abs,
        wrap,
    };
    let block = InputBlock {
        horizon: 10,
        du_min: -1.0,
        du_max: 1.0,
        u_bounds: None,
        levels: 100,
    };
    let du = [0.3, -0.2, 0.1, 0.0, 0.0, 0.5, -0.5, 0.0, 0.2, 0.0];
    let costs = |wrap| {
        let cost = Cost {
            track: vec![term(wrap)],
            ..Cost::default()
        };
        let mut p = Problem::new(Box::new(Pendulum), 0.01, 0.05, vec![block], cost, None).unwrap();
        let at = |a: f64| Start {
            x: vec![a, 0.0],
            u_prev: vec![0.0],
            t: 0.0,
            tau_prev: vec![0.0],
            output_offset: vec![0.0],
        };
        let near = p.rollout_increments(&du, &at(0.1), None);
        let turned = p.rollout_increments(&du, &at(TAU + 0.1), None);
        (near, turned)
    };
    let (near, turned) = costs(true);
    assert!(
        (near.cost - turned.cost).abs() < 1e-9,
        "{near:?} {turned:?}"
    );
    assert!((near.mean_abs_error - turned.mean_abs_error).abs() < 1e-9);
    let (near, turned) = costs(false);
    assert!(
        turned.cost > 10.0 * near.cost,
        "without the wrap a turn counts: {near:?} {turned:?}"
    );
}

/// The cart of [`SpringCart`], built from `[plant.params]` through a registry.
fn cart_from_params(p: &evompc::config::Params) -> Result<SpringCart, evompc::config::ConfigError> {
    Ok(SpringCart {
        mass: p.positive("mass", 1.0)?,
        stiffness: p.non_negative("stiffness", 10.0)?,
        damping: p.non_negative("damping", 0.0)?,
    })
}

fn registry() -> evompc::plants::Registry {
    evompc::plants::Registry::builtin().with("cart", cart_from_params)
}

const REGISTERED: &str = r#"[plant]
kind = "cart"
initial = { p = 0.5 }

[plant.params]
mass = 2
damping = 0.4

[timing]
servo_period = 0.01

[controller]
kind = "free"
"#;

#[test]
fn a_registered_plant_reads_its_parameters_from_the_file_defaults_filled_in() {
    let cfg = Config::parse_with(REGISTERED, Path::new("cart.toml"), &registry()).unwrap();
    assert_eq!(cfg.plant().kind, "cart");
    assert_eq!(
        cfg.plant().parameters,
        [
            ("mass".to_string(), 2.0),
            ("stiffness".to_string(), 10.0),
            ("damping".to_string(), 0.4)
        ]
    );
    // Plant and prediction model are separate instances of the same kind.
    let text = format!(
        "{REGISTERED}\n[model]\nkind = \"cart\"\nsubstep = 0.01\n\n[model.params]\nstiffness = 12.0\n"
    );
    let cfg = Config::parse_with(&text, Path::new("cart.toml"), &registry()).unwrap();
    let model = cfg.model().unwrap();
    assert_eq!(model.parameters[0], ("mass".to_string(), 1.0));
    assert_eq!(model.parameters[1], ("stiffness".to_string(), 12.0));
    assert_ne!(model, cfg.plant());
}

#[test]
fn a_bad_parameter_is_an_error_at_its_file_line_column_and_key() {
    let parse = |from: &str, to: &str| {
        let text = REGISTERED.replacen(from, to, 1);
        Config::parse_with(&text, Path::new("cart.toml"), &registry())
            .unwrap_err()
            .to_string()
    };
    assert_eq!(
        parse("mass = 2", "mass = -2"),
        "cart.toml:6:8: key `plant.params.mass`: must be a finite number > 0, got -2"
    );
    assert_eq!(
        parse("mass = 2", "mass = [2]"),
        "cart.toml:6:8: key `plant.params.mass`: must be a finite number > 0, got array"
    );
    assert_eq!(
        parse("damping = 0.4", "dampning = 0.4"),
        "cart.toml:7:12: key `plant.params.dampning`: unknown parameter; cart takes mass, stiffness, damping"
    );
    // A built-in plant's parameters are read the same way, under either table name.
    let beam = |table: &str| {
        format!("[plant]\nkind = \"beam\"\n\n[plant.{table}]\nm = -0.07\n\n[timing]\nservo_period = 0.001\n\n[controller]\nkind = \"free\"\n")
    };
    for table in ["params", "beam"] {
        let e = Config::parse(&beam(table), Path::new("b.toml"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!("b.toml:5:5: key `plant.{table}.m`: must be a finite number > 0, got -0.07")
        );
    }
}

#[test]
fn the_built_in_plants_older_tables_equal_params_and_are_not_given_twice() {
    let text = |tables: &str| {
        format!("[plant]\nkind = \"beam\"\n{tables}\n[timing]\nservo_period = 0.001\n\n[controller]\nkind = \"free\"\n")
    };
    let a = Config::parse(&text("\n[plant.beam]\nm = 0.08\n"), Path::new("a.toml")).unwrap();
    let b = Config::parse(&text("\n[plant.params]\nm = 0.08\n"), Path::new("b.toml")).unwrap();
    let c = Config::parse(&text(""), Path::new("c.toml")).unwrap();
    assert_eq!(a.plant(), b.plant());
    assert_ne!(a.plant(), c.plant(), "m = 0.08 is not the default 0.07");
    let both = text("\n[plant.beam]\nm = 0.08\n\n[plant.params]\nM = 0.7\n");
    let e = Config::parse(&both, Path::new("d.toml")).unwrap_err();
    assert_eq!(e.key(), Some("plant.beam"), "{e}");
    let wrong = text("\n[plant.arm]\nl1 = 0.5\n");
    let e = Config::parse(&wrong, Path::new("e.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("given, but plant.kind is \"beam\""), "{e}");
}

/// A model whose declarations disagree: 2 coordinates but 3 states.
#[derive(Debug, Clone)]
struct Inconsistent;

impl Model for Inconsistent {
    fn name(&self) -> &str {
        "inconsistent"
    }
    fn state_names(&self) -> &[&'static str] {
        &["a", "b", "c"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["f"]
    }
    fn dof(&self) -> usize {
        2
    }
    fn derivative(&self, _x: &[f64], _u: &[f64], dx: &mut [f64]) {
        dx.fill(0.0);
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}

#[test]
fn a_model_that_contradicts_itself_is_refused_at_the_kind_that_names_it() {
    let plants = evompc::plants::Registry::builtin().with_model("odd", Box::new(Inconsistent));
    let text = "[plant]\nkind = \"odd\"\n\n[timing]\nservo_period = 0.01\n\n[controller]\nkind = \"free\"\n";
    let e = Config::parse_with(text, Path::new("o.toml"), &plants)
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "o.toml:2:8: key `plant.kind`: the model inconsistent has dof = 2 but only 3 states: dof is the shorthand for [q, q̇, …]; a plant without rates declares is_measured instead (docs/custom-plant.md)"
    );
}

#[test]
fn every_registered_plant_is_listed_with_its_defaults() {
    let plants = registry();
    assert_eq!(plants.names(), ["beam", "beam-reduced", "arm", "cart"]);
    let cart = plants.defaults("cart").unwrap().unwrap();
    assert_eq!(cart.model.name(), "spring-cart");
    assert_eq!(cart.parameters.len(), 3);
    // Registering a name again replaces it (a lab's own beam).
    let shadowed = plants.with("beam", cart_from_params);
    assert_eq!(shadowed.names(), ["beam", "beam-reduced", "arm", "cart"]);
    assert_eq!(
        shadowed.defaults("beam").unwrap().unwrap().model.name(),
        "spring-cart"
    );
}
