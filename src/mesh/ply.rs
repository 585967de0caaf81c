//! Stanford PLY via `ply-rs-bw`: ASCII, binary little- and big-endian.
//!
//! Reads the element `vertex` (scalar `x`, `y`, `z`; optional `nx`, `ny`, `nz`;
//! optional texture coordinates named `u`/`v`, `s`/`t`, `texture_u`/`texture_v`
//! or `texture_s`/`texture_t`, any numeric type) and the element `face` (an
//! integer list `vertex_indices` or `vertex_index`; polygons are triangulated
//! as fans). Other elements and properties are read past and ignored.
//! Positions are multiplied by [`ImportOptions::scale`] (mm per file unit).
//!
//! The header is checked before any payload is read: element counts against
//! the limits, property types against what is read. A payload that ends early
//! is [`MeshError::Truncated`].

use std::io::{Cursor, ErrorKind};

use glam::{Vec2, Vec3};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    ElementDef, Encoding, Header, Property, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType,
};

use super::assemble::{RawMesh, check_counts};
use super::error::clip;
use super::{ImportOptions, ImportReport, MeshError};

const FORMAT: &str = "PLY";

/// Property names for the texture coordinates, in order of preference.
const UV_NAMES: [(&str, &str); 4] = [("u", "v"), ("s", "t"), ("texture_u", "texture_v"), ("texture_s", "texture_t")];

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

/// One vertex record: x y z nx ny nz u v.
struct PlyVertex([f64; 8]);

/// The slot a vertex property fills. Every naming of texture coordinates maps
/// to the same two slots; the header check makes sure only one pair is present.
fn vertex_slot(name: &str) -> Option<usize> {
    Some(match name {
        "x" => 0,
        "y" => 1,
        "z" => 2,
        "nx" => 3,
        "ny" => 4,
        "nz" => 5,
        "u" | "s" | "texture_u" | "texture_s" => 6,
        "v" | "t" | "texture_v" | "texture_t" => 7,
        _ => return None,
    })
}

impl PropertyAccess for PlyVertex {
    fn new() -> Self {
        PlyVertex([0.0; 8])
    }
    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        match (vertex_slot(name), scalar(&property)) {
            (Some(slot), Some(value)) => {
                self.0[slot] = value;
                PropertyAccessResult::Set
            }
            _ => PropertyAccessResult::Ignored,
        }
    }
}

/// One face record: its vertex indices.
struct PlyFace(Vec<i64>);

impl PropertyAccess for PlyFace {
    fn new() -> Self {
        PlyFace(Vec::new())
    }
    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        if name != "vertex_indices" && name != "vertex_index" {
            return PropertyAccessResult::Ignored;
        }
        self.0 = match property {
            Property::ListChar(v) => v.into_iter().map(i64::from).collect(),
            Property::ListUChar(v) => v.into_iter().map(i64::from).collect(),
            Property::ListShort(v) => v.into_iter().map(i64::from).collect(),
            Property::ListUShort(v) => v.into_iter().map(i64::from).collect(),
            Property::ListInt(v) => v.into_iter().map(i64::from).collect(),
            Property::ListUInt(v) => v.into_iter().map(i64::from).collect(),
            _ => return PropertyAccessResult::UnsupportedType,
        };
        PropertyAccessResult::Set
    }
}

/// Elements this reader does not use: read past, nothing kept.
struct PlyIgnored;

impl PropertyAccess for PlyIgnored {
    fn new() -> Self {
        PlyIgnored
    }
}

fn is_scalar(def: &ElementDef, name: &str) -> Option<bool> {
    def.properties.get(name).map(|p| matches!(p.data_type, PropertyType::Scalar(_)))
}

/// What the header promises, checked (module docs).
struct Layout {
    has_normals: bool,
    has_uvs: bool,
}

fn check_header(header: &Header, label: &str, opts: &ImportOptions) -> Result<Layout, MeshError> {
    let unsupported = |detail: String| MeshError::Unsupported { file: label.to_string(), format: FORMAT, detail };
    let vertex = header
        .elements
        .get("vertex")
        .ok_or_else(|| unsupported("the header declares no element 'vertex'".to_string()))?;
    let face = header.elements.get("face").ok_or_else(|| MeshError::NoTriangles {
        file: label.to_string(),
        detail: ": the header declares no element 'face' (a point cloud?)".into(),
    })?;
    for axis in ["x", "y", "z"] {
        match is_scalar(vertex, axis) {
            Some(true) => {}
            Some(false) => return Err(unsupported(format!("vertex property '{axis}' is a list; it must be a number"))),
            None => return Err(unsupported(format!("vertex has no property '{axis}'"))),
        }
    }
    let normal_props: Vec<Option<bool>> = ["nx", "ny", "nz"].iter().map(|n| is_scalar(vertex, n)).collect();
    let has_normals = match normal_props.iter().filter(|p| p.is_some()).count() {
        0 => false,
        3 if normal_props.iter().all(|p| *p == Some(true)) => true,
        _ => return Err(unsupported("vertex normals need all of nx, ny, nz as numbers".to_string())),
    };
    let uv_pairs: Vec<&(&str, &str)> =
        UV_NAMES.iter().filter(|(u, v)| is_scalar(vertex, u).is_some() || is_scalar(vertex, v).is_some()).collect();
    let has_uvs = match uv_pairs.as_slice() {
        [] => false,
        [(u, v)] if is_scalar(vertex, u) == Some(true) && is_scalar(vertex, v) == Some(true) => true,
        [(u, v)] => return Err(unsupported(format!("texture coordinates need both '{u}' and '{v}' as numbers"))),
        _ => {
            return Err(unsupported(
                "more than one naming of texture coordinates (u/v, s/t, texture_u/texture_v)".into(),
            ));
        }
    };
    let list = ["vertex_indices", "vertex_index"].iter().find_map(|n| face.properties.get(*n));
    match list.map(|p| &p.data_type) {
        Some(PropertyType::List(_, item)) if !matches!(item, ScalarType::Float | ScalarType::Double) => {}
        Some(_) => return Err(unsupported("face vertex indices must be a list of integers".to_string())),
        None => return Err(unsupported("face has no list property 'vertex_indices' or 'vertex_index'".to_string())),
    }
    // Each face is at least one triangle.
    check_counts(label, vertex.count as u64, face.count as u64, opts)?;
    Ok(Layout { has_normals, has_uvs })
}

fn parse_error(label: &str, e: ply_rs_bw::parser::ParseError) -> MeshError {
    if e.kind() == ErrorKind::UnexpectedEof {
        MeshError::Truncated { file: label.to_string(), format: FORMAT, detail: clip(e) }
    } else {
        MeshError::Malformed { file: label.to_string(), format: FORMAT, detail: clip(e) }
    }
}

/// Reads PLY bytes into a raw mesh (positions in mm).
pub(crate) fn read(
    bytes: &[u8],
    opts: &ImportOptions,
    label: &str,
    report: &mut ImportReport,
) -> Result<RawMesh, MeshError> {
    let mut reader = Reader::new(Cursor::new(bytes));
    let header = Parser::<PlyIgnored>::new().read_header(&mut reader).map_err(|e| parse_error(label, e))?;
    let layout = check_header(&header, label, opts)?;
    let (mut vertices, mut faces) = (Vec::new(), Vec::new());
    for (_, element) in &header.elements {
        match element.name.as_str() {
            "vertex" => {
                vertices = Parser::<PlyVertex>::new()
                    .read_payload_for_element(&mut reader, element, &header)
                    .map_err(|e| parse_error(label, e))?
            }
            "face" => {
                faces = Parser::<PlyFace>::new()
                    .read_payload_for_element(&mut reader, element, &header)
                    .map_err(|e| parse_error(label, e))?
            }
            _ => {
                Parser::<PlyIgnored>::new()
                    .read_payload_for_element(&mut reader, element, &header)
                    .map_err(|e| parse_error(label, e))?;
            }
        }
    }
    if header.encoding != Encoding::Ascii {
        let rest = bytes.len() as u64 - reader.get_ref().position().min(bytes.len() as u64);
        if rest > 0 {
            report.warn(format!("{rest} bytes after the last PLY element are ignored"));
        }
    }

    let n = vertices.len();
    let scale = opts.scale;
    let positions = vertices
        .iter()
        .map(|v| Vec3::new((v.0[0] * scale) as f32, (v.0[1] * scale) as f32, (v.0[2] * scale) as f32))
        .collect();
    let mut raw = RawMesh { positions, ..RawMesh::default() };
    if layout.has_normals {
        raw.normals = Some(vertices.iter().map(|v| Vec3::new(v.0[3] as f32, v.0[4] as f32, v.0[5] as f32)).collect());
    }
    if layout.has_uvs {
        raw.uvs = Some(vertices.iter().map(|v| Vec2::new(v.0[6] as f32, v.0[7] as f32)).collect());
    }
    drop(vertices);
    for (f, face) in faces.iter().enumerate() {
        if face.0.len() < 3 {
            report.warn(format!("PLY face {f} has {} vertices: skipped", face.0.len()));
            continue;
        }
        for (k, &i) in face.0.iter().enumerate() {
            if i < 0 || i as u64 >= n as u64 {
                return Err(MeshError::IndexOutOfRange {
                    file: label.to_string(),
                    location: format!("PLY face {f} (corner {k})"),
                    index: i,
                    vertex_count: n,
                });
            }
        }
        let first = face.0[0] as u32;
        for w in face.0[1..].windows(2) {
            raw.triangles.push([first, w[0] as u32, w[1] as u32]);
        }
        check_counts(label, n as u64, raw.triangles.len() as u64, opts)?;
    }
    Ok(raw)
}
