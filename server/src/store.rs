//! The SQLite store: the one source of truth, and the only module with SQL.
//!
//! Every connection gets its pragmas from [`SqliteConnectOptions`] (WAL, `foreign_keys`,
//! `busy_timeout`, `synchronous = FULL`: an acknowledged submission survives a power loss).
//! Writes go through one writer connection, owned by the group-commit task
//! ([`crate::group_commit`]): the writes of concurrent requests run one after the other inside
//! one `BEGIN IMMEDIATE` transaction with one `COMMIT` (one WAL fsync) per batch, and each
//! request is answered only after its batch has committed. A write refuses (stale lease,
//! conflict, ...) before it changes anything; any other failure rolls its whole batch back. So writes are
//! serialised inside the process, a second process (the CLI's `token create`) waits on
//! `busy_timeout`, and an acknowledged write is as durable as with a transaction of its own.
//! The claim itself is one `UPDATE ... RETURNING`. Every worker write is fenced: it names the
//! lease token and changes nothing unless that lease is the run's live one.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use futures_util::future::BoxFuture;
use serde::Serialize;
use shearflow_protocol::{
    ArtifactKind, ArtifactStored, AttemptStarted, AttemptView, CancelRequested, CheckpointEvent,
    CheckpointRef, CheckpointSkipped, LogEvent, ProgressSample, Restored, RunEnded, RunEvent,
    RunOutcome, RunState, StateChange, WorkerInfo,
};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, SqliteConnection};

use crate::clock::{now_ms, rfc3339};
pub use crate::group_commit::WriteBatches;
pub use sweeps::{NewMember, NewSweep, SweepMemberRow, SweepRequeue, SweepRow};

mod sweeps;
use crate::group_commit::Writer;
pub use workers::{LiveCapacity, WORKER_RETENTION, WorkerCounts, WorkerRow, WorkerSeen};

mod workers;

/// Errors of the store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// No such run (or token, or artifact).
    #[error("not found")]
    NotFound,
    /// The lease token is not the run's live lease (expired, reaped, or another attempt's).
    #[error("the lease of run {run_id} is not held by this token")]
    StaleLease {
        /// The run.
        run_id: i64,
    },
    /// The `Idempotency-Key` was used before with another body.
    #[error("idempotency key reused with a different body")]
    IdempotencyMismatch,
    /// The run is not in a state that allows this (409).
    #[error("{detail}")]
    Conflict {
        /// The problem type (last path segment).
        kind: &'static str,
        /// What is wrong.
        detail: String,
    },
    /// A worker write names something the run does not have (422).
    #[error("{0}")]
    Invalid(String),
    /// A stored value could not be read back.
    #[error("corrupt stored value: {0}")]
    Corrupt(String),
    /// The database failed.
    #[error(transparent)]
    Sqlx(#[from] sqlx::Error),
    /// The migrations failed.
    #[error(transparent)]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The batch that held this write did not commit: nothing of it was stored.
    #[error("the write was not committed: {0}")]
    NotCommitted(String),
    /// The database's disk is full (SQLite's `SQLITE_FULL`, or `ENOSPC`): nothing of the
    /// write was stored, and it may succeed once there is space (507).
    #[error("the database's disk is full: {0}")]
    Full(String),
    /// The writer task is gone (the store was closed).
    #[error("the store's writer has stopped")]
    WriterStopped,
}

impl StoreError {
    /// Whether this is a refusal of the request (the write changed nothing and its
    /// transaction goes on), not a failure.
    pub fn is_refusal(&self) -> bool {
        matches!(
            self,
            StoreError::NotFound
                | StoreError::StaleLease { .. }
                | StoreError::IdempotencyMismatch
                | StoreError::Conflict { .. }
                | StoreError::Invalid(_)
        )
    }
}

/// Whether a database error means that its disk is full: SQLite's `SQLITE_FULL` (primary
/// result code 13, also in the low byte of an extended code), or an I/O error of kind
/// `StorageFull`.
pub(crate) fn is_disk_full(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => d
            .code()
            .and_then(|c| c.parse::<i32>().ok())
            .is_some_and(|c| c & 0xff == 13),
        sqlx::Error::Io(io) => io.kind() == std::io::ErrorKind::StorageFull,
        _ => false,
    }
}

impl StoreError {
    /// Whether this failure is the database's disk being full.
    pub(crate) fn is_disk_full(&self) -> bool {
        match self {
            StoreError::Full(_) => true,
            StoreError::Sqlx(e) => is_disk_full(e),
            _ => false,
        }
    }
}

type Result<T, E = StoreError> = std::result::Result<T, E>;

/// Roles a token can have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Submits, reads and cancels its own runs.
    User,
    /// Leases runs and writes only the runs it holds.
    Worker,
    /// Everything.
    Admin,
}

impl Role {
    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::User => "user",
            Role::Worker => "worker",
            Role::Admin => "admin",
        }
    }

    /// The role named `s`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "user" => Some(Role::User),
            "worker" => Some(Role::Worker),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
}

/// Who a request speaks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    /// The name runs are owned by.
    pub name: String,
    /// What it may do.
    pub role: Role,
}

/// A token as stored (its secret is never stored, nor shown again).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenRow {
    /// Its number, for `revoke_token`.
    pub id: i64,
    /// The principal it speaks for.
    pub principal: String,
    /// What it may do.
    pub role: Role,
    /// When it was created (RFC 3339).
    pub created_at: String,
    /// When it was revoked (RFC 3339), if it was.
    pub revoked_at: Option<String>,
}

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

const RUN_COLUMNS: &str = "id, owner, name, state, outcome, cancel_requested, case_json, \
    case_hash, attempt, lost_leases, lease_worker, lease_expires_at, progress, created_at, \
    started_at, ended_at, memory_bytes, sweep_id, sweep_index, sweep_params, storage_json";

fn run_from_row(row: &SqliteRow) -> Result<RunRow> {
    let state: String = row.try_get("state")?;
    let outcome: Option<String> = row.try_get("outcome")?;
    let progress: Option<String> = row.try_get("progress")?;
    Ok(RunRow {
        id: row.try_get("id")?,
        owner: row.try_get("owner")?,
        name: row.try_get("name")?,
        state: RunState::parse(&state)
            .ok_or_else(|| StoreError::Corrupt(format!("state {state:?}")))?,
        outcome: outcome
            .map(|s| serde_json::from_str(&s).map_err(|e| StoreError::Corrupt(e.to_string())))
            .transpose()?,
        cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
        case_json: row.try_get("case_json")?,
        case_hash: row.try_get("case_hash")?,
        attempt: row.try_get::<i64, _>("attempt")? as u32,
        lost_leases: row.try_get::<i64, _>("lost_leases")? as u32,
        lease_worker: row.try_get("lease_worker")?,
        lease_expires_at: row.try_get("lease_expires_at")?,
        progress: progress
            .map(|s| serde_json::from_str(&s).map_err(|e| StoreError::Corrupt(e.to_string())))
            .transpose()?,
        created_at: row.try_get("created_at")?,
        started_at: row.try_get("started_at")?,
        ended_at: row.try_get("ended_at")?,
        memory_bytes: row
            .try_get::<Option<i64>, _>("memory_bytes")?
            .map(|b| b.max(0) as u64),
        sweep: sweeps::member_of(row)?,
        storage: row
            .try_get::<Option<String>, _>("storage_json")?
            .map(|s| serde_json::from_str(&s).map_err(|e| StoreError::Corrupt(e.to_string())))
            .transpose()?,
    })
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

/// One stored event.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredEvent {
    /// Per-run sequence number (the SSE id).
    pub seq: i64,
    /// The event.
    pub event: LogEvent,
}

/// An attempt with everything the platform recorded about it.
#[derive(Debug, Clone, PartialEq)]
pub struct AttemptRecord {
    /// What the API shows.
    pub view: AttemptView,
    /// The worker's build and machine, as sent with its lease request.
    pub worker_info: Option<WorkerInfo>,
    /// The solver's `provenance.json` of this attempt, once uploaded.
    pub solver_provenance: Option<serde_json::Value>,
}

/// What registering an artifact did.
#[derive(Debug, Clone, PartialEq)]
pub struct Registered {
    /// The lease after the write.
    pub lease: LeaseState,
    /// Blob paths no record names any more (pruned checkpoints, replaced outputs): the
    /// caller removes them from the blob store.
    pub unreferenced: Vec<String>,
}

/// An artifact record.
#[derive(Debug, Clone, PartialEq)]
pub struct ArtifactRow {
    /// Name.
    pub name: String,
    /// Output or checkpoint.
    pub kind: ArtifactKind,
    /// A checkpoint's step.
    pub step: Option<u64>,
    /// A checkpoint's simulated time.
    pub t: Option<f64>,
    /// Attempt.
    pub attempt: u32,
    /// Size.
    pub bytes: u64,
    /// Hash.
    pub blake3: String,
    /// Path under the artifact folder.
    pub stored_as: String,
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

/// The store.
#[derive(Debug, Clone)]
pub struct Store {
    /// The group-commit task every write goes through.
    writer: Writer,
    /// The writer's pool of one connection (the task takes it per batch).
    writer_pool: SqlitePool,
    reader: SqlitePool,
}

/// Lost leases after which a run fails with `lease_lost_too_often`.
pub const MAX_LOST_LEASES: u32 = 3;

/// Largest `provenance.json` kept in an attempt's record, in bytes.
const MAX_SOLVER_PROVENANCE: usize = 1 << 20;

impl Store {
    /// Opens (creating if needed) the database at `path`, applies the migrations and starts
    /// the writer task (so this needs a Tokio runtime).
    pub async fn open(path: &Path) -> Result<Self> {
        let options = SqliteConnectOptions::from_str("sqlite://")?
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options.clone())
            .await?;
        sqlx::migrate!("../migrations").run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options)
            .await?;
        Ok(Self {
            writer: Writer::start(writer.clone()),
            writer_pool: writer,
            reader,
        })
    }

    /// Runs `f` on the writer connection in the next batch; answers once it has committed.
    async fn write<T, F>(&self, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut SqliteConnection) -> BoxFuture<'c, Result<T>> + Send + 'static,
    {
        self.writer.write(f).await
    }

    /// What group commit has done so far: batches (transactions) and the writes in them.
    pub fn write_batches(&self) -> WriteBatches {
        self.writer.batches()
    }

    /// Closes both pools (writes after this fail).
    pub async fn close(&self) {
        self.writer_pool.close().await;
        self.reader.close().await;
    }

    /// A pragma's value as a connection of the writer pool sees it (for tests).
    pub async fn pragma(&self, name: &str) -> Result<String> {
        let row = sqlx::query(&format!("PRAGMA {name}"))
            .fetch_one(&self.writer_pool)
            .await?;
        let value: sqlx::sqlite::SqliteValueRef<'_> = row.try_get_raw(0)?;
        use sqlx::{TypeInfo, ValueRef};
        if value.type_info().name() == "TEXT" {
            Ok(row.try_get::<String, _>(0)?)
        } else {
            Ok(row.try_get::<i64, _>(0)?.to_string())
        }
    }

    /// Whether the database answers.
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.reader).await?;
        Ok(())
    }

    // -----------------------------------------------------------------------------------------
    // Tokens

    /// Whether any token is active (then every request needs one).
    pub async fn any_active_token(&self) -> Result<bool> {
        let row = sqlx::query("SELECT EXISTS (SELECT 1 FROM tokens WHERE revoked_at IS NULL)")
            .fetch_one(&self.reader)
            .await?;
        Ok(row.try_get::<i64, _>(0)? != 0)
    }

    /// Stores a token by its hash.
    pub async fn insert_token(&self, principal: &str, role: Role, token_hash: &str) -> Result<()> {
        let (principal, token_hash) = (principal.to_owned(), token_hash.to_owned());
        self.write(move |conn| {
            Box::pin(async move {
                sqlx::query(
                    "INSERT INTO tokens (principal, role, token_hash, created_at) \
                     VALUES (?, ?, ?, ?)",
                )
                .bind(principal)
                .bind(role.as_str())
                .bind(token_hash)
                .bind(now_ms())
                .execute(&mut *conn)
                .await?;
                Ok(())
            })
        })
        .await
    }

    /// Revokes every active token of `principal` with `role`.
    pub async fn revoke_tokens(&self, principal: &str, role: Role) -> Result<u64> {
        let principal = principal.to_owned();
        self.write(move |conn| {
            Box::pin(async move {
                let done = sqlx::query(
                    "UPDATE tokens SET revoked_at = ? WHERE principal = ? AND role = ? \
                     AND revoked_at IS NULL",
                )
                .bind(now_ms())
                .bind(principal)
                .bind(role.as_str())
                .execute(&mut *conn)
                .await?;
                Ok(done.rows_affected())
            })
        })
        .await
    }

    /// Every token, oldest first.
    pub async fn tokens(&self) -> Result<Vec<TokenRow>> {
        let rows = sqlx::query(
            "SELECT id, principal, role, created_at, revoked_at FROM tokens ORDER BY id",
        )
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(TokenRow {
                    id: row.try_get("id")?,
                    principal: row.try_get("principal")?,
                    role: role_of(row)?,
                    created_at: rfc3339(row.try_get("created_at")?),
                    revoked_at: row.try_get::<Option<i64>, _>("revoked_at")?.map(rfc3339),
                })
            })
            .collect()
    }

    /// Revokes token `id` (from [`Store::tokens`]); `false` if it was revoked already,
    /// [`StoreError::NotFound`] if there is none.
    pub async fn revoke_token(&self, id: i64) -> Result<bool> {
        self.write(move |conn| {
            Box::pin(async move {
                let revoked_at: Option<Option<i64>> =
                    sqlx::query_scalar("SELECT revoked_at FROM tokens WHERE id = ?")
                        .bind(id)
                        .fetch_optional(&mut *conn)
                        .await?;
                match revoked_at {
                    None => Err(StoreError::NotFound),
                    Some(Some(_)) => Ok(false),
                    Some(None) => {
                        sqlx::query("UPDATE tokens SET revoked_at = ? WHERE id = ?")
                            .bind(now_ms())
                            .bind(id)
                            .execute(&mut *conn)
                            .await?;
                        Ok(true)
                    }
                }
            })
        })
        .await
    }

    /// The principal of an active token, by the token's hash.
    pub async fn principal_for(&self, token_hash: &str) -> Result<Option<Principal>> {
        let row = sqlx::query(
            "SELECT principal, role FROM tokens WHERE token_hash = ? AND revoked_at IS NULL",
        )
        .bind(token_hash)
        .fetch_optional(&self.reader)
        .await?;
        row.map(|row| {
            Ok(Principal {
                name: row.try_get("principal")?,
                role: role_of(&row)?,
            })
        })
        .transpose()
    }

    // -----------------------------------------------------------------------------------------
    // Runs

    /// Queues a run, or returns the run an earlier request with the same idempotency key
    /// made (`false`: not newly created).
    pub async fn submit(&self, new: &NewRun<'_>) -> Result<(RunRow, bool)> {
        let new = OwnedNewRun::from(new);
        self.write(move |conn| Box::pin(async move { submit_in(conn, &new).await }))
            .await
    }

    /// One run.
    pub async fn run(&self, id: i64) -> Result<Option<RunRow>> {
        let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.as_ref().map(run_from_row).transpose()
    }

    /// A page of runs, newest first.
    pub async fn list(&self, filter: &RunFilter) -> Result<Vec<RunRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {RUN_COLUMNS} FROM runs \
             WHERE (?1 IS NULL OR owner = ?1) AND (?2 IS NULL OR state = ?2) \
               AND (?3 IS NULL OR created_at >= ?3) AND (?4 IS NULL OR created_at < ?4) \
               AND (?5 IS NULL OR id < ?5) \
             ORDER BY id DESC LIMIT ?6"
        ))
        .bind(filter.owner.as_deref())
        .bind(filter.state.map(RunState::as_str))
        .bind(filter.created_after)
        .bind(filter.created_before)
        .bind(filter.before_id)
        .bind(i64::from(filter.limit))
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(run_from_row).collect()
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
        let rows = sqlx::query(
            "SELECT attempt, worker, host, started_at, ended_at, exit, exit_reason, worker_info, \
             resumed_from, solver_provenance FROM attempts WHERE run_id = ? ORDER BY attempt",
        )
        .bind(run_id)
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|row| {
                let resumed_from: Option<String> = row.try_get("resumed_from")?;
                let worker_info: Option<String> = row.try_get("worker_info")?;
                let solver: Option<String> = row.try_get("solver_provenance")?;
                Ok(AttemptRecord {
                    view: AttemptView {
                        attempt: row.try_get::<i64, _>("attempt")? as u32,
                        worker: row.try_get("worker")?,
                        host: row.try_get("host")?,
                        started_at: rfc3339(row.try_get("started_at")?),
                        ended_at: row.try_get::<Option<i64>, _>("ended_at")?.map(rfc3339),
                        exit: row.try_get("exit")?,
                        exit_reason: row.try_get("exit_reason")?,
                        resumed_from: resumed_from.as_deref().map(parse_json).transpose()?,
                    },
                    worker_info: worker_info.as_deref().map(parse_json).transpose()?,
                    solver_provenance: solver.as_deref().map(parse_json).transpose()?,
                })
            })
            .collect()
    }

    /// Puts a cancelled or failed run back in the queue, to continue from its newest
    /// checkpoint as a new attempt. Refused (409) for a queued, running or succeeded run, and
    /// for a run without a checkpoint unless `or_start` (then it starts again from t = 0, as
    /// the same run).
    pub async fn resume(&self, id: i64, or_start: bool) -> Result<RunRow> {
        self.write(move |conn| {
            Box::pin(async move {
                let tx = conn;
                let without = if or_start {
                    WithoutCheckpoint::Start("resumed")
                } else {
                    WithoutCheckpoint::Refuse
                };
                requeue_in(tx, id, without).await?;
                // Not a refusal: the run was written just now (see `StoreError::is_refusal`).
                let row = run_in(tx, id).await?.ok_or_else(|| {
                    StoreError::Corrupt(format!("run {id} vanished inside its transaction"))
                })?;
                Ok(row)
            })
        })
        .await
    }

    /// Whether any artifact record names the blob at `stored_as`.
    pub async fn blob_referenced(&self, stored_as: &str) -> Result<bool> {
        let row = sqlx::query("SELECT EXISTS (SELECT 1 FROM artifacts WHERE stored_as = ?)")
            .bind(stored_as)
            .fetch_one(&self.writer_pool)
            .await?;
        Ok(row.try_get::<i64, _>(0)? != 0)
    }

    /// The checkpoints of a run, newest (highest step) first.
    pub async fn checkpoints(&self, run_id: i64) -> Result<Vec<CheckpointRef>> {
        let mut conn = self.reader.acquire().await?;
        checkpoint_rows(&mut conn, run_id).await
    }

    /// Requests a cancel: a queued run is cancelled at once, a running one is flagged (its
    /// worker learns it from the next heartbeat), a terminal one is left as it is.
    pub async fn cancel(&self, id: i64) -> Result<RunRow> {
        self.write(move |conn| {
            Box::pin(async move {
                let tx = conn;
                cancel_in(tx, id).await?;
                // Not a refusal: the run was written just now (see `StoreError::is_refusal`).
                let row = run_in(tx, id).await?.ok_or_else(|| {
                    StoreError::Corrupt(format!("run {id} vanished inside its transaction"))
                })?;
                Ok(row)
            })
        })
        .await
    }

    // -----------------------------------------------------------------------------------------
    // Leases

    /// Leases the oldest queued run to `worker` for `ttl`, if any: one `UPDATE ... RETURNING`.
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
    /// any run) and that this worker has not refused, if any: one `UPDATE ... RETURNING`.
    /// A run whose need is unknown (stored before 0004) fits any worker.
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
        self.write(move |conn| {
            Box::pin(async move {
                let (worker, host, worker_info) =
                    (worker.as_str(), host.as_str(), worker_info.as_ref());
                let tx = conn;
                let now = now_ms();
                let expires = now + ttl.as_millis() as i64;
                let token = crate::auth::random_hex(16);
                let row = sqlx::query(
                    "UPDATE runs SET state = 'running', attempt = attempt + 1, lease_token = ?1, \
                    lease_worker = ?2, lease_expires_at = ?3, started_at = ?4, storage_json = NULL \
              WHERE id = (SELECT id FROM runs WHERE state = 'queued' \
                  AND (?5 IS NULL OR memory_bytes IS NULL OR memory_bytes <= ?5) \
                  AND NOT EXISTS (SELECT 1 FROM attempts a WHERE a.run_id = runs.id \
                                  AND a.worker = ?2 AND a.exit = 'refused') \
                          ORDER BY created_at, id LIMIT 1) \
             RETURNING id, attempt, case_json",
                )
                .bind(&token)
                .bind(worker)
                .bind(expires)
                .bind(now)
                .bind(memory)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(row) = row else {
                    return Ok(None);
                };
                let run_id: i64 = row.try_get("id")?;
                let attempt = row.try_get::<i64, _>("attempt")? as u32;
                sqlx::query(
                    "INSERT INTO attempts (run_id, attempt, worker, host, started_at, worker_info) \
             VALUES (?, ?, ?, ?, ?, ?)",
                )
                .bind(run_id)
                .bind(i64::from(attempt))
                .bind(worker)
                .bind(host)
                .bind(now)
                .bind(worker_info.map(json))
                .execute(&mut *tx)
                .await?;
                let checkpoints = checkpoints_in(tx, run_id).await?;
                // The newest state event is the run's move into the queue.
                let queued_at: Option<i64> = sqlx::query_scalar(
                    "SELECT MAX(created_at) FROM run_events WHERE run_id = ? AND kind = 'state'",
                )
                .bind(run_id)
                .fetch_one(&mut *tx)
                .await?;
                append_state(
                    tx,
                    run_id,
                    Some(RunState::Queued),
                    RunState::Running,
                    "leased",
                    attempt,
                    now,
                )
                .await?;
                Ok(Some(Claim {
                    run_id,
                    attempt,
                    lease_token: token,
                    lease_expires_at: expires,
                    case_json: row.try_get("case_json")?,
                    checkpoints,
                    queued_ms: queued_at.map_or(0, |at| now - at),
                }))
            })
        })
        .await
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
        self.write(move |conn| {
            Box::pin(async move {
                let token = token.as_str();
                let now = now_ms();
                let set = storage.is_some();
                let wait = storage
                    .flatten()
                    .map(|report| json(&StorageWait::received(&report, now)));
                let row = sqlx::query(
                    "UPDATE runs SET lease_expires_at = ?1, \
                     storage_json = CASE WHEN ?5 THEN ?6 ELSE storage_json END \
              WHERE id = ?2 AND lease_token = ?3 AND state = 'running' AND lease_expires_at > ?4 \
             RETURNING cancel_requested, lease_expires_at",
                )
                .bind(now + ttl.as_millis() as i64)
                .bind(run_id)
                .bind(token)
                .bind(now)
                .bind(set)
                .bind(wait)
                .fetch_optional(&mut *conn)
                .await?;
                match row {
                    Some(row) => {
                        let lease = LeaseState {
                            state: RunState::Running,
                            cancel_requested: row.try_get::<i64, _>(0)? != 0,
                            lease_expires_at: row.try_get(1)?,
                        };
                        workers::seen_in(conn, run_id, now).await?;
                        Ok(lease)
                    }
                    None => Err(stale_or_missing_in(conn, run_id).await),
                }
            })
        })
        .await
    }

    /// Stores progress samples under a lease.
    pub async fn progress(
        &self,
        run_id: i64,
        token: &str,
        samples: &[ProgressSample],
    ) -> Result<LeaseState> {
        let (token, samples) = (token.to_owned(), samples.to_vec());
        self.write(move |conn| {
            Box::pin(async move {
                let (token, samples) = (token.as_str(), samples.as_slice());
                let tx = conn;
                let now = now_ms();
                let lease = fenced(tx, run_id, token, now).await?;
                for sample in samples {
                    append_event(tx, run_id, &RunEvent::Progress(*sample).into(), now).await?;
                }
                if let Some(last) = samples.last() {
                    sqlx::query("UPDATE runs SET progress = ? WHERE id = ?")
                        .bind(json(last))
                        .bind(run_id)
                        .execute(&mut *tx)
                        .await?;
                }
                Ok(lease)
            })
        })
        .await
    }

    /// Registers an uploaded artifact under a lease (replacing one of the same name). A
    /// checkpoint is announced as a `checkpoint` event and only the newest `keep_checkpoints`
    /// of the run are kept; a `provenance.json` is also kept in the attempt's record.
    pub async fn register_artifact(
        &self,
        run_id: i64,
        token: &str,
        artifact: &ArtifactRow,
        keep_checkpoints: usize,
        solver_provenance: Option<&str>,
    ) -> Result<Registered> {
        let (token, artifact, solver_provenance) = (
            token.to_owned(),
            artifact.clone(),
            solver_provenance.map(str::to_owned),
        );
        self.write(move |conn| {
            Box::pin(async move {
                let (token, artifact) = (token.as_str(), &artifact);
                let solver_provenance = solver_provenance.as_deref();
        let tx = conn;
        let now = now_ms();
        let lease = fenced(tx, run_id, token, now).await?;
        let attempt = current_attempt(tx, run_id).await?;
        let replaced: Option<String> =
            sqlx::query("SELECT stored_as FROM artifacts WHERE run_id = ? AND name = ?")
                .bind(run_id)
                .bind(&artifact.name)
                .fetch_optional(&mut *tx)
                .await?
                .map(|r| r.try_get(0))
                .transpose()?;
        sqlx::query(
            "INSERT INTO artifacts (run_id, name, attempt, bytes, blake3, stored_as, created_at, \
               kind, step, t) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10) \
             ON CONFLICT (run_id, name) DO UPDATE SET attempt = excluded.attempt, \
               bytes = excluded.bytes, blake3 = excluded.blake3, stored_as = excluded.stored_as, \
               created_at = excluded.created_at, kind = excluded.kind, step = excluded.step, \
               t = excluded.t",
        )
        .bind(run_id)
        .bind(&artifact.name)
        .bind(i64::from(attempt))
        .bind(artifact.bytes as i64)
        .bind(&artifact.blake3)
        .bind(&artifact.stored_as)
        .bind(now)
        .bind(artifact.kind.as_str())
        .bind(artifact.step.map(|s| s as i64))
        .bind(artifact.t)
        .execute(&mut *tx)
        .await?;
        let mut dropped: Vec<String> = replaced.into_iter().collect();
        match artifact.kind {
            ArtifactKind::Checkpoint => {
                let checkpoint = CheckpointRef {
                    name: artifact.name.clone(),
                    step: artifact.step.unwrap_or(0),
                    t: artifact.t.unwrap_or(0.0),
                    bytes: artifact.bytes,
                    blake3: artifact.blake3.clone(),
                    attempt,
                };
                append_event(
                    tx,
                    run_id,
                    &CheckpointEvent::Checkpoint(checkpoint).into(),
                    now,
                )
                .await?;
                // Keep the newest few: by step, then by time of registration.
                let pruned = sqlx::query(
                    "DELETE FROM artifacts WHERE run_id = ?1 AND kind = 'checkpoint' AND name NOT IN \
                       (SELECT name FROM artifacts WHERE run_id = ?1 AND kind = 'checkpoint' \
                        ORDER BY step DESC, created_at DESC LIMIT ?2) \
                     RETURNING stored_as",
                )
                .bind(run_id)
                .bind(keep_checkpoints.max(1) as i64)
                .fetch_all(&mut *tx)
                .await?;
                for row in pruned {
                    dropped.push(row.try_get(0)?);
                }
            }
            ArtifactKind::Output => {
                append_event(
                    tx,
                    run_id,
                    &RunEvent::Artifact(ArtifactStored {
                        name: artifact.name.clone(),
                        bytes: artifact.bytes,
                        blake3: artifact.blake3.clone(),
                    })
                    .into(),
                    now,
                )
                .await?;
            }
        }
        if let Some(text) = solver_provenance.filter(|t| t.len() <= MAX_SOLVER_PROVENANCE) {
            sqlx::query(
                "UPDATE attempts SET solver_provenance = ? WHERE run_id = ? AND attempt = ?",
            )
            .bind(text)
            .bind(run_id)
            .bind(attempt)
            .execute(&mut *tx)
            .await?;
        }
        // Blobs are shared by content: only those no record names any more go.
        let mut unreferenced = Vec::new();
        for stored_as in dropped {
            let still: i64 = sqlx::query("SELECT COUNT(*) FROM artifacts WHERE stored_as = ?")
                .bind(&stored_as)
                .fetch_one(&mut *tx)
                .await?
                .try_get(0)?;
            if still == 0 && !unreferenced.contains(&stored_as) {
                unreferenced.push(stored_as);
            }
        }
        Ok(Registered {
            lease,
            unreferenced,
        })
            })
        })
        .await
    }

    /// Records what an attempt starts from: the checkpoint it resumed from (a `restored`
    /// event) and every checkpoint it passed over (a `checkpoint_skipped` event each).
    pub async fn attempt_started(
        &self,
        run_id: i64,
        token: &str,
        started: &AttemptStarted,
    ) -> Result<LeaseState> {
        let (token, started) = (token.to_owned(), started.clone());
        self.write(move |conn| {
            Box::pin(async move {
                let (token, started) = (token.as_str(), &started);
                let tx = conn;
                let now = now_ms();
                let lease = fenced(tx, run_id, token, now).await?;
                let attempt = current_attempt(tx, run_id).await?;
                let known = checkpoints_in(tx, run_id).await?;
                let find = |name: &str| {
                    known
                        .iter()
                        .find(|c| c.name == name)
                        .cloned()
                        .ok_or_else(|| {
                            StoreError::Invalid(format!("run {run_id} has no checkpoint {name:?}"))
                        })
                };
                let mut skipped = Vec::new();
                for s in &started.skipped {
                    let c = match find(&s.name) {
                        Ok(c) => c,
                        Err(e) => {
                            return Err(e);
                        }
                    };
                    skipped.push((c, s.reason.chars().take(2000).collect::<String>()));
                }
                let resumed = match started.resumed_from.as_deref().map(find).transpose() {
                    Ok(r) => r,
                    Err(e) => {
                        return Err(e);
                    }
                };
                for (c, reason) in skipped {
                    let event = CheckpointEvent::CheckpointSkipped(CheckpointSkipped {
                        name: c.name,
                        step: c.step,
                        reason,
                        attempt,
                    });
                    append_event(tx, run_id, &event.into(), now).await?;
                }
                sqlx::query(
                    "UPDATE attempts SET resumed_from = ? WHERE run_id = ? AND attempt = ?",
                )
                .bind(resumed.as_ref().map(json))
                .bind(run_id)
                .bind(i64::from(attempt))
                .execute(&mut *tx)
                .await?;
                if let Some(checkpoint) = resumed {
                    let event = CheckpointEvent::Restored(Restored {
                        attempt,
                        checkpoint,
                    });
                    append_event(tx, run_id, &event.into(), now).await?;
                }
                Ok(lease)
            })
        })
        .await
    }

    /// Ends a lease: to a terminal state, or back to the queue.
    pub async fn finish(&self, run_id: i64, token: &str, finish: Finish) -> Result<LeaseState> {
        let token = token.to_owned();
        self.write(move |conn| {
            Box::pin(async move {
                let token = token.as_str();
                let tx = conn;
                let now = now_ms();
                let lease = fenced(tx, run_id, token, now).await?;
                let attempt = current_attempt(tx, run_id).await?;
                // A run released while a cancel is pending is cancelled, not queued again.
                let finish = match finish {
                    Finish::Release | Finish::Refused(_) if lease.cancel_requested => {
                        Finish::Terminal(
                            RunState::Cancelled,
                            RunOutcome::Cancelled { by: "user".into() },
                        )
                    }
                    other => other,
                };
                let mut exit_reason = None;
                let (state, exit, reason) = match &finish {
                    Finish::Terminal(state, outcome) => {
                        sqlx::query(
                            "UPDATE runs SET state = ?, outcome = ?, cancel_requested = 0, \
                     lease_token = NULL, lease_worker = NULL, lease_expires_at = NULL, \
                     ended_at = ? WHERE id = ?",
                        )
                        .bind(state.as_str())
                        .bind(json(outcome))
                        .bind(now)
                        .bind(run_id)
                        .execute(&mut *tx)
                        .await?;
                        let (exit, reason) = match state {
                            RunState::Succeeded => ("completed", "completed"),
                            RunState::Cancelled => ("cancelled", "cancelled"),
                            _ => ("failed", "failed"),
                        };
                        (*state, exit, reason)
                    }
                    Finish::Release | Finish::Refused(_) => {
                        sqlx::query(
                    "UPDATE runs SET state = 'queued', lease_token = NULL, lease_worker = NULL, \
                     lease_expires_at = NULL WHERE id = ?",
                )
                .bind(run_id)
                .execute(&mut *tx)
                .await?;
                        if let Finish::Refused(why) = &finish {
                            exit_reason = Some(why.clone());
                            (RunState::Queued, "refused", "refused")
                        } else {
                            (RunState::Queued, "released", "released")
                        }
                    }
                };
                end_attempt(tx, run_id, attempt, exit, now).await?;
                if let Some(why) = exit_reason {
                    sqlx::query(
                        "UPDATE attempts SET exit_reason = ? WHERE run_id = ? AND attempt = ?",
                    )
                    .bind(why)
                    .bind(run_id)
                    .bind(i64::from(attempt))
                    .execute(&mut *tx)
                    .await?;
                }
                append_state(
                    tx,
                    run_id,
                    Some(RunState::Running),
                    state,
                    reason,
                    attempt,
                    now,
                )
                .await?;
                if let Finish::Terminal(state, outcome) = finish {
                    append_end(tx, run_id, state, outcome, now).await?;
                }
                Ok(LeaseState {
                    state,
                    cancel_requested: false,
                    lease_expires_at: None,
                })
            })
        })
        .await
    }

    /// Returns every run whose lease has expired to the queue (or fails it after
    /// [`MAX_LOST_LEASES`], or cancels it when a cancel was pending).
    pub async fn reap(&self) -> Result<Reaped> {
        self.write(move |conn| {
            Box::pin(async move {
                let tx = conn;
                let now = now_ms();
                let rows = sqlx::query(
                    "SELECT id, attempt, lost_leases, cancel_requested FROM runs \
             WHERE state = 'running' AND lease_expires_at <= ?",
                )
                .bind(now)
                .fetch_all(&mut *tx)
                .await?;
                let mut reaped = Reaped::default();
                for row in rows {
                    let id: i64 = row.try_get("id")?;
                    let attempt = row.try_get::<i64, _>("attempt")? as u32;
                    let lost = row.try_get::<i64, _>("lost_leases")? as u32 + 1;
                    let cancel = row.try_get::<i64, _>("cancel_requested")? != 0;
                    reaped.runs.push(id);
                    end_attempt(tx, id, attempt, "lease_expired", now).await?;
                    let terminal = if cancel {
                        reaped.cancelled += 1;
                        Some((
                            RunState::Cancelled,
                            // The cancel was the user's; the reaper only ends the
                            // attempt of the worker that never stopped (`lease_expired`).
                            RunOutcome::Cancelled { by: "user".into() },
                        ))
                    } else if lost >= MAX_LOST_LEASES {
                        reaped.failed += 1;
                        Some((
                            RunState::Failed,
                            RunOutcome::LeaseLostTooOften { lost_leases: lost },
                        ))
                    } else {
                        reaped.requeued += 1;
                        None
                    };
                    match terminal {
                        Some((state, outcome)) => {
                            sqlx::query(
                                "UPDATE runs SET state = ?, outcome = ?, lost_leases = ?, \
                         cancel_requested = 0, lease_token = NULL, lease_worker = NULL, \
                         lease_expires_at = NULL, ended_at = ? WHERE id = ?",
                            )
                            .bind(state.as_str())
                            .bind(json(&outcome))
                            .bind(i64::from(lost))
                            .bind(now)
                            .bind(id)
                            .execute(&mut *tx)
                            .await?;
                            append_state(
                                tx,
                                id,
                                Some(RunState::Running),
                                state,
                                "lease_expired",
                                attempt,
                                now,
                            )
                            .await?;
                            append_end(tx, id, state, outcome, now).await?;
                        }
                        None => {
                            sqlx::query(
                        "UPDATE runs SET state = 'queued', lost_leases = ?, lease_token = NULL, \
                         lease_worker = NULL, lease_expires_at = NULL WHERE id = ?",
                    )
                    .bind(i64::from(lost))
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                            append_state(
                                tx,
                                id,
                                Some(RunState::Running),
                                RunState::Queued,
                                "lease_expired",
                                attempt,
                                now,
                            )
                            .await?;
                        }
                    }
                }
                Ok(reaped)
            })
        })
        .await
    }

    /// The earliest lease expiry of a running run (ms), for the reaper's next wake-up.
    pub async fn next_expiry(&self) -> Result<Option<i64>> {
        let row = sqlx::query("SELECT MIN(lease_expires_at) FROM runs WHERE state = 'running'")
            .fetch_one(&self.reader)
            .await?;
        Ok(row.try_get(0)?)
    }

    // -----------------------------------------------------------------------------------------
    // Events and artifacts

    /// Up to `limit` events of a run after `after_seq`, in order.
    pub async fn events_after(
        &self,
        run_id: i64,
        after_seq: i64,
        limit: u32,
    ) -> Result<Vec<StoredEvent>> {
        let rows = sqlx::query(
            "SELECT seq, kind, data FROM run_events WHERE run_id = ? AND seq > ? \
             ORDER BY seq LIMIT ?",
        )
        .bind(run_id)
        .bind(after_seq)
        .bind(i64::from(limit))
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(stored_event).collect()
    }

    /// The newest event of a run's log (none before it was submitted).
    pub async fn last_event(&self, run_id: i64) -> Result<Option<StoredEvent>> {
        let row = sqlx::query(
            "SELECT seq, kind, data FROM run_events WHERE run_id = ? ORDER BY seq DESC LIMIT 1",
        )
        .bind(run_id)
        .fetch_optional(&self.reader)
        .await?;
        row.as_ref().map(stored_event).transpose()
    }

    /// The artifacts of a run, by name.
    pub async fn artifacts(&self, run_id: i64) -> Result<Vec<ArtifactRow>> {
        let rows = sqlx::query(
            "SELECT name, attempt, bytes, blake3, stored_as, kind, step, t FROM artifacts \
             WHERE run_id = ? ORDER BY name",
        )
        .bind(run_id)
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|row| {
                let kind: String = row.try_get("kind")?;
                Ok(ArtifactRow {
                    name: row.try_get("name")?,
                    kind: ArtifactKind::parse(&kind)
                        .ok_or_else(|| StoreError::Corrupt(format!("artifact kind {kind:?}")))?,
                    step: row.try_get::<Option<i64>, _>("step")?.map(|s| s as u64),
                    t: row.try_get("t")?,
                    attempt: row.try_get::<i64, _>("attempt")? as u32,
                    bytes: row.try_get::<i64, _>("bytes")? as u64,
                    blake3: row.try_get("blake3")?,
                    stored_as: row.try_get("stored_as")?,
                })
            })
            .collect()
    }

    /// Number of runs in each state.
    pub async fn count_by_state(&self) -> Result<Vec<(RunState, i64)>> {
        let rows = sqlx::query("SELECT state, COUNT(*) FROM runs GROUP BY state")
            .fetch_all(&self.reader)
            .await?;
        let mut counts: Vec<(RunState, i64)> = RunState::ALL.iter().map(|s| (*s, 0)).collect();
        for row in rows {
            let state: String = row.try_get(0)?;
            if let Some(entry) = counts.iter_mut().find(|(s, _)| s.as_str() == state) {
                entry.1 = row.try_get(1)?;
            }
        }
        Ok(counts)
    }
}

/// A [`NewRun`] the writer task can own.
#[derive(Debug)]
struct OwnedNewRun {
    owner: String,
    name: Option<String>,
    case_json: String,
    case_hash: String,
    request_hash: String,
    idempotency_key: Option<String>,
    memory_bytes: Option<i64>,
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

async fn submit_in(conn: &mut SqliteConnection, new: &OwnedNewRun) -> Result<(RunRow, bool)> {
    let tx = conn;

    if let Some(key) = new.idempotency_key.as_deref() {
        let existing = sqlx::query(
            "SELECT id, request_hash FROM runs WHERE owner = ? AND idempotency_key = ?",
        )
        .bind(&new.owner)
        .bind(key)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(row) = existing {
            let id: i64 = row.try_get("id")?;
            let hash: String = row.try_get("request_hash")?;
            if hash != new.request_hash {
                return Err(StoreError::IdempotencyMismatch);
            }
            let run = run_in(tx, id).await?.ok_or(StoreError::NotFound)?;
            return Ok((run, false));
        }
    }
    let now = now_ms();
    let row = sqlx::query(&format!(
        "INSERT INTO runs (owner, name, state, case_json, case_hash, created_at, \
         idempotency_key, request_hash, memory_bytes) VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?) \
         RETURNING {RUN_COLUMNS}"
    ))
    .bind(&new.owner)
    .bind(&new.name)
    .bind(&new.case_json)
    .bind(&new.case_hash)
    .bind(now)
    .bind(&new.idempotency_key)
    .bind(&new.request_hash)
    .bind(new.memory_bytes)
    .fetch_one(&mut *tx)
    .await?;
    let run = run_from_row(&row)?;
    append_state(tx, run.id, None, RunState::Queued, "submitted", 0, now).await?;
    Ok((run, true))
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

/// Puts a cancelled or failed run back in the queue inside the writer's transaction, to
/// continue from its newest checkpoint as a new attempt (409 for another state). Without a
/// checkpoint, as `without` says: 409, or from t = 0 as the same run.
async fn requeue_in(
    tx: &mut SqliteConnection,
    id: i64,
    without: WithoutCheckpoint<'_>,
) -> Result<()> {
    let row = sqlx::query("SELECT state, attempt FROM runs WHERE id = ?")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or(StoreError::NotFound)?;
    let state: String = row.try_get("state")?;
    let state =
        RunState::parse(&state).ok_or_else(|| StoreError::Corrupt(format!("state {state}")))?;
    let attempt = row.try_get::<i64, _>("attempt")? as u32;
    if !matches!(state, RunState::Cancelled | RunState::Failed) {
        return Err(StoreError::Conflict {
            kind: "not-resumable",
            detail: format!(
                "run {id} is {}: only a cancelled or failed run can be resumed",
                state.as_str()
            ),
        });
    }
    let checkpoints = checkpoints_in(tx, id).await?;
    let from = match (checkpoints.first(), without) {
        (Some(newest), _) => format!("newest checkpoint: {}, step {}", newest.name, newest.step),
        (None, WithoutCheckpoint::Start(_) | WithoutCheckpoint::SweepStart(_)) => {
            "no checkpoint: from the start".to_string()
        }
        (None, WithoutCheckpoint::Refuse) => {
            return Err(StoreError::Conflict {
                kind: "no-checkpoint",
                detail: format!("run {id} has no checkpoint to resume from: submit its case again"),
            });
        }
    };
    let now = now_ms();
    sqlx::query(
        "UPDATE runs SET state = 'queued', outcome = NULL, ended_at = NULL, \
 cancel_requested = 0, lost_leases = 0 WHERE id = ?",
    )
    .bind(id)
    .execute(&mut *tx)
    .await?;
    let reason = match without {
        WithoutCheckpoint::Refuse => format!("resumed ({from})"),
        WithoutCheckpoint::Start(verb) => format!("{verb} ({from})"),
        WithoutCheckpoint::SweepStart(verb) => format!("{verb} with its sweep ({from})"),
    };
    append_state(tx, id, Some(state), RunState::Queued, &reason, attempt, now).await?;
    Ok(())
}

/// A cancel request inside the writer's transaction: a queued run is cancelled at once, a
/// running one is flagged (once), a terminal one is left as it is. Whether it changed the run.
async fn cancel_in(tx: &mut SqliteConnection, id: i64) -> Result<bool> {
    let row = sqlx::query("SELECT state, cancel_requested, attempt FROM runs WHERE id = ?")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or(StoreError::NotFound)?;
    let state: String = row.try_get("state")?;
    let requested = row.try_get::<i64, _>("cancel_requested")? != 0;
    let attempt = row.try_get::<i64, _>("attempt")? as u32;
    let now = now_ms();
    match RunState::parse(&state) {
        Some(RunState::Queued) => {
            let outcome = RunOutcome::Cancelled { by: "user".into() };
            sqlx::query(
                "UPDATE runs SET state = 'cancelled', cancel_requested = 0, outcome = ?, \
         ended_at = ? WHERE id = ?",
            )
            .bind(json(&outcome))
            .bind(now)
            .bind(id)
            .execute(&mut *tx)
            .await?;
            append_state(
                tx,
                id,
                Some(RunState::Queued),
                RunState::Cancelled,
                "cancelled",
                attempt,
                now,
            )
            .await?;
            append_end(tx, id, RunState::Cancelled, outcome, now).await?;
        }
        Some(RunState::Running) if !requested => {
            sqlx::query("UPDATE runs SET cancel_requested = 1 WHERE id = ?")
                .bind(id)
                .execute(&mut *tx)
                .await?;
            append_event(
                tx,
                id,
                &RunEvent::CancelRequested(CancelRequested { at: rfc3339(now) }).into(),
                now,
            )
            .await?;
        }
        _ => return Ok(false),
    }
    Ok(true)
}

/// One run, read on `conn` (inside the writer's transaction: it sees the batch's writes).
async fn run_in(conn: &mut SqliteConnection, id: i64) -> Result<Option<RunRow>> {
    let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = ?"))
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
    row.as_ref().map(run_from_row).transpose()
}

/// Why a fenced write found no live lease: the run is there (stale lease) or not.
async fn stale_or_missing_in(conn: &mut SqliteConnection, run_id: i64) -> StoreError {
    match sqlx::query("SELECT 1 FROM runs WHERE id = ?")
        .bind(run_id)
        .fetch_optional(&mut *conn)
        .await
    {
        Ok(Some(_)) => StoreError::StaleLease { run_id },
        Ok(None) => StoreError::NotFound,
        Err(e) => e.into(),
    }
}

fn json<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).expect("serialises")
}

fn parse_json<T: serde::de::DeserializeOwned>(text: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(e.to_string()))
}

async fn checkpoints_in(tx: &mut SqliteConnection, run_id: i64) -> Result<Vec<CheckpointRef>> {
    checkpoint_rows(tx, run_id).await
}

async fn checkpoint_rows(
    conn: &mut sqlx::SqliteConnection,
    run_id: i64,
) -> Result<Vec<CheckpointRef>> {
    let rows = sqlx::query(
        "SELECT name, step, t, bytes, blake3, attempt FROM artifacts \
         WHERE run_id = ? AND kind = 'checkpoint' ORDER BY step DESC, created_at DESC",
    )
    .bind(run_id)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(CheckpointRef {
                name: row.try_get("name")?,
                step: row.try_get::<Option<i64>, _>("step")?.unwrap_or(0) as u64,
                t: row.try_get::<Option<f64>, _>("t")?.unwrap_or(0.0),
                bytes: row.try_get::<i64, _>("bytes")? as u64,
                blake3: row.try_get("blake3")?,
                attempt: row.try_get::<i64, _>("attempt")? as u32,
            })
        })
        .collect()
}

/// The `role` column of a `tokens` row.
fn role_of(row: &SqliteRow) -> Result<Role> {
    let role: String = row.try_get("role")?;
    Role::parse(&role).ok_or_else(|| StoreError::Corrupt(format!("role {role:?}")))
}

/// A `run_events` row (`seq`, `kind`, `data`) as a [`StoredEvent`].
fn stored_event(row: &SqliteRow) -> Result<StoredEvent> {
    let kind: String = row.try_get("kind")?;
    let data: String = row.try_get("data")?;
    Ok(StoredEvent {
        seq: row.try_get("seq")?,
        event: LogEvent::from_parts(&kind, &data)
            .map_err(|e| StoreError::Corrupt(format!("event {kind}: {e}")))?,
    })
}

/// The live lease named by `token`, or the stale-lease / not-found error of a write made
/// without one (every worker write starts here).
async fn fenced(
    tx: &mut SqliteConnection,
    run_id: i64,
    token: &str,
    now: i64,
) -> Result<LeaseState> {
    match fence(tx, run_id, token, now).await? {
        Some(lease) => Ok(lease),
        None => Err(stale_or_missing_in(tx, run_id).await),
    }
}

/// The run's current attempt number.
async fn current_attempt(tx: &mut SqliteConnection, run_id: i64) -> Result<u32> {
    let attempt: i64 = sqlx::query("SELECT attempt FROM runs WHERE id = ?")
        .bind(run_id)
        .fetch_one(&mut *tx)
        .await?
        .try_get(0)?;
    Ok(attempt as u32)
}

/// The live lease named by `token`, read inside a write transaction.
async fn fence(
    tx: &mut SqliteConnection,
    run_id: i64,
    token: &str,
    now: i64,
) -> Result<Option<LeaseState>> {
    let row = sqlx::query(
        "SELECT cancel_requested, lease_expires_at FROM runs \
         WHERE id = ? AND lease_token = ? AND state = 'running' AND lease_expires_at > ?",
    )
    .bind(run_id)
    .bind(token)
    .bind(now)
    .fetch_optional(&mut *tx)
    .await?;
    row.map(|row| {
        Ok(LeaseState {
            state: RunState::Running,
            cancel_requested: row.try_get::<i64, _>(0)? != 0,
            lease_expires_at: row.try_get(1)?,
        })
    })
    .transpose()
}

async fn end_attempt(
    tx: &mut SqliteConnection,
    run_id: i64,
    attempt: u32,
    exit: &str,
    now: i64,
) -> Result<()> {
    sqlx::query("UPDATE attempts SET ended_at = ?, exit = ? WHERE run_id = ? AND attempt = ?")
        .bind(now)
        .bind(exit)
        .bind(run_id)
        .bind(i64::from(attempt))
        .execute(&mut *tx)
        .await?;
    Ok(())
}

async fn append_event(
    tx: &mut SqliteConnection,
    run_id: i64,
    event: &LogEvent,
    now: i64,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO run_events (run_id, seq, kind, data, created_at) VALUES \
         (?1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM run_events WHERE run_id = ?1), ?2, ?3, ?4)",
    )
    .bind(run_id)
    .bind(event.kind())
    .bind(event.data_json())
    .bind(now)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

async fn append_state(
    tx: &mut SqliteConnection,
    run_id: i64,
    from: Option<RunState>,
    to: RunState,
    reason: &str,
    attempt: u32,
    now: i64,
) -> Result<()> {
    let event = RunEvent::State(StateChange {
        from,
        to,
        reason: reason.into(),
        attempt,
        at: rfc3339(now),
    });
    append_event(tx, run_id, &event.into(), now).await
}

async fn append_end(
    tx: &mut SqliteConnection,
    run_id: i64,
    state: RunState,
    outcome: RunOutcome,
    now: i64,
) -> Result<()> {
    append_event(
        tx,
        run_id,
        &RunEvent::End(RunEnded { state, outcome }).into(),
        now,
    )
    .await
}
