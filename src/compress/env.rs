//! `f_shell` for environment lighting: per view and texel, the SH projection
//! over the light hemisphere (zero below the horizon).
//!
//! `c_i(t, v, c) = integral over the upper hemisphere of f_shell(t, v, l, c)
//! y_i(l) dl` is linear in the light samples, so it is a matrix `P` (`bands^2
//! x lights`) applied to every (view, texel, channel). Two choices of `P`
//! ([`Projection`]):
//!
//! - `Interpolant` (default): `P_il = integral phi_l y_i`, with `phi_l` the
//!   bilinear "hat" of light sample `l` in the hemisphere's lookup
//!   ([`Edge::Zero`]: ramping to zero at the horizon), integrated by
//!   8 x 8-point Gauss-Legendre on every cell between grid nodes (and between
//!   the outermost nodes and the horizon), in the warped grid coordinate with
//!   the map's Jacobian. This projects exactly the function the bilinear
//!   lookups reconstruct, so with them the two modes agree under the same
//!   light. The renderer's default lookups are piecewise linear
//!   ([`crate::hemisphere::Taps`]), whose interpolant differs from the
//!   bilinear one by 1.3-2.7 % relative RMS on the jade material's frames
//!   (`tests/render_gpu.rs`, `srtf bench render`'s last column), less than
//!   either interpolant's own error on the oracle of
//!   `tests/transport_oracles.rs` (6.6-6.7 % at 8 x 8); the projection was
//!   left on the bilinear hats.
//! - `Midpoint`: `P_il = w_l y_i(d_l)`, the hemisphere's own quadrature
//!   weights (the midpoint rule, what a plain projection of the samples does).
//!
//! Error measure (the continuous form of PHYSICS.md's relative RMS): the L2
//! norm over the whole sphere of `f~ - sum_i c_i y_i`, where `f~` is the
//! interpolant (zero below the horizon), summed over (view, texel, channel)
//! and divided by the sum of `||f~||^2`. With `p` the interpolant's exact
//! projection and `c` the stored coefficients, `||f~ - c.y||^2 = (||f~||^2 -
//! |p|^2) + |c - p|^2` (orthonormality), with `||f~||^2 = f^T M f` and `M` the
//! hats' mass matrix. So with `Interpolant` the error falls monotonically
//! with the band count, and the same formula measures `Midpoint` and
//! quantised coefficients. The bound it gives is the one rendering needs: for
//! any environment `L`, `|integral f~ L - c.L_sh| <= ||f~ - c.y|| ||L||`.

use super::{CompressError, Projection};
use crate::hemisphere::{self, Edge, Hemisphere};
use crate::sh::{self, ShError};
use crate::transport::material::Tables;
use rayon::prelude::*;

/// Gauss-Legendre points per axis in each cell of the interpolant quadrature.
const CELL_ORDER: usize = 8;

/// Projection matrices of one light hemisphere and band count.
pub struct Projector {
    /// Bands.
    pub bands: usize,
    /// Light samples.
    pub lights: usize,
    /// `P` of the interpolant, `[i * lights + l]`.
    pub interpolant: Vec<f64>,
    /// `P` of the midpoint rule, `[i * lights + l]`.
    pub midpoint: Vec<f64>,
    /// Nonzero entries `(l, l', M_ll')` of the hats' mass matrix (sr).
    pub mass: Vec<(usize, usize, f64)>,
    /// Sum of all quadrature weights of the interpolant rule (`2 pi`, sr).
    pub solid_angle: f64,
}

impl Projector {
    /// The matrices for `hemi` and `bands` bands.
    pub fn new(hemi: &Hemisphere, bands: usize) -> Result<Projector, CompressError> {
        let nb = sh::count(bands);
        let nl = hemi.count();
        let n = hemi.n;
        let mut midpoint = vec![0.0; nb * nl];
        let mut y = vec![0.0; nb];
        for l in 0..nl {
            sh::eval(bands, hemi.direction(l), &mut y)?;
            for i in 0..nb {
                midpoint[i * nl + l] = hemi.weight(l) * y[i];
            }
        }
        // Breakpoints of the bilinear interpolant along each axis, in t.
        let mut br = vec![-1.0];
        br.extend((0..n).map(|i| hemi.node(i)));
        br.push(1.0);
        let gl = sh::gauss_legendre(CELL_ORDER);
        let mut pts: Vec<(f64, f64)> = Vec::new(); // (t, weight in t)
        for w in br.windows(2) {
            let (a, b) = (w[0], w[1]);
            for &(x, wx) in &gl {
                pts.push((0.5 * (a + b) + 0.5 * (b - a) * x, 0.5 * (b - a) * wx));
            }
        }
        let mut interpolant = vec![0.0; nb * nl];
        let mut dense_mass = std::collections::BTreeMap::<(usize, usize), f64>::new();
        let mut solid_angle = 0.0;
        for &(tb, wb) in &pts {
            for &(ta, wa) in &pts {
                let (a, b) = (hemisphere::warp(ta), hemisphere::warp(tb));
                let dw = wa * wb * hemisphere::jacobian(a, b) * hemisphere::warp_deriv(ta) * hemisphere::warp_deriv(tb);
                solid_angle += dw;
                let d = hemisphere::square_to_hemisphere(a, b);
                if d.z <= 0.0 {
                    continue;
                }
                sh::eval(bands, d, &mut y)?;
                let hats = merge(hemi.lookup_square(ta, tb, Edge::Zero));
                for &(l, h) in &hats {
                    for i in 0..nb {
                        interpolant[i * nl + l] += dw * h * y[i];
                    }
                    for &(l2, h2) in &hats {
                        *dense_mass.entry((l, l2)).or_insert(0.0) += dw * h * h2;
                    }
                }
            }
        }
        let mass = dense_mass.into_iter().map(|((a, b), m)| (a, b, m)).collect();
        Ok(Projector { bands, lights: nl, interpolant, midpoint, mass, solid_angle })
    }

    /// The matrix of `projection`.
    pub fn matrix(&self, projection: Projection) -> &[f64] {
        match projection {
            Projection::Interpolant => &self.interpolant,
            Projection::Midpoint => &self.midpoint,
        }
    }

    /// `f^T M f`: the squared L2 norm of the interpolant of light samples `f`.
    pub fn norm2(&self, f: &[f64]) -> f64 {
        self.mass.iter().map(|&(a, b, m)| f[a] * m * f[b]).sum()
    }
}

/// Lookup entries with the same sample merged, zero weights dropped.
fn merge(entries: [(usize, f64); 4]) -> Vec<(usize, f64)> {
    let mut out: Vec<(usize, f64)> = Vec::with_capacity(4);
    for (s, w) in entries {
        if w == 0.0 {
            continue;
        }
        match out.iter_mut().find(|(t, _)| *t == s) {
            Some(e) => e.1 += w,
            None => out.push((s, w)),
        }
    }
    out
}

/// The projection of every (view, texel, channel) of a material.
pub(crate) struct EnvFit {
    /// Stored coefficients (of the chosen projection), map-major: unit `v`,
    /// scalar `i * 3 + c`, over texels.
    pub coeffs: Vec<f32>,
    /// The interpolant's exact projection in the same layout, when it
    /// differs from `coeffs` (`Midpoint`); `None` when they are equal.
    pub exact: Option<Vec<f32>>,
    /// Per channel and band count `b = 1..=bands`: sum over (view, texel) of
    /// `||f~||^2 - |p_b|^2` (the truncation error's square, unnormalised).
    pub truncation: Vec<[f64; 3]>,
    /// Per band count: sum of `|c_b - p_b|^2` (zero for `Interpolant`).
    pub deviation: Vec<[f64; 3]>,
    /// Per channel: sum of `||f~||^2`.
    pub norm2: [f64; 3],
}

/// Projects `f_shell` of `t` with `bands` bands.
pub(crate) fn fit(t: &Tables, pr: &Projector, projection: Projection) -> EnvFit {
    let nl = pr.lights;
    let nb = sh::count(pr.bands);
    let nv = t.settings.view_n * t.settings.view_n;
    let nt = t.texels();
    let f = &t.f_shell;
    let pm = pr.matrix(projection);
    let pe = &pr.interpolant;
    let midpoint = projection == Projection::Midpoint;
    type ViewOut = (Vec<f32>, Vec<f32>, Vec<[f64; 3]>, Vec<[f64; 3]>, [f64; 3]);
    let per_view: Vec<ViewOut> = (0..nv)
        .into_par_iter()
        .map(|v| {
            let mut coeffs = vec![0.0f32; nb * 3 * nt];
            let mut exact = if midpoint { vec![0.0f32; nb * 3 * nt] } else { Vec::new() };
            let mut trunc = vec![[0.0; 3]; pr.bands];
            let mut dev = vec![[0.0; 3]; pr.bands];
            let mut norm2 = [0.0; 3];
            let mut samples = vec![0.0; nl];
            let (mut c, mut p) = (vec![0.0; nb], vec![0.0; nb]);
            for tex in 0..nt {
                for ch in 0..3 {
                    for l in 0..nl {
                        samples[l] = f[((l * nv + v) * nt + tex) * 3 + ch] as f64;
                    }
                    let n2 = pr.norm2(&samples);
                    norm2[ch] += n2;
                    for i in 0..nb {
                        let row = &pe[i * nl..(i + 1) * nl];
                        p[i] = row.iter().zip(&samples).map(|(a, b)| a * b).sum();
                        c[i] = if midpoint {
                            pm[i * nl..(i + 1) * nl].iter().zip(&samples).map(|(a, b)| a * b).sum()
                        } else {
                            p[i]
                        };
                        coeffs[(i * 3 + ch) * nt + tex] = c[i] as f32;
                        if midpoint {
                            exact[(i * 3 + ch) * nt + tex] = p[i] as f32;
                        }
                    }
                    let (mut kept, mut d) = (0.0, 0.0);
                    for b in 0..pr.bands {
                        for i in b * b..(b + 1) * (b + 1) {
                            kept += p[i] * p[i];
                            d += (c[i] - p[i]) * (c[i] - p[i]);
                        }
                        trunc[b][ch] += n2 - kept;
                        dev[b][ch] += d;
                    }
                }
            }
            (coeffs, exact, trunc, dev, norm2)
        })
        .collect();
    let mut out = EnvFit {
        coeffs: Vec::with_capacity(nv * nb * 3 * nt),
        exact: midpoint.then(|| Vec::with_capacity(nv * nb * 3 * nt)),
        truncation: vec![[0.0; 3]; pr.bands],
        deviation: vec![[0.0; 3]; pr.bands],
        norm2: [0.0; 3],
    };
    for (c, e, tr, dv, n2) in per_view {
        out.coeffs.extend_from_slice(&c);
        if let Some(x) = out.exact.as_mut() {
            x.extend_from_slice(&e);
        }
        for b in 0..pr.bands {
            for ch in 0..3 {
                out.truncation[b][ch] += tr[b][ch];
                out.deviation[b][ch] += dv[b][ch];
            }
        }
        for ch in 0..3 {
            out.norm2[ch] += n2[ch];
        }
    }
    out
}

/// Per channel `sum |a - b|^2` over two coefficient arrays of the layout of
/// [`EnvFit::coeffs`].
pub(crate) fn deviation(a: &[f32], b: &[f32], nt: usize) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (m, (ca, cb)) in a.chunks(nt).zip(b.chunks(nt)).enumerate() {
        let ch = m % 3;
        out[ch] += ca.iter().zip(cb).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>();
    }
    out
}

/// Per channel and band count `1..=bands`, the unnormalised squared error
/// `sum (||g~||^2 - |p_g,b|^2) + |c_b - p_g,b|^2` of coefficients `coeffs`
/// (of `bands` bands, layout of [`EnvFit::coeffs`]) against the interpolant
/// `g~` of another material's `f_shell` (same dimensions), with the sum of
/// `||g~||^2`.
pub(crate) fn errors_against(coeffs: &[f32], other: &Tables, pr: &Projector) -> (Vec<[f64; 3]>, [f64; 3]) {
    let g = fit(other, pr, Projection::Interpolant);
    let nt = other.texels();
    let nb = sh::count(pr.bands);
    let mut err = g.truncation.clone();
    for (m, (ca, cg)) in coeffs.chunks(nt).zip(g.coeffs.chunks(nt)).enumerate() {
        let (i, ch) = ((m / 3) % nb, m % 3);
        let band = i.isqrt();
        let d: f64 = ca.iter().zip(cg).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
        for b in band..pr.bands {
            err[b][ch] += d;
        }
    }
    (err, g.norm2)
}

/// Per band count `b = 1..=bands`, per channel `(sum w_l (r_l - f_l)^2, sum
/// w_l f_l^2)` over (view, texel, light sample), with `r_l = sum_{i < b^2}
/// c_i y_i(d_l)` the reconstruction from `coeffs` (`bands` bands, layout of
/// [`EnvFit::coeffs`]) at the light samples and `w_l` the hemisphere's
/// weights: the error a directional light above the horizon sees, without
/// the leakage below the horizon that the sphere measure also counts.
pub(crate) fn upper_errors(t: &Tables, coeffs: &[f32], bands: usize) -> Result<Vec<([f64; 3], [f64; 3])>, ShError> {
    let lights = Hemisphere::new(t.settings.light_n);
    let (nl, nv, nt) = (lights.count(), t.settings.view_n * t.settings.view_n, t.texels());
    let nb = sh::count(bands);
    let mut y = vec![0.0; nl * nb];
    for l in 0..nl {
        sh::eval(bands, lights.direction(l), &mut y[l * nb..(l + 1) * nb])?;
    }
    let f = &t.f_shell;
    let parts: Vec<Vec<([f64; 3], [f64; 3])>> = (0..nv)
        .into_par_iter()
        .map(|v| {
            let mut out = vec![([0.0; 3], [0.0; 3]); bands];
            let mut r = vec![0.0; nl];
            for tex in 0..nt {
                for ch in 0..3 {
                    r.iter_mut().for_each(|x| *x = 0.0);
                    for b in 0..bands {
                        for i in b * b..(b + 1) * (b + 1) {
                            let c = coeffs[((v * nb + i) * 3 + ch) * nt + tex] as f64;
                            for l in 0..nl {
                                r[l] += c * y[l * nb + i];
                            }
                        }
                        for l in 0..nl {
                            let x = f[((l * nv + v) * nt + tex) * 3 + ch] as f64;
                            out[b].0[ch] += lights.weight(l) * (r[l] - x).powi(2);
                            out[b].1[ch] += lights.weight(l) * x * x;
                        }
                    }
                }
            }
            out
        })
        .collect();
    let mut out = vec![([0.0; 3], [0.0; 3]); bands];
    for p in parts {
        for b in 0..bands {
            for c in 0..3 {
                out[b].0[c] += p[b].0[c];
                out[b].1[c] += p[b].1[c];
            }
        }
    }
    Ok(out)
}
