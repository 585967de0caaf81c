//! Core radiance on meshes and transfer matrices: the oracles of the core
//! radiance issue (flat slab, hierarchical vs brute force, SH vs direct,
//! unoccluded and occluded transfer) and the object asset's file.

use std::f64::consts::PI;
use std::sync::atomic::AtomicBool;

use glam::DVec3;
use srtf::core::dipole::{DiffuseDipole, Dipole};
use srtf::core::radiance::{
    self, CoreSettings, NearField, ProjectionDirections, brute_force, direct, eval_rgb, place_samples, vertex_point,
};
use srtf::core::slab::{CoreKernel, Series};
use srtf::core::transfer::{self, TransferSettings, irradiance};
use srtf::geom::bvh::Bvh;
use srtf::hemisphere::Hemisphere;
use srtf::mesh::Mesh;
use srtf::mesh::builtin::{slab, torus, uv_sphere};
use srtf::object::{Header, ObjectAsset, ObjectSettings};
use srtf::scene::HomogeneousCore;
use srtf::sh;
use srtf::transport::Settings;
use srtf::transport::material::Tables;
use srtf::volume::presets::splitmix64;

fn core(name: &str) -> HomogeneousCore {
    HomogeneousCore::measured(name, 0.0).unwrap()
}

/// Synthetic material tables: `f_irra = scale(texel) * rgb * mu_l` (the
/// unscattered irradiance of a clear shell, modulated per texel), f_back
/// constant, shell and core terms zero (they do not enter `L_c`).
fn tables(texels: usize, vary: bool, back: f32) -> Tables {
    let light_n = 8;
    let settings = Settings { texels: [texels, texels], view_n: 2, light_n, ..Settings::default() };
    let h = Hemisphere::new(light_n);
    let nt = texels * texels;
    let rgb = [0.9f32, 0.6, 0.3];
    let mut f_irra = vec![0f32; light_n * light_n * nt * 3];
    for l in 0..light_n * light_n {
        let mu = h.direction(l).z as f32;
        for t in 0..nt {
            let s = if vary { 0.5 + (splitmix64(t as u64) % 1000) as f32 / 1000.0 } else { 1.0 };
            for c in 0..3 {
                f_irra[(l * nt + t) * 3 + c] = s * rgb[c] * mu;
            }
        }
    }
    let nv = 4;
    Tables {
        settings,
        tile_mm: [0.8, 0.8],
        f_shell: vec![0.0; light_n * light_n * nv * nt * 3],
        f_shell_se: vec![0.0; light_n * light_n * nv * nt * 3],
        f_core: vec![0.0; nv * nt * 3],
        f_core_se: vec![0.0; nv * nt * 3],
        f_irra_se: vec![0.0; f_irra.len()],
        // A clear shell: all of f_irra is unscattered.
        f_irra_direct: Some(f_irra.clone()),
        f_irra,
        f_back: vec![back; nt * 3],
        f_back_se: vec![0.0; nt * 3],
        events: 0,
        shell_depth_mm: None,
    }
}

fn relative_rms(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

fn run(mesh: &Mesh, t: &Tables, c: &HomogeneousCore, s: &CoreSettings) -> radiance::CoreRadiance {
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    radiance::compute(mesh, &bvh, t, c, s, &|_| {}, &AtomicBool::new(false)).unwrap()
}

#[test]
fn flat_slab_with_uniform_irradiance() {
    // PHYSICS.md: L_c = R_d,tot f_irra / pi away from the edges, with the
    // total of the unscattered light's own obliquity (R_d,tot(mu),
    // `Dipole::total_at`). Here per SH coefficient: the centre vertex's
    // coefficients are 1 / pi times the projection of R_d,tot(mu) f_irra over
    // the light directions (identical at every sample).
    let (mesh, _) = slab(80.0, 64).unwrap();
    let t = tables(4, false, 0.0);
    let c = core("skin1");
    // The dipole oracle: the split kernel (all of f_irra is unscattered here,
    // so it is the dipole throughout); the walk kernel is tests/core_walk.rs's.
    let s = CoreSettings { error: 0.0, series: Series::None, kernel: CoreKernel::Split, ..CoreSettings::default() };
    let lc = run(&mesh, &t, &c, &s);
    let centre = mesh.positions.iter().position(|p| p.length() < 1e-3).unwrap();
    let x = vertex_point(&mesh, centre, t.tile_mm, t.settings.texels);
    let dirs = ProjectionDirections::new(8, 1);
    let mut g = vec![[0.0f64; 3]; 16];
    let mut y = vec![0.0; 16];
    let d = Dipole::for_core(&c).unwrap();
    // Light entering at cos theta returns R_d,tot(mu) (Dipole::total_at),
    // on mu quantised as the projection quantises it.
    let oblique = |ch: usize, mu: f32| d[ch].total_at(radiance::quantise_mu(mu) as f64 / 255.0);
    for (k, &dl) in dirs.dirs.iter().enumerate() {
        sh::eval(4, x.to_world(dl).as_dvec3(), &mut y).unwrap();
        for i in 0..16 {
            for ch in 0..3 {
                g[i][ch] += dirs.weights[k] * [0.9, 0.6, 0.3][ch] * dl.z as f64 * oblique(ch, dl.z) * y[i];
            }
        }
    }
    for ch in 0..3 {
        let want: Vec<f64> = (0..16).map(|k| g[k][ch] / PI).collect();
        let got: Vec<f64> = (0..16).map(|k| lc.coeffs[(centre * 16 + k) * 3 + ch] as f64).collect();
        let e = relative_rms(&got, &want);
        eprintln!("flat slab c{ch}: relative RMS {e:.2e} ({} samples, spacing {:.3} mm)", lc.samples, lc.spacing_mm);
        // The near field is exact here; the far samples at spacing z_r leave
        // 0.65 / 0.54 / 0.19 % (measured, seed 1); 1.5 % allowed.
        assert!(e < 0.015, "c{ch}: {e}");
    }
}

#[test]
fn hierarchical_matches_brute_force() {
    let (mesh, _) = uv_sphere(15.0, 32, 64).unwrap();
    let t = tables(8, true, 0.0);
    let c = core("marble");
    // The classical kernel: one coefficient set, which `brute_force` sums with the dipole.
    let base = CoreSettings {
        series: Series::None,
        spacing_mm: Some(0.5),
        kernel: CoreKernel::Classical,
        ..CoreSettings::default()
    };
    let exact = run(&mesh, &t, &c, &CoreSettings { error: 0.0, ..base.clone() });
    // error = 0 opens every node: the tree sum equals the plain sum.
    {
        let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
        let samples = radiance::project(
            &mesh,
            &bvh,
            &t,
            &base,
            0.5,
            radiance::Obliquity::none(),
            &|_| {},
            &AtomicBool::new(false),
        )
        .unwrap();
        let d = Dipole::for_core(&c).unwrap();
        for v in [0usize, 500, 1500] {
            let b = brute_force(&samples, &d, NearField::new(&d, 0.5), mesh.positions[v]);
            assert_eq!(b.len(), (16 + 64) * 3, "the SH's coefficients, then the table's");
            for (k, bk) in b.iter().enumerate() {
                let got = if k < 48 { exact.coeffs[v * 48 + k] } else { exact.table[v * 192 + k - 48] } as f64 * PI;
                assert!((got - bk).abs() <= 1e-5 * bk.abs().max(1e-3), "vertex {v} coefficient {k}: {got} vs {bk}");
            }
        }
    }
    let reference: Vec<f64> = exact.coeffs.iter().map(|&x| x as f64).collect();
    let mut last = f64::INFINITY;
    for error in [0.3, 0.1, 0.03, 0.01] {
        let h = run(&mesh, &t, &c, &CoreSettings { error, ..base.clone() });
        let got: Vec<f64> = h.coeffs.iter().map(|&x| x as f64).collect();
        let e = relative_rms(&got, &reference);
        eprintln!(
            "error {error}: relative RMS {e:.2e}, {:.0} kernel evaluations per vertex (brute force {:.0})",
            h.evals_per_vertex, exact.evals_per_vertex
        );
        // The promise: relative RMS below error / 10 (measured ~error / 40).
        assert!(e < error / 10.0, "error {error}: {e}");
        assert!(e <= last * 1.01, "error must fall with the parameter");
        last = e;
    }
}

/// 64 light directions over the whole sphere (front, grazing and back
/// light), fixed per vertex `v`.
fn random_lights(v: usize) -> Vec<DVec3> {
    (0..64)
        .map(|k| {
            let h1 = splitmix64(k * 7 + v as u64);
            let z = (h1 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0;
            let phi = (splitmix64(h1) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 * PI;
            let r = (1.0 - z * z).sqrt();
            DVec3::new(r * phi.cos(), z, r * phi.sin())
        })
        .collect()
}

#[test]
fn sh_core_radiance_against_direct_evaluation() {
    // The paper's Figure 5 as a number: L_c from its 16 SH coefficients
    // against the direct sum, over many light directions (front, grazing
    // and back light), at several vertices of a sphere.
    let (mesh, _) = uv_sphere(6.0, 16, 32).unwrap();
    let t = tables(8, true, 0.0);
    let c = core("skin1");
    let spacing = 0.4;
    let s = CoreSettings {
        error: 0.0,
        series: Series::None,
        spacing_mm: Some(spacing),
        // `direct` sums the planar dipole at normal incidence for all of
        // f_irra: the classical kernel (the others scale the unscattered
        // part by its obliquity).
        kernel: CoreKernel::Classical,
        ..CoreSettings::default()
    };
    let lc = run(&mesh, &t, &c, &s);
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let placed = place_samples(&mesh, spacing, s.seed);
    let d = Dipole::for_core(&c).unwrap();
    let (mut a, mut b) = (vec![], vec![]);
    for v in [40usize, 200, 333] {
        for w in random_lights(v) {
            let sh = eval_rgb(4, &lc.coeffs[v * 48..(v + 1) * 48], w);
            let dv = direct(&mesh, &bvh, &t, &d, NearField::new(&d, spacing), &placed, mesh.positions[v], w.as_vec3());
            a.extend(sh);
            b.extend(dv);
        }
    }
    let e = relative_rms(&a, &b);
    eprintln!("L_c, 4-band SH vs direct over 192 (vertex, light) pairs: relative RMS {e:.4}");
    // Measured 4.1 %: SH truncation of a function with a soft terminator.
    assert!(e < 0.06, "{e}");
}

#[test]
fn the_direction_table_holds_the_direct_sum_at_its_nodes_and_between_them() {
    // The same sums as the SH, taken at the table's nodes: at a node the
    // table is the direct sum (to the f32 rounding and the f_irra lookup,
    // which both read bilinearly at the same local direction); between
    // nodes the power-mean blend of the four nodes against the direct sum,
    // over the 192 random (vertex, light) pairs of the SH test above, for
    // which the 4-band SH gives 4.1 % (the table: 5.3 %).
    use srtf::core::table::{OctaTable, blend};
    let (mesh, _) = uv_sphere(6.0, 16, 32).unwrap();
    let t = tables(8, true, 0.0);
    let c = core("skin1");
    let spacing = 0.4;
    let s = CoreSettings {
        error: 0.0,
        series: Series::None,
        spacing_mm: Some(spacing),
        // `direct` sums the planar dipole at normal incidence for all of
        // f_irra: the classical kernel (the others scale the unscattered
        // part by its obliquity).
        kernel: CoreKernel::Classical,
        directions: 8,
        ..CoreSettings::default()
    };
    let lc = run(&mesh, &t, &c, &s);
    assert_eq!(lc.table.len(), mesh.positions.len() * 64 * 3);
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let placed = place_samples(&mesh, spacing, s.seed);
    let d = Dipole::for_core(&c).unwrap();
    let table = OctaTable::new(8);
    let nodes = table.directions();
    let mut worst = 0.0f64;
    for v in [40usize, 200, 333] {
        for (j, w) in nodes.iter().enumerate() {
            let dv = direct(&mesh, &bvh, &t, &d, NearField::new(&d, spacing), &placed, mesh.positions[v], w.as_vec3());
            for ch in 0..3 {
                let got = lc.table[(v * 64 + j) * 3 + ch] as f64;
                let scale = dv[0].abs().max(1e-6);
                worst = worst.max((got - dv[ch]).abs() / scale);
            }
        }
    }
    eprintln!("L_c table at its nodes vs direct: worst error {worst:.2e} of the red value");
    assert!(worst < 1e-4, "{worst}");
    let (mut a, mut b) = (vec![], vec![]);
    for v in [40usize, 200, 333] {
        for w in random_lights(v) {
            a.extend(blend(&lc.table[v * 192..(v + 1) * 192], &table.taps(w)));
            b.extend(direct(&mesh, &bvh, &t, &d, NearField::new(&d, spacing), &placed, mesh.positions[v], w.as_vec3()));
        }
    }
    let e = relative_rms(&a, &b);
    eprintln!("L_c, 8x8 table vs direct over 192 (vertex, light) pairs: relative RMS {e:.4}");
    assert!(e < 0.06, "{e}");
}

/// Local coefficients of the unoccluded upper hemisphere under a constant
/// environment of radiance 1: integral over H of y_i (analytic).
fn hemisphere_projection() -> Vec<f64> {
    let mut v = vec![0.0; 16];
    v[0] = 2.0 * PI * 0.282_094_791_773_878_1;
    v[2] = PI * 0.488_602_511_902_919_9;
    v[12] = -PI / 2.0 * 0.373_176_332_590_115_4;
    v
}

#[test]
fn transfer_unoccluded_is_exact() {
    let light = {
        let mut l = vec![0.0; 16];
        l[0] = 2.0 * PI.sqrt(); // radiance 1 everywhere: L_00 = 3.5449
        l
    };
    let want = hemisphere_projection();
    for (name, mesh) in [("slab", slab(10.0, 4).unwrap().0), ("sphere", uv_sphere(10.0, 24, 48).unwrap().0)] {
        let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
        let tr =
            transfer::compute(&mesh, &bvh, &TransferSettings::default(), &|_| {}, &AtomicBool::new(false)).unwrap();
        let mut worst = 0.0f64;
        for v in 0..mesh.positions.len() {
            let got = tr.apply(v, &light);
            for i in 0..16 {
                worst = worst.max((got[i] - want[i]).abs());
            }
            let e = irradiance(4, &got);
            assert!((e - PI).abs() < 1e-4, "{name} vertex {v}: irradiance {e}");
        }
        eprintln!("{name}: max |M_T L - exact| = {worst:.2e}");
        // f32 storage of the matrices: 1e-5.
        assert!(worst < 1e-5, "{name}: {worst}");
    }
}

#[test]
fn transfer_on_a_torus_shadows_the_inner_ring() {
    let (mesh, _) = torus(20.0, 8.0, 64, 32).unwrap();
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let tr = transfer::compute(&mesh, &bvh, &TransferSettings::default(), &|_| {}, &AtomicBool::new(false)).unwrap();
    let mut light = vec![0.0; 16];
    light[0] = 2.0 * PI.sqrt();
    let (mut inner, mut outer) = (vec![], vec![]);
    for v in 0..mesh.positions.len() {
        let p = mesh.positions[v];
        let rho = (p.x * p.x + p.z * p.z).sqrt();
        let e = irradiance(4, &tr.apply(v, &light));
        if p.y.abs() < 1.0 && rho < 12.5 {
            inner.push(e);
        } else if p.y.abs() < 1.0 && rho > 27.5 {
            outer.push(e);
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (i, o) = (mean(&inner), mean(&outer));
    eprintln!("torus: irradiance inner ring {i:.3}, outer ring {o:.3} (unoccluded pi)");
    assert!(!inner.is_empty() && !outer.is_empty());
    // The outer equator sees the whole sky.
    assert!((o - PI).abs() < 0.01 * PI, "outer {o}");
    // The inner equator faces the opposite side of the ring, which covers a
    // large part of its sky (measured 62 % of pi at 20 / 8 mm).
    assert!(i < 0.75 * PI, "inner {i}");
}

/// A header as an object file holds it: everything but the wall times,
/// which are not content ([`ObjectAsset::encode`]).
fn as_stored(h: &Header) -> Header {
    let mut h = h.clone();
    (h.stats.core_seconds, h.stats.transfer_seconds) = (0.0, 0.0);
    h
}

#[test]
fn object_asset_round_trip_and_corruption() {
    let (mesh, _) = uv_sphere(5.0, 12, 24).unwrap();
    let t = tables(4, true, 0.2);
    let settings = ObjectSettings {
        core: CoreSettings { spacing_mm: Some(0.5), kernel: CoreKernel::Split, ..CoreSettings::default() },
        transfer: TransferSettings::default(),
    };
    let obj =
        ObjectAsset::precompute(mesh, &t, "material-id", &core("marble"), &settings, &|_| {}, &AtomicBool::new(false))
            .unwrap();
    let bytes = obj.encode();
    let (back, id) = ObjectAsset::decode(&bytes).unwrap();
    assert_eq!(id, srtf::asset::content_id(&bytes));
    assert_eq!(back.mesh, obj.mesh);
    assert_eq!(back.core_radiance, obj.core_radiance);
    assert_eq!(back.transfer, obj.transfer);
    // Everything but the wall times, which are not content: the same inputs
    // encode to the same bytes, so a job run again repairs a damaged blob.
    assert_eq!(back.header, as_stored(&obj.header));
    let again = ObjectAsset::precompute(
        back.mesh.clone(),
        &t,
        "material-id",
        &core("marble"),
        &settings,
        &|_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    assert_eq!(again.encode(), bytes, "the same inputs give the same bytes");
    assert!(obj.core_radiance.iter().any(|&x| x > 0.0));
    // A flipped byte fails the checksum; a truncated file fails too.
    let mut bad = bytes.clone();
    let n = bad.len() / 2;
    bad[n] ^= 1;
    assert!(ObjectAsset::decode(&bad).is_err());
    assert!(ObjectAsset::decode(&bytes[..bytes.len() - 10]).is_err());
    // The series raises L_c where the shell returns light (f_back = 0.2).
    let none = ObjectSettings {
        core: CoreSettings { series: Series::None, ..settings.core.clone() },
        transfer: settings.transfer.clone(),
    };
    let plain = ObjectAsset::precompute(
        back.mesh.clone(),
        &t,
        "material-id",
        &core("marble"),
        &none,
        &|_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    let ratio = obj.core_radiance[0] / plain.core_radiance[0];
    // Bounced light arrives diffuse: under the split kernel the series uses
    // the diffuse-incidence dipole's total.
    let want = 1.0 / (1.0 - DiffuseDipole::for_core(&core("marble")).unwrap()[0].total() * 0.2);
    assert!((ratio as f64 - want).abs() < 1e-3 * want, "series factor {ratio} vs {want}");
}

#[test]
fn bad_settings_are_refused() {
    let (mesh, _) = slab(2.0, 2).unwrap();
    let t = tables(4, false, 0.0);
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    for s in [
        CoreSettings { bands: 0, ..CoreSettings::default() },
        CoreSettings { error: f64::NAN, ..CoreSettings::default() },
        CoreSettings { spacing_mm: Some(-1.0), ..CoreSettings::default() },
        CoreSettings { series: Series::Exact, ..CoreSettings::default() },
    ] {
        let r = radiance::compute(&mesh, &bvh, &t, &core("marble"), &s, &|_| {}, &AtomicBool::new(false));
        assert!(matches!(r, Err(radiance::CoreError::Settings(_))), "{s:?}");
    }
}

#[test]
fn an_absorber_core_gives_a_shell_only_object() {
    // `srtf object --core absorber`: L_c = 0 at every vertex (frames show
    // f_shell alone), the same transfer matrices as over a scattering core,
    // and a header whose core is null, which round-trips.
    let (mesh, _) = uv_sphere(5.0, 12, 24).unwrap();
    let t = tables(4, true, 0.2);
    let settings = ObjectSettings::default();
    let cancel = AtomicBool::new(false);
    let a = ObjectAsset::precompute_absorber(mesh.clone(), &t, "m", &settings, &|_| {}, &cancel).unwrap();
    let b = ObjectAsset::precompute(mesh.clone(), &t, "m", &core("marble"), &settings, &|_| {}, &cancel).unwrap();
    assert!(a.header.core.is_none());
    assert_eq!(a.core_radiance.len(), b.core_radiance.len());
    assert!(a.core_radiance.iter().all(|&x| x == 0.0));
    assert!(b.core_radiance.iter().any(|&x| x > 0.0));
    assert_eq!(a.transfer, b.transfer);
    let (back, _) = ObjectAsset::decode(&a.encode()).unwrap();
    assert_eq!(back.header, as_stored(&a.header));
    assert_eq!(back.core_radiance, a.core_radiance);
    let json = String::from_utf8_lossy(&a.encode()).into_owned();
    assert!(json.contains("\"core\":null"), "the header says the core is the absorber");
}
