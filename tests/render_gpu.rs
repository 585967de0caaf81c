//! The resident GPU renderer against its CPU twin (`srtf::render::cpu`):
//! the same compressed formulas, pixel by pixel, in both lighting modes,
//! every array format, orthographic and perspective cameras, and the shadow
//! map against shadow rays.
//!
//! Pixels are compared where both renderers see the same triangle (the
//! silhouette's pixels can differ in which triangle a pixel centre falls
//! on) and the texel under the point is not ambiguous (within 1e-3 texel
//! of a texel edge, f32 and f64 may pick different texels). The tolerance,
//! relative RMS <= 1e-3, is the issue's; what is measured is ~1e-6 (f32
//! arithmetic against f64).

use std::sync::OnceLock;

use glam::DVec3;
use srtf::compress::{Channels, Compressed, Format, Options, Packed, Quant, Rank, compress};
use srtf::envmap::{EnvSettings, EnvSh, SkyPatch, project, synthetic_sky};
use srtf::gpu::{Gpu, GpuOptions};
use srtf::image_io::Image;
use srtf::object::ObjectAsset;
use srtf::reference::DirectionalLight;
use srtf::reference::mesh::MeshCamera;
use srtf::render::gpu::Renderer;
use srtf::render::{FrameParams, Interpolation, Mode, Taps, cpu, framing_camera};
use srtf::transport::material::Tables;

mod render_common;

fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(render_common::jade_tables)
}

fn object() -> &'static ObjectAsset {
    static O: OnceLock<ObjectAsset> = OnceLock::new();
    O.get_or_init(|| render_common::jade_torus(tables()))
}

fn compressed(quant: Quant) -> Compressed {
    compress(tables(), None, &Options { quant, ..Options::default() }).unwrap()
}

fn sun() -> DirectionalLight {
    DirectionalLight { direction: DVec3::new(0.4, 1.0, 0.5), irradiance: [1.0, 0.9, 0.8] }
}

/// A sky: a bright warm patch and a blue gradient, equirectangular.
fn environment() -> EnvSh {
    let sun = SkyPatch { theta: 0.6, phi: 1.0, half_theta: 0.3, half_phi: 0.4, radiance: 6.0 };
    project(&synthetic_sky(64, 32, sun), &EnvSettings::default()).unwrap()
}

fn gpu() -> Option<Gpu> {
    Gpu::start_for_test("render_gpu", &GpuOptions::default())
}

struct Compared {
    rel_rms: f64,
    pixels: usize,
    mismatched: usize,
    covered: usize,
    mean: f64,
    cpu: Image,
    /// Whether the GPU read the weights from uniform buffers.
    weights_uniform: bool,
}

/// Renders on both and compares over the pixels both see alike.
fn compare(gpu: &Gpu, material: Compressed, params: FrameParams) -> Compared {
    compare_object(gpu, object(), material, params)
}

fn compare_object(gpu: &Gpu, obj: &'static ObjectAsset, material: Compressed, params: FrameParams) -> Compared {
    compare_lookups(gpu, obj, material, params, Interpolation::default(), Interpolation::default())
}

/// The GPU with lookups `gpu_interp` against the CPU twin with `cpu_interp`.
fn compare_lookups(
    gpu: &Gpu,
    obj: &'static ObjectAsset,
    material: Compressed,
    params: FrameParams,
    gpu_interp: Interpolation,
    cpu_interp: Interpolation,
) -> Compared {
    let cpu = cpu::render_with(obj, &material, &params, cpu_interp).unwrap();
    let p2 = params.clone();
    let frame = gpu
        .run(move |ctx| {
            let r = Renderer::with_interpolation(&ctx.device, gpu_interp).unwrap();
            let m = r.upload_material(ctx, &material).unwrap();
            let o = r.upload_object(ctx, obj).unwrap();
            (r.render(ctx, &m, &o, &p2, true).unwrap(), m.weights_in_uniforms())
        })
        .unwrap();
    let (frame, weights_uniform) = frame;
    let tri = frame.triangle.unwrap();
    let (mut num, mut den, mut pixels, mut mismatched, mut covered, mut sum) = (0.0, 0.0, 0, 0, 0, 0.0);
    for p in 0..tri.len() {
        if tri[p] != 0 || cpu.triangle[p] != 0 {
            covered += 1;
        }
        if tri[p] != cpu.triangle[p] {
            mismatched += 1;
            continue;
        }
        if tri[p] == 0 {
            // Background: both must be exactly zero.
            assert_eq!(frame.image.data[p], [0.0; 3], "GPU background pixel {p} is not zero");
            continue;
        }
        if cpu.ambiguous[p] {
            continue;
        }
        pixels += 1;
        for c in 0..3 {
            let (a, b) = (frame.image.data[p][c] as f64, cpu.image.data[p][c] as f64);
            assert!(a.is_finite(), "GPU pixel {p} is not finite");
            num += (a - b).powi(2);
            den += b * b;
            sum += b;
        }
    }
    Compared {
        rel_rms: (num / den).sqrt(),
        pixels,
        mismatched,
        covered,
        mean: sum / (3 * pixels.max(1)) as f64,
        cpu: cpu.image,
        weights_uniform,
    }
}

fn check(name: &str, c: &Compared) {
    check_within(name, c, 1e-3);
}

fn check_within(name: &str, c: &Compared, bound: f64) {
    eprintln!(
        "{name}: rel RMS {:.3e} over {} pixels (mean {:.4}); {} of {} covered pixels see another triangle",
        c.rel_rms, c.pixels, c.mean, c.mismatched, c.covered
    );
    assert!(c.pixels > 2000, "{name}: too few pixels compared ({})", c.pixels);
    assert!(c.mean > 1e-3, "{name}: the frame is (nearly) black: mean {}", c.mean);
    assert!(c.rel_rms <= bound, "{name}: GPU vs CPU relative RMS {} > {bound}", c.rel_rms);
    assert!((c.mismatched as f64) < 0.01 * c.covered as f64, "{name}: {} silhouette mismatches", c.mismatched);
}

/// A 160 x 120 frame of the torus without shadows: local under the sun,
/// or under the sky's SH.
fn unshadowed_params(environment_mode: bool) -> FrameParams {
    let mut params = FrameParams::local(camera(), 160, 120, sun());
    params.shadows = false;
    if environment_mode {
        params.mode = Mode::Environment;
        params.lights.clear();
        params.environment = Some(environment());
    }
    params
}

fn camera() -> MeshCamera {
    framing_camera(&object().mesh, camera_direction(), DVec3::Y)
}

#[test]
fn local_mode_matches_the_cpu_in_every_format() {
    let Some(gpu) = gpu() else { return };
    for quant in [
        Quant::Auto { tolerance: 0.005 },
        Quant::Smallest { tolerance: 0.005 },
        Quant::Fixed(Format::Unorm8),
        Quant::Fixed(Format::Unorm16),
        Quant::Fixed(Format::F16),
        Quant::Fixed(Format::F32),
    ] {
        let mut params = FrameParams::local(camera(), 160, 120, sun());
        params.shadows = false;
        params.lights.push(DirectionalLight { direction: DVec3::new(-0.8, 0.3, -0.2), irradiance: [0.2, 0.3, 0.5] });
        let c = compare(&gpu, compressed(quant), params);
        check(&format!("local {quant:?}"), &c);
        // k = 8 in three channels: two blocks of four terms, so the weights
        // fit the uniform buffers in one- and two-word formats, and f32
        // takes the storage-buffer path; both are checked.
        assert_eq!(c.weights_uniform, quant != Quant::Fixed(Format::F32), "{quant:?}");
    }
}

/// f16 arrays are stored plain (scale 1, offset 0) when their magnitudes
/// allow, and the shader then skips their parameters; out of that range
/// they are normalised, and it must read them. The maps scaled up by 2^24
/// and the weights down by as much (the same shell) take the normalised
/// path, then the core scaled up by 2^24 (a frame of the core alone, in
/// effect); the other arrays stay plain.
#[test]
fn plain_and_normalised_f16_arrays_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let plain = compressed(Quant::Fixed(Format::F16));
    assert!(plain.maps.is_plain() && plain.weights.is_plain() && plain.core.is_plain() && plain.sh.is_plain());
    let s = (1u32 << 24) as f32;
    let rescale = |p: &Packed, f: f32| {
        let v: Vec<f32> = p.values.iter().map(|x| x * f).collect();
        Packed::quantise(Format::F16, p.shape, &v)
    };
    let mut shell = plain.clone();
    shell.maps = rescale(&plain.maps, s);
    shell.weights = rescale(&plain.weights, 1.0 / s);
    assert!(!shell.maps.is_plain() && !shell.weights.is_plain());
    let mut core = plain.clone();
    core.core = rescale(&plain.core, s);
    assert!(!core.core.is_plain());
    for (name, m) in [("normalised maps and weights", shell), ("normalised core", core)] {
        for environment_mode in [false, true] {
            let c = compare(&gpu, m.clone(), unshadowed_params(environment_mode));
            check(&format!("{name}, environment {environment_mode}"), &c);
        }
    }
}

/// The shell SH in every format, at 3 bands: 27 scalars, so a texel's
/// record of codes is 7 words in unorm8 and 14 in the 16-bit formats, and
/// it starts anywhere within a texel of the codes texture (the shader picks
/// its words per pixel); 28 in f32, whole texels.
#[test]
fn environment_mode_matches_the_cpu_in_every_format() {
    let Some(gpu) = gpu() else { return };
    for format in Format::ALL {
        let opts = Options { bands: 3, quant: Quant::Fixed(format), ..Options::default() };
        let mut params = FrameParams::local(camera(), 160, 120, sun());
        params.mode = Mode::Environment;
        params.lights.clear();
        params.environment = Some(environment());
        let c = compare(&gpu, compress(tables(), None, &opts).unwrap(), params);
        check(&format!("environment {format:?}, 3 bands"), &c);
    }
}

/// The shading pipeline is specialised per material layout (its loops
/// unroll over the layout's counts, four terms at a time): every colour
/// layout, a term count that is not a multiple of four, shared view blocks
/// (one that does not divide the grid), fewer SH bands and parameters past
/// the uniform buffer's size must match too.
#[test]
fn every_material_layout_matches_the_cpu() {
    let Some(gpu) = gpu() else { return };
    for (channels, k, view_block, bands) in [
        (Channels::Joint, 4, 1, 4),
        (Channels::PerChannel, 5, 1, 3),
        (Channels::Stacked, 6, 2, 2),
        (Channels::Stacked, 8, 3, 4),
        // 7808 parameter layers: too many for the uniform buffer, so the
        // shader reads them from a storage buffer.
        (Channels::PerChannel, 32, 1, 4),
    ] {
        let opts = Options {
            rank: Rank::Fixed(k),
            channels,
            view_block,
            bands,
            quant: Quant::Auto { tolerance: 0.005 },
            ..Options::default()
        };
        let name = format!("{channels:?}, k {k}, view block {view_block}, {bands} bands");
        let mut params = FrameParams::local(camera(), 160, 120, sun());
        params.shadows = false;
        let c = compare(&gpu, compress(tables(), None, &opts).unwrap(), params.clone());
        check(&format!("local, {name}"), &c);
        params.mode = Mode::Environment;
        params.lights.clear();
        params.environment = Some(environment());
        let c = compare(&gpu, compress(tables(), None, &opts).unwrap(), params);
        check(&format!("environment, {name}"), &c);
    }
}

#[test]
fn environment_mode_matches_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let mut params = FrameParams::local(camera(), 160, 120, sun());
    params.mode = Mode::Environment;
    params.lights.clear();
    params.environment = Some(environment());
    let c = compare(&gpu, compressed(Quant::Auto { tolerance: 0.005 }), params);
    check("environment", &c);
}

/// Every kind of lookup on the GPU against the CPU twin of the same kind,
/// both modes; and the kinds really differ: the default (piecewise-linear)
/// frame against the bilinear twin is off by far more than the 1e-3 bound
/// (measured 1.3e-2 in both modes; so a GPU that ignored
/// the lookup kind, or split the cells along the other diagonal, fails).
#[test]
fn every_lookup_kind_matches_its_cpu_twin() {
    let Some(gpu) = gpu() else { return };
    let material = compressed(Quant::Auto { tolerance: 0.005 });
    let linear = Interpolation::default();
    assert_eq!((linear.views, linear.lights), (Taps::Linear, Taps::Linear));
    // The nearest lookup is discontinuous where two samples' weights tie:
    // a pixel there may pick another sample in f32 than in f64 and differ
    // by the jump, so those kinds get their own bound, 5e-3 (measured 4.4e-4
    // local and 3.9e-3 environment with nearest views, 2.7e-3 local with
    // nearest lights too).
    // (name, lookups, bound, whether the kind differs in environment mode
    // from those before it: that mode has no light lookups).
    let kinds = [
        ("bilinear", Interpolation::BILINEAR, 1e-3, true),
        ("linear", linear, 1e-3, true),
        ("linear views, bilinear lights", Interpolation { views: Taps::Linear, lights: Taps::Bilinear }, 1e-3, false),
        ("nearest views", Interpolation { views: Taps::Nearest, lights: Taps::Linear }, 5e-3, true),
        ("nearest views and lights", Interpolation { views: Taps::Nearest, lights: Taps::Nearest }, 5e-3, false),
    ];
    for env in [false, true] {
        let params = unshadowed_params(env);
        for (name, interp, bound, in_env) in kinds {
            if env && !in_env {
                continue;
            }
            let c = compare_lookups(&gpu, object(), material.clone(), params.clone(), interp, interp);
            let name = format!("{name}, environment {env}");
            check_within(&name, &c, bound);
        }
        let off = compare_lookups(&gpu, object(), material.clone(), params.clone(), linear, Interpolation::BILINEAR);
        eprintln!("linear GPU against the bilinear twin, environment {env}: {:.3e}", off.rel_rms);
        assert!(off.rel_rms > 3e-3, "environment {env}: {}", off.rel_rms);
    }
}

#[test]
fn perspective_camera_matches_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let camera = MeshCamera::Perspective {
        position: DVec3::new(4.0, 14.0, 18.0),
        look_at: DVec3::new(0.0, 0.0, 0.0),
        up: DVec3::Y,
        fov_y_deg: 40.0,
    };
    let mut params = FrameParams::local(camera, 128, 128, sun());
    params.shadows = false;
    let c = compare(&gpu, compressed(Quant::Fixed(Format::F16)), params);
    check("perspective", &c);
}

/// The shadow map against shadow rays: a low light makes the torus shadow
/// itself. Pixels whose visibility differs sit along the shadow's edge
/// (the map's texels, the offsets); they must be few.
#[test]
fn shadow_map_agrees_with_shadow_rays() {
    let Some(gpu) = gpu() else { return };
    let light = DirectionalLight { direction: DVec3::new(1.0, 0.2, 0.1), irradiance: [1.0; 3] };
    let mut params = FrameParams::local(camera(), 160, 120, light);
    params.shadows = true;
    params.shadow_map = 1024;
    let material = compressed(Quant::Fixed(Format::F32));
    let shadowed = compare(&gpu, material.clone(), params.clone());
    params.shadows = false;
    let unshadowed = compare(&gpu, material, params);
    // How much the shadows change the frame (CPU, shadow rays)...
    let (mut num, mut den) = (0.0, 0.0);
    for (a, b) in shadowed.cpu.data.iter().zip(&unshadowed.cpu.data) {
        for c in 0..3 {
            num += (a[c] as f64 - b[c] as f64).powi(2);
            den += (b[c] as f64).powi(2);
        }
    }
    let effect = (num / den).sqrt();
    eprintln!(
        "shadows: GPU shadow map vs CPU shadow rays rel RMS {:.3e}; the shadows themselves change the frame by {:.3e}",
        shadowed.rel_rms, effect
    );
    assert!(effect > 0.05, "the light casts too little shadow to test: {effect}");
    // ...and the shadow map must agree with the rays: disagreement only along
    // the shadow's edges, a small part of the shadows' own effect.
    assert!(
        shadowed.rel_rms < 0.25 * effect,
        "shadow map vs shadow rays: {} against an effect of {effect}",
        shadowed.rel_rms
    );
}

/// Any width and height: rows of an odd width are not multiples of the
/// 256-byte copy alignment, so the readback must drop each row's padding.
#[test]
fn odd_frame_sizes_read_back_right() {
    let Some(gpu) = gpu() else { return };
    for (w, h) in [(77, 31), (1, 1), (33, 130)] {
        let mut params = FrameParams::local(camera(), w, h, sun());
        params.shadows = false;
        let c = compare(&gpu, compressed(Quant::Fixed(Format::F16)), params);
        eprintln!("{w}x{h}: rel RMS {:.2e} over {} pixels", c.rel_rms, c.pixels);
        if w * h > 1 {
            assert!(c.pixels > 100, "{w}x{h}: too few pixels compared ({})", c.pixels);
            assert!(c.rel_rms <= 1e-3, "{w}x{h}: GPU vs CPU relative RMS {}", c.rel_rms);
        }
    }
}

/// The lighting cache: frames that reuse the previous frame's per-vertex
/// pass and shadow maps (same object and lighting, another camera, size or
/// exposure) are identical to frames from a renderer that recomputes
/// everything, and a change of light, environment or object is not missed.
/// The sequence alternates what changes; every frame is compared bit for
/// bit with a cache-off renderer's frame of the same parameters.
#[test]
fn the_lighting_cache_reuses_only_what_is_unchanged() {
    let Some(gpu) = gpu() else { return };
    let material = compressed(Quant::Auto { tolerance: 0.005 });
    // Another object with the same bounds (so the same light views): the
    // torus coarsely tessellated, whose shadow maps and shading differ.
    let other = {
        let (mesh, _) = srtf::mesh::builtin::torus(6.0, 2.5, 12, 8).unwrap();
        let core = srtf::scene::HomogeneousCore::measured("marble", 0.0).unwrap();
        ObjectAsset::precompute(
            mesh,
            tables(),
            "jade",
            &core,
            &srtf::object::ObjectSettings::default(),
            &|_| {},
            &std::sync::atomic::AtomicBool::new(false),
        )
        .unwrap()
    };
    let cam2 = framing_camera(&object().mesh, DVec3::new(-0.5, 0.8, 0.2), DVec3::Y);
    let sun2 = DirectionalLight { direction: DVec3::new(-0.6, 0.7, 0.3).normalize(), irradiance: [1.5, 1.2, 1.0] };
    let local = |camera: MeshCamera, light: DirectionalLight, shadows: bool| {
        let mut p = FrameParams::local(camera, 96, 80, light);
        p.shadows = shadows;
        p.shadow_map = 512;
        p
    };
    let env = |camera: MeshCamera| {
        let mut p = FrameParams::local(camera, 96, 80, sun());
        p.mode = Mode::Environment;
        p.lights.clear();
        p.environment = Some(environment());
        p
    };
    // (parameters, which object: 0 the shared torus, 1 another upload of it)
    let sequence = [
        (local(camera(), sun(), true), 0),
        (local(cam2.clone(), sun(), true), 0), // camera only: both passes reused
        (local(cam2.clone(), sun2, true), 0),  // light: both recomputed
        (local(camera(), sun2, true), 1),      // another object: recomputed
        (local(camera(), sun2, true), 0),      // back: the first object's shading is stale
        (env(camera()), 0),                    // environment
        (env(cam2.clone()), 0),                // camera only
        (local(cam2.clone(), sun2, false), 0), // shadows off
        (local(cam2, sun2, true), 0),          // shadows on again
    ];
    let rendered = gpu
        .run(move |ctx| {
            let cached = Renderer::new(&ctx.device).unwrap();
            let fresh = Renderer::new(&ctx.device).unwrap();
            fresh.set_lighting_cache(false);
            let (mc, mf) =
                (cached.upload_material(ctx, &material).unwrap(), fresh.upload_material(ctx, &material).unwrap());
            let objects_c = [cached.upload_object(ctx, object()).unwrap(), cached.upload_object(ctx, &other).unwrap()];
            let objects_f = [fresh.upload_object(ctx, object()).unwrap(), fresh.upload_object(ctx, &other).unwrap()];
            sequence
                .iter()
                .map(|(p, o)| {
                    let a = cached.render(ctx, &mc, &objects_c[*o], p, false).unwrap().image;
                    let b = fresh.render(ctx, &mf, &objects_f[*o], p, false).unwrap().image;
                    (a, b)
                })
                .collect::<Vec<_>>()
        })
        .unwrap();
    let mut sums = Vec::new();
    for (i, (a, b)) in rendered.iter().enumerate() {
        assert_eq!(a.data, b.data, "frame {i}: the cached frame differs from a recomputed one");
        let sum: f64 = a.data.iter().flatten().map(|&v| v as f64).sum();
        assert!(sum > 0.0, "frame {i} is black");
        sums.push(sum);
    }
    assert_ne!(sums[1], sums[2], "a new light changes the frame");
    assert_ne!(sums[4], sums[5], "the environment changes the frame");
    assert_ne!(sums[3], sums[4], "the other object is another frame");
}

/// The torus inside out (each triangle's winding reversed, normals and
/// bitangents flipped): the camera sees the tube's near walls from behind
/// (back faces) and, through them, the far walls' insides, which now face
/// it.
fn inside_out_torus() -> &'static ObjectAsset {
    static O: OnceLock<ObjectAsset> = OnceLock::new();
    O.get_or_init(|| {
        let mut mesh = render_common::torus_mesh();
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
        for n in &mut mesh.normals {
            *n = -*n;
        }
        for t in &mut mesh.tangents {
            t.w = -t.w;
        }
        render_common::jade_object(mesh, tables())
    })
}

fn camera_direction() -> DVec3 {
    DVec3::new(0.2, 1.0, 0.7)
}

#[test]
fn a_pixel_shows_the_first_front_face_behind_back_faces() {
    // The GPU culls back faces; the CPU twin's rays pass through them
    // (`Bvh::intersect_front`), as the reference's camera rays do. First,
    // that the scene exercises it: many rays along the view meet a back
    // face first and a front face behind it.
    let obj = inside_out_torus();
    let mesh = &obj.mesh;
    let bvh = srtf::geom::bvh::Bvh::new(&mesh.positions, &mesh.triangles);
    let d = -camera_direction().normalize().as_vec3();
    let (right, up) = d.any_orthonormal_pair();
    let (mut back_first, mut through) = (0, 0);
    for i in 0..80 {
        for j in 0..80 {
            let o = -20.0 * d + right * (i as f32 / 79.0 - 0.5) * 20.0 + up * (j as f32 / 79.0 - 0.5) * 20.0;
            if let Some(h) = bvh.intersect(o, d, 0.0, f32::INFINITY)
                && !h.front
            {
                back_first += 1;
                if bvh.intersect_front(o, d, 0.0, f32::INFINITY).is_some() {
                    through += 1;
                }
            }
        }
    }
    eprintln!("inside-out torus: {back_first} of 6400 rays meet a back face first, {through} a front face behind");
    assert!(
        back_first > 300 && through > 150,
        "{back_first} rays meet a back face first, {through} a front face behind"
    );
    // Then that the GPU and its twin see the same triangles and radiance:
    // a GPU that drew back faces (or a twin that stopped at them) would
    // disagree on every such pixel.
    let Some(gpu) = gpu() else { return };
    let mut params = FrameParams::local(framing_camera(mesh, camera_direction(), DVec3::Y), 160, 120, sun());
    params.shadows = false;
    let c = compare_object(&gpu, obj, compressed(Quant::Auto { tolerance: 0.005 }), params);
    check("inside-out torus, local", &c);
}
