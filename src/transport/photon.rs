//! Photon paths with next-event estimation towards every tabulated view.
//!
//! One path is traced for all three colour channels. A path picks one
//! "hero" channel uniformly and samples every free flight with that
//! channel's extinction. Each channel's estimate is weighted by the
//! one-sample balance heuristic over the three channels *at the path level*:
//! `f_c / mean_k(p_k)`, where `p_k` is the product over the path's flights
//! of `sigma_k T_k` (collisions) and `T_k` (escapes), so the weight is
//! bounded by 3 whatever the path's length. (Re-choosing the hero at every
//! flight, with a per-flight correction, is also unbiased but its weights
//! are products of ratios: on a chromatic volume it measured about 85x the
//! variance.) Exact in the piecewise-constant medium: distances come from
//! the voxel walk of [`super::march`].

use super::march::{Exit, transmittance_to_exit, walk};
use crate::phase::{hg, sample_hg};
use crate::sampling::Stream;
use crate::volume::BaseVolume;
use glam::DVec3;

/// Weight below which Russian roulette starts (largest channel).
const RR_THRESHOLD: f64 = 0.1;
/// Hard cap on scattering events per path, a guard against a pathological
/// volume (counted and reported; never reached by the presets).
pub const MAX_EVENTS: u32 = 1_000_000;

/// The result of one free flight.
pub enum Flight {
    /// A real collision at `p` in voxel `idx`.
    Collide {
        /// Collision point, mm (unwrapped coordinates).
        p: DVec3,
        /// Voxel index.
        idx: usize,
        /// Each channel's density of this flight, `sigma_c T_c` (1/mm).
        dens: [f64; 3],
    },
    /// The photon left the slab without colliding.
    Escape {
        /// Which plane it crossed.
        exit: Exit,
        /// Crossing point, mm.
        p: DVec3,
        /// Each channel's probability of this escape, `T_c`.
        dens: [f64; 3],
    },
}

/// Samples a free flight from `p` along `d` with the extinction of channel
/// `hero`, returning every channel's density of the outcome.
#[inline]
pub fn fly(vol: &BaseVolume, p: DVec3, d: DVec3, hero: usize, rng: &mut Stream) -> Flight {
    let target = -(1.0 - rng.next()).ln();
    let mut tau = [0.0f64; 3];
    let mut hit: Option<(f64, usize, [f64; 3])> = None;
    let (exit, t_end) = walk(vol, p, d, |idx, t0, t1| {
        let s = vol.sigma_t[idx];
        let len = t1 - t0;
        let sh = s[hero] as f64;
        if sh > 0.0 && tau[hero] + sh * len >= target {
            let dt = (target - tau[hero]) / sh;
            for c in 0..3 {
                tau[c] += s[c] as f64 * dt;
            }
            hit = Some((t0 + dt, idx, [s[0] as f64, s[1] as f64, s[2] as f64]));
            return false;
        }
        for c in 0..3 {
            tau[c] += s[c] as f64 * len;
        }
        true
    });
    let tr = [(-tau[0]).exp(), (-tau[1]).exp(), (-tau[2]).exp()];
    match hit {
        Some((t, idx, sigma)) => {
            Flight::Collide { p: p + d * t, idx, dens: [sigma[0] * tr[0], sigma[1] * tr[1], sigma[2] * tr[2]] }
        }
        None => Flight::Escape { exit, p: p + d * t_end, dens: tr },
    }
}

/// A path's channel weights under the path-level balance heuristic:
/// `w_c = alb_c l_c / mean_k(a_k l_k)`, with `l_c` the product of channel
/// `c`'s flight densities (rescaled freely: only ratios matter), `a_c` a
/// per-channel prefix density (1 for a plain source; the light-group
/// mixture's first-collision density otherwise) and `alb_c` the product of
/// albedos and roulette factors.
#[derive(Clone, Copy, Debug)]
pub struct PathWeights {
    /// Prefix density per channel.
    pub a: [f64; 3],
    /// Product of flight densities per channel (relative).
    pub l: [f64; 3],
    /// Product of albedos and roulette factors per channel.
    pub alb: [f64; 3],
}

impl PathWeights {
    /// Weights of a path from a plain source.
    pub fn plain() -> PathWeights {
        PathWeights { a: [1.0; 3], l: [1.0; 3], alb: [1.0; 3] }
    }

    /// Multiplies in one flight's densities.
    #[inline]
    pub fn push(&mut self, dens: [f64; 3]) {
        let mut m = 0.0f64;
        for c in 0..3 {
            self.l[c] *= dens[c];
            m = m.max(self.l[c]);
        }
        if m > 0.0 && !(1e-100..=1e100).contains(&m) {
            for c in 0..3 {
                self.l[c] /= m;
            }
        }
    }

    /// The current weight of each channel.
    #[inline]
    pub fn weights(&self) -> [f64; 3] {
        let norm = (self.a[0] * self.l[0] + self.a[1] * self.l[1] + self.a[2] * self.l[2]) / 3.0;
        if norm <= 0.0 {
            return [0.0; 3];
        }
        [self.alb[0] * self.l[0] / norm, self.alb[1] * self.l[1] / norm, self.alb[2] * self.l[2] / norm]
    }
}

/// Where a path's tallies go: one batch's accumulators for a group of light
/// directions (or for the core pass, a group of one), texel order
/// `ty * TX + tx`.
pub struct Tally<'a> {
    /// Light directions in the group (1 for the core pass).
    pub groups: usize,
    /// Texels along x and y.
    pub texels: [usize; 2],
    /// Tile size, mm.
    pub tile: [f64; 2],
    /// View directions (unit, upper hemisphere) and `1 / mu_v` for each.
    pub views: &'a [(DVec3, f64)],
    /// Radiance accumulator `[view][texel][light in group][channel]` (the
    /// lights of one texel side by side, so that a collision's tallies touch
    /// few cache lines), in units of the path's weight (scaled by the caller).
    pub radiance: &'a mut [f32],
    /// Downward flux through the bottom plane `[light in group][texel][channel]`,
    /// in units of the path's weight.
    pub down: &'a mut [f64],
}

/// Texel index (`ty * TX + tx`) of a point on a plane, x and y wrapped into
/// a tile of size `tile` split into `texels`.
#[inline]
pub fn texel_index(p: DVec3, tile: [f64; 2], texels: [usize; 2]) -> usize {
    let fx = (p.x / tile[0]).rem_euclid(1.0);
    let fy = (p.y / tile[1]).rem_euclid(1.0);
    let i = ((fx * texels[0] as f64) as usize).min(texels[0] - 1);
    let j = ((fy * texels[1] as f64) as usize).min(texels[1] - 1);
    j * texels[0] + i
}

impl Tally<'_> {
    /// Texel index of a point on a plane (x, y wrapped into the tile).
    #[inline]
    pub fn texel(&self, p: DVec3) -> usize {
        texel_index(p, self.tile, self.texels)
    }
}

/// Traces one photon from `p` along `d` with unit weights, tallying NEE
/// radiance towards every view at every collision and the downward flux
/// through the bottom plane of photons that have collided at least once.
/// Paths count at most `max_order` scattering events (0: no limit but
/// [`MAX_EVENTS`]); the unscattered part is order 0.
/// Returns the number of collisions.
pub fn trace(vol: &BaseVolume, p: DVec3, d: DVec3, max_order: u32, rng: &mut Stream, tally: &mut Tally) -> u32 {
    let hero = ((rng.next() * 3.0) as usize).min(2);
    follow(vol, p, d, hero, &[1.0; 3], PathWeights::plain(), 0, max_order, rng, tally)
}

/// Adds a bottom-plane crossing at `q` to the downward-flux tally.
#[inline]
fn tally_down(tally: &mut Tally, coef: &[f32], w: [f64; 3], q: DVec3) {
    let nt = tally.texels[0] * tally.texels[1];
    let t = tally.texel(q);
    for j in 0..coef.len() / 3 {
        for c in 0..3 {
            tally.down[(j * nt + t) * 3 + c] += coef[j * 3 + c] as f64 * w[c];
        }
    }
}

/// After the last allowed scattering at `p` (phase asymmetry `g`, incoming
/// direction `d`): light it sends down through the bottom plane without
/// scattering again is still of the orders counted.
fn last_flight_down(
    vol: &BaseVolume,
    p: DVec3,
    d: DVec3,
    g: f64,
    hero: usize,
    coef: &[f32],
    mut pw: PathWeights,
    rng: &mut Stream,
    tally: &mut Tally,
) {
    let d = sample_hg(d, g, rng.next2()).0;
    if let Flight::Escape { exit: Exit::Bottom, p: q, dens } = fly(vol, p, d, hero, rng) {
        pw.push(dens);
        tally_down(tally, coef, pw.weights(), q);
    }
}

/// Follows a path from `p` along `d` after `events` collisions: free flights
/// with channel `hero`, NEE towards every view at every collision and the
/// downward flux through the bottom plane (once the path has collided).
/// Each tally is the path's channel weights times the per-light factors
/// `coef` (`[light][c]`, one light per tally group).
fn follow(
    vol: &BaseVolume,
    mut p: DVec3,
    mut d: DVec3,
    hero: usize,
    coef: &[f32],
    mut pw: PathWeights,
    mut events: u32,
    max_order: u32,
    rng: &mut Stream,
    tally: &mut Tally,
) -> u32 {
    let max_events = if max_order == 0 { MAX_EVENTS } else { max_order.min(MAX_EVENTS) };
    let g_n = coef.len() / 3;
    let nt = tally.texels[0] * tally.texels[1];
    loop {
        match fly(vol, p, d, hero, rng) {
            Flight::Escape { exit, p: q, dens } => {
                if exit == Exit::Bottom && events > 0 {
                    pw.push(dens);
                    tally_down(tally, coef, pw.weights(), q);
                }
                return events;
            }
            Flight::Collide { p: q, idx, dens } => {
                events += 1;
                p = q;
                pw.push(dens);
                let alpha = vol.albedo[idx];
                let g = vol.g[idx] as f64;
                for c in 0..3 {
                    pw.alb[c] *= alpha[c] as f64;
                }
                let w = pw.weights();
                // Next-event estimation towards each tabulated view.
                for (v, &(wv, inv_mu)) in tally.views.iter().enumerate() {
                    let ph = hg(d.dot(wv), g);
                    let (tr, t) = transmittance_to_exit(vol, p, wv);
                    let texel = tally.texel(p + wv * t);
                    let b = [
                        (w[0] * ph * tr[0] * inv_mu) as f32,
                        (w[1] * ph * tr[1] * inv_mu) as f32,
                        (w[2] * ph * tr[2] * inv_mu) as f32,
                    ];
                    // A rank-one update of the group's row: contiguous, vectorisable.
                    let base0 = (v * nt + texel) * g_n * 3;
                    let row = &mut tally.radiance[base0..base0 + g_n * 3];
                    for (dst, w3) in row.chunks_exact_mut(3).zip(coef.chunks_exact(3)) {
                        dst[0] += w3[0] * b[0];
                        dst[1] += w3[1] * b[1];
                        dst[2] += w3[2] * b[2];
                    }
                }
                let m = w[0].max(w[1]).max(w[2]);
                if m <= 0.0 {
                    return events;
                }
                if events >= max_events {
                    last_flight_down(vol, p, d, g, hero, coef, pw, rng, tally);
                    return events;
                }
                if m < RR_THRESHOLD {
                    let r = m / RR_THRESHOLD;
                    if rng.next() >= r {
                        return events;
                    }
                    for c in 0..3 {
                        pw.alb[c] /= r;
                    }
                }
                d = sample_hg(d, g, rng.next2()).0;
            }
        }
    }
}

/// Traces one photon of a light *group* with multiple importance sampling
/// over the group's light directions, so that every photon contributes to
/// every light of the group (unbiased for each).
///
/// Technique `k` starts at `p0` on the reference plane moving along
/// `-lights[k]`. The first collision `x1` and the first scattered direction
/// `d1` have, under technique `j`, the density
/// `p_j(x1) = mean_c(sigma_c T_jc(x1)) / (A_tile mu_j)` times
/// `hg(-w_j . d1)`; with every technique used equally often (balance
/// heuristic over techniques and hero channels), light `j`'s channel `c`
/// weighs the path by `sigma_c T_jc(x1) alpha_c hg(-w_j . d1)` (the
/// per-light factor) times the later flights' channel-`c` density, over the
/// mixture of all of them ([`PathWeights`] with prefix
/// `a_c = mean_i(sigma_c T_ic(x1) hg(-w_i . d1) / (A_tile mu_i))`). The NEE
/// at `x1` uses the marginal over `x1` alone. Everything after `x1` is
/// shared by all lights up to the per-light factor. The transmittances
/// `T_jc(x1)` towards every light are exact voxel walks.
///
/// Returns the number of collisions (0 if the photon crossed the shell
/// unscattered: that part is computed deterministically by the caller).
pub fn trace_group(
    vol: &BaseVolume,
    lights: &[DVec3],
    k: usize,
    p0: DVec3,
    tile_area: f64,
    max_order: u32,
    rng: &mut Stream,
    tally: &mut Tally,
) -> u32 {
    let g_n = lights.len();
    let nt = tally.texels[0] * tally.texels[1];
    // One hero channel for the whole path (the first flight included).
    let hero = ((rng.next() * 3.0) as usize).min(2);
    let (x1, idx) = match fly(vol, p0, -lights[k], hero, rng) {
        Flight::Escape { .. } => return 0,
        Flight::Collide { p, idx, .. } => (p, idx),
    };
    let sigma = vol.sigma_t[idx];
    let alpha = vol.albedo[idx];
    let g = vol.g[idx] as f64;
    // Transmittance towards every light, and each technique's density of x1.
    let mut tl = vec![[0.0f64; 3]; g_n];
    let mut q1 = 0.0;
    for j in 0..g_n {
        tl[j] = transmittance_to_exit(vol, x1, lights[j]).0;
        let st = (0..3).map(|c| sigma[c] as f64 * tl[j][c]).sum::<f64>() / 3.0;
        q1 += st / (tile_area * lights[j].z) / g_n as f64;
    }
    // NEE at x1 towards every view, for every light of the group.
    for (v, &(wv, inv_mu)) in tally.views.iter().enumerate() {
        let (tr, t) = transmittance_to_exit(vol, x1, wv);
        let texel = tally.texel(x1 + wv * t);
        for j in 0..g_n {
            let ph = hg(-lights[j].dot(wv), g);
            let base = ((v * nt + texel) * g_n + j) * 3;
            for c in 0..3 {
                tally.radiance[base + c] +=
                    (sigma[c] as f64 * tl[j][c] * alpha[c] as f64 / q1 * ph * tr[c] * inv_mu) as f32;
            }
        }
    }
    // First scattered direction from technique k's phase lobe. Under
    // technique j and hero c the path so far has density
    // sigma_c T_jc / (A mu_j) * hg_j; the mixture over (j, c) is
    // mean_c(a_c l_c) with a_c = mean_j(sigma_c T_jc hg_j / (A mu_j)) and l_c
    // the later flights' densities, which `PathWeights` carries.
    let d1 = sample_hg(-lights[k], g, rng.next2()).0;
    let mut a = [0.0f64; 3];
    let mut coef = vec![0.0f32; g_n * 3];
    for j in 0..g_n {
        let ph = hg(-lights[j].dot(d1), g);
        for c in 0..3 {
            let st = sigma[c] as f64 * tl[j][c];
            a[c] += st * ph / (tile_area * lights[j].z) / g_n as f64;
            coef[j * 3 + c] = (st * alpha[c] as f64 * ph) as f32;
        }
    }
    let pw = PathWeights { a, l: [1.0; 3], alb: [1.0; 3] };
    if max_order == 1 {
        // x1 was the last allowed scattering: only its direct way down counts.
        if let Flight::Escape { exit: Exit::Bottom, p: q, dens } = fly(vol, x1, d1, hero, rng) {
            let mut pw = pw;
            pw.push(dens);
            tally_down(tally, &coef, pw.weights(), q);
        }
        return 1;
    }
    follow(vol, x1, d1, hero, &coef, pw, 1, max_order, rng, tally)
}
