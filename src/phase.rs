//! The Henyey-Greenstein phase function (PHYSICS.md).
//!
//! `p(cos t) = (1 - g^2) / (4 pi (1 + g^2 - 2 g cos t)^1.5)`, normalised over the
//! sphere, with `cos t = dot(propagation before, propagation after)`. For light
//! arriving from `w_l` and leaving towards `w_v` (both pointing away from the
//! surface) `cos t = -dot(w_l, w_v)`.
//!
//! Sampling is a pure function of explicit uniform numbers, with its pdf (equal
//! to the value: the sampler is exact) and its inverse.

use glam::DVec3;
use std::f64::consts::PI;

/// Below this |g| the phase function is treated as isotropic in sampling
/// (the closed form divides by g).
const G_ISOTROPIC: f64 = 1e-4;

/// Henyey-Greenstein phase function value for the cosine between the
/// propagation directions before and after scattering, 1/sr.
/// Below `|g| = 1e-4` the value is the isotropic one, `1 / (4 pi)`, the
/// density [`sample_hg`] then samples, so that value and pdf stay equal.
#[inline]
pub fn hg(cos_t: f64, g: f64) -> f64 {
    let g = if g.abs() < G_ISOTROPIC { 0.0 } else { g };
    let denom = 1.0 + g * g - 2.0 * g * cos_t;
    (1.0 - g * g) / (4.0 * PI * denom * denom.sqrt())
}

/// Samples `cos t` with density `2 pi hg(cos t)` on [-1, 1] from `u` in [0, 1).
#[inline]
pub fn sample_hg_cos(g: f64, u: f64) -> f64 {
    if g.abs() < G_ISOTROPIC {
        return (2.0 * u - 1.0).clamp(-1.0, 1.0);
    }
    let s = (1.0 - g * g) / (1.0 - g + 2.0 * g * u);
    ((1.0 + g * g - s * s) / (2.0 * g)).clamp(-1.0, 1.0)
}

/// The inverse of [`sample_hg_cos`]: the CDF of `cos t`.
pub fn invert_hg_cos(g: f64, cos_t: f64) -> f64 {
    if g.abs() < G_ISOTROPIC {
        return 0.5 * (cos_t + 1.0);
    }
    (1.0 - g * g) / (2.0 * g) * ((1.0 + g * g - 2.0 * g * cos_t).powf(-0.5) - 1.0 / (1.0 + g))
}

/// An orthonormal basis `(t, b)` completing the unit vector `n`
/// (Duff et al. 2017, branchless).
#[inline]
pub fn basis(n: DVec3) -> (DVec3, DVec3) {
    let sign = 1.0f64.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (DVec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x), DVec3::new(b, sign + n.y * n.y * a, -n.y))
}

/// Samples a new propagation direction after scattering of a photon moving
/// along `dir` (unit), with HG asymmetry `g`, from `u` in [0, 1)^2. Returns the
/// direction and its pdf (per steradian), which equals [`hg`] of its cosine.
#[inline]
pub fn sample_hg(dir: DVec3, g: f64, u: [f64; 2]) -> (DVec3, f64) {
    let cos_t = sample_hg_cos(g, u[0]);
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    let phi = 2.0 * PI * u[1];
    let (t, b) = basis(dir);
    let out = (t * (sin_t * phi.cos()) + b * (sin_t * phi.sin()) + dir * cos_t).normalize();
    (out, hg(cos_t, g))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Integrates `2 pi f(mu)` over mu in [-1, 1] by composite Simpson with
    /// nodes refined towards mu = 1, where a strong forward lobe peaks.
    fn integrate(f: impl Fn(f64) -> f64) -> f64 {
        // Substitution mu = 1 - 2 s^4 puts most nodes near mu = 1.
        let n = 200_000;
        let mut sum = 0.0;
        for i in 0..=n {
            let s = i as f64 / n as f64;
            let w = if i == 0 || i == n {
                1.0
            } else if i % 2 == 1 {
                4.0
            } else {
                2.0
            };
            let mu = 1.0 - 2.0 * s.powi(4);
            let dmu = 8.0 * s.powi(3);
            sum += w * f(mu) * dmu;
        }
        2.0 * PI * sum / (3.0 * n as f64)
    }

    #[test]
    fn normalised_and_mean_cosine_is_g() {
        for &g in &[-0.95, -0.5, 0.0, 0.3, 0.7, 0.95, 0.99] {
            let norm = integrate(|mu| hg(mu, g));
            let mean = integrate(|mu| mu * hg(mu, g));
            // Simpson on the refined grid is accurate to ~1e-9 here; 1e-6 leaves margin.
            assert!((norm - 1.0).abs() < 1e-6, "g={g} norm={norm}");
            assert!((mean - g).abs() < 1e-6, "g={g} mean={mean}");
            // Legendre moment l = 2 equals g^2 (the convolution factor).
            let p2 = integrate(|mu| 0.5 * (3.0 * mu * mu - 1.0) * hg(mu, g));
            assert!((p2 - g * g).abs() < 1e-6, "g={g} p2={p2}");
        }
    }

    #[test]
    fn sampler_inverts_and_pdf_equals_value() {
        for &g in &[-0.8, 0.0, 0.5, 0.9] {
            for i in 0..100 {
                let u = (i as f64 + 0.5) / 100.0;
                let c = sample_hg_cos(g, u);
                assert!((invert_hg_cos(g, c) - u).abs() < 1e-9, "g={g} u={u}");
            }
            let dir = DVec3::new(0.3, -0.5, 0.81).normalize();
            let (w, pdf) = sample_hg(dir, g, [0.37, 0.81]);
            assert!((w.length() - 1.0).abs() < 1e-12);
            assert!((pdf - hg(dir.dot(w), g)).abs() < 1e-9 * pdf.max(1.0));
        }
    }

    #[test]
    fn sampled_mean_cosine_is_g() {
        // Stratified u: the mean of cos t over 1e5 strata has error ~1e-5.
        for &g in &[-0.6, 0.2, 0.85] {
            let n = 100_000;
            let mean: f64 = (0..n).map(|i| sample_hg_cos(g, (i as f64 + 0.5) / n as f64)).sum::<f64>() / n as f64;
            assert!((mean - g).abs() < 1e-4, "g={g} mean={mean}");
        }
    }

    #[test]
    fn basis_is_orthonormal() {
        for n in [DVec3::Z, -DVec3::Z, DVec3::new(1.0, 2.0, -3.0).normalize(), DVec3::new(-1e-9, 0.0, -1.0).normalize()]
        {
            let (t, b) = basis(n);
            assert!(t.dot(b).abs() < 1e-12 && t.dot(n).abs() < 1e-12 && b.dot(n).abs() < 1e-12);
            assert!((t.length() - 1.0).abs() < 1e-12 && (b.length() - 1.0).abs() < 1e-12);
        }
    }
}
