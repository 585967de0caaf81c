//! Kill and restart: the real `srtf serve` binary is killed with SIGKILL in
//! the middle of a material job; after a restart on the same data
//! directory the completed assets are intact and the interrupted job is
//! re-queued, resumes from its checkpoints and finishes.

mod service_common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;
use service_common::*;

/// Checkpointed units under a job's checkpoint directory (one folder per computation key).
fn units(dir: &std::path::Path) -> usize {
    let Ok(d) = std::fs::read_dir(dir) else { return 0 };
    d.flatten().map(|e| std::fs::read_dir(e.path()).map(|d| d.count()).unwrap_or(0)).sum()
}

/// Starts `srtf serve` on port 0; returns the child and its base URL.
fn spawn(data: &std::path::Path) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_srtf"))
        .args(["serve", "--addr", "127.0.0.1:0", "--no-demo", "--data"])
        .arg(data)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("srtf serve starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let addr = line.split("http://").nth(1).and_then(|s| s.split_whitespace().next()).expect("the address is printed");
    (child, format!("http://{addr}"))
}

/// The settings of a job slow enough to interrupt: 9 work units (8 light
/// groups and the core pass).
fn slow_settings() -> serde_json::Value {
    json!({"texels": [8, 8], "view_n": 4, "light_n": 4, "photons": 3000, "batches": 4, "light_group": 2, "estimator": "photon"})
}

/// Submits the slow material job on volume `vid` and waits until it runs
/// with at least one checkpointed unit; returns its id and checkpoint folder.
async fn start_slow_job(
    http: &reqwest::Client,
    base: &str,
    data: &std::path::Path,
    vid: &str,
) -> (String, std::path::PathBuf) {
    let (st, sub) =
        post_json(http, &format!("{base}/v1/materials"), &json!({"volume": vid, "settings": slow_settings()})).await;
    assert_eq!(st, 202);
    let jid = sub["job"]["id"].as_str().unwrap().to_string();
    let ckpt = data.join("checkpoints").join(&jid);
    let t0 = Instant::now();
    loop {
        let (_, j) = get_json(http, &format!("{base}/v1/jobs/{jid}")).await;
        assert_ne!(j["state"], "done", "the slow job finished before it could be interrupted; make it slower");
        if j["state"] == "running" && units(&ckpt) >= 1 {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(40), "the slow job never got going: {j}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    (jid, ckpt)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_mid_job_and_restarted() {
    let dir = tempfile::tempdir().unwrap();
    let http = reqwest::Client::new();
    let (mut child, base) = spawn(dir.path());

    // A completed material first.
    let (st, vol) = post_json(&http, &format!("{base}/v1/volumes"), &tiny_volume()).await;
    assert_eq!(st, 201, "{vol}");
    let vid = vol["id"].as_str().unwrap().to_string();
    let (st, sub) =
        post_json(&http, &format!("{base}/v1/materials"), &json!({"volume": vid, "settings": tiny_settings()})).await;
    assert_eq!(st, 202);
    let done = wait_job(&http, &base, sub["job"]["id"].as_str().unwrap(), Duration::from_secs(60)).await;
    assert_eq!(done["state"], "done", "{done}");
    let mat = done["result"]["material"].as_str().unwrap().to_string();

    // A longer one, killed mid-way.
    let slow = slow_settings();
    let (jid, ckpt) = start_slow_job(&http, &base, dir.path(), &vid).await;
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let saved = units(&ckpt);
    assert!(saved >= 1, "finished units were checkpointed before the kill");

    // The completed material's blob is intact on disk (its checksum verifies).
    let blob = dir.path().join("blobs").join(&mat[..2]).join(&mat);
    let (_, _, id) = srtf::transport::material::Tables::decode(&std::fs::read(&blob).unwrap()).unwrap();
    assert_eq!(id, mat);

    let (mut child, base) = spawn(dir.path());
    let (st, m) = get_json(&http, &format!("{base}/v1/materials/{mat}")).await;
    assert_eq!((st, m["id"].as_str()), (200, Some(mat.as_str())));
    let (st, j) = get_json(&http, &format!("{base}/v1/jobs/{jid}")).await;
    assert_eq!(st, 200);
    assert!(["queued", "running"].contains(&j["state"].as_str().unwrap()), "re-queued after the restart: {j}");
    assert!(j["error"].as_str().unwrap_or("").contains("re-queued"), "the record says why: {j}");
    let j = wait_job(&http, &base, &jid, Duration::from_secs(90)).await;
    assert_eq!(j["state"], "done", "{j}");
    assert_eq!(j["attempts"], 2);
    assert!(!ckpt.exists(), "checkpoints are removed once the job is done");
    let new_mat = j["result"]["material"].as_str().unwrap();
    let (st, _) = get_json(&http, &format!("{base}/v1/materials/{new_mat}")).await;
    assert_eq!(st, 200);
    // Submitting it again now returns the asset.
    let (st, again) =
        post_json(&http, &format!("{base}/v1/materials"), &json!({"volume": vid, "settings": slow})).await;
    assert_eq!(st, 200, "{again}");
    child.kill().unwrap();
    child.wait().unwrap();
}

/// SIGTERM: the service stops accepting, checkpoints the running job and
/// exits cleanly within a bounded time; after a restart the job resumes
/// from its checkpoints (nothing finished is computed again) and finishes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_checkpoints_the_running_job_and_exits() {
    let dir = tempfile::tempdir().unwrap();
    let http = reqwest::Client::new();
    let (mut child, base) = spawn(dir.path());
    let (st, vol) = post_json(&http, &format!("{base}/v1/volumes"), &tiny_volume()).await;
    assert_eq!(st, 201, "{vol}");
    let vid = vol["id"].as_str().unwrap().to_string();
    let (jid, ckpt) = start_slow_job(&http, &base, dir.path(), &vid).await;
    let before = units(&ckpt);
    let term = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(term.success());
    let t1 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t1.elapsed() < Duration::from_secs(30), "srtf serve did not exit within 30 s of SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    eprintln!("exited {:.2} s after SIGTERM: {status}", t1.elapsed().as_secs_f64());
    assert!(status.success(), "a graceful shutdown exits 0: {status}");
    let saved = units(&ckpt);
    assert!(saved >= before, "the checkpoints are kept: {saved} units, {before} before the signal");

    let (mut child, base) = spawn(dir.path());
    let (st, j) = get_json(&http, &format!("{base}/v1/jobs/{jid}")).await;
    assert_eq!(st, 200);
    assert!(["queued", "running"].contains(&j["state"].as_str().unwrap()), "queued again after the restart: {j}");
    assert!(j["error"].as_str().unwrap_or("").contains("shutdown"), "the record says why: {j}");
    let j = wait_job(&http, &base, &jid, Duration::from_secs(90)).await;
    assert_eq!(j["state"], "done", "{j}");
    assert!(!ckpt.exists(), "checkpoints are removed once the job is done");
    child.kill().unwrap();
    child.wait().unwrap();
}

/// Structured logs: with `SRTF_LOG_FORMAT=json` every log line of the real
/// binary is a JSON object, and a request's line carries its request id
/// (the client's `x-request-id`, echoed in the response) with the route's
/// method, path and status.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_logs_carry_the_request_id() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_srtf"))
        .args(["serve", "--addr", "127.0.0.1:0", "--no-demo", "--renderer", "cpu", "--data"])
        .arg(dir.path())
        .env("RUST_LOG", "info")
        .env("SRTF_LOG_FORMAT", "json")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("srtf serve starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let addr = line.split("http://").nth(1).and_then(|s| s.split_whitespace().next()).unwrap().to_string();
    let http = reqwest::Client::new();
    let r = http.get(format!("http://{addr}/v1/jobs/nope")).header("x-request-id", "probe-7f3a").send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(r.headers()["x-request-id"], "probe-7f3a");
    let r = http.get(format!("http://{addr}/healthz")).send().await.unwrap();
    let generated = r.headers()["x-request-id"].to_str().unwrap().to_string();
    assert!(!generated.is_empty(), "an id is made when the client sends none");
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    let out = child.wait_with_output().unwrap();
    let logs = String::from_utf8_lossy(&out.stderr);
    let mut events = Vec::new();
    for l in logs.lines().filter(|l| l.starts_with('{')) {
        let v: serde_json::Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"));
        events.push(v);
    }
    assert!(events.len() >= 3, "start, two requests, shutdown: {logs}");
    let of = |id: &str| events.iter().find(|e| e["span"]["id"] == id && e["fields"]["message"] == "request").cloned();
    let probe = of("probe-7f3a").unwrap_or_else(|| panic!("no request line with the id: {logs}"));
    assert_eq!(probe["fields"]["status"], 404, "{probe}");
    assert_eq!(probe["span"]["path"], "/v1/jobs/nope", "{probe}");
    assert_eq!(probe["span"]["method"], "GET", "{probe}");
    assert!(of(&generated).is_some(), "the generated id {generated} is logged too: {logs}");
    assert!(
        events.iter().any(|e| e["fields"]["message"].as_str().is_some_and(|m| m.contains("shutdown requested"))),
        "SIGTERM is logged: {logs}"
    );
}
