//! Frames: the parameters of one view of an object, the renderers behind a
//! small trait, and the PNG and EXR encoders of the response.
//!
//! [`FrameRenderer`] is the seam between the HTTP side and the renderers:
//! it takes a [`Prepared`] frame (the decoded object, its compressed
//! material and the renderer's [`crate::render::FrameParams`]) and returns
//! a linear image, asynchronously. Two implement it:
//! - [`super::gpu::GpuFrames`], the resident GPU renderer on the one device
//!   thread (the service's default);
//! - [`CpuTwin`], the CPU twin of the same formulas
//!   ([`crate::render::cpu::render`], shadow rays instead of shadow maps),
//!   the fallback when no GPU adapter is found, and the reference of the
//!   GPU frames in `tests/service_gpu.rs`.
//!
//! Camera: an orbit about the centre of the object's bounding box, world
//! frame (+Y up, mm). The direction *towards* the camera is
//! `(cos el sin az, sin el, cos el cos az)`: azimuth 0 looks from +Z,
//! 90 degrees from +X. Orthographic by default (view height 2.2 times the
//! bounding-sphere radius unless given), perspective when a distance is given.

use std::sync::Arc;

use futures_util::future::BoxFuture;
use glam::DVec3;
use serde::Serialize;

use crate::compress::Compressed;
use crate::envmap::{EnvSh, WindowSpec};
use crate::image_io::Image;
use crate::object::ObjectAsset;
use crate::reference::DirectionalLight;
use crate::reference::mesh::MeshCamera;

/// How the camera projects.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum Projection {
    /// Parallel rays.
    Orthographic {
        /// Height of the view, mm (None: framed to the object).
        view_height_mm: Option<f64>,
    },
    /// A pinhole.
    Perspective {
        /// Distance from the orbit centre, mm.
        distance_mm: f64,
        /// Vertical field of view, degrees.
        fov_y_deg: f64,
    },
}

/// A directional light, world frame.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Light {
    /// Direction towards the light (unit).
    pub direction: [f64; 3],
    /// Irradiance perpendicular to the beam, per channel.
    pub irradiance: [f32; 3],
}

/// How the object is lit.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum Mode {
    /// Directional lights.
    Local,
    /// An environment map (by asset id), projected to SH with the object's
    /// transfer bands.
    Environment {
        /// The environment asset's id.
        environment: String,
        /// Rotation of the map about world +Y, degrees.
        yaw_deg: f64,
        /// SH ringing window.
        window: WindowSpec,
    },
}

/// Everything a frame depends on (besides the object). Serialised
/// canonically for the ETag.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrameParams {
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Orbit azimuth about +Y, degrees.
    pub azimuth_deg: f64,
    /// Orbit elevation, degrees, within [-89, 89].
    pub elevation_deg: f64,
    /// Projection.
    pub projection: Projection,
    /// Directional lights (local mode; 1 to [`crate::render::MAX_LIGHTS`]).
    pub lights: Vec<Light>,
    /// Lighting mode.
    pub mode: Mode,
    /// Exposure, stops (the PNG's tone map and the EXR's scale, `2^exposure`).
    pub exposure: f32,
    /// Shadow the shell term of directional lights (shadow maps on the GPU).
    pub shadows: bool,
    /// Shift of the view centre along image right and up, in view heights.
    pub pan: [f64; 2],
    /// Magnification: the orthographic view height, or the perspective
    /// distance, is divided by it.
    pub magnify: f64,
}

impl Default for FrameParams {
    fn default() -> Self {
        FrameParams {
            width: 256,
            height: 256,
            azimuth_deg: 30.0,
            elevation_deg: 25.0,
            projection: Projection::Orthographic { view_height_mm: None },
            lights: vec![Light { direction: normalize([0.3, 0.8, 0.5]), irradiance: [1.0; 3] }],
            mode: Mode::Local,
            exposure: 0.0,
            shadows: true,
            pan: [0.0; 2],
            magnify: 1.0,
        }
    }
}

/// Side of each light's shadow map in served frames, texels (the CLI's
/// default is 2048; 1024 keeps a software rasteriser's frame time down).
pub const SHADOW_MAP: u32 = 1024;

/// Normalises a direction (callers check it is non-zero and finite).
pub fn normalize(v: [f64; 3]) -> [f64; 3] {
    let d = DVec3::from_array(v).normalize();
    d.to_array()
}

impl FrameParams {
    /// The orbit camera for an object bounded by the sphere `(centre, radius)`.
    pub fn camera(&self, centre: DVec3, radius: f64) -> MeshCamera {
        let (az, el) = (self.azimuth_deg.to_radians(), self.elevation_deg.to_radians());
        let towards = DVec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos());
        // Image up and right (elevation stays within 89 degrees, so +Y is never parallel).
        let up = (DVec3::Y - towards * towards.y).normalize();
        let right = up.cross(towards);
        let shift = |view_height: f64| (right * self.pan[0] + up * self.pan[1]) * view_height;
        match self.projection {
            Projection::Orthographic { view_height_mm } => {
                let view_height = view_height_mm.unwrap_or(2.2 * radius.max(1e-3)) / self.magnify;
                MeshCamera::Orthographic {
                    centre: centre + shift(view_height),
                    towards_camera: towards,
                    up: DVec3::Y,
                    view_height,
                }
            }
            Projection::Perspective { distance_mm, fov_y_deg } => {
                let d = distance_mm / self.magnify;
                let s = shift(2.0 * d * (0.5 * fov_y_deg.to_radians()).tan());
                MeshCamera::Perspective {
                    position: centre + towards * d + s,
                    look_at: centre + s,
                    up: DVec3::Y,
                    fov_y_deg,
                }
            }
        }
    }

    /// The renderer's parameters for an object bounded by `(centre, radius)`,
    /// with the environment's SH vector in environment mode.
    pub fn to_render(&self, centre: DVec3, radius: f64, environment: Option<EnvSh>) -> crate::render::FrameParams {
        let local = matches!(self.mode, Mode::Local);
        crate::render::FrameParams {
            camera: self.camera(centre, radius),
            width: self.width as u32,
            height: self.height as u32,
            mode: if local { crate::render::Mode::Local } else { crate::render::Mode::Environment },
            lights: if local {
                self.lights
                    .iter()
                    .map(|l| DirectionalLight { direction: DVec3::from_array(l.direction), irradiance: l.irradiance })
                    .collect()
            } else {
                Vec::new()
            },
            environment,
            shadows: self.shadows,
            shadow_map: SHADOW_MAP,
            shade_view: None,
        }
    }
}

/// Why a frame was not rendered.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// A parameter does not fit this object (422).
    #[error("{field}: {message}")]
    Invalid {
        /// The parameter.
        field: String,
        /// The rule.
        message: String,
    },
    /// The renderer's queue is full: retry after a moment (503).
    #[error("the renderer is busy: {0}")]
    Busy(String),
    /// The renderer failed (500; the detail is logged, not sent).
    #[error("{0}")]
    Failed(String),
}

impl From<crate::render::RenderError> for FrameError {
    fn from(e: crate::render::RenderError) -> Self {
        match e {
            crate::render::RenderError::Invalid { field, message } => FrameError::Invalid { field, message },
            e => FrameError::Failed(e.to_string()),
        }
    }
}

/// One frame, ready for a renderer: what to draw and how.
#[derive(Clone)]
pub struct Prepared {
    /// The object's asset id (the GPU's residency key).
    pub object_id: String,
    /// The compressed material's asset id (the GPU's residency key).
    pub material_id: String,
    /// The decoded object.
    pub object: Arc<ObjectAsset>,
    /// Its compressed material.
    pub material: Arc<Compressed>,
    /// The renderer's parameters.
    pub params: crate::render::FrameParams,
    /// Whether the request went away before the frame was rendered.
    pub ticket: Ticket,
}

/// Tells a renderer whether anyone still waits for a frame. The request
/// holds the [`Ticket::guard`]; when its future is dropped (a client that
/// hung up, a request past its time limit) the guard marks the ticket, and
/// a renderer that has not started the frame yet skips it
/// ([`Ticket::abandoned`]) instead of spending the GPU on it.
#[derive(Clone)]
pub struct Ticket {
    gone: Arc<std::sync::atomic::AtomicBool>,
    metrics: Option<Arc<super::metrics::Metrics>>,
}

/// Marks its [`Ticket`] abandoned when dropped.
pub struct TicketGuard(Arc<std::sync::atomic::AtomicBool>);

impl Drop for TicketGuard {
    fn drop(&mut self) {
        self.0.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

impl Ticket {
    /// A ticket counting skipped frames in `metrics`.
    pub fn new(metrics: Option<Arc<super::metrics::Metrics>>) -> Ticket {
        Ticket { gone: Default::default(), metrics }
    }

    /// The guard the request keeps while it waits.
    pub fn guard(&self) -> TicketGuard {
        TicketGuard(self.gone.clone())
    }

    /// True (and counted) if the requester is gone: the renderer skips the frame.
    pub fn abandoned(&self) -> bool {
        let gone = self.gone.load(std::sync::atomic::Ordering::Relaxed);
        if gone && let Some(m) = &self.metrics {
            m.frame_abandoned();
        }
        gone
    }
}

/// A rendered frame.
#[derive(Clone, Debug)]
pub struct Rendered {
    /// Linear radiance, row 0 at the top, background 0.
    pub image: Image,
    /// Rendering (and, on the GPU, uploads and the GPU's own time), ms.
    pub render_ms: f64,
    /// Reading the frame back from the GPU, ms (0 on the CPU).
    pub readback_ms: f64,
}

/// A renderer of frames.
pub trait FrameRenderer: Send + Sync {
    /// A name that changes whenever the renderer's output changes (part of the ETag).
    fn name(&self) -> &'static str;
    /// What renders (for logs, `/readyz` and metrics): the adapter's name, or "cpu".
    fn describe(&self) -> String;
    /// Renders `frame`. Never blocks the caller: the work runs on the
    /// device thread or a blocking thread and the future waits for it.
    fn render(&self, frame: Prepared) -> BoxFuture<'static, Result<Rendered, FrameError>>;
    /// GPU bytes held by resident assets (0 for the CPU).
    fn resident_bytes(&self) -> u64 {
        0
    }
    /// Frames it renders at once (its devices): a stream keeps this many
    /// renders in flight, and one more frame encoding.
    fn parallelism(&self) -> usize {
        1
    }
}

/// The CPU twin of the GPU renderer ([`crate::render::cpu::render`]).
pub struct CpuTwin;

impl FrameRenderer for CpuTwin {
    fn name(&self) -> &'static str {
        "cpu-twin-1"
    }

    fn describe(&self) -> String {
        "cpu".into()
    }

    fn render(&self, frame: Prepared) -> BoxFuture<'static, Result<Rendered, FrameError>> {
        Box::pin(async move {
            let t0 = std::time::Instant::now();
            let image = tokio::task::spawn_blocking(move || {
                if frame.ticket.abandoned() {
                    return Err(FrameError::Failed("abandoned by its request".into()));
                }
                crate::render::cpu::render(&frame.object, &frame.material, &frame.params)
                    .map(|f| f.image)
                    .map_err(FrameError::from)
            })
            .await
            .map_err(|e| FrameError::Failed(e.to_string()))??;
            Ok(Rendered { image, render_ms: t0.elapsed().as_secs_f64() * 1e3, readback_ms: 0.0 })
        })
    }
}

/// An output format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// 8-bit sRGB PNG, tone-mapped with the exposure.
    Png,
    /// Linear float32 RGB OpenEXR, scaled by `2^exposure`.
    Exr,
}

impl Format {
    /// The media type.
    pub fn mime(self) -> &'static str {
        match self {
            Format::Png => "image/png",
            Format::Exr => "image/x-exr",
        }
    }

    /// The label of the frame metrics.
    pub fn name(self) -> &'static str {
        match self {
            Format::Png => "png",
            Format::Exr => "exr",
        }
    }

    /// Encodes `img` with `exposure`.
    pub fn encode(self, img: &Image, exposure: f32) -> Result<Vec<u8>, String> {
        match self {
            Format::Png => crate::image_io::encode_png(img, exposure),
            Format::Exr => crate::image_io::encode_exr(img, exposure),
        }
        .map_err(|e| e.to_string())
    }
}

/// Encodes a PNG in memory ([`crate::image_io::encode_png`]).
pub fn encode_png(img: &Image, exposure: f32) -> Result<Vec<u8>, String> {
    Format::Png.encode(img, exposure)
}

/// Encodes a linear float32 RGB EXR in memory at exposure 0 ([`crate::image_io::encode_exr`]).
pub fn encode_exr(img: &Image) -> Result<Vec<u8>, String> {
    Format::Exr.encode(img, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoders_round_trip() {
        let img = Image { width: 3, height: 2, data: vec![[0.0, 0.5, 1.0]; 6] };
        let png = encode_png(&img, 0.0).unwrap();
        assert!(png.starts_with(b"\x89PNG"));
        let exr = encode_exr(&img).unwrap();
        assert!(exr.starts_with(&[0x76, 0x2f, 0x31, 0x01]));
        let back = crate::envmap::decode(&exr, None).unwrap();
        assert_eq!(back.data, img.data);
    }

    #[test]
    fn orbit_camera_looks_from_plus_z_at_azimuth_0() {
        let p = FrameParams { azimuth_deg: 0.0, elevation_deg: 0.0, ..Default::default() };
        let MeshCamera::Orthographic { towards_camera, view_height, .. } = p.camera(DVec3::ZERO, 2.0) else {
            panic!("orthographic by default")
        };
        assert!((towards_camera - DVec3::Z).length() < 1e-12);
        assert!((view_height - 4.4).abs() < 1e-12);
        let p = FrameParams { azimuth_deg: 90.0, elevation_deg: 0.0, ..Default::default() };
        let MeshCamera::Orthographic { towards_camera, .. } = p.camera(DVec3::ZERO, 2.0) else { panic!() };
        assert!((towards_camera - DVec3::X).length() < 1e-12);
        // Pan: from +Z, image right is +X and up +Y; magnify halves the view.
        let p =
            FrameParams { azimuth_deg: 0.0, elevation_deg: 0.0, pan: [0.5, -0.25], magnify: 2.0, ..Default::default() };
        let MeshCamera::Orthographic { centre, view_height, .. } = p.camera(DVec3::ZERO, 2.0) else { panic!() };
        assert!((view_height - 2.2).abs() < 1e-12);
        assert!((centre - DVec3::new(1.1, -0.55, 0.0)).length() < 1e-12, "{centre}");
    }
}
