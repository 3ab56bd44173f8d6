//! Running a plan's jobs in parallel (rayon), recording each finished run as one line of
//! a partial file, stopping cleanly on Ctrl-C, and merging partial files.
//!
//! Invariant: a run's line is written whole, with one `write` under the lock, only after
//! the run has finished; so an interrupted or killed experiment leaves a partial file of
//! complete records (at most a torn last line after a hard kill, which `--resume` and
//! `merge` skip), and every finished run is kept.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::progress::{Progress, RunReport};
use super::report;
use super::{
    plan, ExperimentError, ExperimentOptions, Job, Plan, PlanSettings, Results, RunRecord, Shard,
    Trace,
};
use crate::app::RunOptions;
use crate::config::Config;
use crate::sim::Simulation;

/// Raised by SIGINT or SIGTERM: no new run starts; a second SIGINT exits at once (130).
#[derive(Clone)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    /// Installs the handlers (once per process is enough; later calls share the flag).
    pub fn install() -> StopFlag {
        static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
        let flag = FLAG
            .get_or_init(|| {
                let f = Arc::new(AtomicBool::new(false));
                for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
                    // A second signal while the first is honoured: exit without waiting
                    // for the runs in flight (their records are already on disk).
                    let _ = signal_hook::flag::register_conditional_shutdown(sig, 130, f.clone());
                    let _ = signal_hook::flag::register(sig, f.clone());
                }
                f
            })
            .clone();
        StopFlag(flag)
    }
    fn raised(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Header {
    experiment: String,
    fingerprint: String,
    jobs: usize,
    shard: Shard,
    params: PlanSettings,
    version: String,
    /// A grid's definition, to build its plan again (`merge`, `--resume`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    grid: Option<super::GridDef>,
}

fn partial_path(dir: &Path, name: &str, shard: Shard) -> PathBuf {
    if shard == Shard::WHOLE {
        dir.join(format!("{name}.runs.jsonl"))
    } else {
        dir.join(format!(
            "{name}.part-{}-of-{}.jsonl",
            shard.index, shard.count
        ))
    }
}

/// CPU time of the calling thread (s): a run's cost, unaffected by other runs sharing
/// the machine.
fn thread_cpu() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    unsafe {
        libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts);
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn run_job(plan: &Plan, index: usize, job: Job) -> Result<RunRecord, ExperimentError> {
    let (config, duration, seed) = plan.job_input(job);
    let fail = |message: String| ExperimentError::Run {
        experiment: plan.name.to_string(),
        job: index,
        cell: plan.describe(job),
        message,
    };
    let name = format!("{}[{}].toml", plan.name, plan.describe(job));
    let mut cfg = Config::parse_with(config, Path::new(&name), &plan.plants)
        .map_err(|e| fail(e.to_string()))?;
    cfg.set_seed(seed);
    let trace = matches!(job, Job::Trace { .. });
    let cpu0 = thread_cpu();
    let out = Simulation::new(&cfg)
        .run(&RunOptions {
            duration: Some(duration),
            keep_rows: trace,
            ..RunOptions::default()
        })
        .map_err(|e| fail(e.to_string()))?;
    let cpu_s = thread_cpu() - cpu0;
    let s = &out.summary;
    Ok(RunRecord {
        job: index,
        seed,
        mean_e: s.mean_error,
        max_e: s.max_error,
        mean_abs_u: s.mean_abs_u.clone(),
        max_u: s.max_u.clone(),
        min_u: s.min_u.clone(),
        max_du: s.max_du.clone(),
        max_rate: s.max_abs_rate.clone(),
        intervals: out.plans.intervals,
        generations: out.plans.generations,
        rollouts: out.plans.rollouts,
        cpu_s,
        duration: s.duration,
        stopped: out.stopped.map(|r| format!("{r:?}")),
        trace: trace.then(|| Trace {
            columns: out.schema.columns().to_vec(),
            rows: out.rows.iter().map(|r| r.as_slice().to_vec()).collect(),
        }),
    })
}

/// Reads a partial file: its header, its records, and whether it ends without a newline.
/// A torn last line (a hard kill while it was written) is skipped; any other bad line is
/// an error.
fn read_partial(path: &Path) -> Result<(Header, Vec<RunRecord>, bool), ExperimentError> {
    let bytes = std::fs::read(path).map_err(|e| ExperimentError::io(path, e))?;
    let torn = bytes.last().is_some_and(|b| *b != b'\n');
    let lines: Vec<&[u8]> = bytes.split(|b| *b == b'\n').collect();
    let bad = |line: usize, message: String| ExperimentError::Partial {
        path: path.to_path_buf(),
        line,
        message,
    };
    let first = lines
        .first()
        .ok_or_else(|| bad(1, "empty: not a partial file of evompc experiment".into()))?;
    let header: Header = serde_json::from_slice(first)
        .map_err(|e| bad(1, format!("not a partial file of evompc experiment: {e}")))?;
    let mut records = Vec::new();
    let n = lines.len();
    for (i, l) in lines.iter().enumerate().skip(1) {
        if l.is_empty() {
            continue;
        }
        match serde_json::from_slice::<RunRecord>(l) {
            Ok(r) => records.push(r),
            Err(_) if i + 1 == n => break,
            Err(e) => return Err(bad(i + 1, format!("bad record: {e}"))),
        }
    }
    Ok((header, records, torn))
}

fn refuse_existing(path: &Path) -> ExperimentError {
    ExperimentError::Invalid(format!(
        "{} exists: --force overwrites it, --resume keeps its finished runs",
        path.display()
    ))
}

/// Runs the jobs of `plan` that belong to `opts.shard`.
pub fn execute(
    plan: &Plan,
    opts: &ExperimentOptions,
    stop: &StopFlag,
    progress: &mut dyn Progress,
) -> Result<RunReport, ExperimentError> {
    let started = Instant::now();
    let jobs = plan.jobs();
    let part = partial_path(&opts.out, plan.name, opts.shard);
    let whole = opts.shard == Shard::WHOLE;
    if whole && !opts.force && !opts.resume {
        for t in &plan.tables {
            let p = opts.out.join(format!("{}.csv", t.stem));
            if p.exists() {
                return Err(refuse_existing(&p));
            }
        }
    }
    // Decided once: the partial file is created below when not resuming.
    let resuming = opts.resume && part.exists();
    let (kept, torn) = kept_runs(plan, opts, &part, jobs.len(), resuming)?;
    let mut have = vec![false; jobs.len()];
    kept.iter().for_each(|r| have[r.job] = true);
    let todo: Vec<usize> = (0..jobs.len())
        .filter(|&j| opts.shard.owns(j) && !have[j])
        .collect();
    let shard_jobs = (0..jobs.len()).filter(|&j| opts.shard.owns(j)).count();
    let file = open_partial(plan, opts, &part, jobs.len(), resuming, torn)?;
    progress.start(plan.name, todo.len(), jobs.len());
    let (records, progress) = run_jobs(plan, &jobs, &todo, opts, stop, (file, &part), progress)?;
    let ran = records.len();
    let interrupted = ran < todo.len();
    let written = if whole {
        let mut all = kept.clone();
        all.extend(records);
        Some(report::write(plan, &Results::new(plan, all), &opts.out)?)
    } else {
        None
    };
    let r = RunReport {
        name: plan.name.to_string(),
        ran,
        kept: kept.len(),
        shard_jobs,
        total: jobs.len(),
        interrupted,
        partial: part,
        written,
        wall_s: started.elapsed().as_secs_f64(),
    };
    progress.finish(&r);
    Ok(r)
}

/// The finished runs a `--resume` keeps from the partial file, and whether its last line
/// is torn; nothing without `--resume`, where an existing partial file needs `--force`.
fn kept_runs(
    plan: &Plan,
    opts: &ExperimentOptions,
    part: &Path,
    jobs: usize,
    resuming: bool,
) -> Result<(Vec<RunRecord>, bool), ExperimentError> {
    if resuming {
        let (h, records, torn) = read_partial(part)?;
        if h.fingerprint != plan.fingerprint() {
            return Err(ExperimentError::Invalid(format!(
                "{}: made with other options or another version of evompc; --force starts over",
                part.display()
            )));
        }
        Ok((records.into_iter().filter(|r| r.job < jobs).collect(), torn))
    } else if part.exists() && !opts.force {
        Err(refuse_existing(part))
    } else {
        Ok((Vec::new(), false))
    }
}

/// The partial file, appended to when resuming, else created with its header.
fn open_partial(
    plan: &Plan,
    opts: &ExperimentOptions,
    part: &Path,
    jobs: usize,
    resuming: bool,
    torn: bool,
) -> Result<File, ExperimentError> {
    let io = |e| ExperimentError::io(part, e);
    let mut file = if resuming {
        OpenOptions::new().append(true).open(part).map_err(io)?
    } else {
        let mut f = File::create(part).map_err(io)?;
        let header = Header {
            experiment: plan.name.to_string(),
            fingerprint: plan.fingerprint(),
            jobs,
            shard: opts.shard,
            params: plan.params,
            version: env!("CARGO_PKG_VERSION").to_string(),
            grid: plan.grid.clone(),
        };
        let mut line = serde_json::to_vec(&header).expect("a header serialises");
        line.push(b'\n');
        f.write_all(&line).map_err(io)?;
        f
    };
    if torn {
        // A torn last line from a hard kill must not glue onto the next record.
        file.write_all(b"\n").map_err(io)?;
    }
    Ok(file)
}

/// What the job threads share: the partial file each finished run is appended to.
struct JobLog<'a> {
    file: File,
    records: Vec<RunRecord>,
    error: Option<ExperimentError>,
    done: usize,
    progress: &'a mut dyn Progress,
}

/// Runs `todo` on the pool, each finished run appended to the partial file at once, until
/// the end, a stop or the first failure; the runs finished, in the order they finished.
fn run_jobs<'a>(
    plan: &Plan,
    jobs: &[Job],
    todo: &[usize],
    opts: &ExperimentOptions,
    stop: &StopFlag,
    (file, part): (File, &Path),
    progress: &'a mut dyn Progress,
) -> Result<(Vec<RunRecord>, &'a mut dyn Progress), ExperimentError> {
    let shared = Mutex::new(JobLog {
        file,
        records: Vec::new(),
        error: None,
        done: 0,
        progress,
    });
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads.unwrap_or(0))
        .thread_name(|i| format!("experiment-{i}"))
        .build()
        .map_err(|e| ExperimentError::Pool(e.to_string()))?;
    let failed = AtomicBool::new(false);
    pool.install(|| {
        // One job per task, so work stealing balances runs of very different cost.
        todo.par_iter().with_max_len(1).for_each(|&j| {
            if stop.raised() || failed.load(Ordering::Relaxed) {
                return;
            }
            let rec = run_job(plan, j, jobs[j]);
            let mut s = shared.lock().unwrap_or_else(|p| p.into_inner());
            match rec {
                Ok(r) => {
                    let mut line = serde_json::to_vec(&r).expect("a record serialises");
                    line.push(b'\n');
                    if let Err(e) = s.file.write_all(&line) {
                        failed.store(true, Ordering::Relaxed);
                        s.error.get_or_insert(ExperimentError::io(part, e));
                    }
                    s.records.push(r);
                    s.done += 1;
                    let done = s.done;
                    s.progress.advance(done, todo.len());
                }
                Err(e) => {
                    failed.store(true, Ordering::Relaxed);
                    s.error.get_or_insert(e);
                }
            }
        });
    });
    let JobLog {
        file,
        records,
        error,
        progress,
        ..
    } = shared.into_inner().unwrap_or_else(|p| p.into_inner());
    file.sync_all().map_err(|e| ExperimentError::io(part, e))?;
    match error {
        Some(e) => Err(e),
        None => Ok((records, progress)),
    }
}

/// Per experiment: the first header, and each partial file with its records.
type Groups = Vec<(Header, Vec<(PathBuf, Vec<RunRecord>)>)>;

/// Every partial file of `dirs` (`NAME.part-I-of-N.jsonl`, `NAME.runs.jsonl`), grouped by
/// experiment; files of one experiment made with other options are refused.
fn partial_files(dirs: &[PathBuf]) -> Result<Groups, ExperimentError> {
    let mut groups: Groups = Vec::new();
    for dir in dirs {
        let entries = std::fs::read_dir(dir).map_err(|e| ExperimentError::io(dir, e))?;
        let mut paths: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let n = p.file_name().map(|n| n.to_string_lossy().into_owned());
                n.is_some_and(|n| {
                    n.ends_with(".jsonl") && (n.contains(".part-") || n.ends_with(".runs.jsonl"))
                })
            })
            .collect();
        paths.sort();
        for p in paths {
            let (h, records, _) = read_partial(&p)?;
            match groups
                .iter_mut()
                .find(|(g, _)| g.experiment == h.experiment)
            {
                Some((g, files)) => {
                    if g.fingerprint != h.fingerprint {
                        return Err(ExperimentError::Partial {
                            path: p.clone(),
                            line: 1,
                            message: format!(
                                "{} was run with other options or another version than {}",
                                h.experiment,
                                files[0].0.display()
                            ),
                        });
                    }
                    files.push((p, records));
                }
                None => groups.push((h, vec![(p, records)])),
            }
        }
    }
    Ok(groups)
}

/// See [`super::merge`].
pub fn merge(
    dirs: &[PathBuf],
    out: &Path,
    plants: &crate::config::plants::Registry,
) -> Result<Vec<String>, ExperimentError> {
    let mut groups = partial_files(dirs)?;
    if groups.is_empty() {
        return Err(ExperimentError::Invalid(format!(
            "no partial files (NAME.part-I-of-N.jsonl, NAME.runs.jsonl) in {}",
            dirs.iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| ExperimentError::io(out, e))?;
    // In the suite's order, whatever order the directories listed them.
    let order: Vec<&str> = super::list().iter().map(|(n, _)| *n).collect();
    groups.sort_by_key(|(h, _)| order.iter().position(|n| *n == h.experiment));
    let mut names = Vec::new();
    for (h, files) in groups {
        let p = plan(&h.experiment, h.params, h.grid.as_ref(), plants)?;
        if p.fingerprint() != h.fingerprint {
            return Err(ExperimentError::Partial {
                path: files[0].0.clone(),
                line: 1,
                message: format!(
                    "made by another version of evompc (fingerprint {} here, {} in the file)",
                    p.fingerprint(),
                    h.fingerprint
                ),
            });
        }
        let all: Vec<RunRecord> = files.into_iter().flat_map(|(_, r)| r).collect();
        let results = Results::new(&p, all);
        let missing = results.missing();
        if missing > 0 {
            return Err(ExperimentError::Invalid(format!(
                "{}: {missing} of {} runs are missing; are all shards (1..{}) there?",
                h.experiment,
                results.records.len(),
                h.shard.count
            )));
        }
        report::write(&p, &results, out)?;
        names.push(h.experiment);
    }
    Ok(names)
}
