//! Subcommands of the `srtf` binary.
pub mod precompute;
pub mod progress;
pub mod reference;
