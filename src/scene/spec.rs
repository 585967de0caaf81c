//! The parts of a scene document other than the core (see [`super::core`]).
//!
//! Every closed set (object, light, camera) is an enum tagged by `"type"`, so
//! that later kinds (meshes, perspective cameras, environments) are added as
//! new variants without breaking existing documents.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::Rgb;
use crate::volume::presets::PresetSpec;

/// Where the base volume comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum MaterialSpec {
    /// `{"preset": {"name": "jade", "seed": 1}}`: a procedural preset.
    Preset(PresetSpec),
    /// `{"file": "path.vol"}`: a volume file in the srtf format; a relative
    /// path is relative to the scene document's directory.
    File(PathBuf),
}

/// The object the material covers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObjectSpec {
    /// `{"type": "slab"}`: the base volume tiled periodically over the
    /// infinite plane world Y = 0 (its reference plane), material below it.
    /// Volume x -> world +X, volume y -> world -Z, volume z -> world +Y.
    Slab {},
}

/// A light source. Radiometric quantities are linear RGB.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum LightSpec {
    /// A distant directional light.
    Directional {
        /// World direction *towards* the light; normalised when the scene loads.
        direction: [f64; 3],
        /// Irradiance `E_perp` on a surface perpendicular to the beam, per channel (W/mm^2, or any
        /// consistent unit: the renderer is linear).
        irradiance: Rgb,
    },
    /// A uniform diffuse source of the given radiance entering through the
    /// shell's bottom plane (the `f_core` switch). It replaces the core: the
    /// region below the shell is then an emitting perfect absorber, and the
    /// scene's `core` must be `"absorber"`.
    DiffuseBelow {
        /// Radiance of the source, per channel (W/(mm^2 sr), or any consistent unit).
        radiance: Rgb,
    },
}

/// The camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum CameraSpec {
    /// A distant orthographic camera. Its image is the radiance leaving the
    /// reference plane towards the camera, laid out on the plane (texture
    /// space), one tile of the base volume by default.
    Orthographic {
        /// World direction *towards* the camera; normalised when the scene
        /// loads; its world Y component must be > 0 (above the plane).
        direction: [f64; 3],
    },
}

/// The output image's size, pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSpec {
    /// Pixels per row, 1..=8192.
    pub width: usize,
    /// Rows, 1..=8192.
    pub height: usize,
}

/// Monte Carlo settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderSpec {
    /// Independent samples per pixel and channel (at least 2, for the standard error).
    pub spp: u32,
    /// Seed of every random stream.
    pub seed: u64,
    /// Largest number of scattering events per path (`null`: unlimited; 1:
    /// single scattering; 0: unscattered light only).
    pub max_depth: Option<u32>,
}

impl Default for RenderSpec {
    fn default() -> Self {
        RenderSpec { spp: 256, seed: 1, max_depth: None }
    }
}
