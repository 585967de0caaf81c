//! Random streams and sampling helpers.
//!
//! Every random number is drawn from a stream keyed by `(seed, unit, path)`:
//! the unit is one light direction (or the core pass), the path one photon.
//! A stream depends on its key alone, so results are identical whatever the
//! number of threads or the order in which work runs.

use glam::DVec3;
use rand_core::{RngCore, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::f64::consts::PI;

/// SplitMix64's finaliser: a bijective mixer of 64-bit words.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A random stream keyed by `(seed, unit, path)`.
pub struct Stream(Pcg64Mcg);

impl Stream {
    /// The stream for one key.
    pub fn new(seed: u64, unit: u64, path: u64) -> Stream {
        let hi = mix64(seed ^ mix64(unit.wrapping_mul(0xA24B_AED4_963E_E407)));
        let lo = mix64(hi ^ mix64(path.wrapping_add(0x9FB2_1C65_1E98_DF25)));
        let state = ((hi as u128) << 64) | lo as u128;
        Stream(Pcg64Mcg::from_seed(state.to_le_bytes()))
    }

    /// A uniform number in [0, 1) with 53 random bits.
    #[inline]
    pub fn next(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Two uniform numbers in [0, 1).
    #[inline]
    pub fn next2(&mut self) -> [f64; 2] {
        [self.next(), self.next()]
    }
}

/// Cosine-weighted direction on the hemisphere around +z from `u` in [0, 1)^2;
/// pdf `cos(theta) / pi`.
#[inline]
pub fn cosine_hemisphere(u: [f64; 2]) -> DVec3 {
    let r = u[0].sqrt();
    let phi = 2.0 * PI * u[1];
    DVec3::new(r * phi.cos(), r * phi.sin(), (1.0 - u[0]).max(0.0).sqrt())
}

/// Uniform direction on the unit sphere from `u` in [0, 1)^2; pdf `1 / (4 pi)`.
#[inline]
pub fn uniform_sphere(u: [f64; 2]) -> DVec3 {
    let z = 1.0 - 2.0 * u[0];
    let r = (1.0 - z * z).max(0.0).sqrt();
    let phi = 2.0 * PI * u[1];
    DVec3::new(r * phi.cos(), r * phi.sin(), z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_keyed_and_distinct() {
        let a: Vec<f64> = (0..4)
            .map({
                let mut s = Stream::new(7, 3, 11);
                move |_| s.next()
            })
            .collect();
        let b: Vec<f64> = (0..4)
            .map({
                let mut s = Stream::new(7, 3, 11);
                move |_| s.next()
            })
            .collect();
        assert_eq!(a, b);
        let mut c = Stream::new(7, 3, 12);
        assert_ne!(a[0], c.next());
        let mut d = Stream::new(7, 4, 11);
        assert_ne!(a[0], d.next());
        // Mean of 1e5 draws is 0.5 within 5 standard errors (1/sqrt(12 n)).
        let mut s = Stream::new(1, 2, 3);
        let n = 100_000;
        let m: f64 = (0..n).map(|_| s.next()).sum::<f64>() / n as f64;
        assert!((m - 0.5).abs() < 5.0 / (12.0 * n as f64).sqrt(), "{m}");
    }

    #[test]
    fn cosine_hemisphere_mean_z_is_two_thirds() {
        // E[cos] under cos/pi is 2/3; stratified over a 300x300 grid.
        let n = 300;
        let mut sum = 0.0;
        for i in 0..n {
            for j in 0..n {
                let d = cosine_hemisphere([(i as f64 + 0.5) / n as f64, (j as f64 + 0.5) / n as f64]);
                assert!((d.length() - 1.0).abs() < 1e-12);
                sum += d.z;
            }
        }
        assert!((sum / (n * n) as f64 - 2.0 / 3.0).abs() < 1e-4);
    }
}
