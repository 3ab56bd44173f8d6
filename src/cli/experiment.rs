//! `evompc experiment` and `evompc merge`: the chapter's experiment plans, and `grid`
//! over any configuration.

use std::path::{Path, PathBuf};

use super::args::ExperimentArgs;
use crate::config::plants::Registry;

/// `evompc experiment`.
pub(super) fn command(a: ExperimentArgs, plants: &Registry) -> anyhow::Result<u8> {
    let is_grid = a.name.as_deref() == Some(crate::experiment::GRID);
    if !is_grid && (a.config.is_some() || !a.set.is_empty()) {
        anyhow::bail!("--config and --set are for `experiment grid`");
    }
    let grid = match (is_grid, &a.config) {
        (false, _) => None,
        (true, None) => anyhow::bail!("experiment grid needs --config FILE"),
        (true, Some(path)) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            Some(crate::experiment::GridDef::new(
                &path.display().to_string(),
                text,
                &a.set,
                &a.metric,
            )?)
        }
    };
    run(
        a.name.as_deref(),
        a.list,
        crate::experiment::ExperimentOptions {
            out: a.out,
            runs: a.runs,
            seed: a.seed,
            threads: a.threads.map(usize::from),
            shard: a.shard.unwrap_or(crate::experiment::Shard::WHOLE),
            duration: a.duration,
            force: a.force,
            resume: a.resume,
            plants: plants.clone(),
            grid,
        },
    )
}

/// `evompc experiment [NAME] [--list]`; exit 130 when a signal cut it short (its
/// finished runs are kept).
fn run(
    name: Option<&str>,
    list: bool,
    opts: crate::experiment::ExperimentOptions,
) -> anyhow::Result<u8> {
    if list {
        for (n, about) in crate::experiment::list() {
            outln!("{n:<18} {about}");
        }
        outln!("{:<18} every experiment above, in order", "all");
        outln!(
            "{:<18} any configuration over --set KEY=V1,V2,… (cartesian product) × --runs seeds",
            crate::experiment::GRID
        );
        return Ok(0);
    }
    experiment(name.unwrap_or("all"), &opts)
}

/// `evompc merge DIR… [--out DIR]`: shards into one result (the first directory by default).
pub(super) fn merge(
    dirs: &[PathBuf],
    out: Option<PathBuf>,
    plants: &Registry,
) -> anyhow::Result<u8> {
    let out = out.unwrap_or_else(|| dirs[0].clone());
    for n in crate::experiment::merge(dirs, &out, plants)? {
        outln!("{n}: merged into {}", Path::new(&out).display());
    }
    Ok(0)
}

/// The plan (or every plan) with a progress bar on a terminal, else progress lines.
fn experiment(name: &str, opts: &crate::experiment::ExperimentOptions) -> anyhow::Result<u8> {
    use std::io::IsTerminal;
    let mut bar = crate::experiment::Bar::new();
    let mut lines = crate::experiment::Lines::default();
    let progress: &mut dyn crate::experiment::Progress = if std::io::stderr().is_terminal() {
        &mut bar
    } else {
        &mut lines
    };
    let reports = crate::experiment::run(name, opts, progress)?;
    for r in &reports {
        if let Some(w) = &r.written {
            for f in &w.files {
                outln!("{}", f.display());
            }
        } else {
            outln!("{}", r.partial.display());
        }
    }
    Ok(if reports.iter().any(|r| r.interrupted) {
        130
    } else {
        0
    })
}
