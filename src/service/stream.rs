//! `GET /v1/stream`: the WebSocket frame stream of the browser client.
//!
//! The client sends view requests as JSON text messages:
//!
//! ```json
//! {"seq": 7, "object": "<object id>", "azimuth": 30, "elevation": 20,
//!  "width": 256, "height": 256, "exposure": 0, "light": [0.3, 0.8, 0.5, 2],
//!  "mode": "environment", "environment": "<id>", "yaw": 0, "shadows": true}
//! ```
//!
//! Every key but `seq` (the client's request number, echoed back) and
//! `object` is a query parameter of `GET /v1/objects/{id}/frame` with the
//! same meaning and checks (an array stands for its comma-separated
//! numbers: `light` an array of 3, 4 or 6 numbers, `pan` of 2; `lights` an
//! array of lights).
//!
//! The server keeps only the newest request not yet started: a request
//! that arrives while the stream's frames are in flight replaces the
//! pending one, which is dropped unanswered. So a fast drag never builds a
//! backlog, and the last request is always answered. A request starts
//! while fewer of the stream's frames render than the renderer renders at
//! once ([`super::render::FrameRenderer::parallelism`]: its devices), so
//! every device renders while earlier frames are encoded and sent; answers
//! go out in the order of their requests. A client that waits for each
//! answer before its next request has one frame in flight. Each answer is
//! two messages, in order: a
//! text header `{"type": "frame", "seq": 7, "width": .., "height": ..,
//! "format": "png", "dropped": 3, "times": {...}}` (`dropped`: requests
//! dropped unanswered since the previous frame, each counted once: replaced
//! while pending, or refused as busy while a newer one was in flight or
//! pending; so frames plus their `dropped` add up to the requests; `times` in ms as
//! [`super::frames::Times`]), then the image as one binary message. A bad
//! request is answered by a text `{"type": "error", "seq": .., "status":
//! .., "code": .., "detail": .., "field": ..}` and the stream goes on.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use axum::extract::State;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade, rejection::WebSocketUpgradeRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio::sync::{Mutex, Notify};

use super::AppState;
use super::error::ApiError;
use super::render::Format;
use super::store::{AssetKind, is_id};

/// Largest view request, bytes.
const MAX_REQUEST: usize = 16 << 10;

/// The upgrade.
pub async fn stream(
    State(s): State<Arc<AppState>>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    match ws {
        Ok(ws) => ws.max_message_size(MAX_REQUEST).on_upgrade(move |socket| run(s, socket)).into_response(),
        Err(e) => ApiError::new(
            StatusCode::BAD_REQUEST,
            "websocket_required",
            format!("this endpoint is a WebSocket (GET with Upgrade: websocket): {}", e.body_text()),
        )
        .into_response(),
    }
}

/// The newest request not yet rendered, and whether the client has gone.
#[derive(Default)]
struct Pending {
    request: Option<(u64, Value)>,
    dropped: u64,
    closed: bool,
}

/// A view request as the frame endpoint's query pairs.
fn to_pairs(v: &serde_json::Map<String, Value>) -> Result<Vec<(String, String)>, ApiError> {
    fn scalar(k: &str, v: &Value) -> Result<String, ApiError> {
        match v {
            Value::String(s) => Ok(s.clone()),
            Value::Number(n) => Ok(n.to_string()),
            Value::Bool(b) => Ok(b.to_string()),
            _ => {
                Err(ApiError::bad_request("invalid_parameter", format!("{k} must be a string, number or boolean"))
                    .field(k))
            }
        }
    }
    fn numbers(k: &str, v: &Value) -> Result<String, ApiError> {
        match v.as_array() {
            Some(a) => a.iter().map(|x| scalar(k, x)).collect::<Result<Vec<_>, _>>().map(|v| v.join(",")),
            None => scalar(k, v),
        }
    }
    let mut out = Vec::new();
    for (k, x) in v {
        match k.as_str() {
            "seq" | "object" => {}
            "light" => out.push(("light".to_string(), numbers(k, x)?)),
            "lights" => {
                let a = x.as_array().ok_or_else(|| {
                    ApiError::bad_request("invalid_parameter", "lights must be an array of lights").field(k)
                })?;
                for l in a {
                    out.push(("light".to_string(), numbers(k, l)?));
                }
            }
            _ if x.is_null() => {}
            _ => out.push((k.clone(), numbers(k, x)?)),
        }
    }
    Ok(out)
}

fn problem(seq: u64, e: &ApiError) -> Message {
    let mut v = serde_json::to_value(e).unwrap_or_else(|_| json!({}));
    v["type"] = json!("error");
    v["seq"] = json!(seq);
    Message::Text(v.to_string().into())
}

async fn run(s: Arc<AppState>, socket: WebSocket) {
    let (mut tx, mut rx) = socket.split();
    let pending = Arc::new(Mutex::new(Pending::default()));
    let wake = Arc::new(Notify::new());
    let (p2, w2, metrics) = (pending.clone(), wake.clone(), s.metrics.clone());
    // The reader: only the newest request is kept (a replaced one is
    // counted dropped here, once).
    let reader = tokio::spawn(async move {
        while let Some(Ok(msg)) = rx.next().await {
            let text = match msg {
                Message::Text(t) => t.to_string(),
                Message::Close(_) => break,
                _ => continue,
            };
            let v: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
            let seq = v.get("seq").and_then(Value::as_u64).unwrap_or(0);
            let mut p = p2.lock().await;
            if p.request.is_some() {
                p.dropped += 1;
                metrics.stream_dropped(1);
            }
            p.request = Some((seq, v));
            drop(p);
            w2.notify_one();
        }
        p2.lock().await.closed = true;
        w2.notify_one();
    });
    // Frames in flight, oldest first: each renders, encodes and returns its
    // answer; they are sent in this order. A frame starts when fewer
    // frames are rendering than the renderer renders at once (a frame
    // encoding, or waiting for an older frame to be sent, does not count),
    // so the request it takes is the newest one that can start now.
    let devices = s.renderer.parallelism().max(1);
    let rendering = Arc::new(AtomicUsize::new(0));
    let mut in_flight: VecDeque<Flight> = VecDeque::new();
    // Requests dropped that no answer has reported yet: the next frame's
    // header adds them to its own `dropped`.
    let mut carry = 0u64;
    let mut closing = s.closing.subscribe();
    'frames: loop {
        // Start what was asked for, while a device is free.
        let (mut gone, mut stopping) = (false, false);
        let room = |n: usize| rendering.load(Ordering::SeqCst) < devices && n < devices + 2;
        while room(in_flight.len()) {
            let mut p = pending.lock().await;
            let Some((seq, v)) = p.request.take() else {
                gone = p.closed;
                stopping = !s.ready.load(Ordering::Relaxed);
                break;
            };
            let dropped = std::mem::take(&mut p.dropped);
            drop(p);
            rendering.fetch_add(1, Ordering::SeqCst);
            let done = Rendering(rendering.clone(), wake.clone());
            in_flight.push_back(Flight { seq, dropped, task: tokio::spawn(answer(s.clone(), seq, v, done)) });
        }
        if gone {
            // The client has gone: nobody reads what is in flight.
            break;
        }
        let room = room(in_flight.len()) && !stopping;
        let Some(front) = in_flight.front_mut() else {
            if stopping {
                break;
            }
            // Idle: wait for a request, or for shutdown.
            tokio::select! {
                _ = wake.notified() => {}
                _ = closing.wait_for(|c| *c) => {}
            }
            continue;
        };
        // Wait for the oldest frame, or for a request or a render's end.
        let answer = if room {
            tokio::select! {
                a = &mut front.task => a,
                _ = wake.notified() => continue,
            }
        } else {
            (&mut front.task).await
        };
        let Flight { seq, dropped, .. } = in_flight.pop_front().expect("the front was just awaited");
        let messages = match answer {
            Ok(Answer::Frame(mut header, image)) => {
                header["dropped"] = json!(dropped + std::mem::take(&mut carry));
                vec![Message::Text(header.to_string().into()), Message::Binary(image.into())]
            }
            Ok(Answer::Error(m)) => {
                carry += dropped;
                vec![m]
            }
            Ok(Answer::Busy(v)) => {
                // Busy: try again shortly, unless a newer request is in
                // flight or came meanwhile (answers keep their order; the
                // newest is always answered).
                if in_flight.is_empty() {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    let mut p = pending.lock().await;
                    if p.request.is_none() {
                        p.request = Some((seq, v));
                        p.dropped += dropped;
                        continue;
                    }
                }
                carry += dropped + 1;
                s.metrics.stream_dropped(1);
                continue;
            }
            Err(e) => {
                carry += dropped;
                vec![problem(seq, &ApiError::internal(e))]
            }
        };
        for m in messages {
            if tx.send(m).await.is_err() {
                break 'frames;
            }
        }
    }
    for f in in_flight {
        f.task.abort();
    }
    if !s.ready.load(Ordering::Relaxed) {
        // Shutdown: say so (1001, going away), so the client can reconnect
        // elsewhere instead of waiting on a silent socket.
        let close =
            axum::extract::ws::CloseFrame { code: axum::extract::ws::close_code::AWAY, reason: "shutting down".into() };
        let _ = tokio::time::timeout(Duration::from_secs(1), tx.send(Message::Close(Some(close)))).await;
    }
    reader.abort();
    tracing::debug!(unreported_drops = carry, "stream closed");
}

/// A frame in flight: its request's `seq`, the requests dropped before it,
/// and the task that renders and encodes it.
struct Flight {
    seq: u64,
    dropped: u64,
    task: tokio::task::JoinHandle<Answer>,
}

/// What a frame in flight comes to: its header (without `dropped`) and
/// image, an error message, or its request back to retry (the renderer was
/// busy).
enum Answer {
    Frame(Value, Vec<u8>),
    Error(Message),
    Busy(Value),
}

/// A frame rendering: the stream's count of them, decremented (and the
/// stream woken) when it is dropped, after the render or if the task ends.
struct Rendering(Arc<AtomicUsize>, Arc<Notify>);

impl Drop for Rendering {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
        self.1.notify_one();
    }
}

/// Renders and encodes view request `seq`; `done` is dropped once it has rendered.
async fn answer(s: Arc<AppState>, seq: u64, v: Value, done: Rendering) -> Answer {
    let rendered = render_one(&s, &v).await;
    drop(done);
    let (header, rendered, format, exposure) = match rendered {
        Ok(r) => r,
        Err(e) if e.status == 503 => return Answer::Busy(v),
        Err(e) => return Answer::Error(problem(seq, &e)),
    };
    match super::frames::encode(&s, rendered, format, exposure).await {
        Ok(out) => {
            let mut h = header;
            h["times"] = json!(out.times);
            h["seq"] = json!(seq);
            Answer::Frame(h, out.bytes)
        }
        Err(e) => Answer::Error(problem(seq, &e)),
    }
}

/// Renders one view request: the header (without its times), the frame
/// to encode, its format and exposure.
async fn render_one(s: &Arc<AppState>, v: &Value) -> Result<(Value, super::frames::Rendered, Format, f32), ApiError> {
    let m = v.as_object().ok_or_else(|| ApiError::bad_request("malformed_json", "a view request is a JSON object"))?;
    let id = match m.get("object") {
        Some(Value::String(id)) if is_id(id) => id.clone(),
        None | Some(Value::Null) => {
            return Err(ApiError::bad_request("missing_field", "object (an object id) is required").field("object"));
        }
        Some(other) => {
            let shown: String = other.to_string().chars().take(80).collect();
            return Err(ApiError::invalid(
                "invalid_field",
                format!("object: {shown} is not an object id (64 lowercase hex digits)"),
            )
            .field("object"));
        }
    };
    match s.store.asset(&id)? {
        Some(r) if r.kind == AssetKind::Object => {}
        _ => return Err(ApiError::not_found("object", &id)),
    }
    let (params, format) = super::api::frame_params(&to_pairs(m)?, &s.config)?;
    if let super::render::Mode::Environment { environment, .. } = &params.mode {
        match s.store.asset(environment)? {
            Some(r) if r.kind == AssetKind::Environment => {}
            _ => {
                return Err(ApiError::invalid("unknown_reference", format!("no environment {environment:?}"))
                    .field("environment"));
            }
        }
    }
    let format = format.unwrap_or(Format::Png);
    let rendered = super::frames::render_image(s, &id, &params).await?;
    let header = json!({
        "type": "frame",
        "object": id,
        "width": params.width,
        "height": params.height,
        "format": format.name(),
    });
    Ok((header, rendered, format, params.exposure))
}
