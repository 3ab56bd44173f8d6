//! The seven experiments of `shared/spec/experiments.md`: how each derives its cells'
//! configurations from the shipped ones, reduces runs to the spec's columns, and draws
//! the figures the spec names.
//!
//! Invariant: every configuration is a shipped file (compiled in) with a few keys set or
//! removed, and goes through the same validation as a user's file; so an experiment runs
//! exactly the controller the configuration reference documents.

mod free_pd;
pub(super) mod grid;
mod lab;
mod mbpc;
mod robot;
mod shaper;
mod versus;

use mbpc::{realigned_prediction, trace_config, HS};
use robot::robot_cfg;

use toml::{Table, Value};

use super::report::{mean, over, std, Field};
use super::{Cell, Plan, PlanSettings, Results, RunRecord, TableSpec, Trace, TraceJob};
use crate::config::Config;
use crate::figure::{Figure, Panel, Series, Stroke};

/// One experiment's entry: name, one line for `--list`, and its plan builder.
pub struct Def {
    /// `evompc experiment NAME`.
    pub name: &'static str,
    /// What it is.
    pub about: &'static str,
    /// Builds its plan.
    pub build: fn(PlanSettings) -> Plan,
}

/// Every experiment, in the order `all` runs them.
pub const SUITE: &[Def] = &[
    Def {
        name: "free-pd",
        about: "Table 9 rows Free and PD: the full beam free and under the inner PD, ē and u over 10 and 15 s; Fig. 19",
        build: free_pd::free_pd,
    },
    Def {
        name: "mbpc-grid",
        about: "Tables 3-5: the evolutionary MBPC on the reduced beam, K × H grid, case A (exact model) and B (pendulum mass +30 %), 20 runs; Figs. 4-8",
        build: mbpc::mbpc_grid,
    },
    Def {
        name: "lab",
        about: "Section 7 in simulation: full beam, tracking PD at 1 ms, MBPC with the reduced model, H = 2..16, K = H/2, with and without pendulum bounds; Figs. 11-13",
        build: lab::lab,
    },
    Def {
        name: "shaper-beam",
        about: "Table 9 rows PD+MPC: the predictive reference shaper on the inner PD, H = 1..16, 20 runs of 15 s; Figs. 20-21",
        build: shaper::shaper_beam,
    },
    Def {
        name: "robot",
        about: "Table 12: the two-link arm tracking a rectangle with torques, Exp 1-3 (no bounds, input bounds, rate penalties); Figs. 24-29",
        build: robot::robot,
    },
    Def {
        name: "ea-vs-grad-beam",
        about: "Table 6: EA against projected gradient descent on mbpc case A, H = 1, at equal cycles and at equal rollout budgets (with the memetic optimizer)",
        build: versus::ea_vs_grad_beam,
    },
    Def {
        name: "ea-vs-grad-robot",
        about: "Table 13: EA against projected gradient descent on robot Exp 2, at equal cycles per T_s and at equal rollout budgets (with the memetic optimizer)",
        build: versus::ea_vs_grad_robot,
    },
];

const BEAM_FREE: &str = include_str!("../../../config/beam-free.toml");
const BEAM_PD: &str = include_str!("../../../config/beam-pd.toml");
const BEAM_MBPC: &str = include_str!("../../../config/beam-mbpc.toml");
const BEAM_LAB: &str = include_str!("../../../config/beam-lab.toml");
const BEAM_SHAPER: &str = include_str!("../../../config/beam-shaper.toml");
const ROBOT: &str = include_str!("../../../config/robot-mpc.toml");

/// A shipped configuration being edited.
struct Edit(Table);

impl Edit {
    fn of(text: &str) -> Edit {
        // The shipped files are parsed by the test suite; failure here is a build defect.
        let mut t: Table = toml::from_str(text).expect("a shipped configuration parses");
        // The chapter's tables (docs/reproduction/) are the scalar evaluation's, the
        // arithmetic of the recorded runs: batched costs agree to 1e-9 but a seed's run
        // then differs in its last digits.
        if let Some(Value::Table(mpc)) = t.get_mut("mpc") {
            mpc.entry("batch").or_insert(Value::Boolean(false));
        }
        Edit(t)
    }

    fn slot<'a>(t: &'a mut Table, path: &str) -> (&'a mut Table, String) {
        let mut parts: Vec<&str> = path.split('.').collect();
        let last = parts.pop().unwrap_or_default().to_string();
        let mut cur = t;
        for p in parts {
            cur = cur
                .entry(p.to_string())
                .or_insert_with(|| Value::Table(Table::new()))
                .as_table_mut()
                .expect("the path names tables");
        }
        (cur, last)
    }

    /// Sets `a.b.c`.
    fn set(mut self, path: &str, v: impl Into<Value>) -> Edit {
        let (t, k) = Self::slot(&mut self.0, path);
        t.insert(k, v.into());
        self
    }

    /// Removes `a.b.c`.
    fn remove(mut self, path: &str) -> Edit {
        let (t, k) = Self::slot(&mut self.0, path);
        t.remove(&k);
        self
    }

    /// Applies `f` to every table of the array `a.b` (e.g. each `[[mpc.input]]`).
    fn each(mut self, path: &str, f: impl Fn(usize, &mut Table)) -> Edit {
        let (t, k) = Self::slot(&mut self.0, path);
        if let Some(Value::Array(items)) = t.get_mut(&k) {
            for (i, item) in items.iter_mut().enumerate() {
                if let Value::Table(tt) = item {
                    f(i, tt);
                }
            }
        }
        self
    }

    fn text(&self) -> String {
        toml::to_string(&self.0).expect("a table serialises")
    }
}

/// The spec's run count per cell, unless `--runs` gives one.
fn runs_or(p: &PlanSettings, spec: u32) -> u32 {
    p.runs.unwrap_or(spec)
}

/// The spec's simulated time per run, capped by `--duration`.
fn duration_or(p: &PlanSettings, spec: f64) -> f64 {
    p.duration.map_or(spec, |d| d.min(spec))
}

/// A cell of table `table` with its labels, the edited configuration and its runs.
fn cell(
    table: usize,
    labels: &[(&'static str, String)],
    e: &Edit,
    duration: f64,
    runs: u32,
) -> Cell {
    Cell {
        table,
        labels: labels
            .iter()
            .map(|(n, v)| (n.to_string(), v.clone()))
            .collect(),
        config: e.text(),
        duration,
        runs,
    }
}

/// A table's column names.
fn cols(names: &[&str]) -> Vec<String> {
    names.iter().map(|n| n.to_string()).collect()
}

/// A label that is a whole number (the plans write them), printed as one; any other
/// text as it is.
fn int_label(v: &str) -> Field {
    v.parse()
        .map_or_else(|_| Field::Text(v.to_string()), Field::Int)
}

/// A label printed as text.
fn text_label(v: &str) -> Field {
    Field::Text(v.to_string())
}

/// Each run's mean tracking error ē.
fn mean_errors(runs: &[&RunRecord]) -> Vec<f64> {
    runs.iter().map(|r| r.mean_e).collect()
}

/// N·m → N·cm, as Table 9 prints u.
const NCM: f64 = 100.0;

#[cfg(test)]
mod tests {
    use super::mbpc::{mbpc, realigned_prediction};
    use super::*;

    #[test]
    fn every_configuration_of_every_plan_is_valid() {
        let p = PlanSettings {
            runs: Some(1),
            seed: 1,
            duration: None,
        };
        for d in SUITE {
            let plan = (d.build)(p);
            for job in plan.jobs() {
                let (text, _, _) = plan.job_input(job);
                if let Err(e) = crate::config::Config::parse(text, std::path::Path::new(d.name)) {
                    panic!("{} {}: {e}\n{text}", d.name, plan.describe(job));
                }
            }
        }
    }

    #[test]
    fn the_case_a_prediction_reproduces_the_plant() {
        // The replay's timing convention (row k's input over [t_k, t_k+1)) is right only
        // if, without model error, the model tracks the plant between realignments.
        let cfg = mbpc("A", 2, 16).text();
        let mut c = crate::config::Config::parse(&cfg, std::path::Path::new("a.toml")).unwrap();
        c.set_seed(3);
        let out = crate::sim::Simulation::new(&c)
            .run(&crate::app::RunOptions {
                duration: Some(3.0),
                keep_rows: true,
                ..Default::default()
            })
            .unwrap();
        let tr = Trace {
            columns: out.schema.columns().to_vec(),
            rows: out.rows.iter().map(|r| r.as_slice().to_vec()).collect(),
        };
        let pred = realigned_prediction(
            &tr,
            &c,
            16,
            |tr, k| {
                ["theta", "phi", "theta_dot", "phi_dot"]
                    .iter()
                    .map(|n| tr.column(n)[k])
                    .collect()
            },
            "phi_dd",
        );
        let theta = tr.column("theta");
        let worst = pred
            .iter()
            .zip(&theta)
            .fold(0.0f64, |m, ((_, p), t)| m.max((p - t).abs()));
        assert!(
            worst < 1e-4,
            "model and plant differ by {worst} rad without mismatch"
        );
    }
}
