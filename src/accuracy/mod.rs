//! The accuracy suite of `srtf bench accuracy`: the whole real-time model,
//! end to end (shell transport, object precompute on the built-in slab
//! mesh, compression, a frame from the GPU renderer or its CPU twin),
//! against the layered-slab reference path tracer (`srtf reference`) of
//! the same volume over the same homogeneous core, on base volumes of
//! different character, at view/light pairs from normal incidence to
//! grazing.
//!
//! Each frame shows one tile of the slab from straight above at one pixel
//! per texel, shaded for the pair's view direction (the layout `srtf
//! reference` gives a slab), so the model's frame and the reference image
//! are the same texels. Per case and channel the suite reports the error of
//! the tile mean, the per-pixel relative RMS (and that RMS with the
//! reference's own per-pixel noise removed in quadrature), the reference's
//! standard error of the tile mean, and the time of every stage.
//!
//! The volumes ([`suite`]) are built here in code; none is the project's own
//! tuned preset except `jade` and `skin`, which are in the suite so that a
//! figure measured on them can be set beside the others.

pub mod exitance;
pub mod report;

use crate::compress::{Compressed, Options, compress};
use crate::gpu::{Gpu, GpuOptions};
use crate::image_io::Image;
use crate::mesh::builtin;
use crate::object::{ObjectAsset, ObjectSettings};
use crate::reference::mesh::MeshCamera;
use crate::reference::{Below, DirectionalLight, render_slab};
use crate::render::FrameParams;
use crate::render::gpu::Renderer;
use crate::scene::{HomogeneousCore, RenderSpec, slab_to_world};
use crate::transport::material::Tables;
use crate::transport::{Precompute, Settings};
use crate::volume::presets::{PresetSpec, build, measured};
use crate::volume::{BaseVolume, Voxel};
use glam::DVec3;
use serde::Serialize;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Why a suite run stopped.
#[derive(Debug, thiserror::Error)]
pub enum AccuracyError {
    /// A stage failed: which, and why.
    #[error("{case}: {stage}: {message}")]
    Stage {
        /// The case.
        case: String,
        /// The stage (`material`, `object`, `compression`, `frame`, `reference`).
        stage: &'static str,
        /// The error.
        message: String,
    },
}

fn stage<'a>(case: &'a str, stage: &'static str) -> impl Fn(&dyn std::fmt::Display) -> AccuracyError + 'a {
    move |e| AccuracyError::Stage { case: case.to_string(), stage, message: e.to_string() }
}

/// One base volume over one homogeneous core.
#[derive(Clone, Debug)]
pub struct Case {
    /// Short name (table rows, plot labels).
    pub name: &'static str,
    /// What it stands for.
    pub what: &'static str,
    /// The shell's base volume.
    pub volume: BaseVolume,
    /// The core below it.
    pub core: HomogeneousCore,
    /// The core's measured-material name.
    pub core_name: &'static str,
}

/// A view and a light direction, in degrees from the normal. The view
/// lies in the x-z plane towards +x, the light towards -x: light crosses
/// the tile towards the viewer (phi between them 180 degrees).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Pair {
    /// View zenith angle, degrees.
    pub view_deg: f64,
    /// Light zenith angle, degrees.
    pub light_deg: f64,
}

impl Pair {
    /// Towards the eye, in the base volume's frame (z up).
    pub fn view(&self) -> DVec3 {
        let t = self.view_deg.to_radians();
        DVec3::new(t.sin(), 0.0, t.cos())
    }

    /// Towards the light, in the base volume's frame.
    pub fn light(&self) -> DVec3 {
        let t = self.light_deg.to_radians();
        DVec3::new(-t.sin(), 0.0, t.cos())
    }

    /// `"30/45"`.
    pub fn label(&self) -> String {
        format!("{}/{}", self.view_deg, self.light_deg)
    }
}

/// The suite's view/light pairs: normal incidence, the two oblique pairs of
/// the outside check, grazing light and a grazing view.
pub const PAIRS: [Pair; 5] = [
    Pair { view_deg: 0.0, light_deg: 0.0 },
    Pair { view_deg: 30.0, light_deg: 45.0 },
    Pair { view_deg: 60.0, light_deg: 70.0 },
    Pair { view_deg: 0.0, light_deg: 80.0 },
    Pair { view_deg: 80.0, light_deg: 20.0 },
];

fn voxel(sigma_t: [f32; 3], albedo: [f32; 3], g: f32) -> Voxel {
    Voxel { sigma_t, albedo, g }
}

/// A measured material's voxel with asymmetry `g` (`sigma_s = sigma_s' / (1 - g)`).
fn measured_voxel(name: &str, g: f32) -> Voxel {
    measured(name).expect("a row of the measured table").voxel(g)
}

fn core(name: &'static str) -> HomogeneousCore {
    HomogeneousCore::measured(name, 0.0).expect("a row of the measured table")
}

/// Side of the suite's tiles, voxels, and their voxel edge, mm: 0.8 mm tiles.
const SIDE: usize = 16;
const H: f64 = 0.05;

/// A tile of `SIDE x SIDE x nz` voxels filled by `f(i, j, k)`.
fn tile(nz: usize, f: impl Fn(usize, usize, usize) -> Voxel) -> BaseVolume {
    let mut v = BaseVolume::filled([SIDE, SIDE, nz], H, Voxel::EMPTY);
    for k in 0..nz {
        for j in 0..SIDE {
            for i in 0..SIDE {
                v.set(i, j, k, f(i, j, k));
            }
        }
    }
    v
}

/// The suite: base volumes of different character over a homogeneous core,
/// all 0.8 mm tiles of 16 x 16 voxels of 0.05 mm.
pub fn suite() -> Vec<Case> {
    let two_pi = std::f64::consts::TAU;
    let skin1 = measured_voxel("skin1", 0.0);
    vec![
        Case {
            name: "skin1-shell",
            what: "homogeneous skin1 shell (0.8 mm) over skin1: the semi-infinite medium",
            volume: tile(16, |_, _, _| skin1),
            core: core("skin1"),
            core_name: "skin1",
        },
        Case {
            name: "no-shell",
            what: "an empty shell (one layer of vacuum: f_shell = f_back = 0, f_core = 1) over skin1: the core alone",
            volume: tile(1, |_, _, _| Voxel::EMPTY),
            core: core("skin1"),
            core_name: "skin1",
        },
        Case {
            name: "dense-layers",
            what: "dense top (sigma_t h = 3) over a red-absorbing layer, over skin1",
            volume: tile(12, |_, _, k| match k {
                8.. => voxel([60.0; 3], [0.97, 0.95, 0.93], 0.0),
                4..=7 => voxel([6.0, 4.0, 4.0], [0.3, 0.95, 0.95], 0.0),
                _ => skin1,
            }),
            core: core("skin1"),
            core_name: "skin1",
        },
        Case {
            name: "mesostructure",
            what: "ridged height field (empty voxels above) with dense blobs, g 0.3, over skin1",
            volume: tile(16, |i, j, k| {
                let (x, y) = (i as f64 / SIDE as f64, j as f64 / SIDE as f64);
                // The surface: a ridge along y and bumps, 9 to 15 voxels high.
                let top = 12.0 + 2.5 * (two_pi * x).sin() + 1.0 * (2.0 * two_pi * y).cos();
                if k as f64 >= top {
                    return Voxel::EMPTY;
                }
                let blob = |cx: f64, cy: f64, cz: f64, r: f64| {
                    let (dx, dy) = ((x - cx + 0.5).rem_euclid(1.0) - 0.5, (y - cy + 0.5).rem_euclid(1.0) - 0.5);
                    let dz = (k as f64 + 0.5) / SIDE as f64 - cz;
                    dx * dx + dy * dy + dz * dz < r * r
                };
                if blob(0.3, 0.3, 0.55, 0.18) || blob(0.75, 0.7, 0.35, 0.15) {
                    voxel([20.0, 16.0, 12.0], [0.99, 0.9, 0.7], 0.3)
                } else {
                    voxel([2.5; 3], [0.98, 0.9, 0.8], 0.3)
                }
            }),
            core: core("skin1"),
            core_name: "skin1",
        },
        Case {
            name: "forward-g0.9",
            what: "marble with g 0.9 (sigma_s' as measured), 0.8 mm over marble",
            volume: tile(16, |_, _, _| measured_voxel("marble", 0.9)),
            core: core("marble"),
            core_name: "marble",
        },
        Case {
            name: "low-albedo",
            what: "albedo 0.5, sigma_t 4/mm, 0.8 mm over skin1",
            volume: tile(16, |_, _, _| voxel([4.0; 3], [0.5; 3], 0.0)),
            core: core("skin1"),
            core_name: "skin1",
        },
        Case {
            name: "chromatic",
            what: "chromatic extinction 0.5 / 2 / 8 per mm, albedo 0.95, 0.8 mm over marble",
            volume: tile(16, |_, _, _| voxel([0.5, 2.0, 8.0], [0.95; 3], 0.0)),
            core: core("marble"),
            core_name: "marble",
        },
        Case {
            name: "thin-shell",
            what: "skin2, 0.1 mm (2 voxels) over skin1",
            volume: tile(2, |_, _, _| measured_voxel("skin2", 0.0)),
            core: core("skin1"),
            core_name: "skin1",
        },
        Case {
            name: "thick-shell",
            what: "skin2, 1.6 mm (32 voxels) over skin1",
            volume: tile(32, |_, _, _| measured_voxel("skin2", 0.0)),
            core: core("skin1"),
            core_name: "skin1",
        },
        Case {
            name: "jade",
            what: "the jade preset (16 x 16 x 16 voxels of 0.05 mm) over marble",
            volume: build(&PresetSpec::Jade { seed: 1, dims: Some([SIDE, SIDE, 16]), voxel_size_mm: Some(H) })
                .expect("the jade preset"),
            core: core("marble"),
            core_name: "marble",
        },
        Case {
            name: "skin",
            what: "the skin preset (16 x 16 x 16 voxels of 0.05 mm) over skin1",
            volume: build(&PresetSpec::Skin { seed: 3, dims: Some([SIDE, SIDE, 16]), voxel_size_mm: Some(H) })
                .expect("the skin preset"),
            core: core("skin1"),
            core_name: "skin1",
        },
    ]
}

/// How the model's frames are made.
pub trait Frames {
    /// One frame per parameter set, of `object` in `material`.
    fn render(
        &mut self,
        object: &ObjectAsset,
        material: &Compressed,
        params: &[FrameParams],
    ) -> Result<Vec<Image>, String>;
    /// What renders them (for the report).
    fn name(&self) -> String;
}

/// The CPU twin of the renderer.
pub struct CpuFrames;

impl Frames for CpuFrames {
    fn render(&mut self, o: &ObjectAsset, m: &Compressed, params: &[FrameParams]) -> Result<Vec<Image>, String> {
        params.iter().map(|p| crate::render::cpu::render(o, m, p).map(|f| f.image).map_err(|e| e.to_string())).collect()
    }

    fn name(&self) -> String {
        "CPU twin".into()
    }
}

/// The resident GPU renderer, one device for the whole run.
pub struct GpuFrames(pub Gpu);

impl GpuFrames {
    /// Starts the device.
    pub fn start() -> Result<GpuFrames, String> {
        Gpu::start(&GpuOptions::default()).map(GpuFrames).map_err(|e| e.to_string())
    }
}

impl Frames for GpuFrames {
    fn render(&mut self, o: &ObjectAsset, m: &Compressed, params: &[FrameParams]) -> Result<Vec<Image>, String> {
        let (o, m, params) = (o.clone(), m.clone(), params.to_vec());
        self.0
            .run(move |ctx| -> Result<Vec<Image>, String> {
                let r = Renderer::new(&ctx.device).map_err(|e| e.to_string())?;
                let gm = r.upload_material(ctx, &m).map_err(|e| e.to_string())?;
                let go = r.upload_object(ctx, &o).map_err(|e| e.to_string())?;
                params
                    .iter()
                    .map(|p| r.render(ctx, &gm, &go, p, false).map(|f| f.image).map_err(|e| e.to_string()))
                    .collect()
            })
            .map_err(|e| e.to_string())?
    }

    fn name(&self) -> String {
        format!("GPU ({})", self.0.adapter_info().name)
    }
}

/// The reference image of one case at one pair.
#[derive(Clone, Debug)]
pub struct Reference {
    /// The pair.
    pub pair: Pair,
    /// Mean radiance per texel.
    pub mean: Image,
    /// Standard error of each texel's mean.
    pub stderr: Image,
    /// Wall time, s.
    pub seconds: f64,
}

/// Renders the reference of `case` at each pair, `px x px` texels per tile.
pub fn references(
    case: &Case,
    pairs: &[Pair],
    px: usize,
    spp: u32,
    seed: u64,
) -> Result<Vec<Reference>, AccuracyError> {
    let cancel = AtomicBool::new(false);
    pairs
        .iter()
        .map(|&pair| {
            let t = Instant::now();
            let lights = [DirectionalLight { direction: pair.light(), irradiance: [1.0; 3] }];
            let spec = RenderSpec { spp, seed, max_depth: None };
            let out = render_slab(
                &case.volume,
                &Below::Core(case.core),
                &lights,
                pair.view(),
                px,
                px,
                &spec,
                &|_| {},
                &cancel,
            )
            .map_err(|e| stage(case.name, "reference")(&e))?;
            Ok(Reference { pair, mean: out.mean, stderr: out.stderr, seconds: t.elapsed().as_secs_f64() })
        })
        .collect()
}

/// The model's frames of one case at each pair, and what they cost.
#[derive(Clone, Debug)]
pub struct ModelRun {
    /// The settings of the material.
    pub settings: Settings,
    /// One frame per pair.
    pub frames: Vec<Image>,
    /// The material's reported relative RMS standard error of `f_shell`.
    pub material_noise: f64,
    /// Wall times, s: shell transport, object, compression, all frames.
    pub material_s: f64,
    /// Object precompute.
    pub object_s: f64,
    /// Compression.
    pub compress_s: f64,
    /// All frames.
    pub frames_s: f64,
}

/// The camera of a slab frame: one tile of the built-in slab mesh from
/// straight above, uv `[0, tile]` at world x in `[0, tx]`, z in `[-ty, 0]`
/// (texture space, the layout `srtf reference` gives a slab).
pub fn slab_tile_camera(tile_mm: [f64; 2]) -> MeshCamera {
    MeshCamera::Orthographic {
        centre: DVec3::new(0.5 * tile_mm[0], 0.0, -0.5 * tile_mm[1]),
        towards_camera: DVec3::Y,
        up: DVec3::NEG_Z,
        view_height: tile_mm[1],
    }
}

/// The built-in slab mesh an object of a slab material is made on: a plate
/// 50 tiles wide in 50 x 50 cells (far wider than the core's diffusion
/// length for the measured materials, so its edges do not reach the tile).
pub fn slab_plate(tile_mm: [f64; 2]) -> Result<crate::mesh::Mesh, crate::mesh::MeshError> {
    let w = 50.0 * tile_mm[0].max(tile_mm[1]);
    Ok(builtin::slab(w as f32, 50)?.0)
}

/// The shell transport of `case` with `settings`, and its wall time, s.
pub fn material(case: &Case, settings: &Settings) -> Result<(Tables, f64), AccuracyError> {
    let t0 = Instant::now();
    let tables = Precompute::new(&case.volume, settings.clone())
        .and_then(|p| p.run(&|_| {}, &AtomicBool::new(false)))
        .map_err(|e| stage(case.name, "material")(&e))?;
    Ok((tables, t0.elapsed().as_secs_f64()))
}

/// Runs the model of `case` with `settings` at each pair.
pub fn model(
    case: &Case,
    settings: &Settings,
    pairs: &[Pair],
    frames: &mut dyn Frames,
) -> Result<ModelRun, AccuracyError> {
    let (tables, material_s) = material(case, settings)?;
    model_with(case, &tables, material_s, pairs, frames)
}

/// [`model`] from a material already made (in `material_s` seconds).
pub fn model_with(
    case: &Case,
    tables: &Tables,
    material_s: f64,
    pairs: &[Pair],
    frames: &mut dyn Frames,
) -> Result<ModelRun, AccuracyError> {
    let cancel = AtomicBool::new(false);
    let material_noise = tables.f_shell_rel_rms_se();
    let t1 = Instant::now();
    let mesh = slab_plate(tables.tile_mm).map_err(|e| stage(case.name, "object")(&e))?;
    let object =
        ObjectAsset::precompute(mesh, tables, case.name, &case.core, &ObjectSettings::default(), &|_| {}, &cancel)
            .map_err(|e| stage(case.name, "object")(&e))?;
    let object_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let material =
        compress(tables, Some(case.name), &Options::default()).map_err(|e| stage(case.name, "compression")(&e))?;
    let compress_s = t2.elapsed().as_secs_f64();
    let [tx, ty] = tables.settings.texels;
    let params: Vec<FrameParams> = pairs
        .iter()
        .map(|p| {
            let sun = DirectionalLight { direction: slab_to_world(p.light()), irradiance: [1.0; 3] };
            let mut f = FrameParams::local(slab_tile_camera(tables.tile_mm), tx as u32, ty as u32, sun);
            f.shade_view = Some(slab_to_world(p.view()));
            f
        })
        .collect();
    let t3 = Instant::now();
    let images = frames.render(&object, &material, &params).map_err(|e| stage(case.name, "frame")(&e))?;
    Ok(ModelRun {
        settings: tables.settings.clone(),
        frames: images,
        material_noise,
        material_s,
        object_s,
        compress_s,
        frames_s: t3.elapsed().as_secs_f64(),
    })
}

/// The curved case's name: the `skin1-shell` material (a homogeneous skin1
/// shell) over a skin1 core on a sphere of radius [`SPHERE_RADIUS_MM`], one
/// homogeneous medium, which the mesh reference renders exactly.
pub const SPHERE_CASE: &str = "sphere-skin1";
/// The sphere's radius, mm.
pub const SPHERE_RADIUS_MM: f64 = 10.0;
/// The sphere's light directions, degrees from the camera (in its rows,
/// the pair `0/deg`): lit from the side of the camera, from the side, and
/// from behind.
pub const SPHERE_LIGHTS: [f64; 4] = [30.0, 90.0, 150.0, 180.0];
/// The same sphere with an empty shell ([`empty_shell`]): the core kernel
/// alone, against the same reference images.
pub const SPHERE_EMPTY_CASE: &str = "sphere-skin1-empty-shell";

/// Tables of an empty shell on the grid of `like`: all light enters
/// unscattered (`f_irra = mu_l`, all of it direct), nothing is reflected
/// or returned (`f_shell = f_back = 0`), the core's radiance passes
/// unchanged (`f_core = 1`), at depth 0. Over a core of the object's own
/// medium the model is then the core kernel alone with a Lambertian exit
/// and no single scattering: the core's share of an error, with two of
/// its own. A diffusing half-space is darker towards grazing view
/// (Chandrasekhar's law: at normal view about 1.3 times `flux / pi` under
/// conservative isotropic scattering), which a shell's `f_core` resolves
/// and the empty shell does not; and at oblique light the low orders that
/// a shell's tables carry are missing (the slab suite's `no-shell` case:
/// -31 to -54 % at 60/70).
pub fn empty_shell(like: &Tables) -> Tables {
    let mut t = like.clone();
    let per_light = t.texels() * 3;
    let lights = crate::hemisphere::Hemisphere::new(t.settings.light_n);
    for l in 0..lights.count() {
        let mu = lights.direction(l).z as f32;
        t.f_irra[l * per_light..(l + 1) * per_light].fill(mu);
    }
    t.f_irra_direct = Some(t.f_irra.clone());
    t.f_shell.fill(0.0);
    t.f_core.fill(1.0);
    t.f_back.fill(0.0);
    for se in [&mut t.f_shell_se, &mut t.f_core_se, &mut t.f_irra_se, &mut t.f_back_se] {
        se.fill(0.0);
    }
    t.shell_depth_mm = Some(0.0);
    t
}

/// What the curved case cost, s.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct SphereRun {
    /// Object precompute (the default core kernel).
    pub object_s: f64,
    /// The same under the empty shell.
    pub empty_object_s: f64,
    /// Compression.
    pub compress_s: f64,
    /// All frames.
    pub frames_s: f64,
    /// All reference images.
    pub reference_s: f64,
    /// Pixels compared per frame (those the object covers fully).
    pub pixels: usize,
}

/// The curved case: the material `tables` of a homogeneous skin1 shell on
/// a sphere over a skin1 core, at the defaults of `srtf object`, seen along
/// +z orthographically at `px x px` pixels, against the mesh reference at
/// `spp`, lit at each of [`SPHERE_LIGHTS`]; and the same under the empty
/// shell ([`SPHERE_EMPTY_CASE`]). Compared over the pixels the reference
/// sees fully covered. Rows by light, the material's first.
pub fn sphere(
    tables: &Tables,
    frames: &mut dyn Frames,
    px: usize,
    spp: u32,
    seed: u64,
) -> Result<(Vec<Row>, SphereRun), AccuracyError> {
    let err = |what: &'static str| stage(SPHERE_CASE, what);
    let cancel = AtomicBool::new(false);
    let medium = core("skin1");
    let (mesh, _) = builtin::uv_sphere(SPHERE_RADIUS_MM as f32, 48, 96).map_err(|e| err("object")(&e))?;
    let t1 = Instant::now();
    let object = ObjectAsset::precompute(
        mesh.clone(),
        tables,
        SPHERE_CASE,
        &medium,
        &ObjectSettings::default(),
        &|_| {},
        &cancel,
    )
    .map_err(|e| err("object")(&e))?;
    let mut run = SphereRun { object_s: t1.elapsed().as_secs_f64(), ..SphereRun::default() };
    let empty = empty_shell(tables);
    let t1 = Instant::now();
    let empty_object =
        ObjectAsset::precompute(mesh, &empty, SPHERE_EMPTY_CASE, &medium, &ObjectSettings::default(), &|_| {}, &cancel)
            .map_err(|e| err("object")(&e))?;
    run.empty_object_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let material = compress(tables, Some(SPHERE_CASE), &Options::default()).map_err(|e| err("compression")(&e))?;
    run.compress_s = t2.elapsed().as_secs_f64();
    let empty_material =
        compress(&empty, Some(SPHERE_EMPTY_CASE), &Options::default()).map_err(|e| err("compression")(&e))?;
    let camera = MeshCamera::Orthographic {
        centre: DVec3::ZERO,
        towards_camera: DVec3::Z,
        up: DVec3::Y,
        view_height: 2.2 * SPHERE_RADIUS_MM,
    };
    let lights: Vec<DirectionalLight> = SPHERE_LIGHTS
        .iter()
        .map(|deg| {
            let a = deg.to_radians();
            DirectionalLight { direction: DVec3::new(a.sin(), 0.0, a.cos()), irradiance: [1.0; 3] }
        })
        .collect();
    let params: Vec<FrameParams> =
        lights.iter().map(|&l| FrameParams::local(camera, px as u32, px as u32, l)).collect();
    let t3 = Instant::now();
    let images = frames.render(&object, &material, &params).map_err(|e| err("frame")(&e))?;
    run.frames_s = t3.elapsed().as_secs_f64();
    let empty_images = frames.render(&empty_object, &empty_material, &params).map_err(|e| err("frame")(&e))?;
    let mut rows = Vec::new();
    for (((deg, light), frame), empty_frame) in SPHERE_LIGHTS.iter().zip(&lights).zip(&images).zip(&empty_images) {
        let t = Instant::now();
        let reference = crate::reference::mesh::MeshReference::from_mesh(&object.mesh, &medium, &[*light], None)
            .map_err(|e| err("reference")(&e))?;
        let out = reference
            .render(&camera, px, px, &RenderSpec { spp, seed, max_depth: None }, &|_| {}, &cancel)
            .map_err(|e| err("reference")(&e))?;
        let seconds = t.elapsed().as_secs_f64();
        run.reference_s += seconds;
        let covered: Vec<usize> = (0..px * px).filter(|&p| out.coverage[p] >= 1.0).collect();
        run.pixels = covered.len();
        let pair = Pair { view_deg: 0.0, light_deg: *deg };
        rows.push(row(SPHERE_CASE, pair, frame, &out.mean, &out.stderr, &covered, seconds));
        rows.push(row(SPHERE_EMPTY_CASE, pair, empty_frame, &out.mean, &out.stderr, &covered, seconds));
    }
    Ok((rows, run))
}

/// One case at one pair: the model against the reference.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// The case.
    pub case: String,
    /// The pair.
    pub pair: Pair,
    /// Tile means, R / G / B: the model's frame.
    pub model: [f64; 3],
    /// The reference's.
    pub reference: [f64; 3],
    /// The reference tile mean's standard error.
    pub reference_se: [f64; 3],
    /// Per-pixel relative RMS of the frame against the reference,
    /// `sqrt(sum (a - b)^2 / sum b^2)`.
    pub pixel_rms: [f64; 3],
    /// The reference's own per-pixel noise on the same scale,
    /// `sqrt(sum se^2 / sum b^2)`.
    pub reference_noise: [f64; 3],
    /// Wall time of the reference, s.
    pub reference_s: f64,
}

impl Row {
    /// Relative error of the tile mean, channel `c`.
    pub fn error(&self, c: usize) -> f64 {
        self.model[c] / self.reference[c] - 1.0
    }

    /// The reference's relative standard error of the tile mean.
    pub fn error_se(&self, c: usize) -> f64 {
        self.reference_se[c] / self.reference[c]
    }

    /// The per-pixel relative RMS with the reference's noise removed in
    /// quadrature (0 where the noise is larger).
    pub fn pixel_rms_corrected(&self, c: usize) -> f64 {
        (self.pixel_rms[c].powi(2) - self.reference_noise[c].powi(2)).max(0.0).sqrt()
    }
}

/// The rows of one case: its model run against its references (same pairs,
/// same order).
pub fn compare(case: &Case, run: &ModelRun, refs: &[Reference]) -> Vec<Row> {
    run.frames
        .iter()
        .zip(refs)
        .map(|(frame, r)| {
            let all: Vec<usize> = (0..r.mean.data.len()).collect();
            row(case.name, r.pair, frame, &r.mean, &r.stderr, &all, r.seconds)
        })
        .collect()
}

/// One row: `frame` against the reference `mean` (standard errors
/// `stderr`) over the pixels `pixels`.
fn row(case: &str, pair: Pair, frame: &Image, mean: &Image, stderr: &Image, pixels: &[usize], seconds: f64) -> Row {
    let (mut num, mut den, mut noise) = ([0.0f64; 3], [0.0f64; 3], [0.0f64; 3]);
    let (mut sums, mut se2) = ([[0.0f64; 2]; 3], [0.0f64; 3]);
    for &p in pixels {
        let (a, b, s) = (frame.data[p], mean.data[p], stderr.data[p]);
        for c in 0..3 {
            num[c] += (a[c] as f64 - b[c] as f64).powi(2);
            den[c] += (b[c] as f64).powi(2);
            noise[c] += (s[c] as f64).powi(2);
            sums[c][0] += a[c] as f64;
            sums[c][1] += b[c] as f64;
            se2[c] += (s[c] as f64).powi(2);
        }
    }
    let n = pixels.len().max(1) as f64;
    Row {
        case: case.to_string(),
        pair,
        model: sums.map(|s| s[0] / n),
        reference: sums.map(|s| s[1] / n),
        reference_se: se2.map(|v| v.sqrt() / n),
        pixel_rms: std::array::from_fn(|c| (num[c] / den[c]).sqrt()),
        reference_noise: std::array::from_fn(|c| (noise[c] / den[c]).sqrt()),
        reference_s: seconds,
    }
}

/// The tile-mean errors of `rows` over all pairs and channels: (RMS, worst
/// absolute), relative.
pub fn summary(rows: &[Row]) -> (f64, f64) {
    let e: Vec<f64> = rows.iter().flat_map(|r| (0..3).map(|c| r.error(c))).collect();
    let rms = (e.iter().map(|x| x * x).sum::<f64>() / e.len().max(1) as f64).sqrt();
    (rms, e.iter().fold(0.0f64, |m, x| m.max(x.abs())))
}
