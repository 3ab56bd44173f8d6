//! `evompc bench daemon|optimizer` and `evompc latency`: measurements, printed and
//! optionally written as JSON.

use std::path::PathBuf;

use anyhow::Context;

use super::args::{BenchCommand, LatencyArgs};
use crate::config::plants::Registry;
use crate::config::Config;

/// `evompc bench ...`.
pub(super) fn run(which: BenchCommand, plants: &Registry) -> anyhow::Result<u8> {
    match which {
        BenchCommand::Daemon {
            config,
            duration,
            json,
            console_clients,
        } => {
            let cfg = Config::load_with(&config, plants)?;
            let report =
                crate::daemon::bench::bench(&cfg, duration, json, usize::from(console_clients))?;
            out!("{}", crate::daemon::bench::text(&report));
            Ok(0)
        }
        BenchCommand::Optimizer {
            config,
            threads,
            generations,
            seconds,
            reference,
            json,
        } => {
            let opts = crate::perf::BenchOptions {
                seconds,
                threads: usize::from(threads),
                generations,
                reference,
            };
            let report = crate::perf::optimizer(&Config::load_with(&config, plants)?, &opts)?;
            out!("{}", crate::perf::text(&report));
            match json {
                Some(p) if p.as_os_str() == "-" => outln!("{report}"),
                Some(p) => std::fs::write(&p, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", p.display()))?,
                None => {}
            }
            Ok(0)
        }
    }
}

/// `evompc latency`.
pub(super) fn latency(a: LatencyArgs) -> anyhow::Result<u8> {
    measure_latency(a.period, a.duration, a.priority, a.cpu, a.json)
}

fn measure_latency(
    period: f64,
    duration: f64,
    priority: u8,
    cpu: Option<usize>,
    json: Option<PathBuf>,
) -> anyhow::Result<u8> {
    let report = crate::daemon::latency::measure(period, duration, priority, cpu);
    out!("{}", report.text());
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&report.json())?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(0)
}
