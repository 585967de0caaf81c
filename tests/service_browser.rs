//! The browser client in real headless Chromium (Debian's `chromium`),
//! driven over the Chrome DevTools Protocol by the small client below: the
//! page loads, frames arrive over the WebSocket stream (counted by the
//! page's `window.srtfClient`), a synthetic mouse drag orbits the camera
//! and changes the frame, a shift-drag moves the light, environment mode
//! with a stored environment, a mesh uploaded through the page's file input
//! becomes an object, and a screenshot is saved to
//! `target/ci-artifacts/client.png`.
//!
//! Without chromium the test fails under `CI=true` and elsewhere prints a
//! loud skip (`.ci/run` installs the package).

mod service_common;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use service_common::*;
use tokio_tungstenite::tungstenite::Message;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A Chrome DevTools Protocol session on one page.
struct Cdp {
    ws: Ws,
    next: u64,
}

impl Cdp {
    /// Sends `method` and waits for its result (events in between are skipped).
    async fn call(&mut self, method: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        self.ws
            .send(Message::Text(json!({"id": id, "method": method, "params": params}).to_string().into()))
            .await
            .unwrap();
        loop {
            let msg = tokio::time::timeout(Duration::from_secs(30), self.ws.next())
                .await
                .unwrap_or_else(|_| panic!("{method}: no answer in 30 s"));
            let Some(Ok(Message::Text(t))) = msg else { continue };
            let v: Value = serde_json::from_str(&t).unwrap();
            if v["id"] == id {
                assert!(v.get("error").is_none(), "{method}: {v}");
                return v["result"].clone();
            }
        }
    }

    /// Evaluates `expr` in the page and returns its value.
    async fn eval(&mut self, expr: &str) -> Value {
        let r = self.call("Runtime.evaluate", json!({"expression": expr, "returnByValue": true})).await;
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {r}");
        r["result"]["value"].clone()
    }

    /// Polls `expr` until it is true (panics after `limit`).
    async fn wait_for(&mut self, expr: &str, limit: Duration) {
        let t0 = Instant::now();
        loop {
            if self.eval(expr).await == json!(true) {
                return;
            }
            let state = self.eval("JSON.stringify(window.srtfClient || null)").await;
            assert!(t0.elapsed() < limit, "{expr} still false after {limit:?}; client: {state}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

/// Kills the browser we started when the test ends, however it ends.
struct Browser(Child);

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn chromium() -> Option<PathBuf> {
    let candidates = [std::env::var("CHROMIUM").ok(), Some("chromium".into()), Some("chromium-browser".into())];
    candidates.into_iter().flatten().find_map(|c| {
        let ok = Command::new(&c).arg("--version").stdout(Stdio::null()).stderr(Stdio::null()).status();
        ok.is_ok_and(|s| s.success()).then(|| PathBuf::from(c))
    })
}

/// Standard base64 (the screenshot's encoding).
fn base64(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let b: Vec<u8> = s.bytes().filter(|c| *c != b'=' && !c.is_ascii_whitespace()).map(val).collect();
    let mut out = Vec::with_capacity(b.len() * 3 / 4);
    for ch in b.chunks(4) {
        let n = ch.iter().enumerate().fold(0u32, |a, (i, v)| a | (*v as u32) << (18 - 6 * i));
        out.extend_from_slice(&n.to_be_bytes()[1..ch.len()]);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_client_streams_frames_and_a_drag_orbits() {
    let Some(chrome) = chromium() else {
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("CI=true and chromium is missing (apt-get install chromium)");
        }
        eprintln!("\n!!!!! SKIPPING BROWSER TEST: no chromium (apt-get install chromium); under CI=true it fails\n");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;

    let profile = tempfile::tempdir().unwrap();
    let child = Command::new(&chrome)
        .args(["--headless=new", "--remote-debugging-port=0", "--no-sandbox", "--disable-gpu", "--no-first-run"])
        .args(["--disable-dev-shm-usage", "--window-size=1000,700", "--disable-extensions"])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg(srv.url("/"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromium starts");
    let _browser = Browser(child);
    // The DevTools port, once the browser has written it.
    let t0 = Instant::now();
    let port = loop {
        if let Ok(s) = std::fs::read_to_string(profile.path().join("DevToolsActivePort"))
            && let Some(p) = s.lines().next().and_then(|l| l.trim().parse::<u16>().ok())
        {
            break p;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "chromium wrote no DevToolsActivePort in 30 s");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    // The page's target.
    let page_ws = loop {
        let list: Value =
            reqwest::get(format!("http://127.0.0.1:{port}/json/list")).await.unwrap().json().await.unwrap();
        let page =
            list.as_array().unwrap().iter().find(|t| t["type"] == "page" && t["url"].as_str() == Some(&srv.url("/")));
        if let Some(p) = page {
            break p["webSocketDebuggerUrl"].as_str().unwrap().to_string();
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no page target: {list}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let (ws, _) = tokio_tungstenite::connect_async(&page_ws).await.expect("DevTools connects");
    let mut cdp = Cdp { ws, next: 0 };

    // The page loads, connects and shows frames of the only object.
    cdp.wait_for("document.readyState === 'complete' && !!window.srtfClient", Duration::from_secs(20)).await;
    assert_eq!(cdp.eval("document.title").await, "srtf");
    cdp.wait_for("srtfClient.frames > 0 && srtfClient.lastSeq === srtfClient.sentSeq", Duration::from_secs(30)).await;
    assert_eq!(cdp.eval("srtfClient.object").await, json!(obj));
    assert_eq!(cdp.eval("srtfClient.errors.length").await, 0);
    let frames = cdp.eval("srtfClient.frames").await.as_u64().unwrap();
    let sum = cdp.eval("srtfClient.lastFrameSum").await;
    let az = cdp.eval("srtfClient.lastView.azimuth").await.as_f64().unwrap();
    let lit = cdp
        .eval("(() => { const i = document.getElementById('view'); return i.complete && i.naturalWidth === 256; })()")
        .await;
    assert_eq!(lit, true, "the frame is shown at its size");

    // A synthetic drag: 80 px to the right orbits by -40 degrees of azimuth.
    let rect = cdp
        .eval("(() => { const r = document.getElementById('view').getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()")
        .await;
    let (x, y) = (rect[0].as_f64().unwrap(), rect[1].as_f64().unwrap());
    let mouse = |kind: &str, x: f64, buttons: u32| json!({"type": kind, "x": x, "y": y, "button": "left", "buttons": buttons, "clickCount": 1});
    cdp.call("Input.dispatchMouseEvent", mouse("mousePressed", x, 1)).await;
    for step in 1..=8 {
        cdp.call("Input.dispatchMouseEvent", mouse("mouseMoved", x + 10.0 * step as f64, 1)).await;
        tokio::time::sleep(Duration::from_millis(15)).await;
    }
    cdp.call("Input.dispatchMouseEvent", mouse("mouseReleased", x + 80.0, 0)).await;
    cdp.wait_for(
        &format!("srtfClient.frames > {frames} && srtfClient.lastSeq === srtfClient.sentSeq && srtfClient.lastView.azimuth !== {az}"),
        Duration::from_secs(30),
    )
    .await;
    let az2 = cdp.eval("srtfClient.lastView.azimuth").await.as_f64().unwrap();
    assert!((az2 - (az - 40.0)).abs() < 1e-6, "the drag orbited from {az} to {az2}");
    assert_ne!(cdp.eval("srtfClient.lastFrameSum").await, sum, "the frame changed");
    let sent = cdp.eval("srtfClient.sentSeq").await.as_u64().unwrap();
    let got = cdp.eval("srtfClient.frames").await.as_u64().unwrap();
    eprintln!("{sent} view requests sent, {got} frames shown");

    // Shift-drag moves the light (local mode): the light direction in the request changes.
    let light = cdp.eval("JSON.stringify(srtfClient.lastView.light)").await;
    let frames = cdp.eval("srtfClient.frames").await.as_u64().unwrap();
    let shift = |kind: &str, x: f64, buttons: u32| json!({"type": kind, "x": x, "y": y, "button": "left", "buttons": buttons, "clickCount": 1, "modifiers": 8});
    cdp.call("Input.dispatchMouseEvent", shift("mousePressed", x, 1)).await;
    for step in 1..=4 {
        cdp.call("Input.dispatchMouseEvent", shift("mouseMoved", x - 10.0 * step as f64, 1)).await;
        tokio::time::sleep(Duration::from_millis(15)).await;
    }
    cdp.call("Input.dispatchMouseEvent", shift("mouseReleased", x - 40.0, 0)).await;
    cdp.wait_for(
        &format!("srtfClient.frames > {frames} && srtfClient.lastSeq === srtfClient.sentSeq && JSON.stringify(srtfClient.lastView.light) !== {light}"),
        Duration::from_secs(30),
    )
    .await;
    assert_eq!(cdp.eval("srtfClient.lastView.azimuth").await.as_f64().unwrap(), az2, "a shift-drag does not orbit");

    // Environment mode: an environment the service holds, picked in the page.
    let sky = srtf::envmap::synthetic_sky(
        32,
        16,
        srtf::envmap::SkyPatch { theta: 0.6, phi: 1.0, half_theta: 0.3, half_phi: 0.4, radiance: 6.0 },
    );
    let env = upload_environment(&srv, "sky", &sky).await;
    cdp.eval("loadObjects().then(() => 0)").await;
    cdp.wait_for("document.getElementById('env').options.length === 1", Duration::from_secs(10)).await;
    let sum = cdp.eval("srtfClient.lastFrameSum").await;
    cdp.eval("document.querySelector('input[name=mode][value=environment]').click()").await;
    cdp.wait_for(
        "srtfClient.lastSeq === srtfClient.sentSeq && srtfClient.lastView.mode === 'environment'",
        Duration::from_secs(30),
    )
    .await;
    assert_eq!(cdp.eval("srtfClient.lastView.environment").await, json!(env));
    assert_ne!(cdp.eval("srtfClient.lastFrameSum").await, sum, "the environment-lit frame differs");
    assert_eq!(cdp.eval("srtfClient.errors.length").await, 0, "{}", cdp.eval("srtfClient.errors.join('; ')").await);

    // Upload a mesh through the page's file input: its object job runs over
    // the selected material and the new object appears in the list.
    let mesh_file = dir.path().join("ball.obj");
    std::fs::write(&mesh_file, icosphere_obj(3.0, 1)).unwrap();
    let doc = cdp.call("DOM.getDocument", json!({})).await;
    let input = cdp.call("DOM.querySelector", json!({"nodeId": doc["root"]["nodeId"], "selector": "#meshfile"})).await;
    cdp.call("DOM.setFileInputFiles", json!({"nodeId": input["nodeId"], "files": [mesh_file.display().to_string()]}))
        .await;
    cdp.eval("document.getElementById('upload').click()").await;
    cdp.wait_for("document.querySelectorAll('#jobs li').length >= 1", Duration::from_secs(20)).await;
    cdp.wait_for("document.querySelectorAll('#objects li').length === 2", Duration::from_secs(60)).await;
    let (_, objects) = get_json(&srv.http, &srv.url("/v1/objects")).await;
    assert_eq!(objects["items"].as_array().unwrap().len(), 2, "{objects}");
    assert_eq!(cdp.eval("srtfClient.errors.length").await, 0, "{}", cdp.eval("srtfClient.errors.join('; ')").await);

    // The screenshot, as a CI artifact.
    let shot = cdp.call("Page.captureScreenshot", json!({"format": "png"})).await;
    let png = base64(shot["data"].as_str().unwrap());
    let img = image::load_from_memory(&png).expect("the screenshot is a PNG").to_rgb8();
    assert!(img.width() >= 600 && img.height() >= 400, "{:?}", img.dimensions());
    let out = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/ci-artifacts");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("client.png"), &png).unwrap();
    eprintln!("screenshot: {}", out.join("client.png").display());
    srv.stop().await;
}
