//! The `camera` of a scene, its rules, and the camera of a mesh render
//! ([`super::Scene::mesh_camera`]).
//!
//! JSON forms (tagged by `"type"`), world frame, millimetres:
//! - `{"type": "orthographic", "direction": [x, y, z]}`: a distant parallel
//!   camera; `direction` points *towards* the camera. For the `slab` object
//!   its image is one tile laid out on the reference plane (texture space)
//!   and `direction` must point above the plane (Y > 0); nothing else may be
//!   given. For meshes it also takes `centre` (the point seen at the image
//!   centre; default the bounding sphere's centre), `up` (default world +Y,
//!   or world -Z when the view is within 2.6 degrees of vertical) and
//!   `view_height` (mm; default 2.2 times the bounding sphere's radius, times
//!   `height / width` for an image taller than wide, so that the sphere fits
//!   across the narrower side with a margin).
//! - `{"type": "perspective", "position": [...], "look_at": [...], "up":
//!   [0, 1, 0], "fov_y_deg": 40}`: a pinhole at `position` looking at
//!   `look_at`; `fov_y_deg` is the vertical field of view in degrees, in
//!   (0, 180). Meshes only.
//!
//! For both, image up is the part of `up` perpendicular to the view
//! direction, and `up` must not be parallel to it.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::object::BoundingSphere;
use super::{SceneError, invalid, unit};
use crate::reference::mesh::MeshCamera;

/// The camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum CameraSpec {
    /// A distant orthographic camera (module docs).
    Orthographic {
        /// World direction *towards* the camera; normalised when the scene
        /// loads; for the slab its world Y component must be > 0 (above the plane).
        direction: [f64; 3],
        /// Meshes only: the point seen at the image centre, world frame, mm
        /// (default: the object's bounding-sphere centre).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        centre: Option<[f64; 3]>,
        /// Meshes only: world up (default +Y, or -Z for a near-vertical
        /// view); normalised when the scene loads.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        up: Option<[f64; 3]>,
        /// Meshes only: height of the view, mm (default 2.2 x the bounding
        /// sphere's radius, x `height / width` when that is > 1); the width
        /// is `view_height * width / height`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        view_height: Option<f64>,
    },
    /// A pinhole camera (meshes only); it must be outside the object.
    Perspective {
        /// The pinhole, world frame, mm.
        position: [f64; 3],
        /// The point seen at the image centre, world frame, mm; not `position`.
        look_at: [f64; 3],
        /// World up (default [0, 1, 0]); normalised when the scene loads.
        #[serde(default = "default_up")]
        up: [f64; 3],
        /// Vertical field of view, degrees, in (0, 180) (default 40).
        #[serde(default = "default_fov")]
        fov_y_deg: f64,
    },
}

fn default_up() -> [f64; 3] {
    [0.0, 1.0, 0.0]
}

fn default_fov() -> f64 {
    40.0
}

/// Default `view_height` of an orthographic mesh camera, in bounding-sphere radii.
pub const VIEW_HEIGHT_RADII: f64 = 2.2;

/// `|direction.y|` above which an orthographic camera's default up is world
/// -Z rather than +Y (about 2.6 degrees from vertical).
const VERTICAL: f64 = 0.999;

/// Smallest `|forward x up|` accepted (unit vectors): about 0.06 degrees.
const MIN_SINE: f64 = 1e-3;

/// The default up of an orthographic camera looking back along `towards` (unit).
fn ortho_default_up(towards: DVec3) -> DVec3 {
    if towards.y.abs() > VERTICAL { DVec3::NEG_Z } else { DVec3::Y }
}

fn finite(v: &[f64; 3], path: &str) -> Result<(), SceneError> {
    if v.iter().all(|x| x.is_finite()) { Ok(()) } else { Err(invalid(path, "must be finite")) }
}

/// Normalises `up` and checks it is not parallel to the unit `forward`.
fn check_up(up: &[f64; 3], forward: DVec3) -> Result<[f64; 3], SceneError> {
    let u = unit(up, "camera.up")?;
    if forward.cross(DVec3::from_array(u)).length() < MIN_SINE {
        return Err(invalid("camera.up", "must not be parallel to the view direction"));
    }
    Ok(u)
}

impl CameraSpec {
    /// Normalises the directions and checks the rules; `slab` says whether
    /// the object is the layered slab (which takes a plain orthographic
    /// camera above the plane).
    pub(super) fn normalise_and_validate(&mut self, slab: bool) -> Result<(), SceneError> {
        match self {
            CameraSpec::Orthographic { direction, centre, up, view_height } => {
                *direction = unit(direction, "camera.direction")?;
                if slab {
                    if direction[1] <= 0.0 {
                        return Err(invalid(
                            "camera.direction",
                            "must point above the plane: its world Y component must be > 0",
                        ));
                    }
                    for (name, given) in
                        [("centre", centre.is_some()), ("up", up.is_some()), ("view_height", view_height.is_some())]
                    {
                        if given {
                            return Err(invalid(
                                format!("camera.{name}"),
                                "only for mesh objects: the slab's image is one tile of the reference plane",
                            ));
                        }
                    }
                    return Ok(());
                }
                if let Some(c) = centre {
                    finite(c, "camera.centre")?;
                }
                if let Some(u) = up {
                    *u = check_up(u, -DVec3::from_array(*direction))?;
                }
                if let Some(h) = view_height
                    && !(h.is_finite() && *h > 0.0)
                {
                    return Err(invalid("camera.view_height", format!("must be finite and > 0 mm, got {h}")));
                }
                Ok(())
            }
            CameraSpec::Perspective { position, look_at, up, fov_y_deg } => {
                if slab {
                    return Err(invalid(
                        "camera",
                        "must be orthographic for the slab object (its image is one tile of the plane)",
                    ));
                }
                finite(position, "camera.position")?;
                finite(look_at, "camera.look_at")?;
                let view = DVec3::from_array(*look_at) - DVec3::from_array(*position);
                if view.length() <= 1e-9 * (1.0 + DVec3::from_array(*position).length()) {
                    return Err(invalid("camera.look_at", "must differ from camera.position"));
                }
                *up = check_up(up, view.normalize())?;
                if !(fov_y_deg.is_finite() && *fov_y_deg > 0.0 && *fov_y_deg < 180.0) {
                    return Err(invalid(
                        "camera.fov_y_deg",
                        format!("must be within (0, 180) degrees, got {fov_y_deg}"),
                    ));
                }
                Ok(())
            }
        }
    }

    /// The camera of a mesh render of an image of `aspect = width / height`,
    /// the defaults filled in from `bounds` (module docs). Assumes a
    /// validated camera.
    pub fn mesh_camera(&self, bounds: &BoundingSphere, aspect: f64) -> MeshCamera {
        match *self {
            CameraSpec::Orthographic { direction, centre, up, view_height } => {
                let towards = DVec3::from_array(direction).normalize();
                MeshCamera::Orthographic {
                    centre: centre.map(DVec3::from_array).unwrap_or(bounds.centre),
                    towards_camera: towards,
                    up: up.map(DVec3::from_array).unwrap_or_else(|| ortho_default_up(towards)),
                    view_height: view_height
                        .unwrap_or_else(|| VIEW_HEIGHT_RADII * bounds.radius * (1.0 / aspect).max(1.0)),
                }
            }
            CameraSpec::Perspective { position, look_at, up, fov_y_deg } => MeshCamera::Perspective {
                position: DVec3::from_array(position),
                look_at: DVec3::from_array(look_at),
                up: DVec3::from_array(up),
                fov_y_deg,
            },
        }
    }
}
