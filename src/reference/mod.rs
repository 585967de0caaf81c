//! The brute-force reference: a CPU volumetric path tracer for the layered
//! slab, the ground truth every other stage is compared against.
//!
//! Model (PHYSICS.md): the periodic base volume (shell, `0 <= z <= nz h`,
//! homogeneous cubic voxels, empty voxels are vacuum) tiled over the plane,
//! above a region `z < 0` that is a homogeneous scattering core, a perfect
//! absorber, or (the `diffuse_below` switch) an opaque uniform diffuse
//! source. Index-matched everywhere; vacuum above the reference plane
//! `z = nz h`. Distant directional lights, a distant orthographic camera.
//! Frame: the base-volume frame (x, y along the plane, z up), millimetres.
//!
//! Output: pixel `(col, row)` of a `W x H` image is the radiance leaving the
//! reference plane towards the camera, averaged over the pixel's footprint
//! on the plane; the image covers exactly one tile. Column `i` covers
//! `x in [i, i + 1) * tile_x / W`; row `row` covers `y in [j, j + 1) *
//! tile_y / H` with `j = H - 1 - row` (row 0 at the top is the largest y:
//! image up is volume +y), the convention of [`crate::image_io`] (see
//! [`Image::to_texels`] for the texel-ordered table). With `W = nx`, `H = ny`
//! pixel footprints are exactly the texels. Radiance is per unit of each
//! light's `E_perp` times its irradiance, so with `E_perp = 1` the image is
//! `f_shell` (absorber below), `f_shell` plus the core's contribution (core
//! below), or `f_core` (diffuse source of radiance 1 below).
//!
//! Method: every pixel sample draws a uniform point in the footprint and
//! traces each RGB channel as its own path (submodules `path` and `tracking`):
//! delta tracking against per-layer, per-channel majorants, next-event
//! estimation with ratio tracking at each real collision, HG scattering,
//! Russian roulette on low weight. Each pixel reports its mean and its
//! standard error `sqrt(s^2 / spp)` over independent samples. Random streams
//! are `Stream::new(seed, texel index j * W + i, sample index)` for all three
//! channels in turn, so a result depends on the seed alone, never on the
//! number of threads.

pub mod mesh;
mod path;
mod slab;
mod tracking;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use glam::DVec3;
use rayon::prelude::*;

use self::path::{Estimator, LightDir, PathCounters};
use crate::Rgb;
use crate::image_io::{Image, MAX_SIDE};
use crate::sampling::Stream;
use crate::scene::{
    CameraSpec, HomogeneousCore, LightSpec, MAX_SPP, ObjectSpec, RenderSpec, Scene, SceneError, world_to_slab,
};
use crate::volume::{BaseVolume, VolumeError};

/// Errors of the reference renderer.
#[derive(Debug, thiserror::Error)]
pub enum ReferenceError {
    /// The scene could not be loaded or its volume built.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// The volume is not valid.
    #[error("volume: {0}")]
    Volume(VolumeError),
    /// An argument of [`render_slab`] breaks a rule.
    #[error("{what}: {message}")]
    Invalid {
        /// The argument.
        what: String,
        /// The rule that was broken.
        message: String,
    },
    /// The render was cancelled through its flag.
    #[error("cancelled")]
    Cancelled,
}

impl From<VolumeError> for ReferenceError {
    fn from(e: VolumeError) -> Self {
        ReferenceError::Volume(e)
    }
}

fn invalid(what: impl Into<String>, message: impl Into<String>) -> ReferenceError {
    ReferenceError::Invalid { what: what.into(), message: message.into() }
}

/// What is below the shell (`z < 0`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Below {
    /// A homogeneous scattering half-space (coefficients 1/mm).
    Core(HomogeneousCore),
    /// A perfect absorber: the image is `f_shell * E_perp`.
    Absorber,
    /// An opaque uniform diffuse source of this radiance: a path crossing
    /// the bottom plane downward picks it up and ends; the image is
    /// `f_core * radiance` (plus any directional lights' `f_shell` part).
    DiffuseSource {
        /// Source radiance per channel.
        radiance: Rgb,
    },
}

/// A distant directional light, in the base-volume frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DirectionalLight {
    /// Direction towards the light, base-volume frame (normalised on use).
    /// Below the horizon (z <= 0) it reaches the shell only through a core
    /// of zero extinction, so it normally contributes nothing.
    pub direction: DVec3,
    /// `E_perp`: irradiance perpendicular to the beam, per channel.
    pub irradiance: Rgb,
}

/// Counters of a render.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RenderStats {
    /// Paths traced (pixels x spp x 3 channels).
    pub paths: u64,
    /// Real collisions, all paths together.
    pub collisions: u64,
    /// Paths cut off by the per-path event budget (2^26 tentative
    /// collisions); each is a (tiny) downward bias. Zero in any sane scene.
    pub truncated_paths: u64,
    /// Wall-clock time, seconds.
    pub seconds: f64,
}

/// A rendered image with its per-pixel standard error.
#[derive(Clone, Debug)]
pub struct RenderOutput {
    /// Mean radiance per pixel (layout in the module doc).
    pub mean: Image,
    /// Standard error of each pixel's mean, per channel: `sqrt(s^2 / spp)`.
    pub stderr: Image,
    /// Counters.
    pub stats: RenderStats,
}

/// Renders a scene with no progress report and no cancellation.
pub fn render(scene: &Scene) -> Result<RenderOutput, ReferenceError> {
    render_with(scene, &|_| {}, &AtomicBool::new(false))
}

/// Renders a scene: builds its volume, maps lights and camera from the world
/// to the base-volume frame ([`world_to_slab`]) and calls [`render_slab`].
/// `progress` receives the fraction done, in [0, 1], from any thread.
pub fn render_with(
    scene: &Scene,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<RenderOutput, ReferenceError> {
    let ObjectSpec::Slab {} = scene.object else {
        return Err(invalid("object", "the slab reference renders {\"type\": \"slab\"} only"));
    };
    let volume = scene.build_volume()?;
    let mut lights = Vec::new();
    let mut below = match scene.core_medium()? {
        Some(c) => Below::Core(c),
        None => Below::Absorber,
    };
    for l in &scene.lights {
        match l {
            LightSpec::Directional { direction, irradiance } => {
                lights.push(DirectionalLight {
                    direction: world_to_slab(DVec3::from_array(*direction)),
                    irradiance: *irradiance,
                });
            }
            LightSpec::DiffuseBelow { radiance } => below = Below::DiffuseSource { radiance: *radiance },
        }
    }
    let CameraSpec::Orthographic { direction, .. } = scene.camera else {
        return Err(invalid("camera", "the slab reference takes an orthographic camera"));
    };
    let w_v = world_to_slab(DVec3::from_array(direction));
    let (w, h) = scene.image_size(&volume);
    render_slab(&volume, &below, &lights, w_v, w, h, &scene.render, progress, cancel)
}

/// Running mean and sum of squared deviations (Welford; Chan's merge).
#[derive(Clone, Copy, Debug, Default)]
struct Moments {
    n: f64,
    mean: f64,
    m2: f64,
}

impl Moments {
    fn push(&mut self, x: f64) {
        self.n += 1.0;
        let d = x - self.mean;
        self.mean += d / self.n;
        self.m2 += d * (x - self.mean);
    }

    fn merge(&mut self, o: &Moments) {
        if o.n == 0.0 {
            return;
        }
        let n = self.n + o.n;
        let d = o.mean - self.mean;
        self.mean += d * o.n / n;
        self.m2 += o.m2 + d * d * self.n * o.n / n;
        self.n = n;
    }

    /// Standard error of the mean.
    fn stderr(&self) -> f64 {
        if self.n < 2.0 { 0.0 } else { (self.m2.max(0.0) / (self.n - 1.0) / self.n).sqrt() }
    }
}

/// Renders one tile of the slab `volume` over `below`, lit by `lights`, seen
/// from `w_v` (towards the camera, base-volume frame, z > 0), into a
/// `width x height` image. Everything is in the base-volume frame, mm and
/// 1/mm; see the module doc for the pixel layout and the method.
pub fn render_slab(
    volume: &BaseVolume,
    below: &Below,
    lights: &[DirectionalLight],
    w_v: DVec3,
    width: usize,
    height: usize,
    settings: &RenderSpec,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<RenderOutput, ReferenceError> {
    let start = Instant::now();
    volume.validate()?;
    let w_v = unit(w_v, "w_v")?;
    if w_v.z <= 0.0 {
        return Err(invalid("w_v", "the camera must be above the plane (z > 0)"));
    }
    let mut prepared = Vec::with_capacity(lights.len());
    for (n, l) in lights.iter().enumerate() {
        let w_l = unit(l.direction, &format!("lights[{n}].direction"))?;
        check_rgb(&l.irradiance, &format!("lights[{n}].irradiance"))?;
        prepared.push(LightDir { w_l, e: l.irradiance.map(f64::from) });
    }
    match below {
        Below::Core(c) => {
            crate::scene::CoreSpec::Coefficients(*c).resolve().map_err(|(p, m)| invalid(format!("core.{p}"), m))?;
        }
        Below::DiffuseSource { radiance } => check_rgb(radiance, "below.radiance")?,
        Below::Absorber => {}
    }
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(invalid("image", format!("{width} x {height}: both sides must be within 1..=8192")));
    }
    if settings.spp < 2 || settings.spp > MAX_SPP {
        return Err(invalid("spp", format!("{}: must be within 2..=2^24", settings.spp)));
    }

    let slab = slab::Slab::new(volume, below);
    let est = Estimator { slab: &slab, lights: &prepared, w_v, max_depth: settings.max_depth };
    let npix = width * height;
    let spp = settings.spp as usize;
    // Work items are (pixel, chunk of samples): enough of them to keep every
    // thread busy even for tiny images, merged in a fixed order afterwards.
    let chunks = (256usize.div_ceil(npix)).clamp(1, spp);
    let per_chunk = spp.div_ceil(chunks);
    let [tile_x, tile_y] = slab.tile;
    let (px, py) = (tile_x / width as f64, tile_y / height as f64);
    let total = (npix * chunks) as u64;
    let done = AtomicU64::new(0);
    let report_every = (total / 1000).max(1);
    // Pixels in batches, so that memory stays bounded for large images.
    let batch = chunks * ((1usize << 16) / chunks).max(1);
    let mut mean = Image::filled(width, height, [0.0; 3]);
    let mut stderr = Image::filled(width, height, [0.0; 3]);
    let mut stats = RenderStats::default();
    for first in (0..npix * chunks).step_by(batch) {
        let items: Vec<([Moments; 3], PathCounters)> = (first..(first + batch).min(npix * chunks))
            .into_par_iter()
            .map(|item| {
                if cancel.load(Ordering::Relaxed) {
                    return Default::default();
                }
                let (texel, chunk) = (item / chunks, item % chunks);
                let (i, j) = (texel % width, texel / width);
                let mut m = [Moments::default(); 3];
                let mut counters = PathCounters::default();
                for s in chunk * per_chunk..((chunk + 1) * per_chunk).min(spp) {
                    let mut rng = Stream::new(settings.seed, texel as u64, s as u64);
                    for c in 0..3 {
                        let x = (i as f64 + rng.next()) * px;
                        let y = (j as f64 + rng.next()) * py;
                        m[c].push(est.radiance(x.min(tile_x), y.min(tile_y), c, &mut rng, &mut counters));
                    }
                }
                let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                if d.is_multiple_of(report_every) {
                    progress(d as f64 / total as f64);
                }
                (m, counters)
            })
            .collect();
        if cancel.load(Ordering::Relaxed) {
            return Err(ReferenceError::Cancelled);
        }
        for (texel_chunks, group) in items.chunks(chunks).enumerate() {
            let texel = first / chunks + texel_chunks;
            let mut m = [Moments::default(); 3];
            for (part, counters) in group {
                for c in 0..3 {
                    m[c].merge(&part[c]);
                }
                stats.collisions += counters.collisions;
                stats.truncated_paths += counters.truncated;
            }
            let (i, j) = (texel % width, texel / width);
            let at = (height - 1 - j) * width + i;
            mean.data[at] = m.map(|x| x.mean as f32);
            stderr.data[at] = m.map(|x| x.stderr() as f32);
        }
    }
    progress(1.0);
    stats.paths = (npix * spp * 3) as u64;
    stats.seconds = start.elapsed().as_secs_f64();
    Ok(RenderOutput { mean, stderr, stats })
}

fn unit(v: DVec3, what: &str) -> Result<DVec3, ReferenceError> {
    let len = v.length();
    if !v.is_finite() || !len.is_finite() || len <= 1e-12 {
        return Err(invalid(what, "must be non-zero and finite"));
    }
    Ok(v / len)
}

fn check_rgb(v: &Rgb, what: &str) -> Result<(), ReferenceError> {
    if v.iter().all(|x| x.is_finite() && *x >= 0.0) {
        Ok(())
    } else {
        Err(invalid(what, format!("{v:?}: must be finite and >= 0")))
    }
}

#[cfg(test)]
mod tests;
