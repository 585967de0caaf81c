//! `srtf reference`: renders a scene document with the brute-force path
//! tracer its object needs (the layered slab, or the mesh reference for
//! built-in meshes, mesh files and object assets: `srtf::scene::reference`)
//! and writes the mean image and its standard error.
//!
//! ```text
//! srtf reference --scene S.json -o out.exr|out.png [--spp N] [--seed N] [--max-depth N]
//!                [--threads N] [--png out.png] [--exposure EV]
//! ```
//! Writes `out.exr` (mean radiance per pixel) and `out.stderr.exr` beside it
//! (standard error of each pixel's mean), both times `2^exposure`; with `-o
//! out.png` also the PNG (and the two EXRs beside it, same stem), and with
//! `--png` a PNG there too. The tone map is the document's
//! (`srtf::scene::output`): PNG = linear x 2^exposure, clamped to [0, 1],
//! sRGB, 8 bits. The exposure is the scene's `image.exposure` unless
//! `--exposure` overrides it.
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use anyhow::Context;
use srtf::image_io::Image;
use srtf::scene::output::{OutputFormat, write_image};
use srtf::scene::reference::render_reference;
use srtf::scene::{MAX_EXPOSURE, Scene};

/// Arguments of `srtf reference`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Scene document (JSON; see api/scene.schema.json).
    #[arg(long)]
    pub scene: PathBuf,
    /// Output of the mean radiance: `name.exr`, or `name.png` (then
    /// `name.exr` is written beside it too); the standard error goes beside
    /// it as `name.stderr.exr`.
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
    /// Exposure in stops (overrides the scene's image.exposure): every output
    /// value is scaled by 2^EV (PNG values are then clamped).
    #[arg(long, allow_hyphen_values = true)]
    pub exposure: Option<f32>,
}

/// `out.exr` -> `out.stderr.exr` (the last extension is replaced; never the input itself).
pub fn stderr_path(output: &Path) -> PathBuf {
    output.with_extension("stderr.exr")
}

/// The files to write for `-o output`: the mean EXR, and the PNG when
/// `output` is a `.png`. Errors for any other extension.
pub fn outputs(output: &Path) -> anyhow::Result<(PathBuf, Option<PathBuf>)> {
    match OutputFormat::from_path(output) {
        Some(OutputFormat::Exr) => Ok((output.to_path_buf(), None)),
        Some(OutputFormat::Png) => Ok((output.with_extension("exr"), Some(output.to_path_buf()))),
        None => anyhow::bail!("-o {}: the output must be a .exr or a .png file", output.display()),
    }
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
    let exposure = args.exposure.unwrap_or(scene.exposure());
    if !(exposure.is_finite() && exposure.abs() <= MAX_EXPOSURE) {
        anyhow::bail!("--exposure must be finite, within -30..=30 stops, got {exposure}");
    }
    let (exr_out, png_out) = outputs(&args.output)?;
    let stderr_out = stderr_path(&exr_out);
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
        object = if scene.object.is_mesh() { "mesh" } else { "slab" },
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
    let out = pool.install(|| render_reference(&scene, &progress, &cancel));
    bar.finish_and_clear();
    let out = out.context("rendering")?;
    for w in &out.warnings {
        tracing::warn!("{w}");
    }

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
    if let Some(c) = &out.coverage {
        let covered = c.iter().filter(|&&x| x > 0.0).count();
        tracing::info!("{covered} of {} pixels see the object", c.len());
    }
    if s.truncated_paths > 0 {
        tracing::warn!(
            truncated = s.truncated_paths,
            "some paths hit the event budget and were cut off (a small downward bias)"
        );
    }
    if out.missing_exits > 0 {
        tracing::warn!(
            missing_exits = out.missing_exits,
            "some boundary walks found no exit (a point on the surface, or a mesh that is not closed)"
        );
    }
    let exr = OutputFormat::Exr;
    write_image(&exr_out, exr, &out.mean, exposure).with_context(|| format!("writing {}", exr_out.display()))?;
    write_image(&stderr_out, exr, &out.stderr, exposure)
        .with_context(|| format!("writing {}", stderr_out.display()))?;
    tracing::info!(mean = %exr_out.display(), stderr = %stderr_out.display(), exposure, "wrote");
    for png in png_out.iter().chain(args.png.iter()) {
        write_image(png, OutputFormat::Png, &out.mean, exposure)
            .with_context(|| format!("writing {}", png.display()))?;
        tracing::info!(png = %png.display(), exposure, "wrote");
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
