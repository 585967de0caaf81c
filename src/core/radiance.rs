//! Core radiance on a mesh: `L_c(x_o, w_l)` of the paper (Sec. 3.3) for every
//! vertex, stored as SH coefficients over the sphere of light directions in
//! the object frame and as values at the nodes of a direction table.
//!
//! `L_c(x_o, w_l) = (1/pi) sum_i R_d(|x_i - x_o|) f_irra(T(x_i), w'_l) V(x_i, w_l) A_i`
//! (PHYSICS.md), over surface samples `x_i` of area `A_i`.
//!
//! Method:
//! - **Samples.** Every triangle gets `max(1, round(A / s^2))` samples of
//!   equal area (so the areas partition the surface exactly: nothing is
//!   counted twice or lost), placed by a randomly shifted R2 low-discrepancy
//!   sequence mapped to the triangle. The spacing `s` defaults to the core's
//!   smallest `z_r = 1/sigma_t'`, the width of `R_d`'s peak (PHYSICS.md: at
//!   `s = 2 z_r` marble's `L_c` is 20 % off).
//! - **Linearity shortcut.** Per sample, `f_irra(T(x_i), .) V(x_i, .)` is
//!   projected to SH once: the material's light directions (its hemisphere
//!   grid, optionally subdivided `m x m` per cell with `f_irra` interpolated
//!   as the renderer does) are turned into the sample's local frame, a shadow
//!   ray is cast along each (BVH), and the cell solid angles are the
//!   quadrature weights. Then the coefficients are convolved with `R_d`,
//!   once per coefficient rather than once per light direction.
//! - **Hierarchical evaluation** (after Jensen and Buhler 2002): the samples
//!   sit in a kd-tree whose nodes hold their total area, area centroid and
//!   area-weighted sum of coefficients. A node of bounding-box diagonal `D`
//!   at distance `d` from `x_o` is used as one point source when
//!   `D^2 < error d^2`; otherwise its children are opened, down to single
//!   samples. `error = 0` is the brute-force sum, which stays available as
//!   the reference ([`brute_force`]).
//! - **Interreflection** (beyond the paper): with [`Series::Footprint`] the
//!   coefficients are scaled per vertex and channel by
//!   `1 / (1 - R_d,tot <f_back>)`, `<f_back>` the material's `f_back` averaged
//!   over the core's diffusion footprint on the tile ([`SlabCore`]),
//!   read at the vertex's texel. On the slab this equals the exact operator
//!   series to 1e-3 (tests/core_slab_vs_reference.rs).
//! - **Kernel** (beyond the paper; [`CoreKernel`]): with the split kernel
//!   each sample carries two coefficient sets, the unscattered part of
//!   `f_irra` (convolved with the dipole `R_d`) and the scattered part
//!   (convolved with the diffuse-incidence dipole), and the series uses the
//!   diffuse-incidence total and footprint (bounced light arrives diffuse).
//!
//! - **Direction table** (beyond the paper; [`crate::core::table`]): each
//!   sample's coefficient set also holds `f_irra V` at the nodes of an
//!   octahedral map of object-frame light directions, so the same sums give
//!   `L_c` at those nodes per vertex, which directional lights read (the
//!   SH rings past the terminator).
//! - **Obliquity** ([`Obliquity`]): under the split and walk kernels the
//!   unscattered part is weighted by `R_d,tot(mu) / R_d,tot(1)`, the
//!   dipole's total with its source at the depth `mu z_r` where light
//!   entering at `cos theta = mu` first scatters.
//!
//! Local frames: normal, MikkTSpace tangent and bitangent interpolated at the
//! sample and orthonormalised (Gram-Schmidt), the convention of
//! [`crate::mesh`].

use std::f64::consts::PI;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dipole::{DiffuseDipole, Dipole, DipoleError};
use super::slab::{CoreKernel, MissingUnscattered, Series, SlabCore};
use crate::geom::bvh::Bvh;
use crate::hemisphere::{Edge, Hemisphere, jacobian, square_to_hemisphere, warp, warp_deriv};
use crate::mesh::Mesh;
use crate::scene::HomogeneousCore;
use crate::sh;
use crate::transport::material::Tables;

/// Settings of the core radiance precompute.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoreSettings {
    /// SH bands of `L_c` over the light sphere (4: 16 coefficients, the paper's).
    pub bands: usize,
    /// Sample spacing, mm; `None`: the core's smallest `z_r`.
    pub spacing_mm: Option<f64>,
    /// Upper bound on the number of samples (the spacing grows to meet it).
    pub max_samples: usize,
    /// Sub-directions per side of each light cell for the SH projection.
    pub sub_directions: usize,
    /// Hierarchical opening criterion `D^2 < error d^2`; 0 is brute force.
    pub error: f64,
    /// Shell-core interreflection.
    pub series: Series,
    /// The kernel that answers the light reaching the core (the paper's:
    /// `classical`; absent in older files, which were made by `split`).
    #[serde(default)]
    pub kernel: CoreKernel,
    /// Random walks of the walk kernel, in all.
    #[serde(default = "default_walks")]
    pub walks: u64,
    /// The walk kernel's near/far split radius, in diffusion lengths
    /// `1 / sigma_tr` of each channel ([`crate::core::walk::far_radii`]).
    #[serde(default = "default_far_radius")]
    pub far_radius: f64,
    /// Side of the octahedral table of `L_c` over light directions that
    /// directional lights read ([`crate::core::table`]; `n^2` nodes); 0:
    /// none, the SH answers them too (absent in older files, which have none).
    #[serde(default)]
    pub directions: usize,
    /// Seed of the sample placement (and of the walks).
    pub seed: u64,
}

/// The default table side: 8 x 8 nodes, about 25 degrees apart (`srtf
/// bench exitance`, BENCHMARKS.md, "The core's exitance on a back-lit sphere").
pub fn default_directions() -> usize {
    8
}

/// The default walk count (a skin1 sphere of radius 10 mm: 3 s and a
/// median per-vertex noise of about 2 % on two cores; marble, whose walks
/// are longer, 16 s and 1-2 %; BENCHMARKS.md, "Curved objects").
pub fn default_walks() -> u64 {
    1_000_000
}

/// The default split radius, in diffusion lengths: the planar dipole
/// misses the unscattered light's travel along its direction before it
/// first scatters, which carries back light past the terminator, so the
/// walks take over early (on a skin1 sphere under a 0.1 mm shell, lit
/// from 150 degrees, the red mean moves from 0.54 to 0.63 of the reference
/// between 1 and 0.3 diffusion lengths).
pub fn default_far_radius() -> f64 {
    0.3
}

impl Default for CoreSettings {
    fn default() -> Self {
        CoreSettings {
            bands: 4,
            spacing_mm: None,
            max_samples: 2_000_000,
            sub_directions: 1,
            error: 0.05,
            series: Series::Footprint,
            kernel: CoreKernel::Walk,
            walks: default_walks(),
            far_radius: default_far_radius(),
            directions: default_directions(),
            seed: 1,
        }
    }
}

/// Errors of the core radiance precompute.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    /// The core's coefficients are not valid.
    #[error(transparent)]
    Dipole(#[from] DipoleError),
    /// A setting is out of range.
    #[error("core settings: {0}")]
    Settings(String),
    /// The mesh does not fit the computation.
    #[error("mesh: {0}")]
    Mesh(String),
    /// The material lacks what the kernel needs.
    #[error(transparent)]
    Kernel(#[from] MissingUnscattered),
    /// Cancelled by the caller.
    #[error("cancelled")]
    Cancelled,
}

impl CoreSettings {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), CoreError> {
        let bad = |m: &str| Err(CoreError::Settings(m.into()));
        if self.bands == 0 || self.bands > sh::MAX_BANDS {
            return bad(&format!("bands must be within 1..={}", sh::MAX_BANDS));
        }
        if let Some(s) = self.spacing_mm
            && !(s.is_finite() && s > 0.0)
        {
            return bad("spacing_mm must be finite and > 0");
        }
        if self.max_samples == 0 || self.max_samples > 50_000_000 {
            return bad("max_samples must be within 1..=50000000");
        }
        if self.sub_directions == 0 || self.sub_directions > 8 {
            return bad("sub_directions must be within 1..=8");
        }
        if !(self.error.is_finite() && (0.0..=1.0).contains(&self.error)) {
            return bad("error must be within [0, 1]");
        }
        if self.walks > 100_000_000 {
            return bad("walks must be at most 100000000");
        }
        if !(self.far_radius.is_finite() && self.far_radius > 0.0 && self.far_radius <= 100.0) {
            return bad("far_radius must be within (0, 100] diffusion lengths");
        }
        if self.directions == 1 || self.directions > super::table::MAX_SIDE {
            return bad(&format!("directions must be 0 (no table) or within 2..={}", super::table::MAX_SIDE));
        }
        if self.series == Series::Exact {
            return bad("series: \"exact\" exists for the slab only; use \"footprint\" or \"none\" on a mesh");
        }
        Ok(())
    }
}

/// A point on the mesh with its interpolated attributes and local frame.
#[derive(Clone, Copy, Debug)]
pub struct SurfacePoint {
    /// Position, mm.
    pub p: Vec3,
    /// Unit geometric normal of its triangle.
    pub n_geom: Vec3,
    /// Local frame: tangent (+u), bitangent (+v), normal.
    pub frame: [Vec3; 3],
    /// Texel index `j * nx + i` under the point.
    pub texel: usize,
}

impl SurfacePoint {
    /// A world direction in the local frame.
    pub fn to_local(&self, w: Vec3) -> Vec3 {
        Vec3::new(w.dot(self.frame[0]), w.dot(self.frame[1]), w.dot(self.frame[2]))
    }

    /// A local direction in the world frame.
    pub fn to_world(&self, d: Vec3) -> Vec3 {
        self.frame[0] * d.x + self.frame[1] * d.y + self.frame[2] * d.z
    }
}

/// The texel under surface coordinates `uv_mm` for a tile.
pub fn texel_of(uv_mm: glam::Vec2, tile_mm: [f64; 2], texels: [usize; 2]) -> usize {
    let f = |u: f32, tile: f64, n: usize| {
        let x = (u as f64 / tile).rem_euclid(1.0);
        ((x * n as f64) as usize).min(n - 1)
    };
    f(uv_mm.y, tile_mm[1], texels[1]) * texels[0] + f(uv_mm.x, tile_mm[0], texels[0])
}

/// An orthonormal local frame from an interpolated normal and tangent.
pub fn local_frame(n: Vec3, t: glam::Vec4, fallback_normal: Vec3) -> [Vec3; 3] {
    let n = n.try_normalize().unwrap_or(fallback_normal);
    let mut tan = Vec3::new(t.x, t.y, t.z) - n * n.dot(Vec3::new(t.x, t.y, t.z));
    if tan.length_squared() < 1e-12 {
        tan = n.any_orthonormal_vector();
    }
    let tan = tan.normalize();
    let sign = if t.w < 0.0 { -1.0 } else { 1.0 };
    [tan, n.cross(tan) * sign, n]
}

/// The point of triangle `tri` at barycentrics `(b1, b2)`.
pub fn surface_point(mesh: &Mesh, tri: usize, b1: f32, b2: f32, tile_mm: [f64; 2], texels: [usize; 2]) -> SurfacePoint {
    let [i0, i1, i2] = mesh.triangles[tri].map(|i| i as usize);
    let b0 = 1.0 - b1 - b2;
    let lerp3 = |a: &[Vec3]| a[i0] * b0 + a[i1] * b1 + a[i2] * b2;
    let p = lerp3(&mesh.positions);
    let e = (mesh.positions[i1] - mesh.positions[i0]).cross(mesh.positions[i2] - mesh.positions[i0]);
    let n_geom = e.try_normalize().unwrap_or(Vec3::Z);
    let n = lerp3(&mesh.normals);
    let t = mesh.tangents[i0] * b0 + mesh.tangents[i1] * b1 + mesh.tangents[i2] * b2;
    let t = glam::Vec4::new(t.x, t.y, t.z, mesh.tangents[i0].w);
    let uv = mesh.uv_mm[i0] * b0 + mesh.uv_mm[i1] * b1 + mesh.uv_mm[i2] * b2;
    SurfacePoint { p, n_geom, frame: local_frame(n, t, n_geom), texel: texel_of(uv, tile_mm, texels) }
}

/// The vertex `v` as a surface point (its own normal and tangent).
pub fn vertex_point(mesh: &Mesh, v: usize, tile_mm: [f64; 2], texels: [usize; 2]) -> SurfacePoint {
    let n = mesh.normals[v];
    SurfacePoint {
        p: mesh.positions[v],
        n_geom: n,
        frame: local_frame(n, mesh.tangents[v], Vec3::Z),
        texel: texel_of(mesh.uv_mm[v], tile_mm, texels),
    }
}

/// A ray offset that keeps shadow rays off their own surface: relative to
/// the mesh's size.
pub fn ray_epsilon(mesh: &Mesh) -> f32 {
    let (lo, hi) = mesh
        .positions
        .iter()
        .fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
    ((hi - lo).length() * 2e-5).max(1e-5)
}

/// Whether the environment is visible from `x` along world direction `w`:
/// directions below the geometric tangent plane are not (the surface itself
/// blocks them); the rest are tested by a shadow ray.
pub fn visible(bvh: &Bvh, x: &SurfacePoint, w: Vec3, eps: f32) -> bool {
    if w.dot(x.n_geom) <= 0.0 {
        return false;
    }
    !bvh.occluded(x.p + x.n_geom * eps, w, 0.0, f32::INFINITY)
}

/// The light directions of the SH projection in a local frame: the
/// material's hemisphere grid, each cell split `m x m`, with solid-angle
/// weights (each cell's sub-weights sum to the cell's exact solid angle) and
/// the bilinear `f_irra` lookup of each sub-direction.
pub struct ProjectionDirections {
    /// Local directions (upper hemisphere).
    pub dirs: Vec<Vec3>,
    /// Weights, sr.
    pub weights: Vec<f64>,
    /// Bilinear lookup of each direction in the light grid ([`Edge::Zero`]).
    pub lookups: Vec<[(usize, f64); 4]>,
}

impl ProjectionDirections {
    /// The sub-directions for a light grid of `n x n` cells, `m x m` each.
    pub fn new(n: usize, m: usize) -> ProjectionDirections {
        let h = Hemisphere::new(n);
        let (mut dirs, mut weights, mut lookups) = (vec![], vec![], vec![]);
        for j in 0..n {
            for i in 0..n {
                let start = weights.len();
                for q in 0..m {
                    for p in 0..m {
                        let ta = -1.0 + (2 * i * m + 2 * p + 1) as f64 / (n * m) as f64;
                        let tb = -1.0 + (2 * j * m + 2 * q + 1) as f64 / (n * m) as f64;
                        let (a, b) = (warp(ta), warp(tb));
                        dirs.push(square_to_hemisphere(a, b).as_vec3());
                        weights.push(jacobian(a, b) * warp_deriv(ta) * warp_deriv(tb));
                        lookups.push(h.lookup_square(ta, tb, Edge::Zero));
                    }
                }
                let sum: f64 = weights[start..].iter().sum();
                let cell = h.weight(j * n + i);
                for w in &mut weights[start..] {
                    *w *= cell / sum;
                }
            }
        }
        ProjectionDirections { dirs, weights, lookups }
    }
}

/// Surface samples with their projected coefficients.
pub struct Samples {
    /// SH bands.
    pub bands: usize,
    /// Positions, mm.
    pub positions: Vec<Vec3>,
    /// Areas, mm^2.
    pub areas: Vec<f32>,
    /// Coefficient sets per sample: 1 (all of `f_irra`) or 2 (the split
    /// kernel: its unscattered part, then its scattered part).
    pub parts: usize,
    /// Nodes of the direction table ([`crate::core::table`]; 0: none).
    pub nodes: usize,
    /// `coeffs[((sample * parts + part) * width + k) * 3 + c]`, `width =
    /// bands^2 + nodes`: the SH coefficients of `f_irra(T(x_i), .) V(x_i, .)`
    /// (or of its part) over object-frame light directions, then its values
    /// at the table's nodes.
    pub coeffs: Vec<f32>,
    /// Per sample, the visible flux of the first part (the unscattered light
    /// under the split and walk kernels) credited to each table node by the
    /// bilinear hat weights of its direction, `sum_d w_d f V h_j(w_d)`,
    /// `[sample][node][c]` (the walks' entry statistics, without the
    /// obliquity factor).
    pub node_flux: Vec<f32>,
    /// Per sample, the quantised `cos theta` of each table node
    /// ([`quantise_mu`]; 0 below the horizon), `[sample][node]`.
    pub node_mu: Vec<u8>,
    /// The obliquity factors applied to the unscattered part.
    pub obliquity: Obliquity,
    /// Shadow rays cast.
    pub rays: u64,
}

/// The unscattered light's obliquity: the factor `R_d,tot(mu) / R_d,tot(1)`
/// ([`Dipole::total_at`]) by which light entering at `cos theta = mu`
/// returns more than the planar dipole's normal incidence gives, per
/// channel, on `mu` quantised to `1/255` (the walks divide it out again
/// with the same quantisation: they start along the light themselves).
///
/// The split and walk kernels apply it to the unscattered part of
/// `f_irra`: under an empty shell on a skin1 sphere lit from one side
/// (`srtf bench exitance`), without it the exitance 60 degrees from the
/// light was 0.74 / 0.64 / 0.57 of the exact one, at 80 degrees 0.55 /
/// 0.47 / 0.40, against about 0.9 at the lit pole.
#[derive(Clone, Debug)]
pub struct Obliquity {
    ratios: [[f32; 256]; 3],
}

impl Obliquity {
    /// The factors of `dipoles`.
    pub fn new(dipoles: &[Dipole; 3]) -> Obliquity {
        Obliquity {
            ratios: std::array::from_fn(|c| {
                let d = &dipoles[c];
                let t = d.total();
                std::array::from_fn(|q| if t > 0.0 { (d.total_at(q as f64 / 255.0) / t) as f32 } else { 1.0 })
            }),
        }
    }

    /// No factor (every ratio 1).
    pub fn none() -> Obliquity {
        Obliquity { ratios: [[1.0; 256]; 3] }
    }

    /// The factor of channel `c` at quantised `mu` ([`quantise_mu`]).
    pub fn ratio(&self, c: usize, q: u8) -> f32 {
        self.ratios[c][q as usize]
    }
}

/// `mu` in `(0, 1]` on 1..=255 (0: at or below the horizon).
pub fn quantise_mu(mu: f32) -> u8 {
    if mu > 0.0 { (mu.min(1.0) * 255.0).round().max(1.0) as u8 } else { 0 }
}

impl Samples {
    /// Coefficients per part and channel: the SH's, then the table's.
    pub fn width(&self) -> usize {
        self.bands * self.bands + self.nodes
    }
}

/// Places the samples on the mesh (see the module doc), returning
/// `(triangle, b1, b2, area)` per sample.
pub fn place_samples(mesh: &Mesh, spacing: f64, seed: u64) -> Vec<(u32, f32, f32, f32)> {
    let density = 1.0 / (spacing * spacing);
    let mut out = Vec::new();
    // R2 sequence (Roberts 2018): the plastic number's powers.
    const A1: f64 = 0.754_877_666_246_692_7;
    const A2: f64 = 0.569_840_290_998_053_2;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let [p0, p1, p2] = tri.map(|i| mesh.positions[i as usize].as_dvec3());
        let area = 0.5 * (p1 - p0).cross(p2 - p0).length();
        if !(area > 0.0) {
            continue;
        }
        let n = ((area * density).round() as usize).max(1);
        let h = crate::volume::presets::splitmix64(seed ^ (t as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let (o1, o2) = ((h >> 11) as f64 / (1u64 << 53) as f64, (h & 0xF_FFFF) as f64 / (1u64 << 20) as f64);
        for k in 0..n {
            let u1 = (o1 + A1 * (k + 1) as f64).fract();
            let u2 = (o2 + A2 * (k + 1) as f64).fract();
            let s = u1.sqrt();
            out.push((t as u32, (s * (1.0 - u2)) as f32, (s * u2) as f32, (area / n as f64) as f32));
        }
    }
    out
}

/// `f_irra` box-filtered over the footprint of one sample (`spacing` mm
/// square, periodic on the tile), `[light][texel][c]`.
///
/// A sample stands for about `spacing^2` of surface, so it must carry the
/// mean of the texture over that patch, not the value of the one texel under
/// it: the material's texels (0.05 mm for the presets) are much finer than
/// the spacing (`z_r`, 0.3 mm and up), and point reads alias the texture
/// into per-vertex noise (measured on the jade preset: vertex-to-vertex
/// changes of -34 % to +49 % between spacings 0.33 and 0.17 mm).
pub fn filtered_irradiance(tables: &Tables, spacing: f64) -> Vec<f32> {
    filtered_field(tables, &tables.f_irra, spacing)
}

/// A `[light][texel][c]` field of `tables` box-filtered as [`filtered_irradiance`].
pub fn filtered_field(tables: &Tables, field: &[f32], spacing: f64) -> Vec<f32> {
    let [nx, ny] = tables.settings.texels;
    let widths = [
        ((spacing / (tables.tile_mm[0] / nx as f64)).round() as usize).clamp(1, nx),
        ((spacing / (tables.tile_mm[1] / ny as f64)).round() as usize).clamp(1, ny),
    ];
    if widths == [1, 1] {
        return field.to_vec();
    }
    let nt = nx * ny;
    let mut out = vec![0f32; field.len()];
    let mut row = vec![0f64; nx.max(ny)];
    let mut tmp = vec![0f64; nt];
    for l in 0..field.len() / (nt * 3) {
        for c in 0..3 {
            let at = |t: usize| field[(l * nt + t) * 3 + c] as f64;
            // Along x: a centred periodic box of widths[0] texels.
            for j in 0..ny {
                for i in 0..nx {
                    row[i] = (0..widths[0]).map(|k| at(j * nx + (i + nx + k - widths[0] / 2) % nx)).sum::<f64>();
                }
                for i in 0..nx {
                    tmp[j * nx + i] = row[i] / widths[0] as f64;
                }
            }
            for i in 0..nx {
                for j in 0..ny {
                    row[j] = (0..widths[1]).map(|k| tmp[((j + ny + k - widths[1] / 2) % ny) * nx + i]).sum::<f64>();
                }
                for j in 0..ny {
                    out[(l * nt + j * nx + i) * 3 + c] = (row[j] / widths[1] as f64) as f32;
                }
            }
        }
    }
    out
}

/// Places samples and projects `f_irra V` of each to SH (module doc).
/// `progress` receives the fraction done.
/// `obliquity` scales the unscattered part (the split and walk kernels).
#[allow(clippy::too_many_arguments)]
pub fn project(
    mesh: &Mesh,
    bvh: &Bvh,
    tables: &Tables,
    settings: &CoreSettings,
    spacing: f64,
    obliquity: Obliquity,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<Samples, CoreError> {
    let bands = settings.bands;
    let nb = bands * bands;
    let table = super::table::OctaTable::new(settings.directions);
    let nodes: Vec<Vec3> = table.directions().iter().map(|d| d.as_vec3()).collect();
    let nd = nodes.len();
    let hl = Hemisphere::new(tables.settings.light_n);
    // The fields projected: all of f_irra, or its unscattered and scattered parts.
    let fields: Vec<Vec<f32>> = match settings.kernel {
        CoreKernel::Classical => vec![filtered_irradiance(tables, spacing)],
        CoreKernel::Split | CoreKernel::Walk => {
            let direct = tables.f_irra_direct.as_ref().ok_or(MissingUnscattered)?;
            let scattered: Vec<f32> = tables.f_irra.iter().zip(direct).map(|(a, b)| a - b).collect();
            vec![filtered_field(tables, direct, spacing), filtered_field(tables, &scattered, spacing)]
        }
    };
    let parts = fields.len();
    let width = nb + nd;
    let nk = width * parts;
    let placed = place_samples(mesh, spacing, settings.seed);
    let dirs = ProjectionDirections::new(tables.settings.light_n, settings.sub_directions);
    let nt = tables.texels();
    let eps = ray_epsilon(mesh);
    let done = AtomicUsize::new(0);
    let total = placed.len().max(1);
    let chunk = 1024;
    type Part = (Vec<Vec3>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<u8>);
    let results: Vec<Result<Part, CoreError>> =
        placed
            .par_chunks(chunk)
            .map(|part| {
                if cancel.load(Ordering::Relaxed) {
                    return Err(CoreError::Cancelled);
                }
                let mut pos = Vec::with_capacity(part.len());
                let mut areas = Vec::with_capacity(part.len());
                let mut coeffs = vec![0f32; part.len() * nk * 3];
                let mut node_flux = vec![0f32; part.len() * nd * 3];
                let mut node_mu = vec![0u8; part.len() * nd];
                let mut y = vec![0.0; bands * bands];
                let mut acc = vec![0.0f64; nk * 3];
                let mut credit = vec![0.0f64; nd * 3];
                for (s, &(tri, b1, b2, area)) in part.iter().enumerate() {
                    let x = surface_point(mesh, tri as usize, b1, b2, tables.tile_mm, tables.settings.texels);
                    acc.iter_mut().for_each(|a| *a = 0.0);
                    credit.iter_mut().for_each(|a| *a = 0.0);
                    for (d, &d_loc) in dirs.dirs.iter().enumerate() {
                        let mut f = [[0.0f64; 3]; 2];
                        for &(l, w) in &dirs.lookups[d] {
                            if w != 0.0 {
                                let base = (l * nt + x.texel) * 3;
                                for (p, field) in fields.iter().enumerate() {
                                    for c in 0..3 {
                                        f[p][c] += w * field[base + c] as f64;
                                    }
                                }
                            }
                        }
                        if f == [[0.0; 3]; 2] {
                            continue;
                        }
                        let w = x.to_world(d_loc);
                        if !visible(bvh, &x, w, eps) {
                            continue;
                        }
                        sh::eval(bands, w.as_dvec3(), &mut y).map_err(|e| CoreError::Mesh(e.to_string()))?;
                        let wt = dirs.weights[d];
                        let q = quantise_mu(d_loc.z);
                        if nd > 0 {
                            for t in table.taps(w.as_dvec3()) {
                                for c in 0..3 {
                                    credit[t.node * 3 + c] += wt * f[0][c] * t.weight;
                                }
                            }
                        }
                        for p in 0..parts {
                            let o: [f64; 3] = std::array::from_fn(|c| {
                                if p == 0 && parts == 2 { obliquity.ratio(c, q) as f64 } else { 1.0 }
                            });
                            for k in 0..nb {
                                for c in 0..3 {
                                    acc[(p * width + k) * 3 + c] += wt * f[p][c] * o[c] * y[k];
                                }
                            }
                        }
                    }
                    // The table: point values of f_irra V at the nodes.
                    for (j, &w) in nodes.iter().enumerate() {
                        let local = x.to_local(w);
                        if local.z <= 0.0 {
                            continue;
                        }
                        let q = quantise_mu(local.z);
                        node_mu[s * nd + j] = q;
                        let mut f = [[0.0f64; 3]; 2];
                        for (l, wt) in hl.lookup(local.as_dvec3(), Edge::Zero) {
                            if wt != 0.0 {
                                let base = (l * nt + x.texel) * 3;
                                for (p, field) in fields.iter().enumerate() {
                                    for c in 0..3 {
                                        f[p][c] += wt * field[base + c] as f64;
                                    }
                                }
                            }
                        }
                        if f == [[0.0; 3]; 2] || !visible(bvh, &x, w, eps) {
                            continue;
                        }
                        for p in 0..parts {
                            for c in 0..3 {
                                let o = if p == 0 && parts == 2 { obliquity.ratio(c, q) as f64 } else { 1.0 };
                                acc[(p * width + nb + j) * 3 + c] = f[p][c] * o;
                            }
                        }
                    }
                    for (o, a) in coeffs[s * nk * 3..(s + 1) * nk * 3].iter_mut().zip(&acc) {
                        *o = *a as f32;
                    }
                    for (o, a) in node_flux[s * nd * 3..(s + 1) * nd * 3].iter_mut().zip(&credit) {
                        *o = *a as f32;
                    }
                    pos.push(x.p);
                    areas.push(area);
                }
                let n = done.fetch_add(part.len(), Ordering::Relaxed) + part.len();
                progress(n as f64 / total as f64);
                Ok((pos, areas, coeffs, node_flux, node_mu))
            })
            .collect();
    let mut out = Samples {
        bands,
        parts,
        nodes: nd,
        positions: Vec::with_capacity(placed.len()),
        areas: Vec::with_capacity(placed.len()),
        coeffs: Vec::with_capacity(placed.len() * nk * 3),
        node_flux: Vec::with_capacity(placed.len() * nd * 3),
        node_mu: Vec::with_capacity(placed.len() * nd),
        obliquity: obliquity.clone(),
        rays: 0,
    };
    for r in results {
        let (p, a, c, b, n) = r?;
        out.positions.extend(p);
        out.areas.extend(a);
        out.coeffs.extend(c);
        out.node_flux.extend(b);
        out.node_mu.extend(n);
    }
    out.rays = (placed.len() * (dirs.dirs.len() + nd / 2)) as u64;
    Ok(out)
}

/// A kd-tree node over samples.
#[derive(Clone, Debug)]
struct Node {
    lo: Vec3,
    hi: Vec3,
    centroid: Vec3,
    area: f32,
    /// Children (internal) or `u32::MAX`.
    left: u32,
    right: u32,
    /// Sample range (leaves).
    first: u32,
    count: u32,
}

/// The samples in a kd-tree with aggregated coefficients.
pub struct ClusterTree {
    /// Coefficients per part and channel ([`Samples::width`]).
    width: usize,
    parts: usize,
    nodes: Vec<Node>,
    /// Area-weighted coefficient sums per node, `[node][k][c]`.
    sums: Vec<f32>,
    /// Samples in tree order.
    positions: Vec<Vec3>,
    weighted: Vec<f32>,
    /// Sample areas in tree order, mm^2.
    areas: Vec<f32>,
}

const LEAF: usize = 4;

/// The near field reaches this many sample spacings from the query point.
pub const NEAR_SPACINGS: f64 = 2.5;

/// The spacing is at most the square root of the surface area over this:
/// on a sphere the near-field disc then spans under a sixth of the radius.
pub const MAX_SPACING_FRACTION: f64 = 40.0;

/// The near field of a query point: samples within `radius` of it.
///
/// Point samples of a kernel as peaked as `R_d` (width `z_r`) at a spacing
/// near `z_r` over- or under-count the peak by several per cent, depending
/// on how the few nearest samples happen to fall (measured: +2 to +7 % on a
/// flat slab at spacing `z_r`). So within `radius` the integral of `R_d` is
/// taken exactly (`integral_0^radius R_d 2 pi r dr`, closed form) and only
/// the *shape* comes from the samples: their `R_d`-weighted mean of the
/// coefficients (a ratio estimator, exact for coefficients that are uniform
/// near the point, as on the slab oracle). Beyond `radius` samples are point
/// evaluations (or clusters).
#[derive(Clone, Copy, Debug)]
pub struct NearField {
    /// Radius, mm.
    pub radius: f64,
    /// `integral_0^radius R_d 2 pi r dr` per channel.
    pub within: [f64; 3],
}

impl NearField {
    /// The near field for samples of spacing `spacing`.
    pub fn new(dipoles: &[Dipole; 3], spacing: f64) -> NearField {
        let radius = NEAR_SPACINGS * spacing;
        NearField { radius, within: std::array::from_fn(|c| dipoles[c].within(radius)) }
    }
}

/// The kernels of a query: the dipole, and for the split kernel the
/// diffuse-incidence dipole with its own near-field integral.
#[derive(Clone, Copy, Debug)]
pub struct Kernels<'a> {
    /// The dipole (the first coefficient set).
    pub dipoles: &'a [Dipole; 3],
    /// The diffuse-incidence dipole and `integral_0^radius R_x 2 pi r dr` (the second set).
    pub diffuse: Option<(&'a [DiffuseDipole; 3], [f64; 3])>,
    /// The near field.
    pub near: NearField,
    /// Per channel, samples at this distance or farther are left out (the
    /// walk kernel's far field); infinite otherwise.
    pub cutoff: [f64; 3],
}

impl Kernels<'_> {
    fn parts(&self) -> usize {
        if self.diffuse.is_some() { 2 } else { 1 }
    }
}

/// Accumulates one query's sum: far samples by point value, near samples
/// into the ratio estimator (per coefficient set).
struct Accumulator<'a> {
    k: Kernels<'a>,
    num: Vec<f64>,
    den: [[f64; 3]; 2],
}

impl<'a> Accumulator<'a> {
    fn new(k: Kernels<'a>, width: usize) -> Self {
        Accumulator { k, num: vec![0.0; width], den: [[0.0; 3]; 2] }
    }

    /// A sample (or cluster, far only) at distance `r` with area-weighted
    /// coefficients `coeffs` (all sets) and area `area`.
    fn add(&mut self, out: &mut [f64], r: f64, coeffs: &[f32], area: f64) {
        let near = r < self.k.near.radius;
        let keep: [f64; 3] = std::array::from_fn(|c| if r < self.k.cutoff[c] { 1.0 } else { 0.0 });
        let per = coeffs.len() / self.k.parts();
        for p in 0..self.k.parts() {
            let rd: [f64; 3] = match (p, self.k.diffuse) {
                (1, Some((x, _))) => {
                    // R_x diverges like 1/r: inside the near field only the weights'
                    // shape matters, so keep them finite at a sample on the point.
                    let r = if near { r.max(0.05 * self.k.near.radius) } else { r };
                    std::array::from_fn(|c| keep[c] * x[c].rd(r))
                }
                _ => std::array::from_fn(|c| keep[c] * self.k.dipoles[c].rd(r)),
            };
            let target = if near {
                for c in 0..3 {
                    self.den[p][c] += rd[c] * area;
                }
                &mut self.num[p * per..(p + 1) * per]
            } else {
                &mut out[p * per..(p + 1) * per]
            };
            for (k, chunk) in coeffs[p * per..(p + 1) * per].chunks_exact(3).enumerate() {
                for c in 0..3 {
                    target[k * 3 + c] += rd[c] * chunk[c] as f64;
                }
            }
        }
    }

    fn finish(&self, out: &mut [f64]) {
        let per = out.len() / self.k.parts();
        for p in 0..self.k.parts() {
            let within = match (p, self.k.diffuse) {
                (1, Some((_, w))) => w,
                _ => self.k.near.within,
            };
            for c in 0..3 {
                if self.den[p][c] > 0.0 {
                    let s = within[c] / self.den[p][c];
                    for k in 0..per / 3 {
                        out[p * per + k * 3 + c] += s * self.num[p * per + k * 3 + c];
                    }
                }
            }
        }
    }
}

impl ClusterTree {
    /// Builds the tree; sample coefficients are weighted by their areas.
    pub fn new(samples: &Samples) -> ClusterTree {
        let nk3 = samples.width() * 3 * samples.parts;
        let mut order: Vec<u32> = (0..samples.positions.len() as u32).collect();
        let mut tree = ClusterTree {
            width: samples.width(),
            parts: samples.parts,
            nodes: vec![],
            sums: vec![],
            positions: vec![],
            weighted: vec![],
            areas: vec![],
        };
        if !order.is_empty() {
            tree.build(samples, &mut order, 0);
        }
        tree.positions = order.iter().map(|&i| samples.positions[i as usize]).collect();
        tree.areas = order.iter().map(|&i| samples.areas[i as usize]).collect();
        tree.weighted = Vec::with_capacity(order.len() * nk3);
        for &i in &order {
            let a = samples.areas[i as usize];
            tree.weighted.extend(samples.coeffs[i as usize * nk3..(i as usize + 1) * nk3].iter().map(|c| c * a));
        }
        tree
    }

    fn build(&mut self, s: &Samples, order: &mut [u32], offset: usize) -> u32 {
        let nk3 = s.width() * 3 * s.parts;
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        let mut centroid = glam::DVec3::ZERO;
        let mut area = 0.0f64;
        let mut sum = vec![0.0f64; nk3];
        for &i in order.iter() {
            let (p, a) = (s.positions[i as usize], s.areas[i as usize] as f64);
            lo = lo.min(p);
            hi = hi.max(p);
            centroid += p.as_dvec3() * a;
            area += a;
            for (o, c) in sum.iter_mut().zip(&s.coeffs[i as usize * nk3..(i as usize + 1) * nk3]) {
                *o += a * *c as f64;
            }
        }
        let id = self.nodes.len() as u32;
        let centroid = if area > 0.0 { (centroid / area).as_vec3() } else { 0.5 * (lo + hi) };
        self.nodes.push(Node {
            lo,
            hi,
            centroid,
            area: area as f32,
            left: u32::MAX,
            right: u32::MAX,
            first: offset as u32,
            count: order.len() as u32,
        });
        self.sums.extend(sum.iter().map(|&x| x as f32));
        if order.len() > LEAF {
            let ext = hi - lo;
            let axis = if ext.x >= ext.y && ext.x >= ext.z {
                0
            } else if ext.y >= ext.z {
                1
            } else {
                2
            };
            let mid = order.len() / 2;
            order.select_nth_unstable_by(mid, |a, b| {
                s.positions[*a as usize][axis].total_cmp(&s.positions[*b as usize][axis])
            });
            let (l, r) = order.split_at_mut(mid);
            let left = self.build(s, l, offset);
            let right = self.build(s, r, offset + mid);
            self.nodes[id as usize].left = left;
            self.nodes[id as usize].right = right;
        }
        id
    }

    /// `sum_i R_d(|x_i - x|) A_i G_i` at `x`, per coefficient and channel
    /// (`out[k * 3 + c]`), with the opening criterion `D^2 < error d^2` for
    /// clusters entirely outside the near field. Returns the number of
    /// kernel evaluations.
    pub fn evaluate(&self, dipoles: &[Dipole; 3], near: NearField, x: Vec3, error: f64, out: &mut [f64]) -> usize {
        self.evaluate_with(Kernels { dipoles, diffuse: None, near, cutoff: [f64::INFINITY; 3] }, x, error, out)
    }

    /// [`ClusterTree::evaluate`] with both kernels of the split kernel
    /// (`out` holds every coefficient set, `[part][k][c]`).
    pub fn evaluate_with(&self, kernels: Kernels, x: Vec3, error: f64, out: &mut [f64]) -> usize {
        assert_eq!(kernels.parts(), self.parts, "one kernel per coefficient set");
        let near = kernels.near;
        let nk3 = self.width * 3 * self.parts;
        out[..nk3].iter_mut().for_each(|o| *o = 0.0);
        if self.nodes.is_empty() {
            return 0;
        }
        let mut acc = Accumulator::new(kernels, nk3);
        let mut evals = 0;
        let mut stack = vec![0u32];
        let r2 = near.radius * near.radius;
        let cut_max = kernels.cutoff.iter().copied().fold(0.0, f64::max);
        while let Some(n) = stack.pop() {
            let node = &self.nodes[n as usize];
            let leaf = node.left == u32::MAX;
            let d2 = (node.centroid - x).length_squared() as f64;
            let diag2 = (node.hi - node.lo).length_squared() as f64;
            let gap = (node.lo - x).max(x - node.hi).max(Vec3::ZERO).length_squared() as f64;
            if gap >= cut_max * cut_max {
                // Entirely beyond every channel's cutoff.
                continue;
            }
            let far2 = (node.lo - x).abs().max((node.hi - x).abs()).length_squared() as f64;
            // A cluster must lie wholly inside or wholly beyond each channel's cutoff.
            let inside_cut = kernels.cutoff.iter().all(|&c| c.is_infinite() || far2 < c * c || gap >= c * c);
            if gap >= r2 && diag2 < error * d2 && inside_cut {
                acc.add(out, d2.sqrt(), &self.sums[n as usize * nk3..(n as usize + 1) * nk3], node.area as f64);
                evals += 1;
            } else if leaf {
                for i in node.first as usize..(node.first + node.count) as usize {
                    let r = (self.positions[i] - x).length() as f64;
                    acc.add(out, r, &self.weighted[i * nk3..(i + 1) * nk3], self.areas[i] as f64);
                    evals += 1;
                }
            } else {
                stack.push(node.left);
                stack.push(node.right);
            }
        }
        acc.finish(out);
        evals
    }
}

/// The brute-force sum `sum_i R_d(|x_i - x|) A_i G_i` over all samples,
/// with the same near field as [`ClusterTree::evaluate`].
pub fn brute_force(samples: &Samples, dipoles: &[Dipole; 3], near: NearField, x: Vec3) -> Vec<f64> {
    brute_force_with(samples, Kernels { dipoles, diffuse: None, near, cutoff: [f64::INFINITY; 3] }, x)
}

/// [`brute_force`] with both kernels of the split kernel.
pub fn brute_force_with(samples: &Samples, kernels: Kernels, x: Vec3) -> Vec<f64> {
    assert_eq!(kernels.parts(), samples.parts, "one kernel per coefficient set");
    let nk3 = samples.width() * 3 * samples.parts;
    let mut out = vec![0.0; nk3];
    let mut acc = Accumulator::new(kernels, nk3);
    let mut weighted = vec![0f32; nk3];
    for (i, p) in samples.positions.iter().enumerate() {
        let r = (*p - x).length() as f64;
        let a = samples.areas[i];
        for (w, c) in weighted.iter_mut().zip(&samples.coeffs[i * nk3..(i + 1) * nk3]) {
            *w = c * a;
        }
        acc.add(&mut out, r, &weighted, a as f64);
    }
    acc.finish(&mut out);
    out
}

/// The result: `L_c` SH coefficients per vertex.
#[derive(Clone, Debug)]
pub struct CoreRadiance {
    /// SH bands.
    pub bands: usize,
    /// `coeffs[(vertex * bands^2 + k) * 3 + c]`, 1/sr per unit `E_perp`,
    /// object-frame light directions; the interreflection series included.
    pub coeffs: Vec<f32>,
    /// Side of the direction table (0: none).
    pub directions: usize,
    /// `table[(vertex * directions^2 + j) * 3 + c]`: `L_c` at the table's
    /// node `j` ([`crate::core::table`]), the same units and series.
    pub table: Vec<f32>,
    /// Samples used.
    pub samples: usize,
    /// Sample spacing used, mm.
    pub spacing_mm: f64,
    /// Shadow rays cast.
    pub rays: u64,
    /// Kernel evaluations per vertex, on average.
    pub evals_per_vertex: f64,
    /// What the walks measured (the walk kernel only).
    pub walk: Option<crate::core::walk::WalkStats>,
}

/// The spacing a computation uses: the setting, or the core's smallest
/// `z_r` capped at `sqrt(area) / MAX_SPACING_FRACTION`; then raised until
/// the sample count fits `max_samples`.
pub fn spacing(mesh: &Mesh, dipoles: &[Dipole; 3], settings: &CoreSettings) -> f64 {
    let zr = dipoles.iter().filter(|d| d.active()).map(|d| d.z_r).fold(f64::INFINITY, f64::min);
    let area: f64 = mesh
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.positions[i as usize].as_dvec3());
            0.5 * (b - a).cross(c - a).length()
        })
        .sum();
    // The near field takes the plane's integral of R_d over a disc of
    // NEAR_SPACINGS spacings around each vertex; the disc must be small
    // beside the object, or a core whose z_r is comparable with the object
    // (or far larger: a nearly transparent core) is credited with light
    // from surface that is not there. So the default spacing is capped by
    // the object's size; a spacing set explicitly is taken as it is, and a
    // sample count limit still wins.
    let cap = area.sqrt() / MAX_SPACING_FRACTION;
    let mut s = settings.spacing_mm.unwrap_or(if zr.is_finite() { zr.min(cap) } else { cap });
    let min = (area / settings.max_samples as f64).sqrt();
    if s < min {
        s = min;
    }
    s
}

/// The per-texel interreflection factor `1 / (1 - R_d,tot <f_back>)` of a
/// material over a core (`[texel][c]`).
pub fn series_factors(
    tables: &Tables,
    core: &HomogeneousCore,
    series: Series,
    kernel: CoreKernel,
) -> Result<Vec<[f64; 3]>, CoreError> {
    let nt = tables.texels();
    if series == Series::None {
        return Ok(vec![[1.0; 3]; nt]);
    }
    let tile = tables.tile_mm;
    // The footprint kernel needs little of the far field: beyond a few tiles
    // it is uniform over the tile anyway.
    let slab = SlabCore::new(core, tables.settings.texels, tile, 1e-2, 8.0 * tile[0].hypot(tile[1]))?;
    let back: Vec<[f64; 3]> = (0..nt).map(|t| std::array::from_fn(|c| tables.f_back[t * 3 + c] as f64)).collect();
    // Bounced light arrives diffuse: under the split kernel its footprint and
    // total are the diffuse-incidence dipole's.
    let avg = slab.footprint_back_with(&back, kernel);
    let tot = slab.total_bounced(kernel);
    Ok(avg.iter().map(|b| std::array::from_fn(|c| 1.0 / (1.0 - (tot[c] * b[c]).clamp(0.0, 0.999_999)))).collect())
}

/// Everything `L_c` needs before the per-vertex sums: the projected samples
/// in their tree, the near field and the interreflection factors.
pub struct Prepared {
    /// The projected samples.
    pub samples: Samples,
    /// The samples in a tree.
    pub tree: ClusterTree,
    /// The near field.
    pub near: NearField,
    /// The dipoles.
    pub dipoles: [Dipole; 3],
    /// The diffuse-incidence dipoles and their near-field integrals (split kernel).
    pub diffuse: Option<([DiffuseDipole; 3], [f64; 3])>,
    /// Interreflection factor per texel.
    pub factors: Vec<[f64; 3]>,
    /// Sample spacing, mm.
    pub spacing_mm: f64,
    /// Per channel, the dipole sum's cutoff radius, mm (the walk kernel's
    /// split radius; infinite for the other kernels).
    pub cutoff: [f64; 3],
    /// Whether the far field is walked (the walk kernel on a closed mesh).
    pub walks: bool,
}

/// Places and projects the samples and builds the tree (`progress` gets the fraction).
pub fn prepare(
    mesh: &Mesh,
    bvh: &Bvh,
    tables: &Tables,
    core: &HomogeneousCore,
    settings: &CoreSettings,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<Prepared, CoreError> {
    settings.validate()?;
    if mesh.positions.is_empty() || mesh.triangles.is_empty() {
        return Err(CoreError::Mesh("no triangles".into()));
    }
    let dipoles = Dipole::for_core(core)?;
    let spacing = spacing(mesh, &dipoles, settings);
    let obliquity = match settings.kernel {
        CoreKernel::Classical => Obliquity::none(),
        CoreKernel::Split | CoreKernel::Walk => Obliquity::new(&dipoles),
    };
    let samples = project(mesh, bvh, tables, settings, spacing, obliquity, progress, cancel)?;
    let tree = ClusterTree::new(&samples);
    let near = NearField::new(&dipoles, spacing);
    let diffuse = matches!(settings.kernel, CoreKernel::Split | CoreKernel::Walk).then(|| {
        let x = dipoles.map(DiffuseDipole::new);
        let within = std::array::from_fn(|c| x[c].within(near.radius));
        (x, within)
    });
    // Walks need a closed domain: an open mesh (a patch standing for a
    // half-space) keeps the split kernel throughout, and says so.
    let walks = settings.kernel == CoreKernel::Walk && mesh.topology().is_watertight();
    let (cutoff, factors) = if walks {
        let radii = crate::core::walk::far_radii(&dipoles, core, settings.far_radius, spacing, mesh.surface_area_mm2());
        let factors = match settings.series {
            Series::None => vec![[1.0; 3]; tables.texels()],
            _ => crate::core::walk::near_series(tables, core, &radii)?,
        };
        (radii, factors)
    } else {
        let kernel = if settings.kernel == CoreKernel::Walk { CoreKernel::Split } else { settings.kernel };
        ([f64::INFINITY; 3], series_factors(tables, core, settings.series, kernel)?)
    };
    Ok(Prepared { near, diffuse, factors, samples, tree, dipoles, spacing_mm: spacing, cutoff, walks })
}

impl Prepared {
    /// `L_c` coefficients of the vertices `vertices` (`[i][k][c]`, the SH's
    /// then the table's, [`Samples::width`] a vertex) with the
    /// opening criterion `error`, and the kernel evaluations spent; `error`
    /// = 0 with `brute` set sums every sample without the tree (the reference).
    pub fn evaluate(
        &self,
        mesh: &Mesh,
        tables: &Tables,
        vertices: &[usize],
        error: f64,
        brute: bool,
        progress: &(dyn Fn(f64) + Sync),
        cancel: &AtomicBool,
    ) -> Result<(Vec<f32>, usize), CoreError> {
        let nk3 = self.samples.width() * 3;
        let width = nk3 * self.samples.parts;
        let kernels = Kernels {
            dipoles: &self.dipoles,
            diffuse: self.diffuse.as_ref().map(|(x, w)| (x, *w)),
            near: self.near,
            cutoff: self.cutoff,
        };
        let done = AtomicUsize::new(0);
        let evals = AtomicUsize::new(0);
        let mut coeffs = vec![0f32; vertices.len() * nk3];
        const CHUNK: usize = 256;
        coeffs.par_chunks_mut(nk3 * CHUNK).enumerate().try_for_each(|(chunk, out)| {
            if cancel.load(Ordering::Relaxed) {
                return Err(CoreError::Cancelled);
            }
            let mut acc = vec![0.0; width];
            let mut e = 0;
            for (i, o) in out.chunks_exact_mut(nk3).enumerate() {
                let v = vertices[chunk * CHUNK + i];
                let x = mesh.positions[v];
                if brute {
                    acc = brute_force_with(&self.samples, kernels, x);
                    e += self.samples.positions.len();
                } else {
                    e += self.tree.evaluate_with(kernels, x, error, &mut acc);
                }
                let f = self.factors[texel_of(mesh.uv_mm[v], tables.tile_mm, tables.settings.texels)];
                for (k, o) in o.iter_mut().enumerate() {
                    let sum: f64 = (0..self.samples.parts).map(|p| acc[p * nk3 + k]).sum();
                    *o = (sum * f[k % 3] / PI) as f32;
                }
            }
            evals.fetch_add(e, Ordering::Relaxed);
            let n = done.fetch_add(out.len() / nk3, Ordering::Relaxed) + out.len() / nk3;
            progress(n as f64 / vertices.len().max(1) as f64);
            Ok(())
        })?;
        Ok((coeffs, evals.load(Ordering::Relaxed)))
    }
}

/// `L_c` for every vertex of `mesh` (module doc). `progress` receives the
/// fraction done (projection first, then the convolution, then the walks).
pub fn compute(
    mesh: &Mesh,
    bvh: &Bvh,
    tables: &Tables,
    core: &HomogeneousCore,
    settings: &CoreSettings,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<CoreRadiance, CoreError> {
    let walk = settings.kernel == CoreKernel::Walk;
    let (pp, pe) = if walk { (0.3, 0.1) } else { (0.6, 0.4) };
    let p = prepare(mesh, bvh, tables, core, settings, &|f| progress(pp * f), cancel)?;
    let all: Vec<usize> = (0..mesh.positions.len()).collect();
    let (joint, evals) = p.evaluate(mesh, tables, &all, settings.error, false, &|f| progress(pp + pe * f), cancel)?;
    let nb = settings.bands * settings.bands;
    let nd = p.samples.nodes;
    let (mut coeffs, mut table) = split_table(&joint, nb, nd);
    let mut stats = walk.then(|| crate::core::walk::WalkStats { open_mesh: true, ..Default::default() });
    if p.walks {
        let depth = tables.shell_depth_mm.unwrap_or(0.0);
        let inset = crate::core::walk::Inset::new(mesh, bvh, depth);
        let placed = place_samples(mesh, p.spacing_mm, settings.seed);
        let input = crate::core::walk::WalkInput {
            mesh,
            bvh,
            tables,
            core,
            samples: &p.samples,
            placed: &placed,
            spacing: p.spacing_mm,
            radii: p.cutoff,
            walks: settings.walks,
            sub_directions: settings.sub_directions,
            seed: settings.seed,
        };
        let far = crate::core::walk::far_field(&input, &inset, &|f| progress(pp + pe + (1.0 - pp - pe) * f), cancel)?;
        let mut rel: [Vec<f64>; 3] = Default::default();
        let mut share = [0.0f64; 3];
        for v in 0..mesh.positions.len() {
            let f = p.factors[texel_of(mesh.uv_mm[v], tables.tile_mm, tables.settings.texels)];
            for k in 0..nb {
                for c in 0..3 {
                    let i = (v * nb + k) * 3 + c;
                    coeffs[i] = (coeffs[i] as f64 + f[c] * far.density[i] / PI) as f32;
                }
            }
            for j in 0..nd {
                for c in 0..3 {
                    let i = (v * nd + j) * 3 + c;
                    table[i] = (table[i] as f64 + f[c] * far.table[i] / PI) as f32;
                }
            }
            for c in 0..3 {
                let dc = coeffs[v * nb * 3 + c] as f64;
                if dc > 0.0 {
                    rel[c].push(f[c] * far.dc_se[v][c] / PI / dc);
                    share[c] += f[c] * far.density[v * nb * 3 + c] / PI / dc;
                }
            }
        }
        let mut s = far.stats;
        s.shell_depth_mm = depth;
        for c in 0..3 {
            let n = rel[c].len();
            if n > 0 {
                rel[c].sort_by(f64::total_cmp);
                s.noise_median[c] = rel[c][n / 2];
                s.noise_p90[c] = rel[c][(n * 9 / 10).min(n - 1)];
                s.far_share[c] = share[c] / n as f64;
            }
        }
        stats = Some(s);
    }
    Ok(CoreRadiance {
        bands: settings.bands,
        coeffs,
        directions: settings.directions,
        table,
        samples: p.samples.positions.len(),
        spacing_mm: p.spacing_mm,
        rays: p.samples.rays,
        evals_per_vertex: evals as f64 / all.len() as f64,
        walk: stats,
    })
}

/// Splits per-vertex joint coefficients (`[v][width][c]`, the SH's then
/// the table's) into the SH (`[v][k][c]`) and the table (`[v][j][c]`).
pub fn split_table(joint: &[f32], nb: usize, nd: usize) -> (Vec<f32>, Vec<f32>) {
    let w = (nb + nd) * 3;
    let nv = joint.len() / w.max(1);
    let (mut sh, mut table) = (Vec::with_capacity(nv * nb * 3), Vec::with_capacity(nv * nd * 3));
    for v in joint.chunks_exact(w) {
        sh.extend_from_slice(&v[..nb * 3]);
        table.extend_from_slice(&v[nb * 3..]);
    }
    (sh, table)
}

/// `L_c(x, w_l)` evaluated directly (no SH) for a world light direction, by
/// the brute-force sum over `samples` placed as [`compute`] places them and
/// the same near field: the reference for the SH representation (paper
/// Fig. 5). Returns RGB.
pub fn direct(
    mesh: &Mesh,
    bvh: &Bvh,
    tables: &Tables,
    dipoles: &[Dipole; 3],
    near: NearField,
    placed: &[(u32, f32, f32, f32)],
    x: Vec3,
    w_l: Vec3,
) -> [f64; 3] {
    let h = Hemisphere::new(tables.settings.light_n);
    let nt = tables.texels();
    let f_irra = filtered_irradiance(tables, near.radius / NEAR_SPACINGS);
    let eps = ray_epsilon(mesh);
    let mut out = [0.0; 3];
    let mut acc = Accumulator::new(Kernels { dipoles, diffuse: None, near, cutoff: [f64::INFINITY; 3] }, 3);
    for &(tri, b1, b2, area) in placed {
        let s = surface_point(mesh, tri as usize, b1, b2, tables.tile_mm, tables.settings.texels);
        let local = s.to_local(w_l);
        let mut f = [0f32; 3];
        if local.z > 0.0 && visible(bvh, &s, w_l, eps) {
            for (l, w) in h.lookup(local.as_dvec3(), Edge::Zero) {
                for c in 0..3 {
                    f[c] += (w * f_irra[(l * nt + s.texel) * 3 + c] as f64) as f32 * area;
                }
            }
        }
        acc.add(&mut out, (s.p - x).length() as f64, &f, area as f64);
    }
    acc.finish(&mut out);
    out.map(|v| v / PI)
}

/// Evaluates SH coefficients `[k][c]` at a direction (RGB).
pub fn eval_rgb(bands: usize, coeffs: &[f32], w: DVec3) -> [f64; 3] {
    let y = sh::eval_vec(bands, w).unwrap_or_default();
    let mut out = [0.0; 3];
    for (k, y) in y.iter().enumerate() {
        for c in 0..3 {
            out[c] += y * coeffs[k * 3 + c] as f64;
        }
    }
    out
}
