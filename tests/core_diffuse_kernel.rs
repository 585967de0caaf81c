//! The diffuse-incidence dipole against a Monte Carlo ground truth: a
//! homogeneous, isotropically scattering, index-matched half-space of skin1
//! (the core of `core_slab_vs_reference`), lit by a collimated beam at
//! normal incidence and by a cosine-distributed (diffuse) source. The total
//! flux reflectance is tallied from escaping photons (exact transport, no
//! diffusion approximation), and compared with the closed-form totals of the
//! classical dipole (collimated) and of [`DiffuseDipole`] (diffuse).
//!
//! Also measured: of the light that crosses the bottom of a 0.8 mm skin1
//! shell over the same medium at normal incidence, the fraction that has
//! scattered, and how deep its next collision lies below the plane (a
//! cosine distribution gives `2/3` of the normal-incidence `1/sigma_t`).

use glam::DVec3;
use srtf::core::dipole::{DiffuseDipole, Dipole};
use srtf::sampling::{Stream, cosine_hemisphere, uniform_sphere};
use srtf::scene::HomogeneousCore;

/// Reflected flux fraction (mean, standard error) of the half-space `z < 0`.
fn half_space(sigma_t: f64, albedo: f64, diffuse: bool, n: u64, seed: u64) -> (f64, f64) {
    let (mut sum, mut sq) = (0.0, 0.0);
    for i in 0..n {
        let mut rng = Stream::new(seed, 0, i);
        let mut p = DVec3::ZERO;
        let mut d = if diffuse { -cosine_hemisphere(rng.next2()) } else { DVec3::NEG_Z };
        let mut w = 1.0;
        loop {
            p += d * (-(1.0 - rng.next()).ln() / sigma_t);
            if p.z >= 0.0 {
                sum += w;
                sq += w * w;
                break;
            }
            w *= albedo;
            // Russian roulette keeps the estimator unbiased.
            if w < 1e-3 {
                if rng.next() < 0.5 {
                    break;
                }
                w *= 2.0;
            }
            d = uniform_sphere(rng.next2());
        }
    }
    let m = sum / n as f64;
    (m, ((sq / n as f64 - m * m) / (n as f64 - 1.0)).sqrt())
}

/// Through a shell of thickness `depth` at normal incidence: (unscattered flux,
/// scattered flux, mean depth of the scattered light's next collision below
/// the plane in units of `1 / sigma_t`).
fn shell_crossing(sigma_t: f64, albedo: f64, depth: f64, n: u64) -> (f64, f64, f64) {
    let (mut un, mut sc, mut below) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let mut rng = Stream::new(9, 1, i);
        let (mut p, mut d, mut w, mut order) = (DVec3::ZERO, DVec3::NEG_Z, 1.0, 0);
        loop {
            let q = p + d * (-(1.0 - rng.next()).ln() / sigma_t);
            if q.z >= 0.0 {
                break;
            }
            if q.z < -depth {
                if order == 0 {
                    un += w;
                } else {
                    sc += w;
                    below += w * (-depth - q.z) * sigma_t;
                }
                break;
            }
            p = q;
            w *= albedo;
            order += 1;
            if w < 1e-3 {
                if rng.next() < 0.5 {
                    break;
                }
                w *= 2.0;
            }
            d = uniform_sphere(rng.next2());
        }
    }
    (un / n as f64, sc / n as f64, below / sc)
}

#[test]
fn diffuse_kernel_against_monte_carlo() {
    let core = HomogeneousCore::measured("skin1", 0.0).unwrap();
    let dipoles = Dipole::for_core(&core).unwrap();
    let sigma_t = core.sigma_t();
    let n = 400_000;
    for c in 0..3 {
        let albedo = core.sigma_s[c] as f64 / sigma_t[c];
        let (rc, sc) = half_space(sigma_t[c], albedo, false, n, 1);
        let (rx, sx) = half_space(sigma_t[c], albedo, true, n, 2);
        let (kc, kx) = (dipoles[c].total(), DiffuseDipole::new(dipoles[c]).total());
        let (ec, ex) = (kc / rc - 1.0, kx / rx - 1.0);
        let (un, scat, below) = shell_crossing(sigma_t[c], albedo, 0.8, n);
        eprintln!(
            "c{c}: MC collimated {rc:.4} +- {sc:.4}, diffuse {rx:.4} +- {sx:.4} (ratio {:.3}); dipole {kc:.4} ({:+.1} %), \
             diffuse-incidence dipole {kx:.4} ({:+.1} %, ratio {:.3}); 0.8 mm shell: unscattered {un:.4}, scattered \
             {scat:.4} ({:.1} %), next collision {below:.3} / sigma_t below the plane",
            rx / rc,
            100.0 * ec,
            100.0 * ex,
            kx / kc,
            100.0 * scat / (un + scat)
        );
        // Measured with 2e6 photons (SE 0.05 %): the dipole -3.4 / -10.7 / -17.8 %
        // for collimated light, the diffuse-incidence dipole +1.2 / +5.0 / +10.0 %
        // for diffuse light: closer to its own truth, but too high at low albedo
        // (0.96 / 0.84 / 0.68), where diffusion from shallow sources overstates
        // what returns. The bounds are those figures with 1.5 points of room
        // (the MC standard error here is below 0.2 %, 1 point is over 5 SE).
        let want_x = [0.012, 0.050, 0.100][c];
        assert!((ex - want_x).abs() < 0.015, "c{c}: diffuse-incidence dipole off by {:+.1} %", 100.0 * ex);
        let want_c = [-0.034, -0.107, -0.178][c];
        assert!((ec - want_c).abs() < 0.015, "c{c}: dipole off by {:+.1} %", 100.0 * ec);
        // Diffuse light returns more than collimated light, in the truth and in the kernel.
        assert!(rx > rc + 5.0 * (sx + sc) && kx > kc);
        // The scattered light reaches the core nearly diffuse: its next collision
        // is as shallow as a cosine distribution's (2/3), not at 1 / sigma_t.
        // Measured 0.62 / 0.64 / 0.66 and 27 / 30 / 29 % of f_irra.
        assert!((below - 2.0 / 3.0).abs() < 0.07, "c{c}: next collision at {below:.3} / sigma_t");
        assert!((un - (-sigma_t[c] * 0.8).exp()).abs() < 3e-3, "c{c}: unscattered {un} vs Beer-Lambert");
    }
}

/// Chandrasekhar's H-function of isotropic scattering at albedo `w`
/// (`H(mu) = 1 / (1 - w/2 mu int_0^1 H(mu') / (mu + mu') dmu')`, iterated
/// on 200 Gauss-Legendre nodes to 1e-12), evaluated at `mu`.
fn chandrasekhar_h(w: f64, mu: f64) -> f64 {
    // The crate's Gauss-Legendre rule on [-1, 1], mapped to [0, 1].
    let nodes: Vec<(f64, f64)> =
        srtf::sh::gauss_legendre(200).into_iter().map(|(x, wt)| (0.5 * (x + 1.0), 0.5 * wt)).collect();
    let mut h = vec![1.0; nodes.len()];
    let at = |h: &[f64], m: f64| {
        1.0 / (1.0 - 0.5 * w * m * nodes.iter().zip(h).map(|((x, wt), h)| wt * h / (m + x)).sum::<f64>())
    };
    for _ in 0..10_000 {
        let next: Vec<f64> = nodes.iter().map(|(x, _)| at(&h, *x)).collect();
        let change = next.iter().zip(&h).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        h = next;
        if change < 1e-12 {
            break;
        }
    }
    at(&h, mu)
}

/// The dipole with its real source at the depth `mu z_r` where light
/// entering at `cos theta = mu` first scatters ([`Dipole::total_at`], the
/// obliquity factor of `srtf::core::radiance::Obliquity`) against the exact
/// total reflectance of an isotropically scattering, index-matched
/// half-space under collimated light, `1 - H(mu) sqrt(1 - w)`
/// (Chandrasekhar): within 3 % for skin1's three channels at oblique
/// incidence (measured: R 0.653 / 0.734 / 0.776 against 0.654 / 0.734 /
/// 0.790 at mu = 0.5, 0.17, 0.01; B 0.263 / 0.364 / 0.426 against 0.262 /
/// 0.344 / 0.422: 7 % allowed for blue up to mu = 0.3), where at normal incidence the dipole is
/// 3 / 10 / 18 % low (the known error of the diffusion approximation; the
/// model's total at `mu` is the normal total times the obliquity factor,
/// which is `total_at(mu)` itself).
#[test]
fn the_oblique_dipole_follows_the_exact_half_space_reflectance() {
    let core = HomogeneousCore::measured("skin1", 0.0).unwrap();
    let d = Dipole::for_core(&core).unwrap();
    for c in 0..3 {
        let w = core.albedo()[c] as f64;
        let exact = |mu: f64| 1.0 - chandrasekhar_h(w, mu) * (1.0 - w).sqrt();
        // A check of the quadrature: H(0) = 1 exactly.
        assert!((chandrasekhar_h(w, 0.0) - 1.0).abs() < 1e-12);
        let normal = (d[c].total_at(1.0), exact(1.0));
        eprintln!(
            "c{c}: normal {:.4} vs {:.4}; mu 0.5 {:.4} vs {:.4}; mu 0.17 {:.4} vs {:.4}; mu 0.01 {:.4} vs {:.4}",
            normal.0,
            normal.1,
            d[c].total_at(0.5),
            exact(0.5),
            d[c].total_at(0.17),
            exact(0.17),
            d[c].total_at(0.01),
            exact(0.01)
        );
        assert!((d[c].total_at(1.0) - d[c].total()).abs() < 1e-12, "mu = 1 is the classical total");
        for mu in [0.5, 0.3, 0.17, 0.05, 0.01] {
            let (m, e) = (d[c].total_at(mu), exact(mu));
            let tol = if c == 2 && mu <= 0.3 { 0.07 } else { 0.03 };
            assert!((m / e - 1.0).abs() < tol, "c{c} mu {mu}: dipole {m} against exact {e}");
        }
    }
}
