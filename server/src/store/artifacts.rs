//! Artifacts and checkpoints (their SQL: `store/sql/artifacts.rs`): the records of the blobs
//! workers upload (the blobs are files under the artifact folder, `crate::blobs`, on a path
//! every server of a shared database must see), the checkpoints kept per run, and what each
//! attempt recorded.

use shearflow_protocol::{ArtifactKind, AttemptStarted, AttemptView, CheckpointRef, WorkerInfo};

use super::{LeaseState, Result, Store, read, write_tx};

/// An attempt with everything the platform recorded about it.
#[derive(Debug, Clone, PartialEq)]
pub struct AttemptRecord {
    /// What the API shows.
    pub view: AttemptView,
    /// The worker's build and machine, as sent with its lease request.
    pub worker_info: Option<WorkerInfo>,
    /// The solver's `provenance.json` of this attempt, once uploaded.
    pub solver_provenance: Option<serde_json::Value>,
}

/// What registering an artifact did.
#[derive(Debug, Clone, PartialEq)]
pub struct Registered {
    /// The lease after the write.
    pub lease: LeaseState,
    /// Blob paths no record names any more (pruned checkpoints, replaced outputs): the
    /// caller removes them from the blob store.
    pub unreferenced: Vec<String>,
}

/// An artifact record.
#[derive(Debug, Clone, PartialEq)]
pub struct ArtifactRow {
    /// Name.
    pub name: String,
    /// Output or checkpoint.
    pub kind: ArtifactKind,
    /// A checkpoint's step.
    pub step: Option<u64>,
    /// A checkpoint's simulated time.
    pub t: Option<f64>,
    /// Attempt.
    pub attempt: u32,
    /// Size.
    pub bytes: u64,
    /// Hash.
    pub blake3: String,
    /// Path under the artifact folder.
    pub stored_as: String,
}

impl Store {
    /// Registers an uploaded artifact under a lease (replacing one of the same name). A
    /// checkpoint is announced as a `checkpoint` event and only the newest `keep_checkpoints`
    /// of the run are kept; a `provenance.json` is also kept in the attempt's record.
    pub async fn register_artifact(
        &self,
        run_id: i64,
        token: &str,
        artifact: &ArtifactRow,
        keep_checkpoints: usize,
        solver_provenance: Option<&str>,
    ) -> Result<Registered> {
        let (token, artifact, solver_provenance) = (
            token.to_owned(),
            artifact.clone(),
            solver_provenance.map(str::to_owned),
        );
        write_tx!(self, |tx, sql| {
            sql::artifacts::register_artifact_in(
                tx,
                run_id,
                &token,
                &artifact,
                keep_checkpoints,
                solver_provenance.as_deref(),
            )
            .await
        })
    }

    /// Records what an attempt starts from: the checkpoint it resumed from (a `restored`
    /// event) and every checkpoint it passed over (a `checkpoint_skipped` event each).
    pub async fn attempt_started(
        &self,
        run_id: i64,
        token: &str,
        started: &AttemptStarted,
    ) -> Result<LeaseState> {
        let (token, started) = (token.to_owned(), started.clone());
        write_tx!(self, |tx, sql| {
            sql::artifacts::attempt_started_in(tx, run_id, &token, &started).await
        })
    }

    /// Whether any artifact record names the blob at `stored_as` (SQLite: read on the writer
    /// connection, after the batch in progress).
    pub async fn blob_referenced(&self, stored_as: &str) -> Result<bool> {
        match &self.backend {
            super::Backend::Sqlite(db) => {
                super::sqlite::artifacts::blob_referenced(db.writer_pool(), stored_as).await
            }
            super::Backend::Postgres(db) => {
                super::postgres::artifacts::blob_referenced(db.pool(), stored_as).await
            }
        }
    }

    /// The checkpoints of a run, newest (highest step) first.
    pub async fn checkpoints(&self, run_id: i64) -> Result<Vec<CheckpointRef>> {
        read!(self, |pool, sql| sql::artifacts::checkpoints(pool, run_id)
            .await)
    }

    /// The artifacts of a run, by name.
    pub async fn artifacts(&self, run_id: i64) -> Result<Vec<ArtifactRow>> {
        read!(self, |pool, sql| sql::artifacts::artifacts(pool, run_id)
            .await)
    }
}
