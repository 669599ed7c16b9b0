//! Artifacts and checkpoints: the records of the blobs a worker uploaded under its lease (the
//! blobs themselves are files, `crate::blobs`), the checkpoints kept per run, what an attempt
//! resumed from.

use shearflow_protocol::{
    ArtifactKind, ArtifactStored, AttemptStarted, CheckpointEvent, CheckpointRef,
    CheckpointSkipped, Restored, RunEvent,
};
use sqlx::Row;

use super::events::append_event;
use super::queue::{current_attempt, fenced};
use super::{Conn, Pool};
use crate::clock::now_ms;
use crate::store::{ArtifactRow, Registered, Result, StoreError, json};

/// Largest `provenance.json` kept in an attempt's record, in bytes.
const MAX_SOLVER_PROVENANCE: usize = 1 << 20;

/// The checkpoints of a run, newest (highest step) first.
pub(crate) async fn checkpoints_in(conn: &mut Conn, run_id: i64) -> Result<Vec<CheckpointRef>> {
    let rows = sqlx::query(
        "SELECT name, step, t, bytes, blake3, attempt FROM artifacts \
         WHERE run_id = $1 AND kind = 'checkpoint' \
         ORDER BY step DESC NULLS LAST, created_at DESC",
    )
    .bind(run_id)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(CheckpointRef {
                name: row.try_get("name")?,
                step: row.try_get::<Option<i64>, _>("step")?.unwrap_or(0) as u64,
                t: row.try_get::<Option<f64>, _>("t")?.unwrap_or(0.0),
                bytes: row.try_get::<i64, _>("bytes")? as u64,
                blake3: row.try_get("blake3")?,
                attempt: row.try_get::<i64, _>("attempt")? as u32,
            })
        })
        .collect()
}

/// The same on a pooled connection.
pub(crate) async fn checkpoints(pool: &Pool, run_id: i64) -> Result<Vec<CheckpointRef>> {
    let mut conn = pool.acquire().await?;
    checkpoints_in(&mut conn, run_id).await
}

/// The artifacts of a run, by name (bytewise).
pub(crate) async fn artifacts(pool: &Pool, run_id: i64) -> Result<Vec<ArtifactRow>> {
    let rows = sqlx::query(
        "SELECT name, attempt, bytes, blake3, stored_as, kind, step, t FROM artifacts \
         WHERE run_id = $1 ORDER BY name",
    )
    .bind(run_id)
    .fetch_all(pool)
    .await?;
    rows.iter()
        .map(|row| {
            let kind: String = row.try_get("kind")?;
            Ok(ArtifactRow {
                name: row.try_get("name")?,
                kind: ArtifactKind::parse(&kind)
                    .ok_or_else(|| StoreError::Corrupt(format!("artifact kind {kind:?}")))?,
                step: row.try_get::<Option<i64>, _>("step")?.map(|s| s as u64),
                t: row.try_get("t")?,
                attempt: row.try_get::<i64, _>("attempt")? as u32,
                bytes: row.try_get::<i64, _>("bytes")? as u64,
                blake3: row.try_get("blake3")?,
                stored_as: row.try_get("stored_as")?,
            })
        })
        .collect()
}

/// Whether any artifact record names the blob at `stored_as`.
pub(crate) async fn blob_referenced(pool: &Pool, stored_as: &str) -> Result<bool> {
    let row = sqlx::query("SELECT 1 FROM artifacts WHERE stored_as = $1 LIMIT 1")
        .bind(stored_as)
        .fetch_optional(pool)
        .await?;
    Ok(row.is_some())
}

/// Registers an uploaded artifact under a lease (replacing one of the same name). A
/// checkpoint is announced as a `checkpoint` event and only the newest `keep_checkpoints` of
/// the run are kept; a `provenance.json` is also kept in the attempt's record.
pub(crate) async fn register_artifact_in(
    tx: &mut Conn,
    run_id: i64,
    token: &str,
    artifact: &ArtifactRow,
    keep_checkpoints: usize,
    solver_provenance: Option<&str>,
) -> Result<Registered> {
    let now = now_ms();
    let lease = fenced(tx, run_id, token, now).await?;
    let attempt = current_attempt(tx, run_id).await?;
    let replaced: Option<String> =
        sqlx::query("SELECT stored_as FROM artifacts WHERE run_id = $1 AND name = $2")
            .bind(run_id)
            .bind(&artifact.name)
            .fetch_optional(&mut *tx)
            .await?
            .map(|r| r.try_get(0))
            .transpose()?;
    sqlx::query(
        "INSERT INTO artifacts (run_id, name, attempt, bytes, blake3, stored_as, created_at, \
           kind, step, t) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
         ON CONFLICT (run_id, name) DO UPDATE SET attempt = excluded.attempt, \
           bytes = excluded.bytes, blake3 = excluded.blake3, stored_as = excluded.stored_as, \
           created_at = excluded.created_at, kind = excluded.kind, step = excluded.step, \
           t = excluded.t",
    )
    .bind(run_id)
    .bind(&artifact.name)
    .bind(i64::from(attempt))
    .bind(artifact.bytes as i64)
    .bind(&artifact.blake3)
    .bind(&artifact.stored_as)
    .bind(now)
    .bind(artifact.kind.as_str())
    .bind(artifact.step.map(|s| s as i64))
    .bind(artifact.t)
    .execute(&mut *tx)
    .await?;
    let mut dropped: Vec<String> = replaced.into_iter().collect();
    match artifact.kind {
        ArtifactKind::Checkpoint => {
            let checkpoint = CheckpointRef {
                name: artifact.name.clone(),
                step: artifact.step.unwrap_or(0),
                t: artifact.t.unwrap_or(0.0),
                bytes: artifact.bytes,
                blake3: artifact.blake3.clone(),
                attempt,
            };
            append_event(
                tx,
                run_id,
                &CheckpointEvent::Checkpoint(checkpoint).into(),
                now,
            )
            .await?;
            // Keep the newest few: by step, then by time of registration.
            let pruned = sqlx::query(
                "DELETE FROM artifacts WHERE run_id = $1 AND kind = 'checkpoint' AND name NOT IN \
                   (SELECT name FROM artifacts WHERE run_id = $1 AND kind = 'checkpoint' \
                    ORDER BY step DESC NULLS LAST, created_at DESC LIMIT $2) \
                 RETURNING stored_as",
            )
            .bind(run_id)
            .bind(keep_checkpoints.max(1) as i64)
            .fetch_all(&mut *tx)
            .await?;
            for row in pruned {
                dropped.push(row.try_get(0)?);
            }
        }
        ArtifactKind::Output => {
            append_event(
                tx,
                run_id,
                &RunEvent::Artifact(ArtifactStored {
                    name: artifact.name.clone(),
                    bytes: artifact.bytes,
                    blake3: artifact.blake3.clone(),
                })
                .into(),
                now,
            )
            .await?;
        }
    }
    if let Some(text) = solver_provenance.filter(|t| t.len() <= MAX_SOLVER_PROVENANCE) {
        sqlx::query(
            "UPDATE attempts SET solver_provenance = $1 WHERE run_id = $2 AND attempt = $3",
        )
        .bind(text)
        .bind(run_id)
        .bind(i64::from(attempt))
        .execute(&mut *tx)
        .await?;
    }
    // Blobs are shared by content: only those no record names any more go.
    let mut unreferenced = Vec::new();
    for stored_as in dropped {
        let still: i64 = sqlx::query("SELECT COUNT(*) FROM artifacts WHERE stored_as = $1")
            .bind(&stored_as)
            .fetch_one(&mut *tx)
            .await?
            .try_get(0)?;
        if still == 0 && !unreferenced.contains(&stored_as) {
            unreferenced.push(stored_as);
        }
    }
    Ok(Registered {
        lease,
        unreferenced,
    })
}

/// Records what an attempt starts from: the checkpoint it resumed from (a `restored` event)
/// and every checkpoint it passed over (a `checkpoint_skipped` event each).
pub(crate) async fn attempt_started_in(
    tx: &mut Conn,
    run_id: i64,
    token: &str,
    started: &AttemptStarted,
) -> Result<crate::store::LeaseState> {
    let now = now_ms();
    let lease = fenced(tx, run_id, token, now).await?;
    let attempt = current_attempt(tx, run_id).await?;
    let known = checkpoints_in(tx, run_id).await?;
    let find = |name: &str| {
        known
            .iter()
            .find(|c| c.name == name)
            .cloned()
            .ok_or_else(|| StoreError::Invalid(format!("run {run_id} has no checkpoint {name:?}")))
    };
    let mut skipped = Vec::new();
    for s in &started.skipped {
        let c = find(&s.name)?;
        skipped.push((c, s.reason.chars().take(2000).collect::<String>()));
    }
    let resumed = started.resumed_from.as_deref().map(find).transpose()?;
    for (c, reason) in skipped {
        let event = CheckpointEvent::CheckpointSkipped(CheckpointSkipped {
            name: c.name,
            step: c.step,
            reason,
            attempt,
        });
        append_event(tx, run_id, &event.into(), now).await?;
    }
    sqlx::query("UPDATE attempts SET resumed_from = $1 WHERE run_id = $2 AND attempt = $3")
        .bind(resumed.as_ref().map(json))
        .bind(run_id)
        .bind(i64::from(attempt))
        .execute(&mut *tx)
        .await?;
    if let Some(checkpoint) = resumed {
        let event = CheckpointEvent::Restored(Restored {
            attempt,
            checkpoint,
        });
        append_event(tx, run_id, &event.into(), now).await?;
    }
    Ok(lease)
}
