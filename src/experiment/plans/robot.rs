//! `robot`: the two-link arm tracking the rectangle, Exp 1-3 (Table 12) and its figures.

use super::{
    cell, cols, duration_or, int_label, mean, mean_errors, over, runs_or, Cell, Edit, Field,
    Figure, Panel, Plan, PlanSettings, Results, RunRecord, Series, Stroke, TableSpec, Trace,
    TraceJob, Value, ROBOT,
};

pub(super) fn robot_cfg(exp: u32) -> Edit {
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

pub(super) fn robot(p: PlanSettings) -> Plan {
    let cells = (1..=3)
        .map(|x| {
            cell(
                0,
                &[("exp", x.to_string())],
                &robot_cfg(x),
                duration_or(&p, 16.0),
                runs_or(&p, 20),
            )
        })
        .collect();
    let d = duration_or(&p, 16.0);
    Plan {
        plants: crate::config::plants::Registry::builtin(),
        grid: None,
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
            columns: cols(&[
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
            ]),
            row: robot_row,
        }],
        figures: robot_figures,
    }
}

pub(super) fn robot_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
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
        out.push(tracking_figure(tr, n, desc, fa));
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

/// A row of the `robot` table from the runs of one cell.
fn robot_row(c: &Cell, r: &[&RunRecord]) -> Vec<Field> {
    let absmax = |x: &RunRecord, i: usize| x.max_u[i].abs().max(x.min_u[i].abs());
    vec![
        int_label(c.label("exp")),
        Field::Num(mean(&mean_errors(r))),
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
}

/// Experiment `n`'s tip path against the rectangle, and |e(k)| (chapter Fig. `fig`).
fn tracking_figure(tr: &Trace, n: u32, desc: &str, fig: u32) -> (String, Figure) {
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
    (
        format!("robot-exp{n}-tracking.png"),
        Figure {
            title: format!("Arm, experiment {n}: {desc} (chapter Fig. {fig})"),
            columns: 2,
            panels: vec![
                // The reference last, dashed: drawn over the tip, it stays visible where
                // the tip follows it.
                Panel::new("Tip path", "x (m)", "y (m)")
                    .with(Series::line("tip", path("x", "y")).coloured(0))
                    .with(
                        Series::line("reference", path("x_ref", "y_ref"))
                            .stroked(Stroke::Dashed)
                            .coloured(6),
                    ),
                Panel::new("Tracking error", "t (s)", "|e(k)| (m)").with(Series::line("", err)),
            ],
        },
    )
}
