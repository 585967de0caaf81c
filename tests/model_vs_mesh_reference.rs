//! The whole SRTF model on curved objects against the mesh reference path
//! tracer (exact for a homogeneous, index-matched object): a homogeneous
//! skin1 shell over a skin1 core, wrapped on a sphere, front-lit and
//! back-lit. What remains is the model's own error: bilinear interpolation
//! between the 8x8 sampled directions, the locally flat shell on a curved
//! surface, the dipole, and SH truncation of `L_c`.

use glam::DVec3;
use srtf::core::radiance::CoreSettings;
use srtf::mesh::builtin::{torus, uv_sphere};
use srtf::object::render::compare_with_reference;
use srtf::object::{ObjectAsset, ObjectSettings};
use srtf::reference::DirectionalLight;
use srtf::reference::mesh::MeshCamera;
use srtf::scene::{HomogeneousCore, RenderSpec};
use srtf::transport::material::Tables;
use srtf::transport::{Precompute, Settings};
use srtf::volume::presets::{PresetSpec, build};
use std::sync::atomic::AtomicBool;

fn skin1() -> HomogeneousCore {
    HomogeneousCore::measured("skin1", 0.0).unwrap()
}

/// A homogeneous skin1 shell, 0.8 mm thick, one texel, 8 x 8 directions.
fn skin1_shell() -> Tables {
    let vol = build(&PresetSpec::Homogeneous {
        material: "skin1".into(),
        g: 0.0,
        dims: Some([4, 4, 16]),
        voxel_size_mm: Some(0.05),
    })
    .unwrap();
    let s = Settings {
        texels: [1, 1],
        view_n: 8,
        light_n: 8,
        photons: 400,
        light_group: 64,
        batches: 8,
        // The unbiased estimator: the tolerances below are set by its reported errors.
        estimator: srtf::transport::Estimator::Photon,
        ..Settings::default()
    };
    Precompute::new(&vol, s).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap()
}

#[test]
fn sphere_front_and_back_lit() {
    let t0 = std::time::Instant::now();
    let tables = skin1_shell();
    eprintln!("material: {:.1} s", t0.elapsed().as_secs_f64());
    let (mesh, _) = uv_sphere(10.0, 48, 96).unwrap();
    let t1 = std::time::Instant::now();
    let obj = ObjectAsset::precompute(
        mesh,
        &tables,
        "skin1-homogeneous",
        &skin1(),
        &ObjectSettings { core: CoreSettings::default(), ..ObjectSettings::default() },
        &|_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    eprintln!("object: {:.1} s", t1.elapsed().as_secs_f64());
    let camera =
        MeshCamera::Orthographic { centre: DVec3::ZERO, towards_camera: DVec3::Z, up: DVec3::Y, view_height: 22.0 };
    // Measured (seeds fixed; reference noise 3.4-4.2 % RMS):
    // - front-lit: relative RMS 9.4 / 9.8 / 7.0 %, means 0.91 / 0.90 / 0.94 of
    //   the reference; the left limb (grazing light) is 0.3 of it;
    // - back-lit: relative RMS 44 / 35 / 24 %, means 0.48 / 0.59 / 0.71.
    // Neither 16x16 directions (42.8 % back-lit) nor 8 SH bands for L_c (45 %)
    // change the back-lit figure: it is the core model itself (the planar
    // dipole across a curved surface, light entering near the terminator),
    // not interpolation or SH truncation. The bounds leave room for noise.
    for (name, dir, bound, mean) in [
        ("front-lit (30 deg)", DVec3::new(0.5, 0.0, 0.866), 0.13, 0.85),
        ("back-lit (120 deg)", DVec3::new(0.866, 0.0, -0.5), 0.55, 0.4),
    ] {
        let lights = [DirectionalLight { direction: dir, irradiance: [1.0; 3] }];
        let t2 = std::time::Instant::now();
        let (c, _, _) = compare_with_reference(
            &obj,
            &tables,
            &skin1(),
            &lights,
            &camera,
            16,
            16,
            &RenderSpec { spp: 512, seed: 3, max_depth: None },
        )
        .unwrap();
        eprintln!("{name}: {c:?} ({:.1} s)", t2.elapsed().as_secs_f64());
        for ch in 0..3 {
            assert!(c.relative_rms[ch] < bound, "{name} c{ch}: {c:?}");
            assert!(c.mean_ratio[ch] > mean && c.mean_ratio[ch] < 1.1, "{name} c{ch}: {c:?}");
        }
    }
}

#[test]
fn torus_front_and_back_lit() {
    let tables = skin1_shell();
    let (mesh, _) = torus(10.0, 4.0, 96, 48).unwrap();
    let obj = ObjectAsset::precompute(
        mesh,
        &tables,
        "skin1",
        &skin1(),
        &ObjectSettings::default(),
        &|_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    // Seen from above at 45 degrees, so the inner ring is visible.
    let camera = MeshCamera::Orthographic {
        centre: DVec3::ZERO,
        towards_camera: DVec3::new(0.0, 1.0, 1.0),
        up: DVec3::Y,
        view_height: 30.0,
    };
    // Measured (reference noise 5-7 % RMS): front-lit 8.3 / 9.6 / 8.0 % RMS,
    // means 0.95 / 0.92 / 0.94; back-lit 50 / 43 / 32 %, means 0.53 / 0.59 / 0.72.
    for (name, dir, bound, mean) in [
        ("torus front-lit", DVec3::new(0.3, 0.8, 0.5), 0.2, 0.8),
        ("torus back-lit", DVec3::new(0.0, 0.3, -1.0), 0.6, 0.3),
    ] {
        let lights = [DirectionalLight { direction: dir, irradiance: [1.0; 3] }];
        let (c, _, _) = compare_with_reference(
            &obj,
            &tables,
            &skin1(),
            &lights,
            &camera,
            20,
            20,
            &RenderSpec { spp: 256, seed: 4, max_depth: None },
        )
        .unwrap();
        eprintln!("{name}: {c:?}");
        for ch in 0..3 {
            assert!(c.relative_rms[ch] < bound, "{name} c{ch}: {c:?}");
            assert!(c.mean_ratio[ch] > mean && c.mean_ratio[ch] < 1.1, "{name} c{ch}: {c:?}");
        }
    }
}
