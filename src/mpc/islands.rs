//! The island model (`[mpc] threads = N`): N populations of the EA (or of the memetic
//! optimizer, or N sampling planners), one per worker, searching the same interval at
//! once. Island 0 runs on the calling thread (the optimizer thread, or the simulator's),
//! islands 1..N on workers created with the optimizer; at each interval boundary the best
//! sequence of all islands migrates into every other island as one more heir (a
//! chromosome between EAs, increments between samplers), and the plan is the best
//! island's best.
//!
//! Invariant: nothing is allocated after [`Islands::new`]. A worker owns its island
//! (problem and optimizer) inside a mutex it holds while it searches; the calling thread
//! touches an island only while its worker waits, so the mutex is the join and nothing
//! is copied but the interval's start. With the same seed, thread count and generation
//! limit a search is bit-for-bit repeatable: each island draws from its own seed, runs
//! its own K generations, and migration and the choice of the best are in island order.
//! An island model of one thread is the plain optimizer.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use super::problem::{Cost, Problem, Start};
use super::search::{Limits, Migrant, Optimizer, Status};
use crate::rt::{self, Placement};

/// Most islands a configuration may ask for.
pub const MAX_THREADS: usize = 64;

/// One island's optimizer: any whose settings allow islands
/// ([`super::registry::Settings::no_islands`]).
pub type Member = Box<dyn Optimizer>;

enum Command {
    /// The worker has not run yet (its thread's start-up allocates).
    Starting,
    Idle,
    Solve,
    Place(Placement, Option<usize>),
    Quit,
}

/// What a worker's mutex guards: its island and the job it is given.
struct Job {
    command: Command,
    member: Member,
    problem: Problem,
    start: Start,
    limits: Limits,
    status: Option<Status>,
    placed: Option<Result<String, String>>,
}

struct Worker {
    shared: Arc<(Mutex<Job>, Condvar)>,
    handle: Option<JoinHandle<()>>,
}

impl Worker {
    fn spawn(index: usize, job: Job) -> Result<Self, String> {
        let shared = Arc::new((Mutex::new(job), Condvar::new()));
        let theirs = shared.clone();
        let handle = std::thread::Builder::new()
            .name(format!("evompc-island-{index}"))
            .spawn(move || work(&theirs))
            .map_err(|e| format!("island worker {index}: {e}"))?;
        Ok(Worker {
            shared,
            handle: Some(handle),
        })
    }

    /// The island, once its worker waits for work.
    fn idle(&self) -> MutexGuard<'_, Job> {
        let (m, cv) = &*self.shared;
        // A worker that panicked poisoned its mutex: the optimizer thread goes down
        // with it, and the supervisor puts the rig in its safe state.
        let mut j = m.lock().expect("an island worker panicked");
        while !matches!(j.command, Command::Idle) {
            j = cv.wait(j).expect("an island worker panicked");
        }
        j
    }

    fn order(&self, mut j: MutexGuard<'_, Job>, command: Command) {
        j.command = command;
        drop(j);
        self.shared.1.notify_all();
    }
}

fn work(shared: &(Mutex<Job>, Condvar)) {
    let (m, cv) = shared;
    let Ok(mut j) = m.lock() else { return };
    j.command = Command::Idle;
    cv.notify_all();
    loop {
        while matches!(j.command, Command::Idle) {
            j = match cv.wait(j) {
                Ok(j) => j,
                Err(_) => return,
            };
        }
        match std::mem::replace(&mut j.command, Command::Idle) {
            Command::Solve => {
                let Job {
                    member,
                    problem,
                    start,
                    limits,
                    ..
                } = &mut *j;
                let s = member.solve(problem, start, limits);
                j.status = Some(s);
            }
            Command::Place(like, cpu) => j.placed = Some(rt::place_current_thread(&like, cpu)),
            Command::Quit => return,
            Command::Idle | Command::Starting => {}
        }
        cv.notify_all();
    }
}

fn copy_start(dst: &mut Start, src: &Start) {
    dst.x.copy_from_slice(&src.x);
    dst.u_prev.copy_from_slice(&src.u_prev);
    dst.t = src.t;
    dst.tau_prev.copy_from_slice(&src.tau_prev);
    dst.output_offset.copy_from_slice(&src.output_offset);
}

/// The island model.
pub struct Islands {
    home: Member,
    workers: Vec<Worker>,
    /// The island whose best was the plan of the last search.
    best: Option<usize>,
    migrant: Migrant,
    budgets: Vec<Option<u32>>,
}

impl Islands {
    /// `members.len()` islands: the first on the calling thread, each other one on a
    /// worker with its own copy of the problem (`problems`, one per worker).
    pub fn new(
        members: Vec<Member>,
        problems: Vec<Problem>,
        start: &Start,
    ) -> Result<Self, String> {
        let mut members = members.into_iter();
        let home = members.next().ok_or("an island model needs one island")?;
        if problems.len() != members.len() {
            return Err("one problem per worker island".into());
        }
        let Some(genes) = problems.first().map(Problem::genes) else {
            // One island: nothing ever migrates.
            return Ok(Islands {
                home,
                workers: Vec::new(),
                best: None,
                migrant: Migrant {
                    genes: Vec::new(),
                    du: Vec::new(),
                },
                budgets: vec![None],
            });
        };
        let workers = members
            .zip(problems)
            .enumerate()
            .map(|(i, (member, problem))| {
                Worker::spawn(
                    i + 1,
                    Job {
                        command: Command::Starting,
                        member,
                        problem,
                        start: start.clone(),
                        limits: Limits::default(),
                        status: None,
                        placed: None,
                    },
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        for w in &workers {
            // Up and waiting before the first search, so that none of its thread's
            // start-up happens during one.
            drop(w.idle());
        }
        let n = workers.len() + 1;
        Ok(Islands {
            home,
            workers,
            best: None,
            migrant: Migrant {
                genes: vec![0; genes],
                du: vec![0.0; genes],
            },
            budgets: vec![None; n],
        })
    }

    /// Islands, counting the calling thread's.
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }
}

impl Optimizer for Islands {
    fn start_interval(&mut self, problem: &Problem, start: &Start, shift: usize, pinned: usize) {
        if let Some(b) = self.best.filter(|_| !self.workers.is_empty()) {
            // Every island but the best receives the best chromosome of the last search.
            if b == 0 {
                self.home.emigrate(problem, &mut self.migrant);
            } else {
                let j = self.workers[b - 1].idle();
                j.member.emigrate(&j.problem, &mut self.migrant);
            }
            if b != 0 {
                self.home.immigrate(&self.migrant);
            }
            for (i, w) in self.workers.iter().enumerate() {
                if i + 1 != b {
                    w.idle().member.immigrate(&self.migrant);
                }
            }
        }
        self.home.start_interval(problem, start, shift, pinned);
        for w in &self.workers {
            let mut j = w.idle();
            let Job {
                member, problem, ..
            } = &mut *j;
            member.start_interval(problem, start, shift, pinned);
        }
    }

    fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        self.home.pin(problem, start, committed_du);
        for w in &self.workers {
            let mut j = w.idle();
            let Job {
                member, problem, ..
            } = &mut *j;
            member.pin(problem, start, committed_du);
        }
    }

    fn solve(&mut self, problem: &mut Problem, start: &Start, limits: &Limits) -> Status {
        // A rollout budget is the whole interval's: shared out, the remainder first.
        let n = self.threads() as u32;
        for (i, b) in self.budgets.iter_mut().enumerate() {
            *b = limits
                .max_rollouts
                .map(|m| m / n + u32::from((i as u32) < m % n));
        }
        for (i, w) in self.workers.iter().enumerate() {
            let mut j = w.idle();
            copy_start(&mut j.start, start);
            j.limits.clone_from(limits);
            j.limits.max_rollouts = self.budgets[i + 1];
            j.status = None;
            w.order(j, Command::Solve);
        }
        let mut home_limits = limits.clone();
        home_limits.max_rollouts = self.budgets[0];
        let mut best = self.home.solve(problem, start, &home_limits);
        let (mut at, mut generations, mut rollouts, mut hit) =
            (0, best.generations, best.rollouts, best.deadline_hit);
        for (i, w) in self.workers.iter().enumerate() {
            let s = w.idle().status.take().expect("a worker reports its search");
            generations += s.generations;
            rollouts += s.rollouts;
            hit |= s.deadline_hit;
            if s.best_cost < best.best_cost {
                best = s;
                at = i + 1;
            }
        }
        self.best = Some(at);
        Status {
            generations,
            rollouts,
            deadline_hit: hit,
            ..best
        }
    }

    fn best_increments(&self, problem: &Problem, out: &mut [f64]) {
        match self.best {
            Some(b) if b > 0 => {
                let j = self.workers[b - 1].idle();
                j.member.best_increments(&j.problem, out);
            }
            _ => self.home.best_increments(problem, out),
        }
    }

    fn retune(&mut self, cost: &Cost, sigma: Option<f64>) {
        self.home.retune(cost, sigma);
        for w in &self.workers {
            let mut j = w.idle();
            let Job {
                member, problem, ..
            } = &mut *j;
            problem.set_cost(cost);
            member.retune(cost, sigma);
        }
    }

    fn place_helpers(&mut self) -> Vec<Result<String, String>> {
        // Each worker gets the calling thread's priority and one of its CPUs in turn,
        // the first one after the calling thread's share.
        let like = rt::current_placement();
        let cpus = like.cpus.clone();
        let mut out = Vec::with_capacity(self.workers.len());
        for (i, w) in self.workers.iter().enumerate() {
            let cpu = (!cpus.is_empty()).then(|| cpus[(i + 1) % cpus.len()]);
            let j = w.idle();
            w.order(j, Command::Place(like.clone(), cpu));
        }
        for w in &self.workers {
            out.push(
                w.idle()
                    .placed
                    .take()
                    .unwrap_or_else(|| Err("no reply".into())),
            );
        }
        out
    }
}

impl Drop for Islands {
    fn drop(&mut self) {
        for w in &mut self.workers {
            if let Ok(mut j) = w.shared.0.lock() {
                j.command = Command::Quit;
            }
            w.shared.1.notify_all();
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::ea::{Ea, EaSettings};
    use crate::mpc::problem::fixture;

    fn problem() -> Problem {
        fixture::theta_abs(vec![fixture::block(8, Some((-40.0, 40.0)))])
    }

    fn start(t: f64) -> Start {
        Start {
            x: vec![0.1 - t, 0.0, 0.0, 0.0],
            u_prev: vec![0.0],
            t,
            tau_prev: vec![0.0],
            output_offset: vec![0.0],
        }
    }

    fn islands(n: usize, seed: u64) -> Islands {
        let p = problem();
        let s = EaSettings::chapter(Some(0.02));
        let members = (0..n)
            .map(|i| Box::new(Ea::new(&p, s, seed + i as u64).unwrap()) as Member)
            .collect();
        let problems = (1..n).map(|_| problem()).collect();
        Islands::new(members, problems, &start(0.0)).unwrap()
    }

    /// Statuses and plans of `intervals` intervals of `k` generations.
    fn run(opt: &mut dyn Optimizer, intervals: usize, k: u32) -> Vec<(Status, Vec<f64>)> {
        let mut p = problem();
        let mut out = Vec::new();
        for i in 0..intervals {
            let st = start(0.01 * i as f64);
            opt.start_interval(&p, &st, 1, 0);
            let s = opt.solve(&mut p, &st, &Limits::generations(k));
            let mut du = vec![0.0; p.genes()];
            opt.best_increments(&p, &mut du);
            out.push((s, du));
        }
        out
    }

    #[test]
    fn one_island_is_the_plain_ea() {
        let p = problem();
        let mut ea = Ea::new(&p, EaSettings::chapter(Some(0.02)), 5).unwrap();
        let plain = run(&mut ea, 4, 6);
        let one = run(&mut islands(1, 5), 4, 6);
        assert_eq!(plain, one);
    }

    #[test]
    fn islands_repeat_bit_for_bit_and_add_their_work() {
        let a = run(&mut islands(3, 9), 4, 6);
        let b = run(&mut islands(3, 9), 4, 6);
        assert_eq!(a, b);
        let p = problem();
        let mut ea = Ea::new(&p, EaSettings::chapter(Some(0.02)), 9).unwrap();
        let plain = run(&mut ea, 4, 6);
        for ((s3, _), (s1, _)) in a.iter().zip(&plain) {
            assert_eq!(s3.generations, 3 * s1.generations);
            assert_eq!(s3.rollouts, 3 * s1.rollouts);
        }
        // Island 0 is the plain EA, so the best of three can only be as good or better.
        assert!(a[0].0.best_cost <= plain[0].0.best_cost);
    }

    #[test]
    fn the_best_chromosome_migrates_into_every_other_island() {
        let mut isl = islands(3, 21);
        let mut p = problem();
        let st = start(0.0);
        isl.start_interval(&p, &st, 1, 0);
        isl.solve(&mut p, &st, &Limits::generations(4));
        let b = isl.best.unwrap();
        isl.start_interval(&p, &start(0.01), 1, 0);
        let g = p.genes();
        let heirs = EaSettings::chapter(None).heirs;
        let ea = |m: &Member| -> Vec<i32> {
            let any = m.as_any().unwrap();
            any.downcast_ref::<Ea>().unwrap().population().to_vec()
        };
        let row = |i: usize, r: usize| -> Vec<i32> {
            let pop = if i == 0 {
                ea(&isl.home)
            } else {
                ea(&isl.workers[i - 1].idle().member)
            };
            pop[r * g..(r + 1) * g].to_vec()
        };
        // The best island's own first heir, shifted and repaired, is what the others got.
        let shifted_best = row(b, 0);
        for i in (0..3).filter(|&i| i != b) {
            assert_eq!(row(i, heirs), shifted_best, "island {i}");
        }
    }

    #[test]
    fn a_rollout_budget_is_the_whole_intervals() {
        let mut isl = islands(3, 2);
        let mut p = problem();
        let st = start(0.0);
        isl.start_interval(&p, &st, 1, 0);
        let limits = Limits::generations(1000).with_max_rollouts(Some(101));
        let s = isl.solve(&mut p, &st, &limits);
        assert_eq!(s.rollouts, 101);
    }

    #[test]
    fn a_cancel_stops_every_island() {
        let mut isl = islands(2, 3);
        let mut p = problem();
        let st = start(0.0);
        isl.start_interval(&p, &st, 1, 0);
        let flag = Arc::new(std::sync::atomic::AtomicBool::new(true));
        let limits = Limits::generations(1_000_000).with_cancel(flag);
        let s = isl.solve(&mut p, &st, &limits);
        // One rollout each, so that each holds a best sequence; no generation.
        assert_eq!((s.rollouts, s.generations), (2, 0));
        assert!(s.deadline_hit);
    }
}
