//! The parts of a scene document other than the core ([`super::core`]), the
//! object ([`super::object`]), the camera ([`super::camera`]) and the
//! environment ([`super::environment`]).
//!
//! Every closed set (object, light, camera) is an enum tagged by `"type"`, so
//! that later kinds are added as new variants without breaking existing
//! documents.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::Rgb;
use crate::volume::presets::PresetSpec;

/// Where the shell material comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum MaterialSpec {
    /// `{"preset": {"name": "jade", "seed": 1}}`: a procedural preset base volume.
    Preset(PresetSpec),
    /// `{"file": "path.vol"}`: a base volume file in the srtf format; a
    /// relative path is relative to the scene document's directory.
    File(PathBuf),
    /// `{"asset": "path.srtfmat"}`: a precomputed material asset (the output
    /// of `srtf precompute`, [`crate::transport::material::Tables`]); relative
    /// to the document's directory. It holds no base volume, so the slab
    /// reference cannot render it.
    Asset(PathBuf),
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
    /// scene's `core` must be `"absorber"`. Only for the `slab` object.
    DiffuseBelow {
        /// Radiance of the source, per channel (W/(mm^2 sr), or any consistent unit).
        radiance: Rgb,
    },
}

/// What lights the object.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LightingMode {
    /// The `lights` alone (at least one); an `environment`, if given, is not used.
    #[default]
    Local,
    /// The `environment` alone (required); `lights` are not used and may be empty.
    Environment,
}

/// The output image: size and exposure.
///
/// Tone map of the outputs (the same for every renderer): EXR holds `linear *
/// 2^exposure` as 32-bit floats; PNG holds `linear * 2^exposure`, clamped to
/// [0, 1], encoded with the sRGB transfer function (IEC 61966-2-1), rounded
/// to 8 bits ([`crate::image_io::tone_map`], [`super::output`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSpec {
    /// Pixels per row, 1..=8192.
    pub width: usize,
    /// Rows, 1..=8192.
    pub height: usize,
    /// Exposure in stops (EV): every output value is `linear * 2^exposure`;
    /// finite, |exposure| <= 30; default 0.
    #[serde(default)]
    pub exposure: f32,
}

/// Largest accepted |exposure|, stops.
pub const MAX_EXPOSURE: f32 = 30.0;

/// Monte Carlo settings of the reference path tracers.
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

/// Settings of the real-time (GPU) renderer; the reference ignores them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GpuSpec {
    /// Macro self-shadowing of the shell term by a shadow map, per directional
    /// light (local mode; beyond the paper, which ignores it).
    pub shadows: bool,
    /// Side of the square shadow map, texels, 1..=8192.
    pub shadow_map: u32,
}

impl Default for GpuSpec {
    fn default() -> Self {
        GpuSpec { shadows: true, shadow_map: 2048 }
    }
}
