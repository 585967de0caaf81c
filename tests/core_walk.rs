//! The walk kernel's random walks in the core's own domain
//! (`srtf::core::walk`): energy conservation, independence from the thread
//! count, the inset and its thin-body detection, and the gain over the
//! split kernel on back light against the mesh reference.

use std::sync::atomic::AtomicBool;

use srtf::core::radiance::{self, CoreSettings, place_samples};
use srtf::core::slab::CoreKernel;
use srtf::core::walk::{FarField, Inset, WalkInput, far_field};
use srtf::geom::bvh::Bvh;
use srtf::hemisphere::Hemisphere;
use srtf::mesh::Mesh;
use srtf::mesh::builtin::{torus, uv_sphere};
use srtf::scene::HomogeneousCore;
use srtf::transport::Settings;
use srtf::transport::material::Tables;

/// A clear shell of depth `depth` mm: `f_irra = mu_l`, half of it
/// unscattered, `f_back` constant, shell and core terms zero (they do not
/// enter `L_c`).
fn tables(back: f32, depth: f64) -> Tables {
    let light_n = 8;
    let settings = Settings { texels: [1, 1], view_n: 2, light_n, ..Settings::default() };
    let h = Hemisphere::new(light_n);
    let f_irra: Vec<f32> = (0..light_n * light_n).flat_map(|l| [h.direction(l).z as f32; 3]).collect();
    Tables {
        settings,
        tile_mm: [0.8, 0.8],
        f_shell: vec![0.0; light_n * light_n * 4 * 3],
        f_shell_se: vec![0.0; light_n * light_n * 4 * 3],
        f_core: vec![0.0; 4 * 3],
        f_core_se: vec![0.0; 4 * 3],
        f_irra_se: vec![0.0; f_irra.len()],
        f_irra_direct: Some(f_irra.iter().map(|x| 0.5 * x).collect()),
        f_irra,
        f_back: vec![back; 3],
        f_back_se: vec![0.0; 3],
        events: 0,
        shell_depth_mm: Some(depth),
    }
}

/// A white core (no absorption) with the given scattering coefficients.
fn white(sigma_s: [f32; 3]) -> HomogeneousCore {
    HomogeneousCore { sigma_s, sigma_a: [0.0; 3], g: 0.3 }
}

/// Runs the walks of `settings` on `mesh` with split radii `radii`.
fn walks(mesh: &Mesh, t: &Tables, core: &HomogeneousCore, s: &CoreSettings, radii: [f64; 3]) -> FarField {
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let cancel = AtomicBool::new(false);
    let p = radiance::prepare(mesh, &bvh, t, core, s, &|_| {}, &cancel).unwrap();
    let placed = place_samples(mesh, p.spacing_mm, s.seed);
    let inset = Inset::new(mesh, &bvh, t.shell_depth_mm.unwrap());
    let input = WalkInput {
        mesh,
        bvh: &bvh,
        tables: t,
        core,
        samples: &p.samples,
        placed: &placed,
        spacing: p.spacing_mm,
        radii,
        walks: s.walks,
        sub_directions: 1,
        seed: s.seed,
    };
    far_field(&input, &inset, &|_| {}, &cancel).unwrap()
}

#[test]
fn a_white_core_tallies_all_the_flux_it_was_given() {
    // No absorption, nothing returned by the shell, every crossing tallied
    // (zero split radius): each walk ends at exactly one crossing, so the
    // tallied flux equals the injected flux, less the light that crosses
    // the whole core without a collision (not counted: ballistic
    // transmission), which the optical depth here makes small (a chord
    // of 10 mm at sigma_t 3 / mm: under e^-30 at the centre; near the
    // rim, where chords are short, the light enters at grazing angles and
    // carries little flux). The scattered half is exact by
    // construction; the unscattered half picks a light direction per walk
    // and multiplies by its visibility, so it carries Monte Carlo noise
    // (on a sphere, every upper-hemisphere direction is visible but those
    // below the flat triangle's plane: a bias of well under 1e-3).
    let (mesh, _) = uv_sphere(5.0, 24, 48).unwrap();
    let t = tables(0.0, 0.4);
    let s = CoreSettings { kernel: CoreKernel::Walk, walks: 60_000, ..CoreSettings::default() };
    let out = walks(&mesh, &t, &white([3.0, 4.0, 6.0]), &s, [0.0; 3]);
    for c in 0..3 {
        let (inj, got) = (out.stats.injected_flux[c], out.stats.tallied_flux[c]);
        eprintln!("c{c}: injected {inj:.4}, tallied {got:.4}, ratio {:.5}", got / inj);
        assert!(inj > 0.0);
        // 20000 walks per channel, half unscattered with a weight spread of
        // a few tens of per cent: a standard error of about 2e-3.
        assert!((got / inj - 1.0).abs() < 1e-2, "c{c}: {got} of {inj}");
    }
    assert!(out.stats.events_per_walk > 1.0, "the walks scatter: {:?}", out.stats);
}

#[test]
fn the_walks_do_not_depend_on_the_thread_count() {
    let (mesh, _) = torus(8.0, 3.0, 48, 24).unwrap();
    let t = tables(0.3, 0.5);
    let core = HomogeneousCore::measured("skin1", 0.0).unwrap();
    let s = CoreSettings { kernel: CoreKernel::Walk, walks: 30_000, ..CoreSettings::default() };
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| walks(&mesh, &t, &core, &s, [2.0, 1.5, 1.0]))
    };
    let (a, b) = (run(1), run(2));
    assert!(a.stats.tallies > 100, "{:?}", a.stats);
    assert_eq!(a.stats, b.stats);
    assert!(a.density.iter().zip(&b.density).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert!(a.density.iter().any(|&x| x > 0.0));
}

#[test]
fn the_inset_follows_the_normals_and_finds_thin_bodies() {
    let (mesh, _) = uv_sphere(5.0, 24, 48).unwrap();
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let inset = Inset::new(&mesh, &bvh, 0.8);
    for (p, q) in mesh.positions.iter().zip(&inset.positions) {
        assert!((p.length() - q.length() - 0.8).abs() < 1e-3, "{p} -> {q}");
    }
    assert!(inset.thin.iter().all(|&t| !t));
    // A tube 1 mm across under a 0.8 mm shell: thinner than 2 d everywhere,
    // so the inset is clamped to 0.4 of the thickness and every vertex is thin.
    let (mesh, _) = torus(8.0, 0.5, 48, 12).unwrap();
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let inset = Inset::new(&mesh, &bvh, 0.8);
    assert!(inset.thin.iter().all(|&t| t));
    for (p, q) in mesh.positions.iter().zip(&inset.positions) {
        let d = (*p - *q).length();
        assert!(d < 0.41 && d > 0.3, "clamped inset {d}");
    }
    // A thicker tube is not thin, and its object record says so.
    let (mesh, _) = torus(8.0, 3.0, 48, 24).unwrap();
    let t = tables(0.3, 0.8);
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let core = HomogeneousCore::measured("skin1", 0.0).unwrap();
    let s = CoreSettings { walks: 20_000, ..CoreSettings::default() };
    let lc = radiance::compute(&mesh, &bvh, &t, &core, &s, &|_| {}, &AtomicBool::new(false)).unwrap();
    let w = lc.walk.expect("the default kernel walks");
    assert_eq!(w.thin_fraction, 0.0);
    assert_eq!(w.shell_depth_mm, 0.8);
    assert!(w.noise_median.iter().all(|n| n.is_finite() && *n > 0.0), "{w:?}");
    let (thin, _) = torus(8.0, 0.5, 48, 12).unwrap();
    let bvh = Bvh::new(&thin.positions, &thin.triangles);
    let lc = radiance::compute(&thin, &bvh, &t, &core, &s, &|_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(lc.walk.unwrap().thin_fraction, 1.0);
}

#[test]
fn an_open_mesh_keeps_the_split_kernel_and_says_so() {
    // A flat patch stands for a half-space: there is no closed domain to
    // walk in, so the walk kernel gives the split kernel's L_c exactly.
    let (mesh, _) = srtf::mesh::builtin::slab(6.0, 12).unwrap();
    let t = tables(0.3, 0.8);
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let core = HomogeneousCore::measured("skin1", 0.0).unwrap();
    let run = |kernel| {
        let s = CoreSettings { kernel, walks: 20_000, ..CoreSettings::default() };
        radiance::compute(&mesh, &bvh, &t, &core, &s, &|_| {}, &AtomicBool::new(false)).unwrap()
    };
    let (w, s) = (run(CoreKernel::Walk), run(CoreKernel::Split));
    assert!(w.walk.as_ref().unwrap().open_mesh, "{:?}", w.walk);
    assert_eq!(w.walk.unwrap().walks, 0);
    assert!(s.walk.is_none());
    assert_eq!(w.coeffs, s.coeffs);
    assert!(w.coeffs.iter().any(|&x| x > 0.0));
}

/// The exact sphere exitance of `srtf bench exitance` conserves energy: in
/// a white sphere every photon that scatters leaves it again, so the flux
/// tallied over all bins plus the flux that crosses without a collision
/// (by quadrature) is all that entered, `pi R^2` per unit `E_perp`, within
/// 4 standard errors (the per-bin errors added in quadrature, which
/// overstates the total's: each photon lands in one bin); and an absorbing
/// sphere is brighter on its lit side than on its far side.
#[test]
fn the_exact_sphere_exitance_conserves_energy() {
    use srtf::accuracy::exitance::{exact, unscattered_flux};
    let r = 3.0;
    let bins = 24;
    let area = 4.0 * std::f64::consts::PI * r * r / bins as f64;
    let core = HomogeneousCore { sigma_s: [0.5, 1.0, 2.0], sigma_a: [0.0; 3], g: 0.6 };
    let (m, se) = exact(&core, r, bins, 200_000, 3);
    for c in 0..3 {
        let total: f64 = m.iter().map(|b| b[c] * area).sum();
        let err = se.iter().map(|b| (b[c] * area).powi(2)).sum::<f64>().sqrt();
        let want = std::f64::consts::PI * r * r - unscattered_flux(r, core.sigma_t()[c]);
        eprintln!("channel {c}: tallied {total:.4} + unscattered = {want:.4} expected, SE {err:.4}");
        assert!((total - want).abs() < 4.0 * err, "channel {c}: {total} vs {want} (SE {err})");
        assert!(err < 0.01 * want, "the check must be tight: SE {err} of {want}");
    }
    let absorbing = HomogeneousCore { sigma_s: [1.0; 3], sigma_a: [0.1; 3], g: 0.0 };
    let (m, _) = exact(&absorbing, r, bins, 50_000, 4);
    assert!(m[0][0] > 3.0 * m[bins - 1][0], "lit {} far {}", m[0][0], m[bins - 1][0]);
}

/// Back light through a sphere, the core alone (an empty shell) against
/// the exact light tracer: `L_c` read with its direction table at the
/// light's own direction follows the exitance past the terminator, where
/// it falls to 1e-2 (red) of the lit pole's, within a factor 1.6 in red
/// (measured 0.47 to 1.26 of it from 95 to 165 degrees), and overshoots no
/// channel by a factor 2 where the exact value is resolved (measured: at
/// most 1.26 in green, 1.88 in blue, at 113 degrees); the 4-band SH alone,
/// whose lit-side truncation rings at the size of the far side's whole
/// signal, is printed beside it (green -170 to +1150 times the exact
/// value). On the lit side the read is the SH's.
#[test]
fn the_direction_table_follows_back_light_past_the_terminator() {
    use glam::DVec3;
    use srtf::accuracy::exitance::{bin_psi_deg, exact, model};
    use srtf::accuracy::{empty_shell, material, suite};
    use srtf::object::{ObjectAsset, ObjectSettings};
    let core = HomogeneousCore::measured("skin1", 0.0).unwrap();
    let bins = 18;
    let (ex, se) = exact(&core, 10.0, bins, 150_000, 11);
    let case = suite().into_iter().find(|c| c.name == "no-shell").unwrap();
    let (t, _) = material(&case, &Settings { texels: [16; 2], photons: 2000, ..Settings::default() }).unwrap();
    let empty = empty_shell(&t);
    let (mesh, _) = uv_sphere(10.0, 40, 80).unwrap();
    let mut s = ObjectSettings::default();
    s.core.walks = 400_000;
    let o = ObjectAsset::precompute(mesh, &empty, "empty", &core, &s, &|_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(o.core_nodes(), 64, "the default has an 8 x 8 table");
    // +z lies on no node of the even table: the blend of four.
    let light = DVec3::Z;
    let table = model(&o, light, bins);
    let mut sh_only = o.clone();
    sh_only.header.settings.core.directions = 0;
    let sh = model(&sh_only, light, bins);
    for b in 0..bins {
        let psi = bin_psi_deg(b, bins);
        let r: Vec<String> = (0..3)
            .map(|c| {
                if ex[b][c] > 0.0 {
                    format!("{:.3} / {:.3}", table[b][c] / ex[b][c], sh[b][c] / ex[b][c])
                } else {
                    "-".into()
                }
            })
            .collect();
        eprintln!(
            "psi {psi:6.1}: exact R {:.3e} (SE {:.1} %); table / SH over exact: {}",
            ex[b][0],
            100.0 * se[b][0] / ex[b][0],
            r.join(" | ")
        );
        for c in 0..3 {
            assert!(table[b][c] >= 0.0, "psi {psi} c{c}: {}", table[b][c]);
            if ex[b][c] > 5.0 * se[b][c] {
                assert!(table[b][c] < 2.0 * ex[b][c], "psi {psi} c{c}: {} over exact {}", table[b][c], ex[b][c]);
            }
        }
        if psi > 95.0 && psi < 165.0 {
            let q = table[b][0] / ex[b][0];
            assert!((0.4..1.6).contains(&q), "psi {psi}: red {q} of the exact exitance");
        }
    }
}
