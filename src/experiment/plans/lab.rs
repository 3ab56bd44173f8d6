//! `lab`: the laboratory plant with bounded and free inputs (Tables 7-8) and its figures.

use super::{
    cell, cols, duration_or, int_label, mean, mean_errors, over, realigned_prediction, runs_or,
    std, text_label, trace_config, Cell, Edit, Field, Figure, Panel, Plan, PlanSettings, Results,
    RunRecord, Series, Stroke, TableSpec, Trace, TraceJob, BEAM_LAB,
};

pub(super) const LAB_HS: [u32; 4] = [2, 4, 8, 16];

/// The lab's traces with the pendulum bounds (the daemon's default job), one per H.
pub(super) const BOUNDED_IDS: [&str; 4] = ["H2", "H4", "H8", "H16"];

/// The lab's traces without the pendulum bounds (the chapter's own setting).
pub(super) const FREE_IDS: [&str; 4] = [
    "H2-unbounded",
    "H4-unbounded",
    "H8-unbounded",
    "H16-unbounded",
];

pub(super) fn lab_cfg(h: u32, bounds: bool) -> Edit {
    let e = Edit::of(BEAM_LAB)
        .set("mpc.interval", i64::from(h))
        .set("mpc.generations", i64::from(h / 2))
        // The daemon's T_c/10 rule (ignored on the virtual clock, but checked).
        .set("mpc.deadline_margin", 0.1 * 0.04 * f64::from(h))
        // The chapter's law (eq. 17); the daemon's job keys α on the whole cost.
        .set("mpc.ea.adaptation", "error");
    if bounds {
        e
    } else {
        e.remove("mpc.penalty")
    }
}

pub(super) fn lab(p: PlanSettings) -> Plan {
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
                duration_or(&p, 10.0),
                runs_or(&p, 10),
            ));
        }
    }
    let d = duration_or(&p, 10.0);
    Plan {
        plants: crate::config::plants::Registry::builtin(),
        grid: None,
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
            columns: cols(&["H", "K", "runs", "mean_e", "std_e", "pendulum_bounds", "rollouts_per_tc"]),
            row: lab_row,
        }],
        figures: lab_figures,
    }
}

pub(super) fn lab_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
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
        crate::experiment::report::significant(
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
    if let Some(f) = prediction_figure(plan, traces[3]) {
        out.push(f);
    }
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

/// Fig. 13: the reduced model realigned every T_c = 16·T_s against the plant's θ.
fn prediction_figure(plan: &Plan, h16: &Trace) -> Option<(String, Figure)> {
    let cfg = trace_config(plan, BOUNDED_IDS[3])?;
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
    Some((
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
    ))
}

/// A row of the `lab` table from the runs of one cell.
fn lab_row(c: &Cell, r: &[&RunRecord]) -> Vec<Field> {
    vec![
        int_label(c.label("H")),
        int_label(c.label("K")),
        Field::Int(r.len() as i64),
        Field::Num(mean(&mean_errors(r))),
        Field::Num(std(&mean_errors(r))),
        text_label(c.label("pendulum_bounds")),
        Field::Num(over(r, RunRecord::rollouts_per_tc)),
    ]
}
