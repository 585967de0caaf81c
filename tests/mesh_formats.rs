//! Mesh import, assembly and built-ins: every format read from files this test
//! writes itself, bad input refused with the right error, the tangent frame's
//! orientation, `uv_mm` and its stretch, the automatic charts, and the built-ins'
//! counts, watertightness and orientation.

use std::collections::HashMap;
use std::f64::consts::PI;

use glam::{DVec3, Vec2, Vec3};
use srtf::mesh::{
    self, Builtin, Format, ImportOptions, ImportReport, Mesh, MeshError, NormalSource, UvMode, UvSource, uv::Chart,
};

fn opts() -> ImportOptions {
    ImportOptions::default()
}

fn read(bytes: &[u8], format: Format) -> (Mesh, ImportReport) {
    match mesh::from_bytes(bytes, format, &opts()) {
        Ok(r) => r,
        Err(e) => panic!("import failed: {e}"),
    }
}

fn close(a: Vec3, b: Vec3, tol: f32) -> bool {
    (a - b).length() <= tol
}

/// Twice-area cross product of a triangle, f64.
fn cross(m: &Mesh, t: [u32; 3]) -> DVec3 {
    let p = t.map(|i| m.positions[i as usize].as_dvec3());
    (p[1] - p[0]).cross(p[2] - p[0])
}

/// An independent watertightness check: weld bit-identical positions; every
/// undirected edge must be used exactly twice, once in each direction.
fn assert_watertight(m: &Mesh, what: &str) {
    let mut id: HashMap<[u32; 3], u32> = HashMap::new();
    let welded: Vec<u32> = m
        .positions
        .iter()
        .map(|p| {
            let key = [p.x, p.y, p.z].map(|c| if c == 0.0 { 0 } else { c.to_bits() });
            let n = id.len() as u32;
            *id.entry(key).or_insert(n)
        })
        .collect();
    let mut directed: HashMap<(u32, u32), i32> = HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            let (a, b) = (welded[t[k] as usize], welded[t[(k + 1) % 3] as usize]);
            assert_ne!(a, b, "{what}: triangle {t:?} has a collapsed edge");
            *directed.entry((a, b)).or_default() += 1;
        }
    }
    for (&(a, b), &uses) in &directed {
        assert_eq!(uses, 1, "{what}: edge {a}->{b} used {uses} times in one direction");
        assert_eq!(directed.get(&(b, a)), Some(&1), "{what}: edge {a}->{b} has no opposite twin (hole or flip)");
    }
    assert!(m.topology().is_watertight(), "{what}: {:?}", m.topology());
}

/// Every triangle's geometric normal agrees with its vertex normals (outward
/// normals on an outward-wound mesh), and the frame is right-handed.
fn assert_normals_agree(m: &Mesh, what: &str) {
    for t in &m.triangles {
        let n = cross(m, *t).normalize().as_vec3();
        for &i in t {
            assert!(n.dot(m.normals[i as usize]) > 0.0, "{what}: triangle {t:?} faces against vertex {i}'s normal");
        }
    }
}

// ---------------------------------------------------------------- OBJ

const OBJ_QUAD: &str = "\
# a unit quad, file units of 10 mm
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
o quad
f 1/1/1 2/2/1 3/3/1 4/4/1
";

#[test]
fn obj_quad_with_scale_normals_and_uvs() {
    let o = ImportOptions { scale: 10.0, ..opts() };
    let (m, r) = mesh::from_bytes(OBJ_QUAD.as_bytes(), Format::Obj, &o).unwrap();
    assert_eq!((m.positions.len(), m.triangles.len()), (4, 2));
    assert_eq!(m.positions[2], Vec3::new(10.0, 10.0, 0.0));
    assert_eq!(m.positions[3], Vec3::new(0.0, 10.0, 0.0));
    assert!(m.normals.iter().all(|n| *n == Vec3::Z));
    assert_eq!(r.normals, NormalSource::File);
    assert_eq!(r.uv_source, UvSource::File);
    // 100 mm^2 of surface over 1 UV unit^2: 10 mm per UV unit.
    assert!((r.uv_scale - 10.0).abs() < 1e-9, "uv scale {}", r.uv_scale);
    assert!((m.uv_mm[2] - Vec2::new(10.0, 10.0)).length() < 1e-5);
    assert!((r.stretch.min - 1.0).abs() < 1e-9 && (r.stretch.max - 1.0).abs() < 1e-9);
    assert!((r.area_mm2 - 100.0).abs() < 1e-9);
    for i in 0..4 {
        assert!(close(m.tangents[i].truncate(), Vec3::X, 1e-5) && m.tangents[i].w == 1.0);
    }
    m.validate().unwrap();
}

const OBJ_TETRA: &str = "\
v 0 0 0
v 10 0 0
v 0 10 0
v 0 0 10
f 1 3 2
f 1 2 4
f 1 4 3
f 2 3 4
";

#[test]
fn obj_without_normals_or_uvs_gets_computed_ones() {
    let (m, r) = read(OBJ_TETRA.as_bytes(), Format::Obj);
    assert_eq!(r.normals, NormalSource::Computed);
    assert_eq!(r.uv_source, UvSource::Auto);
    assert_eq!(r.file_vertices, 4);
    assert_eq!(m.triangles.len(), 4);
    // Four faces, four charts (-Z, -Y, -X and the +X/+Y/+Z diagonal face on +X by the tie rule).
    assert!(m.positions.len() > 4);
    assert!((m.signed_volume_mm3() - 1000.0 / 6.0).abs() < 1e-3, "volume {}", m.signed_volume_mm3());
    // Corner at the origin: area-and-angle weights of three right-angled faces and no
    // contribution from the far face, so the normal is -(1,1,1)/sqrt 3.
    let origin: Vec<usize> = (0..m.positions.len()).filter(|&i| m.positions[i] == Vec3::ZERO).collect();
    assert!(origin.len() >= 3, "origin split over its three charts");
    for &i in &origin {
        assert!(close(m.normals[i], -Vec3::ONE.normalize(), 1e-5), "normal {:?}", m.normals[i]);
    }
    assert_watertight(&m, "OBJ tetrahedron");
    m.validate().unwrap();
}

// ---------------------------------------------------------------- PLY

/// Square pyramid, base 10 x 10 mm at y = 0, apex at height 8: volume 800/3 mm^3.
const PYRAMID: [[f32; 3]; 5] =
    [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 0.0, 10.0], [0.0, 0.0, 10.0], [5.0, 8.0, 5.0]];
const PYRAMID_FACES: [&[i32]; 5] = [&[0, 1, 2, 3], &[0, 4, 1], &[1, 4, 2], &[2, 4, 3], &[3, 4, 0]];

fn ascii_ply() -> String {
    let mut s = String::from(
        "ply\nformat ascii 1.0\ncomment written by the test\nelement vertex 5\nproperty float x\nproperty float y\n\
         property float z\nproperty uchar red\nproperty float s\nproperty float t\nelement face 5\n\
         property list uchar int vertex_indices\nelement edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n",
    );
    for p in PYRAMID {
        s += &format!("{} {} {} 200 {} {}\n", p[0], p[1], p[2], p[0] / 10.0, p[2] / 10.0);
    }
    for f in PYRAMID_FACES {
        s += &format!("{} {}\n", f.len(), f.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(" "));
    }
    s += "0 4\n";
    s
}

fn binary_ply() -> Vec<u8> {
    let mut out = b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n\
property float z\nproperty double nx\nproperty double ny\nproperty double nz\nelement face 5\n\
property list uchar int vertex_index\nend_header\n"
        .to_vec();
    let centre = Vec3::new(5.0, 2.0, 5.0);
    for p in PYRAMID {
        let v = Vec3::from(p);
        let n = (v - centre).normalize();
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
        for c in n.to_array() {
            out.extend_from_slice(&(c as f64).to_le_bytes());
        }
    }
    for f in PYRAMID_FACES {
        out.push(f.len() as u8);
        for i in f {
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
    out
}

fn assert_pyramid(m: &Mesh, r: &ImportReport, what: &str) {
    assert_eq!(r.file_vertices, 5, "{what}");
    assert_eq!(m.triangles.len(), 6, "{what}: quad base as a fan of two, plus four sides");
    let mut distinct: Vec<[u32; 3]> = m.positions.iter().map(|p| p.to_array().map(f32::to_bits)).collect();
    distinct.sort();
    distinct.dedup();
    assert_eq!(distinct.len(), 5, "{what}: only the five file positions");
    for p in PYRAMID {
        assert!(m.positions.contains(&Vec3::from(p)), "{what}: position {p:?} missing");
    }
    assert!((m.signed_volume_mm3() - 800.0 / 3.0).abs() < 1e-3, "{what}: volume {}", m.signed_volume_mm3());
    assert_watertight(m, what);
    m.validate().unwrap();
}

#[test]
fn ascii_ply_with_uvs_and_extra_elements() {
    let (m, r) = read(ascii_ply().as_bytes(), Format::Ply);
    assert_pyramid(&m, &r, "ASCII PLY");
    assert_eq!(r.uv_source, UvSource::File);
    assert_eq!(r.normals, NormalSource::Computed);
    // UV (s, t) = (x, z) / 10: 100 mm^2 of base per UV unit^2 on the base. u x v = x x z = -y,
    // so the base (facing -y) keeps its orientation and the four sides (facing up) are mirrored.
    assert_eq!(r.mirrored_triangles, 4);
    for (i, p) in m.positions.iter().enumerate() {
        let s = r.uv_scale as f32;
        assert!((m.uv_mm[i] - Vec2::new(p.x / 10.0, p.z / 10.0) * s).length() < 1e-4, "uv of {p:?}");
    }
    for t in &m.triangles {
        let mirrored = cross(&m, *t).y > 0.0;
        for &i in t {
            assert_eq!(m.tangents[i as usize].w, if mirrored { -1.0 } else { 1.0 });
        }
    }
    assert!(r.tangent_split_vertices > 0, "vertices between mirrored and unmirrored faces split");
}

#[test]
fn binary_ply_with_normals() {
    let bytes = binary_ply();
    assert_eq!(Format::sniff(&bytes), Format::Ply);
    let (m, r) = read(&bytes, Format::Ply);
    assert_pyramid(&m, &r, "binary PLY");
    assert_eq!(r.normals, NormalSource::File);
    assert_eq!(r.uv_source, UvSource::Auto);
    let apex = m.positions.iter().position(|p| *p == Vec3::new(5.0, 8.0, 5.0)).unwrap();
    assert!(close(m.normals[apex], Vec3::Y, 1e-6), "file normal kept: {:?}", m.normals[apex]);
}

#[test]
fn truncated_binary_ply_is_refused() {
    let bytes = binary_ply();
    let cut = &bytes[..bytes.len() - 7];
    match mesh::from_bytes(cut, Format::Ply, &opts()) {
        Err(e @ MeshError::Truncated { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("truncated") && msg.contains("face"), "message: {msg}");
        }
        other => panic!("expected Truncated, got {other:?}"),
    }
}

#[test]
fn ply_index_out_of_range_names_the_face() {
    let text = ascii_ply().replace("3 3 4 0\n", "3 3 4 7\n");
    match mesh::from_bytes(text.as_bytes(), Format::Ply, &opts()) {
        Err(e @ MeshError::IndexOutOfRange { index: 7, vertex_count: 5, .. }) => {
            assert!(e.to_string().contains("PLY face 4"), "message: {e}");
        }
        other => panic!("expected IndexOutOfRange, got {other:?}"),
    }
}

// ---------------------------------------------------------------- glTF

fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in bytes.chunks(3) {
        let v = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(v >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// A quad 1 cm x 1 cm in the XY plane (metres), normals tilted (0.6, 0, 0.8),
/// texcoords with glTF's v-down convention (v = 1 - y/1cm), 6 u16 indices.
fn gltf_buffer() -> Vec<u8> {
    let mut b = Vec::new();
    let pos = [[0.0f32, 0.0, 0.0], [0.01, 0.0, 0.0], [0.01, 0.01, 0.0], [0.0, 0.01, 0.0]];
    for p in pos {
        p.iter().for_each(|c| b.extend_from_slice(&c.to_le_bytes()));
    }
    for _ in 0..4 {
        [0.6f32, 0.0, 0.8].iter().for_each(|c| b.extend_from_slice(&c.to_le_bytes()));
    }
    for p in pos {
        [p[0] * 100.0, 1.0 - p[1] * 100.0].iter().for_each(|c| b.extend_from_slice(&c.to_le_bytes()));
    }
    for i in [0u16, 1, 2, 0, 2, 3] {
        b.extend_from_slice(&i.to_le_bytes());
    }
    assert_eq!(b.len(), 140);
    b
}

/// The document; `buffer` is the JSON of the one buffer; `nodes` the JSON of the nodes.
fn gltf_json(buffer: &str, nodes: &str) -> String {
    format!(
        r#"{{
  "asset": {{"version": "2.0"}},
  "scene": 0,
  "scenes": [{{"nodes": [0]}}],
  "nodes": {nodes},
  "meshes": [{{"primitives": [
      {{"attributes": {{"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}}, "indices": 3}},
      {{"attributes": {{"POSITION": 0}}, "mode": 1}}
  ]}}],
  "buffers": [{buffer}],
  "bufferViews": [
    {{"buffer": 0, "byteOffset": 0, "byteLength": 48}},
    {{"buffer": 0, "byteOffset": 48, "byteLength": 48}},
    {{"buffer": 0, "byteOffset": 96, "byteLength": 32}},
    {{"buffer": 0, "byteOffset": 128, "byteLength": 12}}
  ],
  "accessors": [
    {{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0,0,0], "max": [0.01,0.01,0]}},
    {{"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC3"}},
    {{"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC2"}},
    {{"bufferView": 3, "componentType": 5123, "count": 6, "type": "SCALAR"}}
  ]
}}"#
    )
}

/// Root scaled (2, 1, 1), child translated by 1 cm in x and holding the mesh.
const SCALED_NODES: &str = r#"[{"scale": [2, 1, 1], "children": [1]}, {"translation": [0.01, 0, 0], "mesh": 0}]"#;

fn assert_scaled_quad(m: &Mesh, r: &ImportReport) {
    // x_mm = 1000 * 2 * (x + 0.01): the quad spans x in [20, 40] mm, y in [0, 10] mm.
    assert_eq!(m.triangles.len(), 2);
    assert_eq!(m.positions.len(), 4);
    let want =
        [Vec3::new(20.0, 0.0, 0.0), Vec3::new(40.0, 0.0, 0.0), Vec3::new(40.0, 10.0, 0.0), Vec3::new(20.0, 10.0, 0.0)];
    for (p, w) in m.positions.iter().zip(want) {
        assert!(close(*p, w, 1e-4), "position {p:?}, expected {w:?}");
    }
    // Normals by the inverse transpose: (0.6, 0, 0.8) -> (0.3, 0, 0.8), renormalised.
    let n = Vec3::new(0.3, 0.0, 0.8).normalize();
    assert!(m.normals.iter().all(|v| close(*v, n, 1e-6)), "normal {:?}, expected {n:?}", m.normals[0]);
    // v flipped back to v-up: uv = (x, y) / 1 cm, then one scale: sqrt(200 mm^2 / 1).
    assert_eq!(r.uv_source, UvSource::File);
    assert!((r.uv_scale - 200f64.sqrt()).abs() < 1e-6, "uv scale {}", r.uv_scale);
    let s = r.uv_scale as f32;
    assert!((m.uv_mm[2] - Vec2::new(s, s)).length() < 1e-4 && m.uv_mm[0].length() < 1e-6);
    assert_eq!(r.mirrored_triangles, 0);
    assert!(m.tangents.iter().all(|t| t.w == 1.0 && t.truncate().dot(Vec3::X) > 0.9));
    assert_eq!(r.skipped_primitives, 1, "the LINES primitive");
    m.validate().unwrap();
}

#[test]
fn gltf_with_data_uri_and_node_transforms() {
    let buffer =
        format!(r#"{{"byteLength": 140, "uri": "data:application/octet-stream;base64,{}"}}"#, base64(&gltf_buffer()));
    let json = gltf_json(&buffer, SCALED_NODES);
    assert_eq!(Format::sniff(json.as_bytes()), Format::Gltf);
    let (m, r) = read(json.as_bytes(), Format::Gltf);
    assert_scaled_quad(&m, &r);
}

#[test]
fn gltf_without_normals_gets_flat_normals() {
    let buffer = format!(r#"{{"byteLength": 140, "uri": "data:;base64,{}"}}"#, base64(&gltf_buffer()));
    let json = gltf_json(&buffer, r#"[{"mesh": 0}]"#).replace(r#""NORMAL": 1, "#, "");
    assert!(!json.contains("NORMAL"));
    let (m, r) = read(json.as_bytes(), Format::Gltf);
    // The glTF specification: without NORMAL, flat normals; so the two triangles are unshared.
    assert_eq!(r.normals, NormalSource::Computed);
    assert_eq!((m.positions.len(), m.triangles.len()), (6, 2));
    assert!(m.normals.iter().all(|n| *n == Vec3::Z), "{:?}", m.normals);
    assert!(
        m.positions.iter().all(|p| p.x <= 10.0 && p.y <= 10.0) && m.positions.contains(&Vec3::new(10.0, 10.0, 0.0))
    );
    assert_eq!(r.topology.boundary_edges, 4, "welded, the quad is one patch with four rim edges");
}

fn glb(json: &str, bin: &[u8]) -> Vec<u8> {
    let mut j = json.as_bytes().to_vec();
    while !j.len().is_multiple_of(4) {
        j.push(b' ');
    }
    let mut b = bin.to_vec();
    while !b.len().is_multiple_of(4) {
        b.push(0);
    }
    let total = 12 + 8 + j.len() + 8 + b.len();
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(j.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x4E4F_534Au32.to_le_bytes());
    out.extend_from_slice(&j);
    out.extend_from_slice(&(b.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x004E_4942u32.to_le_bytes());
    out.extend_from_slice(&b);
    out
}

#[test]
fn glb_with_rotation_and_mirror() {
    // Rotated 90 degrees about +Y (x -> -z, z -> x), then mirrored in x at the root:
    // the determinant is negative, so the winding must be reversed to stay outward.
    let nodes = r#"[{"scale": [-1, 1, 1], "children": [1]},
                    {"rotation": [0, 0.70710678, 0, 0.70710678], "mesh": 0}]"#;
    let bytes = glb(&gltf_json(r#"{"byteLength": 140}"#, nodes), &gltf_buffer());
    assert_eq!(Format::sniff(&bytes), Format::Gltf);
    let (m, r) = read(&bytes, Format::Gltf);
    assert_eq!(r.skipped_primitives, 1);
    // (x, y, 0) -> rotate -> (0, y, -x) -> mirror x -> (0, y, -x).
    assert!(close(m.positions[1], Vec3::new(0.0, 0.0, -10.0), 1e-4), "{:?}", m.positions[1]);
    // Normal (0.6, 0, 0.8) -> rotate -> (0.8, 0, -0.6) -> mirror -> (-0.8, 0, -0.6).
    assert!(close(m.normals[0], Vec3::new(-0.8, 0.0, -0.6), 1e-5), "{:?}", m.normals[0]);
    // The quad's face normal, after the reversed winding, is -x: on the side of the vertex normals.
    for t in &m.triangles {
        let n = cross(&m, *t).normalize().as_vec3();
        assert!(close(n, -Vec3::X, 1e-5), "face normal {n:?}");
    }
    m.validate().unwrap();
}

#[test]
fn gltf_external_buffer_from_disk_and_not_from_bytes() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("quad data.bin"), gltf_buffer()).unwrap();
    let json = gltf_json(r#"{"byteLength": 140, "uri": "quad%20data.bin"}"#, SCALED_NODES);
    let path = dir.path().join("quad.gltf");
    std::fs::write(&path, &json).unwrap();
    let (m, r) = mesh::load(&path, &opts()).unwrap();
    assert_scaled_quad(&m, &r);
    match mesh::from_bytes(json.as_bytes(), Format::Gltf, &opts()) {
        Err(e @ MeshError::Unsupported { .. }) => assert!(e.to_string().contains("external"), "{e}"),
        other => panic!("an upload must not read files: {other:?}"),
    }
    let escape = gltf_json(r#"{"byteLength": 140, "uri": "../quad.bin"}"#, SCALED_NODES);
    std::fs::write(&path, &escape).unwrap();
    assert!(matches!(mesh::load(&path, &opts()), Err(MeshError::Unsupported { .. })));
    // Extension decides for load(): OBJ written to a .obj path.
    let obj = dir.path().join("t.obj");
    std::fs::write(&obj, OBJ_TETRA).unwrap();
    assert_eq!(mesh::load(&obj, &opts()).unwrap().1.format, Some(Format::Obj));
    assert!(matches!(mesh::load(&dir.path().join("missing.ply"), &opts()), Err(MeshError::Io { .. })));
}

// ---------------------------------------------------------------- bad input

fn expect_err(bytes: &[u8], format: Format, o: &ImportOptions) -> MeshError {
    match mesh::from_bytes(bytes, format, o) {
        Ok((m, _)) => panic!("expected an error, got a mesh of {} triangles", m.triangles.len()),
        Err(e) => e,
    }
}

#[test]
fn bad_files_are_refused_with_the_right_error() {
    let e = expect_err(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", Format::Obj, &opts());
    assert!(matches!(e, MeshError::IndexOutOfRange { index: 9, vertex_count: 3, .. }), "{e:?}");
    assert!(e.to_string().contains("line 4"), "{e}");

    let e = expect_err(b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", Format::Obj, &opts());
    assert!(matches!(e, MeshError::NonFinite { vertex: 1, attribute: "position", .. }), "{e:?}");
    assert!(e.to_string().contains("NaN"), "{e}");

    let e = expect_err(b"# nothing but points\nv 0 0 0\nv 1 0 0\n", Format::Obj, &opts());
    assert!(matches!(e, MeshError::NoTriangles { .. }), "{e:?}");

    let garbage: Vec<u8> = (0..4096u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    assert_eq!(Format::sniff(&garbage), Format::Obj);
    let e = expect_err(&garbage, Format::sniff(&garbage), &opts());
    assert!(matches!(e, MeshError::Malformed { .. }), "{e:?}");
    assert!(e.to_string().contains("UTF-8"), "{e}");

    let e = expect_err(b"glTF\x02\x00\x00\x00\xff\xff\x00\x00rest", Format::Gltf, &opts());
    assert!(matches!(e, MeshError::Truncated { .. }), "{e:?}");
    let e = expect_err(b"{\"asset\": {\"version\": \"2.0\"}, \"nodes\": [", Format::Gltf, &opts());
    assert!(matches!(e, MeshError::Truncated { .. } | MeshError::Malformed { .. }), "{e:?}");
    let e =
        expect_err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n", Format::Ply, &opts());
    assert!(matches!(e, MeshError::Unsupported { .. } | MeshError::NoTriangles { .. }), "{e:?}");

    let small = ImportOptions { max_vertices: 3, ..opts() };
    let e = expect_err(OBJ_QUAD.as_bytes(), Format::Obj, &small);
    assert!(matches!(e, MeshError::TooLarge { what: "vertices", count: 4, limit: 3, .. }), "{e:?}");
    let header_only = "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n\
                       property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
    let e = expect_err(header_only.as_bytes(), Format::Ply, &opts());
    assert!(matches!(e, MeshError::TooLarge { what: "vertices", .. }), "{e:?}");

    let huge = ImportOptions { scale: 1e9, ..opts() };
    let e = expect_err(OBJ_TETRA.as_bytes(), Format::Obj, &huge);
    assert!(matches!(e, MeshError::BadExtent { .. }), "{e:?}");
    let tiny = ImportOptions { scale: 1e-7, ..opts() };
    assert!(matches!(expect_err(OBJ_TETRA.as_bytes(), Format::Obj, &tiny), MeshError::BadExtent { .. }));
    let bad_scale = ImportOptions { scale: -1.0, ..opts() };
    assert!(matches!(expect_err(OBJ_TETRA.as_bytes(), Format::Obj, &bad_scale), MeshError::InvalidOption { .. }));
}

thread_local! {
    static PANICS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

#[test]
fn hostile_bytes_never_panic() {
    // Every prefix, and thousands of corruptions, of each valid file: the importer
    // must answer (Ok or Err). It catches a third-party parser's panic as a last
    // resort; a hook counts panics on this thread, so even a caught one fails the test.
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        PANICS.with(|p| p.set(p.get() + 1));
        previous(info);
    }));
    let gltf = gltf_json(
        &format!(r#"{{"byteLength": 140, "uri": "data:application/octet-stream;base64,{}"}}"#, base64(&gltf_buffer())),
        SCALED_NODES,
    );
    let files: Vec<(Vec<u8>, Format)> = vec![
        (OBJ_QUAD.as_bytes().to_vec(), Format::Obj),
        (ascii_ply().into_bytes(), Format::Ply),
        (binary_ply(), Format::Ply),
        (gltf.into_bytes(), Format::Gltf),
        (glb(&gltf_json(r#"{"byteLength": 140}"#, SCALED_NODES), &gltf_buffer()), Format::Gltf),
    ];
    let mut state = 0x1234_5678_u64;
    let mut next = move || {
        state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        state >> 24
    };
    let interesting: &[&[u8]] =
        &[b"0", b"-1", b"4294967295", b"99999999999", b"nan", b"1e39", b"\xff", b"[", b"}", b"\n", b" ", b"/"];
    let (mut answered, mut ok) = (0usize, 0usize);
    for (bytes, format) in &files {
        for cut in 0..bytes.len() {
            let _ = mesh::from_bytes(&bytes[..cut], *format, &opts());
            answered += 1;
        }
        for round in 0..2000 {
            let mut b = bytes.clone();
            for _ in 0..1 + round % 3 {
                let at = next() as usize % b.len();
                if round % 2 == 0 {
                    b[at] = next() as u8;
                } else {
                    let word = interesting[next() as usize % interesting.len()];
                    let end = (at + 1 + next() as usize % 4).min(b.len());
                    b.splice(at..end, word.iter().copied());
                }
            }
            ok += mesh::from_bytes(&b, *format, &opts()).is_ok() as usize;
            let _ = mesh::from_bytes(&b, Format::sniff(&b), &opts());
            answered += 2;
        }
    }
    eprintln!("hostile bytes: {answered} imports, {ok} corrupted files still read");
    assert!(answered > 20_000 && ok > 200, "the corruptions must not all be trivially refused");
    assert_eq!(PANICS.with(|p| p.get()), 0, "a reader panicked on hostile bytes (caught, but it must not happen)");
}

#[test]
fn degenerate_triangles_are_dropped_and_counted() {
    let obj = "v 0 0 0\nv 10 0 0\nv 0 10 0\nv 5 0 0\nf 1 2 3\nf 1 1 2\nf 1 4 2\n";
    let (m, r) = read(obj.as_bytes(), Format::Obj);
    assert_eq!(r.degenerate_triangles, 2, "repeated index and collinear");
    assert_eq!(m.triangles.len(), 1);
    assert_eq!(r.unreferenced_vertices, 1, "vertex 4 is only used by a dropped triangle");
    assert!(r.warnings.iter().any(|w| w.contains("degenerate")));
    let only_bad = "v 0 0 0\nv 10 0 0\nv 5 0 0\nf 1 2 3\n";
    let e = expect_err(only_bad.as_bytes(), Format::Obj, &opts());
    assert!(matches!(e, MeshError::NoTriangles { .. }) && e.to_string().contains("degenerate"), "{e}");
}

// ---------------------------------------------------------------- frames and uv_mm

#[test]
fn tangent_frame_on_flat_patches() {
    // A 2 x 2 grid in the XY plane facing +Z, u = x (or -x, mirrored), v = y.
    for sign in [1.0f32, -1.0] {
        let mut obj = String::new();
        for j in 0..3 {
            for i in 0..3 {
                obj += &format!("v {i} {j} 0\nvt {} {j}\n", sign * i as f32);
            }
        }
        for j in 0..2 {
            for i in 0..2 {
                let a = j * 3 + i + 1;
                obj += &format!("f {a}/{a} {b}/{b} {c}/{c} {d}/{d}\n", b = a + 1, c = a + 4, d = a + 3);
            }
        }
        let (m, r) = read(obj.as_bytes(), Format::Obj);
        assert_eq!(r.mirrored_triangles, if sign < 0.0 { 8 } else { 0 });
        for i in 0..m.positions.len() {
            let t = m.tangents[i];
            assert!(close(m.normals[i], Vec3::Z, 1e-6));
            assert!(close(t.truncate(), Vec3::X * sign, 1e-5), "sign {sign}: tangent {t:?} should be +u");
            assert_eq!(t.w, sign, "w is the mirror sign");
            assert!(close(m.bitangent(i), Vec3::Y, 1e-5), "bitangent {:?} should be +v = +y", m.bitangent(i));
        }
    }
}

#[test]
fn slab_is_isometric_exactly() {
    let (m, r) = Builtin::Slab.mesh_with_report();
    assert_eq!(r.uv_source, UvSource::Millimetres);
    assert_eq!((r.stretch.min, r.stretch.max, r.stretch.rms_deviation), (1.0, 1.0, 0.0));
    assert_eq!(m.uv_stretch(), r.stretch);
    for i in 0..m.positions.len() {
        let p = m.positions[i];
        assert_eq!(p.y, 0.0);
        assert_eq!(m.uv_mm[i], Vec2::new(p.x, -p.z));
        assert_eq!(m.normals[i], Vec3::Y);
        assert!(close(m.tangents[i].truncate(), Vec3::X, 1e-6) && m.tangents[i].w == 1.0);
        assert!(close(m.bitangent(i), -Vec3::Z, 1e-6));
    }
    let (lo, hi) = m.bounds_mm();
    assert_eq!((lo, hi), (Vec3::new(-10.0, 0.0, -10.0), Vec3::new(10.0, 0.0, 10.0)));
    assert!((r.area_mm2 - 400.0).abs() < 1e-9);
    assert_eq!(r.topology.boundary_edges, 4 * 16, "an open patch: its rim");
    m.validate().unwrap();
}

#[test]
fn sphere_stretch_is_reported() {
    let (m, r) = Builtin::Sphere.mesh_with_report();
    // Latitude-longitude map, one scale s^2 ~ 4 pi r^2: ratio 2 / (pi sin theta),
    // smallest (2/pi) on the equator, large near the poles. 3 %: the pole bands are
    // triangles, so the map covers 1 - 1/64 of the UV square and s^2 is 1.5 % larger.
    assert!((r.stretch.min - 2.0 / PI).abs() < 0.03 * 2.0 / PI, "min stretch {}", r.stretch.min);
    assert!(r.stretch.max > 10.0, "max stretch {}", r.stretch.max);
    assert!(r.stretch.rms_deviation > 0.2, "rms {}", r.stretch.rms_deviation);
    // The one scale makes the map isometric on average: total UV area = total area.
    let (area, uv_area) = mesh::uv::areas(&m.positions, &m.uv_mm, &m.triangles);
    assert!((uv_area / area - 1.0).abs() < 1e-6, "uv area {uv_area} vs area {area}");
    assert!((r.uv_scale - (4.0 * PI).sqrt() * 20.0).abs() < 0.01 * r.uv_scale, "uv scale {}", r.uv_scale);
    assert_eq!(r.mirrored_triangles, 0);
}

#[test]
fn auto_charts_on_a_mesh_without_uvs() {
    let (m, r) = Builtin::Shape.mesh_with_report();
    assert_eq!(r.uv_source, UvSource::Auto);
    assert_eq!(r.normals, NormalSource::Computed);
    assert!(r.seam_vertices > 0);
    assert_eq!(m.positions.len(), r.file_vertices + r.seam_vertices + r.tangent_split_vertices);
    assert!(m.uv_mm.iter().all(|u| u.is_finite()));
    // Each triangle's UV area is its own projected area |n_a| A, computed here from the
    // geometry alone; the sum over triangles is the total UV area (nothing counted twice).
    let mut projected = 0.0;
    let mut uv_total = 0.0;
    for t in &m.triangles {
        let c = cross(&m, *t);
        projected += 0.5 * c.abs().max_element();
        let u = t.map(|i| m.uv_mm[i as usize].as_dvec2());
        let signed = 0.5 * (u[1] - u[0]).perp_dot(u[2] - u[0]);
        assert!(signed > 0.0, "every chart is orientation preserving");
        uv_total += signed;
    }
    assert!((uv_total / projected - 1.0).abs() < 1e-5, "uv area {uv_total} vs projected {projected}");
    // Chart stretch |n_a| lies in [1/sqrt 3, 1].
    assert!(r.stretch.min >= 1.0 / 3f64.sqrt() - 1e-6 && r.stretch.max <= 1.0 + 1e-6, "{:?}", r.stretch);
    // Split vertices: same position, same normal; the geometry has no cracks.
    let mut by_pos: HashMap<[u32; 3], usize> = HashMap::new();
    let mut splits = 0;
    for (i, p) in m.positions.iter().enumerate() {
        let key = p.to_array().map(f32::to_bits);
        match by_pos.get(&key) {
            Some(&first) => {
                splits += 1;
                assert_eq!(m.normals[i], m.normals[first], "split vertex {i} keeps the normal of {first}");
            }
            None => {
                by_pos.insert(key, i);
            }
        }
    }
    assert_eq!(splits, r.seam_vertices + r.tangent_split_vertices);
    assert_watertight(&m, "shape");
    // Each vertex's uv_mm is the projection of its chart (the chart of every triangle using it).
    for t in &m.triangles {
        let chart = Chart::of_normal(cross(&m, *t));
        for &i in t {
            assert_eq!(m.uv_mm[i as usize], chart.project(m.positions[i as usize]));
        }
    }
    eprintln!("shape: {} vertices ({} seam copies), stretch {:?}", m.positions.len(), r.seam_vertices, r.stretch);
}

#[test]
fn uv_mode_auto_ignores_file_uvs() {
    let o = ImportOptions { uv: UvMode::Auto, ..opts() };
    let (m, r) = mesh::from_bytes(OBJ_QUAD.as_bytes(), Format::Obj, &o).unwrap();
    assert_eq!(r.uv_source, UvSource::Auto);
    // The quad faces +Z: chart +Z, uv_mm = (x, y).
    for i in 0..m.positions.len() {
        assert_eq!(m.uv_mm[i], Vec2::new(m.positions[i].x, m.positions[i].y));
    }
}

// ---------------------------------------------------------------- built-ins

#[test]
fn builtins_are_watertight_outward_and_sized() {
    let (sphere, _) = Builtin::Sphere.mesh_with_report();
    let v = sphere.signed_volume_mm3();
    let exact = 4.0 / 3.0 * PI * 20f64.powi(3);
    // Inscribed polyhedron of 64 x 128 segments: about 0.2 % less than the sphere.
    assert!(v < exact && v > 0.99 * exact, "sphere volume {v}, analytic {exact}");
    assert_watertight(&sphere, "sphere");
    assert_normals_agree(&sphere, "sphere");

    let (torus, r) = Builtin::Torus.mesh_with_report();
    let n = torus.positions.len();
    assert!((9_500..=10_500).contains(&n), "torus has {n} vertices");
    assert_eq!(r.file_vertices, 161 * 63);
    let v = torus.signed_volume_mm3();
    let exact = 2.0 * PI * PI * 20.0 * 8.0 * 8.0;
    assert!(v < exact && v > 0.99 * exact, "torus volume {v}, analytic {exact}");
    assert!(r.stretch.min < 0.8 && r.stretch.max > 1.2, "torus map is stretched: {:?}", r.stretch);
    assert_watertight(&torus, "torus");
    assert_normals_agree(&torus, "torus");

    let (shape, r) = Builtin::Shape.mesh_with_report();
    let n = shape.positions.len();
    assert!((30_000..=40_000).contains(&n), "shape has {n} vertices");
    let (lo, hi) = shape.bounds_mm();
    assert!(((hi - lo).max_element() - 50.0).abs() < 1e-3, "shape is {:?} mm across", hi - lo);
    let centre = ((lo + hi) * 0.5).as_dvec3();
    let radii: Vec<f64> = shape.positions.iter().map(|p| p.as_dvec3().distance(centre)).collect();
    let (rmin, rmax) = radii.iter().fold((f64::MAX, 0.0f64), |(a, b), &r| (a.min(r), b.max(r)));
    let v = shape.signed_volume_mm3();
    let (vmin, vmax) = (4.0 / 3.0 * PI * rmin.powi(3), 4.0 / 3.0 * PI * rmax.powi(3));
    assert!(v > vmin && v < vmax, "shape volume {v} outside the ball bounds [{vmin}, {vmax}]");
    assert!(rmax / rmin > 1.2, "the shape is not a sphere: radii {rmin}..{rmax}");
    assert_watertight(&shape, "shape");
    assert_normals_agree(&shape, "shape");
    assert_eq!(r.degenerate_triangles, 0);

    for b in Builtin::ALL {
        let m = mesh::builtin(b);
        m.validate().unwrap();
        assert_eq!(Builtin::from_name(b.name()), Some(b));
    }
    let builtin_json: Builtin = serde_json::from_str("\"torus\"").unwrap();
    assert_eq!(builtin_json, Builtin::Torus);
}

/// One triangle repeated 192 000 times, as its own three vertices each time
/// (an attack on MikkTSpace's neighbour search, which is quadratic in the
/// corners at one welded vertex: 16 000 copies took 4.8 s with it, and an
/// outside check's 192 000 timed out at 120 s). The import takes the linear
/// tangent path, says so, and gives
/// the tangent a single copy gets.
#[test]
fn repeated_triangles_import_in_linear_time() {
    let copies = 192_000;
    let mut obj = String::with_capacity(copies * 40);
    for _ in 0..copies {
        obj.push_str("v 0 0 0\nv 10 0 0\nv 0 10 0\nvt 0 0\nvt 1 0\nvt 0 1\n");
    }
    for i in 0..copies {
        let (a, b, c) = (3 * i + 1, 3 * i + 2, 3 * i + 3);
        obj.push_str(&format!("f {a}/{a} {b}/{b} {c}/{c}\n"));
    }
    let t = std::time::Instant::now();
    let (m, r) = mesh::from_bytes(obj.as_bytes(), Format::Obj, &opts()).unwrap();
    eprintln!("{copies} repeated triangles imported in {:.2} s", t.elapsed().as_secs_f64());
    assert_eq!(m.triangles.len(), copies);
    assert!(
        r.warnings.iter().any(|w| w.contains("UV gradients instead of MikkTSpace")),
        "the report says which tangents: {:?}",
        r.warnings
    );
    let one = "v 0 0 0\nv 10 0 0\nv 0 10 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n";
    let (single, rs) = mesh::from_bytes(one.as_bytes(), Format::Obj, &opts()).unwrap();
    assert!(rs.warnings.iter().all(|w| !w.contains("MikkTSpace")), "{:?}", rs.warnings);
    for (a, b) in m.tangents.iter().zip(single.tangents.iter().cycle()) {
        assert!((*a - *b).length() < 1e-5, "{a:?} against one copy's {b:?}");
    }
}
