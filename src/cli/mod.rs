//! Subcommands of the `srtf` binary.
pub mod bench;
pub mod precompute;
pub mod progress;
pub mod reference;
