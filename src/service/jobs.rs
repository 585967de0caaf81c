//! Precompute jobs: a bounded queue feeding a pool of worker threads, with
//! every state change persisted in the store.
//!
//! # Why threads, not tasks
//! A precompute is seconds to minutes of CPU work (itself parallel on the
//! rayon pool). On the tokio runtime it would starve the request handlers;
//! on `spawn_blocking` it would hold one of tokio's blocking threads, which
//! are meant for short calls. So jobs run on `workers` dedicated
//! `std::thread`s that block on a condition variable for the next job.
//!
//! # States
//! `queued -> running -> done | failed | cancelled`; a queued job can be
//! cancelled at once, a running one stops at its precompute's next
//! cancellation check. A job's id is its *key*: the BLAKE3 of its kind and
//! canonical inputs (asset ids and the full settings, defaults filled in)
//! and the estimator version, so submitting the same work twice finds the
//! same job, and the finished job's result is the existing asset.
//!
//! # Nothing lost
//! The record is written to redb (fsync on commit) when a job is queued,
//! starts, and ends. At start ([`Jobs::start`]) every record still
//! `queued` or `running` (the process died or was stopped) is queued again,
//! in creation order, unless one of its input assets is gone, in which case
//! it is marked failed with that reason. Material jobs checkpoint every
//! finished work unit under `checkpoints/<job id>/`, so a re-queued job
//! resumes rather than starts over. A graceful shutdown cancels running
//! jobs and leaves them `queued` for the next start.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::metrics::Metrics;
use super::store::{AssetKind, Store, StoreError, now_rfc3339};
use super::work;

/// What a job computes, with every input resolved and every setting explicit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum JobSpec {
    /// Shell transport of a volume, then its compression: a material asset
    /// and a compressed asset.
    Material {
        /// The volume asset's id.
        volume: String,
        /// Transport settings, defaults filled in.
        settings: crate::transport::Settings,
    },
    /// Core radiance and transfer of a mesh in a material over a core: an object asset.
    Object {
        /// The mesh.
        mesh: MeshSource,
        /// The material asset's id.
        material: String,
        /// The core below the shell, 1/mm.
        core: crate::scene::HomogeneousCore,
        /// Object settings, defaults filled in.
        settings: crate::object::ObjectSettings,
    },
}

/// Where an object's mesh comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum MeshSource {
    /// A mesh asset (an upload), by id.
    Asset(String),
    /// A built-in mesh by name (slab, sphere, torus, shape).
    Builtin(String),
}

impl JobSpec {
    /// The kind's name.
    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::Material { .. } => "material",
            JobSpec::Object { .. } => "object",
        }
    }

    /// The deterministic key (and id) of this work.
    pub fn key(&self) -> String {
        let mut h = blake3::Hasher::new();
        h.update(b"srtf-job-1\0");
        h.update(crate::transport::ESTIMATOR_VERSION.as_bytes());
        h.update(b"\0");
        h.update(serde_json::to_string(self).expect("job specs serialise").as_bytes());
        h.finalize().to_hex().to_string()
    }

    /// The input assets the job reads: (kind, id).
    pub fn inputs(&self) -> Vec<(AssetKind, String)> {
        match self {
            JobSpec::Material { volume, .. } => vec![(AssetKind::Volume, volume.clone())],
            JobSpec::Object { mesh, material, .. } => {
                let mut v = vec![(AssetKind::Material, material.clone())];
                if let MeshSource::Asset(id) = mesh {
                    v.push((AssetKind::Mesh, id.clone()));
                }
                v
            }
        }
    }
}

/// A job's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// On a worker.
    Running,
    /// Finished; `result` names the assets.
    Done,
    /// Stopped by an error; `error` says why.
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl JobState {
    /// Whether the job will not change again (unless resubmitted).
    pub fn is_terminal(self) -> bool {
        matches!(self, JobState::Done | JobState::Failed | JobState::Cancelled)
    }
}

/// A job as persisted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// The job's id (its key).
    pub id: String,
    /// `material` or `object`.
    pub kind: String,
    /// A human name.
    pub name: String,
    /// What it computes.
    pub inputs: JobSpec,
    /// Its state.
    pub state: JobState,
    /// Fraction done, 0 to 1 (persisted at state changes; live while running).
    pub progress: f64,
    /// Why it failed, or a note (e.g. why it was re-queued).
    pub error: Option<String>,
    /// When it was (last) submitted, RFC 3339.
    pub created: String,
    /// When its last run started.
    pub started: Option<String>,
    /// When it ended.
    pub finished: Option<String>,
    /// Runs started (more than 1 after a restart).
    pub attempts: u32,
    /// The assets made, by role (`material`, `compressed`, `object`).
    pub result: BTreeMap<String, String>,
}

/// A job as the API shows it: the record, live progress and an estimate.
#[derive(Clone, Debug, Serialize)]
pub struct JobView {
    /// The record, with live progress while running.
    #[serde(flatten)]
    pub record: JobRecord,
    /// Estimated seconds left (running jobs with some progress).
    pub eta_seconds: Option<f64>,
    /// A cancel was requested and the job has not stopped yet.
    pub cancel_requested: bool,
}

/// Configuration of the job system.
#[derive(Clone, Debug)]
pub struct JobsConfig {
    /// Worker threads (each job also uses the rayon pool inside).
    pub workers: usize,
    /// Most jobs waiting at once; a submission beyond gets 429.
    pub queue_capacity: usize,
    /// Most jobs queued or running at once from one client address; a
    /// submission beyond gets 429 (so one client cannot fill the queue).
    pub per_client: usize,
}

/// Why a submission was refused.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    /// The queue is full.
    #[error("the job queue is full ({0} jobs waiting)")]
    Full(usize),
    /// The client has as many jobs queued or running as it may.
    #[error("this client has {0} jobs queued or running, its quota")]
    Quota(usize),
    /// The service is shutting down.
    #[error("the service is shutting down")]
    ShuttingDown,
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Why a cancel was refused.
#[derive(Debug, thiserror::Error)]
pub enum CancelError {
    /// No such job.
    #[error("no job {0}")]
    NotFound(String),
    /// The job already ended.
    #[error("job {0} has already ended ({1:?})")]
    Ended(String, JobState),
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The outcome of a submission.
#[derive(Debug)]
pub enum Submitted {
    /// The work was done before; the job names its result.
    Existing(JobView),
    /// The job is queued or running (newly, or from an earlier submission).
    Pending(JobView),
}

/// Progress of a running job, shared with its worker.
struct Live {
    progress: AtomicU64,
    cancel: AtomicBool,
    started: Instant,
}

impl Live {
    fn set(&self, f: f64) {
        self.progress.store(f.clamp(0.0, 1.0).to_bits(), Ordering::Relaxed);
    }
    fn get(&self) -> f64 {
        f64::from_bits(self.progress.load(Ordering::Relaxed))
    }
}

struct Inner {
    store: Arc<Store>,
    config: JobsConfig,
    metrics: Arc<Metrics>,
    queue: Mutex<VecDeque<String>>,
    wake: Condvar,
    live: Mutex<HashMap<String, Arc<Live>>>,
    shutdown: AtomicBool,
    /// Serialises submissions and cancels (read-modify-write of records).
    submit_lock: Mutex<()>,
    /// Who submitted each job that may still be queued or running (for the
    /// per-client quota; in memory only, pruned as jobs end).
    owners: Mutex<HashMap<String, std::net::IpAddr>>,
}

/// The job system: cheap to clone.
#[derive(Clone)]
pub struct Jobs {
    inner: Arc<Inner>,
    handles: Arc<Mutex<Vec<std::thread::JoinHandle<()>>>>,
}

impl Jobs {
    /// Recovers interrupted jobs from the store and starts the workers.
    pub fn start(store: Arc<Store>, config: JobsConfig, metrics: Arc<Metrics>) -> Result<Jobs, StoreError> {
        let inner = Arc::new(Inner {
            store,
            config: config.clone(),
            metrics,
            queue: Mutex::new(VecDeque::new()),
            wake: Condvar::new(),
            live: Mutex::new(HashMap::new()),
            shutdown: AtomicBool::new(false),
            submit_lock: Mutex::new(()),
            owners: Mutex::new(HashMap::new()),
        });
        let jobs = Jobs { inner: inner.clone(), handles: Arc::new(Mutex::new(Vec::new())) };
        jobs.recover()?;
        let mut hs = jobs.handles.lock().unwrap();
        for n in 0..config.workers.max(1) {
            let inner = inner.clone();
            hs.push(
                std::thread::Builder::new()
                    .name(format!("srtf-job-{n}"))
                    .spawn(move || worker(&inner))
                    .map_err(StoreError::Io)?,
            );
        }
        drop(hs);
        Ok(jobs)
    }

    fn recover(&self) -> Result<(), StoreError> {
        let s = &self.inner.store;
        let mut pending: Vec<JobRecord> =
            s.jobs::<JobRecord>()?.into_iter().filter(|j| !j.state.is_terminal()).collect();
        pending.sort_by(|a, b| a.created.cmp(&b.created));
        let mut q = self.inner.queue.lock().unwrap();
        for mut j in pending {
            let missing: Vec<String> = j
                .inputs
                .inputs()
                .into_iter()
                .filter(|(k, id)| !s.has(*k, id))
                .map(|(k, id)| format!("{} {id}", k.name()))
                .collect();
            if let Some(why) = s.rebuilt() {
                // The sidecar of a running job is as old as its last state
                // change; the job is not resumed on a record that may be stale.
                j.state = JobState::Failed;
                j.error = Some(format!("interrupted: {why}; submit it again"));
                j.finished = Some(now_rfc3339());
                tracing::warn!(job = %j.id, error = ?j.error, "unfinished job failed after the rebuild");
            } else if !missing.is_empty() {
                j.state = JobState::Failed;
                j.error = Some(format!("after a restart, input {} is missing", missing.join(", ")));
                j.finished = Some(now_rfc3339());
                tracing::warn!(job = %j.id, error = ?j.error, "interrupted job cannot resume");
            } else {
                if j.state == JobState::Running {
                    j.error = Some(format!("re-queued after an interrupted run (attempt {})", j.attempts));
                }
                j.state = JobState::Queued;
                tracing::info!(job = %j.id, kind = %j.kind, "re-queued an interrupted job");
                q.push_back(j.id.clone());
            }
            s.put_job(&j.id, &j)?;
        }
        self.inner.metrics.set_queue_depth(q.len());
        Ok(())
    }

    /// Submits `spec` (named `name`): an existing finished job returns its
    /// result; a queued or running one is returned as is; a new, failed or
    /// cancelled one is queued.
    pub fn submit(&self, spec: JobSpec, name: &str) -> Result<Submitted, SubmitError> {
        self.submit_as(spec, name, None)
    }

    /// [`Jobs::submit`] on behalf of the client at `client`, held to
    /// [`JobsConfig::per_client`] jobs queued or running at once.
    pub fn submit_as(
        &self,
        spec: JobSpec,
        name: &str,
        client: Option<std::net::IpAddr>,
    ) -> Result<Submitted, SubmitError> {
        if self.inner.shutdown.load(Ordering::Relaxed) {
            return Err(SubmitError::ShuttingDown);
        }
        let _g = self.inner.submit_lock.lock().unwrap();
        let id = spec.key();
        let s = &self.inner.store;
        if let Some(j) = s.job::<JobRecord>(&id)? {
            match j.state {
                JobState::Done if j.result.iter().all(|(role, a)| result_kind(role).is_none_or(|k| s.has(k, a))) => {
                    return Ok(Submitted::Existing(self.view(j)));
                }
                JobState::Queued | JobState::Running => return Ok(Submitted::Pending(self.view(j))),
                _ => {}
            }
        }
        let mut q = self.inner.queue.lock().unwrap();
        if q.len() >= self.inner.config.queue_capacity {
            return Err(SubmitError::Full(q.len()));
        }
        let mut owners = self.inner.owners.lock().unwrap();
        if let Some(ip) = client {
            let live = self.inner.live.lock().unwrap();
            owners.retain(|job, _| q.contains(job) || live.contains_key(job));
            let mine = owners.values().filter(|&&o| o == ip).count();
            if mine >= self.inner.config.per_client.max(1) {
                return Err(SubmitError::Quota(mine));
            }
            owners.insert(id.clone(), ip);
        }
        drop(owners);
        let prev = s.job::<JobRecord>(&id)?;
        let rec = JobRecord {
            id: id.clone(),
            kind: spec.kind().to_string(),
            name: name.to_string(),
            inputs: spec,
            state: JobState::Queued,
            progress: 0.0,
            error: None,
            created: now_rfc3339(),
            started: None,
            finished: None,
            attempts: prev.map_or(0, |p| p.attempts),
            result: BTreeMap::new(),
        };
        s.put_job(&id, &rec)?;
        q.push_back(id);
        self.inner.metrics.set_queue_depth(q.len());
        drop(q);
        self.inner.wake.notify_one();
        Ok(Submitted::Pending(self.view(rec)))
    }

    /// The job `id` with live progress, if it exists.
    pub fn get(&self, id: &str) -> Result<Option<JobView>, StoreError> {
        Ok(self.inner.store.job::<JobRecord>(id)?.map(|j| self.view(j)))
    }

    /// Every job, newest first.
    pub fn list(&self) -> Result<Vec<JobView>, StoreError> {
        let mut v: Vec<JobRecord> = self.inner.store.jobs()?;
        v.sort_by(|a, b| b.created.cmp(&a.created));
        Ok(v.into_iter().map(|j| self.view(j)).collect())
    }

    fn view(&self, mut record: JobRecord) -> JobView {
        let live = self.inner.live.lock().unwrap().get(&record.id).cloned();
        let (mut eta_seconds, mut cancel_requested) = (None, false);
        if let Some(l) = live.filter(|_| record.state == JobState::Running) {
            let p = l.get();
            record.progress = p;
            cancel_requested = l.cancel.load(Ordering::Relaxed);
            if p > 0.005 {
                let t = l.started.elapsed().as_secs_f64();
                eta_seconds = Some(t * (1.0 - p) / p);
            }
        }
        JobView { record, eta_seconds, cancel_requested }
    }

    /// Cancels a queued or running job.
    pub fn cancel(&self, id: &str) -> Result<JobView, CancelError> {
        let _g = self.inner.submit_lock.lock().unwrap();
        let s = &self.inner.store;
        let mut j = s.job::<JobRecord>(id)?.ok_or_else(|| CancelError::NotFound(id.to_string()))?;
        match j.state {
            JobState::Queued => {
                let mut q = self.inner.queue.lock().unwrap();
                q.retain(|x| x != id);
                self.inner.metrics.set_queue_depth(q.len());
                // A worker may have just taken it: it re-reads the record and skips it.
                j.state = JobState::Cancelled;
                j.error = None;
                j.finished = Some(now_rfc3339());
                s.put_job(id, &j)?;
                self.inner.metrics.job_ended(&j.kind, "cancelled", None);
            }
            JobState::Running => {
                if let Some(l) = self.inner.live.lock().unwrap().get(id) {
                    l.cancel.store(true, Ordering::Relaxed);
                }
            }
            st => return Err(CancelError::Ended(id.to_string(), st)),
        }
        Ok(self.view(j))
    }

    /// Jobs waiting.
    pub fn queue_depth(&self) -> usize {
        self.inner.queue.lock().unwrap().len()
    }

    /// Stops taking work, cancels running jobs (they stay `queued` in the
    /// store, with their checkpoints, for the next start) and joins the workers.
    pub fn shutdown(&self) {
        self.inner.shutdown.store(true, Ordering::Relaxed);
        for l in self.inner.live.lock().unwrap().values() {
            l.cancel.store(true, Ordering::Relaxed);
        }
        self.inner.wake.notify_all();
        let hs: Vec<_> = self.handles.lock().unwrap().drain(..).collect();
        for h in hs {
            let _ = h.join();
        }
    }
}

/// The asset kind of a result role.
fn result_kind(role: &str) -> Option<AssetKind> {
    AssetKind::ALL.into_iter().find(|k| k.name() == role)
}

fn worker(inner: &Inner) {
    loop {
        let id = {
            let mut q = inner.queue.lock().unwrap();
            loop {
                if inner.shutdown.load(Ordering::Relaxed) {
                    return;
                }
                if let Some(id) = q.pop_front() {
                    inner.metrics.set_queue_depth(q.len());
                    break id;
                }
                q = inner.wake.wait(q).unwrap();
            }
        };
        if let Err(e) = run_one(inner, &id) {
            tracing::error!(job = %id, error = %e, "job bookkeeping failed");
        }
    }
}

fn run_one(inner: &Inner, id: &str) -> Result<(), StoreError> {
    let s = &inner.store;
    let live = Arc::new(Live { progress: AtomicU64::new(0), cancel: AtomicBool::new(false), started: Instant::now() });
    let mut j = {
        let _g = inner.submit_lock.lock().unwrap();
        let Some(mut j) = s.job::<JobRecord>(id)? else { return Ok(()) };
        if j.state != JobState::Queued {
            return Ok(());
        }
        j.state = JobState::Running;
        j.started = Some(now_rfc3339());
        j.attempts += 1;
        s.put_job(id, &j)?;
        inner.live.lock().unwrap().insert(id.to_string(), live.clone());
        j
    };
    inner.metrics.running_delta(1);
    tracing::info!(job = %id, kind = %j.kind, attempt = j.attempts, "job started");
    let ckpt = s.checkpoint_dir(id);
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        work::run(s, &j.inputs, &j.name, &ckpt, &|f| live.set(f), &live.cancel)
    }))
    .unwrap_or_else(|_| Err(work::WorkError::Failed("internal error: the job panicked".into())));
    let seconds = live.started.elapsed().as_secs_f64();
    inner.metrics.running_delta(-1);
    let _g = inner.submit_lock.lock().unwrap();
    // The live entry goes only after the final record is written, so a
    // reader never sees a running job without its progress.
    let remove_live = || inner.live.lock().unwrap().remove(id);
    let label = match outcome {
        Ok(result) => {
            j.state = JobState::Done;
            j.progress = 1.0;
            j.error = None;
            j.result = result;
            let _ = std::fs::remove_dir_all(&ckpt);
            "done"
        }
        Err(work::WorkError::Cancelled) if inner.shutdown.load(Ordering::Relaxed) => {
            j.state = JobState::Queued;
            j.error = Some("interrupted by a shutdown; resumes at the next start".into());
            s.put_job(id, &j)?;
            remove_live();
            tracing::info!(job = %id, "job interrupted by shutdown, left queued");
            return Ok(());
        }
        Err(work::WorkError::Cancelled) => {
            j.state = JobState::Cancelled;
            // A note from an earlier attempt (an interruption) is not why it ended.
            j.error = None;
            let _ = std::fs::remove_dir_all(&ckpt);
            "cancelled"
        }
        Err(e) => {
            j.state = JobState::Failed;
            j.error = Some(e.to_string());
            "failed"
        }
    };
    if j.state != JobState::Done {
        j.progress = live.get();
    }
    j.finished = Some(now_rfc3339());
    let written = s.put_job(id, &j);
    remove_live();
    written?;
    inner.metrics.job_ended(&j.kind, label, Some(seconds));
    tracing::info!(job = %id, state = label, seconds, error = ?j.error, "job ended");
    Ok(())
}
