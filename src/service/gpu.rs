//! Frames from the resident GPU renderer: one [`Gpu`] device thread started
//! with the service, one [`Renderer`] built on it, and the compressed
//! materials and objects uploaded when first rendered and kept resident
//! under a memory budget, least recently used first out.
//!
//! # Residency
//! [`Lru`] holds typed handles (`Arc<GpuMaterial>`, `Arc<GpuObject>`) by
//! asset id with the bytes each uploaded ([`GpuMaterial::bytes`],
//! [`GpuObject::bytes`]). A frame's job, on the device thread, takes its
//! two assets from it (uploading what is missing), then evicts the least
//! recently used others until the total is within the budget. The two in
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
use std::sync::atomic::{AtomicU64, Ordering};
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

/// The GPU frame renderer (see the module docs).
pub struct GpuFrames {
    gpu: Gpu,
    renderer: Arc<Renderer>,
    resident: Arc<Mutex<Lru<Resident>>>,
    resident_bytes: Arc<AtomicU64>,
    metrics: Arc<Metrics>,
    adapter: String,
}

impl GpuFrames {
    /// Starts the device thread (its queue holds `queue` frames), logs the
    /// adapter and builds the renderer's pipelines on it. `budget` is the
    /// residency budget, bytes.
    pub fn start(queue: usize, budget: u64, metrics: Arc<Metrics>) -> Result<GpuFrames, String> {
        let gpu = Gpu::start(&GpuOptions { queue_capacity: queue.max(1) }).map_err(|e| e.to_string())?;
        let info = gpu.adapter_info().clone();
        let adapter = format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type);
        tracing::info!(adapter = %adapter, driver = %info.driver, budget_mib = budget >> 20, "frames: GPU renderer");
        let renderer = gpu
            .run(|ctx| Renderer::new(&ctx.device))
            .map_err(|e| e.to_string())?
            .map_err(|e| format!("building the render pipelines: {e}"))?;
        metrics.set_gpu(&adapter, budget);
        Ok(GpuFrames {
            gpu,
            renderer: Arc::new(renderer),
            resident: Arc::new(Mutex::new(Lru::new(budget))),
            resident_bytes: Arc::new(AtomicU64::new(0)),
            metrics,
            adapter,
        })
    }

    /// Whether asset `id` is resident now (for tests).
    pub fn is_resident(&self, id: &str) -> bool {
        self.resident.lock().unwrap().contains(id)
    }
}

impl FrameRenderer for GpuFrames {
    fn name(&self) -> &'static str {
        "gpu-1"
    }

    fn describe(&self) -> String {
        self.adapter.clone()
    }

    fn resident_bytes(&self) -> u64 {
        self.resident_bytes.load(Ordering::Relaxed)
    }

    fn render(&self, frame: Prepared) -> BoxFuture<'static, Result<Rendered, FrameError>> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let renderer = self.renderer.clone();
        let resident = self.resident.clone();
        let gauge = self.resident_bytes.clone();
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
            metrics.set_gpu_resident(lru.bytes());
            drop(lru);
            let upload_ms = t0.elapsed().as_secs_f64() * 1e3;
            let mut f = renderer.render(ctx, &material, &object, &frame.params, false)?;
            f.times.render_ms += upload_ms;
            Ok(f)
        };
        let submitted = self.gpu.try_submit_with(job, move |r| {
            let _ = tx.send(r);
        });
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
