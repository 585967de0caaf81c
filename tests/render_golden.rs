//! Golden images of the built-in torus in both lighting modes, through the
//! whole pipeline (shell transport of a small jade preset, object
//! precompute over marble, compression, the GPU renderer), against linear
//! EXRs committed under `tests/golden/`. Regenerate them, after a change
//! that is meant to alter the images, with `SRTF_UPDATE_GOLDEN=1 cargo test
//! --release --test render_golden`, and say why in the commit.
//!
//! Thresholds, with reasons:
//! - relative RMS <= 2e-3 over the pixels both images cover: every stage is
//!   deterministic for fixed seeds (counter-based random streams, results
//!   independent of the thread count), so what may differ between machines
//!   is floating-point rounding (FMA contraction, the driver's shader
//!   compiler, transcendental functions in f32), measured here at ~1e-6 per
//!   stage; a real change to any stage moves the frame by far more (a
//!   change of one photon count, one SH band or one map format changes it
//!   by 1e-2 or more).
//! - at most 0.5 % of the covered pixels may be covered in one image only:
//!   rasterisation of pixels whose centre sits on a silhouette edge.

use std::path::PathBuf;

use glam::DVec3;
use srtf::compress::{Options, compress};
use srtf::envmap::{EnvSettings, SkyPatch, project, synthetic_sky};
use srtf::gpu::{Gpu, GpuOptions};
use srtf::image_io::{Image, read_exr, write_exr};
use srtf::reference::DirectionalLight;
use srtf::reference::mesh::MeshCamera;
use srtf::render::gpu::Renderer;
use srtf::render::{FrameParams, Mode};

mod render_common;

fn golden(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(name)
}

fn sky() -> Image {
    synthetic_sky(64, 32, SkyPatch { theta: 0.6, phi: 1.0, half_theta: 0.3, half_phi: 0.4, radiance: 6.0 })
}

#[test]
fn torus_in_both_modes_matches_the_golden_images() {
    let Some(gpu) = Gpu::start_for_test("render_golden", &GpuOptions::default()) else { return };
    let tables = render_common::jade_tables();
    let object = render_common::jade_torus(&tables);
    let material = compress(&tables, None, &Options::default()).unwrap();
    let camera = MeshCamera::Perspective {
        position: DVec3::new(3.0, 13.0, 19.0),
        look_at: DVec3::ZERO,
        up: DVec3::Y,
        fov_y_deg: 40.0,
    };
    let sun = DirectionalLight { direction: DVec3::new(0.6, 0.7, 0.3), irradiance: [1.0, 0.95, 0.9] };
    let local = FrameParams::local(camera.clone(), 96, 64, sun);
    let mut env = local.clone();
    env.mode = Mode::Environment;
    env.lights.clear();
    env.environment = Some(project(&sky(), &EnvSettings::default()).unwrap());
    let frames = gpu
        .run(move |ctx| {
            let r = Renderer::new(&ctx.device).unwrap();
            let m = r.upload_material(ctx, &material).unwrap();
            let o = r.upload_object(ctx, &object).unwrap();
            [&local, &env].map(|p| r.render(ctx, &m, &o, p, false).unwrap().image)
        })
        .unwrap();
    let update = std::env::var("SRTF_UPDATE_GOLDEN").is_ok_and(|v| v == "1");
    for (name, img) in ["torus_local.exr", "torus_environment.exr"].iter().zip(&frames) {
        let path = golden(name);
        if update {
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            write_exr(&path, img).unwrap();
            eprintln!("updated {}", path.display());
            continue;
        }
        let want =
            read_exr(&path).unwrap_or_else(|e| panic!("{}: {e} (SRTF_UPDATE_GOLDEN=1 writes it)", path.display()));
        assert_eq!((want.width, want.height), (img.width, img.height), "{name}: size");
        let (mut num, mut den, mut both, mut one) = (0.0f64, 0.0f64, 0usize, 0usize);
        for (a, b) in img.data.iter().zip(&want.data) {
            let (ca, cb) = (a.iter().any(|&v| v != 0.0), b.iter().any(|&v| v != 0.0));
            match (ca, cb) {
                (true, true) => {
                    both += 1;
                    for c in 0..3 {
                        num += (a[c] as f64 - b[c] as f64).powi(2);
                        den += (b[c] as f64).powi(2);
                    }
                }
                (false, false) => {}
                _ => one += 1,
            }
        }
        let rel = (num / den).sqrt();
        eprintln!("{name}: relative RMS {rel:.2e} over {both} pixels; {one} covered in one image only");
        assert!(both > 1500, "{name}: only {both} covered pixels");
        assert!(rel <= 2e-3, "{name}: relative RMS {rel} against the golden image");
        assert!(one as f64 <= 0.005 * both as f64, "{name}: {one} pixels covered in one image only");
    }
}
