//! The gather estimator: deterministic single scattering, photon-tallied
//! angular moments for the multiple scattering, and a view-ray gather that
//! shares both across every texel, view and light.
//!
//! # Why
//! The photon estimator ([`super::photon`]) spends its samples one tabulated
//! entry at a time: a next-event contribution lands in one (view, texel)
//! entry, and 1.7e7 entries at 1 % each need some 1e11 samples. This one
//! computes what it can exactly and shares the rest:
//!
//! - **Single scattering, deterministically.** For each light, the optical
//!   depth towards the light `tau_l` is computed exactly (a voxel walk) at
//!   the corners of a lattice (`lattice` points per voxel side, and
//!   `lattice_z` times as many levels in z: under a grazing light the
//!   shadow surfaces that mesostructure casts lie near horizontal, so the
//!   depth varies fastest in z; on the jade preset two levels a voxel gave
//!   what `lattice: 2` does, at a quarter of its walks) and interpolated
//!   trilinearly. Each texel's view rays (`texel_samples^2` at
//!   the centres of a regular grid over its footprint: the box filter of
//!   PHYSICS.md by the midpoint rule) are walked voxel by voxel; each voxel
//!   chord is cut into `chord_steps` segments, on a segment of length `s`
//!   the medium is constant and `tau_l` is taken as linear between the
//!   segment's ends, so the segment's single scattering
//!   `sigma_s p(-w_l . w_v) T_v0 integral_0^s exp(-sigma_t u - tau_l(u)) du`
//!   is closed-form. Exact wherever `tau_l` is linear along the segment
//!   (every homogeneous flat slab). Elsewhere two errors remain: the
//!   lattice's interpolation of `tau_l`, which smears the shadow edges that
//!   mesostructure casts (first order in the spacing), and the kinks of
//!   `tau_l` within a segment. `lattice: 0` replaces the lattice by a walk
//!   from every segment end (exact, and tens of times slower), so that
//!   with `chord_steps` and `texel_samples` the single scattering converges
//!   to the exact value (BENCHMARKS.md measures it against the photon
//!   estimator).
//! - **Multiple scattering from angular moments.** Photon paths tally,
//!   after their first scattering, track-length estimates of the real-SH
//!   moments (`bands` bands) of the radiance into cells of `cell` voxels,
//!   over the cell's scattering voxels only (the empty voxels of a cell
//!   that the surface cuts through would dilute it with radiance that
//!   nothing there scatters). The scattered source towards `w_v` is
//!   `sigma_s sum_l g^l sum_m L_lm Y_lm(w_v)` (Funk-Hecke with the
//!   Henyey-Greenstein factors `g^l`, PHYSICS.md), with `sigma_s` and `g` of
//!   the voxel itself (the cell averages radiance, which is smooth, not the
//!   medium), and is gathered along the same view rays with the exact
//!   transmittance. Band truncation would drop the moments `g^l` for
//!   `l >= bands`, which under forward scattering is most of the source
//!   (g 0.8: `g^3 = 0.51`), so by default (`delta_m`) the phase function's
//!   forward peak is delta-M scaled (Wiscombe 1977): a fraction
//!   `f = g^bands` of each voxel's scattering is taken as a forward delta,
//!   the gathered factors become `g^l - f`, and view rays see the
//!   extinction `sigma_t - f sigma_s` (light the delta scatters along the
//!   ray carries on). That is exact for the RTE with the true radiance
//!   field, which the photons tally; what remains of the truncation is
//!   `g^l - f` for `l > bands`. The worst tile-mean error of `srtf bench
//!   accuracy` at 16 texels is 20 % with it and 88 % without on the skin
//!   preset (g 0.8), 24 % and 53 % on marble at g 0.9 (BENCHMARKS.md,
//!   "Delta-M scaling"). The cell average errs by the
//!   radiance's curvature over a cell; it shrinks with the cell. The default cells are
//!   2 x 2 voxels wide and one tall: the radiance falls steeply with depth
//!   below the surface, and cells two voxels tall had `f_core` about 2.8 %
//!   too bright on average on the jade preset (0.75 % with one voxel).
//! - **Shared photons** (`shared`, the default). A light group's paths are
//!   shared by all its lights: each starts at a first scattering drawn from
//!   the group's summed first-scattered source (per voxel, stratified over
//!   the batch), and light `j` weighs it by its own source over the
//!   sampling density, `sigma_t T_j(x) hg(-w_j . d) / q(x, d)`, with `T_j`
//!   from the same depths as the single scattering (the lattice, or exact
//!   walks with `lattice: 0`). Every path scatters (none is spent crossing
//!   the shell unscattered) and serves every light: on the jade preset a
//!   given noise takes about 1/16 of the tally time of photons per light
//!   (BENCHMARKS.md). A chunk of paths' cell tallies is added to all
//!   lanes at once, per cell, as one matrix product. With `shared: false`
//!   each light traces its own photons from the reference plane (exact
//!   free flights), and its first collision is exact whatever the lattice.
//! - **The core pass** is the same gather of the moments tallied by photons
//!   of the diffuse source below (every flight, the first included: the
//!   unscattered radiance from below is smooth in angle), plus the
//!   deterministic unscattered term of the photon estimator.
//! - `f_irra` and `f_back` count the same photons crossing the bottom plane,
//!   as the photon estimator does.
//!
//! The single-scattering part carries no noise; the standard errors are
//! those of the photon-tallied part, from `batches` independent batches of
//! photons, each gathered on its own. The discretisation (lattice, cells,
//! bands, texel samples) is a bias, measured against the unbiased photon
//! estimator (BENCHMARKS.md) and by the exact oracles (tests).
//!
//! Cost: a group's view rays are walked once for all its lights, and the
//! per-light work on a segment is a few multiply-adds over contiguous lanes
//! (`lane = channel * lights + light`), which the compiler vectorises.

use super::march::{Exit, walk};
use super::{CoreUnit, LightUnit, Precompute, TransportError};
use crate::phase::sample_hg;
use crate::sampling::{Stream, cosine_hemisphere};
use crate::stats::BatchStats;
use crate::volume::BaseVolume;
use glam::DVec3;
use multiversion::multiversion;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};

/// Settings of the gather estimator (ignored by the photon estimator).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GatherSettings {
    /// View rays per voxel side within a texel (`n x n` per voxel the
    /// texel spans, at the centres of a regular grid over the texel).
    pub texel_samples: usize,
    /// Real-SH bands of the tallied radiance moments (3: `l <= 2`).
    pub bands: usize,
    /// Voxels per tally cell along x, y and z.
    pub cell: [usize; 3],
    /// Lattice points per voxel side for the optical depth towards a light;
    /// 0: no lattice, a voxel walk towards every light from every point
    /// (exact, and some 30x slower on the jade preset).
    pub lattice: usize,
    /// Lattice levels in z per lattice spacing in x and y (1: the same
    /// spacing in all three; 2: twice as many levels in z).
    /// The depth towards a light varies fastest across the shadow surfaces
    /// that mesostructure casts, which lie near horizontal for grazing
    /// lights; levels in z resolve them at the cost of walks alone (the
    /// lookup is the same). Absent in files written before it existed,
    /// which used 1.
    #[serde(default = "one")]
    pub lattice_z: usize,
    /// Steps per voxel chord of a view ray: the optical depth towards the
    /// light is taken linear between steps (1: between the chord's ends).
    pub chord_steps: usize,
    /// Independent photon batches, for the standard errors (at least 2).
    pub batches: u32,
    /// Photons of a light group shared by all its lights (multiple
    /// importance sampling on the first collision), rather than traced per
    /// light.
    pub shared: bool,
    /// The delta-M scaling of the gathered multiple scattering (Wiscombe
    /// 1977): the phase function's forward peak beyond the tallied bands,
    /// a fraction `f = g^bands` (for `g > 0`), is taken as a forward delta,
    /// so the gather uses the moments' factors `g^l - f` and view rays see
    /// the extinction `sigma_t - f sigma_s` (the deterministic single
    /// scattering and the core's unscattered term with it: light that the
    /// delta scatters along the view ray carries on). Without it, band
    /// truncation drops `g^l` for `l >= bands`, which under strong forward
    /// scattering (g 0.8: `g^3 = 0.51`) is most of the second order. Absent
    /// in files written before it existed, which did without; not applied
    /// to runs limited to `max_order` ([`delta_m_on`]).
    #[serde(default)]
    pub delta_m: bool,
}

/// Whether a run delta-M scales ([`GatherSettings::delta_m`]): asked for,
/// and every scattering order counted. A run limited to `max_order` counts
/// true scattering events, and delta-M would fold the forward peak's
/// events into the ones it keeps (its single scattering is the true single
/// scattering plus forward-peak chains of any order).
pub fn delta_m_on(s: &super::Settings) -> bool {
    s.gather.delta_m && s.max_order == 0
}

/// The delta-M forward fraction of a voxel with asymmetry `g` gathered at
/// `bands` bands: `g^bands` for forward scattering, else 0.
pub fn delta_m_fraction(g: f32, bands: usize, on: bool) -> f32 {
    if on && g > 0.0 { g.powi(bands as i32) } else { 0.0 }
}

/// `vol` with each voxel's extinction reduced by its delta-M forward
/// fraction of the scattering, `sigma_t - f sigma_s` (the transmittance
/// a view ray sees under delta-M).
pub fn delta_m_scaled(vol: &BaseVolume, bands: usize) -> BaseVolume {
    let mut out = vol.clone();
    for ((st, al), &g) in out.sigma_t.iter_mut().zip(&vol.albedo).zip(&vol.g) {
        let f = delta_m_fraction(g, bands, true);
        for c in 0..3 {
            st[c] -= f * st[c] * al[c];
        }
    }
    out
}

fn one() -> usize {
    1
}

impl Default for GatherSettings {
    fn default() -> GatherSettings {
        GatherSettings {
            texel_samples: 1,
            bands: 3,
            cell: [2, 2, 1],
            lattice: 1,
            lattice_z: 2,
            chord_steps: 1,
            batches: 4,
            shared: true,
            delta_m: true,
        }
    }
}

impl GatherSettings {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), TransportError> {
        let bad = |m: &str| Err(TransportError::Settings(m.to_string()));
        if !(1..=16).contains(&self.texel_samples) {
            return bad("gather.texel_samples must be within 1..=16");
        }
        if !(1..=4).contains(&self.bands) {
            return bad("gather.bands must be within 1..=4");
        }
        if self.cell.iter().any(|&c| !(1..=16).contains(&c)) {
            return bad("gather.cell: each must be within 1..=16");
        }
        if self.lattice > 4 {
            return bad("gather.lattice must be within 0..=4 (0: exact walks)");
        }
        if !(1..=8).contains(&self.lattice_z) {
            return bad("gather.lattice_z must be within 1..=8");
        }
        if !(1..=16).contains(&self.chord_steps) {
            return bad("gather.chord_steps must be within 1..=16");
        }
        if !(2..=64).contains(&self.batches) {
            return bad("gather.batches must be within 2..=64");
        }
        Ok(())
    }
}

/// The f32 values a light group's unit holds at once: the tallied moments
/// (`cells x batches x bands^2 x lanes`, and their per-view band sums), the
/// lattice (`points x lanes`) and, with shared photons, the private tallies
/// of a batch's pieces.
pub fn memory_floats(dims: [usize; 3], s: &super::Settings) -> u64 {
    let g = &s.gather;
    let cells = (dims[0].div_ceil(g.cell[0]) * dims[1].div_ceil(g.cell[1]) * dims[2].div_ceil(g.cell[2])) as u64;
    let lanes = 3 * s.light_group as u64;
    let moments = cells * g.batches as u64 * (g.bands * g.bands + g.bands) as u64 * lanes;
    let r = g.lattice as u64;
    let rz = r * g.lattice_z as u64;
    let lattice = if r == 0 { 0 } else { dims[0] as u64 * r * dims[1] as u64 * r * (dims[2] as u64 * rz + 1) * lanes };
    // Shared photons: each piece of a batch tallies all lanes privately.
    let pieces = if g.shared { SHARED_PIECES * cells * (g.bands * g.bands) as u64 * lanes } else { 0 };
    moments + lattice + pieces
}

/// Optical depth beyond which a walk towards a light stops (transmittance
/// below 1e-13, far below f32 precision of any tabulated value).
const TAU_STOP: f64 = 30.0;
/// View rays stop once every channel's transmittance is below this: what
/// lies beyond adds at most this fraction of a value's own scale (1e-4 of a
/// homogeneous slab's), and grazing rays would otherwise walk twice as far.
const T_STOP: f64 = 1e-4;
/// Pieces a batch of shared photons is cut into for the threads.
const SHARED_PIECES: u64 = 4;
/// Shared photon paths whose cells are added to the tallies at once.
const SHARED_CHUNK: usize = 8192;
/// Russian roulette below this path weight.
const RR_THRESHOLD: f64 = 0.1;
/// A flight wrapping this far through empty voxels (nearly horizontal in an
/// empty layer) is cut, as absorbed: tiles' worth of path, never reached by
/// a ray that can meet matter.
const MAX_FLIGHT_TILES: f64 = 1000.0;

/// `exp(-t)` for `t >= 0` in f32, branch-free so that loops over lanes
/// vectorise: `2^n 2^f` with `n` the nearest integer and a degree-6
/// polynomial for `2^f` on `[-1/2, 1/2]` (relative error below 1e-5 over
/// `t <= 80`, most of it the rounding of `t log2 e` in f32).
#[inline(always)]
fn exp_neg(t: f32) -> f32 {
    let y = -t.clamp(0.0, 87.0) * std::f32::consts::LOG2_E;
    // Round to nearest by the 1.5 * 2^23 trick (`f32::round` is a libm call
    // that stops the loop from vectorising).
    // The integer lands in the low mantissa bits of `m`, so `2^n` is built
    // from them with integer adds and shifts (a float-to-int cast would
    // saturate, which does not vectorise either).
    const MAGIC: f32 = 12_582_912.0;
    let m = y + MAGIC;
    let n = m - MAGIC;
    let f = (y - n) * std::f32::consts::LN_2;
    let p = 1.0 + f * (1.0 + f * (0.5 + f * (1.0 / 6.0 + f * (1.0 / 24.0 + f * (1.0 / 120.0 + f * (1.0 / 720.0))))));
    let bits = m.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(127) << 23;
    p * f32::from_bits(bits)
}

/// The tally cells: `cell` voxels per side, the last ones partial where a
/// dimension is not a multiple.
struct Cells {
    of_voxel: Vec<u32>,
    count: usize,
    /// Each cell's volume of scattering voxels (`sigma_s > 0`), per channel
    /// (`[cell][c]`, mm^3): what a cell's tallies are normalised by.
    matter: Vec<[f64; 3]>,
}

impl Cells {
    fn new(vol: &BaseVolume, cell: [usize; 3]) -> Cells {
        let [nx, ny, nz] = vol.dims;
        let n = [nx.div_ceil(cell[0]), ny.div_ceil(cell[1]), nz.div_ceil(cell[2])];
        let count = n[0] * n[1] * n[2];
        let mut of_voxel = vec![0u32; nx * ny * nz];
        let mut matter = vec![[0.0; 3]; count];
        let v3 = vol.voxel_size.powi(3);
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let q = ((k / cell[2]) * n[1] + j / cell[1]) * n[0] + i / cell[0];
                    of_voxel[(k * ny + j) * nx + i] = q as u32;
                    let idx = (k * ny + j) * nx + i;
                    for c in 0..3 {
                        if vol.sigma_t[idx][c] * vol.albedo[idx][c] > 0.0 {
                            matter[q][c] += v3;
                        }
                    }
                }
            }
        }
        Cells { of_voxel, count, matter }
    }
}

/// The exact optical depth from `o` towards each light of `lights`, per
/// lane (`lane = c * lights + light`), by voxel walks (cut at `TAU_STOP`).
fn depths(vol: &BaseVolume, o: DVec3, lights: &[DVec3], out: &mut [f32]) {
    let gn = lights.len();
    for (l, w) in lights.iter().enumerate() {
        let mut t = [0.0f64; 3];
        walk(vol, o, *w, |idx, t0, t1| {
            let s = vol.sigma_t[idx];
            for c in 0..3 {
                t[c] += s[c] as f64 * (t1 - t0);
            }
            // (Any channel below the cut: the same as their minimum, without
            // the NaN-aware `min`s on the walk's critical path.)
            t[0] < TAU_STOP || t[1] < TAU_STOP || t[2] < TAU_STOP
        });
        for c in 0..3 {
            out[c * gn + l] = t[c].min(TAU_STOP * 2.0) as f32;
        }
    }
}

/// Where the single scattering takes its optical depths towards the lights.
enum Depth<'a> {
    /// Interpolated on a lattice.
    Lattice(Lattice),
    /// Walked from every point (`lattice: 0`).
    Exact { vol: &'a BaseVolume, lights: &'a [DVec3] },
}

impl Depth<'_> {
    /// Every lane's optical depth at `p` (unwrapped x, y).
    #[inline(always)]
    fn at(&self, p: DVec3, out: &mut [f32]) {
        match self {
            Depth::Lattice(l) => l.lookup(p, out),
            Depth::Exact { vol, lights } => depths(vol, p, lights, out),
        }
    }
}

/// Optical depth towards each light of a group at the lattice points,
/// `[point][lane]` with `lane = c * lights + light`.
struct Lattice {
    dims: [usize; 3],
    lanes: usize,
    /// Lattice spacing in x and y, mm.
    step: f64,
    /// Lattice spacing in z, mm.
    step_z: f64,
    tau: Vec<f32>,
}

impl Lattice {
    /// `r` points per voxel side in x and y, `r * z` in z.
    fn new(vol: &BaseVolume, lights: &[DVec3], r: usize, z: usize) -> Lattice {
        let rz = r * z;
        let [nx, ny, nz] = vol.dims;
        let dims = [nx * r, ny * r, nz * rz + 1];
        let gn = lights.len();
        let lanes = 3 * gn;
        let step = vol.voxel_size / r as f64;
        let step_z = vol.voxel_size / rz as f64;
        let mut tau = vec![0.0f32; dims[0] * dims[1] * dims[2] * lanes];
        tau.par_chunks_mut(lanes).enumerate().for_each(|(p, row)| {
            let i = p % dims[0];
            let j = (p / dims[0]) % dims[1];
            let k = p / (dims[0] * dims[1]);
            let o = DVec3::new(i as f64 * step, j as f64 * step, k as f64 * step_z);
            depths(vol, o, lights, row);
        });
        Lattice { dims, lanes, step, step_z, tau }
    }

    /// Trilinear interpolation of every lane at `p` (unwrapped x, y);
    /// always inlined, so that it takes the vector width of its caller
    /// ([`gather_row`]).
    #[inline(always)]
    fn lookup(&self, p: DVec3, out: &mut [f32]) {
        let [dx, dy, dz] = self.dims;
        let fx = p.x / self.step;
        let fy = p.y / self.step;
        let fz = (p.z / self.step_z).clamp(0.0, (dz - 1) as f64);
        let (x0, y0) = (fx.floor(), fy.floor());
        let z0 = fz.floor().min((dz - 2) as f64);
        let (tx, ty, tz) = ((fx - x0) as f32, (fy - y0) as f32, (fz - z0) as f32);
        // Wrapped without a division where the point is in the first tile.
        let wrap = |x: f64, n: usize| {
            let i = x as i64;
            if (0..n as i64).contains(&i) { i as usize } else { i.rem_euclid(n as i64) as usize }
        };
        let (i0, j0) = (wrap(x0, dx), wrap(y0, dy));
        let k0 = z0 as usize;
        let next = |i: usize, n: usize| if i + 1 == n { 0 } else { i + 1 };
        let (i1, j1) = (next(i0, dx), next(j0, dy));
        let l = self.lanes;
        let at = |i: usize, j: usize, k: usize| {
            let b = ((k * dy + j) * dx + i) * l;
            &self.tau[b..b + l]
        };
        let c = [
            (at(i0, j0, k0), (1.0 - tx) * (1.0 - ty) * (1.0 - tz)),
            (at(i1, j0, k0), tx * (1.0 - ty) * (1.0 - tz)),
            (at(i0, j1, k0), (1.0 - tx) * ty * (1.0 - tz)),
            (at(i1, j1, k0), tx * ty * (1.0 - tz)),
            (at(i0, j0, k0 + 1), (1.0 - tx) * (1.0 - ty) * tz),
            (at(i1, j0, k0 + 1), tx * (1.0 - ty) * tz),
            (at(i0, j1, k0 + 1), (1.0 - tx) * ty * tz),
            (at(i1, j1, k0 + 1), tx * ty * tz),
        ];
        let out = &mut out[..l];
        for (n, o) in out.iter_mut().enumerate() {
            *o = c[0].1 * c[0].0[n]
                + c[1].1 * c[1].0[n]
                + c[2].1 * c[2].0[n]
                + c[3].1 * c[3].0[n]
                + c[4].1 * c[4].0[n]
                + c[5].1 * c[5].0[n]
                + c[6].1 * c[6].0[n]
                + c[7].1 * c[7].0[n];
        }
    }
}

/// Where a light group's shared photons start: the first-scattered source
/// of all its lights together, per voxel, from the optical depths at the
/// voxel centres (`tally_group_batch` says how it is used; any positive
/// density over the scattering voxels keeps the estimate unbiased, this one
/// makes the weights nearly even).
struct Emission {
    /// The scattering voxels (of the channel set's hero channel).
    voxels: Vec<u32>,
    /// Cumulative `P(v) = sigma_t V_v weight(v)` over `voxels`.
    cdf: Vec<f64>,
    /// `Z = sum_v P(v)`.
    total: f64,
    /// `weight(v) = max_c alpha_c sum_i T_i(v)`.
    weight: Vec<f32>,
    /// `pi_i(v) = T_i(v) / sum_k T_k(v)`, `[voxel][light]`.
    pi: Vec<f32>,
}

impl Emission {
    fn new(vol: &BaseVolume, depth: &Depth, gn: usize, chans: &[usize]) -> Emission {
        let e = chans[0];
        let h = vol.voxel_size;
        let [nx, ny, _] = vol.dims;
        let voxels: Vec<u32> = (0..vol.sigma_t.len())
            .filter(|&i| vol.sigma_t[i][e] > 0.0 && chans.iter().any(|&c| vol.albedo[i][c] > 0.0))
            .map(|i| i as u32)
            .collect();
        let rows: Vec<(f32, Vec<f32>)> = voxels
            .par_iter()
            .map_init(
                || vec![0.0f32; 3 * gn],
                |tau, &vox| {
                    let vox = vox as usize;
                    let (i, j, k) = (vox % nx, (vox / nx) % ny, vox / (nx * ny));
                    let c = DVec3::new((i as f64 + 0.5) * h, (j as f64 + 0.5) * h, (k as f64 + 0.5) * h);
                    depth.at(c, tau);
                    let t: Vec<f32> = tau[e * gn..(e + 1) * gn].iter().map(|x| exp_neg(*x)).collect();
                    let sum: f32 = t.iter().sum();
                    let amax = chans.iter().map(|&c| vol.albedo[vox][c]).fold(0.0f32, f32::max);
                    (amax * sum, t.iter().map(|x| x / sum).collect())
                },
            )
            .collect();
        let v3 = h * h * h;
        let mut cdf = Vec::with_capacity(voxels.len());
        let mut total = 0.0;
        for (vox, (w, _)) in voxels.iter().zip(&rows) {
            total += vol.sigma_t[*vox as usize][e] as f64 * v3 * *w as f64;
            cdf.push(total);
        }
        let weight = rows.iter().map(|r| r.0).collect();
        let pi = rows.into_iter().flat_map(|r| r.1).collect();
        Emission { voxels, cdf, total, weight, pi }
    }
}

/// What a tally pass returns: the moments `[cell][batch][lm][lane]`, the
/// bottom-plane values `[source][batch][texel][c]` and the events traced.
type Tallied = (Vec<f32>, Vec<Vec<f64>>, u64);

/// A photon source of the tallies.
#[derive(Clone, Copy)]
enum Source {
    /// A distant light from `w_l`: photons enter through the reference
    /// plane; flights after the first scattering are tallied.
    Light(DVec3),
    /// The uniform diffuse source below: photons enter through the bottom
    /// plane, cosine-distributed; every flight is tallied.
    Below,
}

/// One batch of photons of one source: radiance moments per cell, from the
/// tracks in its scattering voxels (`[cell][lm][c]`, in units of the photon
/// weight times mm) and the flux
/// crossing the bottom plane per texel (`[texel][c]`, photon weights).
struct Batch {
    moments: Vec<f32>,
    down: Vec<f64>,
    /// Scattering events traced (for throughput reports).
    events: u64,
}

/// The channel sets that share one path: all three on a volume whose
/// extinction is grey, else each channel on its own.
fn channel_sets(vol: &BaseVolume) -> Vec<Vec<usize>> {
    if vol.sigma_t.iter().all(|s| s[0] == s[1] && s[1] == s[2]) {
        vec![vec![0, 1, 2]]
    } else {
        vec![vec![0], vec![1], vec![2]]
    }
}

/// A scattering event's effect on a path's channel weights `w`: times the
/// albedo, then Russian roulette once the largest is below
/// `RR_THRESHOLD`. Returns whether the path goes on.
#[inline]
fn scatter_weight(w: &mut [f64; 3], albedo: [f32; 3], chans: &[usize], rng: &mut Stream) -> bool {
    let mut m = 0.0f64;
    for &c in chans {
        w[c] *= albedo[c] as f64;
        m = m.max(w[c]);
    }
    if m <= 0.0 {
        return false;
    }
    if m < RR_THRESHOLD {
        let r = m / RR_THRESHOLD;
        if rng.next() >= r {
            return false;
        }
        for &c in chans {
            w[c] /= r;
        }
    }
    true
}

/// Outcome of a free flight.
enum Flight {
    Collide(DVec3, usize),
    Escape(Exit, DVec3),
}

/// Samples a free flight from `p` along `d` with channel `e`'s extinction,
/// calling `seg(voxel, length)` for every voxel segment travelled.
#[inline]
fn flight(vol: &BaseVolume, p: DVec3, d: DVec3, e: usize, rng: &mut Stream, mut seg: impl FnMut(usize, f64)) -> Flight {
    let target = -(1.0 - rng.next()).ln();
    let limit = MAX_FLIGHT_TILES * vol.tile_size()[0].max(vol.tile_size()[1]);
    let mut tau = 0.0;
    let mut hit = None;
    let (exit, t_end) = walk(vol, p, d, |idx, t0, t1| {
        let s = vol.sigma_t[idx][e] as f64;
        let len = t1 - t0;
        if s > 0.0 && tau + s * len >= target {
            let dt = (target - tau) / s;
            seg(idx, dt);
            hit = Some((t0 + dt, idx));
            return false;
        }
        tau += s * len;
        seg(idx, len);
        t1 < limit
    });
    match hit {
        Some((t, idx)) => Flight::Collide(p + d * t, idx),
        None => Flight::Escape(exit, p + d * t_end),
    }
}

/// One cell's scattered source at a view, `out[batch][l][lane] = sum_m
/// L_lm Y_lm(w_v)`, from its moments `src[batch][lm][lane]` (dispatched
/// at run time like [`gather_row`]).
#[multiversion(targets("x86_64+avx2+fma"))]
fn sband_cell(out: &mut [f32], src: &[f32], y: &[f64; 16], bands: usize, lanes: usize) {
    let nb = bands * bands;
    for (b, out) in out.chunks_exact_mut(bands * lanes).enumerate() {
        let src = &src[b * nb * lanes..(b + 1) * nb * lanes];
        for l in 0..bands {
            let dst = &mut out[l * lanes..(l + 1) * lanes];
            for m in 0..2 * l + 1 {
                let lm = l * l + m;
                let yl = y[lm] as f32;
                for (d, x) in dst.iter_mut().zip(&src[lm * lanes..(lm + 1) * lanes]) {
                    *d += yl * x;
                }
            }
        }
    }
}

/// What the rows of one view's gather share.
struct ViewRays<'a> {
    vol: &'a BaseVolume,
    cells: &'a Cells,
    /// The scattered source's bands at this view, `[cell][batch][l][lane]`.
    sband: &'a [f32],
    depth: Option<&'a Depth<'a>>,
    /// `-w_l . w_v` per light.
    cos_l: &'a [f32],
    wv: DVec3,
    tx: usize,
    /// Texel size, mm.
    cw: f64,
    ch: f64,
    top: f64,
    /// View rays per texel side.
    nsx: usize,
    nsy: usize,
    steps: usize,
    gn: usize,
    lanes: usize,
    batches: usize,
    bands: usize,
    /// Delta-M scaling ([`GatherSettings::delta_m`]).
    delta_m: bool,
}

/// One row of texels of a view's gather: per texel and lane the value and
/// its standard error, `[texel][lane]`. Compiled also for AVX2 and chosen
/// at run time (the lanes loops vectorise twice as wide; the portable
/// build has SSE2 only).
#[multiversion(targets("x86_64+avx2+fma"))]
fn gather_row(r: &ViewRays, row: usize) -> (Vec<f32>, Vec<f32>) {
    let ViewRays {
        vol,
        cells,
        sband,
        depth,
        cos_l,
        wv,
        tx,
        cw,
        ch,
        top,
        nsx,
        nsy,
        steps,
        gn,
        lanes,
        batches,
        bands,
        delta_m,
    } = *r;
    let mut val = vec![0.0f32; tx * lanes];
    let mut se = vec![0.0f32; tx * lanes];
    let mut ss = vec![0.0f32; lanes];
    let mut ms = vec![0.0f32; batches * lanes];
    let mut tau0 = vec![0.0f32; lanes];
    let mut tau1 = vec![0.0f32; lanes];
    let mut tr0 = vec![0.0f32; lanes];
    let mut tr1 = vec![0.0f32; lanes];
    let mut ph = vec![0.0f32; gn];
    let mut weights: Vec<(u32, [f32; 12])> = Vec::with_capacity(64);
    for i in 0..tx {
        ss.fill(0.0);
        ms.fill(0.0);
        for a in 0..nsx {
            for b in 0..nsy {
                let x = (i as f64 + (a as f64 + 0.5) / nsx as f64) * cw;
                let yy = (row as f64 + (b as f64 + 0.5) / nsy as f64) * ch;
                let o = DVec3::new(x, yy, top);
                let d = -wv;
                let mut tv = [1.0f64; 3];
                let mut have0 = false;
                // One voxel chord of the view ray in `steps` pieces.
                let mut piece = |idx: usize, t0: f64, t1: f64| -> bool {
                    let st = vol.sigma_t[idx];
                    if st[0] == 0.0 && st[1] == 0.0 && st[2] == 0.0 {
                        have0 = false;
                        return true;
                    }
                    let len = t1 - t0;
                    let alb = vol.albedo[idx];
                    let g = vol.g[idx];
                    let fd = delta_m_fraction(g, bands, delta_m);
                    let mut esig = [0.0f64; 3];
                    let mut wms = [0.0f32; 3];
                    let mut sig_s = [0.0f32; 3];
                    // The view ray's extinction (delta-M scaled).
                    let mut stv = [0.0f32; 3];
                    for c in 0..3 {
                        sig_s[c] = st[c] * alb[c];
                        stv[c] = st[c] - fd * sig_s[c];
                        let sc = stv[c] as f64;
                        esig[c] = (-sc * len).exp();
                        // Integral of T_v over the segment.
                        let int = if sc * len > 1e-6 { tv[c] * (1.0 - esig[c]) / sc } else { tv[c] * len };
                        wms[c] = (int * sig_s[c] as f64) as f32;
                    }
                    // Scattered source from the tallied moments: the
                    // weight of each (band, channel) of this cell, summed
                    // over the texel's segments in it and applied once.
                    let q = cells.of_voxel[idx];
                    let gpow = [1.0 - fd, g - fd, g * g - fd, g * g * g - fd];
                    let e = match weights.iter().rposition(|(c, _)| *c == q) {
                        Some(e) => e,
                        None => {
                            weights.push((q, [0.0; 12]));
                            weights.len() - 1
                        }
                    };
                    let wq = &mut weights[e].1;
                    for l in 0..bands {
                        for c in 0..3 {
                            wq[l * 3 + c] += wms[c] * gpow[l];
                        }
                    }
                    // Single scattering with the depths towards the lights.
                    if let Some(lat) = depth {
                        if !have0 {
                            lat.at(o + d * t0, &mut tau0);
                            for (t, x) in tr0.iter_mut().zip(&tau0) {
                                *t = exp_neg(*x);
                            }
                        }
                        lat.at(o + d * t1, &mut tau1);
                        for (t, x) in tr1.iter_mut().zip(&tau1) {
                            *t = exp_neg(*x);
                        }
                        let g2 = g * g;
                        let k1 = (1.0 - g2) / (4.0 * std::f32::consts::PI);
                        for (p, cl) in ph.iter_mut().zip(cos_l) {
                            let den = 1.0 + g2 - 2.0 * g * cl;
                            *p = k1 / (den * den.sqrt());
                        }
                        let lenf = len as f32;
                        for c in 0..3 {
                            let f = sig_s[c] * tv[c] as f32 * lenf;
                            let es = esig[c] as f32;
                            let sl = stv[c] * lenf;
                            let r = c * gn..(c + 1) * gn;
                            // Equal lengths up front, so the loop has no
                            // bounds checks and vectorises.
                            let acc = &mut ss[r.clone()][..gn];
                            let (t0s, t1s) = (&tr0[r.clone()][..gn], &tr1[r.clone()][..gn]);
                            let (a0s, a1s) = (&tau0[r.clone()][..gn], &tau1[r][..gn]);
                            let ph = &ph[..gn];
                            for k in 0..gn {
                                // x = a s, a = sigma_t + d tau_l / dt.
                                let x = sl + a1s[k] - a0s[k];
                                let t0v = t0s[k];
                                let small = t0v * (1.0 - x * (0.5 - x * (1.0 / 6.0 - x / 24.0)));
                                let big = (t0v - t1s[k] * es) / x;
                                let q = if x.abs() < 1e-2 { small } else { big };
                                acc[k] += f * ph[k] * q;
                            }
                        }
                        std::mem::swap(&mut tau0, &mut tau1);
                        std::mem::swap(&mut tr0, &mut tr1);
                        have0 = true;
                    }
                    for c in 0..3 {
                        tv[c] *= esig[c];
                    }
                    tv[0].max(tv[1]).max(tv[2]) > T_STOP
                };
                walk(vol, o, d, |idx, t0, t1| {
                    let n = steps as f64;
                    (0..steps).all(|k| piece(idx, t0 + (t1 - t0) * k as f64 / n, t0 + (t1 - t0) * (k + 1) as f64 / n))
                });
            }
        }
        for (q, wq) in weights.drain(..) {
            let q = q as usize;
            for bt in 0..batches {
                let base = (q * batches + bt) * bands * lanes;
                let acc = &mut ms[bt * lanes..(bt + 1) * lanes];
                for l in 0..bands {
                    let src = &sband[base + l * lanes..base + (l + 1) * lanes];
                    for c in 0..3 {
                        let f = wq[l * 3 + c];
                        let (dst, sr) = (&mut acc[c * gn..(c + 1) * gn], &src[c * gn..(c + 1) * gn]);
                        for (dd, x) in dst.iter_mut().zip(sr) {
                            *dd += f * x;
                        }
                    }
                }
            }
        }
        let inv = 1.0 / (nsx * nsy) as f32;
        let bf = batches as f32;
        for lane in 0..lanes {
            let mean = (0..batches).map(|b| ms[b * lanes + lane]).sum::<f32>() / bf;
            let var = (0..batches).map(|b| (ms[b * lanes + lane] - mean).powi(2)).sum::<f32>() / (bf * (bf - 1.0));
            val[i * lanes + lane] = (ss[lane] + mean) * inv;
            se[i * lanes + lane] = var.sqrt() * inv;
        }
    }
    (val, se)
}

impl Precompute<'_> {
    /// Traces photons `lo..hi` of one source into one batch.
    #[allow(clippy::too_many_arguments)]
    fn tally_batch(&self, cells: &Cells, src: Source, stream: u64, lo: u64, hi: u64, chans: &[usize]) -> Batch {
        let vol = self.vol;
        let s = &self.settings;
        let nb = s.gather.bands * s.gather.bands;
        let mut moments = vec![0.0f32; cells.count * nb * 3];
        let mut down = vec![0.0f64; self.texel_count() * 3];
        let tile = vol.tile_size();
        let top = vol.thickness();
        let max_order = s.max_order;
        let e = chans[0];
        let n = hi - lo;
        let k = (n as f64).sqrt().floor().max(1.0) as u64;
        let mut y = [0.0f64; 16];
        let mut events = 0u64;
        for path in lo..hi {
            let mut rng = Stream::new(s.seed, stream, path);
            let st = path - lo;
            let uv = if st < k * k {
                [((st % k) as f64 + rng.next()) / k as f64, ((st / k) as f64 + rng.next()) / k as f64]
            } else {
                rng.next2()
            };
            let (mut p, mut d, first) = match src {
                Source::Light(w) => (DVec3::new(uv[0] * tile[0], uv[1] * tile[1], top), -w, 1u32),
                Source::Below => {
                    (DVec3::new(uv[0] * tile[0], uv[1] * tile[1], 0.0), cosine_hemisphere(rng.next2()), 0u32)
                }
            };
            let mut w = [1.0f64; 3];
            let mut scatters = 0u32;
            loop {
                let record = scatters >= first && (max_order == 0 || scatters < max_order);
                if record {
                    crate::sh::eval(s.gather.bands, d, &mut y).expect("bands within 1..=4");
                }
                let fl = flight(vol, p, d, e, &mut rng, |idx, len| {
                    // Track length in scattering voxels only: a cell the
                    // surface cuts through does not average in the radiance
                    // of its empty voxels, where nothing scatters it.
                    if record {
                        let (st, al) = (vol.sigma_t[idx], vol.albedo[idx]);
                        let base = cells.of_voxel[idx] as usize * nb * 3;
                        let row = &mut moments[base..base + nb * 3];
                        for &c in chans {
                            if st[c] * al[c] > 0.0 {
                                let k = w[c] * len;
                                for (lm, yl) in y[..nb].iter().enumerate() {
                                    row[lm * 3 + c] += (k * yl) as f32;
                                }
                            }
                        }
                    }
                });
                match fl {
                    Flight::Escape(exit, q) => {
                        if exit == Exit::Bottom && scatters >= 1 && (max_order == 0 || scatters <= max_order) {
                            let t = super::photon::texel_index(q, tile, s.texels);
                            for &c in chans {
                                down[t * 3 + c] += w[c];
                            }
                        }
                        break;
                    }
                    Flight::Collide(q, idx) => {
                        scatters += 1;
                        events += 1;
                        if max_order > 0 && scatters > max_order {
                            break;
                        }
                        if !scatter_weight(&mut w, vol.albedo[idx], chans, &mut rng) {
                            break;
                        }
                        d = sample_hg(d, vol.g[idx] as f64, rng.next2()).0;
                        p = q;
                    }
                }
            }
        }
        Batch { moments, down, events }
    }

    /// Traces paths `lo..hi` (of `n` in the batch starting at path `first`)
    /// of a light group's shared photons into one batch (`moments` as
    /// `[cell][lm][lane]`, `down` as `[texel][lane]`, `lane = c * lights +
    /// light`), in units of the path weight times mm.
    ///
    /// Each path starts at a first scattering drawn from the group's
    /// [`Emission`]: a voxel `v` by systematic sampling of `P(v)` over the
    /// batch (stratified), a point `x` uniform in it, a light `i` with
    /// probability `pi_i(v)` and a direction `d` from the phase function
    /// about `-w_i`, so the start has the density
    /// `q(x, d) = P(v) / (Z V_v) sum_i pi_i(v) hg(-w_i . d)`. Light `j`'s
    /// first-scattered source is `sigma_t alpha T_j(x) hg(-w_j . d)` per
    /// unit irradiance `E_perp`, with `T_j` from the same depths as the
    /// single scattering (`depth`), so the path carries
    /// `sigma_t T_j(x) hg_j(d) / q(x, d)` for light `j` (the albedo in the
    /// channel weights), and everything after `x` is shared by all lights up
    /// to that factor. Unbiased for that source whatever `P` and `pi`.
    #[allow(clippy::too_many_arguments)]
    fn tally_group_batch(
        &self,
        cells: &Cells,
        em: &Emission,
        depth: &Depth,
        lights: &[DVec3],
        stream: u64,
        (first, n): (u64, u64),
        (lo, hi): (u64, u64),
        chans: &[usize],
        out: &mut Batch,
    ) {
        let vol = self.vol;
        let s = &self.settings;
        let nb = s.gather.bands * s.gather.bands;
        let gn = lights.len();
        let lanes = 3 * gn;
        let Batch { moments, down, events } = out;
        if em.voxels.is_empty() {
            // Nothing scatters: no multiple scattering to tally.
            return;
        }
        let tile = vol.tile_size();
        let h = vol.voxel_size;
        let [nx, ny, _] = vol.dims;
        let max_order = s.max_order;
        let e = chans[0];
        let mut y = [0.0f64; 16];
        let mut coef = vec![0.0f32; gn];
        let mut tau = vec![0.0f32; lanes];
        let mut hgs = vec![0.0f64; gn];
        // The cells the current path visited, in order of first visit: the
        // path's tally in its `k`-th cell is row `row0 + k` of `chunk_vals`.
        let mut path_cells: Vec<u32> = Vec::with_capacity(64);
        let nc = chans.len();
        // A chunk of paths' entries: `(cell, entry)` keys, each entry's path
        // within the chunk and values `[entry][lm][c in chans]`, and each
        // path's light factors `[path][light]`.
        let width = nb * chans.len();
        let mut keys: Vec<(u32, u32)> = Vec::new();
        let mut chunk_paths: Vec<u32> = Vec::new();
        let mut chunk_vals: Vec<f32> = Vec::new();
        let mut chunk_coef: Vec<f32> = Vec::with_capacity(SHARED_CHUNK * gn);
        let mut gathered: Vec<f32> = Vec::new();
        let mut vt: Vec<f32> = Vec::new();
        // Rows `(lm, c)` of a cell's moments, `c` in `chans`: contiguous for
        // all three channels, every third for one.
        let (c0, row_stride) = (chans[0], (3 / chans.len()) * gn);
        // Adds a chunk to the moments: per cell, (values)^T x (light
        // factors), one matrix product over the cell's entries.
        let flush_chunk = |moments: &mut [f32],
                           keys: &mut Vec<(u32, u32)>,
                           paths: &[u32],
                           vals: &[f32],
                           coef: &[f32],
                           gathered: &mut Vec<f32>,
                           vt: &mut Vec<f32>| {
            keys.sort_unstable();
            for group in keys.chunk_by(|a, b| a.0 == b.0) {
                let q = group[0].0 as usize;
                let ne = group.len();
                gathered.clear();
                vt.clear();
                for &(_, e) in group {
                    let e = e as usize;
                    vt.extend_from_slice(&vals[e * width..(e + 1) * width]);
                    let p = paths[e] as usize;
                    gathered.extend_from_slice(&coef[p * gn..(p + 1) * gn]);
                }
                let base = q * nb * lanes + c0 * gn;
                let rows = width;
                let len = (rows - 1) * row_stride + gn;
                // (faer 0.24's `from_row_major_slice_with_stride_mut` lays
                // the rows out as columns; the column-major view of the
                // transpose is correct.)
                let out = faer::MatMut::from_column_major_slice_with_stride_mut(
                    &mut moments[base..base + len],
                    gn,
                    rows,
                    row_stride,
                )
                .transpose_mut();
                let v = faer::MatRef::from_row_major_slice(vt, ne, width);
                let f = faer::MatRef::from_row_major_slice(gathered, ne, gn);
                faer::linalg::matmul::matmul(out, faer::Accum::Add, v.transpose(), f, 1.0f32, faer::Par::Seq);
            }
            keys.clear();
        };
        for path in lo..hi {
            let mut rng = Stream::new(s.seed, stream, path);
            let u = ((path - first) as f64 + rng.next()) / n as f64;
            let v = em.cdf.partition_point(|&c| c <= u * em.total).min(em.cdf.len() - 1);
            let vox = em.voxels[v] as usize;
            let (i, j, k) = (vox % nx, (vox / nx) % ny, vox / (nx * ny));
            let x = DVec3::new((i as f64 + rng.next()) * h, (j as f64 + rng.next()) * h, (k as f64 + rng.next()) * h);
            let pi = &em.pi[v * gn..(v + 1) * gn];
            let r = rng.next() as f32;
            let mut acc_pi = 0.0f32;
            let li = pi.iter().position(|&p| {
                acc_pi += p;
                r < acc_pi
            });
            let li = li.unwrap_or(gn - 1);
            let g = vol.g[vox] as f64;
            let d1 = sample_hg(-lights[li], g, rng.next2()).0;
            let mut mix = 0.0f64;
            for ((hv, w), p) in hgs.iter_mut().zip(lights).zip(pi) {
                *hv = crate::phase::hg(-w.dot(d1), g);
                mix += *p as f64 * *hv;
            }
            depth.at(x, &mut tau);
            let norm = em.total / (em.weight[v] as f64 * mix);
            for ((cf, hv), t) in coef.iter_mut().zip(&hgs).zip(&tau[e * gn..(e + 1) * gn]) {
                *cf = (exp_neg(*t) as f64 * hv * norm) as f32;
            }
            *events += 1;
            let mut w = [1.0f64; 3];
            if !scatter_weight(&mut w, vol.albedo[vox], chans, &mut rng) {
                continue;
            }
            let (mut p, mut d, mut scatters) = (x, d1, 1u32);
            let row0 = chunk_vals.len() / width;
            path_cells.clear();
            loop {
                let record = max_order == 0 || scatters < max_order;
                if record {
                    crate::sh::eval(s.gather.bands, d, &mut y).expect("bands within 1..=4");
                }
                let mut cur = u32::MAX;
                let mut acc = [0.0f32; 3];
                // Adds a segment run's track lengths, per channel, to the
                // path's row of cell `q`, `[lm][c in chans]`.
                let put = |cells: &mut Vec<u32>, vals: &mut Vec<f32>, q: u32, acc: [f32; 3]| {
                    let at = match cells.iter().rposition(|&c| c == q) {
                        Some(at) => at,
                        None => {
                            cells.push(q);
                            vals.resize(vals.len() + width, 0.0);
                            cells.len() - 1
                        }
                    };
                    let row = &mut vals[(row0 + at) * width..(row0 + at + 1) * width];
                    for (lm, yl) in y[..nb].iter().enumerate() {
                        for (ci, &c) in chans.iter().enumerate() {
                            row[lm * nc + ci] += acc[c] * *yl as f32;
                        }
                    }
                };
                let fl = flight(vol, p, d, e, &mut rng, |idx, len| {
                    if record {
                        let q = cells.of_voxel[idx];
                        if q != cur {
                            if cur != u32::MAX {
                                put(&mut path_cells, &mut chunk_vals, cur, acc);
                            }
                            cur = q;
                            acc = [0.0; 3];
                        }
                        let (st, al) = (vol.sigma_t[idx], vol.albedo[idx]);
                        for &c in chans {
                            if st[c] * al[c] > 0.0 {
                                acc[c] += (w[c] * len) as f32;
                            }
                        }
                    }
                });
                if cur != u32::MAX {
                    put(&mut path_cells, &mut chunk_vals, cur, acc);
                }
                match fl {
                    Flight::Escape(exit, q) => {
                        if exit == Exit::Bottom && (max_order == 0 || scatters <= max_order) {
                            let t = super::photon::texel_index(q, tile, s.texels);
                            for &c in chans {
                                let dst = &mut down[t * lanes + c * gn..t * lanes + (c + 1) * gn];
                                for (d, k) in dst.iter_mut().zip(&coef) {
                                    *d += w[c] * *k as f64;
                                }
                            }
                        }
                        break;
                    }
                    Flight::Collide(q, idx) => {
                        scatters += 1;
                        *events += 1;
                        if max_order > 0 && scatters > max_order {
                            break;
                        }
                        if !scatter_weight(&mut w, vol.albedo[idx], chans, &mut rng) {
                            break;
                        }
                        d = sample_hg(d, vol.g[idx] as f64, rng.next2()).0;
                        p = q;
                    }
                }
            }
            // The path's cells join the chunk's entries; a full chunk is
            // added to every lane of every cell it visited.
            let pc = (chunk_coef.len() / gn) as u32;
            chunk_coef.extend_from_slice(&coef);
            for (k, &q) in path_cells.iter().enumerate() {
                keys.push((q, (row0 + k) as u32));
                chunk_paths.push(pc);
            }
            if chunk_coef.len() >= SHARED_CHUNK * gn {
                flush_chunk(moments, &mut keys, &chunk_paths, &chunk_vals, &chunk_coef, &mut gathered, &mut vt);
                chunk_coef.clear();
                chunk_paths.clear();
                chunk_vals.clear();
            }
        }
        flush_chunk(moments, &mut keys, &chunk_paths, &chunk_vals, &chunk_coef, &mut gathered, &mut vt);
    }

    /// The shared photons of a light group: the same outputs as
    /// [`Self::tally_sources`] for the group's lights, from `photons x
    /// lights` paths that every light shares ([`Self::tally_group_batch`]),
    /// their first-scattered source taken with the depths `depth`.
    #[allow(clippy::too_many_arguments)]
    fn tally_group(
        &self,
        cells: &Cells,
        depth: &Depth,
        lights: &[DVec3],
        stream: u64,
        tick: &(dyn Fn() + Sync),
        cancel: &AtomicBool,
    ) -> Result<Tallied, TransportError> {
        let s = &self.settings;
        let gs = &s.gather;
        let nb = gs.bands * gs.bands;
        let batches = gs.batches as usize;
        let gn = lights.len();
        let lanes = 3 * gn;
        let nt = self.texel_count();
        let sets = channel_sets(self.vol);
        let ems: Vec<Emission> = sets.iter().map(|set| Emission::new(self.vol, depth, gn, set)).collect();
        // A batch is cut in a fixed number of pieces for the threads,
        // summed in order, so that the result does not depend on the thread
        // count.
        // `photons` per light in all, as with photons per light.
        let per_batch = (s.photons * gn as u64).div_ceil(batches as u64);
        let per_piece = per_batch.div_ceil(SHARED_PIECES);
        let mut moments = vec![0.0f32; cells.count * batches * nb * lanes];
        let mut down = vec![vec![0.0f64; batches * nt * 3]; gn];
        let mut events = 0u64;
        // Each piece's private tallies, reused from batch to batch.
        let mut pieces: Vec<Batch> = (0..SHARED_PIECES)
            .map(|_| Batch { moments: vec![0.0; cells.count * nb * lanes], down: vec![0.0; nt * lanes], events: 0 })
            .collect();
        for b in 0..batches {
            if cancel.load(Ordering::Relaxed) {
                return Err(TransportError::Cancelled);
            }
            let first = b as u64 * per_batch;
            let ranges: Vec<(u64, u64)> = (0..SHARED_PIECES)
                .map(|i| (first + (i * per_piece).min(per_batch), first + ((i + 1) * per_piece).min(per_batch)))
                .collect();
            pieces.par_iter_mut().zip(&ranges).for_each(|(piece, &r)| {
                piece.moments.fill(0.0);
                piece.down.fill(0.0);
                for (si, (set, em)) in sets.iter().zip(&ems).enumerate() {
                    self.tally_group_batch(
                        cells,
                        em,
                        depth,
                        lights,
                        stream * 4 + si as u64,
                        (first, per_batch),
                        r,
                        set,
                        piece,
                    );
                }
            });
            let (sum, rest) = pieces.split_first_mut().expect("at least one piece");
            for one in &*rest {
                sum.moments.iter_mut().zip(&one.moments).for_each(|(x, y)| *x += y);
                sum.down.iter_mut().zip(&one.down).for_each(|(x, y)| *x += y);
            }
            events += sum.events + rest.iter().map(|p| p.events).sum::<u64>();
            sum.events = 0;
            rest.iter_mut().for_each(|p| p.events = 0);
            let n = per_batch as f64;
            for q in 0..cells.count {
                for lm in 0..nb {
                    for lane in 0..lanes {
                        let sv = cells.matter[q][lane / gn];
                        let scale = if sv > 0.0 { 1.0 / (n * sv) } else { 0.0 };
                        moments[((q * batches + b) * nb + lm) * lanes + lane] =
                            (sum.moments[(q * nb + lm) * lanes + lane] as f64 * scale) as f32;
                    }
                }
            }
            // f_irra per unit E_perp per texel: the flux over A_texel.
            let [tw, th] = self.vol.tile_size();
            let per = nt as f64 / (n * tw * th);
            for (j, dj) in down.iter_mut().enumerate() {
                for t in 0..nt {
                    for c in 0..3 {
                        dj[(b * nt + t) * 3 + c] = sum.down[t * lanes + c * gn + j] * per;
                    }
                }
            }
            tick();
        }
        Ok((moments, down, events))
    }

    /// Tallies every source's photons: returns the moments of all sources
    /// side by side, `[cell][batch][lm][lane]` (`lane = c * sources +
    /// source`), in radiance units (scaled by each photon's flux over the
    /// cell's volume of scattering voxels: the mean radiance where the cell
    /// scatters), and the bottom-plane values per source and batch,
    /// `[source][batch][texel][c]`, as `f_irra` or `f_back` per unit source.
    fn tally_sources(
        &self,
        cells: &Cells,
        sources: &[(Source, u64, u64)],
        tick: &(dyn Fn() + Sync),
        cancel: &AtomicBool,
    ) -> Result<Tallied, TransportError> {
        let s = &self.settings;
        let gs = &s.gather;
        let nb = gs.bands * gs.bands;
        let batches = gs.batches as u64;
        let gn = sources.len();
        let lanes = 3 * gn;
        let nt = self.texel_count();
        let tile = self.vol.tile_size();
        let area = tile[0] * tile[1];
        let sets = channel_sets(self.vol);
        let mut moments = vec![0.0f32; cells.count * batches as usize * nb * lanes];
        let mut down = vec![vec![0.0f64; batches as usize * nt * 3]; gn];
        let mut events = 0u64;
        // Work items (source, batch), in waves of the thread count so that
        // only a wave's private tallies are held at once.
        let items: Vec<(usize, u64)> = (0..gn).flat_map(|j| (0..batches).map(move |b| (j, b))).collect();
        let wave = rayon::current_num_threads().max(1) * 2;
        for chunk in items.chunks(wave) {
            if cancel.load(Ordering::Relaxed) {
                return Err(TransportError::Cancelled);
            }
            let done: Vec<Batch> = chunk
                .par_iter()
                .map(|&(j, b)| {
                    let (src, stream, photons) = sources[j];
                    let (lo, hi) = (b * photons / batches, (b + 1) * photons / batches);
                    let mut acc: Option<Batch> = None;
                    for (si, set) in sets.iter().enumerate() {
                        // Each channel set draws its own streams.
                        let one = self.tally_batch(cells, src, stream * 4 + si as u64, lo, hi, set);
                        acc = Some(match acc {
                            None => one,
                            Some(mut a) => {
                                a.moments.iter_mut().zip(&one.moments).for_each(|(x, y)| *x += y);
                                a.down.iter_mut().zip(&one.down).for_each(|(x, y)| *x += y);
                                a.events += one.events;
                                a
                            }
                        });
                    }
                    acc.expect("at least one channel set")
                })
                .collect();
            for (&(j, b), batch) in chunk.iter().zip(done) {
                events += batch.events;
                let photons = sources[j].2;
                let n = ((b + 1) * photons / batches - b * photons / batches) as f64;
                // Flux per photon (unit E_perp, or unit radiance below).
                let flux = match sources[j].0 {
                    Source::Light(w) => w.z * area / n,
                    Source::Below => std::f64::consts::PI * area / n,
                };
                for q in 0..cells.count {
                    for lm in 0..nb {
                        for c in 0..3 {
                            let sv = cells.matter[q][c];
                            let scale = if sv > 0.0 { flux / sv } else { 0.0 };
                            let dst = ((q * batches as usize + b as usize) * nb + lm) * lanes + c * gn + j;
                            moments[dst] = (batch.moments[(q * nb + lm) * 3 + c] as f64 * scale) as f32;
                        }
                    }
                }
                // Per unit source per texel: f_irra = flux / (E_perp A_texel),
                // f_back = flux / (pi A_texel).
                let per = match sources[j].0 {
                    Source::Light(w) => w.z * nt as f64 / n,
                    Source::Below => nt as f64 / n,
                };
                let dst = &mut down[j][b as usize * nt * 3..(b as usize + 1) * nt * 3];
                for (d, x) in dst.iter_mut().zip(&batch.down) {
                    *d = x * per;
                }
            }
            tick();
        }
        Ok((moments, down, events))
    }

    /// Gathers the radiance leaving every texel towards view `v` for every
    /// lane: single scattering with the depths `depth` (a light group's
    /// lattice, or exact walks) and the tallied scattered source `moments`.
    /// Returns per texel and lane the value and its standard error,
    /// `[texel][lane]`.
    #[allow(clippy::too_many_arguments)]
    fn gather_view(
        &self,
        v: usize,
        cells: &Cells,
        moments: &[f32],
        depth: Option<&Depth>,
        lights: &[DVec3],
        lanes: usize,
        sband: &mut Vec<f32>,
    ) -> (Vec<f32>, Vec<f32>) {
        let s = &self.settings;
        let gs = &s.gather;
        let vol = self.vol;
        let bands = gs.bands;
        let nb = bands * bands;
        let batches = gs.batches as usize;
        let gn = lanes / 3;
        let wv = self.views.direction(v);
        // The scattered source's bands at this view, per cell:
        // sband[cell][batch][l][lane] = sum_m L_lm Y_lm(w_v).
        let mut y = [0.0f64; 16];
        crate::sh::eval(bands, wv, &mut y).expect("bands within 1..=4");
        let t_start = std::time::Instant::now();
        sband.clear();
        sband.resize(cells.count * batches * bands * lanes, 0.0);
        let per_cell = batches * nb * lanes;
        sband
            .par_chunks_mut(batches * bands * lanes)
            .enumerate()
            .for_each(|(q, out)| sband_cell(out, &moments[q * per_cell..(q + 1) * per_cell], &y, bands, lanes));
        // -w_l . w_v per light: the cosine of the single-scattering angle.
        let cos_l: Vec<f32> = lights.iter().map(|w| (-w.dot(wv)) as f32).collect();
        let [tx, ty] = s.texels;
        let tile = vol.tile_size();
        let (cw, ch) = (tile[0] / tx as f64, tile[1] / ty as f64);
        let top = vol.thickness();
        // Samples per texel side: `texel_samples` per voxel the texel spans,
        // so that every voxel column under a texel is sampled at its own
        // centre grid (a texel two voxels wide sampled once would put its ray
        // on the face between two columns).
        let per_voxel = |w: f64| ((w / vol.voxel_size - 1e-9).ceil() as usize).max(1);
        let (nsx, nsy) = (gs.texel_samples * per_voxel(cw), gs.texel_samples * per_voxel(ch));
        let steps = gs.chord_steps;
        let t_band = t_start.elapsed().as_secs_f64();
        let sband = &sband[..];
        let rays = ViewRays {
            vol,
            cells,
            sband,
            depth,
            cos_l: &cos_l,
            wv,
            tx,
            cw,
            ch,
            top,
            nsx,
            nsy,
            steps,
            gn,
            lanes,
            batches,
            bands,
            delta_m: delta_m_on(&self.settings),
        };
        let rows: Vec<(Vec<f32>, Vec<f32>)> = (0..ty).into_par_iter().map(|row| gather_row(&rays, row)).collect();
        tracing::trace!(band_s = t_band, rays_s = t_start.elapsed().as_secs_f64() - t_band, "gather view {v}");
        let mut val = Vec::with_capacity(tx * ty * lanes);
        let mut se = Vec::with_capacity(tx * ty * lanes);
        for (a, b) in rows {
            val.extend(a);
            se.extend(b);
        }
        (val, se)
    }

    /// Mean and standard error over batches of `[batch][n]` values.
    fn batch_mean(x: &[f64], batches: usize) -> (Vec<f64>, Vec<f64>) {
        let n = x.len() / batches;
        let mut stats = BatchStats::new(n);
        x.chunks_exact(n).for_each(|b| stats.add(b));
        stats.finish()
    }

    /// Work ticks of one gather unit: one per wave of photon batches and one
    /// per view.
    pub(super) fn gather_ticks(&self, sources: usize, group: bool) -> u64 {
        let batches = self.settings.gather.batches as usize;
        if group && self.settings.gather.shared {
            return (batches + self.views.count()) as u64;
        }
        let items = sources * batches;
        let wave = rayon::current_num_threads().max(1) * 2;
        (items.div_ceil(wave) + self.views.count()) as u64
    }

    /// `f_shell` and `f_irra` of light group `u` by the gather estimator.
    pub(super) fn gather_group(
        &self,
        u: usize,
        tick: &(dyn Fn() + Sync),
        cancel: &AtomicBool,
    ) -> Result<Vec<LightUnit>, TransportError> {
        let range = self.group(u);
        let lights: Vec<DVec3> = range.clone().map(|l| self.lights.direction(l)).collect();
        let gn = lights.len();
        let lanes = 3 * gn;
        let cells = Cells::new(self.vol, self.settings.gather.cell);
        let sources: Vec<(Source, u64, u64)> =
            range.clone().map(|l| (Source::Light(self.lights.direction(l)), l as u64, self.settings.photons)).collect();
        let t0 = std::time::Instant::now();
        let depth = match self.settings.gather.lattice {
            0 => Depth::Exact { vol: self.vol, lights: &lights },
            r => Depth::Lattice(Lattice::new(self.vol, &lights, r, self.settings.gather.lattice_z)),
        };
        let t1 = std::time::Instant::now();
        let (moments, down, events) = if self.settings.gather.shared {
            self.tally_group(&cells, &depth, &lights, (1 << 33) + u as u64, tick, cancel)?
        } else {
            self.tally_sources(&cells, &sources, tick, cancel)?
        };
        let t2 = std::time::Instant::now();
        let nt = self.texel_count();
        let nv = self.views.count();
        let mut f_shell = vec![vec![0.0f32; nv * nt * 3]; gn];
        let mut f_shell_se = vec![vec![0.0f32; nv * nt * 3]; gn];
        let mut sband = Vec::new();
        for v in 0..nv {
            if cancel.load(Ordering::Relaxed) {
                return Err(TransportError::Cancelled);
            }
            let (val, se) = self.gather_view(v, &cells, &moments, Some(&depth), &lights, lanes, &mut sband);
            for t in 0..nt {
                for c in 0..3 {
                    for j in 0..gn {
                        f_shell[j][(v * nt + t) * 3 + c] = val[t * lanes + c * gn + j];
                        f_shell_se[j][(v * nt + t) * 3 + c] = se[t * lanes + c * gn + j];
                    }
                }
            }
            tick();
        }
        tracing::debug!(
            lattice_s = (t1 - t0).as_secs_f64(),
            tally_s = (t2 - t1).as_secs_f64(),
            gather_s = t2.elapsed().as_secs_f64(),
            "gather estimator: light group {u}"
        );
        let batches = self.settings.gather.batches as usize;
        let mut out = Vec::with_capacity(gn);
        for (j, (l, shell, shell_se)) in
            range.zip(f_shell.into_iter().zip(f_shell_se)).map(|(l, (a, b))| (l, a, b)).enumerate()
        {
            let (direct, direct_se) = self.direct(self.vol, l as u64, lights[j], false);
            let (dm, ds) = Self::batch_mean(&down[j], batches);
            out.push(LightUnit {
                light: l,
                f_shell: shell,
                f_shell_se: shell_se,
                f_irra: dm.iter().zip(&direct).map(|(a, b)| (a + b) as f32).collect(),
                f_irra_se: ds.iter().zip(&direct_se).map(|(a, b)| (a * a + b * b).sqrt() as f32).collect(),
                f_irra_direct: direct.iter().map(|&x| x as f32).collect(),
                events: if j == 0 { events } else { 0 },
            });
        }
        Ok(out)
    }

    /// `f_core` and `f_back` by the gather estimator.
    pub(super) fn gather_core(
        &self,
        tick: &(dyn Fn() + Sync),
        cancel: &AtomicBool,
    ) -> Result<CoreUnit, TransportError> {
        let unit = self.group_count() as u64;
        let cells = Cells::new(self.vol, self.settings.gather.cell);
        // As many photons as a light group traces: the core pass is one
        // source, and f_core is as visible as f_shell.
        let sources = [(Source::Below, 1 << 32, self.settings.photons * self.settings.light_group as u64)];
        let (moments, down, events) = self.tally_sources(&cells, &sources, tick, cancel)?;
        let nt = self.texel_count();
        let nv = self.views.count();
        let mut f_core = Vec::with_capacity(nv * nt * 3);
        let mut f_core_se = Vec::with_capacity(nv * nt * 3);
        let mut sband = Vec::new();
        // The unscattered light from below, seen through the view rays'
        // (delta-M scaled) extinction.
        let scaled = delta_m_on(&self.settings).then(|| delta_m_scaled(self.vol, self.settings.gather.bands));
        let viewed = scaled.as_ref().unwrap_or(self.vol);
        for v in 0..nv {
            if cancel.load(Ordering::Relaxed) {
                return Err(TransportError::Cancelled);
            }
            let (val, se) = self.gather_view(v, &cells, &moments, None, &[], 3, &mut sband);
            let (direct, direct_se) = self.direct(viewed, unit, self.views.direction(v), true);
            for t in 0..nt * 3 {
                f_core.push((val[t] as f64 + direct[t]) as f32);
                f_core_se.push(((se[t] as f64).powi(2) + direct_se[t].powi(2)).sqrt() as f32);
            }
            tick();
        }
        let (dm, ds) = Self::batch_mean(&down[0], self.settings.gather.batches as usize);
        Ok(CoreUnit {
            f_core,
            f_core_se,
            f_back: dm.iter().map(|&x| x as f32).collect(),
            f_back_se: ds.iter().map(|&x| x as f32).collect(),
            events,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_matches_std() {
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let t = i as f32 * 80.0 / 200_000.0;
            let a = exp_neg(t) as f64;
            let b = (-(t as f64)).exp();
            worst = worst.max((a - b).abs() / b);
        }
        // The argument's own f32 rounding (ulp 7.6e-6 at |y| = 115) bounds
        // what any f32 exp can do from an f32 input: a few 1e-6 at t = 80.
        assert!(worst < 1e-5, "relative error {worst}");
        assert_eq!(exp_neg(0.0), 1.0);
    }

    /// Delta-M keeps what diffusion sees: the scaled medium (scattering
    /// `(1 - f) sigma_s`, asymmetry `(g - f) / (1 - f)`, the moments the
    /// gather uses) has the original reduced scattering `sigma_s (1 - g)`
    /// and absorption, and a view ray's extinction drops by `f sigma_s`.
    /// Back scattering and the switch turned off scale nothing.
    #[test]
    fn delta_m_keeps_the_reduced_scattering() {
        use crate::volume::Voxel;
        let mut vol =
            BaseVolume::filled([2, 1, 1], 0.1, Voxel { sigma_t: [10.0, 20.0, 40.0], albedo: [0.9, 0.99, 0.5], g: 0.8 });
        vol.g[1] = -0.3;
        let scaled = delta_m_scaled(&vol, 3);
        let f = delta_m_fraction(0.8, 3, true);
        assert!((f - 0.512).abs() < 1e-6, "{f}");
        for c in 0..3 {
            let (st, a) = (vol.sigma_t[0][c] as f64, vol.albedo[0][c] as f64);
            let ss = st * a;
            let (ss_m, g_m) = ((1.0 - f as f64) * ss, (0.8 - f as f64) / (1.0 - f as f64));
            assert!((ss_m * (1.0 - g_m) - ss * (1.0 - 0.8)).abs() < 1e-5 * ss, "reduced scattering, channel {c}");
            let st_m = scaled.sigma_t[0][c] as f64;
            assert!((st_m - (st - f as f64 * ss)).abs() < 1e-4 * st, "extinction, channel {c}: {st_m}");
            assert!((st_m - ss_m - st * (1.0 - a)).abs() < 1e-4 * st, "absorption, channel {c}");
            assert_eq!(scaled.sigma_t[1][c], vol.sigma_t[1][c], "g < 0 is not scaled");
        }
        assert_eq!(delta_m_fraction(0.8, 3, false), 0.0);
        assert_eq!(delta_m_fraction(-0.3, 3, true), 0.0);
    }
}

#[cfg(test)]
mod lattice_tests {
    use super::*;
    use crate::volume::Voxel;

    /// The lattice's transmittance at random points against exact voxel
    /// walks, on a volume with two-voxel steps of mesostructure: the error
    /// falls about as the lattice spacing (its kinks and the faces that
    /// light runs along make it first order).
    #[test]
    fn lattice_error_falls_with_its_spacing() {
        let mut vol =
            BaseVolume::filled([8, 8, 6], 0.1, Voxel { sigma_t: [3.0, 5.0, 8.0], albedo: [0.95, 0.9, 0.8], g: 0.3 });
        for i in 0..8 {
            for j in 0..8 {
                for k in 4 + (j * 5) % 3..6 {
                    vol.set(i, j, k, Voxel::EMPTY);
                }
            }
        }
        let hemi = crate::hemisphere::Hemisphere::new(4);
        let lights: Vec<DVec3> = (0..16).map(|l| hemi.direction(l)).collect();
        let mut errs = vec![];
        for (r, z) in [(1usize, 1usize), (2, 1), (4, 1), (1, 2), (1, 4)] {
            let lat = Lattice::new(&vol, &lights, r, z);
            let mut rng = Stream::new(5, 5, 5);
            let mut out = vec![0.0f32; 48];
            let (mut num, mut den) = (0.0f64, 0.0f64);
            let tile = vol.tile_size();
            for _ in 0..3000 {
                let p = DVec3::new(rng.next() * tile[0], rng.next() * tile[1], rng.next() * vol.thickness());
                lat.lookup(p, &mut out);
                for (l, w) in lights.iter().enumerate() {
                    let (tr, _) = super::super::march::transmittance_to_exit(&vol, p, *w);
                    for c in 0..3 {
                        let a = (-(out[c * 16 + l] as f64)).exp();
                        num += (a - tr[c]).powi(2);
                        den += tr[c] * tr[c];
                    }
                }
            }
            errs.push((num / den).sqrt());
        }
        eprintln!("lattice transmittance errors (r, z) = (1,1) (2,1) (4,1) (1,2) (1,4): {errs:?}");
        // Measured 0.152, 0.089, 0.052: ratios 0.58 per halving.
        assert!(errs[0] < 0.2, "{errs:?}");
        assert!(errs[1] < 0.7 * errs[0] && errs[2] < 0.7 * errs[1], "{errs:?}");
        // Levels in z alone: measured 0.137 and 0.126. Less than refining
        // all three axes here, where the steps are lateral and the points
        // uniform; on the jade preset, whose shadow surfaces under grazing
        // lights lie near horizontal, two levels gave as much as `lattice:
        // 2` (BENCHMARKS.md). A level misplaced in z would raise the error.
        assert!(errs[3] < 0.95 * errs[0] && errs[4] < 0.95 * errs[3], "{errs:?}");
    }
}
