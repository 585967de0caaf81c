//! Damaged blobs: a same-size corruption is never "already stored"; the
//! scrub at start finds it and `/readyz` and the asset record say so; a
//! request that needs it answers 409 `checksum_mismatch`, not 500; the
//! original bytes again (an upload, or the job that made them) repair it,
//! and a damaged compressed material is made again from its material.

mod service_common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use service_common::{Server, get_json, icosphere_obj, post_json, slow_settings, tiny_object, wait_job, wait_running};
use srtf::service::RendererChoice;

fn blob(dir: &Path, id: &str) -> PathBuf {
    dir.join("blobs").join(&id[..2]).join(id)
}

/// Flips one byte in the middle of a blob: same size, different hash.
fn corrupt(dir: &Path, id: &str) {
    let p = blob(dir, id);
    let mut b = std::fs::read(&p).unwrap();
    let n = b.len() / 2;
    b[n] ^= 0x10;
    std::fs::write(&p, b).unwrap();
}

async fn start(dir: &Path) -> Server {
    Server::start(dir, |c| c.renderer = RendererChoice::Cpu).await
}

/// `/readyz` once the scrub at start has finished.
async fn scrubbed(srv: &Server) -> Value {
    let t0 = Instant::now();
    loop {
        let (st, r) = get_json(&srv.http, &srv.url("/readyz")).await;
        assert_eq!(st, 200, "{r}");
        if !r["scrub"].is_null() {
            return r;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the scrub did not finish: {r}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn damaged_ids(ready: &Value) -> Vec<String> {
    let mut v: Vec<String> =
        ready["damaged"].as_array().unwrap().iter().map(|d| d["id"].as_str().unwrap().to_string()).collect();
    v.sort();
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn damaged_blobs_are_reported_and_repaired() {
    let dir = tempfile::tempdir().unwrap();
    let srv = start(dir.path()).await;
    let http = srv.http.clone();

    // An upload over a same-size corruption of itself is written again,
    // not answered 200 "stored before".
    let obj_text = icosphere_obj(8.0, 1);
    let up = |body: String| {
        let (http, url) = (http.clone(), srv.url("/v1/meshes?format=obj&name=m"));
        async move { http.post(url).header("content-type", "model/obj").body(body).send().await.unwrap() }
    };
    let r = up(obj_text.clone()).await;
    assert_eq!(r.status(), 201);
    let mesh: Value = r.json().await.unwrap();
    let mesh_id = mesh["id"].as_str().unwrap().to_string();
    corrupt(dir.path(), &mesh_id);
    let r = up(obj_text.clone()).await;
    assert_eq!(r.status(), 201, "a damaged copy is not 'stored before'");
    assert_eq!(std::fs::read(blob(dir.path(), &mesh_id)).unwrap(), obj_text.as_bytes());
    let r = up(obj_text.clone()).await;
    assert_eq!(r.status(), 200, "now it is");

    let (object, material, compressed) = tiny_object(&srv, icosphere_obj(10.0, 2)).await;
    let frame_path = format!("/v1/objects/{object}/frame?width=24&height=24&light=0,0,1,2");
    assert_eq!(http.get(srv.url(&frame_path)).send().await.unwrap().status(), 200);
    let r = up(icosphere_obj(10.0, 2)).await;
    assert_eq!(r.status(), 200, "tiny_object uploaded this mesh");
    let m: Value = r.json().await.unwrap();
    let resubmit = json!({"mesh": m["id"], "material": material, "core": "marble"});
    srv.stop().await;

    // Corrupt the object and its compressed material while the service is
    // down: the scrub at start finds both.
    corrupt(dir.path(), &object);
    corrupt(dir.path(), &compressed);
    let srv = start(dir.path()).await;
    let frame = srv.url(&frame_path);
    let ready = scrubbed(&srv).await;
    let mut want = vec![object.clone(), compressed.clone()];
    want.sort();
    assert_eq!(damaged_ids(&ready), want, "{ready}");
    assert_eq!(ready["status"], "ready", "damage is reported, the service stays in the pool");
    let (_, rec) = get_json(&http, &srv.url(&format!("/v1/objects/{object}"))).await;
    assert!(rec["damaged"].as_str().is_some_and(|d| d.contains("do not hash")), "{rec}");

    // The frame needs the object: 409 with the documented code, not 500.
    let r = http.get(&frame).send().await.unwrap();
    assert_eq!(r.status(), 409);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "checksum_mismatch", "{p}");

    // The same object job again is not "done already": it runs and rewrites
    // the blob under the same id.
    let (st, sub) = post_json(&http, &srv.url("/v1/objects"), &resubmit).await;
    assert_eq!(st, 202, "a job whose result is damaged runs again: {sub}");
    let job = wait_job(&http, &srv.base, sub["job"]["id"].as_str().unwrap(), Duration::from_secs(60)).await;
    assert_eq!(job["result"]["object"], object.as_str(), "{job}");
    let (_, rec) = get_json(&http, &srv.url(&format!("/v1/objects/{object}"))).await;
    assert!(rec.get("damaged").is_none(), "{rec}");

    // The frame now loads the object; its compressed material is made
    // again from the material, which repairs that blob too.
    let r = http.get(&frame).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let (_, ready) = get_json(&http, &srv.url("/readyz")).await;
    assert!(damaged_ids(&ready).is_empty(), "{ready}");
    let (_, crec) = get_json(&http, &srv.url(&format!("/v1/compressed/{compressed}"))).await;
    assert!(crec.get("damaged").is_none(), "{crec}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_truncated_database_is_rebuilt_from_the_sidecars() {
    let dir = tempfile::tempdir().unwrap();
    let srv = start(dir.path()).await;
    let http = srv.http.clone();
    let (object, material, compressed) = tiny_object(&srv, icosphere_obj(10.0, 2)).await;
    let records = |srv: &Server| {
        let (http, urls) = (
            srv.http.clone(),
            [
                srv.url(&format!("/v1/objects/{object}")),
                srv.url(&format!("/v1/compressed/{compressed}")),
                srv.url("/v1/meshes"),
                srv.url(&format!("/v1/materials/{material}")),
                srv.url("/v1/volumes"),
            ],
        );
        async move {
            let mut out = Vec::new();
            for u in urls {
                let (st, v) = get_json(&http, &u).await;
                assert_eq!(st, 200, "{u}: {v}");
                out.push(v);
            }
            out
        }
    };
    let before = records(&srv).await;
    // An unfinished job: a material job of many short units (the photon
    // estimator, two lights a unit), stopped at once, between units.
    let vid = before[4]["items"][0]["id"].clone();
    let body = json!({"volume": vid, "settings": slow_settings(200_000)});
    let (st, sub) = post_json(&http, &srv.url("/v1/materials"), &body).await;
    assert_eq!(st, 202, "{sub}");
    let unfinished = sub["job"]["id"].as_str().unwrap().to_string();
    wait_running(&http, &srv.base, &unfinished).await;
    srv.stop().await;

    // Truncate the database to a third: the service must still start.
    let db = dir.path().join("meta.redb");
    let len = std::fs::metadata(&db).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&db).unwrap().set_len(len / 3).unwrap();

    let srv = start(dir.path()).await;
    let (_, ready) = get_json(&srv.http, &srv.url("/readyz")).await;
    assert!(ready["rebuilt"].as_str().is_some_and(|r| r.contains("sidecar")), "{ready}");
    let aside = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .any(|n| n.starts_with("meta.redb.damaged-"));
    assert!(aside, "the damaged database is kept aside");
    // Every record as it was: names, import options, links, creation times.
    let after = records(&srv).await;
    assert_eq!(after, before);
    let frame = srv.url(&format!("/v1/objects/{object}/frame?width=24&height=24&light=0,0,1,2"));
    assert_eq!(srv.http.get(&frame).send().await.unwrap().status(), 200);
    let (_, job) = get_json(&srv.http, &srv.url(&format!("/v1/jobs/{unfinished}"))).await;
    assert_eq!(job["state"], "failed", "{job}");
    assert!(job["error"].as_str().is_some_and(|e| e.contains("rebuilt")), "{job}");
    srv.stop().await;
}
