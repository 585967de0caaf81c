//! The WebSocket frame stream: a burst of 50 view requests is answered by
//! far fewer frames (stale requests are dropped, never queued), the last
//! answer is the last request's, and its PNG is the frame `GET .../frame`
//! gives for the same view. Bad requests get an error message and the
//! stream goes on. Answers keep the requests' order, though one frame is
//! encoded while the next request is handled.

mod service_common;

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use service_common::*;
use tokio_tungstenite::tungstenite::Message;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_burst_is_answered_by_the_newest_request() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let mut ws = connect(&srv).await;

    // 50 requests at once: a drag across 50 azimuths.
    for seq in 1..=50u64 {
        let req = json!({"seq": seq, "object": obj, "azimuth": seq as f64 * 3.0, "elevation": 20,
            "width": 160, "height": 128, "light": [0.3, 0.8, 0.5, 2]});
        ws.send(Message::Text(req.to_string().into())).await.unwrap();
    }
    let mut answered = Vec::new();
    let mut dropped = 0;
    let mut last_png = Vec::new();
    let r = tokio::time::timeout(Duration::from_secs(60), async {
        while answered.last() != Some(&50) {
            let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("the stream ended early") };
            let h: Value = serde_json::from_str(&t).unwrap();
            assert_eq!(h["type"], "frame", "{h}");
            assert_eq!((h["width"].as_u64(), h["height"].as_u64()), (Some(160), Some(128)));
            assert!(h["times"]["total_ms"].as_f64().unwrap() > 0.0);
            dropped += h["dropped"].as_u64().unwrap();
            answered.push(h["seq"].as_u64().unwrap());
            let Some(Ok(Message::Binary(png))) = ws.next().await else { panic!("no image after the header") };
            let img = image::load_from_memory(&png).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (160, 128));
            last_png = png.to_vec();
        }
    })
    .await;
    assert!(r.is_ok(), "the last request was not answered in 60 s; answered {answered:?}");
    eprintln!("answered {answered:?}, {dropped} dropped");
    assert!(answered.len() <= 10, "far fewer than 50 frames: {answered:?}");
    assert!(answered.windows(2).all(|w| w[0] < w[1]), "answers in request order: {answered:?}");
    assert_eq!(answered.len() as u64 + dropped, 50, "every request is answered or counted dropped");
    let metric = metric(&srv, "srtf_stream_dropped_total").await.unwrap();
    assert_eq!(metric, dropped as f64);

    // The last answer is the frame of the last view.
    let url =
        srv.url(&format!("/v1/objects/{obj}/frame?azimuth=150&elevation=20&width=160&height=128&light=0.3,0.8,0.5,2"));
    let r = srv.http.get(url).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.bytes().await.unwrap().to_vec(), last_png, "the stream's last frame is the GET frame of that view");

    // A bad request: an error message, and the stream goes on.
    ws.send(Message::Text(json!({"seq": 51, "object": obj, "elevation": 95}).to_string().into())).await.unwrap();
    let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("no answer") };
    let e: Value = serde_json::from_str(&t).unwrap();
    assert_eq!(
        (e["type"].as_str(), e["seq"].as_u64(), e["code"].as_str()),
        (Some("error"), Some(51), Some("invalid_parameter"))
    );
    assert_eq!(e["field"], "elevation");
    ws.send(Message::Text(json!({"seq": 52, "object": "nope"}).to_string().into())).await.unwrap();
    let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("no answer") };
    let e: Value = serde_json::from_str(&t).unwrap();
    // A malformed id says so, rather than calling it missing.
    assert_eq!(
        (e["seq"].as_u64(), e["code"].as_str(), e["status"].as_u64()),
        (Some(52), Some("invalid_field"), Some(422))
    );
    assert!(e["detail"].as_str().is_some_and(|d| d.contains("not an object id")), "{e}");
    ws.send(Message::Text(json!({"seq": 52}).to_string().into())).await.unwrap();
    let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("no answer") };
    let e: Value = serde_json::from_str(&t).unwrap();
    assert_eq!((e["seq"].as_u64(), e["code"].as_str()), (Some(52), Some("missing_field")));
    ws.send(Message::Text(json!({"seq": 53, "object": obj, "width": 32, "height": 32}).to_string().into()))
        .await
        .unwrap();
    let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("no answer") };
    let h: Value = serde_json::from_str(&t).unwrap();
    assert_eq!((h["type"].as_str(), h["seq"].as_u64()), (Some("frame"), Some(53)));
    assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))));

    // Frames and errors in one burst: one frame is encoded and sent while
    // the next request is handled, yet the answers keep the requests'
    // order, and every frame header is followed by its image.
    for seq in 54..=63u64 {
        let req = if seq % 3 == 0 {
            json!({"seq": seq, "object": obj, "elevation": 95})
        } else {
            json!({"seq": seq, "object": obj, "azimuth": seq as f64, "width": 96, "height": 64})
        };
        ws.send(Message::Text(req.to_string().into())).await.unwrap();
    }
    let mut order = Vec::new();
    while order.last() != Some(&63) {
        let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("no answer after {order:?}") };
        let h: Value = serde_json::from_str(&t).unwrap();
        let seq = h["seq"].as_u64().unwrap();
        assert_eq!(h["type"], if seq % 3 == 0 { "error" } else { "frame" }, "{h}");
        if h["type"] == "frame" {
            let Some(Ok(Message::Binary(png))) = ws.next().await else { panic!("no image after frame {seq}") };
            assert_eq!(image::load_from_memory(&png).unwrap().to_rgb8().dimensions(), (96, 64));
        }
        order.push(seq);
    }
    assert!(order.windows(2).all(|w| w[0] < w[1]), "answers in request order: {order:?}");
    // A frame slow to encode (a large EXR) and, while it renders, a bad
    // request, whose error is ready at once: it still comes second.
    let big = json!({"seq": 64, "object": obj, "width": 768, "height": 768, "format": "exr"});
    ws.send(Message::Text(big.to_string().into())).await.unwrap();
    // (30 ms: after the stream has taken the frame, well before it is sent.)
    tokio::time::sleep(Duration::from_millis(30)).await;
    ws.send(Message::Text(json!({"seq": 65, "object": obj, "elevation": 95}).to_string().into())).await.unwrap();
    let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("no answer") };
    let h: Value = serde_json::from_str(&t).unwrap();
    assert_eq!((h["type"].as_str(), h["seq"].as_u64(), h["format"].as_str()), (Some("frame"), Some(64), Some("exr")));
    assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))));
    let Some(Ok(Message::Text(t))) = ws.next().await else { panic!("no answer") };
    let e: Value = serde_json::from_str(&t).unwrap();
    assert_eq!((e["type"].as_str(), e["seq"].as_u64()), (Some("error"), Some(65)));
    ws.close(None).await.ok();

    // A plain GET is told it is a WebSocket.
    let r = srv.http.get(srv.url("/v1/stream")).send().await.unwrap();
    assert_eq!(r.status(), 400);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "websocket_required");
    srv.stop().await;
}

/// A WebSocket to the server's frame stream.
async fn connect(
    srv: &Server,
) -> tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>> {
    let url = format!("{}/v1/stream", srv.base.replace("http://", "ws://"));
    tokio_tungstenite::connect_async(&url).await.expect("the stream connects").0
}

/// Reads frames (a header, then its image) until the answer to request
/// `last`, within 60 s each; checks that every answer is a frame and that
/// they come in request order; returns the answered seqs and the sum of
/// their `dropped`.
async fn frames_until<S>(ws: &mut S, last: u64) -> (Vec<u64>, u64)
where
    S: StreamExt<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin,
{
    let mut answered = Vec::new();
    let mut dropped = 0;
    while answered.last() != Some(&last) {
        let m = tokio::time::timeout(Duration::from_secs(60), ws.next()).await.expect("an answer within 60 s");
        let Some(Ok(Message::Text(t))) = m else { panic!("the stream ended early after {answered:?}") };
        let h: Value = serde_json::from_str(&t).unwrap();
        assert_eq!(h["type"], "frame", "{h}");
        dropped += h["dropped"].as_u64().unwrap();
        answered.push(h["seq"].as_u64().unwrap());
        assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))), "an image after each header");
    }
    eprintln!("answered {answered:?}, {dropped} dropped");
    assert!(answered.windows(2).all(|w| w[0] < w[1]), "answers in request order: {answered:?}");
    (answered, dropped)
}

/// With two devices a stream renders two frames at once: a burst's frames
/// reach both devices (each uploads the object), and the answers still
/// keep the requests' order, the last request answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_renders_on_both_devices_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| c.gpu_devices = 2).await;
    if !on_gpu(&srv, "a_stream_renders_on_both_devices_in_order").await {
        return;
    }
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let mut ws = connect(&srv).await;
    // Frames of 256 x 256 take tens of ms on the software driver, requests
    // arrive within a millisecond: the second starts while the first renders.
    for seq in 1..=12u64 {
        let req = json!({"seq": seq, "object": obj, "azimuth": seq as f64 * 5.0, "width": 256, "height": 256});
        ws.send(Message::Text(req.to_string().into())).await.unwrap();
    }
    let (answered, dropped) = frames_until(&mut ws, 12).await;
    assert_eq!(answered.len() as u64 + dropped, 12);
    assert!(answered.len() >= 2, "{answered:?}");
    assert_eq!(
        metric(&srv, "srtf_gpu_uploads_total{kind=\"object\"}").await,
        Some(2.0),
        "the stream's frames rendered on both devices"
    );
    ws.close(None).await.ok();
    srv.stop().await;
}

/// Frames that find the renderer busy (here: every render slot held by the
/// test, the wait for one 50 ms) are retried or dropped, never lost: once
/// a slot is free the last request is answered, the answers keep their
/// order, and every request is either answered or counted in some answer's
/// `dropped` exactly once (and in the metric).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn busy_frames_are_retried_or_counted_dropped_once() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.gpu_devices = 2;
        c.max_concurrent_renders = 1;
        c.render_wait = Duration::from_millis(50);
    })
    .await;
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let mut ws = connect(&srv).await;
    let slot = srv.service.state.render_slots.clone().acquire_owned().await.unwrap();
    for seq in 1..=10u64 {
        let req = json!({"seq": seq, "object": obj, "azimuth": seq as f64 * 5.0, "width": 64, "height": 64});
        ws.send(Message::Text(req.to_string().into())).await.unwrap();
        // Spread over 300 ms: requests arrive while frames are refused.
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    drop(slot);
    let (answered, dropped) = frames_until(&mut ws, 10).await;
    assert_eq!(answered.len() as u64 + dropped, 10, "answered {answered:?}, {dropped} dropped");
    assert_eq!(metric(&srv, "srtf_stream_dropped_total").await, Some(dropped as f64));
    ws.close(None).await.ok();
    srv.stop().await;
}

/// A frame's image follows its header at once. The header is a small
/// message and the image follows it straight away; with Nagle's algorithm
/// on the server's socket the image waits for the client's delayed ACK of
/// the header (about 40 ms on Linux loopback), so the server sets
/// TCP_NODELAY on every accepted connection.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_image_follows_its_header_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let mut ws = connect(&srv).await;
    let mut gaps = Vec::new();
    // One request at a time, so each header goes out on an idle connection
    // (the case where Nagle holds the next write back).
    for seq in 1..=20u64 {
        let req = json!({"seq": seq, "object": obj, "azimuth": seq as f64 * 7.0, "width": 64, "height": 64});
        ws.send(Message::Text(req.to_string().into())).await.unwrap();
        let m = tokio::time::timeout(Duration::from_secs(60), ws.next()).await.expect("an answer within 60 s");
        let Some(Ok(Message::Text(t))) = m else { panic!("no header for {seq}") };
        let h: Value = serde_json::from_str(&t).unwrap();
        assert_eq!((h["type"].as_str(), h["seq"].as_u64()), (Some("frame"), Some(seq)), "{h}");
        let t0 = std::time::Instant::now();
        let m = tokio::time::timeout(Duration::from_secs(60), ws.next()).await.expect("an image within 60 s");
        assert!(matches!(m, Some(Ok(Message::Binary(_)))), "an image after the header");
        gaps.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    gaps.sort_by(f64::total_cmp);
    let median = gaps[gaps.len() / 2];
    eprintln!("header to image, ms: median {median:.2}, all {gaps:.2?}");
    // Nagle against delayed ACKs holds the image for the ACK timer (40 ms
    // at the least on Linux); without it the image is already on its way
    // when the header is read. 15 ms leaves room for a busy machine.
    assert!(median < 15.0, "the image waits {median:.1} ms after its header (median of 20)");
    ws.close(None).await.ok();
    srv.stop().await;
}
