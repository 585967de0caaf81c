//! The shell transport precompute against the exact oracles of PHYSICS.md.
//! Fixed seeds; every statistical tolerance is a stated multiple of the
//! standard error the estimator reports.

use srtf::hemisphere::{Edge, Hemisphere, Taps};
use srtf::stats::{ZStats, max_z_bound};
use srtf::transport::material::Tables;
use srtf::transport::{Estimator, Precompute, Settings};
use srtf::volume::{BaseVolume, Voxel};
use std::sync::atomic::AtomicBool;

mod transport_common;
use transport_common::{run, single_scattering, slab};

/// Small settings of the photon estimator (the unbiased one, whose reported
/// errors set these tests' tolerances).
fn small(view_n: usize, light_n: usize, photons: u64) -> Settings {
    transport_common::small(Estimator::Photon, view_n, light_n, photons)
}

#[test]
fn pure_absorber_is_exact() {
    // alpha = 0: f_shell = 0; f_irra = mu_l exp(-sigma d / mu_l); f_core = exp(-sigma d / mu_v).
    let sigma = [0.5f32, 1.0, 2.0];
    let d = 4.0 * 0.25;
    let vol = slab(4, 0.25, sigma, [0.0; 3], 0.3);
    for estimator in [Estimator::Photon, Estimator::Gather] {
        let s = Settings { texels: [2, 2], estimator, ..small(3, 3, 64) };
        let t = run(&vol, s);
        assert!(t.f_shell.iter().all(|&x| x == 0.0));
        let h = Hemisphere::new(3);
        for l in 0..h.count() {
            let mu = h.direction(l).z;
            for tx in 0..4 {
                for c in 0..3 {
                    let want = mu * (-(sigma[c] as f64) * d / mu).exp();
                    let got = t.f_irra[(l * 4 + tx) * 3 + c] as f64;
                    // f32 storage: relative 1e-6.
                    assert!((got - want).abs() <= 1e-6 * want + 1e-12, "l={l} c={c} {got} {want}");
                }
            }
        }
        for v in 0..h.count() {
            let mu = h.direction(v).z;
            for c in 0..3 {
                let want = (-(sigma[c] as f64) * d / mu).exp();
                let got = t.f_core[v * 12 + c] as f64;
                assert!((got - want).abs() <= 1e-6 * want + 1e-12, "v={v} {got} {want}");
            }
        }
        assert!(t.f_back.iter().all(|&x| x == 0.0));
    }
}

#[test]
fn single_scattering_matches_the_closed_form() {
    // f_shell = alpha p(w_v, -w_l) mu_l / (mu_l + mu_v) (1 - exp(-sigma d (1/mu_l + 1/mu_v))).
    let (sigma, alpha, g, d) = ([1.0f32, 2.0, 4.0], [0.9f32, 0.6, 0.3], 0.6f32, 0.5);
    let vol = slab(2, 0.25, sigma, alpha, g);
    for light_group in [1, 4] {
        let s = Settings { max_order: 1, texels: [4, 4], batches: 32, light_group, ..small(3, 2, 80_000) };
        let t = run(&vol, s.clone());
        let (hv, hl) = (Hemisphere::new(3), Hemisphere::new(2));
        let (mut a, mut sa, mut b) = (vec![], vec![], vec![]);
        let (mut a0, mut sa0, mut b0) = (vec![], vec![], vec![]);
        for l in 0..hl.count() {
            let wl = hl.direction(l);
            for v in 0..hv.count() {
                let wv = hv.direction(v);
                for c in 0..3 {
                    let want = single_scattering(wl, wv, sigma[c] as f64, alpha[c] as f64, g as f64, d);
                    for tx in 0..16 {
                        let i = t.shell_index(l, v, tx, c);
                        a.push(t.f_shell[i] as f64);
                        sa.push(t.f_shell_se[i] as f64);
                        b.push(want);
                        if v == 4 && c == 0 {
                            a0.push(t.f_shell[i] as f64);
                            sa0.push(t.f_shell_se[i] as f64);
                            b0.push(want);
                        }
                    }
                }
            }
        }
        // Entries of one light share photons (across views and channels), so
        // only max |z| is taken over all of them: the Sidak bound at 1 % is
        // conservative for positively correlated entries.
        let z = ZStats::compare(&a, &sa, &b, &vec![0.0; b.len()]);
        assert!(z.max_abs_z < max_z_bound(z.dof, 0.01), "group {light_group}: {z:?}");
        // Texels and lights are independent: chi-square over them for one view
        // and channel stays within 4 sigma of its mean (32 batches per estimate).
        let z0 = ZStats::compare(&a0, &sa0, &b0, &vec![0.0; b0.len()]);
        assert!(z0.chi2_sigma().abs() < 4.0, "group {light_group}: {z0:?} {}", z0.chi2_sigma());
    }
}

#[test]
fn white_furnace_conserves_energy() {
    // alpha = 1, flat top, d = 2 mfp, g = 0.5: the reflected flux, integrated
    // over the tabulated view directions with the hemisphere's quadrature,
    // plus the mean f_irra equals mu_l. Six independent seeds give the
    // standard error of R + T (entries of one run are correlated).
    let vol = slab(4, 0.5, [1.0; 3], [1.0; 3], 0.5);
    let hv = Hemisphere::new(16);
    let mut sums = vec![];
    let mut mu_l = 0.0;
    for seed in 0..6 {
        let t = run(&vol, Settings { seed, ..small(16, 1, 3000) });
        mu_l = Hemisphere::new(1).direction(0).z;
        let r: f64 = (0..hv.count())
            .map(|v| t.f_shell[t.shell_index(0, v, 0, 1)] as f64 * hv.direction(v).z * hv.weight(v))
            .sum();
        sums.push(r + t.f_irra[1] as f64);
    }
    let n = sums.len() as f64;
    let mean = sums.iter().sum::<f64>() / n;
    let se = (sums.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0) / n).sqrt();
    // Quadrature error of the 16x16 midpoint rule on a smooth lobe: about
    // 0.15 % of R (hemisphere tests) ~ 5e-4; allow 4 se plus that.
    assert!((mean - mu_l).abs() < 4.0 * se + 1e-3, "R+T = {mean} +- {se}, mu_l = {mu_l}");
    assert!(se < 5e-3, "se {se}");
}

#[test]
fn spatially_averaged_f_shell_is_reciprocal() {
    // <f_shell>(w_v, w_l) / mu_l = <f_shell>(w_l, w_v) / mu_v on a heterogeneous
    // volume with mesostructure (reciprocal HG phase functions).
    let mut vol =
        BaseVolume::filled([4, 4, 3], 0.2, Voxel { sigma_t: [3.0, 5.0, 8.0], albedo: [0.95, 0.8, 0.6], g: 0.4 });
    for i in 0..4 {
        for j in 0..4 {
            if (i + j) % 3 == 0 {
                vol.set(i, j, 2, Voxel::EMPTY);
            }
            if i == j {
                vol.set(i, j, 1, Voxel { sigma_t: [10.0, 1.0, 2.0], albedo: [0.5, 0.99, 0.7], g: -0.3 });
            }
        }
    }
    for light_group in [1, 9] {
        let t = run(&vol, Settings { batches: 32, light_group, ..small(3, 3, 10_000) });
        let h = Hemisphere::new(3);
        let (mut a, mut sa, mut b, mut sb) = (vec![], vec![], vec![], vec![]);
        for l in 0..h.count() {
            for v in 0..l {
                let (mul, muv) = (h.direction(l).z, h.direction(v).z);
                for c in 0..3 {
                    let i = t.shell_index(l, v, 0, c);
                    let j = t.shell_index(v, l, 0, c);
                    a.push(t.f_shell[i] as f64 / mul);
                    sa.push(t.f_shell_se[i] as f64 / mul);
                    b.push(t.f_shell[j] as f64 / muv);
                    sb.push(t.f_shell_se[j] as f64 / muv);
                }
            }
        }
        // Entries of one light unit share photons, so max |z| (Sidak at 1 %,
        // conservative under positive correlation) rather than a chi-square.
        let z = ZStats::compare(&a, &sa, &b, &sb);
        assert!(z.max_abs_z < max_z_bound(z.dof, 0.01), "group {light_group}: {z:?}");
        // And not vacuous: the values are well resolved, and without the
        // 1/mu factors (a wrong reciprocity) the same test fails.
        let (ma, msa) = (a.iter().sum::<f64>(), sa.iter().sum::<f64>());
        assert!(ma > 20.0 * msa, "{ma} {msa}");
        let (mut ra, mut rsa, mut rb, mut rsb) = (vec![], vec![], vec![], vec![]);
        let mut k = 0;
        for l in 0..h.count() {
            for v in 0..l {
                let (mul, muv) = (h.direction(l).z, h.direction(v).z);
                for _ in 0..3 {
                    ra.push(a[k] * mul);
                    rsa.push(sa[k] * mul);
                    rb.push(b[k] * muv);
                    rsb.push(sb[k] * muv);
                    k += 1;
                }
            }
        }
        let wrong = ZStats::compare(&ra, &rsa, &rb, &rsb);
        assert!(wrong.max_abs_z > max_z_bound(wrong.dof, 0.01), "{wrong:?}");
    }
}

#[test]
fn deterministic_whatever_the_thread_count() {
    let vol = slab(3, 0.3, [2.0, 3.0, 4.0], [0.9; 3], 0.2);
    for estimator in [Estimator::Photon, Estimator::Gather] {
        let s = Settings { texels: [3, 2], estimator, ..small(2, 2, 400) };
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| run(&vol, s.clone()));
        let two = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(|| run(&vol, s.clone()));
        assert_eq!(one, two, "{estimator:?}");
        let other = run(&vol, Settings { seed: 8, ..s });
        assert_ne!(one.f_shell, other.f_shell, "{estimator:?}");
    }
}

#[test]
fn material_file_round_trips_and_refuses_corruption() {
    let vol = slab(2, 0.3, [2.0; 3], [0.8; 3], 0.0);
    let t = run(&vol, Settings { texels: [2, 2], ..small(2, 2, 100) });
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.srtfmat");
    let id = t.save(Some("abc"), &p).unwrap();
    let (back, header, id2) = Tables::load(&p).unwrap();
    assert_eq!(back, t);
    assert_eq!(id, id2);
    assert_eq!(header.volume_id.as_deref(), Some("abc"));
    let mut bytes = std::fs::read(&p).unwrap();
    let n = bytes.len();
    bytes[n - 100] ^= 0x40;
    assert!(Tables::decode(&bytes).unwrap_err().to_string().contains("checksum"));
    assert!(Tables::decode(&bytes[..n / 2]).unwrap_err().to_string().contains("truncated"));
    // Version 2 carries the unscattered part of f_irra (a clear 0.3 mm slab
    // of sigma_t 2 at the pole: Beer-Lambert), version 1 does not: it still
    // loads, and the split core kernel refuses it by name.
    let direct = t.f_irra_direct.as_ref().expect("a precompute records the unscattered part");
    assert!(direct.iter().zip(&t.f_irra).all(|(d, e)| *d >= 0.0 && d <= e));
    let old = Tables { f_irra_direct: None, ..t.clone() };
    let bytes = old.encode(None);
    assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), 1, "written as version 1");
    let (back, _, _) = Tables::decode(&bytes).unwrap();
    assert_eq!(back, old);
    let core = srtf::core::slab::SlabCore::new(
        &srtf::scene::HomogeneousCore::measured("skin1", 0.0).unwrap(),
        [2, 2],
        back.tile_mm,
        1e-3,
        1e3,
    )
    .unwrap();
    use srtf::core::slab::{CoreKernel, Series, predict};
    let err = predict(&back, &core, 0, 0, Series::None, CoreKernel::Split).unwrap_err();
    assert!(err.to_string().contains("version-1"), "{err}");
    assert!(predict(&back, &core, 0, 0, Series::None, CoreKernel::Classical).is_ok());
}

#[test]
fn bilinear_lookup_error_of_the_parameterisation() {
    // The single-scattering closed form of a homogeneous slab (g = 0.3,
    // 2 mfp), sampled at the grid's directions and interpolated bilinearly
    // (and piecewise linearly) in both the view and the light direction, against the exact value at
    // off-grid directions from the pole to mu = 0.05. No Monte Carlo: this
    // is the interpolation error of the tables alone.
    let f = |wv: glam::DVec3, wl: glam::DVec3| single_scattering(wl, wv, 1.0, 0.9, 0.3, 2.0);
    let dir = |mu: f64, phi: f64| {
        let s = (1.0 - mu * mu).sqrt();
        glam::DVec3::new(s * phi.cos(), s * phi.sin(), mu)
    };
    let mut rel_rms = vec![];
    let mut linear = vec![];
    for (n, taps) in [8, 16].into_iter().flat_map(|n| [(n, Taps::Bilinear), (n, Taps::Linear)]) {
        let h = Hemisphere::new(n);
        let table: Vec<Vec<f64>> =
            (0..h.count()).map(|l| (0..h.count()).map(|v| f(h.direction(v), h.direction(l))).collect()).collect();
        let (mut num, mut den) = (0.0, 0.0);
        let (mut pole, mut horizon) = (0.0f64, 0.0f64);
        for i in 0..24 {
            for j in 0..24 {
                let (mv, ml) = (0.05 + 0.95 * (i as f64 + 0.37) / 24.0, 0.05 + 0.95 * (j as f64 + 0.61) / 24.0);
                let (wv, wl) = (dir(mv, 0.7 * i as f64), dir(ml, 2.9 + 1.3 * j as f64));
                let exact = f(wv, wl);
                let mut got = 0.0;
                for (ls, lw) in h.lookup_taps(wl, Edge::Zero, taps) {
                    for (vs, vw) in h.lookup_taps(wv, Edge::Linear, taps) {
                        got += lw * vw * table[ls][vs];
                    }
                }
                num += (got - exact).powi(2);
                den += exact * exact;
                let rel = ((got - exact) / exact).abs();
                if mv > 0.9 && ml > 0.9 {
                    pole = pole.max(rel);
                }
                if ml < 0.2 {
                    horizon = horizon.max(rel);
                }
            }
        }
        let e = (num / den).sqrt();
        eprintln!(
            "n = {n}, {taps:?}: rel RMS {e:.4}, worst near the pole {pole:.4}, worst with the light near the horizon {horizon:.4}"
        );
        if taps == Taps::Bilinear {
            rel_rms.push((e, pole, horizon));
        } else {
            linear.push((e, pole, horizon));
        }
    }
    // Measured (warped grid, linear view edge, zero light edge): n = 8: rel
    // RMS 0.066, worst 0.052 near the pole, 0.32 with the light within 11
    // degrees of the horizon; n = 16: 0.011, 0.012, 0.049. The unwarped grid
    // with clamped views gave 0.19 / 0.034 / 0.75 at n = 8.
    assert!(rel_rms[0].0 < 0.07 && rel_rms[1].0 < rel_rms[0].0 / 4.0, "{rel_rms:?}");
    assert!(rel_rms[0].1 < 0.06 && rel_rms[0].2 < 0.35, "{rel_rms:?}");
    assert!(rel_rms[1].1 < 0.015 && rel_rms[1].2 < 0.06, "{rel_rms:?}");
    // The piecewise-linear lookup (three taps, the renderer's default) is as
    // accurate: measured n = 8: 0.0669 / 0.0513 / 0.326; n = 16: 0.0111 /
    // 0.0115 / 0.047. Bounds: within 5 % of bilinear on every figure (a
    // wrong diagonal or a dropped tap is off by far more).
    for (l, b) in linear.iter().zip(&rel_rms) {
        assert!(l.0 < 1.05 * b.0 && l.1 < 1.05 * b.1 && l.2 < 1.05 * b.2, "{linear:?} against {rel_rms:?}");
    }
}

/// Interpolation error of a table of `f(view, light)` sampled on the `n x n`
/// grid, read with the renderer's lookup (piecewise linear, zero light edge,
/// linear view edge) at directions off the nodes: (rel RMS and worst over
/// view and light down to `mu = 0.1`, worst at normal incidence for both,
/// worst with view or light or both at 80 degrees).
fn grid_interpolation_error(n: usize, f: &dyn Fn(glam::DVec3, glam::DVec3) -> f64) -> [f64; 4] {
    let dir = |mu: f64, phi: f64| {
        let s = (1.0f64 - mu * mu).max(0.0).sqrt();
        glam::DVec3::new(s * phi.cos(), s * phi.sin(), mu)
    };
    let h = Hemisphere::new(n);
    let table: Vec<Vec<f64>> =
        (0..h.count()).map(|l| (0..h.count()).map(|v| f(h.direction(v), h.direction(l))).collect()).collect();
    let look = |wv, wl| {
        let mut got = 0.0;
        for (ls, lw) in h.lookup_taps(wl, Edge::Zero, Taps::Linear) {
            for (vs, vw) in h.lookup_taps(wv, Edge::Linear, Taps::Linear) {
                got += lw * vw * table[ls][vs];
            }
        }
        got
    };
    let rel = |wv, wl| {
        let exact = f(wv, wl);
        (look(wv, wl) - exact) / exact
    };
    let (mut sq, mut worst) = (0.0, 0.0f64);
    let m = 40;
    for i in 0..m {
        for j in 0..m {
            // Offsets keep the points off the nodes.
            let (mv, ml) = (0.1 + 0.9 * (i as f64 + 0.37) / m as f64, 0.1 + 0.9 * (j as f64 + 0.61) / m as f64);
            let (wv, wl) = (dir(mv, 0.7 * i as f64), dir(ml, 2.9 + 1.3 * j as f64));
            let exact = f(wv, wl);
            let e = look(wv, wl) - exact;
            sq += (e * e) / (exact * exact);
            worst = worst.max((e / exact).abs());
        }
    }
    let (normal, mut at80) = (rel(glam::DVec3::Z, glam::DVec3::Z).abs(), 0.0f64);
    let c80 = 80f64.to_radians().cos();
    for k in 0..64 {
        let phi = 0.1 * k as f64;
        for (wv, wl) in
            [(glam::DVec3::Z, dir(c80, phi)), (dir(c80, phi), glam::DVec3::Z), (dir(c80, phi), dir(c80, phi + 3.0))]
        {
            at80 = at80.max(rel(wv, wl).abs());
        }
    }
    [(sq / (m * m) as f64).sqrt(), worst, normal, at80]
}

#[test]
fn interpolation_error_of_the_default_grid() {
    // The single-scattering closed form of a homogeneous slab (g = 0.3),
    // 2 mfp thick and 50 mfp thick (as good as semi-infinite), on the
    // default grid against the paper's 8 x 8. No Monte Carlo: the tables'
    // interpolation error alone, which is what a material's table has at
    // directions between its nodes.
    let n = srtf::transport::DEFAULT_DIRECTIONS;
    assert_eq!(Settings::default().view_n, n);
    assert_eq!(Settings::default().light_n, n);
    // Odd: the centre sample is the pole.
    let h = Hemisphere::new(n);
    assert!((h.direction(h.count() / 2) - glam::DVec3::Z).length() < 1e-12);
    for d in [2.0, 50.0] {
        let f = |wv: glam::DVec3, wl: glam::DVec3| single_scattering(wl, wv, 1.0, 0.9, 0.3, d);
        let def = grid_interpolation_error(n, &f);
        let paper = grid_interpolation_error(8, &f);
        eprintln!(
            "{d} mfp: {n}x{n} rel RMS {:.4}, worst {:.4}, normal incidence {:.2e}, 80 degrees {:.4}; 8x8 {:.4}, {:.4}, {:.4}, {:.4}",
            def[0], def[1], def[2], def[3], paper[0], paper[1], paper[2], paper[3]
        );
        // Normal incidence is a node: exact up to rounding. On 8 x 8 it is
        // read from the ring 18.8 degrees off (measured 6.5 % and 6.1 %).
        assert!(def[2] < 1e-9, "{def:?}");
        assert!(paper[2] > 0.05, "{paper:?}");
        // Measured at 9 x 9: rel RMS 0.0330, worst 0.148, 80 degrees 0.097
        // (both thicknesses alike); at 8 x 8: 0.0407, 0.200, 0.122. Bounds
        // 5 % above the measured figures, and below 8 x 8's on each.
        assert!(def[0] < 0.0347 && def[1] < 0.156 && def[3] < 0.102, "{def:?}");
        assert!(def[0] < paper[0] && def[1] < paper[1] && def[3] < paper[3], "{def:?} against {paper:?}");
    }
}

#[test]
fn checkpointed_units_resume_to_the_same_result() {
    let vol = slab(3, 0.3, [2.0, 3.0, 4.0], [0.9; 3], 0.2);
    let s = Settings { texels: [3, 2], light_group: 2, ..small(2, 2, 200) };
    let pre = Precompute::new(&vol, s.clone()).unwrap();
    let whole = pre.run(&|_| {}, &AtomicBool::new(false)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // A first run computes and saves every unit; deleting one unit's file
    // stands for a run killed before that unit finished.
    let first = pre.run_checkpointed(Some(dir.path()), &|_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(first, whole);
    let key = pre.key();
    let gone = srtf::transport::checkpoint::path(dir.path(), &key, 1);
    std::fs::remove_file(&gone).unwrap();
    let resumed = pre.run_checkpointed(Some(dir.path()), &|_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(resumed, whole);
    assert!(gone.exists());
    // A corrupt checkpoint is ignored (recomputed), never trusted.
    let p0 = srtf::transport::checkpoint::path(dir.path(), &key, 0);
    let mut bytes = std::fs::read(&p0).unwrap();
    let n = bytes.len();
    bytes[n - 40] ^= 1;
    std::fs::write(&p0, &bytes).unwrap();
    let expect = srtf::transport::checkpoint::Expect { lights: vec![0, 1], radiance_len: 4 * 6 * 3, down_len: 6 * 3 };
    assert!(srtf::transport::checkpoint::load(dir.path(), &key, 0, &expect).is_err());
    // A checkpoint of the core pass where a light group belongs, or with
    // other lengths, is refused too (and so recomputed, never assembled).
    let core = srtf::transport::checkpoint::path(dir.path(), &key, 2);
    std::fs::copy(&core, &p0).unwrap();
    assert!(srtf::transport::checkpoint::load(dir.path(), &key, 0, &expect).is_err());
    let short = srtf::transport::checkpoint::Expect { radiance_len: 3, ..expect.clone() };
    let p1 = srtf::transport::checkpoint::path(dir.path(), &key, 1);
    let e1 = srtf::transport::checkpoint::Expect { lights: vec![2, 3], ..short };
    assert!(srtf::transport::checkpoint::load(dir.path(), &key, 1, &e1).is_err());
    assert!(p1.exists());
    let again = pre.run_checkpointed(Some(dir.path()), &|_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(again, whole);
    // Other settings give another key: nothing is shared.
    let other = Precompute::new(&vol, Settings { seed: 99, ..s }).unwrap();
    assert_ne!(other.key(), key);
}

#[test]
fn progress_reaches_the_total_and_cancellation_stops_the_work() {
    let vol = slab(3, 0.3, [2.0, 3.0, 4.0], [0.9; 3], 0.2);
    for estimator in [Estimator::Photon, Estimator::Gather] {
        let s = Settings { texels: [2, 2], light_group: 2, estimator, ..small(2, 2, 64) };
        let pre = Precompute::new(&vol, s).unwrap();
        let last = std::sync::Mutex::new((0u64, 0u64));
        pre.run(
            &|p| {
                let mut l = last.lock().unwrap();
                assert!(p.done <= p.total);
                *l = (l.0.max(p.done), p.total);
            },
            &AtomicBool::new(false),
        )
        .unwrap();
        let (done, total) = *last.lock().unwrap();
        assert_eq!(done, total);
        assert_eq!(total, pre.total_batches());
        // A cancel flag set before (or while) the work runs ends it with Cancelled.
        let err = pre.run(&|_| {}, &AtomicBool::new(true)).unwrap_err();
        assert!(matches!(err, srtf::transport::TransportError::Cancelled), "{err}");
    }
}

#[test]
fn bad_settings_are_refused_with_the_field_named() {
    let vol = slab(2, 0.3, [2.0; 3], [0.8; 3], 0.0);
    for (s, field) in [
        (Settings { texels: [0, 4], ..small(2, 2, 100) }, "texels"),
        (Settings { view_n: 0, ..small(2, 2, 100) }, "view_n"),
        (Settings { batches: 1, ..small(2, 2, 100) }, "batches"),
        (Settings { light_group: 5, ..small(2, 2, 100) }, "light_group"),
    ] {
        let e = Precompute::new(&vol, s).err().expect("refused").to_string();
        assert!(e.contains(field), "{e}");
    }
    // An invalid volume is refused before any work.
    let mut bad = vol.clone();
    bad.albedo[0][1] = 2.0;
    assert!(Precompute::new(&bad, small(2, 2, 100)).err().unwrap().to_string().contains("albedo"));
}

/// Mean and standard error of independent values.
fn mean_se(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    (m, (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt())
}

#[test]
fn chromatic_white_furnace_per_light_with_shared_photons() {
    // alpha = 1 with a different sigma_t per channel (1, 2, 0.5 /mm over
    // 2 mm), nine oblique and normal lights sharing photons in one group:
    // for every light and channel, reflected flux plus f_irra = mu_l. This
    // exercises the channel MIS and the light-group MIS together.
    let vol = slab(4, 0.5, [1.0, 2.0, 0.5], [1.0; 3], 0.5);
    let (hv, hl) = (Hemisphere::new(12), Hemisphere::new(3));
    let mut per = vec![vec![]; 9 * 3];
    for seed in 0..6 {
        let t = run(&vol, Settings { seed, light_group: 9, ..small(12, 3, 600) });
        for l in 0..9 {
            for c in 0..3 {
                let r: f64 = (0..hv.count())
                    .map(|v| t.f_shell[t.shell_index(l, v, 0, c)] as f64 * hv.direction(v).z * hv.weight(v))
                    .sum();
                per[l * 3 + c].push(r + t.f_irra[l * 3 + c] as f64);
            }
        }
    }
    for l in 0..9 {
        let mu = hl.direction(l).z;
        for c in 0..3 {
            let (m, se) = mean_se(&per[l * 3 + c]);
            // 4 standard errors plus the 12x12 quadrature error of the
            // reflected part (about 0.4 % of R <= 0.5 mu).
            assert!((m - mu).abs() < 4.0 * se + 0.002 * mu + 1e-4, "light {l} channel {c}: {m} +- {se} vs {mu}");
            assert!(se < 0.03 * mu, "light {l} channel {c}: se {se}");
        }
    }
}

#[test]
fn core_pass_conserves_energy() {
    // alpha = 1: of diffuse light entering through the bottom (flux pi per
    // unit area), what leaves through the top (integral of f_core mu dw) and
    // what returns down (pi f_back) add up to all of it.
    let vol = slab(4, 0.5, [1.0, 2.0, 0.5], [1.0; 3], 0.3);
    let hv = Hemisphere::new(12);
    let mut per = vec![vec![]; 3];
    for seed in 0..6 {
        let t = run(&vol, Settings { seed, light_group: 1, ..small(12, 1, 3000) });
        for c in 0..3 {
            let up: f64 = (0..hv.count()).map(|v| t.f_core[v * 3 + c] as f64 * hv.direction(v).z * hv.weight(v)).sum();
            per[c].push(up / std::f64::consts::PI + t.f_back[c] as f64);
        }
    }
    for c in 0..3 {
        let (m, se) = mean_se(&per[c]);
        // 4 se plus the quadrature error of the 12x12 rule on a near-diffuse
        // exit distribution (0.4 %).
        assert!((m - 1.0).abs() < 4.0 * se + 0.004, "channel {c}: {m} +- {se}");
        eprintln!("core energy channel {c}: {m} +- {se}");
        assert!(se < 0.02, "channel {c}: se {se}");
    }
}
