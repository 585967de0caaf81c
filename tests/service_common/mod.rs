//! Shared helpers of the service tests: an in-process server on port 0, a
//! small closed mesh, JSON and job helpers.
#![allow(dead_code)]

use std::time::{Duration, Instant};

use serde_json::{Value, json};
use srtf::service::{Config, Service};

/// A server on a real loopback listener, stopped on drop.
pub struct Server {
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    /// The client.
    pub http: reqwest::Client,
    /// The service behind it (its store, renderer and caches).
    pub service: Service,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl Server {
    /// Starts a service on `dir` with `tweak` applied to the default config.
    pub async fn start(dir: &std::path::Path, tweak: impl FnOnce(&mut Config)) -> Server {
        let mut cfg = Config::new(dir.to_path_buf());
        tweak(&mut cfg);
        let svc = Service::start(cfg).expect("service starts");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let service = svc.clone();
        let task = tokio::spawn(srtf::service::serve(listener, svc, async move {
            let _ = rx.await;
        }));
        Server { base, http: reqwest::Client::new(), service, stop: Some(tx), task: Some(task) }
    }

    /// The full URL of `path`.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Stops the server and waits for it.
    pub async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.task.take() {
            let _ = tokio::time::timeout(Duration::from_secs(30), t).await;
        }
    }
}

/// Whether the server renders on the GPU. Without one it panics under
/// `CI=true` (CI must never skip GPU tests silently) and elsewhere prints a
/// loud skip and returns false.
pub async fn on_gpu(srv: &Server, test: &str) -> bool {
    let (_, r) = get_json(&srv.http, &srv.url("/readyz")).await;
    if r["renderer"] == "gpu-1" {
        return true;
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{test}: CI=true and the service has no GPU renderer: {r}");
    }
    eprintln!("\n!!!!! SKIPPING GPU TEST {test}: the service renders on {} (no GPU adapter)\n", r["adapter"]);
    false
}

/// Uploads the tiny volume, precomputes its material and an object of
/// `mesh` (an OBJ text); returns the job's
/// result ids: (object, material, compressed material).
pub async fn tiny_object(srv: &Server, mesh: String) -> (String, String, String) {
    let http = &srv.http;
    let (st, vol) = post_json(http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    assert!(st == 201 || st == 200, "{vol}");
    let body = json!({"volume": vol["id"], "settings": tiny_settings()});
    let (st, sub) = post_json(http, &srv.url("/v1/materials"), &body).await;
    assert!(st == 202 || st == 200, "{sub}");
    let job = wait_job(http, &srv.base, sub["job"]["id"].as_str().unwrap(), Duration::from_secs(60)).await;
    assert_eq!(job["state"], "done", "{job}");
    let material = job["result"]["material"].as_str().unwrap().to_string();
    let compressed = job["result"]["compressed"].as_str().unwrap().to_string();
    let r = http.post(srv.url("/v1/meshes")).header("content-type", "model/obj").body(mesh).send().await.unwrap();
    assert!(r.status().is_success());
    let m: Value = r.json().await.unwrap();
    let body = json!({"mesh": m["id"], "material": material, "core": "marble"});
    let (st, sub) = post_json(http, &srv.url("/v1/objects"), &body).await;
    assert!(st == 202 || st == 200, "{sub}");
    let job = wait_job(http, &srv.base, sub["job"]["id"].as_str().unwrap(), Duration::from_secs(60)).await;
    assert_eq!(job["state"], "done", "{job}");
    (job["result"]["object"].as_str().unwrap().to_string(), material, compressed)
}

/// The value of the metric line starting with `name` (labels included).
pub async fn metric(srv: &Server, name: &str) -> Option<f64> {
    let m = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    m.lines().find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')).and_then(|v| v.trim().parse().ok()))
}

/// POSTs JSON; returns status and body.
pub async fn post_json(http: &reqwest::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = http.post(url).json(body).send().await.unwrap();
    let st = r.status().as_u16();
    (st, r.json().await.unwrap_or(Value::Null))
}

/// GETs JSON; returns status and body.
pub async fn get_json(http: &reqwest::Client, url: &str) -> (u16, Value) {
    let r = http.get(url).send().await.unwrap();
    let st = r.status().as_u16();
    (st, r.json().await.unwrap_or(Value::Null))
}

/// Polls a job until it is in a final state (panics after `limit`).
pub async fn wait_job(http: &reqwest::Client, base: &str, id: &str, limit: Duration) -> Value {
    let t0 = Instant::now();
    loop {
        let (st, j) = get_json(http, &format!("{base}/v1/jobs/{id}")).await;
        assert_eq!(st, 200, "{j}");
        if ["done", "failed", "cancelled"].contains(&j["state"].as_str().unwrap()) {
            return j;
        }
        assert!(t0.elapsed() < limit, "job {id} did not finish in {limit:?}: {j}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Material settings of a job slow enough to interrupt or to keep a worker
/// busy for a few seconds: the photon estimator, two lights a work unit
/// (so it checkpoints and stops between short units), `photons` per light
/// (distinct counts make distinct jobs).
pub fn slow_settings(photons: u64) -> Value {
    json!({"texels": [8, 8], "view_n": 4, "light_n": 4, "photons": photons, "batches": 4, "light_group": 2,
        "estimator": "photon"})
}

/// Polls job `id` until it is running; returns it (panics after 30 s).
pub async fn wait_running(http: &reqwest::Client, base: &str, id: &str) -> Value {
    let t0 = Instant::now();
    loop {
        let (_, j) = get_json(http, &format!("{base}/v1/jobs/{id}")).await;
        if j["state"] == "running" {
            return j;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "job {id} never ran: {j}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A tiny jade volume preset (8 x 8 x 4 voxels) as the upload JSON.
pub fn tiny_volume() -> Value {
    json!({"preset": {"name": "jade", "seed": 3, "dims": [8, 8, 4]}})
}

/// Material settings that finish in about a second on two cores.
pub fn tiny_settings() -> Value {
    json!({"texels": [8, 8], "view_n": 4, "light_n": 4, "photons": 400, "batches": 4})
}

/// A closed icosphere of `radius` mm, subdivided `levels` times, as OBJ text.
pub fn icosphere_obj(radius: f64, levels: usize) -> String {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v: Vec<[f64; 3]> = vec![
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ];
    let mut f: Vec<[usize; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..levels {
        let mut cache = std::collections::HashMap::new();
        let mut mid = |a: usize, b: usize, v: &mut Vec<[f64; 3]>| -> usize {
            *cache.entry((a.min(b), a.max(b))).or_insert_with(|| {
                v.push([0, 1, 2].map(|c| 0.5 * (v[a][c] + v[b][c])));
                v.len() - 1
            })
        };
        let mut nf = Vec::new();
        for [a, b, c] in f {
            let (ab, bc, ca) = (mid(a, b, &mut v), mid(b, c, &mut v), mid(c, a, &mut v));
            nf.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = nf;
    }
    let mut s = String::new();
    for p in &v {
        let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        s += &format!("v {} {} {}\n", radius * p[0] / l, radius * p[1] / l, radius * p[2] / l);
    }
    for [a, b, c] in &f {
        s += &format!("f {} {} {}\n", a + 1, b + 1, c + 1);
    }
    s
}

/// Uploads `img` as an EXR environment called `name`; returns its id (201 expected).
pub async fn upload_environment(srv: &Server, name: &str, img: &srtf::image_io::Image) -> String {
    let r = srv
        .http
        .post(srv.url(&format!("/v1/environments?name={name}")))
        .header("content-type", "image/x-exr")
        .body(srtf::image_io::encode_exr(img, 0.0).unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let env: Value = r.json().await.unwrap();
    env["id"].as_str().unwrap().to_string()
}
