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
//! - [`render`]: frames behind the [`render::FrameRenderer`] trait and the
//!   PNG/EXR encoders; [`gpu`]: the GPU renderer behind it, with assets
//!   resident under a memory budget (least recently used out); [`frames`]:
//!   decoded objects, environment projections and the one path every frame
//!   takes (GET, POST and the WebSocket stream).
//! - [`stream`]: the WebSocket frame stream (newest request wins).
//! - [`metrics`]: Prometheus text at `/metrics`.
//! - [`guard`]: the optional bearer token on mutating calls, CORS, and the
//!   request time limit.
//!
//! # Frames
//! [`Config::gpu_devices`] [`crate::gpu::Gpu`] device threads are started
//! with the service (`--devices`; by default one, or two on the software
//! driver) and the adapter logged; the [`crate::render::gpu::Renderer`] is
//! built on each once, and a frame goes to the least busy device ([`gpu`]).
//! Compressed materials and objects are uploaded to a device when first
//! rendered there and stay resident under [`Config::gpu_memory_bytes`]
//! (`--gpu-memory-mb`, default 1024, per device), least recently used
//! evicted first; the
//! resident bytes are the gauge `srtf_gpu_resident_bytes`. Frames are
//! queued with `try_submit_with` and awaited on a oneshot, so the async
//! threads never block; a full GPU queue ([`Config::gpu_queue`]) is 503
//! `gpu_busy` with Retry-After. Without an adapter the service still
//! starts (under the default [`RendererChoice::Auto`]): it logs a warning
//! and renders with the CPU twin of the same formulas, in both modes, far
//! slower; `/readyz` and `srtf_renderer_info` say which renderer serves.
//! `--renderer gpu` refuses to start without a GPU instead. Environment
//! maps are projected to SH with the object's transfer bands, the
//! projection cached per (environment, bands, window, yaw).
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
//! - A blob whose bytes no longer hash to its id (bit rot, a same-size
//!   overwrite, a lost file) is never taken as stored: an upload of the
//!   original bytes or a re-run of the job that made it rewrites it (an
//!   object's file holds no wall times, so the same inputs give the same
//!   bytes), and a damaged compressed material is made again from its
//!   material. A scrub at start hashes every blob in the background
//!   (`--scrub-mib-s`, default 64); what is damaged shows in its record
//!   (`damaged`) and `/readyz`, and requests that need it answer 409
//!   `checksum_mismatch` ([`store`], "Damage and repair").
//! - Every record is also a sidecar file; a metadata database that does not
//!   open is set aside and rebuilt from them, and jobs it left unfinished
//!   are failed with that reason (`/readyz` says `rebuilt`).

pub mod api;
pub mod error;
pub mod frames;
pub mod gpu;
pub mod guard;
pub mod jobs;
pub mod metrics;
pub mod render;
pub mod scene_frame;
pub mod store;
pub mod stream;
pub mod work;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use self::error::ApiError;
use self::frames::{EnvCache, ObjectCache};
use self::jobs::{Jobs, JobsConfig};
use self::metrics::Metrics;
use self::render::{CpuTwin, FrameRenderer};
use self::store::{Store, StoreError};

/// Which renderer serves frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum RendererChoice {
    /// The GPU when an adapter is found, else the CPU twin with a warning
    /// (both lighting modes; much slower).
    #[default]
    Auto,
    /// The GPU, or the service does not start.
    Gpu,
    /// The CPU twin (the GPU is not started).
    Cpu,
}

/// Why the service did not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The store would not open or recover.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// `RendererChoice::Gpu` and the GPU did not start.
    #[error("the GPU renderer did not start: {0}")]
    Gpu(String),
}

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
    /// Frames rendered or encoded at once, over every request and stream
    /// (the default, 3, lets a stream keep two devices rendering while a
    /// third frame encodes).
    pub max_concurrent_renders: usize,
    /// How long a frame request waits for a render slot before 503.
    pub render_wait: Duration,
    /// Decoded objects kept in memory for rendering.
    pub object_cache: usize,
    /// Which renderer serves frames.
    pub renderer: RendererChoice,
    /// GPU residency budget for materials and objects, bytes.
    pub gpu_memory_bytes: u64,
    /// Frames waiting for the GPU at most, per device (503 beyond).
    pub gpu_queue: usize,
    /// GPU devices rendering frames at once (0: automatic, two on the
    /// software driver with two cores or more, else one; see
    /// [`gpu::auto_devices`]).
    pub gpu_devices: usize,
    /// Bearer token every mutating call must carry (none: open).
    pub token: Option<String>,
    /// The origin allowed cross-origin calls (exact, or `*`; none: no CORS).
    pub cors_origin: Option<String>,
    /// Longest time to answer an ordinary request (503 `timeout` beyond);
    /// the event and frame streams are exempt.
    pub request_timeout: Duration,
    /// The scrub at start hashes every stored blob at most this fast,
    /// bytes per second (0: no scrub); damaged assets are reported in their
    /// records and `/readyz` ([`store::Store::scrub`]).
    pub scrub_bytes_per_second: u64,
    /// Jobs queued or running at once from one client address (429
    /// `job_quota` beyond).
    pub max_jobs_per_client: usize,
    /// Open connections at most; one more is answered 503 and closed.
    pub max_connections: usize,
    /// Open connections at most from one client address; one more is
    /// answered 429 and closed.
    pub max_connections_per_client: usize,
    /// Longest time a client may take to send a request's headers, and
    /// longest idle time between requests on a kept-alive connection.
    pub header_timeout: Duration,
    /// At shutdown, how long open requests may take to finish before their
    /// connections are closed (event and frame streams end at once).
    pub drain_timeout: Duration,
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
            max_concurrent_renders: 3,
            render_wait: Duration::from_secs(30),
            object_cache: 4,
            renderer: RendererChoice::Auto,
            gpu_memory_bytes: 1024 << 20,
            gpu_queue: 8,
            gpu_devices: 0,
            token: None,
            cors_origin: None,
            request_timeout: Duration::from_secs(120),
            scrub_bytes_per_second: 64 << 20,
            max_jobs_per_client: 16,
            max_connections: 1024,
            max_connections_per_client: 128,
            header_timeout: Duration::from_secs(10),
            drain_timeout: Duration::from_secs(20),
        }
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
    /// Environment maps and their SH projections.
    pub environments: EnvCache,
    /// Set once recovery is done; cleared at shutdown.
    pub ready: AtomicBool,
    /// The scrub's last report (none until it has finished).
    pub scrub: std::sync::Mutex<Option<store::ScrubReport>>,
    /// Set at shutdown: the scrub stops.
    stopping: Arc<AtomicBool>,
    /// Becomes true when shutdown begins: event and frame streams end.
    pub closing: tokio::sync::watch::Sender<bool>,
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
    /// Opens the store, re-queues interrupted jobs, starts the workers and
    /// the renderer [`Config::renderer`] names: the GPU (its adapter is
    /// logged) or, under `Auto` without an adapter, the CPU twin with a
    /// warning.
    pub fn start(config: Config) -> Result<Service, StartError> {
        let metrics = Arc::new(Metrics::default());
        let renderer: Arc<dyn FrameRenderer> = match config.renderer {
            RendererChoice::Cpu => Arc::new(CpuTwin),
            choice => match gpu::GpuFrames::start(
                config.gpu_queue,
                config.gpu_memory_bytes,
                config.gpu_devices,
                metrics.clone(),
            ) {
                Ok(g) => Arc::new(g),
                Err(e) if choice == RendererChoice::Gpu => return Err(StartError::Gpu(e)),
                Err(e) => {
                    tracing::warn!(
                        error = %e,
                        "no GPU renderer: frames come from the CPU twin (same formulas, far slower)"
                    );
                    Arc::new(CpuTwin)
                }
            },
        };
        Service::start_with(config, renderer, metrics)
    }

    /// [`Service::start`] with a given renderer and metrics registry.
    pub fn start_with(
        config: Config,
        renderer: Arc<dyn FrameRenderer>,
        metrics: Arc<Metrics>,
    ) -> Result<Service, StartError> {
        let store = Arc::new(Store::open(&config.data)?);
        let budget =
            if renderer.describe() == "cpu" { 0 } else { config.gpu_memory_bytes * renderer.parallelism() as u64 };
        metrics.set_gpu(&renderer.describe(), budget);
        let jobs = Jobs::start(
            store.clone(),
            JobsConfig {
                workers: config.workers,
                queue_capacity: config.queue_capacity,
                per_client: config.max_jobs_per_client,
            },
            metrics.clone(),
        )?;
        let state = Arc::new(AppState {
            render_slots: Arc::new(tokio::sync::Semaphore::new(config.max_concurrent_renders.max(1))),
            cache: ObjectCache::new(config.object_cache),
            environments: EnvCache::default(),
            config,
            store,
            jobs,
            metrics,
            renderer,
            ready: AtomicBool::new(true),
            scrub: std::sync::Mutex::new(None),
            stopping: Arc::new(AtomicBool::new(false)),
            closing: tokio::sync::watch::channel(false).0,
            next_request: AtomicU64::new(1),
        });
        let rate = state.config.scrub_bytes_per_second;
        if rate > 0 {
            let st = Arc::downgrade(&state);
            let (store, stop) = (state.store.clone(), state.stopping.clone());
            std::thread::Builder::new()
                .name("srtf-scrub".into())
                .spawn(move || match store.scrub(rate, &stop) {
                    Ok(rep) => {
                        tracing::info!(
                            checked = rep.checked,
                            bytes = rep.bytes,
                            damaged = rep.damaged.len(),
                            complete = rep.complete,
                            "store scrub finished"
                        );
                        if let Some(st) = st.upgrade() {
                            *st.scrub.lock().unwrap() = Some(rep);
                        }
                    }
                    Err(e) => tracing::error!(error = %e, "store scrub failed"),
                })
                .map_err(store::StoreError::Io)?;
        }
        Ok(Service { state })
    }

    /// Begins shutdown: not ready any more, and the event and frame streams
    /// end ([`AppState::closing`]).
    pub fn begin_close(&self) {
        self.state.ready.store(false, Ordering::Relaxed);
        self.state.closing.send_replace(true);
    }

    /// Stops the workers (running jobs stay queued for the next start).
    pub fn shutdown(&self) {
        self.state.ready.store(false, Ordering::Relaxed);
        self.state.stopping.store(true, Ordering::Relaxed);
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
        .layer(axum::middleware::from_fn_with_state(state.clone(), guard::guard))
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
    let big_body = req.headers().contains_key(axum::http::header::TRANSFER_ENCODING)
        || req
            .headers()
            .get(axum::http::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok()?.parse::<u64>().ok())
            .is_some_and(|n| n > 64 * 1024);
    let t0 = Instant::now();
    let span = tracing::info_span!("request", id = %id, method = %method, path = %uri);
    let mut resp = tracing::Instrument::instrument(next.run(req), span.clone()).await;
    let status = resp.status().as_u16();
    s.metrics.request(method.as_str(), &route, status);
    tracing::info!(parent: &span, status, ms = t0.elapsed().as_secs_f64() * 1e3, "request");
    if let Ok(v) = HeaderValue::from_str(&id) {
        resp.headers_mut().insert("x-request-id", v);
    }
    // A body refused for its size, or a large one refused before it was read
    // (authentication, overload), is not read to its end, so the connection
    // cannot carry another request: say so, and a client will not reuse it
    // (a reused one fails with an incomplete message).
    if resp.status() == StatusCode::PAYLOAD_TOO_LARGE
        || (resp.status().is_client_error() || resp.status().is_server_error()) && big_body
    {
        resp.headers_mut().insert(axum::http::header::CONNECTION, HeaderValue::from_static("close"));
    }
    resp.into_response()
}

/// Serves `service` on `listener` until `shutdown` resolves; then stops
/// accepting, ends the event and frame streams, lets open requests finish
/// for at most [`Config::drain_timeout`], closes what is left and stops the
/// workers.
///
/// The accept loop is the service's own (axum::serve has neither of its
/// limits): HTTP/1 connections with a header-read timeout that also bounds
/// idle keep-alive ([`Config::header_timeout`]), at most
/// [`Config::max_connections`] open (503 beyond) and
/// [`Config::max_connections_per_client`] from one address (429 beyond),
/// each refused with a short response and closed, so a flood of half-sent
/// requests cannot take every file descriptor. TCP_NODELAY is set on every
/// connection: a stream's frame is a small header message and then its
/// image, and with Nagle's algorithm the image waits for the client's
/// delayed ACK of the header (about 40 ms on Linux).
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: Service,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    use tower::ServiceExt;
    let router = app(&service);
    let st = service.state.clone();
    let cfg = &st.config;
    let (max_open, max_per_client) = (cfg.max_connections.max(1), cfg.max_connections_per_client.max(1));
    let per_client: Arc<std::sync::Mutex<std::collections::HashMap<std::net::IpAddr, usize>>> = Arc::default();
    let open = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut conns = tokio::task::JoinSet::new();
    let mut closing = st.closing.subscribe();
    tokio::pin!(shutdown);
    loop {
        let (tcp, peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(x) => x,
                Err(e) => {
                    // Out of descriptors or a connection reset before
                    // accept: wait a little rather than spin.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
            // Reap finished connection tasks so the set stays small.
            Some(_) = conns.join_next(), if !conns.is_empty() => continue,
        };
        if let Err(e) = tcp.set_nodelay(true) {
            tracing::debug!("TCP_NODELAY on an accepted connection: {e}");
        }
        let ip = peer.ip();
        let refused = {
            // An address gets an entry only when admitted (and loses it
            // with its last connection), so a flood of refused addresses
            // leaves nothing behind.
            let mut m = per_client.lock().unwrap();
            let n = m.get(&ip).copied().unwrap_or(0);
            if open.load(Ordering::Relaxed) >= max_open {
                Some(("503 Service Unavailable", "too many open connections"))
            } else if n >= max_per_client {
                Some(("429 Too Many Requests", "too many open connections from this address"))
            } else {
                m.insert(ip, n + 1);
                open.fetch_add(1, Ordering::Relaxed);
                None
            }
        };
        if let Some((status, why)) = refused {
            st.metrics.connection_refused();
            tokio::spawn(refuse(tcp, status, why));
            continue;
        }
        let slot = ConnectionSlot { ip, open: open.clone(), per_client: per_client.clone() };
        let svc = router.clone().map_request(move |mut req: axum::http::Request<hyper::body::Incoming>| {
            req.extensions_mut().insert(axum::extract::ConnectInfo(peer));
            req.map(axum::body::Body::new)
        });
        let svc = hyper_util::service::TowerToHyperService::new(svc);
        let header_timeout = cfg.header_timeout;
        let mut closing = st.closing.subscribe();
        conns.spawn(async move {
            let _slot = slot;
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout)
                .serve_connection(TokioIo::new(tcp), svc)
                .with_upgrades();
            tokio::pin!(conn);
            loop {
                tokio::select! {
                    r = conn.as_mut() => {
                        if let Err(e) = r {
                            tracing::debug!(error = %e, "connection ended with an error");
                        }
                        break;
                    }
                    _ = closing.wait_for(|c| *c) => conn.as_mut().graceful_shutdown(),
                }
            }
        });
    }
    drop(listener);
    service.begin_close();
    let _ = closing.wait_for(|c| *c).await;
    let drain = st.config.drain_timeout;
    let left = tokio::time::timeout(drain, async { while conns.join_next().await.is_some() {} }).await;
    if left.is_err() {
        tracing::warn!(open = conns.len(), ?drain, "connections still open after the drain time: closing them");
        conns.shutdown().await;
    }
    let s = service.clone();
    let workers = tokio::task::spawn_blocking(move || s.shutdown());
    if tokio::time::timeout(WORKER_STOP, workers).await.is_err() {
        // A running unit ignored its cancel flag this long: it resumes from
        // its last checkpoint at the next start, so stopping loses nothing.
        tracing::warn!(?WORKER_STOP, "the job workers did not stop in time; leaving them to the process exit");
    }
    Ok(())
}

/// How long [`serve`] waits for the job workers to checkpoint and stop.
/// Shutdown takes at most [`Config::drain_timeout`] plus this.
pub const WORKER_STOP: Duration = Duration::from_secs(10);

/// One admitted connection's place in the caps; released on drop.
struct ConnectionSlot {
    ip: std::net::IpAddr,
    open: Arc<std::sync::atomic::AtomicUsize>,
    per_client: Arc<std::sync::Mutex<std::collections::HashMap<std::net::IpAddr, usize>>>,
}

impl Drop for ConnectionSlot {
    fn drop(&mut self) {
        self.open.fetch_sub(1, Ordering::Relaxed);
        let mut m = self.per_client.lock().unwrap();
        if let Some(n) = m.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.ip);
            }
        }
    }
}

/// Answers a refused connection with `status` and a problem body, then
/// closes it (within a second, whatever the client does).
async fn refuse(mut tcp: tokio::net::TcpStream, status: &str, why: &str) {
    use tokio::io::AsyncWriteExt;
    let code = if status.starts_with("429") { "too_many_connections" } else { "busy" };
    let body = serde_json::json!({"status": status[..3].parse::<u16>().unwrap_or(503), "code": code, "detail": why})
        .to_string();
    let msg = format!(
        "HTTP/1.1 {status}\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        let _ = tcp.write_all(msg.as_bytes()).await;
        let _ = tcp.shutdown().await;
    })
    .await;
}
