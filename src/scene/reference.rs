//! A scene document rendered by the reference path tracers: the layered slab
//! ([`crate::reference::render_with`]) for `{"type": "slab"}`, the mesh
//! reference ([`crate::reference::mesh::MeshReference`]) for every mesh
//! object (`builtin`, `mesh`, and `asset`, whose mesh is used).
//!
//! What the mesh reference models, and so what it leaves out of a document:
//! - it fills the closed mesh with the **core** medium; a shell is not
//!   modelled. A homogeneous shell of the core's medium is exact; any other
//!   material still renders, with a warning that the shell is not in this
//!   image (the model-vs-reference checks use homogeneous shells);
//! - in local mode the directional lights light it (no environment); in
//!   environment mode the map alone does, seen as a *uniform* environment of
//!   the map's mean radiance (the mesh reference takes a constant radiance),
//!   with a warning when the map is not uniform;
//! - background pixels read the environment radiance (or 0).

use std::sync::atomic::AtomicBool;

use glam::DVec3;

use super::{BoundingSphere, BuiltinSpec, LightSpec, LightingMode, MaterialSpec, ObjectSpec, Scene, invalid};
use crate::Rgb;
use crate::image_io::Image;
use crate::reference::mesh::{MeshCamera, MeshReference};
use crate::reference::{DirectionalLight, ReferenceError, RenderStats, render_with};
use crate::volume::BaseVolume;

/// A mesh scene prepared for the mesh reference.
#[derive(Clone, Debug)]
pub struct MeshSetup {
    /// The object filled with the core medium, its lights and environment.
    pub reference: MeshReference,
    /// The camera, defaults filled in ([`Scene::mesh_camera`]).
    pub camera: MeshCamera,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// What this reference leaves out of the document, in words (callers log them).
    pub warnings: Vec<String>,
}

/// A reference image of a scene.
#[derive(Clone, Debug)]
pub struct ReferenceImage {
    /// Mean radiance per pixel, linear (no exposure applied), row 0 at the top.
    pub mean: Image,
    /// Standard error of each pixel's mean, per channel.
    pub stderr: Image,
    /// Mesh objects: per pixel the fraction of camera rays that entered the
    /// object (0 background, 1 covered); `None` for the slab (covered everywhere).
    pub coverage: Option<Vec<f32>>,
    /// Counters.
    pub stats: RenderStats,
    /// Mesh objects: boundary walks that found no exit (a tiny bias; 0 normally).
    pub missing_exits: u64,
    /// What the reference leaves out of the document, in words.
    pub warnings: Vec<String>,
}

/// Relative difference above which two media count as different.
const SAME_MEDIUM: f64 = 1e-4;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= SAME_MEDIUM * a.abs().max(b.abs()).max(1e-12)
}

/// Whether every voxel of `v` is the same medium; if so, that voxel.
fn uniform_voxel(v: &BaseVolume) -> Option<crate::volume::Voxel> {
    let first = v.voxel(0, 0, 0);
    let same = v.sigma_t.iter().all(|x| *x == first.sigma_t)
        && v.albedo.iter().all(|x| *x == first.albedo)
        && v.g.iter().all(|x| *x == first.g);
    same.then_some(first)
}

impl Scene {
    /// Prepares a mesh scene for the mesh reference: the mesh (built,
    /// imported or from the object asset), filled with the core medium, the
    /// lights of local mode or the environment's mean radiance, the camera
    /// and the image size (module docs). Errors for the slab, for an
    /// absorber core and for an open mesh.
    pub fn mesh_reference(&self) -> Result<MeshSetup, ReferenceError> {
        if !self.object.is_mesh() {
            return Err(invalid("object", "is the slab: the slab reference renders it, not the mesh reference").into());
        }
        let mut warnings = Vec::new();
        let Some(core) = self.core_medium()? else {
            return Err(invalid(
                "core",
                "is \"absorber\": the mesh reference fills the mesh with the core medium, and an absorber has none",
            )
            .into());
        };
        let (mesh, asset_core) = match self.load_object_asset()? {
            Some((asset, _)) => (asset.mesh, asset.header.core),
            None => (self.mesh()?.expect("a mesh object has a mesh"), None),
        };
        if let Some(asset_core) = asset_core
            && asset_core != core
        {
            warnings.push(format!(
                "core: the object asset was precomputed over a different core ({:?}); this reference uses the \
                 document's core",
                asset_core
            ));
        }
        match &self.material {
            MaterialSpec::Asset(_) => warnings.push(
                "material: a material asset does not carry its base volume, so whether its shell is homogeneous is \
                 unknown; the mesh reference fills the whole mesh with the core medium, and any heterogeneity of the \
                 shell is not in this reference"
                    .into(),
            ),
            MaterialSpec::Preset(_) | MaterialSpec::File(_) => {
                let volume = self.build_volume()?;
                match uniform_voxel(&volume) {
                    None => warnings.push(
                        "material: the shell is heterogeneous; the mesh reference fills the whole mesh with the \
                         core medium, so the shell's heterogeneity is not in this reference (the model-vs-reference \
                         checks use homogeneous shells)"
                            .into(),
                    ),
                    Some(v) => {
                        let t = core.sigma_t();
                        let a = core.albedo();
                        let same = (0..3).all(|c| close(v.sigma_t[c] as f64, t[c]) && close(v.albedo[c] as f64, a[c]))
                            && close(v.g as f64, core.g as f64);
                        if !same {
                            warnings.push(
                                "material: the shell is homogeneous but not the core's medium; the mesh reference \
                                 fills the whole mesh with the core medium, so the shell is not in this reference"
                                    .into(),
                            );
                        }
                    }
                }
            }
        }
        let (lights, environment) = match self.mode {
            LightingMode::Local => {
                let lights = self
                    .lights
                    .iter()
                    .map(|l| match l {
                        LightSpec::Directional { direction, irradiance } => {
                            DirectionalLight { direction: DVec3::from_array(*direction), irradiance: *irradiance }
                        }
                        LightSpec::DiffuseBelow { .. } => unreachable!("validation keeps diffuse_below to the slab"),
                    })
                    .collect::<Vec<_>>();
                (lights, None)
            }
            LightingMode::Environment => {
                let env = self.load_environment()?.expect("validation requires an environment in environment mode");
                let mean = env.mean_radiance()?;
                if !uniform_map(&env.map) {
                    warnings.push(format!(
                        "environment: the mesh reference takes a uniform environment; the map is replaced by its \
                         mean radiance {mean:?}, so its variation over directions is not in this reference"
                    ));
                }
                (Vec::new(), Some(mean))
            }
        };
        let reference =
            MeshReference::from_mesh(&mesh, &core, &lights, environment).map_err(|e| match &self.object {
                ObjectSpec::Builtin(BuiltinSpec::Slab { .. }) => invalid(
                    "object",
                    format!(
                        "the built-in slab is an open patch and the mesh reference needs a closed mesh ({e}); use \
                     {{\"type\": \"slab\"}} for the layered slab reference"
                    ),
                )
                .into(),
                _ => e,
            })?;
        let bounds = BoundingSphere::of_mesh(&mesh).expect("a validated mesh has vertices");
        let img = self.image.expect("validation requires image for mesh objects");
        Ok(MeshSetup { reference, camera: self.mesh_camera(&bounds), width: img.width, height: img.height, warnings })
    }
}

/// True when every pixel of the map has the same value.
fn uniform_map(map: &Image) -> bool {
    let first: Rgb = map.data[0];
    map.data.iter().all(|p| *p == first)
}

/// Renders a scene with the reference path tracer its object needs (module
/// docs). `progress` receives the fraction done, in [0, 1], from any thread.
pub fn render_reference(
    scene: &Scene,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<ReferenceImage, ReferenceError> {
    if !scene.object.is_mesh() {
        if scene.mode != LightingMode::Local {
            return Err(invalid("mode", "the slab reference renders local lighting only (\"mode\": \"local\")").into());
        }
        let out = render_with(scene, progress, cancel)?;
        return Ok(ReferenceImage {
            mean: out.mean,
            stderr: out.stderr,
            coverage: None,
            stats: out.stats,
            missing_exits: 0,
            warnings: Vec::new(),
        });
    }
    let setup = scene.mesh_reference()?;
    let out = setup.reference.render(&setup.camera, setup.width, setup.height, &scene.render, progress, cancel)?;
    Ok(ReferenceImage {
        mean: out.mean,
        stderr: out.stderr,
        coverage: Some(out.coverage),
        stats: out.stats,
        missing_exits: out.missing_exits,
        warnings: setup.warnings,
    })
}
