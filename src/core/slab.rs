//! Core radiance for the layered slab: the periodic base volume tiled over an
//! infinite plane above a homogeneous core (the geometry of `srtf reference`).
//!
//! Per unit `E_perp` from a light, the shell sends the irradiance
//! `E(t) = f_irra(t, w_l)` down through texel `t` of the bottom plane. The core
//! answers with the upward flux density `U = R_d * E` (a 2D convolution over
//! the plane), and the core radiance of the paper is `L_c = U / pi` (a uniform
//! diffuse source below the shell, which is what `f_core` is per unit of).
//!
//! Texel averages are exact for the model: the flux from texel `t'` into
//! texel `t` is `A K(t - t')` with `K(D) = E_u[R_d(|D + u|)]`, `u` the
//! difference of two uniform points of a texel (a tent of twice the texel
//! size per axis), summed over every periodic image within a radius `R` and
//! integrated by Gauss-Legendre on the tent near the origin. Beyond `R` the
//! exact tail `integral_R^inf R_d 2 pi r dr` is spread uniformly over the
//! tile (far images see the tile's mean; `R` is at least four tile diagonals).
//!
//! Interreflection between shell and core (beyond the paper; PHYSICS.md
//! `f_back`): light the core returns is partly sent back down by the shell
//! (fraction `f_back(t)`), diffuses again, and so on:
//! `U = K E + K (f_back . K E) + ...`. [`Series::Exact`] sums that operator
//! series on the texel grid until it converges (exact for the dipole model);
//! [`Series::Footprint`] is the approximation a mesh uses, the scalar series
//! `1 / (1 - R_d,tot <f_back>)` with `<f_back>` the average of `f_back` over
//! the core's own diffusion footprint (`f_back` convolved with `R_d / R_d,tot`);
//! [`Series::None`] is the paper's model.
//!
//! Incidence (beyond the paper; [`CoreKernel`]): the paper applies Jensen's
//! `R_d`, a kernel for collimated light, to all of `f_irra`. With
//! [`CoreKernel::Split`] only the unscattered part of `f_irra` (the
//! collimated beam that crossed the shell) gets `R_d`; the part scattered in
//! the shell, which arrives nearly diffuse (measured: its next collision
//! lies `0.62-0.66 / sigma_t` below the plane, against `2/3` for a cosine
//! distribution), and the light the shell sends back down (diffuse by
//! definition of `f_back`) get the diffuse-incidence dipole
//! [`DiffuseDipole`].

use std::f64::consts::PI;

use super::dipole::{DiffuseDipole, Dipole, DipoleError};
use crate::scene::HomogeneousCore;
use crate::transport::material::Tables;

/// How light bouncing between shell and core is counted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Series {
    /// The paper: light leaves the core once.
    None,
    /// The scalar series with `f_back` averaged over the diffusion footprint.
    Footprint,
    /// The operator series summed on the texel grid (slab only).
    Exact,
}

/// Which kernel answers the light that reaches the core.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CoreKernel {
    /// The paper: Jensen's dipole (collimated incidence) for all of `f_irra`.
    Classical,
    /// The dipole for the unscattered part of `f_irra`, the diffuse-incidence
    /// dipole for the scattered part and for light bounced by the shell.
    #[default]
    Split,
    /// The split kernel within a radius of about one diffusion length, and
    /// random walks in the core's own domain (the mesh inset by the shell
    /// depth) beyond it ([`crate::core::walk`]); on the slab, the split kernel.
    Walk,
}

/// A material cannot be used with the requested kernel.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error(
    "the split core kernel needs the unscattered part of f_irra, which this material does not carry (a version-1 \
     material file): re-run `srtf precompute`, or choose the classical kernel"
)]
pub struct MissingUnscattered;

/// The periodic dipole kernel of one tile, per channel.
#[derive(Clone, Debug)]
pub struct SlabCore {
    /// The dipole per channel.
    pub dipoles: [Dipole; 3],
    texels: [usize; 2],
    /// The diffuse-incidence dipole per channel.
    pub diffuse: [DiffuseDipole; 3],
    /// `kernel[(dj * nx + di)][c]`: fraction of the flux entering one texel
    /// that leaves through the texel offset by `(di, dj)` (periodic), for the
    /// texel-averaged model. Sums to `R_d,tot` per channel.
    kernel: Vec<[f64; 3]>,
    /// The same for the diffuse-incidence dipole (sums to its total).
    kernel_diffuse: Vec<[f64; 3]>,
    /// The radius within which periodic images are summed, mm.
    pub radius_mm: f64,
}

/// Gauss-Legendre nodes and weights on [0, 1], 4 points.
const GL4: [(f64, f64); 4] = [
    (0.069_431_844_202_973_7, 0.173_927_422_568_726_9),
    (0.330_009_478_207_571_9, 0.326_072_577_431_273_1),
    (0.669_990_521_792_428_1, 0.326_072_577_431_273_1),
    (0.930_568_155_797_026_3, 0.173_927_422_568_726_9),
];

/// Tent quadrature on [-w, w]: nodes and weights that integrate
/// `(1 - |u|/w)/w` times a smooth function (weights sum to 1).
fn tent_rule(w: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(8);
    for &(x, wt) in &GL4 {
        // On [0, w]: density (1 - u/w)/w, u = x w.
        out.push((x * w, wt * (1.0 - x)));
        out.push((-x * w, wt * (1.0 - x)));
    }
    out
}

/// The texel grid and quadrature zones of a [`SlabCore`].
struct Geometry {
    texels: [usize; 2],
    tile_mm: [f64; 2],
    /// Texel size, mm.
    w: [f64; 2],
    /// Periodic images within this radius are summed, mm.
    radius: f64,
    /// Offsets closer than this get the tent quadrature, mm.
    near: f64,
}

impl Geometry {
    /// The texel-pair kernel of a radial profile `rd(c, r)` with exact tail
    /// `tail(c, R)`. `singular`: the profile diverges like `1/r` at 0 (the
    /// diffuse-incidence dipole), so offsets within two texel diagonals are
    /// integrated in polar coordinates about the singularity instead.
    fn kernel(
        &self,
        rd: &dyn Fn(usize, f64) -> f64,
        tail: &dyn Fn(usize, f64) -> f64,
        singular: bool,
    ) -> Vec<[f64; 3]> {
        let [nx, ny] = self.texels;
        let (w, tile_mm, radius, near) = (self.w, self.tile_mm, self.radius, self.near);
        let area = w[0] * w[1];
        let (tx, ty) = (tent_rule(w[0]), tent_rule(w[1]));
        let polar = 2.0 * w[0].hypot(w[1]);
        let reach = [(radius / tile_mm[0]).ceil() as i64 + 1, (radius / tile_mm[1]).ceil() as i64 + 1];
        let mut kernel = vec![[0.0; 3]; nx * ny];
        for dj in 0..ny {
            for di in 0..nx {
                let mut acc = [0.0; 3];
                for m in -reach[0]..=reach[0] {
                    for n in -reach[1]..=reach[1] {
                        let dx = di as f64 * w[0] + m as f64 * tile_mm[0];
                        let dy = dj as f64 * w[1] + n as f64 * tile_mm[1];
                        let r = dx.hypot(dy);
                        if r >= radius {
                            continue;
                        }
                        for c in 0..3 {
                            acc[c] += if singular && r < polar {
                                area * polar_tent_average(&|r| rd(c, r), dx, dy, w)
                            } else if r < near {
                                let mut s = 0.0;
                                for &(ux, wx) in &tx {
                                    for &(uy, wy) in &ty {
                                        s += wx * wy * rd(c, (dx + ux).hypot(dy + uy));
                                    }
                                }
                                s * area
                            } else {
                                // The tent's two-point rule (nodes at +-w/sqrt 6 match its variance),
                                // exact for quadratics: the midpoint rule would be biased low by
                                // about w^2 / (2 r^2) on the convex 1/r^3 kernel.
                                let (ax, ay) = (w[0] / 6f64.sqrt(), w[1] / 6f64.sqrt());
                                0.25 * area
                                    * (rd(c, (dx + ax).hypot(dy + ay))
                                        + rd(c, (dx + ax).hypot(dy - ay))
                                        + rd(c, (dx - ax).hypot(dy + ay))
                                        + rd(c, (dx - ax).hypot(dy - ay)))
                            };
                        }
                    }
                }
                kernel[dj * nx + di] = acc;
            }
        }
        // The far field, spread uniformly over the tile.
        let cells = (nx * ny) as f64;
        for c in 0..3 {
            let far = tail(c, radius) / cells;
            for k in &mut kernel {
                k[c] += far;
            }
        }
        kernel
    }
}

/// `E_u[R(|D + u|)]` for `u` with the product tent density of half-widths
/// `w` (the difference of two uniform points of a texel), in polar
/// coordinates about `v = D + u = 0`: `integral g(s) Theta(s) ds` with
/// `g(s) = s R(s)` bounded for a `1/r` singularity and `Theta(s)` the tent
/// density integrated over the circle of radius `s` about `-D`.
fn polar_tent_average(rd: &dyn Fn(f64) -> f64, dx: f64, dy: f64, w: [f64; 2]) -> f64 {
    let tent = |u: f64, w: f64| (1.0 - u.abs() / w).max(0.0) / w;
    let s_min = ((dx.abs() - w[0]).max(0.0)).hypot((dy.abs() - w[1]).max(0.0));
    let s_max = (dx.abs() + w[0]).hypot(dy.abs() + w[1]);
    const NS: usize = 96;
    const NT: usize = 192;
    let mut sum = 0.0;
    for k in 0..NS {
        let (a, b) =
            (s_min + (s_max - s_min) * k as f64 / NS as f64, s_min + (s_max - s_min) * (k + 1) as f64 / NS as f64);
        for &(x, wt) in &GL4 {
            let s = a + (b - a) * x;
            let mut theta = 0.0;
            for t in 0..NT {
                let phi = 2.0 * PI * (t as f64 + 0.5) / NT as f64;
                theta += tent(s * phi.cos() - dx, w[0]) * tent(s * phi.sin() - dy, w[1]);
            }
            sum += (b - a) * wt * s * rd(s) * theta * 2.0 * PI / NT as f64;
        }
    }
    sum
}

impl SlabCore {
    /// The kernel for a core under a tile of `texels` texels covering
    /// `tile_mm`. `tail` is the largest fraction of `R_d,tot` left to the
    /// uniform far-field approximation (the radius grows until it holds, up to
    /// `max_radius_mm`).
    pub fn new(
        core: &HomogeneousCore,
        texels: [usize; 2],
        tile_mm: [f64; 2],
        tail: f64,
        max_radius_mm: f64,
    ) -> Result<SlabCore, DipoleError> {
        let dipoles = Dipole::for_core(core)?;
        let diffuse = dipoles.map(DiffuseDipole::new);
        let [nx, ny] = texels;
        let w = [tile_mm[0] / nx as f64, tile_mm[1] / ny as f64];
        let diag = tile_mm[0].hypot(tile_mm[1]);
        // The classical dipole sets the radius (the diffuse kernel's tail lies
        // within a few z_r of it), so the classical kernel is what it was.
        let want = dipoles.iter().map(|d| d.radius_for_tail(tail)).fold(4.0 * diag, f64::max);
        let radius = want.min(max_radius_mm.max(4.0 * diag));
        let zr_min = dipoles.iter().filter(|d| d.active()).map(|d| d.z_r).fold(f64::INFINITY, f64::min);
        let near = (20.0 * w[0].hypot(w[1])).max(5.0 * zr_min.min(diag));
        let geometry = Geometry { texels, tile_mm, w, radius, near };
        let kernel = geometry.kernel(&|c, r| dipoles[c].rd(r), &|c, r| dipoles[c].tail(r), false);
        let kernel_diffuse = geometry.kernel(&|c, r| diffuse[c].rd(r), &|c, r| diffuse[c].tail(r), true);
        Ok(SlabCore { dipoles, diffuse, texels, kernel, kernel_diffuse, radius_mm: radius })
    }

    /// The kernel's sum per channel (equals `R_d,tot` up to quadrature error).
    pub fn kernel_sum(&self) -> [f64; 3] {
        std::array::from_fn(|c| self.kernel.iter().map(|k| k[c]).sum())
    }

    /// The diffuse-incidence kernel's sum per channel (its total up to quadrature error).
    pub fn kernel_diffuse_sum(&self) -> [f64; 3] {
        std::array::from_fn(|c| self.kernel_diffuse.iter().map(|k| k[c]).sum())
    }

    /// `R_d,tot` per channel, closed form.
    pub fn total(&self) -> [f64; 3] {
        std::array::from_fn(|c| self.dipoles[c].total())
    }

    /// The diffuse-incidence dipole's total per channel, closed form.
    pub fn total_diffuse(&self) -> [f64; 3] {
        std::array::from_fn(|c| self.diffuse[c].total())
    }

    /// The total of the kernel that answers light bounced back by the shell.
    pub fn total_bounced(&self, kernel: CoreKernel) -> [f64; 3] {
        match kernel {
            CoreKernel::Classical => self.total(),
            CoreKernel::Split | CoreKernel::Walk => self.total_diffuse(),
        }
    }

    /// Periodic convolution of a texel field `[texel][c]` with the kernel.
    pub fn convolve(&self, field: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.convolve_with(&self.kernel, field)
    }

    /// Periodic convolution with the diffuse-incidence kernel.
    pub fn convolve_diffuse(&self, field: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.convolve_with(&self.kernel_diffuse, field)
    }

    fn bounced(&self, kernel: CoreKernel) -> &[[f64; 3]] {
        match kernel {
            CoreKernel::Classical => &self.kernel,
            CoreKernel::Split | CoreKernel::Walk => &self.kernel_diffuse,
        }
    }

    fn convolve_with(&self, kernel: &[[f64; 3]], field: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let [nx, ny] = self.texels;
        assert_eq!(field.len(), nx * ny, "field must have one value per texel");
        let mut out = vec![[0.0; 3]; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let mut acc = [0.0; 3];
                for sj in 0..ny {
                    let dj = (j + ny - sj) % ny;
                    for si in 0..nx {
                        let di = (i + nx - si) % nx;
                        let k = &kernel[dj * nx + di];
                        let f = &field[sj * nx + si];
                        for c in 0..3 {
                            acc[c] += k[c] * f[c];
                        }
                    }
                }
                out[j * nx + i] = acc;
            }
        }
        out
    }

    /// `f_back` averaged over the core's diffusion footprint, per texel
    /// (the classical kernel's footprint).
    pub fn footprint_back(&self, f_back: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.footprint_back_with(f_back, CoreKernel::Classical)
    }

    /// `f_back` averaged over the footprint of the kernel that answers
    /// bounced light under `kernel`.
    pub fn footprint_back_with(&self, f_back: &[[f64; 3]], kernel: CoreKernel) -> Vec<[f64; 3]> {
        let k = self.bounced(kernel);
        let tot: [f64; 3] = std::array::from_fn(|c| k.iter().map(|k| k[c]).sum());
        self.convolve_with(k, f_back)
            .into_iter()
            .map(|v| std::array::from_fn(|c| if tot[c] > 0.0 { v[c] / tot[c] } else { 0.0 }))
            .collect()
    }

    /// Upward flux density `U` at the bottom plane per texel for the downward
    /// irradiance `e` (`[texel][c]`), with the interreflection `series`, all
    /// of it answered by the classical dipole (the paper's kernel).
    pub fn up_flux(&self, e: &[[f64; 3]], f_back: &[[f64; 3]], series: Series) -> Vec<[f64; 3]> {
        self.up_flux_split(e, None, f_back, series, CoreKernel::Classical)
    }

    /// Upward flux density `U` for the downward irradiance `e` of which
    /// `direct` is the unscattered part (`None`: unknown, only allowed with
    /// the classical kernel, which does not need it). Under
    /// [`CoreKernel::Split`], `direct` gets the dipole, `e - direct` and every
    /// bounce the diffuse-incidence dipole.
    pub fn up_flux_split(
        &self,
        e: &[[f64; 3]],
        direct: Option<&[[f64; 3]]>,
        f_back: &[[f64; 3]],
        series: Series,
        kernel: CoreKernel,
    ) -> Vec<[f64; 3]> {
        let first = match (kernel, direct) {
            (CoreKernel::Classical, _) => self.convolve(e),
            (CoreKernel::Split | CoreKernel::Walk, direct) => {
                let direct = direct.expect("the split kernel needs the unscattered part of f_irra");
                let scattered: Vec<[f64; 3]> =
                    e.iter().zip(direct).map(|(a, b)| std::array::from_fn(|c| a[c] - b[c])).collect();
                let (u, x) = (self.convolve(direct), self.convolve_diffuse(&scattered));
                u.iter().zip(&x).map(|(a, b)| std::array::from_fn(|c| a[c] + b[c])).collect()
            }
        };
        let bounce = self.bounced(kernel);
        match series {
            Series::None => first,
            Series::Footprint => {
                let back = self.footprint_back_with(f_back, kernel);
                let tot = self.total_bounced(kernel);
                first
                    .iter()
                    .zip(&back)
                    .map(|(u, b)| std::array::from_fn(|c| u[c] / (1.0 - (tot[c] * b[c]).min(0.999_999))))
                    .collect()
            }
            Series::Exact => {
                let mut total = first.clone();
                let mut term = first;
                for _ in 0..500 {
                    let down: Vec<[f64; 3]> = term
                        .iter()
                        .zip(f_back)
                        .map(|(u, b)| std::array::from_fn(|c| u[c] * b[c].clamp(0.0, 1.0)))
                        .collect();
                    term = self.convolve_with(bounce, &down);
                    let (mut change, mut size) = (0.0f64, 0.0f64);
                    for (t, s) in total.iter_mut().zip(&term) {
                        for c in 0..3 {
                            t[c] += s[c];
                            change = change.max(s[c].abs());
                            size = size.max(t[c].abs());
                        }
                    }
                    if change <= 1e-12 * size {
                        break;
                    }
                }
                total
            }
        }
    }
}

/// The SRTF model's prediction for the layered slab, texel by texel:
/// `f_shell(t, v, l) + f_core(t, v) U(t) / pi`, per unit `E_perp` from the
/// tabulated light `l`, towards the tabulated view `v` (`[texel][c]`), with
/// the core answered by `kernel`.
pub fn predict(
    tables: &Tables,
    core: &SlabCore,
    light: usize,
    view: usize,
    series: Series,
    kernel: CoreKernel,
) -> Result<Vec<[f64; 3]>, MissingUnscattered> {
    let nt = tables.texels();
    let field = |data: &[f32], base: usize| -> Vec<[f64; 3]> {
        (0..nt).map(|t| std::array::from_fn(|c| data[base + t * 3 + c] as f64)).collect()
    };
    let e = field(&tables.f_irra, light * nt * 3);
    let direct = match (kernel, &tables.f_irra_direct) {
        (CoreKernel::Classical, _) => None,
        (CoreKernel::Split | CoreKernel::Walk, Some(d)) => Some(field(d, light * nt * 3)),
        (CoreKernel::Split | CoreKernel::Walk, None) => return Err(MissingUnscattered),
    };
    let back = field(&tables.f_back, 0);
    let up = core.up_flux_split(&e, direct.as_deref(), &back, series, kernel);
    Ok((0..nt)
        .map(|t| {
            std::array::from_fn(|c| {
                tables.f_shell[tables.shell_index(light, view, t, c)] as f64
                    + tables.f_core[(view * nt + t) * 3 + c] as f64 * up[t][c] / PI
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn core(name: &str) -> HomogeneousCore {
        HomogeneousCore::measured(name, 0.0).unwrap()
    }

    // PHYSICS.md: a flat slab with uniform f_irra gives L_c = R_d,tot f_irra / pi.
    #[test]
    fn uniform_irradiance_gives_total_reflectance() {
        for name in ["marble", "skin1", "ketchup"] {
            let k = SlabCore::new(&core(name), [16, 16], [3.2, 3.2], 1e-4, 1e4).unwrap();
            let e = vec![[0.7, 0.5, 0.3]; 256];
            let up = k.up_flux(&e, &vec![[0.0; 3]; 256], Series::None);
            let tot = k.total();
            for u in &up {
                for c in 0..3 {
                    let want = tot[c] * e[0][c];
                    // Quadrature and the far-field split: measured 1.2e-7 relative at worst.
                    assert!((u[c] - want).abs() <= 1e-6 * want, "{name} c{c}: {} vs {want}", u[c]);
                }
            }
        }
    }

    #[test]
    fn series_modes_agree_for_uniform_back() {
        let k = SlabCore::new(&core("skin1"), [8, 8], [1.6, 1.6], 1e-5, 1e4).unwrap();
        let e = vec![[1.0; 3]; 64];
        let back = vec![[0.314; 3]; 64];
        let tot = k.total();
        let exact = k.up_flux(&e, &back, Series::Exact);
        let foot = k.up_flux(&e, &back, Series::Footprint);
        for t in 0..64 {
            for c in 0..3 {
                let geometric = tot[c] / (1.0 - tot[c] * 0.314);
                assert!((exact[t][c] - geometric).abs() < 1e-4 * geometric, "exact {}", exact[t][c]);
                assert!((foot[t][c] - geometric).abs() < 1e-4 * geometric, "footprint {}", foot[t][c]);
            }
        }
    }

    #[test]
    fn a_point_source_spreads_like_the_dipole() {
        // One lit texel: the flux into the texel at offset r is the texel-pair
        // average of R_d times the area. Ketchup's green channel decays within
        // 1/sigma_tr = 0.6 mm, so periodic images of the 12.8 mm tile are
        // below 1e-9 and the brute-force pair average (16^4 point pairs, midpoint)
        // is the whole answer.
        let c = core("ketchup");
        let k = SlabCore::new(&c, [64, 64], [12.8, 12.8], 1e-3, 1e4).unwrap();
        let mut e = vec![[0.0; 3]; 64 * 64];
        e[0] = [1.0; 3];
        let up = k.up_flux(&e, &vec![[0.0; 3]; 64 * 64], Series::None);
        let d = Dipole::for_core(&c).unwrap()[1];
        let w = 0.2;
        for i in [0usize, 1, 5, 10] {
            let want = pair_average(|r| d.rd(r), i, w);
            // The midpoint pair average is itself accurate to about 1e-3 here.
            assert!((up[i][1] - want).abs() < 2e-3 * want, "offset {i}: {} vs {want}", up[i][1]);
        }
    }

    /// The average of `rd` over point pairs of two `w`-sized texels `i`
    /// apart along x, by the 16^4-pair midpoint rule, times the texel area:
    /// the brute-force texel-pair kernel.
    fn pair_average(rd: impl Fn(f64) -> f64, i: usize, w: f64) -> f64 {
        let n = 16;
        let mut sum = 0.0;
        for a in 0..n {
            for b in 0..n {
                for p in 0..n {
                    for q in 0..n {
                        let dx = i as f64 * w + (a as f64 - p as f64) * w / n as f64;
                        let dy = (b as f64 - q as f64) * w / n as f64;
                        sum += rd(dx.hypot(dy));
                    }
                }
            }
        }
        sum / (n as f64).powi(4) * w * w
    }

    #[test]
    fn diffuse_kernel_sums_to_its_total_and_spreads_like_its_profile() {
        for name in ["marble", "skin1", "ketchup"] {
            let k = SlabCore::new(&core(name), [16, 16], [0.8, 0.8], 1e-4, 1e4).unwrap();
            let (sum, tot) = (k.kernel_diffuse_sum(), k.total_diffuse());
            for c in 0..3 {
                // The polar rule about the 1/r singularity, the tent rule and the far
                // field: measured 2e-5 relative at worst.
                assert!((sum[c] - tot[c]).abs() <= 2e-4 * tot[c], "{name} c{c}: {} vs {}", sum[c], tot[c]);
            }
        }
        // The polar rule itself, on the smooth classical dipole, against the tent rule.
        let d = Dipole::for_core(&core("ketchup")).unwrap()[1];
        for (dx, dy) in [(0.0, 0.0), (0.2, 0.0), (0.1, 0.3)] {
            let w = [0.2, 0.2];
            let polar = polar_tent_average(&|r| d.rd(r), dx, dy, w);
            let (tx, ty) = (tent_rule(w[0]), tent_rule(w[1]));
            let tent: f64 = tx
                .iter()
                .flat_map(|&(ux, wx)| ty.iter().map(move |&(uy, wy)| (ux, uy, wx * wy)))
                .map(|(ux, uy, wt)| wt * d.rd((dx + ux).hypot(dy + uy)))
                .sum();
            // Both rules are accurate to about 1e-5 on this smooth kernel (z_r = 1 mm, w = 0.2 mm).
            assert!((polar - tent).abs() < 1e-4 * tent, "({dx}, {dy}): polar {polar} vs tent {tent}");
        }
        // Away from the singularity the texel-pair kernel is the profile's pair average.
        let c = core("ketchup");
        let k = SlabCore::new(&c, [64, 64], [12.8, 12.8], 1e-3, 1e4).unwrap();
        let mut e = vec![[0.0; 3]; 64 * 64];
        e[0] = [1.0; 3];
        let up = k.convolve_diffuse(&e);
        let d = &k.diffuse[1];
        let w = 0.2;
        for i in [2usize, 5] {
            let want = pair_average(|r| d.rd(r), i, w);
            // The midpoint pair average is itself accurate to about 1e-3 here.
            assert!((up[i][1] - want).abs() < 2e-3 * want, "offset {i}: {} vs {want}", up[i][1]);
        }
    }

    #[test]
    fn split_kernel_on_uniform_fields() {
        // Uniform irradiance, a fraction unscattered, uniform f_back: closed forms.
        let k = SlabCore::new(&core("skin1"), [8, 8], [1.6, 1.6], 1e-5, 1e4).unwrap();
        let (e, d, b) = ([0.8, 0.6, 0.4], [0.5, 0.4, 0.3], 0.3);
        let (tc, tx) = (k.total(), k.total_diffuse());
        for series in [Series::None, Series::Footprint, Series::Exact] {
            let up = k.up_flux_split(&vec![e; 64], Some(&vec![d; 64]), &vec![[b; 3]; 64], series, CoreKernel::Split);
            for c in 0..3 {
                let first = tc[c] * d[c] + tx[c] * (e[c] - d[c]);
                let want = if series == Series::None { first } else { first / (1.0 - tx[c] * b) };
                assert!((up[0][c] - want).abs() < 2e-4 * want, "{series:?} c{c}: {} vs {want}", up[0][c]);
            }
        }
    }
}
