//! The shell transport precompute: `f_shell`, `f_core`, `f_irra` and, beyond
//! the paper, `f_back`, exactly as PHYSICS.md defines them, with a standard
//! error for every tabulated value.
//!
//! # Estimator
//! Light tracing with next-event estimation (NEE) towards every tabulated
//! view direction, in the exact piecewise-constant medium:
//! - For light direction `w_l`, photons start uniformly over one tile of the
//!   reference plane moving along `-w_l`, each carrying `mu_l A_tile / N` of
//!   flux (unit `E_perp`). At every real collision the photon's scattered
//!   radiance towards each view `w_v` is added to the texel where the ray
//!   `x + t w_v` crosses the reference plane:
//!   `alpha p(d . w_v) T(x -> plane) / (A_texel mu_v)` times its weight. The
//!   texel is found from the exit point, so the tally is exactly the
//!   footprint average (box filter) PHYSICS.md asks for.
//! - Photons that cross the bottom plane after scattering add their flux to
//!   `f_irra` there; the unscattered beam's part of `f_irra` is computed
//!   deterministically (stratified points on each texel's footprint on the
//!   bottom plane, exact transmittance towards the light).
//! - The core pass does the same for a uniform diffuse source of radiance 1
//!   entering through the bottom plane (cosine-distributed photons): NEE gives
//!   `f_core`'s scattered part, photons returning down through the bottom give
//!   `f_back`, and the unscattered part of `f_core` (the source seen through
//!   the shell) is again deterministic.
//! - The lights of a group (`light_group`, default all 64) share their
//!   photons: multiple importance sampling over the group's light directions
//!   at the first collision makes every photon an unbiased sample for every
//!   light of the group ([`photon::trace_group`]). The three colour channels
//!   share one path by a path-level balance heuristic ([`photon`] module docs).
//!
//! This estimator (`Estimator::Photon`) is unbiased: no angular or spatial
//! binning beyond the texel box filter that is part of the definition, and it
//! is the reference the other one is measured against. The [`gather`]
//! estimator (`Estimator::Gather`, the default) computes single scattering
//! deterministically and shares photon-tallied angular moments across
//! texels: on the jade preset at the paper's resolution 0.97 % relative
//! noise in about 38 s on two cores where this one reaches about 50 % in
//! 30 s, with a discretisation bias (about 3 % RMS per entry there, under
//! 1 % in rendered frames) that falls as its parameters are refined and is
//! measured against this one (BENCHMARKS.md). Both estimators' errors go to
//! zero as their parameters grow, and each value's standard error comes
//! from independent batches of photons.
//!
//! # Work units and determinism
//! The unit of work is one group of light directions (one light with
//! `light_group = 1`), and one more unit for the core pass. A unit's photons draw from streams keyed by `(seed, unit, photon)`
//! and are summed batch by batch in a fixed order, so a unit's result is the
//! same whatever the thread count, and units can be run, checkpointed and
//! resumed independently (see [`Precompute::run_unit`]).

pub mod checkpoint;
pub mod gather;
pub mod march;
pub mod material;
pub mod photon;

use crate::hemisphere::Hemisphere;
use crate::sampling::Stream;
use crate::stats::BatchStats;
use crate::volume::BaseVolume;
use glam::DVec3;
use photon::{Tally, trace};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Changes whenever the estimator's results or a unit's layout change
/// (2: a light unit carries the unscattered part of `f_irra`).
pub const ESTIMATOR_VERSION: &str = "nee-groupmis-pathmis-2";

/// Largest accumulator (light group x views x texels x 3 values) a unit may
/// hold: 2^30 f32 values, 4 GiB.
pub const MAX_ACCUMULATOR: usize = 1 << 30;

/// Resolutions and sample budgets of a precompute.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Settings {
    /// Texels along x and y over one tile (the paper: 64 x 64).
    pub texels: [usize; 2],
    /// View directions: an `n x n` hemisphere grid (the paper: 8 x 8; the
    /// default 9 x 9, so that the pole, normal incidence, is a sample:
    /// [`DEFAULT_DIRECTIONS`]).
    pub view_n: usize,
    /// Light directions: an `n x n` hemisphere grid (as `view_n`).
    pub light_n: usize,
    /// Photons per light direction. A group of `light_group` lights traces
    /// `photons * light_group` photons, each of which contributes to every
    /// light of the group; the core pass traces as many. The default depends
    /// on the estimator ([`default_photons`]).
    pub photons: u64,
    /// Light directions per work unit, sharing photons by multiple importance
    /// sampling (1: every light on its own; the default: all of them).
    #[serde(default = "default_group")]
    pub light_group: usize,
    /// Independent batches per unit, for standard errors (at least 2).
    pub batches: u32,
    /// Stratified points per texel side for the unscattered terms.
    pub direct_samples: usize,
    /// Seed of every random stream.
    pub seed: u64,
    /// Highest scattering order counted (0: all). Diagnostics and oracles:
    /// 1 gives single scattering alone.
    #[serde(default)]
    pub max_order: u32,
    /// Which estimator fills the tables. Absent in files written before the
    /// gather estimator existed, which were all made by the photon one.
    #[serde(default = "legacy_estimator")]
    pub estimator: Estimator,
    /// Settings of the gather estimator.
    #[serde(default)]
    pub gather: gather::GatherSettings,
}

/// The estimators of the shell transport.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimator {
    /// Light tracing with next-event estimation ([`photon`]): unbiased, and
    /// the reference the gather estimator's discretisation is measured
    /// against.
    Photon,
    /// Deterministic single scattering and photon-tallied angular moments,
    /// gathered along view rays ([`gather`]): the default; far less noise
    /// for the time, with a measured discretisation bias (BENCHMARKS.md).
    Gather,
}

/// The default photons per light of each estimator: the gather estimator's
/// reaches 1 % relative noise on the jade preset at 64 x 64 texels (1.02 %
/// and 37 s on two cores at the default 9 x 9 directions, 0.97 % and 25 s at
/// the paper's 8 x 8); the photon estimator's is a few
/// minutes' work there (about 20 % noise), since it needs some 1e6 photons
/// per light for 1 %.
pub fn default_photons(estimator: Estimator) -> u64 {
    match estimator {
        Estimator::Photon => 4000,
        Estimator::Gather => 16000,
    }
}

fn legacy_estimator() -> Estimator {
    Estimator::Photon
}

/// The light group of files written before the field existed.
fn default_group() -> usize {
    64
}

/// Directions per side of the default view and light grids. Odd, so that
/// the grid's centre sample is the pole: normal incidence is read from a
/// node instead of being interpolated from the ring around it, which on the
/// paper's 8 x 8 grid sits 18.8 degrees off. Measured
/// (`tests/transport_oracles.rs`, `interpolation_error_of_the_default_grid`,
/// on a slab's single-scattering closed form, over view and light
/// directions off the nodes down to `mu = 0.1`): 9 x 9 against 8 x 8, rel RMS
/// 3.3 % against 4.2 %, worst 15 % against 20 %, normal incidence exact
/// against 6.5 %, 80 degrees 9.7 % against 12 %; for 1.6 times the table
/// and its disk and 1.45 times the precompute's time (jade preset, 36.7 s
/// against 25.3 s on two cores). Interpolation error falls as `n^-2` and
/// the table grows as `n^4` whichever `n` is chosen, so per byte the grids
/// are alike; the odd one adds the pole. (An added pole sample on the 8 x 8
/// grid, prototyped on the same closed form, was exact at the pole for 1.03
/// times the table but kept 8 x 8's error elsewhere, and breaks the square
/// view blocks the compressed material is laid out in.)
pub const DEFAULT_DIRECTIONS: usize = 9;

impl Default for Settings {
    fn default() -> Settings {
        Settings {
            texels: [64, 64],
            view_n: DEFAULT_DIRECTIONS,
            light_n: DEFAULT_DIRECTIONS,
            photons: default_photons(Estimator::Gather),
            light_group: DEFAULT_DIRECTIONS * DEFAULT_DIRECTIONS,
            batches: 16,
            direct_samples: 3,
            seed: 1,
            max_order: 0,
            estimator: Estimator::Gather,
            gather: gather::GatherSettings::default(),
        }
    }
}

/// Errors of the precompute.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The settings are not usable; the message says which field and why.
    #[error("invalid settings: {0}")]
    Settings(String),
    /// The volume failed validation.
    #[error(transparent)]
    Volume(#[from] crate::volume::VolumeError),
    /// The caller cancelled the work.
    #[error("cancelled")]
    Cancelled,
}

impl Settings {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), TransportError> {
        let bad = |m: &str| Err(TransportError::Settings(m.to_string()));
        if self.texels[0] == 0 || self.texels[1] == 0 || self.texels[0] > 4096 || self.texels[1] > 4096 {
            return bad("texels: each must be within 1..=4096");
        }
        if !(1..=64).contains(&self.view_n) || !(1..=64).contains(&self.light_n) {
            return bad("view_n and light_n must be within 1..=64");
        }
        if self.batches < 2 || self.batches as u64 > self.photons {
            return bad("batches must be at least 2 and at most the number of photons");
        }
        if self.light_group == 0 || self.light_group > self.light_n * self.light_n {
            return bad("light_group must be within 1..=light_n^2");
        }
        let acc = self.light_group * self.view_n * self.view_n * self.texels[0] * self.texels[1] * 3;
        if acc > MAX_ACCUMULATOR {
            return bad(
                "light_group x views x texels x 3 must be at most 2^30 (4 GiB of accumulators): lower one of them",
            );
        }
        if self.photons.checked_mul(self.light_group as u64).is_none_or(|n| n > 1 << 48) {
            return bad("photons x light_group must be at most 2^48");
        }
        if !(1..=64).contains(&self.direct_samples) {
            return bad("direct_samples must be within 1..=64");
        }
        if self.estimator == Estimator::Gather {
            self.gather.validate()?;
            if self.photons < self.gather.batches as u64 {
                return bad("photons must be at least gather.batches");
            }
        }
        Ok(())
    }
}

/// Tabulated values of one light direction (one work unit).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LightUnit {
    /// Light sample index.
    pub light: usize,
    /// `f_shell` `[view][texel][channel]`, 1/sr.
    pub f_shell: Vec<f32>,
    /// Standard error of `f_shell`.
    pub f_shell_se: Vec<f32>,
    /// `f_irra` `[texel][channel]`, unitless.
    pub f_irra: Vec<f32>,
    /// Standard error of `f_irra`.
    pub f_irra_se: Vec<f32>,
    /// The unscattered (collimated) part of `f_irra`, `[texel][channel]`.
    pub f_irra_direct: Vec<f32>,
    /// Scattering events traced (for throughput reports).
    pub events: u64,
}

/// Tabulated values of the core pass.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CoreUnit {
    /// `f_core` `[view][texel][channel]`, unitless.
    pub f_core: Vec<f32>,
    /// Standard error of `f_core`.
    pub f_core_se: Vec<f32>,
    /// `f_back` `[texel][channel]`, unitless.
    pub f_back: Vec<f32>,
    /// Standard error of `f_back`.
    pub f_back_se: Vec<f32>,
    /// Scattering events traced.
    pub events: u64,
}

/// Progress of a running precompute.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    /// Batches finished.
    pub done: u64,
    /// Batches in all.
    pub total: u64,
}

/// A precompute of one volume with one set of settings.
pub struct Precompute<'a> {
    vol: &'a BaseVolume,
    settings: Settings,
    views: Hemisphere,
    lights: Hemisphere,
    view_dirs: Vec<(DVec3, f64)>,
}

impl<'a> Precompute<'a> {
    /// Validates the volume and settings.
    pub fn new(vol: &'a BaseVolume, settings: Settings) -> Result<Precompute<'a>, TransportError> {
        vol.validate()?;
        settings.validate()?;
        if settings.estimator == Estimator::Gather {
            let floats = gather::memory_floats(vol.dims, &settings);
            if floats > MAX_ACCUMULATOR as u64 {
                return Err(TransportError::Settings(format!(
                    "gather: this volume, light_group and gather.cell/bands/batches/lattice need {floats} f32 values \
                     of tallies and lattice, over the limit of 2^30 (4 GiB): lower light_group or gather.batches, \
                     or raise gather.cell"
                )));
            }
        }
        let views = Hemisphere::new(settings.view_n);
        let lights = Hemisphere::new(settings.light_n);
        let view_dirs = views.directions().into_iter().map(|d| (d, 1.0 / d.z)).collect();
        Ok(Precompute { vol, settings, views, lights, view_dirs })
    }

    /// Number of light groups (work units before the core pass).
    pub fn group_count(&self) -> usize {
        self.lights.count().div_ceil(self.settings.light_group)
    }

    /// The light samples of group `u`.
    pub fn group(&self, u: usize) -> std::ops::Range<usize> {
        let g = self.settings.light_group;
        u * g..((u + 1) * g).min(self.lights.count())
    }

    /// Number of work units: one per group of light directions, plus the
    /// core pass (the last unit).
    pub fn unit_count(&self) -> usize {
        self.group_count() + 1
    }

    /// Progress ticks of unit `u`.
    pub fn unit_ticks(&self, u: usize) -> u64 {
        match self.settings.estimator {
            Estimator::Photon => self.settings.batches as u64,
            Estimator::Gather => {
                let group = u < self.group_count();
                self.gather_ticks(if group { self.group(u).len() } else { 1 }, group)
            }
        }
    }

    /// Progress ticks in all (batches of the photon estimator; photon waves
    /// and views of the gather estimator).
    pub fn total_batches(&self) -> u64 {
        (0..self.unit_count()).map(|u| self.unit_ticks(u)).sum()
    }

    fn texel_count(&self) -> usize {
        self.settings.texels[0] * self.settings.texels[1]
    }

    /// Runs batches of `photons` photons of one unit whose tallies cover
    /// `groups` lights, returning per-entry means and standard errors of
    /// `radiance` (`[light][view][texel][c]`) and `down` (`[light][texel][c]`),
    /// scaled by `scales` over the batch's photon count. `photon(rng, uv, i,
    /// tally)` traces photon `i` of its batch, with `uv` its stratified start
    /// in the tile (a jittered grid per technique: `techniques` interleaved
    /// sources, photon `i` belonging to technique `i % techniques`).
    #[allow(clippy::type_complexity)]
    fn run_batches(
        &self,
        unit: u64,
        groups: usize,
        photons: u64,
        techniques: u64,
        photon: impl Fn(&mut Stream, [f64; 2], u64, &mut Tally) -> u32 + Sync,
        scales: (f64, f64),
        tick: &(dyn Fn() + Sync),
        cancel: &AtomicBool,
    ) -> Result<(Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>, u64), TransportError> {
        let nt = self.texel_count();
        let nv = self.views.count();
        let s = &self.settings;
        let mut rad_stats = BatchStats::new(groups * nv * nt * 3);
        let mut down_stats = BatchStats::new(groups * nt * 3);
        let tile = self.vol.tile_size();
        let mut events = 0u64;
        // One batch: an independent estimate from photons lo..hi.
        // Accumulators are large (groups x views x texels x 3): reuse them
        // across batches instead of paying page faults for fresh ones.
        let pool: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());
        // A batch holds whole rounds of one photon per technique, so every
        // technique is used equally often in every batch (the balance
        // heuristic's weights assume it).
        let rounds = photons / techniques;
        let batch = |b: u64| -> (Vec<f32>, Vec<f64>, u64, f64) {
            let nb = s.batches as u64;
            let (lo, hi) = (b * rounds / nb * techniques, (b + 1) * rounds / nb * techniques);
            let reused = pool.lock().expect("pool lock").pop();
            let mut radiance = match reused {
                Some(mut r) => {
                    r.fill(0.0);
                    r
                }
                None => vec![0.0f32; groups * nv * nt * 3],
            };
            let mut down = vec![0.0f64; groups * nt * 3];
            let mut events = 0u64;
            {
                let mut tally = Tally {
                    groups,
                    texels: s.texels,
                    tile,
                    views: &self.view_dirs,
                    radiance: &mut radiance,
                    down: &mut down,
                };
                // Start points are stratified over the tile within each batch
                // and technique (jittered k x k grid, k = floor(sqrt(photons
                // per technique))). (Stratifying over the whole batch with
                // techniques interleaved was tried: it ties each technique to
                // a sub-lattice of the tile, and measured 10 % more error.)
                // The batch stays an unbiased, independent estimate.
                let m = (hi - lo) / techniques;
                let k = (m as f64).sqrt().floor().max(1.0) as u64;
                for path in lo..hi {
                    let mut rng = Stream::new(s.seed, unit, path);
                    let i = path - lo;
                    let st = i / techniques;
                    let uv = if st < k * k {
                        [((st % k) as f64 + rng.next()) / k as f64, ((st / k) as f64 + rng.next()) / k as f64]
                    } else {
                        rng.next2()
                    };
                    events += photon(&mut rng, uv, i, &mut tally) as u64;
                }
            }
            (radiance, down, events, (hi - lo) as f64)
        };
        // Batches run in parallel, in waves of the thread count (each holds
        // its own accumulators), and enter the statistics in batch order, so
        // the result does not depend on the number of threads.
        let wave = rayon::current_num_threads().max(1) as u64;
        let mut b0 = 0u64;
        while b0 < s.batches as u64 {
            if cancel.load(Ordering::Relaxed) {
                return Err(TransportError::Cancelled);
            }
            let b1 = (b0 + wave).min(s.batches as u64);
            let results: Vec<_> = (b0..b1).into_par_iter().map(batch).collect();
            for (radiance, mut down, e, n) in results {
                rad_stats.add_scaled(&radiance, scales.0 / n);
                pool.lock().expect("pool lock").push(radiance);
                down.iter_mut().for_each(|x| *x *= scales.1 / n);
                down_stats.add(&down);
                events += e;
                tick();
            }
            b0 = b1;
        }
        let (rm, rs) = rad_stats.finish();
        let (dm, ds) = down_stats.finish();
        Ok((rm, rs, dm, ds, events))
    }

    /// Computes `f_shell` and `f_irra` of the light directions of group `u`.
    pub fn run_group(
        &self,
        u: usize,
        tick: &(dyn Fn() + Sync),
        cancel: &AtomicBool,
    ) -> Result<Vec<LightUnit>, TransportError> {
        let range = self.group(u);
        let lights: Vec<DVec3> = range.clone().map(|l| self.lights.direction(l)).collect();
        let gn = lights.len();
        let tile = self.vol.tile_size();
        let area = tile[0] * tile[1];
        let top = self.vol.thickness();
        let max_order = self.settings.max_order;
        // Contributions are flux-density ratios (see `trace_group`); radiance
        // and irradiance per texel divide by N A_texel = N A_tile / texels.
        let scale = self.texel_count() as f64 / area;
        let (rm, rs, dm, ds, events) = self.run_batches(
            u as u64,
            gn,
            self.settings.photons * gn as u64,
            gn as u64,
            |rng, uv, i, tally| {
                let p0 = DVec3::new(uv[0] * tile[0], uv[1] * tile[1], top);
                photon::trace_group(self.vol, &lights, (i % gn as u64) as usize, p0, area, max_order, rng, tally)
            },
            (scale, scale),
            tick,
            cancel,
        )?;
        let (nvt, per_down) = (self.views.count() * self.texel_count(), self.texel_count() * 3);
        // The tally holds [view][texel][light][c]; split it per light.
        let split = |a: &[f64], j: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(nvt * 3);
            for vt in 0..nvt {
                let b = (vt * gn + j) * 3;
                out.extend(a[b..b + 3].iter().map(|&x| x as f32));
            }
            out
        };
        let mut out = Vec::with_capacity(gn);
        for (j, l) in range.enumerate() {
            let (direct, direct_se) = self.direct(self.vol, l as u64, lights[j], false);
            let d = &dm[j * per_down..(j + 1) * per_down];
            let dse = &ds[j * per_down..(j + 1) * per_down];
            out.push(LightUnit {
                light: l,
                f_shell: split(&rm, j),
                f_shell_se: split(&rs, j),
                f_irra: d.iter().zip(&direct).map(|(a, b)| (a + b) as f32).collect(),
                f_irra_se: dse.iter().zip(&direct_se).map(|(a, b)| (a * a + b * b).sqrt() as f32).collect(),
                f_irra_direct: direct.iter().map(|&x| x as f32).collect(),
                events: if j == 0 { events } else { 0 },
            });
        }
        Ok(out)
    }

    /// Computes the core pass: `f_core` and `f_back`.
    pub fn run_core(&self, tick: &(dyn Fn() + Sync), cancel: &AtomicBool) -> Result<CoreUnit, TransportError> {
        let tile = self.vol.tile_size();
        let texels = self.texel_count() as f64;
        // Source radiance 1 through the bottom plane: flux pi per unit area,
        // pi A_tile / N per photon. Radiance: pi T / N; f_back divides by pi.
        let unit = self.group_count() as u64;
        let max_order = self.settings.max_order;
        // As many photons as a light group traces: the core pass is one
        // unit of about the same cost, and f_core has the same per-texel
        // noise level as f_shell.
        let (rm, rs, dm, ds, events) = self.run_batches(
            unit,
            1,
            self.settings.photons * self.settings.light_group as u64,
            1,
            |rng, uv, _, tally| {
                let d = crate::sampling::cosine_hemisphere(rng.next2());
                trace(self.vol, DVec3::new(uv[0] * tile[0], uv[1] * tile[1], 0.0), d, max_order, rng, tally)
            },
            (std::f64::consts::PI * texels, texels),
            tick,
            cancel,
        )?;
        let nt = self.texel_count();
        let mut f_core = Vec::with_capacity(rm.len());
        let mut f_core_se = Vec::with_capacity(rm.len());
        for v in 0..self.views.count() {
            let (direct, direct_se) = self.direct(self.vol, unit, self.views.direction(v), true);
            for t in 0..nt * 3 {
                let i = v * nt * 3 + t;
                f_core.push((rm[i] + direct[t]) as f32);
                f_core_se.push((rs[i] * rs[i] + direct_se[t] * direct_se[t]).sqrt() as f32);
            }
        }
        Ok(CoreUnit {
            f_core,
            f_core_se,
            f_back: dm.iter().map(|&x| x as f32).collect(),
            f_back_se: ds.iter().map(|&x| x as f32).collect(),
            events,
        })
    }

    /// The unscattered terms, per texel and channel: for a light (`view =
    /// false`) the irradiance `mu_l T` reaching the bottom plane, averaged over
    /// each texel's footprint there; for a view (`view = true`) the
    /// transmittance from the reference plane down to the bottom plane along
    /// `-w_v`, averaged over each texel's footprint on the reference plane.
    /// Stratified jittered points; the standard error treats them as
    /// independent (conservative). Through `vol`: the precompute's volume,
    /// or for the gather's view rays its delta-M scaled copy.
    fn direct(&self, vol: &BaseVolume, unit: u64, w: DVec3, view: bool) -> (Vec<f64>, Vec<f64>) {
        let s = &self.settings;
        let [tx, ty] = s.texels;
        let k = s.direct_samples;
        let tile = self.vol.tile_size();
        let top = self.vol.thickness();
        let (cw, ch) = (tile[0] / tx as f64, tile[1] / ty as f64);
        let per: Vec<([f64; 3], [f64; 3])> = (0..tx * ty)
            .into_par_iter()
            .map(|t| {
                let (i, j) = (t % tx, t / tx);
                let mut rng = Stream::new(s.seed ^ 0xD1EC7, unit, t as u64 + if view { 1 << 40 } else { 0 });
                let (mut sum, mut sq) = ([0.0; 3], [0.0; 3]);
                for a in 0..k {
                    for b in 0..k {
                        let x = (i as f64 + (a as f64 + rng.next()) / k as f64) * cw;
                        let y = (j as f64 + (b as f64 + rng.next()) / k as f64) * ch;
                        let (tr, _) = if view {
                            march::transmittance_to_exit(vol, DVec3::new(x, y, top), -w)
                        } else {
                            march::transmittance_to_exit(vol, DVec3::new(x, y, 0.0), w)
                        };
                        let f = if view { 1.0 } else { w.z };
                        for c in 0..3 {
                            sum[c] += f * tr[c];
                            sq[c] += (f * tr[c]) * (f * tr[c]);
                        }
                    }
                }
                let n = (k * k) as f64;
                let mut mean = [0.0; 3];
                let mut se = [0.0; 3];
                for c in 0..3 {
                    mean[c] = sum[c] / n;
                    se[c] = if n > 1.0 { ((sq[c] / n - mean[c] * mean[c]).max(0.0) / (n - 1.0)).sqrt() } else { 0.0 };
                }
                (mean, se)
            })
            .collect();
        (per.iter().flat_map(|p| p.0).collect(), per.iter().flat_map(|p| p.1).collect())
    }

    /// Runs unit `u`: a group of light directions for `u < group count`,
    /// else the core pass.
    pub fn run_unit(&self, u: usize, tick: &(dyn Fn() + Sync), cancel: &AtomicBool) -> Result<Unit, TransportError> {
        match (self.settings.estimator, u < self.group_count()) {
            (Estimator::Photon, true) => self.run_group(u, tick, cancel).map(Unit::Lights),
            (Estimator::Photon, false) => self.run_core(tick, cancel).map(Unit::Core),
            (Estimator::Gather, true) => self.gather_group(u, tick, cancel).map(Unit::Lights),
            (Estimator::Gather, false) => self.gather_core(tick, cancel).map(Unit::Core),
        }
    }

    /// Runs every unit in parallel (rayon) and assembles the material tables.
    /// `progress` is called after every batch.
    pub fn run(
        &self,
        progress: &(dyn Fn(Progress) + Sync),
        cancel: &AtomicBool,
    ) -> Result<material::Tables, TransportError> {
        self.run_checkpointed(None, progress, cancel)
    }

    /// The key of this computation: BLAKE3 of the volume's content and the
    /// settings. Checkpoints are only reused under the same key.
    pub fn key(&self) -> String {
        let mut h = blake3::Hasher::new();
        // The estimator's version: a checkpoint from another estimator or
        // layout is never reused.
        h.update(ESTIMATOR_VERSION.as_bytes());
        h.update(&crate::volume::format::encode(self.vol, None));
        h.update(serde_json::to_string(&self.settings).expect("settings serialise").as_bytes());
        h.finalize().to_hex().to_string()
    }

    /// Like [`Precompute::run`], but with `checkpoints` given, every finished
    /// unit is saved there and units already saved are loaded instead of
    /// being computed again (a cancelled or killed run resumes).
    pub fn run_checkpointed(
        &self,
        checkpoints: Option<&std::path::Path>,
        progress: &(dyn Fn(Progress) + Sync),
        cancel: &AtomicBool,
    ) -> Result<material::Tables, TransportError> {
        let done = AtomicU64::new(0);
        let total = self.total_batches();
        let tick = || {
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(Progress { done: d, total });
        };
        let key = checkpoints.map(|_| self.key());
        let units: Vec<Unit> = (0..self.unit_count())
            .into_par_iter()
            .map(|u| {
                if let (Some(dir), Some(key)) = (checkpoints, &key) {
                    let nvt = self.views.count() * self.texel_count() * 3;
                    let expect = checkpoint::Expect {
                        lights: if u < self.group_count() { self.group(u).collect() } else { vec![] },
                        radiance_len: nvt,
                        down_len: self.texel_count() * 3,
                    };
                    match checkpoint::load(dir, key, u, &expect) {
                        Ok(Some(unit)) => {
                            for _ in 0..self.unit_ticks(u) {
                                tick();
                            }
                            return Ok::<Unit, TransportError>(unit);
                        }
                        Ok(None) => {}
                        Err(e) => tracing::warn!(unit = u, error = %e, "ignoring a bad checkpoint"),
                    }
                }
                let unit = self.run_unit(u, &tick, cancel)?;
                if let (Some(dir), Some(key)) = (checkpoints, &key) {
                    checkpoint::save(dir, key, u, &unit)
                        .map_err(|e| TransportError::Settings(format!("saving a checkpoint: {e}")))?;
                }
                Ok(unit)
            })
            .collect::<Result<_, _>>()?;
        Ok(self.assemble(units))
    }

    /// Assembles unit results (in any order) into the material tables.
    pub fn assemble(&self, units: Vec<Unit>) -> material::Tables {
        let nl = self.lights.count();
        let mut lights: Vec<Option<LightUnit>> = vec![None; nl];
        let mut core = None;
        for u in units {
            match u {
                Unit::Lights(ls) => {
                    for l in ls {
                        let i = l.light;
                        lights[i] = Some(l);
                    }
                }
                Unit::Core(c) => core = Some(c),
            }
        }
        let lights: Vec<LightUnit> = lights.into_iter().map(|l| l.expect("every light unit present")).collect();
        let core = core.expect("core unit present");
        material::Tables {
            settings: self.settings.clone(),
            tile_mm: self.vol.tile_size(),
            f_shell: lights.iter().flat_map(|l| l.f_shell.iter().copied()).collect(),
            f_shell_se: lights.iter().flat_map(|l| l.f_shell_se.iter().copied()).collect(),
            f_irra: lights.iter().flat_map(|l| l.f_irra.iter().copied()).collect(),
            f_irra_se: lights.iter().flat_map(|l| l.f_irra_se.iter().copied()).collect(),
            f_irra_direct: Some(lights.iter().flat_map(|l| l.f_irra_direct.iter().copied()).collect()),
            f_core: core.f_core,
            f_core_se: core.f_core_se,
            f_back: core.f_back,
            f_back_se: core.f_back_se,
            events: lights.iter().map(|l| l.events).sum::<u64>() + core.events,
            shell_depth_mm: Some(self.vol.thickness()),
        }
    }
}

/// One unit's result.
#[derive(Clone, Debug)]
pub enum Unit {
    /// A group of light directions.
    Lights(Vec<LightUnit>),
    /// The core pass.
    Core(CoreUnit),
}
