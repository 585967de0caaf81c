//! Frames: the parameters of one view of an object, the renderer behind a
//! small trait, and the PNG and EXR encoders of the response.
//!
//! [`FrameRenderer`] is the seam for the GPU renderer: it takes a decoded
//! object, its material and plain [`FrameParams`], and returns a linear
//! image. [`CpuRenderer`] implements it with the CPU model renderer
//! ([`crate::object::render::render`], uncompressed tables); it renders
//! local (directional) lighting only.
//!
//! Camera: an orbit about the centre of the object's bounding box, world
//! frame (+Y up, mm). The direction *towards* the camera is
//! `(cos el sin az, sin el, cos el cos az)`: azimuth 0 looks from +Z,
//! 90 degrees from +X. Orthographic by default (view height 2.2 times the
//! bounding-sphere radius unless given), perspective when a distance is given.

use glam::{DVec3, Vec3};
use serde::Serialize;

use crate::image_io::{Image, tone_map};
use crate::object::ObjectAsset;
use crate::reference::DirectionalLight;
use crate::reference::mesh::{MeshCamera, MeshReference};
use crate::transport::material::Tables;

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
    /// An environment map (by asset id).
    Environment {
        /// The environment asset's id.
        environment: String,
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
    /// Directional lights (local mode).
    pub lights: Vec<Light>,
    /// Lighting mode.
    pub mode: Mode,
    /// Exposure, stops (PNG only: linear times `2^exposure`).
    pub exposure: f32,
    /// Rays per pixel side.
    pub supersample: usize,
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
            supersample: 1,
        }
    }
}

/// Normalises a direction (callers check it is non-zero and finite).
pub fn normalize(v: [f64; 3]) -> [f64; 3] {
    let d = DVec3::from_array(v).normalize();
    d.to_array()
}

/// Why a frame was not rendered.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The renderer does not do this (e.g. environment mode on the CPU).
    #[error("{0}")]
    Unsupported(String),
    /// A parameter does not fit this object.
    #[error("{field}: {message}")]
    Invalid {
        /// The parameter.
        field: String,
        /// The rule.
        message: String,
    },
}

/// A renderer of frames.
pub trait FrameRenderer: Send + Sync {
    /// A name that changes whenever the renderer's output changes (part of the ETag).
    fn name(&self) -> &'static str;
    /// Renders `object` in its `material` as `params` say: linear radiance,
    /// row 0 at the top, background 0.
    fn render(&self, object: &ObjectAsset, material: &Tables, params: &FrameParams) -> Result<Image, RenderError>;
}

/// The CPU model renderer.
pub struct CpuRenderer;

/// A box around `lo..hi` (padded so it has volume), as a closed, outward
/// triangle mesh: the camera framing needs only the object's bounds, and a
/// box is closed whatever the object's mesh is.
fn bounding_box(lo: Vec3, hi: Vec3) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let pad = 0.01 * (hi - lo).max_element().max(1e-3);
    let (lo, hi) = (lo - Vec3::splat(pad), hi + Vec3::splat(pad));
    let p: Vec<Vec3> = (0..8)
        .map(|i| {
            Vec3::new(
                if i & 1 != 0 { hi.x } else { lo.x },
                if i & 2 != 0 { hi.y } else { lo.y },
                if i & 4 != 0 { hi.z } else { lo.z },
            )
        })
        .collect();
    let c = 0.5 * (lo + hi);
    let quads = [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]];
    let mut t = Vec::new();
    for q in quads {
        for tri in [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] {
            let [a, b, d] = tri.map(|i| p[i as usize]);
            let outward = (b - a).cross(d - a).dot((a + b + d) / 3.0 - c) > 0.0;
            t.push(if outward { tri } else { [tri[0], tri[2], tri[1]] });
        }
    }
    (p, t)
}

impl FrameRenderer for CpuRenderer {
    fn name(&self) -> &'static str {
        "cpu-model-1"
    }

    fn render(&self, object: &ObjectAsset, material: &Tables, params: &FrameParams) -> Result<Image, RenderError> {
        let environment = match &params.mode {
            Mode::Local => None,
            Mode::Environment { environment } => Some(environment),
        };
        if environment.is_some() {
            return Err(RenderError::Unsupported(
                "environment mode is not rendered by the CPU renderer yet; use mode=local".into(),
            ));
        }
        let pos = &object.mesh.positions;
        let lo = pos.iter().fold(Vec3::splat(f32::INFINITY), |a, p| a.min(*p));
        let hi = pos.iter().fold(Vec3::splat(f32::NEG_INFINITY), |a, p| a.max(*p));
        let (bp, bt) = bounding_box(lo, hi);
        let marble = crate::scene::HomogeneousCore { sigma_s: [1.0; 3], sigma_a: [0.01; 3], g: 0.0 };
        let framing = MeshReference::new(&bp, &bt, &marble, &[], None)
            .map_err(|e| RenderError::Invalid { field: "object".into(), message: e.to_string() })?;
        let centre = (0.5 * (lo + hi)).as_dvec3();
        let radius = 0.5 * (hi - lo).length() as f64;
        let (az, el) = (params.azimuth_deg.to_radians(), params.elevation_deg.to_radians());
        let towards = DVec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos());
        let camera = match params.projection {
            Projection::Orthographic { view_height_mm } => MeshCamera::Orthographic {
                centre,
                towards_camera: towards,
                up: DVec3::Y,
                view_height: view_height_mm.unwrap_or(2.2 * radius.max(1e-3)),
            },
            Projection::Perspective { distance_mm, fov_y_deg } => MeshCamera::Perspective {
                position: centre + towards * distance_mm,
                look_at: centre,
                up: DVec3::Y,
                fov_y_deg,
            },
        };
        let rays = framing
            .camera_rays(&camera, params.width as f64 / params.height as f64)
            .map_err(|e| RenderError::Invalid { field: "camera".into(), message: e.to_string() })?;
        let lights: Vec<DirectionalLight> = params
            .lights
            .iter()
            .map(|l| DirectionalLight { direction: DVec3::from_array(l.direction), irradiance: l.irradiance })
            .collect();
        let opts = crate::object::render::ModelOptions { supersample: params.supersample, ..Default::default() };
        let frame = crate::object::render::render(object, material, &lights, &rays, params.width, params.height, &opts);
        Ok(frame.image)
    }
}

/// An output format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// 8-bit sRGB PNG, tone-mapped with the exposure.
    Png,
    /// Linear float32 RGB OpenEXR.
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
}

/// Encodes a PNG in memory with the tone map of [`crate::image_io::write_png`].
pub fn encode_png(img: &Image, exposure: f32) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let bytes: Vec<u8> = img.data.iter().flat_map(|p| p.map(|v| tone_map(v, exposure))).collect();
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&bytes, img.width as u32, img.height as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Encodes a linear float32 RGB EXR in memory, as [`crate::image_io::write_exr`] writes files.
pub fn encode_exr(img: &Image) -> Result<Vec<u8>, String> {
    use exr::prelude::*;
    let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
        let p = img.data[y * img.width + x];
        (p[0], p[1], p[2])
    });
    let layer = Layer::new((img.width, img.height), LayerAttributes::default(), Encoding::FAST_LOSSLESS, channels);
    let mut out = std::io::Cursor::new(Vec::new());
    exr::image::Image::from_layer(layer).write().to_buffered(&mut out).map_err(|e| e.to_string())?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounding_box_is_closed_and_outward() {
        let (p, t) = bounding_box(Vec3::new(-1.0, 0.0, -2.0), Vec3::new(1.0, 0.0, 2.0));
        let m = crate::scene::HomogeneousCore { sigma_s: [1.0; 3], sigma_a: [0.01; 3], g: 0.0 };
        MeshReference::new(&p, &t, &m, &[], None).expect("a flat object still gets a closed box");
    }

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
}
