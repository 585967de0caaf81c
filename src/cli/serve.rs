//! `srtf serve`: the HTTP service, with the built-in demo seeded at first start.
//!
//! The first line printed is the address (`srtf serving on http://HOST:PORT
//! ...`). At the first start on a data directory the demo is queued as
//! ordinary jobs ([`demo_items`]): a quick jade material and its torus
//! first, so that the browser client at the address shows a translucent
//! object about half a minute after start on two cores (the page shows the
//! jobs' progress meanwhile), then a quick marble shape, then both at the
//! README's budget; the client shows the newest object until one is picked.

use anyhow::{Context, Result};
use srtf::service::jobs::{JobSpec, JobState, MeshSource, Submitted};
use srtf::service::store::AssetKind;
use srtf::service::{Config, Service};
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

/// Arguments of `srtf serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Address to listen on (port 0 picks a free port; the address is printed).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Data directory: blobs, the metadata database, checkpoints.
    #[arg(long, default_value = "srtf-data")]
    pub data: PathBuf,
    /// Job worker threads (each job uses every core through rayon).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Most jobs waiting at once (429 beyond).
    #[arg(long, default_value_t = 64)]
    pub queue: usize,
    /// Largest request body, MiB.
    #[arg(long, default_value_t = 64)]
    pub max_body_mib: usize,
    /// Frames rendered or encoded at once, over every request and stream (a
    /// stream renders up to one frame per device while earlier ones encode).
    #[arg(long, default_value_t = 3)]
    pub renders: usize,
    /// GPU devices rendering frames at once (0: automatic, two on the
    /// software driver with two cores or more, else one).
    #[arg(long, default_value_t = 0)]
    pub devices: usize,
    /// Do not seed the demo (a jade torus and a marble shape over marble
    /// cores: quick previews first, then the README's budget).
    #[arg(long)]
    pub no_demo: bool,
    /// Which renderer serves frames: auto (the GPU if an adapter is found,
    /// else the CPU twin with a warning), gpu (fail without one) or cpu.
    #[arg(long, default_value = "auto", value_parser = ["auto", "gpu", "cpu"])]
    pub renderer: String,
    /// GPU memory budget for resident materials and objects, MiB
    /// (least recently used are evicted beyond it).
    #[arg(long, default_value_t = 1024)]
    pub gpu_memory_mb: u64,
    /// Frames waiting for the GPU at most (503 with Retry-After beyond).
    #[arg(long, default_value_t = 8)]
    pub gpu_queue: usize,
    /// Bearer token every mutating call (POST) must carry; default: the
    /// environment variable SRTF_TOKEN; none: open.
    #[arg(long)]
    pub token: Option<String>,
    /// Allow cross-origin calls from this origin (exact, e.g.
    /// https://example.org, or *).
    #[arg(long)]
    pub cors_origin: Option<String>,
    /// Longest time to answer an ordinary request, seconds (the event and
    /// frame streams are exempt).
    #[arg(long, default_value_t = 120)]
    pub request_timeout_s: u64,
    /// At start, hash every stored blob in the background at most this
    /// fast, MiB/s (0: no scrub); damaged assets show in their records and
    /// /readyz, and answer 409 checksum_mismatch until repaired.
    #[arg(long, default_value_t = 64)]
    pub scrub_mib_s: u64,
    /// Jobs queued or running at once from one client address (one more
    /// is answered 429 job_quota).
    #[arg(long, default_value_t = 16)]
    pub jobs_per_client: usize,
    /// Memory for images being decoded at once, MiB: an environment map
    /// (each side at most 8192 pixels: 805 MB decoded as floats) waits for
    /// room, up to 30 s, then is answered 503 busy.
    #[arg(long, default_value_t = 1024)]
    pub decode_budget_mib: u64,
    /// Open connections at most (one more is answered 503 and closed).
    #[arg(long, default_value_t = 1024)]
    pub max_connections: usize,
    /// Open connections at most from one client address (one more is
    /// answered 429 and closed).
    #[arg(long, default_value_t = 128)]
    pub max_connections_per_client: usize,
    /// Longest time a client may take to send a request's headers, and to
    /// idle between requests on a kept-alive connection, seconds.
    #[arg(long, default_value_t = 10)]
    pub header_timeout_s: u64,
    /// On SIGTERM or Ctrl-C, how long open requests may take to finish,
    /// seconds; event and frame streams end at once. The process then
    /// stops the job workers (running jobs checkpoint and resume at the
    /// next start) and exits: within this plus 12 seconds in all (32 s at
    /// the default, below the 90 s grace period deploy/ gives).
    #[arg(long, default_value_t = 20)]
    pub drain_timeout_s: u64,
    /// Threads of the precompute and render pool (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Marker written once the demo's jobs are submitted.
const DEMO_MARKER: &str = "demo-seeded";

/// The demo's transport budgets, both by the default (gather) estimator
/// with shared photons: a quick preview (32 x 32 texels, 7 x 7 directions,
/// odd so that normal incidence is a sample, 8000 photons per light, so a
/// translucent object shows within a minute of the first start on loaded
/// cores), then the precompute's defaults (64 x 64 texels, 9 x 9
/// directions, 16 000 photons per light: about 37 s on two cores, 1.0 %
/// noise).
fn demo_budgets() -> [(&'static str, srtf::transport::Settings); 2] {
    let d = srtf::transport::Settings::default();
    let quick = srtf::transport::Settings {
        texels: [32, 32],
        view_n: 7,
        light_n: 7,
        photons: 8000,
        light_group: 49,
        ..d.clone()
    };
    [("quick preview", quick), ("demo", d)]
}

/// One demo object: a preset material on a built-in mesh over a marble core.
struct DemoItem {
    /// What the jobs are called, e.g. "jade torus".
    name: &'static str,
    /// The preset, as JSON (`{"name": "jade", "seed": 1}`).
    preset: serde_json::Value,
    /// The built-in mesh.
    mesh: &'static str,
    /// Index into [`demo_budgets`].
    budget: usize,
}

/// The demo, in the order it is queued: the quick jade torus first (it is
/// what a newcomer sees first), a quick marble shape (the 35k-vertex
/// built-in, homogeneous marble over a marble core), then both at the
/// README's budget, the jade torus last so that it is the newest object,
/// which the client shows until one is picked.
fn demo_items() -> Vec<DemoItem> {
    let jade = || serde_json::json!({"name": "jade", "seed": 1});
    let marble = || serde_json::json!({"name": "homogeneous", "material": "marble"});
    vec![
        DemoItem { name: "jade torus", preset: jade(), mesh: "torus", budget: 0 },
        DemoItem { name: "marble shape", preset: marble(), mesh: "shape", budget: 0 },
        DemoItem { name: "marble shape", preset: marble(), mesh: "shape", budget: 1 },
        DemoItem { name: "jade torus", preset: jade(), mesh: "torus", budget: 1 },
    ]
}

/// Queues the demo as ordinary jobs ([`demo_items`]): for each item its
/// material, then, once that is done, its object. Runs on its own thread;
/// idempotent (deterministic job keys and content-addressed volumes), and
/// skipped once the marker file exists.
fn seed_demo(service: Service) {
    let st = &service.state;
    let marker = st.store.dir().join(DEMO_MARKER);
    if marker.exists() {
        return;
    }
    let budgets = demo_budgets();
    let run = || -> Result<()> {
        for item in demo_items() {
            let (label, settings) = budgets[item.budget].clone();
            let spec: srtf::volume::presets::PresetSpec = serde_json::from_value(item.preset.clone())?;
            let vol = srtf::volume::presets::build(&spec)?;
            let bytes = srtf::volume::format::encode(&vol, Some(&serde_json::to_string(&spec)?));
            let params = serde_json::json!({
                "source": "preset", "preset": spec, "dims": vol.dims, "voxel_size_mm": vol.voxel_size
            });
            let material_name = item.name.split(' ').next().unwrap_or(item.name);
            let v = st.store.put(AssetKind::Volume, &bytes, &format!("{material_name} (demo)"), params)?;
            let job = match st
                .jobs
                .submit(JobSpec::Material { volume: v.id.clone(), settings }, &format!("{material_name} ({label})"))?
            {
                Submitted::Existing(j) | Submitted::Pending(j) => j.record.id,
            };
            tracing::info!(job = %job, "demo: {material_name} material ({label}) queued");
            let material = loop {
                let Some(j) = st.jobs.get(&job)? else { anyhow::bail!("demo job vanished") };
                match j.record.state {
                    JobState::Done => {
                        break j.record.result.get("material").cloned().context("demo material result")?;
                    }
                    JobState::Failed | JobState::Cancelled => {
                        anyhow::bail!("the demo material job ended {:?}: {:?}", j.record.state, j.record.error)
                    }
                    _ if !st.ready.load(std::sync::atomic::Ordering::Relaxed) => return Ok(()),
                    _ => std::thread::sleep(Duration::from_millis(500)),
                }
            };
            let core = srtf::scene::HomogeneousCore::measured("marble", 0.0).context("marble core")?;
            // The quick items preview the core with the split kernel (no
            // walks: on screen sooner); the full ones use the default.
            let mut settings = srtf::object::ObjectSettings::default();
            if item.budget == 0 {
                settings.core.kernel = srtf::core::slab::CoreKernel::Split;
            }
            let spec = JobSpec::Object { mesh: MeshSource::Builtin(item.mesh.into()), material, core, settings };
            st.jobs.submit(spec, &format!("{} ({label})", item.name))?;
            tracing::info!("demo: {} ({label}) queued", item.name);
        }
        std::fs::write(&marker, b"the demo jobs were submitted\n")?;
        Ok(())
    };
    if let Err(e) = run() {
        tracing::warn!(error = %e, "demo seeding stopped");
    }
}

/// Runs `srtf serve`.
pub fn run(a: Args) -> Result<()> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().ok();
    }
    let mut config = Config::new(a.data.clone());
    config.workers = a.workers.max(1);
    config.queue_capacity = a.queue.max(1);
    config.max_body_bytes = a.max_body_mib.max(1) << 20;
    config.max_concurrent_renders = a.renders.max(1);
    config.renderer = match a.renderer.as_str() {
        "gpu" => srtf::service::RendererChoice::Gpu,
        "cpu" => srtf::service::RendererChoice::Cpu,
        _ => srtf::service::RendererChoice::Auto,
    };
    config.gpu_memory_bytes = a.gpu_memory_mb.max(1) << 20;
    config.gpu_queue = a.gpu_queue.max(1);
    config.gpu_devices = a.devices;
    config.token = a.token.clone().or_else(|| std::env::var("SRTF_TOKEN").ok()).filter(|t| !t.is_empty());
    config.cors_origin = a.cors_origin.clone();
    config.request_timeout = Duration::from_secs(a.request_timeout_s.max(1));
    config.scrub_bytes_per_second = a.scrub_mib_s << 20;
    config.max_jobs_per_client = a.jobs_per_client.max(1);
    srtf::image_io::DecodeBudget::global().set_limit(a.decode_budget_mib.max(1) << 20);
    config.max_connections = a.max_connections.max(1);
    config.max_connections_per_client = a.max_connections_per_client.max(1);
    config.header_timeout = Duration::from_secs(a.header_timeout_s.max(1));
    config.drain_timeout = Duration::from_secs(a.drain_timeout_s);
    let service = Service::start(config).with_context(|| format!("opening the data directory {}", a.data.display()))?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting the async runtime")?;
    rt.block_on(async move {
        let listener =
            tokio::net::TcpListener::bind(&a.addr).await.with_context(|| format!("listening on {}", a.addr))?;
        let addr = listener.local_addr()?;
        println!("srtf serving on http://{addr} (data in {})", a.data.display());
        if !a.no_demo && !a.data.join(DEMO_MARKER).exists() {
            println!("open it in a browser: the demo's first jade torus appears in about a minute, a better one later");
        }
        std::io::stdout().flush().ok();
        if !a.no_demo {
            let s = service.clone();
            std::thread::Builder::new().name("srtf-demo".into()).spawn(move || seed_demo(s))?;
        }
        srtf::service::serve(listener, service, shutdown_signal()).await.context("serving")?;
        tracing::info!("stopped");
        Ok::<(), anyhow::Error>(())
    })?;
    // Blocking work still running (a job unit past its cancel check, a
    // blob hash) gets 2 s more; the process exit ends it.
    rt.shutdown_timeout(Duration::from_secs(2));
    Ok(())
}

/// Resolves on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutdown requested: finishing open requests, checkpointing running jobs");
}
