//! The `srtf` command line.
use clap::{Parser, Subcommand};

mod cli;

/// Shell radiance texture functions: precompute and reference rendering.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Shell transport precompute: a base volume in, a material asset out.
    Precompute(Box<cli::precompute::Args>),
    /// Benchmarks that report run time against error.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Brute-force volumetric path tracer: the ground truth for a scene document.
    Reference(cli::reference::Args),
    /// Object precompute: a mesh and a material in, an object asset out.
    Object(Box<cli::object::Args>),
    /// One real-time frame of a scene document (GPU renderer), PNG or EXR.
    Render(Box<cli::render::Args>),
    /// Two EXR images: mean ratio and relative RMS per channel.
    Compare(cli::compare::Args),
    /// The HTTP service: REST API, precompute jobs, frames, browser client.
    Serve(Box<cli::serve::Args>),
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// The shell transport precompute: wall time and error at several budgets.
    Precompute(cli::bench::Args),
    /// The object precompute: wall time against error of the core radiance.
    Object(cli::bench_object::Args),
    /// The GPU renderer: frame time split into render, readback and encode.
    Render(cli::bench_render::Args),
    /// The service's frame stream: frames/s, latency and memory for 1, 4, 16 clients.
    Serve(cli::bench_serve::Args),
    /// The model end to end against the reference on a suite of volumes and view/light pairs.
    Accuracy(cli::bench_accuracy::Args),
    /// The core's exitance on a sphere under an empty shell against an exact light tracer, per SH band count.
    Exitance(cli::bench_exitance::Args),
}

fn main() -> anyhow::Result<()> {
    // Logs go to stderr, filtered by RUST_LOG (default info). With
    // SRTF_LOG_FORMAT=json each event is one JSON object per line (its
    // span fields included, e.g. the request id), for log collectors.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let logs = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if std::env::var("SRTF_LOG_FORMAT").is_ok_and(|f| f.eq_ignore_ascii_case("json")) {
        logs.json().with_current_span(true).with_span_list(false).init();
    } else {
        logs.init();
    }
    match Cli::parse().command {
        Command::Precompute(a) => cli::precompute::run(*a),
        Command::Reference(a) => cli::reference::run(a),
        Command::Object(a) => cli::object::run(*a),
        Command::Render(a) => cli::render::run(*a),
        Command::Compare(a) => cli::compare::run(a),
        Command::Serve(a) => cli::serve::run(*a),
        Command::Bench(BenchCommand::Precompute(a)) => cli::bench::run(a),
        Command::Bench(BenchCommand::Object(a)) => cli::bench_object::run(a),
        Command::Bench(BenchCommand::Render(a)) => cli::bench_render::run(a),
        Command::Bench(BenchCommand::Serve(a)) => cli::bench_serve::run(a),
        Command::Bench(BenchCommand::Accuracy(a)) => cli::bench_accuracy::run(a),
        Command::Bench(BenchCommand::Exitance(a)) => cli::bench_exitance::run(a),
    }
}
