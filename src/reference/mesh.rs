//! The mesh reference: a brute-force volumetric path tracer inside a closed
//! triangle mesh filled with a homogeneous medium, the ground truth for curved
//! objects (what the slab reference is for flat ones).
//!
//! Model: the medium (`sigma_s`, `sigma_a` per channel in 1/mm, HG `g`) fills
//! the inside of a closed, consistently oriented mesh (counter-clockwise seen
//! from outside, as [`Mesh::triangles`]); vacuum outside. The boundary is
//! index-matched (no refraction, no reflection). Nothing but the object
//! exists: light reaching its surface from outside is unoccluded. Lights are
//! distant directional lights ([`DirectionalLight`], here in the *world*
//! frame: direction towards the light, `E_perp` per channel) and optionally a
//! uniform environment of constant radiance. World frame, millimetres.
//!
//! Output: pixel `(col, row)` (row 0 at the top, image up along the camera's
//! up) is the mean radiance arriving at the camera through the pixel's
//! footprint (uniform jitter inside the pixel), with its standard error
//! `sqrt(s^2 / spp)` and its coverage: the fraction of its camera rays that
//! entered the object. Coverage 0 is background: the pixel reads the
//! environment's radiance (or 0), with standard error 0.
//!
//! Method, per sample and per RGB channel (each channel is its own path, as in
//! the slab reference):
//! - Boundary walk: a line `o + t d` is cut into its inside intervals by
//!   repeated closest-hit queries ([`Bvh::intersect_f64`]) from the same
//!   origin, each from the previous hit's `t` (exclusive), with an
//!   inside/outside state switched by front-facing (entering) and back-facing
//!   (leaving) hits. A hit that does not switch the state (a second triangle
//!   at an edge, a graze) is skipped. Every crossing of a non-convex mesh is
//!   found, so a path leaving the object re-enters it where the line does.
//! - Free flight: collisions are sampled at the *scattering* rate `sigma_s`
//!   and the path weight carries `exp(-sigma_a s)` over every distance `s`
//!   travelled inside. This is unbiased (the collision density of the
//!   transport kernel is `sigma_s exp(-sigma_t s)`), and exact for a pure
//!   absorber, whose image is then `L_env exp(-sigma_a chord)` with zero
//!   variance. Each collision is a real scattering event.
//! - Next-event estimation at every scattering event: for each directional
//!   light, `weight * hg(dot(d, w_l), g) * exp(-sigma_t L) * E_perp`, with `L`
//!   the total length inside the object along `w_l` (the transmittance is
//!   computed exactly, not estimated); for the environment, one direction `w`
//!   sampled from the phase function (its pdf cancels it), adding
//!   `weight * exp(-sigma_t L(w)) * L_env`. Environment light is counted by
//!   this estimate alone, so a path escaping after a scattering event adds
//!   nothing; light passing through unscattered (the camera ray) adds
//!   `weight * L_env`. A white furnace therefore tests the estimate.
//! - After the estimate the path scatters (HG sampling), with Russian
//!   roulette below weight 0.1 (as the slab reference). `max_depth = n`
//!   counts at most `n` scattering events: the estimate at the `n`-th is the
//!   last contribution (1: single scattering; 0: unscattered light only).
//!
//! Random streams are `Stream::new(seed, pixel index row * width + col,
//! sample index)` for the three channels in turn, so a result depends on the
//! seed alone, never on the number of threads.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use super::path::{LightDir, MAX_EVENTS, RR_WEIGHT};
use super::{DirectionalLight, Moments, ReferenceError, RenderStats, check_rgb, invalid, unit};
use crate::Rgb;
use crate::geom::bvh::Bvh;
use crate::image_io::{Image, MAX_SIDE};
use crate::mesh::Mesh;
use crate::phase::{hg, sample_hg};
use crate::sampling::Stream;
use crate::scene::{CoreSpec, HomogeneousCore, MAX_SPP, RenderSpec};

/// Fixed directions (not unit, not axis-aligned) for the inside test of [`MeshReference::contains`].
const PROBES: [[f64; 3]; 3] = [[0.577, 0.618, 0.533], [-0.71, 0.32, -0.63], [0.14, -0.98, 0.15]];

/// A camera looking at the object, world frame, millimetres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MeshCamera {
    /// A parallel projection. The rays start outside the object's bounding
    /// sphere, so the camera is never inside the object.
    Orthographic {
        /// A point on the view axis, seen at the image's centre, world frame, mm.
        centre: DVec3,
        /// World direction *towards* the camera (rays travel along minus
        /// this), as the scene document's orthographic camera; normalised on use.
        towards_camera: DVec3,
        /// World up; image up is its part perpendicular to the view direction.
        up: DVec3,
        /// Height of the view, mm; its width is `view_height * width / height`.
        view_height: f64,
    },
    /// A pinhole camera; it must be outside the object.
    Perspective {
        /// The pinhole, world frame, mm.
        position: DVec3,
        /// A point seen at the image's centre, world frame, mm.
        look_at: DVec3,
        /// World up; image up is its part perpendicular to the view direction.
        up: DVec3,
        /// Vertical field of view, degrees, in (0, 180).
        fov_y_deg: f64,
    },
}

/// A rendered image of the object, its standard error and its coverage.
#[derive(Clone, Debug)]
pub struct MeshRenderOutput {
    /// Mean radiance per pixel (row 0 at the top).
    pub mean: Image,
    /// Standard error of each pixel's mean, per channel: `sqrt(s^2 / spp)`.
    pub stderr: Image,
    /// Per pixel, row-major like the images: the fraction of its camera rays
    /// (all channels) that entered the object. 0: background (the pixel reads
    /// the environment radiance, or 0); 1: covered; between: the silhouette.
    pub coverage: Vec<f32>,
    /// Counters (`collisions` counts scattering events).
    pub stats: RenderStats,
    /// Boundary walks that started inside the object and found no exit (a
    /// point within rounding of the surface, or a mesh that is not closed);
    /// each is a tiny bias. Zero in any sane scene.
    pub missing_exits: u64,
}

/// Counters of one or more paths.
#[derive(Clone, Copy, Debug, Default)]
struct Counters {
    collisions: u64,
    truncated: u64,
    missing_exits: u64,
}

/// The object, its medium and its lights, ready to render.
#[derive(Clone, Debug)]
pub struct MeshReference {
    bvh: Bvh,
    sigma_s: [f64; 3],
    sigma_a: [f64; 3],
    sigma_t: [f64; 3],
    g: f64,
    lights: Vec<LightDir>,
    environment: [f64; 3],
    /// A sphere containing the mesh: centre (world, mm) and radius (mm).
    centre: DVec3,
    radius: f64,
    /// Most hits a boundary walk takes (more than the mesh can give).
    max_crossings: usize,
}

impl MeshReference {
    /// Prepares the object: `triangles` (vertex indices into `positions`,
    /// mm, world frame) must form a closed surface, consistently oriented
    /// counter-clockwise seen from outside (checked: every edge, with
    /// vertices welded by position, is matched by one in the opposite
    /// direction, and the enclosed signed volume is positive). `medium` is
    /// in 1/mm; `lights` in the world frame; `environment` is a uniform
    /// radiance seen in every direction (None: black).
    pub fn new(
        positions: &[Vec3],
        triangles: &[[u32; 3]],
        medium: &HomogeneousCore,
        lights: &[DirectionalLight],
        environment: Option<Rgb>,
    ) -> Result<MeshReference, ReferenceError> {
        CoreSpec::Coefficients(*medium).resolve().map_err(|(p, m)| invalid(format!("medium.{p}"), m))?;
        let mut prepared = Vec::with_capacity(lights.len());
        for (n, l) in lights.iter().enumerate() {
            let w_l = unit(l.direction, &format!("lights[{n}].direction"))?;
            check_rgb(&l.irradiance, &format!("lights[{n}].irradiance"))?;
            prepared.push(LightDir { w_l, e: l.irradiance.map(f64::from) });
        }
        if let Some(env) = &environment {
            check_rgb(env, "environment")?;
        }
        check_closed(positions, triangles)?;
        let bvh = Bvh::new(positions, triangles);
        let (lo, hi) = bvh.bounds().ok_or_else(|| invalid("mesh", "has no triangles"))?;
        let (lo, hi) = (lo.as_dvec3(), hi.as_dvec3());
        let sigma_s = medium.sigma_s.map(f64::from);
        let sigma_a = medium.sigma_a.map(f64::from);
        Ok(MeshReference {
            max_crossings: bvh.triangle_count() + 2,
            bvh,
            sigma_s,
            sigma_a,
            sigma_t: [0, 1, 2].map(|c| sigma_s[c] + sigma_a[c]),
            g: medium.g as f64,
            lights: prepared,
            environment: environment.unwrap_or([0.0; 3]).map(f64::from),
            centre: 0.5 * (lo + hi),
            radius: 0.5 * (hi - lo).length(),
        })
    }

    /// [`MeshReference::new`] on a [`Mesh`]'s positions and triangles.
    pub fn from_mesh(
        mesh: &Mesh,
        medium: &HomogeneousCore,
        lights: &[DirectionalLight],
        environment: Option<Rgb>,
    ) -> Result<MeshReference, ReferenceError> {
        MeshReference::new(&mesh.positions, &mesh.triangles, medium, lights, environment)
    }

    /// Whether `p` (world, mm) is inside the object: the majority vote of
    /// three rays in fixed directions, each saying inside when the first
    /// surface it meets faces away from it.
    pub fn contains(&self, p: DVec3) -> bool {
        if !p.is_finite() {
            return false;
        }
        let inside = |d: &[f64; 3]| matches!(self.bvh.intersect_f64(p, DVec3::from_array(*d), 0.0, f64::INFINITY), Some(h) if !h.front);
        PROBES.iter().filter(|d| inside(d)).count() >= 2
    }

    /// One sample of the radiance arriving at `origin` (world, mm, outside
    /// the object) along the ray `origin + t dir`, t > 0 (light travelling
    /// along `-dir`; `dir` need not be unit), for colour `channel` (0, 1, 2),
    /// with at most `max_depth` scattering events (None: unlimited). An
    /// origin inside the object is taken as outside: the ray then enters at
    /// its first front-facing hit, as a camera ray does.
    pub fn radiance(
        &self,
        origin: DVec3,
        dir: DVec3,
        channel: usize,
        max_depth: Option<u32>,
        rng: &mut Stream,
    ) -> Result<f64, ReferenceError> {
        if channel > 2 {
            return Err(invalid("channel", format!("{channel}: must be 0, 1 or 2")));
        }
        if !origin.is_finite() {
            return Err(invalid("origin", "must be finite"));
        }
        let dir = unit(dir, "dir")?;
        Ok(self.trace(origin, dir, channel, max_depth, rng, &mut Counters::default()).0)
    }

    /// Renders a `width x height` image seen by `camera` with `settings.spp`
    /// samples per pixel and channel (at least 2), `settings.max_depth` and
    /// `settings.seed`. `progress` receives the fraction done, in [0, 1],
    /// from any thread; setting `cancel` stops the render with
    /// [`ReferenceError::Cancelled`].
    pub fn render(
        &self,
        camera: &MeshCamera,
        width: usize,
        height: usize,
        settings: &RenderSpec,
        progress: &(dyn Fn(f64) + Sync),
        cancel: &AtomicBool,
    ) -> Result<MeshRenderOutput, ReferenceError> {
        let start = Instant::now();
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(invalid("image", format!("{width} x {height}: both sides must be within 1..=8192")));
        }
        if settings.spp < 2 || settings.spp > MAX_SPP {
            return Err(invalid("spp", format!("{}: must be within 2..=2^24", settings.spp)));
        }
        let rays = self.camera_rays(camera, width as f64 / height as f64)?;
        let npix = width * height;
        let spp = settings.spp as usize;
        // Work items are (pixel, chunk of samples), merged in a fixed order
        // afterwards, as in `render_slab`.
        let chunks = (256usize.div_ceil(npix)).clamp(1, spp);
        let per_chunk = spp.div_ceil(chunks);
        let total = (npix * chunks) as u64;
        let done = AtomicU64::new(0);
        let report_every = (total / 1000).max(1);
        let batch = chunks * ((1usize << 16) / chunks).max(1);
        let mut mean = Image::filled(width, height, [0.0; 3]);
        let mut stderr = Image::filled(width, height, [0.0; 3]);
        let mut coverage = vec![0.0f32; npix];
        let mut stats = RenderStats::default();
        let mut missing_exits = 0;
        for first in (0..npix * chunks).step_by(batch) {
            let items: Vec<([Moments; 3], u64, Counters)> = (first..(first + batch).min(npix * chunks))
                .into_par_iter()
                .map(|item| {
                    if cancel.load(Ordering::Relaxed) {
                        return Default::default();
                    }
                    let (pixel, chunk) = (item / chunks, item % chunks);
                    let (col, row) = (pixel % width, pixel / width);
                    let mut m = [Moments::default(); 3];
                    let mut hits = 0;
                    let mut k = Counters::default();
                    for s in chunk * per_chunk..((chunk + 1) * per_chunk).min(spp) {
                        let mut rng = Stream::new(settings.seed, pixel as u64, s as u64);
                        for c in 0..3 {
                            let sx = 2.0 * (col as f64 + rng.next()) / width as f64 - 1.0;
                            let sy = 1.0 - 2.0 * (row as f64 + rng.next()) / height as f64;
                            let (o, d) = rays.ray(sx, sy);
                            let (l, entered) = self.trace(o, d, c, settings.max_depth, &mut rng, &mut k);
                            m[c].push(l);
                            hits += entered as u64;
                        }
                    }
                    let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                    if d.is_multiple_of(report_every) {
                        progress(d as f64 / total as f64);
                    }
                    (m, hits, k)
                })
                .collect();
            if cancel.load(Ordering::Relaxed) {
                return Err(ReferenceError::Cancelled);
            }
            for (n, group) in items.chunks(chunks).enumerate() {
                let pixel = first / chunks + n;
                let mut m = [Moments::default(); 3];
                let mut hits = 0;
                for (part, h, k) in group {
                    for c in 0..3 {
                        m[c].merge(&part[c]);
                    }
                    hits += h;
                    stats.collisions += k.collisions;
                    stats.truncated_paths += k.truncated;
                    missing_exits += k.missing_exits;
                }
                mean.data[pixel] = m.map(|x| x.mean as f32);
                stderr.data[pixel] = m.map(|x| x.stderr() as f32);
                coverage[pixel] = (hits as f64 / (3 * spp) as f64) as f32;
            }
        }
        progress(1.0);
        stats.paths = (npix * spp * 3) as u64;
        stats.seconds = start.elapsed().as_secs_f64();
        Ok(MeshRenderOutput { mean, stderr, coverage, stats, missing_exits })
    }

    /// Checks a camera and prepares its rays for an image of aspect `width /
    /// height`, starting outside this object's bounding sphere.
    pub fn camera_rays(&self, camera: &MeshCamera, aspect: f64) -> Result<CameraRays, ReferenceError> {
        if let MeshCamera::Perspective { position, .. } = camera
            && position.is_finite()
            && self.contains(*position)
        {
            return Err(invalid("camera.position", "is inside the object; the camera must be outside"));
        }
        CameraRays::new(camera, self.centre, self.radius, aspect)
    }

    /// One path for channel `c` from `o` (outside) along the unit `d`:
    /// the radiance sample and whether the ray entered the object.
    fn trace(
        &self,
        o: DVec3,
        d: DVec3,
        c: usize,
        max_depth: Option<u32>,
        rng: &mut Stream,
        k: &mut Counters,
    ) -> (f64, bool) {
        let mut weight = 1.0;
        let mut entered = false;
        let Some(mut p) = self.flight(o, d, false, c, rng, &mut weight, &mut entered, k) else {
            return (weight * self.environment[c], entered);
        };
        let mut dir = d;
        let mut l = 0.0;
        let mut depth = 0u32;
        let mut events = 0u64;
        loop {
            k.collisions += 1;
            if max_depth.is_some_and(|n| depth >= n) {
                break;
            }
            depth += 1;
            l += weight * self.direct(p, dir, c, rng, k);
            if max_depth.is_some_and(|n| depth >= n) {
                break;
            }
            if weight < RR_WEIGHT {
                if rng.next() * RR_WEIGHT >= weight {
                    break;
                }
                weight = RR_WEIGHT;
            }
            events += 1;
            if events >= MAX_EVENTS {
                k.truncated += 1;
                break;
            }
            dir = sample_hg(dir, self.g, rng.next2()).0;
            match self.flight(p, dir, true, c, rng, &mut weight, &mut false, k) {
                Some(q) => p = q,
                None => break,
            }
        }
        (l, true)
    }

    /// Next-event estimate at a scattering point `p` inside, for a photon
    /// moving along `dir`, per unit path weight: every directional light
    /// and (if any) the environment, with exact transmittance.
    fn direct(&self, p: DVec3, dir: DVec3, c: usize, rng: &mut Stream, k: &mut Counters) -> f64 {
        let st = self.sigma_t[c];
        let mut l = 0.0;
        for light in &self.lights {
            if light.e[c] > 0.0 {
                let tr = (-st * self.inside_length(p, light.w_l, k)).exp();
                l += hg(dir.dot(light.w_l), self.g) * tr * light.e[c];
            }
        }
        let env = self.environment[c];
        if env > 0.0 {
            // Phase-function sampling: pdf = phase value, which cancels.
            let (w, _) = sample_hg(dir, self.g, rng.next2());
            l += (-st * self.inside_length(p, w, k)).exp() * env;
        }
        l
    }

    /// Total length inside the object along `p + t w`, t > 0, for `p` inside, mm.
    fn inside_length(&self, p: DVec3, w: DVec3, k: &mut Counters) -> f64 {
        let mut len = 0.0;
        self.walk(p, w, true, k, |a, b| {
            len += b - a;
            true
        });
        len
    }

    /// Samples the next scattering point along `o + t d` (t > 0; `o` inside
    /// when `inside`): collisions at rate `sigma_s` inside the object, the
    /// weight times `exp(-sigma_a s)` for the distance `s` travelled inside.
    /// `None`: the path leaves along the line for good. `entered` is set when
    /// the line has any inside part before the collision.
    fn flight(
        &self,
        o: DVec3,
        d: DVec3,
        inside: bool,
        c: usize,
        rng: &mut Stream,
        weight: &mut f64,
        entered: &mut bool,
        k: &mut Counters,
    ) -> Option<DVec3> {
        let (ss, sa) = (self.sigma_s[c], self.sigma_a[c]);
        // Optical depth (in scattering units) to the next collision.
        let mut tau = if ss > 0.0 { -(1.0 - rng.next()).ln() } else { f64::INFINITY };
        let mut at = None;
        self.walk(o, d, inside, k, |a, b| {
            *entered = true;
            let len = b - a;
            if tau < ss * len {
                let t = a + tau / ss;
                *weight *= (-sa * (t - a)).exp();
                at = Some(o + d * t);
                false
            } else {
                tau -= ss * len;
                *weight *= (-sa * len).exp();
                true
            }
        });
        at
    }

    /// The boundary walk (module doc): calls `seg(a, b)` for each inside
    /// interval `[a, b]` of `o + t d`, t > 0, in order, while it returns
    /// true. `inside` is the state at `o` (the first interval then starts at 0).
    fn walk(&self, o: DVec3, d: DVec3, mut inside: bool, k: &mut Counters, mut seg: impl FnMut(f64, f64) -> bool) {
        let (mut t_lo, mut t_in) = (0.0, 0.0);
        for _ in 0..self.max_crossings {
            let Some(h) = self.bvh.intersect_f64(o, d, t_lo, f64::INFINITY) else {
                if inside {
                    k.missing_exits += 1;
                }
                return;
            };
            t_lo = h.t;
            if h.front && !inside {
                t_in = h.t;
                inside = true;
            } else if !h.front && inside {
                inside = false;
                if !seg(t_in, h.t) {
                    return;
                }
            }
        }
        if inside {
            k.missing_exits += 1;
        }
    }
}

/// A camera's rays: `ray(sx, sy)` for image coordinates in [-1, 1]^2 (x
/// right, y up).
pub struct CameraRays {
    origin: DVec3,
    right: DVec3,
    up: DVec3,
    forward: DVec3,
    /// Half the view's width and height: mm (orthographic) or tangents (perspective).
    half: [f64; 2],
    orthographic: bool,
}

impl CameraRays {
    /// Checks a camera and prepares its rays for an image of aspect `width /
    /// height`; an orthographic camera's rays start outside the sphere
    /// `(centre, radius)` that bounds the object.
    pub fn new(camera: &MeshCamera, centre: DVec3, radius: f64, aspect: f64) -> Result<CameraRays, ReferenceError> {
        let frame = |forward: DVec3, up: DVec3| -> Result<(DVec3, DVec3), ReferenceError> {
            let up = unit(up, "camera.up")?;
            let right = forward.cross(up);
            if right.length() < 1e-9 {
                return Err(invalid("camera.up", "must not be parallel to the view direction"));
            }
            let right = right.normalize();
            Ok((right, right.cross(forward)))
        };
        match *camera {
            MeshCamera::Orthographic { centre: c, towards_camera, up, view_height } => {
                if !c.is_finite() {
                    return Err(invalid("camera.centre", "must be finite"));
                }
                if !(view_height.is_finite() && view_height > 0.0) {
                    return Err(invalid("camera.view_height", format!("{view_height}: must be finite and > 0 mm")));
                }
                let forward = -unit(towards_camera, "camera.towards_camera")?;
                let (right, up) = frame(forward, up)?;
                // Start every ray behind the object's bounding sphere.
                let back = (c - centre).length() + radius + 1.0 + 0.5 * view_height * aspect.max(1.0);
                let half = [0.5 * view_height * aspect, 0.5 * view_height];
                Ok(CameraRays { origin: c - forward * back, right, up, forward, half, orthographic: true })
            }
            MeshCamera::Perspective { position, look_at, up, fov_y_deg } => {
                if !position.is_finite() || !look_at.is_finite() {
                    return Err(invalid("camera", "position and look_at must be finite"));
                }
                if !(fov_y_deg.is_finite() && fov_y_deg > 0.0 && fov_y_deg < 180.0) {
                    return Err(invalid("camera.fov_y_deg", format!("{fov_y_deg}: must be within (0, 180) degrees")));
                }
                let forward = unit(look_at - position, "camera.look_at - camera.position")?;
                let (right, up) = frame(forward, up)?;
                let tan = (0.5 * fov_y_deg.to_radians()).tan();
                Ok(CameraRays { origin: position, right, up, forward, half: [tan * aspect, tan], orthographic: false })
            }
        }
    }

    /// The ray origin (orthographic: the image centre's ray origin; pinhole:
    /// the pinhole), world, mm.
    pub fn origin(&self) -> DVec3 {
        self.origin
    }

    /// The image's right, up and forward (into the scene) unit vectors.
    pub fn basis(&self) -> [DVec3; 3] {
        [self.right, self.up, self.forward]
    }

    /// Half the view's width and height: mm (orthographic) or tangents of
    /// the half angles (perspective).
    pub fn half_extent(&self) -> [f64; 2] {
        self.half
    }

    /// Whether the projection is parallel.
    pub fn is_orthographic(&self) -> bool {
        self.orthographic
    }

    /// The ray `(origin, unit direction)` through image coordinates
    /// `(sx, sy)` in `[-1, 1]^2` (x right, y up).
    pub fn ray(&self, sx: f64, sy: f64) -> (DVec3, DVec3) {
        let off = self.right * (sx * self.half[0]) + self.up * (sy * self.half[1]);
        if self.orthographic {
            (self.origin + off, self.forward)
        } else {
            (self.origin, (self.forward + off).normalize())
        }
    }
}

/// Checks indices and positions, then that the surface is closed and
/// oriented outward (see [`MeshReference::new`]).
fn check_closed(positions: &[Vec3], triangles: &[[u32; 3]]) -> Result<(), ReferenceError> {
    if triangles.is_empty() {
        return Err(invalid("mesh", "has no triangles"));
    }
    if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
        return Err(invalid(format!("positions[{i}]"), "must be finite"));
    }
    // Weld vertices by exact position (seams duplicate vertices for their UVs).
    let mut ids: HashMap<[u32; 3], u32> = HashMap::with_capacity(positions.len());
    let weld: Vec<u32> = positions
        .iter()
        .map(|p| {
            let key = (*p + Vec3::ZERO).to_array().map(f32::to_bits); // + 0 turns -0 into +0
            let next = ids.len() as u32;
            *ids.entry(key).or_insert(next)
        })
        .collect();
    let mut edges: HashMap<(u32, u32), i64> = HashMap::with_capacity(triangles.len() * 2);
    let mut volume = 0.0f64;
    for (n, t) in triangles.iter().enumerate() {
        if let Some(&i) = t.iter().find(|&&i| i as usize >= positions.len()) {
            return Err(invalid(
                format!("triangles[{n}]"),
                format!("index {i} is out of range ({} positions)", positions.len()),
            ));
        }
        let [a, b, c] = t.map(|i| positions[i as usize].as_dvec3());
        volume += a.dot(b.cross(c)) / 6.0;
        let w = t.map(|i| weld[i as usize]);
        for e in 0..3 {
            let (p, q) = (w[e], w[(e + 1) % 3]);
            if p != q {
                *edges.entry((p.min(q), p.max(q))).or_insert(0) += if p < q { 1 } else { -1 };
            }
        }
    }
    let open = edges.values().filter(|&&v| v != 0).count();
    if open > 0 {
        return Err(invalid(
            "mesh",
            format!(
                "is not closed and consistently oriented: {open} edges lack a matching edge in the opposite \
                 direction (the medium needs a closed surface)"
            ),
        ));
    }
    if volume.is_nan() || volume <= 0.0 {
        return Err(invalid(
            "mesh",
            format!(
                "encloses a signed volume of {volume:.6e} mm^3: triangles must be counter-clockwise seen from outside"
            ),
        ));
    }
    Ok(())
}
