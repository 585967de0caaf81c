//! Spherical harmonics against PHYSICS.md ("Spherical harmonics") and exact
//! identities. Everything here is deterministic (quadratures that are exact
//! for the integrands, fixed-seed directions); each tolerance says why.

use glam::{DMat3, DQuat, DVec3};
use srtf::sampling::{Stream, uniform_sphere};
use srtf::sh::{self, Extrema, Rotation, ShError, Window};
use std::f64::consts::PI;

/// Fixed-seed uniform directions.
fn directions(n: usize, seed: u64) -> Vec<DVec3> {
    let mut s = Stream::new(seed, 0, 0);
    (0..n).map(|_| uniform_sphere(s.next2())).collect()
}

/// Fixed-seed rotations (uniform unit quaternions).
fn rotations(n: usize, seed: u64) -> Vec<DMat3> {
    let mut s = Stream::new(seed, 1, 0);
    (0..n)
        .map(|_| {
            let g = |s: &mut Stream| {
                let [a, b] = s.next2();
                (-2.0 * (1.0 - a).ln()).sqrt() * (2.0 * PI * b).cos()
            };
            let q = DQuat::from_xyzw(g(&mut s), g(&mut s), g(&mut s), g(&mut s)).normalize();
            DMat3::from_quat(q)
        })
        .collect()
}

/// Legendre polynomial `P_l(t)` by the three-term recurrence.
fn legendre(l: usize, t: f64) -> f64 {
    let (mut p0, mut p1) = (1.0, t);
    if l == 0 {
        return 1.0;
    }
    for k in 2..=l {
        (p0, p1) = (p1, ((2 * k - 1) as f64 * t * p1 - (k - 1) as f64 * p0) / k as f64);
    }
    p1
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max)
}

/// Dense row-major product of two `n x n` matrices.
fn matmul(a: &[f64], b: &[f64], n: usize) -> Vec<f64> {
    let mut c = vec![0.0; n * n];
    for i in 0..n {
        for k in 0..n {
            for j in 0..n {
                c[i * n + j] += a[i * n + k] * b[k * n + j];
            }
        }
    }
    c
}

fn transpose(a: &[f64], n: usize) -> Vec<f64> {
    (0..n * n).map(|k| a[(k % n) * n + k / n]).collect()
}

fn identity(n: usize) -> Vec<f64> {
    (0..n * n).map(|k| if k % n == k / n { 1.0 } else { 0.0 }).collect()
}

#[test]
fn basis_is_orthonormal_over_the_quadrature() {
    // The quadrature of order n is exact for products of n-band SH, so the
    // Gram matrix is the identity to rounding (measured ~1e-15).
    for bands in [4, 8, sh::MAX_BANDS] {
        let n = sh::count(bands);
        let mut gram = vec![0.0; n * n];
        for (d, w) in sh::sphere_quadrature(bands) {
            let y = sh::eval_vec(bands, d).unwrap();
            for i in 0..n {
                for j in 0..n {
                    gram[i * n + j] += w * y[i] * y[j];
                }
            }
        }
        let err = max_abs_diff(&gram, &identity(n));
        assert!(err < 1e-12, "{bands} bands: max |Gram - I| = {err}");
    }
    // The weights sum to the sphere's solid angle.
    let total: f64 = sh::sphere_quadrature(7).iter().map(|p| p.1).sum();
    assert!((total - 4.0 * PI).abs() < 1e-13);
}

#[test]
fn constants_of_physics_md_hold_at_random_directions() {
    // PHYSICS.md's constants have 6 decimals: each is within 5e-7 of the true
    // one (0.315392 is 1.4e-6 relative off), so |y - c p| <= 5e-7 |p| + rounding.
    type Poly = fn(f64, f64, f64) -> f64;
    let table: [(f64, Poly); 16] = [
        (0.282095, |_, _, _| 1.0),
        (0.488603, |_, y, _| y),
        (0.488603, |_, _, z| z),
        (0.488603, |x, _, _| x),
        (1.092548, |x, y, _| x * y),
        (1.092548, |_, y, z| y * z),
        (0.315392, |_, _, z| 3.0 * z * z - 1.0),
        (1.092548, |x, _, z| x * z),
        (0.546274, |x, y, _| x * x - y * y),
        (0.590044, |x, y, _| y * (3.0 * x * x - y * y)),
        (2.890611, |x, y, z| x * y * z),
        (0.457046, |x, y, z| y * (4.0 * z * z - x * x - y * y)),
        (0.373176, |x, y, z| z * (2.0 * z * z - 3.0 * x * x - 3.0 * y * y)),
        (0.457046, |x, y, z| x * (4.0 * z * z - x * x - y * y)),
        (1.445306, |x, y, z| z * (x * x - y * y)),
        (0.590044, |x, y, _| x * (x * x - 3.0 * y * y)),
    ];
    for d in directions(1000, 11) {
        // The fast path (4 bands) and the general recurrence.
        for y in [sh::eval_vec(4, d).unwrap(), sh::eval_recurrence(4, d).unwrap()] {
            for (i, (c, p)) in table.iter().enumerate() {
                let p = p(d.x, d.y, d.z);
                assert!((y[i] - c * p).abs() <= 5e-7 * p.abs() + 1e-15, "y_{i}({d}) = {} vs {}", y[i], c * p);
            }
        }
    }
}

#[test]
fn fast_path_and_recurrence_agree_and_satisfy_the_addition_theorem() {
    let dirs = directions(200, 12);
    for &d in &dirs {
        let fast = sh::eval_vec(4, d).unwrap();
        let slow = sh::eval_recurrence(4, d).unwrap();
        assert!(max_abs_diff(&fast, &slow) < 1e-14);
        for b in 1..4 {
            assert_eq!(sh::eval_vec(b, d).unwrap()[..], fast[..sh::count(b)]);
        }
    }
    // sum_m y_lm(a) y_lm(b) = (2l + 1)/(4 pi) P_l(a . b) for every band up to
    // the limit: independent of sign conventions, sensitive to every |y_lm|.
    let n = sh::MAX_BANDS;
    for pair in dirs.chunks(2) {
        let (a, b) = (sh::eval_vec(n, pair[0]).unwrap(), sh::eval_vec(n, pair[1]).unwrap());
        for l in 0..n {
            let s: f64 = (l * l..(l + 1) * (l + 1)).map(|i| a[i] * b[i]).sum();
            let e = (2 * l + 1) as f64 / (4.0 * PI) * legendre(l, pair[0].dot(pair[1]));
            assert!((s - e).abs() < 1e-12, "l = {l}: {s} vs {e}");
        }
        // Zonal functions: y_l0 = sqrt((2l + 1)/(4 pi)) P_l(z).
        for l in 0..n {
            let e = ((2 * l + 1) as f64 / (4.0 * PI)).sqrt() * legendre(l, pair[0].z);
            assert!((a[sh::index(l, 0)] - e).abs() < 1e-12);
        }
    }
}

#[test]
fn bad_input_is_refused_or_normalised() {
    assert_eq!(sh::eval_vec(sh::MAX_BANDS + 1, DVec3::Z), Err(ShError::TooManyBands(17)));
    assert!(matches!(sh::eval_vec(4, DVec3::ZERO), Err(ShError::Direction(_))));
    assert!(matches!(sh::eval_vec(4, DVec3::new(f64::NAN, 0.0, 1.0)), Err(ShError::Direction(_))));
    assert!(matches!(sh::eval_vec(4, DVec3::new(f64::INFINITY, 0.0, 1.0)), Err(ShError::Direction(_))));
    // A non-unit direction is normalised.
    let d = DVec3::new(0.3, -1.2, 2.0);
    assert!(max_abs_diff(&sh::eval_vec(6, 7.5 * d).unwrap(), &sh::eval_vec(6, d.normalize()).unwrap()) < 1e-14);
    let mut short = [0.0; 8];
    assert_eq!(sh::eval(3, DVec3::Z, &mut short), Err(ShError::Buffer { needed: 9, got: 8 }));
    assert_eq!(sh::bands_of(10), Err(ShError::Coefficients(10)));
    assert!(sh::reconstruct(&[0.0; 17 * 17], DVec3::Z).is_err());
    assert!(Rotation::new(4, DMat3::from_diagonal(DVec3::splat(2.0))).is_err());
    assert!(Rotation::new(4, DMat3::from_diagonal(DVec3::new(1.0, f64::NAN, 1.0))).is_err());
    let q = sh::sphere_quadrature(2).into_iter().chain([(DVec3::ZERO, 1.0)]);
    assert!(matches!(sh::project(2, q, |_| 1.0), Err(ShError::Direction(_))));
    assert!(matches!(sh::project_samples(2, [(DVec3::Z, f64::NAN, 1.0)]), Err(ShError::Weight(_))));
}

/// A quadrature of the cap of half-angle `delta` around `w`: Gauss-Legendre in
/// `cos(alpha)` times uniform azimuth; exact for the SH it is used on.
fn cap_quadrature(w: DVec3, delta: f64) -> Vec<(DVec3, f64)> {
    let (t1, t2) = w.any_orthonormal_pair();
    let c = delta.cos();
    let nphi = 32;
    let mut q = Vec::new();
    for (x, wx) in sh::gauss_legendre(16) {
        let t = c + (1.0 - c) * 0.5 * (x + 1.0);
        let r = (1.0 - t * t).sqrt();
        for k in 0..nphi {
            let phi = 2.0 * PI * k as f64 / nphi as f64;
            let d = t * w + r * (phi.cos() * t1 + phi.sin() * t2);
            q.push((d, wx * 0.5 * (1.0 - c) * 2.0 * PI / nphi as f64));
        }
    }
    q
}

#[test]
fn directional_light_is_the_limit_of_a_small_uniform_disc() {
    // The definition: a light of irradiance E from w is the limit of a disc of
    // radiance E / Omega over a cone of solid angle Omega around w. By
    // Funk-Hecke the disc's coefficients are E y_lm(w) s_l with
    // s_l = (P_{l-1}(c) - P_{l+1}(c)) / ((2l + 1)(1 - c)), c = cos(delta)
    // (exact; the cap quadrature integrates these polynomials exactly), and
    // s_l -> 1 as delta -> 0.
    let e = 2.5;
    let w = DVec3::new(0.3, -0.5, 0.8).normalize();
    let bands = 8;
    let light = sh::directional(bands, w, e).unwrap();
    assert!(max_abs_diff(&light, &sh::eval_vec(bands, w).unwrap().iter().map(|y| e * y).collect::<Vec<_>>()) == 0.0);
    for delta in [0.3, 1e-3] {
        let c: f64 = f64::cos(delta);
        let omega = 2.0 * PI * (1.0 - c);
        let disc = sh::project(bands, cap_quadrature(w, delta), |_| e / omega).unwrap();
        for l in 0..bands {
            let s =
                if l == 0 { 1.0 } else { (legendre(l - 1, c) - legendre(l + 1, c)) / ((2 * l + 1) as f64 * (1.0 - c)) };
            for i in l * l..(l + 1) * (l + 1) {
                // Rounding: 1 - c loses digits as delta shrinks (1e-16 / 5e-7).
                let tol = if delta > 0.1 { 1e-12 } else { 1e-8 };
                assert!((disc[i] - light[i] * s).abs() < tol, "delta {delta}, i {i}: {} vs {}", disc[i], light[i] * s);
                // And the limit: s_l = 1 - l(l+1) delta^2 / 4 + O(delta^4).
                if delta < 0.01 {
                    assert!((disc[i] - light[i]).abs() < 1e-5 * e, "i {i}");
                }
            }
        }
    }
}

#[test]
fn constant_environment_gives_sqrt_4pi_and_irradiance_pi() {
    let l = sh::project(4, sh::sphere_quadrature(4), |_| 1.0).unwrap();
    // Exact quadrature: L_00 = 2 sqrt(pi) = 3.54491 (PHYSICS.md's 3.5449 to 5 digits).
    assert!((l[0] - 2.0 * PI.sqrt()).abs() < 1e-13 && (l[0] - 3.5449).abs() < 5e-5, "{}", l[0]);
    assert!(l[1..].iter().all(|c| c.abs() < 1e-14));
    for n in directions(50, 13) {
        let e = sh::irradiance(&l, n).unwrap();
        assert!((e - PI).abs() < 1e-12, "{e}");
    }
}

/// Upper-hemisphere Gauss-Legendre quadrature (z in [0, 1]): exact for
/// `max(z, 0)` times SH, which the full-sphere rule (kink at z = 0) is not.
fn upper_hemisphere_quadrature(order: usize) -> Vec<(DVec3, f64)> {
    let mut q = Vec::new();
    for (x, wx) in sh::gauss_legendre(order) {
        let z = 0.5 * (x + 1.0);
        let r = (1.0 - z * z).sqrt();
        for k in 0..2 * order {
            let phi = 2.0 * PI * (k as f64 + 0.5) / (2 * order) as f64;
            q.push((DVec3::new(r * phi.cos(), r * phi.sin(), z), 0.5 * wx * PI / order as f64));
        }
    }
    q
}

#[test]
fn clamped_cosine_coefficients_and_factors() {
    let bands = sh::MAX_BANDS;
    let h = sh::project(bands, upper_hemisphere_quadrature(bands), |d| d.z.max(0.0)).unwrap();
    // PHYSICS.md's raw zonal coefficients, 4 decimals (so within 5e-5).
    for (l, e) in [0.8862, 1.0233, 0.4954, 0.0].iter().enumerate() {
        assert!((h[sh::index(l, 0)] - e).abs() < 5e-5, "l = {l}: {}", h[sh::index(l, 0)]);
    }
    // Zonal: the m != 0 coefficients vanish (exact quadrature: rounding only).
    for l in 0..bands {
        for m in 1..=l as i32 {
            assert!(h[sh::index(l, m)].abs() < 1e-14 && h[sh::index(l, -m)].abs() < 1e-14);
        }
    }
    // A_l = sqrt(4 pi / (2l + 1)) h_l for every band: checks the general formula.
    for l in 0..bands {
        let a = (4.0 * PI / (2 * l + 1) as f64).sqrt() * h[sh::index(l, 0)];
        assert!((a - sh::clamped_cosine_factor(l)).abs() < 1e-13, "l = {l}: {a} vs {}", sh::clamped_cosine_factor(l));
    }
    let a = sh::clamped_cosine_factors(7);
    let expect = [PI, 2.0 * PI / 3.0, PI / 4.0, 0.0, -PI / 24.0, 0.0, PI / 64.0];
    assert!(max_abs_diff(&a, &expect) < 1e-15);
}

#[test]
fn irradiance_of_a_sun_matches_the_clamped_cosine_to_truncation() {
    // E(n) = sum A_l E y(w) y(n) = E sum_l A_l (2l+1)/(4 pi) P_l(n . w): the
    // 4-band truncation of E max(n . w, 0); checked against that Legendre sum.
    let w = DVec3::new(-0.2, 0.9, 0.1).normalize();
    let sun = sh::directional(4, w, 3.0).unwrap();
    for n in directions(100, 14) {
        let t = n.dot(w);
        let e: f64 =
            (0..4).map(|l| sh::clamped_cosine_factor(l) * (2 * l + 1) as f64 / (4.0 * PI) * legendre(l, t)).sum();
        assert!((sh::irradiance(&sun, n).unwrap() - 3.0 * e).abs() < 1e-12);
    }
}

#[test]
fn rotation_matrices_are_orthogonal_and_compose() {
    let rs = rotations(6, 21);
    for bands in [1, 4, 9, sh::MAX_BANDS] {
        let n = sh::count(bands);
        for pair in rs.chunks(2) {
            let (m1, m2) = (Rotation::new(bands, pair[0]).unwrap(), Rotation::new(bands, pair[1]).unwrap());
            let (d1, d2) = (m1.to_dense(), m2.to_dense());
            // Exact quadrature: orthogonal to rounding (measured ~1e-15).
            let err = max_abs_diff(&matmul(&d1, &transpose(&d1, n), n), &identity(n));
            assert!(err < 1e-12, "{bands} bands: |M M^T - I| = {err}");
            // (f o R2^T) o R1^T = f o (R1 R2)^T.
            let m12 = Rotation::new(bands, pair[0] * pair[1]).unwrap().to_dense();
            let err = max_abs_diff(&m12, &matmul(&d1, &d2, n));
            assert!(err < 1e-12, "{bands} bands: |M(R1 R2) - M(R1) M(R2)| = {err}");
        }
    }
    // The identity, and a reflection: -I scales band l by (-1)^l.
    let n = sh::count(5);
    assert!(max_abs_diff(&Rotation::new(5, DMat3::IDENTITY).unwrap().to_dense(), &identity(n)) < 1e-14);
    let parity = Rotation::new(5, -DMat3::IDENTITY).unwrap();
    for l in 0..5 {
        let b = parity.block(l).unwrap();
        let s = if l % 2 == 0 { 1.0 } else { -1.0 };
        assert!(max_abs_diff(b, &identity(2 * l + 1).iter().map(|v| s * v).collect::<Vec<_>>()) < 1e-14);
    }
    assert!(parity.block(5).is_none());
}

#[test]
fn band_one_block_is_the_rotation_itself_in_yzx_order() {
    // f(d) = a . d has coefficients c (a_y, a_z, a_x); f(R^T d) = (R a) . d.
    let perm = [1, 2, 0];
    for r in rotations(4, 22) {
        let b = Rotation::new(2, r).unwrap();
        let b = b.block(1).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                assert!((b[i * 3 + j] - r.col(perm[j])[perm[i]]).abs() < 1e-14);
            }
        }
    }
    // A quarter turn about +Z takes +X to +Y: y_3 (x) becomes y_1 (y).
    let m = Rotation::new(2, DMat3::from_rotation_z(PI / 2.0)).unwrap();
    let c = sh::rotate(&m, &[0.0, 0.0, 0.0, 1.0]).unwrap();
    assert!(max_abs_diff(&c, &[0.0, 1.0, 0.0, 0.0]) < 1e-15);
}

#[test]
fn rotation_agrees_with_projecting_the_rotated_function() {
    let bands = 8;
    let mut s = Stream::new(23, 0, 0);
    let coeffs: Vec<f64> = (0..sh::count(bands)).map(|_| s.next() - 0.5).collect();
    let q = sh::sphere_quadrature(bands);
    for r in rotations(3, 24) {
        let m = Rotation::new(bands, r).unwrap();
        // A band-limited f: projecting f o R^T with the exact quadrature.
        let direct =
            sh::project(bands, q.iter().copied(), |d| sh::reconstruct(&coeffs, r.transpose() * d).unwrap()).unwrap();
        let err = max_abs_diff(&direct, &sh::rotate(&m, &coeffs).unwrap());
        assert!(err < 1e-10, "band-limited: {err}");
        // A smooth f that is not band-limited: projection commutes with
        // rotation; order 40 integrates it to ~1e-16, so 1e-10 is generous.
        let a = DVec3::new(0.7, -1.1, 0.4);
        let f = |d: DVec3| (a.dot(d)).exp() + d.z.powi(5);
        let qf = sh::sphere_quadrature(40);
        let pf = sh::project(bands, qf.iter().copied(), f).unwrap();
        let direct = sh::project(bands, qf.iter().copied(), |d| f(r.transpose() * d)).unwrap();
        let err = max_abs_diff(&direct, &sh::rotate(&m, &pf).unwrap());
        assert!(err < 1e-10, "smooth: {err}");
        // Fewer bands than the matrix: the leading blocks apply.
        assert!(max_abs_diff(&m.apply(&pf[..16]).unwrap(), &m.apply(&pf).unwrap()[..16]) < 1e-15);
    }
    let m = Rotation::new(2, DMat3::IDENTITY).unwrap();
    assert_eq!(m.apply(&[0.0; 9]), Err(ShError::Bands { coeffs: 3, operator: 2 }));
}

#[test]
fn equirectangular_mapping_is_the_documented_one() {
    let cases = [
        ((0.5, 0.5), DVec3::NEG_Z),
        ((0.75, 0.5), DVec3::X),
        ((0.25, 0.5), DVec3::NEG_X),
        ((0.0, 0.5), DVec3::Z),
        ((0.3, 0.0), DVec3::Y),
        ((0.8, 1.0), DVec3::NEG_Y),
    ];
    for ((u, v), d) in cases {
        assert!((sh::equirect_direction(u, v) - d).length() < 1e-15, "({u}, {v})");
    }
    for d in directions(100, 31) {
        let (u, v) = sh::direction_to_equirect(d).unwrap();
        assert!((sh::equirect_direction(u, v) - d).length() < 1e-12);
    }
}

fn equirect_map(w: usize, h: usize, f: impl Fn(DVec3) -> f64) -> Vec<[f32; 3]> {
    let mut px = Vec::with_capacity(w * h);
    for j in 0..h {
        for i in 0..w {
            let d = sh::equirect_direction((i as f64 + 0.5) / w as f64, (j as f64 + 0.5) / h as f64);
            let v = f(d) as f32;
            px.push([v, 2.0 * v, -v]);
        }
    }
    px
}

#[test]
fn equirectangular_projection_of_constant_and_single_harmonic_maps() {
    let (w, h) = (64, 32);
    let c = sh::project_equirect(4, w, h, &equirect_map(w, h, |_| 1.0)).unwrap();
    // Midpoint rule in theta: sum of weights 4 pi (pi/2H)/sin(pi/2H), i.e.
    // +4.0e-4 relative at H = 32; the azimuth sum is exact.
    let t = PI / (2 * h) as f64;
    let exact = 2.0 * PI.sqrt() * t / t.sin();
    assert!((c[0][0] - exact).abs() < 1e-12, "{} vs {exact}", c[0][0]);
    assert!((c[0][0] / 3.5449 - 1.0).abs() < 5e-4, "{}", c[0][0]);
    assert!((c[1][0] - 2.0 * exact).abs() < 1e-12 && (c[2][0] + exact).abs() < 1e-12);
    // The rest vanish by symmetry except the midpoint rule's O(1/H^2) error
    // in the polar angle from +Y, a multiple of P_2(y) = (3y^2 - 1)/2, which
    // lies in y_20 and y_22 (measured -1.60e-3 and -2.76e-3).
    for (i, v) in c[0].iter().enumerate().skip(1) {
        let tol = if i == 6 || i == 8 { 4e-3 } else { 1e-12 };
        assert!(v.abs() < tol, "i {i}: {v}");
    }
    // A map that is one basis function gives that coefficient: 1 within the
    // same O(1/H^2) midpoint error (measured: at most 1.8e-3 on the diagonal and
    // 1.5e-3 off it, bands 0..3 at 64x32) plus f32 pixel rounding (1e-7).
    for i in 0..16 {
        let px = equirect_map(w, h, |d| sh::eval_vec(4, d).unwrap()[i]);
        let c = sh::project_equirect(4, w, h, &px).unwrap();
        for (k, v) in c[0].iter().enumerate() {
            let e = if k == i { 1.0 } else { 0.0 };
            assert!((v - e).abs() < 3e-3, "map y_{i}: coefficient {k} = {v}");
        }
        assert!((c[1][i] - 2.0 * c[0][i]).abs() < 1e-12 && (c[2][i] + c[0][i]).abs() < 1e-12);
    }
    // Converges: at 256x128 the error of y_6 is 16 times smaller.
    let err = |w: usize, h: usize| {
        let px = equirect_map(w, h, |d| sh::eval_vec(4, d).unwrap()[6]);
        (sh::project_equirect(4, w, h, &px).unwrap()[0][6] - 1.0).abs()
    };
    let (e1, e2) = (err(64, 32), err(256, 128));
    assert!(e2 < e1 / 12.0, "{e1} {e2}");
    assert_eq!(sh::project_equirect(4, 4, 2, &[[0.0; 3]; 7]), Err(ShError::Image { width: 4, height: 2, got: 7 }));
    assert!(sh::project_equirect(4, 0, 0, &[]).is_err());
}

#[test]
fn window_factors() {
    let s = Window::Sinc4.factors(4);
    assert!(max_abs_diff(&s, &[1.0, 0.657_022_86, 0.164_255_72, 0.008_111_39]) < 1e-8, "{s:?}");
    let l = Window::Laplacian { lambda: 0.005 }.factors(4);
    assert!(max_abs_diff(&l, &[1.0, 1.0 / 1.02, 1.0 / 1.18, 1.0 / 1.72]) < 1e-15);
    assert_eq!(Window::None.factors(3), vec![1.0; 3]);
    assert_eq!(Window::Laplacian { lambda: f64::NAN }.factors(3), vec![1.0; 3]);
    assert_eq!(Window::Laplacian { lambda: f64::INFINITY }.factors(3), vec![1.0, 0.0, 0.0]);
    let mut c = vec![1.0; 16];
    Window::Laplacian { lambda: 0.005 }.apply(&mut c).unwrap();
    assert!((c[3] - 1.0 / 1.02f64).abs() < 1e-15 && (c[15] - 1.0 / 1.72f64).abs() < 1e-15);
}

/// The reconstructed radiance of a sun of irradiance 1 from `w`, 4 bands,
/// windowed, over a uniform sky of radiance `sky` (per sr).
fn sun(window: Window, w: DVec3, sky: f64) -> Extrema {
    let mut c = sh::directional(4, w, 1.0).unwrap();
    window.apply(&mut c).unwrap();
    c[0] += sky * 2.0 * PI.sqrt();
    sh::extrema(&c, 128).unwrap()
}

/// The same by the zonal Legendre sum `sum_l h_l (2l+1)/(4 pi) P_l(t)` on a
/// fine grid of `t = cos(angle to the sun)`: an independent oracle.
fn zonal_min_max(window: Window) -> (f64, f64) {
    let h = window.factors(4);
    let f = |t: f64| (0..4).map(|l| h[l] * (2 * l + 1) as f64 / (4.0 * PI) * legendre(l, t)).sum::<f64>();
    let v: Vec<f64> = (0..=200_000).map(|i| f(-1.0 + i as f64 / 100_000.0)).collect();
    (v.iter().copied().fold(f64::INFINITY, f64::min), v.iter().copied().fold(f64::NEG_INFINITY, f64::max))
}

#[test]
fn ringing_of_a_pure_sun_with_four_bands() {
    // Definitions that reproduce PHYSICS.md: the sun is E y_i(w) (a delta of
    // irradiance E); "min/max" is the minimum over the sphere of the windowed
    // 4-band radiance divided by its maximum (at the sun). Measured:
    // none -0.25000 (min at the antipode, -1/pi per unit E), lambda = 0.005
    // -0.14481, sinc^4(l/4) -0.05550 (min 33 degrees from the antipode).
    let w = DVec3::new(0.4, 0.2, -0.7).normalize();
    for (window, ratio) in
        [(Window::None, -0.25), (Window::Laplacian { lambda: 0.005 }, -0.145), (Window::Sinc4, -0.0555)]
    {
        let e = sun(window, w, 0.0);
        let (lo, hi) = zonal_min_max(window);
        // The refined search matches the zonal oracle to its grid (1e-5 in t).
        assert!((e.min - lo).abs() < 1e-9 && (e.max - hi).abs() < 1e-9, "{window:?}: {e:?} vs {lo} {hi}");
        assert!((e.max_dir - w).length() < 1e-6);
        // PHYSICS.md's figures are rounded to 3 digits (-0.0555 printed as -0.056).
        assert!((e.min / e.max - ratio).abs() < 5e-4, "{window:?}: min/max = {}", e.min / e.max);
    }
    // Non-negative only from lambda = 0.3626 (bisection; the minimum is at the
    // antipode): PHYSICS.md's "lambda >= 0.36" is that, rounded down; at
    // 0.36 itself min/max is still -0.0014.
    let min = |lambda: f64| sun(Window::Laplacian { lambda }, w, 0.0).min;
    assert!(min(0.35) < 0.0 && min(0.36) < 0.0 && min(0.37) >= 0.0);
    let (mut lo, mut hi): (f64, f64) = (0.35, 0.37);
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        if min(mid) < 0.0 { lo = mid } else { hi = mid }
    }
    assert!((hi - 0.36264).abs() < 1e-4, "threshold lambda = {hi}");
}

#[test]
fn sun_over_a_uniform_sky() {
    // Adding sky radiance s raises the reconstruction by s everywhere (band 0
    // is never windowed), so the sky needed is -min of the sun alone, per unit
    // E_sun: measured 0.14114 /sr with lambda = 0.005 (PHYSICS.md's "about
    // 0.15"), 1/pi = 0.3183 unwindowed and 0.0170 with sinc^4(l/4).
    let w = DVec3::new(-0.1, 0.95, 0.3).normalize();
    let lap = Window::Laplacian { lambda: 0.005 };
    assert!(sun(lap, w, 0.15).min >= 0.0);
    assert!(sun(lap, w, 0.13).min < 0.0);
    for (window, need) in [(lap, 0.14114), (Window::None, 1.0 / PI), (Window::Sinc4, 0.0170)] {
        let m = sun(window, w, 0.0).min;
        assert!((-m - need).abs() < 1e-4, "{window:?}: sky needed {}", -m);
        assert!(sun(window, w, need + 1e-4).min >= 0.0);
    }
}
