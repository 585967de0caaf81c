//! The one owner of the GPU: a dedicated thread that holds the wgpu
//! `Instance`, `Adapter`, `Device` and `Queue`, and runs jobs sent to it over
//! a bounded channel.
//!
//! A job is a closure `FnOnce(&GpuContext) -> R`. Its result goes back through
//! a one-shot reply: [`Gpu::submit`] and [`Gpu::run`] hand back a
//! [`JobHandle`] to block on (the command line), and [`Gpu::try_submit_with`]
//! takes any reply closure, so an async server can pass the sending half of a
//! `tokio::sync::oneshot` channel and `await` the other. The channel's
//! capacity is the back-pressure: [`Gpu::try_submit`] fails with
//! [`GpuError::Busy`] instead of waiting (a 503 with Retry-After), while
//! [`Gpu::submit`] waits for room.
//!
//! Jobs run one at a time in submission order. A job that panics (a wgpu
//! validation error panics by default) is reported to its caller as
//! [`GpuError::JobPanicked`] and the thread goes on with the next job.
//! GPU objects (`wgpu::Buffer`, `wgpu::Texture`, ...) are reference-counted
//! handles that are `Send + Sync`: data uploaded by one job stays resident
//! while the caller keeps its handles, and later jobs can use them.
//!
//! Adapter choice: a discrete GPU, then an integrated one, then a virtual one,
//! then a software rasteriser (`DeviceType::Cpu`, e.g. Mesa's lavapipe, from
//! the Debian package `mesa-vulkan-drivers`). OpenGL is searched only when
//! Vulkan, Metal and DX12 offer nothing. `WGPU_BACKEND` (e.g. `vulkan`) sets the backends
//! and `WGPU_ADAPTER_NAME` (a case-insensitive substring) picks an adapter
//! by name, as in wgpu's own examples.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Errors starting the GPU or running a job on it.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter was found on any enabled backend.
    #[error(
        "no GPU adapter found (backends {backends:?}{filter}); for a software one install Mesa's Vulkan driver \
         (Debian: apt-get install mesa-vulkan-drivers libvulkan1)"
    )]
    NoAdapter {
        /// The backends that were searched.
        backends: wgpu::Backends,
        /// A note on the name filter in use, or empty.
        filter: String,
    },
    /// The adapter refused to create a device.
    #[error("the adapter {adapter} could not create a device: {error}")]
    RequestDevice {
        /// The adapter's name.
        adapter: String,
        /// The underlying error.
        error: wgpu::RequestDeviceError,
    },
    /// The device thread could not be spawned.
    #[error("cannot spawn the GPU thread: {0}")]
    Spawn(std::io::Error),
    /// The job queue is full: try again later.
    #[error("the GPU is busy: {capacity} jobs are already waiting")]
    Busy {
        /// The queue's capacity, jobs.
        capacity: usize,
    },
    /// The device thread has stopped (it was shut down or died), so the job
    /// was not run or its result was lost.
    #[error("the GPU thread has stopped")]
    Stopped,
    /// The job panicked; the device thread goes on.
    #[error("a GPU job panicked: {0}")]
    JobPanicked(String),
}

/// Settings for [`Gpu::start`].
#[derive(Clone, Debug)]
pub struct GpuOptions {
    /// Most jobs waiting to run (not counting the one running); at least 1.
    pub queue_capacity: usize,
}

impl Default for GpuOptions {
    fn default() -> Self {
        GpuOptions { queue_capacity: 16 }
    }
}

/// What a job sees: the wgpu objects, owned by the device thread.
#[derive(Debug)]
pub struct GpuContext {
    /// The instance the adapter came from.
    pub instance: wgpu::Instance,
    /// The chosen adapter.
    pub adapter: wgpu::Adapter,
    /// The logical device.
    pub device: wgpu::Device,
    /// The device's queue.
    pub queue: wgpu::Queue,
    /// The adapter's description.
    pub info: wgpu::AdapterInfo,
}

type Job = Box<dyn FnOnce(&GpuContext) + Send>;

/// The handle to the device thread. Dropping it lets the queued jobs finish,
/// then stops the thread and waits for it. It is `Send + Sync`: share it with
/// an `Arc`.
#[derive(Debug)]
pub struct Gpu {
    sender: Option<SyncSender<Job>>,
    thread: Option<JoinHandle<()>>,
    info: wgpu::AdapterInfo,
    capacity: usize,
    queued: Arc<AtomicUsize>,
    start_time: Duration,
}

/// The pending result of a job submitted with [`Gpu::submit`].
#[derive(Debug)]
pub struct JobHandle<R> {
    receiver: Receiver<Result<R, GpuError>>,
}

impl<R> JobHandle<R> {
    /// Blocks until the job has run and returns its result.
    pub fn wait(self) -> Result<R, GpuError> {
        self.receiver.recv().unwrap_or(Err(GpuError::Stopped))
    }
}

impl Gpu {
    /// Chooses an adapter, creates the device on a new thread and returns once
    /// it is ready (or failed). Logs the adapter chosen.
    pub fn start(options: &GpuOptions) -> Result<Gpu, GpuError> {
        let started = Instant::now();
        let capacity = options.queue_capacity.max(1);
        let (sender, receiver) = mpsc::sync_channel::<Job>(capacity);
        let (ready_tx, ready_rx) = mpsc::sync_channel(1);
        let queued = Arc::new(AtomicUsize::new(0));
        let thread_queued = queued.clone();
        let thread = std::thread::Builder::new()
            .name("srtf-gpu".into())
            .spawn(move || {
                let context = match create_context() {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(context.info.clone()));
                drop(ready_tx);
                while let Ok(job) = receiver.recv() {
                    thread_queued.fetch_sub(1, Ordering::SeqCst);
                    job(&context);
                }
                // Let the last submissions finish before the device is dropped.
                let _ = context.device.poll(wgpu::PollType::wait_indefinitely());
            })
            .map_err(GpuError::Spawn)?;
        let info = match ready_rx.recv() {
            Ok(Ok(info)) => info,
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e);
            }
            Err(_) => {
                let _ = thread.join();
                return Err(GpuError::Stopped);
            }
        };
        let start_time = started.elapsed();
        tracing::info!(
            adapter = %info.name,
            backend = ?info.backend,
            device_type = ?info.device_type,
            driver = %info.driver,
            driver_info = %info.driver_info,
            start_ms = start_time.as_secs_f64() * 1e3,
            "GPU ready"
        );
        Ok(Gpu { sender: Some(sender), thread: Some(thread), info, capacity, queued, start_time })
    }

    /// Starts a GPU for a test named `test` with `options`. Without an
    /// adapter it panics when the environment variable `CI` is `true` (CI must
    /// never skip GPU tests silently); elsewhere it prints a loud message and
    /// returns `None`, and the test should return.
    pub fn start_for_test(test: &str, options: &GpuOptions) -> Option<Gpu> {
        match Gpu::start(options) {
            Ok(gpu) => Some(gpu),
            Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") => {
                panic!("{test}: CI=true and the GPU did not start: {e}")
            }
            Err(e) => {
                eprintln!("\n!!!!! SKIPPING GPU TEST {test}: {e}\n!!!!! (under CI=true this test fails instead)\n");
                None
            }
        }
    }

    /// The adapter in use.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    /// How long [`Gpu::start`] took, from the call to the device being ready.
    pub fn start_time(&self) -> Duration {
        self.start_time
    }

    /// The job queue's capacity (jobs waiting, not counting the one running).
    pub fn queue_capacity(&self) -> usize {
        self.capacity
    }

    /// Jobs submitted and not yet started (a gauge for metrics).
    pub fn queued(&self) -> usize {
        self.queued.load(Ordering::SeqCst)
    }

    /// Queues `job`, waiting for room if the queue is full; the handle gives
    /// its result.
    pub fn submit<R, F>(&self, job: F) -> Result<JobHandle<R>, GpuError>
    where
        R: Send + 'static,
        F: FnOnce(&GpuContext) -> R + Send + 'static,
    {
        let (tx, receiver) = mpsc::sync_channel(1);
        self.send(wrap(job, move |r| drop(tx.send(r))), true)?;
        Ok(JobHandle { receiver })
    }

    /// Queues `job` if there is room, or fails at once with
    /// [`GpuError::Busy`]; the handle gives its result.
    pub fn try_submit<R, F>(&self, job: F) -> Result<JobHandle<R>, GpuError>
    where
        R: Send + 'static,
        F: FnOnce(&GpuContext) -> R + Send + 'static,
    {
        let (tx, receiver) = mpsc::sync_channel(1);
        self.send(wrap(job, move |r| drop(tx.send(r))), false)?;
        Ok(JobHandle { receiver })
    }

    /// Queues `job` if there is room, or fails at once with
    /// [`GpuError::Busy`]. Once the job has run, `reply` receives its result
    /// on the device thread (it should only hand it on, e.g. send it down a
    /// `tokio::sync::oneshot` channel). If the job is refused, `reply` is
    /// dropped uncalled.
    pub fn try_submit_with<R, F, C>(&self, job: F, reply: C) -> Result<(), GpuError>
    where
        R: Send + 'static,
        F: FnOnce(&GpuContext) -> R + Send + 'static,
        C: FnOnce(Result<R, GpuError>) + Send + 'static,
    {
        self.send(wrap(job, reply), false)
    }

    /// Runs `job` and waits for its result ([`Gpu::submit`] then
    /// [`JobHandle::wait`]).
    pub fn run<R, F>(&self, job: F) -> Result<R, GpuError>
    where
        R: Send + 'static,
        F: FnOnce(&GpuContext) -> R + Send + 'static,
    {
        self.submit(job)?.wait()
    }

    fn send(&self, job: Job, block: bool) -> Result<(), GpuError> {
        let sender = self.sender.as_ref().ok_or(GpuError::Stopped)?;
        // Count first, so that the thread's decrement never comes before it.
        self.queued.fetch_add(1, Ordering::SeqCst);
        let result = if block {
            sender.send(job).map_err(|_| GpuError::Stopped)
        } else {
            sender.try_send(job).map_err(|e| match e {
                TrySendError::Full(_) => GpuError::Busy { capacity: self.capacity },
                TrySendError::Disconnected(_) => GpuError::Stopped,
            })
        };
        if result.is_err() {
            self.queued.fetch_sub(1, Ordering::SeqCst);
        }
        result
    }
}

impl Drop for Gpu {
    fn drop(&mut self) {
        drop(self.sender.take());
        if let Some(thread) = self.thread.take() {
            // A job that drops the last handle runs on the device thread itself.
            if thread.thread().id() != std::thread::current().id() {
                let _ = thread.join();
            }
        }
    }
}

/// Boxes `job` so that its result, or its panic, goes to `reply`.
fn wrap<R, F, C>(job: F, reply: C) -> Job
where
    R: Send + 'static,
    F: FnOnce(&GpuContext) -> R + Send + 'static,
    C: FnOnce(Result<R, GpuError>) + Send + 'static,
{
    Box::new(move |context: &GpuContext| {
        let result = catch_unwind(AssertUnwindSafe(|| job(context))).map_err(|payload| {
            let message = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "(no message)".into());
            GpuError::JobPanicked(message)
        });
        reply(result);
    })
}

/// The rank of an adapter: lower is preferred.
fn rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let kind = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    let backend = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        wgpu::Backend::Gl => 1,
        _ => 2,
    };
    (kind, backend)
}

/// Picks the preferred adapter among `infos` whose name contains `name`
/// (case-insensitive) when given; returns its index.
pub fn choose_adapter(infos: &[wgpu::AdapterInfo], name: Option<&str>) -> Option<usize> {
    let wanted = name.map(str::to_lowercase);
    (0..infos.len())
        .filter(|&i| wanted.as_ref().is_none_or(|w| infos[i].name.to_lowercase().contains(w.as_str())))
        .min_by_key(|&i| rank(&infos[i]))
}

/// Creates the instance, chooses the adapter and creates the device (on the
/// device thread).
fn create_context() -> Result<GpuContext, GpuError> {
    // OpenGL only if nothing else is found (probing it also makes EGL print
    // warnings on a headless machine), unless WGPU_BACKEND says otherwise.
    let attempts = match wgpu::Backends::from_env() {
        Some(backends) => vec![backends],
        None => vec![wgpu::Backends::PRIMARY, wgpu::Backends::SECONDARY],
    };
    let name = std::env::var("WGPU_ADAPTER_NAME").ok().filter(|n| !n.is_empty());
    let mut searched = wgpu::Backends::empty();
    for backends in attempts {
        searched |= backends;
        let descriptor =
            wgpu::InstanceDescriptor { backends, ..wgpu::InstanceDescriptor::new_without_display_handle_from_env() };
        let instance = wgpu::Instance::new(descriptor);
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        let infos: Vec<wgpu::AdapterInfo> = adapters.iter().map(|a| a.get_info()).collect();
        for info in &infos {
            tracing::debug!(adapter = %info.name, backend = ?info.backend, device_type = ?info.device_type, "GPU adapter found");
        }
        if let Some(index) = choose_adapter(&infos, name.as_deref()) {
            return create_device(instance, adapters, infos, index);
        }
    }
    Err(GpuError::NoAdapter {
        backends: searched,
        filter: name.as_ref().map(|n| format!(", name containing {n:?} from WGPU_ADAPTER_NAME")).unwrap_or_default(),
    })
}

/// Creates the device on adapter `index` of `adapters`.
fn create_device(
    instance: wgpu::Instance,
    mut adapters: Vec<wgpu::Adapter>,
    infos: Vec<wgpu::AdapterInfo>,
    index: usize,
) -> Result<GpuContext, GpuError> {
    let adapter = adapters.swap_remove(index);
    let info = infos[index].clone();
    // Optional features the renderer can use where present.
    let features = adapter.features() & wgpu::Features::FLOAT32_FILTERABLE;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("srtf"),
        required_features: features,
        // All the adapter offers: large 3D textures for f_core, many bindings.
        required_limits: adapter.limits(),
        ..Default::default()
    }))
    .map_err(|error| GpuError::RequestDevice { adapter: info.name.clone(), error })?;
    device.set_device_lost_callback(|reason, message| {
        tracing::error!(?reason, %message, "GPU device lost");
    });
    Ok(GpuContext { instance, adapter, device, queue, info })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(name: &str, device_type: wgpu::DeviceType, backend: wgpu::Backend) -> wgpu::AdapterInfo {
        wgpu::AdapterInfo { name: name.into(), ..wgpu::AdapterInfo::new(device_type, backend) }
    }

    #[test]
    fn hardware_is_preferred_and_software_accepted() {
        use wgpu::{Backend, DeviceType};
        let lavapipe = info("llvmpipe (LLVM 15.0.6, 256 bits)", DeviceType::Cpu, Backend::Vulkan);
        let gl = info("llvmpipe gl", DeviceType::Cpu, Backend::Gl);
        let igpu = info("Intel UHD", DeviceType::IntegratedGpu, Backend::Vulkan);
        let dgpu = info("NVIDIA H100", DeviceType::DiscreteGpu, Backend::Vulkan);
        assert_eq!(choose_adapter(&[gl.clone(), lavapipe.clone()], None), Some(1));
        assert_eq!(choose_adapter(&[lavapipe.clone(), igpu.clone(), dgpu.clone()], None), Some(2));
        assert_eq!(choose_adapter(&[lavapipe.clone(), igpu.clone()], None), Some(1));
        assert_eq!(choose_adapter(&[lavapipe.clone(), dgpu.clone()], Some("LLVMPIPE")), Some(0));
        assert_eq!(choose_adapter(&[dgpu], Some("radeon")), None);
        assert_eq!(choose_adapter(&[], None), None);
    }
}
