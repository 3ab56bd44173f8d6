//! The EA's unit tests: operators against their definitions, pinning, budgets and
//! deadlines, and proptests of the bounds.

use super::*;
use crate::mpc::problem::{fixture, InputBlock};
use proptest::prelude::*;

fn block(u: Option<(f64, f64)>) -> InputBlock {
    fixture::block(8, u)
}

fn problem(blocks: Vec<InputBlock>) -> Problem {
    fixture::theta_abs(blocks)
}

fn start(u_prev: f64) -> Start {
    Start {
        x: vec![0.1, 0.0, 0.0, 0.0],
        u_prev: vec![u_prev],
        t: 0.0,
        tau_prev: vec![0.0],
        output_offset: vec![0.0],
    }
}

/// An EA whose population has been evaluated once (sorted, α set).
fn evaluated(settings: EaSettings, p: &mut Problem, st: &Start, seed: u64) -> Ea {
    let mut ea = Ea::new(p, settings, seed).unwrap();
    ea.start_interval(p, st, 1, 0);
    ea.solve(p, st, &Limits::generations(0));
    ea
}

fn decoded_within_bounds(p: &Problem, genes: &[i32], u_prev: f64, lo: f64, hi: f64) -> bool {
    let b = p.blocks()[0];
    let mut u = u_prev;
    genes.iter().all(|&g| {
        let du = b.decode(g);
        u += du;
        (0..=b.levels as i32).contains(&g)
            && du >= b.du_min - 1e-9
            && du <= b.du_max + 1e-9
            && u >= lo - 1e-9
            && u <= hi + 1e-9
    })
}

proptest! {
    // Regressions are kept beside this file (src/mpc/ea/tests.proptest-regressions).
    #![proptest_config(ProptestConfig {
        cases: 64,
        failure_persistence: Some(Box::new(
            proptest::test_runner::FileFailurePersistence::SourceParallel(
                "proptest-regressions",
            ),
        )),
        ..ProptestConfig::default()
    })]

    #[test]
    fn genes_stay_inside_rate_and_amplitude_bounds(
        seed in any::<u64>(),
        u_prev in -3.0f64..3.0,
        p_m in 0.0f64..=1.0,
        p_c in 0.0f64..=1.0,
        range in 0u32..6000,
    ) {
        let mut p = problem(vec![block(Some((-3.0, 3.0)))]);
        let st = start(u_prev);
        let s = EaSettings { p_mutation: p_m, p_crossover: p_c, mutation_range: range, ..EaSettings::chapter(None) };
        let mut ea = evaluated(s, &mut p, &st, seed);
        for c in 0..s.population {
            prop_assert!(decoded_within_bounds(&p, &ea.population()[c * 8..(c + 1) * 8], u_prev, -3.0, 3.0));
        }
        for _ in 0..3 {
            ea.breed(&p, &st);
            for c in 0..s.population - s.elite {
                prop_assert!(decoded_within_bounds(&p, &ea.children()[c * 8..(c + 1) * 8], u_prev, -3.0, 3.0));
            }
        }
    }

    #[test]
    fn pinning_a_commitment_keeps_every_heir_inside_the_bounds(
        seed in any::<u64>(),
        du in proptest::collection::vec(-0.33f64..0.33, 3),
    ) {
        let mut p = problem(vec![block(Some((-1.0, 1.0)))]);
        let st = start(0.0);
        let mut ea = evaluated(EaSettings::chapter(None), &mut p, &st, seed);
        ea.solve(&mut p, &st, &Limits::generations(3));
        ea.start_interval(&p, &st, 2, 3);
        ea.pin(&p, &st, &du);
        let b = p.blocks()[0];
        for c in 0..20 {
            let row = &ea.population()[c * 8..(c + 1) * 8];
            prop_assert!(decoded_within_bounds(&p, row, 0.0, -1.0, 1.0));
            for j in 0..3 {
                prop_assert!((b.decode(row[j]) - du[j]).abs() <= b.resolution() / 2.0 + 1e-12);
            }
        }
    }

    #[test]
    fn heredity_shifts_by_exactly_h_genes(seed in any::<u64>(), h in 1usize..8) {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let s = EaSettings::chapter(Some(0.001));
        let mut ea = evaluated(s, &mut p, &st, seed);
        let before: Vec<i32> = ea.population()[..s.heirs * 8].to_vec();
        ea.start_interval(&p, &st, h, 0);
        let l0 = p.blocks()[0].zero_gene();
        for c in 0..s.heirs {
            let old = &before[c * 8..(c + 1) * 8];
            let new = &ea.population()[c * 8..(c + 1) * 8];
            prop_assert_eq!(&new[..8 - h], &old[h..]);
            prop_assert!(new[8 - h..].iter().all(|&g| g == l0));
        }
    }

    #[test]
    fn elitism_never_loses_the_best(seed in any::<u64>()) {
        let mut p = problem(vec![block(None)]);
        let st = start(0.0);
        let mut ea = Ea::new(&p, EaSettings::chapter(Some(0.001)), seed).unwrap();
        ea.start_interval(&p, &st, 1, 0);
        let mut best = f64::INFINITY;
        for _ in 0..12 {
            let status = ea.solve(&mut p, &st, &Limits::generations(1));
            prop_assert!(status.best_cost <= best);
            best = status.best_cost;
        }
    }
}

#[test]
fn without_crossover_and_mutation_children_copy_parents_from_the_best_d() {
    let mut p = problem(vec![block(None)]);
    let st = start(0.0);
    let s = EaSettings {
        p_mutation: 0.0,
        p_crossover: 0.0,
        ..EaSettings::chapter(None)
    };
    let mut ea = evaluated(s, &mut p, &st, 7);
    let g = ea.genes();
    let pool: Vec<&[i32]> = (0..s.mating_pool)
        .map(|c| &ea.population()[c * g..(c + 1) * g])
        .collect();
    let pool: Vec<Vec<i32>> = pool.into_iter().map(|c| c.to_vec()).collect();
    ea.breed(&p, &st);
    for c in 0..s.population - s.elite {
        let child = &ea.children()[c * g..(c + 1) * g];
        assert!(
            pool.iter().any(|par| par == child),
            "child {c} is not a copy of a best-D parent"
        );
    }
}

#[test]
fn crossover_takes_every_gene_from_the_best_d() {
    let mut p = problem(vec![block(None)]);
    let st = start(0.0);
    let s = EaSettings {
        p_mutation: 0.0,
        p_crossover: 0.5,
        ..EaSettings::chapter(None)
    };
    let mut ea = evaluated(s, &mut p, &st, 11);
    let g = ea.genes();
    let pool: Vec<Vec<i32>> = (0..s.mating_pool)
        .map(|c| ea.population()[c * g..(c + 1) * g].to_vec())
        .collect();
    for _ in 0..20 {
        ea.breed(&p, &st);
        for c in 0..s.population - s.elite {
            for k in 0..g {
                let v = ea.children()[c * g + k];
                assert!(
                    pool.iter().any(|par| par[k] == v),
                    "gene {k} of child {c} from outside the best D"
                );
            }
        }
    }
}

#[test]
fn huge_sigma_shrinks_the_mutation_range_to_zero() {
    let mut p = problem(vec![block(None)]);
    let st = start(0.0);
    let s = EaSettings {
        p_mutation: 1.0,
        p_crossover: 0.0,
        sigma: Some(1e12),
        ..EaSettings::chapter(None)
    };
    let mut ea = evaluated(s, &mut p, &st, 3);
    assert!(ea.alpha() < 1e-9, "alpha {}", ea.alpha());
    let g = ea.genes();
    let pool: Vec<Vec<i32>> = (0..s.mating_pool)
        .map(|c| ea.population()[c * g..(c + 1) * g].to_vec())
        .collect();
    ea.breed(&p, &st);
    for c in 0..s.population - s.elite {
        assert!(pool
            .iter()
            .any(|par| par[..] == ea.children()[c * g..(c + 1) * g]));
    }
    // And with a small σ the same error gives α near 1.
    let s = EaSettings {
        sigma: Some(1e-6),
        ..s
    };
    let ea = evaluated(s, &mut p, &st, 3);
    assert!(ea.alpha() > 0.99, "alpha {}", ea.alpha());
}

#[test]
fn pinned_genes_are_never_searched() {
    let mut p = problem(vec![block(None)]);
    let st = start(0.0);
    let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
    ea.start_interval(&p, &st, 2, 3);
    let g = ea.genes();
    let first: Vec<i32> = ea.population()[..3].to_vec();
    for c in 0..20 {
        assert_eq!(&ea.population()[c * g..c * g + 3], &first[..]);
    }
    ea.solve(&mut p, &st, &Limits::generations(5));
    for c in 0..20 {
        assert_eq!(&ea.population()[c * g..c * g + 3], &first[..]);
    }
}

#[test]
fn deadline_stops_within_one_rollout() {
    let mut p = problem(vec![block(None)]);
    let st = start(0.0);
    let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
    ea.start_interval(&p, &st, 1, 0);
    let past = std::time::Instant::now();
    let status = ea.solve(&mut p, &st, &Limits::deadline(past));
    // An expired deadline still yields one evaluated, usable best.
    assert_eq!(status.rollouts, 1);
    assert!(status.deadline_hit);
    assert!(status.best_cost.is_finite());
}

#[test]
fn a_rollout_budget_stops_mid_generation() {
    let mut p = problem(vec![block(None)]);
    let st = start(0.0);
    let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
    ea.start_interval(&p, &st, 1, 0);
    // 20 for the inherited population, one generation of 18 children, 9 of the next.
    let limits = Limits::generations(100).with_max_rollouts(Some(47));
    let status = ea.solve(&mut p, &st, &limits);
    assert_eq!((status.rollouts, status.generations), (47, 1));
    assert!(status.best_cost.is_finite());
    // A budget of exactly N + K·(N − S) is K generations, random draws and all.
    let mut run = |limits: Limits| {
        let mut ea = Ea::new(&p, EaSettings::chapter(None), 5).unwrap();
        ea.start_interval(&p, &st, 1, 0);
        let status = ea.solve(&mut p, &st, &limits);
        (status.rollouts, status.best_cost, ea.population().to_vec())
    };
    let by_budget = run(Limits::generations(100).with_max_rollouts(Some(20 + 3 * 18)));
    assert_eq!(by_budget, run(Limits::generations(3)));
}

/// Keyed on the cost, α opens up while a penalty is broken and the tracked output is
/// still: the same start gives α ≈ 0 on Ē* (the chapter's law) and α ≈ 1 on J / W.
#[test]
fn alpha_keyed_on_the_cost_opens_up_while_a_penalty_is_broken() {
    use crate::mpc::problem::{Cost, PenaltyTerm};
    let cost = Cost {
        // φ (state 1) far past its bound for the whole horizon.
        penalties: vec![PenaltyTerm {
            state: 1,
            bound: 0.5,
            weight: 1.0,
        }],
        ..fixture::theta_abs_cost()
    };
    let mut p = Problem::new(
        Box::new(evompc_model::BeamReduced::default()),
        0.04,
        0.04,
        vec![block(None)],
        cost,
        None,
    )
    .unwrap();
    let st = Start {
        x: vec![0.0, 3.0, 0.0, 0.0],
        ..start(0.0)
    };
    let law = |adaptation, p: &mut Problem| {
        let s = EaSettings {
            sigma: Some(0.001),
            adaptation,
            ..EaSettings::chapter(None)
        };
        evaluated(s, p, &st, 3)
    };
    let by_error = law(Adaptation::Error, &mut p);
    let by_cost = law(Adaptation::Cost, &mut p);
    let w = p.tracking_weight();
    assert_eq!(w, 9.0, "one unit weight over samples 0..=8");
    let best = by_cost.population()[..by_cost.genes()].to_vec();
    let ev = p.rollout(&best, &st, None);
    assert!(
        ev.cost / w > 1.0,
        "the penalty dominates: J/W = {}",
        ev.cost / w
    );
    assert!(
        by_error.alpha() < 0.5 && by_cost.alpha() > 0.99,
        "α on Ē* {}, on J/W {}",
        by_error.alpha(),
        by_cost.alpha()
    );
}

/// A retuned tracking weight (the console's `mpc.track[i].weight`) moves W, so α keyed
/// on the cost follows the new J / W, not the file's.
#[test]
fn a_retuned_tracking_weight_moves_the_cost_keyed_alpha() {
    let mut p = problem(vec![block(None)]);
    let st = start(0.0);
    let s = EaSettings {
        sigma: Some(0.01),
        adaptation: Adaptation::Cost,
        ..EaSettings::chapter(None)
    };
    let mut ea = evaluated(s, &mut p, &st, 3);
    let mut heavier = fixture::theta_abs_cost();
    heavier.track[0].weight = 4.0;
    p.set_cost(&heavier);
    ea.retune(&heavier, s.sigma);
    ea.start_interval(&p, &st, 1, 0);
    ea.solve(&mut p, &st, &Limits::generations(0));
    let best = ea.population()[..ea.genes()].to_vec();
    let e = p.rollout(&best, &st, None).cost / p.tracking_weight();
    let want = 1.0 - (-(e * e) / 0.01).exp();
    assert!(
        (ea.alpha() - want).abs() < 1e-12,
        "α {} against {want} on J / W",
        ea.alpha()
    );
}
