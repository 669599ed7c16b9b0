//! The SQLite backend: one file, its pragmas on every connection, one writer connection owned
//! by the group-commit task, a pool of readers. The SQL of `store/sql/` is compiled here
//! against SQLite's types; the clauses where the dialects differ are the constants and
//! functions below (SQLite has no row locks: its single writer serialises every write).
//!
//! Each `store/sql/` file is a module here and in the other backend's file, on purpose: the same
//! SQL compiled against each driver's types (hence `clippy::duplicate_mod` is allowed).

#![allow(clippy::duplicate_mod)]

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use futures_util::future::BoxFuture;
use sqlx::Row;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use super::{Result, StoreError};
use crate::group_commit::{WriteBatches, Writer};

/// The database of this backend.
pub(crate) type Conn = sqlx::SqliteConnection;
/// A row of it.
pub(crate) type DbRow = sqlx::sqlite::SqliteRow;
/// Its pool.
pub(crate) type Pool = SqlitePool;

/// A row lock taken by a read that a write of the same transaction depends on: none here,
/// the writer connection holds the database's one write lock (`BEGIN IMMEDIATE`).
pub(crate) const FOR_UPDATE: &str = "";
/// The same for the claim, skipping rows other transactions hold: none here.
pub(crate) const FOR_UPDATE_SKIP_LOCKED: &str = "";
/// The prefix that makes a statement print its query plan (the store's plan tests).
#[cfg(test)]
pub(crate) const EXPLAIN: &str = "EXPLAIN QUERY PLAN ";

/// Reader connections of the pool.
const READERS: u32 = 4;
/// The writer connection's page cache, `PRAGMA cache_size` (negative: KiB): SQLite's default,
/// 2 000 KiB, stated. The index and table pages every write walks stay in it.
const WRITER_CACHE_KIB: i64 = -2000;
/// Each reader's page cache. A reader's cache is emptied whenever another connection has
/// committed since its last read (WAL mode), i.e. at almost every read while runs go on, so a
/// large one buys little; but each filled up to SQLite's default of 2 000 KiB, one scan at a
/// time, and held it: the soak's slope (docs/reliability.md). With 256 KiB the server's SQLite
/// memory is bounded by 2 000 + 4 × 256 KiB of pages.
const READER_CACHE_KIB: i64 = -256;

/// Announces that run `run_id`'s log grew (and, with `queued`, that it is queued now) to
/// other servers: there are none on a SQLite file, and this process wakes its own followers.
pub(crate) async fn notify(_tx: &mut Conn, _run_id: i64, _queued: bool) -> Result<()> {
    Ok(())
}

#[path = "sql/artifacts.rs"]
pub(crate) mod artifacts;
#[path = "sql/events.rs"]
pub(crate) mod events;
#[path = "sql/queue.rs"]
pub(crate) mod queue;
#[path = "sql/sweeps.rs"]
pub(crate) mod sweeps;
#[path = "sql/tokens.rs"]
pub(crate) mod tokens;
#[path = "sql/workers.rs"]
pub(crate) mod workers;

/// A SQLite store's connections.
#[derive(Debug, Clone)]
pub(crate) struct SqliteBackend {
    /// The group-commit task every write goes through.
    writer: Writer,
    /// The writer's pool of one connection (the task takes it per batch).
    writer_pool: SqlitePool,
    reader: SqlitePool,
}

impl SqliteBackend {
    /// Opens (creating if needed) the database at `path`, applies the migrations and starts
    /// the writer task.
    pub(crate) async fn open(path: &Path) -> Result<Self> {
        let options = SqliteConnectOptions::from_str("sqlite://")?
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(
                options
                    .clone()
                    .pragma("cache_size", WRITER_CACHE_KIB.to_string()),
            )
            .await?;
        sqlx::migrate!("../migrations").run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(READERS)
            .connect_with(options.pragma("cache_size", READER_CACHE_KIB.to_string()))
            .await?;
        Ok(Self {
            writer: Writer::start(writer.clone()),
            writer_pool: writer,
            reader,
        })
    }

    /// Runs `f` on the writer connection in the next batch; answers once it has committed.
    pub(crate) async fn write<T, F>(&self, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut Conn) -> BoxFuture<'c, Result<T>> + Send + 'static,
    {
        self.writer.write(f).await
    }

    /// The pool reads go to.
    pub(crate) fn reader(&self) -> &SqlitePool {
        &self.reader
    }

    /// The writer's pool: a read there waits for the batch in progress, so it sees every
    /// write acknowledged before it (the blob store's check before it removes a blob).
    pub(crate) fn writer_pool(&self) -> &SqlitePool {
        &self.writer_pool
    }

    /// The group-commit counters.
    pub(crate) fn batches(&self) -> WriteBatches {
        self.writer.batches()
    }

    /// Closes both pools.
    pub(crate) async fn close(&self) {
        self.writer_pool.close().await;
        self.reader.close().await;
    }

    /// A pragma's value as a connection of the writer pool sees it.
    pub(crate) async fn pragma(&self, name: &str) -> Result<String> {
        let row = sqlx::query(&format!("PRAGMA {name}"))
            .fetch_one(&self.writer_pool)
            .await?;
        let value: sqlx::sqlite::SqliteValueRef<'_> = row.try_get_raw(0)?;
        use sqlx::{TypeInfo, ValueRef};
        if value.type_info().name() == "TEXT" {
            Ok(row.try_get::<String, _>(0)?)
        } else {
            Ok(row
                .try_get::<i64, _>(0)
                .map_err(StoreError::from)?
                .to_string())
        }
    }
}

#[cfg(test)]
mod tests {
    use shearflow_protocol::RunState;

    use super::*;
    use crate::store::RunFilter;

    /// A fresh database in a temporary directory (kept alive by the returned guard).
    async fn fresh() -> (tempfile::TempDir, SqliteBackend) {
        let dir = tempfile::tempdir().unwrap();
        let db = SqliteBackend::open(&dir.path().join("test.db"))
            .await
            .unwrap();
        (dir, db)
    }

    /// Each reader connection's page cache is the small one, the writer's SQLite's default,
    /// both stated (a reader's once grew to 2 000 KiB and stayed: the soak's slope).
    #[tokio::test]
    async fn the_page_caches_are_bounded_as_stated() {
        let (_dir, db) = fresh().await;
        assert_eq!(
            db.pragma("cache_size").await.unwrap(),
            WRITER_CACHE_KIB.to_string()
        );
        // every reader of the pool, each on a connection of its own
        let mut held = Vec::new();
        for _ in 0..READERS {
            let mut conn = db.reader().acquire().await.unwrap();
            let size: i64 = sqlx::query_scalar("PRAGMA cache_size")
                .fetch_one(&mut *conn)
                .await
                .unwrap();
            assert_eq!(size, READER_CACHE_KIB);
            held.push(conn);
        }
        drop(held);
        db.close().await;
    }

    /// A run list filtered by state or owner is answered from an index on it, never by a
    /// scan of every run; without either, from the newest run down (the id order, no sort):
    /// the one statement for every combination that this replaced (`$2 IS NULL OR state =
    /// $2`) scanned every run ever stored for a page of the queued ones.
    #[tokio::test]
    async fn a_run_list_by_state_or_owner_searches_an_index() {
        let (_dir, db) = fresh().await;
        for bits in 0u32..32 {
            let on = |b: u32| bits & (1 << b) != 0;
            let filter = RunFilter {
                owner: on(0).then(|| "alice".to_string()),
                state: on(1).then_some(RunState::Queued),
                created_after: on(2).then_some(1),
                created_before: on(3).then_some(2),
                before_id: on(4).then_some(3),
                limit: 100,
            };
            let plan = queue::list_plan(db.reader(), &filter).await.unwrap();
            let text = plan.join(" | ");
            if filter.state.is_some() || filter.owner.is_some() {
                let indexed = ["runs_state", "runs_owner", "runs_queue"]
                    .iter()
                    .any(|i| text.contains(&format!("SEARCH runs USING INDEX {i}")));
                assert!(
                    indexed && !text.contains("SCAN runs"),
                    "{filter:?}: not from the state's or the owner's index: {text}"
                );
            } else {
                assert!(!text.contains("TEMP B-TREE"), "{filter:?}: sorts: {text}");
            }
        }
        db.close().await;
    }
}
