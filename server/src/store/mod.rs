//! The store: the one source of truth, behind one type ([`Store`]) over two backends.
//!
//! - **SQLite** (the embedded default, `DATA/shearflow.db`; [`Store::open`]): every connection
//!   gets its pragmas from `SqliteConnectOptions` (WAL, `foreign_keys`, `busy_timeout`,
//!   `synchronous = FULL`: an acknowledged submission survives a power loss). Writes go
//!   through one writer connection, owned by the group-commit task ([`crate::group_commit`]):
//!   the writes of concurrent requests run one after the other inside one `BEGIN IMMEDIATE`
//!   transaction with one `COMMIT` (one WAL fsync) per batch, and each request is answered
//!   only after its batch has committed. So writes are serialised inside the process, and a
//!   second process (the CLI's `token create`) waits on `busy_timeout`.
//! - **PostgreSQL** (`--database postgres://…`; [`Store::open_url`]): each write is a
//!   transaction of its own on a pooled connection (PostgreSQL's own group commit merges
//!   their WAL flushes), and several servers may share one database. What SQLite gets from
//!   its single writer, PostgreSQL gets from row locks: the claim takes its run with
//!   `FOR UPDATE SKIP LOCKED` inside the one `UPDATE … RETURNING`, and every read-then-write
//!   (the fence of a worker write, a cancel, a resume, the reaper) reads the run
//!   `FOR UPDATE` first, so two servers never both change one run from the same state. A
//!   write that appends to a run's event log holds that run's row lock, so the log's
//!   per-run sequence numbers are dense and never collide. Events and queued runs are
//!   announced with `NOTIFY` (delivered at commit) to every server's listener
//!   ([`Store::listen`]), which wakes its event streams and lease long-polls.
//!
//! The SQL lives in `store/sql/`, one file per aggregate (queue and leases with their
//! fencing, events, artifacts and checkpoints, tokens, the worker registry, sweeps), written
//! once in the dialect both databases share (`$N` placeholders, `ON CONFLICT`, `RETURNING`,
//! `FILTER`, integer milliseconds for time, `BIGINT` in PostgreSQL where SQLite has
//! `INTEGER`) and compiled once per backend (`store/sqlite.rs` and `store/postgres.rs`
//! include the same files, each with its own connection types and the few clauses where the
//! dialects differ: the row locks and `NOTIFY`). The methods of [`Store`] (in this module's
//! aggregate files `queue.rs`, `events.rs`, `artifacts.rs`, `tokens.rs`, `workers.rs`,
//! `sweeps.rs`) pick the backend and run the same function on it.
//!
//! In both, a write refuses (stale lease, conflict, ...) before it changes anything, and
//! every worker write is fenced: it names the lease token and changes nothing unless that
//! lease is the run's live one.

use std::path::Path;
use std::sync::Arc;

use serde::Serialize;

pub use crate::group_commit::WriteBatches;
pub use artifacts::{ArtifactRow, AttemptRecord, Registered};
pub use events::StoredEvent;
pub use queue::{
    Claim, Finish, LeaseState, MAX_LOST_LEASES, MAX_STORAGE_ERROR, NewRun, Reaped, RunFilter,
    RunRow, StorageWait,
};
pub use sweeps::{NewMember, NewSweep, SweepMemberRow, SweepRequeue, SweepRow};
pub use tokens::{Principal, Role, TokenRow};
pub use workers::{LiveCapacity, WORKER_RETENTION, WorkerCounts, WorkerRow, WorkerSeen};

mod artifacts;
mod events;
mod postgres;
mod queue;
mod sqlite;
mod sweeps;
mod tokens;
mod workers;

pub(crate) use queue::{OwnedNewRun, WithoutCheckpoint};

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
    /// The database's disk is full (SQLite's `SQLITE_FULL`, PostgreSQL's `53100`, or
    /// `ENOSPC`): nothing of the write was stored, and it may succeed once there is space
    /// (507).
    #[error("the database's disk is full: {0}")]
    Full(String),
    /// The writer task is gone (the store was closed).
    #[error("the store's writer has stopped")]
    WriterStopped,
    /// The database URL names no backend this store has, or asks this backend for what only
    /// the other has (e.g. a SQLite pragma of a PostgreSQL store).
    #[error("{0}")]
    Unsupported(String),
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

    /// Whether this failure is the database's disk being full.
    pub(crate) fn is_disk_full(&self) -> bool {
        match self {
            StoreError::Full(_) => true,
            StoreError::Sqlx(e) => is_disk_full(e),
            _ => false,
        }
    }
}

/// Whether a database error means that its disk is full: SQLite's `SQLITE_FULL` (primary
/// result code 13, also in the low byte of an extended code), PostgreSQL's SQLSTATE `53100`
/// (`disk_full`), or an I/O error of kind `StorageFull`.
pub(crate) fn is_disk_full(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => d
            .code()
            .is_some_and(|c| c == "53100" || c.parse::<i32>().ok().is_some_and(|c| c & 0xff == 13)),
        sqlx::Error::Io(io) => io.kind() == std::io::ErrorKind::StorageFull,
        _ => false,
    }
}

type Result<T, E = StoreError> = std::result::Result<T, E>;

/// The store.
#[derive(Debug, Clone)]
pub struct Store {
    backend: Backend,
}

/// The two implementations of the store.
#[derive(Debug, Clone)]
enum Backend {
    /// One SQLite file, group-committed.
    Sqlite(sqlite::SqliteBackend),
    /// A PostgreSQL database, shared by any number of servers.
    Postgres(postgres::PostgresBackend),
}

/// Runs `$body` inside a write transaction of the store's backend and answers once it has
/// committed: `$tx` is the transaction's connection and `$sql` the backend's SQL modules
/// (`store/sql/`), so the same body runs on either. The body must refuse before it writes
/// anything ([`StoreError::is_refusal`]).
macro_rules! write_tx {
    ($store:expr, |$tx:ident, $sql:ident| $body:expr) => {
        match &$store.backend {
            $crate::store::Backend::Sqlite(db) => {
                db.write(move |$tx| {
                    ::std::boxed::Box::pin(async move {
                        use $crate::store::sqlite as $sql;
                        $body
                    })
                })
                .await
            }
            $crate::store::Backend::Postgres(db) => {
                db.write(move |$tx| {
                    ::std::boxed::Box::pin(async move {
                        use $crate::store::postgres as $sql;
                        $body
                    })
                })
                .await
            }
        }
    };
}

/// Runs `$body` with `$pool` the backend's pool for reads and `$sql` its SQL modules.
macro_rules! read {
    ($store:expr, |$pool:ident, $sql:ident| $body:expr) => {
        match &$store.backend {
            $crate::store::Backend::Sqlite(db) => {
                let $pool = db.reader();
                use $crate::store::sqlite as $sql;
                $body
            }
            $crate::store::Backend::Postgres(db) => {
                let $pool = db.pool();
                use $crate::store::postgres as $sql;
                $body
            }
        }
    };
}

pub(crate) use {read, write_tx};

impl Store {
    /// Opens (creating if needed) the SQLite database at `path`, applies the migrations and
    /// starts the writer task (so this needs a Tokio runtime).
    pub async fn open(path: &Path) -> Result<Self> {
        Ok(Self {
            backend: Backend::Sqlite(sqlite::SqliteBackend::open(path).await?),
        })
    }

    /// Opens the database `url` names: `postgres://…` or `postgresql://…` (the PostgreSQL
    /// database must exist; its migrations, `migrations/postgres/`, are applied under
    /// PostgreSQL's advisory lock, so servers starting together migrate once), or
    /// `sqlite://PATH` (as [`Store::open`]).
    pub async fn open_url(url: &str) -> Result<Self> {
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Self {
                backend: Backend::Postgres(postgres::PostgresBackend::open(url).await?),
            })
        } else if let Some(path) = url.strip_prefix("sqlite://") {
            Self::open(Path::new(path)).await
        } else {
            Err(StoreError::Unsupported(format!(
                "database {:?}: expected postgres://…, postgresql://… or sqlite://PATH",
                redact(url)
            )))
        }
    }

    /// Which backend this store is: `"sqlite"` or `"postgres"`.
    pub fn backend_name(&self) -> &'static str {
        match &self.backend {
            Backend::Sqlite(_) => "sqlite",
            Backend::Postgres(_) => "postgres",
        }
    }

    /// What group commit has done so far: batches (transactions) and the writes in them
    /// (SQLite; a PostgreSQL store commits each write on its own and counts nothing here).
    pub fn write_batches(&self) -> WriteBatches {
        match &self.backend {
            Backend::Sqlite(db) => db.batches(),
            Backend::Postgres(_) => WriteBatches::default(),
        }
    }

    /// Closes the pools (writes after this fail) and stops the listener.
    pub async fn close(&self) {
        match &self.backend {
            Backend::Sqlite(db) => db.close().await,
            Backend::Postgres(db) => db.close().await,
        }
    }

    /// A SQLite pragma's value as a connection of the writer pool sees it (for tests);
    /// [`StoreError::Unsupported`] on PostgreSQL.
    pub async fn pragma(&self, name: &str) -> Result<String> {
        match &self.backend {
            Backend::Sqlite(db) => db.pragma(name).await,
            Backend::Postgres(_) => Err(StoreError::Unsupported(
                "a pragma is SQLite's; this store is PostgreSQL".into(),
            )),
        }
    }

    /// Whether the database answers.
    pub async fn ping(&self) -> Result<()> {
        match &self.backend {
            Backend::Sqlite(db) => {
                sqlx::query("SELECT 1").execute(db.reader()).await?;
            }
            Backend::Postgres(db) => {
                sqlx::query("SELECT 1").execute(db.pool()).await?;
            }
        }
        Ok(())
    }

    /// Follows the changes other servers make to a shared database: `on_event(run_id)` when
    /// a run's event log grew, `on_queued()` when a run became queued, and `on_lost()` when
    /// notifications may have been missed (the listener's connection dropped and came back),
    /// so that followers re-read what they follow. `None` for SQLite, whose only writer is
    /// this process (its routes wake their followers themselves).
    pub(crate) fn listen(&self, sink: ChangeSink) -> Option<tokio::task::JoinHandle<()>> {
        match &self.backend {
            Backend::Sqlite(_) => None,
            Backend::Postgres(db) => Some(db.listen(sink)),
        }
    }
}

/// Where [`Store::listen`] delivers the changes it hears of.
#[derive(Clone)]
pub(crate) struct ChangeSink {
    /// A run's event log grew.
    pub(crate) on_event: Arc<dyn Fn(i64) + Send + Sync>,
    /// A run became queued.
    pub(crate) on_queued: Arc<dyn Fn() + Send + Sync>,
    /// Changes may have been missed: everything followed is to be read again.
    pub(crate) on_lost: Arc<dyn Fn() + Send + Sync>,
}

impl std::fmt::Debug for ChangeSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ChangeSink")
    }
}

/// `url` without a password (for messages).
pub(crate) fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_owned();
    };
    let (authority, path) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    match authority.rsplit_once('@') {
        Some((user, host)) => {
            let user = user.split(':').next().unwrap_or("");
            format!("{scheme}://{user}:***@{host}{path}")
        }
        None => url.to_owned(),
    }
}

pub(crate) fn json<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).expect("serialises")
}

pub(crate) fn parse_json<T: serde::de::DeserializeOwned>(text: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_url_is_shown_without_its_password() {
        assert_eq!(
            redact("postgres://me:secret@db:5432/x?sslmode=require"),
            "postgres://me:***@db:5432/x?sslmode=require"
        );
        assert_eq!(
            redact("postgresql:///x?host=/tmp/s"),
            "postgresql:///x?host=/tmp/s"
        );
        assert_eq!(redact("nonsense"), "nonsense");
    }

    #[test]
    fn disk_full_is_recognised_in_both_dialects() {
        let io = sqlx::Error::Io(std::io::Error::from(std::io::ErrorKind::StorageFull));
        assert!(is_disk_full(&io));
        assert!(!is_disk_full(&sqlx::Error::RowNotFound));
    }
}
