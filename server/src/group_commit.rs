//! Group commit: one task owns the writer connection and runs the writes of concurrent
//! requests in one transaction, with one `COMMIT` (under `synchronous = FULL`: one WAL fsync)
//! for the whole batch. A request is answered only after the batch that holds its write has
//! committed, so an acknowledged write is exactly as durable as with a transaction of its own.
//!
//! Batches form by themselves: while one commits (waits for its fsync), the writes that arrive
//! queue up, and the next batch takes all of them (up to [`MAX_BATCH`]). A lone write is a
//! batch of one and waits for nothing. Writes run in arrival order and each sees the ones
//! before it, exactly as if they had been serialised one transaction each.
//!
//! A batch is stored whole or not at all. A write that refuses (stale lease, conflict, not
//! found, reused idempotency key, invalid: [`StoreError::is_refusal`]) does so *before* it
//! changes anything (the rule every write in `store/` keeps), so the batch goes on without
//! it. Any other failure (the database's, or a stored value that cannot be read) rolls the
//! whole batch back: that write gets its error, the writes before it in the batch get
//! [`StoreError::NotCommitted`] (nothing of them was stored: a 500, which a client may retry,
//! with its `Idempotency-Key` for a submission), and the writes after it go into the next
//! batch. So no savepoint per write is needed (two fewer round trips to SQLite's thread per
//! write). If the `COMMIT` fails, every write of the batch gets [`StoreError::NotCommitted`];
//! after any failure the connection is closed (the pool opens a fresh one). A write whose
//! requester has gone away before its batch starts is not run.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use futures_util::future::BoxFuture;
use sqlx::{Connection, SqliteConnection, SqlitePool};
use tokio::sync::{mpsc, oneshot};

use crate::store::StoreError;

/// Most writes in one batch (one transaction).
pub(crate) const MAX_BATCH: usize = 256;

/// A queued write.
trait Job: Send {
    /// Whether nobody waits for the answer any more.
    fn abandoned(&self) -> bool;
    /// Runs the write inside the batch's transaction; `Some` when it failed other than by a
    /// refusal (the batch is rolled back), `Some(true)` when because the disk is full.
    fn run<'a>(&'a mut self, conn: &'a mut SqliteConnection) -> BoxFuture<'a, Option<bool>>;
    /// Answers the requester once the batch's `COMMIT` is done (or failed).
    fn answer(self: Box<Self>, committed: &Result<(), Uncommitted>);
}

struct Op<T, F> {
    f: Option<F>,
    result: Option<Result<T, StoreError>>,
    reply: oneshot::Sender<Result<T, StoreError>>,
}

impl<T, F> Job for Op<T, F>
where
    T: Send + 'static,
    F: for<'c> FnOnce(&'c mut SqliteConnection) -> BoxFuture<'c, Result<T, StoreError>>
        + Send
        + 'static,
{
    fn abandoned(&self) -> bool {
        self.reply.is_closed()
    }

    fn run<'a>(&'a mut self, conn: &'a mut SqliteConnection) -> BoxFuture<'a, Option<bool>> {
        Box::pin(async move {
            let f = self.f.take()?;
            let result = f(conn).await;
            let broken = match &result {
                Err(e) if !e.is_refusal() => Some(e.is_disk_full()),
                _ => None,
            };
            self.result = Some(result);
            broken
        })
    }

    fn answer(self: Box<Self>, committed: &Result<(), Uncommitted>) {
        let Op { result, reply, .. } = *self;
        let answer = match (result, committed) {
            // A write that failed because the disk is full says so, whatever layer noticed.
            (Some(Err(StoreError::Sqlx(e))), _) if crate::store::is_disk_full(&e) => {
                Err(StoreError::Full(e.to_string()))
            }
            // A refused write rolled back its own savepoint: its answer stands either way.
            (Some(Err(e)), _) => Err(e),
            (Some(Ok(value)), Ok(())) => Ok(value),
            (Some(Ok(_)) | None, Err(e)) => Err(e.to_error()),
            (None, Ok(())) => Err(StoreError::NotCommitted("the write did not run".into())),
        };
        // The requester may have gone away: nothing to answer then.
        let _ = reply.send(answer);
    }
}

/// Counters of the writer task.
#[derive(Debug, Default)]
pub(crate) struct BatchStats {
    /// Transactions committed (or tried).
    batches: AtomicU64,
    /// Writes run in them.
    writes: AtomicU64,
    /// Transactions whose `COMMIT` failed.
    failed: AtomicU64,
    /// Microseconds spent running writes (from `BEGIN` to the last write).
    run_us: AtomicU64,
    /// Microseconds spent in `COMMIT` (the fsync).
    commit_us: AtomicU64,
}

/// What the writer task has done so far.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WriteBatches {
    /// Batches (transactions, so fsyncs) so far.
    pub batches: u64,
    /// Writes run in them.
    pub writes: u64,
    /// Batches whose `COMMIT` failed.
    pub failed: u64,
    /// Seconds spent running the writes (from `BEGIN` to the last write of each batch).
    pub run_seconds: f64,
    /// Seconds spent in `COMMIT` (writing and syncing the WAL).
    pub commit_seconds: f64,
}

/// The handle requests queue their writes on.
#[derive(Debug, Clone)]
pub(crate) struct Writer {
    jobs: mpsc::UnboundedSender<Box<dyn Job>>,
    stats: Arc<BatchStats>,
}

impl Writer {
    /// Starts the writer task on `pool` (whose connections are the writer's).
    pub(crate) fn start(pool: SqlitePool) -> Self {
        let (jobs, queue) = mpsc::unbounded_channel();
        let stats = Arc::new(BatchStats::default());
        tokio::spawn(run(pool, queue, stats.clone()));
        Self { jobs, stats }
    }

    /// The counters so far.
    pub(crate) fn batches(&self) -> WriteBatches {
        WriteBatches {
            batches: self.stats.batches.load(Ordering::Relaxed),
            writes: self.stats.writes.load(Ordering::Relaxed),
            failed: self.stats.failed.load(Ordering::Relaxed),
            run_seconds: self.stats.run_us.load(Ordering::Relaxed) as f64 * 1e-6,
            commit_seconds: self.stats.commit_us.load(Ordering::Relaxed) as f64 * 1e-6,
        }
    }

    /// Runs `f` in the next batch (inside its open transaction) and answers once that batch
    /// has committed. `f` must refuse before it writes anything (see the module comment).
    pub(crate) async fn write<T, F>(&self, f: F) -> Result<T, StoreError>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut SqliteConnection) -> BoxFuture<'c, Result<T, StoreError>>
            + Send
            + 'static,
    {
        let (reply, answer) = oneshot::channel();
        let op = Op {
            f: Some(f),
            result: None,
            reply,
        };
        self.jobs
            .send(Box::new(op))
            .map_err(|_| StoreError::WriterStopped)?;
        answer.await.map_err(|_| StoreError::WriterStopped)?
    }
}

async fn run(
    pool: SqlitePool,
    mut queue: mpsc::UnboundedReceiver<Box<dyn Job>>,
    stats: Arc<BatchStats>,
) {
    let mut pending: VecDeque<Box<dyn Job>> = VecDeque::new();
    loop {
        if pending.is_empty() {
            let Some(job) = queue.recv().await else {
                return;
            };
            pending.push_back(job);
        }
        while pending.len() < MAX_BATCH {
            match queue.try_recv() {
                Ok(job) => pending.push_back(job),
                Err(_) => break,
            }
        }
        pending.retain(|job| !job.abandoned());
        if pending.is_empty() {
            continue;
        }
        let n = pending.len().min(MAX_BATCH);
        let mut batch: Vec<Box<dyn Job>> = pending.drain(..n).collect();
        let (ran, committed) = commit_batch(&pool, &mut batch, &stats).await;
        stats.batches.fetch_add(1, Ordering::Relaxed);
        stats.writes.fetch_add(ran as u64, Ordering::Relaxed);
        if committed.is_err() {
            stats.failed.fetch_add(1, Ordering::Relaxed);
        }
        let rest = batch.split_off(ran.min(batch.len()));
        for job in batch {
            job.answer(&committed);
        }
        for job in rest.into_iter().rev() {
            pending.push_front(job);
        }
    }
}

/// Why a batch did not commit, for the answer of each of its writes.
#[derive(Debug, Clone)]
pub(crate) struct Uncommitted {
    reason: String,
    /// The database's disk was full: the writes get [`StoreError::Full`] (507), which a
    /// client retries once there is space, instead of [`StoreError::NotCommitted`] (500).
    disk_full: bool,
}

impl Uncommitted {
    fn of(e: &sqlx::Error) -> Self {
        Self {
            reason: e.to_string(),
            disk_full: crate::store::is_disk_full(e),
        }
    }

    fn to_error(&self) -> StoreError {
        if self.disk_full {
            StoreError::Full(self.reason.clone())
        } else {
            StoreError::NotCommitted(self.reason.clone())
        }
    }
}

impl std::fmt::Display for Uncommitted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.reason)
    }
}

/// Runs the batch in one transaction: how many of its writes ran (the rest go to the next
/// batch) and whether the `COMMIT` succeeded.
async fn commit_batch(
    pool: &SqlitePool,
    batch: &mut [Box<dyn Job>],
    stats: &BatchStats,
) -> (usize, Result<(), Uncommitted>) {
    let mut conn = match pool.acquire().await {
        Ok(conn) => conn,
        Err(e) => return (batch.len(), Err(Uncommitted::of(&e))),
    };
    let mut tx = match conn.begin_with("BEGIN IMMEDIATE").await {
        Ok(tx) => tx,
        // Nothing was opened: the connection goes back as it is.
        Err(e) => return (batch.len(), Err(Uncommitted::of(&e))),
    };
    let started = std::time::Instant::now();
    let mut ran = 0;
    let mut broken = None;
    for job in batch.iter_mut() {
        ran += 1;
        if let Some(full) = job.run(&mut tx).await {
            broken = Some(full);
            break;
        }
    }
    let ran_at = std::time::Instant::now();
    let committed = match broken {
        Some(disk_full) => {
            let _ = tx.rollback().await;
            Err(Uncommitted {
                reason: "another write of the same transaction failed; nothing of it was stored"
                    .into(),
                disk_full,
            })
        }
        None => tx.commit().await.map_err(|e| Uncommitted::of(&e)),
    };
    let micros = |d: std::time::Duration| d.as_micros() as u64;
    stats
        .run_us
        .fetch_add(micros(ran_at - started), Ordering::Relaxed);
    stats
        .commit_us
        .fetch_add(micros(ran_at.elapsed()), Ordering::Relaxed);
    if committed.is_err() || conn.is_in_transaction() {
        if let Err(e) = &committed {
            tracing::error!(error.message = %e, writes = ran, "a write batch was not committed");
        }
        // The connection's transaction state is unknown: a fresh one replaces it.
        let _ = conn.close().await;
    }
    (ran, committed)
}
