//! Sweeps: a sweep row and its members, which are ordinary runs (inserted by the run
//! submission's own `submit_in`) that name their sweep, index and values.

use shearflow_protocol::{RunState, RunSweep};
use sqlx::Row;

use super::queue::{RUN_COLUMNS, cancel_in, requeue_in, run_from_row, submit_in};
use super::{Conn, DbRow, Pool};
use crate::clock::now_ms;
use crate::store::{
    NewSweep, OwnedNewRun, Result, StoreError, SweepMemberRow, SweepRequeue, SweepRow,
    WithoutCheckpoint, parse_json,
};

const SWEEP_COLUMNS: &str =
    "id, owner, name, request_json, parameters, summary_window, member_count, created_at";

fn sweep_from_row(row: &DbRow) -> Result<SweepRow> {
    let parameters: String = row.try_get("parameters")?;
    let window: String = row.try_get("summary_window")?;
    Ok(SweepRow {
        id: row.try_get("id")?,
        owner: row.try_get("owner")?,
        name: row.try_get("name")?,
        request_json: row.try_get("request_json")?,
        parameters: parse_json(&parameters)?,
        window: parse_json(&window)?,
        member_count: row.try_get::<i64, _>("member_count")? as u32,
        created_at: row.try_get("created_at")?,
    })
}

/// The sweep columns of a `runs` row (`RUN_COLUMNS` ends with them).
pub(crate) fn member_of(row: &DbRow) -> Result<Option<RunSweep>> {
    let Some(id) = row.try_get::<Option<i64>, _>("sweep_id")? else {
        return Ok(None);
    };
    let index = row.try_get::<Option<i64>, _>("sweep_index")?.unwrap_or(0) as u32;
    let params: Option<String> = row.try_get("sweep_params")?;
    let params = match params {
        Some(text) => parse_json(&text)?,
        None => serde_json::Map::new(),
    };
    Ok(Some(RunSweep { id, index, params }))
}

/// Stores a sweep and all its members, or returns the sweep an earlier request with the same
/// idempotency key made (`false`: not newly created; also when that request committed while
/// this one ran, on another server).
pub(crate) async fn submit_in_tx(tx: &mut Conn, new: NewSweep) -> Result<(SweepRow, bool)> {
    let sweep = loop {
        if let Some(key) = new.idempotency_key.as_deref() {
            let existing = sqlx::query(&format!(
                "SELECT {SWEEP_COLUMNS}, request_hash FROM sweeps \
                 WHERE owner = $1 AND idempotency_key = $2"
            ))
            .bind(&new.owner)
            .bind(key)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some(row) = existing {
                let hash: String = row.try_get("request_hash")?;
                if hash != new.request_hash {
                    return Err(StoreError::IdempotencyMismatch);
                }
                return Ok((sweep_from_row(&row)?, false));
            }
        }
        let row = sqlx::query(&format!(
            "INSERT INTO sweeps (owner, name, request_json, parameters, summary_window, \
             member_count, created_at, idempotency_key, request_hash) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) \
             ON CONFLICT (owner, idempotency_key) DO NOTHING RETURNING {SWEEP_COLUMNS}"
        ))
        .bind(&new.owner)
        .bind(&new.name)
        .bind(&new.request_json)
        .bind(&new.parameters_json)
        .bind(&new.window_json)
        .bind(new.members.len() as i64)
        .bind(now_ms())
        .bind(&new.idempotency_key)
        .bind(&new.request_hash)
        .fetch_optional(&mut *tx)
        .await?;
        match row {
            Some(row) => break sweep_from_row(&row)?,
            None if new.idempotency_key.is_some() => continue,
            None => {
                return Err(StoreError::Corrupt(
                    "a sweep insert without a key conflicted".into(),
                ));
            }
        }
    };
    let owner = new.owner;
    for (index, member) in new.members.into_iter().enumerate() {
        let run = OwnedNewRun {
            owner: owner.clone(),
            name: member.name,
            case_json: member.case_json,
            case_hash: member.case_hash,
            request_hash: member.request_hash,
            idempotency_key: None,
            memory_bytes: Some(member.memory_bytes.min(i64::MAX as u64) as i64),
        };
        let (run, _) = submit_in(tx, &run).await?;
        sqlx::query(
            "UPDATE runs SET sweep_id = $1, sweep_index = $2, sweep_params = $3 WHERE id = $4",
        )
        .bind(sweep.id)
        .bind(index as i64)
        .bind(&member.params_json)
        .bind(run.id)
        .execute(&mut *tx)
        .await?;
    }
    Ok((sweep, true))
}

/// One sweep.
pub(crate) async fn sweep(pool: &Pool, id: i64) -> Result<Option<SweepRow>> {
    let row = sqlx::query(&format!("SELECT {SWEEP_COLUMNS} FROM sweeps WHERE id = $1"))
        .bind(id)
        .fetch_optional(pool)
        .await?;
    row.as_ref().map(sweep_from_row).transpose()
}

/// A page of sweeps, newest first.
pub(crate) async fn sweeps(
    pool: &Pool,
    owner: Option<&str>,
    before_id: Option<i64>,
    limit: u32,
) -> Result<Vec<SweepRow>> {
    // each present filter a plain comparison (not `$1 IS NULL OR …`, which keeps the
    // planner off the owner's index), as the run list does (`queue::list_sql`)
    let condition = match (owner.is_some(), before_id.is_some()) {
        (true, true) => "WHERE owner = $1 AND id < $2 ",
        (true, false) => "WHERE owner = $1 ",
        (false, true) => "WHERE id < $1 ",
        (false, false) => "",
    };
    let placeholders = usize::from(owner.is_some()) + usize::from(before_id.is_some());
    let sql = format!(
        "SELECT {SWEEP_COLUMNS} FROM sweeps {condition}ORDER BY id DESC LIMIT ${}",
        placeholders + 1
    );
    let mut query = sqlx::query(&sql);
    if let Some(owner) = owner {
        query = query.bind(owner);
    }
    if let Some(before_id) = before_id {
        query = query.bind(before_id);
    }
    let rows = query.bind(i64::from(limit)).fetch_all(pool).await?;
    rows.iter().map(sweep_from_row).collect()
}

/// The members of a sweep, by index.
pub(crate) async fn members(pool: &Pool, sweep_id: i64) -> Result<Vec<SweepMemberRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {RUN_COLUMNS} FROM runs WHERE sweep_id = $1 ORDER BY sweep_index"
    ))
    .bind(sweep_id)
    .fetch_all(pool)
    .await?;
    rows.iter()
        .map(|row| {
            let run = run_from_row(row)?;
            let index = run.sweep.as_ref().map_or(0, |s| s.index);
            Ok(SweepMemberRow { index, run })
        })
        .collect()
}

/// Members of a sweep by state.
pub(crate) async fn counts(pool: &Pool, sweep_id: i64) -> Result<Vec<(RunState, u32)>> {
    let rows = sqlx::query("SELECT state, COUNT(*) FROM runs WHERE sweep_id = $1 GROUP BY state")
        .bind(sweep_id)
        .fetch_all(pool)
        .await?;
    rows.iter()
        .map(|row| {
            let state: String = row.try_get(0)?;
            let state = RunState::parse(&state)
                .ok_or_else(|| StoreError::Corrupt(format!("state {state:?}")))?;
            Ok((state, row.try_get::<i64, _>(1)? as u32))
        })
        .collect()
}

/// Requests a cancel of every queued or running member; the members it changed.
pub(crate) async fn cancel_in_tx(tx: &mut Conn, sweep_id: i64) -> Result<Vec<i64>> {
    let ids: Vec<i64> = sqlx::query_scalar(
        "SELECT id FROM runs WHERE sweep_id = $1 AND state IN ('queued', 'running') \
         ORDER BY sweep_index",
    )
    .bind(sweep_id)
    .fetch_all(&mut *tx)
    .await?;
    let mut changed = Vec::new();
    for id in ids {
        if cancel_in(tx, id).await? {
            changed.push(id);
        }
    }
    Ok(changed)
}

/// Puts every cancelled (`Resume`) or failed (`RetryFailed`) member back in the queue; the
/// members it changed.
pub(crate) async fn requeue_in_tx(
    tx: &mut Conn,
    sweep_id: i64,
    how: SweepRequeue,
) -> Result<Vec<i64>> {
    let (state, verb) = match how {
        SweepRequeue::Resume => ("cancelled", "resumed"),
        SweepRequeue::RetryFailed => ("failed", "retried"),
    };
    let ids: Vec<i64> = sqlx::query_scalar(
        "SELECT id FROM runs WHERE sweep_id = $1 AND state = $2 ORDER BY sweep_index",
    )
    .bind(sweep_id)
    .bind(state)
    .fetch_all(&mut *tx)
    .await?;
    for id in &ids {
        requeue_in(tx, *id, WithoutCheckpoint::SweepStart(verb)).await?;
    }
    Ok(ids)
}
