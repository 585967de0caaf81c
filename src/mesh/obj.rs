//! Wavefront OBJ via `tobj` (triangulated, single index; MTL files ignored).
//!
//! Before `tobj` sees the text, one pass checks that it is UTF-8 and that every
//! face (`f`) and line (`l`) index refers to an existing `v`, `vt` or `vn`
//! (1-based, or negative relative to the end so far), so that a bad index is
//! reported with its line number. Polygons are triangulated as fans. All
//! objects and groups go into one mesh. Positions are multiplied by
//! [`ImportOptions::scale`] (mm per file unit).
//!
//! Single-indexing makes one vertex per distinct `v/vt/vn` combination, so a
//! file position is split wherever its UV or normal changes (seams); computed
//! normals are averaged over such copies (see [`super::normals`]). Texture
//! coordinates or normals given for some faces only are dropped (with a warning)
//! and replaced by computed ones.

use std::io::Cursor;

use glam::{Vec2, Vec3};

use super::assemble::{RawMesh, check_counts};
use super::error::clip;
use super::{ImportOptions, ImportReport, MeshError};

const FORMAT: &str = "OBJ";

fn malformed(label: &str, detail: String) -> MeshError {
    MeshError::Malformed { file: label.to_string(), format: FORMAT, detail }
}

/// Checks UTF-8, counts and every face index (module docs).
fn prescan(text: &str, label: &str, opts: &ImportOptions) -> Result<(), MeshError> {
    let mut counts = [0i64; 3]; // v, vt, vn
    let mut triangles: u64 = 0;
    for (line_no, line) in text.lines().enumerate() {
        let line_no = line_no + 1;
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => counts[0] += 1,
            Some("vt") => counts[1] += 1,
            Some("vn") => counts[2] += 1,
            Some(kind @ ("f" | "l")) => {
                let mut corners = 0u64;
                for word in words {
                    corners += 1;
                    for (k, part) in word.split('/').enumerate() {
                        if part.is_empty() && k > 0 {
                            continue;
                        }
                        if k > 2 {
                            return Err(malformed(
                                label,
                                format!("line {line_no}: face vertex '{word}' has more than three indices"),
                            ));
                        }
                        let index: i64 = part.parse().map_err(|_| {
                            malformed(
                                label,
                                format!("line {line_no}: face vertex '{word}': '{part}' is not an integer index"),
                            )
                        })?;
                        let count = counts[k];
                        if index == 0 || index > count || index < -count {
                            let what = ["position (v)", "texture coordinate (vt)", "normal (vn)"][k];
                            return Err(MeshError::IndexOutOfRange {
                                file: label.to_string(),
                                location: format!("OBJ line {line_no} ({what} index, 1-based or negative)"),
                                index,
                                vertex_count: count as usize,
                            });
                        }
                    }
                }
                if kind == "f" {
                    if corners < 3 {
                        return Err(malformed(
                            label,
                            format!("line {line_no}: a face needs at least 3 vertices, found {corners}"),
                        ));
                    }
                    triangles += corners - 2;
                }
            }
            _ => {}
        }
    }
    check_counts(label, counts[0] as u64, triangles, opts)
}

/// Reads OBJ bytes into a raw mesh (positions in mm).
pub(crate) fn read(
    bytes: &[u8],
    opts: &ImportOptions,
    label: &str,
    report: &mut ImportReport,
) -> Result<RawMesh, MeshError> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        malformed(
            label,
            format!(
                "not text: invalid UTF-8 at byte {} (and no glTF or PLY magic at the start, so it is not those either)",
                e.valid_up_to()
            ),
        )
    })?;
    prescan(text, label, opts)?;
    #[allow(clippy::needless_update, reason = "tobj's optional features (merging, reordering) add fields")]
    let load = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    let (models, _materials) =
        tobj::load_obj_buf(&mut Cursor::new(text.as_bytes()), &load, |_| Err(tobj::LoadError::OpenFileFailed))
            .map_err(|e| malformed(label, clip(e)))?;

    let mut raw = RawMesh { smooth_by_position: true, ..RawMesh::default() };
    let mut normals: Vec<Vec3> = Vec::new();
    let mut uvs: Vec<Vec2> = Vec::new();
    let (mut all_normals, mut all_uvs) = (true, true);
    let scale = opts.scale;
    for model in &models {
        let m = &model.mesh;
        let nv = m.positions.len() / 3;
        let base = raw.positions.len() as u64;
        check_counts(label, base + nv as u64, (raw.triangles.len() + m.indices.len() / 3) as u64, opts)?;
        raw.positions.extend(m.positions.chunks_exact(3).map(|p| {
            Vec3::new((p[0] as f64 * scale) as f32, (p[1] as f64 * scale) as f32, (p[2] as f64 * scale) as f32)
        }));
        if m.normals.len() == nv * 3 {
            normals.extend(m.normals.chunks_exact(3).map(|n| Vec3::new(n[0], n[1], n[2])));
        } else {
            all_normals = false;
        }
        if m.texcoords.len() == nv * 2 {
            uvs.extend(m.texcoords.chunks_exact(2).map(|t| Vec2::new(t[0], t[1])));
        } else {
            all_uvs = false;
        }
        for t in m.indices.chunks_exact(3) {
            let tri = [t[0], t[1], t[2]].map(|i| (base + i as u64).min(u32::MAX as u64) as u32);
            raw.triangles.push(tri);
        }
    }
    let n = raw.positions.len();
    let any_normals = !normals.is_empty();
    let any_uvs = !uvs.is_empty();
    if all_normals && any_normals && normals.len() == n {
        raw.normals = Some(normals);
    } else if any_normals {
        report.warn("only some OBJ faces have normals (vn): all normals are computed instead".to_string());
    }
    if all_uvs && any_uvs && uvs.len() == n {
        raw.uvs = Some(uvs);
    } else if any_uvs {
        report.warn(
            "only some OBJ faces have texture coordinates (vt): they are dropped for automatic charts".to_string(),
        );
    }
    Ok(raw)
}
