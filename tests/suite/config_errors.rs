//! Configuration errors name the file, the line and the key.

use std::path::Path;

use evompc::config::{Config, ConfigError};

const GOOD: &str = r#"
[plant]
kind = "beam"
initial = { theta = 0.1 }

[timing]
servo_period = 0.001
sample_period = 0.04

[servo]
law = "pd"

[[servo.pd]]
channel = "phi"
kp = 5.0
kd = 0.6

[controller]
kind = "pd"
"#;

fn parse(text: &str) -> Result<Config, ConfigError> {
    Config::parse(text, Path::new("lab.toml"))
}

fn expect_error(text: &str, line: usize, key: &str, needle: &str) {
    let err = parse(text).expect_err("must be rejected");
    let msg = err.to_string();
    assert_eq!(err.line(), Some(line), "{msg}");
    assert_eq!(err.key(), Some(key), "{msg}");
    assert!(msg.starts_with(&format!("lab.toml:{line}:")), "{msg}");
    assert!(msg.contains(needle), "{msg}");
}

#[test]
fn good_config_parses() {
    let cfg = parse(GOOD).unwrap();
    assert_eq!(cfg.timing().servo_per_sample, 40);
    assert_eq!(cfg.plant().initial, vec![0.1, 0.0, 0.0, 0.0]);
}

#[test]
fn missing_key() {
    let text = GOOD.replace("servo_period = 0.001\n", "");
    expect_error(&text, 6, "timing.servo_period", "missing field");
}

#[test]
fn unknown_key() {
    let text = GOOD.replace("kd = 0.6", "kd = 0.6\nki = 0.1");
    expect_error(&text, 17, "servo.pd[0].ki", "unknown field `ki`");
}

#[test]
fn wrong_type() {
    let text = GOOD.replace("kp = 5.0", "kp = \"five\"");
    expect_error(&text, 15, "servo.pd[0].kp", "invalid type");
}

#[test]
fn negative_period() {
    let text = GOOD.replace("servo_period = 0.001", "servo_period = -0.001");
    expect_error(
        &text,
        7,
        "timing.servo_period",
        "must be a number in [0.0001, 1] s, got -0.001",
    );
}

#[test]
fn sample_period_not_a_multiple() {
    let text = GOOD.replace("sample_period = 0.04", "sample_period = 0.0405");
    expect_error(&text, 8, "timing.sample_period", "integer multiple");
}

#[test]
fn unknown_state_name() {
    let text = GOOD.replace("theta = 0.1", "psi = 0.1");
    expect_error(&text, 4, "plant.initial.psi", "unknown state");
}

#[test]
fn pd_channel_must_be_a_measured_state() {
    let text = GOOD.replace("channel = \"phi\"", "channel = \"phi_dot\"");
    // At the channel's value (line 14, column 11), not the [[servo.pd]] header above it.
    expect_error(
        &text,
        14,
        "servo.pd[0].channel",
        "\"phi_dot\" is not measured of beam; use one of theta, phi",
    );
    let text = GOOD.replace("channel = \"phi\"", "channel = \"psi\"");
    expect_error(&text, 14, "servo.pd[0].channel", "\"psi\" is not a state");
    assert!(parse(&text)
        .unwrap_err()
        .to_string()
        .starts_with("lab.toml:14:11: "));
}

#[test]
fn unknown_enum_value() {
    let text = GOOD.replace("kind = \"pd\"", "kind = \"pid\"");
    expect_error(&text, 19, "controller.kind", "unknown variant");
}

#[test]
fn unknown_plant_kind_lists_the_registered_ones() {
    let text = GOOD.replace("kind = \"beam\"", "kind = \"bean\"");
    expect_error(
        &text,
        3,
        "plant.kind",
        "unknown plant kind \"bean\"; this program has beam, beam-reduced, arm",
    );
}

#[test]
fn limits_need_one_entry_per_actuator() {
    // A sub-table may follow other tables in TOML, so appending it is a valid file.
    let text = format!("{GOOD}\n[servo.limits]\ntorque = [0.2, 0.3]\n");
    let err = parse(&text).expect_err("two limits for one actuator");
    assert_eq!(err.key(), Some("servo.limits.torque"), "{err}");
    assert!(err.to_string().contains("needs 1 entries"), "{err}");
}

#[test]
fn syntax_error_names_the_line() {
    let err = parse("[plant]\nkind = \"beam\"\n[timing\n").unwrap_err();
    assert_eq!(err.line(), Some(3), "{err}");
    assert!(err.to_string().contains("TOML syntax"), "{err}");
}

#[test]
fn missing_file_names_the_path() {
    let err = Config::load("/nonexistent/evompc.toml").unwrap_err();
    assert!(
        err.to_string().contains("/nonexistent/evompc.toml"),
        "{err}"
    );
}

fn lab_job() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-lab.toml"))
        .unwrap()
}

fn line_of(text: &str, needle: &str) -> usize {
    text.lines().position(|l| l.starts_with(needle)).unwrap() + 1
}

#[test]
fn a_real_time_optimizer_must_leave_a_tenth_of_t_c_idle() {
    // The default optimizer priority (servo − 10) is real-time too.
    let text = lab_job()
        .replace("deadline_margin = 0.008", "deadline_margin = 0.003")
        .replace("optimizer_priority = 70", "");
    expect_error(
        &text,
        line_of(&text, "deadline_margin"),
        "mpc.deadline_margin",
        "10 % of T_c",
    );
    // At normal priority a small margin is fine.
    let ok = text.replace(
        "servo_priority = 80",
        "servo_priority = 80\noptimizer_priority = 0",
    );
    let cfg = parse(&ok).unwrap();
    assert_eq!(cfg.daemon().optimizer_priority, None);
    let cfg = parse(&lab_job()).unwrap();
    assert_eq!(cfg.daemon().optimizer_priority, Some(70));
}

#[test]
fn the_optimizer_runs_below_the_servo() {
    let text = lab_job().replace("optimizer_priority = 70", "optimizer_priority = 85");
    let line = line_of(&text, "optimizer_priority");
    expect_error(
        &text,
        line,
        "daemon.optimizer_priority",
        "below servo_priority (80)",
    );
}

#[test]
fn plan_health_and_cpu_set_keys_are_checked() {
    let pd_fallback = format!("{GOOD}\n[daemon]\nfallback = \"pd\"\n")
        .replace("law = \"pd\"", "law = \"none\"")
        .replace("[[servo.pd]]\nchannel = \"phi\"\nkp = 5.0\nkd = 0.6\n", "")
        .replace("kind = \"pd\"", "kind = \"free\"");
    let line = line_of(&pd_fallback, "fallback");
    expect_error(
        &pd_fallback,
        line,
        "daemon.fallback",
        "needs servo.law = \"pd\"",
    );
    let both = format!("{GOOD}\n[daemon]\noptimizer_cpu = 1\noptimizer_cpus = [0, 1]\n");
    let line = line_of(&both, "optimizer_cpus");
    expect_error(&both, line, "daemon.optimizer_cpus", "not both");
    let cfg = parse(&format!("{GOOD}\n[daemon]\noptimizer_cpus = [0, 1]\n")).unwrap();
    assert_eq!(cfg.daemon().optimizer_cpus, vec![0, 1]);
}

#[test]
fn reconnect_needs_a_board() {
    let text = format!("{GOOD}\n[driver]\nkind = \"sim\"\non_fault = \"reconnect\"\n");
    let line = line_of(&text, "on_fault");
    expect_error(&text, line, "driver.on_fault", "needs a board");
}

/// `[mpc.ea] adaptation`: the lab job keys α on the cost, the chapter's law is
/// selectable, and a word that is neither is refused at its key.
#[test]
fn the_adaptation_law_is_a_checked_word() {
    use evompc::config::ControllerSpec;
    use evompc::mpc::ea::{Adaptation, EaSettings};
    let adaptation = |text: &str| {
        let ControllerSpec::Mpc(spec) = parse(text).unwrap().controller().clone() else {
            panic!("the lab job is an MPC")
        };
        let ea = spec.optimizer.get::<EaSettings>();
        ea.expect("the lab job runs the EA").adaptation
    };
    let lab = lab_job();
    assert_eq!(adaptation(&lab), Adaptation::Cost);
    let chapter = lab.replace("adaptation = \"cost\"", "adaptation = \"error\"");
    assert_eq!(adaptation(&chapter), Adaptation::Error);
    let bad = lab.replace("adaptation = \"cost\"", "adaptation = \"sometimes\"");
    expect_error(
        &bad,
        line_of(&bad, "adaptation"),
        "mpc.ea.adaptation",
        "unknown variant",
    );
}

#[test]
fn estimator_settings_need_the_ekf_and_name_real_states() {
    let filters = format!("{GOOD}\n[estimator]\nkind = \"filters\"\ngate = 20.0\n");
    expect_error(&filters, 23, "estimator.gate", "needs kind = \"ekf\"");
    let unknown =
        format!("{GOOD}\n[estimator]\nkind = \"ekf\"\nprocess_noise = {{ theta_ddot = 1.0 }}\n");
    expect_error(
        &unknown,
        23,
        "estimator.process_noise.theta_ddot",
        "use one of theta, phi, theta_dot, phi_dot",
    );
    let rate =
        format!("{GOOD}\n[estimator]\nkind = \"ekf\"\nmeasurement_noise = {{ phi_dot = 1e-6 }}\n");
    expect_error(
        &rate,
        23,
        "estimator.measurement_noise.phi_dot",
        "use one of theta, phi",
    );
    let model = format!("{GOOD}\n[estimator]\nkind = \"ekf\"\nmodel = \"model\"\n");
    expect_error(&model, 23, "estimator.model", "needs a [model] table");
    let ok = format!("{GOOD}\n[estimator]\nkind = \"ekf\"\n")
        .replace("kd = 0.6", "kd = 0.6\nvelocity = \"estimator\"");
    parse(&ok).unwrap();
}

#[test]
fn a_duplicate_key_is_named_with_its_table() {
    let text = GOOD.replace("kp = 5.0\n", "kp = 5.0\nkp = 6.0\n");
    let e = parse(&text).unwrap_err().to_string();
    assert!(
        e.starts_with("lab.toml:16:1: TOML syntax: duplicate key `servo.pd.kp`"),
        "{e}"
    );
    let text = GOOD.replace(
        "[controller]",
        "[timing]\nservo_period = 0.002\n\n[controller]",
    );
    let e = parse(&text).unwrap_err().to_string();
    assert!(e.contains("duplicate key `timing`"), "{e}");
}
