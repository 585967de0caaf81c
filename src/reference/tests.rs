//! Unit tests of the renderer's plumbing (the physics oracles are in
//! `tests/reference_oracles.rs`).

use super::*;
use crate::volume::Voxel;

fn small() -> BaseVolume {
    let mut v = BaseVolume::filled([4, 2, 3], 0.2, Voxel { sigma_t: [2.0, 1.0, 3.0], albedo: [0.8, 0.6, 0.9], g: 0.3 });
    v.set(0, 0, 2, Voxel::EMPTY);
    v.set(1, 1, 2, Voxel::EMPTY);
    v
}

fn go(threads: usize, settings: &RenderSpec) -> RenderOutput {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let core = HomogeneousCore { sigma_s: [1.0, 2.0, 0.5], sigma_a: [0.1; 3], g: -0.2 };
    let lights = [DirectionalLight { direction: DVec3::new(0.3, -0.2, 0.9), irradiance: [1.0, 0.5, 2.0] }];
    pool.install(|| {
        render_slab(
            &small(),
            &Below::Core(core),
            &lights,
            DVec3::new(-0.4, 0.1, 0.8),
            4,
            2,
            settings,
            &|_| {},
            &AtomicBool::new(false),
        )
    })
    .unwrap()
}

#[test]
fn deterministic_whatever_the_thread_count() {
    let s = RenderSpec { spp: 16, seed: 5, max_depth: None };
    let a = go(1, &s);
    let b = go(2, &s);
    assert_eq!(a.mean, b.mean);
    assert_eq!(a.stderr, b.stderr);
    assert_eq!(a.stats.collisions, b.stats.collisions);
    assert_eq!(a.stats.truncated_paths, 0);
    assert_eq!(a.stats.paths, 4 * 2 * 16 * 3);
    assert!(a.mean.data.iter().flatten().all(|v| v.is_finite() && *v > 0.0));
    let c = go(2, &RenderSpec { seed: 6, ..s });
    assert_ne!(a.mean, c.mean);
}

#[test]
fn rejects_bad_arguments_and_honours_cancel() {
    let v = small();
    let s = RenderSpec { spp: 4, seed: 1, max_depth: None };
    let no = AtomicBool::new(false);
    let l = [DirectionalLight { direction: DVec3::Z, irradiance: [1.0; 3] }];
    let run = |w_v: DVec3, lights: &[DirectionalLight], w: usize, s: &RenderSpec, cancel: &AtomicBool| {
        render_slab(&v, &Below::Absorber, lights, w_v, w, 2, s, &|_| {}, cancel)
    };
    assert!(run(DVec3::new(0.0, 1.0, -0.1), &l, 2, &s, &no).unwrap_err().to_string().contains("above the plane"));
    assert!(run(DVec3::new(f64::NAN, 0.0, 1.0), &l, 2, &s, &no).is_err());
    let bad = [DirectionalLight { direction: DVec3::ZERO, irradiance: [1.0; 3] }];
    assert!(run(DVec3::Z, &bad, 2, &s, &no).unwrap_err().to_string().contains("lights[0].direction"));
    assert!(run(DVec3::Z, &l, 0, &s, &no).is_err());
    assert!(run(DVec3::Z, &l, 2, &RenderSpec { spp: 1, ..s }, &no).is_err());
    assert!(matches!(run(DVec3::Z, &l, 2, &s, &AtomicBool::new(true)), Err(ReferenceError::Cancelled)));
    let mut broken = small();
    broken.albedo[3][1] = 2.0;
    let e = render_slab(&broken, &Below::Absorber, &l, DVec3::Z, 2, 2, &s, &|_| {}, &no).unwrap_err();
    assert!(matches!(e, ReferenceError::Volume(_)), "{e}");
    let core = HomogeneousCore { sigma_s: [1.0, f32::NAN, 0.5], sigma_a: [0.1; 3], g: 0.0 };
    assert!(render_slab(&v, &Below::Core(core), &l, DVec3::Z, 2, 2, &s, &|_| {}, &no).is_err());
}

#[test]
fn progress_reaches_one_and_light_below_horizon_is_dark() {
    let v = small();
    let last = std::sync::Mutex::new(0.0);
    let l = [DirectionalLight { direction: DVec3::new(0.0, 0.3, -1.0), irradiance: [1.0; 3] }];
    let s = RenderSpec { spp: 8, seed: 1, max_depth: None };
    let core = HomogeneousCore { sigma_s: [1.0; 3], sigma_a: [0.1; 3], g: 0.0 };
    let out = render_slab(
        &v,
        &Below::Core(core),
        &l,
        DVec3::Z,
        3,
        5,
        &s,
        &|f| *last.lock().unwrap() = f,
        &AtomicBool::new(false),
    )
    .unwrap();
    assert_eq!(*last.lock().unwrap(), 1.0);
    assert!(out.mean.data.iter().flatten().all(|v| *v == 0.0));
    // Through a core of zero extinction, a light below the horizon shines up.
    let clear = HomogeneousCore { sigma_s: [0.0; 3], sigma_a: [0.0; 3], g: 0.0 };
    let out = render_slab(&v, &Below::Core(clear), &l, DVec3::Z, 3, 5, &s, &|_| {}, &AtomicBool::new(false)).unwrap();
    assert!(out.mean.data.iter().flatten().any(|v| *v > 0.0));
}
