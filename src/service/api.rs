//! The REST API under `/v1`, plus `/`, health, readiness and metrics.
//!
//! [`routes`] is the one list of routes: [`super::app`] builds the router
//! from it and the OpenAPI test compares it with `api/openapi.json`.
//!
//! Every handler returns [`ApiError`] on failure, and every extractor's
//! rejection is taken as a `Result` and mapped to a problem document, so
//! no bad input reaches axum's plain-text rejections. Blocking work (fsync,
//! decoding, rendering) runs on `spawn_blocking`.

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderName, HeaderValue, Method, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{MethodRouter, get, post};
use futures_util::Stream;
use serde_json::{Value, json};

use super::AppState;
use super::error::ApiError;
use super::frames::{blocking, blocking_abandonable};
use super::jobs::{CancelError, JobSpec, JobView, MeshSource, SubmitError, Submitted};
use super::render::{Format, FrameParams, Light, Mode, Projection, normalize};
use super::store::{AssetKind, AssetRecord, is_id};

type S = Arc<AppState>;
type ApiResult<T = Response> = Result<T, ApiError>;

/// The OpenAPI description, served at `/v1/openapi.json`.
pub const OPENAPI: &str = include_str!("../../api/openapi.json");
/// The browser client, served at `/`.
pub const INDEX_HTML: &str = include_str!("../../api/client/index.html");

/// Every route: method, path (axum and OpenAPI syntax agree: `{id}`), handler.
pub fn routes() -> Vec<(Method, &'static str, MethodRouter<S>)> {
    vec![
        (Method::GET, "/", get(index)),
        (Method::GET, "/healthz", get(healthz)),
        (Method::GET, "/readyz", get(readyz)),
        (Method::GET, "/metrics", get(metrics)),
        (Method::GET, "/v1/openapi.json", get(openapi)),
        (Method::POST, "/v1/volumes", post(post_volume)),
        (Method::GET, "/v1/volumes", get(|s, q| list(s, q, AssetKind::Volume))),
        (Method::GET, "/v1/volumes/{id}", get(|s, p| one(s, p, AssetKind::Volume))),
        (Method::POST, "/v1/meshes", post(post_mesh)),
        (Method::GET, "/v1/meshes", get(|s, q| list(s, q, AssetKind::Mesh))),
        (Method::GET, "/v1/meshes/{id}", get(|s, p| one(s, p, AssetKind::Mesh))),
        (Method::POST, "/v1/environments", post(post_environment)),
        (Method::GET, "/v1/environments", get(|s, q| list(s, q, AssetKind::Environment))),
        (Method::GET, "/v1/environments/{id}", get(|s, p| one(s, p, AssetKind::Environment))),
        (Method::POST, "/v1/materials", post(post_material)),
        (Method::GET, "/v1/materials", get(|s, q| list(s, q, AssetKind::Material))),
        (Method::GET, "/v1/materials/{id}", get(|s, p| one(s, p, AssetKind::Material))),
        (Method::GET, "/v1/compressed", get(|s, q| list(s, q, AssetKind::Compressed))),
        (Method::GET, "/v1/compressed/{id}", get(|s, p| one(s, p, AssetKind::Compressed))),
        (Method::POST, "/v1/objects", post(post_object)),
        (Method::GET, "/v1/objects", get(|s, q| list(s, q, AssetKind::Object))),
        (Method::GET, "/v1/objects/{id}", get(|s, p| one(s, p, AssetKind::Object))),
        (Method::GET, "/v1/objects/{id}/frame", get(frame)),
        (Method::POST, "/v1/objects/{id}/frame", post(frame_post)),
        (Method::GET, "/v1/stream", get(super::stream::stream)),
        (Method::GET, "/v1/jobs", get(list_jobs)),
        (Method::GET, "/v1/jobs/{id}", get(get_job)),
        (Method::POST, "/v1/jobs/{id}/cancel", post(cancel_job)),
        (Method::GET, "/v1/jobs/{id}/events", get(job_events)),
    ]
}

/// Maps a body rejection (too large, unreadable) to a problem.
fn body(b: Result<Bytes, BytesRejection>) -> ApiResult<Bytes> {
    b.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", "the request body is over the limit")
        } else {
            ApiError::bad_request("bad_body", e.body_text())
        }
    })
}

/// The query as ordered pairs (repeated keys kept).
fn pairs(q: Result<Query<Vec<(String, String)>>, QueryRejection>) -> ApiResult<Vec<(String, String)>> {
    q.map(|Query(v)| v).map_err(|e| ApiError::bad_request("bad_query", e.body_text()))
}

fn content_type(h: &HeaderMap) -> Option<String> {
    h.get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| v.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
}

fn is_json(ct: Option<&str>) -> bool {
    ct.is_some_and(|c| c == "application/json" || c.ends_with("+json"))
}

/// A JSON object from the body: 415 unless JSON, 400 unless it parses, 422 unless an object.
fn json_object(h: &HeaderMap, b: &[u8]) -> ApiResult<serde_json::Map<String, Value>> {
    if !is_json(content_type(h).as_deref()) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "this endpoint takes application/json",
        ));
    }
    let v: Value = serde_json::from_slice(b)
        .map_err(|e| ApiError::bad_request("malformed_json", format!("the body is not valid JSON: {e}")))?;
    match v {
        Value::Object(m) => Ok(m),
        _ => Err(ApiError::invalid("invalid_field", "the body must be a JSON object")),
    }
}

/// Checks that `m` has only `allowed` keys.
fn only(m: &serde_json::Map<String, Value>, allowed: &[&str]) -> ApiResult<()> {
    match m.keys().find(|k| !allowed.contains(&k.as_str())) {
        Some(k) => {
            Err(ApiError::invalid("unknown_field", format!("unknown field {k:?}; allowed: {}", allowed.join(", ")))
                .field(k.clone()))
        }
        None => Ok(()),
    }
}

/// `defaults` with `over` merged in, key by key, recursively.
fn merge(defaults: &mut Value, over: &Value) {
    match (defaults, over) {
        (Value::Object(d), Value::Object(o)) => {
            for (k, v) in o {
                match d.get_mut(k) {
                    Some(dv) if dv.is_object() && v.is_object() => merge(dv, v),
                    _ => {
                        d.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (d, o) => *d = o.clone(),
    }
}

/// Settings of type `T`: its defaults with the request's `field` merged in.
fn settings<T: serde::Serialize + serde::de::DeserializeOwned>(
    m: &serde_json::Map<String, Value>,
    field: &str,
    defaults: &T,
) -> ApiResult<T> {
    let mut v = serde_json::to_value(defaults).map_err(ApiError::internal)?;
    if let Some(o) = m.get(field) {
        if !o.is_object() {
            return Err(ApiError::invalid("invalid_field", format!("{field} must be an object")).field(field));
        }
        merge(&mut v, o);
    }
    serde_json::from_value(v).map_err(|e| ApiError::invalid("invalid_field", format!("{field}: {e}")).field(field))
}

fn str_field<'a>(m: &'a serde_json::Map<String, Value>, f: &str) -> ApiResult<Option<&'a str>> {
    match m.get(f) {
        None | Some(Value::Null) => Ok(None),
        Some(Value::String(s)) => Ok(Some(s)),
        Some(_) => Err(ApiError::invalid("invalid_field", format!("{f} must be a string")).field(f)),
    }
}

/// A referenced asset of `kind`, or 422 naming the field.
fn reference(s: &AppState, kind: AssetKind, id: &str, field: &str) -> ApiResult<AssetRecord> {
    match s.store.asset(id)? {
        Some(r) if r.kind == kind => Ok(r),
        _ => Err(ApiError::invalid("unknown_reference", format!("no {} {id:?}", kind.name())).field(field)),
    }
}

/// Stores an upload: 201 with the record, or 200 if the same bytes were
/// stored before; nothing when its request was `abandoned` meanwhile (it
/// has been answered 503 `timeout` already, so a client retrying must not
/// meet a copy it was told was not made).
fn stored(s: &AppState, kind: AssetKind, bytes: &[u8], name: &str, params: Value, abandoned: &AtomicBool) -> ApiResult {
    if abandoned.load(std::sync::atomic::Ordering::Relaxed) {
        tracing::warn!(kind = kind.name(), name, "an upload outlived its request: not stored");
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "timeout",
            "the request's time limit passed before the upload was stored; nothing was stored",
        ));
    }
    let (rec, existed) = s.store.put_new(kind, bytes, name, params)?;
    let status = if existed { StatusCode::OK } else { StatusCode::CREATED };
    let loc = format!("/v1/{}/{}", collection(kind), rec.id);
    Ok((status, [(header::LOCATION, loc)], Json(rec)).into_response())
}

fn collection(kind: AssetKind) -> &'static str {
    match kind {
        AssetKind::Volume => "volumes",
        AssetKind::Mesh => "meshes",
        AssetKind::Environment => "environments",
        AssetKind::Material => "materials",
        AssetKind::Compressed => "compressed",
        AssetKind::Object => "objects",
    }
}

async fn index() -> Html<&'static str> {
    Html(INDEX_HTML)
}

async fn healthz() -> Json<Value> {
    Json(json!({"status": "ok"}))
}

async fn readyz(State(s): State<S>) -> Response {
    if s.ready.load(std::sync::atomic::Ordering::Relaxed) {
        // Damage is reported, not a reason to leave the pool: every other
        // asset serves, and a damaged one answers 409 until it is repaired.
        let damaged: Vec<Value> =
            s.store.damaged().into_iter().map(|(id, reason)| json!({"id": id, "reason": reason})).collect();
        let scrub = s.scrub.lock().unwrap().clone();
        Json(json!({
            "status": "ready",
            "queued": s.jobs.queue_depth(),
            "renderer": s.renderer.name(),
            "adapter": s.renderer.describe(),
            "gpu_resident_bytes": s.renderer.resident_bytes(),
            "damaged": damaged,
            "rebuilt": s.store.rebuilt(),
            "scrub": scrub.map(|r| json!({"checked": r.checked, "bytes": r.bytes, "complete": r.complete})),
        }))
        .into_response()
    } else {
        ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", "starting or shutting down")
            .retry_after(1)
            .into_response()
    }
}

async fn metrics(State(s): State<S>) -> Response {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s.metrics.render()).into_response()
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

async fn list(
    State(s): State<S>,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
    kind: AssetKind,
) -> ApiResult {
    if let Some((k, _)) = pairs(q)?.first() {
        return Err(
            ApiError::bad_request("unknown_parameter", format!("unknown query parameter {k:?}")).field(k.clone())
        );
    }
    let items = blocking(move || Ok(s.store.assets(kind)?)).await?;
    Ok(Json(json!({ "items": items })).into_response())
}

async fn one(State(s): State<S>, Path(id): Path<String>, kind: AssetKind) -> ApiResult {
    match s.store.asset(&id)? {
        Some(r) if r.kind == kind => Ok(Json(r).into_response()),
        _ => Err(ApiError::not_found(kind.name(), &id)),
    }
}

/// Parses a query parameter as `T`, naming it on failure.
fn parse<T: std::str::FromStr>(k: &str, v: &str) -> ApiResult<T> {
    v.trim()
        .parse()
        .map_err(|_| ApiError::bad_request("invalid_parameter", format!("{k}={v:?} does not parse")).field(k))
}

fn finite(k: &str, v: &str) -> ApiResult<f64> {
    let x: f64 = parse(k, v)?;
    if x.is_finite() {
        Ok(x)
    } else {
        Err(ApiError::bad_request("invalid_parameter", format!("{k} must be finite")).field(k))
    }
}

fn numbers(k: &str, v: &str) -> ApiResult<Vec<f64>> {
    v.split(',').map(|x| finite(k, x)).collect()
}

async fn post_volume(
    State(s): State<S>,
    headers: HeaderMap,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult {
    let b = body(b)?;
    let q = pairs(q)?;
    blocking_abandonable(move |abandoned| volume_upload(&s, &headers, &q, &b, abandoned)).await
}

fn volume_upload(
    s: &AppState,
    headers: &HeaderMap,
    q: &[(String, String)],
    b: &[u8],
    abandoned: &AtomicBool,
) -> ApiResult {
    use crate::volume::{format, mitsuba, presets};
    let ct = content_type(headers);
    let max = s.config.max_voxels;
    let too_big = |dims: [usize; 3]| {
        let n = dims.iter().try_fold(1usize, |a, d| a.checked_mul(*d));
        if n.is_none_or(|n| n > max) {
            Err(ApiError::invalid("too_large", format!("dims {dims:?}: at most {max} voxels")).field("dims"))
        } else {
            Ok(())
        }
    };
    let mut name = None;
    let mut mitsuba_opts = mitsuba::Import::default();
    let mut albedo = vec![0.9];
    for (k, v) in q {
        match k.as_str() {
            "name" => name = Some(v.clone()),
            "g" => mitsuba_opts.g = finite(k, v)? as f32,
            "density_scale" => mitsuba_opts.density_scale = finite(k, v)? as f32,
            "voxel_size_mm" => mitsuba_opts.voxel_size_mm = Some(finite(k, v)?),
            "albedo" => albedo = numbers(k, v)?,
            _ => {
                return Err(
                    ApiError::bad_request("unknown_parameter", format!("unknown query parameter {k:?}")).field(k)
                );
            }
        }
    }
    if is_json(ct.as_deref()) {
        let m = json_object(headers, b)?;
        only(&m, &["preset", "name"])?;
        let p =
            m.get("preset").ok_or_else(|| ApiError::invalid("missing_field", "preset is required").field("preset"))?;
        let spec: presets::PresetSpec = serde_json::from_value(p.clone())
            .map_err(|e| ApiError::invalid("invalid_field", format!("preset: {e}")).field("preset"))?;
        too_big(spec.dims())?;
        let vol =
            presets::build(&spec).map_err(|e| ApiError::invalid("invalid_volume", e.to_string()).field("preset"))?;
        let prov = serde_json::to_string(&spec).map_err(ApiError::internal)?;
        let bytes = format::encode(&vol, Some(&prov));
        let name = str_field(&m, "name")?.map(str::to_string).or(name).unwrap_or_else(|| preset_name(&spec));
        let params = json!({"source": "preset", "preset": spec, "dims": vol.dims, "voxel_size_mm": vol.voxel_size});
        return stored(s, AssetKind::Volume, &bytes, &name, params, abandoned);
    }
    if !matches!(ct.as_deref(), None | Some("application/octet-stream")) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "volumes are application/octet-stream (srtf or Mitsuba .vol) or application/json (a preset)",
        ));
    }
    if b.starts_with(b"SRTF") {
        let f = format::decode_file(b).map_err(|e| ApiError::invalid(volume_code(&e), e.to_string()))?;
        too_big(f.volume.dims)?;
        let params = json!({"source": "srtf", "dims": f.volume.dims, "voxel_size_mm": f.volume.voxel_size,
            "provenance": f.provenance});
        return stored(s, AssetKind::Volume, b, name.as_deref().unwrap_or("volume"), params, abandoned);
    }
    if b.starts_with(b"VOL") {
        let g = mitsuba::read_grid(b).map_err(|e| ApiError::invalid(mitsuba_code(&e), e.to_string()))?;
        too_big(g.res)?;
        let al = match albedo.as_slice() {
            [a] => [*a as f32; 3],
            [r, gg, bb] => [*r as f32, *gg as f32, *bb as f32],
            _ => return Err(ApiError::bad_request("invalid_parameter", "albedo: one or three numbers").field("albedo")),
        };
        let n = g.res[0] * g.res[1] * g.res[2];
        let albedo_grid =
            mitsuba::Grid { res: g.res, channels: 3, bbox_min: g.bbox_min, bbox_max: g.bbox_max, data: al.repeat(n) };
        let vol = mitsuba::import(&g, &albedo_grid, &mitsuba_opts)
            .map_err(|e| ApiError::invalid(mitsuba_code(&e), e.to_string()))?;
        let prov = json!({"mitsuba": {"albedo": al, "g": mitsuba_opts.g, "density_scale": mitsuba_opts.density_scale}});
        let bytes = format::encode(&vol, Some(&prov.to_string()));
        let params = json!({"source": "mitsuba", "dims": vol.dims, "voxel_size_mm": vol.voxel_size, "import": prov});
        return stored(s, AssetKind::Volume, &bytes, name.as_deref().unwrap_or("mitsuba volume"), params, abandoned);
    }
    Err(ApiError::invalid("unrecognized_format", "neither an srtf volume (SRTF VOL) nor a Mitsuba .vol grid (VOL)"))
}

fn preset_name(spec: &crate::volume::presets::PresetSpec) -> String {
    serde_json::to_value(spec)
        .ok()
        .and_then(|v| v.get("name").and_then(|n| n.as_str()).map(str::to_string))
        .unwrap_or_else(|| "preset".into())
}

fn volume_code(e: &crate::volume::format::VolumeFileError) -> &'static str {
    use crate::asset::AssetError;
    use crate::volume::format::VolumeFileError as E;
    match e {
        E::Asset(AssetError::Truncated(_)) => "truncated",
        E::Asset(AssetError::Checksum) => "checksum_mismatch",
        E::Asset(_) => "malformed_volume",
        _ => "invalid_volume",
    }
}

fn mitsuba_code(e: &crate::volume::mitsuba::MitsubaError) -> &'static str {
    use crate::volume::mitsuba::MitsubaError as E;
    match e {
        E::Truncated { .. } => "truncated",
        E::Resolution(_) | E::Dims(_) => "too_large",
        E::BadMagic(_)
        | E::Version(_)
        | E::Encoding(_)
        | E::Channels(_)
        | E::TrailingBytes { .. }
        | E::DataLength { .. } => "malformed_volume",
        _ => "invalid_volume",
    }
}

async fn post_mesh(
    State(s): State<S>,
    headers: HeaderMap,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult {
    let b = body(b)?;
    let q = pairs(q)?;
    blocking_abandonable(move |abandoned| mesh_upload(&s, &headers, &q, &b, abandoned)).await
}

fn mesh_upload(
    s: &AppState,
    headers: &HeaderMap,
    q: &[(String, String)],
    b: &[u8],
    abandoned: &AtomicBool,
) -> ApiResult {
    use crate::mesh::{Format as MF, ImportOptions, MeshError};
    let mut format = match content_type(headers).as_deref() {
        None | Some("application/octet-stream") | Some("text/plain") => None,
        Some("model/obj") => Some(MF::Obj),
        Some("application/ply") | Some("model/ply") => Some(MF::Ply),
        Some("model/gltf+json") | Some("model/gltf-binary") => Some(MF::Gltf),
        Some(other) => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!(
                    "{other}: meshes are model/obj, model/ply, model/gltf+json, model/gltf-binary or application/octet-stream"
                ),
            ));
        }
    };
    let mut opts = ImportOptions {
        max_vertices: s.config.max_mesh_vertices,
        max_triangles: s.config.max_mesh_triangles,
        ..Default::default()
    };
    let mut name = "mesh".to_string();
    for (k, v) in q {
        match k.as_str() {
            "name" => name = v.clone(),
            "scale" => opts.scale = finite(k, v)?,
            "format" => {
                format = Some(match v.as_str() {
                    "obj" => MF::Obj,
                    "ply" => MF::Ply,
                    "gltf" | "glb" => MF::Gltf,
                    _ => {
                        return Err(
                            ApiError::bad_request("invalid_parameter", "format: obj, ply, gltf or glb").field("format")
                        );
                    }
                })
            }
            _ => {
                return Err(
                    ApiError::bad_request("unknown_parameter", format!("unknown query parameter {k:?}")).field(k)
                );
            }
        }
    }
    let format = format.unwrap_or_else(|| MF::sniff(b));
    opts.label = Some(format!("upload {name:?}"));
    let (mesh, report) = crate::mesh::from_bytes(b, format, &opts).map_err(|e| {
        let code = match &e {
            MeshError::Truncated { .. } => "truncated",
            MeshError::Malformed { .. } => "malformed_mesh",
            MeshError::Unsupported { .. } => "unsupported_mesh",
            MeshError::TooLarge { .. } | MeshError::BadExtent { .. } => "too_large",
            MeshError::InvalidOption { .. } => "invalid_parameter",
            _ => "invalid_mesh",
        };
        ApiError::invalid(code, e.to_string())
    })?;
    opts.label = None;
    let params = json!({
        "format": format,
        "import": opts,
        "vertices": mesh.positions.len(),
        "triangles": mesh.triangles.len(),
        "report": report,
    });
    stored(s, AssetKind::Mesh, b, &name, params, abandoned)
}

async fn post_environment(
    State(s): State<S>,
    headers: HeaderMap,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult {
    let b = body(b)?;
    let q = pairs(q)?;
    blocking_abandonable(move |abandoned| {
        match content_type(&headers).as_deref() {
            None
            | Some("application/octet-stream")
            | Some("image/x-exr")
            | Some("image/aces")
            | Some("image/vnd.radiance") => {}
            Some(other) => {
                return Err(ApiError::new(
                    StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    "unsupported_media_type",
                    format!("{other}: environments are image/x-exr, image/vnd.radiance or application/octet-stream"),
                ));
            }
        }
        let mut name = "environment".to_string();
        for (k, v) in &q {
            match k.as_str() {
                "name" => name = v.clone(),
                _ => {
                    return Err(
                        ApiError::bad_request("unknown_parameter", format!("unknown query parameter {k:?}")).field(k)
                    );
                }
            }
        }
        let fmt = crate::envmap::EnvFormat::sniff(&b);
        let img = crate::envmap::decode(&b, None).map_err(|e| {
            if let crate::envmap::EnvError::Budget(crate::image_io::BudgetError::Busy { .. }) = e {
                return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", e.to_string()).retry_after(5);
            }
            let code = match e {
                crate::envmap::EnvError::Budget(_) => "too_large",
                crate::envmap::EnvError::Size { .. } => "too_large",
                crate::envmap::EnvError::Value { .. } => "invalid_environment",
                _ if fmt.is_none() => "unrecognized_format",
                _ => "malformed_environment",
            };
            ApiError::invalid(code, e.to_string())
        })?;
        let params = json!({"format": fmt, "width": img.width, "height": img.height});
        stored(&s, AssetKind::Environment, &b, &name, params, abandoned)
    })
    .await
}

/// 202 with the job (and `Location`), or 200 with the job and its result's records.
fn submitted(s: &AppState, r: Result<Submitted, SubmitError>) -> ApiResult {
    match r {
        Ok(Submitted::Pending(j)) => {
            let loc = format!("/v1/jobs/{}", j.record.id);
            Ok((StatusCode::ACCEPTED, [(header::LOCATION, loc)], Json(json!({ "job": j }))).into_response())
        }
        Ok(Submitted::Existing(j)) => {
            let mut result = serde_json::Map::new();
            for (role, id) in &j.record.result {
                if let Some(r) = s.store.asset(id)? {
                    result.insert(role.clone(), serde_json::to_value(r).map_err(ApiError::internal)?);
                }
            }
            Ok(Json(json!({ "job": j, "result": result })).into_response())
        }
        Err(SubmitError::Full(n)) => Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "queue_full",
            format!("the job queue is full ({n} jobs waiting); retry later"),
        )
        .retry_after(5)),
        Err(SubmitError::Quota(n)) => Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "job_quota",
            format!("this client has {n} jobs queued or running, as many as one client may; retry when one has ended"),
        )
        .retry_after(5)),
        Err(SubmitError::ShuttingDown) => {
            Err(ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the service is shutting down")
                .retry_after(5))
        }
        Err(SubmitError::Store(e)) => Err(e.into()),
    }
}

/// Checks material settings against the service's limits.
fn check_material_settings(s: &AppState, t: &crate::transport::Settings) -> ApiResult<()> {
    t.validate().map_err(|e| ApiError::invalid("invalid_settings", e.to_string()).field("settings"))?;
    let lights = (t.light_n * t.light_n) as u64;
    let work = t.photons.saturating_mul(lights);
    if t.texels[0] * t.texels[1] > s.config.max_texels || work > s.config.max_photons_total {
        return Err(ApiError::invalid(
            "too_large",
            format!(
                "settings ask for {} texels and {work} photons in all; this service allows at most {} and {}",
                t.texels[0] * t.texels[1],
                s.config.max_texels,
                s.config.max_photons_total
            ),
        )
        .field("settings"));
    }
    Ok(())
}

/// The client address of a request (the accept loop records it; absent
/// when the router is driven without one, as in unit tests).
type Client = Option<axum::Extension<axum::extract::ConnectInfo<std::net::SocketAddr>>>;

fn client_ip(c: &Client) -> Option<std::net::IpAddr> {
    c.as_ref().map(|axum::Extension(axum::extract::ConnectInfo(a))| a.ip())
}

async fn post_material(
    State(s): State<S>,
    client: Client,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult {
    let client = client_ip(&client);
    let b = body(b)?;
    blocking(move || {
        let m = json_object(&headers, &b)?;
        only(&m, &["volume", "settings", "name"])?;
        let volume = str_field(&m, "volume")?
            .ok_or_else(|| ApiError::invalid("missing_field", "volume is required").field("volume"))?;
        let vrec = reference(&s, AssetKind::Volume, volume, "volume")?;
        let mut t: crate::transport::Settings = settings(&m, "settings", &crate::transport::Settings::default())?;
        // Each estimator has its own default photon count (16000 for the
        // gather, 4000 for the photon estimator, as `srtf precompute`).
        if m.get("settings").and_then(|o| o.get("photons")).is_none() {
            t.photons = crate::transport::default_photons(t.estimator);
        }
        // The default light group is all the lights, whatever `light_n`.
        if m.get("settings").and_then(|o| o.get("light_group")).is_none() {
            t.light_group = t.light_n * t.light_n;
        }
        check_material_settings(&s, &t)?;
        let name = str_field(&m, "name")?.map_or_else(|| format!("material of {}", vrec.name), str::to_string);
        submitted(&s, s.jobs.submit_as(JobSpec::Material { volume: vrec.id, settings: t }, &name, client))
    })
    .await
}

async fn post_object(
    State(s): State<S>,
    client: Client,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult {
    let client = client_ip(&client);
    let b = body(b)?;
    blocking(move || {
        let m = json_object(&headers, &b)?;
        only(&m, &["mesh", "builtin", "material", "core", "settings", "name"])?;
        let mesh = match (str_field(&m, "mesh")?, str_field(&m, "builtin")?) {
            (Some(id), None) => MeshSource::Asset(reference(&s, AssetKind::Mesh, id, "mesh")?.id),
            (None, Some(b)) => match crate::mesh::Builtin::from_name(b) {
                Some(_) => MeshSource::Builtin(b.to_string()),
                None => {
                    return Err(ApiError::invalid(
                        "invalid_field",
                        format!("unknown built-in {b:?} (slab, sphere, torus, shape)"),
                    )
                    .field("builtin"));
                }
            },
            (Some(_), Some(_)) => {
                return Err(ApiError::invalid("invalid_field", "give mesh or builtin, not both").field("mesh"));
            }
            (None, None) => {
                return Err(ApiError::invalid("missing_field", "mesh (an id) or builtin is required").field("mesh"));
            }
        };
        let material = str_field(&m, "material")?
            .ok_or_else(|| ApiError::invalid("missing_field", "material is required").field("material"))?;
        let material = reference(&s, AssetKind::Material, material, "material")?.id;
        let core_v = match m.get("core") {
            None => json!({"measured": "marble"}),
            Some(Value::String(n)) => json!({ "measured": n }),
            Some(v) => v.clone(),
        };
        let spec: crate::scene::CoreSpec = serde_json::from_value(core_v)
            .map_err(|e| ApiError::invalid("invalid_field", format!("core: {e}")).field("core"))?;
        let core = match spec.resolve() {
            Ok(Some(c)) => c,
            Ok(None) => {
                return Err(ApiError::invalid("invalid_field", "an object needs a scattering core, not an absorber")
                    .field("core"));
            }
            Err((f, msg)) => {
                return Err(ApiError::invalid("invalid_field", format!("core.{f}: {msg}")).field(format!("core.{f}")));
            }
        };
        let st: crate::object::ObjectSettings = settings(&m, "settings", &crate::object::ObjectSettings::default())?;
        st.core.validate().map_err(|e| ApiError::invalid("invalid_settings", e.to_string()).field("settings.core"))?;
        st.transfer
            .validate()
            .map_err(|e| ApiError::invalid("invalid_settings", e.to_string()).field("settings.transfer"))?;
        let name = match (str_field(&m, "name")?, &mesh) {
            (Some(n), _) => n.to_string(),
            (None, MeshSource::Builtin(b)) => b.clone(),
            (None, MeshSource::Asset(id)) => s.store.asset(id)?.map_or_else(|| "object".into(), |r| r.name),
        };
        submitted(&s, s.jobs.submit_as(JobSpec::Object { mesh, material, core, settings: st }, &name, client))
    })
    .await
}

async fn list_jobs(State(s): State<S>) -> ApiResult {
    let items = blocking(move || Ok(s.jobs.list()?)).await?;
    Ok(Json(json!({ "items": items })).into_response())
}

async fn get_job(State(s): State<S>, Path(id): Path<String>) -> ApiResult {
    let j = s.jobs.get(&id)?.ok_or_else(|| ApiError::not_found("job", &id))?;
    Ok(Json(j).into_response())
}

async fn cancel_job(State(s): State<S>, Path(id): Path<String>) -> ApiResult {
    match blocking(move || Ok(s.jobs.cancel(&id))).await? {
        Ok(j) => Ok(Json(j).into_response()),
        Err(CancelError::NotFound(id)) => Err(ApiError::not_found("job", &id)),
        Err(CancelError::Ended(id, st)) => Err(ApiError::new(
            StatusCode::CONFLICT,
            "job_ended",
            format!("job {id} has already ended ({})", serde_json::to_value(st).unwrap_or_default()),
        )),
        Err(CancelError::Store(e)) => Err(e.into()),
    }
}

/// Server-Sent Events: the job's JSON whenever it changes (at most four
/// times a second), event `progress` while it runs, then one event named
/// after its final state, and the stream ends.
async fn job_events(
    State(s): State<S>,
    Path(id): Path<String>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    s.jobs.get(&id)?.ok_or_else(|| ApiError::not_found("job", &id))?;
    let stream = futures_util::stream::unfold((s, id, None::<String>, false), |(s, id, last, ended)| async move {
        if ended || !s.ready.load(std::sync::atomic::Ordering::Relaxed) {
            return None;
        }
        loop {
            if last.is_some() {
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            // Shutdown ends the stream within one poll, so that an open
            // stream on a queued job does not hold the drain.
            if !s.ready.load(std::sync::atomic::Ordering::Relaxed) {
                return None;
            }
            let view: Option<JobView> = s.jobs.get(&id).ok().flatten();
            let Some(view) = view else {
                let ev = Event::default().event("error").data("{\"code\":\"not_found\"}");
                return Some((Ok(ev), (s, id, None, true)));
            };
            let terminal = view.record.state.is_terminal();
            let data = serde_json::to_string(&view).unwrap_or_default();
            if terminal || last.as_deref() != Some(&data) {
                let name = if terminal {
                    serde_json::to_value(view.record.state)
                        .ok()
                        .and_then(|v| v.as_str().map(str::to_string))
                        .unwrap_or_default()
                } else {
                    "progress".to_string()
                };
                let ev = Event::default().event(name).data(data.clone());
                return Some((Ok(ev), (s, id, Some(data), terminal)));
            }
            if last.is_none() {
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// Parses the frame query: returns the parameters and the format (if given).
pub fn frame_params(q: &[(String, String)], cfg: &super::Config) -> ApiResult<(FrameParams, Option<Format>)> {
    let mut p = FrameParams::default();
    let (mut format, mut lights, mut env, mut mode) = (None, Vec::new(), None, None);
    let (mut yaw, mut window) = (None, None);
    let (mut distance, mut fov, mut view_height) = (None, None, None);
    let bad = |k: &str, m: String| ApiError::bad_request("invalid_parameter", format!("{k}: {m}")).field(k);
    for (k, v) in q {
        match k.as_str() {
            "width" => p.width = parse(k, v)?,
            "height" => p.height = parse(k, v)?,
            "azimuth" => p.azimuth_deg = finite(k, v)?,
            "elevation" => p.elevation_deg = finite(k, v)?,
            "distance" => distance = Some(finite(k, v)?),
            "fov" => fov = Some(finite(k, v)?),
            "view_height" => view_height = Some(finite(k, v)?),
            "exposure" => p.exposure = finite(k, v)? as f32,
            "shadows" => {
                p.shadows = match v.as_str() {
                    "1" | "true" | "on" => true,
                    "0" | "false" | "off" => false,
                    _ => return Err(bad(k, "1/true/on or 0/false/off".into())),
                }
            }
            "yaw" => yaw = Some(finite(k, v)?),
            "pan" => match numbers(k, v)?.as_slice() {
                [x, y] if x.abs() <= 100.0 && y.abs() <= 100.0 => p.pan = [*x, *y],
                _ => return Err(bad(k, "x,y in view heights, each within [-100, 100]".into())),
            },
            "magnify" => {
                p.magnify = finite(k, v)?;
                if !(0.01..=100.0).contains(&p.magnify) {
                    return Err(bad(k, "must be within [0.01, 100]".into()));
                }
            }
            "window" => {
                window = Some(match v.as_str() {
                    "sinc4" => crate::envmap::WindowSpec::Sinc4,
                    "none" => crate::envmap::WindowSpec::None,
                    _ => match v.strip_prefix("laplacian:").map(|l| finite(k, l)) {
                        Some(Ok(lambda)) if lambda >= 0.0 => crate::envmap::WindowSpec::Laplacian { lambda },
                        _ => return Err(bad(k, "sinc4, none or laplacian:<lambda >= 0>".into())),
                    },
                })
            }
            "mode" => mode = Some(v.clone()),
            "env" | "environment" => env = Some(v.clone()),
            "light" => {
                let n = numbers(k, v)?;
                let (d, e) = match n.as_slice() {
                    [x, y, z] => ([*x, *y, *z], [1.0f32; 3]),
                    [x, y, z, e] => ([*x, *y, *z], [*e as f32; 3]),
                    [x, y, z, r, g, b] => ([*x, *y, *z], [*r as f32, *g as f32, *b as f32]),
                    _ => return Err(bad(k, "x,y,z, x,y,z,e or x,y,z,r,g,b".into())),
                };
                if d.iter().map(|x| x * x).sum::<f64>() < 1e-12 {
                    return Err(bad(k, "the direction must be non-zero".into()));
                }
                if e.iter().any(|x| !(x.is_finite() && *x >= 0.0 && *x <= 1e6)) {
                    return Err(bad(k, "irradiance must be within [0, 1e6]".into()));
                }
                lights.push(Light { direction: normalize(d), irradiance: e });
            }
            "format" => {
                format = Some(match v.as_str() {
                    "png" => Format::Png,
                    "exr" => Format::Exr,
                    _ => return Err(bad(k, "png or exr".into())),
                })
            }
            _ => {
                return Err(
                    ApiError::bad_request("unknown_parameter", format!("unknown query parameter {k:?}")).field(k)
                );
            }
        }
    }
    for (k, n) in [("width", p.width), ("height", p.height)] {
        if n == 0 {
            return Err(ApiError::invalid("out_of_range", format!("{k} must be at least 1")).field(k));
        }
        if n > cfg.max_frame_side {
            return Err(
                ApiError::invalid("too_large", format!("{k} must be within 1..={}", cfg.max_frame_side)).field(k)
            );
        }
    }
    if p.width * p.height > cfg.max_frame_pixels {
        return Err(
            ApiError::invalid("too_large", format!("at most {} pixels per frame", cfg.max_frame_pixels)).field("width")
        );
    }
    if !(-89.0..=89.0).contains(&p.elevation_deg) {
        return Err(bad("elevation", "must be within [-89, 89] degrees".into()));
    }
    p.azimuth_deg = p.azimuth_deg.rem_euclid(360.0);
    if !(-30.0..=30.0).contains(&p.exposure) {
        return Err(bad("exposure", "must be within [-30, 30] stops".into()));
    }
    if lights.len() > crate::render::MAX_LIGHTS {
        return Err(bad("light", format!("at most {} lights", crate::render::MAX_LIGHTS)));
    }
    if !lights.is_empty() {
        p.lights = lights;
    }
    p.projection = match (distance, view_height) {
        (Some(_), Some(_)) => {
            return Err(bad("distance", "give distance (perspective) or view_height (orthographic), not both".into()));
        }
        (Some(d), None) => {
            if !(d > 0.0 && d <= 1e6) {
                return Err(bad("distance", "must be within (0, 1e6] mm".into()));
            }
            let f = fov.unwrap_or(40.0);
            if !(f > 0.5 && f < 170.0) {
                return Err(bad("fov", "must be within (0.5, 170) degrees".into()));
            }
            Projection::Perspective { distance_mm: d, fov_y_deg: f }
        }
        (None, h) => {
            if h.is_some_and(|h| !(h > 0.0 && h <= 1e6)) {
                return Err(bad("view_height", "must be within (0, 1e6] mm".into()));
            }
            Projection::Orthographic { view_height_mm: h }
        }
    };
    p.mode = match (mode.as_deref(), env) {
        (None | Some("local"), None) => Mode::Local,
        (None | Some("environment"), Some(e)) => {
            if !is_id(&e) {
                return Err(ApiError::bad_request("invalid_parameter", "env must be an environment id").field("env"));
            }
            Mode::Environment {
                environment: e,
                yaw_deg: yaw.unwrap_or(0.0),
                window: window.unwrap_or(crate::envmap::WindowSpec::Sinc4),
            }
        }
        (Some("environment"), None) => return Err(bad("env", "mode=environment needs env=<environment id>".into())),
        (Some("local"), Some(_)) => return Err(bad("env", "env is only for mode=environment".into())),
        (Some(m), _) => return Err(bad("mode", format!("{m:?}: local or environment"))),
    };
    if matches!(p.mode, Mode::Local) && (yaw.is_some() || window.is_some()) {
        return Err(bad(if yaw.is_some() { "yaw" } else { "window" }, "only for mode=environment".into()));
    }
    Ok((p, format))
}

/// The format a request asks for: the query's, else the first of `Accept` we make, else PNG.
fn negotiate(q: Option<Format>, h: &HeaderMap) -> ApiResult<Format> {
    if let Some(f) = q {
        return Ok(f);
    }
    let Some(accept) = h.get(header::ACCEPT).and_then(|v| v.to_str().ok()) else { return Ok(Format::Png) };
    for part in accept.split(',') {
        match part.split(';').next().unwrap_or("").trim() {
            "image/png" | "image/*" | "*/*" => return Ok(Format::Png),
            "image/x-exr" | "image/aces" => return Ok(Format::Exr),
            _ => {}
        }
    }
    Err(ApiError::new(StatusCode::NOT_ACCEPTABLE, "not_acceptable", "frames are image/png or image/x-exr"))
}

/// The ETag of a frame: object, renderer, parameters and format.
fn etag(s: &AppState, id: &str, params: &FrameParams, format: Format) -> ApiResult<String> {
    let mut h = blake3::Hasher::new();
    h.update(id.as_bytes());
    h.update(s.renderer.name().as_bytes());
    h.update(serde_json::to_string(&(params, format)).map_err(ApiError::internal)?.as_bytes());
    Ok(format!("\"{}\"", &h.finalize().to_hex()[..32]))
}

async fn frame(
    State(s): State<S>,
    Path(id): Path<String>,
    headers: HeaderMap,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> ApiResult {
    let (params, fq) = frame_params(&pairs(q)?, &s.config)?;
    let format = negotiate(fq, &headers)?;
    match s.store.asset(&id)? {
        Some(r) if r.kind == AssetKind::Object => {}
        _ => return Err(ApiError::not_found("object", &id)),
    }
    if let Mode::Environment { environment, .. } = &params.mode {
        reference(&s, AssetKind::Environment, environment, "env")?;
    }
    let etag = etag(&s, &id, &params, format)?;
    let matches = headers.get(header::IF_NONE_MATCH).and_then(|v| v.to_str().ok()).is_some_and(|v| {
        v.split(',').any(|t| t.trim() == etag || t.trim() == "*" || t.trim().trim_start_matches("W/") == etag)
    });
    if matches {
        return Ok((StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response());
    }
    let out = super::frames::render(&s, &id, &params, format).await?;
    let h = [
        (header::CONTENT_TYPE, HeaderValue::from_static(format.mime())),
        (header::ETAG, HeaderValue::from_str(&etag).map_err(ApiError::internal)?),
        (header::CACHE_CONTROL, HeaderValue::from_static("public, max-age=86400")),
        (header::VARY, HeaderValue::from_static("accept")),
        (HeaderName::from_static("server-timing"), server_timing(&out.times)),
    ];
    Ok((h, out.bytes).into_response())
}

/// The frame's times as a `Server-Timing` header (ms).
fn server_timing(t: &super::frames::Times) -> HeaderValue {
    let v = format!(
        "prepare;dur={:.2}, render;dur={:.2}, readback;dur={:.2}, encode;dur={:.2}, total;dur={:.2}",
        t.prepare_ms, t.render_ms, t.readback_ms, t.encode_ms, t.total_ms
    );
    HeaderValue::from_str(&v).unwrap_or_else(|_| HeaderValue::from_static("total"))
}

/// `POST /v1/objects/{id}/frame`: a frame described by a scene document
/// ([`super::scene_frame`]); the format by `?format=` or `Accept`.
async fn frame_post(
    State(s): State<S>,
    Path(id): Path<String>,
    headers: HeaderMap,
    q: Result<Query<Vec<(String, String)>>, QueryRejection>,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult {
    let b = body(b)?;
    let mut fq = None;
    for (k, v) in pairs(q)? {
        match (k.as_str(), v.as_str()) {
            ("format", "png") => fq = Some(Format::Png),
            ("format", "exr") => fq = Some(Format::Exr),
            ("format", _) => {
                return Err(ApiError::bad_request("invalid_parameter", "format: png or exr").field("format"));
            }
            _ => {
                return Err(
                    ApiError::bad_request("unknown_parameter", format!("unknown query parameter {k:?}")).field(k)
                );
            }
        }
    }
    let format = negotiate(fq, &headers)?;
    let m = json_object(&headers, &b)?;
    match s.store.asset(&id)? {
        Some(r) if r.kind == AssetKind::Object => {}
        _ => return Err(ApiError::not_found("object", &id)),
    }
    let sf = super::scene_frame::parse(&s, m)?;
    let out = super::frames::render_with(&s, &id, sf.env, sf.exposure, format, sf.build).await?;
    let h = [
        (header::CONTENT_TYPE, HeaderValue::from_static(format.mime())),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
        (HeaderName::from_static("server-timing"), server_timing(&out.times)),
    ];
    Ok((h, out.bytes).into_response())
}
