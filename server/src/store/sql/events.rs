//! The per-run event log: appended by every state change, sample, artifact and checkpoint;
//! read by the event streams (`seq` is the SSE id, dense from 1 within a run).
//!
//! A write appends to a run's log only while it holds that run: in PostgreSQL its row lock
//! (the claim's `UPDATE`, the fence's or a cancel's `FOR UPDATE`, the insert of a new run),
//! so `MAX(seq) + 1` cannot be taken by two transactions at once; in SQLite the one writer.

use shearflow_protocol::{
    LogEvent, ProgressSample, RunEnded, RunEvent, RunOutcome, RunState, StateChange,
};
use sqlx::Row;

use super::{Conn, DbRow, Pool, notify};
use crate::clock::rfc3339;
use crate::store::{Result, StoreError, StoredEvent, parse_json};

/// Appends `event` to run `run_id`'s log (the caller holds the run) and announces it.
pub(crate) async fn append_event(
    tx: &mut Conn,
    run_id: i64,
    event: &LogEvent,
    now: i64,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO run_events (run_id, seq, kind, data, created_at) VALUES \
         ($1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM run_events WHERE run_id = $1), $2, $3, $4)",
    )
    .bind(run_id)
    .bind(event.kind())
    .bind(event.data_json())
    .bind(now)
    .execute(&mut *tx)
    .await?;
    let queued = matches!(
        event,
        LogEvent::Run(RunEvent::State(StateChange {
            to: RunState::Queued,
            ..
        }))
    );
    notify(tx, run_id, queued).await
}

/// Appends a state change.
pub(crate) async fn append_state(
    tx: &mut Conn,
    run_id: i64,
    from: Option<RunState>,
    to: RunState,
    reason: &str,
    attempt: u32,
    now: i64,
) -> Result<()> {
    let event = RunEvent::State(StateChange {
        from,
        to,
        reason: reason.into(),
        attempt,
        at: rfc3339(now),
    });
    append_event(tx, run_id, &event.into(), now).await
}

/// Appends the end of a run.
pub(crate) async fn append_end(
    tx: &mut Conn,
    run_id: i64,
    state: RunState,
    outcome: RunOutcome,
    now: i64,
) -> Result<()> {
    append_event(
        tx,
        run_id,
        &RunEvent::End(RunEnded { state, outcome }).into(),
        now,
    )
    .await
}

/// A `run_events` row (`seq`, `kind`, `data`) as a [`StoredEvent`].
fn stored_event(row: &DbRow) -> Result<StoredEvent> {
    let kind: String = row.try_get("kind")?;
    let data: String = row.try_get("data")?;
    Ok(StoredEvent {
        seq: row.try_get("seq")?,
        event: LogEvent::from_parts(&kind, &data)
            .map_err(|e| StoreError::Corrupt(format!("event {kind}: {e}")))?,
    })
}

/// Up to `limit` events of a run after `after_seq`, in order.
pub(crate) async fn events_after(
    pool: &Pool,
    run_id: i64,
    after_seq: i64,
    limit: u32,
) -> Result<Vec<StoredEvent>> {
    let rows = sqlx::query(
        "SELECT seq, kind, data FROM run_events WHERE run_id = $1 AND seq > $2 \
         ORDER BY seq LIMIT $3",
    )
    .bind(run_id)
    .bind(after_seq)
    .bind(i64::from(limit))
    .fetch_all(pool)
    .await?;
    rows.iter().map(stored_event).collect()
}

/// The newest event of a run's log.
pub(crate) async fn last_event(pool: &Pool, run_id: i64) -> Result<Option<StoredEvent>> {
    let row = sqlx::query(
        "SELECT seq, kind, data FROM run_events WHERE run_id = $1 ORDER BY seq DESC LIMIT 1",
    )
    .bind(run_id)
    .fetch_optional(pool)
    .await?;
    row.as_ref().map(stored_event).transpose()
}

/// Every progress sample of a run's log, in the order stored.
pub(crate) async fn progress_samples(pool: &Pool, run_id: i64) -> Result<Vec<ProgressSample>> {
    let rows: Vec<String> = sqlx::query_scalar(
        "SELECT data FROM run_events WHERE run_id = $1 AND kind = 'progress' ORDER BY seq",
    )
    .bind(run_id)
    .fetch_all(pool)
    .await?;
    rows.iter().map(|text| parse_json(text)).collect()
}

/// When run `run_id` last moved into the queue (its newest state event), ms.
pub(crate) async fn queued_at(tx: &mut Conn, run_id: i64) -> Result<Option<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT MAX(created_at) FROM run_events WHERE run_id = $1 AND kind = 'state'",
    )
    .bind(run_id)
    .fetch_one(&mut *tx)
    .await?)
}

/// Appends progress samples (the caller holds the run's lease) and keeps the last as the
/// run's latest.
pub(crate) async fn append_progress_in(
    tx: &mut Conn,
    run_id: i64,
    samples: &[ProgressSample],
    now: i64,
) -> Result<()> {
    for sample in samples {
        append_event(tx, run_id, &RunEvent::Progress(*sample).into(), now).await?;
    }
    if let Some(last) = samples.last() {
        sqlx::query("UPDATE runs SET progress = $1 WHERE id = $2")
            .bind(crate::store::json(last))
            .bind(run_id)
            .execute(&mut *tx)
            .await?;
    }
    Ok(())
}
