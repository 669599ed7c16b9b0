//! Wire types of the shearflow service: what `shearflow-server` answers, what
//! `shearflow-worker` and the CLI send and read. Serde and OpenAPI schemas only; no I/O.
//!
//! JSON is snake_case; states and reasons are lowercase strings; times are RFC 3339 (UTC).
//! The worker protocol carries the lease token in the [`LEASE_TOKEN_HEADER`] header of every
//! write.
//!
//! # How the worker protocol evolves
//!
//! Workers and the server are upgraded apart (a Slurm array keeps its binary for days), so
//! the worker protocol changes only by adding fields that may be absent, and each side
//! ignores the fields it does not know: no worker→server body (nor the checkpoint upload's
//! query) denies unknown fields, at any depth ([`LeaseRequest`], [`WorkerCapacity`],
//! [`Calibration`], [`WorkerInfo`], [`AttemptStarted`], [`Heartbeat`], [`StorageWait`],
//! [`ProgressBatch`], [`CompleteRequest`], [`FailRequest`], [`LeaseRefusal`]), and the
//! server's answers to workers ([`LeaseGrant`], [`HeartbeatReply`], [`Accepted`],
//! [`ArtifactView`]) deny none either. A new variant or enum value (a [`WorkerOutcome`] the
//! server does not know) is refused: a server cannot act on an ending it does not know.
//! What a user writes keeps refusing unknown fields, so that a typo is caught: the case
//! ([`shearflow_api::Case`]) and [`SweepRequest`], and the resolved case inside a grant (a
//! field an older worker does not know is a feature it would not run: the worker refuses
//! such a grant, `POST .../refuse`, so that the run is requeued without a lost lease).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

mod estimate;
mod provenance;
mod sweep;
pub use estimate::*;
pub use provenance::*;
/// The record of a blow-up, defined once by the solver that detects it and carried as it is
/// by [`WorkerOutcome::Diverged`], [`RunOutcome::Diverged`] and [`SolverOutcome::Diverged`].
pub use shearflow_solver::Divergence;
/// The solver's sample of a run, defined once and carried by [`ProgressSample`].
pub use shearflow_solver::Sample;
pub use sweep::*;

/// Header that carries the lease token on every worker write.
pub const LEASE_TOKEN_HEADER: &str = "lease-token";
/// Header that carries the BLAKE3 hash (`blake3:<hex>`) of an uploaded artifact.
pub const CONTENT_HASH_HEADER: &str = "content-blake3";
/// Media type of every error answer (RFC 9457).
pub const PROBLEM_JSON: &str = "application/problem+json";

/// Lifecycle state of a run. The outcome (why it ended) is kept apart, in [`RunOutcome`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Waiting for a worker.
    Queued,
    /// Held by a worker under a live lease.
    Running,
    /// Reached `t_end`; the artifacts are complete.
    Succeeded,
    /// Ended without reaching `t_end`; the outcome says why.
    Failed,
    /// Cancelled on request.
    Cancelled,
}

impl RunState {
    /// Every state, in lifecycle order.
    pub const ALL: [RunState; 5] = [
        RunState::Queued,
        RunState::Running,
        RunState::Succeeded,
        RunState::Failed,
        RunState::Cancelled,
    ];

    /// The lowercase name, as stored and sent.
    pub fn as_str(self) -> &'static str {
        match self {
            RunState::Queued => "queued",
            RunState::Running => "running",
            RunState::Succeeded => "succeeded",
            RunState::Failed => "failed",
            RunState::Cancelled => "cancelled",
        }
    }

    /// The state named `s`, if any.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|state| state.as_str() == s)
    }

    /// Whether no transition leaves this state.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            RunState::Succeeded | RunState::Failed | RunState::Cancelled
        )
    }
}

/// Why a run ended (or, for `completed`, that it ended well).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum RunOutcome {
    /// Reached `t_end`.
    Completed,
    /// Stopped on a cancel request.
    Cancelled {
        /// Who cancelled it: `user` (while queued, by the worker on request, or by the
        /// reaper when the worker vanished after the request; that attempt's exit is
        /// `lease_expired`).
        by: String,
    },
    /// A field blew up.
    Diverged(#[schema(inline)] Divergence),
    /// The worker could not plan the case (e.g. less memory than the server assumed).
    Invalid {
        /// Every problem, with its JSON pointer.
        problems: Vec<FieldProblem>,
    },
    /// The worker failed for a reason of its own.
    WorkerError {
        /// What the worker said.
        message: String,
    },
    /// Its lease expired too often (workers vanished repeatedly).
    LeaseLostTooOften {
        /// Leases lost.
        lost_leases: u32,
    },
}

/// One progress sample: the numbers of one `series.csv` row (made by
/// `shearflow_runner::progress_sample`, from which the row is written too): the solver's
/// [`Sample`] as it is (its fields sit at the top level of the JSON object), and the particle
/// means.
#[derive(Default, Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProgressSample {
    /// Time, steps and the fluid's diagnostics.
    #[serde(flatten)]
    pub sample: Sample,
    /// Mean over the particles of |y_p| (absent without particles).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_abs_yp: Option<f64>,
    /// Mean over the particles of |p_x|.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_abs_px: Option<f64>,
    /// Mean over the particles of |p_y|.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_abs_py: Option<f64>,
    /// Mean over the particles of |p_z|.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_abs_pz: Option<f64>,
    /// The axis component p_z of the single particle (present when there is exactly one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pz: Option<f64>,
}

/// One attempt at a run: one lease granted to one worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AttemptView {
    /// 1 for the first lease, then one more per lease.
    pub attempt: u32,
    /// The worker's id.
    pub worker: String,
    /// The worker's host name.
    pub host: String,
    /// When the lease was granted.
    pub started_at: String,
    /// When the attempt ended, if it has.
    pub ended_at: Option<String>,
    /// How it ended: `completed`, `failed`, `cancelled`, `released`, `lease_expired`,
    /// `refused` (the worker could not hold the run and gave the lease back before it
    /// allocated anything).
    pub exit: Option<String>,
    /// For exit `refused`: what the worker could not hold.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exit_reason: Option<String>,
    /// The checkpoint this attempt resumed from (as its worker reported after verifying it);
    /// absent when it started from the initial state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resumed_from: Option<CheckpointRef>,
}

/// Links from a run to its resources.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunLinks {
    /// This run.
    #[serde(rename = "self")]
    pub this: String,
    /// Its server-sent events.
    pub events: String,
    /// Its artifacts.
    pub artifacts: String,
    /// Its provenance.
    pub provenance: String,
    /// Where to POST a cancel request.
    pub cancel: String,
    /// Where to POST a resume request (a cancelled or failed run, from its newest checkpoint).
    pub resume: String,
    /// The run as one archive: outputs and an RO-Crate `ro-crate-metadata.json`.
    pub bundle: String,
}

impl RunLinks {
    /// The links of run `id`.
    pub fn of(id: i64) -> Self {
        let this = format!("/v1/runs/{id}");
        Self {
            events: format!("{this}/events"),
            artifacts: format!("{this}/artifacts"),
            provenance: format!("{this}/provenance"),
            cancel: format!("{this}/cancel"),
            resume: format!("{this}/resume"),
            bundle: format!("{this}/bundle"),
            this,
        }
    }
}

/// A run as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunView {
    /// The run's id.
    pub id: i64,
    /// The case's `name`, if it has one.
    pub name: Option<String>,
    /// The user who submitted it.
    pub owner: String,
    /// Lifecycle state.
    pub state: RunState,
    /// Why it ended, once it has.
    pub outcome: Option<RunOutcome>,
    /// Whether a cancel was requested (and not yet carried out).
    pub cancel_requested: bool,
    /// Attempts so far (0 while first queued).
    pub attempt: u32,
    /// Leases that expired without the worker finishing.
    pub lost_leases: u32,
    /// `blake3:` hash of the resolved case: the run's identity.
    pub case_hash: String,
    /// When it was submitted.
    pub created_at: String,
    /// When its current (or last) attempt started.
    pub started_at: Option<String>,
    /// When it reached a terminal state.
    pub ended_at: Option<String>,
    /// The latest progress sample.
    pub progress: Option<ProgressSample>,
    /// The simulated time the run ends at (the case's `run.t_end`); null only if the stored
    /// case does not read back.
    #[serde(default)]
    pub t_end: Option<f64>,
    /// Estimated wall-clock seconds to the end, while running with progress (null
    /// otherwise): the simulated
    /// time left over the current attempt's rate so far (simulated time advanced since the
    /// attempt's start, or since the checkpoint it resumed from, over the wall time since
    /// its lease).
    #[serde(default)]
    pub eta_seconds: Option<f64>,
    /// Every attempt, oldest first.
    pub attempts: Vec<AttemptView>,
    /// What planning the case accepted but warns about, e.g. a fixed `dt` above the
    /// particle-coupling accuracy bound, with the error measured there (docs/case-format.md);
    /// empty for most runs.
    #[serde(default)]
    pub warnings: Vec<FieldWarning>,
    /// The memory the run needs, in bytes, as planned at submit (absent for runs submitted
    /// before the server recorded it). Only a worker that announces at least this much is
    /// leased the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_bytes: Option<u64>,
    /// Why a queued run is not leased: no live worker, none that can hold it (too little
    /// memory), or every one that could refused it. Absent when a live worker can take it
    /// (it then waits only for one to be free) and for runs that are not queued.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub queued_reason: Option<String>,
    /// While running: what the worker could not store yet (the server's store full or
    /// unwritable, 507, or not reached) and keeps retrying, as its latest heartbeat reported
    /// it. Absent when every upload was stored and for runs that are not running.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub storage: Option<RunStorage>,
    /// Related resources.
    pub links: RunLinks,
    /// The sweep this run is a member of, with the values it takes (absent for a run
    /// submitted on its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep: Option<RunSweep>,
    /// The run this one extends (`POST /v1/runs/{id}/extend`): its case is that run's moved
    /// to a later `t_end`, and its first attempt resumes from that run's newest checkpoint
    /// before its end (absent for a run submitted as a case).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extends: Option<i64>,
}

/// The body of `POST /v1/runs/{id}/extend`: how far to continue the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ExtendRequest {
    /// The new end, later than the run's `t_end`; every run-control limit of a case holds
    /// for it (samples, checkpoints, snapshots, steps at the run's time step).
    pub t_end: f64,
}

/// A running run waiting for storage: uploads its worker keeps (in the attempt's folder) and
/// retries with backoff because the server could not store them (docs/artifacts.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunStorage {
    /// Uploads waiting: the newest checkpoint (older ones waiting are dropped), field
    /// snapshots, and at the end the outputs.
    pub pending_uploads: u32,
    /// The worker's latest failed try, e.g. the server's 507 `storage-full` problem.
    pub last_error: String,
    /// When the first of these tries failed (server clock: the heartbeat's arrival less the
    /// time the worker says it has been waiting).
    pub since: String,
    /// When the worker last reported it (server clock).
    pub reported_at: String,
}

/// One page of runs, newest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunList {
    /// The runs of this page.
    pub runs: Vec<RunView>,
    /// Pass as `cursor` to get the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// What an artifact is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ArtifactKind {
    /// An output of the contract (`series.csv`, `particles.csv`, `provenance.json`).
    #[default]
    Output,
    /// A solver checkpoint (`ckpt-{step:012}.sfck`); the newest few of a run are kept.
    Checkpoint,
}

impl ArtifactKind {
    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            ArtifactKind::Output => "output",
            ArtifactKind::Checkpoint => "checkpoint",
        }
    }

    /// The kind named `s`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "output" => Some(ArtifactKind::Output),
            "checkpoint" => Some(ArtifactKind::Checkpoint),
            _ => None,
        }
    }
}

/// One stored output or checkpoint of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ArtifactView {
    /// File name (`series.csv`, `provenance.json`, `ckpt-000000000120.sfck`).
    pub name: String,
    /// Output or checkpoint.
    #[serde(default)]
    pub kind: ArtifactKind,
    /// For a checkpoint: the step it holds the state after.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u64>,
    /// For a checkpoint: the simulated time it holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<f64>,
    /// Size in bytes.
    pub bytes: u64,
    /// `blake3:` + hex of the content; also the download's ETag.
    pub blake3: String,
    /// The attempt that produced it.
    pub attempt: u32,
    /// Where to download it.
    pub href: String,
}

/// The artifacts of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ArtifactList {
    /// Every artifact, by name.
    pub artifacts: Vec<ArtifactView>,
}

/// A stored checkpoint, as the lease grant and the attempt records name it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CheckpointRef {
    /// Artifact name (`ckpt-{step:012}.sfck`).
    pub name: String,
    /// The step it holds the state after.
    pub step: u64,
    /// The simulated time it holds.
    pub t: f64,
    /// Size in bytes.
    pub bytes: u64,
    /// `blake3:` + hex of the file.
    pub blake3: String,
    /// The attempt that wrote it.
    pub attempt: u32,
}

/// One event of a run's log, as stored and as sent over SSE. The SSE `event:` field is the
/// variant's name (`state`, `progress`, `cancel_requested`, `artifact`, `end`), `data:` is the
/// JSON of its fields and `id:` is the per-run sequence number.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", content = "data", rename_all = "snake_case")]
pub enum RunEvent {
    /// A state transition.
    State(StateChange),
    /// A progress sample.
    Progress(ProgressSample),
    /// A cancel was requested while the run was running.
    CancelRequested(CancelRequested),
    /// An artifact was stored.
    Artifact(ArtifactStored),
    /// The run reached a terminal state: the last event of the stream, unless the run is
    /// resumed later (its next attempt's events then follow in the same log and stream).
    End(RunEnded),
}

impl RunEvent {
    /// The SSE event name.
    pub fn kind(&self) -> &'static str {
        match self {
            RunEvent::State(_) => "state",
            RunEvent::Progress(_) => "progress",
            RunEvent::CancelRequested(_) => "cancel_requested",
            RunEvent::Artifact(_) => "artifact",
            RunEvent::End(_) => "end",
        }
    }

    /// The JSON of the event's fields (the SSE `data:`).
    pub fn data_json(&self) -> String {
        let result = match self {
            RunEvent::State(x) => serde_json::to_string(x),
            RunEvent::Progress(x) => serde_json::to_string(x),
            RunEvent::CancelRequested(x) => serde_json::to_string(x),
            RunEvent::Artifact(x) => serde_json::to_string(x),
            RunEvent::End(x) => serde_json::to_string(x),
        };
        result.expect("event data serialises")
    }

    /// The event named `kind` with fields `data`, as read back from the log or a stream.
    pub fn from_parts(kind: &str, data: &str) -> Result<Self, serde_json::Error> {
        let value = serde_json::json!({
            "kind": kind,
            "data": serde_json::from_str::<serde_json::Value>(data)?,
        });
        serde_json::from_value(value)
    }
}

/// Events of a run's log about its checkpoints. They share the log, the sequence numbers and
/// the SSE stream with [`RunEvent`] (same `kind`/`data` encoding) but are kept in their own
/// enum so that clients matching every `RunEvent` keep compiling; such clients skip these
/// (their `RunEvent::from_parts` fails on the unknown name).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", content = "data", rename_all = "snake_case")]
pub enum CheckpointEvent {
    /// A checkpoint was stored (registered as an artifact of the attempt).
    Checkpoint(CheckpointRef),
    /// A worker found a stored checkpoint invalid and passed over it for an older one.
    CheckpointSkipped(CheckpointSkipped),
    /// An attempt resumed from a checkpoint.
    Restored(Restored),
}

impl CheckpointEvent {
    /// The SSE event name.
    pub fn kind(&self) -> &'static str {
        match self {
            CheckpointEvent::Checkpoint(_) => "checkpoint",
            CheckpointEvent::CheckpointSkipped(_) => "checkpoint_skipped",
            CheckpointEvent::Restored(_) => "restored",
        }
    }

    /// The JSON of the event's fields (the SSE `data:`).
    pub fn data_json(&self) -> String {
        let result = match self {
            CheckpointEvent::Checkpoint(x) => serde_json::to_string(x),
            CheckpointEvent::CheckpointSkipped(x) => serde_json::to_string(x),
            CheckpointEvent::Restored(x) => serde_json::to_string(x),
        };
        result.expect("event data serialises")
    }
}

/// Any event of a run's log: what the SSE stream and the log replay carry.
#[derive(Debug, Clone, PartialEq)]
pub enum LogEvent {
    /// Lifecycle, progress, artifacts, the end.
    Run(RunEvent),
    /// Checkpoints stored, skipped, restored.
    Checkpoint(CheckpointEvent),
}

impl LogEvent {
    /// The SSE event name.
    pub fn kind(&self) -> &'static str {
        match self {
            LogEvent::Run(e) => e.kind(),
            LogEvent::Checkpoint(e) => e.kind(),
        }
    }

    /// The JSON of the event's fields.
    pub fn data_json(&self) -> String {
        match self {
            LogEvent::Run(e) => e.data_json(),
            LogEvent::Checkpoint(e) => e.data_json(),
        }
    }

    /// The event named `kind` with fields `data`.
    pub fn from_parts(kind: &str, data: &str) -> Result<Self, serde_json::Error> {
        let value = serde_json::json!({
            "kind": kind,
            "data": serde_json::from_str::<serde_json::Value>(data)?,
        });
        match kind {
            "checkpoint" | "checkpoint_skipped" | "restored" => {
                serde_json::from_value(value).map(LogEvent::Checkpoint)
            }
            _ => serde_json::from_value(value).map(LogEvent::Run),
        }
    }

    /// Whether this is the `end` event.
    pub fn is_end(&self) -> bool {
        matches!(self, LogEvent::Run(RunEvent::End(_)))
    }
}

impl From<RunEvent> for LogEvent {
    fn from(e: RunEvent) -> Self {
        LogEvent::Run(e)
    }
}

impl From<CheckpointEvent> for LogEvent {
    fn from(e: CheckpointEvent) -> Self {
        LogEvent::Checkpoint(e)
    }
}

/// A checkpoint a worker passed over.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CheckpointSkipped {
    /// Artifact name.
    pub name: String,
    /// Its step.
    pub step: u64,
    /// Why: a hash mismatch on download, a server that refused to serve a corrupt blob, or
    /// the solver's verification error.
    pub reason: String,
    /// The attempt that skipped it.
    pub attempt: u32,
}

/// An attempt resumed from a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Restored {
    /// The attempt.
    pub attempt: u32,
    /// The checkpoint.
    pub checkpoint: CheckpointRef,
}

/// A state transition of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StateChange {
    /// The state before (absent for the first event, the submission).
    pub from: Option<RunState>,
    /// The state after.
    pub to: RunState,
    /// Why: `submitted`, `leased`, `completed`, `cancel_requested`, `lease_expired`,
    /// `released`, `refused` (the worker could not hold the run), `failed`.
    pub reason: String,
    /// The attempt the transition belongs to.
    pub attempt: u32,
    /// When (RFC 3339).
    pub at: String,
}

/// A cancel request reached a running run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CancelRequested {
    /// When (RFC 3339).
    pub at: String,
}

/// An artifact was stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ArtifactStored {
    /// File name.
    pub name: String,
    /// Size in bytes.
    pub bytes: u64,
    /// `blake3:` + hex.
    pub blake3: String,
}

/// The run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunEnded {
    /// The terminal state.
    pub state: RunState,
    /// Why.
    pub outcome: RunOutcome,
}

/// An error answer (`application/problem+json`, RFC 9457), with every field problem listed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProblemDetails {
    /// A URI naming the kind of problem, e.g. `/problems/invalid-case`.
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the kind.
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    /// What went wrong this time.
    pub detail: String,
    /// One entry per field, with its JSON pointer (may be empty).
    #[serde(default)]
    pub problems: Vec<FieldProblem>,
}

/// One thing wrong with a field of the request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct FieldProblem {
    /// RFC 6901 JSON pointer into the document (empty: the whole document).
    pub pointer: String,
    /// Why it is refused.
    pub message: String,
}

impl From<shearflow_api::Problem> for FieldProblem {
    fn from(p: shearflow_api::Problem) -> Self {
        Self {
            pointer: p.pointer,
            message: p.message,
        }
    }
}

/// Something about a field of the case that planning accepted but a user should know.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct FieldWarning {
    /// RFC 6901 JSON pointer into the case, e.g. `/numerics/dt`.
    pub pointer: String,
    /// What it means for the run.
    pub message: String,
}

/// Health of the server. Answered with 200 whenever the database answers, `degraded`
/// included: the server itself is fine (it queues and serves), so a probe must not restart
/// it or take it out of service for want of workers (docs/service.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok` when the database answers and a worker is live; `degraded` when the database
    /// answers but something in `warnings` keeps runs from progressing (no live worker).
    pub status: String,
    /// The server's version.
    pub version: String,
    /// Workers live now (see `GET /v1/workers` for the window).
    #[serde(default)]
    pub live_workers: u64,
    /// What makes the status `degraded`, e.g. `no live worker`; empty when `ok`.
    #[serde(default)]
    pub warnings: Vec<String>,
}

/// What a worker offers a run, announced with each lease request; the server leases it only
/// runs that fit (today: by memory).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorkerCapacity {
    /// Solver threads it runs a run on.
    pub cores: u32,
    /// Memory a run may use on it, in bytes: what the worker plans a granted run against
    /// (its available memory when it asks, or its configured limit).
    pub memory_bytes: u64,
    /// The worker's calibration (`shearflow bench --calibrate`): its measured speed per
    /// fluid model and grid, from which `POST /v1/estimates` answers. Recorded and listed,
    /// not used for leasing; absent where the worker has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<Calibration>,
}

/// A worker as the registry knows it (`GET /v1/workers`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorkerView {
    /// Its id (the `worker_id` of its lease requests, unique per process).
    pub id: String,
    /// Its host name.
    pub host: String,
    /// Whether it is live: seen (lease request, heartbeat) within the liveness window, or
    /// waiting in a lease request now.
    pub live: bool,
    /// The capacity announced with its latest lease request (absent: it announced none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capacity: Option<WorkerCapacity>,
    /// Its build and machine, as sent with its latest lease request.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<WorkerInfo>,
    /// The run it holds a live lease on, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_id: Option<i64>,
    /// Its first lease request (RFC 3339).
    pub first_seen: String,
    /// Its latest lease request or heartbeat (RFC 3339).
    pub last_seen: String,
}

/// The workers seen within the registry's retention, live ones first, then by last seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorkerList {
    /// At most 500 workers.
    pub workers: Vec<WorkerView>,
    /// Live workers (all of them, listed or not).
    pub live: u64,
    /// Workers in the registry (all of them, listed or not).
    pub total: u64,
    /// A worker is live when seen within this many milliseconds (the lease length) or
    /// while it waits in a lease request.
    pub liveness_window_ms: u64,
}

// ---------------------------------------------------------------------------------------------
// The worker protocol.

/// A worker asks for a run (`POST /v1/worker/lease`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LeaseRequest {
    /// The worker's id (unique per process).
    pub worker_id: String,
    /// The worker's host name.
    pub host: String,
    /// How long to wait for a run when none is queued, in milliseconds (at most 30 000).
    #[serde(default)]
    pub wait_ms: u64,
    /// The worker's build and machine, recorded with each attempt it gets.
    #[serde(default)]
    pub worker_info: Option<WorkerInfo>,
    /// What the worker offers a run: only runs that fit are leased to it. Absent (an older
    /// worker): any run, which the worker refuses if it cannot hold it.
    #[serde(default)]
    pub capacity: Option<WorkerCapacity>,
}

/// The build and machine of a worker (what the platform records per attempt).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorkerInfo {
    /// Solver version (crate version).
    pub version: String,
    /// Git commit of the worker's build.
    pub git_commit: String,
    /// Whether the build's tree differed from that commit.
    pub git_dirty: bool,
    /// Cargo profile of the build.
    pub profile: String,
    /// Target architecture.
    pub arch: String,
    /// SIMD target features compiled in.
    pub target_features: Vec<String>,
    /// CPU model name.
    pub cpu_model: String,
    /// Logical CPUs of the machine.
    pub logical_cpus: u32,
    /// Solver threads the worker uses.
    pub threads: u32,
}

/// A run granted to a worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LeaseGrant {
    /// The run.
    pub run_id: i64,
    /// The attempt this lease is (1, 2, ...).
    pub attempt: u32,
    /// Carry this in the `lease-token` header of every write for this run.
    pub lease_token: String,
    /// When the lease expires unless renewed (server clock).
    pub lease_expires_at: String,
    /// The lease's length, in milliseconds: a heartbeat renews it by this much.
    pub lease_ttl_ms: u64,
    /// How often to heartbeat, in milliseconds.
    pub heartbeat_interval_ms: u64,
    /// The resolved case (`ResolvedCase`, as `shearflow_api` defines it): planned by the
    /// server at submit for every limit that does not depend on a machine; the worker checks
    /// the rest (memory) against its own before it allocates.
    pub case: shearflow_api::ResolvedCase,
    /// The run's stored checkpoints, newest first: resume from the first that downloads
    /// with its hash and verifies, report the others skipped (`POST .../started`).
    #[serde(default)]
    pub checkpoints: Vec<CheckpointRef>,
    /// For an extension (`POST /v1/runs/{id}/extend`), the case hash of the run it
    /// continues: the checkpoints inherited from that run were written under it and are to
    /// be accepted (`RunPlan::continues`). Absent for every other run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continues: Option<String>,
}

/// What an attempt starts from (`POST /v1/worker/runs/{id}/started`), sent once the worker
/// has chosen and verified its checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AttemptStarted {
    /// Name of the checkpoint it resumes from (one of the grant's); absent: from the start.
    #[serde(default)]
    pub resumed_from: Option<String>,
    /// Checkpoints of the grant it passed over, newest first, each with the reason.
    #[serde(default)]
    pub skipped: Vec<SkippedCheckpoint>,
}

/// A checkpoint a worker passed over, as it reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SkippedCheckpoint {
    /// Artifact name (one of the grant's).
    pub name: String,
    /// Why it was not used.
    pub reason: String,
}

/// A heartbeat: renews the lease and reports how far the run is.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Heartbeat {
    /// Steps taken so far.
    #[serde(default)]
    pub step: Option<u64>,
    /// Simulated time reached.
    #[serde(default)]
    pub t: Option<f64>,
    /// Uploads the server could not store yet (507, or not reached) that the worker keeps and
    /// retries; absent once every upload is stored (which clears the run's `storage`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub storage: Option<StorageWait>,
}

/// What a worker is waiting to store (`Heartbeat::storage`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StorageWait {
    /// Uploads waiting.
    pub pending_uploads: u32,
    /// The latest failed try (the server keeps its first 500 characters).
    pub last_error: String,
    /// Milliseconds since the first failed try of this wait (the worker's monotonic clock:
    /// the server dates it on its own).
    pub waiting_ms: u64,
}

/// The answer to a heartbeat: the lease's new expiry, and whether to stop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HeartbeatReply {
    /// Stop at the next step, upload what was written and complete with `interrupted`.
    pub cancel_requested: bool,
    /// The lease's new expiry (server clock).
    pub lease_expires_at: String,
    /// The lease's length, in milliseconds.
    pub lease_ttl_ms: u64,
}

/// Progress samples, in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProgressBatch {
    /// At most 10 000 samples.
    pub samples: Vec<ProgressSample>,
}

/// How the solver's run ended, as the worker reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum WorkerOutcome {
    /// Reached `t_end`.
    Completed,
    /// Stopped on a cancel request (the worker's own stops use `release`).
    Interrupted,
    /// A field blew up.
    Diverged(#[schema(inline)] Divergence),
}

/// The worker's run ended (`POST /v1/worker/runs/{id}/complete`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CompleteRequest {
    /// How it ended.
    pub outcome: WorkerOutcome,
    /// Steps taken.
    pub steps: u64,
    /// Wall-clock seconds of the solver.
    pub wall_seconds: f64,
}

/// Why the worker gives a run up for good.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FailReason {
    /// The case cannot be planned on this worker.
    Invalid,
    /// Anything else (an output that cannot be written, ...).
    WorkerError,
}

/// The worker cannot run the run (`POST /v1/worker/runs/{id}/fail`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FailRequest {
    /// Why.
    pub reason: FailReason,
    /// What happened.
    pub message: String,
    /// For `invalid`: every problem.
    #[serde(default)]
    pub problems: Vec<FieldProblem>,
}

/// The worker cannot hold the run it was granted (`POST /v1/worker/runs/{id}/refuse`): the
/// run goes back to the queue without counting against it, and is not leased to this worker
/// again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LeaseRefusal {
    /// Why, e.g. `the run needs 2.00 GiB but 1.00 GiB are available` (at most 1000 bytes).
    pub message: String,
    /// What the worker offers now; it replaces the capacity of its lease request.
    #[serde(default)]
    pub capacity: Option<WorkerCapacity>,
}

/// What a worker write that was accepted answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Accepted {
    /// The run's state after the write.
    pub state: RunState,
    /// Whether a cancel has been requested.
    pub cancel_requested: bool,
}

// ---------------------------------------------------------------------------------------------
// Reading an SSE stream.

/// One server-sent event as read from a stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SseMessage {
    /// `id:` (the per-run sequence number), if given.
    pub id: Option<String>,
    /// `event:` (defaults to `message`).
    pub event: String,
    /// `data:` lines joined by newlines.
    pub data: String,
}

impl SseMessage {
    /// The run event this message carries.
    pub fn run_event(&self) -> Result<RunEvent, serde_json::Error> {
        RunEvent::from_parts(&self.event, &self.data)
    }

    /// The id as a sequence number.
    pub fn seq(&self) -> Option<i64> {
        self.id.as_deref().and_then(|s| s.parse().ok())
    }
}

/// An incremental parser of `text/event-stream` (the WHATWG rules, less `retry:`): feed it
/// bytes as they arrive, take whole events out. Comments (keep-alives) are counted.
#[derive(Debug, Default)]
pub struct SseParser {
    buffer: Vec<u8>,
    id: Option<String>,
    event: Option<String>,
    data: Option<String>,
    /// Comment lines (`: ...`) seen so far: keep-alives.
    pub comments: u64,
}

impl SseParser {
    /// Adds bytes; returns every event completed by them.
    pub fn feed(&mut self, bytes: &[u8]) -> Vec<SseMessage> {
        self.buffer.extend_from_slice(bytes);
        let mut out = Vec::new();
        while let Some(end) = self.buffer.iter().position(|b| *b == b'\n') {
            let mut line: Vec<u8> = self.buffer.drain(..=end).collect();
            line.pop();
            if line.last() == Some(&b'\r') {
                line.pop();
            }
            let line = String::from_utf8_lossy(&line).into_owned();
            if line.is_empty() {
                if let Some(data) = self.data.take() {
                    out.push(SseMessage {
                        id: self.id.take(),
                        event: self.event.take().unwrap_or_else(|| "message".into()),
                        data,
                    });
                } else {
                    self.event = None;
                }
                continue;
            }
            if line.starts_with(':') {
                self.comments += 1;
                continue;
            }
            let (field, value) = match line.split_once(':') {
                Some((f, v)) => (f.to_owned(), v.strip_prefix(' ').unwrap_or(v).to_owned()),
                None => (line.clone(), String::new()),
            };
            match field.as_str() {
                "id" => self.id = Some(value),
                "event" => self.event = Some(value),
                "data" => match &mut self.data {
                    Some(d) => {
                        d.push('\n');
                        d.push_str(&value);
                    }
                    None => self.data = Some(value),
                },
                _ => {}
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one `Divergence` is written inside each union exactly as the fields each used to
    /// declare: the tag, then time, step, field, cell, and `value` as `null` when not finite;
    /// read back from `null` or its absence as NaN.
    #[test]
    fn a_divergence_reads_and_writes_as_the_wire_has_it() {
        let d = |value| Divergence {
            time: 1.5,
            step: 7,
            field: "u".into(),
            cell: [1, 2, 3],
            value,
        };
        let body = r#""time":1.5,"step":7,"field":"u","cell":[1,2,3]"#;
        for (value, written) in [
            (-0.25, "-0.25"),
            (f64::NAN, "null"),
            (f64::INFINITY, "null"),
        ] {
            let end = format!(r#"{body},"value":{written}}}"#);
            assert_eq!(
                serde_json::to_string(&WorkerOutcome::Diverged(d(value))).unwrap(),
                format!(r#"{{"outcome":"diverged",{end}"#)
            );
            assert_eq!(
                serde_json::to_string(&RunOutcome::Diverged(d(value))).unwrap(),
                format!(r#"{{"reason":"diverged",{end}"#)
            );
            assert_eq!(
                serde_json::to_string(&SolverOutcome::Diverged(d(value))).unwrap(),
                format!(r#"{{"outcome":"diverged",{end}"#)
            );
        }
        let read = |json: &str| match serde_json::from_str::<RunOutcome>(json).unwrap() {
            RunOutcome::Diverged(d) => d,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            read(&format!(r#"{{"reason":"diverged",{body},"value":-0.25}}"#)),
            d(-0.25)
        );
        assert!(
            read(&format!(r#"{{"reason":"diverged",{body},"value":null}}"#))
                .value
                .is_nan()
        );
        assert!(
            read(&format!(r#"{{"reason":"diverged",{body}}}"#))
                .value
                .is_nan()
        );
        assert!(serde_json::from_str::<RunOutcome>(r#"{"reason":"diverged","time":1.5}"#).is_err());
    }

    #[test]
    fn sse_parser_splits_events_across_chunks() {
        let mut p = SseParser::default();
        assert!(
            p.feed(b": keep-alive\n\nid: 1\nevent: state\nda")
                .is_empty()
        );
        let events = p.feed(b"ta: {\"a\":1}\n\nid: 2\r\ndata: x\r\ndata: y\r\n\r\n");
        assert_eq!(events.len(), 2);
        assert_eq!(events[0].id.as_deref(), Some("1"));
        assert_eq!(events[0].event, "state");
        assert_eq!(events[0].data, "{\"a\":1}");
        assert_eq!(events[1].event, "message");
        assert_eq!(events[1].data, "x\ny");
        assert_eq!(p.comments, 1);
    }

    /// Adds `"x_newer": true` to every object of `v`, at any depth.
    fn with_unknown_fields(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(map) => {
                map.values_mut().for_each(with_unknown_fields);
                map.insert("x_newer".into(), serde_json::Value::Bool(true));
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(with_unknown_fields),
            _ => {}
        }
    }

    /// Parses `value` as `T` with an unknown field added to every object, and checks that it
    /// reads as the value itself.
    fn reads_past_unknown_fields<T>(value: &T)
    where
        T: Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug,
    {
        let mut json = serde_json::to_value(value).unwrap();
        with_unknown_fields(&mut json);
        let back: T = serde_json::from_value(json.clone())
            .unwrap_or_else(|e| panic!("{json} is refused: {e}"));
        assert_eq!(&back, value, "{json}");
    }

    /// The rule of the worker protocol's evolution (module doc): every worker→server body,
    /// at any depth, and every answer to a worker reads past fields it does not know; a
    /// sweep (user input) keeps refusing them.
    #[test]
    fn worker_bodies_ignore_unknown_fields_and_user_input_refuses_them() {
        let calibration = Calibration {
            format: CALIBRATION_FORMAT.into(),
            version: "1".into(),
            git_commit: "abc".into(),
            cpu_model: "c".into(),
            logical_cpus: 2,
            simd: "generic".into(),
            threads: 1,
            measured_at: "2026-12-24T00:00:00Z".into(),
            checkpoint_bytes_per_second: 1e9,
            points: vec![CalibrationPoint {
                model: "giesekus".into(),
                cells: 16,
                ns_per_cell_step: 50.0,
                sample_ns_per_cell: 5.0,
                setup_ns_per_cell: 100.0,
                particle_nodes: None,
                particle_ns_per_step: None,
            }],
            log_points: Vec::new(),
        };
        let capacity = WorkerCapacity {
            cores: 2,
            memory_bytes: 1 << 30,
            calibration: Some(calibration),
        };
        reads_past_unknown_fields(&LeaseRequest {
            worker_id: "w".into(),
            host: "h".into(),
            wait_ms: 10,
            worker_info: Some(WorkerInfo {
                version: "1".into(),
                git_commit: "abc".into(),
                git_dirty: false,
                profile: "release".into(),
                arch: "x86_64".into(),
                target_features: vec!["sse2".into()],
                cpu_model: "c".into(),
                logical_cpus: 2,
                threads: 1,
            }),
            capacity: Some(capacity.clone()),
        });
        reads_past_unknown_fields(&AttemptStarted {
            resumed_from: Some("ckpt-000000000010.sfck".into()),
            skipped: vec![SkippedCheckpoint {
                name: "ckpt-000000000020.sfck".into(),
                reason: "hash".into(),
            }],
        });
        reads_past_unknown_fields(&Heartbeat {
            step: Some(3),
            t: Some(0.5),
            storage: Some(StorageWait {
                pending_uploads: 2,
                last_error: "507".into(),
                waiting_ms: 1000,
            }),
        });
        reads_past_unknown_fields(&ProgressBatch {
            samples: vec![ProgressSample {
                sample: Sample {
                    t: 0.5,
                    step: 10,
                    ..Default::default()
                },
                mean_abs_yp: Some(0.1),
                ..Default::default()
            }],
        });
        for outcome in [
            WorkerOutcome::Completed,
            WorkerOutcome::Interrupted,
            WorkerOutcome::Diverged(Divergence {
                time: 1.0,
                step: 2,
                field: "u".into(),
                cell: [1, 2, 3],
                value: 0.5,
            }),
        ] {
            reads_past_unknown_fields(&CompleteRequest {
                outcome,
                steps: 2,
                wall_seconds: 0.5,
            });
        }
        reads_past_unknown_fields(&FailRequest {
            reason: FailReason::Invalid,
            message: "m".into(),
            problems: vec![FieldProblem {
                pointer: "/numerics/cells".into(),
                message: "too many".into(),
            }],
        });
        reads_past_unknown_fields(&LeaseRefusal {
            message: "m".into(),
            capacity: Some(capacity),
        });
        reads_past_unknown_fields(&HeartbeatReply {
            cancel_requested: true,
            lease_expires_at: "2026-12-24T00:00:00Z".into(),
            lease_ttl_ms: 30_000,
        });
        reads_past_unknown_fields(&Accepted {
            state: RunState::Running,
            cancel_requested: false,
        });

        // A new ending is not a new field: a server cannot act on one it does not know.
        let unknown: Result<CompleteRequest, _> = serde_json::from_value(serde_json::json!({
            "outcome": {"outcome": "exploded"}, "steps": 1, "wall_seconds": 0.0,
        }));
        assert!(unknown.is_err());

        // What a user writes still names a typo.
        let typo = serde_json::from_value::<SweepRequest>(serde_json::json!({
            "base": {}, "seed": [1],
        }))
        .unwrap_err();
        assert!(typo.to_string().contains("unknown field `seed`"), "{typo}");
        let typo =
            serde_json::from_value::<SweepWindow>(serde_json::json!({"t_form": 1.0})).unwrap_err();
        assert!(
            typo.to_string().contains("unknown field `t_form`"),
            "{typo}"
        );
    }

    #[test]
    fn run_events_round_trip_through_kind_and_data() {
        let event = RunEvent::Progress(ProgressSample {
            sample: Sample {
                t: 0.5,
                step: 10,
                wall_shear_stress: 1.0,
                n1: 0.25,
                max_divergence: 1e-12,
                min_eig_b: 1.0,
            },
            ..Default::default()
        });
        let back = RunEvent::from_parts(event.kind(), &event.data_json()).unwrap();
        assert_eq!(back, event);
        assert_eq!(RunState::parse("cancelled"), Some(RunState::Cancelled));
        assert!(RunState::Failed.is_terminal() && !RunState::Running.is_terminal());
    }
}
