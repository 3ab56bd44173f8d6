//! `ea-vs-grad-beam` and `ea-vs-grad-robot`: the EA against the gradient baseline at
//! equal cycles and at equal rollout budgets (Tables 6 and 13).

use super::{
    cell, cols, duration_or, int_label, mbpc, mean, mean_errors, over, robot_cfg, runs_or, std,
    text_label, Cell, Edit, Field, Figure, Panel, Plan, PlanSettings, Results, RunRecord, Series,
    Stroke, TableSpec,
};

pub(super) const CYCLES: [u32; 6] = [1, 2, 4, 8, 16, 32];

/// Table 2 / 11: N = 20, S = 2: one generation evaluates N − S children after the N
/// inherited candidates.
pub(super) const EA_ROLLOUTS: (u32, u32) = (20, 18);

/// The spec's baseline for both tables: forward differences and a monotone backtracking
/// step (`[mpc.grad]` otherwise defaults to exact derivatives and a nonmonotone
/// acceptance, which `docs/performance.md` compares at equal time).
fn spec_baseline(e: Edit, method: &str) -> Edit {
    if method == "ea" {
        return e;
    }
    e.set("mpc.grad.derivatives", "differences")
        .set("mpc.grad.memory", 1)
}

/// The comparison on `base`, whose interval is `per_tc` samples: cycles are counted per
/// T_s as the chapter's Tables 6 and 13 do.
pub(super) fn versus(
    p: PlanSettings,
    name: &'static str,
    base: fn() -> Edit,
    per_tc: u32,
    duration: f64,
    figures: fn(&Plan, &Results) -> Vec<(String, Figure)>,
) -> Plan {
    let mut cells = Vec::new();
    for method in ["ea", "grad"] {
        for c in CYCLES {
            let e = spec_baseline(base(), method)
                .set("mpc.optimizer", method)
                .set("mpc.generations", i64::from(c * per_tc));
            cells.push(cell(
                0,
                &[("method", method.into()), ("cycles", c.to_string())],
                &e,
                duration_or(&p, duration),
                runs_or(&p, 20),
            ));
        }
    }
    // Equal budgets: the EA's rollouts per T_c at each cycle count, given to each
    // optimizer, the memetic one (EA, then gradient steps from its best) included.
    for method in ["ea", "grad", "memetic"] {
        for c in CYCLES {
            let budget = EA_ROLLOUTS.0 + EA_ROLLOUTS.1 * c * per_tc;
            let e = spec_baseline(base(), method)
                .set("mpc.optimizer", method)
                .set("mpc.generations", i64::from(budget))
                .set("mpc.rollout_budget", i64::from(budget));
            cells.push(cell(
                1,
                &[("method", method.into()), ("budget", budget.to_string())],
                &e,
                duration_or(&p, duration),
                runs_or(&p, 20),
            ));
        }
    }
    Plan {
        plants: crate::config::plants::Registry::builtin(),
        grid: None,
        name,
        params: p,
        cells,
        traces: vec![],
        tables: vec![
            TableSpec {
                stem: name.into(),
                title: "At equal cycles (one EA generation or one gradient step) per T_s".into(),
                columns: cols(&["method", "cycles", "mean_e", "std_e", "sims_per_tc", "ts_over_tr"]),
                row: cycles_row,
            },
            TableSpec {
                stem: format!("{name}-budget"),
                title: "At equal rollout budgets per T_c (the EA's budget at 1..32 cycles per T_s, given to each optimizer)".into(),
                columns: cols(&["method", "budget", "mean_e", "std_e", "sims_per_tc", "cycles_per_tc", "ts_over_tr"]),
                row: budget_row,
            },
        ],
        figures,
    }
}

pub(super) fn versus_figure_beam(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    versus_figure(plan, res, "mbpc case A, H = 1 (Table 6)", "ē (rad)")
}

pub(super) fn versus_figure_robot(plan: &Plan, res: &Results) -> Vec<(String, Figure)> {
    versus_figure(plan, res, "robot Exp 2 (Table 13)", "ē (m)")
}

pub(super) fn versus_figure(
    plan: &Plan,
    res: &Results,
    what: &str,
    unit: &str,
) -> Vec<(String, Figure)> {
    let curve =
        |table: usize, method: &str, x: fn(&Cell, &[&RunRecord]) -> f64| -> Vec<(f64, f64)> {
            plan.cells
                .iter()
                .enumerate()
                .filter(|(_, c)| c.table == table && c.label("method") == method)
                .filter_map(|(i, c)| res.cell(i).map(|r| (x(c, &r), mean(&mean_errors(&r)))))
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

pub(super) fn ea_vs_grad_beam(p: PlanSettings) -> Plan {
    versus(
        p,
        "ea-vs-grad-beam",
        || mbpc::mbpc("A", 1, 1),
        1,
        10.0,
        versus_figure_beam,
    )
}

pub(super) fn ea_vs_grad_robot(p: PlanSettings) -> Plan {
    versus(
        p,
        "ea-vs-grad-robot",
        || robot_cfg(2),
        2,
        16.0,
        versus_figure_robot,
    )
}

/// A row of the equal-cycles table.
fn cycles_row(c: &Cell, r: &[&RunRecord]) -> Vec<Field> {
    vec![
        text_label(c.label("method")),
        int_label(c.label("cycles")),
        Field::Num(mean(&mean_errors(r))),
        Field::Num(std(&mean_errors(r))),
        Field::Num(over(r, RunRecord::rollouts_per_tc)),
        Field::Num(over(r, |x| x.cpu_s / x.duration)),
    ]
}

/// A row of the equal-budget table.
fn budget_row(c: &Cell, r: &[&RunRecord]) -> Vec<Field> {
    vec![
        text_label(c.label("method")),
        int_label(c.label("budget")),
        Field::Num(mean(&mean_errors(r))),
        Field::Num(std(&mean_errors(r))),
        Field::Num(over(r, RunRecord::rollouts_per_tc)),
        Field::Num(over(r, RunRecord::generations_per_tc)),
        Field::Num(over(r, |x| x.cpu_s / x.duration)),
    ]
}
