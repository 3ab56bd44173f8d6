//! The ODrive ASCII serial driver (firmware 0.5.x subset, shared/spec/odrive-ascii.md).
pub mod codec;
