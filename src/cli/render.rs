//! `srtf render`: one real-time frame of a scene document, from the resident
//! GPU renderer (or its CPU twin with `--cpu`), as a linear EXR or a
//! tone-mapped PNG (`image.exposure`, then [`srtf::image_io::tone_map`]).
//!
//! The document is the one `srtf reference` renders. What the renderer
//! needs and the document may not hold precomputed is made on the way:
//! - `material`: a material asset (`{"asset": "m.srtfmat"}`) is used as is;
//!   a base volume (preset or file) is precomputed first at `--photons`
//!   per light by the default (gather) estimator: about 40 s at the paper's
//!   resolution on two cores;
//! - `object`: an object asset is used as is; a built-in or a mesh file is
//!   precomputed over the document's core (seconds); the slab becomes the
//!   built-in slab mesh (a plate 50 tiles wide) seen through one tile;
//! - the material is compressed with the default options.
//! `--save-material` / `--save-object` keep what was made for the next run.

use anyhow::{Context, Result, anyhow, bail};
use glam::DVec3;
use srtf::compress::{Options, compress};
use srtf::gpu::{Gpu, GpuOptions};
use srtf::object::{ObjectAsset, ObjectSettings};
use srtf::reference::DirectionalLight;
use srtf::reference::mesh::MeshCamera;
use srtf::render::gpu::Renderer;
use srtf::render::{FrameParams, Mode, cpu};
use srtf::scene::output::{OutputFormat, write_image};
use srtf::scene::{BoundingSphere, CameraSpec, LightSpec, LightingMode, ObjectSpec, Scene};
use srtf::transport::{Precompute, Settings};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `srtf render`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The scene document.
    #[arg(long)]
    pub scene: PathBuf,
    /// Output image: `.png` (tone-mapped sRGB) or `.exr` (linear float).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Render with the CPU twin of the GPU renderer instead (shadow rays).
    #[arg(long)]
    pub cpu: bool,
    /// Photons per light when the material must be precomputed (default:
    /// the precompute's, 16000 for its gather estimator).
    #[arg(long, default_value_t = Settings::default().photons)]
    pub photons: u64,
    /// Write the precomputed material here.
    #[arg(long)]
    pub save_material: Option<PathBuf>,
    /// Write the precomputed object here.
    #[arg(long)]
    pub save_object: Option<PathBuf>,
    /// Override `image.exposure`, stops.
    #[arg(long)]
    pub exposure: Option<f32>,
}

/// Runs the command.
pub fn run(a: Args) -> Result<()> {
    let format = OutputFormat::from_path(&a.output)
        .ok_or_else(|| anyhow!("{}: the output must end in .png or .exr", a.output.display()))?;
    let scene = Scene::load(&a.scene)?;
    let cancel = AtomicBool::new(false);
    // The material.
    let t0 = Instant::now();
    let (tables, material_id) = match scene.load_material_asset()? {
        Some((t, _, id)) => (t, id),
        None => {
            let volume = scene.build_volume()?;
            let settings = Settings { photons: a.photons, ..Settings::default() };
            tracing::info!(photons = a.photons, "precomputing the material (no material asset in the document)");
            let pb = super::progress::bar(1000, "material");
            let t = Precompute::new(&volume, settings)?
                .run(
                    &|p| {
                        pb.set_length(p.total);
                        pb.set_position(p.done)
                    },
                    &cancel,
                )
                .context("material precompute")?;
            pb.finish_and_clear();
            let id = match &a.save_material {
                Some(p) => t.save(None, p)?,
                None => String::from("unsaved"),
            };
            (t, id)
        }
    };
    let material_s = t0.elapsed().as_secs_f64();
    // The object.
    let t1 = Instant::now();
    let slab = matches!(scene.object, ObjectSpec::Slab {});
    let object = match scene.load_object_asset()? {
        Some((o, _)) => o,
        None => {
            let mesh = if slab {
                let w = 50.0 * tables.tile_mm[0].max(tables.tile_mm[1]);
                srtf::mesh::builtin::slab(w as f32, 50)?.0
            } else {
                scene.mesh()?.ok_or_else(|| anyhow!("object: the document names no mesh"))?
            };
            // An absorber core gives L_c = 0: the frame shows f_shell alone.
            let core = scene.core_medium()?;
            let settings = ObjectSettings::default();
            let o = ObjectAsset::precompute_or_absorber(
                mesh,
                &tables,
                &material_id,
                core.as_ref(),
                &settings,
                &|_| {},
                &cancel,
            )?;
            if let Some(p) = &a.save_object {
                o.save(p)?;
            }
            o
        }
    };
    let object_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let material = compress(&tables, Some(&material_id), &Options::default())?;
    let compress_s = t2.elapsed().as_secs_f64();
    drop(tables);

    // The frame's parameters.
    let (width, height) = match scene.image {
        Some(i) => (i.width as u32, i.height as u32),
        None if slab => (material.texels[0] as u32, material.texels[1] as u32),
        None => bail!("image: a mesh render needs an image size"),
    };
    let mut shade_view = None;
    let camera = if slab {
        let CameraSpec::Orthographic { direction, .. } = scene.camera else {
            bail!("camera: the slab takes an orthographic camera");
        };
        let tile = material.tile_mm;
        shade_view = Some(DVec3::from_array(direction));
        // One tile at the origin's corner, seen from straight above (texture
        // space, as `srtf reference` lays out a slab), shaded for the
        // document's view direction: uv [0, tile] is world x in [0, tx], z in [-ty, 0].
        MeshCamera::Orthographic {
            centre: DVec3::new(0.5 * tile[0], 0.0, -0.5 * tile[1]),
            towards_camera: DVec3::Y,
            up: DVec3::NEG_Z,
            view_height: tile[1],
        }
    } else {
        let bounds = BoundingSphere::of_mesh(&object.mesh).ok_or_else(|| anyhow!("object: the mesh is empty"))?;
        scene.mesh_camera(&bounds)
    };
    let mut lights = Vec::new();
    for (n, l) in scene.lights.iter().enumerate() {
        match l {
            LightSpec::Directional { direction, irradiance } => {
                lights.push(DirectionalLight { direction: DVec3::from_array(*direction), irradiance: *irradiance })
            }
            LightSpec::DiffuseBelow { .. } => {
                bail!("lights[{n}]: diffuse_below is a reference-only light (the f_core switch); the renderer has none")
            }
        }
    }
    let mode = match scene.mode {
        LightingMode::Local => Mode::Local,
        LightingMode::Environment => Mode::Environment,
    };
    let environment = match (mode, scene.load_environment()?) {
        (Mode::Environment, Some(env)) => Some(env.sh(object.transfer_bands().max(material.bands))?),
        (Mode::Environment, None) => bail!("environment: environment mode needs an environment"),
        _ => None,
    };
    let params = FrameParams {
        camera,
        width,
        height,
        mode,
        lights: if mode == Mode::Local { lights } else { Vec::new() },
        environment,
        shadows: scene.gpu.shadows,
        shadow_map: scene.gpu.shadow_map,
        shade_view,
    };
    let t3 = Instant::now();
    let (image, how) = if a.cpu {
        (cpu::render(&object, &material, &params)?.image, "CPU twin".to_string())
    } else {
        let gpu = Gpu::start(&GpuOptions::default())?;
        let name = gpu.adapter_info().name.clone();
        let frame = gpu
            .run(move |ctx| -> Result<_, srtf::render::RenderError> {
                let r = Renderer::new(&ctx.device)?;
                let m = r.upload_material(ctx, &material)?;
                let o = r.upload_object(ctx, &object)?;
                r.render(ctx, &m, &o, &params, false)
            })?
            .map_err(|e| anyhow!("{e}"))?;
        (
            frame.image,
            format!("GPU ({name}; render {:.1} ms, readback {:.1} ms)", frame.times.render_ms, frame.times.readback_ms),
        )
    };
    let frame_s = t3.elapsed().as_secs_f64();
    let exposure = a.exposure.unwrap_or_else(|| scene.exposure());
    write_image(&a.output, format, &image, exposure)?;
    eprintln!(
        "wrote {} ({width}x{height}, {how}); material {material_s:.1} s, object {object_s:.1} s, compression {compress_s:.1} s, frame with start-up {frame_s:.2} s",
        a.output.display()
    );
    Ok(())
}
