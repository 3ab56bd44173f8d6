//! evompc: evolutionary model-predictive control for lab rigs.
//!
//! The library holds everything the `evompc` binary runs; `main.rs` only parses the
//! command line and reports errors. See `docs/ARCHITECTURE.md` for the map.

pub use cli::App;
pub use evompc_drivers as drivers;
pub use evompc_model as model;

pub mod app;
pub mod cli;
pub mod clock;
pub mod config;
pub mod console;
pub mod control;
pub mod daemon;
pub mod events;
pub mod experiment;
pub mod figure;
pub mod logging;
pub mod misses;
pub mod mpc;
pub mod outer;
pub mod outputs;
pub mod perf;
pub mod plants;
pub mod plot;
pub mod servo;
pub mod sim;
pub mod task;
pub mod telemetry;
