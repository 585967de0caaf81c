//! End to end: a heterogeneous shell over a homogeneous core, through every
//! stage (shell transport, object precompute on the built-in slab mesh,
//! compression, the GPU renderer), against the layered-slab reference path
//! tracer of the same scene.
//!
//! The skin preset (0.8 mm tile, 0.8 mm thick) over a skin1 core, seen from
//! straight above, lit from 40 degrees off the normal. The grids are 5 x 5
//! so that the pole is a view sample and the light is a light sample: this
//! test measures the model, compression and GPU, not direction
//! interpolation (measured on its own in `hemisphere.rs`). One tile fills
//! the frame at one pixel per texel, so the frame and the reference image
//! are the same texels.
//!
//! What remains, measured with the default split core kernel: tile means
//! -2.6 / +2.9 / +1.6 % from the reference (the goal of 3 % is met),
//! made of the slab model's own error (+1.7 / +5.0 / +2.1 % in
//! `core_slab_vs_reference` terms, the diffuse kernel's excess at low
//! albedo) and the mesh pipeline's (-4.1 / -2.0 / -0.5 %: core radiance on
//! the mesh, compression, the finite plate), which partly cancel. With the
//! paper's classical kernel the tile means were -13.1 / -10.5 / -6.3 %. The
//! bound below, 8 %, is the larger of the two parts plus the noise, so that
//! a cancellation that stops cancelling still passes while a lost factor
//! (a texel layout, a unit, a missing term) fails; the GPU must add little
//! to the model on the CPU.

use std::sync::atomic::AtomicBool;

use glam::DVec3;
use srtf::compress::{Options, compress};
use srtf::core::slab::{CoreKernel, Series, SlabCore, predict};
use srtf::gpu::{Gpu, GpuOptions};
use srtf::hemisphere::Hemisphere;
use srtf::mesh::builtin::slab;
use srtf::object::{ObjectAsset, ObjectSettings};
use srtf::reference::mesh::MeshCamera;
use srtf::reference::{Below, DirectionalLight, render_slab};
use srtf::render::gpu::Renderer;
use srtf::render::{FrameParams, cpu};
use srtf::scene::{HomogeneousCore, RenderSpec, slab_to_world};
use srtf::transport::{Precompute, Settings};
use srtf::volume::presets::{PresetSpec, build};

#[test]
fn skin_slab_over_a_core_against_the_reference() {
    let Some(gpu) = Gpu::start_for_test("render_end_to_end", &GpuOptions::default()) else { return };
    let t0 = std::time::Instant::now();
    let vol = build(&PresetSpec::Skin { seed: 3, dims: Some([16, 16, 16]), voxel_size_mm: Some(0.05) }).unwrap();
    let core = HomogeneousCore::measured("skin1", 0.0).unwrap();
    let n = 5;
    let settings = Settings {
        texels: [16, 16],
        view_n: n,
        light_n: n,
        photons: 3000,
        light_group: n * n,
        batches: 8,
        direct_samples: 2,
        seed: 11,
        max_order: 0,
        // The unbiased estimator: these tolerances are set by its reported errors.
        estimator: srtf::transport::Estimator::Photon,
        gather: Default::default(),
    };
    let tables = Precompute::new(&vol, settings).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap();
    eprintln!("material: {:.1} s", t0.elapsed().as_secs_f64());
    let h = Hemisphere::new(n);
    let view = h.direction(12);
    assert!(view.z > 0.9999, "sample 12 of the 5x5 grid is the pole");
    let light_slab = h.direction(13); // one column over from the pole.
    let light = slab_to_world(light_slab);
    eprintln!("light: {:.1} degrees off the normal", light_slab.z.acos().to_degrees());

    let t1 = std::time::Instant::now();
    let (mesh, _) = slab(40.0, 40).unwrap();
    let object = ObjectAsset::precompute(
        mesh,
        &tables,
        "skin",
        &core,
        &ObjectSettings::default(),
        &|_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    eprintln!("object: {:.1} s", t1.elapsed().as_secs_f64());
    let material = compress(&tables, None, &Options::default()).unwrap();

    // One tile, seen from above: uv [0, 0.8]^2 is world x in [0, 0.8], z in [-0.8, 0].
    let camera = MeshCamera::Orthographic {
        centre: DVec3::new(0.4, 0.0, -0.4),
        towards_camera: DVec3::Y,
        up: DVec3::new(0.0, 0.0, -1.0),
        view_height: 0.8,
    };
    let sun = DirectionalLight { direction: light, irradiance: [1.0; 3] };
    let params = FrameParams::local(camera, 16, 16, sun);
    let frame = {
        let (m, o, p) = (material.clone(), object.clone(), params.clone());
        gpu.run(move |ctx| {
            let r = Renderer::new(&ctx.device).unwrap();
            let gm = r.upload_material(ctx, &m).unwrap();
            let go = r.upload_object(ctx, &o).unwrap();
            r.render(ctx, &gm, &go, &p, false).unwrap()
        })
        .unwrap()
    };
    let twin = cpu::render(&object, &material, &params).unwrap();

    let t2 = std::time::Instant::now();
    let lights = [DirectionalLight { direction: light_slab, irradiance: [1.0; 3] }];
    let spec = RenderSpec { spp: 600, seed: 5, max_depth: None };
    let reference =
        render_slab(&vol, &Below::Core(core), &lights, view, 16, 16, &spec, &|_| {}, &AtomicBool::new(false)).unwrap();
    eprintln!("reference: {:.1} s", t2.elapsed().as_secs_f64());

    let stats = |img: &srtf::image_io::Image| -> ([f64; 3], [f64; 3], [f64; 3]) {
        let (mut num, mut den, mut mean, mut noise) = ([0.0f64; 3], [0.0f64; 3], [0.0f64; 3], [0.0f64; 3]);
        for p in 0..256 {
            for c in 0..3 {
                let (a, b) = (img.data[p][c] as f64, reference.mean.data[p][c] as f64);
                num[c] += (a - b).powi(2);
                den[c] += b * b;
                mean[c] += (a / b) / 256.0;
                noise[c] += (reference.stderr.data[p][c] as f64).powi(2);
            }
        }
        (
            std::array::from_fn(|c| (num[c] / den[c]).sqrt()),
            std::array::from_fn(|c| mean[c] - 1.0),
            std::array::from_fn(|c| (noise[c] / den[c]).sqrt()),
        )
    };
    // The slab model on the CPU, from the uncompressed tables over the
    // infinite plane: what the mesh pipeline approximates.
    let tile_mm = [0.8, 0.8];
    let slab_core = SlabCore::new(&core, [16, 16], tile_mm, 1e-5, 1e4).unwrap();
    let model = predict(&tables, &slab_core, 13, 12, Series::Footprint, CoreKernel::default()).unwrap();
    let classical = predict(&tables, &slab_core, 13, 12, Series::Footprint, CoreKernel::Classical).unwrap();
    for c in 0..3 {
        let (m, k) = (classical.iter().map(|p| p[c]).sum::<f64>(), model.iter().map(|p| p[c]).sum::<f64>());
        eprintln!("c{c}: slab model, default kernel / classical kernel = {:.4}", k / m);
    }
    let model_tile = |c: usize| model.iter().map(|p| p[c]).sum::<f64>() / model.len() as f64;
    let tile = |img: &srtf::image_io::Image, c: usize| img.data.iter().map(|p| p[c] as f64).sum::<f64>() / 256.0;
    let (gpu_rms, gpu_bias, ref_noise) = stats(&frame.image);
    let (twin_rms, _, _) = stats(&twin.image);
    for c in 0..3 {
        let (g, r, m) = (tile(&frame.image, c), tile(&reference.mean, c), model_tile(c));
        eprintln!(
            "c{c}: tile mean GPU {g:.5} vs reference {r:.5} ({:+.1} %), slab model {m:.5} ({:+.1} % vs reference, GPU {:+.1} % vs it); per-pixel rel RMS GPU {:.3} (CPU twin {:.3}), \
             mean ratio - 1 {:+.3}; reference noise {:.3}",
            100.0 * (g / r - 1.0),
            100.0 * (m / r - 1.0),
            100.0 * (g / m - 1.0),
            gpu_rms[c],
            twin_rms[c],
            gpu_bias[c],
            ref_noise[c]
        );
        // The tile mean against the reference: the slab model's own error
        // (measured +1.7 / +5.0 / +2.1 % here with the split core kernel, -9.8 /
        // -9.1 / -6.2 % with the classical one; +4.8 / +8.8 / +6.7 % at normal
        // incidence in `core_slab_vs_reference`) plus the mesh pipeline's
        // (below) and the reference's noise on the tile mean (~0.5 %).
        // Measured GPU vs reference -2.6 / +2.9 / +1.6 % (bilinear lookups,
        // before session 14: -2.5 / +2.9 / +1.7 %; classical kernel: -13.1 /
        // -10.5 / -6.3 %).
        assert!((g / r - 1.0).abs() < 0.08, "c{c}: tile mean off by {:.1} % from the reference", 100.0 * (g / r - 1.0));
        // Against the slab model of the same tables: what the mesh pipeline
        // (core radiance sampled on the mesh, compression at k = 8, the
        // finite plate) adds. Measured -4.1 / -2.0 / -0.5 % (classical kernel:
        // -3.7 / -1.4 / -0.1 %).
        assert!((g / m - 1.0).abs() < 0.06, "c{c}: GPU off by {:.1} % from the slab model", 100.0 * (g / m - 1.0));
        // Per pixel the comparison is noise-bound: the reference's own noise
        // is 10-11 % per pixel at 600 spp and the material's (3000 photons per
        // light over 256 texels) larger; measured 0.20 / 0.31 / 0.38. The
        // bound catches a misplaced texel layout (an offset tile, a flip),
        // which gives the texture's own contrast on top.
        assert!(gpu_rms[c] < 0.45, "c{c}: per-pixel relative RMS {}", gpu_rms[c]);
        // The GPU adds nothing to the CPU evaluation of the same compressed model.
        let d = (gpu_rms[c] - twin_rms[c]).abs();
        assert!(d < 1e-3, "c{c}: GPU and CPU twin differ from the reference by {} and {}", gpu_rms[c], twin_rms[c]);
    }
}
