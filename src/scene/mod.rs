//! The scene document: one JSON file that every stage (reference renderers,
//! precompute, real-time renderer, the service's render call) reads. Its
//! schema is `api/scene.schema.json`; examples are in `api/examples/`.
//!
//! Units are millimetres. The world frame is right-handed with +Y up (glTF's
//! axes). A slab's base-volume frame (PHYSICS.md: x, y along the reference
//! plane, z up out of the material) maps to the world as volume x -> world
//! +X, volume z -> world +Y, volume y -> world -Z ([`slab_to_world`],
//! [`world_to_slab`]).
//!
//! ```json
//! {
//!   "version": 1,
//!   "material": {"preset": {"name": "jade", "seed": 1}},
//!   "core": {"measured": "marble", "g": 0.0},
//!   "object": {"type": "slab"},
//!   "lights": [{"type": "directional", "direction": [0.3, 1, 0.2], "irradiance": [1, 1, 1]}],
//!   "camera": {"type": "orthographic", "direction": [0, 1, 0]},
//!   "image": {"width": 64, "height": 64, "exposure": 0},
//!   "render": {"spp": 256, "seed": 1, "max_depth": null}
//! }
//! ```
//!
//! What rendering needs, all additive to the first form (version 1 throughout):
//! - `material`: `{"preset": ...}` or `{"file": "x.vol"}` (base volumes), or
//!   `{"asset": "x.srtfmat"}` (a precomputed material, [`MaterialSpec`]);
//! - `object`: `{"type": "slab"}`, a built-in mesh, a mesh file or an object
//!   asset ([`object`]);
//! - `camera`: orthographic (with `centre`, `up`, `view_height` for meshes)
//!   or perspective ([`camera`]);
//! - `environment` and `mode` (`"local"`: the lights; `"environment"`: the
//!   map alone, [`environment`], [`LightingMode`]);
//! - `image.exposure` and the tone map of the outputs ([`output`]);
//! - `gpu`: settings of the real-time renderer ([`GpuSpec`]).
//!
//! Loading parses (every object rejects unknown fields), normalises the
//! direction vectors and validates; each error names the field's path, e.g.
//! `lights[0].direction: must be non-zero and finite`. Files the document
//! names are read only on demand ([`Scene::build_volume`], [`Scene::mesh`],
//! [`Scene::load_material_asset`], [`Scene::load_environment`], ...).

pub mod camera;
pub mod core;
pub mod environment;
pub mod object;
pub mod output;
pub mod reference;
mod spec;

use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::{Deserialize, Serialize};

pub use self::camera::CameraSpec;
pub use self::core::{CoreSpec, HomogeneousCore, MeasuredCore};
pub use self::environment::{EnvWindow, Environment, EnvironmentSpec};
pub use self::object::{BoundingSphere, BuiltinSpec, ObjectSpec};
pub use self::spec::{GpuSpec, ImageSpec, LightSpec, LightingMode, MAX_EXPOSURE, MaterialSpec, RenderSpec};
use crate::mesh::Mesh;
use crate::object::ObjectAsset;
use crate::reference::mesh::MeshCamera;
use crate::transport::material::{self, Tables};
use crate::volume::BaseVolume;

/// The document version this crate reads and writes.
pub const SCENE_VERSION: u32 = 1;
/// Largest accepted samples per pixel.
pub const MAX_SPP: u32 = 1 << 24;

/// Errors loading or validating a scene document.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The document could not be read.
    #[error("{path}: {error}")]
    Io {
        /// The file concerned.
        path: String,
        /// The underlying error.
        error: std::io::Error,
    },
    /// The document is not valid JSON or does not match the schema's shape.
    #[error("{path}: {message}")]
    Parse {
        /// Field path of the offending part (`document` for the whole).
        path: String,
        /// What is wrong, with the line and column where known.
        message: String,
    },
    /// A value breaks a rule.
    #[error("{path}: {message}")]
    Invalid {
        /// Field path, e.g. `lights[0].direction`.
        path: String,
        /// The rule that was broken.
        message: String,
    },
    /// Building the preset volume failed.
    #[error("material.preset: {0}")]
    Preset(crate::volume::presets::PresetError),
    /// Loading the volume file failed.
    #[error("material.file: {0}")]
    VolumeFile(crate::volume::format::VolumeFileError),
    /// The volume, once built or loaded, is not valid.
    #[error("material: {0}")]
    Volume(crate::volume::VolumeError),
    /// Building (built-in) or importing (file) the object's mesh failed.
    #[error("object: {0}")]
    Mesh(crate::mesh::MeshError),
    /// A material or object asset could not be read.
    #[error("{field}: {file}: {error}")]
    Asset {
        /// Field path that names the file (`material.asset`, `object.file`).
        field: &'static str,
        /// The file, as resolved.
        file: String,
        /// The underlying error.
        error: crate::asset::AssetError,
    },
    /// The environment map could not be read, decoded or projected.
    #[error("environment.file: {file}: {message}")]
    Environment {
        /// The file, as resolved.
        file: String,
        /// What went wrong.
        message: String,
    },
}

// Conversions without `#[from]`: the message already includes the cause, so
// it is not also reported as a source (error chains would repeat it).
impl From<crate::volume::presets::PresetError> for SceneError {
    fn from(e: crate::volume::presets::PresetError) -> Self {
        SceneError::Preset(e)
    }
}

impl From<crate::volume::format::VolumeFileError> for SceneError {
    fn from(e: crate::volume::format::VolumeFileError) -> Self {
        SceneError::VolumeFile(e)
    }
}

impl From<crate::volume::VolumeError> for SceneError {
    fn from(e: crate::volume::VolumeError) -> Self {
        SceneError::Volume(e)
    }
}

impl From<crate::mesh::MeshError> for SceneError {
    fn from(e: crate::mesh::MeshError) -> Self {
        SceneError::Mesh(e)
    }
}

fn invalid(path: impl Into<String>, message: impl Into<String>) -> SceneError {
    SceneError::Invalid { path: path.into(), message: message.into() }
}

/// A scene document (version 1). Direction vectors are unit length once
/// loaded through [`Scene::from_json`] or [`Scene::load`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Document version: 1.
    pub version: u32,
    /// The shell material: a base volume or a material asset.
    pub material: MaterialSpec,
    /// The homogeneous medium below the shell (the slab's half-space, a
    /// mesh's interior).
    pub core: CoreSpec,
    /// The object the material covers.
    pub object: ObjectSpec,
    /// Directional lights (world frame) and, for the slab, at most one
    /// `diffuse_below`; at least one in local mode, not used in environment
    /// mode (where the field may be left out).
    #[serde(default)]
    pub lights: Vec<LightSpec>,
    /// The camera.
    pub camera: CameraSpec,
    /// The environment map (required in environment mode).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub environment: Option<EnvironmentSpec>,
    /// What lights the object (default `local`).
    #[serde(default)]
    pub mode: LightingMode,
    /// Output size (pixels) and exposure. Required for mesh objects; for the
    /// slab the default is the volume's `nx` x `ny` (one pixel per texel), exposure 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<ImageSpec>,
    /// Monte Carlo settings of the reference path tracers.
    #[serde(default)]
    pub render: RenderSpec,
    /// Settings of the real-time renderer.
    #[serde(default)]
    pub gpu: GpuSpec,
    /// Directory that relative paths in the document are relative to (the
    /// document's own directory when loaded from a file); not part of the JSON.
    #[serde(skip)]
    pub base_dir: Option<PathBuf>,
}

/// A direction in a slab's base-volume frame, mapped to the world frame.
pub fn slab_to_world(v: DVec3) -> DVec3 {
    DVec3::new(v.x, v.z, -v.y)
}

/// A world direction, mapped to a slab's base-volume frame (inverse of [`slab_to_world`]).
pub fn world_to_slab(w: DVec3) -> DVec3 {
    DVec3::new(w.x, -w.z, w.y)
}

impl Scene {
    /// Reads, parses and validates a scene file; relative paths in it are
    /// resolved against its directory.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path)
            .map_err(|error| SceneError::Io { path: path.display().to_string(), error })?;
        let mut scene = Scene::from_json(&text)?;
        scene.base_dir = Some(path.parent().map(Path::to_path_buf).unwrap_or_default());
        Ok(scene)
    }

    /// Parses and validates a scene document (directions are normalised).
    pub fn from_json(text: &str) -> Result<Scene, SceneError> {
        let value: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| SceneError::Parse { path: "document".into(), message: e.to_string() })?;
        let Some(obj) = value.as_object() else {
            return Err(SceneError::Parse { path: "document".into(), message: "must be a JSON object".into() });
        };
        // The version first: a later version's new fields would otherwise be
        // reported as unknown.
        match obj.get("version").and_then(serde_json::Value::as_u64) {
            Some(v) if v == SCENE_VERSION as u64 => {}
            Some(v) => return Err(invalid("version", format!("this build reads version 1, the document has {v}"))),
            None => return Err(invalid("version", "missing or not an integer: must be 1")),
        }
        let mut scene: Scene = serde_json::from_str(text).map_err(|e| {
            let (path, inner) = locate(obj).unwrap_or_else(|| ("document".into(), String::new()));
            let outer = e.to_string();
            // Keep the outer message (it has the line and column) unless the
            // part's own message says more.
            let message =
                if inner.is_empty() || outer.starts_with(&inner) { outer } else { format!("{inner} ({outer})") };
            SceneError::Parse { path, message }
        })?;
        scene.normalise_and_validate()?;
        Ok(scene)
    }

    /// Normalises direction vectors and checks every rule that does not need
    /// a file the document names.
    fn normalise_and_validate(&mut self) -> Result<(), SceneError> {
        let slab = !self.object.is_mesh();
        if self.lights.is_empty() && self.mode == LightingMode::Local {
            return Err(invalid("lights", "must name at least one light (in local mode)"));
        }
        let mut diffuse = None;
        for (n, light) in self.lights.iter_mut().enumerate() {
            match light {
                LightSpec::Directional { direction, irradiance } => {
                    *direction = unit(direction, &format!("lights[{n}].direction"))?;
                    check_rgb(irradiance, &format!("lights[{n}].irradiance"))?;
                }
                LightSpec::DiffuseBelow { radiance } => {
                    check_rgb(radiance, &format!("lights[{n}].radiance"))?;
                    if !slab {
                        return Err(invalid(
                            format!("lights[{n}]"),
                            "diffuse_below is for the slab object only (it enters through the shell's bottom plane)",
                        ));
                    }
                    if let Some(first) = diffuse {
                        return Err(invalid(
                            format!("lights[{n}]"),
                            format!("lights[{first}] is already diffuse_below: at most one is allowed"),
                        ));
                    }
                    diffuse = Some(n);
                }
            }
        }
        if let (Some(n), false) = (diffuse, matches!(self.core, CoreSpec::Absorber(_))) {
            return Err(invalid(
                "core",
                format!("must be \"absorber\" when lights[{n}] is diffuse_below (the source replaces the core)"),
            ));
        }
        self.core_medium()?;
        match &self.material {
            MaterialSpec::File(p) if p.as_os_str().is_empty() => {
                return Err(invalid("material.file", "must not be empty"));
            }
            MaterialSpec::Asset(p) if p.as_os_str().is_empty() => {
                return Err(invalid("material.asset", "must not be empty"));
            }
            _ => {}
        }
        match &self.object {
            ObjectSpec::Slab {} => {}
            ObjectSpec::Builtin(b) => {
                for (name, v) in b.lengths() {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(invalid(format!("object.{name}"), format!("must be finite and > 0 mm, got {v}")));
                    }
                }
                if let BuiltinSpec::Torus { major_mm, minor_mm, .. } = b
                    && minor_mm.unwrap_or(8.0) >= major_mm.unwrap_or(20.0)
                {
                    return Err(invalid("object.minor_mm", "must be less than major_mm (default 20 mm): a ring torus"));
                }
            }
            ObjectSpec::Mesh { file, scale } => {
                if file.as_os_str().is_empty() {
                    return Err(invalid("object.file", "must not be empty"));
                }
                if !(scale.is_finite() && *scale > 0.0) {
                    return Err(invalid(
                        "object.scale",
                        format!("must be finite and > 0 (mm per file unit), got {scale}"),
                    ));
                }
            }
            ObjectSpec::Asset { file } => {
                if file.as_os_str().is_empty() {
                    return Err(invalid("object.file", "must not be empty"));
                }
            }
        }
        self.camera.normalise_and_validate(slab)?;
        if let Some(env) = &self.environment {
            env.validate()?;
        } else if self.mode == LightingMode::Environment {
            return Err(invalid("environment", "is required in environment mode (\"mode\": \"environment\")"));
        }
        match self.image {
            Some(img) => {
                for (name, v) in [("image.width", img.width), ("image.height", img.height)] {
                    if v == 0 || v > crate::image_io::MAX_SIDE {
                        return Err(invalid(name, format!("must be within 1..=8192 pixels, got {v}")));
                    }
                }
                if !(img.exposure.is_finite() && img.exposure.abs() <= MAX_EXPOSURE) {
                    return Err(invalid(
                        "image.exposure",
                        format!("must be finite, within -30..=30 stops, got {}", img.exposure),
                    ));
                }
            }
            None if !slab => {
                return Err(invalid("image", "is required for mesh objects (width and height in pixels)"));
            }
            None => {}
        }
        if self.render.spp < 2 || self.render.spp > MAX_SPP {
            return Err(invalid(
                "render.spp",
                format!("must be within 2..=2^24 (the standard error needs 2 samples), got {}", self.render.spp),
            ));
        }
        if self.gpu.shadow_map == 0 || self.gpu.shadow_map as usize > crate::image_io::MAX_SIDE {
            return Err(invalid(
                "gpu.shadow_map",
                format!("must be within 1..=8192 texels, got {}", self.gpu.shadow_map),
            ));
        }
        Ok(())
    }

    /// Re-checks the rules after fields were changed in code (for example
    /// `render.spp` from a command-line override).
    pub fn validate(&mut self) -> Result<(), SceneError> {
        self.normalise_and_validate()
    }

    /// The core's medium (`None` for the perfect absorber), with the measured
    /// table resolved.
    pub fn core_medium(&self) -> Result<Option<HomogeneousCore>, SceneError> {
        self.core.resolve().map_err(|(p, m)| invalid(format!("core.{p}"), m))
    }

    /// A path from the document, resolved against [`Scene::base_dir`].
    pub fn resolve_path(&self, p: &Path) -> PathBuf {
        match &self.base_dir {
            Some(dir) if p.is_relative() => dir.join(p),
            _ => p.to_path_buf(),
        }
    }

    /// Builds (preset) or loads (file) the base volume and validates it. A
    /// material asset holds no base volume: that is an error here.
    pub fn build_volume(&self) -> Result<BaseVolume, SceneError> {
        let volume = match &self.material {
            MaterialSpec::Preset(spec) => crate::volume::presets::build(spec)?,
            MaterialSpec::File(p) => load_volume_file(&self.resolve_path(p))?,
            MaterialSpec::Asset(_) => {
                return Err(invalid(
                    "material.asset",
                    "a material asset holds no base volume; this needs {\"preset\": ...} or {\"file\": ...}",
                ));
            }
        };
        volume.validate()?;
        Ok(volume)
    }

    /// The material asset of `{"asset": ...}`: its tables, header and content
    /// id; `None` for a base-volume material.
    pub fn load_material_asset(&self) -> Result<Option<(Tables, material::Header, String)>, SceneError> {
        let MaterialSpec::Asset(p) = &self.material else { return Ok(None) };
        let path = self.resolve_path(p);
        let loaded = Tables::load(&path).map_err(|error| SceneError::Asset {
            field: "material.asset",
            file: path.display().to_string(),
            error,
        })?;
        tracing::debug!(path = %path.display(), content_id = %loaded.2, "loaded material asset");
        Ok(Some(loaded))
    }

    /// The object asset of `{"type": "asset"}` and its content id; `None` otherwise.
    pub fn load_object_asset(&self) -> Result<Option<(ObjectAsset, String)>, SceneError> {
        let ObjectSpec::Asset { file } = &self.object else { return Ok(None) };
        let path = self.resolve_path(file);
        let loaded = ObjectAsset::load(&path).map_err(|error| SceneError::Asset {
            field: "object.file",
            file: path.display().to_string(),
            error,
        })?;
        tracing::debug!(path = %path.display(), content_id = %loaded.1, "loaded object asset");
        Ok(Some(loaded))
    }

    /// The object's mesh: built (`builtin`), imported (`mesh`; relative to
    /// the document) or taken from the object asset (`asset`); `None` for the
    /// slab.
    pub fn mesh(&self) -> Result<Option<Mesh>, SceneError> {
        if let Some((asset, _)) = self.load_object_asset()? {
            return Ok(Some(asset.mesh));
        }
        let made = self.object.build_mesh(self.base_dir.as_deref())?;
        Ok(made.map(|(mesh, report)| {
            tracing::debug!(?report, "object mesh");
            mesh
        }))
    }

    /// The environment map, decoded, `scale` applied; `None` when the
    /// document has none.
    pub fn load_environment(&self) -> Result<Option<Environment>, SceneError> {
        match &self.environment {
            Some(spec) => Environment::load(spec, &self.resolve_path(&spec.file)).map(Some),
            None => Ok(None),
        }
    }

    /// The output size, pixels: `image`, or the volume's `nx` x `ny`.
    pub fn image_size(&self, volume: &BaseVolume) -> (usize, usize) {
        match self.image {
            Some(i) => (i.width, i.height),
            None => (volume.dims[0], volume.dims[1]),
        }
    }

    /// The output exposure, stops (`image.exposure`, default 0).
    pub fn exposure(&self) -> f32 {
        self.image.map_or(0.0, |i| i.exposure)
    }

    /// The camera of a mesh render of this scene, the defaults filled in
    /// from the object's bounding sphere (orthographic without `centre`:
    /// the sphere's centre; without `view_height`: 2.2 times its radius, so
    /// that the sphere fits the image's height, or, for an image taller than
    /// wide, its width; see [`camera`]). The aspect is `image`'s (1 without one).
    pub fn mesh_camera(&self, bounds: &BoundingSphere) -> MeshCamera {
        let aspect = self.image.map_or(1.0, |i| i.width as f64 / i.height as f64);
        self.camera.mesh_camera(bounds, aspect)
    }
}

/// Loads a volume in the srtf format (`volume::format`), logging its content id.
fn load_volume_file(path: &Path) -> Result<BaseVolume, SceneError> {
    let (volume, id) = crate::volume::format::load(path)?;
    tracing::debug!(path = %path.display(), content_id = %id, "loaded base volume");
    Ok(volume)
}

/// Normalises a direction; errors when it is zero or not finite.
fn unit(v: &[f64; 3], path: &str) -> Result<[f64; 3], SceneError> {
    let d = DVec3::from_array(*v);
    let len = d.length();
    if !len.is_finite() || len < 1e-12 || !d.is_finite() {
        return Err(invalid(path, "must be non-zero and finite"));
    }
    Ok((d / len).to_array())
}

fn check_rgb(v: &crate::Rgb, path: &str) -> Result<(), SceneError> {
    for (c, x) in v.iter().enumerate() {
        if !x.is_finite() || *x < 0.0 {
            return Err(invalid(format!("{path}[{c}]"), format!("must be finite and >= 0, got {x}")));
        }
    }
    Ok(())
}

/// Finds which part of a document fails to deserialise: its field path and
/// the part's own error message.
fn locate(obj: &serde_json::Map<String, serde_json::Value>) -> Option<(String, String)> {
    fn try_as<T: serde::de::DeserializeOwned>(v: &serde_json::Value) -> Option<String> {
        serde_json::from_value::<T>(v.clone()).err().map(|e| e.to_string())
    }
    for (key, v) in obj {
        let err = match key.as_str() {
            "material" => try_as::<MaterialSpec>(v),
            "core" => try_as::<CoreSpec>(v),
            "object" => try_as::<ObjectSpec>(v),
            "camera" => try_as::<CameraSpec>(v),
            "image" => try_as::<Option<ImageSpec>>(v),
            "render" => try_as::<RenderSpec>(v),
            "environment" => try_as::<Option<EnvironmentSpec>>(v),
            "mode" => try_as::<LightingMode>(v),
            "gpu" => try_as::<GpuSpec>(v),
            "lights" => match v.as_array() {
                Some(items) => {
                    if let Some((n, e)) =
                        items.iter().enumerate().find_map(|(n, l)| try_as::<LightSpec>(l).map(|e| (n, e)))
                    {
                        return Some((format!("lights[{n}]"), e));
                    }
                    None
                }
                None => Some("must be an array of lights".into()),
            },
            _ => None,
        };
        if let Some(e) = err {
            return Some((key.clone(), e));
        }
    }
    None
}

#[cfg(test)]
mod tests;
