//! The dipole diffusion profile of Jensen et al. (2001), as PHYSICS.md
//! writes it and public renderers implement it.
//!
//! Per colour channel, for a homogeneous half-space with reduced scattering
//! `sigma_s' = sigma_s (1 - g)` and absorption `sigma_a` (1/mm):
//! `sigma_t' = sigma_a + sigma_s'`, `alpha' = sigma_s' / sigma_t'`,
//! `sigma_tr = sqrt(3 sigma_a sigma_t')`, `z_r = 1 / sigma_t'`,
//! `z_v = z_r (1 + 4A/3)`, and
//! `R_d(r) = alpha'/(4 pi) [z_r (sigma_tr d_r + 1) e^(-sigma_tr d_r) / d_r^3
//!  + z_v (sigma_tr d_v + 1) e^(-sigma_tr d_v) / d_v^3]` in 1/mm^2.
//!
//! The shell-core interface is index-matched, so the core always uses
//! `eta = 1` (`A = 1.0032`); other `eta` exist for the formula's own tests.
//!
//! Limits (PHYSICS.md) are handled without NaN or Inf: `sigma_a -> 0`
//! (`sigma_tr = 0`, the kernel decays like `1/r^3` and its tail like `1/R`),
//! `alpha' -> 0`, a medium with `sigma_t' = 0` (no diffusion at all: `R_d = 0`),
//! `r -> 0` (`d_r >= z_r > 0`) and `r -> infinity`.

use std::f64::consts::PI;

use crate::scene::HomogeneousCore;

/// The diffuse Fresnel reflectance fit `F_dr(eta)` (Jensen 2001, Eq. 7 fit).
pub fn fresnel_diffuse(eta: f64) -> f64 {
    -1.440 / (eta * eta) + 0.710 / eta + 0.668 + 0.0636 * eta
}

/// The boundary term `A = (1 + F_dr) / (1 - F_dr)`.
pub fn boundary_a(eta: f64) -> f64 {
    let f = fresnel_diffuse(eta);
    (1.0 + f) / (1.0 - f)
}

/// `A` at the index-matched shell-core interface (`eta = 1`).
pub fn a_index_matched() -> f64 {
    boundary_a(1.0)
}

/// Errors in dipole parameters.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DipoleError {
    /// A coefficient is negative or not finite.
    #[error("dipole: {name} = {value} must be finite and >= 0 (1/mm)")]
    Coefficient {
        /// Which coefficient.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The relative index is not a finite number > 0.
    #[error("dipole: eta = {0} must be finite and > 0")]
    Eta(f64),
    /// `A` came out non-positive (eta far outside the fit's range).
    #[error("dipole: eta = {0} gives a non-positive boundary term A; the F_dr fit holds for eta in about [1, 3]")]
    Boundary(f64),
}

/// One channel's dipole.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dipole {
    /// Reduced albedo `alpha'`.
    pub alpha_p: f64,
    /// Effective transport coefficient `sigma_tr`, 1/mm.
    pub sigma_tr: f64,
    /// Depth of the real source `z_r = 1/sigma_t'`, mm (infinite when `sigma_t' = 0`).
    pub z_r: f64,
    /// Height of the virtual source `z_v = z_r (1 + 4A/3)`, mm.
    pub z_v: f64,
    /// Boundary term `A`.
    pub a: f64,
}

impl Dipole {
    /// The dipole for reduced scattering `sigma_s_p` and absorption `sigma_a`
    /// (1/mm) at relative index `eta`.
    pub fn new(sigma_s_p: f64, sigma_a: f64, eta: f64) -> Result<Dipole, DipoleError> {
        for (name, value) in [("sigma_s'", sigma_s_p), ("sigma_a", sigma_a)] {
            if !value.is_finite() || value < 0.0 {
                return Err(DipoleError::Coefficient { name, value });
            }
        }
        if !eta.is_finite() || eta <= 0.0 {
            return Err(DipoleError::Eta(eta));
        }
        let a = boundary_a(eta);
        if !a.is_finite() || a <= 0.0 {
            return Err(DipoleError::Boundary(eta));
        }
        let sigma_t_p = sigma_a + sigma_s_p;
        if sigma_t_p <= 0.0 || sigma_s_p == 0.0 {
            // No scattering: nothing diffuses back.
            return Ok(Dipole { alpha_p: 0.0, sigma_tr: 0.0, z_r: f64::INFINITY, z_v: f64::INFINITY, a });
        }
        let z_r = 1.0 / sigma_t_p;
        Ok(Dipole {
            alpha_p: sigma_s_p / sigma_t_p,
            sigma_tr: (3.0 * sigma_a * sigma_t_p).sqrt(),
            z_r,
            z_v: z_r * (1.0 + 4.0 * a / 3.0),
            a,
        })
    }

    /// The three channels of a homogeneous core at the index-matched
    /// interface (`eta = 1`), with `sigma_s' = sigma_s (1 - g)`.
    pub fn for_core(core: &HomogeneousCore) -> Result<[Dipole; 3], DipoleError> {
        let g = core.g as f64;
        if !g.is_finite() || g.abs() >= 1.0 {
            return Err(DipoleError::Coefficient { name: "g", value: g });
        }
        let mut out = [Dipole::new(0.0, 0.0, 1.0)?; 3];
        for c in 0..3 {
            out[c] = Dipole::new(core.sigma_s[c] as f64 * (1.0 - g), core.sigma_a[c] as f64, 1.0)?;
        }
        Ok(out)
    }

    /// Whether this channel diffuses at all (`alpha' > 0`).
    pub fn active(&self) -> bool {
        self.alpha_p > 0.0
    }

    /// `R_d(r)`, 1/mm^2: flux out per unit area at distance `r` (mm) per unit
    /// flux in.
    pub fn rd(&self, r: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let r2 = r * r;
        let term = |z: f64| {
            let d = (r2 + z * z).sqrt();
            z * (self.sigma_tr * d + 1.0) * (-self.sigma_tr * d).exp() / (d * d * d)
        };
        self.alpha_p / (4.0 * PI) * (term(self.z_r) + term(self.z_v))
    }

    /// The total diffuse reflectance `R_d,tot = integral R_d 2 pi r dr`, closed form.
    pub fn total(&self) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let s = (3.0 * (1.0 - self.alpha_p)).sqrt();
        0.5 * self.alpha_p * (1.0 + (-(4.0 / 3.0) * self.a * s).exp()) * (-s).exp()
    }

    /// The total diffuse reflectance of light that enters at `cos theta =
    /// mu` and is taken to first scatter at the depth `mu z_r` along its
    /// path (the real source at `mu z_r`, the virtual one the same
    /// extrapolation distance above the surface): `alpha'/2 (e^(-sigma_tr
    /// mu z_r) + e^(-sigma_tr (mu z_r + z_v - z_r)))`. At `mu = 1` it is
    /// [`Dipole::total`]; oblique light starts shallower and more of it
    /// returns.
    pub fn total_at(&self, mu: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let z = mu.clamp(0.0, 1.0) * self.z_r;
        0.5 * self.alpha_p * ((-self.sigma_tr * z).exp() + (-self.sigma_tr * (z + self.z_v - self.z_r)).exp())
    }

    /// The exact tail `integral_R^inf R_d(r) 2 pi r dr`.
    pub fn tail(&self, radius: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let r2 = radius * radius;
        let term = |z: f64| {
            let d = (r2 + z * z).sqrt();
            z * (-self.sigma_tr * d).exp() / d
        };
        0.5 * self.alpha_p * (term(self.z_r) + term(self.z_v))
    }

    /// `integral_0^R R_d(r) 2 pi r dr`, computed as the closed-form difference
    /// of the two source terms so that it keeps full precision at small `R`.
    pub fn within(&self, radius: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let r2 = radius * radius;
        // z e^(-s z)/z - z e^(-s d)/d for each source, written to avoid cancellation.
        let term = |z: f64| {
            let d = (r2 + z * z).sqrt();
            let s = self.sigma_tr;
            // e^(-s z) - (z/d) e^(-s d) = e^(-s z) [1 - (z/d) e^(-s (d - z))]
            let dz = r2 / (d + z); // d - z without cancellation
            (-s * z).exp() * (dz / d - (z / d) * (-s * dz).exp_m1())
        };
        0.5 * self.alpha_p * (term(self.z_r) + term(self.z_v))
    }

    /// A radius beyond which at most `fraction` of `R_d,tot` lies (bisection on
    /// the exact tail). Finite for every active channel, also when
    /// `sigma_a = 0`, where the tail decays only like `1/R`.
    pub fn radius_for_tail(&self, fraction: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let target = fraction.clamp(1e-15, 1.0) * self.total();
        let (mut lo, mut hi) = (0.0, self.z_v.max(1e-9));
        while self.tail(hi) > target && hi < 1e12 {
            lo = hi;
            hi *= 2.0;
        }
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if self.tail(mid) > target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi
    }
}

/// The exponential integral `E_1(x)` for `x > 0` (series below 1, Lentz's
/// continued fraction above; relative error about 1e-15).
pub fn expint_e1(x: f64) -> f64 {
    const EULER: f64 = 0.577_215_664_901_532_9;
    if x <= 0.0 {
        return f64::INFINITY;
    }
    if x <= 1.0 {
        // E_1(x) = -gamma - ln x - sum_{k>=1} (-x)^k / (k k!)
        let (mut sum, mut term) = (0.0, 1.0);
        for k in 1..60 {
            term *= -x / k as f64;
            let add = term / k as f64;
            sum += add;
            if add.abs() < 1e-17 * sum.abs() {
                break;
            }
        }
        return -EULER - x.ln() - sum;
    }
    // e^(-x) / (x + 1 - 1 / (x + 3 - 4 / (x + 5 - ...))), modified Lentz.
    let tiny = 1e-300;
    let mut b = x + 1.0;
    let mut c = 1.0 / tiny;
    let mut d = 1.0 / b;
    let mut h = d;
    for i in 1..200 {
        let a = -((i * i) as f64);
        b += 2.0;
        d = 1.0 / (a * d + b);
        c = b + a / c;
        let del = c * d;
        h *= del;
        if (del - 1.0).abs() < 1e-16 {
            break;
        }
    }
    h * (-x).exp()
}

/// `E_2(x) = e^(-x) - x E_1(x)` for `x >= 0` (`E_2(0) = 1`).
pub fn expint_e2(x: f64) -> f64 {
    if x <= 0.0 {
        return 1.0;
    }
    (-x).exp() - x * expint_e1(x)
}

/// `2 (1/p - ln(1 + p)/p^2) = integral_0^inf 2 E_2(x) e^(-p x) dx`, the
/// Laplace transform of the diffuse first-collision depth density.
fn diffuse_depth_transform(p: f64) -> f64 {
    if p < 0.1 {
        // 2 sum_n (-p)^n / (n + 2)
        let (mut sum, mut pw) = (0.0, 1.0);
        for n in 0..24 {
            sum += pw / (n + 2) as f64;
            pw *= -p;
        }
        2.0 * sum
    } else {
        2.0 * (1.0 / p - p.ln_1p() / (p * p))
    }
}

/// The dipole for diffuse (cosine-distributed) incidence: Jensen's dipole
/// pair with its real source at depth `z` (and the virtual source mirrored
/// about the same extrapolated boundary, at height `z + 4AD`), averaged over
/// the depth density of the first collision of diffuse light,
/// `p(z) = 2 sigma_t' E_2(sigma_t' z)` (mean `2/(3 sigma_t')`, against
/// `1/sigma_t'` = `z_r` for normal incidence), in the spirit of photon beam
/// diffusion (Habel et al. 2013):
/// `R_x(r) = integral_0^inf p(z) R(r; z) dz`.
///
/// Its total has a closed form, `(alpha'/2) F(p) (1 + e^(-(4A/3) p))` with
/// `p = sigma_tr z_r` and `F(p) = 2 (1/p - ln(1 + p)/p^2)` (the classical
/// dipole has `e^(-p)` in place of `F(p)`). `R_x(r)` diverges like
/// `alpha' sigma_t' / (2 pi r)` at `r -> 0` (sources arbitrarily close to the
/// surface), integrably; `r R_x(r)` is tabulated on a geometric grid in `r`,
/// and `within`/`tail` are the per-depth closed forms integrated over `p(z)`.
#[derive(Clone, Debug, PartialEq)]
pub struct DiffuseDipole {
    /// The classical dipole of the same medium (`z_r`, `z_v`, `sigma_tr`, `alpha'`).
    pub dipole: Dipole,
    /// Depth quadrature `(z, weight)` of `p(z) dz`.
    depths: Vec<(f64, f64)>,
    /// Grid: `r_k = r0 q^k`, `k < g.len()`.
    r0: f64,
    ln_q: f64,
    /// `ln(r_k R_x(r_k))`, interpolated linearly in `ln r`.
    g: Vec<f64>,
}

/// Gauss-Legendre nodes and weights on [-1, 1], 5 points.
const GL5: [(f64, f64); 5] = [
    (-0.906_179_845_938_664, 0.236_926_885_056_189_1),
    (-0.538_469_310_105_683, 0.478_628_670_499_366_5),
    (0.0, 0.568_888_888_888_888_9),
    (0.538_469_310_105_683, 0.478_628_670_499_366_5),
    (0.906_179_845_938_664, 0.236_926_885_056_189_1),
];

impl DiffuseDipole {
    /// Grid step of the radial table (1 %).
    const Q: f64 = 1.01;

    /// The diffuse-incidence kernel of a classical dipole's medium.
    pub fn new(dipole: Dipole) -> DiffuseDipole {
        let mut out = DiffuseDipole { dipole, depths: vec![], r0: 1.0, ln_q: Self::Q.ln(), g: vec![] };
        if !dipole.active() {
            return out;
        }
        let sigma = 1.0 / dipole.z_r;
        // In x = sigma z: [0, 1e-7], then geometric (ratio 1.25) to 45, where
        // 2 E_2(x) < 1e-20; 5-point Gauss-Legendre per interval.
        let mut edges: Vec<f64> = vec![0.0, 1e-7];
        while *edges.last().unwrap() < 45.0 {
            let e = edges.last().unwrap() * 1.25;
            edges.push(e.min(45.0));
        }
        for w in edges.windows(2) {
            let (a, b) = (w[0], w[1]);
            for (x, wt) in GL5 {
                let xm = 0.5 * (a + b) + 0.5 * (b - a) * x;
                out.depths.push((xm / sigma, 0.5 * (b - a) * wt * 2.0 * expint_e2(xm)));
            }
        }
        out.r0 = 1e-4 * dipole.z_r;
        // Up to where the profile is e^(-40) of its start (or 100 z_v when
        // sigma_tr is small); beyond, the depth sum is evaluated directly.
        let r_max = (1e4 * dipole.z_v).min((40.0 / dipole.sigma_tr).max(100.0 * dipole.z_v));
        let n = ((r_max / out.r0).ln() / out.ln_q).ceil() as usize + 1;
        out.g = (0..n)
            .map(|k| {
                let r = out.r0 * (out.ln_q * k as f64).exp();
                (r * out.rd_direct(r)).ln()
            })
            .collect();
        out
    }

    /// The three channels for a core (see [`Dipole::for_core`]).
    pub fn for_core(core: &HomogeneousCore) -> Result<[DiffuseDipole; 3], DipoleError> {
        let d = Dipole::for_core(core)?;
        Ok(std::array::from_fn(|c| DiffuseDipole::new(d[c])))
    }

    /// Whether this channel diffuses at all.
    pub fn active(&self) -> bool {
        self.dipole.active()
    }

    /// `4AD`, the distance from a real source to its virtual image's mirror height.
    fn shift(&self) -> f64 {
        self.dipole.z_v - self.dipole.z_r
    }

    /// `R(r; z)`: the dipole pair for a real source at depth `z`.
    fn point(&self, r: f64, z: f64) -> f64 {
        let (s, r2) = (self.dipole.sigma_tr, r * r);
        let term = |z: f64| {
            let d = (r2 + z * z).sqrt();
            z * (s * d + 1.0) * (-s * d).exp() / (d * d * d)
        };
        self.dipole.alpha_p / (4.0 * PI) * (term(z) + term(z + self.shift()))
    }

    /// `R_x(r)` by the depth quadrature (no table).
    pub fn rd_direct(&self, r: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        self.depths.iter().map(|&(z, w)| w * self.point(r, z)).sum()
    }

    /// `R_x(r)`, 1/mm^2 (infinite at `r = 0`).
    pub fn rd(&self, r: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        if r <= 0.0 {
            return f64::INFINITY;
        }
        let t = (r / self.r0).ln() / self.ln_q;
        if t <= 0.0 {
            // r R_x(r) is nearly constant below the grid: alpha' sigma_t' / (2 pi) at 0.
            let g0 = self.dipole.alpha_p / (2.0 * PI * self.dipole.z_r);
            let f = r / self.r0;
            return (g0 * (1.0 - f) + self.g[0].exp() * f) / r;
        }
        let k = t.floor() as usize;
        if k + 1 >= self.g.len() {
            return self.rd_direct(r);
        }
        let f = t - k as f64;
        (self.g[k] * (1.0 - f) + self.g[k + 1] * f).exp() / r
    }

    /// Closed-form total `integral R_x 2 pi r dr`.
    pub fn total(&self) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let p = self.dipole.sigma_tr * self.dipole.z_r;
        0.5 * self.dipole.alpha_p * diffuse_depth_transform(p) * (1.0 + (-self.dipole.sigma_tr * self.shift()).exp())
    }

    /// The ratio of this total to the classical dipole's (diffuse over collimated).
    pub fn total_ratio(&self) -> f64 {
        if !self.active() { 1.0 } else { self.total() / self.dipole.total() }
    }

    /// `integral_R^inf R_x 2 pi r dr` (the per-depth closed form over `p(z)`).
    pub fn tail(&self, radius: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let (s, r2) = (self.dipole.sigma_tr, radius * radius);
        let term = |z: f64| {
            let d = (r2 + z * z).sqrt();
            z * (-s * d).exp() / d
        };
        let sum: f64 = self.depths.iter().map(|&(z, w)| w * (term(z) + term(z + self.shift()))).sum();
        0.5 * self.dipole.alpha_p * sum
    }

    /// `integral_0^R R_x 2 pi r dr`, cancellation-free at small `R`.
    pub fn within(&self, radius: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let (s, r2) = (self.dipole.sigma_tr, radius * radius);
        let term = |z: f64| {
            let d = (r2 + z * z).sqrt();
            let dz = r2 / (d + z);
            (-s * z).exp() * (dz / d - (z / d) * (-s * dz).exp_m1())
        };
        let sum: f64 = self.depths.iter().map(|&(z, w)| w * (term(z) + term(z + self.shift()))).sum();
        0.5 * self.dipole.alpha_p * sum
    }

    /// A radius beyond which at most `fraction` of the total lies.
    pub fn radius_for_tail(&self, fraction: f64) -> f64 {
        if !self.active() {
            return 0.0;
        }
        let target = fraction.clamp(1e-15, 1.0) * self.total();
        let (mut lo, mut hi) = (0.0, self.dipole.z_v.max(1e-9));
        while self.tail(hi) > target && hi < 1e12 {
            lo = hi;
            hi *= 2.0;
        }
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if self.tail(mid) > target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::presets::measured;

    fn table(name: &str, eta: f64) -> [Dipole; 3] {
        let m = measured(name).unwrap();
        std::array::from_fn(|c| Dipole::new(m.sigma_s_prime[c] as f64, m.sigma_a[c] as f64, eta).unwrap())
    }

    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * b.abs()
    }

    // The check values of PHYSICS.md are printed to 3-5 digits; tolerances are
    // half a unit of the last printed digit, relative.
    #[test]
    fn boundary_terms_match_physics_md() {
        assert!((boundary_a(1.3) - 2.6021).abs() < 5e-5, "{}", boundary_a(1.3));
        assert!((boundary_a(1.5) - 3.9595).abs() < 5e-5, "{}", boundary_a(1.5));
        assert!((a_index_matched() - 1.0032).abs() < 5e-5, "{}", a_index_matched());
    }

    #[test]
    fn check_values_at_table_eta() {
        let expect = [
            ("marble", 1.5, [0.830, 0.791, 0.753]),
            ("skin1", 1.3, [0.436, 0.227, 0.131]),
            ("ketchup", 1.3, [0.164, 0.006, 0.002]),
            ("wholemilk", 1.3, [0.908, 0.881, 0.759]),
        ];
        for (name, eta, tot) in expect {
            let d = table(name, eta);
            for c in 0..3 {
                assert!((d[c].total() - tot[c]).abs() <= 5e-4, "{name} {c}: {} vs {}", d[c].total(), tot[c]);
            }
        }
        let m = table("marble", 1.5);
        assert!(close(m[0].rd(0.0), 0.39075, 2e-5), "{}", m[0].rd(0.0));
        assert!(close(m[0].rd(1.0), 0.034847, 2e-5), "{}", m[0].rd(1.0));
        for (c, want) in [8.51, 5.57, 3.95].into_iter().enumerate() {
            assert!((1.0 / m[c].sigma_tr - want).abs() < 5e-3, "1/sigma_tr {c}: {}", 1.0 / m[c].sigma_tr);
        }
    }

    #[test]
    fn check_values_at_eta_one() {
        let m = table("marble", 1.0);
        for (c, want) in [0.914, 0.892, 0.868].into_iter().enumerate() {
            assert!((m[c].total() - want).abs() <= 5e-4, "marble {c}: {}", m[c].total());
        }
        assert!(close(m[0].rd(0.0), 0.4509, 1.2e-4), "{}", m[0].rd(0.0));
        assert!(close(m[0].rd(1.0), 0.05388, 1e-4), "{}", m[0].rd(1.0));
        let s = table("skin1", 1.0);
        for (c, want) in [0.547, 0.291, 0.161].into_iter().enumerate() {
            assert!((s[c].total() - want).abs() <= 5e-4, "skin1 {c}: {}", s[c].total());
        }
    }

    /// Radial integral by composite Gauss-Legendre on a geometric grid in r.
    fn radial_integral(d: &Dipole, r_max: f64) -> f64 {
        let (x, w) = (
            [-0.906179845938664, -0.538469310105683, 0.0, 0.538469310105683, 0.906179845938664],
            [0.236926885056189, 0.478628670499366, 0.568888888888889, 0.478628670499366, 0.236926885056189],
        );
        let mut edges = vec![0.0];
        let mut r = 1e-4 * d.z_r;
        while r < r_max {
            edges.push(r);
            r *= 1.05;
        }
        edges.push(r_max);
        let mut sum = 0.0;
        for e in edges.windows(2) {
            let (a, b) = (e[0], e[1]);
            for k in 0..5 {
                let rr = 0.5 * (a + b) + 0.5 * (b - a) * x[k];
                sum += 0.5 * (b - a) * w[k] * d.rd(rr) * 2.0 * PI * rr;
            }
        }
        sum
    }

    #[test]
    fn radial_integral_reproduces_total_and_tail() {
        for name in ["marble", "skin1", "ketchup", "spectralon", "cream"] {
            for eta in [1.0, 1.3] {
                for d in table(name, eta) {
                    let r_max = 20.0 * d.z_v;
                    let integral = radial_integral(&d, r_max) + d.tail(r_max);
                    // Quadrature of a smooth integrand on a 5 % geometric grid: 1e-9.
                    assert!(close(integral, d.total(), 1e-9), "{name} eta {eta}: {integral} vs {}", d.total());
                    let within = d.within(r_max);
                    assert!(close(within + d.tail(r_max), d.total(), 1e-12), "{name}: within + tail");
                    assert!(close(within, radial_integral(&d, r_max), 1e-9), "{name}: within");
                }
            }
        }
    }

    #[test]
    fn limits_are_finite() {
        let cases = [(1.0, 0.0), (0.0, 1.0), (0.0, 0.0), (1e-12, 1.0), (1.0, 1e-30), (1e6, 1e-6), (1e-6, 1e6)];
        for (s, a) in cases {
            let d = Dipole::new(s, a, 1.0).unwrap();
            for r in [0.0, 1e-12, 1e-3, 1.0, 1e3, 1e12, f64::MAX.sqrt()] {
                let v = d.rd(r);
                assert!(v.is_finite() && v >= 0.0, "rd({r}) = {v} for s' = {s}, a = {a}");
                let t = d.tail(r);
                assert!(t.is_finite() && t >= 0.0 && t <= d.total() + 1e-15, "tail({r}) = {t}");
                let w = d.within(r);
                assert!(w.is_finite() && w >= -1e-15, "within({r}) = {w}");
            }
            assert!(d.total().is_finite() && (0.0..=1.0).contains(&d.total()));
            assert!(d.radius_for_tail(1e-3).is_finite());
        }
        // sigma_a = 0: all diffused light returns in the dipole model only up to
        // the boundary term; the total is alpha'/2 (1 + 1) = 1.
        let d = Dipole::new(1.0, 0.0, 1.0).unwrap();
        assert!(close(d.total(), 1.0, 1e-15));
        // The 1/R tail: doubling R halves it.
        assert!(close(d.tail(2e4) / d.tail(1e4), 0.5, 1e-6));
        // eta -> 1 is smooth.
        let a = Dipole::new(1.0, 0.1, 1.0).unwrap().total();
        let b = Dipole::new(1.0, 0.1, 1.0 + 1e-9).unwrap().total();
        assert!((a - b).abs() < 1e-8);
    }

    #[test]
    fn bad_parameters_are_refused() {
        assert!(matches!(Dipole::new(-1.0, 0.0, 1.0), Err(DipoleError::Coefficient { .. })));
        assert!(matches!(Dipole::new(1.0, f64::NAN, 1.0), Err(DipoleError::Coefficient { .. })));
        assert!(matches!(Dipole::new(1.0, 0.1, 0.0), Err(DipoleError::Eta(_))));
        assert!(matches!(Dipole::new(1.0, 0.1, 0.2), Err(DipoleError::Boundary(_))));
    }

    #[test]
    fn exponential_integrals() {
        // Abramowitz and Stegun, Table 5.1.
        for (x, e1) in [(0.5, 0.559_773_594_776_160_8), (1.0, 0.219_383_934_395_520_3), (2.0, 0.048_900_510_708_061_1)]
        {
            assert!(close(expint_e1(x), e1, 1e-13), "E_1({x}) = {}", expint_e1(x));
        }
        assert!(close(expint_e2(1.0), 0.148_495_506_775_922_0, 1e-13), "{}", expint_e2(1.0));
        assert_eq!(expint_e2(0.0), 1.0);
        // The series and the closed form of the depth transform meet at p = 0.1.
        let (a, b) = (diffuse_depth_transform(0.1 - 1e-15), diffuse_depth_transform(0.1 + 1e-15));
        assert!((a - b).abs() < 1e-14, "{a} vs {b}");
        assert!(close(diffuse_depth_transform(0.0), 1.0, 1e-15));
    }

    #[test]
    fn diffuse_kernel_integrates_to_its_closed_form() {
        for name in ["marble", "skin1", "ketchup", "spectralon", "cream"] {
            for d in table(name, 1.0) {
                let x = DiffuseDipole::new(d);
                // The depth rule against the closed form: per-depth totals over p(z).
                let s = d.sigma_tr;
                let by_depth: f64 = x
                    .depths
                    .iter()
                    .map(|&(z, w)| w * 0.5 * d.alpha_p * ((-s * z).exp() + (-s * (z + d.z_v - d.z_r)).exp()))
                    .sum();
                assert!(close(by_depth, x.total(), 1e-10), "{name}: depth rule {by_depth} vs {}", x.total());
                // within + tail is the total at every radius (same rule, independent formulas).
                for r in [1e-6, 1e-3 * d.z_r, d.z_r, 10.0 * d.z_v, 1e3 * d.z_v] {
                    assert!(close(x.within(r) + x.tail(r), x.total(), 1e-9), "{name}: within + tail at {r}");
                }
                // The radial integral of the tabulated profile: 2 pi integral r R_x dr is the
                // integral of the table's r R_x, linear in ln r on a 1 % grid: 1e-4.
                let mut edges = vec![0.0];
                let mut r = 1e-5 * d.z_r;
                let r_max = 50.0 * d.z_v;
                while r < r_max {
                    edges.push(r);
                    r *= 1.03;
                }
                edges.push(r_max);
                let mut sum = 0.0;
                for e in edges.windows(2) {
                    let (a, b) = (e[0], e[1]);
                    for (t, w) in GL5 {
                        let rr = 0.5 * (a + b) + 0.5 * (b - a) * t;
                        sum += 0.5 * (b - a) * w * x.rd(rr) * 2.0 * PI * rr;
                    }
                }
                let integral = sum + x.tail(r_max);
                assert!(close(integral, x.total(), 1e-4), "{name}: {integral} vs {}", x.total());
                // The table against the direct depth sum.
                // ln(r R_x) linear in ln r on a 1 % grid: the error is about
                // 1.2e-5 (1 + sigma_tr r) relative (the curvature of -sigma_tr r in ln r).
                for r in [3e-4 * d.z_r, 0.1 * d.z_r, 0.77 * d.z_r, 3.3 * d.z_v, 30.0 * d.z_v, 900.0 * d.z_v] {
                    let tol = 3e-5 * (1.0 + d.sigma_tr * r);
                    assert!(close(x.rd(r), x.rd_direct(r), tol), "{name}: rd({r}) {} vs {}", x.rd(r), x.rd_direct(r));
                }
                // Shallower sources: more light returns than for normal incidence (equal when sigma_a = 0).
                assert!(x.total() >= d.total() * (1.0 - 1e-15), "{name}");
            }
        }
        // sigma_a = 0: everything returns, as for the classical dipole.
        let x = DiffuseDipole::new(Dipole::new(1.0, 0.0, 1.0).unwrap());
        assert!(close(x.total(), 1.0, 1e-15));
        // skin1 at eta = 1 (the numbers BENCHMARKS.md quotes): diffuse / collimated totals.
        let s = table("skin1", 1.0).map(DiffuseDipole::new);
        for (c, want) in [0.6332, 0.4043, 0.2655].into_iter().enumerate() {
            assert!((s[c].total() - want).abs() < 5e-5, "skin1 {c}: {}", s[c].total());
        }
    }

    #[test]
    fn diffuse_kernel_limits_are_finite() {
        for (sp, a) in [(1.0, 0.0), (0.0, 1.0), (1e-12, 1.0), (1.0, 1e-30), (1e6, 1e-6), (1e-6, 1e6)] {
            let x = DiffuseDipole::new(Dipole::new(sp, a, 1.0).unwrap());
            for r in [1e-12, 1e-3, 1.0, 1e3, 1e12] {
                let v = x.rd(r);
                assert!(v.is_finite() && v >= 0.0, "rd({r}) = {v} for s' = {sp}, a = {a}");
                assert!(x.tail(r).is_finite() && x.within(r).is_finite());
            }
            assert!(x.total().is_finite() && (0.0..=1.0).contains(&x.total()));
            assert!(x.radius_for_tail(1e-3).is_finite());
        }
    }
}
