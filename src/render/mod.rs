//! Real-time rendering of an object made of a compressed material (paper
//! Sec. 4): the resident GPU renderer ([`gpu`]) and its CPU twin ([`cpu`]),
//! which evaluates the same compressed formulas pixel by pixel and is what
//! the GPU is tested against.
//!
//! # The frame (PHYSICS.md "Rendering")
//! Per pixel, at the surface point `x` seen through the pixel's centre (row
//! 0 at the top), in the local frame of `x` (interpolated normal and
//! MikkTSpace tangent), with `t` the texel under `x` and `w_v` the direction
//! to the eye (its `z` clamped to at least `1e-3`, as the CPU model does):
//! - **local** lighting, directional lights `l` (world direction `w_l`
//!   towards the light, irradiance `E_l`):
//!   `L = sum_l [f_shell(t, w_v, w'_l) V_l(x) + f_core(t, w_v) max(0, L_c(x, w_l))] E_l`,
//!   `f_shell`, `f_core` the compressed material
//!   ([`Compressed::eval_local_taps`](crate::compress::Compressed::eval_local_taps),
//!   [`eval_core_taps`](crate::compress::Compressed::eval_core_taps), with
//!   the renderer's lookups between sampled directions, [`Interpolation`]:
//!   piecewise linear by default), `L_c(x, w)` each vertex's direction
//!   table read at `w` ([`crate::core::table::blend`]; an object without one:
//!   `sum_k c_k(x) Y_k(w)`), blended barycentrically, and `V_l` the macro-scale visibility (a shadow map on
//!   the GPU, a shadow ray on the CPU; the paper ignores it; off: `V = 1`);
//! - **environment** lighting, an environment's SH vector `L` (object frame,
//!   radiance coefficients):
//!   `L = sum_i c_i(t, w_v) (M_T L)_i + f_core(t, w_v) max(0, sum_k c_k(x) L_k)`,
//!   `c_i` the shell's SH coefficients
//!   ([`eval_env_taps`](crate::compress::Compressed::eval_env_taps)) and `M_T` the
//!   transfer matrix, blended barycentrically.
//!
//! The object's frame is the world frame. Output is linear radiance; the
//! tone map for PNG is [`crate::image_io::tone_map`].

pub mod cpu;
pub mod gpu;

/// The lookups between sampled directions, per direction: a renderer's
/// choice, which its CPU twin follows ([`cpu::render_with`]). The default
/// is [`Taps::Linear`] for both: three taps per lookup, as accurate as
/// bilinear (`tests/transport_oracles.rs`, 6.7 % against 6.6 % at 8 x 8
/// on the slab's single-scattering closed form; 1.11 % against 1.14 % at
/// 16 x 16), at 9 (view, light) products a pixel instead of 16.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Interpolation {
    /// Between sampled view directions.
    pub views: Taps,
    /// Between sampled light directions (local mode).
    pub lights: Taps,
}

impl Interpolation {
    /// Bilinear between the views and between the lights:
    /// [`crate::compress::Compressed::eval_local`]'s formulas.
    pub const BILINEAR: Interpolation = Interpolation { views: Taps::Bilinear, lights: Taps::Bilinear };
}

use glam::{DVec3, Vec3};
use serde::{Deserialize, Serialize};

use crate::envmap::EnvSh;
pub use crate::hemisphere::Taps;
use crate::mesh::Mesh;
use crate::reference::DirectionalLight;
use crate::reference::mesh::{CameraRays, MeshCamera};

/// Lights a local-mode frame may have.
pub const MAX_LIGHTS: usize = 4;
/// Largest frame side, pixels.
pub const MAX_SIDE: u32 = 8192;

/// Errors of rendering.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// A parameter is out of range; `field` names it.
    #[error("{field}: {message}")]
    Invalid {
        /// The parameter.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The GPU failed.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// The renderer's pipelines failed validation on the adapter (an
    /// OpenGL one cannot render to its float targets); the message names
    /// the cause.
    #[error("{0}")]
    Unsupported(String),
    /// A shader failed to compose.
    #[error(transparent)]
    Shader(#[from] crate::gpu::shaders::ShaderError),
    /// Reading the frame back failed.
    #[error(transparent)]
    Readback(#[from] crate::gpu::readback::ReadbackError),
}

pub(crate) fn invalid(field: impl Into<String>, message: impl Into<String>) -> RenderError {
    RenderError::Invalid { field: field.into(), message: message.into() }
}

/// Which lighting a frame uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Directional lights (the local-lighting SRTF).
    #[default]
    Local,
    /// An environment in SH (the environment-lighting SRTF).
    Environment,
}

/// Everything one frame depends on: the parameters a frame uploads.
#[derive(Clone, Debug)]
pub struct FrameParams {
    /// The camera.
    pub camera: MeshCamera,
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Lighting mode.
    pub mode: Mode,
    /// Directional lights (local mode; 1 to [`MAX_LIGHTS`]).
    pub lights: Vec<DirectionalLight>,
    /// The environment's SH vector (environment mode).
    pub environment: Option<EnvSh>,
    /// Shadow the shell term of directional lights.
    pub shadows: bool,
    /// Side of each light's shadow map, texels.
    pub shadow_map: u32,
    /// Shade every pixel as if seen from this world direction (towards the
    /// eye) instead of the camera's: with an orthographic camera straight
    /// above a slab this lays the frame out in texture space, the image
    /// `srtf reference` makes of a slab for any view direction.
    pub shade_view: Option<DVec3>,
}

impl FrameParams {
    /// A local-mode frame with one light and shadows on.
    pub fn local(camera: MeshCamera, width: u32, height: u32, light: DirectionalLight) -> FrameParams {
        FrameParams {
            camera,
            width,
            height,
            mode: Mode::Local,
            lights: vec![light],
            environment: None,
            shadows: true,
            shadow_map: 2048,
            shade_view: None,
        }
    }

    /// Checks the parameters and prepares the camera rays for `mesh`.
    pub fn check(&self, mesh: &Mesh) -> Result<CameraRays, RenderError> {
        let (centre, radius) = bounds(mesh);
        self.check_with_bounds(centre, radius)
    }

    /// [`FrameParams::check`] for an object bounded by the sphere `(centre, radius)`.
    pub fn check_with_bounds(&self, centre: DVec3, radius: f64) -> Result<CameraRays, RenderError> {
        for (name, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || v > MAX_SIDE {
                return Err(invalid(name, format!("must be within 1..={MAX_SIDE} pixels, got {v}")));
            }
        }
        match self.mode {
            Mode::Local => {
                if self.lights.is_empty() || self.lights.len() > MAX_LIGHTS {
                    return Err(invalid(
                        "lights",
                        format!("local mode takes 1 to {MAX_LIGHTS} lights, got {}", self.lights.len()),
                    ));
                }
                for (n, l) in self.lights.iter().enumerate() {
                    if !l.direction.is_finite() || l.direction.length() < 1e-12 {
                        return Err(invalid(format!("lights[{n}].direction"), "must be non-zero and finite"));
                    }
                    if l.irradiance.iter().any(|x| !x.is_finite() || *x < 0.0) {
                        return Err(invalid(format!("lights[{n}].irradiance"), "must be finite and >= 0"));
                    }
                }
            }
            Mode::Environment => match &self.environment {
                None => return Err(invalid("environment", "environment mode needs an environment")),
                Some(e) => {
                    if e.coeffs.iter().flatten().any(|x| !x.is_finite()) {
                        return Err(invalid("environment", "its SH coefficients must be finite"));
                    }
                }
            },
        }
        if let Some(v) = self.shade_view
            && !(v.is_finite() && v.length() > 1e-12)
        {
            return Err(invalid("shade_view", "must be non-zero and finite"));
        }
        if self.shadows && !(16..=8192).contains(&self.shadow_map) {
            return Err(invalid("shadow_map", format!("must be within 16..=8192 texels, got {}", self.shadow_map)));
        }
        CameraRays::new(&self.camera, centre, radius, self.width as f64 / self.height as f64)
            .map_err(|e| invalid("camera", e.to_string()))
    }
}

/// The bounding sphere the renderers and the mesh reference use: the centre
/// of the axis-aligned box and half its diagonal.
pub fn bounds(mesh: &Mesh) -> (DVec3, f64) {
    let (lo, hi) = mesh
        .positions
        .iter()
        .fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
    let (lo, hi) = (lo.as_dvec3(), hi.as_dvec3());
    (0.5 * (lo + hi), 0.5 * (hi - lo).length())
}

/// An orthographic camera that frames the whole object from `towards_camera`.
pub fn framing_camera(mesh: &Mesh, towards_camera: DVec3, up: DVec3) -> MeshCamera {
    let (centre, radius) = bounds(mesh);
    MeshCamera::Orthographic { centre, towards_camera, up, view_height: 2.2 * radius }
}

/// The counts of coefficients a frame's terms use (shared by both renderers).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Counts {
    /// `L_c` coefficients per vertex.
    pub core: usize,
    /// Environment coefficients dotted with `L_c`.
    pub core_env: usize,
    /// Local coefficients of `M_T L` (transfer rows).
    pub rows: usize,
    /// Environment coefficients multiplied by `M_T` (transfer columns).
    pub cols: usize,
    /// Transfer side.
    pub side: usize,
}

impl Counts {
    pub fn new(core_bands: usize, transfer_bands: usize, env: Option<&EnvSh>) -> Counts {
        let core = core_bands * core_bands;
        let side = transfer_bands * transfer_bands;
        let ne = env.map(|e| e.bands * e.bands).unwrap_or(0);
        Counts { core, core_env: core.min(ne), rows: side, cols: side.min(ne), side }
    }
}
