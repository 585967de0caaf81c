//! Analytic oracles for the reference path tracer alone (PHYSICS.md), with
//! fixed seeds. Each Monte Carlo comparison allows a stated multiple of the
//! reported standard error: the image-average tests use 4 standard errors of
//! the image mean (a two-sided 4-sigma bound fails by chance with
//! probability 6e-5); per-pixel checks use a maximum |z| of 4.6, the
//! multiple-comparison bound PHYSICS.md gives for thousands of texels (we
//! have at most 64 here, so it is conservative), and so do tests that make
//! more than a dozen image-average comparisons.
//!
//! `SRTF_ORACLE_SPP_SCALE=N` multiplies every sample count by N (and changes
//! the seeds), for a deeper check than the few-second default:
//! `SRTF_ORACLE_SPP_SCALE=64 cargo test --release --test reference_oracles`.

use std::f64::consts::PI;
use std::sync::atomic::AtomicBool;

use glam::DVec3;
use srtf::phase::hg;
use srtf::reference::{Below, DirectionalLight, RenderOutput, render_slab};
use srtf::scene::{HomogeneousCore, RenderSpec};
use srtf::volume::{BaseVolume, Voxel};

/// Multiple of the image mean's standard error allowed.
const K_MEAN: f64 = 4.0;
/// Largest |z| allowed for a single pixel.
const K_PIXEL: f64 = 4.6;

fn dir(theta_deg: f64, phi_deg: f64) -> DVec3 {
    let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
    DVec3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos())
}

fn voxel(sigma_t: [f32; 3], albedo: [f32; 3], g: f32) -> Voxel {
    Voxel { sigma_t, albedo, g }
}

struct Case<'a> {
    volume: &'a BaseVolume,
    below: Below,
    lights: Vec<DirectionalLight>,
    w_v: DVec3,
    size: (usize, usize),
    spp: u32,
    seed: u64,
    max_depth: Option<u32>,
}

impl Case<'_> {
    fn run(&self) -> RenderOutput {
        let scale: u32 = std::env::var("SRTF_ORACLE_SPP_SCALE").ok().and_then(|v| v.parse().ok()).unwrap_or(1).max(1);
        let seed = self.seed + 1000 * (scale as u64 - 1);
        let s = RenderSpec { spp: self.spp * scale, seed, max_depth: self.max_depth };
        let out = render_slab(
            self.volume,
            &self.below,
            &self.lights,
            self.w_v,
            self.size.0,
            self.size.1,
            &s,
            &|_| {},
            &AtomicBool::new(false),
        )
        .expect("render");
        assert_eq!(out.stats.truncated_paths, 0);
        out
    }
}

/// Mean and standard error of the mean over the pixels `(col, row)` that `keep` selects.
fn average(out: &RenderOutput, keep: impl Fn(usize, usize) -> bool) -> ([f64; 3], [f64; 3]) {
    let (mut m, mut v, mut n) = ([0.0; 3], [0.0; 3], 0.0);
    for row in 0..out.mean.height {
        for col in 0..out.mean.width {
            if keep(col, row) {
                n += 1.0;
                for c in 0..3 {
                    m[c] += out.mean.get(col, row)[c] as f64;
                    v[c] += (out.stderr.get(col, row)[c] as f64).powi(2);
                }
            }
        }
    }
    (m.map(|x| x / n), v.map(|x| x.sqrt() / n))
}

/// Asserts an image average is within `K_MEAN` standard errors of `want`.
fn assert_mean(label: &str, got: ([f64; 3], [f64; 3]), want: [f64; 3]) {
    assert_mean_k(label, got, want, K_MEAN);
}

/// Asserts an image average is within `k` standard errors of `want`.
fn assert_mean_k(label: &str, got: ([f64; 3], [f64; 3]), want: [f64; 3], k: f64) {
    for c in 0..3 {
        let (m, se) = (got.0[c], got.1[c]);
        let z = (m - want[c]) / se;
        println!("{label}[{c}]: {m:.6} +- {se:.6} (want {:.6}, z = {z:+.2})", want[c]);
        assert!(se > 0.0 && z.abs() < k, "{label}[{c}]: got {m} +- {se}, want {} (z = {z})", want[c]);
    }
}

/// Asserts every selected pixel is within `K_PIXEL` standard errors of `want`.
fn assert_pixels(label: &str, out: &RenderOutput, keep: impl Fn(usize, usize) -> bool, want: [f64; 3]) {
    for row in 0..out.mean.height {
        for col in 0..out.mean.width {
            if !keep(col, row) {
                continue;
            }
            for c in 0..3 {
                let (m, se) = (out.mean.get(col, row)[c] as f64, out.stderr.get(col, row)[c] as f64);
                let z = (m - want[c]) / se;
                assert!(
                    z.abs() < K_PIXEL,
                    "{label} pixel ({col}, {row})[{c}]: {m} +- {se}, want {} (z = {z})",
                    want[c]
                );
            }
        }
    }
}

/// PHYSICS.md single scattering from a homogeneous slab of thickness `d`.
fn single_scattering(alpha: f64, sigma_t: f64, d: f64, g: f64, w_l: DVec3, w_v: DVec3) -> f64 {
    let (ml, mv) = (w_l.z, w_v.z);
    alpha * hg(-w_l.dot(w_v), g) * ml / (ml + mv) * (1.0 - (-sigma_t * d * (1.0 / ml + 1.0 / mv)).exp())
}

const SIGMA: [f32; 3] = [2.0, 1.0, 0.5];
const ALBEDO: [f32; 3] = [0.9, 0.5, 0.7];

#[test]
fn a_pure_absorber_is_black_and_transmits_exp_minus_tau_over_mu() {
    let vol = BaseVolume::filled([4, 4, 4], 0.25, voxel([1.0, 2.0, 0.5], [0.0; 3], 0.3));
    let w_v = dir(53.130102, 30.0); // mu_v = 0.6
    let sun = vec![DirectionalLight { direction: dir(35.0, -60.0), irradiance: [1.0, 2.0, 3.0] }];
    let dark = Case {
        volume: &vol,
        below: Below::Absorber,
        lights: sun,
        w_v,
        size: (4, 4),
        spp: 64,
        seed: 1,
        max_depth: None,
    }
    .run();
    assert!(dark.mean.data.iter().chain(&dark.stderr.data).flatten().all(|v| *v == 0.0), "albedo 0 gives exactly 0");
    // f_core = exp(-sigma_t d / mu_v), d = 1 mm, with a source of radiance 2.
    let case = Case {
        volume: &vol,
        below: Below::DiffuseSource { radiance: [2.0; 3] },
        lights: vec![],
        w_v,
        size: (4, 4),
        spp: 4096,
        seed: 2,
        max_depth: None,
    };
    let out = case.run();
    let want = [1.0, 2.0, 0.5].map(|s: f64| 2.0 * (-s * 1.0 / w_v.z).exp());
    assert_mean("f_core absorber", average(&out, |_, _| true), want);
    assert_pixels("f_core absorber", &out, |_, _| true, want);
}

#[test]
fn b_single_scattering_matches_the_closed_form() {
    let g = 0.6;
    let vol = BaseVolume::filled([2, 2, 2], 0.25, voxel(SIGMA, ALBEDO, g as f32));
    let (w_l, w_v) = (dir(40.0, 30.0), dir(30.0, 200.0));
    let light = vec![DirectionalLight { direction: w_l, irradiance: [1.0; 3] }];
    let case = Case {
        volume: &vol,
        below: Below::Absorber,
        lights: light,
        w_v,
        size: (4, 4),
        spp: 4096,
        seed: 3,
        max_depth: Some(1),
    };
    let want: [f64; 3] =
        std::array::from_fn(|c| single_scattering(ALBEDO[c] as f64, SIGMA[c] as f64, 0.5, g, w_l, w_v));
    assert_mean("single scattering slab", average(&case.run(), |_, _| true), want);

    // Shell and core of the same material: a semi-infinite medium (d -> inf),
    // which tests the crossing of the shell's bottom plane.
    let core = HomogeneousCore {
        sigma_s: std::array::from_fn(|c| SIGMA[c] * ALBEDO[c]),
        sigma_a: std::array::from_fn(|c| SIGMA[c] * (1.0 - ALBEDO[c])),
        g: g as f32,
    };
    let semi = Case { below: Below::Core(core), seed: 4, ..case };
    let want: [f64; 3] =
        std::array::from_fn(|c| single_scattering(ALBEDO[c] as f64, SIGMA[c] as f64, f64::INFINITY, g, w_l, w_v));
    assert_mean("single scattering semi-infinite", average(&semi.run(), |_, _| true), want);
}

#[test]
fn b_single_scattering_of_two_layers() {
    // Top layer (k = 1) and bottom layer (k = 0) differ; same g (the phase
    // value is shared). L = S(top) + exp(-tau_top m) S(bottom), m = 1/mu_l + 1/mu_v.
    let g = -0.3;
    let (top, bottom) =
        (voxel([1.5, 3.0, 0.2], [0.8, 0.4, 1.0], g as f32), voxel([4.0, 0.5, 2.0], [0.3, 0.9, 0.6], g as f32));
    let h = 0.3;
    let mut vol = BaseVolume::filled([3, 2, 2], h, bottom);
    for j in 0..2 {
        for i in 0..3 {
            vol.set(i, j, 1, top);
        }
    }
    let (w_l, w_v) = (dir(60.0, 0.0), dir(20.0, 90.0));
    let m = 1.0 / w_l.z + 1.0 / w_v.z;
    let want: [f64; 3] = std::array::from_fn(|c| {
        let s_top = single_scattering(top.albedo[c] as f64, top.sigma_t[c] as f64, h, g, w_l, w_v);
        let s_bot = single_scattering(bottom.albedo[c] as f64, bottom.sigma_t[c] as f64, h, g, w_l, w_v);
        s_top + (-(top.sigma_t[c] as f64) * h * m).exp() * s_bot
    });
    let light = vec![DirectionalLight { direction: w_l, irradiance: [1.0; 3] }];
    let case = Case {
        volume: &vol,
        below: Below::Absorber,
        lights: light,
        w_v,
        size: (3, 2),
        spp: 8192,
        seed: 5,
        max_depth: Some(1),
    };
    assert_mean("single scattering two layers", average(&case.run(), |_, _| true), want);
}

/// An 8 x 2 x 4 slab whose top layer is empty over the columns i < 4.
fn half_empty_top() -> BaseVolume {
    let mut vol = BaseVolume::filled([8, 2, 4], 0.25, voxel(SIGMA, ALBEDO, 0.2));
    for j in 0..2 {
        for i in 0..4 {
            vol.set(i, j, 3, Voxel::EMPTY);
        }
    }
    vol
}

#[test]
fn c_mesostructure_lowers_the_top_under_empty_columns() {
    // Normal incidence and view, single scattering: over the empty columns
    // the material starts one voxel lower, d = 0.75 mm instead of 1 mm.
    let vol = half_empty_top();
    let (w_l, w_v) = (DVec3::Z, DVec3::Z);
    let light = vec![DirectionalLight { direction: w_l, irradiance: [1.0; 3] }];
    let case = Case {
        volume: &vol,
        below: Below::Absorber,
        lights: light,
        w_v,
        size: (8, 2),
        spp: 4096,
        seed: 6,
        max_depth: Some(1),
    };
    let out = case.run();
    let f = |d: f64| -> [f64; 3] {
        std::array::from_fn(|c| single_scattering(ALBEDO[c] as f64, SIGMA[c] as f64, d, 0.2, w_l, w_v))
    };
    assert_mean("meso empty columns", average(&out, |col, _| col < 4), f(0.75));
    assert_mean("meso full columns", average(&out, |col, _| col >= 4), f(1.0));
    assert_pixels("meso", &out, |col, _| col < 4, f(0.75));
    assert_pixels("meso", &out, |col, _| col >= 4, f(1.0));
}

#[test]
fn c_mesostructure_seen_obliquely_transmits_along_the_chord() {
    // Albedo 0 over a diffuse source, view 60 degrees off normal along +x:
    // each camera ray's transmittance is exp(-sigma_t * (its length inside
    // the material)), with the top layer's half-empty, periodic columns;
    // the expected pixel values are that, averaged over the footprint.
    let mut vol = half_empty_top();
    for a in vol.albedo.iter_mut() {
        *a = [0.0; 3];
    }
    let w_v = dir(60.0, 0.0);
    let case = Case {
        volume: &vol,
        below: Below::DiffuseSource { radiance: [1.0; 3] },
        lights: vec![],
        w_v,
        size: (8, 1),
        spp: 4096,
        seed: 7,
        max_depth: None,
    };
    let out = case.run();
    for col in 0..8 {
        let want = chord_transmittance(col, 8, 2.0, 0.25, 3, w_v.x / w_v.z, w_v.z, |x| x >= 1.0);
        // 24 comparisons: the multiple-comparison bound.
        assert_mean_k(&format!("oblique meso column {col}"), average(&out, |cc, _| cc == col), want, K_PIXEL);
    }
}

/// Expected transmittance `exp(-SIGMA * length in material)` of camera rays
/// entering the plane over pixel `p` of `n` along one axis of a tile of
/// `tile` mm, for an albedo-0 slab of `full` full layers of thickness `h`
/// under one top layer dense where `dense(coordinate)`; the coordinate along
/// the axis decreases by `slope` per mm of descent and `mu` is the view
/// cosine. Midpoint rules: 400 entry points per pixel, 4000 steps per chord
/// (quadrature error far below the Monte Carlo error).
fn chord_transmittance(
    p: usize,
    n: usize,
    tile: f64,
    h: f64,
    full: usize,
    slope: f64,
    mu: f64,
    dense: impl Fn(f64) -> bool,
) -> [f64; 3] {
    let top_len = |x0: f64| {
        let steps = 4000;
        let hits =
            (0..steps).filter(|s| dense((x0 - slope * h * (*s as f64 + 0.5) / steps as f64).rem_euclid(tile))).count();
        hits as f64 / steps as f64 * h / mu
    };
    let q = 400;
    let mut want = [0.0; 3];
    for s in 0..q {
        let x0 = (p as f64 + (s as f64 + 0.5) / q as f64) * tile / n as f64;
        let len = top_len(x0) + full as f64 * h / mu;
        for c in 0..3 {
            want[c] += (-(SIGMA[c] as f64) * len).exp() / q as f64;
        }
    }
    want
}

/// Chandrasekhar's H-function for isotropic scattering with albedo `omega`
/// (Nystrom iteration of 1/H(mu) = sqrt(1 - omega) + omega/2 int mu' H(mu') / (mu + mu') dmu'
/// on 48-point Gauss-Legendre nodes).
fn h_function(omega: f64) -> impl Fn(f64) -> f64 {
    let (x, w) = gauss_legendre_01(48);
    let mut hv = vec![1.0; x.len()];
    let eval = move |hv: &[f64], mu: f64| -> f64 {
        let s: f64 = (0..x.len()).map(|k| w[k] * x[k] * hv[k] / (mu + x[k])).sum();
        1.0 / ((1.0 - omega).sqrt() + 0.5 * omega * s)
    };
    let (x2, _) = gauss_legendre_01(48);
    for _ in 0..500 {
        hv = x2.iter().map(|&mu| eval(&hv, mu)).collect();
    }
    // Zeroth moment check: int_0^1 H = (2 / omega)(1 - sqrt(1 - omega)).
    let (xq, wq) = gauss_legendre_01(48);
    let m0: f64 = (0..48).map(|k| wq[k] * eval(&hv, xq[k])).sum();
    let want = 2.0 / omega * (1.0 - (1.0 - omega).sqrt());
    assert!((m0 - want).abs() < 1e-6, "H moment {m0} vs {want}");
    move |mu| eval(&hv, mu)
}

/// Gauss-Legendre nodes and weights on [0, 1].
fn gauss_legendre_01(n: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut x, mut w) = (vec![0.0; n], vec![0.0; n]);
    for i in 0..n {
        let mut z = (PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 0.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, z);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * z * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            dp = n as f64 * (z * p1 - p0) / (z * z - 1.0);
            let dz = p1 / dp;
            z -= dz;
            if dz.abs() < 1e-15 {
                break;
            }
        }
        x[i] = 0.5 * (1.0 - z);
        w[i] = 1.0 / ((1.0 - z * z) * dp * dp);
    }
    (x, w)
}

#[test]
fn d_semi_infinite_isotropic_multiple_scattering_matches_chandrasekhar() {
    // Shell and core of one isotropic material: a semi-infinite medium, whose
    // reflected radiance per unit E_perp is
    // omega / (4 pi) mu_l / (mu_l + mu_v) H(mu_l) H(mu_v) (Chandrasekhar 1960).
    let omega = [0.5f32, 0.8, 0.95];
    let sigma = [1.0f32, 2.0, 1.5];
    let vol = BaseVolume::filled([2, 2, 2], 0.5, voxel(sigma, omega, 0.0));
    let core = HomogeneousCore {
        sigma_s: std::array::from_fn(|c| sigma[c] * omega[c]),
        sigma_a: std::array::from_fn(|c| sigma[c] * (1.0 - omega[c])),
        g: 0.0,
    };
    let (w_l, w_v) = (dir(36.869898, 0.0), dir(60.0, 120.0)); // mu_l = 0.8, mu_v = 0.5
    let want: [f64; 3] = std::array::from_fn(|c| {
        let o = omega[c] as f64;
        let hf = h_function(o);
        o / (4.0 * PI) * w_l.z / (w_l.z + w_v.z) * hf(w_l.z) * hf(w_v.z)
    });
    let light = vec![DirectionalLight { direction: w_l, irradiance: [1.0; 3] }];
    let case = Case {
        volume: &vol,
        below: Below::Core(core),
        lights: light,
        w_v,
        size: (2, 2),
        spp: 16384,
        seed: 8,
        max_depth: None,
    };
    assert_mean("semi-infinite H-function", average(&case.run(), |_, _| true), want);
}

#[test]
fn e_tile_average_is_reciprocal_for_a_heterogeneous_mesostructure() {
    // <f_shell>(w_v, w_l) / mu_l = <f_shell>(w_l, w_v) / mu_v (PHYSICS.md),
    // for a random volume with empty voxels on top over a scattering core,
    // all orders of scattering.
    let mut vol = BaseVolume::filled([4, 4, 4], 0.2, Voxel::EMPTY);
    let mut rng = srtf::sampling::Stream::new(99, 0, 0);
    for k in 0..4 {
        for j in 0..4 {
            for i in 0..4 {
                if k == 3 && rng.next() < 0.5 {
                    continue;
                }
                let st = std::array::from_fn(|_| (0.5 + 4.5 * rng.next()) as f32);
                let al = std::array::from_fn(|_| (0.3 + 0.65 * rng.next()) as f32);
                vol.set(i, j, k, voxel(st, al, (-0.5 + 1.2 * rng.next()) as f32));
            }
        }
    }
    let core = HomogeneousCore { sigma_s: [1.0, 0.6, 2.0], sigma_a: [0.2, 0.5, 0.1], g: 0.3 };
    let (w1, w2) = (dir(50.0, 10.0), dir(25.0, 250.0));
    let run = |w_l: DVec3, w_v: DVec3, seed| {
        let light = vec![DirectionalLight { direction: w_l, irradiance: [1.0; 3] }];
        let case = Case {
            volume: &vol,
            below: Below::Core(core),
            lights: light,
            w_v,
            size: (4, 4),
            spp: 1024,
            seed,
            max_depth: None,
        };
        average(&case.run(), |_, _| true)
    };
    let (a, b) = (run(w1, w2, 10), run(w2, w1, 11));
    for c in 0..3 {
        let (x, sx) = (a.0[c] / w1.z, a.1[c] / w1.z);
        let (y, sy) = (b.0[c] / w2.z, b.1[c] / w2.z);
        let se = (sx * sx + sy * sy).sqrt();
        let z = (x - y) / se;
        println!("reciprocity[{c}]: {x:.6} +- {sx:.6} vs {y:.6} +- {sy:.6} (z = {z:+.2})");
        assert!(z.abs() < K_MEAN, "reciprocity[{c}]: {x} vs {y} (z = {z})");
    }
}

#[test]
fn f_double_scattering_matches_an_independent_estimator() {
    // The renderer samples scattering directions from HG (`sample_hg`);
    // here double scattering in a semi-infinite medium is estimated with
    // uniform directions and explicit phase values, which catches a flipped
    // or wrongly normalised sampler that single scattering cannot see.
    let g = 0.7;
    let vol = BaseVolume::filled([2, 2, 2], 0.25, voxel(SIGMA, ALBEDO, g as f32));
    let core = HomogeneousCore {
        sigma_s: std::array::from_fn(|c| SIGMA[c] * ALBEDO[c]),
        sigma_a: std::array::from_fn(|c| SIGMA[c] * (1.0 - ALBEDO[c])),
        g: g as f32,
    };
    let (w_l, w_v) = (dir(50.0, 0.0), dir(30.0, 160.0));
    let light = vec![DirectionalLight { direction: w_l, irradiance: [1.0; 3] }];
    let case = Case {
        volume: &vol,
        below: Below::Core(core),
        lights: light,
        w_v,
        size: (2, 2),
        spp: 16384,
        seed: 12,
        max_depth: Some(2),
    };
    let got = average(&case.run(), |_, _| true);
    let d0 = -w_v;
    let n = 1_000_000;
    let mut rng = srtf::sampling::Stream::new(77, 1, 2);
    let mut want = [0.0; 3];
    let mut se = [0.0; 3];
    for c in 0..3 {
        let (s, a) = (SIGMA[c] as f64, ALBEDO[c] as f64);
        let (mut sum, mut sum2) = (0.0, 0.0);
        for _ in 0..n {
            let depth1 = -(1.0 - rng.next()).ln() / s * w_v.z;
            let w = srtf::sampling::uniform_sphere(rng.next2());
            let depth2 = depth1 - (-(1.0 - rng.next()).ln() / s) * w.z;
            let v = if depth2 < 0.0 {
                0.0
            } else {
                a * a * 4.0 * PI * hg(d0.dot(w), g) * hg(w.dot(w_l), g) * (-s * depth2 / w_l.z).exp()
            };
            sum += v;
            sum2 += v * v;
        }
        let m = sum / n as f64;
        want[c] = single_scattering(a, s, f64::INFINITY, g, w_l, w_v) + m;
        se[c] = ((sum2 / n as f64 - m * m) / (n - 1) as f64).sqrt();
    }
    // Both are Monte Carlo: the allowance is 4 standard errors of the difference.
    let combined = (got.0, std::array::from_fn(|c| (got.1[c] * got.1[c] + se[c] * se[c]).sqrt()));
    assert_mean("double scattering", combined, want);
}

#[test]
fn g_scene_documents_end_to_end() {
    use srtf::reference::render;
    use srtf::scene::Scene;
    // A homogeneous preset, directions in the world frame (+Y up): single
    // scattering depends only on mu = world Y and the angle between them.
    let doc = r#"{
        "version": 1,
        "material": {"preset": {"name": "homogeneous", "material": "skin1", "g": 0.4, "dims": [4, 4, 4], "voxel_size_mm": 0.1}},
        "core": "absorber",
        "object": {"type": "slab"},
        "lights": [{"type": "directional", "direction": [0.5, 1.0, 0.3], "irradiance": [1.0, 2.0, 0.5]}],
        "camera": {"type": "orthographic", "direction": [-0.2, 1.0, 0.6]},
        "render": {"spp": 4096, "seed": 13, "max_depth": 1}
    }"#;
    let scene = Scene::from_json(doc).unwrap();
    let out = render(&scene).unwrap();
    assert_eq!((out.mean.width, out.mean.height), (4, 4), "default image size is nx x ny");
    let vol = scene.build_volume().unwrap();
    let (v, e) = (vol.voxel(0, 0, 0), [1.0, 2.0, 0.5]);
    let to_slab = |w: [f64; 3]| srtf::scene::world_to_slab(DVec3::from_array(w).normalize());
    let (w_l, w_v) = (to_slab([0.5, 1.0, 0.3]), to_slab([-0.2, 1.0, 0.6]));
    let want: [f64; 3] =
        std::array::from_fn(|c| e[c] * single_scattering(v.albedo[c] as f64, v.sigma_t[c] as f64, 0.4, 0.4, w_l, w_v));
    assert_mean("scene single scattering", average(&out, |_, _| true), want);

    // A volume file, relative to the document, whose top layer is empty for
    // volume y < 0.4 mm (j < 4), seen 60 degrees off normal tilted towards
    // world -Z (= volume +y): checks the y <-> -Z mapping and that row 0 is
    // the largest y.
    let dir = tempfile::tempdir().unwrap();
    let mut vol = BaseVolume::filled([2, 8, 4], 0.1, voxel(SIGMA, [0.0; 3], 0.0));
    for j in 0..4 {
        for i in 0..2 {
            vol.set(i, j, 3, Voxel::EMPTY);
        }
    }
    srtf::volume::format::save(&vol, Some("oracle"), &dir.path().join("steps.vol")).unwrap();
    let (s60, c60) = (60f64.to_radians().sin(), 60f64.to_radians().cos());
    let doc = format!(
        r#"{{"version": 1, "material": {{"file": "steps.vol"}}, "core": "absorber", "object": {{"type": "slab"}},
            "lights": [{{"type": "diffuse_below", "radiance": [1, 1, 1]}}],
            "camera": {{"type": "orthographic", "direction": [0, {c60}, {}]}},
            "image": {{"width": 1, "height": 8}}, "render": {{"spp": 4096, "seed": 14}}}}"#,
        -s60
    );
    std::fs::write(dir.path().join("scene.json"), doc).unwrap();
    let scene = Scene::load(&dir.path().join("scene.json")).unwrap();
    let out = render(&scene).unwrap();
    for row in 0..8 {
        let j = 7 - row;
        let want = chord_transmittance(j, 8, 0.8, 0.1, 3, s60 / c60, c60, |y| y >= 0.4);
        assert_mean_k(&format!("scene file row {row} (y index {j})"), average(&out, |_, r| r == row), want, K_PIXEL);
    }
}
