//! The bad-input corpus: each request, its expected status and stable code
//! (and field where one is at fault). Every answer must be a problem
//! document; none may be a 5xx.

mod service_common;

use serde_json::{Value, json};
use service_common::*;

/// One bad request.
struct Case {
    name: &'static str,
    method: &'static str,
    path: String,
    content_type: Option<&'static str>,
    body: Vec<u8>,
    status: u16,
    code: &'static str,
    field: Option<&'static str>,
}

fn case(name: &'static str, method: &'static str, path: impl Into<String>, status: u16, code: &'static str) -> Case {
    Case { name, method, path: path.into(), content_type: None, body: vec![], status, code, field: None }
}

impl Case {
    fn json(mut self, v: &str) -> Case {
        self.content_type = Some("application/json");
        self.body = v.as_bytes().to_vec();
        self
    }
    fn bytes(mut self, ct: Option<&'static str>, b: Vec<u8>) -> Case {
        self.content_type = ct;
        self.body = b;
        self
    }
    fn field(mut self, f: &'static str) -> Case {
        self.field = Some(f);
        self
    }
}

fn srtf_volume() -> Vec<u8> {
    let spec: srtf::volume::presets::PresetSpec =
        serde_json::from_value(json!({"name": "jade", "seed": 1, "dims": [4, 4, 2]})).unwrap();
    let v = srtf::volume::presets::build(&spec).unwrap();
    srtf::volume::format::encode(&v, None)
}

fn mitsuba_grid() -> Vec<u8> {
    let g = srtf::volume::mitsuba::Grid {
        res: [4, 4, 2],
        channels: 1,
        bbox_min: [0.0; 3],
        bbox_max: [0.2, 0.2, 0.1],
        data: vec![2.0; 32],
    };
    srtf::volume::mitsuba::write_grid(&g)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_problem_documents() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.max_body_bytes = 1 << 20;
        c.max_voxels = 1 << 16;
    })
    .await;
    let http = &srv.http;
    // A valid volume, to reference from material requests.
    let (st, vol) = post_json(http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    assert_eq!(st, 201);
    let vid = vol["id"].as_str().unwrap().to_string();
    let zeros = "0".repeat(64);

    let vol_bytes = srtf_volume();
    let mut corrupt = vol_bytes.clone();
    let n = corrupt.len();
    corrupt[n / 2] ^= 0x40;
    let grid = mitsuba_grid();
    let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\x00\x00\x00\x00".to_vec();
    let obj = icosphere_obj(2.0, 0);
    let mut glb = b"glTF".to_vec();
    glb.extend_from_slice(&2u32.to_le_bytes());
    glb.extend_from_slice(&1000u32.to_le_bytes());
    let mut exr = srtf::service::render::encode_exr(&srtf::image_io::Image::filled(8, 4, [1.0; 3])).unwrap();
    exr.truncate(exr.len() / 2);

    let cases = vec![
        // Volumes.
        case("truncated srtf volume", "POST", "/v1/volumes", 422, "truncated")
            .bytes(Some("application/octet-stream"), vol_bytes[..vol_bytes.len() - 40].to_vec()),
        case("corrupt srtf volume", "POST", "/v1/volumes", 422, "checksum_mismatch").bytes(None, corrupt),
        case("truncated Mitsuba grid", "POST", "/v1/volumes", 422, "truncated").bytes(None, grid[..60].to_vec()),
        case("Mitsuba albedo out of range", "POST", "/v1/volumes?albedo=1.5", 422, "invalid_volume")
            .bytes(None, grid.clone()),
        case("Mitsuba albedo not a number", "POST", "/v1/volumes?albedo=x", 400, "invalid_parameter")
            .bytes(None, grid.clone())
            .field("albedo"),
        case("unknown bytes", "POST", "/v1/volumes", 422, "unrecognized_format").bytes(None, b"hello".to_vec()),
        case("huge preset", "POST", "/v1/volumes", 422, "too_large")
            .json(r#"{"preset":{"name":"jade","dims":[1024,1024,1024]}}"#)
            .field("dims"),
        case("NaN in JSON", "POST", "/v1/volumes", 400, "malformed_json")
            .json(r#"{"preset":{"name":"jade","voxel_size_mm":NaN}}"#),
        case("malformed JSON", "POST", "/v1/volumes", 400, "malformed_json").json(r#"{"preset": {"name": "jade""#),
        case("JSON not an object", "POST", "/v1/volumes", 422, "invalid_field").json("[1, 2]"),
        case("unknown preset", "POST", "/v1/volumes", 422, "invalid_field")
            .json(r#"{"preset":{"name":"granite"}}"#)
            .field("preset"),
        case("unknown top-level field", "POST", "/v1/volumes", 422, "unknown_field")
            .json(r#"{"preset":{"name":"jade"},"colour":1}"#)
            .field("colour"),
        case("wrong content type", "POST", "/v1/volumes", 415, "unsupported_media_type")
            .bytes(Some("text/html"), b"<p>".to_vec()),
        case("body over the limit", "POST", "/v1/volumes", 413, "payload_too_large").bytes(None, vec![0u8; 2 << 20]),
        // Meshes.
        case("truncated binary PLY", "POST", "/v1/meshes", 422, "truncated")
            .bytes(Some("application/octet-stream"), ply),
        case("truncated GLB", "POST", "/v1/meshes", 422, "truncated").bytes(Some("model/gltf-binary"), glb),
        case("OBJ with a NaN", "POST", "/v1/meshes", 422, "invalid_mesh")
            .bytes(Some("model/obj"), format!("v nan 0 0\n{obj}").into_bytes()),
        case("OBJ out-of-range index", "POST", "/v1/meshes", 422, "invalid_mesh")
            .bytes(Some("model/obj"), b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n".to_vec()),
        case("mesh scale NaN", "POST", "/v1/meshes?scale=NaN", 400, "invalid_parameter")
            .bytes(Some("model/obj"), obj.clone().into_bytes())
            .field("scale"),
        case("mesh as JSON content type", "POST", "/v1/meshes", 415, "unsupported_media_type").json("{}"),
        case("unknown mesh parameter", "POST", "/v1/meshes?units=m", 400, "unknown_parameter")
            .bytes(Some("model/obj"), obj.into_bytes())
            .field("units"),
        // Environments.
        case("not an environment", "POST", "/v1/environments", 422, "unrecognized_format")
            .bytes(None, b"GIF89a".to_vec()),
        case("truncated EXR", "POST", "/v1/environments", 422, "malformed_environment").bytes(Some("image/x-exr"), exr),
        // Materials and objects.
        case("material as text", "POST", "/v1/materials", 415, "unsupported_media_type")
            .bytes(Some("text/plain"), b"{}".to_vec()),
        case("material without volume", "POST", "/v1/materials", 422, "missing_field").json("{}").field("volume"),
        case("material of an unknown volume", "POST", "/v1/materials", 422, "unknown_reference")
            .json(&format!(r#"{{"volume":"{zeros}"}}"#))
            .field("volume"),
        case("material with negative photons", "POST", "/v1/materials", 422, "invalid_field")
            .json(&format!(r#"{{"volume":"{vid}","settings":{{"photons":-5}}}}"#))
            .field("settings"),
        case("material with a misspelt setting", "POST", "/v1/materials", 422, "invalid_field")
            .json(&format!(r#"{{"volume":"{vid}","settings":{{"photon":5}}}}"#))
            .field("settings"),
        case("material with absurd texels", "POST", "/v1/materials", 422, "invalid_settings")
            .json(&format!(r#"{{"volume":"{vid}","settings":{{"texels":[100000,1]}}}}"#))
            .field("settings"),
        case("material over the work limit", "POST", "/v1/materials", 422, "too_large")
            .json(&format!(r#"{{"volume":"{vid}","settings":{{"photons":100000000000}}}}"#))
            .field("settings"),
        case("object without mesh", "POST", "/v1/objects", 422, "missing_field")
            .json(&format!(r#"{{"material":"{zeros}"}}"#))
            .field("mesh"),
        case("object with unknown builtin", "POST", "/v1/objects", 422, "invalid_field")
            .json(&format!(r#"{{"builtin":"teapot","material":"{zeros}"}}"#))
            .field("builtin"),
        case("object of an unknown material", "POST", "/v1/objects", 422, "unknown_reference")
            .json(&format!(r#"{{"builtin":"torus","material":"{zeros}"}}"#))
            .field("material"),
        case("object with a volume as material", "POST", "/v1/objects", 422, "unknown_reference")
            .json(&format!(r#"{{"builtin":"torus","material":"{vid}"}}"#))
            .field("material"),
        // Unknown ids and routes.
        case("unknown job", "GET", format!("/v1/jobs/{zeros}"), 404, "not_found"),
        case("unknown job, not an id", "GET", "/v1/jobs/..%2F..%2Fetc", 404, "not_found"),
        case("cancel unknown job", "POST", format!("/v1/jobs/{zeros}/cancel"), 404, "not_found"),
        case("events of unknown job", "GET", format!("/v1/jobs/{zeros}/events"), 404, "not_found"),
        case("unknown volume", "GET", format!("/v1/volumes/{zeros}"), 404, "not_found"),
        case("a volume asked for as an object", "GET", format!("/v1/objects/{vid}"), 404, "not_found"),
        case("frame of an unknown object", "GET", format!("/v1/objects/{zeros}/frame"), 404, "not_found"),
        case("unknown route", "GET", "/v2/everything", 404, "not_found"),
        case("wrong method", "DELETE", "/v1/volumes", 405, "method_not_allowed"),
        case("unknown list parameter", "GET", "/v1/volumes?page=2", 400, "unknown_parameter").field("page"),
        // Frame parameters (checked before the object is looked up).
        case("frame width 0", "GET", format!("/v1/objects/{zeros}/frame?width=0"), 422, "out_of_range").field("width"),
        case("frame huge", "GET", format!("/v1/objects/{zeros}/frame?width=100000&height=100000"), 422, "too_large")
            .field("width"),
        case(
            "frame too many pixels",
            "GET",
            format!("/v1/objects/{zeros}/frame?width=2048&height=2048"),
            422,
            "too_large",
        )
        .field("width"),
        case(
            "frame width not a number",
            "GET",
            format!("/v1/objects/{zeros}/frame?width=abc"),
            400,
            "invalid_parameter",
        )
        .field("width"),
        case("frame NaN exposure", "GET", format!("/v1/objects/{zeros}/frame?exposure=NaN"), 400, "invalid_parameter")
            .field("exposure"),
        case("frame elevation 95", "GET", format!("/v1/objects/{zeros}/frame?elevation=95"), 400, "invalid_parameter")
            .field("elevation"),
        case("frame zero light", "GET", format!("/v1/objects/{zeros}/frame?light=0,0,0"), 400, "invalid_parameter")
            .field("light"),
        case(
            "frame light of two numbers",
            "GET",
            format!("/v1/objects/{zeros}/frame?light=1,2"),
            400,
            "invalid_parameter",
        )
        .field("light"),
        case("frame unknown format", "GET", format!("/v1/objects/{zeros}/frame?format=gif"), 400, "invalid_parameter")
            .field("format"),
        case("frame unknown parameter", "GET", format!("/v1/objects/{zeros}/frame?zoom=2"), 400, "unknown_parameter")
            .field("zoom"),
        case(
            "frame environment without env",
            "GET",
            format!("/v1/objects/{zeros}/frame?mode=environment"),
            400,
            "invalid_parameter",
        )
        .field("env"),
        case("frame unknown mode", "GET", format!("/v1/objects/{zeros}/frame?mode=xray"), 400, "invalid_parameter")
            .field("mode"),
        case(
            "frame bad percent-encoding",
            "GET",
            format!("/v1/objects/{zeros}/frame?width=%ZZ"),
            400,
            "invalid_parameter",
        )
        .field("width"),
    ];
    let mut failures = Vec::new();
    for c in &cases {
        let mut rb = http.request(c.method.parse().unwrap(), srv.url(&c.path));
        if let Some(ct) = c.content_type {
            rb = rb.header("content-type", ct);
        }
        let r = rb.body(c.body.clone()).send().await.unwrap();
        let st = r.status().as_u16();
        let ct = r.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
        // A refused body was not read to its end: the connection must not be
        // reused, or the next request on it fails (seen in CI as an
        // incomplete message on the case after this one).
        let closes = r.headers().get("connection").is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"close"));
        if st == 413 && !closes {
            failures.push(format!("{}: a 413 without `connection: close`", c.name));
        }
        let p: Value = r.json().await.unwrap_or(Value::Null);
        let ok = st == c.status
            && ct == "application/problem+json"
            && p["code"] == c.code
            && p["status"] == c.status
            && p["type"].is_string()
            && p["title"].is_string()
            && p["detail"].is_string()
            && c.field.is_none_or(|f| p["field"] == f);
        if !ok {
            failures.push(format!("{}: expected {} {} {:?}, got {st} {ct} {p}", c.name, c.status, c.code, c.field));
        }
    }
    assert!(failures.is_empty(), "{} of {} cases failed:\n{}", failures.len(), cases.len(), failures.join("\n"));
    // Nothing bad was stored.
    let (_, v) = get_json(http, &srv.url("/v1/volumes")).await;
    assert_eq!(v["items"].as_array().unwrap().len(), 1);
    let (_, j) = get_json(http, &srv.url("/v1/jobs")).await;
    assert_eq!(j["items"].as_array().unwrap().len(), 0);
    srv.stop().await;
}
