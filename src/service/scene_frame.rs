//! `POST /v1/objects/{id}/frame`: a frame of a stored object described by
//! a scene document (`api/scene.schema.json`, [`crate::scene::Scene`]).
//!
//! The object in the URL supplies what the document's `material`, `core`
//! and `object` would (the object asset was precomputed from them), so the
//! body is a version-1 scene document without those three; everything
//! else keeps the scene's meaning: `camera` (framed to the object's
//! bounding sphere as the CLI frames it), directional `lights`, `mode`,
//! `image` (size and exposure; required), `gpu` (shadows, shadow-map side).
//! The one change: `environment` names a stored environment by `id`
//! instead of a `file` path (`{"id": "...", "yaw_deg": 0, "window": {...},
//! "scale": 1}`). The document is checked by [`Scene::from_json`] itself
//! (with placeholders for the three parts), so its errors name the same
//! field paths the CLI reports.

use serde_json::{Value, json};

use super::AppState;
use super::error::ApiError;
use super::frames::{Build, EnvRef};
use super::store::{AssetKind, is_id};
use crate::reference::DirectionalLight;
use crate::scene::{BoundingSphere, LightSpec, LightingMode, Scene, SceneError};

/// Largest shadow map a request may ask for, texels per side.
const MAX_SHADOW_MAP: u32 = 4096;

/// A checked scene frame: the environment, the exposure and the builder of
/// the renderer's parameters.
pub struct SceneFrame {
    /// The environment (environment mode).
    pub env: Option<EnvRef>,
    /// Exposure, stops.
    pub exposure: f32,
    /// Builds the renderer's parameters once the object is loaded.
    pub build: Build,
}

fn scene_error(e: SceneError) -> ApiError {
    let field = match &e {
        SceneError::Parse { path, .. } | SceneError::Invalid { path, .. } => Some(path.clone()),
        _ => None,
    };
    let err = ApiError::invalid("invalid_scene", e.to_string());
    match field {
        Some(f) if f != "document" => err.field(f),
        _ => err,
    }
}

/// Checks the document `m` against the service's limits and the stored assets.
pub fn parse(s: &AppState, mut m: serde_json::Map<String, Value>) -> Result<SceneFrame, ApiError> {
    for k in ["material", "core", "object"] {
        if m.contains_key(k) {
            return Err(ApiError::invalid(
                "invalid_field",
                format!("{k} comes from the object in the URL; leave it out of the document"),
            )
            .field(k));
        }
    }
    let mut env_id = None;
    if let Some(Value::Object(e)) = m.get_mut("environment") {
        if e.contains_key("file") {
            return Err(ApiError::invalid(
                "invalid_field",
                "the service lights by stored environments: give {\"id\": \"<environment id>\"} instead of a file",
            )
            .field("environment.file"));
        }
        match e.remove("id") {
            Some(Value::String(id)) if is_id(&id) => {
                e.insert("file".into(), Value::String(id.clone()));
                env_id = Some(id);
            }
            _ => {
                return Err(ApiError::invalid("invalid_field", "environment.id must be an environment id")
                    .field("environment.id"));
            }
        }
    }
    m.insert("material".into(), json!({"preset": {"name": "jade"}}));
    m.insert("core".into(), json!({"measured": "marble"}));
    m.insert("object".into(), json!({"type": "builtin", "shape": "sphere"}));
    let scene = Scene::from_json(&Value::Object(m).to_string()).map_err(scene_error)?;
    let image = scene.image.ok_or_else(|| {
        ApiError::invalid("missing_field", "image (width, height, exposure) is required").field("image")
    })?;
    let cfg = &s.config;
    for (k, n) in [("image.width", image.width), ("image.height", image.height)] {
        if n == 0 || n > cfg.max_frame_side {
            return Err(
                ApiError::invalid("too_large", format!("{k} must be within 1..={}", cfg.max_frame_side)).field(k)
            );
        }
    }
    if image.width * image.height > cfg.max_frame_pixels {
        return Err(
            ApiError::invalid("too_large", format!("at most {} pixels per frame", cfg.max_frame_pixels)).field("image")
        );
    }
    if scene.gpu.shadows && !(16..=MAX_SHADOW_MAP).contains(&scene.gpu.shadow_map) {
        return Err(ApiError::invalid("out_of_range", format!("must be within 16..={MAX_SHADOW_MAP} texels"))
            .field("gpu.shadow_map"));
    }
    let mut lights = Vec::new();
    for (n, l) in scene.lights.iter().enumerate() {
        match l {
            LightSpec::Directional { direction, irradiance } => lights
                .push(DirectionalLight { direction: glam::DVec3::from_array(*direction), irradiance: *irradiance }),
            LightSpec::DiffuseBelow { .. } => {
                return Err(ApiError::invalid(
                    "invalid_field",
                    "diffuse_below is a reference-only light; the renderer has directional lights",
                )
                .field(format!("lights[{n}]")));
            }
        }
    }
    let environment = scene.mode == LightingMode::Environment;
    if !environment && lights.len() > crate::render::MAX_LIGHTS {
        return Err(
            ApiError::invalid("too_large", format!("at most {} lights", crate::render::MAX_LIGHTS)).field("lights")
        );
    }
    let env = match (environment, &scene.environment, env_id) {
        (true, Some(spec), Some(id)) => {
            match s.store.asset(&id)? {
                Some(r) if r.kind == AssetKind::Environment => {}
                _ => {
                    return Err(ApiError::invalid("unknown_reference", format!("no environment {id:?}"))
                        .field("environment.id"));
                }
            }
            Some(EnvRef { id, yaw_deg: spec.yaw_deg, window: spec.window.to_envmap(), scale: spec.scale })
        }
        _ => None,
    };
    let exposure = image.exposure;
    let build: Build = Box::new(move |loaded, sh| {
        let camera = scene.mesh_camera(&BoundingSphere { centre: loaded.centre, radius: loaded.radius });
        Ok(crate::render::FrameParams {
            camera,
            width: image.width as u32,
            height: image.height as u32,
            mode: if environment { crate::render::Mode::Environment } else { crate::render::Mode::Local },
            lights: if environment { Vec::new() } else { lights },
            environment: sh,
            shadows: scene.gpu.shadows,
            shadow_map: scene.gpu.shadow_map,
            shade_view: None,
        })
    });
    Ok(SceneFrame { env, exposure, build })
}
