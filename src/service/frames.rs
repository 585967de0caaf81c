//! The one path every frame takes (`GET .../frame`, `POST .../frame` and
//! the WebSocket stream): a render slot, the decoded object and its
//! compressed material (cached), the environment's SH projection (cached
//! per environment and settings), the renderer, then the encoder.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::http::StatusCode;
use glam::DVec3;
use serde::Serialize;

use super::AppState;
use super::error::ApiError;
use super::render::{Format, FrameError, FrameParams, Mode, Prepared};
use super::store::{AssetKind, Store, StoreError};
use crate::compress::Compressed;
use crate::envmap::{EnvSettings, EnvSh, WindowSpec};
use crate::image_io::Image;
use crate::object::ObjectAsset;

/// Runs blocking work off the async threads.
pub(crate) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f).await.map_err(ApiError::internal)?
}

/// [`blocking`] for work that ends by storing something: `f` is given a
/// flag that is set when the request waiting for it is dropped (its time
/// limit passed, or the client went away), so that it stores nothing for
/// a request that has already been answered.
pub(crate) async fn blocking_abandonable<T: Send + 'static>(
    f: impl FnOnce(&std::sync::atomic::AtomicBool) -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    use std::sync::atomic::{AtomicBool, Ordering};
    /// Sets the flag unless disarmed: dropped with the request's future.
    struct OnDrop(Arc<AtomicBool>, bool);
    impl Drop for OnDrop {
        fn drop(&mut self) {
            if !self.1 {
                self.0.store(true, Ordering::Relaxed);
            }
        }
    }
    let flag = Arc::new(AtomicBool::new(false));
    let mut guard = OnDrop(flag.clone(), false);
    let r = tokio::task::spawn_blocking(move || f(&flag)).await;
    guard.1 = true;
    r.map_err(ApiError::internal)?
}

/// A decoded object and its compressed material, ready to render.
pub struct Loaded {
    /// The object.
    pub object: Arc<ObjectAsset>,
    /// Its material, compressed for the renderer.
    pub material: Arc<Compressed>,
    /// The compressed material's asset id.
    pub material_id: String,
    /// Centre of the object's bounding sphere, world frame, mm.
    pub centre: DVec3,
    /// Radius of the bounding sphere, mm.
    pub radius: f64,
}

/// The compressed material of the material `material` (content id): the
/// one the material job stored, or, for a material stored without one,
/// compressed now with the default options and stored.
fn compressed_of(store: &Store, material: &str) -> Result<(Compressed, String), ApiError> {
    let found = store
        .assets(AssetKind::Compressed)?
        .into_iter()
        .rev()
        .find(|r| r.parameters.get("material").and_then(|m| m.as_str()) == Some(material));
    if let Some(r) = found {
        match store.read(AssetKind::Compressed, &r.id) {
            Ok(bytes) => {
                let (c, _) = Compressed::decode(&bytes).map_err(ApiError::internal)?;
                return Ok((c, r.id));
            }
            // A damaged compressed form is made again from its material
            // below; compression is deterministic, so storing it repairs
            // the blob under the same id when the job used the defaults.
            Err(StoreError::Corrupt(id)) => {
                tracing::warn!(compressed = %id, material, "compressed material damaged: compressing it again");
            }
            Err(e) => return Err(e.into()),
        }
    }
    let mb = store.read(AssetKind::Material, material).map_err(|e| match e {
        StoreError::Missing(m) => ApiError::internal(format!("the object's material {m} is missing")),
        e => e.into(),
    })?;
    let (tables, _, _) = crate::transport::material::Tables::decode(&mb).map_err(ApiError::internal)?;
    let opts = crate::compress::Options::default();
    let c = crate::compress::compress(&tables, Some(material), &opts).map_err(ApiError::internal)?;
    let rec = store.put(
        AssetKind::Compressed,
        &c.encode(),
        "compressed material",
        serde_json::json!({"material": material, "options": opts}),
    )?;
    tracing::info!(material, compressed = %rec.id, "compressed a material stored without its compressed form");
    Ok((c, rec.id))
}

/// A small least-recently-used cache of decoded objects. Concurrent
/// requests for an object not yet loaded load it once: the others wait for
/// that load (decoding, and compressing a material stored without its
/// compressed form, take seconds; a stream's frames in flight and several
/// clients ask at once).
pub struct ObjectCache {
    capacity: usize,
    entries: Mutex<Vec<(String, Arc<Loaded>)>>,
    loading: Mutex<HashMap<String, Arc<Mutex<()>>>>,
}

impl ObjectCache {
    /// An empty cache of at most `capacity` objects.
    pub fn new(capacity: usize) -> ObjectCache {
        ObjectCache { capacity: capacity.max(1), entries: Mutex::new(Vec::new()), loading: Mutex::new(HashMap::new()) }
    }

    fn cached(&self, id: &str) -> Option<Arc<Loaded>> {
        let mut e = self.entries.lock().unwrap();
        let i = e.iter().position(|(k, _)| k == id)?;
        let hit = e.remove(i);
        let v = hit.1.clone();
        e.push(hit);
        Some(v)
    }

    /// The object `id`, decoded (from the cache, or the store). Blocking.
    pub fn get(&self, store: &Store, id: &str) -> Result<Arc<Loaded>, ApiError> {
        if let Some(v) = self.cached(id) {
            return Ok(v);
        }
        // One load per id: the first caller loads, the others wait on its
        // gate and then find the object cached (or load it themselves if
        // that load failed).
        let gate = self.loading.lock().unwrap().entry(id.to_string()).or_default().clone();
        let _loading = gate.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(v) = self.cached(id) {
            return Ok(v);
        }
        // This gate goes once this load ends, loaded or failed (not a newer
        // gate of the same id: after a failed load, a caller that waited on
        // the old gate loads under it while newer callers share a new one).
        type Gates = Mutex<HashMap<String, Arc<Mutex<()>>>>;
        struct Done<'a>(&'a Gates, &'a str, &'a Arc<Mutex<()>>);
        impl Drop for Done<'_> {
            fn drop(&mut self) {
                let mut gates = self.0.lock().unwrap_or_else(|e| e.into_inner());
                if gates.get(self.1).is_some_and(|g| Arc::ptr_eq(g, self.2)) {
                    gates.remove(self.1);
                }
            }
        }
        let _done = Done(&self.loading, id, &gate);
        let bytes = store.read(AssetKind::Object, id)?;
        let (object, _) = ObjectAsset::decode(&bytes).map_err(ApiError::internal)?;
        let (material, material_id) = compressed_of(store, &object.header.material_id)?;
        let (centre, radius) = crate::render::bounds(&object.mesh);
        let v =
            Arc::new(Loaded { object: Arc::new(object), material: Arc::new(material), material_id, centre, radius });
        let mut e = self.entries.lock().unwrap();
        e.push((id.to_string(), v.clone()));
        while e.len() > self.capacity {
            e.remove(0);
        }
        Ok(v)
    }
}

/// Decoded environment maps (a few) and their SH projections (per map and
/// settings).
#[derive(Default)]
pub struct EnvCache {
    maps: Mutex<Vec<(String, Arc<Image>)>>,
    projections: Mutex<HashMap<String, Arc<EnvSh>>>,
}

/// Decoded maps kept.
const ENV_MAPS: usize = 4;
/// Projections kept (the cache is emptied when it is full).
const ENV_PROJECTIONS: usize = 256;

impl EnvCache {
    /// The SH projection of environment `id` with `settings`. Blocking.
    pub fn sh(&self, store: &Store, id: &str, settings: &EnvSettings) -> Result<Arc<EnvSh>, ApiError> {
        let key = format!("{id}/{}/{:?}/{:016x}", settings.bands, settings.window, settings.yaw_deg.to_bits());
        if let Some(p) = self.projections.lock().unwrap().get(&key) {
            return Ok(p.clone());
        }
        let map = self.map(store, id)?;
        let sh = crate::envmap::project(&map, settings)
            .map_err(|e| ApiError::invalid("invalid_parameter", e.to_string()).field("environment"))?;
        let sh = Arc::new(sh);
        let mut p = self.projections.lock().unwrap();
        if p.len() >= ENV_PROJECTIONS {
            p.clear();
        }
        p.insert(key, sh.clone());
        Ok(sh)
    }

    /// How many projections are cached (for tests).
    pub fn projections(&self) -> usize {
        self.projections.lock().unwrap().len()
    }

    fn map(&self, store: &Store, id: &str) -> Result<Arc<Image>, ApiError> {
        {
            let mut m = self.maps.lock().unwrap();
            if let Some(i) = m.iter().position(|(k, _)| k == id) {
                let hit = m.remove(i);
                let v = hit.1.clone();
                m.push(hit);
                return Ok(v);
            }
        }
        let bytes = store.read(AssetKind::Environment, id)?;
        let img = Arc::new(crate::envmap::decode(&bytes, None).map_err(|e| match e {
            crate::envmap::EnvError::Budget(crate::image_io::BudgetError::Busy { .. }) => {
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", e.to_string()).retry_after(5)
            }
            e => ApiError::internal(e),
        })?);
        let mut m = self.maps.lock().unwrap();
        m.push((id.to_string(), img.clone()));
        while m.len() > ENV_MAPS {
            m.remove(0);
        }
        Ok(img)
    }
}

/// An encoded frame and where its time went.
pub struct Encoded {
    /// The PNG or EXR bytes.
    pub bytes: Vec<u8>,
    /// The times.
    pub times: Times,
}

/// Where a frame's time went, ms.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Times {
    /// Waiting for a render slot, loading and preparing (decoding on a cache miss, SH projection).
    pub prepare_ms: f64,
    /// The renderer (on the GPU: uploads of non-resident assets, passes and the GPU's own time).
    pub render_ms: f64,
    /// Reading the frame back from the GPU.
    pub readback_ms: f64,
    /// Encoding PNG or EXR.
    pub encode_ms: f64,
    /// All of it.
    pub total_ms: f64,
}

/// Maps a renderer's error to a problem document.
pub fn frame_error(e: FrameError) -> ApiError {
    match e {
        FrameError::Invalid { field, message } => ApiError::invalid("invalid_parameter", message).field(field),
        FrameError::Busy(m) => {
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "gpu_busy", format!("{m}; retry")).retry_after(1)
        }
        FrameError::Failed(m) => ApiError::internal(m),
    }
}

/// An environment a frame is lit by.
#[derive(Clone, Debug)]
pub struct EnvRef {
    /// The environment asset's id.
    pub id: String,
    /// Rotation about world +Y, degrees.
    pub yaw_deg: f64,
    /// SH ringing window.
    pub window: WindowSpec,
    /// Radiance multiplier.
    pub scale: f64,
}

/// Builds the renderer's parameters from the loaded object and the
/// environment's SH vector (environment mode).
pub type Build = Box<dyn FnOnce(&Loaded, Option<EnvSh>) -> Result<crate::render::FrameParams, ApiError> + Send>;

/// Renders object `id` with the orbit `params` and encodes it as `format`.
pub async fn render(s: &Arc<AppState>, id: &str, params: &FrameParams, format: Format) -> Result<Encoded, ApiError> {
    let r = render_image(s, id, params).await?;
    encode(s, r, format, params.exposure).await
}

/// Renders object `id` with the parameters `build` makes and encodes it as `format`.
pub async fn render_with(
    s: &Arc<AppState>,
    id: &str,
    env: Option<EnvRef>,
    exposure: f32,
    format: Format,
    build: Build,
) -> Result<Encoded, ApiError> {
    let r = render_image_with(s, id, env, build).await?;
    encode(s, r, format, exposure).await
}

/// A rendered frame not yet encoded, holding its render slot.
pub struct Rendered {
    frame: super::render::Rendered,
    permit: tokio::sync::OwnedSemaphorePermit,
    t0: Instant,
    prepare_ms: f64,
}

/// Renders object `id` (orbit `params`); [`encode`] finishes the frame. The
/// stream encodes one frame while it renders the next.
pub async fn render_image(s: &Arc<AppState>, id: &str, params: &FrameParams) -> Result<Rendered, ApiError> {
    let env = match &params.mode {
        Mode::Local => None,
        Mode::Environment { environment, yaw_deg, window } => {
            Some(EnvRef { id: environment.clone(), yaw_deg: *yaw_deg, window: *window, scale: 1.0 })
        }
    };
    let p = params.clone();
    let build: Build = Box::new(move |l, e| Ok(p.to_render(l.centre, l.radius, e)));
    render_image_with(s, id, env, build).await
}

/// Encodes a rendered frame as `format` (off the async threads) and frees
/// its render slot.
pub async fn encode(s: &Arc<AppState>, r: Rendered, format: Format, exposure: f32) -> Result<Encoded, ApiError> {
    let Rendered { frame, permit, t0, prepare_ms } = r;
    let t2 = Instant::now();
    let bytes =
        blocking(move || format.encode(&frame.image, exposure).map_err(ApiError::internal).map(|b| (b, frame))).await;
    drop(permit);
    let (bytes, r) = bytes?;
    let t3 = Instant::now();
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    s.metrics.frame(format.name(), (t3 - t0).as_secs_f64());
    s.metrics.set_gpu_resident(s.renderer.resident_bytes());
    let times = Times {
        prepare_ms,
        render_ms: r.render_ms,
        readback_ms: r.readback_ms,
        encode_ms: ms(t2, t3),
        total_ms: ms(t0, t3),
    };
    Ok(Encoded { bytes, times })
}

/// Renders object `id` with the parameters `build` makes, not yet encoded.
async fn render_image_with(
    s: &Arc<AppState>,
    id: &str,
    env: Option<EnvRef>,
    build: Build,
) -> Result<Rendered, ApiError> {
    let t0 = Instant::now();
    let permit = tokio::time::timeout(s.config.render_wait, s.render_slots.clone().acquire_owned())
        .await
        .map_err(|_| {
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", "all render slots are busy; retry").retry_after(1)
        })?
        .map_err(ApiError::internal)?;
    let (s2, id2) = (s.clone(), id.to_string());
    let ticket = super::render::Ticket::new(Some(s.metrics.clone()));
    let _waiting = ticket.guard();
    let prepared = blocking(move || {
        let loaded = s2.cache.get(&s2.store, &id2)?;
        let sh = match env {
            None => None,
            Some(e) => {
                let settings =
                    EnvSettings { bands: loaded.object.transfer_bands(), window: e.window, yaw_deg: e.yaw_deg };
                let mut sh = (*s2.environments.sh(&s2.store, &e.id, &settings)?).clone();
                if e.scale != 1.0 {
                    sh.coeffs.iter_mut().flatten().for_each(|c| *c *= e.scale);
                }
                Some(sh)
            }
        };
        let params = build(&loaded, sh)?;
        Ok(Prepared {
            object_id: id2,
            material_id: loaded.material_id.clone(),
            object: loaded.object.clone(),
            material: loaded.material.clone(),
            params,
            ticket,
        })
    })
    .await?;
    let t1 = Instant::now();
    let frame = s.renderer.render(prepared).await.map_err(frame_error)?;
    Ok(Rendered { frame, permit, t0, prepare_ms: (t1 - t0).as_secs_f64() * 1e3 })
}
