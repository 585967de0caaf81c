//! Triangle meshes: the surface an SRTF material is wrapped on.
//!
//! Units and axes (PHYSICS.md, "Scenes"): millimetres, right-handed, +Y up.
//!
//! Surface coordinates: [`Mesh::uv_mm`] holds, per vertex, a position on the
//! material's reference plane in **millimetres of surface**, not the file's
//! raw UVs. A base-volume tile covers `nx h` by `ny h` mm (fixed by the
//! material), so the texel under a vertex is `fract(uv_mm / tile_mm)`. File
//! UVs are scaled by one factor per mesh (the square root of surface area over
//! UV area), so that the mesh's UV map is isometric on average; the remaining
//! per-triangle stretch is measured and reported ([`UvStretch`]).
//!
//! Local frame: `tangent.xyz` points along `+u` (the base volume's x axis),
//! the bitangent `tangent.w * normal.cross(tangent.xyz)` along `+v` (the
//! volume's y axis), the normal along the volume's z (out of the material).
//! Tangents are MikkTSpace's, the convention glTF and the field use, so that
//! "local frame" means the same thing in the precompute and in the shaders.
//!
//! # What this module does
//! - Reads OBJ ([`obj`] via `tobj`), PLY ([`ply`], ASCII and binary) and glTF 2.0
//!   ([`mod@gltf`], `.gltf` with data-URI or external buffers, and `.glb`), from a
//!   path ([`load`]) or from uploaded bytes ([`from_bytes`]); [`Format::sniff`]
//!   tells the format from magic bytes. OBJ and PLY carry no units: positions
//!   are multiplied by [`ImportOptions::scale`] (default 1: the file is in mm).
//!   glTF is in metres and arrives in mm (x 1000), with node transforms applied.
//! - Builds what the file lacks ([`assemble`]): area-and-angle weighted vertex
//!   normals, the surface coordinates `uv_mm` ([`uv`]; file UVs scaled once per
//!   mesh, or the automatic six-chart projection when there are none) and
//!   MikkTSpace tangents ([`tangent`]).
//! - Makes meshes in code ([`mod@builtin`]): slab patch, UV sphere, torus, organic shape.
//! - Checks every rule with a [`MeshError`] that names the file, the element and
//!   the rule; degenerate triangles are dropped and counted in the [`ImportReport`].
//!   Nothing panics on bad bytes: the third-party readers run behind
//!   `catch_unwind` as a last line of defence, after our own checks.

use glam::{Vec2, Vec3, Vec4};

/// An indexed triangle mesh with everything the pipeline needs per vertex.
///
/// Invariants (checked by [`Mesh::validate`]): all per-vertex arrays have the
/// same length, every index is in range, every value is finite, normals and
/// tangents are unit length, and no triangle is degenerate.
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    /// Vertex positions, mm, world frame.
    pub positions: Vec<Vec3>,
    /// Unit vertex normals, pointing out of the object.
    pub normals: Vec<Vec3>,
    /// Surface coordinates in mm on the reference plane (see the module docs).
    pub uv_mm: Vec<Vec2>,
    /// MikkTSpace tangents: unit `xyz` along `+u`, `w = +-1` the bitangent sign.
    pub tangents: Vec<Vec4>,
    /// Triangles as vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

/// Per-triangle UV stretch: UV area (after the mesh's one scale factor) over
/// surface area. 1 is isometric.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UvStretch {
    /// Smallest per-triangle ratio.
    pub min: f64,
    /// Largest per-triangle ratio.
    pub max: f64,
    /// Area-weighted RMS of `ratio - 1`.
    pub rms_deviation: f64,
}

pub mod assemble;
pub mod builtin;
mod error;
pub mod gltf;
pub mod normals;
pub mod obj;
pub mod ply;
pub mod tangent;
pub mod uv;
pub mod validate;

pub use builtin::{Builtin, builtin};
pub use error::MeshError;
pub use validate::Topology;

use std::path::Path;

/// A mesh file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Wavefront OBJ (text). Materials (MTL files) are ignored.
    Obj,
    /// Stanford PLY, ASCII or binary (either byte order).
    Ply,
    /// glTF 2.0: JSON `.gltf` (data-URI or external buffers) or binary `.glb`.
    Gltf,
}

impl Format {
    /// The format's usual name, for messages.
    pub fn name(self) -> &'static str {
        match self {
            Format::Obj => "OBJ",
            Format::Ply => "PLY",
            Format::Gltf => "glTF",
        }
    }

    /// The format a file name's extension stands for (`obj`, `ply`, `gltf`,
    /// `glb`, any case), or `None`.
    pub fn from_extension(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "obj" => Some(Format::Obj),
            "ply" => Some(Format::Ply),
            "gltf" | "glb" => Some(Format::Gltf),
            _ => None,
        }
    }

    /// The format the bytes look like: the `glTF` magic (binary glTF) or a JSON
    /// object (`{` after white space) is glTF, a first line `ply` is PLY, and
    /// anything else is read as OBJ text (which refuses bytes that are not
    /// UTF-8 text).
    pub fn sniff(bytes: &[u8]) -> Format {
        if bytes.starts_with(b"glTF") {
            return Format::Gltf;
        }
        if bytes.starts_with(b"ply") && bytes.get(3).is_some_and(|b| b.is_ascii_whitespace()) {
            return Format::Ply;
        }
        if bytes.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'{') {
            return Format::Gltf;
        }
        Format::Obj
    }
}

/// Which surface coordinates to build.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UvMode {
    /// Use the file's UVs (scaled once per mesh to mm); fall back to the
    /// automatic charts ([`uv::auto_charts`]) when the file has none.
    #[default]
    FromFile,
    /// Ignore the file's UVs and always build the automatic charts.
    Auto,
}

/// Import parameters and safety limits.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImportOptions {
    /// Millimetres per file unit for OBJ and PLY (which carry no units); 1 means
    /// the file is in mm, 1000 that it is in metres. Ignored for glTF, whose
    /// unit is the metre by specification (converted to mm). Must be finite and > 0.
    pub scale: f64,
    /// Which surface coordinates to build.
    pub uv: UvMode,
    /// Largest number of vertices accepted (as the file declares or holds them).
    pub max_vertices: usize,
    /// Largest number of triangles accepted (after triangulating polygons).
    pub max_triangles: usize,
    /// Largest bounding-box extent, and largest |coordinate|, accepted, mm.
    pub max_extent_mm: f64,
    /// Smallest largest-side of the bounding box accepted, mm.
    pub min_extent_mm: f64,
    /// The name used in error messages for [`from_bytes`] (for example the
    /// uploaded file's name); [`load`] uses the path.
    pub label: Option<String>,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            scale: 1.0,
            uv: UvMode::FromFile,
            max_vertices: 10_000_000,
            max_triangles: 10_000_000,
            max_extent_mm: 1e6,
            min_extent_mm: 1e-4,
            label: None,
        }
    }
}

impl ImportOptions {
    /// Checks the options themselves (scale and limits).
    pub fn check(&self) -> Result<(), MeshError> {
        let bad = |name, value: f64, rule| Err(MeshError::InvalidOption { name, value: value.to_string(), rule });
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return bad("scale", self.scale, "must be finite and > 0 (mm per file unit)");
        }
        if !(self.max_extent_mm.is_finite() && self.max_extent_mm > 0.0) {
            return bad("max_extent_mm", self.max_extent_mm, "must be finite and > 0");
        }
        if !(self.min_extent_mm.is_finite() && self.min_extent_mm >= 0.0 && self.min_extent_mm < self.max_extent_mm) {
            return bad("min_extent_mm", self.min_extent_mm, "must be finite, >= 0 and below max_extent_mm");
        }
        if self.max_vertices == 0 || self.max_vertices > u32::MAX as usize {
            return bad("max_vertices", self.max_vertices as f64, "must be in 1..=2^32-1 (indices are u32)");
        }
        if self.max_triangles == 0 {
            return bad("max_triangles", self.max_triangles as f64, "must be at least 1");
        }
        Ok(())
    }
}

/// Where the vertex normals came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalSource {
    /// All from the file (or the built-in's analytic normals).
    File,
    /// All computed ([`normals::weighted_normals`]); for glTF primitives without
    /// normals, flat per-face normals as the glTF specification requires.
    Computed,
    /// Some from the file, the missing or zero-length ones computed.
    Mixed,
}

/// Where the surface coordinates `uv_mm` came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UvSource {
    /// The file's UVs, times one scale factor per mesh ([`ImportReport::uv_scale`]).
    File,
    /// Given directly in mm (built-in slab): no scale factor.
    Millimetres,
    /// The automatic six-chart projection ([`uv::auto_charts`]), in mm directly.
    Auto,
}

/// What an import found and did: counts, sources and the measured UV stretch.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImportReport {
    /// The file, upload or built-in this came from.
    pub source: String,
    /// The format read (`None` for built-ins).
    pub format: Option<Format>,
    /// Vertices as the reader produced them (after OBJ's single-indexing, glTF's node
    /// instancing and the unsharing of glTF primitives that need flat normals).
    pub file_vertices: usize,
    /// Triangles as the file gave them (after triangulating polygons).
    pub file_triangles: usize,
    /// Vertices in the finished mesh (after dropping unreferenced ones and splitting seams).
    pub vertices: usize,
    /// Triangles in the finished mesh.
    pub triangles: usize,
    /// Triangles dropped because they repeat a vertex or have (near) zero area.
    pub degenerate_triangles: usize,
    /// Vertices dropped because no kept triangle uses them.
    pub unreferenced_vertices: usize,
    /// glTF primitives skipped (mode other than TRIANGLES, singular transform).
    pub skipped_primitives: usize,
    /// Where the normals came from.
    pub normals: NormalSource,
    /// How many vertex normals were computed rather than read.
    pub computed_normals: usize,
    /// Where `uv_mm` came from.
    pub uv_source: UvSource,
    /// The one factor from file UVs to mm of surface (sqrt(surface area / UV area)); 1 for
    /// [`UvSource::Millimetres`] and [`UvSource::Auto`]. Unit: mm per UV unit.
    pub uv_scale: f64,
    /// Per-triangle stretch, UV area (mm^2, after the scale) over surface area (mm^2).
    pub stretch: UvStretch,
    /// Triangles whose UV map is mirrored (tangent sign w = -1 there).
    pub mirrored_triangles: usize,
    /// Vertices added by splitting along automatic chart boundaries.
    pub seam_vertices: usize,
    /// Vertices added because MikkTSpace gave one vertex different tangents on different faces.
    pub tangent_split_vertices: usize,
    /// Surface area, mm^2.
    pub area_mm2: f64,
    /// Edge topology after welding coincident positions (closed meshes have no open edges).
    pub topology: Topology,
    /// Everything else worth a look, in words (also logged with `tracing::warn!`).
    pub warnings: Vec<String>,
}

impl ImportReport {
    /// An empty report for `source`; the assembly fills it in.
    pub(crate) fn new(source: &str, format: Option<Format>) -> Self {
        ImportReport {
            source: source.to_string(),
            format,
            file_vertices: 0,
            file_triangles: 0,
            vertices: 0,
            triangles: 0,
            degenerate_triangles: 0,
            unreferenced_vertices: 0,
            skipped_primitives: 0,
            normals: NormalSource::File,
            computed_normals: 0,
            uv_source: UvSource::File,
            uv_scale: 1.0,
            stretch: UvStretch { min: 1.0, max: 1.0, rms_deviation: 0.0 },
            mirrored_triangles: 0,
            seam_vertices: 0,
            tangent_split_vertices: 0,
            area_mm2: 0.0,
            topology: Topology::default(),
            warnings: Vec::new(),
        }
    }

    /// Records a warning and logs it.
    pub(crate) fn warn(&mut self, message: String) {
        tracing::warn!(source = %self.source, "{message}");
        self.warnings.push(message);
    }
}

/// Reads a mesh file. The format comes from the extension (`.obj`, `.ply`,
/// `.gltf`, `.glb`), else from the bytes ([`Format::sniff`]). A `.gltf` may
/// reference external buffers by relative URI inside its own folder.
pub fn load(path: &Path, opts: &ImportOptions) -> Result<(Mesh, ImportReport), MeshError> {
    let label = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| MeshError::Io { file: label.clone(), source })?;
    let format = Format::from_extension(path).unwrap_or_else(|| Format::sniff(&bytes));
    import(&bytes, format, opts, path.parent(), &label)
}

/// Reads a mesh from bytes (an upload). Nothing outside the bytes is read: a
/// glTF that references external buffers is refused, and OBJ materials are
/// ignored. Use [`Format::sniff`] when the format is not known.
pub fn from_bytes(bytes: &[u8], format: Format, opts: &ImportOptions) -> Result<(Mesh, ImportReport), MeshError> {
    let label = opts.label.clone().unwrap_or_else(|| format!("upload ({} bytes of {})", bytes.len(), format.name()));
    import(bytes, format, opts, None, &label)
}

fn import(
    bytes: &[u8],
    format: Format,
    opts: &ImportOptions,
    base: Option<&Path>,
    label: &str,
) -> Result<(Mesh, ImportReport), MeshError> {
    opts.check()?;
    let mut report = ImportReport::new(label, Some(format));
    let raw = guarded(label, format, || match format {
        Format::Obj => obj::read(bytes, opts, label, &mut report),
        Format::Ply => ply::read(bytes, opts, label, &mut report),
        Format::Gltf => gltf::read(bytes, opts, base, label, &mut report),
    })?;
    let mesh = assemble::finish(raw, opts, label, &mut report)?;
    Ok((mesh, report))
}

/// Runs a reader so that a panic inside a third-party parser (a bug there,
/// triggered by hostile bytes) becomes a [`MeshError::Malformed`] instead of
/// taking the service down. Our own checks run first and should make this
/// unreachable.
fn guarded<T>(label: &str, format: Format, f: impl FnOnce() -> Result<T, MeshError>) -> Result<T, MeshError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(result) => result,
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(MeshError::Malformed {
                file: label.to_string(),
                format: format.name(),
                detail: format!("the reader failed on this input ({})", error::clip(what)),
            })
        }
    }
}
