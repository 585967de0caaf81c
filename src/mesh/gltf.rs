//! glTF 2.0 via the `gltf` crate: `.gltf` (JSON with data-URI or external
//! buffers) and `.glb`.
//!
//! Reads every primitive of mode TRIANGLES of every mesh instanced in the
//! default scene (or the first scene; or, with no scenes, every root node),
//! with the node transforms applied: positions by the world matrix, normals by
//! its inverse transpose (renormalised), and the winding reversed where the
//! matrix mirrors (negative determinant), as the specification requires.
//! Attributes read: POSITION, NORMAL and TEXCOORD_0 (float, or normalised
//! unsigned byte/short). glTF is in metres and +Y up: positions are multiplied
//! by 1000 to mm, the axes are kept.
//!
//! Texture coordinates: glTF puts the UV origin at the top left of an image
//! (v down), OBJ and PLY at the bottom left (v up). They are converted with
//! `v -> 1 - v`, so that one model exported to each format gets the same
//! `uv_mm` and the same (unmirrored) material orientation.
//!
//! Primitives without NORMAL get flat normals, as the specification requires
//! (their triangles are unshared). Other modes (points, lines, strips, fans) and
//! primitives under a singular transform are skipped and counted. TANGENT is
//! ignored: tangents are always MikkTSpace's, which is what glTF specifies.
//!
//! Buffers: the GLB binary chunk, `data:` URIs (base64), and, for [`super::load`]
//! only, relative URIs inside the file's own folder (no `..`, no absolute paths,
//! no other schemes). [`super::from_bytes`] reads nothing outside the bytes.

use std::path::Path;

use ::gltf as gl;
use gl::accessor::{DataType, Dimensions};
use gl::mesh::{Mode, Semantic};
use glam::{DMat3, DMat4, DVec3, Mat4, Vec2, Vec3};

use super::assemble::{RawMesh, check_counts};
use super::error::clip;
use super::{ImportOptions, ImportReport, MeshError};

const FORMAT: &str = "glTF";
/// glTF's metres to the scene's millimetres.
const MM_PER_M: f64 = 1000.0;

fn malformed(label: &str, detail: String) -> MeshError {
    MeshError::Malformed { file: label.to_string(), format: FORMAT, detail }
}
fn truncated(label: &str, detail: String) -> MeshError {
    MeshError::Truncated { file: label.to_string(), format: FORMAT, detail }
}
fn unsupported(label: &str, detail: String) -> MeshError {
    MeshError::Unsupported { file: label.to_string(), format: FORMAT, detail }
}

fn map_error(label: &str, e: gl::Error) -> MeshError {
    match e {
        gl::Error::Binary(b @ (gl::binary::Error::Length { .. } | gl::binary::Error::ChunkLength { .. })) => {
            truncated(label, clip(format!("{b:?}")))
        }
        gl::Error::Binary(b) => malformed(label, clip(format!("binary glTF: {b:?}"))),
        gl::Error::Deserialize(j) if j.is_eof() => truncated(label, clip(format!("JSON ends early: {j}"))),
        gl::Error::Deserialize(j) => malformed(label, clip(format!("JSON: {j}"))),
        gl::Error::Validation(errors) => {
            let list: Vec<String> = errors.iter().take(5).map(|(path, err)| format!("{path}: {err}")).collect();
            malformed(label, clip(format!("{} validation errors: {}", errors.len(), list.join("; "))))
        }
        other => malformed(label, clip(other)),
    }
}

/// Decodes standard base64 (padding optional, no white space).
fn base64_decode(text: &str) -> Option<Vec<u8>> {
    let value = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        } as u32)
    };
    let bytes = text.trim_end_matches('=').as_bytes();
    if bytes.len() % 4 == 1 {
        return None;
    }
    let mut out = Vec::with_capacity(bytes.len() / 4 * 3 + 2);
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        for (k, &c) in chunk.iter().enumerate() {
            acc |= value(c)? << (18 - 6 * k);
        }
        let n = chunk.len() - 1; // bytes in this chunk: 4 chars -> 3, 3 -> 2, 2 -> 1
        for k in 0..n {
            out.push((acc >> (16 - 8 * k)) as u8);
        }
    }
    Some(out)
}

/// Decodes `%XX` escapes of a relative URI.
fn percent_decode(uri: &str) -> Option<String> {
    let b = uri.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' {
            let hex = std::str::from_utf8(b.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

fn load_buffers(
    document: &gl::Document,
    mut blob: Option<Vec<u8>>,
    base: Option<&Path>,
    label: &str,
) -> Result<Vec<Vec<u8>>, MeshError> {
    let mut out = Vec::new();
    for buffer in document.buffers() {
        let i = buffer.index();
        let data = match buffer.source() {
            gl::buffer::Source::Bin => blob.take().ok_or_else(|| {
                malformed(label, format!("buffer {i} refers to the GLB binary chunk, which is missing"))
            })?,
            gl::buffer::Source::Uri(uri) if uri.starts_with("data:") => {
                let (_, payload) = uri
                    .split_once(";base64,")
                    .ok_or_else(|| unsupported(label, format!("buffer {i}: only base64 data URIs are read")))?;
                base64_decode(payload)
                    .ok_or_else(|| malformed(label, format!("buffer {i}: invalid base64 data URI")))?
            }
            gl::buffer::Source::Uri(uri) => {
                let Some(base) = base else {
                    return Err(unsupported(
                        label,
                        format!(
                            "buffer {i} references the external file {:?}: uploads must embed their buffers (data URI or .glb)",
                            clip(uri)
                        ),
                    ));
                };
                let rel = percent_decode(uri)
                    .ok_or_else(|| malformed(label, format!("buffer {i}: invalid URI {:?}", clip(uri))))?;
                let path = Path::new(&rel);
                let safe = !rel.contains(':')
                    && !path.is_absolute()
                    && !rel.starts_with(['/', '\\'])
                    && path.components().all(|c| matches!(c, std::path::Component::Normal(_)));
                if !safe {
                    return Err(unsupported(
                        label,
                        format!("buffer {i} URI {:?} must be a relative path inside the file's folder", clip(uri)),
                    ));
                }
                let full = base.join(path);
                std::fs::read(&full).map_err(|source| MeshError::Io { file: full.display().to_string(), source })?
            }
        };
        if data.len() < buffer.length() {
            return Err(truncated(
                label,
                format!("buffer {i} has {} bytes, its byteLength says {}", data.len(), buffer.length()),
            ));
        }
        out.push(data);
    }
    Ok(out)
}

/// Checks an accessor's type before the `gltf` reader (which assumes valid types) sees it.
fn check_accessor(
    acc: &gl::Accessor,
    what: &str,
    dims: Dimensions,
    types: &[DataType],
    label: &str,
    opts: &ImportOptions,
) -> Result<(), MeshError> {
    let name = format!("accessor {} ({what})", acc.index());
    if acc.dimensions() != dims || !types.contains(&acc.data_type()) {
        return Err(unsupported(
            label,
            format!("{name} is {:?} of {:?}; expected {dims:?} of one of {types:?}", acc.dimensions(), acc.data_type()),
        ));
    }
    let float = acc.data_type() == DataType::F32;
    if what == "TEXCOORD_0" && !float && !acc.normalized() {
        return Err(unsupported(label, format!("{name}: integer texture coordinates must be normalized")));
    }
    if acc.count() == 0 {
        return Err(malformed(label, format!("{name} has count 0")));
    }
    check_counts(label, acc.count() as u64, 0, opts)?;
    if let Some(view) = acc.view()
        && let Some(stride) = view.stride()
        && stride < acc.size()
    {
        return Err(malformed(
            label,
            format!("{name}: byteStride {stride} is less than the element size {}", acc.size()),
        ));
    }
    Ok(())
}

/// Reads one file's worth of triangles into a raw mesh (positions in mm).
pub(crate) fn read(
    bytes: &[u8],
    opts: &ImportOptions,
    base: Option<&Path>,
    label: &str,
    report: &mut ImportReport,
) -> Result<RawMesh, MeshError> {
    if bytes.starts_with(b"glTF") {
        if bytes.len() < 12 {
            return Err(truncated(label, format!("a GLB header is 12 bytes, found {}", bytes.len())));
        }
        let declared = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
        if declared > bytes.len() {
            return Err(truncated(label, format!("the GLB header says {declared} bytes, found {}", bytes.len())));
        }
    }
    // Parse, check what the `gltf` validator itself indexes without checking (the
    // POSITION accessor of each primitive), then validate.
    let gl::Gltf { document, blob } =
        gl::Gltf::from_slice_without_validation(bytes).map_err(|e| map_error(label, e))?;
    let root = document.into_json();
    let position = gl::json::validation::Checked::Valid(gl::json::mesh::Semantic::Positions);
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, prim) in mesh.primitives.iter().enumerate() {
            if let Some(index) = prim.attributes.get(&position)
                && index.value() >= root.accessors.len()
            {
                return Err(malformed(
                    label,
                    format!(
                        "mesh {m} primitive {p}: POSITION is accessor {}, but there are {} accessors",
                        index.value(),
                        root.accessors.len()
                    ),
                ));
            }
        }
    }
    let document = gl::Document::from_json(root).map_err(|e| map_error(label, e))?;
    // Required extensions that only change materials or textures do not matter to
    // the geometry; any other (compression, quantisation, instancing) does.
    let harmless = |ext: &str| {
        ext.starts_with("KHR_materials_")
            || matches!(ext, "KHR_texture_transform" | "KHR_texture_basisu" | "EXT_texture_webp" | "EXT_texture_avif")
    };
    if let Some(ext) = document.extensions_required().find(|e| !harmless(e)) {
        return Err(unsupported(label, format!("the file requires the extension {ext}, which is not read")));
    }
    let buffers = load_buffers(&document, blob, base, label)?;

    // Roots: the default scene, else the first, else every node that is nobody's child.
    let node_count = document.nodes().len();
    let roots: Vec<gl::Node> = match document.default_scene().or_else(|| document.scenes().next()) {
        Some(scene) => scene.nodes().collect(),
        None => {
            let mut is_child = vec![false; node_count];
            for node in document.nodes() {
                for child in node.children() {
                    is_child[child.index()] = true;
                }
            }
            document.nodes().filter(|n| !is_child[n.index()]).collect()
        }
    };
    let mut visited = vec![false; node_count];
    let mut stack: Vec<(gl::Node, DMat4)> = roots.into_iter().map(|n| (n, DMat4::IDENTITY)).rev().collect();
    let mut acc = Accumulator::default();
    while let Some((node, parent)) = stack.pop() {
        if std::mem::replace(&mut visited[node.index()], true) {
            return Err(malformed(
                label,
                format!("node {} is reached twice: glTF nodes must form trees", node.index()),
            ));
        }
        let local = Mat4::from_cols_array_2d(&node.transform().matrix()).as_dmat4();
        let world = parent * local;
        if let Some(mesh) = node.mesh() {
            for prim in mesh.primitives() {
                let place = format!("node {} mesh {} primitive {}", node.index(), mesh.index(), prim.index());
                read_primitive(&prim, world, &buffers, &place, &mut acc, opts, label, report)?;
            }
        }
        let children: Vec<gl::Node> = node.children().collect();
        stack.extend(children.into_iter().rev().map(|c| (c, world)));
    }
    if acc.skipped > 0 {
        report.skipped_primitives = acc.skipped;
    }
    let mut raw = RawMesh {
        positions: acc.positions,
        triangles: acc.triangles,
        computed_normals: acc.flat_normals,
        ..RawMesh::default()
    };
    if acc.any_normals {
        raw.normals = Some(acc.normals);
    }
    if acc.all_uvs && !raw.positions.is_empty() {
        raw.uvs = Some(acc.uvs);
    } else if acc.any_uvs {
        report.warn("only some glTF primitives have TEXCOORD_0: the UVs are dropped for automatic charts".to_string());
    }
    Ok(raw)
}

/// The primitives read so far, merged into one vertex list.
struct Accumulator {
    positions: Vec<Vec3>,
    normals: Vec<Vec3>,
    uvs: Vec<Vec2>,
    triangles: Vec<[u32; 3]>,
    any_normals: bool,
    any_uvs: bool,
    all_uvs: bool,
    skipped: usize,
    flat_normals: usize,
}

impl Default for Accumulator {
    fn default() -> Self {
        Accumulator {
            positions: Vec::new(),
            normals: Vec::new(),
            uvs: Vec::new(),
            triangles: Vec::new(),
            any_normals: false,
            any_uvs: false,
            all_uvs: true,
            skipped: 0,
            flat_normals: 0,
        }
    }
}

fn read_primitive(
    prim: &gl::Primitive,
    world: DMat4,
    buffers: &[Vec<u8>],
    place: &str,
    acc: &mut Accumulator,
    opts: &ImportOptions,
    label: &str,
    report: &mut ImportReport,
) -> Result<(), MeshError> {
    if prim.mode() != Mode::Triangles {
        acc.skipped += 1;
        report.warn(format!("{place}: mode {:?} skipped (only TRIANGLES is read)", prim.mode()));
        return Ok(());
    }
    let m3 = DMat3::from_mat4(world);
    let det = m3.determinant();
    if !(det.is_finite() && det.abs() > 1e-18 && world.is_finite()) {
        acc.skipped += 1;
        report.warn(format!("{place}: singular node transform (determinant {det:e}): skipped"));
        return Ok(());
    }
    let normal_matrix = m3.inverse().transpose();
    let unreadable = |what: &str| malformed(label, format!("{place}: the {what} data lies outside its buffer"));

    let pos_acc = prim.get(&Semantic::Positions).ok_or_else(|| malformed(label, format!("{place} has no POSITION")))?;
    check_accessor(&pos_acc, "POSITION", Dimensions::Vec3, &[DataType::F32], label, opts)?;
    let count = pos_acc.count();
    let reader = prim.reader(|b| buffers.get(b.index()).map(|d| d.as_slice()));
    let positions: Vec<[f32; 3]> = reader.read_positions().ok_or_else(|| unreadable("POSITION"))?.collect();
    if positions.len() != count {
        return Err(truncated(label, format!("{place}: POSITION has {} of {count} values", positions.len())));
    }
    let normals: Option<Vec<[f32; 3]>> = match prim.get(&Semantic::Normals) {
        Some(a) => {
            check_accessor(&a, "NORMAL", Dimensions::Vec3, &[DataType::F32], label, opts)?;
            let n: Vec<[f32; 3]> = reader.read_normals().ok_or_else(|| unreadable("NORMAL"))?.collect();
            if n.len() != count {
                return Err(malformed(label, format!("{place}: NORMAL has {} values, POSITION {count}", n.len())));
            }
            Some(n)
        }
        None => None,
    };
    let uvs: Option<Vec<[f32; 2]>> = match prim.get(&Semantic::TexCoords(0)) {
        Some(a) => {
            check_accessor(
                &a,
                "TEXCOORD_0",
                Dimensions::Vec2,
                &[DataType::F32, DataType::U8, DataType::U16],
                label,
                opts,
            )?;
            let t: Vec<[f32; 2]> =
                reader.read_tex_coords(0).ok_or_else(|| unreadable("TEXCOORD_0"))?.into_f32().collect();
            if t.len() != count {
                return Err(malformed(label, format!("{place}: TEXCOORD_0 has {} values, POSITION {count}", t.len())));
            }
            Some(t)
        }
        None => None,
    };
    let indices: Vec<u32> = match prim.indices() {
        Some(a) => {
            check_accessor(
                &a,
                "indices",
                Dimensions::Scalar,
                &[DataType::U8, DataType::U16, DataType::U32],
                label,
                opts,
            )?;
            let idx: Vec<u32> = reader.read_indices().ok_or_else(|| unreadable("index"))?.into_u32().collect();
            if idx.len() != a.count() {
                return Err(truncated(label, format!("{place}: indices have {} of {} values", idx.len(), a.count())));
            }
            idx
        }
        None => (0..count as u32).collect(),
    };
    if !indices.len().is_multiple_of(3) {
        return Err(malformed(label, format!("{place}: {} indices is not a whole number of triangles", indices.len())));
    }
    if let Some(&bad) = indices.iter().find(|&&i| i as usize >= count) {
        return Err(MeshError::IndexOutOfRange {
            file: label.to_string(),
            location: format!("glTF {place}"),
            index: bad as i64,
            vertex_count: count,
        });
    }
    check_counts(label, (acc.positions.len() + count) as u64, (acc.triangles.len() + indices.len() / 3) as u64, opts)?;

    let to_mm = |p: [f32; 3]| (world.transform_point3(DVec3::from(p.map(f64::from))) * MM_PER_M).as_vec3();
    let world_positions: Vec<Vec3> = positions.into_iter().map(to_mm).collect();
    let uv_of = |t: [f32; 2]| Vec2::new(t[0], 1.0 - t[1]);
    let flip = det < 0.0;
    acc.any_uvs |= uvs.is_some();
    acc.all_uvs &= uvs.is_some();
    let base = acc.positions.len() as u32;
    let corners = indices.chunks_exact(3).map(|t| if flip { [t[0], t[2], t[1]] } else { [t[0], t[1], t[2]] });
    match normals {
        Some(normals) => {
            acc.any_normals = true;
            acc.positions.extend(world_positions);
            acc.normals.extend(normals.into_iter().map(|n| {
                let v = normal_matrix * DVec3::from(n.map(f64::from));
                v.normalize_or_zero().as_vec3()
            }));
            if let Some(uvs) = uvs {
                acc.uvs.extend(uvs.into_iter().map(uv_of));
            }
            acc.triangles.extend(corners.map(|t| t.map(|i| base + i)));
        }
        None => {
            // Flat normals: every triangle gets its own three vertices.
            for t in corners {
                let p = t.map(|i| world_positions[i as usize]);
                let n = (p[1] - p[0]).as_dvec3().cross((p[2] - p[0]).as_dvec3()).normalize_or_zero().as_vec3();
                let first = acc.positions.len() as u32;
                for k in 0..3 {
                    acc.positions.push(p[k]);
                    acc.normals.push(n);
                    if let Some(uvs) = &uvs {
                        acc.uvs.push(uv_of(uvs[t[k] as usize]));
                    }
                }
                acc.triangles.push([first, first + 1, first + 2]);
            }
            acc.flat_normals += indices.len();
            acc.any_normals = true;
        }
    }
    if !acc.all_uvs {
        acc.uvs.clear();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_round_trips_known_strings() {
        assert_eq!(base64_decode("TWFu").unwrap(), b"Man");
        assert_eq!(base64_decode("TWE=").unwrap(), b"Ma");
        assert_eq!(base64_decode("TQ==").unwrap(), b"M");
        assert_eq!(base64_decode("").unwrap(), b"");
        assert!(base64_decode("TQ=a").is_none());
        assert!(base64_decode("T").is_none());
        assert!(base64_decode("T!==").is_none());
    }

    #[test]
    fn percent_decoding() {
        assert_eq!(percent_decode("a%20b.bin").unwrap(), "a b.bin");
        assert!(percent_decode("%FF").is_none());
        assert!(percent_decode("%4").is_none());
    }
}
