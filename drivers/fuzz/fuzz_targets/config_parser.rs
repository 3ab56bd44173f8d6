//! Fuzzes the configuration layer: any bytes are either rejected with a position (a
//! syntax or key error at `fuzz.toml:line:col`) or give a Config that simulates a fifth of
//! a second to the end with finite telemetry. The suite's property test
//! (tests/suite/config_mutants.rs) does the same on mutants of the shipped configs.
#![no_main]

use std::path::Path;

use evompc::config::{Config, ConfigError};
use evompc::sim::Simulation;
use evompc::RunOptions;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match Config::parse(text, Path::new("fuzz.toml")) {
        Err(e @ (ConfigError::Invalid { .. } | ConfigError::Syntax { .. })) => {
            assert!(e.line().is_some_and(|l| l >= 1), "{e}");
            assert!(e.to_string().starts_with("fuzz.toml:"), "{e}");
        }
        Err(e) => panic!("unexpected error kind: {e}"),
        Ok(mut cfg) => {
            cfg.telemetry = None;
            let opts = RunOptions {
                duration: Some(0.2),
                keep_rows: true,
                ..RunOptions::default()
            };
            let out = Simulation::new(&cfg).run(&opts).expect("a validated config runs");
            assert!(out.stopped.is_none(), "{:?}", out.stopped);
            for row in &out.rows {
                assert!(row.as_slice().iter().all(|v| v.is_finite()));
            }
        }
    }
});
