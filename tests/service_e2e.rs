//! End to end through a real listener on port 0: upload a tiny volume and a
//! small mesh, create a material and an object, follow progress (SSE and
//! polling) to done, fetch PNG and EXR frames and check their content.

mod service_common;

use std::time::Duration;

use serde_json::json;
use service_common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_precompute_and_render() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| c.workers = 1).await;
    let http = &srv.http;

    // Volumes: the same preset twice is one asset (201, then 200).
    let (st, vol) = post_json(http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    assert_eq!(st, 201, "{vol}");
    assert_eq!(vol["kind"], "volume");
    assert_eq!(vol["parameters"]["dims"], json!([8, 8, 4]));
    let (st, again) = post_json(http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    assert_eq!(st, 200);
    assert_eq!(again["id"], vol["id"]);
    let vid = vol["id"].as_str().unwrap().to_string();

    // A mesh upload: a closed icosphere of radius 4 mm.
    let r = http
        .post(srv.url("/v1/meshes?name=ball"))
        .header("content-type", "model/obj")
        .body(icosphere_obj(4.0, 2))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let mesh: serde_json::Value = r.json().await.unwrap();
    assert_eq!(mesh["parameters"]["triangles"], 320);
    let mid = mesh["id"].as_str().unwrap().to_string();
    let (st, list) = get_json(http, &srv.url("/v1/meshes")).await;
    assert_eq!(st, 200);
    assert_eq!(list["items"].as_array().unwrap().len(), 1);

    // The material job, followed over Server-Sent Events.
    let body = json!({"volume": vid, "settings": tiny_settings()});
    let (st, sub) = post_json(http, &srv.url("/v1/materials"), &body).await;
    assert_eq!(st, 202, "{sub}");
    let jid = sub["job"]["id"].as_str().unwrap().to_string();
    assert_eq!(sub["job"]["kind"], "material");
    // No light group given: all the lights (light_n^2 = 16), not the
    // default grid's 81, which a 4 x 4 grid would refuse.
    assert_eq!(sub["job"]["inputs"]["settings"]["light_group"], 16, "{sub}");
    let mut resp = http.get(srv.url(&format!("/v1/jobs/{jid}/events"))).send().await.unwrap();
    assert_eq!(resp.status(), 200);
    assert!(resp.headers()["content-type"].to_str().unwrap().starts_with("text/event-stream"));
    let mut text = String::new();
    let sse = tokio::time::timeout(Duration::from_secs(60), async {
        while let Some(chunk) = resp.chunk().await.unwrap() {
            text.push_str(&String::from_utf8_lossy(&chunk));
            if text.contains("event: done") || text.contains("event: failed") {
                break;
            }
        }
    })
    .await;
    assert!(sse.is_ok(), "the event stream did not end: {text}");
    assert!(text.contains("event: done"), "{text}");
    let progress: Vec<f64> = text
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .filter_map(|d| serde_json::from_str::<serde_json::Value>(d).ok())
        .map(|v| v["progress"].as_f64().unwrap())
        .collect();
    assert!(progress.windows(2).all(|w| w[1] >= w[0]), "progress never goes back: {progress:?}");
    assert_eq!(*progress.last().unwrap(), 1.0);

    let (st, job) = get_json(http, &srv.url(&format!("/v1/jobs/{jid}"))).await;
    assert_eq!(st, 200);
    assert_eq!(job["state"], "done", "{job}");
    let mat = job["result"]["material"].as_str().unwrap().to_string();
    assert!(job["result"]["compressed"].is_string(), "the compressed material is stored too: {job}");
    let (st, m) = get_json(http, &srv.url(&format!("/v1/materials/{mat}"))).await;
    assert_eq!((st, m["kind"].as_str()), (200, Some("material")));

    // Submitting the same material again returns the existing asset, no new job.
    let (st, again) = post_json(http, &srv.url("/v1/materials"), &body).await;
    assert_eq!(st, 200, "{again}");
    assert_eq!(again["job"]["id"], jid.as_str());
    assert_eq!(again["result"]["material"]["id"], mat.as_str());
    let (_, jobs) = get_json(http, &srv.url("/v1/jobs")).await;
    assert_eq!(jobs["items"].as_array().unwrap().len(), 1);

    // The object job, followed by polling.
    let body = json!({"mesh": mid, "material": mat, "core": "marble"});
    let (st, sub) = post_json(http, &srv.url("/v1/objects"), &body).await;
    assert_eq!(st, 202, "{sub}");
    let oj = sub["job"]["id"].as_str().unwrap().to_string();
    let job = wait_job(http, &srv.base, &oj, Duration::from_secs(60)).await;
    assert_eq!(job["state"], "done", "{job}");
    let obj = job["result"]["object"].as_str().unwrap().to_string();
    let (st, o) = get_json(http, &srv.url(&format!("/v1/objects/{obj}"))).await;
    assert_eq!(st, 200);
    assert_eq!(o["name"], "ball");

    // A PNG frame: lit in the middle, black in the corners.
    let q = "width=48&height=40&azimuth=0&elevation=0&light=0,0,1,2";
    let url = srv.url(&format!("/v1/objects/{obj}/frame?{q}"));
    let r = http.get(&url).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/png");
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    let png = image::load_from_memory(&r.bytes().await.unwrap()).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (48, 40));
    let centre = png.get_pixel(24, 20).0;
    assert!(centre.iter().map(|&c| c as u32).sum::<u32>() > 60, "the object is lit: {centre:?}");
    for (x, y) in [(0, 0), (47, 0), (0, 39), (47, 39)] {
        assert_eq!(png.get_pixel(x, y).0, [0, 0, 0], "background at ({x}, {y})");
    }

    // The same parameters give the same ETag, and If-None-Match a 304.
    let r = http.get(&url).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(r.status(), 304);
    let r = http.get(format!("{url}&exposure=1")).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(r.status(), 200, "another exposure is another frame");
    assert_ne!(r.headers()["etag"].to_str().unwrap(), etag);

    // EXR by Accept: linear, finite, the same image the PNG tone-mapped.
    let r = http.get(&url).header("accept", "image/x-exr").send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/x-exr");
    let exr = srtf::envmap::decode(&r.bytes().await.unwrap(), None).unwrap();
    assert_eq!((exr.width, exr.height), (48, 40));
    assert!(exr.data.iter().flatten().all(|v| v.is_finite() && *v >= 0.0));
    assert_eq!(exr.get(0, 0), [0.0; 3]);
    let lin = exr.get(24, 20);
    assert!(lin.iter().all(|&v| v > 0.0), "{lin:?}");
    for c in 0..3 {
        assert_eq!(srtf::image_io::tone_map(lin[c], 0.0), centre[c], "PNG = tone-mapped EXR, channel {c}");
    }

    // Metrics saw the frames and the jobs.
    let m = http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(m.contains("srtf_frame_duration_seconds_count 3"), "{m}");
    assert!(m.contains("srtf_jobs_total{kind=\"material\",state=\"done\"} 1"), "{m}");
    assert!(m.contains("srtf_jobs_queued 0"));
    let (st, _) = get_json(http, &srv.url("/readyz")).await;
    assert_eq!(st, 200);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_and_queue_limits() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.workers = 1;
        c.queue_capacity = 1;
    })
    .await;
    let http = &srv.http;
    let (_, vol) = post_json(http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    let vid = vol["id"].as_str().unwrap();
    // A long job occupies the worker; the next fills the queue; the third is refused.
    let slow = json!({"texels": [8, 8], "view_n": 4, "light_n": 4, "photons": 200000, "batches": 400, "light_group": 2, "estimator": "photon"});
    let (st, a) = post_json(http, &srv.url("/v1/materials"), &json!({"volume": vid, "settings": slow})).await;
    assert_eq!(st, 202);
    let a = a["job"]["id"].as_str().unwrap().to_string();
    // Wait until it runs, so the queue is empty again.
    for _ in 0..100 {
        let (_, j) = get_json(http, &srv.url(&format!("/v1/jobs/{a}"))).await;
        if j["state"] == "running" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // The queued job names the photon estimator and no photons: it gets the
    // photon estimator's default (4000), not the gather's (16000), as
    // `srtf precompute` does.
    let mut sb = tiny_settings();
    sb.as_object_mut().unwrap().remove("photons");
    sb["estimator"] = json!("photon");
    let (st, b) = post_json(http, &srv.url("/v1/materials"), &json!({"volume": vid, "settings": sb})).await;
    assert_eq!(st, 202, "{b}");
    let photons = find(&b["job"]["inputs"], "photons");
    assert_eq!(photons, Some(json!(srtf::transport::default_photons(srtf::transport::Estimator::Photon))), "{b}");
    assert_ne!(photons, Some(json!(srtf::transport::Settings::default().photons)));
    let b = b["job"]["id"].as_str().unwrap().to_string();
    let mut s3 = tiny_settings();
    s3["seed"] = json!(2);
    let r = http.post(srv.url("/v1/materials")).json(&json!({"volume": vid, "settings": s3})).send().await.unwrap();
    assert_eq!(r.status(), 429);
    assert!(r.headers().contains_key("retry-after"));
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: serde_json::Value = r.json().await.unwrap();
    assert_eq!(p["code"], "queue_full");

    // Cancel the queued one at once, and the running one at its next check.
    let (st, j) = post_json(http, &srv.url(&format!("/v1/jobs/{b}/cancel")), &json!({})).await;
    assert_eq!((st, j["state"].as_str()), (200, Some("cancelled")), "{j}");
    let (st, _) = post_json(http, &srv.url(&format!("/v1/jobs/{a}/cancel")), &json!({})).await;
    assert_eq!(st, 200);
    let j = wait_job(http, &srv.base, &a, Duration::from_secs(30)).await;
    assert_eq!(j["state"], "cancelled", "{j}");
    assert!(j["progress"].as_f64().unwrap() < 1.0);
    let (st, p) = post_json(http, &srv.url(&format!("/v1/jobs/{a}/cancel")), &json!({})).await;
    assert_eq!((st, p["code"].as_str()), (409, Some("job_ended")));
    srv.stop().await;
}

/// The first value under key `k` anywhere in `v`.
fn find(v: &serde_json::Value, k: &str) -> Option<serde_json::Value> {
    match v {
        serde_json::Value::Object(m) => m.get(k).cloned().or_else(|| m.values().find_map(|x| find(x, k))),
        serde_json::Value::Array(a) => a.iter().find_map(|x| find(x, k)),
        _ => None,
    }
}

/// A job interrupted by a shutdown carries a note saying so; cancelled
/// after the restart, it ends with no error (the note is not why it ended).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_job_keeps_no_stale_error() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| c.workers = 1).await;
    let http = srv.http.clone();
    let (st, vol) = post_json(&http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    assert!(st == 201 || st == 200, "{vol}");
    let slow = json!({"volume": vol["id"], "settings": slow_settings(400_000)});
    let (st, sub) = post_json(&http, &srv.url("/v1/materials"), &slow).await;
    assert_eq!(st, 202, "{sub}");
    let id = sub["job"]["id"].as_str().unwrap().to_string();
    wait_running(&http, &srv.base, &id).await;
    srv.stop().await;
    let srv = Server::start(dir.path(), |c| c.workers = 1).await;
    let j = wait_running(&srv.http, &srv.base, &id).await;
    assert!(j["error"].as_str().is_some_and(|e| e.contains("interrupted")), "the note is there: {j}");
    let (st, _) = post_json(&srv.http, &srv.url(&format!("/v1/jobs/{id}/cancel")), &json!({})).await;
    assert_eq!(st, 200);
    let j = wait_job(&srv.http, &srv.base, &id, Duration::from_secs(30)).await;
    assert_eq!(j["state"], "cancelled", "{j}");
    assert!(j["error"].is_null(), "a cancelled job keeps no stale error: {j}");
    srv.stop().await;
}
