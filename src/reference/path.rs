//! The path estimator: radiance leaving the reference plane at one point
//! towards the camera, for one colour channel.
//!
//! The camera ray enters at the reference plane going along `-w_v`. At each
//! real collision (photon moving along `d`, medium albedo `a`, HG `g`), next
//! event estimation adds, for each directional light,
//! `weight * a * hg(dot(d, w_l), g) * Tr(to the light) * E_perp`; then the
//! path scatters (weight *= a, direction sampled from HG: its pdf equals the
//! phase function, so nothing else enters the weight). A path that crosses
//! the bottom plane into the source region adds `weight * L_source` and ends;
//! one that leaves through the reference plane ends (index-matched, no
//! emitters above).

use glam::DVec3;

use super::slab::{Point, Region, Slab};
use super::tracking::{Flight, free_flight, transmittance};
use crate::phase::{hg, sample_hg};
use crate::sampling::Stream;

/// Below this path weight, Russian roulette (survival probability
/// `weight / RR_WEIGHT`, after which the weight is `RR_WEIGHT`: unbiased).
pub(crate) const RR_WEIGHT: f64 = 0.1;

/// Most tentative collisions (free flights and shadow rays together) one
/// path may take before it is cut off and counted as truncated. Generous:
/// 2^26 steps are about a minute of one core; no physical scene in the
/// intended range comes near it.
pub(crate) const MAX_EVENTS: u64 = 1 << 26;

/// A directional light prepared for one channel's estimator.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LightDir {
    /// Direction towards the light, base-volume frame, unit.
    pub w_l: DVec3,
    /// `E_perp` per channel.
    pub e: [f64; 3],
}

/// Counters of one or more paths.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct PathCounters {
    /// Real collisions.
    pub collisions: u64,
    /// Paths cut off by [`MAX_EVENTS`].
    pub truncated: u64,
}

/// Everything a path needs besides its start and random stream.
pub(crate) struct Estimator<'a> {
    /// The slab.
    pub slab: &'a Slab<'a>,
    /// Directional lights.
    pub lights: &'a [LightDir],
    /// Direction towards the camera, base-volume frame, unit, z > 0.
    pub w_v: DVec3,
    /// Largest number of scattering events (None: unlimited).
    pub max_depth: Option<u32>,
}

impl Estimator<'_> {
    /// One sample of the radiance leaving the reference plane at `(x, y)`
    /// (mm, inside the tile) towards the camera, channel `c`.
    pub fn radiance(&self, x: f64, y: f64, c: usize, rng: &mut Stream, counters: &mut PathCounters) -> f64 {
        let slab = self.slab;
        let mut pt = Point { p: DVec3::new(x, y, slab.plane(slab.top_layer())), layer: slab.top_layer() - 1 };
        let mut d = -self.w_v;
        let mut weight = 1.0f64;
        let mut l = 0.0f64;
        let mut depth = 0u32;
        let mut budget = MAX_EVENTS;
        let mut truncated = false;
        loop {
            let m = match free_flight(slab, &mut pt, d, c, rng, &mut budget) {
                Flight::Collision(m) => m,
                Flight::Escaped | Flight::Lost => break,
                Flight::Truncated => {
                    truncated = true;
                    break;
                }
                Flight::EnteredBelow => {
                    if let Region::Opaque { radiance } = slab.below {
                        l += weight * radiance[c];
                    }
                    break;
                }
            };
            counters.collisions += 1;
            if self.max_depth.is_some_and(|n| depth >= n) {
                break;
            }
            depth += 1;
            if m.albedo > 0.0 {
                for light in self.lights {
                    if light.e[c] <= 0.0 {
                        continue;
                    }
                    let p = hg(d.dot(light.w_l), m.g);
                    let tr = transmittance(slab, pt, light.w_l, c, rng, &mut budget, &mut truncated);
                    l += weight * m.albedo * p * tr * light.e[c];
                }
            }
            if truncated {
                break;
            }
            if self.max_depth.is_some_and(|n| depth >= n) {
                // The last allowed scattering: light from a diffuse source
                // below reaching this point without scattering again is of
                // the orders counted (at most `max_depth` events).
                if let Region::Opaque { radiance } = slab.below {
                    weight *= m.albedo;
                    d = sample_hg(d, m.g, rng.next2()).0;
                    if let Flight::EnteredBelow = free_flight(slab, &mut pt, d, c, rng, &mut budget) {
                        l += weight * radiance[c];
                    }
                }
                break;
            }
            weight *= m.albedo;
            if weight < RR_WEIGHT {
                if rng.next() * RR_WEIGHT >= weight {
                    break;
                }
                weight = RR_WEIGHT;
            }
            d = sample_hg(d, m.g, rng.next2()).0;
        }
        if truncated {
            counters.truncated += 1;
        }
        l
    }
}
