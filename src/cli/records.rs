//! `evompc misses` and `evompc plot`: files a run wrote, read back.

use std::path::Path;

/// `evompc misses FILE [--plot OUT]`.
pub(super) fn misses(file: &Path, plot: Option<&Path>) -> anyhow::Result<u8> {
    out!("{}", crate::misses::run(file, plot)?);
    if let Some(p) = plot {
        outln!("wrote {}", p.display());
    }
    Ok(0)
}

/// `evompc plot TELEMETRY --out PNG [--columns …]`.
pub(super) fn plot(telemetry: &Path, out: &Path, columns: &[String]) -> anyhow::Result<u8> {
    crate::plot::plot(telemetry, out, columns)?;
    outln!("wrote {}", out.display());
    Ok(0)
}
