//! The hemisphere parameterisation shared by every tabulated direction.
//!
//! Choice: the square `[-1, 1]^2` mapped to the unit disk by the *elliptical
//! grid map* `(x, y) = (a sqrt(1 - b^2/2), b sqrt(1 - a^2/2))`, then to the
//! upper hemisphere by Lambert's equal-area map (`z = 1 - rho^2`). The
//! composite is smooth inside the square (no kinks along diagonals, as the
//! concentric map has, and no pole singularity, as latitude-longitude grids
//! have: the pole is the square's centre), and `mu = z = (1 - a^2)(1 - b^2)`
//! exactly: separable, and vanishing linearly on the whole boundary of the
//! square, which is the horizon. So bilinear lookup of anything that varies
//! like `mu` is accurate at the pole and at the horizon alike.
//!
//! The grid is uniform in a warped coordinate `t`, with
//! `a = sin(k pi t / 2) / sin(k pi / 2)`, `k = 0.8` ([`warp`]): grid lines crowd towards the square's edge (the horizon),
//! where tabulated functions vary fastest (`mu_l / (mu_l + mu_v)`, long
//! grazing paths), and spread near the pole, where they are flat. Samples sit
//! at the centres of an `n x n` grid of cells in `t`,
//! `t_i = -1 + (2i+1)/n`; sample `s = j * n + i`. For odd `n` the centre
//! sample, `s = (n^2 - 1) / 2`, is the pole; the default grid is 9 x 9 for
//! that reason (`transport::DEFAULT_DIRECTIONS`). Lookup is bilinear in
//! `(t_a, t_b)`. Beyond the outermost ring a light-direction table ramps
//! linearly to a virtual zero node on the horizon ([`Edge::Zero`]: `f_shell`
//! and `f_irra` per unit `E_perp` vanish like `mu_l`), and a view-direction
//! table is extrapolated linearly from its two outermost rings
//! ([`Edge::Linear`]).
//!
//! Measured on the single-scattering closed form of a slab, interpolated in
//! both directions (test `bilinear_lookup_error_of_the_parameterisation`):
//! at 8x8, relative RMS 6.6 % over directions down to `mu = 0.05`, worst
//! 5.2 % near the pole and 32 % with the light within 11 degrees of the
//! horizon; at 16x16, 1.1 %, 1.2 % and 4.9 %. The piecewise-linear lookup
//! ([`Taps::Linear`], the renderer's default: three samples instead of
//! four) measured 6.7 %, 5.1 % and 33 % at 8x8, 1.1 %, 1.2 % and 4.7 % at
//! 16x16; on the same closed form with other phase functions (a throw-away
//! variant of the test) it was 2 % (g = 0), 4 % (g = -0.5) and 9.5 % (g =
//! 0.8: 0.368 against 0.336) above bilinear's rel RMS at 8x8, and within
//! -8 % to +9 % of it at 16x16. The unwarped grid with clamped
//! views gave 19 %, 3.4 % and 75 % at 8x8; a full sine warp (`k = 1`) 4.0 %,
//! 6.2 % and 14 %, but puts the corner samples at 89.9 degrees, where
//! next-event estimation towards the view costs and varies most. With
//! `k = 0.8` the most grazing sample of 8x8 is at 89.1 degrees (a corner).
//!
//! Quadrature weights: the solid angle of each sample's cell (they sum to
//! exactly `2 pi`), computed once by Gauss-Legendre integration of the map's
//! Jacobian; a sample's value times its weight is the midpoint rule. Measured
//! (tests): the integral of `mu` is off by +0.86 % at `n = 8` and +0.21 % at
//! `n = 16` (second order; 0.61 % and 0.15 % without the warp, traded for the
//! lookups above). The furnace test, the SH projections and the shader's
//! lookups all use these weights and this lookup.

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// How a lookup treats directions beyond the outermost ring of samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Edge {
    /// The tabulated function is zero on the horizon (light directions: the
    /// irradiance per unit `E_perp` is `mu_l`): interpolate linearly to zero.
    Zero,
    /// Hold the outermost samples' values out to the horizon (view directions).
    Clamp,
    /// Extrapolate linearly from the two outermost samples.
    Linear,
}

/// How many sampled directions a lookup blends, and how
/// ([`Hemisphere::lookup_taps`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Taps {
    /// Bilinear between the four samples around the direction (in the
    /// warped square coordinates): [`Hemisphere::lookup`].
    Bilinear,
    /// Piecewise linear on the triangles that split each cell of the grid
    /// along its anti-diagonal (from sample `(i + 1, j)` to `(i, j + 1)`):
    /// three samples, the same order of accuracy as bilinear (exact for
    /// functions linear in the grid's coordinates, continuous everywhere),
    /// at three quarters of the taps per direction and, for a pair of
    /// directions, 9 products instead of 16. The renderer's default.
    #[default]
    Linear,
    /// The sample of largest bilinear weight only, carrying the lookup's
    /// total weight: a quarter of the fetches, at a visible error.
    Nearest,
}

impl Taps {
    /// Samples a lookup of this kind blends (at most).
    pub fn count(self) -> u32 {
        match self {
            Taps::Bilinear => 4,
            Taps::Linear => 3,
            Taps::Nearest => 1,
        }
    }
}

/// The piecewise-linear weights from the bilinear ones of a cell whose
/// corners are in the order `(i0, j0), (i1, j0), (i0, j1), (i1, j1)` with
/// `i0 <= i1`, `j0 <= j1`: bilinear minus `m (1, -1, -1, 1)`, `m` the smaller
/// of the first and last weights. With the cell coordinates `(s, t)`
/// (weights `(1-s)(1-t), s(1-t), (1-s)t, st`), `(1-s)(1-t) <= st` exactly
/// when `s + t >= 1`, so this is the barycentric interpolation on the
/// cell's lower triangle (`s + t <= 1`, the last weight zero) or on its
/// upper one (the first weight zero), extrapolated alike beyond the grid;
/// weights scaled by an edge ramp stay so scaled. The shader's twin is
/// `linear_lookup` in `shaders/shared/render.wgsl`.
pub fn linear_weights(w: [f64; 4]) -> [f64; 4] {
    let m = w[0].min(w[3]);
    [w[0] - m, w[1] + m, w[2] + m, w[3] - m]
}

/// An `n x n` sampling of the upper hemisphere.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(from = "HemisphereSpec", into = "HemisphereSpec")]
pub struct Hemisphere {
    /// Cells along each side of the square.
    pub n: usize,
    weights: Vec<f64>,
}

/// The serialised form of a [`Hemisphere`]: its resolution alone.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct HemisphereSpec {
    /// Cells along each side of the square.
    pub n: usize,
}

impl From<HemisphereSpec> for Hemisphere {
    fn from(s: HemisphereSpec) -> Hemisphere {
        Hemisphere::new(s.n)
    }
}

impl From<Hemisphere> for HemisphereSpec {
    fn from(h: Hemisphere) -> HemisphereSpec {
        HemisphereSpec { n: h.n }
    }
}

/// Strength `k` of the warp, in (0, 1]: 0 would be no warp, 1 a full sine.
pub const WARP: f64 = 0.8;

/// The warp `a = sin(k pi t / 2) / sin(k pi / 2)` from the uniform grid
/// coordinate `t` to the square coordinate `a`, both in [-1, 1]: grid lines
/// crowd towards the edge of the square (the horizon), where tabulated
/// functions vary fastest, and spread near the pole.
#[inline]
pub fn warp(t: f64) -> f64 {
    let h = WARP * std::f64::consts::FRAC_PI_2;
    (h * t).sin() / h.sin()
}

/// `dw/dt`.
#[inline]
pub fn warp_deriv(t: f64) -> f64 {
    let h = WARP * std::f64::consts::FRAC_PI_2;
    h * (h * t).cos() / h.sin()
}

/// The inverse of [`warp`].
#[inline]
pub fn unwarp(a: f64) -> f64 {
    let h = WARP * std::f64::consts::FRAC_PI_2;
    (a.clamp(-1.0, 1.0) * h.sin()).asin() / h
}

/// Square `[-1, 1]^2` to the upper hemisphere.
pub fn square_to_hemisphere(a: f64, b: f64) -> DVec3 {
    let x = a * (1.0 - 0.5 * b * b).max(0.0).sqrt();
    let y = b * (1.0 - 0.5 * a * a).max(0.0).sqrt();
    let rho2 = (x * x + y * y).min(1.0);
    let s = (2.0 - rho2).sqrt();
    DVec3::new(x * s, y * s, (1.0 - a * a) * (1.0 - b * b))
}

/// The upper hemisphere (a lower direction is mirrored) to the square.
pub fn hemisphere_to_square(d: DVec3) -> (f64, f64) {
    let z = d.z.abs().min(1.0);
    // Lambert: disk point = d_xy / sqrt(1 + z).
    let k = 1.0 / (1.0 + z).sqrt();
    let (x, y) = (d.x * k, d.y * k);
    let (x2, y2) = (x * x, y * y);
    let r2 = 2.0 * std::f64::consts::SQRT_2;
    let a = 0.5 * (2.0 + x2 - y2 + r2 * x).max(0.0).sqrt() - 0.5 * (2.0 + x2 - y2 - r2 * x).max(0.0).sqrt();
    let b = 0.5 * (2.0 - x2 + y2 + r2 * y).max(0.0).sqrt() - 0.5 * (2.0 - x2 + y2 - r2 * y).max(0.0).sqrt();
    (a.clamp(-1.0, 1.0), b.clamp(-1.0, 1.0))
}

/// Solid angle per unit square area at `(a, b)` (the map's Jacobian times 2,
/// Lambert's factor).
pub fn jacobian(a: f64, b: f64) -> f64 {
    let sa = (1.0 - 0.5 * a * a).sqrt();
    let sb = (1.0 - 0.5 * b * b).sqrt();
    2.0 * (sa * sb - 0.25 * a * a * b * b / (sa * sb))
}

/// Gauss-Legendre nodes and weights on [-1, 1], 8 points.
const GL8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_3, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_48),
    (-0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (-0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_48),
    (0.960_289_856_497_536_3, 0.101_228_536_290_376_26),
];

impl Hemisphere {
    /// An `n x n` parameterisation (`n >= 1`).
    pub fn new(n: usize) -> Hemisphere {
        let n = n.max(1);
        let mut weights = vec![0.0; n * n];
        for j in 0..n {
            for i in 0..n {
                let (a0, b0) = (-1.0 + 2.0 * i as f64 / n as f64, -1.0 + 2.0 * j as f64 / n as f64);
                for &(ga, wa) in &GL8 {
                    for &(gb, wb) in &GL8 {
                        let a = a0 + (1.0 + ga) / n as f64;
                        let b = b0 + (1.0 + gb) / n as f64;
                        weights[j * n + i] +=
                            wa * wb * jacobian(warp(a), warp(b)) * warp_deriv(a) * warp_deriv(b) / (n * n) as f64;
                    }
                }
            }
        }
        Hemisphere { n, weights }
    }

    /// Node coordinate `a_i` on the square's axis (cell centre).
    pub fn node(&self, i: usize) -> f64 {
        -1.0 + (2 * i + 1) as f64 / self.n as f64
    }

    /// Number of sampled directions, `n^2`.
    pub fn count(&self) -> usize {
        self.n * self.n
    }

    /// The direction of sample `s` (upper hemisphere, unit).
    pub fn direction(&self, s: usize) -> DVec3 {
        let (i, j) = (s % self.n, s / self.n);
        square_to_hemisphere(warp(self.node(i)), warp(self.node(j)))
    }

    /// All sample directions in order.
    pub fn directions(&self) -> Vec<DVec3> {
        (0..self.count()).map(|s| self.direction(s)).collect()
    }

    /// The quadrature weight of sample `s`: its cell's solid angle, sr.
    pub fn weight(&self, s: usize) -> f64 {
        self.weights[s]
    }

    /// All quadrature weights in sample order, sr.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Bilinear lookup: up to four `(sample, weight)` pairs for direction `d`.
    /// With [`Edge::Zero`] the weights sum to less than one beyond the
    /// outermost ring (the rest belongs to the zero on the horizon).
    pub fn lookup(&self, d: DVec3, edge: Edge) -> [(usize, f64); 4] {
        let (a, b) = hemisphere_to_square(d);
        self.lookup_square(unwarp(a), unwarp(b), edge)
    }

    /// Bilinear lookup at square coordinates `(a, b)`.
    pub fn lookup_square(&self, a: f64, b: f64, edge: Edge) -> [(usize, f64); 4] {
        let n = self.n;
        let axis = |x: f64| -> [(usize, f64); 2] {
            let (first, last) = (self.node(0), self.node(n - 1));
            if x <= first {
                match edge {
                    Edge::Clamp => [(0, 1.0), (0, 0.0)],
                    Edge::Linear if n > 1 => {
                        let t = (first - x) / (self.node(1) - first);
                        [(0, 1.0 + t), (1, -t)]
                    }
                    Edge::Linear => [(0, 1.0), (0, 0.0)],
                    // Virtual zero node on the square's edge, x = -1.
                    Edge::Zero => [(0, ((x + 1.0) / (first + 1.0)).clamp(0.0, 1.0)), (0, 0.0)],
                }
            } else if x >= last {
                match edge {
                    Edge::Clamp => [(n - 1, 1.0), (n - 1, 0.0)],
                    Edge::Linear if n > 1 => {
                        let t = (x - last) / (last - self.node(n - 2));
                        [(n - 1, 1.0 + t), (n - 2, -t)]
                    }
                    Edge::Linear => [(n - 1, 1.0), (n - 1, 0.0)],
                    Edge::Zero => [(n - 1, ((1.0 - x) / (1.0 - last)).clamp(0.0, 1.0)), (n - 1, 0.0)],
                }
            } else {
                let u = (x + 1.0) * 0.5 * n as f64 - 0.5;
                let i = (u.floor().max(0.0) as usize).min(n - 2);
                let t = (u - i as f64).clamp(0.0, 1.0);
                [(i, 1.0 - t), (i + 1, t)]
            }
        };
        let [(i0, wi0), (i1, wi1)] = axis(a);
        let [(j0, wj0), (j1, wj1)] = axis(b);
        let s = |i: usize, j: usize| j * self.n + i;
        [(s(i0, j0), wi0 * wj0), (s(i1, j0), wi1 * wj0), (s(i0, j1), wi0 * wj1), (s(i1, j1), wi1 * wj1)]
    }

    /// Lookup of kind `taps`: up to four `(sample, weight)` pairs, of which
    /// only [`Taps::count`] have a nonzero weight (the zero-weight pairs name
    /// a valid sample). [`Taps::Bilinear`] is [`Hemisphere::lookup`].
    pub fn lookup_taps(&self, d: DVec3, edge: Edge, taps: Taps) -> [(usize, f64); 4] {
        let (a, b) = hemisphere_to_square(d);
        self.lookup_square_taps(unwarp(a), unwarp(b), edge, taps)
    }

    /// [`Hemisphere::lookup_taps`] at square coordinates `(a, b)`.
    pub fn lookup_square_taps(&self, a: f64, b: f64, edge: Edge, taps: Taps) -> [(usize, f64); 4] {
        let l = self.lookup_square(a, b, edge);
        match taps {
            Taps::Bilinear => l,
            Taps::Linear => {
                // The lookup names an axis's samples in decreasing order
                // where it extrapolates past the last ring: reorder, so that
                // every cell is split along the same diagonal.
                let n = self.n;
                let (i0, i1) = (l[0].0 % n, l[1].0 % n);
                let (j0, j1) = (l[0].0 / n, l[2].0 / n);
                let mut c = l;
                if i0 > i1 {
                    c = [c[1], c[0], c[3], c[2]];
                }
                if j0 > j1 {
                    c = [c[2], c[3], c[0], c[1]];
                }
                let w = linear_weights(c.map(|(_, w)| w));
                std::array::from_fn(|k| (c[k].0, w[k]))
            }
            Taps::Nearest => {
                let total: f64 = l.iter().map(|&(_, w)| w).sum();
                let mut best = 0;
                for k in 1..4 {
                    if l[k].1 > l[best].1 {
                        best = k;
                    }
                }
                let s = l[best].0;
                [(s, total), (s, 0.0), (s, 0.0), (s, 0.0)]
            }
        }
    }

    /// Interpolates a table of per-sample values at direction `d`.
    pub fn interpolate(&self, table: &[f64], d: DVec3, edge: Edge) -> f64 {
        self.lookup(d, edge).iter().map(|&(s, w)| w * table[s]).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn round_trip_and_unit_length() {
        for i in 0..41 {
            for j in 0..41 {
                let a = -1.0 + 2.0 * i as f64 / 40.0;
                let b = -1.0 + 2.0 * j as f64 / 40.0;
                let d = square_to_hemisphere(a, b);
                assert!((d.length() - 1.0).abs() < 1e-12 && d.z >= 0.0);
                let (a2, b2) = hemisphere_to_square(d);
                if d.z < 1.0 - 1e-12 && d.z > 1e-12 {
                    assert!((a - a2).abs() < 1e-9 && (b - b2).abs() < 1e-9, "({a},{b}) -> ({a2},{b2})");
                }
            }
        }
    }

    /// Relative error of the quadrature of `f` against its exact integral.
    fn quad_err(n: usize, f: impl Fn(DVec3) -> f64, exact: f64) -> f64 {
        let h = Hemisphere::new(n);
        let v: f64 = h.directions().iter().zip(h.weights()).map(|(d, w)| f(*d) * w).sum();
        (v - exact).abs() / exact
    }

    #[test]
    fn jacobian_integrates_to_the_hemisphere() {
        let mut total = 0.0;
        let m = 64;
        for p in 0..m {
            for q in 0..m {
                for &(ga, wa) in &GL8 {
                    for &(gb, wb) in &GL8 {
                        let a = -1.0 + (2.0 * p as f64 + 1.0 + ga) / m as f64;
                        let b = -1.0 + (2.0 * q as f64 + 1.0 + gb) / m as f64;
                        total += wa * wb * jacobian(a, b) / (m * m) as f64;
                    }
                }
            }
        }
        assert!((total - 2.0 * PI).abs() < 1e-6, "{total}");
    }

    #[test]
    fn quadrature_converges_for_cosine_powers() {
        // Midpoint rule on the warped grid, second order: 0.86 % at 8x8,
        // 0.21 % at 16x16 (measured; 0.61 % / 0.15 % without the warp, which
        // was traded for accuracy of lookups near the horizon).
        let mu = |d: DVec3| d.z;
        let mu2 = |d: DVec3| d.z * d.z;
        let (e8, e16) = (quad_err(8, mu, PI), quad_err(16, mu, PI));

        assert!(e8 < 1e-2 && e16 < e8 / 3.5, "mu: {e8} {e16}");
        let (e8, e16) = (quad_err(8, mu2, 2.0 * PI / 3.0), quad_err(16, mu2, 2.0 * PI / 3.0));
        assert!(e8 < 1.7e-2 && e16 < e8 / 3.5, "mu^2: {e8} {e16}");
        // The cells tile the hemisphere: a constant is exact.
        assert!(quad_err(8, |_| 1.0, 2.0 * PI) < 1e-9);
    }

    #[test]
    fn lookup_reproduces_samples_and_ramps_to_zero() {
        let h = Hemisphere::new(8);
        let table: Vec<f64> = h.directions().iter().map(|d| d.z).collect();
        for s in 0..h.count() {
            let v = h.interpolate(&table, h.direction(s), Edge::Zero);
            assert!((v - table[s]).abs() < 1e-9);
        }
        // mu is interpolated well everywhere, including near pole and horizon.
        let mut worst: f64 = 0.0;
        for i in 0..200 {
            for j in 0..50 {
                let phi = 2.0 * PI * i as f64 / 200.0;
                let mu = 0.001 + 0.998 * j as f64 / 49.0;
                let s = (1.0 - mu * mu).sqrt();
                let d = DVec3::new(s * phi.cos(), s * phi.sin(), mu);
                worst = worst.max((h.interpolate(&table, d, Edge::Zero) - mu).abs());
            }
        }
        // mu = (1 - a^2)(1 - b^2) is separable; on the warped 8x8 grid the
        // worst bilinear error is 0.052 (measured), near the pole where the
        // warp makes the cells widest.
        assert!(worst < 0.06, "worst {worst}");
    }

    #[test]
    fn linear_lookup_is_exact_for_linear_functions_and_uses_three_samples() {
        let h = Hemisphere::new(8);
        let plane = |i: usize, j: usize| 0.5 + h.node(i) - 2.0 * h.node(j);
        let table: Vec<f64> = (0..h.count()).map(|s| plane(s % 8, s / 8)).collect();
        let twist: Vec<f64> = (0..h.count()).map(|s| h.node(s % 8) * h.node(s / 8)).collect();
        let mut twisted = 0;
        for i in 0..=60 {
            for j in 0..=60 {
                // Across the whole square: inside the grid and in the
                // extrapolated rings beyond it (Edge::Linear).
                let (a, b) = (-1.0 + 2.0 * i as f64 / 60.0, -1.0 + 2.0 * j as f64 / 60.0);
                let l = h.lookup_square_taps(a, b, Edge::Linear, Taps::Linear);
                let got: f64 = l.iter().map(|&(s, w)| w * table[s]).sum();
                assert!((got - (0.5 + a - 2.0 * b)).abs() < 1e-9, "({a}, {b}): {got}");
                assert!(l.iter().filter(|p| p.1 != 0.0).count() <= 3, "{l:?}");
                let bil = h.lookup_square_taps(a, b, Edge::Linear, Taps::Bilinear);
                let sum = |l: &[(usize, f64); 4]| l.iter().map(|p| p.1).sum::<f64>();
                assert!((sum(&l) - sum(&bil)).abs() < 1e-12);
                // Bilinear reproduces a * b; the triangles do not (only on
                // the cells' edges), so the two lookups really differ.
                let bt: f64 = bil.iter().map(|&(s, w)| w * twist[s]).sum();
                assert!((bt - a * b).abs() < 1e-9, "bilinear ({a}, {b}): {bt}");
                let lt: f64 = l.iter().map(|&(s, w)| w * twist[s]).sum();
                if (lt - a * b).abs() > 1e-6 {
                    twisted += 1;
                }
            }
        }
        assert!(twisted > 1000, "{twisted}");
    }

    #[test]
    fn linear_lookup_is_continuous_and_reproduces_samples() {
        let h = Hemisphere::new(6);
        let table: Vec<f64> = (0..h.count()).map(|s| ((s * 7919) % 23) as f64).collect();
        let at = |a: f64, b: f64, e: Edge| -> f64 {
            h.lookup_square_taps(a, b, e, Taps::Linear).iter().map(|&(s, w)| w * table[s]).sum()
        };
        for s in 0..h.count() {
            let (a, b) = (h.node(s % 6), h.node(s / 6));
            assert!((at(a, b, Edge::Zero) - table[s]).abs() < 1e-9);
        }
        // Lipschitz along lines that cross cell edges and diagonals, in every
        // region of the square: steps of 1e-6 move the value by at most
        // (largest table step 22) x (largest slope of the weights) x 1e-6.
        for edge in [Edge::Zero, Edge::Linear] {
            for k in 0..400 {
                let a = -0.999 + 1.998 * k as f64 / 400.0;
                let b = 0.9 * (3.1 * a).sin();
                let d = 1e-6;
                let jump = (at(a + d, b + d, edge) - at(a, b, edge)).abs();
                assert!(jump < 22.0 * 100.0 * d, "{edge:?} ({a}, {b}): {jump}");
            }
        }
    }
}
