//! Helpers the shell transport tests share: a homogeneous slab, a run to
//! completion, and small settings for either estimator.

use srtf::transport::material::Tables;
use srtf::transport::{Estimator, Precompute, Settings};
use srtf::volume::{BaseVolume, Voxel};
use std::sync::atomic::AtomicBool;

/// A 2 x 2 x `layers` homogeneous slab of voxel size `h`.
pub fn slab(layers: usize, h: f64, sigma_t: [f32; 3], albedo: [f32; 3], g: f32) -> BaseVolume {
    BaseVolume::filled([2, 2, layers], h, Voxel { sigma_t, albedo, g })
}

/// Runs a precompute to completion.
pub fn run(vol: &BaseVolume, s: Settings) -> Tables {
    Precompute::new(vol, s).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap()
}

/// Small settings for `estimator`: one texel, every light of the grid in one
/// group (the photon estimator shares photons by multiple importance
/// sampling; the gather walks each view ray once for all of them).
pub fn small(estimator: Estimator, view_n: usize, light_n: usize, photons: u64) -> Settings {
    Settings {
        texels: [1, 1],
        view_n,
        light_n,
        photons,
        light_group: light_n * light_n,
        batches: 16,
        direct_samples: 2,
        seed: 7,
        max_order: 0,
        estimator,
        gather: Default::default(),
    }
}

/// PHYSICS.md's single scattering of a homogeneous slab of thickness `d`:
/// `alpha p(w_v, -w_l) mu_l / (mu_l + mu_v) (1 - exp(-sigma d (1/mu_l + 1/mu_v)))`.
pub fn single_scattering(wl: glam::DVec3, wv: glam::DVec3, sigma: f64, alpha: f64, g: f64, d: f64) -> f64 {
    let p = srtf::phase::hg(-wl.dot(wv), g);
    let k = sigma * d * (1.0 / wl.z + 1.0 / wv.z);
    alpha * p * wl.z / (wl.z + wv.z) * (1.0 - (-k).exp())
}
