//! Sweeps (their SQL: `store/sql/sweeps.rs`): a sweep row and its members, which are ordinary
//! runs that name their sweep, index and values.

use shearflow_protocol::RunState;

use super::{Result, RunRow, Store, read, write_tx};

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
        write_tx!(self, |tx, sql| sql::sweeps::submit_in_tx(tx, new).await)
    }

    /// One sweep.
    pub async fn sweep(&self, id: i64) -> Result<Option<SweepRow>> {
        read!(self, |pool, sql| sql::sweeps::sweep(pool, id).await)
    }

    /// A page of sweeps, newest first: this owner's (every owner's with `None`), ids below
    /// `before_id`.
    pub async fn sweeps(
        &self,
        owner: Option<&str>,
        before_id: Option<i64>,
        limit: u32,
    ) -> Result<Vec<SweepRow>> {
        read!(self, |pool, sql| sql::sweeps::sweeps(
            pool, owner, before_id, limit
        )
        .await)
    }

    /// The members of a sweep, by index.
    pub async fn sweep_members(&self, sweep_id: i64) -> Result<Vec<SweepMemberRow>> {
        read!(self, |pool, sql| sql::sweeps::members(pool, sweep_id).await)
    }

    /// Members of a sweep by state.
    pub async fn sweep_counts(&self, sweep_id: i64) -> Result<Vec<(RunState, u32)>> {
        read!(self, |pool, sql| sql::sweeps::counts(pool, sweep_id).await)
    }

    /// Requests a cancel of every queued or running member of a sweep, in one transaction
    /// (as [`Store::cancel`] does for one run); the members it changed.
    pub async fn cancel_sweep(&self, sweep_id: i64) -> Result<Vec<i64>> {
        write_tx!(self, |tx, sql| sql::sweeps::cancel_in_tx(tx, sweep_id)
            .await)
    }

    /// Puts every cancelled (`Resume`) or failed (`RetryFailed`) member of a sweep back in the
    /// queue, in one transaction: each continues from its newest checkpoint, or starts again
    /// from t = 0 where it has none. The members it changed.
    pub async fn requeue_sweep(&self, sweep_id: i64, how: SweepRequeue) -> Result<Vec<i64>> {
        write_tx!(self, |tx, sql| sql::sweeps::requeue_in_tx(
            tx, sweep_id, how
        )
        .await)
    }
}
