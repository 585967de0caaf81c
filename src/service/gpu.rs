//! Frames from the resident GPU renderer: one or more [`Gpu`] device
//! threads started with the service, a [`Renderer`] built on each, and the
//! compressed materials and objects uploaded to a device when first
//! rendered there and kept resident under a memory budget, least recently
//! used first out.
//!
//! # Devices
//! A frame goes to the device with the fewest frames queued or running
//! (the first of those, on a tie), so frames one at a time all go to the
//! first device and only concurrent frames (a stream's frames in flight,
//! several clients) reach the others. On a hardware GPU one device is the
//! default: its queue already overlaps frames. On the software driver
//! (lavapipe, `DeviceType::Cpu`) a device runs a frame's commands on one
//! queue thread, which hands only the draws' and dispatches' bodies to its
//! rasteriser threads, so one frame leaves cores idle in its serial parts;
//! two devices (each its own wgpu instance, queue thread and rasteriser
//! threads) fill them with the other frame's work (`srtf bench render
//! --devices 2`, BENCHMARKS.md). Each device holds its own copy of the
//! assets it renders, under its own budget.
//!
//! # Residency
//! [`Lru`] holds typed handles (`Arc<GpuMaterial>`, `Arc<GpuObject>`) by
//! asset id with the bytes each uploaded ([`GpuMaterial::bytes`],
//! [`GpuObject::bytes`]). A frame's job, on the device thread, takes its
//! two assets from it (uploading what is missing), then evicts the least
//! recently used others until the total is within the budget (per device). The two in
//! use are never evicted by their own frame, so one object larger than the
//! budget still renders (the total then exceeds the budget until the next
//! frame of another object). Evicting drops the handles: wgpu frees the
//! buffers once no job holds them. A render of an evicted asset uploads it
//! again. The renderer's own render targets and shadow maps (sized by the
//! largest frame so far) are not counted.
//!
//! # No blocking on the async runtime
//! [`GpuFrames::render`] queues the job with [`Gpu::try_submit_with`] and
//! awaits a `tokio::sync::oneshot`: a full queue is [`FrameError::Busy`]
//! at once (503 with Retry-After), never a wait on an async thread.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use futures_util::future::BoxFuture;

use super::metrics::Metrics;
use super::render::{FrameError, FrameRenderer, Prepared, Rendered};
use crate::gpu::{Gpu, GpuError, GpuOptions};
use crate::render::gpu::{GpuMaterial, GpuObject, Renderer};

/// A least-recently-used set of resident assets with a byte budget.
#[derive(Debug)]
pub struct Lru<T> {
    budget: u64,
    tick: u64,
    bytes: u64,
    entries: HashMap<String, (T, u64, u64)>,
}

impl<T: Clone> Lru<T> {
    /// An empty set holding at most `budget` bytes (beyond it only while
    /// the assets of one frame alone exceed it).
    pub fn new(budget: u64) -> Lru<T> {
        Lru { budget, tick: 0, bytes: 0, entries: HashMap::new() }
    }

    /// The entry `key`, marked used now.
    pub fn get(&mut self, key: &str) -> Option<T> {
        self.tick += 1;
        let t = self.tick;
        self.entries.get_mut(key).map(|e| {
            e.2 = t;
            e.0.clone()
        })
    }

    /// Inserts `value` of `bytes` under `key`, marked used now.
    pub fn insert(&mut self, key: &str, value: T, bytes: u64) {
        self.tick += 1;
        if let Some(old) = self.entries.insert(key.to_string(), (value, bytes, self.tick)) {
            self.bytes -= old.1;
        }
        self.bytes += bytes;
    }

    /// Evicts least recently used entries other than `keep` until the total
    /// is within the budget; returns the keys evicted, oldest first.
    pub fn evict(&mut self, keep: &[&str]) -> Vec<String> {
        let mut out = Vec::new();
        while self.bytes > self.budget {
            let Some(k) = self
                .entries
                .iter()
                .filter(|(k, _)| !keep.contains(&k.as_str()))
                .min_by_key(|(_, e)| e.2)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            let e = self.entries.remove(&k).expect("the key was just found");
            self.bytes -= e.1;
            out.push(k);
        }
        out
    }

    /// Bytes held.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Whether `key` is resident.
    pub fn contains(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }
}

/// A resident asset.
#[derive(Clone, Debug)]
enum Resident {
    Material(Arc<GpuMaterial>),
    Object(Arc<GpuObject>),
}

/// One device: its thread, its renderer and its resident assets.
struct Device {
    gpu: Gpu,
    renderer: Arc<Renderer>,
    resident: Arc<Mutex<Lru<Resident>>>,
    resident_bytes: Arc<AtomicU64>,
    /// Frames queued or running on it.
    in_flight: Arc<AtomicUsize>,
}

impl Device {
    fn start(queue: usize, budget: u64) -> Result<Device, String> {
        let gpu = Gpu::start(&GpuOptions { queue_capacity: queue.max(1) }).map_err(|e| e.to_string())?;
        let renderer = gpu
            .run(|ctx| Renderer::new(&ctx.device))
            .map_err(|e| e.to_string())?
            .map_err(|e| format!("building the render pipelines: {e}"))?;
        Ok(Device {
            gpu,
            renderer: Arc::new(renderer),
            resident: Arc::new(Mutex::new(Lru::new(budget))),
            resident_bytes: Arc::new(AtomicU64::new(0)),
            in_flight: Arc::new(AtomicUsize::new(0)),
        })
    }
}

/// Devices [`GpuFrames::start`] runs when asked for 0 (automatic): two on
/// the software driver with at least two cores, else one.
pub fn auto_devices(device_type: wgpu::DeviceType, cores: usize) -> usize {
    if device_type == wgpu::DeviceType::Cpu && cores >= 2 { 2 } else { 1 }
}

/// The GPU frame renderer (see the module docs).
pub struct GpuFrames {
    devices: Vec<Device>,
    /// Held while a frame picks its device and marks it busy, so that two
    /// frames submitted at once never both take the same idle device.
    choosing: Mutex<()>,
    metrics: Arc<Metrics>,
    adapter: String,
}

impl GpuFrames {
    /// Starts `devices` device threads (0: [`auto_devices`]; at most 8),
    /// each with a queue of `queue` frames and a residency budget of
    /// `budget` bytes, logs the adapter and builds the renderer's
    /// pipelines on each.
    pub fn start(queue: usize, budget: u64, devices: usize, metrics: Arc<Metrics>) -> Result<GpuFrames, String> {
        let first = Device::start(queue, budget)?;
        let info = first.gpu.adapter_info().clone();
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let n = if devices == 0 { auto_devices(info.device_type, cores) } else { devices.min(8) };
        let mut all = vec![first];
        for _ in 1..n {
            all.push(Device::start(queue, budget)?);
        }
        let mut adapter = format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type);
        if n > 1 {
            adapter.push_str(&format!(", {n} devices"));
        }
        tracing::info!(adapter = %adapter, driver = %info.driver, devices = n, budget_mib = budget >> 20, "frames: GPU renderer");
        metrics.set_gpu(&adapter, budget * n as u64);
        Ok(GpuFrames { devices: all, choosing: Mutex::new(()), metrics, adapter })
    }

    /// Whether asset `id` is resident on some device now (for tests).
    pub fn is_resident(&self, id: &str) -> bool {
        self.devices.iter().any(|d| d.resident.lock().unwrap().contains(id))
    }
}

impl FrameRenderer for GpuFrames {
    fn name(&self) -> &'static str {
        // Every device runs the same driver and pipelines: one name.
        "gpu-1"
    }

    fn describe(&self) -> String {
        self.adapter.clone()
    }

    fn parallelism(&self) -> usize {
        self.devices.len()
    }

    fn resident_bytes(&self) -> u64 {
        self.devices.iter().map(|d| d.resident_bytes.load(Ordering::Relaxed)).sum()
    }

    fn render(&self, frame: Prepared) -> BoxFuture<'static, Result<Rendered, FrameError>> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        // The least busy device, the first of them on a tie, marked busy
        // at once (released below if the submission is refused).
        let choosing = self.choosing.lock().unwrap_or_else(|e| e.into_inner());
        let d = self.devices.iter().min_by_key(|d| d.in_flight.load(Ordering::SeqCst)).expect("at least one device");
        d.in_flight.fetch_add(1, Ordering::SeqCst);
        drop(choosing);
        let renderer = d.renderer.clone();
        let resident = d.resident.clone();
        let gauge = d.resident_bytes.clone();
        let gauges: Vec<Arc<AtomicU64>> = self.devices.iter().map(|d| d.resident_bytes.clone()).collect();
        let metrics = self.metrics.clone();
        let job = move |ctx: &crate::gpu::GpuContext| -> Result<crate::render::gpu::GpuFrame, FrameError> {
            if frame.ticket.abandoned() {
                return Err(FrameError::Failed("abandoned by its request".into()));
            }
            let t0 = std::time::Instant::now();
            let mut lru = resident.lock().unwrap();
            let material = match lru.get(&frame.material_id) {
                Some(Resident::Material(m)) => m,
                _ => {
                    let m = Arc::new(renderer.upload_material(ctx, &frame.material)?);
                    lru.insert(&frame.material_id, Resident::Material(m.clone()), m.bytes);
                    metrics.gpu_upload("material");
                    m
                }
            };
            let object = match lru.get(&frame.object_id) {
                Some(Resident::Object(o)) => o,
                _ => {
                    let o = Arc::new(renderer.upload_object(ctx, &frame.object)?);
                    lru.insert(&frame.object_id, Resident::Object(o.clone()), o.bytes);
                    metrics.gpu_upload("object");
                    o
                }
            };
            for k in lru.evict(&[&frame.material_id, &frame.object_id]) {
                tracing::debug!(asset = %k, "GPU residency: evicted");
                metrics.gpu_eviction();
            }
            gauge.store(lru.bytes(), Ordering::Relaxed);
            metrics.set_gpu_resident(gauges.iter().map(|g| g.load(Ordering::Relaxed)).sum());
            drop(lru);
            let upload_ms = t0.elapsed().as_secs_f64() * 1e3;
            let mut f = renderer.render(ctx, &material, &object, &frame.params, false)?;
            f.times.render_ms += upload_ms;
            Ok(f)
        };
        let in_flight = d.in_flight.clone();
        let done = in_flight.clone();
        let submitted = d.gpu.try_submit_with(job, move |r| {
            done.fetch_sub(1, Ordering::SeqCst);
            let _ = tx.send(r);
        });
        if submitted.is_err() {
            // Refused: the reply was dropped uncalled.
            in_flight.fetch_sub(1, Ordering::SeqCst);
        }
        Box::pin(async move {
            match submitted {
                Ok(()) => {}
                Err(e @ GpuError::Busy { .. }) => return Err(FrameError::Busy(e.to_string())),
                Err(e) => return Err(FrameError::Failed(e.to_string())),
            }
            let f = match rx.await {
                Ok(Ok(r)) => r?,
                Ok(Err(e)) => return Err(FrameError::Failed(e.to_string())),
                Err(_) => return Err(FrameError::Failed("the GPU thread dropped the frame".into())),
            };
            Ok(Rendered { image: f.image, render_ms: f.times.render_ms, readback_ms: f.times.readback_ms })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_devices_only_on_the_software_driver_with_two_cores() {
        assert_eq!(auto_devices(wgpu::DeviceType::Cpu, 2), 2);
        assert_eq!(auto_devices(wgpu::DeviceType::Cpu, 16), 2);
        assert_eq!(auto_devices(wgpu::DeviceType::Cpu, 1), 1);
        assert_eq!(auto_devices(wgpu::DeviceType::DiscreteGpu, 16), 1);
        assert_eq!(auto_devices(wgpu::DeviceType::IntegratedGpu, 2), 1);
    }

    #[test]
    fn lru_evicts_the_least_recently_used_within_budget() {
        let mut l: Lru<u32> = Lru::new(100);
        l.insert("m", 0, 30);
        l.insert("a", 1, 40);
        assert!(l.evict(&["m", "a"]).is_empty());
        l.insert("b", 2, 40);
        // 110 > 100: "a" is the oldest not in use.
        assert_eq!(l.evict(&["m", "b"]), vec!["a".to_string()]);
        assert_eq!(l.bytes(), 70);
        assert_eq!(l.get("m"), Some(0));
        l.insert("a", 1, 40);
        // b is older than m (m was just used) and a is in use.
        assert_eq!(l.evict(&["m", "a"]), vec!["b".to_string()]);
        assert!(l.contains("m") && l.contains("a") && !l.contains("b"));
        // Nothing evictable: over budget until the next frame.
        let mut t: Lru<u32> = Lru::new(10);
        t.insert("m", 0, 30);
        t.insert("o", 0, 30);
        assert!(t.evict(&["m", "o"]).is_empty());
        assert_eq!(t.bytes(), 60);
        t.insert("p", 0, 5);
        assert_eq!(t.evict(&["m", "p"]), vec!["o".to_string()]);
        assert_eq!(t.bytes(), 35);
    }
}
