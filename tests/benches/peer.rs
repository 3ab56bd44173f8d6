//! The peer benchmark: evompc's optimizers against PANOC (OpEn's
//! `optimization_engine`) on the same problem, in the same run.
//!
//! 1. criterion: the time of one interval of mbpc case A (config/beam-mbpc.toml, H = 1,
//!    from the plant's initial state) for the EA at K = 32, the gradient baseline at 32
//!    steps, the memetic optimizer at K = 32, the EA and the memetic optimizer on 2
//!    islands at K = 32, PANOC from
//!    the warm start (32 iterations) and PANOC with 4 starts × 32 iterations.
//! 2. quality against time: the closed loop on the virtual clock at a ladder of budgets
//!    per method, 3 seeds each; ē against the measured wall time per interval of the
//!    optimizer's `solve`, for mbpc case A (10 s, mean |θ|) and for robot Exp 2 (16 s,
//!    mean tip error, the batched path the file runs and the EA's scalar one). Written to
//!    `target/peer/quality-vs-time{,-arm}.{csv,png}`, with ē at 2 ms per interval
//!    interpolated on each curve and, for every budget from 0.25 to 8 ms, the best ē any
//!    ladder point reached within it: evompc on one thread, on two, and PANOC with the
//!    exact gradient.
//!
//! Run: `cargo bench --bench peer` (about twenty minutes on two cores);
//! `EVOMPC_PEER_CASES=arm` (or `beam`) sweeps one case alone.
//! `EVOMPC_PEER_FROM=docs/performance` measures nothing: it reads the sweeps' CSVs there
//! and redraws their figures and summaries (after a change to how figures are drawn).
//! `cargo bench --bench peer -- --quick` shortens criterion's part only.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

#[path = "../suite/peer/panoc.rs"]
mod panoc;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use criterion::Criterion;
use evompc::config::{Config, ControllerSpec};
use evompc::figure::{Figure, Panel, Series, Stroke};
use evompc::mpc::ea::{Ea, EaSettings};
use evompc::mpc::grad::{Derivatives, Grad, GradSettings};
use evompc::mpc::islands::{Islands, Member};
use evompc::mpc::memetic::Memetic;
use evompc::mpc::planner::{OptimizerFactory, Planner, Schedule, Snapshot};
use evompc::mpc::problem::{Problem, Start};
use evompc::mpc::sampling::{Sampler, SamplingSettings};
use evompc::mpc::{Limits, MpcSpec, Optimizer, Status};
use evompc::sim::Simulation;
use evompc::RunOptions;

fn config() -> Config {
    Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam-mbpc.toml"))
        .expect("shipped config")
}

fn spec(cfg: &Config) -> MpcSpec {
    match cfg.controller() {
        ControllerSpec::Mpc(s) => (**s).clone(),
        _ => panic!("the peer benchmark's configs are MPC configs"),
    }
}

/// The methods compared.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Method {
    Ea,
    Grad,
    Memetic,
    Islands,
    MemeticIslands,
    Panoc(usize),
    /// PANOC given the problem's exact gradient (reverse mode), `starts` starts.
    PanocExact(usize),
    /// The gradient optimizer on forward differences.
    GradDifferences,
    /// The sampling planners.
    Mppi,
    Cem,
    /// MPPI on 2 islands.
    MppiIslands,
}

impl Method {
    fn label(self) -> String {
        match self {
            Method::Ea => "EA".into(),
            Method::Grad => "gradient".into(),
            Method::Memetic => "memetic".into(),
            Method::Islands => "EA, 2 islands".into(),
            Method::MemeticIslands => "memetic, 2 islands".into(),
            Method::Panoc(1) => "PANOC, warm start".into(),
            Method::Panoc(s) => format!("PANOC, {s} starts"),
            Method::PanocExact(1) => "PANOC, exact gradient, warm start".into(),
            Method::PanocExact(s) => format!("PANOC, exact gradient, {s} starts"),
            Method::GradDifferences => "gradient, differences".into(),
            Method::Mppi => "MPPI".into(),
            Method::Cem => "CEM".into(),
            Method::MppiIslands => "MPPI, 2 islands".into(),
        }
    }
}

/// A method on the scalar or the batched evaluation path (`[mpc] batch`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Run {
    method: Method,
    batched: bool,
}

impl Run {
    fn label(self) -> String {
        let l = self.method.label();
        if self.batched {
            format!("{l}, batched")
        } else {
            l
        }
    }
}

/// The methods compared, in the order of the table and the legend.
const RUNS: [Run; 16] = [
    Run {
        method: Method::Ea,
        batched: false,
    },
    Run {
        method: Method::Grad,
        batched: false,
    },
    Run {
        method: Method::Memetic,
        batched: false,
    },
    Run {
        method: Method::Islands,
        batched: false,
    },
    Run {
        method: Method::Ea,
        batched: true,
    },
    Run {
        method: Method::Grad,
        batched: true,
    },
    Run {
        method: Method::GradDifferences,
        batched: true,
    },
    Run {
        method: Method::Memetic,
        batched: true,
    },
    Run {
        method: Method::MemeticIslands,
        batched: true,
    },
    Run {
        method: Method::Mppi,
        batched: true,
    },
    Run {
        method: Method::Cem,
        batched: true,
    },
    Run {
        method: Method::MppiIslands,
        batched: true,
    },
    Run {
        method: Method::Panoc(1),
        batched: false,
    },
    Run {
        method: Method::Panoc(4),
        batched: false,
    },
    Run {
        method: Method::PanocExact(1),
        batched: false,
    },
    Run {
        method: Method::PanocExact(4),
        batched: false,
    },
];

/// The optimizer of `method` for `problem`, the EA's settings from the shipped file.
/// `panoc`: how PANOC is set up for the case ([`PanocSetup`]).
fn build(
    method: Method,
    spec: &MpcSpec,
    ts: f64,
    problem: &Problem,
    (seed, panoc): (u64, PanocSetup),
) -> Box<dyn Optimizer> {
    let Some(&ea) = spec.optimizer.get::<EaSettings>() else {
        panic!("the peer benchmark's configs run the EA")
    };
    let memetic = evompc::mpc::memetic::MemeticSettings::new(ea, Default::default());
    match method {
        Method::Ea => Box::new(Ea::new(problem, ea, seed).expect("ea")),
        Method::Grad => Box::new(Grad::new(problem, Default::default())),
        Method::GradDifferences => Box::new(Grad::new(
            problem,
            GradSettings {
                derivatives: Derivatives::Differences,
                ..Default::default()
            },
        )),
        Method::Mppi => {
            Box::new(Sampler::new(problem, SamplingSettings::mppi(), seed).expect("mppi"))
        }
        Method::Cem => Box::new(Sampler::new(problem, SamplingSettings::cem(), seed).expect("cem")),
        Method::Memetic => Box::new(Memetic::new(problem, memetic, seed).expect("memetic")),
        Method::Islands | Method::MemeticIslands | Method::MppiIslands => {
            let members = (0..2)
                .map(|i| match method {
                    Method::Islands => {
                        Box::new(Ea::new(problem, ea, seed + i).expect("ea")) as Member
                    }
                    Method::MppiIslands => Box::new(
                        Sampler::new(problem, SamplingSettings::mppi(), seed + i).expect("mppi"),
                    ),
                    _ => Box::new(Memetic::new(problem, memetic, seed + i).expect("memetic")),
                })
                .collect();
            let n = spec.model.state_dim();
            let m = spec.blocks.len();
            let start = Start {
                x: vec![0.0; n],
                u_prev: vec![0.0; m],
                t: 0.0,
                tau_prev: vec![0.0; m],
                output_offset: vec![0.0; spec.cost.track.len()],
            };
            Box::new(
                Islands::new(members, vec![spec.problem(ts).expect("problem")], &start)
                    .expect("islands"),
            )
        }
        Method::Panoc(s) => Box::new(panoc.apply(panoc::Panoc::new(problem, s, seed))),
        Method::PanocExact(s) => Box::new(
            panoc
                .apply(panoc::Panoc::new(problem, s, seed).with_exact_gradient(problem))
                .with_smoothing(panoc.smoothing),
        ),
    }
}

/// An optimizer whose `solve` time is added up.
struct Timed {
    inner: Box<dyn Optimizer>,
    ns: Arc<AtomicU64>,
}

impl Optimizer for Timed {
    fn start_interval(&mut self, p: &Problem, s: &Start, shift: usize, pinned: usize) {
        self.inner.start_interval(p, s, shift, pinned)
    }
    fn pin(&mut self, p: &Problem, s: &Start, du: &[f64]) {
        self.inner.pin(p, s, du)
    }
    fn solve(&mut self, p: &mut Problem, s: &Start, l: &Limits) -> Status {
        let t = Instant::now();
        let st = self.inner.solve(p, s, l);
        self.ns
            .fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        st
    }
    fn best_increments(&self, p: &Problem, out: &mut [f64]) {
        self.inner.best_increments(p, out)
    }
}

fn one_interval(c: &mut Criterion) {
    let cfg = config();
    let spec = spec(&cfg);
    let ts = cfg.timing().sample_period();
    let mut group = c.benchmark_group("one interval of mbpc case A");
    for run in RUNS {
        let mut spec = spec.clone();
        spec.batch = run.batched;
        let (sp, m) = (spec.clone(), run.method);
        let make: OptimizerFactory =
            Box::new(move |p: &Problem| build(m, &sp, ts, p, (1, BEAM.panoc)));
        let mut planner = Planner::with_optimizer(&spec, ts, make).expect("planner");
        let mut snap = Snapshot::empty();
        snap.x[..cfg.plant().initial.len()].copy_from_slice(&cfg.plant().initial);
        let mut out = Schedule::with_capacity(planner.plan_len(), spec.blocks.len());
        let limits = Limits::generations(32);
        group.bench_function(run.label(), |b| {
            b.iter(|| {
                snap.k += 1;
                planner.plan(&snap, &limits, &mut out)
            })
        });
    }
    group.finish();
}

struct Point {
    run: Run,
    budget: u32,
    ms_per_interval: f64,
    mean_e: f64,
    std_e: f64,
}

/// One closed loop of the quality ladder: a shipped file, edited.
struct Case {
    /// Its name for `EVOMPC_PEER_CASES`.
    name: &'static str,
    /// The stem of the CSV and the figure in `target/peer/`.
    stem: &'static str,
    title: &'static str,
    /// The shipped file the case starts from, relative to the repository.
    file: &'static str,
    /// Removed from the file's `[mpc]` table (the arm's Exp 2 has no penalty).
    drop: &'static [&'static str],
    duration: f64,
    y_label: &'static str,
    /// A log ē axis, where the methods that track differ by far less than those that
    /// do not.
    log_y: bool,
    runs: &'static [Run],
    /// How PANOC is set up for the case: what serves it best there.
    panoc: PanocSetup,
}

/// PANOC's variables and gradient for one case. The beam: the increments as they are
/// and the plain subgradient (rounded |e| or scaled variables do worse there: 0.01475
/// instead of 0.01433 at 4 starts × 16). The arm: scaled by range and offset by 10
/// ([`panoc::Panoc::with_scaling`]), and |e| rounded within 0.5 Ē*
/// ([`panoc::Panoc::with_smoothing`]): unscaled PANOC reports convergence at iteration
/// 0 on the still arm, and with the plain subgradient it stays 0.23–0.36 m off the
/// rectangle at 8–32 iterations.
#[derive(Debug, Clone, Copy)]
struct PanocSetup {
    /// `Some(offset)`: scaled variables with that offset.
    scaling: Option<f64>,
    smoothing: f64,
}

impl PanocSetup {
    fn apply(self, p: panoc::Panoc) -> panoc::Panoc {
        match self.scaling {
            Some(offset) => p.with_scaling(offset),
            None => p,
        }
    }
}

/// mbpc case A (`config/beam-mbpc.toml`, H = 1), every method on both paths.
const BEAM: Case = Case {
    name: "beam",
    stem: "quality-vs-time",
    title: "mbpc case A, H = 1: quality against the optimizer's time per interval (3 seeds)",
    file: "config/beam-mbpc.toml",
    drop: &[],
    duration: 10.0,
    y_label: "ē = mean |θ| over 10 s (rad)",
    log_y: false,
    runs: &RUNS,
    panoc: PanocSetup {
        scaling: None,
        smoothing: 0.0,
    },
};

/// Robot Exp 2 (`config/robot-mpc.toml` without the joint-rate penalty), every evompc
/// method on the batched path the file runs by default.
const ARM: Case = Case {
    name: "arm",
    stem: "quality-vs-time-arm",
    title: "robot Exp 2: quality against the optimizer's time per interval (3 seeds)",
    file: "config/robot-mpc.toml",
    drop: &["penalty"],
    duration: 16.0,
    y_label: "ē = mean tip error over 16 s (m, log)",
    log_y: true,
    runs: &ARM_RUNS,
    panoc: PanocSetup {
        scaling: Some(10.0),
        smoothing: 0.5,
    },
};

const fn scalar(method: Method) -> Run {
    Run {
        method,
        batched: false,
    }
}

const fn batched(method: Method) -> Run {
    Run {
        method,
        batched: true,
    }
}

/// The arm's default path is the batched one; the EA's scalar path beside it.
const ARM_RUNS: [Run; 12] = [
    scalar(Method::Ea),
    batched(Method::Ea),
    batched(Method::Grad),
    batched(Method::GradDifferences),
    batched(Method::Memetic),
    batched(Method::MemeticIslands),
    batched(Method::Mppi),
    batched(Method::Cem),
    batched(Method::MppiIslands),
    scalar(Method::Panoc(1)),
    scalar(Method::PanocExact(1)),
    scalar(Method::PanocExact(4)),
];

impl Case {
    /// The case's configuration with `budget` cycles per interval on `run`'s path.
    fn config(&self, run: Run, budget: u32, seed: u64) -> Config {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(self.file);
        let text = std::fs::read_to_string(&path).expect("shipped config");
        let mut doc: toml::Table = text.parse().expect("shipped TOML");
        let mpc = doc
            .get_mut("mpc")
            .and_then(toml::Value::as_table_mut)
            .expect("[mpc]");
        for key in self.drop {
            mpc.remove(*key);
        }
        mpc.insert("generations".into(), i64::from(budget).into());
        mpc.insert("batch".into(), run.batched.into());
        let mut c = Config::parse(&doc.to_string(), &path).expect("edited config");
        c.set_seed(seed);
        c
    }

    /// (ms of `solve` per interval, ē) of one closed loop on the virtual clock.
    fn closed_loop(&self, run: Run, budget: u32, seed: u64) -> (f64, f64) {
        let c = self.config(run, budget, seed);
        let (method, sp, panoc) = (run.method, spec(&c), self.panoc);
        let ts = c.timing().sample_period();
        let ns = Arc::new(AtomicU64::new(0));
        let theirs = ns.clone();
        let make: OptimizerFactory = Box::new(move |p: &Problem| {
            Box::new(Timed {
                inner: build(method, &sp, ts, p, (seed, panoc)),
                ns: theirs,
            }) as Box<dyn Optimizer>
        });
        let out = Simulation::new(&c)
            .with_optimizer(make)
            .run(&RunOptions {
                duration: Some(self.duration),
                ..RunOptions::default()
            })
            .expect("closed loop");
        let ms = ns.load(Ordering::Relaxed) as f64 / 1e6 / out.plans.intervals.max(1) as f64;
        (ms, out.summary.mean_error)
    }
}

fn ladder(method: Method) -> &'static [u32] {
    match method {
        Method::Ea | Method::Islands | Method::Memetic | Method::MemeticIslands => {
            &[1, 2, 4, 8, 16, 32, 64, 128]
        }
        Method::Grad => &[1, 2, 4, 8, 16, 32, 64, 128, 256],
        Method::GradDifferences => &[1, 2, 4, 8, 16, 32, 64],
        Method::Mppi | Method::Cem | Method::MppiIslands => &[1, 2, 4, 8, 16, 32, 64, 128],
        Method::Panoc(1) | Method::PanocExact(1) => &[1, 2, 4, 8, 16, 32, 64, 128],
        Method::Panoc(_) | Method::PanocExact(_) => &[1, 2, 4, 8, 16, 32],
    }
}

/// ē at `ms` on a curve of (ms, ē) points, interpolated in log ms; `None` outside it.
fn at_ms(points: &[(f64, f64)], ms: f64) -> Option<f64> {
    points.windows(2).find_map(|w| {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        (x0 <= ms && ms <= x1 && x1 > x0).then(|| {
            let f = (ms.ln() - x0.ln()) / (x1.ln() - x0.ln());
            y0 + f * (y1 - y0)
        })
    })
}

/// The best ē of the points of `runs` that took at most `ms` per interval, and whose.
fn best_within(points: &[Point], ms: f64, keep: impl Fn(Run) -> bool) -> Option<(f64, String)> {
    points
        .iter()
        .filter(|p| keep(p.run) && p.ms_per_interval <= ms)
        .min_by(|a, b| a.mean_e.total_cmp(&b.mean_e))
        .map(|p| (p.mean_e, format!("{}, {}", p.run.label(), p.budget)))
}

/// Per-interval budgets of the issue-21 target: 0.25 to 8 ms.
const BUDGETS_MS: [f64; 6] = [0.25, 0.5, 1.0, 2.0, 4.0, 8.0];

/// The case's sweep: measured, or read back from `EVOMPC_PEER_FROM`'s CSV.
fn quality_vs_time(case: &Case) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/peer");
    std::fs::create_dir_all(&dir).expect("target/peer");
    println!("\n{}", case.title);
    let points = match std::env::var_os("EVOMPC_PEER_FROM") {
        Some(from) => read_points(case, &Path::new(&from).join(format!("{}.csv", case.stem))),
        None => measure(case),
    };
    let mut csv = String::from("method,budget,ms_per_interval,mean_e,std_e\n");
    for p in &points {
        csv += &format!(
            "{},{},{:.6},{:.6},{:.6}\n",
            p.run.label(),
            p.budget,
            p.ms_per_interval,
            p.mean_e,
            p.std_e
        );
    }
    std::fs::write(dir.join(format!("{}.csv", case.stem)), csv).expect("csv");
    report(case, &points, &dir);
}

/// A sweep written before (`docs/performance/`), so that its figure and summary can be
/// redrawn without measuring again: the figure of a measurement, not a new one.
fn read_points(case: &Case, path: &Path) -> Vec<Point> {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("EVOMPC_PEER_FROM: {}: {e}", path.display()));
    println!("(read back from {}, not measured)", path.display());
    text.lines()
        .skip(1)
        .map(|line| {
            // The label holds commas; the four numbers are the last fields.
            let f: Vec<&str> = line.rsplitn(5, ',').collect();
            let num = |i: usize| -> f64 {
                f[i].parse()
                    .unwrap_or_else(|e| panic!("{}: {line:?}: {e}", path.display()))
            };
            let run = *case
                .runs
                .iter()
                .find(|r| r.label() == f[4])
                .unwrap_or_else(|| {
                    panic!("{}: no run of {} is {:?}", path.display(), case.name, f[4])
                });
            Point {
                run,
                budget: num(3) as u32,
                ms_per_interval: num(2),
                mean_e: num(1),
                std_e: num(0),
            }
        })
        .collect()
}

/// The closed loop of every run of the case at every rung of its ladder, 3 seeds each.
fn measure(case: &Case) -> Vec<Point> {
    let seeds = [1u64, 2, 3];
    let mut points = Vec::new();
    for &r in case.runs {
        for &k in ladder(r.method) {
            let runs: Vec<(f64, f64)> = seeds.iter().map(|&s| case.closed_loop(r, k, s)).collect();
            let n = runs.len() as f64;
            let ms = runs.iter().map(|r| r.0).sum::<f64>() / n;
            let mean = runs.iter().map(|r| r.1).sum::<f64>() / n;
            let var = runs.iter().map(|r| (r.1 - mean).powi(2)).sum::<f64>() / (n - 1.0);
            println!(
                "{:<34} budget {k:>4}: {ms:>8.3} ms per interval, ē = {mean:.5} (sd {:.5})",
                r.label(),
                var.sqrt()
            );
            points.push(Point {
                run: r,
                budget: k,
                ms_per_interval: ms,
                mean_e: mean,
                std_e: var.sqrt(),
            });
        }
    }
    points
}

/// ē at 2 ms, the best within each budget, and the figure.
fn report(case: &Case, points: &[Point], dir: &Path) {
    let any_batched = case.runs.iter().any(|r| r.batched);
    // The scalar path and, where there is one, the batched path; PANOC on each.
    let mut panels: Vec<Panel> = [false, true]
        .into_iter()
        .filter(|&b| !b || any_batched)
        .map(|batched| {
            let mut p = Panel::new(
                if batched {
                    "batched evaluation ([mpc] batch = true)"
                } else {
                    "scalar evaluation"
                },
                "wall time of the search per interval T_c (ms, log)",
                case.y_label,
            );
            p.log_x = true;
            p.log_y = case.log_y;
            p
        })
        .collect();
    println!("\nē at 2 ms per interval (interpolated):");
    for &r in case.runs {
        let curve: Vec<(f64, f64)> = points
            .iter()
            .filter(|p| p.run == r)
            .map(|p| (p.ms_per_interval, p.mean_e))
            .collect();
        match at_ms(&curve, 2.0) {
            Some(e) => println!("  {:<34} {e:.5}", r.label()),
            None => println!("  {:<34} (2 ms is outside its ladder)", r.label()),
        }
        let colour = match r.method {
            Method::Ea => 0,
            Method::Grad | Method::GradDifferences => 1,
            Method::Mppi | Method::MppiIslands => 5,
            Method::Cem => 7,
            Method::Memetic => 2,
            Method::Islands | Method::MemeticIslands => 3,
            // The exact PANOC lines take the differenced ones' colours, dashed.
            Method::Panoc(1) | Method::PanocExact(1) => 4,
            Method::Panoc(_) | Method::PanocExact(_) => 6,
        };
        let series = |stroke| {
            Series::line(r.label(), curve.clone())
                .stroked(stroke)
                .coloured(colour)
        };
        let own = usize::from(r.batched).min(panels.len() - 1);
        match r.method {
            Method::Panoc(_) => {
                for p in panels.iter_mut() {
                    p.series.push(series(Stroke::Marked));
                }
            }
            Method::PanocExact(_) => {
                for p in panels.iter_mut() {
                    p.series.push(series(Stroke::Dashed));
                }
            }
            // Differences against the exact gradient, and islands against one: dashed.
            Method::GradDifferences | Method::MppiIslands => {
                panels[own].series.push(series(Stroke::Dashed))
            }
            _ => panels[own].series.push(series(Stroke::Solid)),
        }
    }
    let panoc_exact = |r: Run| matches!(r.method, Method::PanocExact(_));
    let two_threads = |r: Run| {
        matches!(
            r.method,
            Method::Islands | Method::MemeticIslands | Method::MppiIslands
        )
    };
    let peer = |r: Run| matches!(r.method, Method::Panoc(_) | Method::PanocExact(_));
    println!("\nthe best ē within each budget per interval (any ladder point at or under it):");
    println!(
        "  {:>6}  {:<44} {:<44} PANOC, exact gradient",
        "ms", "evompc, one thread", "evompc, two threads"
    );
    let show = |b: Option<(f64, String)>| b.map_or("—".into(), |(e, w)| format!("{e:.5} ({w})"));
    for ms in BUDGETS_MS {
        let one = best_within(points, ms, |r| !peer(r) && !two_threads(r));
        let two = best_within(points, ms, |r| !peer(r));
        let them = best_within(points, ms, panoc_exact);
        println!(
            "  {ms:>6}  {:<44} {:<44} {}",
            show(one),
            show(two),
            show(them)
        );
    }
    let png = dir.join(format!("{}.png", case.stem));
    Figure::stacked(case.title, panels)
        .save(&png)
        .expect("figure");
    println!("wrote {} and {}.csv", png.display(), case.stem);
}

fn main() {
    // Redrawing from CSVs measures nothing, so criterion's part is skipped too.
    if std::env::var_os("EVOMPC_PEER_FROM").is_none() {
        let mut c = Criterion::default().configure_from_args();
        one_interval(&mut c);
        c.final_summary();
    }
    // EVOMPC_PEER_CASES=arm (or beam) runs one case's sweep alone.
    let cases = std::env::var("EVOMPC_PEER_CASES").unwrap_or_default();
    for case in [&ARM, &BEAM] {
        if cases.is_empty() || cases.split(',').any(|c| c == case.name) {
            quality_vs_time(case);
        }
    }
}
