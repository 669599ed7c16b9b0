//! The worker registry: one row per worker process, written by its lease requests and
//! heartbeats. A worker is live while it was seen within the liveness window (the lease
//! length) or while a lease request of its is open (`polling_until`), so an idle worker that
//! long-polls for work counts as alive.

use std::collections::HashMap;
use std::time::Duration;

use shearflow_protocol::{WorkerCapacity, WorkerInfo};
use sqlx::sqlite::SqliteRow;
use sqlx::{Row, SqliteConnection};

use super::{Result, Store, json, parse_json};
use crate::clock::now_ms;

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

const WORKER_COLUMNS: &str =
    "id, host, cores, memory_bytes, calibration_json, worker_info, first_seen, last_seen";

/// The SQL condition of liveness, with `?1` the oldest live `last_seen` and `?2` now.
const LIVE: &str = "(last_seen > ?1 OR polling_until > ?2)";

fn bytes(b: u64) -> i64 {
    b.min(i64::MAX as u64) as i64
}

fn worker_from_row(row: &SqliteRow, live: bool, run_id: Option<i64>) -> Result<WorkerRow> {
    let cores: Option<i64> = row.try_get("cores")?;
    let memory: Option<i64> = row.try_get("memory_bytes")?;
    let info: Option<String> = row.try_get("worker_info")?;
    let calibration: Option<String> = row.try_get("calibration_json")?;
    let capacity = match (cores, memory) {
        (Some(cores), Some(memory)) => Some(WorkerCapacity {
            cores: cores.clamp(0, i64::from(u32::MAX)) as u32,
            memory_bytes: memory.max(0) as u64,
            calibration: calibration.as_deref().map(parse_json).transpose()?,
        }),
        _ => None,
    };
    Ok(WorkerRow {
        id: row.try_get("id")?,
        host: row.try_get("host")?,
        capacity,
        info: info.as_deref().map(parse_json).transpose()?,
        first_seen: row.try_get("first_seen")?,
        last_seen: row.try_get("last_seen")?,
        live,
        run_id,
    })
}

impl Store {
    /// Records a lease request of a worker: its capacity, build and the end of its long poll,
    /// seen now. Prunes the workers not seen within [`WORKER_RETENTION`].
    pub async fn register_worker(&self, seen: WorkerSeen) -> Result<()> {
        self.write(move |conn| {
            Box::pin(async move {
                let now = now_ms();
                let capacity = seen.capacity.as_ref();
                sqlx::query(
                    "INSERT INTO workers (id, host, cores, memory_bytes, calibration_json, \
                     worker_info, first_seen, last_seen, polling_until) \
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?7, ?8) \
                     ON CONFLICT (id) DO UPDATE SET host = excluded.host, \
                     cores = excluded.cores, memory_bytes = excluded.memory_bytes, \
                     calibration_json = excluded.calibration_json, \
                     worker_info = excluded.worker_info, \
                     last_seen = excluded.last_seen, polling_until = excluded.polling_until",
                )
                .bind(&seen.id)
                .bind(&seen.host)
                .bind(capacity.map(|c| i64::from(c.cores)))
                .bind(capacity.map(|c| bytes(c.memory_bytes)))
                .bind(capacity.and_then(|c| c.calibration.as_ref()).map(json))
                .bind(seen.info.as_ref().map(json))
                .bind(now)
                .bind(seen.polling_until)
                .execute(&mut *conn)
                .await?;
                sqlx::query("DELETE FROM workers WHERE last_seen < ?")
                    .bind(now - WORKER_RETENTION.as_millis() as i64)
                    .execute(&mut *conn)
                    .await?;
                Ok(())
            })
        })
        .await
    }

    /// Replaces the capacity a worker announced (after it refused a run it could not hold).
    pub async fn update_capacity(&self, worker: &str, capacity: WorkerCapacity) -> Result<()> {
        let worker = worker.to_owned();
        self.write(move |conn| {
            Box::pin(async move {
                sqlx::query(
                    "UPDATE workers SET cores = ?, memory_bytes = ?, calibration_json = ?, \
                     last_seen = ? WHERE id = ?",
                )
                .bind(i64::from(capacity.cores))
                .bind(bytes(capacity.memory_bytes))
                .bind(capacity.calibration.as_ref().map(json))
                .bind(now_ms())
                .bind(&worker)
                .execute(&mut *conn)
                .await?;
                Ok(())
            })
        })
        .await
    }

    /// Up to `limit` workers of the registry, live ones first, then the most recently seen;
    /// live when seen within `window` or in a lease request now.
    pub async fn workers(&self, window: Duration, limit: u32) -> Result<Vec<WorkerRow>> {
        let now = now_ms();
        let rows = sqlx::query(&format!(
            "SELECT {WORKER_COLUMNS}, {LIVE} AS live FROM workers \
             ORDER BY live DESC, last_seen DESC, id LIMIT ?3"
        ))
        .bind(now - window.as_millis() as i64)
        .bind(now)
        .bind(i64::from(limit))
        .fetch_all(&self.reader)
        .await?;
        let leases: HashMap<String, i64> = sqlx::query(
            "SELECT id, lease_worker FROM runs WHERE state = 'running' AND lease_expires_at > ?",
        )
        .bind(now)
        .fetch_all(&self.reader)
        .await?
        .iter()
        .map(|row| Ok((row.try_get("lease_worker")?, row.try_get("id")?)))
        .collect::<Result<_>>()?;
        rows.iter()
            .map(|row| {
                let id: String = row.try_get("id")?;
                let live = row.try_get::<i64, _>("live")? != 0;
                worker_from_row(row, live, leases.get(&id).copied())
            })
            .collect()
    }

    /// Workers live now (seen within `window` or in a lease request) and in the registry.
    pub async fn worker_counts(&self, window: Duration) -> Result<WorkerCounts> {
        let now = now_ms();
        let row = sqlx::query(&format!(
            "SELECT COALESCE(SUM({LIVE}), 0) AS live, COUNT(*) AS total FROM workers"
        ))
        .bind(now - window.as_millis() as i64)
        .bind(now)
        .fetch_one(&self.reader)
        .await?;
        Ok(WorkerCounts {
            live: row.try_get::<i64, _>("live")?.max(0) as u64,
            total: row.try_get::<i64, _>("total")?.max(0) as u64,
        })
    }

    /// The live workers and the memory each offers.
    pub async fn live_capacities(&self, window: Duration) -> Result<Vec<LiveCapacity>> {
        let now = now_ms();
        let rows = sqlx::query(&format!(
            "SELECT id, cores, memory_bytes FROM workers WHERE {LIVE} ORDER BY id"
        ))
        .bind(now - window.as_millis() as i64)
        .bind(now)
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|row| {
                let cores: Option<i64> = row.try_get("cores")?;
                let memory: Option<i64> = row.try_get("memory_bytes")?;
                Ok(LiveCapacity {
                    id: row.try_get("id")?,
                    memory_bytes: cores.and(memory).map(|m| m.max(0) as u64),
                })
            })
            .collect()
    }
}

/// Marks the worker holding run `run_id`'s lease as seen at `now` (a heartbeat, inside its
/// transaction).
pub(super) async fn seen_in(conn: &mut SqliteConnection, run_id: i64, now: i64) -> Result<()> {
    sqlx::query(
        "UPDATE workers SET last_seen = ?1 \
         WHERE id = (SELECT lease_worker FROM runs WHERE id = ?2)",
    )
    .bind(now)
    .bind(run_id)
    .execute(&mut *conn)
    .await?;
    Ok(())
}
