//! Every upload format the API promises is accepted, stored once and
//! described correctly: volumes in our format and as Mitsuba `.vol` grids,
//! meshes as PLY, glTF (JSON with an embedded buffer) and GLB, environments
//! as EXR and Radiance `.hdr`. The same octahedron goes in as every mesh
//! format, so each must report 8 triangles, a closed surface and the
//! octahedron's area (glTF in metres, the others in mm); the same bytes
//! twice give the same id (201, then 200).

mod service_common;

use serde_json::{Value, json};
use service_common::*;

/// The octahedron of radius `r`: 6 vertices, 8 outward triangles.
fn octahedron(r: f32) -> (Vec<[f32; 3]>, Vec<[u16; 3]>) {
    let p = vec![[r, 0., 0.], [-r, 0., 0.], [0., r, 0.], [0., -r, 0.], [0., 0., r], [0., 0., -r]];
    let t = vec![[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]];
    (p, t)
}

fn ply_ascii() -> Vec<u8> {
    let (p, t) = octahedron(3.0);
    let mut s = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        p.len(),
        t.len()
    );
    for v in &p {
        s += &format!("{} {} {}\n", v[0], v[1], v[2]);
    }
    for f in &t {
        s += &format!("3 {} {} {}\n", f[0], f[1], f[2]);
    }
    s.into_bytes()
}

/// The binary buffer (positions, then u16 indices padded to 4) and the glTF JSON that describes it.
fn gltf_parts(uri: Option<String>) -> (Value, Vec<u8>) {
    let (p, t) = octahedron(3.0);
    let mut bin: Vec<u8> = p.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
    let pos_len = bin.len();
    bin.extend(t.iter().flatten().flat_map(|i| i.to_le_bytes()));
    let idx_len = bin.len() - pos_len;
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let mut buffer = json!({"byteLength": bin.len()});
    if let Some(u) = uri {
        buffer["uri"] = json!(u);
    }
    let doc = json!({
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "buffers": [buffer],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": pos_len, "target": 34962},
            {"buffer": 0, "byteOffset": pos_len, "byteLength": idx_len, "target": 34963}
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 6, "type": "VEC3",
             "min": [-3.0, -3.0, -3.0], "max": [3.0, 3.0, 3.0]},
            {"bufferView": 1, "componentType": 5123, "count": 24, "type": "SCALAR"}
        ]
    });
    (doc, bin)
}

/// Standard base64 (RFC 4648, padded), for the glTF data URI.
fn base64(b: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in b.chunks(3) {
        let n = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
        for i in 0..4 {
            if i <= c.len() {
                s.push(A[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

fn gltf_json() -> Vec<u8> {
    let (_, bin) = gltf_parts(None);
    let (doc, _) = gltf_parts(Some(format!("data:application/octet-stream;base64,{}", base64(&bin))));
    serde_json::to_vec(&doc).unwrap()
}

fn glb() -> Vec<u8> {
    let (doc, bin) = gltf_parts(None);
    let mut js = serde_json::to_vec(&doc).unwrap();
    while js.len() % 4 != 0 {
        js.push(b' ');
    }
    let total = 12 + 8 + js.len() + 8 + bin.len();
    let mut out = b"glTF".to_vec();
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((js.len() as u32).to_le_bytes());
    out.extend(b"JSON");
    out.extend(js);
    out.extend((bin.len() as u32).to_le_bytes());
    out.extend(b"BIN\0");
    out.extend(bin);
    out
}

/// POSTs raw bytes; returns status and the JSON body.
async fn post_bytes(srv: &Server, path: &str, ct: &str, body: Vec<u8>) -> (u16, Value) {
    let r = srv.http.post(srv.url(path)).header("content-type", ct).body(body).send().await.unwrap();
    let st = r.status().as_u16();
    (st, r.json().await.unwrap_or(Value::Null))
}

/// Uploads `body` twice: 201 then 200 with the same id. Returns the first answer.
async fn twice(srv: &Server, path: &str, ct: &str, body: Vec<u8>) -> Value {
    let (st, a) = post_bytes(srv, path, ct, body.clone()).await;
    assert_eq!(st, 201, "{path} ({ct}): {a}");
    let (st, b) = post_bytes(srv, path, ct, body).await;
    assert_eq!(st, 200, "{path} ({ct}) again: {b}");
    assert_eq!(a["id"], b["id"], "the same bytes are one asset");
    a
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_upload_format_is_accepted_and_stored_once() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;

    // Meshes: one octahedron in every format.
    let cases: [(&str, &str, Vec<u8>); 3] = [
        ("ply", "model/ply", ply_ascii()),
        ("gltf", "model/gltf+json", gltf_json()),
        ("glb", "model/gltf-binary", glb()),
    ];
    for (name, ct, body) in cases {
        let m = twice(&srv, &format!("/v1/meshes?name={name}"), ct, body).await;
        assert_eq!(m["kind"], "mesh", "{name}: {m}");
        // glTF lengths are metres (scaled to mm) and a glTF file without
        // normals gets flat ones (the spec's rule), so 3 vertices per triangle.
        let (verts, scale) = if name == "ply" { (6, 1.0) } else { (24, 1e6) };
        assert_eq!(m["parameters"]["report"]["file_vertices"], verts, "{name}: {m}");
        let area = m["parameters"]["report"]["area_mm2"].as_f64().unwrap();
        let exact = 8.0 * 3f64.sqrt() / 4.0 * 18.0; // 8 equilateral faces of side 3 sqrt 2
        assert!((area / scale / exact - 1.0).abs() < 1e-5, "{name}: area {area} mm^2, expected {}", exact * scale);
        assert_eq!(m["parameters"]["report"]["topology"]["boundary_edges"], 0, "{name}: closed, {m}");
        assert_eq!(m["parameters"]["triangles"], 8, "{name}: {m}");
    }
    // The GLB again without a media type: recognised by its magic, the same asset.
    let (st, m) = post_bytes(&srv, "/v1/meshes", "application/octet-stream", glb()).await;
    assert_eq!(st, 200, "the GLB bytes again, sniffed: {m}");
    let (_, list) = get_json(&srv.http, &srv.url("/v1/meshes")).await;
    assert_eq!(list["items"].as_array().unwrap().len(), 3, "PLY, glTF and GLB: three assets, {list}");

    // Volumes: our format and a Mitsuba grid.
    let spec: srtf::volume::presets::PresetSpec =
        serde_json::from_value(json!({"name": "jade", "seed": 3, "dims": [6, 6, 3]})).unwrap();
    let vol = srtf::volume::presets::build(&spec).unwrap();
    let v = twice(&srv, "/v1/volumes", "application/octet-stream", srtf::volume::format::encode(&vol, None)).await;
    assert_eq!(v["parameters"]["source"], "srtf", "{v}");
    assert_eq!(v["parameters"]["dims"], json!([6, 6, 3]));
    let grid = srtf::volume::mitsuba::Grid {
        res: [5, 4, 3],
        channels: 1,
        bbox_min: [0.0; 3],
        bbox_max: [0.5, 0.4, 0.3],
        data: (0..60).map(|i| 1.0 + (i % 7) as f32).collect(),
    };
    let v = twice(&srv, "/v1/volumes?albedo=0.8", "application/octet-stream", srtf::volume::mitsuba::write_grid(&grid))
        .await;
    assert_eq!(v["parameters"]["source"], "mitsuba", "{v}");
    assert_eq!(v["parameters"]["dims"], json!([5, 4, 3]));

    // Environments: EXR and Radiance HDR.
    let sky = srtf::envmap::synthetic_sky(
        16,
        8,
        srtf::envmap::SkyPatch { theta: 0.5, phi: 1.0, half_theta: 0.3, half_phi: 0.4, radiance: 4.0 },
    );
    let e =
        twice(&srv, "/v1/environments?name=sky", "image/x-exr", srtf::image_io::encode_exr(&sky, 0.0).unwrap()).await;
    assert_eq!(e["kind"], "environment", "{e}");
    let hdr = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/api/examples/sky.hdr")).unwrap();
    let e2 = twice(&srv, "/v1/environments?name=sky-hdr", "image/vnd.radiance", hdr).await;
    assert_ne!(e["id"], e2["id"]);
    srv.stop().await;
}

/// An upload whose request times out (503 `timeout`) stores nothing,
/// though its import runs on: a retry must not meet a copy the client was
/// told was not made.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_that_outlives_its_request_stores_nothing() {
    let obj = icosphere_obj(10.0, 6);
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| c.request_timeout = std::time::Duration::from_millis(20)).await;
    let r = srv
        .http
        .post(srv.url("/v1/meshes?format=obj"))
        .header("content-type", "model/obj")
        .body(obj.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "timeout", "{p}");
    // Long enough for the import to have finished in the background.
    tokio::time::sleep(std::time::Duration::from_secs(4)).await;
    let meshes = srv.service.state.store.assets(srtf::service::store::AssetKind::Mesh).unwrap();
    assert!(meshes.is_empty(), "nothing is stored: {meshes:?}");
    srv.stop().await;
    // The same upload within the time limit is stored: the mesh is sound.
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    let r = srv
        .http
        .post(srv.url("/v1/meshes?format=obj"))
        .header("content-type", "model/obj")
        .body(obj)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    srv.stop().await;
}
