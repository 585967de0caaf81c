//! The `environment` of a scene: an equirectangular HDR map lighting the
//! object in `"mode": "environment"` ([`crate::envmap`] reads and projects it).
//!
//! ```json
//! "environment": {"file": "sky.exr", "format": "exr", "yaw_deg": 0, "window": {"type": "sinc4"}, "scale": 1.0}
//! ```
//! - `file`: EXR or Radiance `.hdr`, relative to the document; `format`
//!   (`"exr"` or `"hdr"`) when the magic bytes should not decide;
//! - `yaw_deg`: rotation about world +Y, degrees (right-handed: +90 takes +X
//!   to -Z), default 0;
//! - `window`: SH ringing control, `{"type": "none"}`, `{"type": "sinc4"}`
//!   (default) or `{"type": "laplacian", "lambda": 0.01}`;
//! - `scale`: radiance multiplier, default 1.
//!
//! The map's axes are those of [`crate::envmap`]: +Y up at row 0, the image
//! centre looking along -Z. The SH band count is not part of the document:
//! it is the object's (its transfer matrices' bands).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{SceneError, invalid};
use crate::Rgb;
use crate::envmap::{self, EnvFormat, EnvSettings, EnvSh, WindowSpec};
use crate::image_io::Image;

/// The environment map and how it is projected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvironmentSpec {
    /// Equirectangular EXR or Radiance HDR file; relative to the document's directory.
    pub file: PathBuf,
    /// The file's format (default: from its magic bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub format: Option<EnvFormat>,
    /// Rotation about world +Y, degrees (default 0); finite.
    #[serde(default)]
    pub yaw_deg: f64,
    /// Ringing window of the SH projection (default sinc^4).
    #[serde(default)]
    pub window: EnvWindow,
    /// Multiplier of the map's radiance (default 1); finite, >= 0.
    #[serde(default = "one")]
    pub scale: f64,
}

fn one() -> f64 {
    1.0
}

/// A ringing window, tagged by `"type"` like every closed set of the
/// document ([`crate::envmap::WindowSpec`] is the same set).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum EnvWindow {
    /// No window.
    None {},
    /// `sinc^4(l / bands)` (the default).
    Sinc4 {},
    /// `1 / (1 + lambda l^2 (l + 1)^2)`.
    Laplacian {
        /// Strength, finite and >= 0.
        lambda: f64,
    },
}

impl Default for EnvWindow {
    fn default() -> Self {
        EnvWindow::Sinc4 {}
    }
}

impl EnvWindow {
    /// The same window as [`crate::envmap`] names it.
    pub fn to_envmap(self) -> WindowSpec {
        match self {
            EnvWindow::None {} => WindowSpec::None,
            EnvWindow::Sinc4 {} => WindowSpec::Sinc4,
            EnvWindow::Laplacian { lambda } => WindowSpec::Laplacian { lambda },
        }
    }
}

impl EnvironmentSpec {
    /// Checks the rules that need no file.
    pub(super) fn validate(&self) -> Result<(), SceneError> {
        if self.file.as_os_str().is_empty() {
            return Err(invalid("environment.file", "must not be empty"));
        }
        if !self.yaw_deg.is_finite() {
            return Err(invalid("environment.yaw_deg", "must be finite"));
        }
        if !(self.scale.is_finite() && self.scale >= 0.0) {
            return Err(invalid("environment.scale", format!("must be finite and >= 0, got {}", self.scale)));
        }
        if let EnvWindow::Laplacian { lambda } = self.window
            && !(lambda.is_finite() && lambda >= 0.0)
        {
            return Err(invalid("environment.window.lambda", format!("must be finite and >= 0, got {lambda}")));
        }
        Ok(())
    }

    /// The projection settings for `bands` SH bands.
    pub fn settings(&self, bands: usize) -> EnvSettings {
        EnvSettings { bands, window: self.window.to_envmap(), yaw_deg: self.yaw_deg }
    }
}

/// A decoded environment map, `scale` applied.
#[derive(Clone, Debug)]
pub struct Environment {
    /// The map (radiance, linear, `scale` applied), row 0 at the top (+Y).
    pub map: Image,
    /// The document's settings.
    pub spec: EnvironmentSpec,
}

impl Environment {
    /// Reads and decodes the map at `path` (the resolved `spec.file`) and applies `spec.scale`.
    pub(super) fn load(spec: &EnvironmentSpec, path: &std::path::Path) -> Result<Environment, SceneError> {
        let err = |message: String| SceneError::Environment { file: path.display().to_string(), message };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let mut map = envmap::decode(&bytes, spec.format).map_err(|e| err(e.to_string()))?;
        if spec.scale != 1.0 {
            for p in &mut map.data {
                *p = p.map(|v| (v as f64 * spec.scale) as f32);
            }
        }
        Ok(Environment { map, spec: spec.clone() })
    }

    /// The SH light vector with `bands` bands (window, then rotation).
    pub fn sh(&self, bands: usize) -> Result<EnvSh, SceneError> {
        envmap::project(&self.map, &self.spec.settings(bands))
            .map_err(|e| SceneError::Environment { file: self.spec.file.display().to_string(), message: e.to_string() })
    }

    /// The mean radiance over the sphere of directions, per channel (solid-angle
    /// weighted; the SH DC term times `Y_00`, unchanged by window and rotation).
    pub fn mean_radiance(&self) -> Result<Rgb, SceneError> {
        let sh = self.sh(1)?;
        let y00 = 0.5 / std::f64::consts::PI.sqrt();
        Ok(std::array::from_fn(|c| (sh.coeffs[c][0] * y00) as f32))
    }
}
