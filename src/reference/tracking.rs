//! Free-flight sampling (delta tracking) and transmittance estimation (ratio
//! tracking) through the layered slab, one colour channel at a time.
//!
//! Both run layer by layer against that layer's majorant (see
//! [`super::slab`]): a tentative step that would leave the layer stops at its
//! boundary and restarts in the next layer with that layer's majorant, which
//! is exact because exponential free paths are memoryless. Inside the core
//! (homogeneous) the majorant is `sigma_t` itself, so every tentative
//! collision there is real.
//!
//! Written for the reference alone: it shares nothing with the precompute's
//! transport beyond the volume lookup.

use glam::DVec3;

use super::slab::{Medium, Point, Region, Slab};
use crate::sampling::Stream;

/// Ratio tracking runs against this multiple of the layer majorant. With a
/// majorant equal to `sigma_t` (a homogeneous layer) ratio tracking gives a
/// 0-or-1 estimate; twice that gives factors of at least 1/2 per tentative
/// collision and a variance of `exp(-1.5 tau) - exp(-2 tau)` instead of
/// `exp(-tau) - exp(-2 tau)`, for twice the steps. Any value >= 1 is unbiased.
pub(crate) const RATIO_MAJORANT_SCALE: f64 = 2.0;

/// Below this running transmittance, ratio tracking plays Russian roulette
/// (survival probability `T / RR_TRANSMITTANCE`, unbiased).
pub(crate) const RR_TRANSMITTANCE: f64 = 0.1;

/// How a free flight ended.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Flight {
    /// A real collision at the point, in this medium.
    Collision(Medium),
    /// The path crossed the reference plane upward: it leaves the scene.
    Escaped,
    /// The path crossed the shell's bottom plane into an opaque region.
    EnteredBelow,
    /// The path travels on forever without interacting (downward in a core
    /// of zero extinction): it contributes nothing more. Exact, not a bias.
    Lost,
    /// The event budget ran out (a safeguard against pathological paths;
    /// counted and reported, since it biases low).
    Truncated,
}

/// Samples the next real collision from `pt` along `d` for channel `c` by
/// delta tracking; `pt` ends at the collision or boundary. Each tentative
/// collision costs one unit of `budget`.
pub(crate) fn free_flight(
    slab: &Slab,
    pt: &mut Point,
    d: DVec3,
    c: usize,
    rng: &mut Stream,
    budget: &mut u64,
) -> Flight {
    loop {
        if pt.layer >= slab.top_layer() {
            return Flight::Escaped;
        }
        if pt.layer < 0 && matches!(slab.below, Region::Opaque { .. }) {
            return Flight::EnteredBelow;
        }
        let maj = slab.majorant(pt.layer, c);
        let tb = slab.boundary_distance(pt, d);
        let t = if maj > 0.0 { -(1.0 - rng.next()).ln() / maj } else { f64::INFINITY };
        if t >= tb {
            if !tb.is_finite() {
                return Flight::Lost;
            }
            slab.cross(pt, d, tb);
            continue;
        }
        slab.advance(pt, d, t);
        if *budget == 0 {
            return Flight::Truncated;
        }
        *budget -= 1;
        let m = slab.medium(pt, c);
        // In the core m.sigma_t == maj: always real. Otherwise real with
        // probability sigma_t / majorant, null (continue straight) else.
        if pt.layer < 0 || rng.next() * maj < m.sigma_t {
            return Flight::Collision(m);
        }
    }
}

/// Estimates the transmittance from `pt` along `w` (towards a distant light)
/// to the reference plane for channel `c`, by ratio tracking with Russian
/// roulette. Returns 0 when the ray goes down into an opaque region or
/// travels forever through a medium; returns 0 and sets `truncated` when the
/// budget runs out.
pub(crate) fn transmittance(
    slab: &Slab,
    mut pt: Point,
    w: DVec3,
    c: usize,
    rng: &mut Stream,
    budget: &mut u64,
    truncated: &mut bool,
) -> f64 {
    let mut tr = 1.0;
    loop {
        if pt.layer >= slab.top_layer() {
            return tr;
        }
        if pt.layer < 0 && matches!(slab.below, Region::Opaque { .. }) {
            return 0.0;
        }
        let maj = slab.majorant(pt.layer, c) * RATIO_MAJORANT_SCALE;
        let tb = slab.boundary_distance(&pt, w);
        if !tb.is_finite() {
            // Never leaves this layer: through vacuum the light arrives
            // unattenuated; through any medium over an infinite (periodic,
            // so recurring) path it is extinguished.
            return if maj > 0.0 { 0.0 } else { tr };
        }
        let t = if maj > 0.0 { -(1.0 - rng.next()).ln() / maj } else { f64::INFINITY };
        if t >= tb {
            slab.cross(&mut pt, w, tb);
            continue;
        }
        slab.advance(&mut pt, w, t);
        if *budget == 0 {
            *truncated = true;
            return 0.0;
        }
        *budget -= 1;
        tr *= 1.0 - slab.medium(&pt, c).sigma_t / maj;
        if tr < RR_TRANSMITTANCE {
            if rng.next() * RR_TRANSMITTANCE >= tr {
                return 0.0;
            }
            tr = RR_TRANSMITTANCE;
        }
    }
}
