//! The whole SRTF model on curved objects against the mesh reference path
//! tracer (exact for a homogeneous, index-matched object): a homogeneous
//! skin1 shell over a skin1 core, wrapped on a sphere, front-lit and
//! back-lit. What remains is the model's own error: bilinear interpolation
//! between the 8x8 sampled directions, the locally flat shell on a curved
//! surface, the core kernel (the near-field dipole and the walks' noise),
//! and SH truncation of `L_c`.

use glam::DVec3;
use srtf::core::radiance::CoreSettings;
use srtf::core::slab::CoreKernel;
use srtf::mesh::builtin::{torus, uv_sphere};
use srtf::object::render::{Comparison, compare_with_reference};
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
    shell("skin1")
}

/// A homogeneous shell of a measured material, 0.8 mm thick, one texel, 8 x 8 directions.
fn shell(material: &str) -> Tables {
    let vol = build(&PresetSpec::Homogeneous {
        material: material.into(),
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

/// The sphere of radius 10 mm (48 x 96 vertices) under `tables` over `core`,
/// with the walk kernel and with the split kernel.
fn sphere_objects(tables: &Tables, core: &HomogeneousCore) -> (ObjectAsset, ObjectAsset) {
    let (mesh, _) = uv_sphere(10.0, 48, 96).unwrap();
    let object = |kernel: CoreKernel| {
        let t = std::time::Instant::now();
        let settings =
            ObjectSettings { core: CoreSettings { kernel, ..CoreSettings::default() }, ..ObjectSettings::default() };
        let obj =
            ObjectAsset::precompute(mesh.clone(), tables, "shell", core, &settings, &|_| {}, &AtomicBool::new(false))
                .unwrap();
        eprintln!("object ({kernel:?}): {:.1} s, {:?}", t.elapsed().as_secs_f64(), obj.header.stats.walk);
        obj
    };
    (object(CoreKernel::Walk), object(CoreKernel::Split))
}

/// The sphere seen along +z (orthographic, 16 x 16 pixels), lit `deg`
/// degrees from the camera in the xz plane, against the mesh reference at
/// 512 spp with `seed`.
fn lit_from(obj: &ObjectAsset, tables: &Tables, core: &HomogeneousCore, deg: f64, seed: u64) -> Comparison {
    let camera =
        MeshCamera::Orthographic { centre: DVec3::ZERO, towards_camera: DVec3::Z, up: DVec3::Y, view_height: 22.0 };
    let a = deg.to_radians();
    let lights = [DirectionalLight { direction: DVec3::new(a.sin(), 0.0, a.cos()), irradiance: [1.0; 3] }];
    let spec = RenderSpec { spp: 512, seed, max_depth: None };
    compare_with_reference(obj, tables, core, &lights, &camera, 16, 16, &spec).unwrap().0
}

#[test]
fn sphere_front_and_back_lit() {
    let t0 = std::time::Instant::now();
    let tables = skin1_shell();
    eprintln!("material: {:.1} s", t0.elapsed().as_secs_f64());
    let (walk, split) = sphere_objects(&tables, &skin1());
    assert_eq!(walk.header.settings.core.kernel, CoreKernel::Walk, "the walk kernel is the default");
    let compare = |obj: &ObjectAsset, deg: f64| lit_from(obj, &tables, &skin1(), deg, 3);
    // Measured with the walk kernel (seeds fixed; reference noise 3.4-5.8 %
    // RMS), L_c read from its direction table past the terminator:
    // - 30 deg: relative RMS 5.8 / 4.9 / 4.7 %, means 1.03 / 0.99 / 0.97;
    // - 120 deg: RMS 30 / 29 / 22 %, means 0.70 / 0.68 / 0.74;
    // - 150 deg: RMS 58 / 62 / 52 %, means 0.49 / 0.30 / 0.38.
    // The reference's green at 150 deg comes largely from the thin limb,
    // which neither the flat shell nor the diffusing core reaches.
    // The walks' own noise is about 2 % per vertex (median), far below these.
    // Part of what remains behind is the flat shell: under a 0.8 mm shell of
    // 0.6 optical depths, light entering behind the limb crosses the
    // curved shell to the front, which a planar table cannot do (with a
    // 0.1 mm shell the 150 degree red mean is 0.63; the rest of that
    // deficit is not yet traced). The bounds leave room for the reference's
    // noise.
    for (name, deg, bound, lo) in [
        ("front-lit", 30.0, [0.1; 3], 0.93),
        ("back-lit", 120.0, [0.4, 0.4, 0.32], 0.58),
        ("back-lit", 150.0, [0.7, 0.7, 0.6], 0.27),
    ] {
        let t2 = std::time::Instant::now();
        let c = compare(&walk, deg);
        eprintln!("{name} ({deg} deg): {c:?} ({:.1} s)", t2.elapsed().as_secs_f64());
        for ch in 0..3 {
            assert!(c.relative_rms[ch] < bound[ch], "{name} {deg} c{ch}: {c:?}");
            assert!(c.mean_ratio[ch] > lo && c.mean_ratio[ch] < 1.08, "{name} {deg} c{ch}: {c:?}");
        }
    }
    // The walks carry light through the body, which the planar dipole of the
    // split kernel misses: the red back-lit mean, 0.21 of the reference with
    // the split kernel, more than doubles.
    let (w, s) = (compare(&walk, 150.0), compare(&split, 150.0));
    eprintln!("150 deg, split kernel: {s:?}");
    assert!(w.mean_ratio[0] > 1.6 * s.mean_ratio[0], "walk {:?} vs split {:?}", w.mean_ratio, s.mean_ratio);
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

#[test]
fn marble_sphere_side_and_back_lit() {
    // Marble's diffusion lengths (8.5 / 5.6 / 3.9 mm) are comparable with the
    // sphere (r = 10 mm), so light through the body matters at every angle
    // past the side. Measured (seed 5; reference noise 4.0-4.3 % RMS at 90
    // deg, 7.4-10 % at 150), split kernel in brackets: 90 deg means 0.93 /
    // 0.95 / 0.95 (0.88 / 0.90 / 0.91), RMS 7.6 / 6.5 / 6.5 % (10 / 9.2 /
    // 9.0); 150 deg means 0.72 / 0.68 / 0.70 (0.41 / 0.45 / 0.54).
    let tables = shell("marble");
    let marble = HomogeneousCore::measured("marble", 0.0).unwrap();
    let (walk, split) = sphere_objects(&tables, &marble);
    let compare = |obj: &ObjectAsset, deg: f64| lit_from(obj, &tables, &marble, deg, 5);
    let (w90, s90) = (compare(&walk, 90.0), compare(&split, 90.0));
    let (w150, s150) = (compare(&walk, 150.0), compare(&split, 150.0));
    eprintln!("90 deg: walk {w90:?}\n        split {s90:?}\n150 deg: walk {w150:?}\n        split {s150:?}");
    for c in 0..3 {
        // Side light: within 12 % (the flat shell's grazing-light error stays),
        // and closer than the split kernel.
        assert!((w90.mean_ratio[c] - 1.0).abs() < 0.12, "90 deg c{c}: {w90:?}");
        assert!(w90.mean_ratio[c] > s90.mean_ratio[c], "90 deg c{c}: walk {w90:?} split {s90:?}");
        assert!(w90.relative_rms[c] < 0.12, "90 deg c{c}: {w90:?}");
        // Back light: the walks carry what the dipole loses (1.2x at least;
        // measured 1.3-1.9x).
        assert!(w150.mean_ratio[c] > 1.2 * s150.mean_ratio[c] && w150.mean_ratio[c] < 1.1, "150 deg c{c}: {w150:?}");
    }
}
