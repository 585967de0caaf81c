//! The whole SRTF model of a layered slab (shell transport + dipole core +
//! shell-core interreflection) against `srtf reference`, which traces the
//! shell over a homogeneous core exactly.
//!
//! Prediction per texel: `f_shell + f_core U / pi` with `U` the core's upward
//! flux ([`srtf::core::slab`]), for the paper's model (light leaves the core
//! once), the footprint series a mesh uses, and the exact operator series,
//! each with the paper's classical dipole for all light reaching the core and
//! with the split kernel (the dipole for the unscattered part of `f_irra`, the
//! diffuse-incidence dipole for the scattered part and the bounces).
//! The remaining difference is the model's own error plus Monte Carlo noise.

use glam::DVec3;
use srtf::core::slab::{CoreKernel, Series, SlabCore, predict};
use srtf::hemisphere::Hemisphere;
use srtf::reference::{Below, DirectionalLight, render_slab};
use srtf::scene::{HomogeneousCore, RenderSpec};
use srtf::transport::material::Tables;
use srtf::transport::{Precompute, Settings};
use srtf::volume::BaseVolume;
use srtf::volume::presets::{PresetSpec, build};
use std::sync::atomic::AtomicBool;

fn skin1() -> HomogeneousCore {
    HomogeneousCore::measured("skin1", 0.0).unwrap()
}

/// One direction at the pole for views and lights (the 1x1 grid's sample).
fn precompute(vol: &BaseVolume, texels: usize, photons: u64, seed: u64) -> Tables {
    let s = Settings {
        texels: [texels, texels],
        view_n: 1,
        light_n: 1,
        photons,
        light_group: 1,
        batches: 16,
        direct_samples: 2,
        seed,
        max_order: 0,
        // The unbiased estimator: these tolerances are set by its reported errors.
        estimator: srtf::transport::Estimator::Photon,
        gather: Default::default(),
    };
    Precompute::new(vol, s).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap()
}

/// Tile means of the reference render (mean, standard error) per channel.
fn reference(vol: &BaseVolume, core: HomogeneousCore, dir: DVec3, px: usize, spp: u32) -> ([f64; 3], [f64; 3]) {
    let lights = [DirectionalLight { direction: dir, irradiance: [1.0; 3] }];
    let spec = RenderSpec { spp, seed: 7, max_depth: None };
    let out =
        render_slab(vol, &Below::Core(core), &lights, dir, px, px, &spec, &|_| {}, &AtomicBool::new(false)).unwrap();
    let (m, s) = (out.mean.to_texels(), out.stderr.to_texels());
    let n = m.len() as f64;
    (
        std::array::from_fn(|c| m.iter().map(|p| p[c] as f64).sum::<f64>() / n),
        std::array::from_fn(|c| s.iter().map(|p| (p[c] as f64).powi(2)).sum::<f64>().sqrt() / n),
    )
}

fn tile_mean(v: &[[f64; 3]]) -> [f64; 3] {
    std::array::from_fn(|c| v.iter().map(|p| p[c]).sum::<f64>() / v.len() as f64)
}

struct Comparison {
    reference: [f64; 3],
    reference_se: [f64; 3],
    /// Classical kernel: the paper, the footprint series, the exact series.
    paper: [f64; 3],
    footprint: [f64; 3],
    exact: [f64; 3],
    /// Split kernel: no series, the footprint series, the exact series.
    split_none: [f64; 3],
    split_footprint: [f64; 3],
    split_exact: [f64; 3],
}

fn compare(name: &str, vol: &BaseVolume, texels: usize, photons: u64, spp: u32) -> Comparison {
    let t = precompute(vol, texels, photons, 3);
    let dir = Hemisphere::new(1).direction(0);
    assert!(dir.z > 0.999, "the 1x1 grid's sample is the pole");
    let tile = [vol.dims[0] as f64 * vol.voxel_size, vol.dims[1] as f64 * vol.voxel_size];
    let core = SlabCore::new(&skin1(), [texels, texels], tile, 1e-5, 1e4).unwrap();
    let (reference, reference_se) = reference(vol, skin1(), dir, texels, spp);
    let m = |series, kernel| tile_mean(&predict(&t, &core, 0, 0, series, kernel).unwrap());
    let c = Comparison {
        reference,
        reference_se,
        paper: m(Series::None, CoreKernel::Classical),
        footprint: m(Series::Footprint, CoreKernel::Classical),
        exact: m(Series::Exact, CoreKernel::Classical),
        split_none: m(Series::None, CoreKernel::Split),
        split_footprint: m(Series::Footprint, CoreKernel::Split),
        split_exact: m(Series::Exact, CoreKernel::Split),
    };
    let mean = |a: &[f32]| -> [f64; 3] {
        let n = (a.len() / 3) as f64;
        std::array::from_fn(|c| a.iter().skip(c).step_by(3).map(|&x| x as f64).sum::<f64>() / n)
    };
    let (irra, direct) = (mean(&t.f_irra), mean(t.f_irra_direct.as_ref().unwrap()));
    let back =
        tile_mean(&(0..t.texels()).map(|i| std::array::from_fn(|c| t.f_back[i * 3 + c] as f64)).collect::<Vec<_>>());
    eprintln!(
        "{name}: f_irra {irra:.4?}, unscattered {direct:.4?} (scattered fraction {:.3?}); f_back tile mean {back:.4?}; \
         R_d,tot {:.4?}, diffuse-incidence total {:.4?}",
        std::array::from_fn::<f64, 3, _>(|c| 1.0 - direct[c] / irra[c]),
        core.total(),
        core.total_diffuse()
    );
    for ch in 0..3 {
        let r = c.reference[ch];
        let e = |x: f64| 100.0 * (x / r - 1.0);
        eprintln!(
            "{name} c{ch}: reference {r:.5} +- {:.5}; classical: paper {:.5} ({:+.1} %), footprint {:.5} ({:+.1} %), \
             exact series {:.5} ({:+.1} %); split: none {:.5} ({:+.1} %), footprint {:.5} ({:+.1} %), exact {:.5} ({:+.1} %)",
            c.reference_se[ch],
            c.paper[ch],
            e(c.paper[ch]),
            c.footprint[ch],
            e(c.footprint[ch]),
            c.exact[ch],
            e(c.exact[ch]),
            c.split_none[ch],
            e(c.split_none[ch]),
            c.split_footprint[ch],
            e(c.split_footprint[ch]),
            c.split_exact[ch],
            e(c.split_exact[ch])
        );
    }
    c
}

#[test]
fn homogeneous_shell_over_the_same_core() {
    // PHYSICS.md's one-dimensional estimate: skin1, a 0.8 mm shell over the
    // same core, index-matched, normal incidence and view.
    let vol = build(&PresetSpec::Homogeneous {
        material: "skin1".into(),
        g: 0.0,
        dims: Some([4, 4, 16]),
        voxel_size_mm: Some(0.05),
    })
    .unwrap();
    let c = compare("homogeneous skin1", &vol, 4, 200_000, 4000);
    for ch in 0..3 {
        let err = |x: f64| (x - c.reference[ch]).abs();
        // Interreflection is real: the series must move the model towards the truth.
        assert!(err(c.exact[ch]) < err(c.paper[ch]), "c{ch}: series does not help");
        assert!(c.paper[ch] < c.reference[ch], "c{ch}: the paper's model should lose light");
        // Measured (seeds fixed): paper -15.7 / -8.9 / -4.2 %, series -4.3 / -5.5 / -3.5 %
        // (reference SE 0.3 %). PHYSICS.md's 1D estimate: -15 % and -4 % in red.
        // The bound leaves 2 points for noise and the reference's own 0.3 %.
        assert!(err(c.exact[ch]) < 0.075 * c.reference[ch], "c{ch}: series model off by more than 7.5 %");
        // The footprint series a mesh uses equals the operator series when the
        // tile is small against the diffusion footprint.
        assert!((c.footprint[ch] - c.exact[ch]).abs() < 1e-3 * c.exact[ch]);
        assert!((c.split_footprint[ch] - c.split_exact[ch]).abs() < 1e-3 * c.split_exact[ch]);
        // The split kernel (diffuse-incidence dipole for the 27-30 % of f_irra
        // that scattered in the shell, and for the bounces). Measured +0.9 /
        // +0.8 / +0.5 % (reference SE 0.29 / 0.26 / 0.26 %); the bound is 2 %,
        // about 7 reference SE, and it must beat the classical kernel.
        let split = c.split_exact[ch];
        assert!(err(split) < 0.02 * c.reference[ch], "c{ch}: split kernel off by more than 2 %");
        assert!(err(split) < err(c.exact[ch]), "c{ch}: the split kernel does not help");
    }
    assert!(c.reference[0] - c.paper[0] > 0.12 * c.reference[0], "red: the paper's model loses about 15 %");
}

#[test]
fn the_dipole_alone() {
    // An empty shell (vacuum voxels) over the core: the model is R_d,tot / pi
    // at normal incidence, the reference is the exact answer of the half-space.
    // This is the dipole's own error in the slab geometry (single scattering
    // in the core included in the reference, absent from the dipole).
    let mut vol = build(&PresetSpec::Homogeneous {
        material: "skin1".into(),
        g: 0.0,
        dims: Some([4, 4, 4]),
        voxel_size_mm: Some(0.05),
    })
    .unwrap();
    vol.sigma_t.iter_mut().for_each(|s| *s = [0.0; 3]);
    let c = compare("empty shell over skin1", &vol, 4, 20_000, 4000);
    for ch in 0..3 {
        let want = SlabCore::new(&skin1(), [4, 4], [0.2, 0.2], 1e-5, 1e4).unwrap().total()[ch] / std::f64::consts::PI;
        // f_shell = 0, f_irra = f_core = 1 exactly: the prediction is R_d,tot / pi.
        assert!((c.paper[ch] - want).abs() < 1e-6 * want, "c{ch}: {} vs {want}", c.paper[ch]);
        // Measured: +0.2 / -0.8 / -5.7 % (reference SE 0.3 %): the dipole alone is
        // good in red and green, 6 % low in blue (albedo 0.68, where diffusion
        // is a poor model and the core's single scattering is missing).
        let err = (c.paper[ch] - c.reference[ch]).abs() / c.reference[ch];
        assert!(err < [0.02, 0.03, 0.08][ch], "c{ch}: the dipole is off by {:.1} %", 100.0 * err);
    }
}

#[test]
fn heterogeneous_skin_over_its_core() {
    let vol = build(&PresetSpec::Skin { seed: 3, dims: Some([16, 16, 16]), voxel_size_mm: Some(0.05) }).unwrap();
    let c = compare("skin preset", &vol, 16, 20_000, 400);
    for ch in 0..3 {
        let err = |x: f64| (x - c.reference[ch]).abs();
        assert!(err(c.exact[ch]) < err(c.paper[ch]), "c{ch}: series does not help");
        // Measured: paper -20.2 / -12.8 / -6.5 %, series -8.1 / -9.2 / -5.8 % (SE 0.6 %).
        assert!(err(c.exact[ch]) < 0.11 * c.reference[ch], "c{ch}: series model off by more than 11 %");
        // The split kernel overshoots here: 95-98 % of f_irra has scattered in
        // the dense epidermis, and the diffuse-incidence dipole returns 1 / 5 /
        // 10 % more than the exact half-space does for diffuse light
        // (tests/core_diffuse_kernel.rs). Measured +4.8 / +8.8 / +6.7 % (SE 0.6 /
        // 0.7 / 0.85 %); the bound is the classical kernel's, 11 %.
        assert!(c.split_exact[ch] > c.reference[ch], "c{ch}: the split kernel should overshoot here");
        assert!(err(c.split_exact[ch]) < 0.11 * c.reference[ch], "c{ch}: split kernel off by more than 11 %");
    }
}
