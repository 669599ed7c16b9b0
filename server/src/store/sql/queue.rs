//! The queue and its leases: submit, claim, the fence of every worker write, heartbeats, the
//! end of a lease, the reaper, cancel and resume.
//!
//! Fencing: a worker write changes a run only while its lease token is the run's live lease
//! (`state = 'running'`, the token, `lease_expires_at > now`), checked in the write's own
//! transaction before anything is written: the claim and the heartbeat are one
//! `UPDATE … WHERE … RETURNING`; every other worker write begins with [`fenced`], a read of
//! the run that in PostgreSQL locks its row (`FOR UPDATE`), so a reaper or another server
//! that ends the lease concurrently either commits first (then the fence sees the stale
//! token) or waits for this write.

use std::time::Duration;

use shearflow_protocol::{
    AttemptView, CancelRequested, RunEvent, RunOutcome, RunState, WorkerInfo,
};
use sqlx::Row;

use super::events::{append_end, append_event, append_state, queued_at};
use super::{Conn, DbRow, FOR_UPDATE, FOR_UPDATE_SKIP_LOCKED, Pool};
use crate::clock::{now_ms, rfc3339};
use crate::store::{
    AttemptRecord, Claim, Finish, LeaseState, MAX_LOST_LEASES, OwnedNewRun, Reaped, Result,
    RunFilter, RunRow, StorageWait, StoreError, WithoutCheckpoint, json, parse_json,
};

pub(crate) const RUN_COLUMNS: &str = "id, owner, name, state, outcome, cancel_requested, \
    case_json, case_hash, attempt, lost_leases, lease_worker, lease_expires_at, progress, \
    created_at, started_at, ended_at, memory_bytes, sweep_id, sweep_index, sweep_params, \
    storage_json, extends";

pub(crate) fn run_from_row(row: &DbRow) -> Result<RunRow> {
    let state: String = row.try_get("state")?;
    let outcome: Option<String> = row.try_get("outcome")?;
    let progress: Option<String> = row.try_get("progress")?;
    Ok(RunRow {
        id: row.try_get("id")?,
        owner: row.try_get("owner")?,
        name: row.try_get("name")?,
        state: RunState::parse(&state)
            .ok_or_else(|| StoreError::Corrupt(format!("state {state:?}")))?,
        outcome: outcome.as_deref().map(parse_json).transpose()?,
        cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
        case_json: row.try_get("case_json")?,
        case_hash: row.try_get("case_hash")?,
        attempt: row.try_get::<i64, _>("attempt")? as u32,
        lost_leases: row.try_get::<i64, _>("lost_leases")? as u32,
        lease_worker: row.try_get("lease_worker")?,
        lease_expires_at: row.try_get("lease_expires_at")?,
        progress: progress.as_deref().map(parse_json).transpose()?,
        created_at: row.try_get("created_at")?,
        started_at: row.try_get("started_at")?,
        ended_at: row.try_get("ended_at")?,
        memory_bytes: row
            .try_get::<Option<i64>, _>("memory_bytes")?
            .map(|b| b.max(0) as u64),
        sweep: super::sweeps::member_of(row)?,
        storage: row
            .try_get::<Option<String>, _>("storage_json")?
            .as_deref()
            .map(parse_json)
            .transpose()?,
        extends: row.try_get("extends")?,
    })
}

/// Queues a run, or returns the run an earlier request with the same idempotency key made
/// (`false`: not newly created). Two requests with one key at once (on two servers): the
/// second's insert does nothing and it answers with the first's run.
pub(crate) async fn submit_in(tx: &mut Conn, new: &OwnedNewRun) -> Result<(RunRow, bool)> {
    loop {
        if let Some(run) = keyed_in(tx, new).await? {
            return Ok((run, false));
        }
        let now = now_ms();
        let row = sqlx::query(&format!(
            "INSERT INTO runs (owner, name, state, case_json, case_hash, created_at, \
             idempotency_key, request_hash, memory_bytes) \
             VALUES ($1, $2, 'queued', $3, $4, $5, $6, $7, $8) \
             ON CONFLICT (owner, idempotency_key) DO NOTHING RETURNING {RUN_COLUMNS}"
        ))
        .bind(&new.owner)
        .bind(&new.name)
        .bind(&new.case_json)
        .bind(&new.case_hash)
        .bind(now)
        .bind(&new.idempotency_key)
        .bind(&new.request_hash)
        .bind(new.memory_bytes)
        .fetch_optional(&mut *tx)
        .await?;
        // Nothing inserted: a concurrent request with this key committed first (only with a
        // key, NULLs never conflict); read its run.
        let Some(row) = row else {
            if new.idempotency_key.is_none() {
                return Err(StoreError::Corrupt(
                    "a run insert without a key conflicted".into(),
                ));
            }
            continue;
        };
        let run = run_from_row(&row)?;
        append_state(tx, run.id, None, RunState::Queued, "submitted", 0, now).await?;
        return Ok((run, true));
    }
}

/// The run an earlier request with `new`'s idempotency key made (none without a key); 422
/// `IdempotencyMismatch` where that request was another.
async fn keyed_in(tx: &mut Conn, new: &OwnedNewRun) -> Result<Option<RunRow>> {
    let Some(key) = new.idempotency_key.as_deref() else {
        return Ok(None);
    };
    let existing =
        sqlx::query("SELECT id, request_hash FROM runs WHERE owner = $1 AND idempotency_key = $2")
            .bind(&new.owner)
            .bind(key)
            .fetch_optional(&mut *tx)
            .await?;
    let Some(row) = existing else {
        return Ok(None);
    };
    let id: i64 = row.try_get("id")?;
    let hash: String = row.try_get("request_hash")?;
    if hash != new.request_hash {
        return Err(StoreError::IdempotencyMismatch);
    }
    run_in(tx, id).await?.ok_or(StoreError::NotFound).map(Some)
}

/// Queues `new`, the case of run `parent` moved to a later `t_end` (`POST
/// /v1/runs/{id}/extend`), as a run that extends it: it records the parent and the parent's
/// case hash (`parent_case_hash`, which the grant carries so that the worker accepts the
/// parent's checkpoints) and inherits, as records of its own naming the same blobs, the
/// parent's checkpoints before `below_step` (the parent's last step: a checkpoint there
/// holds the outputs of the parent's end, which the longer run does not write). The parent
/// must be finished (409 `not-extendable`) and hold such a checkpoint (409 `no-checkpoint`).
/// With an idempotency key already used for the same request: that run back (`false`).
pub(crate) async fn extend_in(
    tx: &mut Conn,
    parent: i64,
    parent_case_hash: &str,
    below_step: u64,
    new: &OwnedNewRun,
) -> Result<(RunRow, bool)> {
    if let Some(run) = keyed_in(tx, new).await? {
        return Ok((run, false));
    }
    let row = sqlx::query(&format!("SELECT state FROM runs WHERE id = $1{FOR_UPDATE}"))
        .bind(parent)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or(StoreError::NotFound)?;
    let state: String = row.try_get("state")?;
    let state =
        RunState::parse(&state).ok_or_else(|| StoreError::Corrupt(format!("state {state}")))?;
    if !matches!(
        state,
        RunState::Succeeded | RunState::Cancelled | RunState::Failed
    ) {
        return Err(StoreError::Conflict {
            kind: "not-extendable",
            detail: format!(
                "run {parent} is {}: only a finished run (succeeded, cancelled or failed) can be extended; cancel it first, or wait for its end",
                state.as_str()
            ),
        });
    }
    let below = i64::try_from(below_step).unwrap_or(i64::MAX);
    let usable: i64 = sqlx::query(
        "SELECT COUNT(*) FROM artifacts WHERE run_id = $1 AND kind = 'checkpoint' AND step < $2",
    )
    .bind(parent)
    .bind(below)
    .fetch_one(&mut *tx)
    .await?
    .try_get(0)?;
    if usable == 0 {
        return Err(StoreError::Conflict {
            kind: "no-checkpoint",
            detail: format!(
                "run {parent} has no checkpoint before its end to continue from: submit the longer case as a new run"
            ),
        });
    }
    let (run, created) = submit_in(tx, new).await?;
    if !created {
        return Ok((run, false));
    }
    sqlx::query("UPDATE runs SET extends = $1, extends_case_hash = $2 WHERE id = $3")
        .bind(parent)
        .bind(parent_case_hash)
        .bind(run.id)
        .execute(&mut *tx)
        .await?;
    sqlx::query(
        "INSERT INTO artifacts (run_id, name, attempt, bytes, blake3, stored_as, created_at, \
           kind, step, t) \
         SELECT $1, name, attempt, bytes, blake3, stored_as, $2, kind, step, t FROM artifacts \
         WHERE run_id = $3 AND kind = 'checkpoint' AND step < $4",
    )
    .bind(run.id)
    .bind(now_ms())
    .bind(parent)
    .bind(below)
    .execute(&mut *tx)
    .await?;
    let run = run_in(tx, run.id).await?.ok_or(StoreError::NotFound)?;
    Ok((run, true))
}

/// One run, read on `conn` (inside a write transaction: it sees that transaction's writes).
pub(crate) async fn run_in(conn: &mut Conn, id: i64) -> Result<Option<RunRow>> {
    let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = $1"))
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
    row.as_ref().map(run_from_row).transpose()
}

/// One run.
pub(crate) async fn run(pool: &Pool, id: i64) -> Result<Option<RunRow>> {
    let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = $1"))
        .bind(id)
        .fetch_optional(pool)
        .await?;
    row.as_ref().map(run_from_row).transpose()
}

/// The SQL of [`list`]: a plain comparison with its own placeholder for each filter that
/// `filter` sets (in this order: owner, state, created after, created before, the id cursor;
/// then the limit) and nothing for the others. One statement for every combination,
/// `($1 IS NULL OR state = $1) AND …`, kept the planner from the indexes: a page of the
/// queued runs scanned every run ever stored, a cost that grew with the table and filled
/// each reader connection's page cache (docs/reliability.md, "The soak's slope").
pub(crate) fn list_sql(filter: &RunFilter) -> String {
    let present = [
        ("owner =", filter.owner.is_some()),
        ("state =", filter.state.is_some()),
        ("created_at >=", filter.created_after.is_some()),
        ("created_at <", filter.created_before.is_some()),
        ("id <", filter.before_id.is_some()),
    ];
    let clauses: Vec<String> = present
        .iter()
        .filter(|(_, set)| *set)
        .enumerate()
        .map(|(n, (test, _))| format!("{test} ${}", n + 1))
        .collect();
    let condition = if clauses.is_empty() {
        String::new()
    } else {
        format!("WHERE {} ", clauses.join(" AND "))
    };
    format!(
        "SELECT {RUN_COLUMNS} FROM runs {condition}ORDER BY id DESC LIMIT ${}",
        clauses.len() + 1
    )
}

/// A page of runs, newest first ([`list_sql`]).
pub(crate) async fn list(pool: &Pool, filter: &RunFilter) -> Result<Vec<RunRow>> {
    let rows = fetch_list(pool, "", filter).await?;
    rows.iter().map(run_from_row).collect()
}

/// The query plan of [`list`] for `filter`: the last column of each row of `EXPLAIN QUERY
/// PLAN` (SQLite's `detail`; PostgreSQL's one column of `EXPLAIN`). Unit tests run it on
/// SQLite only; this module's PostgreSQL copy compiles it unused.
#[cfg(test)]
#[allow(dead_code)]
pub(crate) async fn list_plan(pool: &Pool, filter: &RunFilter) -> Result<Vec<String>> {
    let rows = fetch_list(pool, super::EXPLAIN, filter).await?;
    rows.iter()
        .map(|r| Ok(r.try_get::<String, _>(r.len() - 1)?))
        .collect()
}

/// `prefix` and [`list_sql`] with `filter`'s values bound, fetched.
async fn fetch_list(pool: &Pool, prefix: &str, filter: &RunFilter) -> Result<Vec<DbRow>> {
    let sql = format!("{prefix}{}", list_sql(filter));
    let mut query = sqlx::query(&sql);
    if let Some(owner) = filter.owner.as_deref() {
        query = query.bind(owner);
    }
    if let Some(state) = filter.state {
        query = query.bind(state.as_str());
    }
    for value in [
        filter.created_after,
        filter.created_before,
        filter.before_id,
    ]
    .into_iter()
    .flatten()
    {
        query = query.bind(value);
    }
    Ok(query.bind(i64::from(filter.limit)).fetch_all(pool).await?)
}

/// Number of runs in each state.
pub(crate) async fn count_by_state(pool: &Pool) -> Result<Vec<(RunState, i64)>> {
    let rows = sqlx::query("SELECT state, COUNT(*) FROM runs GROUP BY state")
        .fetch_all(pool)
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

/// The attempts of a run with the worker's info and the solver's provenance, oldest first.
pub(crate) async fn attempt_records(pool: &Pool, run_id: i64) -> Result<Vec<AttemptRecord>> {
    let rows = sqlx::query(
        "SELECT attempt, worker, host, started_at, ended_at, exit, exit_reason, worker_info, \
         resumed_from, solver_provenance FROM attempts WHERE run_id = $1 ORDER BY attempt",
    )
    .bind(run_id)
    .fetch_all(pool)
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

/// Leases to `worker` for `ttl` the oldest queued run that fits `memory` (`None`: any run)
/// and that this worker has not refused, if any: one `UPDATE … RETURNING`, whose choice of
/// run is locked (PostgreSQL: `FOR UPDATE SKIP LOCKED`, so concurrent claims on any server
/// take different runs and never wait for each other).
pub(crate) async fn claim_in(
    tx: &mut Conn,
    worker: &str,
    host: &str,
    worker_info: Option<&WorkerInfo>,
    memory: Option<i64>,
    ttl: Duration,
) -> Result<Option<Claim>> {
    let now = now_ms();
    let expires = now + ttl.as_millis() as i64;
    let token = crate::auth::random_hex(16);
    let row = sqlx::query(&format!(
        "UPDATE runs SET state = 'running', attempt = attempt + 1, lease_token = $1, \
         lease_worker = $2, lease_expires_at = $3, started_at = $4, storage_json = NULL \
         WHERE state = 'queued' AND id = (SELECT id FROM runs WHERE state = 'queued' \
             AND ($5 IS NULL OR memory_bytes IS NULL OR memory_bytes <= $5) \
             AND NOT EXISTS (SELECT 1 FROM attempts a WHERE a.run_id = runs.id \
                             AND a.worker = $2 AND a.exit = 'refused') \
             ORDER BY created_at, id LIMIT 1{FOR_UPDATE_SKIP_LOCKED}) \
         RETURNING id, attempt, case_json, extends_case_hash"
    ))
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
         VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(run_id)
    .bind(i64::from(attempt))
    .bind(worker)
    .bind(host)
    .bind(now)
    .bind(worker_info.map(json))
    .execute(&mut *tx)
    .await?;
    let checkpoints = super::artifacts::checkpoints_in(tx, run_id).await?;
    // The newest state event is the run's move into the queue.
    let queued_at = queued_at(tx, run_id).await?;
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
        continues: row.try_get("extends_case_hash")?,
    }))
}

/// Renews a lease by `ttl` in one fenced `UPDATE … RETURNING`; `storage`: `None` leaves the
/// run's storage wait alone, `Some` sets it.
pub(crate) async fn renew_in(
    tx: &mut Conn,
    run_id: i64,
    token: &str,
    ttl: Duration,
    storage: Option<Option<shearflow_protocol::StorageWait>>,
) -> Result<LeaseState> {
    let now = now_ms();
    let set = storage.is_some();
    let wait = storage
        .flatten()
        .map(|report| json(&StorageWait::received(&report, now)));
    let row = sqlx::query(
        "UPDATE runs SET lease_expires_at = $1, \
         storage_json = CASE WHEN $5 THEN $6 ELSE storage_json END \
         WHERE id = $2 AND lease_token = $3 AND state = 'running' AND lease_expires_at > $4 \
         RETURNING cancel_requested, lease_expires_at",
    )
    .bind(now + ttl.as_millis() as i64)
    .bind(run_id)
    .bind(token)
    .bind(now)
    .bind(set)
    .bind(wait)
    .fetch_optional(&mut *tx)
    .await?;
    match row {
        Some(row) => {
            let lease = LeaseState {
                state: RunState::Running,
                cancel_requested: row.try_get::<i64, _>(0)? != 0,
                lease_expires_at: row.try_get(1)?,
            };
            super::workers::seen_in(tx, run_id, now).await?;
            Ok(lease)
        }
        None => Err(stale_or_missing_in(tx, run_id).await),
    }
}

/// Ends a lease: to a terminal state, or back to the queue.
pub(crate) async fn finish_in(
    tx: &mut Conn,
    run_id: i64,
    token: &str,
    finish: Finish,
) -> Result<LeaseState> {
    let now = now_ms();
    let lease = fenced(tx, run_id, token, now).await?;
    let attempt = current_attempt(tx, run_id).await?;
    // A run released while a cancel is pending is cancelled, not queued again.
    let finish = match finish {
        Finish::Release | Finish::Refused(_) if lease.cancel_requested => Finish::Terminal(
            RunState::Cancelled,
            RunOutcome::Cancelled { by: "user".into() },
        ),
        other => other,
    };
    let mut exit_reason = None;
    let (state, exit, reason) = match &finish {
        Finish::Terminal(state, outcome) => {
            sqlx::query(
                "UPDATE runs SET state = $1, outcome = $2, cancel_requested = 0, \
                 lease_token = NULL, lease_worker = NULL, lease_expires_at = NULL, \
                 ended_at = $3 WHERE id = $4",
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
                 lease_expires_at = NULL WHERE id = $1",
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
        sqlx::query("UPDATE attempts SET exit_reason = $1 WHERE run_id = $2 AND attempt = $3")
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
}

/// Returns every run whose lease has expired to the queue (or fails it after
/// [`MAX_LOST_LEASES`], or cancels it when a cancel was pending). The expired runs are
/// locked as they are read (PostgreSQL: `FOR UPDATE SKIP LOCKED`: a run another server's
/// reaper or a worker's write holds is left to the next pass), so a lease is reaped once.
pub(crate) async fn reap_in(tx: &mut Conn) -> Result<Reaped> {
    let now = now_ms();
    let rows = sqlx::query(&format!(
        "SELECT id, attempt, lost_leases, cancel_requested FROM runs \
         WHERE state = 'running' AND lease_expires_at <= $1 ORDER BY id{FOR_UPDATE_SKIP_LOCKED}"
    ))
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
                // The cancel was the user's; the reaper only ends the attempt of the worker
                // that never stopped (`lease_expired`).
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
                    "UPDATE runs SET state = $1, outcome = $2, lost_leases = $3, \
                     cancel_requested = 0, lease_token = NULL, lease_worker = NULL, \
                     lease_expires_at = NULL, ended_at = $4 WHERE id = $5",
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
                    "UPDATE runs SET state = 'queued', lost_leases = $1, lease_token = NULL, \
                     lease_worker = NULL, lease_expires_at = NULL WHERE id = $2",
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
}

/// The earliest lease expiry of a running run (ms), for the reaper's next wake-up.
pub(crate) async fn next_expiry(pool: &Pool) -> Result<Option<i64>> {
    let row = sqlx::query("SELECT MIN(lease_expires_at) FROM runs WHERE state = 'running'")
        .fetch_one(pool)
        .await?;
    Ok(row.try_get(0)?)
}

/// Puts a cancelled or failed run back in the queue, to continue from its newest checkpoint
/// as a new attempt (409 for another state). Without a checkpoint, as `without` says: 409,
/// or from t = 0 as the same run.
pub(crate) async fn requeue_in(
    tx: &mut Conn,
    id: i64,
    without: WithoutCheckpoint<'_>,
) -> Result<()> {
    let row = sqlx::query(&format!(
        "SELECT state, attempt FROM runs WHERE id = $1{FOR_UPDATE}"
    ))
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
    let checkpoints = super::artifacts::checkpoints_in(tx, id).await?;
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
         cancel_requested = 0, lost_leases = 0 WHERE id = $1",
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

/// A cancel request: a queued run is cancelled at once, a running one is flagged (once), a
/// terminal one is left as it is. Whether it changed the run.
pub(crate) async fn cancel_in(tx: &mut Conn, id: i64) -> Result<bool> {
    let row = sqlx::query(&format!(
        "SELECT state, cancel_requested, attempt FROM runs WHERE id = $1{FOR_UPDATE}"
    ))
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
                "UPDATE runs SET state = 'cancelled', cancel_requested = 0, outcome = $1, \
                 ended_at = $2 WHERE id = $3",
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
            sqlx::query("UPDATE runs SET cancel_requested = 1 WHERE id = $1")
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

/// Why a fenced write found no live lease: the run is there (stale lease) or not.
pub(crate) async fn stale_or_missing_in(conn: &mut Conn, run_id: i64) -> StoreError {
    match sqlx::query("SELECT 1 FROM runs WHERE id = $1")
        .bind(run_id)
        .fetch_optional(&mut *conn)
        .await
    {
        Ok(Some(_)) => StoreError::StaleLease { run_id },
        Ok(None) => StoreError::NotFound,
        Err(e) => e.into(),
    }
}

/// The live lease named by `token`, or the stale-lease / not-found error of a write made
/// without one (every worker write but the heartbeat starts here). Locks the run's row in
/// PostgreSQL until the write's transaction ends.
pub(crate) async fn fenced(
    tx: &mut Conn,
    run_id: i64,
    token: &str,
    now: i64,
) -> Result<LeaseState> {
    let row = sqlx::query(&format!(
        "SELECT cancel_requested, lease_expires_at FROM runs \
         WHERE id = $1 AND lease_token = $2 AND state = 'running' AND lease_expires_at > $3\
         {FOR_UPDATE}"
    ))
    .bind(run_id)
    .bind(token)
    .bind(now)
    .fetch_optional(&mut *tx)
    .await?;
    match row {
        Some(row) => Ok(LeaseState {
            state: RunState::Running,
            cancel_requested: row.try_get::<i64, _>(0)? != 0,
            lease_expires_at: row.try_get(1)?,
        }),
        None => Err(stale_or_missing_in(tx, run_id).await),
    }
}

/// The run's current attempt number.
pub(crate) async fn current_attempt(tx: &mut Conn, run_id: i64) -> Result<u32> {
    let attempt: i64 = sqlx::query("SELECT attempt FROM runs WHERE id = $1")
        .bind(run_id)
        .fetch_one(&mut *tx)
        .await?
        .try_get(0)?;
    Ok(attempt as u32)
}

async fn end_attempt(tx: &mut Conn, run_id: i64, attempt: u32, exit: &str, now: i64) -> Result<()> {
    sqlx::query("UPDATE attempts SET ended_at = $1, exit = $2 WHERE run_id = $3 AND attempt = $4")
        .bind(now)
        .bind(exit)
        .bind(run_id)
        .bind(i64::from(attempt))
        .execute(&mut *tx)
        .await?;
    Ok(())
}
