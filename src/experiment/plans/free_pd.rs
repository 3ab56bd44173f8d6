//! `free-pd`: Table 9 rows Free and PD, the full beam free and under the inner PD; Fig. 19.

use super::{
    cell, cols, duration_or, mean, mean_errors, over, runs_or, text_label, Cell, Edit, Field,
    Figure, Panel, Plan, PlanSettings, Results, RunRecord, Series, Stroke, TableSpec, TraceJob,
    BEAM_FREE, BEAM_PD, NCM,
};

pub(super) fn free_pd(p: PlanSettings) -> Plan {
    let mut cells = Vec::new();
    for (name, base) in [("free", BEAM_FREE), ("pd", BEAM_PD)] {
        for t in [10.0, 15.0] {
            let d = duration_or(&p, t);
            cells.push(cell(
                0,
                &[("controller", name.into()), ("T", format!("{d}"))],
                &Edit::of(base),
                d,
                // Neither run has a random choice: one run is the row.
                runs_or(&p, 1),
            ));
        }
    }
    Plan {
        plants: crate::config::plants::Registry::builtin(),
        grid: None,
        name: "free-pd",
        params: p,
        cells,
        traces: vec![
            TraceJob {
                id: "free",
                config: Edit::of(BEAM_FREE).text(),
                duration: duration_or(&p, 15.0),
            },
            TraceJob {
                id: "pd",
                config: Edit::of(BEAM_PD).text(),
                duration: duration_or(&p, 15.0),
            },
        ],
        tables: vec![TableSpec {
            stem: "free-pd".into(),
            title: "Table 9, rows Free and PD (full beam, θ(0) = 0.1 rad)".into(),
            columns: cols(&[
                "controller",
                "T",
                "mean_e",
                "mean_abs_u_ncm",
                "max_u_ncm",
                "min_u_ncm",
            ]),
            row: free_pd_row,
        }],
        figures: free_pd_figures,
    }
}

/// A row of the `free_pd` table from the runs of one cell.
fn free_pd_row(c: &Cell, r: &[&RunRecord]) -> Vec<Field> {
    vec![
        text_label(c.label("controller")),
        Field::Num(c.label("T").parse().unwrap_or(0.0)),
        Field::Num(mean(&mean_errors(r))),
        Field::Num(NCM * over(r, |x| x.mean_abs_u[0])),
        Field::Num(NCM * over(r, |x| x.max_u[0])),
        Field::Num(NCM * over(r, |x| x.min_u[0])),
    ]
}

/// The `free_pd` figures from the traces.
fn free_pd_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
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
                    .with(Series::line("free", free.series("theta")).stroked(Stroke::Dashed))
                    .with(Series::line("PD", pd.series("theta"))),
                Panel::new("(b) PD control effort", "t (s)", "u (N·cm)")
                    .with(Series::line("PD", u)),
            ],
        ),
    )]
}
