//! From what a reader found to a finished [`Mesh`]: the checks, the clean-up and
//! everything the file may lack, in one order for every format and built-in.
//!
//! 1. Limits, finiteness, index ranges and the bounding box ([`MeshError`] on failure).
//! 2. Degenerate triangles (a repeated index, or twice-area at most 1e-12 times the
//!    squared bounding-box diagonal) are dropped and counted; vertices no kept
//!    triangle uses are dropped. Nothing is welded: vertices the file keeps
//!    apart stay apart.
//! 3. Normals: the file's, normalised; missing or zero ones are computed by
//!    [`normals::weighted_normals`].
//! 4. Surface coordinates: the file's UVs times one scale per mesh (see the module
//!    docs of [`super`]), or the automatic charts of [`uv::auto_charts`].
//! 5. MikkTSpace tangents ([`tangent::mikktspace`]; from the UV gradients where
//!    more than [`tangent::MAX_MIKKTSPACE_VALENCE`] corners share one vertex).
//! 6. Stretch, area and topology measured into the [`ImportReport`]; the result is
//!    checked with [`Mesh::validate`].

use glam::{DVec3, Vec2, Vec3};

use super::{ImportOptions, ImportReport, Mesh, MeshError, NormalSource, UvMode, UvSource};
use super::{normals, tangent, uv, validate};

/// What a reader hands over: positions already in mm, world frame.
#[derive(Clone, Debug, Default)]
pub(crate) struct RawMesh {
    /// Positions, mm.
    pub positions: Vec<Vec3>,
    /// Normals from the file; a zero vector means "missing here, compute it".
    pub normals: Option<Vec<Vec3>>,
    /// Texture coordinates from the file (or the built-in).
    pub uvs: Option<Vec<Vec2>>,
    /// The UVs are already mm of surface (built-in slab): no scale factor.
    pub uv_in_mm: bool,
    /// Triangles, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
    /// Computed normals average over all vertices at the same position (OBJ, where
    /// single-indexing splits one file vertex `v` into several at UV or normal seams).
    pub smooth_by_position: bool,
    /// How many of `normals` the reader computed itself (glTF flat normals), for the report.
    pub computed_normals: usize,
}

/// Checks vertex and triangle counts against the limits (also used by readers
/// before they allocate).
pub(crate) fn check_counts(label: &str, vertices: u64, triangles: u64, opts: &ImportOptions) -> Result<(), MeshError> {
    if vertices > opts.max_vertices as u64 {
        return Err(MeshError::TooLarge {
            file: label.to_string(),
            what: "vertices",
            count: vertices,
            limit: opts.max_vertices as u64,
        });
    }
    if triangles > opts.max_triangles as u64 {
        return Err(MeshError::TooLarge {
            file: label.to_string(),
            what: "triangles",
            count: triangles,
            limit: opts.max_triangles as u64,
        });
    }
    Ok(())
}

fn non_finite(label: &str, vertex: usize, attribute: &'static str, value: impl std::fmt::Debug) -> MeshError {
    MeshError::NonFinite { file: label.to_string(), vertex, attribute, value: format!("{value:?}") }
}

/// Runs the whole assembly (see the module docs).
pub(crate) fn finish(
    raw: RawMesh,
    opts: &ImportOptions,
    label: &str,
    report: &mut ImportReport,
) -> Result<Mesh, MeshError> {
    let RawMesh { positions, normals, uvs, uv_in_mm, triangles, smooth_by_position, computed_normals } = raw;
    report.file_vertices = positions.len();
    report.file_triangles = triangles.len();
    check_counts(label, positions.len() as u64, triangles.len() as u64, opts)?;
    let n = positions.len();
    let internal = |what: &str, len: usize| MeshError::Invalid {
        file: label.to_string(),
        element: "arrays".to_string(),
        rule: format!("{what} has {len} entries but there are {n} positions"),
    };
    if let Some(ns) = &normals
        && ns.len() != n
    {
        return Err(internal("normals", ns.len()));
    }
    if let Some(us) = &uvs
        && us.len() != n
    {
        return Err(internal("texture coordinates", us.len()));
    }

    // 1. Finite values, index ranges, bounding box.
    if let Some((i, p)) = positions.iter().enumerate().find(|(_, p)| !p.is_finite()) {
        return Err(non_finite(label, i, "position", p));
    }
    if let Some(ns) = &normals
        && let Some((i, v)) = ns.iter().enumerate().find(|(_, v)| !v.is_finite())
    {
        return Err(non_finite(label, i, "normal", v));
    }
    if let Some(us) = &uvs
        && let Some((i, v)) = us.iter().enumerate().find(|(_, v)| !v.is_finite())
    {
        return Err(non_finite(label, i, "texture coordinate", v));
    }
    for (t, tri) in triangles.iter().enumerate() {
        if let Some(&i) = tri.iter().find(|&&i| i as usize >= n) {
            return Err(MeshError::IndexOutOfRange {
                file: label.to_string(),
                location: format!("triangle {t}"),
                index: i as i64,
                vertex_count: n,
            });
        }
    }
    if triangles.is_empty() {
        return Err(MeshError::NoTriangles { file: label.to_string(), detail: String::new() });
    }
    let (lo, hi) = bounds(&positions);
    let extent = hi - lo;
    let largest = extent.max_element();
    let max_abs = lo.abs().max(hi.abs()).max_element();
    if largest > opts.max_extent_mm || max_abs > opts.max_extent_mm {
        return Err(MeshError::BadExtent {
            file: label.to_string(),
            detail: format!(
                "bounding box {:?}..{:?} mm: its size ({largest:.4e} mm) and every |coordinate| ({max_abs:.4e} mm) \
                 must be at most {:e} mm (is the import scale right?)",
                lo.to_array(),
                hi.to_array(),
                opts.max_extent_mm
            ),
        });
    }
    if largest < opts.min_extent_mm {
        return Err(MeshError::BadExtent {
            file: label.to_string(),
            detail: format!(
                "bounding box is {largest:.4e} mm across at most: it must be at least {:e} mm (is the import scale right?)",
                opts.min_extent_mm
            ),
        });
    }

    // 2. Degenerate triangles, unreferenced vertices.
    let diag2 = extent.length_squared();
    let before = triangles.len();
    let kept: Vec<[u32; 3]> =
        triangles.into_iter().filter(|t| !validate::is_degenerate(&positions, *t, diag2)).collect();
    report.degenerate_triangles = before - kept.len();
    if kept.is_empty() {
        return Err(MeshError::NoTriangles {
            file: label.to_string(),
            detail: format!(": all {before} triangles are degenerate (repeated vertex or zero area)"),
        });
    }
    if report.degenerate_triangles > 0 {
        report.warn(format!(
            "dropped {} degenerate triangles (repeated vertex or zero area) of {before}",
            report.degenerate_triangles
        ));
    }
    // Keep the file's vertex order among the kept vertices.
    let mut used = vec![false; n];
    for tri in &kept {
        for &i in tri {
            used[i as usize] = true;
        }
    }
    let mut renumber = vec![u32::MAX; n];
    let mut sorted: Vec<usize> = Vec::with_capacity(n);
    for (i, _) in used.iter().enumerate().filter(|(_, u)| **u) {
        renumber[i] = sorted.len() as u32;
        sorted.push(i);
    }
    let mut triangles = kept;
    for tri in triangles.iter_mut() {
        for i in tri.iter_mut() {
            *i = renumber[*i as usize];
        }
    }
    report.unreferenced_vertices = n - sorted.len();
    let mut positions: Vec<Vec3> = sorted.iter().map(|&i| positions[i]).collect();
    let normals: Option<Vec<Vec3>> = normals.map(|ns| sorted.iter().map(|&i| ns[i]).collect());
    let uvs: Option<Vec<Vec2>> = uvs.map(|us| sorted.iter().map(|&i| us[i]).collect());
    if report.unreferenced_vertices > 0 {
        report.warn(format!("dropped {} vertices that no triangle uses", report.unreferenced_vertices));
    }

    // 3. Normals.
    let mut normals = normals.unwrap_or_else(|| vec![Vec3::ZERO; positions.len()]);
    let mut missing = 0usize;
    for v in normals.iter_mut() {
        let len = v.length();
        if len > 1e-12 && len.is_finite() {
            *v /= len;
        } else {
            *v = Vec3::ZERO;
            missing += 1;
        }
    }
    if missing > 0 {
        let groups = smooth_by_position.then(|| normals::position_groups(&positions));
        let computed = normals::weighted_normals(&positions, &triangles, groups.as_deref());
        for (v, c) in normals.iter_mut().zip(computed) {
            if *v == Vec3::ZERO {
                *v = c;
            }
        }
    }
    let computed = (missing + computed_normals).min(positions.len());
    report.computed_normals = computed;
    report.normals = if computed == 0 {
        NormalSource::File
    } else if computed == positions.len() {
        NormalSource::Computed
    } else {
        NormalSource::Mixed
    };

    // 4. Surface coordinates in mm.
    let mut uv_mm: Option<Vec<Vec2>> = None;
    if opts.uv == UvMode::FromFile
        && let Some(uvs) = uvs
    {
        if uv_in_mm {
            report.uv_source = UvSource::Millimetres;
            report.uv_scale = 1.0;
            uv_mm = Some(uvs);
        } else {
            let (area, uv_area) = uv::areas(&positions, &uvs, &triangles);
            let scale = (area / uv_area).sqrt();
            if uv_area > 0.0 && scale.is_finite() && scale > 0.0 {
                let scaled: Vec<Vec2> = uvs.iter().map(|u| (u.as_dvec2() * scale).as_vec2()).collect();
                if let Some((i, u)) = scaled.iter().enumerate().find(|(_, u)| !u.is_finite()) {
                    return Err(non_finite(label, i, "texture coordinate (after the mesh's UV scale)", u));
                }
                report.uv_source = UvSource::File;
                report.uv_scale = scale;
                uv_mm = Some(scaled);
            } else {
                report.warn(format!(
                    "the file's UVs cover no area (UV area {uv_area:e}): building automatic charts instead"
                ));
            }
        }
    }
    let mut uv_mm = match uv_mm {
        Some(u) => u,
        None => {
            let before = positions.len();
            let uv_mm = uv::auto_charts(&mut positions, &mut normals, &mut triangles);
            report.uv_source = UvSource::Auto;
            report.uv_scale = 1.0;
            report.seam_vertices = positions.len() - before;
            uv_mm
        }
    };

    // 5. Tangents.
    let before = positions.len();
    let tangent::Tangents { tangents, max_valence, mikktspace } =
        tangent::mikktspace(&mut positions, &mut normals, &mut uv_mm, &mut triangles);
    report.tangent_split_vertices = positions.len() - before;
    if !mikktspace {
        report.warn(format!(
            "{max_valence} triangle corners share one vertex (position, normal and UV; more than {}): tangents from \
             the triangles' UV gradients instead of MikkTSpace, whose cost grows as the square of that number",
            tangent::MAX_MIKKTSPACE_VALENCE
        ));
    }

    let mesh = Mesh { positions, normals, uv_mm, tangents, triangles };

    // 6. Measures and the final check.
    let (stretch, mirrored) = uv::measure_stretch(&mesh.positions, &mesh.uv_mm, &mesh.triangles);
    report.stretch = stretch;
    report.mirrored_triangles = mirrored;
    report.vertices = mesh.positions.len();
    report.triangles = mesh.triangles.len();
    report.area_mm2 = mesh.surface_area_mm2();
    report.topology = mesh.topology();
    mesh.validate_named(label)?;
    Ok(mesh)
}

/// Axis-aligned bounds of points, in f64 (mm).
pub(crate) fn bounds(points: &[Vec3]) -> (DVec3, DVec3) {
    let mut lo = DVec3::splat(f64::INFINITY);
    let mut hi = DVec3::splat(f64::NEG_INFINITY);
    for p in points {
        let p = p.as_dvec3();
        lo = lo.min(p);
        hi = hi.max(p);
    }
    (lo, hi)
}
