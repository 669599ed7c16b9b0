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
//! * Shutdown (the `shutdown` channel: SIGTERM or SIGUSR1 in `shearflow worker`) and the
//!   deadline ([`WorkerConfig::deadline`]): the solver finishes its step and writes a
//!   checkpoint of it, which is uploaded; progress is flushed and the lease is released (a
//!   release, not a failure), so the run goes back to the queue at once and the next worker
//!   resumes it bit for bit from that checkpoint.
//! * A worker's life ([`run_until_stopped`]): it leases runs one after the other
//!   ([`Worker::try_execute_one`]) until shutdown, its deadline, [`WorkerConfig::max_runs`]
//!   runs, or [`WorkerConfig::idle_exit`] without a run; each ends it with [`Stopped`].
//! * One attempt ([`execute`]) is a state machine, prepare → restore → run → finish, whose
//!   finishing stage is the only one that writes the attempt's end (`attempt.rs`).
//! * Checkpoints: the run writes them every `run.checkpoint_every` (and when it is stopped on
//!   request); each one, once durable, is hard-linked aside and uploaded by a task of its own,
//!   in order, off the solver thread (`PUT .../checkpoints/{name}`). Before the outputs are
//!   uploaded and the run completed, every checkpoint upload has finished.
//! * A full (or unwritable) data directory on the server (507): nothing is lost. An upload the
//!   server did not store stays here and is retried with backoff (100 ms doubling to 15 s, a
//!   warning at each try) while the solver goes on and heartbeats keep the lease; a checkpoint
//!   still waiting when a newer one is written is dropped for it, so at most one is kept
//!   aside. The outputs wait likewise at the end of the run, and the run completes once they
//!   are stored. Told to stop (shutdown, deadline) while the server still cannot store, the
//!   worker tries 5 more times and releases the run, which resumes from the newest checkpoint
//!   the server holds.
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

mod attempt;
mod client;

use std::path::PathBuf;
use std::time::{Duration, Instant};

pub use attempt::execute;
pub use client::{Api, Leased, read_grant};
use shearflow_protocol::{LeaseRefusal, LeaseRequest, WorkerCapacity, WorkerInfo};
use shearflow_runner::Resources;
use tokio::sync::watch;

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
    /// Stop leasing after this many runs (every leased run counts but one refused for its
    /// memory, however it ended). `None`: no limit.
    pub max_runs: Option<u64>,
    /// Stop after this long without a run (since the start or the end of the last run);
    /// `Duration::ZERO`: as soon as a lease request finds the queue empty. `None`: wait for
    /// work forever.
    pub idle_exit: Option<Duration>,
    /// Stop at this moment: a run still going is stopped at its next step, checkpointed and
    /// released, and no lease request waits past it. `None`: no deadline.
    pub deadline: Option<Instant>,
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
            max_runs: None,
            idle_exit: None,
            deadline: None,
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
    /// The lease was released (shutdown, deadline) after the checkpoint of the step it
    /// stopped at was uploaded, or while the server could not store it (507): the run is
    /// queued again.
    Released {
        /// The run.
        run_id: i64,
    },
    /// The run needs more memory than this worker has, or its grant holds what this worker
    /// cannot read (a newer server's case, [`Leased::Unreadable`]): the lease was given back
    /// (`refuse`) before anything was allocated.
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
    /// The attempt ended without a final write: a local failure (a file operation, the
    /// solver thread), or the server unreachable for longer than the lease. The lease runs
    /// out on the server and the run is leased again.
    Abandoned {
        /// The run.
        run_id: i64,
        /// The error.
        reason: String,
    },
}

/// What one [`Worker::try_execute_one`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum Tried {
    /// A run was leased and handled to its end here.
    Ran(Executed),
    /// Nothing was leased: no run for this worker was queued within the wait (or `shutdown`
    /// turned true first).
    EmptyQueue,
}

/// Why [`run_until_stopped`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// `shutdown` turned true (or its sender went away).
    Shutdown,
    /// [`WorkerConfig::max_runs`] runs were handled.
    MaxRuns,
    /// No run came for [`WorkerConfig::idle_exit`].
    Idle,
    /// [`WorkerConfig::deadline`] passed.
    Deadline,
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

/// A worker: its configuration and a client of its server.
#[derive(Debug)]
pub struct Worker {
    api: Api,
    config: WorkerConfig,
    info: WorkerInfo,
}

impl Worker {
    /// Refuses a grant this worker cannot read (a transport failure is tried 3 times, 100 ms
    /// apart, doubling): `Refused` once the server took it, `LeaseLost` when the lease is
    /// already gone, `Abandoned` when the server could not be told (the lease then runs out).
    async fn refuse_unreadable(&self, run_id: i64, token: &str, reason: String) -> Executed {
        tracing::warn!(run_id, %reason, "refusing a grant this worker cannot read");
        let req = LeaseRefusal {
            message: reason.clone(),
            capacity: None,
        };
        let mut backoff = Duration::from_millis(100);
        let mut tries = 0;
        loop {
            tries += 1;
            match self.api.refuse(run_id, token, &req).await {
                Ok(_) => return Executed::Refused { run_id, reason },
                Err(WorkerError::StaleLease) => return Executed::LeaseLost { run_id },
                Err(WorkerError::Transport(_)) if tries < 3 => {
                    tokio::time::sleep(backoff).await;
                    backoff *= 2;
                }
                Err(e) => {
                    return Executed::Abandoned {
                        run_id,
                        reason: format!("refusing the unreadable grant ({reason}): {e}"),
                    };
                }
            }
        }
    }

    /// A worker of `config` (no request is made yet).
    pub fn new(config: WorkerConfig) -> Result<Self, WorkerError> {
        Ok(Self {
            api: Api::new(&config.server, config.token.clone())?,
            info: worker_info(),
            config,
        })
    }

    /// Its settings.
    pub fn config(&self) -> &WorkerConfig {
        &self.config
    }

    /// Asks for one run, waiting up to `wait` for one, and handles it to its end. An error is
    /// the lease request's; how the run ended, an abandoned attempt included, is in
    /// [`Tried::Ran`].
    pub async fn try_execute_one(
        &self,
        wait: Duration,
        shutdown: watch::Receiver<bool>,
    ) -> Result<Tried, WorkerError> {
        let req = LeaseRequest {
            worker_id: self.config.worker_id.clone(),
            host: self.config.host.clone(),
            wait_ms: wait.as_millis() as u64,
            worker_info: Some(self.info.clone()),
            capacity: Some(self.config.capacity()),
        };
        let mut stopped = shutdown.clone();
        let grant = tokio::select! {
            lease = self.api.lease(&req, wait) => lease?,
            _ = stopped.changed() => None,
        };
        let grant = match grant {
            None => return Ok(Tried::EmptyQueue),
            Some(Leased::Grant(grant)) => *grant,
            Some(Leased::Unreadable {
                run_id,
                lease_token,
                reason,
            }) => {
                return Ok(Tried::Ran(
                    self.refuse_unreadable(run_id, &lease_token, reason).await,
                ));
            }
        };
        let run_id = grant.run_id;
        let done = match execute(&self.api, &self.config, grant, shutdown).await {
            Ok(done) => done,
            Err(e) => {
                tracing::error!(run_id, error.message = %e, "run abandoned");
                Executed::Abandoned {
                    run_id,
                    reason: e.to_string(),
                }
            }
        };
        tracing::info!(run_id, ?done, "run handled");
        Ok(Tried::Ran(done))
    }
}

/// Runs leased runs one after the other until `shutdown` turns true, the deadline passes,
/// `max_runs` runs were handled or none came for `idle_exit`; says which. A lease request the
/// server refuses for the token (401, 403) ends it with that error; other failed requests are
/// retried with backoff (100 ms doubling to 5 s).
pub async fn run_until_stopped(
    config: WorkerConfig,
    shutdown: watch::Receiver<bool>,
) -> Result<Stopped, WorkerError> {
    let worker = Worker::new(config)?;
    let config = worker.config();
    let mut backoff = Duration::from_millis(100);
    let mut runs = 0u64;
    let mut idle_since = Instant::now();
    tracing::info!(worker = %config.worker_id, server = %config.server, "worker started");
    let stopped = loop {
        if *shutdown.borrow() || shutdown.has_changed().is_err() {
            break Stopped::Shutdown;
        }
        if config.max_runs.is_some_and(|max| runs >= max) {
            break Stopped::MaxRuns;
        }
        let now = Instant::now();
        let to_deadline = config.deadline.map(|d| d.saturating_duration_since(now));
        if to_deadline == Some(Duration::ZERO) {
            break Stopped::Deadline;
        }
        // Checked after a lease request came back empty (or failed), so that an idle limit
        // of 0 means: drain the queue, then exit.
        let to_idle = config
            .idle_exit
            .map(|idle| idle.saturating_sub(now - idle_since));
        let wait = [Some(config.lease_wait), to_deadline, to_idle]
            .into_iter()
            .flatten()
            .min()
            .unwrap_or(config.lease_wait);
        let ran = match worker.try_execute_one(wait, shutdown.clone()).await {
            Ok(Tried::Ran(done)) => {
                backoff = Duration::from_millis(100);
                if !matches!(done, Executed::Refused { .. }) {
                    runs += 1;
                }
                idle_since = Instant::now();
                true
            }
            Ok(Tried::EmptyQueue) => false,
            Err(
                e @ WorkerError::Refused {
                    status: 401 | 403, ..
                },
            ) => return Err(e),
            Err(e) => {
                tracing::warn!(error.message = %e, retry_in = ?backoff, "lease request failed");
                let mut stopped = shutdown.clone();
                tokio::select! {
                    _ = tokio::time::sleep(backoff.min(wait)) => {}
                    _ = stopped.changed() => {}
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
                false
            }
        };
        if !ran
            && config
                .idle_exit
                .is_some_and(|idle| idle_since.elapsed() >= idle)
        {
            break Stopped::Idle;
        }
    };
    tracing::info!(worker = %config.worker_id, ?stopped, "worker stopped");
    Ok(stopped)
}
