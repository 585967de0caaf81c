//! `srtf object`: a mesh and a material in, an object asset out (core
//! radiance and transfer matrices per vertex).

use anyhow::{Context, Result, bail};
use srtf::core::radiance::CoreSettings;
use srtf::core::slab::{CoreKernel, Series};
use srtf::core::transfer::TransferSettings;
use srtf::mesh::{Builtin, ImportOptions, Mesh};
use srtf::object::{ObjectAsset, ObjectSettings};
use srtf::scene::{CoreSpec, HomogeneousCore};
use srtf::transport::material::Tables;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `srtf object`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The material asset (from `srtf precompute`).
    #[arg(long)]
    pub material: PathBuf,
    /// A mesh file: OBJ, PLY, glTF (.gltf or .glb).
    #[arg(long, conflicts_with = "builtin")]
    pub mesh: Option<PathBuf>,
    /// A built-in mesh: slab, sphere, torus or shape.
    #[arg(long)]
    pub builtin: Option<String>,
    /// Millimetres per file unit for OBJ and PLY (glTF is in metres).
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// The core: a measured material name (marble, skin1, ...), a JSON core
    /// as in the scene document, e.g. '{"sigma_s":[1,1,1],"sigma_a":[0.01,0.02,0.03],"g":0}',
    /// or "absorber" (L_c = 0: frames show f_shell alone).
    #[arg(long, default_value = "marble")]
    pub core: String,
    /// Output object file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// SH bands of the core radiance and of the transfer matrices.
    #[arg(long, default_value_t = 4)]
    pub bands: usize,
    /// Hierarchical error parameter (0: brute force).
    #[arg(long, default_value_t = CoreSettings::default().error)]
    pub error: f64,
    /// Core radiance sample spacing, mm (default: the core's smallest 1/sigma_t').
    #[arg(long)]
    pub spacing: Option<f64>,
    /// Sub-directions per side of each light cell for the SH projection.
    #[arg(long, default_value_t = 1)]
    pub sub_directions: usize,
    /// Shell-core interreflection: footprint (default) or none (the paper's model).
    #[arg(long, default_value = "footprint")]
    pub series: String,
    /// Core kernel: walk (the split kernel within --far-radius diffusion
    /// lengths, random walks in the core's own domain, the mesh inset by the
    /// shell depth, beyond it: what light through the body needs), split (the
    /// dipole for the unscattered part of f_irra, the diffuse-incidence dipole
    /// for the scattered part and the bounces; a quick preview) or classical
    /// (the paper: the dipole for all of it).
    #[arg(long, default_value = "walk")]
    pub kernel: String,
    /// Random walks of the walk kernel, in all (fewer: faster and noisier;
    /// the object reports its core's noise).
    #[arg(long, default_value_t = CoreSettings::default().walks)]
    pub walks: u64,
    /// The walk kernel's near/far split, in diffusion lengths 1/sigma_tr.
    #[arg(long, default_value_t = CoreSettings::default().far_radius)]
    pub far_radius: f64,
    /// Side of the per-vertex table of the core radiance over light
    /// directions (n x n octahedral nodes) that directional lights read;
    /// 0: none, the SH answers them (it rings past the terminator).
    #[arg(long, default_value_t = CoreSettings::default().directions)]
    pub directions: usize,
    /// Transfer quadrature order (order x 2 order directions per vertex).
    #[arg(long, default_value_t = TransferSettings::default().order)]
    pub transfer_order: usize,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// The core a `--core` argument names; `None` for "absorber".
pub fn parse_core_or_absorber(s: &str) -> Result<Option<HomogeneousCore>> {
    if s.trim() == "absorber" {
        return Ok(None);
    }
    parse_core(s).map(Some)
}

/// The scattering core a `--core` argument names.
pub fn parse_core(s: &str) -> Result<HomogeneousCore> {
    let spec: CoreSpec = if s.trim_start().starts_with('{') {
        serde_json::from_str(s).context("parsing --core JSON")?
    } else {
        serde_json::from_value(serde_json::json!({ "measured": s })).context("--core")?
    };
    match spec.resolve() {
        Ok(Some(c)) => Ok(c),
        Ok(None) => bail!("--core: an object needs a scattering core, not an absorber"),
        Err((field, msg)) => bail!("--core {field}: {msg}"),
    }
}

/// The mesh the arguments name.
pub fn load_mesh(mesh: Option<&PathBuf>, builtin: Option<&str>, scale: f64) -> Result<Mesh> {
    if let Some(p) = mesh {
        let opts = ImportOptions { scale, ..Default::default() };
        let (m, report) = srtf::mesh::load(p, &opts).with_context(|| format!("importing {}", p.display()))?;
        tracing::info!(?report, "mesh imported");
        return Ok(m);
    }
    let name = builtin.unwrap_or("torus");
    let b: Builtin = serde_json::from_value(serde_json::json!(name))
        .with_context(|| format!("unknown built-in mesh {name:?} (slab, sphere, torus, shape)"))?;
    Ok(srtf::mesh::builtin(b))
}

/// Runs `srtf object`.
pub fn run(a: Args) -> Result<()> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().ok();
    }
    let (tables, _, material_id) =
        Tables::load(&a.material).with_context(|| format!("reading material {}", a.material.display()))?;
    let core = parse_core_or_absorber(&a.core)?;
    let mesh = load_mesh(a.mesh.as_ref(), a.builtin.as_deref(), a.scale)?;
    let series = match a.series.as_str() {
        "footprint" => Series::Footprint,
        "none" => Series::None,
        other => bail!("--series {other:?}: footprint or none"),
    };
    let kernel = match a.kernel.as_str() {
        "walk" => CoreKernel::Walk,
        "split" => CoreKernel::Split,
        "classical" => CoreKernel::Classical,
        other => bail!("--kernel {other:?}: walk, split or classical"),
    };
    let settings = ObjectSettings {
        core: CoreSettings {
            bands: a.bands,
            spacing_mm: a.spacing,
            sub_directions: a.sub_directions,
            error: a.error,
            series,
            kernel,
            walks: a.walks,
            far_radius: a.far_radius,
            directions: a.directions,
            ..Default::default()
        },
        transfer: TransferSettings { bands: a.bands, order: a.transfer_order },
    };
    let cancel = std::sync::Arc::new(AtomicBool::new(false));
    {
        let cancel = cancel.clone();
        if let Err(e) = ctrlc::set_handler(move || cancel.store(true, std::sync::atomic::Ordering::Relaxed)) {
            tracing::warn!("no Ctrl-C handler: {e}");
        }
    }
    let bar = super::progress::bar(1000, "object");
    let start = Instant::now();
    let progress = |f: f64| bar.set_position((f * 1000.0) as u64);
    let obj =
        ObjectAsset::precompute_or_absorber(mesh, &tables, &material_id, core.as_ref(), &settings, &progress, &cancel)?;
    bar.finish_and_clear();
    let id = obj.save(&a.output).with_context(|| format!("writing {}", a.output.display()))?;
    let s = &obj.header.stats;
    tracing::info!(
        vertices = obj.header.vertices,
        samples = s.samples,
        spacing_mm = s.spacing_mm,
        evals_per_vertex = s.evals_per_vertex,
        core_s = s.core_seconds,
        transfer_s = s.transfer_seconds,
        area_mm2 = s.area_mm2,
        uv_stretch = ?s.uv_stretch,
        walk = ?s.walk,
        seconds = start.elapsed().as_secs_f64(),
        "object written"
    );
    println!("{id}  {}", a.output.display());
    Ok(())
}
