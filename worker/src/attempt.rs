//! One attempt at a leased run, as a state machine: **prepare** (plan the typed case, check
//! this worker's memory, make the attempt's folder) → **restore** (choose the checkpoint to
//! resume from, report it) → **run** (the solver on a blocking thread, heartbeats, progress,
//! checkpoint uploads) → **finish**. Each stage either hands the next one what it made or ends
//! the attempt with an [`Ending`]; [`Attempt::finish`] is the one place that writes the end of
//! an attempt (refuse, fail, release, outputs and complete; nothing once the lease is gone)
//! and removes its folder.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use shearflow_protocol::{
    AttemptStarted, CheckpointRef, CompleteRequest, FailReason, FailRequest, FieldProblem,
    Heartbeat, LeaseGrant, LeaseRefusal, ProgressBatch, ProgressSample, SkippedCheckpoint,
    StorageWait, WorkerCapacity, WorkerOutcome,
};
use shearflow_runner::{CheckpointInfo, CheckpointPolicy, Outcome, RunOptions, RunPlan};
use tokio::sync::{mpsc, watch};

use crate::{Api, Executed, WorkerConfig, WorkerError};

/// The outputs uploaded before a run completes, in this order; the optional ones only when
/// the run wrote them.
const OUTPUTS: [(&str, bool); 7] = [
    (shearflow_runner::SERIES_NAME, true),
    (shearflow_runner::PARTICLES_NAME, false),
    (shearflow_runner::PROFILES_NAME, false),
    (shearflow_runner::ALPHA_PDF_NAME, false),
    (shearflow_runner::PHI_PROFILE_NAME, false),
    (shearflow_runner::WINDOW_PARTICLES_NAME, false),
    (shearflow_runner::PROVENANCE_NAME, true),
];

/// Where an attempt stands.
enum Stage {
    /// Just leased.
    Prepare,
    /// Planned and fitting; the attempt's folder exists.
    Restore(Box<RunPlan>),
    /// Ready to run, from this checkpoint (or from the start).
    Run {
        plan: Box<RunPlan>,
        resume_from: Option<PathBuf>,
    },
    /// Over: what remains is to write its end.
    Finish(Ending),
}

/// How an attempt ends: the one write that ends it.
#[derive(Debug)]
enum Ending {
    /// The run does not fit this worker: give it back, not to be leased here again (boxed:
    /// the refusal carries the worker's capacity and calibration, the largest variant).
    Refuse(Box<LeaseRefusal>),
    /// The run fails for good.
    Fail(FailRequest),
    /// Stopped before its end (shutdown, deadline) with its checkpoint uploaded, or stopped
    /// while the server could not store what the attempt had (507): back to the queue, where
    /// another worker resumes it from the newest checkpoint the server holds.
    Release,
    /// The solver's run ended (completed, diverged, cancelled) and its outputs are stored:
    /// complete.
    Complete(CompleteRequest),
    /// The lease is gone: write nothing more.
    Lost,
    /// A local failure, or the server unreachable past the lease: write nothing more; the
    /// lease runs out on the server.
    Abandon(WorkerError),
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

/// One leased run on this worker.
struct Attempt<'a> {
    api: &'a Api,
    config: &'a WorkerConfig,
    grant: LeaseGrant,
    lease: Lease,
    /// The attempt's folder: the run's outputs, staged uploads, downloaded checkpoints.
    out: PathBuf,
}

/// Runs one leased run to its end, as far as this worker is concerned. With
/// [`WorkerConfig::deadline`] set, a run still going at the deadline is stopped at its next
/// step, checkpointed and released, as on `shutdown`.
pub async fn execute(
    api: &Api,
    config: &WorkerConfig,
    grant: LeaseGrant,
    mut shutdown: watch::Receiver<bool>,
) -> Result<Executed, WorkerError> {
    let mut attempt = Attempt::new(api, config, grant);
    let mut stage = Stage::Prepare;
    loop {
        stage = match stage {
            Stage::Prepare => attempt.prepare(),
            Stage::Restore(plan) => attempt.restore(plan).await,
            Stage::Run { plan, resume_from } => attempt.run(plan, resume_from, &mut shutdown).await,
            Stage::Finish(ending) => return attempt.finish(ending).await,
        };
    }
}

impl<'a> Attempt<'a> {
    fn new(api: &'a Api, config: &'a WorkerConfig, grant: LeaseGrant) -> Self {
        let run_id = grant.run_id;
        tracing::info!(run_id, attempt = grant.attempt, "leased");
        Self {
            api,
            config,
            lease: Lease {
                run_id,
                token: grant.lease_token.clone(),
                ttl: Duration::from_millis(grant.lease_ttl_ms),
                renewed: Instant::now(),
            },
            out: config
                .work_dir
                .join(format!("run-{run_id}-{}", grant.attempt)),
            grant,
        }
    }

    /// Plans before anything is allocated: the limits of any machine (the server checked them
    /// at submit; a failure here is a version skew and fails the run), then this worker's
    /// memory (a run that does not fit is refused, not failed: another worker may hold it).
    /// Then makes the attempt's folder.
    fn prepare(&mut self) -> Stage {
        let run_id = self.lease.run_id;
        let plan = match shearflow_runner::plan_portable(&self.grant.case) {
            // an extension also accepts the checkpoints it inherited from the run it continues
            Ok(plan) => shearflow_runner::RunPlan {
                continues: self.grant.continues.clone(),
                ..plan
            },
            Err(problems) => {
                return Stage::Finish(Ending::Fail(FailRequest {
                    reason: FailReason::Invalid,
                    message: "the case cannot be planned on this worker".into(),
                    problems: problems.into_iter().map(FieldProblem::from).collect(),
                }));
            }
        };
        let resources = self.config.resources();
        if let Err(problem) = plan.check_memory(&resources) {
            let req = LeaseRefusal {
                message: problem.message,
                capacity: Some(WorkerCapacity {
                    memory_bytes: resources.memory_bytes,
                    ..self.config.capacity()
                }),
            };
            tracing::warn!(run_id, reason = %req.message, "refusing a run this worker cannot hold");
            return Stage::Finish(Ending::Refuse(Box::new(req)));
        }
        for w in &plan.warnings {
            tracing::warn!(run_id, pointer = %w.pointer, "{}", w.message);
        }
        let _ = std::fs::remove_dir_all(&self.out);
        let staging = self.out.join("upload");
        if let Err(source) = std::fs::create_dir_all(&staging) {
            return Stage::Finish(Ending::Abandon(WorkerError::Io {
                context: format!("creating {}", staging.display()),
                source,
            }));
        }
        Stage::Restore(Box::new(plan))
    }

    /// Chooses where to resume from (the newest checkpoint that downloads intact and
    /// verifies) and reports it, with every one passed over, before the solver starts.
    async fn restore(&mut self, plan: Box<RunPlan>) -> Stage {
        let chosen = choose_checkpoint(
            self.api,
            &mut self.lease,
            &plan,
            &self.grant.checkpoints,
            &self.out,
        )
        .await;
        let (resume_from, started) = match chosen {
            Ok(x) => x,
            Err(e) => return Stage::Finish(Ending::Abandon(e)),
        };
        let (run_id, token) = (self.lease.run_id, self.lease.token.clone());
        let api = self.api;
        let reported = retrying(&mut self.lease, || {
            let (token, started) = (token.clone(), started.clone());
            async move { api.started(run_id, &token, &started).await.map(|_| ()) }
        })
        .await;
        match reported {
            Ok(()) => Stage::Run { plan, resume_from },
            Err(e) => Stage::Finish(Ending::Abandon(e)),
        }
    }

    /// Runs the solver on a blocking thread until it returns and every checkpoint it wrote
    /// and, when it ended with outputs, every output is stored, heartbeating and posting
    /// progress meanwhile (so a full store, 507, keeps the lease while the uploads wait for
    /// space); stops it at its next step on a cancel, on `shutdown`, at the deadline, or when
    /// the lease is lost. Flushes the progress, then says how the attempt ends.
    async fn run(
        &mut self,
        plan: Box<RunPlan>,
        resume_from: Option<PathBuf>,
        shutdown: &mut watch::Receiver<bool>,
    ) -> Stage {
        let (api, config) = (self.api, self.config);
        let run_id = self.lease.run_id;
        let out = self.out.clone();
        let staging = out.join("upload");
        let stop = Arc::new(AtomicBool::new(false));
        let step = Arc::new(AtomicU64::new(0));
        let t_bits = Arc::new(AtomicU64::new(0));
        let (samples_tx, mut samples_rx) = mpsc::unbounded_channel::<ProgressSample>();
        let (ckpt_tx, ckpt_rx) = mpsc::unbounded_channel::<Upload>();
        // The outputs go through the same queue, after everything the solver wrote.
        let mut outputs_tx = Some(ckpt_tx.clone());
        let lost_flag = Arc::new(AtomicBool::new(false));
        let (stopping_tx, stopping_rx) = watch::channel(false);
        let waiting = Waiting::default();
        let uploader = tokio::spawn(upload_queue(
            api.clone(),
            run_id,
            self.lease.token.clone(),
            ckpt_rx,
            Signals {
                lost: lost_flag.clone(),
                stop: stop.clone(),
                stopping: stopping_rx,
                waiting: waiting.clone(),
            },
        ));
        let solver = start_solver(
            run_id,
            plan,
            resume_from,
            out.clone(),
            staging,
            config.calibration.clone(),
            SolverLinks {
                stop: stop.clone(),
                step: step.clone(),
                t_bits: t_bits.clone(),
                samples: samples_tx,
                uploads: ckpt_tx,
            },
        );
        tokio::pin!(solver);
        tokio::pin!(uploader);
        // The deadline, as a timer that never fires when there is none.
        let deadline = async {
            match config.deadline {
                Some(at) => tokio::time::sleep_until(tokio::time::Instant::from_std(at)).await,
                None => std::future::pending().await,
            }
        };
        tokio::pin!(deadline);

        let lease = &mut self.lease;
        let mut heartbeat = tokio::time::interval(Duration::from_millis(
            self.grant.heartbeat_interval_ms.max(10),
        ));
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
            let _ = stopping_tx.send(true);
        }
        let mut result = None;
        // Whether a cancel had come when the solver returned (what its outcome means).
        let mut cancelled_at_end = false;
        let mut uploaded = None;
        // Until the solver has returned and every upload is stored (or given up).
        while result.is_none() || uploaded.is_none() {
            tokio::select! {
                r = &mut solver, if result.is_none() => {
                    cancelled_at_end = cancelled;
                    let with_outputs = matches!(
                        &r,
                        Ok(Ok(report)) if cancelled || !matches!(report.outcome, Outcome::Interrupted)
                    );
                    if let Some(tx) = outputs_tx.take().filter(|_| with_outputs) {
                        for (name, required) in OUTPUTS {
                            let path = out.join(name);
                            if required || path.exists() {
                                let _ = tx.send(Upload::Output(name, path));
                            }
                        }
                    }
                    result = Some(r);
                }
                u = &mut uploader, if uploaded.is_none() => {
                    uploaded = Some(u.map_err(|e| e.to_string()));
                }
                // Once the lease is lost nothing more is written: no heartbeat, no progress,
                // and the uploader skips what is still queued.
                _ = heartbeat.tick(), if !lost => {
                    let beat = Heartbeat {
                        step: Some(step.load(Ordering::Relaxed)),
                        t: Some(f64::from_bits(t_bits.load(Ordering::Relaxed))),
                        storage: waiting.report(),
                    };
                    match renew(api, lease, &beat).await {
                        Renewal::Renewed { cancel_requested } => {
                            if cancel_requested && !cancelled {
                                tracing::info!(run_id, "cancel requested: stopping");
                                cancelled = true;
                                stop.store(true, Ordering::Relaxed);
                            }
                        }
                        Renewal::Failed => {}
                        Renewal::Lost => {
                            lost = true;
                            stop.store(true, Ordering::Relaxed);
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
                        tracing::info!(run_id, "shutting down: checkpointing and releasing the run");
                        stopping = true;
                        stop.store(true, Ordering::Relaxed);
                        let _ = stopping_tx.send(true);
                    }
                }
                () = &mut deadline, if !stopping => {
                    tracing::info!(run_id, "deadline: checkpointing and releasing the run");
                    stopping = true;
                    stop.store(true, Ordering::Relaxed);
                    let _ = stopping_tx.send(true);
                }
            }
            if lost {
                lost_flag.store(true, Ordering::Relaxed);
                // Nothing more is written: an upload waiting for space or in flight is dropped.
                uploader.abort();
            } else if lost_flag.load(Ordering::Relaxed) {
                lost = true;
            }
        }
        if lost {
            return Stage::Finish(Ending::Lost);
        }
        while let Ok(s) = samples_rx.try_recv() {
            pending.push(s);
        }
        let token = lease.token.clone();
        let flushed = retrying(lease, || {
            let (token, mut batch) = (token.clone(), pending.clone());
            async move { post_progress(api, run_id, &token, &mut batch).await }
        })
        .await;
        if let Err(e) = flushed {
            return Stage::Finish(Ending::Abandon(e));
        }
        conclude(
            result.expect("the loop ends once the solver has returned"),
            uploaded.expect("the loop ends once the uploads have ended"),
            cancelled_at_end,
        )
    }

    /// Writes the end of the attempt and removes its folder. The only stage that ends an
    /// attempt (its outputs were stored by [`Attempt::run`], waiting for space on a 507).
    async fn finish(mut self, ending: Ending) -> Result<Executed, WorkerError> {
        let run_id = self.lease.run_id;
        let token = self.lease.token.clone();
        let api = self.api;
        let ended = {
            match ending {
                Ending::Lost => Err(WorkerError::StaleLease),
                Ending::Abandon(e) => Err(e),
                Ending::Refuse(req) => {
                    let reason = req.message.clone();
                    retrying(&mut self.lease, || {
                        let (token, req) = (token.clone(), req.clone());
                        async move { api.refuse(run_id, &token, &req).await.map(|_| ()) }
                    })
                    .await
                    .map(|()| Executed::Refused { run_id, reason })
                }
                Ending::Fail(req) => retrying(&mut self.lease, || {
                    let (token, req) = (token.clone(), req.clone());
                    async move { api.fail(run_id, &token, &req).await.map(|_| ()) }
                })
                .await
                .map(|()| Executed::Finished { run_id }),
                Ending::Release => retrying(&mut self.lease, || {
                    let token = token.clone();
                    async move { api.release(run_id, &token).await.map(|_| ()) }
                })
                .await
                .map(|()| Executed::Released { run_id }),
                Ending::Complete(req) => retrying(&mut self.lease, || {
                    let (token, req) = (token.clone(), req.clone());
                    async move { api.complete(run_id, &token, &req).await.map(|_| ()) }
                })
                .await
                .map(|()| Executed::Finished { run_id }),
            }
        };
        let _ = std::fs::remove_dir_all(&self.out);
        match ended {
            Err(WorkerError::StaleLease) => {
                tracing::warn!(run_id, "lease lost: attempt discarded");
                Ok(Executed::LeaseLost { run_id })
            }
            other => other,
        }
    }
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
        let dest = dir.join(shearflow_runner::checkpoint_name(c.step));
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

/// Least and greatest wait between two tries of an upload the server did not store (it was
/// unreachable, or answered 507: its data directory full or unwritable).
const RETRY_FIRST: Duration = Duration::from_millis(100);
const RETRY_MAX: Duration = Duration::from_secs(15);
/// Once the attempt is stopping (shutdown, deadline), an upload the server cannot store is
/// tried this many more times, `RETRY_STOPPING` apart, before the attempt gives up and
/// releases the run.
const STOPPING_TRIES: u32 = 5;
const RETRY_STOPPING: Duration = Duration::from_millis(500);

/// What the upload queue could not store yet, as the heartbeats report it
/// (`Heartbeat::storage`): set at a failed try that will be retried, cleared by the next
/// upload the server stores.
#[derive(Debug, Clone, Default)]
struct Waiting(Arc<Mutex<Option<Wait>>>);

#[derive(Debug)]
struct Wait {
    pending: usize,
    last_error: String,
    since: Instant,
}

impl Waiting {
    /// A try failed with `error` and `pending` uploads wait (this one included).
    fn failed(&self, pending: usize, error: &WorkerError) {
        let mut wait = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let since = wait.as_ref().map_or_else(Instant::now, |w| w.since);
        *wait = Some(Wait {
            pending,
            last_error: error.to_string(),
            since,
        });
    }

    /// `pending` uploads wait now (more were queued, or some superseded).
    fn pending(&self, pending: usize) {
        if let Some(wait) = self.0.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            wait.pending = pending;
        }
    }

    /// An upload was stored: the store has space again.
    fn stored(&self) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }

    /// What the next heartbeat says.
    fn report(&self) -> Option<StorageWait> {
        let wait = self.0.lock().unwrap_or_else(|e| e.into_inner());
        wait.as_ref().map(|w| StorageWait {
            pending_uploads: u32::try_from(w.pending).unwrap_or(u32::MAX),
            last_error: w.last_error.chars().take(500).collect(),
            waiting_ms: u64::try_from(w.since.elapsed().as_millis()).unwrap_or(u64::MAX),
        })
    }
}

/// How the upload queue and the run loop tell each other what happens.
struct Signals {
    /// Set by the queue on a stale lease (and read by it: the run loop saw one).
    lost: Arc<AtomicBool>,
    /// Set by the queue on a stale lease: stops the solver.
    stop: Arc<AtomicBool>,
    /// The attempt is stopping (shutdown, deadline).
    stopping: watch::Receiver<bool>,
    /// What cannot be stored yet, for the heartbeats.
    waiting: Waiting,
}

/// A file to store on the server, in the order of the upload queue.
enum Upload {
    /// A durable checkpoint, staged (a hard link the runner's pruning does not remove).
    Checkpoint(CheckpointInfo, PathBuf),
    /// A field snapshot file (`[output] fields_every`), staged, uploaded as an artifact of its
    /// name.
    Artifact(String, PathBuf),
    /// An output of the finished run (`OUTPUTS`), from the attempt's folder.
    Output(&'static str, PathBuf),
}

impl Upload {
    fn name(&self) -> &str {
        match self {
            Upload::Checkpoint(info, _) => info
                .path
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("checkpoint"),
            Upload::Artifact(name, _) => name,
            Upload::Output(name, _) => name,
        }
    }

    /// Removes the staged copy (outputs are not staged: the attempt's folder goes at its end).
    fn discard(&self) {
        match self {
            Upload::Checkpoint(_, staged) | Upload::Artifact(_, staged) => {
                let _ = std::fs::remove_file(staged);
            }
            Upload::Output(..) => {}
        }
    }

    async fn send(&self, api: &Api, run_id: i64, token: &str) -> Result<(), WorkerError> {
        let stored = match self {
            Upload::Checkpoint(info, staged) => {
                let name = staged
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                api.upload_checkpoint(run_id, token, &name, info.step, info.t, staged)
                    .await
            }
            Upload::Artifact(name, staged) => api.upload(run_id, token, name, staged).await,
            Upload::Output(name, path) => api.upload(run_id, token, name, path).await,
        };
        stored.map(|_| ())
    }
}

/// How the upload queue ended.
#[derive(Debug)]
enum Uploaded {
    /// Every item was stored, or (a checkpoint, a field snapshot) refused for good and logged.
    Stored,
    /// The lease is gone (409, 404): nothing more was sent.
    Lost,
    /// The attempt is stopping and the server still could not store an upload: the rest is
    /// not sent; the run is released and resumes from the newest checkpoint the server holds.
    GaveUp,
    /// The server refused an output for good (not a 507): the run fails with this.
    OutputRefused(FailRequest),
}

/// Whether the server may store the upload later: it was not reached, or its store was full
/// or unwritable (507).
fn may_store_later(e: &WorkerError) -> bool {
    matches!(
        e,
        WorkerError::Transport(_) | WorkerError::Refused { status: 507, .. }
    )
}

/// Keeps only the newest checkpoint of `queue` (a newer one holds everything an older one
/// does), removing the staged copies of the others, so that a server that stores nothing for
/// a while costs this worker one staged checkpoint, not one per `checkpoint_every`.
fn keep_newest_checkpoint(queue: &mut VecDeque<Upload>) {
    let Some(newest) = queue
        .iter()
        .rposition(|u| matches!(u, Upload::Checkpoint(..)))
    else {
        return;
    };
    let mut i = 0;
    queue.retain(|u| {
        let keep = i == newest || !matches!(u, Upload::Checkpoint(..));
        if !keep {
            u.discard();
        }
        i += 1;
        keep
    });
}

/// Stores the checkpoints and field snapshots in the order they were written, then the outputs
/// the run loop queues at the end, each until the server acknowledges it. An upload the server
/// cannot store now (unreachable, or 507) is kept and tried again with backoff
/// (`RETRY_FIRST` doubling to `RETRY_MAX`, a warning at each try) while the solver goes on; a
/// checkpoint waiting for space is dropped as soon as a newer one is written. Once the attempt
/// is stopping, `STOPPING_TRIES` more tries, then it gives up. A stale lease stops everything
/// (and the solver). While a try has failed and none has been stored since, `waiting` says so
/// (how many wait, the error, since when) for the heartbeats.
async fn upload_queue(
    api: Api,
    run_id: i64,
    token: String,
    mut rx: mpsc::UnboundedReceiver<Upload>,
    signals: Signals,
) -> Uploaded {
    let Signals {
        lost,
        stop,
        mut stopping,
        waiting,
    } = signals;
    let mut queue = VecDeque::new();
    let mut open = true;
    let mut stopping_open = true;
    loop {
        let item = match queue.pop_front() {
            Some(item) => item,
            None if open => match rx.recv().await {
                Some(item) => item,
                None => return Uploaded::Stored,
            },
            None => return Uploaded::Stored,
        };
        let mut backoff = RETRY_FIRST;
        let mut tries = 0u32;
        let mut tries_stopping = 0u32;
        loop {
            tries += 1;
            let e = match item.send(&api, run_id, &token).await {
                Ok(()) => {
                    waiting.stored();
                    if tries > 1 {
                        tracing::info!(run_id, file = %item.name(), tries, "stored after retries");
                    } else {
                        tracing::debug!(run_id, file = %item.name(), "stored");
                    }
                    break;
                }
                Err(WorkerError::StaleLease) => {
                    lost.store(true, Ordering::Relaxed);
                    stop.store(true, Ordering::Relaxed);
                    return Uploaded::Lost;
                }
                Err(e) if may_store_later(&e) => e,
                Err(e) => match &item {
                    Upload::Output(name, _) => {
                        let req = FailRequest {
                            reason: FailReason::WorkerError,
                            message: format!("storing {name}: {e}"),
                            problems: Vec::new(),
                        };
                        tracing::error!(run_id, message = %req.message, "output refused: failing the run");
                        return Uploaded::OutputRefused(req);
                    }
                    _ => {
                        tracing::warn!(run_id, file = %item.name(), error.message = %e, "not stored");
                        break;
                    }
                },
            };
            if *stopping.borrow() {
                tries_stopping += 1;
                if tries_stopping > STOPPING_TRIES {
                    tracing::warn!(
                        run_id, file = %item.name(), error.message = %e,
                        "stopping and the server cannot store it: giving up"
                    );
                    item.discard();
                    return Uploaded::GaveUp;
                }
                backoff = RETRY_STOPPING;
            }
            tracing::warn!(
                run_id, file = %item.name(), tries, retry_in = ?backoff, error.message = %e,
                "not stored; kept here and retried"
            );
            waiting.failed(queue.len() + 1, &e);
            // Wait, taking in what the solver writes meanwhile: a newer checkpoint replaces
            // this one; a stop shortens the wait.
            let until = tokio::time::Instant::now() + backoff;
            let superseded = loop {
                tokio::select! {
                    () = tokio::time::sleep_until(until) => break false,
                    next = rx.recv(), if open => match next {
                        Some(next) => {
                            queue.push_back(next);
                            keep_newest_checkpoint(&mut queue);
                            waiting.pending(queue.len() + 1);
                            if matches!(item, Upload::Checkpoint(..))
                                && queue.iter().any(|u| matches!(u, Upload::Checkpoint(..)))
                            {
                                break true;
                            }
                        }
                        None => open = false,
                    },
                    changed = stopping.changed(), if stopping_open => {
                        if changed.is_err() {
                            stopping_open = false;
                        }
                        break false;
                    }
                }
            };
            if superseded {
                tracing::info!(run_id, file = %item.name(), "superseded by a newer checkpoint before it was stored");
                break;
            }
            backoff = (backoff * 2).min(RETRY_MAX);
        }
        item.discard();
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

/// Does a final write, retrying while the lease may still be live when the server was not
/// reached or could not store it (507).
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
            Err(e) if may_store_later(&e) && lease.may_be_live() => {
                tracing::warn!(run_id = lease.run_id, error.message = %e, retry_in = ?backoff, "retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
            Err(e) => return Err(e),
        }
    }
}

/// What a heartbeat did to the lease.
enum Renewal {
    /// Renewed (its new length is in the lease); whether the user asked for a cancel.
    Renewed { cancel_requested: bool },
    /// Not renewed this time, but the lease may still be live: try again at the next beat.
    Failed,
    /// Gone: the server says the token is stale, or no renewal came within 90 % of its length.
    Lost,
}

/// Sends one heartbeat and renews the lease by its answer.
async fn renew(api: &Api, lease: &mut Lease, beat: &Heartbeat) -> Renewal {
    match api.heartbeat(lease.run_id, &lease.token, beat).await {
        Ok(reply) => {
            lease.renewed = Instant::now();
            lease.ttl = Duration::from_millis(reply.lease_ttl_ms);
            Renewal::Renewed {
                cancel_requested: reply.cancel_requested,
            }
        }
        Err(WorkerError::StaleLease) => Renewal::Lost,
        Err(e) => {
            tracing::warn!(run_id = lease.run_id, error.message = %e, "heartbeat failed");
            if lease.may_be_live() {
                Renewal::Failed
            } else {
                Renewal::Lost
            }
        }
    }
}

/// How an attempt whose solver returned and whose uploads ended (lease kept, progress
/// flushed) ends: the solver's error fails the run, an upload given up releases it, an
/// interruption that no cancel asked for (shutdown, deadline) releases it, and every other
/// end completes it with its outcome.
fn conclude(
    solved: Result<
        Result<shearflow_runner::RunReport, shearflow_runner::RunError>,
        tokio::task::JoinError,
    >,
    uploaded: Result<Uploaded, String>,
    cancelled_at_end: bool,
) -> Stage {
    let report = match solved {
        Ok(Ok(report)) => report,
        Ok(Err(e)) => {
            return Stage::Finish(Ending::Fail(FailRequest {
                reason: FailReason::WorkerError,
                message: e.to_string(),
                problems: Vec::new(),
            }));
        }
        Err(join) => {
            return Stage::Finish(Ending::Abandon(WorkerError::Join(join.to_string())));
        }
    };
    match uploaded {
        Ok(Uploaded::Stored) => {}
        Ok(Uploaded::Lost) => return Stage::Finish(Ending::Lost),
        Ok(Uploaded::GaveUp) => return Stage::Finish(Ending::Release),
        Ok(Uploaded::OutputRefused(req)) => return Stage::Finish(Ending::Fail(req)),
        Err(join) => return Stage::Finish(Ending::Abandon(WorkerError::Join(join))),
    }
    let outcome = match report.outcome {
        Outcome::Completed => WorkerOutcome::Completed,
        Outcome::Interrupted if cancelled_at_end => WorkerOutcome::Interrupted,
        Outcome::Interrupted => return Stage::Finish(Ending::Release),
        Outcome::Diverged(d) => WorkerOutcome::Diverged(d),
    };
    Stage::Finish(Ending::Complete(CompleteRequest {
        outcome,
        steps: report.steps,
        wall_seconds: report.wall_seconds,
    }))
}

/// What ties the solver's thread to the attempt: its stop flag, its live counters (read by
/// the heartbeats), where its samples go and the upload queue.
struct SolverLinks {
    stop: Arc<AtomicBool>,
    step: Arc<AtomicU64>,
    t_bits: Arc<AtomicU64>,
    samples: mpsc::UnboundedSender<ProgressSample>,
    uploads: mpsc::UnboundedSender<Upload>,
}

/// Starts the solver on a blocking thread: its samples go to `links.samples`, and each
/// checkpoint it writes and each field snapshot, hard-linked (or copied) into `staging` under
/// a name of its own, to the upload queue `links.uploads`.
fn start_solver(
    run_id: i64,
    plan: Box<RunPlan>,
    resume_from: Option<PathBuf>,
    out: PathBuf,
    staging: PathBuf,
    calibration: Option<shearflow_protocol::Calibration>,
    links: SolverLinks,
) -> tokio::task::JoinHandle<Result<shearflow_runner::RunReport, shearflow_runner::RunError>> {
    let SolverLinks {
        stop,
        step,
        t_bits,
        samples: samples_tx,
        uploads: ckpt_tx,
    } = links;
    let fields_tx = ckpt_tx.clone();
    let fields_staging = staging.clone();
    let mut staged_files = 0u64;
    tokio::task::spawn_blocking(move || {
        let options = RunOptions {
            stop,
            on_sample: Box::new(move |s, ps| {
                let _ = samples_tx.send(shearflow_runner::progress_sample(s, ps));
            }),
            on_step: Box::new(move |n, t| {
                step.store(n, Ordering::Relaxed);
                t_bits.store(t.to_bits(), Ordering::Relaxed);
            }),
            checkpoint: Some(CheckpointPolicy::from_plan(&plan)),
            resume_from,
            on_checkpoint: Box::new(move |info: &CheckpointInfo| {
                // The runner deletes old checkpoints as new ones come; a hard link (or
                // a copy) keeps this one for its upload.
                let name = info
                    .path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| shearflow_runner::checkpoint_name(info.step));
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
                // Uploaded as written (the .pvd last, rewritten with each snapshot),
                // so an attempt that is released or killed keeps the snapshots it
                // wrote. Each file is staged under a name of its own: the .pvd of the
                // next snapshot must not replace this one's before it is uploaded.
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
}
