//! The shell transport precompute against the reference path tracer on a
//! heterogeneous preset with mesostructure: the two share no transport code
//! (only the volume lookup and the phase function), so agreement texel by
//! texel is evidence that both are right.
//!
//! Judged per (view, light) pair by a chi-square statistic over the texels
//! and by the largest |z| against a Sidak multiple-comparison bound; both
//! estimates carry their own standard errors (precompute: 32 independent
//! batches; reference: independent samples per pixel).

use glam::DVec3;
use srtf::hemisphere::{Edge, Hemisphere};
use srtf::reference::{Below, DirectionalLight, render_slab};
use srtf::scene::RenderSpec;
use srtf::stats::{ZStats, max_z_bound, relative_rms};
use srtf::transport::material::Tables;
use srtf::transport::{Precompute, Settings};
use srtf::volume::BaseVolume;
use srtf::volume::presets::{PresetSpec, build};
use statrs::distribution::{ContinuousCDF, StudentsT};
use std::sync::OnceLock;
use std::sync::atomic::AtomicBool;

const N: usize = 16;

fn volume() -> &'static BaseVolume {
    static V: OnceLock<BaseVolume> = OnceLock::new();
    V.get_or_init(|| build(&PresetSpec::Jade { seed: 5, dims: Some([N, N, 8]), voxel_size_mm: Some(0.05) }).unwrap())
}

/// Settings for the test volumes: `N x N` texels, `n x n` views and
/// lights, all lights in one group, every scattering order.
fn settings(n: usize, photons: u64, batches: u32, direct_samples: usize, seed: u64) -> Settings {
    Settings {
        texels: [N, N],
        view_n: n,
        light_n: n,
        photons,
        light_group: n * n,
        batches,
        direct_samples,
        seed,
        max_order: 0,
        // The unbiased estimator: these tolerances are set by its reported errors.
        estimator: srtf::transport::Estimator::Photon,
        gather: Default::default(),
    }
}

/// Runs the precompute of `vol`.
fn precompute_on(vol: &BaseVolume, s: Settings) -> Tables {
    Precompute::new(vol, s).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap()
}

/// The precompute of the test volume with `n x n` views and lights.
fn precompute(n: usize, photons: u64, batches: u32, direct_samples: usize, seed: u64) -> Tables {
    precompute_on(volume(), settings(n, photons, batches, direct_samples, seed))
}

/// Tables at the shipped 8x8 direction resolution, few photons: for tile
/// means, where the noise averages out over the texels.
fn tables_8x8() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| precompute(8, 1000, 8, 2, 12))
}

/// Tables at 4x4 directions with enough photons for texel-by-texel tests.
fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| precompute(4, 12_000, 32, 4, 11))
}

/// Reference image in texel order, with standard errors, one channel per entry.
fn reference(below: Below, light: Option<DVec3>, view: DVec3, spp: u32, seed: u64) -> (Vec<f64>, Vec<f64>) {
    reference_of(volume(), below, light, view, &RenderSpec { spp, seed, max_depth: None })
}

/// The reference render of `vol` in texel order: means and standard errors,
/// one channel per entry.
fn reference_of(
    vol: &BaseVolume,
    below: Below,
    light: Option<DVec3>,
    view: DVec3,
    spec: &RenderSpec,
) -> (Vec<f64>, Vec<f64>) {
    let lights: Vec<DirectionalLight> =
        light.into_iter().map(|d| DirectionalLight { direction: d, irradiance: [1.0; 3] }).collect();
    let out = render_slab(vol, &below, &lights, view, N, N, spec, &|_| {}, &AtomicBool::new(false)).unwrap();
    let flat = |img: &srtf::image_io::Image| img.to_texels().iter().flat_map(|p| p.map(|x| x as f64)).collect();
    (flat(&out.mean), flat(&out.stderr))
}

fn check(name: &str, a: &[f64], sa: &[f64], b: &[f64], sb: &[f64]) {
    let z = ZStats::compare(a, sa, b, sb);
    // Tile means per channel: a bias the per-texel noise would hide shows
    // here (the texels of one estimate are nearly independent).
    for c in 0..3 {
        let n = (a.len() / 3) as f64;
        let ma: f64 = a.iter().skip(c).step_by(3).sum::<f64>() / n;
        let mb: f64 = b.iter().skip(c).step_by(3).sum::<f64>() / n;
        let sea: f64 = sa.iter().skip(c).step_by(3).map(|x| x * x).sum::<f64>().sqrt() / n;
        let seb: f64 = sb.iter().skip(c).step_by(3).map(|x| x * x).sum::<f64>().sqrt() / n;
        let zm = (ma - mb) / (sea * sea + seb * seb).sqrt();
        eprintln!(
            "  channel {c}: tile mean precompute {ma:.5} +- {sea:.5}, reference {mb:.5} +- {seb:.5} (z {zm:+.2})"
        );
        assert!(zm.abs() < 4.0, "{name}: channel {c} tile means differ by {zm:.2} standard errors");
    }
    // The precompute's standard errors come from 32 batches, so its z
    // values follow Student's t with 31 degrees of freedom, whose tails are
    // heavier than the normal's: the Sidak bound at 1 % uses that quantile
    // (5.17 for 768 entries, against 4.36 for normal z).
    let per_test = 1.0 - (1.0 - 0.01f64).powf(1.0 / z.dof as f64);
    let t31 = StudentsT::new(0.0, 1.0, 31.0).unwrap();
    let bound = t31.inverse_cdf(1.0 - per_test / 2.0);
    assert!(bound > max_z_bound(z.dof, 0.01));
    eprintln!(
        "{name}: chi2/dof = {:.3} ({} dof, {:+.2} sigma), max |z| = {:.2} (bound {bound:.2}), rel RMS = {:.4}",
        z.chi2 / z.dof as f64,
        z.dof,
        z.chi2_sigma(),
        z.max_abs_z,
        relative_rms(a, b)
    );
    assert!(z.dof > a.len() / 2, "{name}: too few entries with an error");
    assert!(z.max_abs_z < bound, "{name}: {z:?}");
    assert!(z.chi2_sigma().abs() < 4.0, "{name}: {z:?}");
}

#[test]
fn f_shell_matches_the_reference_texel_by_texel() {
    let t = tables();
    let (hv, hl) = (Hemisphere::new(4), Hemisphere::new(4));
    // (view, light) sample pairs: near-normal both, a grazing light
    // (mu = 0.19), a grazing view, and a back-scattering pair.
    for (v, l) in [(5, 10), (5, 15), (0, 6), (9, 9)] {
        let (b, sb) = reference(Below::Absorber, Some(hl.direction(l)), hv.direction(v), 600, 100 + v as u64);
        let nt = N * N;
        let mut a = vec![0.0; nt * 3];
        let mut sa = vec![0.0; nt * 3];
        for tx in 0..nt {
            for c in 0..3 {
                a[tx * 3 + c] = t.f_shell[t.shell_index(l, v, tx, c)] as f64;
                sa[tx * 3 + c] = t.f_shell_se[t.shell_index(l, v, tx, c)] as f64;
            }
        }
        check(&format!("f_shell v{v} l{l}"), &a, &sa, &b, &sb);
    }
}

#[test]
fn f_core_matches_the_reference_texel_by_texel() {
    let t = tables();
    let hv = Hemisphere::new(4);
    for v in [5, 0] {
        let (b, sb) =
            reference(Below::DiffuseSource { radiance: [1.0; 3] }, None, hv.direction(v), 300, 200 + v as u64);
        let nt = N * N * 3;
        check(
            &format!("f_core v{v}"),
            &t.f_core[v * nt..(v + 1) * nt].iter().map(|&x| x as f64).collect::<Vec<_>>(),
            &t.f_core_se[v * nt..(v + 1) * nt].iter().map(|&x| x as f64).collect::<Vec<_>>(),
            &b,
            &sb,
        );
    }
}

#[test]
fn interpolation_between_sampled_directions() {
    // Off-grid (view, light) pairs: bilinear lookup of the 8x8 tables (the
    // shipped resolution) against the reference at the exact directions,
    // compared as tile means (the per-texel reference noise would hide the
    // interpolation error). The error of the parameterisation itself,
    // without noise, is measured on the single-scattering closed form in
    // `transport_oracles.rs`.
    let t = tables_8x8();
    let (hv, hl) = (Hemisphere::new(8), Hemisphere::new(8));
    let nt = N * N;
    for (wv, wl) in [
        (DVec3::new(0.1, -0.2, 0.97), DVec3::new(0.5, 0.3, 0.81)),
        (DVec3::new(-0.3, 0.1, 0.95), DVec3::new(-0.8, -0.3, 0.52)),
        (DVec3::new(0.7, 0.6, 0.3), DVec3::new(-0.2, 0.9, 0.35)),
    ] {
        let (wv, wl) = (wv.normalize(), wl.normalize());
        let (b, sb) = reference(Below::Absorber, Some(wl), wv, 600, 300);
        for c in 0..3 {
            let (mut a, mut sa2) = (0.0, 0.0);
            for (vs, vw) in hv.lookup(wv, Edge::Linear) {
                for (ls, lw) in hl.lookup(wl, Edge::Zero) {
                    for tx in 0..nt {
                        a += vw * lw * t.f_shell[t.shell_index(ls, vs, tx, c)] as f64 / nt as f64;
                        sa2 += (vw * lw * t.f_shell_se[t.shell_index(ls, vs, tx, c)] as f64 / nt as f64).powi(2);
                    }
                }
            }
            let mb: f64 = (0..nt).map(|tx| b[tx * 3 + c]).sum::<f64>() / nt as f64;
            let se: f64 = (0..nt).map(|tx| sb[tx * 3 + c].powi(2)).sum::<f64>().sqrt() / nt as f64;
            let rel = (a - mb) / mb;
            eprintln!(
                "interpolated tile mean, channel {c}: {a:.5} +- {:.5} vs reference {mb:.5} +- {se:.5} ({:+.2} %)",
                sa2.sqrt(),
                100.0 * rel
            );
            // Measured at 8x8: -3.2 % to +2.1 % over these three pairs; 4 %
            // is that plus the noise of both sides (together about 0.5 %).
            assert!(rel.abs() < 0.04, "channel {c}: {rel}");
        }
    }
}

#[test]
fn chromatic_skin_matches_the_reference() {
    // The jade preset's extinction is grey; the skin preset's is not (and its
    // g = 0.8), so this pair covers chromatic multiple scattering through the
    // path-level channel MIS against the independent tracer.
    let vol = build(&PresetSpec::Skin { seed: 2, dims: Some([N, N, 8]), voxel_size_mm: Some(0.05) }).unwrap();
    let t = precompute_on(&vol, settings(4, 32_000, 32, 4, 21));
    let h = Hemisphere::new(4);
    let (v, l) = (5, 10);
    let (b, sb) = reference_of(
        &vol,
        Below::Absorber,
        Some(h.direction(l)),
        h.direction(v),
        &RenderSpec { spp: 600, seed: 400, max_depth: None },
    );
    let nt = N * N;
    let a: Vec<f64> = (0..nt * 3).map(|i| t.f_shell[t.shell_index(l, v, i / 3, i % 3)] as f64).collect();
    let sa: Vec<f64> = (0..nt * 3).map(|i| t.f_shell_se[t.shell_index(l, v, i / 3, i % 3)] as f64).collect();
    check("skin f_shell v5 l10", &a, &sa, &b, &sb);
}

#[test]
fn scattering_orders_are_counted_alike() {
    // With at most one scattering event, f_core holds orders 0 and 1 in both
    // renderers (the source seen through the shell, and light from below
    // scattered once towards the view).
    let t = precompute_on(
        volume(),
        Settings { light_n: 2, light_group: 4, max_order: 1, ..settings(4, 12_000, 32, 4, 31) },
    );
    let v = 5;
    let (b, sb) = reference_of(
        volume(),
        Below::DiffuseSource { radiance: [1.0; 3] },
        None,
        Hemisphere::new(4).direction(v),
        &RenderSpec { spp: 300, seed: 500, max_depth: Some(1) },
    );
    let nt = N * N * 3;
    let a: Vec<f64> = t.f_core[v * nt..(v + 1) * nt].iter().map(|&x| x as f64).collect();
    let sa: Vec<f64> = t.f_core_se[v * nt..(v + 1) * nt].iter().map(|&x| x as f64).collect();
    check("f_core, at most one scattering", &a, &sa, &b, &sb);
}
