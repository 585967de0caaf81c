//! Real spherical harmonics (PHYSICS.md, "Spherical harmonics"): evaluation,
//! rotation, projection (quadrature, tabulated samples, equirectangular
//! environments), ringing windows and zonal convolution (irradiance).
//!
//! # The convention (written down here once)
//! Bands `l = 0..n-1` ("n bands", `n^2` coefficients), coefficient index
//! `i = l (l + 1) + m`, `-l <= m <= l`. The basis is orthonormal over the unit
//! sphere and has **no Condon-Shortley phase**:
//!
//! - `y_l0 = K_l0 P_l(z)`,
//! - `y_lm = sqrt(2) K_lm Pbar_lm(z) Re (x + i y)^m` for `m > 0`,
//! - `y_l,-m = sqrt(2) K_lm Pbar_lm(z) Im (x + i y)^m` for `m > 0`,
//!
//! with `K_lm = sqrt((2l + 1)/(4 pi) (l - m)!/(l + m)!)` and `Pbar_lm =
//! d^m P_l / dz^m` (the associated Legendre function without `(-1)^m` and
//! without the factor `(1 - z^2)^(m/2)`, which `(x + i y)^m` carries). So for
//! `l <= 3` every function is exactly PHYSICS.md's polynomial times its
//! positive constant: `y_1 = 0.488603 (y, z, x)`, `y_4 = 1.092548 xy`, ...,
//! `y_15 = 0.590044 x (x^2 - 3 y^2)`. Evaluation uses no trigonometry: the
//! Legendre recurrence in `z` and complex powers of `x + i y`; bands `n <= 4`
//! take a hand-written fast path (the full-precision constants).
//!
//! The functions are defined on the coordinates of whatever frame a direction
//! is given in (object frame for `L_c`, local frame for `f_shell`, world frame,
//! +Y up, for environments); [`Rotation`] moves coefficients between frames.
//!
//! # Bad input
//! Band counts above [`MAX_BANDS`] are refused ([`ShError::TooManyBands`]).
//! Directions are normalised; a zero-length or non-finite direction is refused
//! ([`ShError::Direction`]). Nothing here panics on bad input.

use glam::{DMat3, DVec3};
use std::f64::consts::PI;
use std::sync::OnceLock;

/// The largest band count supported (`MAX_BANDS^2 = 256` coefficients).
pub const MAX_BANDS: usize = 16;

/// The largest order [`sphere_quadrature`] builds (`2 order^2` nodes).
pub const MAX_QUADRATURE_ORDER: usize = 1024;

/// Errors of SH evaluation, projection and rotation.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ShError {
    /// More bands than [`MAX_BANDS`] were asked for.
    #[error("sh: {0} bands requested; at most {MAX_BANDS} are supported")]
    TooManyBands(usize),
    /// A direction is zero or has a non-finite component.
    #[error("sh: direction {0:?} is zero or not finite")]
    Direction([f64; 3]),
    /// A quadrature weight is not finite.
    #[error("sh: quadrature weight {0} is not finite")]
    Weight(f64),
    /// An output buffer is shorter than the coefficient count.
    #[error("sh: output holds {got} values; {needed} are needed")]
    Buffer {
        /// Coefficients the band count needs.
        needed: usize,
        /// Length of the buffer given.
        got: usize,
    },
    /// A coefficient vector's length is not `n^2` for some `n <= MAX_BANDS`.
    #[error("sh: {0} coefficients is not n^2 for a band count n <= {MAX_BANDS}")]
    Coefficients(usize),
    /// Coefficients have more bands than the rotation or kernel given.
    #[error("sh: coefficients have {coeffs} bands, the operator only {operator}")]
    Bands {
        /// Bands of the coefficient vector.
        coeffs: usize,
        /// Bands the rotation or the per-band factors cover.
        operator: usize,
    },
    /// The matrix is not orthogonal (or not finite).
    #[error("sh: matrix is not orthogonal: max |R^T R - I| = {0}")]
    NotOrthogonal(f64),
    /// The image's size and its pixel buffer disagree, or the size is zero.
    #[error("sh: a {width}x{height} image needs width * height > 0 pixels; the buffer has {got}")]
    Image {
        /// Pixels per row.
        width: usize,
        /// Rows.
        height: usize,
        /// Length of the buffer given.
        got: usize,
    },
}

/// Number of coefficients of `bands` bands, `bands^2`.
pub const fn count(bands: usize) -> usize {
    bands * bands
}

/// Coefficient index of `(l, m)`: `l (l + 1) + m` (`|m| <= l`).
pub const fn index(l: usize, m: i32) -> usize {
    (l.wrapping_mul(l + 1) as isize).wrapping_add(m as isize) as usize
}

/// The band count of a coefficient vector of length `len` (`len = n^2`).
pub fn bands_of(len: usize) -> Result<usize, ShError> {
    let n = len.isqrt();
    if n * n == len && n <= MAX_BANDS { Ok(n) } else { Err(ShError::Coefficients(len)) }
}

fn check_bands(bands: usize) -> Result<(), ShError> {
    if bands > MAX_BANDS { Err(ShError::TooManyBands(bands)) } else { Ok(()) }
}

/// `d / |d|`, or an error for a zero or non-finite `d`.
pub fn normalize(d: DVec3) -> Result<DVec3, ShError> {
    let len = d.length();
    if d.is_finite() && len > 0.0 && len.is_finite() { Ok(d / len) } else { Err(ShError::Direction(d.to_array())) }
}

/// `sqrt(2) K_lm` (`K_l0` for `m = 0`), at `l * MAX_BANDS + m`.
fn norm_table() -> &'static [f64] {
    static TABLE: OnceLock<Vec<f64>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = vec![0.0; MAX_BANDS * MAX_BANDS];
        for l in 0..MAX_BANDS {
            for m in 0..=l {
                // (l - m)! / (l + m)! as a product of reciprocals.
                let mut ratio = 1.0;
                for k in (l - m + 1)..=(l + m) {
                    ratio /= k as f64;
                }
                let k = ((2 * l + 1) as f64 / (4.0 * PI) * ratio).sqrt();
                t[l * MAX_BANDS + m] = if m == 0 { k } else { std::f64::consts::SQRT_2 * k };
            }
        }
        t
    })
}

/// Bands 0..3 at a unit direction (the constants at full precision).
fn eval4(d: DVec3) -> [f64; 16] {
    let (x, y, z) = (d.x, d.y, d.z);
    let (x2, y2, z2) = (x * x, y * y, z * z);
    [
        0.282_094_791_773_878_14,
        0.488_602_511_902_919_9 * y,
        0.488_602_511_902_919_9 * z,
        0.488_602_511_902_919_9 * x,
        1.092_548_430_592_079_2 * x * y,
        1.092_548_430_592_079_2 * y * z,
        0.315_391_565_252_520_05 * (3.0 * z2 - 1.0),
        1.092_548_430_592_079_2 * x * z,
        0.546_274_215_296_039_6 * (x2 - y2),
        0.590_043_589_926_643_5 * y * (3.0 * x2 - y2),
        2.890_611_442_640_554 * x * y * z,
        0.457_045_799_464_465_8 * y * (5.0 * z2 - 1.0),
        0.373_176_332_590_115_4 * z * (5.0 * z2 - 3.0),
        0.457_045_799_464_465_8 * x * (5.0 * z2 - 1.0),
        1.445_305_721_320_277 * z * (x2 - y2),
        0.590_043_589_926_643_5 * x * (x2 - 3.0 * y2),
    ]
}

/// Any band count at a unit direction: Legendre recurrence in `z` per `m`,
/// `(x + i y)^m` for the azimuth.
fn eval_general(bands: usize, d: DVec3, out: &mut [f64]) {
    let norm = norm_table();
    let (x, y, z) = (d.x, d.y, d.z);
    // (c, s) = (Re, Im) of (x + i y)^m; pmm = Pbar_mm = (2m - 1)!!.
    let (mut c, mut s, mut pmm) = (1.0, 0.0, 1.0);
    for m in 0..bands {
        if m > 0 {
            (c, s) = (c * x - s * y, c * y + s * x);
            pmm *= (2 * m - 1) as f64;
        }
        let (mut p_prev, mut p) = (0.0, pmm);
        for l in m..bands {
            if l == m + 1 {
                (p_prev, p) = (p, (2 * m + 1) as f64 * z * p);
            } else if l > m + 1 {
                let next = ((2 * l - 1) as f64 * z * p - (l + m - 1) as f64 * p_prev) / (l - m) as f64;
                (p_prev, p) = (p, next);
            }
            let k = norm[l * MAX_BANDS + m] * p;
            if m == 0 {
                out[l * (l + 1)] = k;
            } else {
                out[l * (l + 1) + m] = k * c;
                out[l * (l + 1) - m] = k * s;
            }
        }
    }
}

/// Writes the `bands^2` basis values at direction `d` (normalised first) into
/// `out[..bands^2]`.
pub fn eval(bands: usize, d: DVec3, out: &mut [f64]) -> Result<(), ShError> {
    check_bands(bands)?;
    let n = count(bands);
    if out.len() < n {
        return Err(ShError::Buffer { needed: n, got: out.len() });
    }
    let d = normalize(d)?;
    if bands <= 4 {
        out[..n].copy_from_slice(&eval4(d)[..n]);
    } else {
        eval_general(bands, d, out);
    }
    Ok(())
}

/// The `bands^2` basis values at direction `d` (normalised first).
pub fn eval_vec(bands: usize, d: DVec3) -> Result<Vec<f64>, ShError> {
    let mut out = vec![0.0; count(bands.min(MAX_BANDS))];
    eval(bands, d, &mut out)?;
    Ok(out)
}

/// The general recurrence at any band count, without the `n <= 4` fast path
/// (for tests of the fast path).
pub fn eval_recurrence(bands: usize, d: DVec3) -> Result<Vec<f64>, ShError> {
    check_bands(bands)?;
    let mut out = vec![0.0; count(bands)];
    eval_general(bands, normalize(d)?, &mut out);
    Ok(out)
}

/// The reconstructed function `sum_i c_i y_i(d)` at direction `d`.
pub fn reconstruct(coeffs: &[f64], d: DVec3) -> Result<f64, ShError> {
    let y = eval_vec(bands_of(coeffs.len())?, d)?;
    Ok(y.iter().zip(coeffs).map(|(y, c)| y * c).sum())
}

// ---------------------------------------------------------------- quadrature

/// Gauss-Legendre nodes and weights on [-1, 1], `n` points (Newton on `P_n`).
pub fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut x = (PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for k in 2..=n {
                (p0, p1) = (p1, ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64);
            }
            dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
            let dx = p1 / dp;
            x -= dx;
            // Quadratic convergence: the next step would be below 1e-30.
            if dx.abs() <= 1e-15 {
                break;
            }
        }
        out.push((x, 2.0 / ((1.0 - x * x) * dp * dp)));
    }
    out
}

/// A deterministic sphere quadrature: `order` Gauss-Legendre nodes in `z`
/// times `2 order` uniform nodes in the azimuth (offset by half a step), with
/// weights (sr) summing to `4 pi`. It integrates every polynomial in
/// `(x, y, z)` of degree `<= 2 order - 1` exactly, so the product of any two SH
/// of `order` bands (degree `<= 2 order - 2`). `order` is clamped to
/// `1..=MAX_QUADRATURE_ORDER`.
pub fn sphere_quadrature(order: usize) -> Vec<(DVec3, f64)> {
    let n = order.clamp(1, MAX_QUADRATURE_ORDER);
    let nphi = 2 * n;
    let mut out = Vec::with_capacity(n * nphi);
    for (z, wz) in gauss_legendre(n) {
        let r = (1.0 - z * z).max(0.0).sqrt();
        for k in 0..nphi {
            let phi = 2.0 * PI * (k as f64 + 0.5) / nphi as f64;
            out.push((DVec3::new(r * phi.cos(), r * phi.sin(), z), wz * 2.0 * PI / nphi as f64));
        }
    }
    out
}

// ---------------------------------------------------------------- projection

/// Projects tabulated samples `(direction, weight in sr, value)`:
/// `c_i = sum_k w_k f_k y_i(d_k)`. Directions are normalised (zero or
/// non-finite ones refused); weights must be finite; values are not checked.
/// With the [`crate::hemisphere::Hemisphere`] weights this is the midpoint
/// rule over the upper hemisphere (not exact for SH).
pub fn project_samples(
    bands: usize,
    samples: impl IntoIterator<Item = (DVec3, f64, f64)>,
) -> Result<Vec<f64>, ShError> {
    check_bands(bands)?;
    let mut c = vec![0.0; count(bands)];
    let mut y = vec![0.0; count(bands)];
    for (d, w, f) in samples {
        if !w.is_finite() {
            return Err(ShError::Weight(w));
        }
        eval(bands, d, &mut y)?;
        for (c, y) in c.iter_mut().zip(&y) {
            *c += w * f * y;
        }
    }
    Ok(c)
}

/// Projects `f` with the quadrature `dirs_weights` (e.g. [`sphere_quadrature`]):
/// `c_i = sum_k w_k f(d_k) y_i(d_k)`; `f` receives the normalised direction.
pub fn project(
    bands: usize,
    dirs_weights: impl IntoIterator<Item = (DVec3, f64)>,
    f: impl Fn(DVec3) -> f64,
) -> Result<Vec<f64>, ShError> {
    let mut bad = None;
    let samples = dirs_weights.into_iter().map_while(|(d, w)| match normalize(d) {
        Ok(d) => Some((d, w, f(d))),
        Err(e) => {
            bad = Some(e);
            None
        }
    });
    let c = project_samples(bands, samples)?;
    bad.map_or(Ok(c), Err)
}

/// A directional light of irradiance `irradiance` (perpendicular to the beam)
/// arriving from `w` (the direction towards the light): radiance
/// `E delta(d - w)`, whose coefficients are `E y_i(w)`.
pub fn directional(bands: usize, w: DVec3, irradiance: f64) -> Result<Vec<f64>, ShError> {
    let mut c = eval_vec(bands, w)?;
    c.iter_mut().for_each(|c| *c *= irradiance);
    Ok(c)
}

/// The world direction of equirectangular coordinates `(u, v)` in [0, 1]^2.
///
/// The mapping (world frame, right-handed, +Y up, as PHYSICS.md "Scenes"):
/// `u = 0.5 + atan2(x, -z) / (2 pi)`, `v = acos(y) / pi`. So `v = 0` (row 0,
/// the top of the image) is +Y and `v = 1` is -Y; the image's centre
/// `(0.5, 0.5)` looks along -Z, `u = 0.75` is +X, `u = 0.25` is -X and the
/// left and right edges are +Z. Seen from inside the sphere, +X is to the
/// right of -Z: the image is not mirrored. Inverse:
/// `d = (sin(theta) sin(phi), cos(theta), -sin(theta) cos(phi))` with
/// `theta = pi v`, `phi = 2 pi (u - 0.5)`.
pub fn equirect_direction(u: f64, v: f64) -> DVec3 {
    let (theta, phi) = (PI * v, 2.0 * PI * (u - 0.5));
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = phi.sin_cos();
    DVec3::new(st * sp, ct, -st * cp)
}

/// The equirectangular coordinates `(u, v)` of direction `d` (normalised
/// first; see [`equirect_direction`]), `u` in [0, 1], `v` in [0, 1].
pub fn direction_to_equirect(d: DVec3) -> Result<(f64, f64), ShError> {
    let d = normalize(d)?;
    Ok((0.5 + d.x.atan2(-d.z) / (2.0 * PI), d.y.clamp(-1.0, 1.0).acos() / PI))
}

/// Projects an RGB equirectangular environment of radiance (row-major,
/// `pixels[row * width + column]`, row 0 at the top = +Y; mapping in
/// [`equirect_direction`]) to one coefficient vector per channel. Pixel
/// `(i, j)` stands for direction `(u, v) = ((i + 0.5)/W, (j + 0.5)/H)` with
/// weight `(2 pi / W)(pi / H) sin(theta_j)`, its solid angle at the centre
/// (PHYSICS.md). The weights sum to `4 pi (pi / 2H) / sin(pi / 2H)`, about
/// `4 pi (1 + pi^2 / (24 H^2))` (midpoint rule in theta); the azimuth sum is
/// exact for SH products while `W > 2 (bands - 1)`.
pub fn project_equirect(
    bands: usize,
    width: usize,
    height: usize,
    pixels: &[[f32; 3]],
) -> Result<[Vec<f64>; 3], ShError> {
    check_bands(bands)?;
    match width.checked_mul(height) {
        Some(n) if n > 0 && n == pixels.len() => {}
        _ => return Err(ShError::Image { width, height, got: pixels.len() }),
    }
    let n = count(bands);
    let mut out = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
    let mut y = vec![0.0; n];
    for j in 0..height {
        let v = (j as f64 + 0.5) / height as f64;
        let w = (2.0 * PI / width as f64) * (PI / height as f64) * (PI * v).sin();
        for i in 0..width {
            let u = (i as f64 + 0.5) / width as f64;
            eval(bands, equirect_direction(u, v), &mut y)?;
            let p = pixels[j * width + i];
            for (ch, coeffs) in out.iter_mut().enumerate() {
                let f = w * p[ch] as f64;
                for (c, y) in coeffs.iter_mut().zip(&y) {
                    *c += f * y;
                }
            }
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------- rotation

/// The block-diagonal matrix that maps the coefficients of `f` to those of the
/// rotated function `f o R^T` (`g(d) = f(R^T d)`: what `f` had at `d`, `g`
/// has at `R d`). Band `l`'s block is `(2l + 1)^2`, row-major, entry `(m, m')`
/// the coefficient of `y_lm` in `y_lm' o R^T`.
///
/// Method (chosen for certain correctness at any band count): exact Galerkin
/// projection, `M_l(m, m') = integral y_lm(d) y_lm'(R^T d) dw`, with
/// [`sphere_quadrature`] of order `bands`. `y_lm' o R^T` lies in band `l`
/// (bands are invariant under orthogonal maps) and the integrand is a
/// polynomial of degree `2l`, which the quadrature integrates exactly; so the
/// result is exact and orthogonal to rounding (no recurrence, no
/// conditioning). Cost `O(bands^4)`: 32 nodes for 4 bands, 512 for 16.
/// Matrices compose: `M(R1 R2) = M(R1) M(R2)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Rotation {
    bands: usize,
    blocks: Vec<f64>,
}

/// Offset of band `l`'s block in the concatenated blocks.
fn block_offset(l: usize) -> usize {
    (0..l).map(|k| (2 * k + 1) * (2 * k + 1)).sum()
}

impl Rotation {
    /// The matrix of `r` for `bands` bands. `r` must be finite and orthogonal
    /// (`max |R^T R - I| <= 1e-6`, which admits single-precision input);
    /// reflections (`det = -1`) are accepted, since SH bands are invariant
    /// under them too. Others are refused ([`ShError::NotOrthogonal`]).
    pub fn new(bands: usize, r: DMat3) -> Result<Rotation, ShError> {
        check_bands(bands)?;
        let dev = (r.transpose() * r - DMat3::IDENTITY).to_cols_array().iter().fold(0.0f64, |a, v| a.max(v.abs()));
        if !r.is_finite() || dev.is_nan() || dev > 1e-6 {
            return Err(ShError::NotOrthogonal(if r.is_finite() { dev } else { f64::NAN }));
        }
        let n = count(bands);
        let mut blocks = vec![0.0; block_offset(bands)];
        let rt = r.transpose();
        let (mut yd, mut yr) = (vec![0.0; n], vec![0.0; n]);
        for (d, w) in sphere_quadrature(bands) {
            eval(bands, d, &mut yd)?;
            eval(bands, rt * d, &mut yr)?;
            for l in 0..bands {
                let (size, base, off) = (2 * l + 1, l * l, block_offset(l));
                for a in 0..size {
                    let wa = w * yd[base + a];
                    let row = &mut blocks[off + a * size..off + (a + 1) * size];
                    for (e, y) in row.iter_mut().zip(&yr[base..base + size]) {
                        *e += wa * y;
                    }
                }
            }
        }
        Ok(Rotation { bands, blocks })
    }

    /// Bands covered.
    pub fn bands(&self) -> usize {
        self.bands
    }

    /// Band `l`'s `(2l + 1)^2` block, row-major (`None` beyond the bands).
    pub fn block(&self, l: usize) -> Option<&[f64]> {
        (l < self.bands).then(|| &self.blocks[block_offset(l)..block_offset(l + 1)])
    }

    /// The dense `n^2 x n^2` matrix, row-major (zero outside the blocks).
    pub fn to_dense(&self) -> Vec<f64> {
        let n = count(self.bands);
        let mut m = vec![0.0; n * n];
        for l in 0..self.bands {
            let (size, base, off) = (2 * l + 1, l * l, block_offset(l));
            for a in 0..size {
                for b in 0..size {
                    m[(base + a) * n + base + b] = self.blocks[off + a * size + b];
                }
            }
        }
        m
    }

    /// The coefficients of `f o R^T` from those of `f`. `coeffs` may have
    /// fewer bands than the matrix (those are rotated), not more.
    pub fn apply(&self, coeffs: &[f64]) -> Result<Vec<f64>, ShError> {
        let b = bands_of(coeffs.len())?;
        if b > self.bands {
            return Err(ShError::Bands { coeffs: b, operator: self.bands });
        }
        let mut out = vec![0.0; coeffs.len()];
        for l in 0..b {
            let (size, base, off) = (2 * l + 1, l * l, block_offset(l));
            for a in 0..size {
                let row = &self.blocks[off + a * size..off + (a + 1) * size];
                out[base + a] = row.iter().zip(&coeffs[base..base + size]).map(|(m, c)| m * c).sum();
            }
        }
        Ok(out)
    }
}

/// The matrix of `r` for `bands` bands (see [`Rotation::new`]).
pub fn rotation_matrix(bands: usize, r: DMat3) -> Result<Rotation, ShError> {
    Rotation::new(bands, r)
}

/// The coefficients of the rotated function `f o R^T` (see [`Rotation::apply`]).
pub fn rotate(matrix: &Rotation, coeffs: &[f64]) -> Result<Vec<f64>, ShError> {
    matrix.apply(coeffs)
}

// ---------------------------------------------------------------- windows

/// A per-band window against truncation ringing: band `l` of `n` is scaled by
/// [`Window::factor`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Window {
    /// No windowing (factor 1).
    None,
    /// `sinc^4(l / n)`, `sinc(x) = sin(pi x) / (pi x)`: with 4 bands,
    /// PHYSICS.md's `sinc^4(l/4)` (factors 1, 0.657, 0.164, 0.0081).
    Sinc4,
    /// `1 / (1 + lambda l^2 (l + 1)^2)`: the minimiser of the squared error
    /// plus `lambda` times the integral of the squared Laplacian.
    /// A negative or NaN `lambda` counts as 0; infinity keeps band 0 alone.
    Laplacian {
        /// Strength (unitless).
        lambda: f64,
    },
}

impl Window {
    /// The factor of band `l` in a vector of `bands` bands.
    pub fn factor(&self, l: usize, bands: usize) -> f64 {
        match *self {
            Window::None => 1.0,
            Window::Sinc4 => {
                if l == 0 || bands == 0 {
                    1.0
                } else {
                    let x = PI * l as f64 / bands as f64;
                    (x.sin() / x).powi(4)
                }
            }
            Window::Laplacian { lambda } => {
                let lambda = if lambda > 0.0 { lambda } else { 0.0 };
                let q = (l * l * (l + 1) * (l + 1)) as f64;
                if l == 0 { 1.0 } else { 1.0 / (1.0 + lambda * q) }
            }
        }
    }

    /// The factors of bands `0..bands`.
    pub fn factors(&self, bands: usize) -> Vec<f64> {
        (0..bands).map(|l| self.factor(l, bands)).collect()
    }

    /// Scales `coeffs` in place, band by band.
    pub fn apply(&self, coeffs: &mut [f64]) -> Result<(), ShError> {
        let b = bands_of(coeffs.len())?;
        convolve_zonal(coeffs, &self.factors(b))
    }
}

/// The extremes of a reconstructed function over the sphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Extrema {
    /// The smallest value found.
    pub min: f64,
    /// Where it is (unit).
    pub min_dir: DVec3,
    /// The largest value found.
    pub max: f64,
    /// Where it is (unit).
    pub max_dir: DVec3,
}

/// Finds the extremes of `sum_i c_i y_i(d)`: first over a latitude-longitude
/// grid of `resolution + 1` rings (both poles included) by `2 resolution`
/// meridians (the six axis directions are nodes when `resolution` is even),
/// then each is refined by a local pattern search down to 1e-9 rad, so the
/// figures do not depend on the grid once it resolves the basins (spacing
/// `pi / resolution`; the highest band oscillates on a scale of `pi / n`).
/// `resolution` is clamped to `2..=2048`.
pub fn extrema(coeffs: &[f64], resolution: usize) -> Result<Extrema, ShError> {
    let bands = bands_of(coeffs.len())?;
    let res = resolution.clamp(2, 2048);
    let mut y = vec![0.0; coeffs.len()];
    let mut f = |d: DVec3| -> f64 {
        // d is never zero here: grid points and normalised search steps.
        if eval(bands, d, &mut y).is_err() {
            return f64::NAN;
        }
        y.iter().zip(coeffs).map(|(y, c)| y * c).sum()
    };
    let (mut lo, mut hi) = ((f64::INFINITY, DVec3::Z), (f64::NEG_INFINITY, DVec3::Z));
    for j in 0..=res {
        let theta = PI * j as f64 / res as f64;
        let nphi = if j == 0 || j == res { 1 } else { 2 * res };
        for k in 0..nphi {
            let phi = PI * k as f64 / res as f64;
            let d = DVec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos());
            let v = f(d);
            if v < lo.0 {
                lo = (v, d);
            }
            if v > hi.0 {
                hi = (v, d);
            }
        }
    }
    let mut refine = |(mut best, mut d): (f64, DVec3), sign: f64| -> (f64, DVec3) {
        let mut step = PI / res as f64;
        while step > 1e-9 {
            let (t1, t2) = d.any_orthonormal_pair();
            let mut moved = false;
            for t in [t1, -t1, t2, -t2] {
                let c = (d + step * t).normalize();
                let v = f(c);
                if sign * v < sign * best {
                    (best, d, moved) = (v, c, true);
                    break;
                }
            }
            if !moved {
                step *= 0.5;
            }
        }
        (best, d)
    };
    let (min, min_dir) = refine(lo, 1.0);
    let (max, max_dir) = refine(hi, -1.0);
    Ok(Extrema { min, min_dir, max, max_dir })
}

// ---------------------------------------------------------------- convolution

/// The clamped-cosine convolution factor `A_l` (irradiance from radiance):
/// `A_0 = pi`, `A_1 = 2 pi / 3`, `A_l = 0` for odd `l > 1`, and for even `l`
/// `A_l = 2 pi (-1)^(l/2 - 1) / ((l + 2)(l - 1)) * l! / (2^l ((l/2)!)^2)`
/// (`A_2 = pi / 4`, `A_4 = -pi / 24`). These are `sqrt(4 pi / (2l + 1))`
/// times the zonal coefficients of `max(cos, 0)` (0.8862, 1.0233, 0.4954, 0).
pub fn clamped_cosine_factor(l: usize) -> f64 {
    match l {
        0 => PI,
        1 => 2.0 * PI / 3.0,
        _ if l % 2 == 1 => 0.0,
        _ => {
            // l! / (2^l ((l/2)!)^2) = prod_{j=1}^{l/2} (2j - 1) / (2j).
            let central: f64 = (1..=l / 2).map(|j| (2 * j - 1) as f64 / (2 * j) as f64).product();
            let sign = if (l / 2) % 2 == 1 { 1.0 } else { -1.0 };
            2.0 * PI * sign / ((l + 2) * (l - 1)) as f64 * central
        }
    }
}

/// The factors `A_0..A_{bands-1}` of [`clamped_cosine_factor`].
pub fn clamped_cosine_factors(bands: usize) -> Vec<f64> {
    (0..bands).map(clamped_cosine_factor).collect()
}

/// Convolves with a zonal kernel in place: band `l` scaled by `factors[l]`
/// (Funk-Hecke; `factors` may cover more bands than `coeffs`, not fewer).
pub fn convolve_zonal(coeffs: &mut [f64], factors: &[f64]) -> Result<(), ShError> {
    let b = bands_of(coeffs.len())?;
    if factors.len() < b {
        return Err(ShError::Bands { coeffs: b, operator: factors.len() });
    }
    for l in 0..b {
        coeffs[l * l..(l + 1) * (l + 1)].iter_mut().for_each(|c| *c *= factors[l]);
    }
    Ok(())
}

/// Irradiance on a surface of normal `n` (normalised first) in an environment
/// of radiance coefficients `radiance`: `E(n) = sum_lm A_l L_lm y_lm(n)`.
pub fn irradiance(radiance: &[f64], n: DVec3) -> Result<f64, ShError> {
    let mut c = radiance.to_vec();
    let factors = clamped_cosine_factors(bands_of(c.len())?);
    convolve_zonal(&mut c, &factors)?;
    reconstruct(&c, n)
}
