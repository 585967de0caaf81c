//! Slow and stuck clients: a header-read timeout, connection caps (in all
//! and per client address), and a shutdown that ends in bounded time with
//! half-sent requests, an event stream on a queued job and a WebSocket
//! stream open.

mod service_common;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::json;
use service_common::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};

fn addr(srv: &Server) -> SocketAddr {
    srv.base.trim_start_matches("http://").parse().unwrap()
}

/// A connection from the loopback address `from` (Linux routes all of
/// 127/8 to loopback, so tests can be several clients).
async fn connect_from(from: [u8; 4], to: SocketAddr) -> TcpStream {
    let s = TcpSocket::new_v4().unwrap();
    s.bind(SocketAddr::from((from, 0))).unwrap();
    s.connect(to).await.unwrap()
}

/// Reads until the peer closes or `limit` passes: (closed, bytes read).
async fn read_until_closed(s: &mut TcpStream, limit: Duration) -> (bool, Vec<u8>) {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let t0 = Instant::now();
    loop {
        let left = limit.saturating_sub(t0.elapsed());
        match tokio::time::timeout(left, s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return (true, got),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => return (false, got),
        }
    }
}

/// A request whose headers never end.
const HALF: &[u8] = b"GET /healthz HTTP/1.1\r\nhost: x\r\nx-slow: 1\r\n";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_sent_requests_time_out_and_the_caps_hold() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.header_timeout = Duration::from_secs(1);
        c.max_connections = 24;
        c.max_connections_per_client = 8;
    })
    .await;
    let to = addr(&srv);
    // One client holds its 8 connections with half-sent requests; the 9th
    // is refused at once with 429.
    let mut held = Vec::new();
    for _ in 0..8 {
        let mut s = connect_from([127, 0, 0, 1], to).await;
        s.write_all(HALF).await.unwrap();
        held.push(s);
    }
    let mut ninth = connect_from([127, 0, 0, 1], to).await;
    let (closed, bytes) = read_until_closed(&mut ninth, Duration::from_secs(2)).await;
    let text = String::from_utf8_lossy(&bytes);
    assert!(closed && text.starts_with("HTTP/1.1 429"), "{text}");
    assert!(text.contains("too_many_connections"), "{text}");
    // Other clients still get answers.
    let other = reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, 2])).build().unwrap();
    let r = other.get(srv.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    // The total cap: 16 more from other addresses fill it; one more is 503.
    for i in 0..16u8 {
        let mut s = connect_from([127, 0, 1, i], to).await;
        s.write_all(HALF).await.unwrap();
        held.push(s);
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut over = connect_from([127, 0, 2, 1], to).await;
    let (closed, bytes) = read_until_closed(&mut over, Duration::from_secs(2)).await;
    let text = String::from_utf8_lossy(&bytes);
    assert!(closed && text.starts_with("HTTP/1.1 503"), "{text}");
    // Every half-sent request is closed by the header timeout (1 s), which
    // frees the slots.
    let t0 = Instant::now();
    for s in &mut held {
        let (closed, _) = read_until_closed(s, Duration::from_secs(5)).await;
        assert!(closed, "a half-sent request is still open after {:?}", t0.elapsed());
    }
    assert!(t0.elapsed() < Duration::from_secs(3), "{:?}", t0.elapsed());
    tokio::time::sleep(Duration::from_millis(100)).await;
    let r = srv.http.get(srv.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200, "the slots are free again");
    assert!(metric(&srv, "srtf_connections_refused_total").await.unwrap() >= 2.0);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_in_bounded_time_with_stuck_clients_open() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.workers = 1;
        c.drain_timeout = Duration::from_secs(3);
        c.header_timeout = Duration::from_secs(60);
    })
    .await;
    let http = srv.http.clone();
    // A running job and a queued one, and an event stream on the queued one.
    let (st, vol) = post_json(&http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    assert!(st == 201 || st == 200, "{vol}");
    let slow = |photons: u64| json!({"volume": vol["id"], "settings": slow_settings(photons)});
    let (st, _) = post_json(&http, &srv.url("/v1/materials"), &slow(400_000)).await;
    assert_eq!(st, 202);
    let (st, queued) = post_json(&http, &srv.url("/v1/materials"), &slow(400_001)).await;
    assert_eq!(st, 202);
    let events =
        http.get(srv.url(&format!("/v1/jobs/{}/events", queued["job"]["id"].as_str().unwrap()))).send().await.unwrap();
    assert_eq!(events.status(), 200);
    let mut events = events;
    assert!(events.chunk().await.unwrap().is_some(), "the stream has started");
    // A half-sent request (its header timeout is a minute here) and an idle
    // WebSocket stream.
    let mut half = TcpStream::connect(addr(&srv)).await.unwrap();
    half.write_all(HALF).await.unwrap();
    let ws_url = format!("ws://{}/v1/stream", addr(&srv));
    let (mut ws, _) = tokio_tungstenite::connect_async(&ws_url).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;

    let t0 = Instant::now();
    let stop = tokio::spawn(srv.stop());
    // The WebSocket is told it is going away.
    let close = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(m) = ws.next().await {
            if let Ok(tokio_tungstenite::tungstenite::Message::Close(f)) = m {
                return f.map(|f| u16::from(f.code));
            }
        }
        None
    })
    .await
    .expect("the stream closes within 5 s");
    assert_eq!(close, Some(1001), "going away");
    // The event stream ends.
    let ended =
        tokio::time::timeout(Duration::from_secs(5), async { while let Ok(Some(_)) = events.chunk().await {} }).await;
    assert!(ended.is_ok(), "the event stream ended");
    stop.await.unwrap();
    let took = t0.elapsed();
    // Drain time (3 s) plus the workers' stop and the reaping.
    assert!(took < Duration::from_secs(3 + 10), "shutdown took {took:?}");
    let (closed, _) = read_until_closed(&mut half, Duration::from_secs(1)).await;
    assert!(closed, "the half-sent request's connection is closed");
    eprintln!("shutdown with stuck clients open: {took:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_client_cannot_fill_the_job_queue() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.workers = 1;
        c.max_jobs_per_client = 2;
    })
    .await;
    let (st, vol) = post_json(&srv.http, &srv.url("/v1/volumes"), &tiny_volume()).await;
    assert!(st == 201 || st == 200, "{vol}");
    let job = |photons: u64| json!({"volume": vol["id"], "settings": slow_settings(photons)});
    // One client: two jobs, then 429.
    for p in [400_000, 400_001] {
        let (st, r) = post_json(&srv.http, &srv.url("/v1/materials"), &job(p)).await;
        assert_eq!(st, 202, "{r}");
    }
    let r = srv.http.post(srv.url("/v1/materials")).json(&job(400_002)).send().await.unwrap();
    assert_eq!(r.status(), 429);
    assert!(r.headers().contains_key("retry-after"));
    let p: serde_json::Value = r.json().await.unwrap();
    assert_eq!(p["code"], "job_quota", "{p}");
    // The same job again is not a new one: it answers with the job, as before.
    let (st, _) = post_json(&srv.http, &srv.url("/v1/materials"), &job(400_001)).await;
    assert_eq!(st, 202);
    // Another client is served.
    let other = reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, 2])).build().unwrap();
    let (st, r) = post_json(&other, &srv.url("/v1/materials"), &job(400_002)).await;
    assert_eq!(st, 202, "{r}");
    srv.stop().await;
}
