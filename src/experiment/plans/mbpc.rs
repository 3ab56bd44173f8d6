//! `mbpc-grid`: the model-based controller over the K × H grid (Tables 4-5), cases A and
//! B, and its figures.

use super::{
    cell, cols, duration_or, int_label, mean, mean_errors, over, runs_or, std, text_label, Cell,
    Config, Edit, Field, Figure, Panel, Plan, PlanSettings, Results, RunRecord, Series, Stroke,
    TableSpec, Trace, TraceJob, BEAM_MBPC,
};

pub(super) const KS: [u32; 6] = [1, 2, 4, 8, 16, 32];

pub(super) const HS: [u32; 5] = [1, 2, 4, 8, 16];

/// Case B: the prediction model's pendulum is 30 % heavier than the plant's 0.070 kg.
pub(super) const CASE_B_MASS: f64 = 1.3 * 0.070;

pub(super) fn mbpc(case: &str, k: u32, h: u32) -> Edit {
    let e = Edit::of(BEAM_MBPC)
        .set("mpc.generations", i64::from(k))
        .set("mpc.interval", i64::from(h));
    if case == "B" {
        e.set("model.beam.m", CASE_B_MASS)
    } else {
        e
    }
}

pub(super) fn mbpc_grid(p: PlanSettings) -> Plan {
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
                    duration_or(&p, 10.0),
                    runs_or(&p, 20),
                ));
            }
        }
    }
    let d = duration_or(&p, 10.0);
    // Table 2's K = 5, H = 1 for Figs. 4-7; without adaptation α = 1 (no σ).
    let fixed = mbpc("A", 5, 1)
        .remove("mpc.ea.sigma")
        .set("mpc.ea.random_region", "full");
    let free = Edit::of(BEAM_MBPC)
        .remove("mpc")
        .remove("model")
        .set("controller.kind", "free");
    Plan {
        plants: crate::config::plants::Registry::builtin(),
        grid: None,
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
            columns: cols(&[
                "case",
                "K",
                "H",
                "runs",
                "mean_e",
                "std_e",
                "rollouts_per_tc",
            ]),
            row: mbpc_row,
        }],
        figures: mbpc_figures,
    }
}

pub(super) fn increments(tr: &Trace, col: &str) -> Vec<(f64, f64)> {
    let s = tr.series(col);
    s.windows(2).map(|w| (w[1].0, w[1].1 - w[0].1)).collect()
}

pub(super) fn mbpc_figures(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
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
                    // One increment per sample: points, so that two series that both
                    // bang between ±ΔU do not become one block of strokes.
                    .with(
                        Series::line("α = 1 (no adaptation)", increments(f, "phi_dd"))
                            .stroked(Stroke::Points),
                    )
                    .with(
                        Series::line("adaptive α(k)", increments(a, "phi_dd"))
                            .stroked(Stroke::Points),
                    ),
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
pub(super) fn trace_config(plan: &Plan, id: &str) -> Option<Config> {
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
pub(super) fn realigned_prediction(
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

/// A row of the `mbpc` table from the runs of one cell.
fn mbpc_row(c: &Cell, r: &[&RunRecord]) -> Vec<Field> {
    vec![
        text_label(c.label("case")),
        int_label(c.label("K")),
        int_label(c.label("H")),
        Field::Int(r.len() as i64),
        Field::Num(mean(&mean_errors(r))),
        Field::Num(std(&mean_errors(r))),
        Field::Num(over(r, RunRecord::rollouts_per_tc)),
    ]
}
