//! Sweeps in the store: a sweep row and its members, which are ordinary runs (inserted by the
//! run submission's own `submit_in`) that name their sweep, index and values.

use shearflow_protocol::{ProgressSample, RunState, RunSweep};
use sqlx::Row;
use sqlx::sqlite::SqliteRow;

use super::{
    OwnedNewRun, RUN_COLUMNS, Result, RunRow, Store, StoreError, WithoutCheckpoint, cancel_in,
    now_ms, parse_json, requeue_in, run_from_row, submit_in,
};

/// A sweep as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    /// Id.
    pub id: i64,
    /// Owner (principal name).
    pub owner: String,
    /// Name.
    pub name: Option<String>,
    /// The accepted request (`SweepRequest` JSON).
    pub request_json: String,
    /// The varied pointers, in column order.
    pub parameters: Vec<String>,
    /// The window of the time averages (`SweepWindow` JSON).
    pub window: shearflow_protocol::SweepWindow,
    /// Members.
    pub member_count: u32,
    /// Submitted, ms.
    pub created_at: i64,
}

/// A member of a new sweep, validated and planned as a run.
#[derive(Debug, Clone)]
pub struct NewMember {
    /// Case name.
    pub name: Option<String>,
    /// Resolved case, canonical JSON.
    pub case_json: String,
    /// Its hash.
    pub case_hash: String,
    /// Hash of the member's case document.
    pub request_hash: String,
    /// Memory the member needs, bytes (leased only to a worker that offers as much).
    pub memory_bytes: u64,
    /// The values it takes (JSON object, pointer to value).
    pub params_json: String,
}

/// A new sweep with every member, validated.
#[derive(Debug, Clone)]
pub struct NewSweep {
    /// Owner.
    pub owner: String,
    /// Name.
    pub name: Option<String>,
    /// The request (`SweepRequest` JSON).
    pub request_json: String,
    /// Its hash (to compare repeated idempotency keys).
    pub request_hash: String,
    /// The varied pointers (JSON array).
    pub parameters_json: String,
    /// The resolved window (`SweepWindow` JSON).
    pub window_json: String,
    /// The `Idempotency-Key` header.
    pub idempotency_key: Option<String>,
    /// The members, by index.
    pub members: Vec<NewMember>,
}

/// A member run with its place in the sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepMemberRow {
    /// Index in the sweep.
    pub index: u32,
    /// The run.
    pub run: RunRow,
}

const SWEEP_COLUMNS: &str =
    "id, owner, name, request_json, parameters, summary_window, member_count, created_at";

fn sweep_from_row(row: &SqliteRow) -> Result<SweepRow> {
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
pub(super) fn member_of(row: &SqliteRow) -> Result<Option<RunSweep>> {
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

/// How a sweep's members go back to the queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SweepRequeue {
    /// Every cancelled member.
    Resume,
    /// Every failed member.
    RetryFailed,
}

impl Store {
    /// Stores a sweep and all its members in one transaction, or returns the sweep an earlier
    /// request with the same idempotency key made (`false`: not newly created).
    pub async fn submit_sweep(&self, new: NewSweep) -> Result<(SweepRow, bool)> {
        self.write(move |conn| {
            Box::pin(async move {
                let tx = conn;
                if let Some(key) = new.idempotency_key.as_deref() {
                    let existing = sqlx::query(&format!(
                        "SELECT {SWEEP_COLUMNS}, request_hash FROM sweeps \
                         WHERE owner = ? AND idempotency_key = ?"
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
                     VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING {SWEEP_COLUMNS}"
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
                .fetch_one(&mut *tx)
                .await?;
                let sweep = sweep_from_row(&row)?;
                for (index, member) in new.members.into_iter().enumerate() {
                    let run = OwnedNewRun {
                        owner: new.owner.clone(),
                        name: member.name,
                        case_json: member.case_json,
                        case_hash: member.case_hash,
                        request_hash: member.request_hash,
                        idempotency_key: None,
                        memory_bytes: Some(member.memory_bytes.min(i64::MAX as u64) as i64),
                    };
                    let (run, _) = submit_in(tx, &run).await?;
                    sqlx::query(
                        "UPDATE runs SET sweep_id = ?, sweep_index = ?, sweep_params = ? \
                         WHERE id = ?",
                    )
                    .bind(sweep.id)
                    .bind(index as i64)
                    .bind(&member.params_json)
                    .bind(run.id)
                    .execute(&mut *tx)
                    .await?;
                }
                Ok((sweep, true))
            })
        })
        .await
    }

    /// One sweep.
    pub async fn sweep(&self, id: i64) -> Result<Option<SweepRow>> {
        let row = sqlx::query(&format!("SELECT {SWEEP_COLUMNS} FROM sweeps WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.as_ref().map(sweep_from_row).transpose()
    }

    /// A page of sweeps, newest first: this owner's (every owner's with `None`), ids below
    /// `before_id`.
    pub async fn sweeps(
        &self,
        owner: Option<&str>,
        before_id: Option<i64>,
        limit: u32,
    ) -> Result<Vec<SweepRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {SWEEP_COLUMNS} FROM sweeps WHERE (?1 IS NULL OR owner = ?1) \
             AND (?2 IS NULL OR id < ?2) ORDER BY id DESC LIMIT ?3"
        ))
        .bind(owner)
        .bind(before_id)
        .bind(i64::from(limit))
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(sweep_from_row).collect()
    }

    /// The members of a sweep, by index.
    pub async fn sweep_members(&self, sweep_id: i64) -> Result<Vec<SweepMemberRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {RUN_COLUMNS} FROM runs WHERE sweep_id = ? ORDER BY sweep_index"
        ))
        .bind(sweep_id)
        .fetch_all(&self.reader)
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
    pub async fn sweep_counts(&self, sweep_id: i64) -> Result<Vec<(RunState, u32)>> {
        let rows =
            sqlx::query("SELECT state, COUNT(*) FROM runs WHERE sweep_id = ? GROUP BY state")
                .bind(sweep_id)
                .fetch_all(&self.reader)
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

    /// Requests a cancel of every queued or running member of a sweep, in one transaction
    /// (as [`Store::cancel`] does for one run); the members it changed.
    pub async fn cancel_sweep(&self, sweep_id: i64) -> Result<Vec<i64>> {
        self.write(move |conn| {
            Box::pin(async move {
                let tx = conn;
                let ids: Vec<i64> = sqlx::query_scalar(
                    "SELECT id FROM runs WHERE sweep_id = ? AND state IN ('queued', 'running') \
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
            })
        })
        .await
    }

    /// Puts every cancelled (`Resume`) or failed (`RetryFailed`) member of a sweep back in the
    /// queue, in one transaction: each continues from its newest checkpoint, or starts again
    /// from t = 0 where it has none. The members it changed.
    pub async fn requeue_sweep(&self, sweep_id: i64, how: SweepRequeue) -> Result<Vec<i64>> {
        self.write(move |conn| {
            Box::pin(async move {
                let tx = conn;
                let (state, verb) = match how {
                    SweepRequeue::Resume => ("cancelled", "resumed"),
                    SweepRequeue::RetryFailed => ("failed", "retried"),
                };
                let ids: Vec<i64> = sqlx::query_scalar(
                    "SELECT id FROM runs WHERE sweep_id = ? AND state = ? ORDER BY sweep_index",
                )
                .bind(sweep_id)
                .bind(state)
                .fetch_all(&mut *tx)
                .await?;
                for id in &ids {
                    requeue_in(tx, *id, WithoutCheckpoint::SweepStart(verb)).await?;
                }
                Ok(ids)
            })
        })
        .await
    }

    /// Every progress sample of a run's log, in the order stored.
    pub async fn progress_samples(&self, run_id: i64) -> Result<Vec<ProgressSample>> {
        let rows: Vec<String> = sqlx::query_scalar(
            "SELECT data FROM run_events WHERE run_id = ? AND kind = 'progress' ORDER BY seq",
        )
        .bind(run_id)
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(|text| parse_json(text)).collect()
    }
}
