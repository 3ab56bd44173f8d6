//! evompc: evolutionary model-predictive control for lab rigs.
//!
//! The `evompc` binary is [`App::new().run()`](App::run): a daemon that closes a loop
//! around a rig at T_servo, an evolutionary MPC that plans every T_c, a simulated driver
//! so everything runs without hardware, and the tools around them (`sim`,
//! `check-config`, `bench`, `experiment`, …). This crate is that binary as a library, for
//! two kinds of users.
//!
//! **A plant author** brings a model and gets the whole command line for it:
//!
//! 1. implement [`Model`] (`ẋ = f(x, u)`, its names and units; optionally the
//!    vector–Jacobian product that makes gradients exact);
//! 2. register a constructor that reads its `[plant.params]` through [`Params`], which
//!    refuses unknown keys and puts `file:line:column` on every bad value;
//! 3. run [`App`]: `App::new().plant("my-rig", ctor).run()`.
//!
//! `docs/custom-plant.md` walks through it with a gantry crane.
//!
//! **An embedding program** loads a [`Config`] (validated once: every later step relies
//! on it being consistent) against a [`Registry`], then runs it on the virtual clock with
//! [`Simulation`] or in real time with [`run_daemon`]; both take [`RunOptions`].
//!
//! Boards are behind the [`drivers`] crate's `Driver` trait; the plant models and the
//! integrator are the [`model`] crate. The modules below the items are the program's
//! internals, public for its own integration tests and benchmarks only and hidden from
//! this documentation; `docs/ARCHITECTURE.md` maps them.

pub use cli::App;
pub use config::plants::{self, Registry};
pub use config::{Config, ConfigError, Params};
pub use daemon::{run as run_daemon, DaemonError, RunOutcome};
pub use evompc_drivers as drivers;
pub use evompc_model as model;
pub use evompc_model::Model;
pub use sim::{Outcome, Simulation};

/// How a run is asked for: its duration, outputs, and what to keep.
pub use app::RunOptions;

#[doc(hidden)]
pub mod app;
#[doc(hidden)]
pub mod cli;
#[doc(hidden)]
pub mod clock;
#[doc(hidden)]
pub mod config;
#[doc(hidden)]
pub mod console;
#[doc(hidden)]
pub mod control;
#[doc(hidden)]
pub mod daemon;
#[doc(hidden)]
pub mod events;
#[doc(hidden)]
pub mod experiment;
#[doc(hidden)]
pub mod fault;
#[doc(hidden)]
pub mod figure;
#[doc(hidden)]
pub mod identify;
pub(crate) mod logging;
pub(crate) mod misses;
#[doc(hidden)]
pub mod mpc;
#[doc(hidden)]
pub mod outer;
#[doc(hidden)]
pub mod outputs;
pub(crate) mod perf;
pub(crate) mod plot;
pub mod readable;
#[doc(hidden)]
pub mod rt;
#[doc(hidden)]
pub mod servo;
#[doc(hidden)]
pub mod sim;
#[doc(hidden)]
pub mod task;
#[doc(hidden)]
pub mod telemetry;
