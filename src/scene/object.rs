//! The `object` of a scene: what the material covers.
//!
//! JSON forms (tagged by `"type"`):
//! - `{"type": "slab"}`: the base volume tiled over the infinite plane world
//!   Y = 0, material below (the layered slab of the slab reference);
//! - `{"type": "builtin", "shape": "torus", ...}`: a built-in mesh
//!   ([`crate::mesh::builtin`]) with optional size parameters, each
//!   defaulting to the built-in's default ([`BuiltinSpec`]);
//! - `{"type": "mesh", "file": "x.obj", "scale": 1.0}`: a mesh file (OBJ,
//!   PLY, glTF `.gltf`/`.glb`), relative to the document; `scale` is mm per
//!   file unit for OBJ and PLY (glTF is in metres by specification);
//! - `{"type": "asset", "file": "x.srtfobj"}`: a precomputed object asset
//!   (`srtf object`, [`crate::object::ObjectAsset`]), which carries its mesh.

use std::path::{Path, PathBuf};

use glam::{DVec3, Vec3};
use serde::{Deserialize, Serialize};

use crate::mesh::{ImportOptions, ImportReport, Mesh, MeshError, builtin};

/// The object the material covers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObjectSpec {
    /// `{"type": "slab"}`: the base volume tiled periodically over the
    /// infinite plane world Y = 0 (its reference plane), material below it.
    /// Volume x -> world +X, volume y -> world -Z, volume z -> world +Y.
    Slab {},
    /// `{"type": "builtin", "shape": ...}`: a built-in mesh.
    Builtin(BuiltinSpec),
    /// `{"type": "mesh", "file": ..., "scale": 1}`: a mesh file.
    Mesh {
        /// OBJ, PLY, `.gltf` or `.glb` (format from the extension, else the
        /// bytes); relative to the document's directory.
        file: PathBuf,
        /// Millimetres per file unit for OBJ and PLY (default 1: the file is
        /// in mm); ignored for glTF, which is in metres. Finite and > 0.
        #[serde(default = "one")]
        scale: f64,
    },
    /// `{"type": "asset", "file": ...}`: a precomputed object asset (mesh,
    /// core radiance and transfer), relative to the document's directory.
    Asset {
        /// The `.srtfobj` file.
        file: PathBuf,
    },
}

fn one() -> f64 {
    1.0
}

/// A built-in mesh and its size parameters, tagged by `"shape"`. Every
/// parameter is optional and defaults to the built-in's default (in
/// brackets); lengths are mm. World frame, centred on the origin, +Y up.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case", deny_unknown_fields)]
pub enum BuiltinSpec {
    /// A torus around the Y axis ([`builtin::torus`]).
    Torus {
        /// Radius of the tube's centre circle, mm [20].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        major_mm: Option<f32>,
        /// Radius of the tube, mm, below `major_mm` [8].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        minor_mm: Option<f32>,
        /// Quads around the Y axis, 3..=4096 [160].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        major_segments: Option<u32>,
        /// Quads around the tube, 3..=4096 [62].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        minor_segments: Option<u32>,
    },
    /// A latitude-longitude sphere ([`builtin::uv_sphere`]).
    Sphere {
        /// Radius, mm [20].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        radius_mm: Option<f32>,
        /// Bands from pole to pole, 2..=4096 [64].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        rings: Option<u32>,
        /// Quads around, 3..=4096 [128].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        segments: Option<u32>,
    },
    /// The organic blob ([`builtin::organic_shape`]; about 35k vertices by default).
    Shape {
        /// Largest bounding-box side, mm [50].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        diameter_mm: Option<f32>,
        /// Geodesic frequency, 1..=700 (10 f^2 + 2 vertices before chart splits) [58].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        frequency: Option<u32>,
        /// Seed of the displacement noise [1].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        seed: Option<u64>,
    },
    /// A flat square patch in the XZ plane facing +Y ([`builtin::slab`]); an
    /// open surface, so the mesh reference cannot fill it (use `{"type":
    /// "slab"}` for the layered slab).
    Slab {
        /// Side, mm [20].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        size_mm: Option<f32>,
        /// Quads per side, 1..=4096 [16].
        #[serde(default, skip_serializing_if = "Option::is_none")]
        cells: Option<u32>,
    },
}

impl BuiltinSpec {
    /// The shape's name in the document ("torus", "sphere", "shape", "slab").
    pub fn name(&self) -> &'static str {
        match self {
            BuiltinSpec::Torus { .. } => "torus",
            BuiltinSpec::Sphere { .. } => "sphere",
            BuiltinSpec::Shape { .. } => "shape",
            BuiltinSpec::Slab { .. } => "slab",
        }
    }

    /// Builds the mesh (parameters checked by [`crate::mesh::builtin`]).
    pub fn mesh(&self) -> Result<(Mesh, ImportReport), MeshError> {
        match *self {
            BuiltinSpec::Torus { major_mm, minor_mm, major_segments, minor_segments } => builtin::torus(
                major_mm.unwrap_or(20.0),
                minor_mm.unwrap_or(8.0),
                major_segments.unwrap_or(160),
                minor_segments.unwrap_or(62),
            ),
            BuiltinSpec::Sphere { radius_mm, rings, segments } => {
                builtin::uv_sphere(radius_mm.unwrap_or(20.0), rings.unwrap_or(64), segments.unwrap_or(128))
            }
            BuiltinSpec::Shape { diameter_mm, frequency, seed } => {
                builtin::organic_shape(diameter_mm.unwrap_or(50.0), frequency.unwrap_or(58), seed.unwrap_or(1))
            }
            BuiltinSpec::Slab { size_mm, cells } => builtin::slab(size_mm.unwrap_or(20.0), cells.unwrap_or(16)),
        }
    }

    /// The lengths given, by field name, for the load-time check (finite, > 0).
    pub(super) fn lengths(&self) -> Vec<(&'static str, f32)> {
        let given = |name, v: Option<f32>| v.map(|v| (name, v));
        match *self {
            BuiltinSpec::Torus { major_mm, minor_mm, .. } => {
                [given("major_mm", major_mm), given("minor_mm", minor_mm)].into_iter().flatten().collect()
            }
            BuiltinSpec::Sphere { radius_mm, .. } => given("radius_mm", radius_mm).into_iter().collect(),
            BuiltinSpec::Shape { diameter_mm, .. } => given("diameter_mm", diameter_mm).into_iter().collect(),
            BuiltinSpec::Slab { size_mm, .. } => given("size_mm", size_mm).into_iter().collect(),
        }
    }
}

impl ObjectSpec {
    /// The mesh of a `builtin` or `mesh` object (relative files resolved
    /// against `base_dir`), with its import report; `None` for `slab` and
    /// `asset` (an asset's mesh is in the asset: [`super::Scene::mesh`]).
    pub fn build_mesh(&self, base_dir: Option<&Path>) -> Result<Option<(Mesh, ImportReport)>, MeshError> {
        match self {
            ObjectSpec::Slab {} | ObjectSpec::Asset { .. } => Ok(None),
            ObjectSpec::Builtin(b) => b.mesh().map(Some),
            ObjectSpec::Mesh { file, scale } => {
                let path = match base_dir {
                    Some(dir) if file.is_relative() => dir.join(file),
                    _ => file.clone(),
                };
                let opts = ImportOptions { scale: *scale, ..Default::default() };
                crate::mesh::load(&path, &opts).map(Some)
            }
        }
    }

    /// True for the objects made of a mesh (`builtin`, `mesh`, `asset`).
    pub fn is_mesh(&self) -> bool {
        !matches!(self, ObjectSpec::Slab {})
    }
}

/// A sphere containing an object: the centre of its axis-aligned bounding
/// box and half that box's diagonal (the sphere the mesh reference uses).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoundingSphere {
    /// Centre, world frame, mm.
    pub centre: DVec3,
    /// Radius, mm.
    pub radius: f64,
}

impl BoundingSphere {
    /// The sphere around `points` (world, mm); `None` when there are none.
    pub fn of_points(points: &[Vec3]) -> Option<BoundingSphere> {
        let first = points.first()?.as_dvec3();
        let (lo, hi) = points.iter().fold((first, first), |(lo, hi), p| (lo.min(p.as_dvec3()), hi.max(p.as_dvec3())));
        Some(BoundingSphere { centre: 0.5 * (lo + hi), radius: 0.5 * (hi - lo).length() })
    }

    /// The sphere around a mesh's vertices; `None` for an empty mesh.
    pub fn of_mesh(mesh: &Mesh) -> Option<BoundingSphere> {
        BoundingSphere::of_points(&mesh.positions)
    }
}
