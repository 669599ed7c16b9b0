//! The queue and its leases: the run records, submission, claims, the fenced worker writes
//! that end a lease, heartbeats, the reaper, cancel and resume (their SQL:
//! `store/sql/queue.rs`).

use std::time::Duration;

use serde::Serialize;
use shearflow_protocol::{
    AttemptView, CheckpointRef, ProgressSample, RunOutcome, RunState, WorkerInfo,
};

use super::{AttemptRecord, Result, Store, read, write_tx};

/// A run as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct RunRow {
    /// Id.
    pub id: i64,
    /// Owner (principal name).
    pub owner: String,
    /// Case name.
    pub name: Option<String>,
    /// State.
    pub state: RunState,
    /// Outcome, once terminal.
    pub outcome: Option<RunOutcome>,
    /// Cancel requested.
    pub cancel_requested: bool,
    /// Resolved case, canonical JSON.
    pub case_json: String,
    /// Its hash.
    pub case_hash: String,
    /// Attempts so far.
    pub attempt: u32,
    /// Leases lost.
    pub lost_leases: u32,
    /// Worker holding the live lease.
    pub lease_worker: Option<String>,
    /// Expiry of the live lease, ms.
    pub lease_expires_at: Option<i64>,
    /// Latest sample.
    pub progress: Option<ProgressSample>,
    /// Submitted, ms.
    pub created_at: i64,
    /// Current attempt started, ms.
    pub started_at: Option<i64>,
    /// Terminal, ms.
    pub ended_at: Option<i64>,
    /// Memory the run needs, bytes (planned at submit; absent for runs stored before 0004).
    pub memory_bytes: Option<u64>,
    /// The sweep it is a member of, if any.
    pub sweep: Option<shearflow_protocol::RunSweep>,
    /// What its worker could not store yet, as the latest heartbeat reported it.
    pub storage: Option<StorageWait>,
    /// The run this one extends (`POST /v1/runs/{id}/extend`), if any.
    pub extends: Option<i64>,
}

/// A worker's wait for storage as the server records it (`runs.storage_json`): the
/// heartbeat's `shearflow_protocol::StorageWait` dated on the server's clock.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct StorageWait {
    /// Uploads waiting.
    pub pending_uploads: u32,
    /// The latest failed try, at most [`MAX_STORAGE_ERROR`] characters.
    pub last_error: String,
    /// First failed try, ms (the heartbeat's arrival less the worker's waiting time).
    pub since_ms: i64,
    /// The heartbeat that reported it, ms.
    pub reported_ms: i64,
}

/// Characters of a worker's storage error kept.
pub const MAX_STORAGE_ERROR: usize = 500;

impl StorageWait {
    /// The record of `report` received at `now` (ms).
    pub fn received(report: &shearflow_protocol::StorageWait, now: i64) -> Self {
        let waited = i64::try_from(report.waiting_ms).unwrap_or(i64::MAX);
        Self {
            pending_uploads: report.pending_uploads,
            last_error: report.last_error.chars().take(MAX_STORAGE_ERROR).collect(),
            since_ms: now.saturating_sub(waited).max(0),
            reported_ms: now,
        }
    }
}

/// A new run, validated.
#[derive(Debug, Clone)]
pub struct NewRun<'a> {
    /// Owner.
    pub owner: &'a str,
    /// Case name.
    pub name: Option<&'a str>,
    /// Resolved case, canonical JSON.
    pub case_json: &'a str,
    /// Its hash.
    pub case_hash: &'a str,
    /// Hash of the submitted document (to compare repeated idempotency keys).
    pub request_hash: &'a str,
    /// The `Idempotency-Key` header.
    pub idempotency_key: Option<&'a str>,
    /// Memory the run needs, bytes (`RunPlan::memory_bytes` of its portable plan): only a
    /// worker that announces this much is leased it. `None`: any worker.
    pub memory_bytes: Option<u64>,
}

/// A run granted to a worker.
#[derive(Debug, Clone)]
pub struct Claim {
    /// The run.
    pub run_id: i64,
    /// The attempt.
    pub attempt: u32,
    /// The lease token.
    pub lease_token: String,
    /// Expiry, ms.
    pub lease_expires_at: i64,
    /// Resolved case JSON.
    pub case_json: String,
    /// The run's checkpoints, newest first.
    pub checkpoints: Vec<CheckpointRef>,
    /// How long the run waited in the queue (since it was submitted, requeued or resumed),
    /// ms.
    pub queued_ms: i64,
    /// For an extension, the case hash of the run it continues (its inherited checkpoints'
    /// case).
    pub continues: Option<String>,
}

/// What a fenced worker write leaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LeaseState {
    /// The run's state after the write.
    pub state: RunState,
    /// Whether a cancel was requested.
    pub cancel_requested: bool,
    /// The lease's expiry after the write (ms), while running.
    pub lease_expires_at: Option<i64>,
}

/// How a worker finishes its lease.
#[derive(Debug, Clone, PartialEq)]
pub enum Finish {
    /// To a terminal state with this outcome.
    Terminal(RunState, RunOutcome),
    /// Back to the queue (the worker stopped on its own, e.g. SIGTERM).
    Release,
    /// Back to the queue because the worker cannot hold the run (the reason): the attempt
    /// ends `refused` and the run is not leased to that worker again.
    Refused(String),
}

/// Filters of the run list.
#[derive(Debug, Clone, Default)]
pub struct RunFilter {
    /// Only this owner's runs.
    pub owner: Option<String>,
    /// Only runs in this state.
    pub state: Option<RunState>,
    /// Created at or after (ms).
    pub created_after: Option<i64>,
    /// Created before (ms).
    pub created_before: Option<i64>,
    /// Ids below this (the cursor).
    pub before_id: Option<i64>,
    /// Page size.
    pub limit: u32,
}

/// What the reaper did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Reaped {
    /// Every run it changed.
    pub runs: Vec<i64>,
    /// Runs back in the queue.
    pub requeued: u32,
    /// Runs failed with `lease_lost_too_often`.
    pub failed: u32,
    /// Runs cancelled (a cancel was pending when the lease expired).
    pub cancelled: u32,
}

/// Lost leases after which a run fails with `lease_lost_too_often`.
pub const MAX_LOST_LEASES: u32 = 3;

/// A [`NewRun`] the writer task can own.
#[derive(Debug)]
pub(crate) struct OwnedNewRun {
    pub(crate) owner: String,
    pub(crate) name: Option<String>,
    pub(crate) case_json: String,
    pub(crate) case_hash: String,
    pub(crate) request_hash: String,
    pub(crate) idempotency_key: Option<String>,
    pub(crate) memory_bytes: Option<i64>,
}

impl From<&NewRun<'_>> for OwnedNewRun {
    fn from(new: &NewRun<'_>) -> Self {
        Self {
            owner: new.owner.to_owned(),
            name: new.name.map(str::to_owned),
            case_json: new.case_json.to_owned(),
            case_hash: new.case_hash.to_owned(),
            request_hash: new.request_hash.to_owned(),
            idempotency_key: new.idempotency_key.map(str::to_owned),
            memory_bytes: new.memory_bytes.map(|b| b.min(i64::MAX as u64) as i64),
        }
    }
}

/// What [`requeue_in`] does with a run that stored no checkpoint.
#[derive(Debug, Clone, Copy)]
pub(crate) enum WithoutCheckpoint<'a> {
    /// 409 `no-checkpoint` (a plain resume).
    Refuse,
    /// Start again from t = 0 as the same run; the verb names the action in the state
    /// event's reason (`resumed`, or a sweep's `retried`…).
    Start(&'a str),
    /// The same, for a member of a sweep: the reason says `… with its sweep`.
    SweepStart(&'a str),
}

impl Store {
    /// Queues a run, or returns the run an earlier request with the same idempotency key
    /// made (`false`: not newly created).
    pub async fn submit(&self, new: &NewRun<'_>) -> Result<(RunRow, bool)> {
        let new = OwnedNewRun::from(new);
        write_tx!(self, |tx, sql| sql::queue::submit_in(tx, &new).await)
    }

    /// Queues `new` as the extension of the finished run `parent` (`POST
    /// /v1/runs/{id}/extend`): it inherits the parent's checkpoints before `below_step` (the
    /// parent's last step), and its grants carry `parent_case_hash`. 409 `not-extendable`
    /// where the parent is queued or running, `no-checkpoint` where it holds no such
    /// checkpoint; the same idempotency key for the same request gives that run back.
    pub async fn extend(
        &self,
        parent: i64,
        parent_case_hash: &str,
        below_step: u64,
        new: &NewRun<'_>,
    ) -> Result<(RunRow, bool)> {
        let new = OwnedNewRun::from(new);
        let parent_case_hash = parent_case_hash.to_owned();
        write_tx!(self, |tx, sql| {
            sql::queue::extend_in(tx, parent, &parent_case_hash, below_step, &new).await
        })
    }

    /// One run.
    pub async fn run(&self, id: i64) -> Result<Option<RunRow>> {
        read!(self, |pool, sql| sql::queue::run(pool, id).await)
    }

    /// A page of runs, newest first.
    pub async fn list(&self, filter: &RunFilter) -> Result<Vec<RunRow>> {
        read!(self, |pool, sql| sql::queue::list(pool, filter).await)
    }

    /// Number of runs in each state.
    pub async fn count_by_state(&self) -> Result<Vec<(RunState, i64)>> {
        read!(self, |pool, sql| sql::queue::count_by_state(pool).await)
    }

    /// The attempts of a run, oldest first.
    pub async fn attempts(&self, run_id: i64) -> Result<Vec<AttemptView>> {
        Ok(self
            .attempt_records(run_id)
            .await?
            .into_iter()
            .map(|r| r.view)
            .collect())
    }

    /// The attempts of a run with the worker's info and the solver's provenance, oldest
    /// first.
    pub async fn attempt_records(&self, run_id: i64) -> Result<Vec<AttemptRecord>> {
        read!(self, |pool, sql| sql::queue::attempt_records(pool, run_id)
            .await)
    }

    /// Puts a cancelled or failed run back in the queue, to continue from its newest
    /// checkpoint as a new attempt. Refused (409) for a queued, running or succeeded run, and
    /// for a run without a checkpoint unless `or_start` (then it starts again from t = 0, as
    /// the same run).
    pub async fn resume(&self, id: i64, or_start: bool) -> Result<RunRow> {
        write_tx!(self, |tx, sql| {
            let without = if or_start {
                WithoutCheckpoint::Start("resumed")
            } else {
                WithoutCheckpoint::Refuse
            };
            sql::queue::requeue_in(tx, id, without).await?;
            // Not a refusal: the run was written just now (see `StoreError::is_refusal`).
            sql::queue::run_in(tx, id).await?.ok_or_else(|| {
                super::StoreError::Corrupt(format!("run {id} vanished inside its transaction"))
            })
        })
    }

    /// Requests a cancel: a queued run is cancelled at once, a running one is flagged (its
    /// worker learns it from the next heartbeat), a terminal one is left as it is.
    pub async fn cancel(&self, id: i64) -> Result<RunRow> {
        write_tx!(self, |tx, sql| {
            sql::queue::cancel_in(tx, id).await?;
            // Not a refusal: the run was written just now (see `StoreError::is_refusal`).
            sql::queue::run_in(tx, id).await?.ok_or_else(|| {
                super::StoreError::Corrupt(format!("run {id} vanished inside its transaction"))
            })
        })
    }

    /// Leases the oldest queued run to `worker` for `ttl`, if any.
    pub async fn claim(
        &self,
        worker: &str,
        host: &str,
        worker_info: Option<&WorkerInfo>,
        ttl: Duration,
    ) -> Result<Option<Claim>> {
        self.claim_fitting(worker, host, worker_info, None, ttl)
            .await
    }

    /// Leases to `worker` for `ttl` the oldest queued run that fits `memory_bytes` (`None`:
    /// any run) and that this worker has not refused, if any: one `UPDATE ... RETURNING`
    /// (whose choice of run PostgreSQL locks with `FOR UPDATE SKIP LOCKED`). A run whose need
    /// is unknown (stored before 0004) fits any worker.
    pub async fn claim_fitting(
        &self,
        worker: &str,
        host: &str,
        worker_info: Option<&WorkerInfo>,
        memory_bytes: Option<u64>,
        ttl: Duration,
    ) -> Result<Option<Claim>> {
        let (worker, host, worker_info) =
            (worker.to_owned(), host.to_owned(), worker_info.cloned());
        let memory = memory_bytes.map(|b| b.min(i64::MAX as u64) as i64);
        write_tx!(self, |tx, sql| {
            sql::queue::claim_in(tx, &worker, &host, worker_info.as_ref(), memory, ttl).await
        })
    }

    /// Renews a lease by `ttl` (a fenced write does this first), leaving its storage wait as
    /// it is.
    pub async fn heartbeat(&self, run_id: i64, token: &str, ttl: Duration) -> Result<LeaseState> {
        self.renew(run_id, token, ttl, None).await
    }

    /// A worker's heartbeat: renews the lease by `ttl` and records what the worker could not
    /// store yet (`None`: nothing, which clears an earlier wait).
    pub async fn worker_heartbeat(
        &self,
        run_id: i64,
        token: &str,
        ttl: Duration,
        storage: Option<&shearflow_protocol::StorageWait>,
    ) -> Result<LeaseState> {
        self.renew(run_id, token, ttl, Some(storage.cloned())).await
    }

    /// Renews a lease; `storage`: `None` leaves the run's storage wait alone, `Some` sets it.
    async fn renew(
        &self,
        run_id: i64,
        token: &str,
        ttl: Duration,
        storage: Option<Option<shearflow_protocol::StorageWait>>,
    ) -> Result<LeaseState> {
        let token = token.to_owned();
        write_tx!(self, |tx, sql| {
            sql::queue::renew_in(tx, run_id, &token, ttl, storage).await
        })
    }

    /// Ends a lease: to a terminal state, or back to the queue.
    pub async fn finish(&self, run_id: i64, token: &str, finish: Finish) -> Result<LeaseState> {
        let token = token.to_owned();
        write_tx!(self, |tx, sql| {
            sql::queue::finish_in(tx, run_id, &token, finish).await
        })
    }

    /// Returns every run whose lease has expired to the queue (or fails it after
    /// [`MAX_LOST_LEASES`], or cancels it when a cancel was pending).
    pub async fn reap(&self) -> Result<Reaped> {
        write_tx!(self, |tx, sql| sql::queue::reap_in(tx).await)
    }

    /// The earliest lease expiry of a running run (ms), for the reaper's next wake-up.
    pub async fn next_expiry(&self) -> Result<Option<i64>> {
        read!(self, |pool, sql| sql::queue::next_expiry(pool).await)
    }
}
