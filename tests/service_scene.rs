//! `POST /v1/objects/{id}/frame` with a scene document: the same frame as
//! the equivalent GET (same camera framing, lights, environment), and the
//! document's errors as 4xx problems naming the field.

mod service_common;

use serde_json::{Value, json};
use service_common::*;

async fn post(srv: &Server, obj: &str, doc: &Value, accept: &str) -> (u16, Vec<u8>) {
    let r = srv
        .http
        .post(srv.url(&format!("/v1/objects/{obj}/frame")))
        .header("accept", accept)
        .json(doc)
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.bytes().await.unwrap().to_vec())
}

async fn get(srv: &Server, path: &str) -> Vec<u8> {
    let r = srv.http.get(srv.url(path)).header("accept", "image/x-exr").send().await.unwrap();
    assert_eq!(r.status(), 200);
    r.bytes().await.unwrap().to_vec()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scene_documents_render_as_the_equivalent_query() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;

    // Local: an orthographic camera from +Z framed to the object = azimuth 0, elevation 0.
    let doc = json!({
        "version": 1,
        "lights": [{"type": "directional", "direction": [0.3, 0.8, 0.5], "irradiance": [2.0, 1.5, 1.0]}],
        "camera": {"type": "orthographic", "direction": [0.0, 0.0, 1.0]},
        "image": {"width": 64, "height": 48, "exposure": 0.5},
        "gpu": {"shadows": false}
    });
    let (st, body) = post(&srv, &obj, &doc, "image/x-exr").await;
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&body));
    let via_get =
        get(&srv, &format!("/v1/objects/{obj}/frame?width=64&height=48&azimuth=0&elevation=0&exposure=0.5&light=0.3,0.8,0.5,2,1.5,1&shadows=0")).await;
    let a = srtf::envmap::decode(&body, None).unwrap();
    let b = srtf::envmap::decode(&via_get, None).unwrap();
    assert!(a.data.iter().flatten().any(|v| *v > 0.01), "the object is lit");
    assert_eq!(a.data, b.data, "scene document and query give the same frame");

    // Environment mode, a stored environment by id, yaw and scale.
    let sky = srtf::image_io::Image::filled(16, 8, [0.5, 0.6, 0.9]);
    let r = srv
        .http
        .post(srv.url("/v1/environments"))
        .body(srtf::image_io::encode_exr(&sky, 0.0).unwrap())
        .send()
        .await
        .unwrap();
    let env: Value = r.json().await.unwrap();
    let env = env["id"].as_str().unwrap().to_string();
    // No `lights` at all: environment mode needs none, as the OpenAPI
    // document says.
    let doc = json!({
        "version": 1, "mode": "environment",
        "environment": {"id": env, "yaw_deg": 30.0, "scale": 2.0},
        "camera": {"type": "orthographic", "direction": [0.0, 0.0, 1.0]},
        "image": {"width": 64, "height": 48}
    });
    let (st, body) = post(&srv, &obj, &doc, "image/x-exr").await;
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&body));
    let a = srtf::envmap::decode(&body, None).unwrap();
    let b = srtf::envmap::decode(
        &get(&srv, &format!("/v1/objects/{obj}/frame?width=64&height=48&azimuth=0&elevation=0&env={env}&yaw=30")).await,
        None,
    )
    .unwrap();
    // Scale 2 doubles a linear frame.
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (x, y) in a.data.iter().flatten().zip(b.data.iter().flatten()) {
        num += (*x as f64 - 2.0 * *y as f64).powi(2);
        den += (2.0 * *y as f64).powi(2);
    }
    assert!(den > 0.0 && (num / den).sqrt() < 1e-5, "scale 2: rel RMS {}", (num / den).sqrt());

    // Errors: the field named, 4xx.
    let base = json!({"version": 1, "lights": [{"type": "directional", "direction": [0, 1, 0], "irradiance": [1, 1, 1]}],
        "camera": {"type": "orthographic", "direction": [0, 0, 1]}, "image": {"width": 32, "height": 32}});
    let with = |k: &str, v: Value| {
        let mut d = base.clone();
        d[k] = v;
        d
    };
    let without = |k: &str| {
        let mut d = base.clone();
        d.as_object_mut().unwrap().remove(k);
        d
    };
    let cases: Vec<(Value, u16, &str, Option<&str>)> = vec![
        (with("material", json!({"preset": {"name": "jade"}})), 422, "invalid_field", Some("material")),
        (with("object", json!({"type": "builtin", "shape": "torus"})), 422, "invalid_field", Some("object")),
        (without("image"), 422, "invalid_scene", Some("image")),
        (without("version"), 422, "invalid_scene", Some("version")),
        (without("lights"), 422, "invalid_scene", Some("lights")),
        (
            with("lights", json!([{"type": "directional", "direction": [0, 0, 0], "irradiance": [1, 1, 1]}])),
            422,
            "invalid_scene",
            Some("lights[0].direction"),
        ),
        (
            with("lights", json!([{"type": "diffuse_below", "radiance": [1, 1, 1]}])),
            422,
            "invalid_scene",
            Some("lights[0]"),
        ),
        (with("image", json!({"width": 4000, "height": 2})), 422, "too_large", Some("image.width")),
        (with("camera", json!({"type": "fisheye"})), 422, "invalid_scene", Some("camera")),
        (with("environment", json!({"file": "sky.hdr"})), 422, "invalid_field", Some("environment.file")),
        (
            {
                let mut d = with("environment", json!({"id": "0".repeat(64)}));
                d["mode"] = json!("environment");
                d
            },
            422,
            "unknown_reference",
            Some("environment.id"),
        ),
    ];
    for (doc, status, code, field) in cases {
        let (st, body) = post(&srv, &obj, &doc, "image/png").await;
        let p: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
        assert_eq!((st, p["code"].as_str()), (status, Some(code)), "{doc} -> {p}");
        assert_eq!(p["field"].as_str(), field, "{doc} -> {p}");
    }
    let r = srv
        .http
        .post(srv.url(&format!("/v1/objects/{obj}/frame")))
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let r = srv.http.post(srv.url(&format!("/v1/objects/{}/frame", "0".repeat(64)))).json(&base).send().await.unwrap();
    assert_eq!(r.status(), 404);
    srv.stop().await;
}

/// The service's frame of a scene document matches `srtf render` of the
/// same document on the same assets: the service's stored material and
/// object, given to the CLI as files. Both compress the material with the
/// default settings and render on the same device, so they must agree to
/// the renderer's own precision (1e-4 relative RMS; measured on llvmpipe:
/// bit-identical); any drift in framing, lights, exposure or compression between
/// the two paths shows up far above that.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_served_frame_matches_the_cli_render_of_the_same_scene() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    let (obj, mat, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let blob = |id: &str| dir.path().join("blobs").join(&id[..2]).join(id);
    let doc = json!({
        "version": 1,
        "lights": [{"type": "directional", "direction": [0.3, 0.8, 0.5], "irradiance": [2.0, 1.5, 1.0]}],
        "camera": {"type": "orthographic", "direction": [0.2, 0.1, 1.0]},
        "image": {"width": 72, "height": 56, "exposure": 0.5},
        "gpu": {"shadows": false}
    });
    let (st, body) = post(&srv, &obj, &doc, "image/x-exr").await;
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&body));
    let served = srtf::envmap::decode(&body, None).unwrap();

    let mut cli_doc = doc.clone();
    cli_doc["material"] = json!({"asset": blob(&mat)});
    cli_doc["core"] = json!({"measured": "marble"});
    cli_doc["object"] = json!({"type": "asset", "file": blob(&obj)});
    let scene = dir.path().join("scene.json");
    std::fs::write(&scene, serde_json::to_vec_pretty(&cli_doc).unwrap()).unwrap();
    let out = dir.path().join("cli.exr");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_srtf"))
        .args(["render", "--scene"])
        .arg(&scene)
        .arg("-o")
        .arg(&out)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(run.status.success(), "srtf render: {}", String::from_utf8_lossy(&run.stderr));
    let cli = srtf::image_io::read_exr(&out).unwrap();
    assert_eq!((cli.width, cli.height), (served.width, served.height));
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (a, b) in served.data.iter().flatten().zip(cli.data.iter().flatten()) {
        assert!(a.is_finite(), "served EXR values are finite");
        num += (*a as f64 - *b as f64).powi(2);
        den += (*b as f64).powi(2);
    }
    let rel = (num / den).sqrt();
    eprintln!("served vs CLI: relative RMS {rel:.2e} over {} pixels", served.data.len());
    assert!(den > 0.0 && rel < 1e-4, "served vs CLI: relative RMS {rel:.2e}");
    srv.stop().await;
}
