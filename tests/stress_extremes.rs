//! Numerical stability at extreme parameters, stage by stage: the dipole
//! over twelve orders of magnitude of its coefficients, Henyey-Greenstein
//! at |g| -> 1, the shell transport on opaque, transparent, absorbing and
//! strongly forward/backward scattering volumes and at grazing directions,
//! compression of all-zero tables and of tables scaled by 1e+-30, the core
//! radiance of extreme cores, SH projection of a near-delta environment,
//! and image encoding at extreme exposures.
//!
//! Each check asserts the values a limit implies (an exact limit where the
//! physics gives one, otherwise finite, non-negative and within the bounds
//! of energy conservation), never only "did not panic".

use glam::DVec3;
use srtf::compress::{Options, compress};
use srtf::core::dipole::Dipole;
use srtf::envmap::{EnvSettings, WindowSpec};
use srtf::image_io::Image;
use srtf::phase::{hg, invert_hg_cos, sample_hg_cos};
use srtf::scene::HomogeneousCore;
use srtf::transport::material::Tables;
use srtf::transport::{Precompute, Settings};
use srtf::volume::{BaseVolume, Voxel};
use std::sync::atomic::AtomicBool;

const MAGNITUDES: [f64; 7] = [0.0, 1e-9, 1e-4, 1.0, 1e2, 1e4, 1e6];

#[test]
fn dipole_stays_finite_and_conserves_energy_at_extremes() {
    for &s in &MAGNITUDES {
        for &a in &MAGNITUDES {
            for eta in [1.0, 1.33, 2.5] {
                let d = Dipole::new(s, a, eta).unwrap();
                let total = d.total();
                let ctx = format!("sigma_s' {s:e}, sigma_a {a:e}, eta {eta}");
                assert!(total.is_finite() && (0.0..=1.0 + 1e-12).contains(&total), "{ctx}: R_d,tot {total}");
                if s > 0.0 && a == 0.0 {
                    // No absorption: everything that enters comes back out.
                    assert!((total - 1.0).abs() < 1e-12, "{ctx}: lossless R_d,tot {total}");
                }
                if s == 0.0 {
                    assert_eq!(total, 0.0, "{ctx}: nothing scatters, nothing returns");
                }
                let mut last_within = 0.0;
                for r in [0.0, 1e-12, 1e-6, 1e-3, 1.0, 1e3, 1e9] {
                    let rd = d.rd(r);
                    let within = d.within(r);
                    let tail = d.tail(r);
                    assert!(rd.is_finite() && rd >= 0.0, "{ctx}: R_d({r:e}) = {rd}");
                    assert!(within.is_finite() && tail.is_finite(), "{ctx}, r {r:e}: {within} {tail}");
                    assert!(within >= last_within - 1e-15, "{ctx}: the integral to r grows with r");
                    assert!(
                        (within + tail - total).abs() <= 1e-9 * total.max(1e-300) + 1e-300,
                        "{ctx}, r {r:e}: within {within} + tail {tail} != total {total}"
                    );
                    last_within = within;
                }
            }
        }
    }
    // Bad coefficients are refused, not propagated.
    for (s, a) in [(f64::NAN, 1.0), (1.0, f64::INFINITY), (-1.0, 1.0), (1.0, -1e-300)] {
        assert!(Dipole::new(s, a, 1.0).is_err(), "{s} {a}");
    }
}

#[test]
fn henyey_greenstein_at_extreme_asymmetry() {
    for g in [-0.9999, -0.99, -0.5, 0.0, 0.5, 0.99, 0.9999] {
        // Normalisation on the sphere, by a midpoint rule in u = cos theta
        // refined where the lobe is (the peak's width is about 1 - |g|).
        let n = 200_000;
        let mut integral = 0.0;
        for i in 0..n {
            // Points crowded towards both ends of [-1, 1]: u = -cos(pi t).
            let t = (i as f64 + 0.5) / n as f64;
            let u = -(std::f64::consts::PI * t).cos();
            let du = std::f64::consts::PI * (std::f64::consts::PI * t).sin() / n as f64;
            let p = hg(u, g);
            assert!(p.is_finite() && p > 0.0, "g {g}: p({u}) = {p}");
            integral += 2.0 * std::f64::consts::PI * p * du;
        }
        assert!((integral - 1.0).abs() < 2e-3, "g {g}: the phase function integrates to {integral}");
        // Sampling: in range, inverts, and its mean cosine is g.
        let m = 100_000;
        let (mut sum, mut sum2) = (0.0, 0.0);
        for i in 0..m {
            let u = (i as f64 + 0.5) / m as f64;
            let c = sample_hg_cos(g, u);
            assert!((-1.0..=1.0).contains(&c), "g {g}: cos {c}");
            let back = invert_hg_cos(g, c);
            assert!((back - u).abs() < 1e-6 || g.abs() > 0.999, "g {g}: invert({c}) = {back}, not {u}");
            sum += c;
            sum2 += c * c;
        }
        let mean = sum / m as f64;
        let se = ((sum2 / m as f64 - mean * mean) / m as f64).sqrt();
        assert!((mean - g).abs() < 5.0 * se + 1e-4, "g {g}: mean cosine {mean} (se {se})");
    }
}

fn small(view_n: usize, photons: u64) -> Settings {
    Settings {
        texels: [4, 4],
        view_n,
        light_n: view_n,
        photons,
        light_group: view_n * view_n,
        batches: 2,
        direct_samples: 2,
        seed: 11,
        max_order: 0,
        // The unbiased estimator: these tolerances are set by its reported errors.
        estimator: srtf::transport::Estimator::Photon,
        gather: Default::default(),
    }
}

fn slab(sigma_t: f32, albedo: f32, g: f32) -> BaseVolume {
    BaseVolume::filled([4, 4, 2], 0.1, Voxel { sigma_t: [sigma_t; 3], albedo: [albedo; 3], g })
}

fn run(vol: &BaseVolume, s: Settings) -> Tables {
    vol.validate().unwrap();
    Precompute::new(vol, s).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap()
}

fn all_finite_non_negative(t: &Tables, ctx: &str) {
    for (name, v) in [
        ("f_shell", &t.f_shell),
        ("f_shell_se", &t.f_shell_se),
        ("f_core", &t.f_core),
        ("f_core_se", &t.f_core_se),
        ("f_irra", &t.f_irra),
        ("f_irra_se", &t.f_irra_se),
        ("f_back", &t.f_back),
        ("f_back_se", &t.f_back_se),
    ] {
        assert!(!v.is_empty(), "{ctx}: {name} is empty");
        if let Some(x) = v.iter().find(|x| !x.is_finite() || **x < 0.0) {
            panic!("{ctx}: {name} holds {x}");
        }
    }
}

fn max(v: &[f32]) -> f32 {
    v.iter().copied().fold(0.0, f32::max)
}

#[test]
fn shell_transport_at_extreme_media() {
    let hemi = srtf::hemisphere::Hemisphere::new(8);
    let mu_min = hemi.directions().iter().map(|d| d.z).fold(1.0, f64::min);
    assert!(mu_min < 0.02, "8 x 8 reaches grazing directions (mu {mu_min})");

    // Opaque black: sigma_t 1e4 / mm (2000 mean free paths), albedo 0.
    let t = run(&slab(1e4, 0.0, 0.0), small(8, 20));
    all_finite_non_negative(&t, "opaque black");
    assert_eq!(max(&t.f_shell), 0.0, "nothing scatters");
    // Transmittance walks stop once the optical depth passes 50 (documented in
    // `transport::march`), leaving at most e^-50 = 2e-22 where the exact value is 0.
    assert!(max(&t.f_irra) < 2e-22, "nothing gets through 2000 mean free paths: {}", max(&t.f_irra));
    assert!(max(&t.f_core) < 2e-22, "f_core {}", max(&t.f_core));

    // Transparent: sigma_t 1e-6 / mm. The irradiance at the bottom is
    // mu_l exp(-sigma_t d / mu_l) (PHYSICS.md's pure-absorber oracle; the
    // scattered part is of order 1e-7), and the shell scatters next to nothing.
    let t = run(&slab(1e-6, 0.5, 0.0), small(8, 20));
    all_finite_non_negative(&t, "transparent");
    let n_t = 16;
    for (l, d) in hemi.directions().iter().enumerate() {
        for tex in 0..n_t {
            for c in 0..3 {
                let f = t.f_irra[(l * n_t + tex) * 3 + c] as f64;
                let want = d.z * (-1e-6 * 0.2 / d.z).exp();
                assert!((f - want).abs() < 2e-6 * want, "light {l} (mu {}): f_irra {f}, want {want}", d.z);
            }
        }
    }
    assert!(max(&t.f_shell) < 1e-4, "transparent shell scatters {}", max(&t.f_shell));

    // Strong forward and backward scattering, nearly lossless, 10 mean free paths.
    for g in [0.999f32, -0.999] {
        let t = run(&slab(50.0, 0.999, g), small(4, 100));
        all_finite_non_negative(&t, &format!("g {g}"));
        assert!(max(&t.f_shell) > 0.0, "g {g}: the shell scatters");
    }

    // A white slab of 100 mean free paths (sigma_t 500 / mm, albedo 1): the
    // white furnace deep in the diffusion regime, where walks are long (about
    // 250 collisions per photon, a few far longer) and the transmitted part
    // is a rare event. The reflected flux (the cosine-weighted integral of
    // f_shell over 12 x 12 views) plus the transmitted flux (f_irra) is the
    // incident flux mu_l: R + T = 1. Eight seeds give the standard error
    // (measured: 8.7 % over 8 seeds of 400 photons, 5 % over 6 of 1000: the
    // collision estimator is heavy-tailed in a lossless medium).
    let (views, lights) = (srtf::hemisphere::Hemisphere::new(12), srtf::hemisphere::Hemisphere::new(1));
    let mut totals = Vec::new();
    for seed in 0..8 {
        let settings = Settings { texels: [1, 1], light_n: 1, light_group: 1, photons: 1000, seed, ..small(12, 0) };
        let t = run(&slab(500.0, 1.0, 0.0), settings);
        all_finite_non_negative(&t, "white, 100 mfp");
        let mu_l = lights.direction(0).z;
        let reflected: f64 = (0..views.count())
            .map(|v| t.f_shell[t.shell_index(0, v, 0, 0)] as f64 * views.direction(v).z * views.weight(v))
            .sum();
        totals.push((reflected + t.f_irra[0] as f64) / mu_l);
    }
    let n = totals.len() as f64;
    let mean = totals.iter().sum::<f64>() / n;
    let se = (totals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt();
    eprintln!("white slab of 100 mean free paths: R + T = {mean:.4} +- {se:.4} over 8 seeds");
    // 4 standard errors plus the 12 x 12 quadrature error (about 0.4 %, transport_oracles).
    assert!((mean - 1.0).abs() < 4.0 * se + 0.004, "R + T = {mean} +- {se}");
    assert!(se < 0.08, "se {se}");
}

#[test]
fn compression_of_degenerate_and_rescaled_tables() {
    // All-zero tables (an opaque black volume, its e^-50 remainders cleared).
    let mut zero = run(&slab(1e4, 0.0, 0.0), small(4, 10));
    for v in [&mut zero.f_shell, &mut zero.f_shell_se, &mut zero.f_core, &mut zero.f_core_se] {
        v.iter_mut().for_each(|x| *x = 0.0);
    }
    for v in [&mut zero.f_irra, &mut zero.f_irra_se, &mut zero.f_back, &mut zero.f_back_se] {
        v.iter_mut().for_each(|x| *x = 0.0);
    }
    let c = compress(&zero, None, &Options::default()).unwrap();
    for (name, a) in [("local", &c.report.local), ("env", &c.report.env), ("core", &c.report.core)] {
        assert!(a.rel_rms.is_finite() && a.rel_rms == 0.0, "{name}: all-zero tables, rel RMS {}", a.rel_rms);
    }
    let f = c.eval_local(3, DVec3::new(0.2, 0.1, 0.97).normalize(), DVec3::new(-0.3, 0.2, 0.93).normalize());
    assert_eq!(f, [0.0; 3], "an all-zero table evaluates to zero");

    // Scale invariance: the same table times 1e30 and 1e-30 compresses to the same relative error.
    let base = run(&slab(20.0, 0.9, 0.3), small(4, 50));
    let reference = compress(&base, None, &Options::default()).unwrap().report.local.rel_rms;
    for k in [1e30f32, 1e-30] {
        let mut t = base.clone();
        for v in [&mut t.f_shell, &mut t.f_shell_se, &mut t.f_core, &mut t.f_core_se] {
            v.iter_mut().for_each(|x| *x *= k);
        }
        let c = compress(&t, None, &Options::default()).unwrap();
        let r = c.report.local.rel_rms;
        assert!(r.is_finite() && (r - reference).abs() < 0.05 * reference + 1e-6, "scale {k:e}: {r} vs {reference}");
        let f = c.eval_local(5, DVec3::Z, DVec3::new(0.3, 0.0, 0.95).normalize());
        assert!(f.iter().all(|x| x.is_finite()), "scale {k:e}: {f:?}");
    }
}

#[test]
fn core_radiance_of_extreme_cores() {
    let tables = run(&slab(20.0, 0.9, 0.0), small(4, 50));
    let (mesh, _) = srtf::mesh::builtin::uv_sphere(5.0, 6, 12).unwrap();
    let mut settings = srtf::object::ObjectSettings::default();
    settings.core.max_samples = 4000;
    let cores = [
        ("no scattering", HomogeneousCore { sigma_s: [0.0; 3], sigma_a: [1.0; 3], g: 0.0 }),
        ("huge absorption", HomogeneousCore { sigma_s: [1.0; 3], sigma_a: [1e6; 3], g: 0.0 }),
        ("huge scattering", HomogeneousCore { sigma_s: [1e5; 3], sigma_a: [1e-3; 3], g: 0.0 }),
        ("lossless", HomogeneousCore { sigma_s: [1.0; 3], sigma_a: [0.0; 3], g: 0.9 }),
        ("nearly transparent", HomogeneousCore { sigma_s: [1e-8; 3], sigma_a: [1e-8; 3], g: 0.0 }),
    ];
    let mut lit = Vec::new();
    for (name, core) in cores {
        let o = srtf::object::ObjectAsset::precompute(
            mesh.clone(),
            &tables,
            "stress",
            &core,
            &settings,
            &|_| {},
            &AtomicBool::new(false),
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        let vals = &o.core_radiance;
        assert!(!vals.is_empty());
        assert!(vals.iter().all(|x| x.is_finite()), "{name}: L_c finite");
        // The DC coefficient (k = 0) of the red channel, per vertex: `[vertex][k][c]`.
        let per_vertex = o.core_bands() * o.core_bands() * 3;
        let dc: f64 = vals.chunks(per_vertex).map(|v| v[0] as f64).sum::<f64>() / o.mesh.positions.len() as f64;
        if name == "no scattering" {
            assert!(vals.iter().all(|x| *x == 0.0), "{name}: no scattering core returns nothing");
        }
        if name == "nearly transparent" {
            // z_r = 5e7 mm on a 5 mm sphere: the classical R_d is about
            // 1e-17 / mm^2 over the whole object; the diffuse-incidence kernel
            // (the default for scattered light) adds sources near the surface,
            // of weight sigma_t' = 2e-8 / mm, so L_c is of order 1e-8 or less
            // (measured 2.2e-9), against 1.9e-3 before the spacing cap.
            assert!(vals.iter().all(|x| x.abs() < 1e-6), "{name}: L_c up to {}", max(vals));
        }
        lit.push((name, dc));
    }
    eprintln!("mean L_c DC coefficient per core: {lit:?}");
    let get = |n: &str| lit.iter().find(|(m, _)| *m == n).unwrap().1;
    assert!(get("lossless") > get("huge absorption"), "a lossless core returns more light than an absorbing one");
    assert!(get("huge absorption").abs() < 1e-3 * get("lossless"), "sigma_a 1e6 returns almost nothing");
}

#[test]
fn environment_projection_of_a_near_delta_and_extreme_exposures() {
    // One pixel at 1e30 in an otherwise black map: every coefficient finite,
    // and the DC term is the pixel's solid angle times its radiance / (2 sqrt pi).
    let (w, h) = (64, 32);
    let mut img = Image::filled(w, h, [0.0; 3]);
    img.data[10 * w + 20] = [1e30, 1e30, 1e30];
    for window in [WindowSpec::None, WindowSpec::Sinc4] {
        let sh = srtf::envmap::project(&img, &EnvSettings { bands: 8, window, yaw_deg: 0.0 }).unwrap();
        for c in 0..3 {
            assert!(sh.coeffs[c].iter().all(|x| x.is_finite()), "{window:?}: {:?}", sh.coeffs[c]);
        }
        let theta = (10.5 / h as f64) * std::f64::consts::PI;
        let omega = theta.sin() * (std::f64::consts::PI / h as f64) * (std::f64::consts::TAU / w as f64);
        let dc = 1e30 * omega * 0.5 / std::f64::consts::PI.sqrt();
        assert!((sh.coeffs[0][0] / dc - 1.0).abs() < 0.02, "{window:?}: DC {} vs {dc}", sh.coeffs[0][0]);
    }
    // Tone mapping and encoding at extreme exposures and values.
    let mut img = Image::filled(8, 4, [1.0; 3]);
    img.data[0] = [1e30, 0.0, 1e-30];
    img.data[1] = [f32::MAX, f32::MIN_POSITIVE, 0.0];
    for exposure in [-100.0, -20.0, 0.0, 20.0, 100.0] {
        let png = srtf::image_io::encode_png(&img, exposure).unwrap();
        let back = image::load_from_memory(&png).unwrap().to_rgb8();
        let p = back.get_pixel(3, 3).0;
        if exposure <= -20.0 {
            assert_eq!(p, [0, 0, 0], "exposure {exposure}: 1.0 is black");
        }
        if exposure >= 20.0 {
            assert_eq!(p, [255, 255, 255], "exposure {exposure}: 1.0 is white");
        }
        let exr = srtf::image_io::encode_exr(&img, exposure.clamp(-20.0, 20.0)).unwrap();
        assert!(exr.len() > 100);
    }
    assert_eq!(srtf::image_io::tone_map(f32::INFINITY, 0.0), 255);
    assert_eq!(srtf::image_io::tone_map(0.0, 100.0), 0);
}
