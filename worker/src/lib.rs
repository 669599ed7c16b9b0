//! The shearflow worker: leases runs from the server over HTTP (it never opens the database),
//! runs each with `shearflow_runner::run` on a blocking thread, heartbeats, posts progress at
//! a bounded rate, uploads the outputs with their hashes and completes, fails or releases.
//!
//! * Every write carries the lease token; a 409 (or 404) means the lease is gone: the worker
//!   stops the solver and discards the attempt without writing anything more.
//! * The heartbeat answer carries `cancel_requested`: the solver stops at its next step, the
//!   outputs written so far are uploaded and the run completes as `interrupted` (cancelled).
//! * When the server cannot be reached, the worker keeps running while its lease would still
//!   be live by its own clock (last renewal + TTL, less a margin), retrying; past that it
//!   stops and discards.
//! * Shutdown (SIGTERM, or the `shutdown` channel): the solver finishes its step, progress is
//!   flushed and the lease is released, so the run goes back to the queue at once.
//! * Checkpoints: the run writes them every `run.checkpoint_every` (and when it is stopped on
//!   request); each one, once durable, is hard-linked aside and uploaded by a task of its own,
//!   in order, off the solver thread (`PUT .../checkpoints/{name}`). Before the outputs are
//!   uploaded and the run completed, every checkpoint upload has finished. A refused
//!   checkpoint upload (a full data directory: 507) is logged and the run goes on.
//! * Capacity: every lease request announces what the worker offers a run (solver threads,
//!   memory: [`WorkerConfig::memory_limit`] or what the machine has available), and the
//!   server leases only runs that fit. A granted run is planned against the worker's own
//!   memory before anything is allocated (no folder, no download, no solver state); one that
//!   does not fit is refused (`POST .../refuse`): it goes back to the queue, not failed, and
//!   is not leased to this worker again.
//! * Resume: the lease grant lists the run's checkpoints, newest first. The worker downloads
//!   each in turn, checks the bytes against the listed hash and `verify_checkpoint`s them
//!   against its plan, and resumes from the first that passes; it reports that one and every
//!   one it passed over, with the reason (`POST .../started`), before the solver starts.

mod client;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

pub use client::Api;
use shearflow_protocol::{
    AttemptStarted, CheckpointRef, CompleteRequest, FailReason, FailRequest, FieldProblem,
    Heartbeat, LeaseGrant, LeaseRefusal, LeaseRequest, ProgressBatch, ProgressSample,
    SkippedCheckpoint, WorkerCapacity, WorkerInfo, WorkerOutcome,
};
use shearflow_runner::{CheckpointInfo, CheckpointPolicy, Outcome, Resources, RunOptions, RunPlan};
use tokio::sync::{mpsc, watch};

/// Errors of the worker.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The server could not be reached (or the answer not read).
    #[error("talking to the server: {0}")]
    Transport(#[source] reqwest::Error),
    /// The lease is gone (409 or 404): stop and discard.
    #[error("the lease is no longer held")]
    StaleLease,
    /// The server refused the request.
    #[error("the server answered {status}: {detail}")]
    Refused {
        /// HTTP status.
        status: u16,
        /// The problem's detail.
        detail: String,
    },
    /// A local file operation failed.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// Cause.
        #[source]
        source: std::io::Error,
    },
    /// The solver thread panicked.
    #[error("the solver thread failed: {0}")]
    Join(String),
}

/// Settings of a worker.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// The server, `http://host:port`.
    pub server: String,
    /// Bearer token (a `worker` or `admin` token), when the server requires one.
    pub token: Option<String>,
    /// This worker's id (unique per process).
    pub worker_id: String,
    /// Host name reported with each lease.
    pub host: String,
    /// Where runs write their outputs before upload.
    pub work_dir: PathBuf,
    /// Least time between two progress posts.
    pub progress_interval: Duration,
    /// How long one lease request waits for work.
    pub lease_wait: Duration,
    /// Memory a run may use here, in bytes: announced with each lease request and checked
    /// against each granted run. `None`: what the machine has available at that moment
    /// (`MemAvailable`; set a limit where the worker gets less, e.g. a Slurm allocation).
    pub memory_limit: Option<u64>,
    /// This machine's calibration (`shearflow bench --calibrate`), announced with each lease
    /// request and given to each run (its provenance records the estimate); `None`: none.
    pub calibration: Option<shearflow_protocol::Calibration>,
}

impl WorkerConfig {
    /// Defaults for a worker of `server`: id `host-pid`, outputs under the temp folder,
    /// progress at most 4 times a second, 20 s lease long-polls.
    pub fn new(server: &str, token: Option<String>) -> Self {
        let host = shearflow_runner::HostInfo::current().hostname;
        let worker_id = format!("{host}-{}", std::process::id());
        Self {
            server: server.to_owned(),
            token,
            work_dir: std::env::temp_dir().join(format!("shearflow-worker-{worker_id}")),
            worker_id,
            host,
            progress_interval: Duration::from_millis(250),
            lease_wait: Duration::from_secs(20),
            memory_limit: None,
            calibration: None,
        }
    }

    /// What a run may use here now: the memory limit, or the machine's available memory.
    pub fn resources(&self) -> Resources {
        match self.memory_limit {
            Some(memory_bytes) => Resources { memory_bytes },
            None => Resources::detect(),
        }
    }

    /// What this worker offers a run now, as announced with a lease request.
    pub fn capacity(&self) -> WorkerCapacity {
        WorkerCapacity {
            cores: rayon::current_num_threads() as u32,
            memory_bytes: self.resources().memory_bytes,
            calibration: self.calibration.clone(),
        }
    }
}

/// How one leased run ended, from the worker's side.
#[derive(Debug, Clone, PartialEq)]
pub enum Executed {
    /// The server recorded the end (`succeeded`, `failed`, `cancelled`).
    Finished {
        /// The run.
        run_id: i64,
    },
    /// The lease was released (shutdown).
    Released {
        /// The run.
        run_id: i64,
    },
    /// The run needs more memory than this worker has: the lease was given back before
    /// anything was allocated.
    Refused {
        /// The run.
        run_id: i64,
        /// Why.
        reason: String,
    },
    /// The lease was lost; nothing more was written.
    LeaseLost {
        /// The run.
        run_id: i64,
    },
}

/// This worker's build and machine, sent with every lease request.
pub fn worker_info() -> WorkerInfo {
    let build = shearflow_runner::BuildInfo::current();
    let host = shearflow_runner::HostInfo::current();
    WorkerInfo {
        version: build.version,
        git_commit: build.git_commit,
        git_dirty: build.git_dirty,
        profile: build.profile,
        arch: build.arch,
        target_features: build.target_features,
        cpu_model: host.cpu_model,
        logical_cpus: host.logical_cpus as u32,
        threads: rayon::current_num_threads() as u32,
    }
}

/// Runs leased runs one after the other until `shutdown` turns true.
pub async fn run_until_stopped(
    config: WorkerConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<(), WorkerError> {
    let api = Api::new(&config.server, config.token.clone())?;
    let mut backoff = Duration::from_millis(100);
    let info = worker_info();
    tracing::info!(worker = %config.worker_id, server = %config.server, "worker started");
    while !*shutdown.borrow() {
        let req = LeaseRequest {
            worker_id: config.worker_id.clone(),
            host: config.host.clone(),
            wait_ms: config.lease_wait.as_millis() as u64,
            worker_info: Some(info.clone()),
            capacity: Some(config.capacity()),
        };
        let lease = tokio::select! {
            lease = api.lease(&req, config.lease_wait) => lease,
            _ = shutdown.changed() => break,
        };
        match lease {
            Ok(Some(grant)) => {
                backoff = Duration::from_millis(100);
                let run_id = grant.run_id;
                match execute(&api, &config, grant, shutdown.clone()).await {
                    Ok(done) => tracing::info!(run_id, ?done, "run handled"),
                    Err(e) => tracing::error!(run_id, error.message = %e, "run abandoned"),
                }
            }
            Ok(None) => {}
            Err(
                e @ WorkerError::Refused {
                    status: 401 | 403, ..
                },
            ) => return Err(e),
            Err(e) => {
                tracing::warn!(error.message = %e, retry_in = ?backoff, "lease request failed");
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = shutdown.changed() => break,
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    }
    tracing::info!(worker = %config.worker_id, "worker stopped");
    Ok(())
}

/// The progress event of a sample: the numbers of its `series.csv` row, plus the single
/// particle's `p_z` and `|y_p|` when the case has exactly one.
fn sample(
    s: &shearflow_solver::Sample,
    ps: &[shearflow_solver::particles::ParticleSample],
) -> ProgressSample {
    let mean = |f: &dyn Fn(&shearflow_solver::particles::ParticleSample) -> f64| {
        (!ps.is_empty()).then(|| ps.iter().map(f).sum::<f64>() / ps.len() as f64)
    };
    ProgressSample {
        t: s.t,
        step: s.step,
        wall_shear_stress: s.wall_shear_stress,
        n1: s.n1,
        max_divergence: s.max_divergence,
        min_eig_b: s.min_eig_b,
        mean_abs_yp: mean(&|p| p.position[1].abs()),
        mean_abs_px: mean(&|p| p.axis[0].abs()),
        mean_abs_py: mean(&|p| p.axis[1].abs()),
        mean_abs_pz: mean(&|p| p.axis[2].abs()),
        pz: (ps.len() == 1).then(|| ps[0].axis[2]),
    }
}

/// The lease as the worker tracks it.
struct Lease {
    run_id: i64,
    token: String,
    ttl: Duration,
    /// Last successful renewal (local clock).
    renewed: Instant,
}

impl Lease {
    /// Whether the lease may still be live: renewed within 90 % of the TTL.
    fn may_be_live(&self) -> bool {
        self.renewed.elapsed() < self.ttl.mul_f64(0.9)
    }
}

/// Runs one leased run to its end, as far as this worker is concerned.
pub async fn execute(
    api: &Api,
    config: &WorkerConfig,
    grant: LeaseGrant,
    mut shutdown: watch::Receiver<bool>,
) -> Result<Executed, WorkerError> {
    let run_id = grant.run_id;
    let mut lease = Lease {
        run_id,
        token: grant.lease_token.clone(),
        ttl: Duration::from_millis(grant.lease_ttl_ms),
        renewed: Instant::now(),
    };
    tracing::info!(run_id, attempt = grant.attempt, "leased");
    // Plan before anything is allocated: the limits of any machine (the server checked them
    // at submit; a failure here is a version skew and fails the run), then this worker's
    // memory (a run that does not fit is refused, not failed: another worker may hold it).
    let plan = shearflow_runner::plan_portable(&grant.case);
    if let Ok(plan) = &plan {
        let resources = config.resources();
        if let Err(problem) = plan.check_memory(&resources) {
            let req = LeaseRefusal {
                message: problem.message,
                capacity: Some(WorkerCapacity {
                    memory_bytes: resources.memory_bytes,
                    ..config.capacity()
                }),
            };
            tracing::warn!(run_id, reason = %req.message, "refusing a run this worker cannot hold");
            let token = lease.token.clone();
            return retrying(&mut lease, || {
                let (api, token, req) = (api.clone(), token.clone(), req.clone());
                async move { api.refuse(run_id, &token, &req).await.map(|_| ()) }
            })
            .await
            .map(|()| Executed::Refused {
                run_id,
                reason: req.message.clone(),
            })
            .or_else(|e| discard(run_id, e));
        }
    }
    let plan = match plan {
        Ok(plan) => {
            for w in &plan.warnings {
                tracing::warn!(run_id, pointer = %w.pointer, "{}", w.message);
            }
            plan
        }
        Err(problems) => {
            let req = FailRequest {
                reason: FailReason::Invalid,
                message: "the case cannot be planned on this worker".into(),
                problems: problems.into_iter().map(FieldProblem::from).collect(),
            };
            let token = lease.token.clone();
            return retrying(&mut lease, || {
                let (api, token, req) = (api.clone(), token.clone(), req.clone());
                async move { api.fail(run_id, &token, &req).await.map(|_| ()) }
            })
            .await
            .map(|()| Executed::Finished { run_id })
            .or_else(|e| discard(run_id, e));
        }
    };
    let out = config
        .work_dir
        .join(format!("run-{run_id}-{}", grant.attempt));
    let _ = std::fs::remove_dir_all(&out);
    let staging = out.join("upload");
    if let Err(source) = std::fs::create_dir_all(&staging) {
        return Err(WorkerError::Io {
            context: format!("creating {}", staging.display()),
            source,
        });
    }

    // Where to resume from: the newest checkpoint that downloads intact and verifies.
    let token = lease.token.clone();
    let (resume_from, started) =
        match choose_checkpoint(api, &mut lease, &plan, &grant.checkpoints, &out).await {
            Ok(x) => x,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&out);
                return discard(run_id, e);
            }
        };
    let reported = retrying(&mut lease, || {
        let (api, token, started) = (api.clone(), token.clone(), started.clone());
        async move { api.started(run_id, &token, &started).await.map(|_| ()) }
    })
    .await;
    if let Err(e) = reported {
        let _ = std::fs::remove_dir_all(&out);
        return discard(run_id, e);
    }

    let stop = Arc::new(AtomicBool::new(false));
    let step = Arc::new(AtomicU64::new(0));
    let t_bits = Arc::new(AtomicU64::new(0));
    let (samples_tx, mut samples_rx) = mpsc::unbounded_channel::<ProgressSample>();
    let (ckpt_tx, ckpt_rx) = mpsc::unbounded_channel::<Upload>();
    let fields_tx = ckpt_tx.clone();
    let lost_flag = Arc::new(AtomicBool::new(false));
    let uploader = tokio::spawn(upload_checkpoints(
        api.clone(),
        run_id,
        lease.token.clone(),
        ckpt_rx,
        lost_flag.clone(),
        stop.clone(),
    ));
    let solver = {
        let (stop, step, t_bits, out) = (stop.clone(), step.clone(), t_bits.clone(), out.clone());
        let staging = staging.clone();
        let fields_staging = staging.clone();
        let calibration = config.calibration.clone();
        let mut staged_files = 0u64;
        tokio::task::spawn_blocking(move || {
            let options = RunOptions {
                stop,
                on_sample: Box::new(move |s, ps| {
                    let _ = samples_tx.send(sample(s, ps));
                }),
                on_step: Box::new(move |n, t| {
                    step.store(n, Ordering::Relaxed);
                    t_bits.store(t.to_bits(), Ordering::Relaxed);
                }),
                checkpoint: Some(CheckpointPolicy::from_plan(&plan)),
                resume_from,
                on_checkpoint: Box::new(move |info: &CheckpointInfo| {
                    // The runner deletes old checkpoints as new ones come; a hard link (or a
                    // copy) keeps this one for its upload.
                    let name = info
                        .path
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_else(|| format!("ckpt-{:012}.sfck", info.step));
                    let staged = staging.join(&name);
                    let _ = std::fs::remove_file(&staged);
                    let kept = std::fs::hard_link(&info.path, &staged)
                        .or_else(|_| std::fs::copy(&info.path, &staged).map(|_| ()));
                    match kept {
                        Ok(()) => {
                            let _ = ckpt_tx.send(Upload::Checkpoint(info.clone(), staged));
                        }
                        Err(e) => tracing::warn!(
                            run_id, step = info.step, error.message = %e,
                            "cannot keep a checkpoint for upload"
                        ),
                    }
                }),
                on_fields: Box::new(move |files: &[PathBuf]| {
                    // Uploaded as written (the .pvd last, rewritten with each snapshot), so
                    // an attempt that is released or killed keeps the snapshots it wrote. Each
                    // file is staged under a name of its own: the .pvd of the next snapshot
                    // must not replace this one's before it is uploaded.
                    for path in files {
                        let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned())
                        else {
                            continue;
                        };
                        staged_files += 1;
                        let staged = fields_staging.join(format!("field-{staged_files}-{name}"));
                        let kept = std::fs::hard_link(path, &staged)
                            .or_else(|_| std::fs::copy(path, &staged).map(|_| ()));
                        match kept {
                            Ok(()) => {
                                let _ = fields_tx.send(Upload::Artifact(name, staged));
                            }
                            Err(e) => tracing::warn!(
                                run_id, file = %name, error.message = %e,
                                "cannot keep a field snapshot for upload"
                            ),
                        }
                    }
                }),
                calibration,
            };
            shearflow_runner::run(&plan, &out, options)
        })
    };
    tokio::pin!(solver);
    tokio::pin!(uploader);

    let mut heartbeat =
        tokio::time::interval(Duration::from_millis(grant.heartbeat_interval_ms.max(10)));
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    heartbeat.tick().await;
    let mut flush = tokio::time::interval(config.progress_interval);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut pending: Vec<ProgressSample> = Vec::new();
    let mut cancelled = false;
    let mut stopping = *shutdown.borrow();
    let mut lost = false;
    if stopping {
        stop.store(true, Ordering::Relaxed);
    }
    let mut result = None;
    let mut uploads_done = false;
    // Until the solver has returned and every checkpoint it wrote is uploaded.
    while result.is_none() || !uploads_done {
        tokio::select! {
            r = &mut solver, if result.is_none() => result = Some(r),
            _ = &mut uploader, if !uploads_done => uploads_done = true,
            _ = heartbeat.tick() => {
                let beat = Heartbeat {
                    step: Some(step.load(Ordering::Relaxed)),
                    t: Some(f64::from_bits(t_bits.load(Ordering::Relaxed))),
                };
                match api.heartbeat(run_id, &lease.token, &beat).await {
                    Ok(reply) => {
                        lease.renewed = Instant::now();
                        lease.ttl = Duration::from_millis(reply.lease_ttl_ms);
                        if reply.cancel_requested && !cancelled {
                            tracing::info!(run_id, "cancel requested: stopping");
                            cancelled = true;
                            stop.store(true, Ordering::Relaxed);
                        }
                    }
                    Err(WorkerError::StaleLease) => {
                        lost = true;
                        stop.store(true, Ordering::Relaxed);
                    }
                    Err(e) => {
                        tracing::warn!(run_id, error.message = %e, "heartbeat failed");
                        if !lease.may_be_live() {
                            lost = true;
                            stop.store(true, Ordering::Relaxed);
                        }
                    }
                }
            }
            _ = flush.tick(), if !lost => {
                while let Ok(s) = samples_rx.try_recv() {
                    pending.push(s);
                }
                match post_progress(api, run_id, &lease.token, &mut pending).await {
                    Ok(()) => {}
                    Err(WorkerError::StaleLease) => {
                        lost = true;
                        stop.store(true, Ordering::Relaxed);
                    }
                    Err(e) => tracing::warn!(run_id, error.message = %e, "progress post failed; kept for the next"),
                }
            }
            changed = shutdown.changed(), if !stopping => {
                if changed.is_err() || *shutdown.borrow() {
                    tracing::info!(run_id, "shutting down: stopping the run");
                    stopping = true;
                    stop.store(true, Ordering::Relaxed);
                }
            }
        }
        if lost_flag.load(Ordering::Relaxed) {
            lost = true;
        }
    }
    let result = result.expect("the loop ends once the solver has returned");
    let cleanup = || {
        let _ = std::fs::remove_dir_all(&out);
    };
    if lost {
        cleanup();
        tracing::warn!(run_id, "lease lost: attempt discarded");
        return Ok(Executed::LeaseLost { run_id });
    }
    while let Ok(s) = samples_rx.try_recv() {
        pending.push(s);
    }
    let token = lease.token.clone();
    let flushed = retrying(&mut lease, || {
        let (api, token, mut batch) = (api.clone(), token.clone(), pending.clone());
        async move { post_progress(&api, run_id, &token, &mut batch).await }
    })
    .await;
    if let Err(e) = flushed {
        cleanup();
        return discard(run_id, e);
    }
    let report = match result {
        Ok(Ok(report)) => report,
        Ok(Err(e)) => {
            let req = FailRequest {
                reason: FailReason::WorkerError,
                message: e.to_string(),
                problems: Vec::new(),
            };
            let r = retrying(&mut lease, || {
                let (api, token, req) = (api.clone(), token.clone(), req.clone());
                async move { api.fail(run_id, &token, &req).await.map(|_| ()) }
            })
            .await;
            cleanup();
            return r
                .map(|()| Executed::Finished { run_id })
                .or_else(|e| discard(run_id, e));
        }
        Err(join) => {
            cleanup();
            return Err(WorkerError::Join(join.to_string()));
        }
    };
    let outcome = match report.outcome {
        Outcome::Completed => WorkerOutcome::Completed,
        Outcome::Interrupted if cancelled => WorkerOutcome::Interrupted,
        Outcome::Interrupted => {
            let r = retrying(&mut lease, || {
                let (api, token) = (api.clone(), token.clone());
                async move { api.release(run_id, &token).await.map(|_| ()) }
            })
            .await;
            cleanup();
            return r
                .map(|()| Executed::Released { run_id })
                .or_else(|e| discard(run_id, e));
        }
        Outcome::Diverged {
            time,
            step,
            field,
            cell,
            value,
        } => WorkerOutcome::Diverged {
            time,
            step,
            field,
            cell: cell.map(|c| c as u64),
            value,
        },
    };
    for name in [
        "series.csv",
        "particles.csv",
        "profiles.csv",
        "provenance.json",
    ] {
        let path = out.join(name);
        if name != "series.csv" && name != "provenance.json" && !path.exists() {
            continue;
        }
        let r = retrying(&mut lease, || {
            let (api, token, path) = (api.clone(), token.clone(), path.clone());
            async move { api.upload(run_id, &token, name, &path).await.map(|_| ()) }
        })
        .await;
        match r {
            Ok(()) => {}
            // The server refused to store an output (a full or read-only data directory,
            // 507): the run fails with the server's reason; its checkpoints stay, so
            // `POST /v1/runs/{id}/resume` can continue it once the store takes writes again.
            Err(WorkerError::Refused { status, detail }) => {
                let req = FailRequest {
                    reason: FailReason::WorkerError,
                    message: format!("storing {name}: the server answered {status}: {detail}"),
                    problems: Vec::new(),
                };
                tracing::error!(run_id, message = %req.message, "output refused: failing the run");
                let r = retrying(&mut lease, || {
                    let (api, token, req) = (api.clone(), token.clone(), req.clone());
                    async move { api.fail(run_id, &token, &req).await.map(|_| ()) }
                })
                .await;
                cleanup();
                return r
                    .map(|()| Executed::Finished { run_id })
                    .or_else(|e| discard(run_id, e));
            }
            Err(e) => {
                cleanup();
                return discard(run_id, e);
            }
        }
    }
    let req = CompleteRequest {
        outcome,
        steps: report.steps,
        wall_seconds: report.wall_seconds,
    };
    let r = retrying(&mut lease, || {
        let (api, token, req) = (api.clone(), token.clone(), req.clone());
        async move { api.complete(run_id, &token, &req).await.map(|_| ()) }
    })
    .await;
    cleanup();
    r.map(|()| Executed::Finished { run_id })
        .or_else(|e| discard(run_id, e))
}

/// Downloads the grant's checkpoints (newest first) until one has the listed hash and
/// verifies against `plan`; returns its path and the report for `POST .../started`.
async fn choose_checkpoint(
    api: &Api,
    lease: &mut Lease,
    plan: &RunPlan,
    checkpoints: &[CheckpointRef],
    out: &std::path::Path,
) -> Result<(Option<PathBuf>, AttemptStarted), WorkerError> {
    let mut started = AttemptStarted::default();
    if checkpoints.is_empty() {
        return Ok((None, started));
    }
    let dir = out.join("resume");
    std::fs::create_dir_all(&dir).map_err(|source| WorkerError::Io {
        context: format!("creating {}", dir.display()),
        source,
    })?;
    let run_id = lease.run_id;
    let token = lease.token.clone();
    for c in checkpoints {
        let dest = dir.join(format!("ckpt-{:012}.sfck", c.step));
        let mut backoff = Duration::from_millis(100);
        let downloaded = loop {
            match api
                .download_checkpoint(run_id, &token, &c.name, &dest)
                .await
            {
                Ok(hash) => {
                    lease.renewed = Instant::now();
                    break Ok(hash);
                }
                Err(WorkerError::Transport(e)) if lease.may_be_live() => {
                    tracing::warn!(run_id, error.message = %e, retry_in = ?backoff, "retrying a download");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
                Err(e) => break Err(e),
            }
        };
        let reason = match downloaded {
            Ok(hash) => {
                if hash != c.blake3 {
                    Some(format!(
                        "the downloaded bytes hash to {hash}, not the recorded {}",
                        c.blake3
                    ))
                } else {
                    let (path, plan) = (dest.clone(), plan.clone());
                    match tokio::task::spawn_blocking(move || {
                        shearflow_runner::verify_checkpoint(&path, &plan)
                    })
                    .await
                    {
                        Ok(Ok(_header)) => None,
                        Ok(Err(e)) => Some(e.to_string()),
                        Err(e) => Some(format!("verifying failed: {e}")),
                    }
                }
            }
            Err(WorkerError::StaleLease) => return Err(WorkerError::StaleLease),
            Err(WorkerError::Refused { status, detail }) => {
                Some(format!("the server answered {status}: {detail}"))
            }
            Err(e) => Some(e.to_string()),
        };
        match reason {
            None => {
                tracing::info!(run_id, checkpoint = %c.name, step = c.step, "resuming");
                started.resumed_from = Some(c.name.clone());
                return Ok((Some(dest), started));
            }
            Some(reason) => {
                tracing::warn!(run_id, checkpoint = %c.name, %reason, "checkpoint skipped");
                let _ = std::fs::remove_file(&dest);
                started.skipped.push(SkippedCheckpoint {
                    name: c.name.clone(),
                    reason,
                });
            }
        }
    }
    Ok((None, started))
}

/// A file the solver wrote, staged for upload while the run goes on.
enum Upload {
    /// A durable checkpoint.
    Checkpoint(CheckpointInfo, PathBuf),
    /// A field snapshot file (`[output] fields_every`), uploaded as an artifact of its name.
    Artifact(String, PathBuf),
}

/// Uploads checkpoints and field snapshots in the order they were written, each once; stops
/// (and flags the lease lost) on a stale lease. A refused upload is logged and the next one
/// is tried.
async fn upload_checkpoints(
    api: Api,
    run_id: i64,
    token: String,
    mut rx: mpsc::UnboundedReceiver<Upload>,
    lost: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
) {
    while let Some(item) = rx.recv().await {
        let (info, staged) = match item {
            Upload::Checkpoint(info, staged) => (info, staged),
            Upload::Artifact(name, staged) => {
                if !lost.load(Ordering::Relaxed) {
                    upload_artifact(&api, run_id, &token, &name, &staged, &lost, &stop).await;
                }
                let _ = std::fs::remove_file(&staged);
                continue;
            }
        };
        if lost.load(Ordering::Relaxed) {
            let _ = std::fs::remove_file(&staged);
            continue;
        }
        let name = staged
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut backoff = Duration::from_millis(100);
        let mut tries = 0;
        loop {
            tries += 1;
            match api
                .upload_checkpoint(run_id, &token, &name, info.step, info.t, &staged)
                .await
            {
                Ok(_) => {
                    tracing::debug!(run_id, step = info.step, "checkpoint uploaded");
                    break;
                }
                Err(WorkerError::StaleLease) => {
                    lost.store(true, Ordering::Relaxed);
                    stop.store(true, Ordering::Relaxed);
                    break;
                }
                Err(WorkerError::Transport(e)) if tries < 5 => {
                    tracing::warn!(run_id, error.message = %e, "checkpoint upload failed; retrying");
                    tokio::time::sleep(backoff).await;
                    backoff *= 2;
                }
                Err(e) => {
                    tracing::warn!(run_id, step = info.step, error.message = %e, "checkpoint not stored");
                    break;
                }
            }
        }
        let _ = std::fs::remove_file(&staged);
    }
}

/// Uploads one output file as the artifact `name`, retrying transport errors; flags the lease
/// lost on a stale lease; logs a refusal (the run goes on without that file).
async fn upload_artifact(
    api: &Api,
    run_id: i64,
    token: &str,
    name: &str,
    staged: &Path,
    lost: &AtomicBool,
    stop: &AtomicBool,
) {
    let mut backoff = Duration::from_millis(100);
    for tries in 1.. {
        match api.upload(run_id, token, name, staged).await {
            Ok(_) => {
                tracing::debug!(run_id, file = %name, "field snapshot uploaded");
                return;
            }
            Err(WorkerError::StaleLease) => {
                lost.store(true, Ordering::Relaxed);
                stop.store(true, Ordering::Relaxed);
                return;
            }
            Err(WorkerError::Transport(e)) if tries < 5 => {
                tracing::warn!(run_id, error.message = %e, "field snapshot upload failed; retrying");
                tokio::time::sleep(backoff).await;
                backoff *= 2;
            }
            Err(e) => {
                tracing::warn!(run_id, file = %name, error.message = %e, "field snapshot not stored");
                return;
            }
        }
    }
}

fn discard(run_id: i64, e: WorkerError) -> Result<Executed, WorkerError> {
    match e {
        WorkerError::StaleLease => {
            tracing::warn!(run_id, "lease lost: attempt discarded");
            Ok(Executed::LeaseLost { run_id })
        }
        other => Err(other),
    }
}

/// Posts `pending` in batches, emptying it as the server accepts them.
async fn post_progress(
    api: &Api,
    run_id: i64,
    token: &str,
    pending: &mut Vec<ProgressSample>,
) -> Result<(), WorkerError> {
    while !pending.is_empty() {
        let n = pending.len().min(5_000);
        let batch = ProgressBatch {
            samples: pending[..n].to_vec(),
        };
        api.progress(run_id, token, &batch).await?;
        pending.drain(..n);
    }
    Ok(())
}

/// Does a final write, retrying transport failures while the lease may still be live.
async fn retrying<F, Fut>(lease: &mut Lease, mut write: F) -> Result<(), WorkerError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<(), WorkerError>>,
{
    let mut backoff = Duration::from_millis(100);
    loop {
        match write().await {
            Ok(()) => {
                // Every fenced write renews the lease on the server.
                lease.renewed = Instant::now();
                return Ok(());
            }
            Err(WorkerError::Transport(e)) if lease.may_be_live() => {
                tracing::warn!(run_id = lease.run_id, error.message = %e, retry_in = ?backoff, "retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
            Err(e) => return Err(e),
        }
    }
}
