//! The core's exitance on a homogeneous sphere, against an exact light
//! tracer (`srtf bench exitance`).
//!
//! Under an empty shell (`f_shell = f_back = 0`, `f_core = 1`, all light
//! entering unscattered) the model's rendered core term is `L_c / pi`
//! times a Lambertian lobe, so `pi L_c(w_l)` at a vertex is the model's
//! exitance there. For a homogeneous, index-matched sphere the exact
//! exitance is a function of the angle `psi` between the surface normal and
//! the light alone, which [`exact`] computes by tracing photons (analytic
//! geometry, the medium's own phase function; every photon that scatters at
//! least once is tallied where it leaves). Comparing the two bin by bin,
//! for a few SH band counts of `L_c`, separates the core transport and its
//! per-vertex SH over light directions from the shell tables and the
//! renderer: the lit side checks the transport, the far side shows what the
//! SH of a function spanning orders of magnitude over the light sphere can
//! carry.

use std::f64::consts::PI;

use glam::DVec3;
use rayon::prelude::*;

use crate::object::ObjectAsset;
use crate::phase::sample_hg;
use crate::sampling::Stream;
use crate::scene::HomogeneousCore;

/// The exitance per unit `E_perp` of light along `-z` onto a sphere of
/// `radius` mm of `core`, in `bins` bins equal in `cos psi` (bin 0 at the
/// lit pole), from `photons` photons per channel: (mean, standard error)
/// per bin and channel. Deterministic: photon `i` of channel `c` draws from
/// the stream `(seed, c, i)`, and chunks are summed in order.
pub fn exact(
    core: &HomogeneousCore,
    radius: f64,
    bins: usize,
    photons: u64,
    seed: u64,
) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let l = DVec3::Z;
    let (t, b) = (DVec3::X, DVec3::Y);
    let mut mean = vec![[0.0f64; 3]; bins];
    let mut se = vec![[0.0f64; 3]; bins];
    let area = 4.0 * PI * radius * radius / bins as f64;
    let flux = PI * radius * radius;
    for c in 0..3 {
        let st = core.sigma_s[c] as f64 + core.sigma_a[c] as f64;
        if !(st > 0.0) {
            continue;
        }
        let albedo = core.sigma_s[c] as f64 / st;
        const CHUNK: u64 = 4096;
        let parts: Vec<(Vec<f64>, Vec<f64>)> = (0..photons.div_ceil(CHUNK))
            .into_par_iter()
            .map(|k| {
                let (mut s1, mut s2) = (vec![0.0f64; bins], vec![0.0f64; bins]);
                for i in k * CHUNK..((k + 1) * CHUNK).min(photons) {
                    let mut rng = Stream::new(seed, c as u64, i);
                    let [u, v] = rng.next2();
                    let r = radius * u.sqrt();
                    let phi = 2.0 * PI * v;
                    let mut x = t * (r * phi.cos()) + b * (r * phi.sin()) + l * (radius * radius - r * r).sqrt();
                    let mut d = -l;
                    let (mut w, mut scattered) = (1.0f64, false);
                    loop {
                        // The exit along d from x (inside the sphere).
                        let bq = x.dot(d);
                        let cq = x.length_squared() - radius * radius;
                        let exit = -bq + (bq * bq - cq).max(0.0).sqrt();
                        let s = -(1.0 - rng.next()).ln() / st;
                        if s >= exit {
                            if scattered {
                                let p = (x + d * exit) / radius;
                                let bin = ((1.0 - p.dot(l).clamp(-1.0, 1.0)) / 2.0 * bins as f64) as usize;
                                let bin = bin.min(bins - 1);
                                s1[bin] += w;
                                s2[bin] += w * w;
                            }
                            break;
                        }
                        x += d * s;
                        scattered = true;
                        w *= albedo;
                        if w < 0.05 {
                            if rng.next() < 0.5 {
                                break;
                            }
                            w *= 2.0;
                        }
                        d = sample_hg(d, core.g as f64, rng.next2()).0;
                    }
                }
                (s1, s2)
            })
            .collect();
        let n = photons.max(1) as f64;
        let scale = flux / area;
        for bin in 0..bins {
            let s1: f64 = parts.iter().map(|p| p.0[bin]).sum();
            let s2: f64 = parts.iter().map(|p| p.1[bin]).sum();
            let m = s1 / n;
            mean[bin][c] = m * scale;
            se[bin][c] = ((s2 / n - m * m).max(0.0) / n).sqrt() * scale;
        }
    }
    (mean, se)
}

/// The flux (per unit `E_perp`, mm^2) that crosses a sphere of `radius` mm
/// with extinction `sigma_t` without a collision, by quadrature over the
/// projected disc (chord `2 sqrt(R^2 - r^2)` at radius `r`).
pub fn unscattered_flux(radius: f64, sigma_t: f64) -> f64 {
    let n = 20_000;
    (0..n)
        .map(|k| {
            let r = radius * (k as f64 + 0.5) / n as f64;
            let chord = 2.0 * (radius * radius - r * r).sqrt();
            2.0 * PI * r * (-sigma_t * chord).exp() * radius / n as f64
        })
        .sum()
}

/// The model's exitance `pi L_c(light)` of `object` (a sphere about the
/// origin), averaged over the vertices in each of `bins` bins equal in
/// `cos psi`, `psi` the angle between a vertex's direction from the centre
/// and `light`.
pub fn model(object: &ObjectAsset, light: DVec3, bins: usize) -> Vec<[f64; 3]> {
    let lookup = object.core_lookup(light);
    let mut sum = vec![[0.0f64; 3]; bins];
    let mut count = vec![0usize; bins];
    for (v, p) in object.mesh.positions.iter().enumerate() {
        let n = p.as_dvec3().normalize_or_zero();
        let bin = (((1.0 - n.dot(light)) / 2.0 * bins as f64) as usize).min(bins - 1);
        let lc = object.core_at(v, &lookup);
        for c in 0..3 {
            sum[bin][c] += PI * lc[c];
        }
        count[bin] += 1;
    }
    for (s, &n) in sum.iter_mut().zip(&count) {
        for x in s.iter_mut() {
            *x /= n.max(1) as f64;
        }
    }
    sum
}

/// The centre of bin `b` of `bins` bins equal in `cos psi`, degrees.
pub fn bin_psi_deg(b: usize, bins: usize) -> f64 {
    (1.0 - 2.0 * (b as f64 + 0.5) / bins as f64).acos().to_degrees()
}
