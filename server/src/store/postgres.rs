//! The PostgreSQL backend: a pool of connections, one transaction per write, row locks where
//! a write depends on what it read, and `LISTEN`/`NOTIFY` so that every server sharing the
//! database hears of the events and queued runs the others write. The SQL of `store/sql/` is
//! compiled here against PostgreSQL's types.
//!
//! Each `store/sql/` file is a module here and in the other backend's file, on purpose: the same
//! SQL compiled against each driver's types (hence `clippy::duplicate_mod` is allowed).

#![allow(clippy::duplicate_mod)]

use std::str::FromStr;
use std::time::Duration;

use futures_util::future::BoxFuture;
use sqlx::Connection;
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions};

use super::{ChangeSink, Result, StoreError, redact};

/// The database of this backend.
pub(crate) type Conn = sqlx::PgConnection;
/// A row of it.
pub(crate) type DbRow = sqlx::postgres::PgRow;
/// Its pool.
pub(crate) type Pool = PgPool;

/// The row lock a read takes when a write of the same transaction depends on it: a
/// concurrent transaction that changed the row makes this one wait for its commit and then
/// read the row again (READ COMMITTED re-checks the `WHERE` on the newest version).
pub(crate) const FOR_UPDATE: &str = " FOR UPDATE";
/// The claim's lock: the oldest fitting queued run that no other transaction holds.
pub(crate) const FOR_UPDATE_SKIP_LOCKED: &str = " FOR UPDATE SKIP LOCKED";
/// The prefix that makes a statement print its query plan (the store's plan tests; only the
/// SQLite backend's run in unit tests).
#[cfg(test)]
#[allow(dead_code)]
pub(crate) const EXPLAIN: &str = "EXPLAIN ";

/// The channel of event-log growth (payload: the run id).
const EVENTS_CHANNEL: &str = "shearflow_events";
/// The channel of runs becoming queued (payload: the run id).
const QUEUED_CHANNEL: &str = "shearflow_queued";

/// Announces, at commit, that run `run_id`'s log grew (and, with `queued`, that it is queued
/// now) to every server listening on this database.
pub(crate) async fn notify(tx: &mut Conn, run_id: i64, queued: bool) -> Result<()> {
    let id = run_id.to_string();
    sqlx::query("SELECT pg_notify($1, $2)")
        .bind(EVENTS_CHANNEL)
        .bind(&id)
        .execute(&mut *tx)
        .await?;
    if queued {
        sqlx::query("SELECT pg_notify($1, $2)")
            .bind(QUEUED_CHANNEL)
            .bind(&id)
            .execute(&mut *tx)
            .await?;
    }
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

/// Connections of a store in PostgreSQL.
#[derive(Debug, Clone)]
pub(crate) struct PostgresBackend {
    pool: PgPool,
}

/// Connections per server.
const MAX_CONNECTIONS: u32 = 10;

impl PostgresBackend {
    /// Connects to the database `url` names and applies the migrations.
    pub(crate) async fn open(url: &str) -> Result<Self> {
        let options = PgConnectOptions::from_str(url)
            .map_err(|e| StoreError::Unsupported(format!("database {}: {e}", redact(url))))?;
        let pool = PgPoolOptions::new()
            .max_connections(MAX_CONNECTIONS)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options)
            .await?;
        sqlx::migrate!("../migrations/postgres").run(&pool).await?;
        Ok(Self { pool })
    }

    /// Runs `f` in a transaction of its own: committed when it answers `Ok`, rolled back
    /// otherwise (a refusal changed nothing; any other failure is not stored).
    pub(crate) async fn write<T, F>(&self, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut Conn) -> BoxFuture<'c, Result<T>> + Send + 'static,
    {
        let mut conn = self.pool.acquire().await.map_err(full_or)?;
        let mut tx = conn.begin().await.map_err(full_or)?;
        match f(&mut tx).await {
            Ok(value) => {
                tx.commit().await.map_err(|e| {
                    if super::is_disk_full(&e) {
                        StoreError::Full(e.to_string())
                    } else {
                        StoreError::NotCommitted(e.to_string())
                    }
                })?;
                Ok(value)
            }
            Err(e) => {
                let _ = tx.rollback().await;
                Err(match e {
                    StoreError::Sqlx(e) => full_or(e),
                    other => other,
                })
            }
        }
    }

    /// The pool reads go to.
    pub(crate) fn pool(&self) -> &PgPool {
        &self.pool
    }

    /// Closes the pool.
    pub(crate) async fn close(&self) {
        self.pool.close().await;
    }

    /// Listens on the store's channels and hands what it hears to `sink`; reconnects when
    /// the connection drops (then tells `sink` that changes may have been missed).
    pub(crate) fn listen(&self, sink: ChangeSink) -> tokio::task::JoinHandle<()> {
        let pool = self.pool.clone();
        tokio::spawn(async move {
            loop {
                let mut listener = match PgListener::connect_with(&pool).await {
                    Ok(l) => l,
                    Err(e) => {
                        if pool.is_closed() {
                            return;
                        }
                        tracing::warn!(error.message = %e, "connecting the event listener");
                        tokio::time::sleep(Duration::from_secs(1)).await;
                        continue;
                    }
                };
                if let Err(e) = listener.listen_all([EVENTS_CHANNEL, QUEUED_CHANNEL]).await {
                    tracing::warn!(error.message = %e, "listening for events");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                    continue;
                }
                // Whatever happened while nobody listened is read again.
                (sink.on_lost)();
                loop {
                    match listener.try_recv().await {
                        Ok(Some(n)) => {
                            let Ok(run_id) = n.payload().parse::<i64>() else {
                                continue;
                            };
                            if n.channel() == QUEUED_CHANNEL {
                                (sink.on_queued)();
                            }
                            (sink.on_event)(run_id);
                        }
                        // The connection dropped; the next call reconnects.
                        Ok(None) => (sink.on_lost)(),
                        Err(e) => {
                            if pool.is_closed() {
                                return;
                            }
                            tracing::warn!(error.message = %e, "the event listener failed");
                            break;
                        }
                    }
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        })
    }
}

/// A database error as the store reports it: a full disk as [`StoreError::Full`].
fn full_or(e: sqlx::Error) -> StoreError {
    if super::is_disk_full(&e) {
        StoreError::Full(e.to_string())
    } else {
        StoreError::Sqlx(e)
    }
}
