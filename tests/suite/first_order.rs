//! Plants unlike the beam: a heater (first order, its one state measured, no rate) whose
//! safe command is a warm 20 W, not zero, and a model that measures nothing. Every stop
//! (the duration, a stop request as a signal makes it, a driver fault) ends on the
//! declared safe command; a model nothing realigns is warned about at its position.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use evompc::config::Config;
use evompc::daemon::signals::StopState;
use evompc::daemon::{run_with, ExitCode};
use evompc::model::Model;
use evompc::RunOptions;

use crate::common::scratch;

/// A heated block: C dT/dt = P − k (T − 20 °C). Its thermocouple fails (NaN) past
/// `fails_above`; the element must be kept warm at 20 W when nothing controls it.
#[derive(Debug, Clone)]
struct Heater {
    fails_above: f64,
    measured: bool,
}

impl Model for Heater {
    fn name(&self) -> &str {
        "heater"
    }
    fn state_names(&self) -> &[&'static str] {
        &["T"]
    }
    fn state_units(&self) -> &[&'static str] {
        &["degC"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["P"]
    }
    fn input_units(&self) -> &[&'static str] {
        &["W"]
    }
    fn is_measured(&self, _s: usize) -> bool {
        self.measured
    }
    fn safe_input(&self, _i: usize) -> f64 {
        20.0
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = if x[0] > self.fails_above {
            f64::NAN
        } else {
            (u[0] - 2.0 * (x[0] - 20.0)) / 10.0
        };
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}

/// A PD on T to `reference` °C, the element limited to [0, 200] W.
fn heater_config(name: &str, reference: f64) -> String {
    let log = scratch(&format!("{name}.jsonl"));
    format!(
        "[plant]\nkind = \"custom\"\ninitial = {{ T = 20.0 }}\n\n\
         [timing]\nservo_period = 0.01\nsample_period = 0.1\n\n\
         [servo]\nlaw = \"pd\"\n\n[[servo.pd]]\nchannel = \"T\"\nkp = 50.0\nkd = 0.0\n\n\
         [servo.limits]\nP = {{ min = 0.0, max = 200.0 }}\n\n\
         [controller]\nkind = \"pd\"\nreference = [{reference}]\n\n\
         [daemon]\ndeadline_log = \"{}\"\n",
        log.display()
    )
}

fn daemon(text: &str, model: Heater, stop_after: Option<f64>, seconds: f64) -> evompc::RunOutcome {
    let cfg = Config::parse_with_plant(text, Path::new("heater.toml"), Some(Box::new(model)))
        .expect("a valid configuration");
    let stop = Arc::new(StopState::default());
    std::thread::scope(|s| {
        if let Some(after) = stop_after {
            let stop = stop.clone();
            s.spawn(move || {
                std::thread::sleep(Duration::from_secs_f64(after));
                stop.request_stop();
            });
        }
        run_with(
            &cfg,
            &RunOptions {
                duration: Some(seconds),
                ..RunOptions::default()
            },
            &stop,
        )
        .expect("the daemon runs")
    })
}

fn last_command(o: &evompc::RunOutcome) -> f64 {
    o.stats["stop"]["last_command"][0]
        .as_f64()
        .unwrap_or_else(|| panic!("{}", o.stats))
}

#[test]
fn every_stop_of_the_heater_ends_on_its_declared_safe_command_not_zero() {
    let healthy = Heater {
        fails_above: 1e9,
        measured: true,
    };
    // The end of the duration, with the PD holding 50 °C at some 60 W.
    let o = daemon(
        &heater_config("heater-end", 50.0),
        healthy.clone(),
        None,
        1.5,
    );
    assert_eq!(o.exit_code, ExitCode::Ok, "{:?}", o.reason);
    assert_eq!(last_command(&o), 20.0, "{}", o.stats);
    // A stop request (what SIGTERM does) in the middle of the run.
    let o = daemon(
        &heater_config("heater-term", 50.0),
        healthy,
        Some(0.7),
        30.0,
    );
    assert_eq!(o.exit_code, ExitCode::Ok, "{:?}", o.reason);
    assert!(
        format!("{:?}", o.reason).contains("Signal"),
        "{:?}",
        o.reason
    );
    assert_eq!(last_command(&o), 20.0, "{}", o.stats);
    // The thermocouple fails at 60 °C on the way to 80 °C: a driver fault.
    let failing = Heater {
        fails_above: 60.0,
        measured: true,
    };
    let o = daemon(&heater_config("heater-fault", 80.0), failing, None, 30.0);
    assert_ne!(o.exit_code, ExitCode::Ok, "{:?}", o.reason);
    assert!(
        format!("{:?}", o.reason).contains("Driver"),
        "{:?}",
        o.reason
    );
    assert_eq!(last_command(&o), 20.0, "{}", o.stats);
}

#[test]
fn a_prediction_model_that_measures_nothing_is_warned_about_where_the_file_names_it() {
    let blind = Heater {
        fails_above: 1e9,
        measured: false,
    };
    let text = "[plant]\nkind = \"custom\"\ninitial = { T = 20.0 }\n\n\
                [model]\nkind = \"custom\"\n\n\
                [timing]\nservo_period = 0.01\nsample_period = 0.1\n\n\
                [servo]\nlaw = \"none\"\n\n[servo.limits]\nP = { min = 0.0, max = 200.0 }\n\n\
                [task]\nkind = \"regulate\"\nchannel = \"T\"\ntarget = 50.0\n\n\
                [controller]\nkind = \"mpc\"\n\n\
                [mpc]\noptimizer = \"ea\"\ninterval = 1\n\n\
                [[mpc.input]]\nname = \"P\"\nhorizon = 10\ndu = [-20.0, 20.0]\n\n\
                [[mpc.track]]\noutput = \"T\"\nreference = 50.0\n";
    let cfg =
        Config::parse_with_plant(text, Path::new("blind.toml"), Some(Box::new(blind.clone())))
            .expect("valid, with a warning");
    let w = cfg.warnings().join("\n");
    assert!(
        w.starts_with(
            "blind.toml:6:8: key `model.kind`: the prediction model heater measures no state"
        ),
        "{w}"
    );
    // Asking to realign it from a measurement it does not have is an error.
    let asked = text.replace(
        "interval = 1\n",
        "interval = 1\nrealign = { T = \"measured\" }\n",
    );
    let e = Config::parse_with_plant(&asked, Path::new("blind.toml"), Some(Box::new(blind)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("key `mpc.realign.T`: heater neither measures \"T\""),
        "{e}"
    );
    // The same file on the measuring heater has nothing to warn about.
    let seeing = Heater {
        fails_above: 1e9,
        measured: true,
    };
    let cfg =
        Config::parse_with_plant(text, Path::new("blind.toml"), Some(Box::new(seeing))).unwrap();
    assert!(cfg.warnings().is_empty(), "{:?}", cfg.warnings());
}

/// A motor whose winding heats: [theta, T, omega], theta measured with omega its rate,
/// the temperature measured without one. Mixed order, in one model.
#[derive(Debug, Clone)]
struct WarmMotor;

impl Model for WarmMotor {
    fn name(&self) -> &str {
        "warm-motor"
    }
    fn state_names(&self) -> &[&'static str] {
        &["theta", "T", "omega"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["u"]
    }
    fn is_measured(&self, s: usize) -> bool {
        s < 2
    }
    fn rate_of(&self, s: usize) -> Option<usize> {
        (s == 0).then_some(2)
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = x[2];
        dx[1] = 0.1 * u[0] * u[0] - 0.05 * (x[1] - 20.0);
        dx[2] = u[0] - 0.5 * x[2];
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}

#[test]
fn a_mixed_order_plant_is_held_by_the_mpc_realigned_from_its_two_channels() {
    let text = "[plant]\nkind = \"custom\"\ninitial = { T = 20.0 }\n\n\
                [model]\nkind = \"custom\"\n\n\
                [timing]\nservo_period = 0.005\nsample_period = 0.05\n\n\
                [task]\nkind = \"regulate\"\nchannel = \"theta\"\ntarget = 1.0\n\n\
                [servo]\nlaw = \"none\"\n\n[servo.velocity]\nsource = \"measured\"\n\n\
                [servo.limits]\nu = { min = -2.0, max = 2.0 }\n\n\
                [controller]\nkind = \"mpc\"\n\n\
                [mpc]\noptimizer = \"ea\"\ninterval = 2\ngenerations = 8\n\n\
                [[mpc.input]]\nname = \"u\"\nhorizon = 30\ndu = [-0.5, 0.5]\n\n\
                [[mpc.track]]\noutput = \"theta\"\nreference = 1.0\n\n[run]\nduration = 8.0\n";
    let cfg = Config::parse_with_plant(text, Path::new("warm.toml"), Some(Box::new(WarmMotor)))
        .expect("valid");
    assert!(cfg.warnings().is_empty(), "{:?}", cfg.warnings());
    let out = evompc::sim::Simulation::new(&cfg)
        .run(&RunOptions {
            keep_rows: true,
            ..RunOptions::default()
        })
        .expect("runs");
    let col = |n: &str| {
        let i = out.schema.index(n).unwrap();
        out.rows
            .iter()
            .map(|r| r.as_slice()[i])
            .collect::<Vec<f64>>()
    };
    let (theta, temp, u) = (col("theta"), col("T"), col("u"));
    let tail = &theta[theta.len() * 3 / 4..];
    let err = tail.iter().map(|t| (t - 1.0).abs()).sum::<f64>() / tail.len() as f64;
    assert!(err < 0.02, "theta settles {err} rad from 1");
    assert!(u.iter().all(|v| (-2.0..=2.0).contains(v)));
    assert!(temp.iter().any(|t| *t > 20.0), "the winding never warmed");
    // One declared rate: the summary's maximum rate is omega's alone.
    assert_eq!(out.summary.max_abs_rate.len(), 1);
    assert!(
        out.summary.max_abs_rate[0] > 0.1,
        "{:?}",
        out.summary.max_abs_rate
    );
}
