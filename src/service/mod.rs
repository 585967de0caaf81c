//! The network rendering service (`srtf serve`): a REST API over the
//! precompute stages and the renderer, with a persistent store and a job
//! queue.
//!
//! # Shape
//! - [`store`]: content-addressed blobs in the data directory and metadata
//!   in redb. Same bytes, same id, stored once.
//! - [`jobs`]: a bounded queue and a pool of worker threads running the
//!   precomputes ([`work`]), every state change persisted.
//! - [`api`]: the axum handlers under `/v1`, problem documents ([`error`]),
//!   Server-Sent Events of job progress.
//! - [`render`]: frames behind the [`render::FrameRenderer`] trait (CPU
//!   model renderer now; the GPU renderer later) and the PNG/EXR encoders.
//! - [`metrics`]: Prometheus text at `/metrics`.
//!
//! [`Service::start`] opens the store, recovers interrupted jobs and starts
//! the workers; [`app`] is the router (tests drive it on a real listener);
//! [`serve`] runs it until a shutdown future resolves.
//!
//! # Why redb
//! An embedded, pure-Rust, ACID key-value store: nothing to install or run
//! beside the binary, no C toolchain (unlike SQLite bindings), and a commit
//! is durable when it returns (copy-on-write B-trees with an fsync'd commit
//! slot), which is exactly what "kill it at any moment" needs. Records are
//! small JSON values, so a key-value store is enough.
//!
//! # Durability guarantees
//! - A completed asset survives any kill: its blob is fsynced and renamed
//!   into place (and the directory fsynced) before its record is committed;
//!   reads re-hash the blob and refuse a mismatch.
//! - A job is persisted `queued` before the submission is answered; its
//!   result is committed only after its assets are. On start, jobs left
//!   `queued` or `running` are queued again (material jobs resume from their
//!   per-unit checkpoints), or failed with the reason when an input is gone.
//! - Progress fractions are in memory only (they are recomputed when a job resumes).

pub mod api;
pub mod error;
pub mod jobs;
pub mod metrics;
pub mod render;
pub mod store;
pub mod work;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use self::error::ApiError;
use self::jobs::{Jobs, JobsConfig};
use self::metrics::Metrics;
use self::render::{CpuRenderer, FrameRenderer};
use self::store::{AssetKind, Store, StoreError};

/// Configuration of a service instance, with defaults that suit a laptop.
#[derive(Clone, Debug)]
pub struct Config {
    /// The data directory (blobs, database, checkpoints).
    pub data: PathBuf,
    /// Job worker threads. Each job already uses every core through rayon,
    /// so one worker is the default; more let short jobs pass long ones.
    pub workers: usize,
    /// Most jobs waiting at once (429 beyond).
    pub queue_capacity: usize,
    /// Largest request body, bytes (413 beyond).
    pub max_body_bytes: usize,
    /// Largest base volume, voxels.
    pub max_voxels: usize,
    /// Largest uploaded mesh, vertices.
    pub max_mesh_vertices: usize,
    /// Largest uploaded mesh, triangles.
    pub max_mesh_triangles: usize,
    /// Largest material precompute: texels per tile.
    pub max_texels: usize,
    /// Largest material precompute: photons per light times lights.
    pub max_photons_total: u64,
    /// Largest frame side, pixels.
    pub max_frame_side: usize,
    /// Largest frame, pixels.
    pub max_frame_pixels: usize,
    /// Frames rendered at once.
    pub max_concurrent_renders: usize,
    /// How long a frame request waits for a render slot before 503.
    pub render_wait: Duration,
    /// Decoded objects kept in memory for rendering.
    pub object_cache: usize,
}

impl Config {
    /// The defaults, with data in `data`.
    pub fn new(data: PathBuf) -> Config {
        Config {
            data,
            workers: 1,
            queue_capacity: 64,
            max_body_bytes: 64 << 20,
            max_voxels: 1 << 21,
            max_mesh_vertices: 2_000_000,
            max_mesh_triangles: 4_000_000,
            max_texels: 256 * 256,
            max_photons_total: 1 << 32,
            max_frame_side: 2048,
            max_frame_pixels: 1 << 21,
            max_concurrent_renders: 2,
            render_wait: Duration::from_secs(30),
            object_cache: 4,
        }
    }
}

/// A decoded object and its material, ready to render.
pub struct Loaded {
    /// The object.
    pub object: crate::object::ObjectAsset,
    /// Its material's tables.
    pub tables: crate::transport::material::Tables,
}

/// A small least-recently-used cache of decoded objects.
pub struct ObjectCache {
    capacity: usize,
    entries: Mutex<Vec<(String, Arc<Loaded>)>>,
}

impl ObjectCache {
    /// The object `id`, decoded (from the cache, or the store).
    pub fn get(&self, store: &Store, id: &str) -> Result<Arc<Loaded>, ApiError> {
        {
            let mut e = self.entries.lock().unwrap();
            if let Some(i) = e.iter().position(|(k, _)| k == id) {
                let hit = e.remove(i);
                let v = hit.1.clone();
                e.push(hit);
                return Ok(v);
            }
        }
        let bytes = store.read(AssetKind::Object, id)?;
        let (object, _) = crate::object::ObjectAsset::decode(&bytes).map_err(ApiError::internal)?;
        let mb = store.read(AssetKind::Material, &object.header.material_id).map_err(|e| match e {
            StoreError::Missing(m) => ApiError::internal(format!("object {id}: its material {m} is missing")),
            e => e.into(),
        })?;
        let (tables, _, _) = crate::transport::material::Tables::decode(&mb).map_err(ApiError::internal)?;
        let v = Arc::new(Loaded { object, tables });
        let mut e = self.entries.lock().unwrap();
        e.push((id.to_string(), v.clone()));
        while e.len() > self.capacity.max(1) {
            e.remove(0);
        }
        Ok(v)
    }
}

/// Shared state of the handlers.
pub struct AppState {
    /// Configuration.
    pub config: Config,
    /// The store.
    pub store: Arc<Store>,
    /// The job system.
    pub jobs: Jobs,
    /// Metrics.
    pub metrics: Arc<Metrics>,
    /// The frame renderer.
    pub renderer: Arc<dyn FrameRenderer>,
    /// Render slots.
    pub render_slots: Arc<tokio::sync::Semaphore>,
    /// Decoded objects.
    pub cache: ObjectCache,
    /// Set once recovery is done; cleared at shutdown.
    pub ready: AtomicBool,
    /// Request ids.
    next_request: AtomicU64,
}

/// A running service (store, workers); [`app`] serves it.
#[derive(Clone)]
pub struct Service {
    /// The shared state.
    pub state: Arc<AppState>,
}

impl Service {
    /// Opens the store, re-queues interrupted jobs and starts the workers,
    /// with the CPU renderer.
    pub fn start(config: Config) -> Result<Service, StoreError> {
        Service::start_with(config, Arc::new(CpuRenderer))
    }

    /// [`Service::start`] with another renderer.
    pub fn start_with(config: Config, renderer: Arc<dyn FrameRenderer>) -> Result<Service, StoreError> {
        let store = Arc::new(Store::open(&config.data)?);
        let metrics = Arc::new(Metrics::default());
        let jobs = Jobs::start(
            store.clone(),
            JobsConfig { workers: config.workers, queue_capacity: config.queue_capacity },
            metrics.clone(),
        )?;
        let state = Arc::new(AppState {
            render_slots: Arc::new(tokio::sync::Semaphore::new(config.max_concurrent_renders.max(1))),
            cache: ObjectCache { capacity: config.object_cache, entries: Mutex::new(Vec::new()) },
            config,
            store,
            jobs,
            metrics,
            renderer,
            ready: AtomicBool::new(true),
            next_request: AtomicU64::new(1),
        });
        Ok(Service { state })
    }

    /// Stops the workers (running jobs stay queued for the next start).
    pub fn shutdown(&self) {
        self.state.ready.store(false, Ordering::Relaxed);
        self.state.jobs.shutdown();
    }
}

/// The router of the service.
pub fn app(service: &Service) -> Router {
    let state = service.state.clone();
    let mut r: Router<Arc<AppState>> = Router::new();
    for (_, path, handler) in api::routes() {
        r = r.route(path, handler);
    }
    r.fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such route") })
        .method_not_allowed_fallback(|| async {
            ApiError::new(StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed", "this route does not take that method")
        })
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(axum::middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state)
}

/// Request ids, logs and the request counter.
async fn observe(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let id = req
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|v| v.len() <= 64 && v.bytes().all(|b| b.is_ascii_graphic()))
        .map(str::to_string)
        .unwrap_or_else(|| format!("r{:08x}", s.next_request.fetch_add(1, Ordering::Relaxed)));
    let route = req.extensions().get::<MatchedPath>().map_or("unmatched", |m| m.as_str()).to_string();
    let method = req.method().clone();
    let uri = req.uri().path().to_string();
    let t0 = Instant::now();
    let span = tracing::info_span!("request", id = %id, method = %method, path = %uri);
    let mut resp = tracing::Instrument::instrument(next.run(req), span.clone()).await;
    let status = resp.status().as_u16();
    s.metrics.request(method.as_str(), &route, status);
    tracing::info!(parent: &span, status, ms = t0.elapsed().as_secs_f64() * 1e3, "request");
    if let Ok(v) = HeaderValue::from_str(&id) {
        resp.headers_mut().insert("x-request-id", v);
    }
    resp.into_response()
}

/// Serves `service` on `listener` until `shutdown` resolves, then stops
/// accepting, lets open requests finish and stops the workers.
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: Service,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let router = app(&service);
    let st = service.state.clone();
    let result = axum::serve(listener, router)
        .with_graceful_shutdown(async move {
            shutdown.await;
            st.ready.store(false, Ordering::Relaxed);
        })
        .await;
    let s = service.clone();
    let _ = tokio::task::spawn_blocking(move || s.shutdown()).await;
    result
}
