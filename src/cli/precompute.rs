//! `srtf precompute`: base volume in, material asset out.

use anyhow::{Context, Result, bail};
use srtf::image_io::{Image, write_png};
use srtf::transport::gather::GatherSettings;
use srtf::transport::{Precompute, Settings};
use srtf::volume::{BaseVolume, format, mitsuba, presets};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `srtf precompute`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A built-in preset: jade, skin, or homogeneous (with --material).
    #[arg(long, conflicts_with_all = ["volume", "preset_json", "mitsuba_sigma_t"])]
    pub preset: Option<String>,
    /// Seed of the preset's procedural pattern.
    #[arg(long, default_value_t = 1)]
    pub preset_seed: u64,
    /// Measured material of a homogeneous preset (e.g. skin1, marble).
    #[arg(long)]
    pub material: Option<String>,
    /// A preset given as JSON, e.g. '{"name":"jade","seed":3}'.
    #[arg(long)]
    pub preset_json: Option<String>,
    /// A base volume in srtf's own format.
    #[arg(long)]
    pub volume: Option<PathBuf>,
    /// Mitsuba .vol grid of sigma_t (1/mm after --density-scale); needs --mitsuba-albedo.
    #[arg(long, requires = "mitsuba_albedo")]
    pub mitsuba_sigma_t: Option<PathBuf>,
    /// Mitsuba .vol grid of the albedo.
    #[arg(long)]
    pub mitsuba_albedo: Option<PathBuf>,
    /// Henyey-Greenstein g for a Mitsuba import.
    #[arg(long, default_value_t = 0.0)]
    pub g: f32,
    /// Scale applied to Mitsuba sigma_t values (to 1/mm).
    #[arg(long, default_value_t = 1.0)]
    pub density_scale: f32,
    /// Output material file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Texels per side of the tile.
    #[arg(long, default_value_t = 64)]
    pub texels: usize,
    /// View directions per side of the hemisphere grid (odd: the pole,
    /// normal incidence, is then a sample; the paper used 8).
    #[arg(long, default_value_t = srtf::transport::DEFAULT_DIRECTIONS)]
    pub views: usize,
    /// Light directions per side of the hemisphere grid (as --views).
    #[arg(long, default_value_t = srtf::transport::DEFAULT_DIRECTIONS)]
    pub lights: usize,
    /// Photons per light direction (and for the core pass). Default: 16000
    /// for the gather estimator (just under 1 % relative noise at the
    /// paper's resolution), 4000 for the photon estimator.
    #[arg(long)]
    pub photons: Option<u64>,
    /// Light directions per work unit sharing photons (multiple importance
    /// sampling). Default: all of them.
    #[arg(long)]
    pub light_group: Option<usize>,
    /// Independent batches per unit (for standard errors) of the photon
    /// estimator.
    #[arg(long, default_value_t = 16)]
    pub batches: u32,
    /// The estimator: gather (the default: deterministic single scattering
    /// and tallied angular moments, far less noise for the time, with a
    /// measured discretisation bias) or photon (unbiased light tracing with
    /// next-event estimation, the reference the gather is measured against).
    #[arg(long, value_enum, default_value = "gather")]
    pub estimator: super::bench::EstimatorArg,
    /// Settings of the gather estimator.
    #[command(flatten)]
    pub gather: GatherArgs,
    /// Seed of the transport's random streams.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Save every finished work unit under this directory and reuse the ones
    /// already there: an interrupted run resumes where it stopped.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also write a PNG montage of f_shell for the most normal view, one tile
    /// per light direction laid out like the light grid.
    #[arg(long)]
    pub png: Option<PathBuf>,
}

/// The gather estimator's settings on the command line.
#[derive(clap::Args, Debug)]
pub struct GatherArgs {
    /// Gather estimator: view rays per voxel side within a texel.
    #[arg(long, default_value_t = GatherSettings::default().texel_samples)]
    pub texel_samples: usize,
    /// Gather estimator: SH bands of the tallied radiance moments.
    #[arg(long, default_value_t = GatherSettings::default().bands)]
    pub bands: usize,
    /// Gather estimator: voxels per tally cell, x,y,z.
    #[arg(long, value_delimiter = ',', default_value = "2,2,1")]
    pub cell: Vec<usize>,
    /// Gather estimator: lattice points per voxel side for the optical depth
    /// towards each light (0: exact voxel walks from every point, slow).
    #[arg(long, default_value_t = GatherSettings::default().lattice)]
    pub lattice: usize,
    /// Gather estimator: lattice levels in z per lattice spacing in x and y
    /// (resolves the near-horizontal shadow surfaces of grazing lights).
    #[arg(long, default_value_t = GatherSettings::default().lattice_z)]
    pub lattice_z: usize,
    /// Gather estimator: steps per voxel chord of a view ray, between which
    /// the optical depth towards a light is taken linear.
    #[arg(long, default_value_t = GatherSettings::default().chord_steps)]
    pub chord_steps: usize,
    /// Gather estimator: independent photon batches (standard errors).
    #[arg(long, default_value_t = GatherSettings::default().batches)]
    pub gather_batches: u32,
    /// Gather estimator: trace each light's photons on their own instead of
    /// sharing a light group's photons over all its lights.
    #[arg(long)]
    pub per_light_photons: bool,
    /// Gather estimator: truncate the phase function at the tallied bands
    /// instead of the delta-M scaling of its forward peak.
    #[arg(long)]
    pub no_delta_m: bool,
}

impl GatherArgs {
    /// The settings these arguments give.
    pub fn settings(&self) -> Result<GatherSettings> {
        let cell = match self.cell[..] {
            [x, y, z] => [x, y, z],
            _ => bail!("--cell takes three numbers, x,y,z"),
        };
        Ok(GatherSettings {
            texel_samples: self.texel_samples,
            bands: self.bands,
            cell,
            lattice: self.lattice,
            lattice_z: self.lattice_z,
            chord_steps: self.chord_steps,
            batches: self.gather_batches,
            shared: !self.per_light_photons,
            delta_m: !self.no_delta_m,
        })
    }
}

/// Loads the base volume the arguments name.
pub fn load_volume(a: &Args) -> Result<(BaseVolume, Option<String>)> {
    if let Some(p) = &a.volume {
        let (v, id) = format::load(p).with_context(|| format!("reading {}", p.display()))?;
        return Ok((v, Some(id)));
    }
    if let (Some(s), Some(al)) = (&a.mitsuba_sigma_t, &a.mitsuba_albedo) {
        let read = |p: &PathBuf| -> Result<mitsuba::Grid> {
            let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            mitsuba::read_grid(&bytes).with_context(|| format!("parsing {}", p.display()))
        };
        let opts = mitsuba::Import { g: a.g, density_scale: a.density_scale, ..Default::default() };
        return Ok((mitsuba::import(&read(s)?, &read(al)?, &opts)?, None));
    }
    let spec: presets::PresetSpec = if let Some(j) = &a.preset_json {
        serde_json::from_str(j).context("parsing --preset-json")?
    } else {
        let name = a.preset.as_deref().unwrap_or("jade");
        let j = match name {
            "homogeneous" => {
                let m = a.material.as_deref().unwrap_or("skin1");
                serde_json::json!({"name": "homogeneous", "material": m})
            }
            other => serde_json::json!({"name": other, "seed": a.preset_seed}),
        };
        serde_json::from_value(j).with_context(|| format!("unknown preset {name:?} (jade, skin, homogeneous)"))?
    };
    let v = presets::build(&spec)?;
    let bytes = format::encode(&v, Some(&serde_json::to_string(&spec)?));
    Ok((v, Some(srtf::asset::content_id(&bytes))))
}

/// Runs `srtf precompute`.
pub fn run(a: Args) -> Result<()> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().ok();
    }
    let (vol, vol_id) = load_volume(&a)?;
    let settings = Settings {
        texels: [a.texels, a.texels],
        view_n: a.views,
        light_n: a.lights,
        photons: a.photons.unwrap_or_else(|| srtf::transport::default_photons(a.estimator.into())),
        batches: a.batches,
        light_group: a.light_group.unwrap_or(a.lights * a.lights),
        seed: a.seed,
        estimator: a.estimator.into(),
        gather: a.gather.settings()?,
        ..Settings::default()
    };
    let pre = Precompute::new(&vol, settings.clone())?;
    if a.png.is_some() && a.texels * a.lights > srtf::image_io::MAX_SIDE {
        bail!(
            "--png: the montage would be {0} x {0} pixels, over the limit of {1}; lower --texels or --lights",
            a.texels * a.lights,
            srtf::image_io::MAX_SIDE
        );
    }
    tracing::info!(
        dims = ?vol.dims, voxel_mm = vol.voxel_size, texels = a.texels, views = a.views * a.views,
        lights = a.lights * a.lights, photons = a.photons, "precomputing shell transport"
    );
    let bar = super::progress::bar(pre.total_batches(), "shell transport");
    let start = Instant::now();
    // Ctrl-C or SIGTERM cancels cooperatively: running units stop at their
    // next batch; finished units are already checkpointed (with --checkpoint).
    let cancel = std::sync::Arc::new(AtomicBool::new(false));
    {
        let cancel = cancel.clone();
        if let Err(e) = ctrlc::set_handler(move || cancel.store(true, std::sync::atomic::Ordering::Relaxed)) {
            tracing::warn!(error = %e, "cannot install the Ctrl-C handler");
        }
    }
    let tables = match pre.run_checkpointed(a.checkpoint.as_deref(), &|p| bar.set_position(p.done), &cancel) {
        Err(srtf::transport::TransportError::Cancelled) => {
            bar.abandon();
            match &a.checkpoint {
                Some(d) => {
                    bail!("cancelled; finished units are saved in {}: rerun the same command to resume", d.display())
                }
                None => bail!("cancelled (give --checkpoint DIR to keep finished work across runs)"),
            }
        }
        r => r?,
    };
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let id = tables.save(vol_id.as_deref(), &a.output)?;
    let mean_rel_se = tables.f_shell_rel_rms_se();
    tracing::info!(seconds = secs, events = tables.events, f_shell_rel_rms_se = mean_rel_se, id = %id, "wrote {}", a.output.display());
    println!(
        "wrote {} (id {}), {:.1} s, {} scattering events, f_shell relative RMS standard error {:.4}",
        a.output.display(),
        &id[..16],
        secs,
        tables.events,
        mean_rel_se
    );
    if let Some(png) = &a.png {
        let img = montage(&tables);
        write_png(png, &img, 0.0)?;
        println!("wrote {}", png.display());
    }
    if tables.f_shell.iter().any(|x| !x.is_finite()) {
        bail!("non-finite values in f_shell");
    }
    Ok(())
}

/// f_shell for the view sample nearest the normal, one tile per light sample,
/// tiles laid out like the light grid (light grid row 0 at the bottom),
/// scaled so the brightest tile's mean is 0.5.
fn montage(t: &srtf::transport::material::Tables) -> Image {
    let s = &t.settings;
    let views = srtf::hemisphere::Hemisphere::new(s.view_n);
    let v = (0..views.count()).max_by(|a, b| views.direction(*a).z.total_cmp(&views.direction(*b).z)).unwrap_or(0);
    let [tx, ty] = s.texels;
    let (w, h) = (tx * s.light_n, ty * s.light_n);
    let mut texels = vec![[0.0f32; 3]; w * h];
    let mut max_mean = 0.0f64;
    for l in 0..s.light_n * s.light_n {
        let (li, lj) = (l % s.light_n, l / s.light_n);
        let mut sum = 0.0;
        for j in 0..ty {
            for i in 0..tx {
                let mut px = [0.0f32; 3];
                for c in 0..3 {
                    px[c] = t.f_shell[t.shell_index(l, v, j * tx + i, c)];
                    sum += px[c] as f64;
                }
                texels[(lj * ty + j) * w + li * tx + i] = px;
            }
        }
        max_mean = max_mean.max(sum / (3 * tx * ty) as f64);
    }
    let k = if max_mean > 0.0 { (0.5 / max_mean) as f32 } else { 1.0 };
    texels.iter_mut().for_each(|p| p.iter_mut().for_each(|x| *x *= k));
    Image::from_texels(w, h, &texels).expect("montage size is within limits")
}
