//! The worker registry: one row per worker process, written by its lease requests and
//! heartbeats (its SQL: `store/sql/workers.rs`). A worker is live while it was seen within the
//! liveness window (the lease length) or while a lease request of its is open
//! (`polling_until`), so an idle worker that long-polls for work counts as alive.

use std::time::Duration;

use shearflow_protocol::{WorkerCapacity, WorkerInfo};

use super::{Result, Store, read, write_tx};

/// Rows not seen for this long are pruned (each worker process has its own id, so restarts
/// would otherwise grow the table without end).
pub const WORKER_RETENTION: Duration = Duration::from_secs(24 * 3600);

/// What a lease request tells the registry.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerSeen {
    /// The worker's id.
    pub id: String,
    /// Its host name.
    pub host: String,
    /// The capacity it announced (`None`: none).
    pub capacity: Option<WorkerCapacity>,
    /// Its build and machine.
    pub info: Option<WorkerInfo>,
    /// When its long poll ends, ms.
    pub polling_until: i64,
}

/// A worker as stored, with its liveness.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerRow {
    /// Id.
    pub id: String,
    /// Host name.
    pub host: String,
    /// Latest announced capacity.
    pub capacity: Option<WorkerCapacity>,
    /// Latest build and machine.
    pub info: Option<WorkerInfo>,
    /// First seen, ms.
    pub first_seen: i64,
    /// Last seen, ms.
    pub last_seen: i64,
    /// Whether it is live now.
    pub live: bool,
    /// The run it holds a live lease on.
    pub run_id: Option<i64>,
}

/// How many workers the registry holds and how many are live.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkerCounts {
    /// Live now.
    pub live: u64,
    /// In the registry.
    pub total: u64,
}

/// A live worker's id and the memory it offers (`None`: it announced no capacity).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveCapacity {
    /// Id.
    pub id: String,
    /// Memory it offers, bytes.
    pub memory_bytes: Option<u64>,
}

impl Store {
    /// Records a lease request of a worker: its capacity, build and the end of its long poll,
    /// seen now. Prunes the workers not seen within [`WORKER_RETENTION`].
    pub async fn register_worker(&self, seen: WorkerSeen) -> Result<()> {
        write_tx!(self, |tx, sql| sql::workers::register_in(tx, &seen).await)
    }

    /// Replaces the capacity a worker announced (after it refused a run it could not hold).
    pub async fn update_capacity(&self, worker: &str, capacity: WorkerCapacity) -> Result<()> {
        let worker = worker.to_owned();
        write_tx!(self, |tx, sql| {
            sql::workers::update_capacity_in(tx, &worker, &capacity).await
        })
    }

    /// Up to `limit` workers of the registry, live ones first, then the most recently seen;
    /// live when seen within `window` or in a lease request now.
    pub async fn workers(&self, window: Duration, limit: u32) -> Result<Vec<WorkerRow>> {
        read!(self, |pool, sql| sql::workers::list(pool, window, limit)
            .await)
    }

    /// Workers live now (seen within `window` or in a lease request) and in the registry.
    pub async fn worker_counts(&self, window: Duration) -> Result<WorkerCounts> {
        read!(self, |pool, sql| sql::workers::counts(pool, window).await)
    }

    /// The live workers and the memory each offers.
    pub async fn live_capacities(&self, window: Duration) -> Result<Vec<LiveCapacity>> {
        read!(self, |pool, sql| sql::workers::live_capacities(
            pool, window
        )
        .await)
    }
}
