//! Subcommands of the `srtf` binary.
pub mod bench;
pub mod bench_accuracy;
pub mod bench_exitance;
pub mod bench_object;
pub mod bench_render;
pub mod bench_serve;
pub mod compare;
pub mod object;
pub mod precompute;
pub mod progress;
pub mod reference;
pub mod render;
pub mod serve;
