//! The integration tests, one binary: each module is one former test file, and the
//! helpers every module shares live in `common` (processes, scratch paths, CSV) and
//! `support` (the ODrive emulator on a pseudo-terminal pair). The no-allocation tests
//! stay binaries of their own, since each installs a counting global allocator.

mod common;
mod support;

mod after_arming;
mod bad_input;
mod batch;
mod cli;
mod config_errors;
mod config_mutants;
mod config_ranges;
mod console;
mod custom_plant;
mod daemon;
mod deadline;
mod estimator;
mod experiment;
mod first_order;
mod gradient;
mod identify;
mod key_ranges;
mod layering;
mod mpc_closed_loop;
mod odrive;
mod one_loop;
mod peer;
mod probe;
mod reference_figures;
mod scheduling;
mod stalls;
mod stops;
mod systemd;
