//! `evompc misses`, `evompc plot` and `evompc identify`: files a run wrote, read back.

use std::path::Path;

use crate::config::plants::Registry;
use crate::config::Config;

/// `evompc misses FILE [--plot OUT]`.
pub(super) fn misses(file: &Path, plot: Option<&Path>) -> anyhow::Result<u8> {
    out!("{}", crate::misses::run(file, plot)?);
    if let Some(p) = plot {
        outln!("wrote {}", p.display());
    }
    Ok(0)
}

/// `evompc plot TELEMETRY --out PNG [--columns …]`.
/// `evompc identify`.
pub(super) fn identify(a: super::args::IdentifyArgs, plants: &Registry) -> anyhow::Result<u8> {
    use crate::identify::{default_out, identify, IdentifyRequest};
    let out = a.out.clone().unwrap_or_else(|| default_out(&a.telemetry));
    // Before anything is read: an output onto an input would destroy it.
    for (flag, path) in std::iter::once(("--out", &out)).chain(a.plot.iter().map(|p| ("--plot", p)))
    {
        for (what, input) in [("configuration", &a.config), ("telemetry", &a.telemetry)] {
            if crate::outputs::same_file(path, input) {
                anyhow::bail!(
                    "{flag} {} is the {what} {}; it would be overwritten: write it elsewhere",
                    path.display(),
                    input.display()
                );
            }
        }
    }
    if a.plot
        .as_ref()
        .is_some_and(|p| crate::outputs::same_file(p, &out))
    {
        anyhow::bail!("--plot and --out name the same file; give each its own");
    }
    let cfg = Config::load_with(&a.config, plants)?;
    let req = IdentifyRequest {
        fit: a.fit,
        columns: a.columns,
        outputs: a.outputs,
        free: a.free,
        window: a.window,
    };
    let fit = identify(&cfg, plants, &a.telemetry, &req)?;
    outln!(
        "identify: [{}.params] of {} on {} ({} windows of {} samples; free initial values per window: {})",
        fit.table,
        fit.model,
        a.telemetry.display(),
        fit.windows,
        fit.window,
        if fit.free_states.is_empty() {
            "none".to_string()
        } else {
            fit.free_states.join(", ")
        }
    );
    for p in &fit.parameters {
        if p.std_error.is_finite() {
            let rel = 100.0 * p.std_error / p.value.abs().max(f64::MIN_POSITIVE);
            outln!(
                "  {:<8} {:>12.6e} -> {:>12.6e}  ± {:.3e} ({rel:.2} %)",
                p.name,
                p.initial,
                p.value,
                p.std_error
            );
        } else {
            outln!(
                "  {:<8} {:>12.6e}    not identifiable here: the compared outputs do not depend on it",
                p.name,
                p.initial
            );
        }
    }
    for (i, (name, unit)) in fit.outputs.iter().enumerate() {
        outln!(
            "  residual RMS of {name} over the windows: {:.4e} {unit} before, {:.4e} {unit} after ({:.2}×)",
            fit.rms_before[i],
            fit.rms_after[i],
            fit.rms_before[i] / fit.rms_after[i].max(f64::MIN_POSITIVE)
        );
    }
    outln!("  {}", fit.termination);
    std::fs::write(&out, fit.snippet(&a.telemetry))
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
    outln!("wrote {}", out.display());
    if let Some(p) = a.plot {
        fit.figure().save(&p)?;
        outln!("wrote {}", p.display());
    }
    Ok(0)
}

pub(super) fn plot(telemetry: &Path, out: &Path, columns: &[String]) -> anyhow::Result<u8> {
    crate::plot::plot(telemetry, out, columns)?;
    outln!("wrote {}", out.display());
    Ok(0)
}
