//! The worker registry: one row per worker process, written by its lease requests and
//! heartbeats (the types and the liveness rule are in `store/workers.rs`).

use std::collections::HashMap;
use std::time::Duration;

use shearflow_protocol::WorkerCapacity;
use sqlx::Row;

use super::{Conn, DbRow, Pool};
use crate::clock::now_ms;
use crate::store::{
    LiveCapacity, Result, WORKER_RETENTION, WorkerCounts, WorkerRow, WorkerSeen, json, parse_json,
};

const WORKER_COLUMNS: &str =
    "id, host, cores, memory_bytes, calibration_json, worker_info, first_seen, last_seen";

/// The SQL condition of liveness, with `$1` the oldest live `last_seen` and `$2` now.
const LIVE: &str = "(last_seen > $1 OR polling_until > $2)";

fn bytes(b: u64) -> i64 {
    b.min(i64::MAX as u64) as i64
}

fn worker_from_row(row: &DbRow, live: bool, run_id: Option<i64>) -> Result<WorkerRow> {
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

/// Records a lease request of a worker, seen now; prunes the workers not seen within
/// [`WORKER_RETENTION`].
pub(crate) async fn register_in(tx: &mut Conn, seen: &WorkerSeen) -> Result<()> {
    let now = now_ms();
    let capacity = seen.capacity.as_ref();
    sqlx::query(
        "INSERT INTO workers (id, host, cores, memory_bytes, calibration_json, \
         worker_info, first_seen, last_seen, polling_until) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $7, $8) \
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
    .execute(&mut *tx)
    .await?;
    sqlx::query("DELETE FROM workers WHERE last_seen < $1")
        .bind(now - WORKER_RETENTION.as_millis() as i64)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

/// Replaces the capacity a worker announced.
pub(crate) async fn update_capacity_in(
    tx: &mut Conn,
    worker: &str,
    capacity: &WorkerCapacity,
) -> Result<()> {
    sqlx::query(
        "UPDATE workers SET cores = $1, memory_bytes = $2, calibration_json = $3, \
         last_seen = $4 WHERE id = $5",
    )
    .bind(i64::from(capacity.cores))
    .bind(bytes(capacity.memory_bytes))
    .bind(capacity.calibration.as_ref().map(json))
    .bind(now_ms())
    .bind(worker)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Up to `limit` workers, live ones first, then the most recently seen.
pub(crate) async fn list(pool: &Pool, window: Duration, limit: u32) -> Result<Vec<WorkerRow>> {
    let now = now_ms();
    let rows = sqlx::query(&format!(
        "SELECT {WORKER_COLUMNS}, CAST(CASE WHEN {LIVE} THEN 1 ELSE 0 END AS BIGINT) AS live \
         FROM workers ORDER BY live DESC, last_seen DESC, id LIMIT $3"
    ))
    .bind(now - window.as_millis() as i64)
    .bind(now)
    .bind(i64::from(limit))
    .fetch_all(pool)
    .await?;
    let leases: HashMap<String, i64> = sqlx::query(
        "SELECT id, lease_worker FROM runs WHERE state = 'running' AND lease_expires_at > $1",
    )
    .bind(now)
    .fetch_all(pool)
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

/// Workers live now and in the registry.
pub(crate) async fn counts(pool: &Pool, window: Duration) -> Result<WorkerCounts> {
    let now = now_ms();
    let row = sqlx::query(&format!(
        "SELECT COUNT(*) FILTER (WHERE {LIVE}) AS live, COUNT(*) AS total FROM workers"
    ))
    .bind(now - window.as_millis() as i64)
    .bind(now)
    .fetch_one(pool)
    .await?;
    Ok(WorkerCounts {
        live: row.try_get::<i64, _>("live")?.max(0) as u64,
        total: row.try_get::<i64, _>("total")?.max(0) as u64,
    })
}

/// The live workers and the memory each offers.
pub(crate) async fn live_capacities(pool: &Pool, window: Duration) -> Result<Vec<LiveCapacity>> {
    let now = now_ms();
    let rows = sqlx::query(&format!(
        "SELECT id, cores, memory_bytes FROM workers WHERE {LIVE} ORDER BY id"
    ))
    .bind(now - window.as_millis() as i64)
    .bind(now)
    .fetch_all(pool)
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

/// Marks the worker holding run `run_id`'s lease as seen at `now` (a heartbeat, inside its
/// transaction).
pub(crate) async fn seen_in(tx: &mut Conn, run_id: i64, now: i64) -> Result<()> {
    sqlx::query(
        "UPDATE workers SET last_seen = $1 \
         WHERE id = (SELECT lease_worker FROM runs WHERE id = $2)",
    )
    .bind(now)
    .bind(run_id)
    .execute(&mut *tx)
    .await?;
    Ok(())
}
