//! The gather estimator (the default, `estimator: gather`) against the exact oracles of
//! PHYSICS.md and against the unbiased photon estimator. (The pure absorber,
//! thread-count determinism and progress tests in `transport_oracles.rs` run
//! both estimators.) Its single
//! scattering is deterministic, so the oracles that isolate it are exact to
//! f32 precision; the tallied multiple scattering carries a standard error
//! (fixed seeds, tolerances a stated multiple of it) and a discretisation
//! bias, whose allowance is stated where it enters.

use srtf::hemisphere::Hemisphere;
use srtf::transport::gather::GatherSettings;
use srtf::transport::material::Tables;
use srtf::transport::{Estimator, Precompute, Settings};
use srtf::volume::{BaseVolume, Voxel};

mod transport_common;
use transport_common::{run, single_scattering, slab};

fn small(view_n: usize, light_n: usize, photons: u64) -> Settings {
    transport_common::small(Estimator::Gather, view_n, light_n, photons)
}

/// `sqrt(sum (a - b)^2 / sum b^2)`.
fn rel_rms(a: &[f32], b: &[f32]) -> f64 {
    let (mut n, mut d) = (0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        n += (*x as f64 - *y as f64).powi(2);
        d += (*y as f64).powi(2);
    }
    (n / d).sqrt()
}

/// The relative RMS of standard errors `se` against values `x`.
fn rel_se(x: &[f32], se: &[f32]) -> f64 {
    rel_rms(&se.iter().zip(x).map(|(s, x)| x + s).collect::<Vec<_>>(), x)
}

/// `f_shell`'s bias against the photon run `photon`: the relative RMS
/// difference with both runs' reported noise removed in quadrature, then
/// the difference and the two noises.
fn bias(t: &Tables, photon: &Tables) -> (f64, f64, f64, f64) {
    let e = rel_rms(&t.f_shell, &photon.f_shell);
    let (a, b) = (rel_se(&t.f_shell, &t.f_shell_se), rel_se(&photon.f_shell, &photon.f_shell_se));
    ((e * e - a * a - b * b).max(0.0).sqrt(), e, a, b)
}

/// The tables' spatial means over the tile per (light, view, channel)
/// against `reference`'s: their relative RMS weighted by size (as the
/// relative RMS of entries is), and the worst relative difference.
fn tile_means(t: &Tables, reference: &Tables) -> (f64, f64) {
    let h = Hemisphere::new(t.settings.light_n);
    let n = t.settings.texels[0] * t.settings.texels[1];
    let (mut num, mut den, mut worst) = (0.0, 0.0, 0.0f64);
    for l in 0..h.count() {
        for v in 0..t.settings.view_n * t.settings.view_n {
            for c in 0..3 {
                let mean = |t: &Tables| (0..n).map(|x| t.f_shell[t.shell_index(l, v, x, c)] as f64).sum::<f64>();
                let (a, b) = (mean(t), mean(reference));
                num += (a - b).powi(2);
                den += b * b;
                worst = worst.max((a / b - 1.0).abs());
            }
        }
    }
    ((num / den).sqrt(), worst)
}

#[test]
fn the_gather_estimator_is_the_default_and_old_files_read_as_photon() {
    // The gather estimator is the default: at the paper's resolution it
    // reaches 1 % noise in about 25 s, where the photon estimator needs
    // hours; its bias is measured against the photon estimator
    // (BENCHMARKS.md, "The gather estimator"). Each estimator has its own
    // default photon count.
    let s = Settings::default();
    assert_eq!(s.estimator, Estimator::Gather);
    assert_eq!(s.photons, srtf::transport::default_photons(Estimator::Gather));
    assert!(srtf::transport::default_photons(Estimator::Photon) < s.photons);
    // A material file written before the estimator field existed was made by
    // the photon estimator, and reads back so.
    let mut j = serde_json::to_value(&s).unwrap();
    j.as_object_mut().unwrap().remove("estimator");
    j.as_object_mut().unwrap().remove("gather");
    let old: Settings = serde_json::from_value(j).unwrap();
    assert_eq!(old.estimator, Estimator::Photon);
}

#[test]
fn single_scattering_is_exact_on_a_flat_slab() {
    // The closed form alpha p mu_l / (mu_l + mu_v) (1 - exp(-sigma d (1/mu_l + 1/mu_v))),
    // for every texel, view (grazing corners included) and light: on a flat
    // homogeneous slab the optical depth towards the light is linear, so the
    // lattice and the segment integral are exact. What is left is f32
    // arithmetic and the fast exp (1e-5).
    let (sigma, alpha, g, d) = ([1.0f32, 2.0, 4.0], [0.9f32, 0.6, 0.3], 0.6f32, 0.5);
    let vol = slab(2, 0.25, sigma, alpha, g);
    let s = Settings { max_order: 1, texels: [3, 2], ..small(3, 2, 64) };
    let t = run(&vol, s);
    let (hv, hl) = (Hemisphere::new(3), Hemisphere::new(2));
    let mut worst = 0.0f64;
    for l in 0..hl.count() {
        let wl = hl.direction(l);
        for v in 0..hv.count() {
            let wv = hv.direction(v);
            for c in 0..3 {
                let want = single_scattering(wl, wv, sigma[c] as f64, alpha[c] as f64, g as f64, d);
                for tx in 0..6 {
                    let i = t.shell_index(l, v, tx, c);
                    worst = worst.max((t.f_shell[i] as f64 - want).abs() / want);
                    // Nothing random enters single scattering.
                    assert_eq!(t.f_shell_se[i], 0.0);
                }
            }
        }
    }
    assert!(worst < 5e-5, "worst relative error {worst}");
}

#[test]
fn white_furnace_conserves_energy() {
    // alpha = 1, flat top, d = 2 mfp, g = 0.5: the reflected flux integrated
    // over the views with the hemisphere's quadrature, plus the mean f_irra,
    // equals mu_l. The tallied part is unbiased in the cell average; what
    // the gather adds is the band truncation (g^3 = 0.125 of a band the
    // radiance barely has) and the piecewise-constant cells.
    let vol = slab(16, 0.125, [1.0; 3], [1.0; 3], 0.5);
    let hv = Hemisphere::new(16);
    let mu_l = Hemisphere::new(1).direction(0).z;
    for (bands, cell_z, allowance) in [(3, 2, 6e-3), (4, 1, 3e-3)] {
        let gather = GatherSettings { bands, cell: [1, 1, cell_z], batches: 8, ..GatherSettings::default() };
        let t = run(&vol, Settings { gather, ..small(16, 1, 40_000) });
        let (mut r, mut var) = (0.0, 0.0);
        for v in 0..hv.count() {
            let w = hv.direction(v).z * hv.weight(v);
            let i = t.shell_index(0, v, 0, 1);
            r += t.f_shell[i] as f64 * w;
            // Views share photons: add their errors linearly (conservative).
            var += t.f_shell_se[i] as f64 * w;
        }
        let se = (var * var + (t.f_irra_se[1] as f64).powi(2)).sqrt();
        let sum = r + t.f_irra[1] as f64;
        eprintln!("bands {bands} cell z {cell_z}: R + T = {sum} +- {se}, mu_l = {mu_l}");
        // 4 standard errors, the 16x16 quadrature (about 1e-3) and the stated
        // discretisation allowance.
        assert!((sum - mu_l).abs() < 4.0 * se + 1e-3 + allowance, "R+T = {sum} +- {se}, mu_l = {mu_l}");
        assert!(se < 5e-3, "se {se}");
    }
}

/// A small heterogeneous volume with mesostructure and chromatic
/// extinction (so each channel takes its own paths).
fn meso() -> BaseVolume {
    let mut vol =
        BaseVolume::filled([8, 8, 6], 0.1, Voxel { sigma_t: [3.0, 5.0, 8.0], albedo: [0.95, 0.9, 0.8], g: 0.3 });
    for i in 0..8 {
        for j in 0..8 {
            let height = 4 + (i * 3 + j * 5) % 3;
            for k in height..6 {
                vol.set(i, j, k, Voxel::EMPTY);
            }
            if (i + 2 * j) % 5 == 0 && height > 3 {
                vol.set(i, j, 2, Voxel { sigma_t: [9.0, 2.0, 4.0], albedo: [0.6, 0.98, 0.7], g: 0.1 });
            }
        }
    }
    vol
}

#[test]
fn agrees_with_the_photon_estimator_within_its_discretisation() {
    // Per entry (4 x 4 texels, 4 x 4 views and lights, three channels), the
    // gather against the unbiased photon estimator: the RMS difference with
    // both standard errors removed in quadrature is the gather's bias.
    let vol = meso();
    // 4 x 4 directions: none parallel to a voxel face (see below).
    let base = Settings { texels: [4, 4], ..small(4, 4, 20_000) };
    let photon =
        run(&vol, Settings { estimator: Estimator::Photon, batches: 16, photons: 60_000, seed: 3, ..base.clone() });
    let bias = |t: &Tables| bias(t, &photon);
    let coarse = run(&vol, base.clone());
    let fine = run(
        &vol,
        Settings {
            gather: GatherSettings {
                texel_samples: 4,
                bands: 4,
                cell: [1, 1, 1],
                lattice: 0,
                chord_steps: 4,
                ..GatherSettings::default()
            },
            ..base.clone()
        },
    );
    let (bc, ec, ac, pc) = bias(&coarse);
    let (bf, ef, af, _) = bias(&fine);
    eprintln!(
        "default: bias {bc:.4} (diff {ec:.4}, own se {ac:.4}, photon se {pc:.4}); refined: bias {bf:.4} (diff {ef:.4}, own se {af:.4})"
    );
    let fc = rel_rms(&coarse.f_core, &photon.f_core);
    // Measured: 0.077 at the defaults, 0.018 refined (exact depths, four
    // steps a chord, 4 x 4 rays a voxel, one-voxel cells, 4 bands). The
    // defaults' shared photons start from the first-scattered source with
    // the lattice's depths, as the single scattering does, so the lattice's
    // smearing of shadow edges enters the multiple scattering too: photons
    // traced per light give less (below). Exact depths remove both. The
    // bias must fall as the discretisation is refined, which is what makes
    // the estimator converge.
    assert!(bc < 0.085, "default-setting bias {bc}");
    assert!(bf < 0.027 && bf < 0.5 * bc, "refined bias {bf} against {bc}");
    let fcf = rel_rms(&fine.f_core, &photon.f_core);
    eprintln!("f_core: default {fc:.4}, refined {fcf:.4}");
    // f_core: measured 0.040 at the defaults and 0.039 refined: its bias
    // was the cells' height (below), which the defaults now resolve.
    assert!(fc < 0.06 && fcf < 0.06, "f_core {fc} refined {fcf}");
    // The defaults before session 12 (cells two voxels tall, no further
    // lattice levels in z): measured bias 0.079 and f_core 0.080. The cells
    // one voxel tall halve f_core's bias: the radiance falls steeply with
    // depth below the surface, and a cell two voxels tall averages it.
    let old = run(
        &vol,
        Settings {
            gather: GatherSettings { cell: [2, 2, 2], lattice_z: 1, ..GatherSettings::default() },
            ..base.clone()
        },
    );
    let (bo, ..) = bias(&old);
    let fo = rel_rms(&old.f_core, &photon.f_core);
    eprintln!("before session 12's defaults: bias {bo:.4}, f_core {fo:.4}");
    assert!(bc < bo && fc < 0.7 * fo, "bias {bc} against {bo}, f_core {fc} against {fo}");
    // The tables' spatial means, which set a frame's brightness: weighted by
    // their size (as the relative RMS is), and the worst pair. Measured
    // 0.072 and 29 % (the most grazing light and view, whose values are
    // small) on this deliberately hard volume (0.3 to 0.8 optical depths
    // per voxel, steps of two voxels); 0.054 and 27 % per light.
    let (means, worst) = tile_means(&coarse, &photon);
    eprintln!("tile means: weighted relative RMS {means:.4}, worst {worst:.4}");
    assert!(means < 0.085 && worst < 0.35, "tile means {means}, worst {worst}");
    // Photons per light (`shared: false`) start from the exact first
    // collision: measured 0.059, tile means 0.054 (0.066 and 0.061 with the
    // cells two voxels tall; the bounds were set at
    // 0.054 and 0.048, before the cells counted their scattering voxels
    // only).
    let per_light =
        run(&vol, Settings { gather: GatherSettings { shared: false, ..GatherSettings::default() }, ..base });
    let (bp, ..) = bias(&per_light);
    let (mp, wp) = tile_means(&per_light, &photon);
    eprintln!("per light: bias {bp:.4}, tile means {mp:.4}, worst {wp:.4}");
    assert!(bp < 0.08 && mp < 0.07 && wp < 0.35, "per-light bias {bp}, tile means {mp}, worst {wp}");
}

#[test]
fn shared_photons_agree_with_photons_per_light_and_carry_less_noise() {
    // With exact depths both tallies estimate the same multiple scattering
    // without bias: their difference is their noise, which the reported
    // standard errors must account for (the squared relative RMS
    // difference against the sum of the squared reported errors; with
    // 4 x 4 x 16 x 3 entries that ratio is within a few per cent of 1 if
    // the errors are right). Sharing a group's photons over its 16 lights
    // must pay: less noise from the same number of paths.
    let vol = meso();
    let base = Settings { texels: [4, 4], ..small(4, 4, 4_000) };
    let exact = GatherSettings { lattice: 0, ..GatherSettings::default() };
    let shared = run(&vol, Settings { gather: exact.clone(), ..base.clone() });
    let per_light = run(&vol, Settings { gather: GatherSettings { shared: false, ..exact }, seed: 9, ..base });
    let e = rel_rms(&shared.f_shell, &per_light.f_shell);
    let (a, b) = (rel_se(&shared.f_shell, &shared.f_shell_se), rel_se(&per_light.f_shell, &per_light.f_shell_se));
    let ratio = e * e / (a * a + b * b);
    eprintln!("difference {e:.4}, shared se {a:.4}, per-light se {b:.4}, ratio {ratio:.3}");
    assert!((0.75..1.3).contains(&ratio), "difference {e} against errors {a} and {b}: ratio {ratio}");
    // Measured 0.0053 against 0.0150 (8x less variance).
    assert!(a < 0.5 * b, "shared se {a} against per-light {b}");
    // The same for the bottom plane's flux.
    let e = rel_rms(&shared.f_irra, &per_light.f_irra);
    let (a, b) = (rel_se(&shared.f_irra, &shared.f_irra_se), rel_se(&per_light.f_irra, &per_light.f_irra_se));
    let ratio = e * e / (a * a + b * b);
    eprintln!("f_irra: difference {e:.4}, shared se {a:.4}, per-light se {b:.4}, ratio {ratio:.3}");
    assert!((0.75..1.3).contains(&ratio), "f_irra difference {e} against errors {a} and {b}: ratio {ratio}");
}

#[test]
fn single_scattering_converges_to_the_photon_estimator_with_exact_depths() {
    // Single scattering alone (`max_order: 1`) on the hard volume, where
    // mesostructure casts shadow edges into the medium. The photon estimator
    // is unbiased; the gather's single scattering is deterministic, so the
    // RMS difference is the gather's bias plus the photon run's own noise
    // (`pse`, its reported relative standard error).
    let vol = meso();
    let base = Settings { texels: [4, 4], max_order: 1, ..small(4, 4, 20_000) };
    let photon =
        run(&vol, Settings { estimator: Estimator::Photon, batches: 16, photons: 60_000, seed: 3, ..base.clone() });
    let pse = rel_se(&photon.f_shell, &photon.f_shell_se);
    let gather = |g: GatherSettings| {
        let t = run(&vol, Settings { gather: g, ..base.clone() });
        assert!(t.f_shell_se.iter().all(|&x| x == 0.0), "single scattering carries no noise");
        rel_rms(&t.f_shell, &photon.f_shell)
    };
    let g = GatherSettings::default();
    let lattice = gather(g.clone());
    let exact = GatherSettings { lattice: 0, texel_samples: 4, ..g.clone() };
    let one_step = gather(exact.clone());
    let four_steps = gather(GatherSettings { chord_steps: 4, ..exact });
    eprintln!("photon se {pse:.4}; lattice {lattice:.4}, exact with 1 step {one_step:.4}, 4 steps {four_steps:.4}");
    // Measured: se 0.0047; 0.097 (the lattice smears the shadow edges),
    // 0.047 (exact depths at the chords' ends, taken linear between them),
    // 0.0060 (four steps a chord: what is left is about the photon run's
    // noise). The refined setting must agree within 3 standard errors of
    // the photon run, and each refinement must be resolved.
    assert!(pse > 0.0 && pse < 0.01, "photon se {pse}");
    assert!(four_steps < 3.0 * pse, "exact depths, 4 steps: {four_steps} against se {pse}");
    assert!(one_step > 3.0 * four_steps, "steps a chord: {one_step} against {four_steps}");
    assert!(lattice > 1.5 * one_step && lattice > 10.0 * pse, "lattice {lattice} against exact {one_step}");
}

/// The bias tables of BENCHMARKS.md ("Where the single scattering's bias
/// comes from"), on the hard volume against the photon estimator; each
/// ordering the text draws from them is asserted. About three minutes:
/// `cargo test --release --test transport_gather -- --ignored --nocapture bias_tables`.
#[test]
#[ignore = "about three minutes; run for BENCHMARKS.md"]
fn bias_tables() {
    let vol = meso();
    let row = |name: &str, photon: &Tables, base: &Settings, g: GatherSettings| {
        let t0 = std::time::Instant::now();
        let t = run(&vol, Settings { gather: g, ..base.clone() });
        let secs = t0.elapsed().as_secs_f64();
        let (b, e, a, p) = bias(&t, photon);
        let (means, worst) = tile_means(&t, photon);
        let core = rel_rms(&t.f_core, &photon.f_core);
        eprintln!(
            "{name}: rel RMS {e:.4} (own se {a:.4}, photon se {p:.4}, bias {b:.4}); tile means {means:.4}, \
             worst {worst:.3}; f_core {core:.4}; gather {secs:.1} s"
        );
        b
    };
    let g = GatherSettings::default();
    let exact = GatherSettings { lattice: 0, texel_samples: 4, chord_steps: 4, ..g.clone() };
    // Single scattering alone.
    let ss = Settings { texels: [4, 4], max_order: 1, ..small(4, 4, 20_000) };
    let photon =
        run(&vol, Settings { estimator: Estimator::Photon, batches: 16, photons: 60_000, seed: 3, ..ss.clone() });
    let l1 = row("single, lattice 1", &photon, &ss, g.clone());
    let l1f =
        row("single, lattice 1, 4 x 4 rays, 4 steps", &photon, &ss, GatherSettings { lattice: 1, ..exact.clone() });
    let l3f =
        row("single, lattice 3, 4 x 4 rays, 4 steps", &photon, &ss, GatherSettings { lattice: 3, ..exact.clone() });
    let e1 = row("single, exact, 4 x 4 rays, 1 step", &photon, &ss, GatherSettings { chord_steps: 1, ..exact.clone() });
    let e2 = row(
        "single, exact, 2 x 2 rays, 2 steps",
        &photon,
        &ss,
        GatherSettings { texel_samples: 2, chord_steps: 2, ..exact.clone() },
    );
    let e4 = row("single, exact, 4 x 4 rays, 4 steps", &photon, &ss, exact.clone());
    assert!(l3f < 0.5 * l1f && l1f < l1, "the lattice's refinement: {l1} {l1f} {l3f}");
    assert!(e4 < e2 && e2 < e1 && e1 < l1, "exact depths' refinement: {e1} {e2} {e4}");
    // All orders, the gather with as many photons as the photon run.
    let all = Settings { texels: [4, 4], photons: 60_000, ..small(4, 4, 20_000) };
    let photon = run(&vol, Settings { estimator: Estimator::Photon, batches: 16, seed: 3, ..all.clone() });
    let d = row("all, defaults", &photon, &all, g.clone());
    let c222 = row("all, exact", &photon, &all, exact.clone());
    let b4 = row("all, exact, 4 bands", &photon, &all, GatherSettings { bands: 4, ..exact.clone() });
    let c221 = row("all, exact, cells 2 x 2 x 1", &photon, &all, GatherSettings { cell: [2, 2, 1], ..exact.clone() });
    let c111 = row("all, exact, cells 1 x 1 x 1", &photon, &all, GatherSettings { cell: [1, 1, 1], ..exact.clone() });
    // The cells carry the multiple scattering's bias, the bands do not;
    // a cell one voxel tall is as good as a one-voxel cell.
    assert!(c222 < d, "exact depths at all orders: {c222} against {d}");
    assert!((b4 - c222).abs() < 0.1 * c222, "bands: {b4} against {c222}");
    assert!(c221 < 0.6 * c222 && c111 < 0.6 * c222, "cells: {c221} {c111} against {c222}");
    assert!((c221 - c111).abs() < 0.2 * c111, "cells 2 x 2 x 1 {c221} against 1 x 1 x 1 {c111}");
}

#[test]
fn bad_gather_settings_are_refused_with_the_field_named() {
    let vol = slab(2, 0.3, [2.0; 3], [0.8; 3], 0.0);
    let g = GatherSettings::default();
    for (gather, field) in [
        (GatherSettings { texel_samples: 0, ..g.clone() }, "texel_samples"),
        (GatherSettings { bands: 5, ..g.clone() }, "bands"),
        (GatherSettings { cell: [1, 0, 1], ..g.clone() }, "cell"),
        (GatherSettings { lattice: 9, ..g.clone() }, "lattice"),
        (GatherSettings { lattice_z: 0, ..g.clone() }, "lattice_z"),
        (GatherSettings { lattice_z: 9, ..g.clone() }, "lattice_z"),
        (GatherSettings { chord_steps: 0, ..g.clone() }, "chord_steps"),
        (GatherSettings { chord_steps: 17, ..g.clone() }, "chord_steps"),
        (GatherSettings { batches: 1, ..g.clone() }, "batches"),
    ] {
        let e = Precompute::new(&vol, Settings { gather, ..small(2, 2, 100) }).err().expect("refused").to_string();
        assert!(e.contains(field), "{e}");
    }
    // A volume whose tallies would not fit in memory is refused before any
    // work, with what to lower.
    // (128 x 128 x 64 voxels, 64 lights: 1.4e9 values.)
    let big = BaseVolume::filled([128, 128, 64], 0.05, Voxel { sigma_t: [1.0; 3], albedo: [0.5; 3], g: 0.0 });
    let e = Precompute::new(&big, small(2, 8, 100)).err().expect("refused").to_string();
    assert!(e.contains("light_group") && e.contains("4 GiB"), "{e}");
}
