//! `srtf bench serve`: a bounded load generator for the frame stream.
//!
//! Starts the service in this process on a loopback port (a fresh data
//! directory unless `--data` is given), makes the benchmark object unless
//! `--object` names one (the demo's quick jade material and the built-in
//! torus, 10k vertices: about 30 s on two cores), then for each client count
//! runs that many WebSocket clients against `/v1/stream` for `--seconds`.
//! Each client is closed-loop, like a drag that waits for its frame: it
//! sends a view (its own azimuth sweep), waits for the answer, sends the
//! next (`--step-deg` apart; 0 repeats one view per client). With
//! `--open-hz` it is open-loop instead, like the browser client during a
//! drag: it sends views at that rate whatever comes back and counts the
//! frames it gets (latency from the sending of the view each answers). Reported per
//! client count: frames per second over all clients, latency percentiles (request sent to image received), and the memory
//! held at the end (the process's resident set, which includes the
//! clients' small share, its peak, and the GPU's resident assets).
//!
//! Bounded: at most 64 clients, 120 s per count, loopback only.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use futures_util::{SinkExt, StreamExt};
use serde_json::json;
use srtf::service::jobs::{JobSpec, JobState, MeshSource, Submitted};
use srtf::service::store::AssetKind;
use srtf::service::{Config, Service};
use tokio_tungstenite::tungstenite::Message;

/// Arguments of `srtf bench serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Concurrent streaming clients, comma-separated (each at most 64).
    #[arg(long, default_value = "1,4,16")]
    pub clients: String,
    /// Seconds per client count (at most 120).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Frame side, pixels.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Data directory (default: a fresh temporary one).
    #[arg(long)]
    pub data: Option<std::path::PathBuf>,
    /// An object id already in `--data` (default: make the benchmark object).
    #[arg(long)]
    pub object: Option<String>,
    /// A material asset file (`srtf precompute`) to put in the store, with
    /// `--object-file`, instead of making the benchmark object.
    #[arg(long, requires = "object_file", conflicts_with = "object")]
    pub material_file: Option<std::path::PathBuf>,
    /// An object asset file made with `--material-file` (`srtf object`;
    /// e.g. the built-in 35k-vertex shape, the benchmark mesh).
    #[arg(long, requires = "material_file")]
    pub object_file: Option<std::path::PathBuf>,
    /// Ask for shadow maps (the frame endpoint's `shadows`; local mode).
    #[arg(long, default_value = "on", value_parser = ["on", "off"])]
    pub shadows: String,
    /// Lighting: local (one directional light) or environment (the
    /// synthetic sky of `srtf bench render`, put in the store as an EXR).
    #[arg(long, default_value = "local", value_parser = ["local", "environment"])]
    pub mode: String,
    /// Azimuth step between a client's frames, degrees (0: the same view every frame).
    #[arg(long, default_value_t = 3.0)]
    pub step_deg: f64,
    /// Frames rendered or encoded at once by the service.
    #[arg(long, default_value_t = 3)]
    pub renders: usize,
    /// The service's GPU devices (0: automatic, two on the software driver
    /// with two cores or more, else one).
    #[arg(long, default_value_t = 0)]
    pub devices: usize,
    /// Open-loop clients instead: each sends a view this many times a
    /// second whatever comes back, as the browser client does while the
    /// user drags (once per animation frame, 60), and counts the frames it
    /// receives (the service renders the newest view and drops the rest).
    /// 0: closed-loop clients, each waiting for its frame before the next view.
    #[arg(long, default_value_t = 0.0)]
    pub open_hz: f64,
}

/// The `VmRSS` and `VmHWM` of this process, MiB (Linux; 0 elsewhere).
fn memory_mib() -> (f64, f64) {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        s.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|r| r.split_whitespace().next())
            .and_then(|v| v.parse::<f64>().ok())
            .map_or(0.0, |kib| kib / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Waits for job `id` to finish; returns its result.
fn wait(service: &Service, id: &str) -> Result<std::collections::BTreeMap<String, String>> {
    loop {
        let j = service.state.jobs.get(id)?.context("the job vanished")?;
        match j.record.state {
            JobState::Done => return Ok(j.record.result),
            JobState::Failed | JobState::Cancelled => {
                bail!("job {id} ended {:?}: {:?}", j.record.state, j.record.error)
            }
            _ => std::thread::sleep(Duration::from_millis(200)),
        }
    }
}

/// Makes the benchmark object: the quick demo material and the built-in torus.
fn make_object(service: &Service) -> Result<String> {
    let st = &service.state;
    let spec: srtf::volume::presets::PresetSpec = serde_json::from_value(json!({"name": "jade", "seed": 1}))?;
    let vol = srtf::volume::presets::build(&spec)?;
    let bytes = srtf::volume::format::encode(&vol, Some(&serde_json::to_string(&spec)?));
    let v = st.store.put(AssetKind::Volume, &bytes, "jade (bench)", json!({"source": "preset", "preset": spec}))?;
    let d = srtf::transport::Settings::default();
    let settings =
        srtf::transport::Settings { texels: [32, 32], view_n: 6, light_n: 6, photons: 600, light_group: 36, ..d };
    let id = |s: Submitted| match s {
        Submitted::Existing(j) | Submitted::Pending(j) => j.record.id,
    };
    let job = id(st.jobs.submit(JobSpec::Material { volume: v.id, settings }, "jade (bench)")?);
    let material = wait(service, &job)?.remove("material").context("material result")?;
    let core = srtf::scene::HomogeneousCore::measured("marble", 0.0).context("marble core")?;
    let spec = JobSpec::Object {
        mesh: MeshSource::Builtin("torus".into()),
        material,
        core,
        settings: srtf::object::ObjectSettings::default(),
    };
    let job = id(st.jobs.submit(spec, "jade torus (bench)")?);
    wait(service, &job)?.remove("object").context("object result")
}

/// Puts a material and an object asset file in the store; the object's id.
fn put_files(service: &Service, material: &std::path::Path, object: &std::path::Path) -> Result<String> {
    let store = &service.state.store;
    let mb = std::fs::read(material).with_context(|| format!("reading {}", material.display()))?;
    let ob = std::fs::read(object).with_context(|| format!("reading {}", object.display()))?;
    let (o, _) = srtf::object::ObjectAsset::decode(&ob).with_context(|| format!("decoding {}", object.display()))?;
    let m = store.put(AssetKind::Material, &mb, "bench material", json!({"source": "file"}))?;
    if o.header.material_id != m.id {
        bail!(
            "{} was made with material {}, not {} ({})",
            object.display(),
            o.header.material_id,
            material.display(),
            m.id
        );
    }
    Ok(store.put(AssetKind::Object, &ob, "bench object", json!({"source": "file", "material": m.id}))?.id)
}

/// View request `seq` of `object` at azimuth `az` with `base`'s other keys.
fn view(base: &serde_json::Value, seq: u64, object: &str, az: f64) -> serde_json::Value {
    let mut v = base.clone();
    v["seq"] = json!(seq);
    v["object"] = json!(object);
    v["azimuth"] = json!(az);
    v
}

/// One closed-loop client for `seconds` sending `base` views: the latencies of its frames, s.
async fn client(
    url: String,
    object: String,
    n: usize,
    base: serde_json::Value,
    step: f64,
    until: Instant,
) -> Result<Vec<f64>> {
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.context("connecting to the stream")?;
    let mut lat = Vec::new();
    let mut seq = 0u64;
    // At least one frame (the warm-up's).
    while seq == 0 || Instant::now() < until {
        seq += 1;
        let az = (n as f64 * 37.0 + seq as f64 * step) % 360.0;
        let req = view(&base, seq, &object, az);
        let t0 = Instant::now();
        ws.send(Message::Text(req.to_string().into())).await?;
        let header = loop {
            match ws.next().await {
                Some(Ok(Message::Text(t))) => break serde_json::from_str::<serde_json::Value>(&t)?,
                Some(Ok(_)) => continue,
                Some(Err(e)) => return Err(e.into()),
                None => bail!("the stream closed"),
            }
        };
        if header["type"] != "frame" {
            bail!("the service answered {header}");
        }
        match ws.next().await {
            Some(Ok(Message::Binary(_))) => lat.push(t0.elapsed().as_secs_f64()),
            other => bail!("no image after the header: {other:?}"),
        }
    }
    ws.close(None).await.ok();
    Ok(lat)
}

/// One open-loop client for `seconds`: sends a view every `1 / hz` s and
/// returns the latency of every frame it receives (from the sending of the
/// view it answers), s.
async fn open_client(
    url: String,
    object: String,
    n: usize,
    base: serde_json::Value,
    step: f64,
    hz: f64,
    until: Instant,
) -> Result<Vec<f64>> {
    let (ws, _) = tokio_tungstenite::connect_async(&url).await.context("connecting to the stream")?;
    let (mut tx, mut rx) = ws.split();
    let sent = std::sync::Arc::new(std::sync::Mutex::new(std::collections::HashMap::<u64, Instant>::new()));
    let sent2 = sent.clone();
    let writer = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
        let mut seq = 0u64;
        while Instant::now() < until {
            tick.tick().await;
            seq += 1;
            let az = (n as f64 * 37.0 + seq as f64 * step) % 360.0;
            let req = view(&base, seq, &object, az);
            sent2.lock().unwrap_or_else(|e| e.into_inner()).insert(seq, Instant::now());
            tx.send(Message::Text(req.to_string().into())).await?;
        }
        anyhow::Ok(tx)
    });
    let mut lat = Vec::new();
    // Frames answering views sent before `until`, the last one included.
    let drain = until + Duration::from_secs(5);
    let mut last_seq = 0;
    loop {
        let msg = match tokio::time::timeout_at(drain.into(), rx.next()).await {
            Ok(m) => m,
            Err(_) => break,
        };
        let header = match msg {
            Some(Ok(Message::Text(t))) => serde_json::from_str::<serde_json::Value>(&t)?,
            Some(Ok(_)) => continue,
            Some(Err(e)) => return Err(e.into()),
            None => break,
        };
        if header["type"] != "frame" {
            bail!("the service answered {header}");
        }
        let seq = header["seq"].as_u64().context("the frame's seq")?;
        if seq <= last_seq {
            bail!("frame {seq} after frame {last_seq}");
        }
        last_seq = seq;
        match rx.next().await {
            Some(Ok(Message::Binary(_))) => {}
            other => bail!("no image after the header: {other:?}"),
        }
        if let Some(t) = sent.lock().unwrap_or_else(|e| e.into_inner()).get(&seq) {
            lat.push(t.elapsed().as_secs_f64());
        }
        if writer.is_finished() && sent.lock().unwrap_or_else(|e| e.into_inner()).keys().max() == Some(&seq) {
            break;
        }
    }
    let mut tx = writer.await??;
    tx.close().await.ok();
    Ok(lat)
}

/// Runs `srtf bench serve`.
pub fn run(a: Args) -> Result<()> {
    let counts: Vec<usize> =
        a.clients.split(',').map(|c| c.trim().parse::<usize>()).collect::<Result<_, _>>().context("--clients")?;
    if counts.iter().any(|&c| c == 0 || c > 64) {
        bail!("--clients: each count must be within 1..=64");
    }
    if !(a.seconds > 0.0 && a.seconds <= 120.0) {
        bail!("--seconds must be within (0, 120]");
    }
    if !(a.open_hz >= 0.0 && a.open_hz <= 1000.0) {
        bail!("--open-hz must be within [0, 1000]");
    }
    let tmp = tempfile::tempdir()?;
    let data = a.data.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    let mut config = Config::new(data.clone());
    config.max_concurrent_renders = a.renders.max(1);
    config.gpu_devices = a.devices;
    let service = Service::start(config).with_context(|| format!("starting the service on {}", data.display()))?;
    let renderer = service.state.renderer.describe();
    let object = match (&a.object, &a.material_file, &a.object_file) {
        (Some(o), _, _) => o.clone(),
        (None, Some(m), Some(o)) => put_files(&service, m, o)?,
        _ => {
            let t0 = Instant::now();
            let o = make_object(&service)?;
            eprintln!("benchmark object {o} made in {:.1} s", t0.elapsed().as_secs_f64());
            o
        }
    };
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("ws://{}/v1/stream", listener.local_addr()?);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(srtf::service::serve(listener, service.clone(), async move {
            let _ = stopped.await;
        }));
        let mut base = json!({"elevation": 20, "width": a.size, "height": a.size, "light": [0.3, 0.8, 0.5, 2],
            "shadows": a.shadows == "on"});
        if a.mode == "environment" {
            let sun = srtf::envmap::SkyPatch { theta: 0.6, phi: 1.0, half_theta: 0.2, half_phi: 0.3, radiance: 20.0 };
            let sky = srtf::image_io::encode_exr(&srtf::envmap::synthetic_sky(128, 64, sun), 0.0)?;
            let env = service.state.store.put(AssetKind::Environment, &sky, "bench sky", json!({}))?;
            base = json!({"elevation": 20, "width": a.size, "height": a.size, "mode": "environment",
                "environment": env.id});
        }
        // One warm-up frame: the first upload and the driver's shader compilation.
        let until = Instant::now() + Duration::from_millis(1);
        client(url.clone(), object.clone(), 0, base.clone(), 0.0, until).await?;
        // Then every device: two seconds of a client that does not wait
        // (frames in flight reach the other devices, which upload then).
        let until = Instant::now() + Duration::from_secs(2);
        open_client(url.clone(), object.clone(), 0, base.clone(), a.step_deg, 60.0, until).await?;
        let kind = if a.open_hz > 0.0 {
            format!("open-loop clients sending {} views a second", a.open_hz)
        } else {
            "closed-loop clients".to_string()
        };
        println!(
            "renderer: {renderer}; frames {0} x {0} PNG, {kind} stepping {1} degrees, {2} s each",
            a.size, a.step_deg, a.seconds
        );
        println!(
            "| clients | frames | frames/s | p50 ms | p99 ms | max ms | RSS MiB | peak RSS MiB | GPU resident MiB |"
        );
        println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
        for &n in &counts {
            let t0 = Instant::now();
            let until = t0 + Duration::from_secs_f64(a.seconds);
            let tasks: Vec<_> = (0..n)
                .map(|i| {
                    let (url, object) = (url.clone(), object.clone());
                    if a.open_hz > 0.0 {
                        tokio::spawn(open_client(url, object, i, base.clone(), a.step_deg, a.open_hz, until))
                    } else {
                        tokio::spawn(client(url, object, i, base.clone(), a.step_deg, until))
                    }
                })
                .collect();
            let mut lat = Vec::new();
            for t in tasks {
                lat.extend(t.await??);
            }
            let wall = t0.elapsed().as_secs_f64();
            lat.sort_by(f64::total_cmp);
            let (rss, peak) = memory_mib();
            let gpu = service.state.renderer.resident_bytes() as f64 / (1 << 20) as f64;
            println!(
                "| {n} | {} | {:.1} | {:.0} | {:.0} | {:.0} | {rss:.0} | {peak:.0} | {gpu:.1} |",
                lat.len(),
                lat.len() as f64 / wall,
                1e3 * percentile(&lat, 0.5),
                1e3 * percentile(&lat, 0.99),
                1e3 * lat.last().copied().unwrap_or(f64::NAN),
            );
        }
        let _ = stop.send(());
        let _ = server.await;
        anyhow::Ok(())
    })?;
    drop(tmp);
    Ok(())
}
