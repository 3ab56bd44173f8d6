//! The seven experiments of `shared/spec/experiments.md`: how each derives its cells'
//! configurations from the shipped ones, reduces runs to the spec's columns, and draws
//! the figures the spec names.
//!
//! Invariant: every configuration is a shipped file (compiled in) with a few keys set or
//! removed, and goes through the same validation as a user's file; so an experiment runs
//! exactly the controller the configuration reference documents.

use toml::{Table, Value};

use super::report::{mean, over, std, Field};
use super::{Cell, Params, Plan, Results, RunRecord, TableSpec, Trace, TraceJob};
use crate::config::Config;
use crate::figure::{Figure, Panel, Series, Stroke};

/// One experiment's entry: name, one line for `--list`, and its plan builder.
pub struct Def {
    /// `evompc experiment NAME`.
    pub name: &'static str,
    /// What it is.
    pub about: &'static str,
    /// Builds its plan.
    pub build: fn(Params) -> Plan,
}

/// Every experiment, in the order `all` runs them.
pub const SUITE: &[Def] = &[
    Def {
        name: "free-pd",
        about: "Table 9 rows Free and PD: the full beam free and under the inner PD, ē and u over 10 and 15 s; Fig. 19",
        build: free_pd,
    },
    Def {
        name: "mbpc-grid",
        about: "Tables 3-5: the evolutionary MBPC on the reduced beam, K × H grid, case A (exact model) and B (pendulum mass +30 %), 20 runs; Figs. 4-8",
        build: mbpc_grid,
    },
    Def {
        name: "lab",
        about: "Section 7 in simulation: full beam, tracking PD at 1 ms, MBPC with the reduced model, H = 2..16, K = H/2, with and without pendulum bounds; Figs. 11-13",
        build: lab,
    },
    Def {
        name: "shaper-beam",
        about: "Table 9 rows PD+MPC: the predictive reference shaper on the inner PD, H = 1..16, 20 runs of 15 s; Figs. 20-21",
        build: shaper_beam,
    },
    Def {
        name: "robot",
        about: "Table 12: the two-link arm tracking a rectangle with torques, Exp 1-3 (no bounds, input bounds, rate penalties); Figs. 24-29",
        build: robot,
    },
    Def {
        name: "ea-vs-grad-beam",
        about: "Table 6: EA against projected gradient descent on mbpc case A, H = 1, at equal cycles and at equal rollout budgets (with the memetic optimizer)",
        build: ea_vs_grad_beam,
    },
    Def {
        name: "ea-vs-grad-robot",
        about: "Table 13: EA against projected gradient descent on robot Exp 2, at equal cycles per T_s and at equal rollout budgets (with the memetic optimizer)",
        build: ea_vs_grad_robot,
    },
];

const BEAM_FREE: &str = include_str!("../../config/beam-free.toml");
const BEAM_PD: &str = include_str!("../../config/beam-pd.toml");
const BEAM_MBPC: &str = include_str!("../../config/beam-mbpc.toml");
const BEAM_LAB: &str = include_str!("../../config/beam.toml");
const BEAM_SHAPER: &str = include_str!("../../config/beam-shaper.toml");
const ROBOT: &str = include_str!("../../config/robot-mpc.toml");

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

fn runs(p: &Params, spec: u32) -> u32 {
    p.runs.unwrap_or(spec)
}

fn secs(p: &Params, spec: f64) -> f64 {
    p.duration.map_or(spec, |d| d.min(spec))
}

fn cell(
    table: usize,
    labels: &[(&'static str, String)],
    e: &Edit,
    duration: f64,
    runs: u32,
) -> Cell {
    Cell {
        table,
        labels: labels.to_vec(),
        config: e.text(),
        duration,
        runs,
    }
}

fn int(v: &str) -> Field {
    Field::Int(v.parse().unwrap_or(0))
}

fn text(v: &str) -> Field {
    Field::Text(v.to_string())
}

fn e_of(runs: &[&RunRecord]) -> Vec<f64> {
    runs.iter().map(|r| r.mean_e).collect()
}

/// N·m → N·cm, as Table 9 prints u.
const NCM: f64 = 100.0;

// ---------------------------------------------------------------- free-pd

fn free_pd(p: Params) -> Plan {
    let mut cells = Vec::new();
    for (name, base) in [("free", BEAM_FREE), ("pd", BEAM_PD)] {
        for t in [10.0, 15.0] {
            let d = secs(&p, t);
            cells.push(cell(
                0,
                &[("controller", name.into()), ("T", format!("{d}"))],
                &Edit::of(base),
                d,
                // Neither run has a random choice: one run is the row.
                runs(&p, 1),
            ));
        }
    }
    Plan {
        name: "free-pd",
        params: p,
        cells,
        traces: vec![
            TraceJob {
                id: "free",
                config: Edit::of(BEAM_FREE).text(),
                duration: secs(&p, 15.0),
            },
            TraceJob {
                id: "pd",
                config: Edit::of(BEAM_PD).text(),
                duration: secs(&p, 15.0),
            },
        ],
        tables: vec![TableSpec {
            stem: "free-pd".into(),
            title: "Table 9, rows Free and PD (full beam, θ(0) = 0.1 rad)".into(),
            columns: vec![
                "controller",
                "T",
                "mean_e",
                "mean_abs_u_ncm",
                "max_u_ncm",
                "min_u_ncm",
            ],
            row: |c, r| {
                vec![
                    text(c.label("controller")),
                    Field::Num(c.label("T").parse().unwrap_or(0.0)),
                    Field::Num(mean(&e_of(r))),
                    Field::Num(NCM * over(r, |x| x.mean_abs_u[0])),
                    Field::Num(NCM * over(r, |x| x.max_u[0])),
                    Field::Num(NCM * over(r, |x| x.min_u[0])),
                ]
            },
        }],
        figures: |plan, res| {
            let (Some(free), Some(pd)) = (res.trace(plan, "free"), res.trace(plan, "pd")) else {
                return vec![];
            };
            let u: Vec<(f64, f64)> = pd.series("u").iter().map(|(t, u)| (*t, NCM * u)).collect();
            vec![(
                "free-pd.png".into(),
                Figure::stacked(
                    "Free and PD-controlled beam (chapter Fig. 19)",
                    vec![
                        Panel::new("(a) tip angle", "t (s)", "θ (rad)")
                            .with(
                                Series::line("free", free.series("theta")).stroked(Stroke::Dashed),
                            )
                            .with(Series::line("PD", pd.series("theta"))),
                        Panel::new("(b) PD control effort", "t (s)", "u (N·cm)")
                            .with(Series::line("PD", u)),
                    ],
                ),
            )]
        },
    }
}

// ---------------------------------------------------------------- mbpc-grid

const KS: [u32; 6] = [1, 2, 4, 8, 16, 32];
const HS: [u32; 5] = [1, 2, 4, 8, 16];
/// Case B: the prediction model's pendulum is 30 % heavier than the plant's 0.070 kg.
const CASE_B_MASS: f64 = 1.3 * 0.070;

fn mbpc(case: &str, k: u32, h: u32) -> Edit {
    let e = Edit::of(BEAM_MBPC)
        .set("mpc.generations", i64::from(k))
        .set("mpc.interval", i64::from(h));
    if case == "B" {
        e.set("model.beam.m", CASE_B_MASS)
    } else {
        e
    }
}

fn mbpc_grid(p: Params) -> Plan {
    let mut cells = Vec::new();
    for case in ["A", "B"] {
        for k in KS {
            for h in HS {
                cells.push(cell(
                    0,
                    &[
                        ("case", case.into()),
                        ("K", k.to_string()),
                        ("H", h.to_string()),
                    ],
                    &mbpc(case, k, h),
                    secs(&p, 10.0),
                    runs(&p, 20),
                ));
            }
        }
    }
    let d = secs(&p, 10.0);
    // Table 2's K = 5, H = 1 for Figs. 4-7; without adaptation α = 1 (no σ).
    let fixed = mbpc("A", 5, 1)
        .remove("mpc.ea.sigma")
        .set("mpc.ea.random_region", "full");
    let free = Edit::of(BEAM_MBPC)
        .remove("mpc")
        .remove("model")
        .set("controller.kind", "free");
    Plan {
        name: "mbpc-grid",
        params: p,
        cells,
        traces: vec![
            TraceJob {
                id: "adaptive",
                config: mbpc("A", 5, 1).text(),
                duration: d,
            },
            TraceJob {
                id: "fixed",
                config: fixed.text(),
                duration: d,
            },
            TraceJob {
                id: "free",
                config: free.text(),
                duration: d,
            },
            TraceJob {
                id: "caseB",
                config: mbpc("B", 32, 16).text(),
                duration: d,
            },
        ],
        tables: vec![TableSpec {
            stem: "mbpc-grid".into(),
            title:
                "Tables 3-5: ē (mean, std over runs) by K generations per T_c and H (T_c = H·T_s)"
                    .into(),
            columns: vec![
                "case",
                "K",
                "H",
                "runs",
                "mean_e",
                "std_e",
                "rollouts_per_tc",
            ],
            row: |c, r| {
                vec![
                    text(c.label("case")),
                    int(c.label("K")),
                    int(c.label("H")),
                    Field::Int(r.len() as i64),
                    Field::Num(mean(&e_of(r))),
                    Field::Num(std(&e_of(r))),
                    Field::Num(over(r, RunRecord::rollouts_per_tc)),
                ]
            },
        }],
        figures: mbpc_figures,
    }
}

fn increments(tr: &Trace, col: &str) -> Vec<(f64, f64)> {
    let s = tr.series(col);
    s.windows(2).map(|w| (w[1].0, w[1].1 - w[0].1)).collect()
}

fn mbpc_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    let mut out = Vec::new();
    if let (Some(a), Some(f), Some(free)) = (
        res.trace(plan, "adaptive"),
        res.trace(plan, "fixed"),
        res.trace(plan, "free"),
    ) {
        out.push((
            "mbpc-grid-adaptation.png".into(),
            Figure {
                title: "Adaptive mutation range, case A, K = 5, H = 1 (chapter Figs. 4-7)".into(),
                columns: 2,
                panels: vec![
                    Panel::new("Tip angle (Fig. 4)", "t (s)", "θ (rad)")
                        .with(Series::line("free", free.series("theta")).stroked(Stroke::Dashed))
                        .with(Series::line("α = 1 (no adaptation)", f.series("theta")))
                        .with(Series::line("adaptive α(k)", a.series("theta"))),
                    Panel::new(
                        "Control increments (Fig. 5)",
                        "t (s)",
                        "Δ(d²φ_d/dt²) (rad/s² per sample)",
                    )
                    .with(Series::line(
                        "α = 1 (no adaptation)",
                        increments(f, "phi_dd"),
                    ))
                    .with(Series::line("adaptive α(k)", increments(a, "phi_dd"))),
                    Panel::new("Control signal (Fig. 6)", "t (s)", "d²φ_d/dt² (rad/s²)")
                        .with(Series::line("α = 1 (no adaptation)", f.series("phi_dd")))
                        .with(Series::line("adaptive α(k)", a.series("phi_dd"))),
                    Panel::new("Mutation scale (Fig. 7)", "t (s)", "α")
                        .with(Series::line("adaptive α(k)", a.series("alpha"))),
                ],
            },
        ));
    }
    if let (Some(b), Some(cfg)) = (res.trace(plan, "caseB"), trace_config(plan, "caseB")) {
        let predicted = realigned_prediction(
            b,
            &cfg,
            16,
            |tr, k| {
                ["theta", "phi", "theta_dot", "phi_dot"]
                    .iter()
                    .map(|c| tr.column(c)[k])
                    .collect()
            },
            "phi_dd",
        );
        out.push((
            "mbpc-grid-realignment.png".into(),
            Figure::stacked(
                "Case B (model pendulum mass 1.3 m), K = 32, H = 16: plant and model (chapter Fig. 8)",
                vec![Panel::new(
                    "Model realigned to the plant every T_c = 0.64 s, driven by the same input",
                    "t (s)",
                    "θ (rad)",
                )
                .with(Series::line("plant", b.series("theta")))
                .with(Series::line("model prediction", predicted.clone()).stroked(Stroke::Dashed)),
                Panel::new("Prediction error: zero at each realignment, growing until the next", "t (s)", "θ_model − θ (rad)")
                .with(Series::line("", predicted.iter().zip(b.column("theta")).map(|((t, p), th)| (*t, p - th)).collect()))],
            ),
        ));
    }
    out
}

/// The configuration of trace `id`, parsed (every trace's configuration passed the same
/// parse when it ran).
fn trace_config(plan: &Plan, id: &str) -> Option<Config> {
    let t = plan.traces.iter().find(|t| t.id == id)?;
    Config::parse(
        &t.config,
        std::path::Path::new(&format!("{}[{id}].toml", plan.name)),
    )
    .ok()
}

/// The prediction model's θ between realignments: at every H-th sample the model state
/// is set from `state(trace, k)`, then integrated with the applied input column
/// `input` (row k's value holds over [t_k, t_k+1)), as the MPC's predictor does with
/// the committed samples.
fn realigned_prediction(
    tr: &Trace,
    cfg: &Config,
    h: usize,
    state: impl Fn(&Trace, usize) -> Vec<f64>,
    input: &str,
) -> Vec<(f64, f64)> {
    let Some(spec) = cfg.model.as_ref() else {
        return Vec::new();
    };
    let model = spec.build();
    let ts = cfg.timing.sample_period();
    let (t, u) = (tr.column("t"), tr.column(input));
    let mut rk = evompc_model::Rk4::for_model(model.as_ref());
    let mut x = vec![0.0; model.state_dim()];
    let mut out = Vec::with_capacity(t.len());
    for k in 0..t.len() {
        if k % h == 0 {
            x = state(tr, k);
        }
        out.push((t[k], x[0]));
        rk.advance(model.as_ref(), &mut x, &[u[k]], ts, spec.substep);
    }
    out
}

// ---------------------------------------------------------------- lab

const LAB_HS: [u32; 4] = [2, 4, 8, 16];
/// The lab's traces with the pendulum bounds (the daemon's default job), one per H.
const BOUNDED_IDS: [&str; 4] = ["H2", "H4", "H8", "H16"];
/// The lab's traces without the pendulum bounds (the chapter's own setting).
const FREE_IDS: [&str; 4] = [
    "H2-unbounded",
    "H4-unbounded",
    "H8-unbounded",
    "H16-unbounded",
];

fn lab_cfg(h: u32, bounds: bool) -> Edit {
    let e = Edit::of(BEAM_LAB)
        .set("mpc.interval", i64::from(h))
        .set("mpc.generations", i64::from(h / 2))
        // The daemon's T_c/10 rule (ignored on the virtual clock, but checked).
        .set("mpc.deadline_margin", 0.1 * 0.04 * f64::from(h));
    if bounds {
        e
    } else {
        e.remove("mpc.penalty")
    }
}

fn lab(p: Params) -> Plan {
    let mut cells = Vec::new();
    for bounds in [true, false] {
        for h in LAB_HS {
            cells.push(cell(
                0,
                &[
                    ("H", h.to_string()),
                    ("K", (h / 2).to_string()),
                    ("pendulum_bounds", if bounds { "on" } else { "off" }.into()),
                ],
                &lab_cfg(h, bounds),
                secs(&p, 10.0),
                runs(&p, 10),
            ));
        }
    }
    let d = secs(&p, 10.0);
    Plan {
        name: "lab",
        params: p,
        cells,
        traces: LAB_HS
            .iter()
            .zip(BOUNDED_IDS)
            .map(|(h, id)| TraceJob {
                id,
                config: lab_cfg(*h, true).text(),
                duration: d,
            })
            .chain(LAB_HS.iter().zip(FREE_IDS).map(|(h, id)| TraceJob {
                id,
                config: lab_cfg(*h, false).text(),
                duration: d,
            }))
            .collect(),
        tables: vec![TableSpec {
            stem: "lab".into(),
            title: "Section 7 in simulation: ē by H (K = H/2), with the pendulum bounds |φ_d| ≤ 1.5 rad, |φ̇_d| ≤ 10 rad/s by penalty and without".into(),
            columns: vec!["H", "K", "runs", "mean_e", "std_e", "pendulum_bounds", "rollouts_per_tc"],
            row: |c, r| {
                vec![
                    int(c.label("H")),
                    int(c.label("K")),
                    Field::Int(r.len() as i64),
                    Field::Num(mean(&e_of(r))),
                    Field::Num(std(&e_of(r))),
                    text(c.label("pendulum_bounds")),
                    Field::Num(over(r, RunRecord::rollouts_per_tc)),
                ]
            },
        }],
        figures: lab_figures,
    }
}

fn lab_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    let mut out = Vec::new();
    let ids = BOUNDED_IDS;
    let traces: Vec<&Trace> = ids.iter().filter_map(|id| res.trace(plan, id)).collect();
    let unbounded: Vec<&Trace> = FREE_IDS
        .iter()
        .filter_map(|id| res.trace(plan, id))
        .collect();
    if traces.len() < ids.len() || unbounded.len() < ids.len() {
        return out;
    }
    let e = |tr: &Trace| {
        super::report::significant(
            mean(
                &tr.column("theta")
                    .iter()
                    .map(|v| v.abs())
                    .collect::<Vec<_>>(),
            ),
            3,
        )
    };
    let panels = ids
        .iter()
        .zip(traces.iter().zip(&unbounded))
        .zip(LAB_HS)
        .map(|((id, (tr, un)), h)| {
            Panel::new(format!("({}) T_c = {h}·T_s", &id[1..]), "t (s)", "θ (rad)")
                .with(Series::line(
                    format!("unbounded, ē = {}", e(un)),
                    un.series("theta"),
                ))
                .with(Series::line(
                    format!("pendulum bounds, ē = {}", e(tr)),
                    tr.series("theta"),
                ))
        })
        .collect();
    out.push((
        "lab-theta.png".into(),
        Figure {
            title:
                "Lab experiment in simulation: tip angle for T_c = H·T_s, K = H/2 (chapter Fig. 12)"
                    .into(),
            panels,
            columns: 2,
        },
    ));
    let h16 = traces[3];
    let Some(cfg) = trace_config(plan, BOUNDED_IDS[3]) else {
        return out;
    };
    let ts = cfg.timing.sample_period();
    let sp = h16.column("setpoint");
    // φ̇_d as the servo integrates it: row k's φ̈_d holds over one sample.
    let mut phid_dot = vec![0.0; sp.len()];
    for k in 1..sp.len() {
        phid_dot[k] = phid_dot[k - 1] + sp[k - 1] * ts;
    }
    let predicted = realigned_prediction(
        h16,
        &cfg,
        16,
        |tr, k| {
            vec![
                tr.column("theta")[k],
                tr.column("ref_phi")[k],
                tr.column("theta_dot")[k],
                phid_dot[k],
            ]
        },
        "setpoint",
    );
    let theta = h16.column("theta");
    let err: Vec<(f64, f64)> = predicted
        .iter()
        .zip(&theta)
        .map(|((t, p), th)| (*t, p - th))
        .collect();
    out.push((
        "lab-prediction-error.png".into(),
        Figure::stacked(
            "Prediction error between realignments, T_c = 16·T_s (chapter Fig. 13)",
            vec![Panel::new(
                "Reduced model realigned to θ, dθ/dt and the commanded φ_d, dφ_d/dt every 0.64 s",
                "t (s)",
                "θ_model − θ (rad)",
            )
            .with(Series::line("", err))],
        ),
    ));
    let h2 = traces[0];
    out.push((
        "lab-pendulum.png".into(),
        Figure::stacked(
            "Shaped pendulum reference and measured angle, T_c = 2·T_s (chapter Fig. 11)",
            vec![Panel::new("", "t (s)", "angle (rad)")
                .with(Series::line("φ_d (shaped)", h2.series("ref_phi")).stroked(Stroke::Dashed))
                .with(Series::line("φ (measured)", h2.series("phi")))],
        ),
    ));
    out
}

// ---------------------------------------------------------------- shaper-beam

fn shaper_cfg(h: u32) -> Edit {
    Edit::of(BEAM_SHAPER).set("mpc.interval", i64::from(h))
}

fn shaper_beam(p: Params) -> Plan {
    let cells = HS
        .iter()
        .map(|h| {
            cell(
                0,
                &[("H", h.to_string())],
                &shaper_cfg(*h),
                secs(&p, 15.0),
                runs(&p, 20),
            )
        })
        .collect();
    let d = secs(&p, 15.0);
    Plan {
        name: "shaper-beam",
        params: p,
        cells,
        traces: vec![
            TraceJob {
                id: "H2",
                config: shaper_cfg(2).text(),
                duration: d,
            },
            TraceJob {
                id: "pd",
                config: Edit::of(BEAM_PD).text(),
                duration: d,
            },
        ],
        tables: vec![TableSpec {
            stem: "shaper-beam".into(),
            title: "Table 9, rows PD+MPC: the reference shaper on the inner PD by H".into(),
            columns: vec![
                "H",
                "mean_e",
                "std_e",
                "mean_abs_u_ncm",
                "max_u_ncm",
                "min_u_ncm",
                "ts_over_tr",
                "gen_per_ts",
                "rollouts_per_tc",
            ],
            row: |c, r| {
                let h: f64 = c.label("H").parse().unwrap_or(1.0);
                vec![
                    int(c.label("H")),
                    Field::Num(mean(&e_of(r))),
                    Field::Num(std(&e_of(r))),
                    Field::Num(NCM * over(r, |x| x.mean_abs_u[0])),
                    Field::Num(NCM * over(r, |x| x.max_u[0])),
                    Field::Num(NCM * over(r, |x| x.min_u[0])),
                    Field::Num(over(r, |x| x.cpu_s / x.duration)),
                    Field::Num(over(r, RunRecord::generations_per_tc) / h),
                    Field::Num(over(r, RunRecord::rollouts_per_tc)),
                ]
            },
        }],
        figures: |plan, res| {
            let (Some(s), Some(pd)) = (res.trace(plan, "H2"), res.trace(plan, "pd")) else {
                return vec![];
            };
            let ncm = |tr: &Trace| -> Vec<(f64, f64)> {
                tr.series("u").iter().map(|(t, u)| (*t, NCM * u)).collect()
            };
            vec![
                (
                    "shaper-beam-response.png".into(),
                    Figure::stacked(
                        "Reference shaper PD+MPC, T_c = 2·T_s (chapter Fig. 20)",
                        vec![
                            Panel::new("(a) tip angle", "t (s)", "θ (rad)")
                                .with(
                                    Series::line("PD alone", pd.series("theta"))
                                        .stroked(Stroke::Dashed),
                                )
                                .with(Series::line("PD+MPC", s.series("theta"))),
                            Panel::new(
                                "(b) control effort (saturation ±20 N·cm)",
                                "t (s)",
                                "u (N·cm)",
                            )
                            .with(Series::line("PD alone", ncm(pd)).stroked(Stroke::Dashed))
                            .with(Series::line("PD+MPC", ncm(s))),
                        ],
                    ),
                ),
                (
                    "shaper-beam-reference.png".into(),
                    Figure::stacked(
                        "Shaped reference and motor position, T_c = 2·T_s (chapter Fig. 21)",
                        vec![
                            Panel::new("(a) shaped reference r_s", "t (s)", "r_s (rad)")
                                .with(Series::line("", s.series("setpoint"))),
                            Panel::new("(b) motor (pendulum) position", "t (s)", "φ (rad)")
                                .with(Series::line("", s.series("phi"))),
                        ],
                    ),
                ),
            ]
        },
    }
}

// ---------------------------------------------------------------- robot

fn robot_cfg(exp: u32) -> Edit {
    let e = Edit::of(ROBOT);
    match exp {
        1 => e.remove("mpc.penalty").each("mpc.input", |i, t| {
            t.remove("u");
            let du = if i == 0 { 6.0 } else { 2.0 };
            t.insert("du".into(), Value::Array(vec![(-du).into(), du.into()]));
        }),
        2 => e.remove("mpc.penalty"),
        _ => e,
    }
}

fn robot(p: Params) -> Plan {
    let cells = (1..=3)
        .map(|x| {
            cell(
                0,
                &[("exp", x.to_string())],
                &robot_cfg(x),
                secs(&p, 16.0),
                runs(&p, 20),
            )
        })
        .collect();
    let d = secs(&p, 16.0);
    Plan {
        name: "robot",
        params: p,
        cells,
        traces: ["exp1", "exp2", "exp3"]
            .iter()
            .enumerate()
            .map(|(i, id)| TraceJob {
                id,
                config: robot_cfg(i as u32 + 1).text(),
                duration: d,
            })
            .collect(),
        tables: vec![TableSpec {
            stem: "robot".into(),
            title: "Table 12: the arm with T_c = 2·T_s, 10 generations per T_c (maxima of absolute values, mean over runs; e in m, u in N·m, rates in rad/s)".into(),
            columns: vec![
                "exp",
                "e_mean",
                "e_max",
                "u1_max",
                "u2_max",
                "du1_max",
                "du2_max",
                "th1dot_max",
                "th2dot_max",
                "ts_over_tr",
                "gen_per_ts",
                "rollouts_per_tc",
            ],
            row: |c, r| {
                let absmax = |x: &RunRecord, i: usize| x.max_u[i].abs().max(x.min_u[i].abs());
                vec![
                    int(c.label("exp")),
                    Field::Num(mean(&e_of(r))),
                    Field::Num(over(r, |x| x.max_e)),
                    Field::Num(over(r, |x| absmax(x, 0))),
                    Field::Num(over(r, |x| absmax(x, 1))),
                    Field::Num(over(r, |x| x.max_du[0])),
                    Field::Num(over(r, |x| x.max_du[1])),
                    Field::Num(over(r, |x| x.max_rate[0])),
                    Field::Num(over(r, |x| x.max_rate[1])),
                    Field::Num(over(r, |x| x.cpu_s / x.duration)),
                    Field::Num(over(r, RunRecord::generations_per_tc) / 2.0),
                    Field::Num(over(r, RunRecord::rollouts_per_tc)),
                ]
            },
        }],
        figures: robot_figures,
    }
}

fn robot_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    let mut out = Vec::new();
    let what = [
        (1, "constraints on inputs and rates disabled", (24, 25)),
        (2, "only the input constraints active", (26, 27)),
        (
            3,
            "input constraints and joint-rate penalties active",
            (28, 29),
        ),
    ];
    for (n, desc, (fa, fb)) in what {
        let Some(tr) = res.trace(plan, &format!("exp{n}")) else {
            continue;
        };
        let path = |a: &str, b: &str| -> Vec<(f64, f64)> {
            tr.column(a).into_iter().zip(tr.column(b)).collect()
        };
        let (x, y, xr, yr) = (
            tr.column("x"),
            tr.column("y"),
            tr.column("x_ref"),
            tr.column("y_ref"),
        );
        let err: Vec<(f64, f64)> = (0..x.len())
            .map(|k| {
                (
                    tr.column("t")[k],
                    ((x[k] - xr[k]).powi(2) + (y[k] - yr[k]).powi(2)).sqrt(),
                )
            })
            .collect();
        out.push((
            format!("robot-exp{n}-tracking.png"),
            Figure {
                title: format!("Arm, experiment {n}: {desc} (chapter Fig. {fa})"),
                columns: 2,
                panels: vec![
                    Panel::new("Tip path", "x (m)", "y (m)")
                        .with(
                            Series::line("reference", path("x_ref", "y_ref"))
                                .stroked(Stroke::Dashed),
                        )
                        .with(Series::line("tip", path("x", "y"))),
                    Panel::new("Tracking error", "t (s)", "|e(k)| (m)").with(Series::line("", err)),
                ],
            },
        ));
        let mut rates = Panel::new("Joint rates", "t (s)", "rate (rad/s)")
            .with(Series::line("dθ/dt (joint 1)", tr.series("theta_dot")))
            .with(Series::line("dφ/dt (joint 2)", tr.series("phi_dot")));
        if n == 3 {
            let t = tr.column("t");
            let (t0, t1) = (
                t.first().copied().unwrap_or(0.0),
                t.last().copied().unwrap_or(1.0),
            );
            rates = rates
                .with(
                    Series::line("penalty bound ±0.9", vec![(t0, 0.9), (t1, 0.9)])
                        .stroked(Stroke::Dashed),
                )
                .with(
                    Series::line("", vec![(t0, -0.9), (t1, -0.9)])
                        .stroked(Stroke::Dashed)
                        .coloured(2),
                );
        }
        out.push((
            format!("robot-exp{n}-inputs.png"),
            Figure::stacked(
                format!("Arm, experiment {n}: shaped torques and joint rates (chapter Fig. {fb})"),
                vec![
                    Panel::new("Torques", "t (s)", "u (N·m)")
                        .with(Series::line("u1", tr.series("u1")))
                        .with(Series::line("u2", tr.series("u2"))),
                    rates,
                ],
            ),
        ));
    }
    out
}

// ---------------------------------------------------------------- ea-vs-grad

const CYCLES: [u32; 6] = [1, 2, 4, 8, 16, 32];
/// Table 2 / 11: N = 20, S = 2: one generation evaluates N − S children after the N
/// inherited candidates.
const EA_ROLLOUTS: (u32, u32) = (20, 18);

/// The comparison on `base`, whose interval is `per_tc` samples: cycles are counted per
/// T_s as the chapter's Tables 6 and 13 do.
fn versus(
    p: Params,
    name: &'static str,
    base: fn() -> Edit,
    per_tc: u32,
    duration: f64,
    figures: fn(&Plan, &Results) -> Vec<(String, Figure)>,
) -> Plan {
    let mut cells = Vec::new();
    for method in ["ea", "grad"] {
        for c in CYCLES {
            let e = base()
                .set("mpc.optimizer", method)
                .set("mpc.generations", i64::from(c * per_tc));
            cells.push(cell(
                0,
                &[("method", method.into()), ("cycles", c.to_string())],
                &e,
                secs(&p, duration),
                runs(&p, 20),
            ));
        }
    }
    // Equal budgets: the EA's rollouts per T_c at each cycle count, given to each
    // optimizer, the memetic one (EA, then gradient steps from its best) included.
    for method in ["ea", "grad", "memetic"] {
        for c in CYCLES {
            let budget = EA_ROLLOUTS.0 + EA_ROLLOUTS.1 * c * per_tc;
            let e = base()
                .set("mpc.optimizer", method)
                .set("mpc.generations", i64::from(budget))
                .set("mpc.rollout_budget", i64::from(budget));
            cells.push(cell(
                1,
                &[("method", method.into()), ("budget", budget.to_string())],
                &e,
                secs(&p, duration),
                runs(&p, 20),
            ));
        }
    }
    Plan {
        name,
        params: p,
        cells,
        traces: vec![],
        tables: vec![
            TableSpec {
                stem: name.into(),
                title: "At equal cycles (one EA generation or one gradient step) per T_s".into(),
                columns: vec!["method", "cycles", "mean_e", "std_e", "sims_per_tc", "ts_over_tr"],
                row: |c, r| {
                    vec![
                        text(c.label("method")),
                        int(c.label("cycles")),
                        Field::Num(mean(&e_of(r))),
                        Field::Num(std(&e_of(r))),
                        Field::Num(over(r, RunRecord::rollouts_per_tc)),
                        Field::Num(over(r, |x| x.cpu_s / x.duration)),
                    ]
                },
            },
            TableSpec {
                stem: format!("{name}-budget"),
                title: "At equal rollout budgets per T_c (the EA's budget at 1..32 cycles per T_s, given to each optimizer)".into(),
                columns: vec!["method", "budget", "mean_e", "std_e", "sims_per_tc", "cycles_per_tc", "ts_over_tr"],
                row: |c, r| {
                    vec![
                        text(c.label("method")),
                        int(c.label("budget")),
                        Field::Num(mean(&e_of(r))),
                        Field::Num(std(&e_of(r))),
                        Field::Num(over(r, RunRecord::rollouts_per_tc)),
                        Field::Num(over(r, RunRecord::generations_per_tc)),
                        Field::Num(over(r, |x| x.cpu_s / x.duration)),
                    ]
                },
            },
        ],
        figures,
    }
}

fn versus_figure_beam(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    versus_figure(plan, res, "mbpc case A, H = 1 (Table 6)", "ē (rad)")
}

fn versus_figure_robot(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    versus_figure(plan, res, "robot Exp 2 (Table 13)", "ē (m)")
}

fn versus_figure(plan: &Plan, res: &Results, what: &str, unit: &str) -> Vec<(String, Figure)> {
    let curve =
        |table: usize, method: &str, x: fn(&Cell, &[&RunRecord]) -> f64| -> Vec<(f64, f64)> {
            plan.cells
                .iter()
                .enumerate()
                .filter(|(_, c)| c.table == table && c.label("method") == method)
                .filter_map(|(i, c)| res.cell(i).map(|r| (x(c, &r), mean(&e_of(&r)))))
                .collect()
        };
    let cycles = |c: &Cell, _: &[&RunRecord]| c.label("cycles").parse().unwrap_or(1.0);
    let sims = |_: &Cell, r: &[&RunRecord]| over(r, RunRecord::rollouts_per_tc);
    let mut a = Panel::new("At equal cycles", "cycles per T_s", unit);
    let mut b = Panel::new("At equal rollouts (both tables)", "rollouts per T_c", unit);
    // Both axes logarithmic: cycles and rollouts span decades, and so does the arm's ē.
    for p in [&mut a, &mut b] {
        p.log_x = true;
        p.log_y = true;
    }
    for (m, label) in [("ea", "EA"), ("grad", "gradient"), ("memetic", "memetic")] {
        let at_cycles = curve(0, m, cycles);
        if !at_cycles.is_empty() {
            a = a.with(Series::line(label, at_cycles).stroked(Stroke::Marked));
        }
        let mut pts = curve(0, m, sims);
        pts.extend(curve(1, m, sims));
        pts.sort_by(|p, q| p.0.total_cmp(&q.0));
        b = b.with(Series::line(label, pts).stroked(Stroke::Marked));
    }
    if a.series.iter().all(|s| s.points.is_empty()) {
        return vec![];
    }
    vec![(
        format!("{}.png", plan.name),
        Figure {
            title: format!("EA against the gradient baseline, {what}"),
            panels: vec![a, b],
            columns: 2,
        },
    )]
}

fn ea_vs_grad_beam(p: Params) -> Plan {
    versus(
        p,
        "ea-vs-grad-beam",
        || mbpc("A", 1, 1),
        1,
        10.0,
        versus_figure_beam,
    )
}

fn ea_vs_grad_robot(p: Params) -> Plan {
    versus(
        p,
        "ea-vs-grad-robot",
        || robot_cfg(2),
        2,
        16.0,
        versus_figure_robot,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_configuration_of_every_plan_is_valid() {
        let p = Params {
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
            .run(&crate::sim::RunOptions {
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
