//! The guards: the bearer token on mutating calls, CORS for one origin,
//! and the request time limit.

mod service_common;

use std::time::Duration;

use serde_json::Value;
use service_common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn token_cors_and_time_limit() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.token = Some("s3cret".into());
        c.cors_origin = Some("https://app.example".into());
    })
    .await;
    let http = &srv.http;
    let vol = tiny_volume();
    // Mutating calls need the token.
    let r = http.post(srv.url("/v1/volumes")).json(&vol).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "unauthorized");
    let r = http.post(srv.url("/v1/volumes")).bearer_auth("wrong").json(&vol).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let r = http.post(srv.url("/v1/volumes")).bearer_auth("s3cret").json(&vol).send().await.unwrap();
    assert_eq!(r.status(), 201);
    // Reads do not.
    let (st, list) = get_json(http, &srv.url("/v1/volumes")).await;
    assert_eq!((st, list["items"].as_array().unwrap().len()), (200, 1));

    // CORS: the configured origin's preflight and responses; no header for another origin.
    let r = http
        .request(reqwest::Method::OPTIONS, srv.url("/v1/materials"))
        .header("origin", "https://app.example")
        .header("access-control-request-method", "POST")
        .header("access-control-request-headers", "authorization, content-type")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(r.headers()["access-control-allow-origin"], "https://app.example");
    assert!(r.headers()["access-control-allow-headers"].to_str().unwrap().contains("authorization"));
    let r = http.get(srv.url("/v1/volumes")).header("origin", "https://app.example").send().await.unwrap();
    assert_eq!(r.headers()["access-control-allow-origin"], "https://app.example");
    let r = http.get(srv.url("/v1/volumes")).header("origin", "https://evil.example").send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().get("access-control-allow-origin").is_none());
    let r = http
        .request(reqwest::Method::OPTIONS, srv.url("/v1/materials"))
        .header("origin", "https://evil.example")
        .header("access-control-request-method", "POST")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 405, "no preflight for another origin");
    srv.stop().await;

    // A time limit far shorter than any frame: the object is made by one
    // server, then a second one on the same data directory has a 2 ms limit.
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    srv.stop().await;
    let srv = Server::start(dir.path(), |c| c.request_timeout = Duration::from_millis(2)).await;
    // Decoding, uploading, rendering 2 Mpixels and encoding 24 MB of EXR take far longer than 2 ms.
    let url = srv.url(&format!("/v1/objects/{obj}/frame?width=2048&height=1024&format=exr"));
    let r = srv.http.get(url).send().await.unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.headers()["retry-after"], "1");
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "timeout", "{p}");
    srv.stop().await;
}
