//! Core transport in the object's own shape: the far field of `L_c` by
//! random walks in the core's own domain (PHYSICS.md, "Core transport in the
//! object's own shape").
//!
//! The core is the mesh inset by the shell depth `d = nz h` along the vertex
//! normals ([`Inset`]). Its boundary is the shell as tabulated: light enters
//! with `f_irra` (the unscattered part continues along the light's direction,
//! the scattered part enters with a cosine distribution; a leg that crosses
//! the core without a collision in it is not counted, as `f_core` renders
//! diffuse light only and the dipole counts none either), light that reaches
//! the boundary from inside is tallied there, and the shell sends the
//! fraction `f_back` of it back in, re-emitted with a cosine distribution.
//!
//! Per vertex and channel, `L_c = F (D_near + W_far) / pi`:
//! - `D_near`: the split kernel's dipole sum over the samples within `R_c`
//!   of the vertex (the planar dipole is accurate where the surface is
//!   locally flat);
//! - `W_far`: the walks. A walk is a chain of legs, each from a boundary
//!   point (the light's entry, or a re-emission) to the next crossing; a
//!   crossing is tallied when it lies farther than `R_c` from its leg's
//!   start, and every walk continues through every crossing with
//!   probability `f_back`. The tallies are turned into a flux density on the
//!   outer surface by a kernel density estimate (Epanechnikov, over
//!   the tallies and samples whose normals face the vertex's side; the far
//!   field is smooth on the scale of the diffusion length), with the
//!   samples' areas under the same kernel as the denominator;
//! - `F = 1 / (1 - R_x(< R_c) <f_back>)`: the shell-core series restricted to
//!   bounces whose next leg ends within `R_c` (`R_x` the diffuse-incidence
//!   dipole, `<f_back>` its footprint average); longer legs are walked.
//!
//! `R_c = clamp(far_radius / sigma_tr,c, near radius, sqrt(area) / 8)`;
//! the kernel density radius is `max(KDE_WIDTH R_c, spacing)`. A channel
//! that does not scatter, or one too dense to walk
//! ([`MAX_DIFFUSION_EVENTS`]), is not walked: its dipole sum covers every
//! distance.
//! Walks are split evenly over the channels, and within a channel over the
//! two parts of `f_irra` in proportion to their flux; each picks its entry
//! sample by stratified sampling of the sample fluxes. Each walk's random
//! stream is keyed by `(seed, walk)`, and tallies are merged in walk order,
//! so the result does not depend on the thread count.
//!
//! An open mesh (a patch standing for a half-space) bounds no domain, so
//! there the split kernel answers everything and [`WalkStats::open_mesh`]
//! says so. Where the body is thinner than `2d` (along the inward
//! normal), the inset would fold: the depth there is clamped to `0.4` of
//! the thickness and the vertex counted as thin in [`WalkStats`].

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dipole::{DiffuseDipole, Dipole};
use super::radiance::{
    CoreError, NEAR_SPACINGS, ProjectionDirections, Samples, filtered_field, ray_epsilon, surface_point, visible,
};
use crate::geom::bvh::Bvh;
use crate::mesh::Mesh;
use crate::phase::sample_hg;
use crate::sampling::{Stream, cosine_hemisphere};
use crate::scene::HomogeneousCore;
use crate::sh;
use crate::transport::material::Tables;

/// Fraction of the local thickness the inset may take where the body is thin.
pub const THIN_INSET: f64 = 0.4;

/// Largest scattering events of one walk (a walk in a nearly white core far
/// from any boundary is cut here).
pub const MAX_EVENTS: u32 = 20_000;

/// The kernel density radius over the split radius (module doc).
pub const KDE_WIDTH: f64 = 1.0;

/// A channel is walked only if diffusing across its split radius takes at
/// most this many scattering events (`R_c^2 sigma_t' sigma_t`): a core
/// hundreds of mean free paths across the split radius is deep in the
/// diffusion regime, where the dipole is what walks would converge to at a
/// cost they cannot pay.
pub const MAX_DIFFUSION_EVENTS: f64 = 1e4;

/// What the walks measured.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WalkStats {
    /// Walks traced.
    pub walks: u64,
    /// Crossings tallied (far legs).
    pub tallies: u64,
    /// Scattering events, on average per walk.
    pub events_per_walk: f64,
    /// Shell depth the core was inset by, mm (0 when the material does not
    /// record it: the core then starts at the outer surface).
    pub shell_depth_mm: f64,
    /// Fraction of vertices where the body is thinner than twice the shell
    /// depth (the layered model does not hold there; the inset is clamped).
    pub thin_fraction: f64,
    /// Near/far split radius per channel, mm (0: the channel is not walked,
    /// its dipole sum covers every distance; [`far_radii`]).
    pub far_radius_mm: [f64; 3],
    /// Relative standard error of the DC term of `L_c` from the walks:
    /// median over vertices, per channel.
    pub noise_median: [f64; 3],
    /// The same, 90th percentile over vertices.
    pub noise_p90: [f64; 3],
    /// Share of the DC term of `L_c` that the walks carry, mean over vertices.
    pub far_share: [f64; 3],
    /// Flux the walks started with, DC SH coefficient per channel (per unit
    /// `E_perp`; mm^2).
    pub injected_flux: [f64; 3],
    /// Flux they tallied, the same measure (with a white core, no `f_back`
    /// and a zero split radius, equal to the injected flux).
    pub tallied_flux: [f64; 3],
    /// The mesh is open (not watertight), so it bounds no domain to walk
    /// in: the split kernel answered all of the core (no walks).
    #[serde(default)]
    pub open_mesh: bool,
}

/// The core's domain: the mesh inset by the shell depth.
pub struct Inset {
    /// Inset vertex positions, mm.
    pub positions: Vec<Vec3>,
    /// The inset triangles (the mesh's own indices) in a BVH.
    pub bvh: Bvh,
    /// Whether each vertex is thin (body thinner than twice the depth).
    pub thin: Vec<bool>,
}

impl Inset {
    /// The mesh inset by `depth` mm along its vertex normals.
    pub fn new(mesh: &Mesh, bvh: &Bvh, depth: f64) -> Inset {
        let eps = ray_epsilon(mesh);
        let (positions, thin): (Vec<Vec3>, Vec<bool>) = mesh
            .positions
            .par_iter()
            .zip(&mesh.normals)
            .map(|(&p, &n)| {
                let n = n.try_normalize().unwrap_or(Vec3::Z);
                if depth <= 0.0 {
                    return (p, false);
                }
                let t = bvh.intersect(p - n * eps, -n, eps, f32::INFINITY).map(|h| h.t as f64).unwrap_or(f64::INFINITY);
                let d = depth.min(THIN_INSET * t);
                (p - n * d as f32, t < 2.0 * depth)
            })
            .unzip();
        let bvh = Bvh::new(&positions, &mesh.triangles);
        Inset { positions, bvh, thin }
    }

    /// The inset point of triangle `tri` at barycentrics `(b1, b2)`.
    pub fn point(&self, mesh: &Mesh, tri: usize, b1: f32, b2: f32) -> Vec3 {
        let [i0, i1, i2] = mesh.triangles[tri].map(|i| i as usize);
        self.positions[i0] * (1.0 - b1 - b2) + self.positions[i1] * b1 + self.positions[i2] * b2
    }
}

/// Outer point and unit normal of triangle `tri` at barycentrics `(b1, b2)`.
fn outer(mesh: &Mesh, tri: usize, b1: f32, b2: f32) -> (Vec3, Vec3) {
    let [i0, i1, i2] = mesh.triangles[tri].map(|i| i as usize);
    let b0 = 1.0 - b1 - b2;
    let p = mesh.positions[i0] * b0 + mesh.positions[i1] * b1 + mesh.positions[i2] * b2;
    let n = mesh.normals[i0] * b0 + mesh.normals[i1] * b1 + mesh.normals[i2] * b2;
    let g = (mesh.positions[i1] - mesh.positions[i0]).cross(mesh.positions[i2] - mesh.positions[i0]);
    (p, n.try_normalize().or(g.try_normalize()).unwrap_or(Vec3::Z))
}

/// The split radius per channel (module doc); infinite for a channel that
/// is not walked: one that does not scatter, or one too dense to walk
/// ([`MAX_DIFFUSION_EVENTS`]), whose dipole sum then covers every distance.
pub fn far_radii(dipoles: &[Dipole; 3], core: &HomogeneousCore, far_radius: f64, spacing: f64, area: f64) -> [f64; 3] {
    let lo = NEAR_SPACINGS * spacing;
    let hi = (area.sqrt() / 8.0).max(lo);
    let sigma_t = core.sigma_t();
    std::array::from_fn(|c| {
        let d = &dipoles[c];
        if !d.active() {
            return f64::INFINITY;
        }
        let r = if d.sigma_tr > 0.0 { far_radius / d.sigma_tr } else { f64::INFINITY };
        let r = r.clamp(lo, hi);
        if r * r * sigma_t[c] / d.z_r > MAX_DIFFUSION_EVENTS { f64::INFINITY } else { r }
    })
}

/// The series factor of the walk kernel per texel: `1 / (1 - R_x(< R_c) <f_back>)`.
pub fn near_series(tables: &Tables, core: &HomogeneousCore, radii: &[f64; 3]) -> Result<Vec<[f64; 3]>, CoreError> {
    let tile = tables.tile_mm;
    let slab = super::slab::SlabCore::new(core, tables.settings.texels, tile, 1e-2, 8.0 * tile[0].hypot(tile[1]))?;
    let back: Vec<[f64; 3]> =
        (0..tables.texels()).map(|t| std::array::from_fn(|c| tables.f_back[t * 3 + c] as f64)).collect();
    let avg = slab.footprint_back_with(&back, super::slab::CoreKernel::Split);
    let x = DiffuseDipole::for_core(core)?;
    let within: [f64; 3] =
        std::array::from_fn(|c| if radii[c].is_finite() { x[c].within(radii[c]) } else { x[c].total() });
    Ok(avg.iter().map(|b| std::array::from_fn(|c| 1.0 / (1.0 - (within[c] * b[c]).clamp(0.0, 0.999_999)))).collect())
}

/// One tallied crossing.
struct Tally {
    /// Outer point, mm.
    p: Vec3,
    /// Outer unit normal.
    n: Vec3,
    /// Flux per SH coefficient (`bands^2`), one channel.
    w: Vec<f32>,
    /// The entry sample and its part, for the direction table.
    src: u32,
    part: u8,
    /// The table nodes the tally credits and their weights: it adds
    /// `weight G_j` at node `j` (`G_j` = `f V` at the node); node
    /// `u16::MAX` first: every node, with the first weight.
    credit: [(u16, f32); 4],
}

/// Everything the walks read.
pub struct WalkInput<'a> {
    /// The mesh.
    pub mesh: &'a Mesh,
    /// Its BVH (shadow rays of the unscattered part).
    pub bvh: &'a Bvh,
    /// The material.
    pub tables: &'a Tables,
    /// The core medium.
    pub core: &'a HomogeneousCore,
    /// The projected samples (two parts: unscattered, scattered).
    pub samples: &'a Samples,
    /// Their placement `(triangle, b1, b2, area)`, in sample order.
    pub placed: &'a [(u32, f32, f32, f32)],
    /// Sample spacing, mm.
    pub spacing: f64,
    /// Split radius per channel, mm.
    pub radii: [f64; 3],
    /// Walks in all.
    pub walks: u64,
    /// Sub-directions per light cell (as the projection).
    pub sub_directions: usize,
    /// Seed.
    pub seed: u64,
}

/// The walks' far field per vertex: `W_far[v][k][c]` (flux density per unit
/// `E_perp`, the units of the dipole sum), the same at the direction
/// table's nodes, its DC standard error `[v][c]`, and the statistics.
///
/// The table's far field: a walk carries the flux that entered at its
/// sample, and the transport from there to a vertex does not depend on
/// the light direction except through the unscattered light's first leg,
/// which runs along the light. So a tally of the scattered part credits
/// every node `j` with its sample's own `G_j = f_irra V` at `j` times the
/// transport its walk measured; a tally of the unscattered part credits
/// the four nodes around its walk's light direction `w`, by their bilinear
/// hat weights `h_j(w)` over the sample's flux credited the same way
/// ([`Samples::node_flux`], `Phi_j`): `h_j(w) G_j / Phi_j` times its
/// transport, whose expectation is `G_j` times the transport averaged over
/// the light directions within a cell of node `j`. The first leg's
/// direction, towards the terminator or away from it, stays with the node
/// it belongs to.
pub struct FarField {
    /// `[vertex][k][c]`.
    pub density: Vec<f64>,
    /// `[vertex][node][c]`.
    pub table: Vec<f64>,
    /// Standard error of the DC term, `[vertex][c]`.
    pub dc_se: Vec<[f64; 3]>,
    /// Statistics (noise and shares are filled in by the caller).
    pub stats: WalkStats,
}

/// Traces the walks and estimates their far field at every vertex.
pub fn far_field(
    input: &WalkInput,
    inset: &Inset,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<FarField, CoreError> {
    let WalkInput { mesh, bvh, tables, core, samples, placed, spacing, radii, walks, .. } = *input;
    let bands = samples.bands;
    let nb = bands * bands;
    let width = samples.width();
    let nd = samples.nodes;
    let table = super::table::OctaTable::new((nd as f64).sqrt().round() as usize);
    let parts = samples.parts;
    assert_eq!(placed.len(), samples.positions.len(), "one placement per sample");
    let y00 = 0.5 / PI.sqrt();
    let nt = tables.texels();
    let sigma_t = core.sigma_t();
    let albedo = core.albedo();
    let g = core.g as f64;
    let eps = ray_epsilon(mesh);
    let (lo, hi) = inset.bvh.bounds().unwrap_or((Vec3::ZERO, Vec3::ZERO));
    let (lo, hi) = (lo - Vec3::splat(1.0), hi + Vec3::splat(1.0));

    // The unscattered field, for the direction each of its walks starts along.
    let direct_field = match &tables.f_irra_direct {
        Some(d) if parts == 2 => Some(filtered_field(tables, d, spacing)),
        _ => None,
    };
    let dirs = ProjectionDirections::new(tables.settings.light_n, input.sub_directions);

    // Sources per (channel, part): cumulative sample flux.
    let coeff = |s: usize, p: usize, k: usize, c: usize| samples.coeffs[((s * parts + p) * width + k) * 3 + c] as f64;
    struct Source {
        c: usize,
        p: usize,
        cdf: Vec<f64>,
        total: f64,
        walks: u64,
        first: u64,
    }
    let mut sources = Vec::new();
    let mut injected = [0.0f64; 3];
    let per_channel = walks / 3;
    let mut first = 0u64;
    for c in 0..3 {
        let flux: Vec<Vec<f64>> = (0..parts)
            .map(|p| (0..placed.len()).map(|s| samples.areas[s] as f64 * coeff(s, p, 0, c).max(0.0) / y00).collect())
            .collect();
        let totals: Vec<f64> = flux.iter().map(|f| f.iter().sum()).collect();
        let all: f64 = totals.iter().sum();
        if !(all > 0.0) || sigma_t[c] <= 0.0 || !radii[c].is_finite() {
            continue;
        }
        for (p, f) in flux.into_iter().enumerate() {
            let n = ((per_channel as f64 * totals[p] / all).round() as u64).max(if totals[p] > 0.0 { 1 } else { 0 });
            if n == 0 {
                continue;
            }
            let mut acc = 0.0;
            let cdf: Vec<f64> = f
                .iter()
                .map(|x| {
                    acc += x;
                    acc
                })
                .collect();
            sources.push(Source { c, p, cdf, total: totals[p], walks: n, first });
            injected[c] += totals[p] * y00;
            first += n;
        }
    }
    let all_walks = first;

    let done = AtomicUsize::new(0);
    const CHUNK: u64 = 2048;
    let chunks: Vec<(usize, u64, u64)> = sources
        .iter()
        .enumerate()
        .flat_map(|(i, s)| (0..s.walks.div_ceil(CHUNK)).map(move |k| (i, k * CHUNK, ((k + 1) * CHUNK).min(s.walks))))
        .collect();
    let results: Vec<Result<(Vec<Tally>, u64), CoreError>> = chunks
        .par_iter()
        .map(|&(si, a, b)| {
            if cancel.load(Ordering::Relaxed) {
                return Err(CoreError::Cancelled);
            }
            let src = &sources[si];
            let c = src.c;
            let mut out = Vec::new();
            let mut events = 0u64;
            let mut y = vec![0.0; nb];
            let mut f = vec![0.0f64; dirs.dirs.len()];
            for j in a..b {
                let mut rng = Stream::new(input.seed, 0x5741_4C4B, src.first + j);
                // Stratified pick of the entry sample.
                let u = (j as f64 + rng.next()) / src.walks as f64 * src.total;
                let s = src.cdf.partition_point(|&x| x <= u).min(placed.len() - 1);
                let (tri, b1, b2, area) = placed[s];
                let i_s = area as f64 * coeff(s, src.p, 0, c).max(0.0) / y00;
                if !(i_s > 0.0) {
                    continue;
                }
                let scale = src.total / (src.walks as f64 * i_s);
                let x = surface_point(mesh, tri as usize, b1, b2, tables.tile_mm, tables.settings.texels);
                let n_in = -x.frame[2];
                let mut w = vec![0f32; nb];
                let mut credit = [(u16::MAX, (scale * area as f64) as f32), (0, 0.0), (0, 0.0), (0, 0.0)];
                let mut dir;
                // Whether the leg has scattered in the core: light that
                // crosses the core without a collision is ballistic
                // transmission, which f_core (diffuse light from below) cannot
                // render and the dipole never counts; the walk ends there.
                let mut diffuse = false;
                match (&direct_field, src.p) {
                    (Some(field), 0) => {
                        // The unscattered part: a light direction with probability
                        // proportional to its unshadowed flux, then its shadow ray.
                        for (d, f) in f.iter_mut().enumerate() {
                            *f = dirs.weights[d]
                                * dirs.lookups[d]
                                    .iter()
                                    .map(|&(l, wt)| wt * field[(l * nt + x.texel) * 3 + c] as f64)
                                    .sum::<f64>();
                        }
                        let total: f64 = f.iter().sum();
                        if !(total > 0.0) {
                            continue;
                        }
                        let mut u = rng.next() * total;
                        let mut d = f.len() - 1;
                        for (k, v) in f.iter().enumerate() {
                            if u < *v {
                                d = k;
                                break;
                            }
                            u -= v;
                        }
                        let wl = x.to_world(dirs.dirs[d]);
                        if !visible(bvh, &x, wl, eps) {
                            continue;
                        }
                        sh::eval(bands, wl.as_dvec3(), &mut y).map_err(|e| CoreError::Mesh(e.to_string()))?;
                        for k in 0..nb {
                            w[k] = (scale * area as f64 * total * y[k]) as f32;
                        }
                        if nd > 0 {
                            let taps = table.taps(wl.as_dvec3());
                            for (o, t) in credit.iter_mut().zip(taps) {
                                let phi = samples.node_flux[(s * nd + t.node) * 3 + c] as f64;
                                let w = if phi > 0.0 { scale * area as f64 * total * t.weight / phi } else { 0.0 };
                                *o = (t.node as u16, w as f32);
                            }
                        }
                        dir = -wl.as_dvec3();
                    }
                    _ => {
                        for k in 0..nb {
                            w[k] = (scale * area as f64 * coeff(s, src.p, k, c)) as f32;
                        }
                        dir = cosine_about(n_in.as_dvec3(), rng.next2());
                    }
                }
                let mut leg_start = x.p;
                let mut pos = inset.point(mesh, tri as usize, b1, b2).as_dvec3() + n_in.as_dvec3() * eps as f64;
                let mut n_events = 0u32;
                loop {
                    let t = -(1.0 - rng.next()).ln() / sigma_t[c];
                    let hit = inset.bvh.intersect(pos.as_vec3(), dir.as_vec3(), 0.0, t as f32);
                    match hit {
                        Some(h) => {
                            if !diffuse {
                                break;
                            }
                            let (p_out, n_out) = outer(mesh, h.triangle as usize, h.u, h.v);
                            if (p_out - leg_start).length() as f64 > radii[c] {
                                out.push(Tally {
                                    p: p_out,
                                    n: n_out,
                                    w: w.clone(),
                                    src: s as u32,
                                    part: src.p as u8,
                                    credit,
                                });
                            }
                            let texel = crate::core::radiance::texel_of(
                                uv_at(mesh, h.triangle as usize, h.u, h.v),
                                tables.tile_mm,
                                tables.settings.texels,
                            );
                            let back = tables.f_back[texel * 3 + c] as f64;
                            if rng.next() >= back {
                                break;
                            }
                            let n_in = -n_out.as_dvec3();
                            let hp = inset.point(mesh, h.triangle as usize, h.u, h.v).as_dvec3();
                            pos = hp + n_in * eps as f64;
                            dir = cosine_about(n_in, rng.next2());
                            leg_start = p_out;
                            diffuse = false;
                        }
                        None => {
                            pos += dir * t;
                            n_events += 1;
                            if rng.next() >= albedo[c] || n_events >= MAX_EVENTS {
                                break;
                            }
                            let p = pos.as_vec3();
                            if p.cmplt(lo).any() || p.cmpgt(hi).any() {
                                break;
                            }
                            dir = sample_hg(dir, g, rng.next2()).0;
                            diffuse = true;
                        }
                    }
                }
                events += n_events as u64;
            }
            let n = done.fetch_add((b - a) as usize, Ordering::Relaxed) + (b - a) as usize;
            progress(n as f64 / all_walks.max(1) as f64);
            Ok((out, events))
        })
        .collect();
    let mut tallies: [Vec<Tally>; 3] = Default::default();
    let mut events = 0u64;
    let mut tallied = [0.0f64; 3];
    for (r, &(si, _, _)) in results.into_iter().zip(&chunks) {
        let (t, e) = r?;
        let c = sources[si].c;
        tallied[c] += t.iter().map(|t| t.w[0] as f64).sum::<f64>();
        tallies[c].extend(t);
        events += e;
    }

    // Kernel density estimate on the outer surface, per channel.
    let nv = mesh.positions.len();
    let mut density = vec![0.0f64; nv * nb * 3];
    let mut table = vec![0.0f64; nv * nd * 3];
    let mut dc_se = vec![[0.0f64; 3]; nv];
    let sample_normals: Vec<Vec3> = placed.iter().map(|&(t, b1, b2, _)| outer(mesh, t as usize, b1, b2).1).collect();
    let n_tallies: u64 = tallies.iter().map(|t| t.len() as u64).sum();
    for c in 0..3 {
        if tallies[c].is_empty() {
            continue;
        }
        let h = (KDE_WIDTH * radii[c]).max(spacing);
        let key = |p: Vec3| {
            ((p.x as f64 / h).floor() as i64, (p.y as f64 / h).floor() as i64, (p.z as f64 / h).floor() as i64)
        };
        let mut tgrid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
        for (i, t) in tallies[c].iter().enumerate() {
            tgrid.entry(key(t.p)).or_default().push(i as u32);
        }
        let mut sgrid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
        for (i, p) in samples.positions.iter().enumerate() {
            sgrid.entry(key(*p)).or_default().push(i as u32);
        }
        let kern = |r2: f64| if r2 < h * h { 1.0 - r2 / (h * h) } else { 0.0 };
        let rows: Vec<(Vec<f64>, Vec<f64>, f64)> = (0..nv)
            .into_par_iter()
            .map(|v| {
                let x = mesh.positions[v];
                let nx = mesh.normals[v].try_normalize().unwrap_or(Vec3::Z);
                let (i, j, k) = key(x);
                let mut num = vec![0.0f64; nb];
                let mut num_t = vec![0.0f64; nd];
                let (mut den, mut var) = (0.0f64, 0.0f64);
                for di in -1..=1 {
                    for dj in -1..=1 {
                        for dk in -1..=1 {
                            let cell = (i + di, j + dj, k + dk);
                            if let Some(list) = sgrid.get(&cell) {
                                for &s in list {
                                    let s = s as usize;
                                    if sample_normals[s].dot(nx) > 0.0 {
                                        den += kern((samples.positions[s] - x).length_squared() as f64)
                                            * samples.areas[s] as f64;
                                    }
                                }
                            }
                            if let Some(list) = tgrid.get(&cell) {
                                for &t in list {
                                    let t = &tallies[c][t as usize];
                                    if t.n.dot(nx) > 0.0 {
                                        let kw = kern((t.p - x).length_squared() as f64);
                                        if kw > 0.0 {
                                            for (o, w) in num.iter_mut().zip(&t.w) {
                                                *o += kw * *w as f64;
                                            }
                                            var += (kw * t.w[0] as f64).powi(2);
                                            let (s, p) = (t.src as usize, t.part as usize);
                                            let g = &samples.coeffs[((s * parts + p) * width + nb) * 3
                                                ..((s * parts + p) * width + width) * 3];
                                            let mus = &samples.node_mu[s * nd..(s + 1) * nd];
                                            // The walk ran the unscattered light's own first
                                            // leg: the projection's obliquity factor is not its
                                            // to carry.
                                            let un = |j: usize| {
                                                if p == 0 { samples.obliquity.ratio(c, mus[j]) } else { 1.0 }
                                            };
                                            if t.credit[0].0 == u16::MAX {
                                                let o = kw * t.credit[0].1 as f64;
                                                for j in 0..nd {
                                                    if mus[j] > 0 {
                                                        num_t[j] += o * (g[j * 3 + c] / un(j)) as f64;
                                                    }
                                                }
                                            } else {
                                                for &(j, w) in &t.credit {
                                                    let j = j as usize;
                                                    if w != 0.0 && mus[j] > 0 {
                                                        num_t[j] += kw * w as f64 * (g[j * 3 + c] / un(j)) as f64;
                                                    }
                                                }
                                            }
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
                if den > 0.0 {
                    num.iter_mut().for_each(|o| *o /= den);
                    num_t.iter_mut().for_each(|o| *o /= den);
                    (num, num_t, var.sqrt() / den)
                } else {
                    (num, num_t, 0.0)
                }
            })
            .collect();
        for (v, (num, num_t, se)) in rows.into_iter().enumerate() {
            for k in 0..nb {
                density[(v * nb + k) * 3 + c] = num[k];
            }
            for j in 0..nd {
                table[(v * nd + j) * 3 + c] = num_t[j];
            }
            dc_se[v][c] = se;
        }
    }
    let thin = inset.thin.iter().filter(|&&t| t).count();
    Ok(FarField {
        density,
        table,
        dc_se,
        stats: WalkStats {
            walks: all_walks,
            tallies: n_tallies,
            events_per_walk: events as f64 / all_walks.max(1) as f64,
            shell_depth_mm: 0.0,
            thin_fraction: thin as f64 / nv.max(1) as f64,
            far_radius_mm: radii.map(|r| if r.is_finite() { r } else { 0.0 }),
            injected_flux: injected,
            tallied_flux: tallied,
            ..WalkStats::default()
        },
    })
}

/// Surface coordinates (mm) of triangle `tri` at barycentrics `(b1, b2)`.
fn uv_at(mesh: &Mesh, tri: usize, b1: f32, b2: f32) -> glam::Vec2 {
    let [i0, i1, i2] = mesh.triangles[tri].map(|i| i as usize);
    mesh.uv_mm[i0] * (1.0 - b1 - b2) + mesh.uv_mm[i1] * b1 + mesh.uv_mm[i2] * b2
}

/// A cosine-distributed direction about the unit vector `n`.
fn cosine_about(n: DVec3, u: [f64; 2]) -> DVec3 {
    let l = cosine_hemisphere(u);
    let (t, b) = crate::phase::basis(n);
    (t * l.x + b * l.y + n * l.z).normalize()
}
