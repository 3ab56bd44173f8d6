//! `shaper-beam`: the predictive reference shaper over the inner PD (Table 9) and its
//! figures.

use super::{
    cell, cols, duration_or, int_label, mean, mean_errors, over, runs_or, std, Cell, Edit, Field,
    Figure, Panel, Plan, PlanSettings, Results, RunRecord, Series, Stroke, TableSpec, Trace,
    TraceJob, BEAM_PD, BEAM_SHAPER, HS, NCM,
};

pub(super) fn shaper_cfg(h: u32) -> Edit {
    Edit::of(BEAM_SHAPER).set("mpc.interval", i64::from(h))
}

pub(super) fn shaper_beam(p: PlanSettings) -> Plan {
    let cells = HS
        .iter()
        .map(|h| {
            cell(
                0,
                &[("H", h.to_string())],
                &shaper_cfg(*h),
                duration_or(&p, 15.0),
                runs_or(&p, 20),
            )
        })
        .collect();
    let d = duration_or(&p, 15.0);
    Plan {
        plants: crate::config::plants::Registry::builtin(),
        grid: None,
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
            columns: cols(&[
                "H",
                "mean_e",
                "std_e",
                "mean_abs_u_ncm",
                "max_u_ncm",
                "min_u_ncm",
                "ts_over_tr",
                "gen_per_ts",
                "rollouts_per_tc",
            ]),
            row: shaper_row,
        }],
        figures: shaper_figures,
    }
}

/// A row of the `shaper` table from the runs of one cell.
fn shaper_row(c: &Cell, r: &[&RunRecord]) -> Vec<Field> {
    let h: f64 = c.label("H").parse().unwrap_or(1.0);
    vec![
        int_label(c.label("H")),
        Field::Num(mean(&mean_errors(r))),
        Field::Num(std(&mean_errors(r))),
        Field::Num(NCM * over(r, |x| x.mean_abs_u[0])),
        Field::Num(NCM * over(r, |x| x.max_u[0])),
        Field::Num(NCM * over(r, |x| x.min_u[0])),
        Field::Num(over(r, |x| x.cpu_s / x.duration)),
        Field::Num(over(r, RunRecord::generations_per_tc) / h),
        Field::Num(over(r, RunRecord::rollouts_per_tc)),
    ]
}

/// The `shaper` figures from the traces.
fn shaper_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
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
                        .with(Series::line("PD alone", pd.series("theta")).stroked(Stroke::Dashed))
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
}
