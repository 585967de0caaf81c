//! `srtf reference`: renders a scene document with the brute-force path
//! tracer and writes the mean image and its standard error as linear EXR.
//!
//! ```text
//! srtf reference --scene S.json -o out.exr [--spp N] [--seed N] [--max-depth N]
//!                [--threads N] [--png out.png] [--exposure EV]
//! ```
//! Writes `out.exr` (mean radiance per pixel) and `out.stderr.exr` beside it
//! (standard error of each pixel's mean), and, with `--png`, an 8-bit sRGB
//! preview (exposure `2^EV`, clamped; see `image_io::tone_map`).
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use anyhow::Context;
use srtf::image_io::{Image, write_exr, write_png};
use srtf::reference::render_with;
use srtf::scene::Scene;

/// Arguments of `srtf reference`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Scene document (JSON; see api/scene.schema.json).
    #[arg(long)]
    pub scene: PathBuf,
    /// Output EXR of the mean radiance; the standard error goes beside it as
    /// `<name>.stderr.exr`.
    #[arg(short = 'o', long)]
    pub output: PathBuf,
    /// Samples per pixel (overrides the scene's render.spp; at least 2).
    #[arg(long)]
    pub spp: Option<u32>,
    /// Random seed (overrides the scene's render.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Largest number of scattering events per path (overrides render.max_depth).
    #[arg(long)]
    pub max_depth: Option<u32>,
    /// Worker threads (default: one per core). The result does not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also write a tone-mapped 8-bit sRGB PNG here.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Exposure of the PNG in stops: values are scaled by 2^EV, then clamped.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub exposure: f32,
}

/// `out.exr` -> `out.stderr.exr` (the last extension is replaced; never the input itself).
pub fn stderr_path(output: &Path) -> PathBuf {
    output.with_extension("stderr.exr")
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut scene = Scene::load(&args.scene).with_context(|| format!("loading scene {}", args.scene.display()))?;
    if let Some(spp) = args.spp {
        scene.render.spp = spp;
    }
    if let Some(seed) = args.seed {
        scene.render.seed = seed;
    }
    if args.max_depth.is_some() {
        scene.render.max_depth = args.max_depth;
    }
    scene.validate().context("command-line overrides")?;
    if !args.exposure.is_finite() {
        anyhow::bail!("--exposure must be finite, got {}", args.exposure);
    }
    let stderr_out = stderr_path(&args.output);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()
        .context("starting the worker threads")?;
    tracing::info!(
        scene = %args.scene.display(),
        spp = scene.render.spp,
        seed = scene.render.seed,
        max_depth = ?scene.render.max_depth,
        threads = pool.current_num_threads(),
        "reference render"
    );

    let cancel = AtomicBool::new(false);
    // A bar on a terminal (hidden otherwise), a log line per tenth otherwise.
    let bar = super::progress::bar(1000, "reference");
    let tty = std::io::stderr().is_terminal();
    let logged = AtomicU32::new(0);
    let progress = |f: f64| {
        bar.set_position((f * 1000.0) as u64);
        let decile = (f * 10.0).floor() as u32;
        if !tty && logged.fetch_max(decile, Ordering::Relaxed) < decile {
            tracing::info!("{}% done", decile * 10);
        }
    };
    let out = pool.install(|| render_with(&scene, &progress, &cancel));
    bar.finish_and_clear();
    let out = out.context("rendering")?;

    let s = out.stats;
    tracing::info!(
        seconds = format!("{:.2}", s.seconds),
        paths = s.paths,
        collisions = s.collisions,
        "rendered {} x {}; image mean {:?}, mean standard error {:?}",
        out.mean.width,
        out.mean.height,
        channel_means(&out.mean),
        channel_means(&out.stderr),
    );
    if s.truncated_paths > 0 {
        tracing::warn!(
            truncated = s.truncated_paths,
            "some paths hit the event budget and were cut off (a small downward bias)"
        );
    }
    write_exr(&args.output, &out.mean).with_context(|| format!("writing {}", args.output.display()))?;
    write_exr(&stderr_out, &out.stderr).with_context(|| format!("writing {}", stderr_out.display()))?;
    tracing::info!(mean = %args.output.display(), stderr = %stderr_out.display(), "wrote");
    if let Some(png) = &args.png {
        write_png(png, &out.mean, args.exposure).with_context(|| format!("writing {}", png.display()))?;
        tracing::info!(png = %png.display(), exposure = args.exposure, "wrote");
    }
    Ok(())
}

/// Mean of each channel over all pixels.
fn channel_means(img: &Image) -> [f32; 3] {
    let n = img.data.len().max(1) as f64;
    let mut m = [0.0f64; 3];
    for p in &img.data {
        for c in 0..3 {
            m[c] += p[c] as f64;
        }
    }
    m.map(|v| (v / n) as f32)
}
