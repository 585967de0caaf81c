//! Prometheus metrics in the text exposition format (version 0.0.4).
//!
//! A small hand-written registry rather than the `metrics` crate: the
//! service has a handful of series, and a registry owned by each service
//! instance (instead of a process-wide recorder) keeps tests that run
//! several servers in one process independent, with no extra dependencies.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicI64, Ordering};

/// Upper bounds of the job-duration buckets, seconds.
const JOB_BUCKETS: [f64; 10] = [0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0];
/// Upper bounds of the frame-latency buckets, seconds.
const FRAME_BUCKETS: [f64; 12] = [0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];

#[derive(Default)]
struct Histogram {
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, bounds: &[f64], v: f64) {
        if self.counts.is_empty() {
            self.counts = vec![0; bounds.len()];
        }
        for (c, b) in self.counts.iter_mut().zip(bounds) {
            if v <= *b {
                *c += 1;
            }
        }
        self.sum += v;
        self.count += 1;
    }

    fn write(&self, out: &mut String, name: &str, labels: &str, bounds: &[f64]) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (i, b) in bounds.iter().enumerate() {
            let c = self.counts.get(i).copied().unwrap_or(0);
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}", self.count);
        let braces = if labels.is_empty() { String::new() } else { format!("{{{labels}}}") };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

#[derive(Default)]
struct Series {
    requests: BTreeMap<(String, String, u16), u64>,
    jobs: BTreeMap<(String, String), u64>,
    job_seconds: BTreeMap<String, Histogram>,
    frames: BTreeMap<String, u64>,
    frame_seconds: Histogram,
    gpu_uploads: BTreeMap<String, u64>,
    gpu_evictions: u64,
    renderer: String,
    stream_dropped: u64,
    frames_abandoned: u64,
    connections_refused: u64,
}

/// The service's metrics.
#[derive(Default)]
pub struct Metrics {
    queue_depth: AtomicI64,
    running: AtomicI64,
    gpu_resident: AtomicI64,
    gpu_budget: AtomicI64,
    series: Mutex<Series>,
}

impl Metrics {
    /// Sets the number of queued jobs.
    pub fn set_queue_depth(&self, n: usize) {
        self.queue_depth.store(n as i64, Ordering::Relaxed);
    }

    /// Adds `d` to the number of running jobs.
    pub fn running_delta(&self, d: i64) {
        self.running.fetch_add(d, Ordering::Relaxed);
    }

    /// Counts a job that ended in `state`, with its run time if it ran.
    pub fn job_ended(&self, kind: &str, state: &str, seconds: Option<f64>) {
        let mut s = self.series.lock().unwrap();
        *s.jobs.entry((kind.to_string(), state.to_string())).or_default() += 1;
        if let Some(t) = seconds {
            s.job_seconds.entry(kind.to_string()).or_default().observe(&JOB_BUCKETS, t);
        }
    }

    /// Counts a request by method, route template and status.
    pub fn request(&self, method: &str, route: &str, status: u16) {
        *self.series.lock().unwrap().requests.entry((method.to_string(), route.to_string(), status)).or_default() += 1;
    }

    /// Records a rendered frame and its latency.
    pub fn frame(&self, format: &str, seconds: f64) {
        let mut s = self.series.lock().unwrap();
        *s.frames.entry(format.to_string()).or_default() += 1;
        s.frame_seconds.observe(&FRAME_BUCKETS, seconds);
    }

    /// Records the renderer in use (`cpu`, or the GPU adapter) and the GPU budget, bytes.
    pub fn set_gpu(&self, renderer: &str, budget: u64) {
        self.series.lock().unwrap().renderer = renderer.to_string();
        self.gpu_budget.store(budget as i64, Ordering::Relaxed);
    }

    /// Sets the bytes of assets resident on the GPU.
    pub fn set_gpu_resident(&self, bytes: u64) {
        self.gpu_resident.store(bytes as i64, Ordering::Relaxed);
    }

    /// Counts an upload of an asset (`material` or `object`) to the GPU.
    pub fn gpu_upload(&self, kind: &str) {
        *self.series.lock().unwrap().gpu_uploads.entry(kind.to_string()).or_default() += 1;
    }

    /// Counts an asset evicted from the GPU.
    pub fn gpu_eviction(&self) {
        self.series.lock().unwrap().gpu_evictions += 1;
    }

    /// Counts view requests of the frame stream replaced by newer ones before they were rendered.
    pub fn stream_dropped(&self, n: u64) {
        self.series.lock().unwrap().stream_dropped += n;
    }

    /// Counts connections refused by the connection caps.
    pub fn connection_refused(&self) {
        self.series.lock().unwrap().connections_refused += 1;
    }

    /// Counts frames skipped because their request went away before they were rendered.
    pub fn frame_abandoned(&self) {
        self.series.lock().unwrap().frames_abandoned += 1;
    }

    /// The text exposition.
    pub fn render(&self) -> String {
        let mut o = String::new();
        let s = self.series.lock().unwrap();
        o.push_str("# HELP srtf_jobs_queued Jobs waiting for a worker.\n# TYPE srtf_jobs_queued gauge\n");
        let _ = writeln!(o, "srtf_jobs_queued {}", self.queue_depth.load(Ordering::Relaxed));
        o.push_str("# HELP srtf_jobs_running Jobs on a worker.\n# TYPE srtf_jobs_running gauge\n");
        let _ = writeln!(o, "srtf_jobs_running {}", self.running.load(Ordering::Relaxed));
        o.push_str("# HELP srtf_jobs_total Jobs ended, by kind and final state.\n# TYPE srtf_jobs_total counter\n");
        for ((k, st), n) in &s.jobs {
            let _ = writeln!(o, "srtf_jobs_total{{kind=\"{k}\",state=\"{st}\"}} {n}");
        }
        o.push_str("# HELP srtf_job_duration_seconds Run time of jobs.\n# TYPE srtf_job_duration_seconds histogram\n");
        for (k, h) in &s.job_seconds {
            h.write(&mut o, "srtf_job_duration_seconds", &format!("kind=\"{k}\""), &JOB_BUCKETS);
        }
        o.push_str("# HELP srtf_frames_total Frames rendered, by format.\n# TYPE srtf_frames_total counter\n");
        for (f, n) in &s.frames {
            let _ = writeln!(o, "srtf_frames_total{{format=\"{f}\"}} {n}");
        }
        o.push_str("# HELP srtf_frame_duration_seconds Frame latency (render and encode).\n");
        o.push_str("# TYPE srtf_frame_duration_seconds histogram\n");
        s.frame_seconds.write(&mut o, "srtf_frame_duration_seconds", "", &FRAME_BUCKETS);
        o.push_str("# HELP srtf_renderer_info The frame renderer (cpu, or the GPU adapter).\n");
        o.push_str("# TYPE srtf_renderer_info gauge\n");
        let name = if s.renderer.is_empty() { "cpu" } else { s.renderer.as_str() };
        let _ = writeln!(o, "srtf_renderer_info{{renderer=\"{}\"}} 1", name.replace(['"', '\\', '\n'], "_"));
        o.push_str("# HELP srtf_gpu_resident_bytes Bytes of materials and objects resident on the GPU.\n");
        o.push_str("# TYPE srtf_gpu_resident_bytes gauge\n");
        let _ = writeln!(o, "srtf_gpu_resident_bytes {}", self.gpu_resident.load(Ordering::Relaxed));
        o.push_str("# HELP srtf_gpu_budget_bytes The GPU residency budget.\n# TYPE srtf_gpu_budget_bytes gauge\n");
        let _ = writeln!(o, "srtf_gpu_budget_bytes {}", self.gpu_budget.load(Ordering::Relaxed));
        o.push_str("# HELP srtf_gpu_uploads_total Assets uploaded to the GPU, by kind.\n");
        o.push_str("# TYPE srtf_gpu_uploads_total counter\n");
        for (k, n) in &s.gpu_uploads {
            let _ = writeln!(o, "srtf_gpu_uploads_total{{kind=\"{k}\"}} {n}");
        }
        o.push_str("# HELP srtf_gpu_evictions_total Assets evicted from the GPU.\n");
        o.push_str("# TYPE srtf_gpu_evictions_total counter\n");
        let _ = writeln!(o, "srtf_gpu_evictions_total {}", s.gpu_evictions);
        o.push_str("# HELP srtf_stream_dropped_total Stream view requests replaced before rendering.\n");
        o.push_str("# TYPE srtf_stream_dropped_total counter\n");
        let _ = writeln!(o, "srtf_stream_dropped_total {}", s.stream_dropped);
        o.push_str("# HELP srtf_frames_abandoned_total Frames skipped: their request went away first.\n");
        o.push_str("# TYPE srtf_frames_abandoned_total counter\n");
        let _ = writeln!(o, "srtf_frames_abandoned_total {}", s.frames_abandoned);
        o.push_str(
            "# HELP srtf_connections_refused_total Connections refused by the connection caps (total, per client).\n",
        );
        o.push_str("# TYPE srtf_connections_refused_total counter\n");
        let _ = writeln!(o, "srtf_connections_refused_total {}", s.connections_refused);
        o.push_str("# HELP srtf_http_requests_total HTTP requests, by method, route and status.\n");
        o.push_str("# TYPE srtf_http_requests_total counter\n");
        for ((m, r, st), n) in &s.requests {
            let _ = writeln!(o, "srtf_http_requests_total{{method=\"{m}\",route=\"{r}\",status=\"{st}\"}} {n}");
        }
        o
    }
}
