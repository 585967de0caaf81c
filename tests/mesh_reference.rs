//! Oracles for the mesh reference path tracer (`srtf::reference::mesh`), with
//! fixed seeds. Meshes are built here (icosphere, torus, box), independent
//! of the crate's built-in meshes. Tolerances, beside each assertion:
//! - exact cases (a pure absorber): a relative difference of 1e-9, far
//!   below any modelling error and far above f64 rounding of a few hits;
//! - image averages: 4 standard errors of the mean (a two-sided 4-sigma
//!   bound fails by chance with probability 6e-5);
//! - per-pixel checks: a maximum |z| of 4.6, the multiple-comparison bound
//!   PHYSICS.md gives for thousands of entries (we have a few hundred, so it
//!   is conservative).

use std::f64::consts::PI;
use std::sync::atomic::AtomicBool;

use glam::{DVec3, Vec3};
use srtf::phase::hg;
use srtf::reference::mesh::{MeshCamera, MeshReference, MeshRenderOutput};
use srtf::reference::{Below, DirectionalLight, ReferenceError, RenderOutput, render_slab};
use srtf::sampling::Stream;
use srtf::scene::{HomogeneousCore, RenderSpec};
use srtf::volume::{BaseVolume, Voxel};

/// Multiple of an image mean's standard error allowed.
const K_MEAN: f64 = 4.0;
/// Largest |z| allowed for a single pixel.
const K_PIXEL: f64 = 4.6;

type Soup = (Vec<Vec3>, Vec<[u32; 3]>);

/// An icosphere of `radius` mm around `centre`, `subdiv` times subdivided
/// (20 * 4^subdiv triangles), shared vertices, counter-clockwise from outside.
fn icosphere(centre: DVec3, radius: f64, subdiv: u32) -> Soup {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v: Vec<DVec3> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .iter()
    .map(|p| DVec3::from_array(*p).normalize())
    .collect();
    let mut f: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdiv {
        let mut mid = std::collections::HashMap::new();
        let mut next = Vec::with_capacity(f.len() * 4);
        let mut m = |a: u32, b: u32, v: &mut Vec<DVec3>| -> u32 {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                v.push((v[a as usize] + v[b as usize]).normalize());
                v.len() as u32 - 1
            })
        };
        for [a, b, c] in f {
            let (ab, bc, ca) = (m(a, b, &mut v), m(b, c, &mut v), m(c, a, &mut v));
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = next;
    }
    (v.iter().map(|p| (centre + *p * radius).as_vec3()).collect(), f)
}

/// A torus around the z axis (ring radius `big`, tube radius `small`, mm),
/// counter-clockwise from outside.
fn torus(big: f64, small: f64, nu: u32, nv: u32) -> Soup {
    let mut p = Vec::new();
    for i in 0..nu {
        for j in 0..nv {
            let (u, w) = (2.0 * PI * i as f64 / nu as f64, 2.0 * PI * j as f64 / nv as f64);
            let r = big + small * w.cos();
            p.push(Vec3::new((r * u.cos()) as f32, (r * u.sin()) as f32, (small * w.sin()) as f32));
        }
    }
    let at = |i: u32, j: u32| (i % nu) * nv + (j % nv);
    let mut f = Vec::new();
    for i in 0..nu {
        for j in 0..nv {
            let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
            f.push([a, b, c]);
            f.push([a, c, d]);
        }
    }
    (p, f)
}

/// The box `[lo, hi]`, 12 triangles, counter-clockwise from outside.
fn cuboid(lo: DVec3, hi: DVec3) -> Soup {
    let (mut p, mut f) = (Vec::new(), Vec::new());
    for axis in 0..3 {
        for high in [false, true] {
            let k = p.len() as u32;
            for (i, j) in [(0, 0), (1, 0), (1, 1), (0, 1)] {
                let mut q = DVec3::ZERO;
                q[axis] = if high { hi[axis] } else { lo[axis] };
                q[(axis + 1) % 3] = if i == 1 { hi[(axis + 1) % 3] } else { lo[(axis + 1) % 3] };
                q[(axis + 2) % 3] = if j == 1 { hi[(axis + 2) % 3] } else { lo[(axis + 2) % 3] };
                p.push(q.as_vec3());
            }
            // (e1 x e2) points along +axis for this order: keep it on the high side.
            if high {
                f.extend([[k, k + 1, k + 2], [k, k + 2, k + 3]]);
            } else {
                f.extend([[k, k + 2, k + 1], [k, k + 3, k + 2]]);
            }
        }
    }
    (p, f)
}

/// Every `t > 0` where the ray meets a triangle of the soup (Moller-Trumbore
/// in f64, brute force over all triangles: independent of the crate's BVH).
fn all_hits(soup: &Soup, o: DVec3, d: DVec3) -> Vec<f64> {
    let mut ts = Vec::new();
    for t in &soup.1 {
        let [a, b, c] = t.map(|i| soup.0[i as usize].as_dvec3());
        let (e1, e2) = (b - a, c - a);
        let pv = d.cross(e2);
        let det = e1.dot(pv);
        if det.abs() < 1e-300 {
            continue;
        }
        let s = o - a;
        let u = s.dot(pv) / det;
        let q = s.cross(e1);
        let v = d.dot(q) / det;
        let tt = e2.dot(q) / det;
        if u >= 0.0 && v >= 0.0 && u + v <= 1.0 && tt > 0.0 {
            ts.push(tt);
        }
    }
    ts.sort_by(f64::total_cmp);
    ts
}

/// The chord of a convex soup along a ray, mm (0 for a miss).
fn chord(soup: &Soup, o: DVec3, d: DVec3) -> f64 {
    let ts = all_hits(soup, o, d);
    if ts.len() < 2 { 0.0 } else { ts[ts.len() - 1] - ts[0] }
}

fn no_cancel() -> AtomicBool {
    AtomicBool::new(false)
}

fn spec(spp: u32, seed: u64, max_depth: Option<u32>) -> RenderSpec {
    RenderSpec { spp, seed, max_depth }
}

fn render(r: &MeshReference, cam: &MeshCamera, w: usize, h: usize, s: &RenderSpec) -> MeshRenderOutput {
    let out = r.render(cam, w, h, s, &|_| {}, &no_cancel()).expect("render");
    assert_eq!(out.stats.truncated_paths, 0);
    assert_eq!(out.missing_exits, 0, "a boundary walk lost its exit");
    out
}

/// Mean and standard error of the mean over the pixels `keep` selects (by index).
fn average(mean: &[[f32; 3]], se: &[[f32; 3]], keep: impl Fn(usize) -> bool) -> ([f64; 3], [f64; 3]) {
    let (mut m, mut v, mut n) = ([0.0; 3], [0.0; 3], 0.0);
    for i in (0..mean.len()).filter(|i| keep(*i)) {
        n += 1.0;
        for c in 0..3 {
            m[c] += mean[i][c] as f64;
            v[c] += (se[i][c] as f64).powi(2);
        }
    }
    assert!(n > 0.0, "no pixel selected");
    (m.map(|x| x / n), v.map(|x| x.sqrt() / n))
}

/// Asserts `got` is within `K_MEAN` combined standard errors of `want` (per channel).
fn assert_close(label: &str, got: ([f64; 3], [f64; 3]), want: ([f64; 3], [f64; 3])) {
    for c in 0..3 {
        let se = (got.1[c].powi(2) + want.1[c].powi(2)).sqrt();
        let z = (got.0[c] - want.0[c]) / se;
        println!(
            "{label}[{c}]: {:.6} +- {:.6} vs {:.6} +- {:.6} (z = {z:+.2})",
            got.0[c], got.1[c], want.0[c], want.1[c]
        );
        // K_MEAN = 4 combined standard errors.
        assert!(se > 0.0 && z.abs() < K_MEAN, "{label}[{c}]: {got:?} vs {want:?}, z = {z}");
    }
}

/// Asserts every pixel is within `K_PIXEL` standard errors of `want(pixel, channel)`
/// (exactly equal where its standard error is 0); returns the largest |z|.
fn assert_pixels(label: &str, out: &MeshRenderOutput, want: impl Fn(usize, usize) -> f64) -> f64 {
    let mut max_z = 0.0f64;
    for i in 0..out.mean.data.len() {
        for c in 0..3 {
            let (m, se, w) = (out.mean.data[i][c] as f64, out.stderr.data[i][c] as f64, want(i, c));
            if se == 0.0 {
                // A zero-variance pixel is exact up to f32 storage.
                assert!((m - w).abs() <= 1e-6 * w.abs().max(1e-30), "{label} pixel {i}[{c}]: {m}, want {w}");
                continue;
            }
            let z = (m - w) / se;
            max_z = max_z.max(z.abs());
            // K_PIXEL = 4.6 standard errors per pixel.
            assert!(z.abs() < K_PIXEL, "{label} pixel {i}[{c}]: {m} +- {se}, want {w} (z = {z})");
        }
    }
    println!("{label}: max |z| over pixels = {max_z:.2}");
    max_z
}

/// The camera rays as documented on `MeshCamera`: image coordinates
/// `(sx, sy)` in [-1, 1]^2, x right, y up (row 0 at the top).
fn camera_ray(cam: &MeshCamera, aspect: f64, sx: f64, sy: f64) -> (DVec3, DVec3) {
    match *cam {
        MeshCamera::Orthographic { centre, towards_camera, up, view_height } => {
            let f = -towards_camera.normalize();
            let right = f.cross(up).normalize();
            let up = right.cross(f);
            let p = centre + right * (sx * 0.5 * view_height * aspect) + up * (sy * 0.5 * view_height);
            (p - f * 1000.0, f)
        }
        MeshCamera::Perspective { position, look_at, up, fov_y_deg } => {
            let f = (look_at - position).normalize();
            let right = f.cross(up).normalize();
            let up = right.cross(f);
            let tan = (0.5 * fov_y_deg.to_radians()).tan();
            (position, (f + right * (sx * tan * aspect) + up * (sy * tan)).normalize())
        }
    }
}

const SPHERE_CENTRE: DVec3 = DVec3::new(1.0, -2.0, 3.0);

#[test]
fn a_pure_absorber_transmits_exp_minus_sigma_a_chord_exactly() {
    let radius = 10.0;
    let soup = icosphere(SPHERE_CENTRE, radius, 3);
    let sigma_a = [0.05f32, 0.1, 0.2];
    let medium = HomogeneousCore { sigma_s: [0.0; 3], sigma_a, g: 0.3 };
    let r = MeshReference::new(&soup.0, &soup.1, &medium, &[], Some([1.0; 3])).unwrap();
    // Probe rays at distance b from the centre, along an oblique direction.
    let d = DVec3::new(0.3, -0.4, -0.866).normalize();
    let side = d.cross(DVec3::X).normalize();
    for b in [0.0, 2.5, 5.0, 7.5, 9.5] {
        let o = SPHERE_CENTRE + side * b - d * 50.0;
        let len = chord(&soup, o, d);
        let sphere = 2.0 * (radius * radius - b * b).sqrt();
        for c in 0..3 {
            let want = (-(sigma_a[c] as f64) * len).exp();
            let mut rng = Stream::new(1, b.to_bits(), c as u64);
            let got = r.radiance(o, d, c, None, &mut rng).unwrap();
            let again = r.radiance(o, d, c, None, &mut rng).unwrap();
            println!("b = {b}: chord {len:.6} mm (sphere {sphere:.6}), [{c}] {got:.12} vs {want:.12}");
            // Exact: relative 1e-9, and the same value from any random stream.
            assert!((got - want).abs() <= 1e-9 * want && got == again, "b = {b} [{c}]: {got} vs {want}");
        }
    }
    // A ray that misses reads the environment.
    let o = SPHERE_CENTRE + side * 10.5 - d * 50.0;
    assert_eq!(r.radiance(o, d, 1, None, &mut Stream::new(1, 2, 3)).unwrap(), 1.0);

    // Images: every pixel is the footprint average of exp(-sigma_a chord)
    // (1 off the object), here by a 16 x 16 midpoint rule per pixel. The
    // object is off the image centre, so a flipped or mirrored camera fails.
    let cams = [
        MeshCamera::Orthographic {
            centre: SPHERE_CENTRE + DVec3::new(3.0, 0.0, -2.0),
            towards_camera: DVec3::new(0.2, 1.0, 0.1),
            up: DVec3::Z,
            view_height: 26.0,
        },
        MeshCamera::Perspective {
            position: SPHERE_CENTRE + DVec3::new(5.0, -40.0, 10.0),
            look_at: SPHERE_CENTRE + DVec3::new(2.0, 0.0, -3.0),
            up: DVec3::new(0.1, 0.0, 1.0),
            fov_y_deg: 38.0,
        },
    ];
    for (n, cam) in cams.iter().enumerate() {
        let (w, h) = (10, 8);
        let spp = 1024;
        let out = render(&r, cam, w, h, &spec(spp, 7 + n as u64, None));
        // Per pixel, by a 16 x 16 midpoint rule over its footprint: the mean
        // and mean square of exp(-sigma_a chord) per channel, and the covered
        // fraction. The variance gives the pixel's true standard error.
        let q = 16;
        let quad: Vec<([f64; 3], [f64; 3], f64)> = (0..w * h)
            .map(|pixel| {
                let (col, row) = (pixel % w, pixel / w);
                let (mut m1, mut m2, mut hit) = ([0.0; 3], [0.0; 3], 0.0);
                let wq = 1.0 / (q * q) as f64;
                for a in 0..q {
                    for b in 0..q {
                        let sx = 2.0 * (col as f64 + (a as f64 + 0.5) / q as f64) / w as f64 - 1.0;
                        let sy = 1.0 - 2.0 * (row as f64 + (b as f64 + 0.5) / q as f64) / h as f64;
                        let (o, d) = camera_ray(cam, w as f64 / h as f64, sx, sy);
                        let len = chord(&soup, o, d);
                        hit += (len > 0.0) as u32 as f64 * wq;
                        for c in 0..3 {
                            let t = (-(sigma_a[c] as f64) * len).exp();
                            m1[c] += t * wq;
                            m2[c] += t * t * wq;
                        }
                    }
                }
                (m1, m2, hit)
            })
            .collect();
        let (mut background, mut covered, mut max_z, mut se_ratio) = (0, 0, 0.0f64, (f64::INFINITY, 0.0f64));
        for i in 0..w * h {
            let (want, sq, f) = quad[i];
            if out.coverage[i] == 0.0 {
                background += 1;
                // Background reads the environment exactly, with standard error 0,
                // and missing all 3 spp rays must have had a chance of at least 1e-4.
                assert_eq!((out.mean.data[i], out.stderr.data[i]), ([1.0; 3], [0.0; 3]), "pixel {i}");
                assert!((1.0 - f).powi(3 * spp as i32) >= 1e-4, "pixel {i}: all rays missed, covered {f}");
                continue;
            }
            covered += (out.coverage[i] == 1.0) as usize;
            for c in 0..3 {
                let (m, se) = (out.mean.data[i][c] as f64, out.stderr.data[i][c] as f64);
                let se_true = ((sq[c] - want[c] * want[c]).max(0.0) / spp as f64).sqrt();
                // The larger of the reported and the true standard error: a
                // silhouette pixel hit by only a few rays reports an unreliable one
                // (0 when none hit; the grid can miss a sliver: then both are 0).
                let z = if m == want[c] { 0.0 } else { (m - want[c]) / se.max(se_true) };
                max_z = max_z.max(z.abs());
                // K_PIXEL = 4.6 standard errors per pixel.
                assert!(z.abs() < K_PIXEL, "camera {n} pixel {i}[{c}]: {m} +- {se}, want {} (z = {z})", want[c]);
                if f == 1.0 {
                    // Inside the silhouette, the reported standard error is the true one, within 25 %.
                    let ratio = se / se_true;
                    se_ratio = (se_ratio.0.min(ratio), se_ratio.1.max(ratio));
                    assert!((0.75..1.25).contains(&ratio), "pixel {i}[{c}]: se {se} vs true {se_true}");
                }
            }
        }
        println!(
            "absorber camera {n}: {background} background, {covered} covered pixels of {}; max |z| = {max_z:.2}; \
             reported / true se in [{:.3}, {:.3}]",
            w * h,
            se_ratio.0,
            se_ratio.1
        );
        assert!(background >= 8 && covered >= 8, "the view should show both");
    }
}

/// The length inside a closed soup along a ray starting outside, from all
/// its hits sorted (entry, exit, entry, exit, ...), mm.
fn inside_length(soup: &Soup, o: DVec3, d: DVec3) -> (f64, usize) {
    let ts = all_hits(soup, o, d);
    assert!(ts.len() % 2 == 0, "a ray from outside must cross a closed surface an even number of times");
    (ts.chunks(2).map(|p| p[1] - p[0]).sum(), ts.len())
}

#[test]
fn a_pure_absorber_torus_sums_every_inside_segment() {
    // Non-convex: rays cross the ring twice (4 hits); the camera ray must
    // re-enter after leaving the near side.
    let soup = torus(6.0, 2.5, 48, 24);
    let sigma_a = [0.05f32, 0.1, 0.2];
    let medium = HomogeneousCore { sigma_s: [0.0; 3], sigma_a, g: 0.0 };
    let r = MeshReference::new(&soup.0, &soup.1, &medium, &[], Some([1.0; 3])).unwrap();
    let mut crossings = 0;
    for (n, (o, d)) in [
        (DVec3::new(-20.0, 0.1, 0.2), DVec3::X),
        (DVec3::new(-20.0, -3.0, 1.0), DVec3::new(1.0, 0.3, -0.05)),
        (DVec3::new(-15.0, 12.0, 6.0), DVec3::new(1.0, -0.8, -0.4)),
        (DVec3::new(0.3, -0.2, 20.0), -DVec3::Z),
    ]
    .into_iter()
    .enumerate()
    {
        let d = d.normalize();
        let (len, hits) = inside_length(&soup, o, d);
        crossings = crossings.max(hits);
        for c in 0..3 {
            let want = (-(sigma_a[c] as f64) * len).exp();
            let got = r.radiance(o, d, c, None, &mut Stream::new(2, n as u64, c as u64)).unwrap();
            println!("torus ray {n}: {hits} hits, inside {len:.6} mm, [{c}] {got:.12} vs {want:.12}");
            // Exact: relative 1e-9.
            assert!((got - want).abs() <= 1e-9 * want, "ray {n} [{c}]: {got} vs {want}");
        }
    }
    assert_eq!(crossings, 4, "some ray should cross both sides of the ring");
}

fn furnace(label: &str, soup: &Soup, medium: HomogeneousCore, cam: MeshCamera, spp: u32) {
    let r = MeshReference::new(&soup.0, &soup.1, &medium, &[], Some([1.0; 3])).unwrap();
    let out = render(&r, &cam, 8, 8, &spec(spp, 11, None));
    // Every pixel, on the object or not, reads 1.
    assert_pixels(label, &out, |_, _| 1.0);
    let covered = average(&out.mean.data, &out.stderr.data, |i| out.coverage[i] == 1.0);
    let n = out.coverage.iter().filter(|c| **c == 1.0).count();
    assert!(n >= 16, "{label}: only {n} covered pixels");
    assert_close(&format!("{label} covered mean ({n} px)"), covered, ([1.0; 3], [0.0; 3]));
    let events = out.stats.collisions as f64 / out.stats.paths as f64;
    println!("{label}: {events:.1} scattering events per path, {:.2} s", out.stats.seconds);
    assert!(events > 3.0, "the furnace should be optically thick");
}

#[test]
fn b_white_furnace_sphere_reads_one() {
    let soup = icosphere(SPHERE_CENTRE, 5.0, 3);
    let medium = HomogeneousCore { sigma_s: [0.5, 1.5, 4.0], sigma_a: [0.0; 3], g: 0.6 };
    let cam = MeshCamera::Orthographic {
        centre: SPHERE_CENTRE,
        towards_camera: DVec3::new(0.3, 0.2, 1.0),
        up: DVec3::Y,
        view_height: 9.0,
    };
    furnace("furnace sphere", &soup, medium, cam, 512);
}

#[test]
fn b_white_furnace_torus_reads_one() {
    // Non-convex: seen obliquely, paths and shadow rays cross the ring
    // several times; a missed re-entry or a shadow ray that stops at its
    // first exit breaks energy conservation.
    let soup = torus(6.0, 2.5, 48, 24);
    let medium = HomogeneousCore { sigma_s: [0.3, 1.0, 3.0], sigma_a: [0.0; 3], g: 0.3 };
    let cam = MeshCamera::Orthographic {
        centre: DVec3::ZERO,
        towards_camera: DVec3::new(0.0, 1.0, 0.6),
        up: DVec3::Z,
        view_height: 14.0,
    };
    furnace("furnace torus", &soup, medium, cam, 512);
}

/// The slab of the same medium and thickness `d` over an absorber: the mean
/// of a `2 x 2` tile render with its standard error.
fn slab_reference(
    medium: &HomogeneousCore,
    d: f64,
    light: DirectionalLight,
    w_v: DVec3,
    spp: u32,
    max_depth: Option<u32>,
) -> ([f64; 3], [f64; 3]) {
    let st = medium.sigma_t();
    let voxel = Voxel {
        sigma_t: st.map(|x| x as f32),
        albedo: [0, 1, 2].map(|c| medium.sigma_s[c] / st[c] as f32),
        g: medium.g,
    };
    let vol = BaseVolume::filled([1, 1, 1], d, voxel);
    let out: RenderOutput =
        render_slab(&vol, &Below::Absorber, &[light], w_v, 2, 2, &spec(spp, 5, max_depth), &|_| {}, &no_cancel())
            .unwrap();
    average(&out.mean.data, &out.stderr.data, |_| true)
}

const SLAB_MEDIUM: HomogeneousCore = HomogeneousCore { sigma_s: [1.5, 0.8, 3.0], sigma_a: [0.1, 0.3, 0.05], g: 0.5 };
const THICKNESS: f64 = 1.0;

/// The big thin box: 400 x 400 mm, top face `z = 0`, thickness `THICKNESS`.
fn big_box() -> Soup {
    cuboid(DVec3::new(-200.0, -200.0, -THICKNESS), DVec3::new(200.0, 200.0, 0.0))
}

/// A mesh render of the box's top centre seen from `w_v`: image mean and its standard error.
fn box_render(light: DirectionalLight, w_v: DVec3, spp: u32, max_depth: Option<u32>) -> ([f64; 3], [f64; 3]) {
    let soup = big_box();
    let r = MeshReference::new(&soup.0, &soup.1, &SLAB_MEDIUM, &[light], None).unwrap();
    let cam = MeshCamera::Orthographic { centre: DVec3::ZERO, towards_camera: w_v, up: DVec3::Y, view_height: 2.0 };
    let out = render(&r, &cam, 4, 4, &spec(spp, 3, max_depth));
    assert!(out.coverage.iter().all(|c| *c == 1.0));
    println!("box render: {:.2} s", out.stats.seconds);
    average(&out.mean.data, &out.stderr.data, |_| true)
}

fn dir(theta_deg: f64, phi_deg: f64) -> DVec3 {
    let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
    DVec3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos())
}

#[test]
fn c_a_big_thin_box_matches_the_slab_reference() {
    for (label, light) in [
        ("normal light", DirectionalLight { direction: DVec3::Z, irradiance: [1.0; 3] }),
        ("oblique light", DirectionalLight { direction: dir(50.0, 30.0), irradiance: [1.0, 0.5, 2.0] }),
    ] {
        let mesh = box_render(light, DVec3::Z, 1024, None);
        let slab = slab_reference(&SLAB_MEDIUM, THICKNESS, light, DVec3::Z, 1 << 14, None);
        assert_close(&format!("box vs slab, {label}"), mesh, slab);
    }
}

#[test]
fn d_single_scattering_matches_the_closed_form() {
    let st = SLAB_MEDIUM.sigma_t();
    for (label, w_l, w_v) in
        [("normal view", dir(30.0, 0.0), DVec3::Z), ("oblique view", dir(60.0, 180.0), dir(40.0, 20.0))]
    {
        let light = DirectionalLight { direction: w_l, irradiance: [1.0, 2.0, 0.5] };
        let got = box_render(light, w_v, 256, Some(1));
        // PHYSICS.md: alpha p mu_l / (mu_l + mu_v) (1 - exp(-sigma_t d (1/mu_l + 1/mu_v))) E.
        let want = [0, 1, 2].map(|c| {
            let alpha = SLAB_MEDIUM.sigma_s[c] as f64 / st[c];
            let (ml, mv) = (w_l.z, w_v.z);
            alpha * hg(-w_l.dot(w_v), SLAB_MEDIUM.g as f64) * ml / (ml + mv)
                * (1.0 - (-st[c] * THICKNESS * (1.0 / ml + 1.0 / mv)).exp())
                * light.irradiance[c] as f64
        });
        assert_close(&format!("single scattering, {label}"), got, (want, [0.0; 3]));
    }
    // max_depth 0: nothing but unscattered light, and the lights are not seen directly.
    let light = DirectionalLight { direction: DVec3::Z, irradiance: [1.0; 3] };
    let zero = box_render(light, DVec3::Z, 2, Some(0));
    assert_eq!(zero, ([0.0; 3], [0.0; 3]));
}

#[test]
fn f_another_part_of_the_object_shadows_exactly() {
    // The big thin box plus a second box of the same medium floating above
    // it, off to the side: out of the camera's view (normal view of |x| < 1)
    // but across the light's path, which it crosses through its bottom and
    // top faces, for a length D / mu_l. Single scattering in the slab is then
    // the closed form times exp(-sigma_t D / mu_l): a shadow ray that stops
    // at its first exit would miss the factor.
    let depth_upper = 0.5;
    let mut soup = big_box();
    let upper = cuboid(DVec3::new(2.0, -200.0, 5.0), DVec3::new(300.0, 200.0, 5.0 + depth_upper));
    let k = soup.0.len() as u32;
    soup.0.extend(&upper.0);
    soup.1.extend(upper.1.iter().map(|t| t.map(|i| i + k)));
    let w_l = dir(60.0, 0.0);
    let light = DirectionalLight { direction: w_l, irradiance: [1.0, 2.0, 0.5] };
    let r = MeshReference::new(&soup.0, &soup.1, &SLAB_MEDIUM, &[light], None).unwrap();
    let cam =
        MeshCamera::Orthographic { centre: DVec3::ZERO, towards_camera: DVec3::Z, up: DVec3::Y, view_height: 2.0 };
    let out = render(&r, &cam, 4, 4, &spec(256, 9, Some(1)));
    assert!(out.coverage.iter().all(|c| *c == 1.0));
    let got = average(&out.mean.data, &out.stderr.data, |_| true);
    let st = SLAB_MEDIUM.sigma_t();
    let want = [0, 1, 2].map(|c| {
        let alpha = SLAB_MEDIUM.sigma_s[c] as f64 / st[c];
        let (ml, mv) = (w_l.z, 1.0);
        let single = alpha * hg(-w_l.z, SLAB_MEDIUM.g as f64) * ml / (ml + mv)
            * (1.0 - (-st[c] * THICKNESS * (1.0 / ml + 1.0 / mv)).exp())
            * light.irradiance[c] as f64;
        single * (-st[c] * depth_upper / ml).exp()
    });
    assert_close("single scattering shadowed by a second box", got, (want, [0.0; 3]));
}

#[test]
fn e_deterministic_whatever_the_thread_count() {
    let soup = torus(6.0, 2.5, 24, 12);
    let medium = HomogeneousCore { sigma_s: [0.8, 1.2, 2.0], sigma_a: [0.05, 0.1, 0.2], g: 0.4 };
    let light = DirectionalLight { direction: DVec3::new(0.3, 0.5, 1.0), irradiance: [1.0, 2.0, 3.0] };
    let r = MeshReference::new(&soup.0, &soup.1, &medium, &[light], Some([0.2, 0.1, 0.3])).unwrap();
    let cam = MeshCamera::Perspective {
        position: DVec3::new(3.0, -25.0, 12.0),
        look_at: DVec3::ZERO,
        up: DVec3::Z,
        fov_y_deg: 45.0,
    };
    let go = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| render(&r, &cam, 7, 5, &spec(6, seed, None)))
    };
    let (a, b) = (go(1, 5), go(2, 5));
    assert_eq!(a.mean, b.mean);
    assert_eq!(a.stderr, b.stderr);
    assert_eq!(a.coverage, b.coverage);
    assert_eq!(a.stats.collisions, b.stats.collisions);
    assert_eq!(a.stats.paths, 7 * 5 * 6 * 3);
    assert!(a.coverage.contains(&0.0) && a.coverage.contains(&1.0));
    let c = go(2, 6);
    assert_ne!(a.mean, c.mean);
}

#[test]
fn rejects_bad_input_and_honours_cancel_and_progress() {
    let soup = icosphere(SPHERE_CENTRE, 5.0, 1);
    let medium = HomogeneousCore { sigma_s: [1.0; 3], sigma_a: [0.1; 3], g: 0.0 };
    let light = [DirectionalLight { direction: DVec3::Z, irradiance: [1.0; 3] }];
    let new = |p: &[Vec3], f: &[[u32; 3]], m: &HomogeneousCore, l: &[DirectionalLight], env: Option<[f32; 3]>| {
        MeshReference::new(p, f, m, l, env).map(|_| ()).map_err(|e| e.to_string())
    };
    assert_eq!(new(&soup.0, &soup.1, &medium, &light, None), Ok(()));
    let err = |r: Result<(), String>, want: &str| {
        let e = r.unwrap_err();
        assert!(e.contains(want), "{e:?} should mention {want:?}");
    };
    // Open, inside-out, empty or out-of-range meshes.
    err(new(&soup.0, &soup.1[1..], &medium, &light, None), "not closed");
    let flipped: Vec<[u32; 3]> = soup.1.iter().map(|[a, b, c]| [*a, *c, *b]).collect();
    err(new(&soup.0, &flipped, &medium, &light, None), "counter-clockwise");
    err(new(&soup.0, &[], &medium, &light, None), "no triangles");
    let mut bad = soup.1.clone();
    bad[3][1] = 10_000;
    err(new(&soup.0, &bad, &medium, &light, None), "triangles[3]");
    let mut nan = soup.0.clone();
    nan[2].y = f32::NAN;
    err(new(&nan, &soup.1, &medium, &light, None), "positions[2]");
    // Non-finite or out-of-range parameters.
    let m = HomogeneousCore { sigma_s: [1.0, f32::NAN, 1.0], ..medium };
    err(new(&soup.0, &soup.1, &m, &light, None), "medium.sigma_s[1]");
    err(new(&soup.0, &soup.1, &HomogeneousCore { g: 1.0, ..medium }, &light, None), "medium.g");
    let zero = [DirectionalLight { direction: DVec3::ZERO, irradiance: [1.0; 3] }];
    err(new(&soup.0, &soup.1, &medium, &zero, None), "lights[0].direction");
    let neg = [DirectionalLight { direction: DVec3::Z, irradiance: [1.0, -1.0, 1.0] }];
    err(new(&soup.0, &soup.1, &medium, &neg, None), "lights[0].irradiance");
    err(new(&soup.0, &soup.1, &medium, &light, Some([f32::INFINITY; 3])), "environment");

    let r = MeshReference::new(&soup.0, &soup.1, &medium, &light, Some([0.5; 3])).unwrap();
    assert!(r.contains(SPHERE_CENTRE) && !r.contains(SPHERE_CENTRE + DVec3::X * 5.5));
    let ortho =
        MeshCamera::Orthographic { centre: SPHERE_CENTRE, towards_camera: DVec3::Z, up: DVec3::Y, view_height: 12.0 };
    let run = |cam: &MeshCamera, w: usize, s: &RenderSpec, cancel: &AtomicBool| {
        r.render(cam, w, 3, s, &|_| {}, cancel).map(|_| ()).map_err(|e| e.to_string())
    };
    let s = spec(4, 1, None);
    let no = no_cancel();
    assert_eq!(run(&ortho, 3, &s, &no), Ok(()));
    err(run(&ortho, 3, &spec(0, 1, None), &no), "spp");
    err(run(&ortho, 3, &spec(1, 1, None), &no), "spp");
    err(run(&ortho, 0, &s, &no), "image");
    err(run(&ortho, 9000, &s, &no), "image");
    let persp = |position: DVec3, look_at: DVec3, up: DVec3, fov_y_deg: f64| MeshCamera::Perspective {
        position,
        look_at,
        up,
        fov_y_deg,
    };
    let (out_pos, target) = (SPHERE_CENTRE - DVec3::Y * 30.0, SPHERE_CENTRE + DVec3::Y * 10.0);
    err(run(&persp(SPHERE_CENTRE + DVec3::X, target, DVec3::Z, 40.0), 3, &s, &no), "inside the object");
    assert_eq!(run(&persp(out_pos, target, DVec3::Z, 40.0), 3, &s, &no), Ok(()));
    err(run(&persp(out_pos, target, DVec3::Z, 180.0), 3, &s, &no), "fov_y_deg");
    err(run(&persp(out_pos, target, DVec3::Y, 40.0), 3, &s, &no), "parallel");
    err(run(&persp(out_pos, out_pos, DVec3::Z, 40.0), 3, &s, &no), "look_at");
    let o2 =
        MeshCamera::Orthographic { centre: SPHERE_CENTRE, towards_camera: DVec3::Z, up: DVec3::Y, view_height: 0.0 };
    err(run(&o2, 3, &s, &no), "view_height");
    let o3 = MeshCamera::Orthographic {
        centre: DVec3::new(f64::NAN, 0.0, 0.0),
        towards_camera: DVec3::Z,
        up: DVec3::Y,
        view_height: 1.0,
    };
    err(run(&o3, 3, &s, &no), "centre");
    assert!(matches!(r.render(&ortho, 3, 3, &s, &|_| {}, &AtomicBool::new(true)), Err(ReferenceError::Cancelled)));
    let last = std::sync::Mutex::new(0.0);
    r.render(&ortho, 5, 4, &s, &|f| *last.lock().unwrap() = f, &no).unwrap();
    assert_eq!(*last.lock().unwrap(), 1.0);
    // Probing one ray: bad channel or direction.
    let mut rng = Stream::new(1, 1, 1);
    assert!(r.radiance(DVec3::ZERO, DVec3::Z, 3, None, &mut rng).is_err());
    assert!(r.radiance(DVec3::ZERO, DVec3::ZERO, 0, None, &mut rng).is_err());
    assert!(r.radiance(DVec3::splat(f64::NAN), DVec3::Z, 0, None, &mut rng).is_err());
}
