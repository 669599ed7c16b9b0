//! Wire types of provenance: the solver's `provenance.json` (an artifact of each attempt, as
//! `shearflow_runner::Provenance` writes it) and the platform's record of a run
//! (`GET /v1/runs/{id}/provenance`, which holds each attempt's solver provenance). Their
//! schemas are the OpenAPI document's; `server/tests/schemas.rs` checks real records against
//! them with every object closed (no property the document does not name), so a field added
//! on either side without the other fails that test. Unknown fields are accepted when read,
//! as in every answer of the service, so that a client reads a newer server's records.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use shearflow_api::ResolvedCase;
use utoipa::ToSchema;

use crate::{
    ArtifactView, CheckpointEvent, CheckpointRef, Divergence, RunOutcome, RunState, StateChange,
    WorkerInfo,
};

/// The solver's `provenance.json`: how one attempt's outputs were made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SolverProvenance {
    /// Format tag, `shearflow-provenance/1`.
    pub format: String,
    /// The resolved case (every default applied).
    pub case: ResolvedCase,
    /// `blake3:` hash of the resolved case's canonical JSON.
    pub case_hash: String,
    /// The plan: the resolved case, the model configuration, the scene, the time step and
    /// every stability limit, warnings, the step and sample counts, and the solver's stages
    /// and fields (`shearflow_runner::RunPlan`).
    #[schema(value_type = Object)]
    pub plan: serde_json::Value,
    /// The build.
    pub build: BuildInfo,
    /// The machine.
    pub host: HostInfo,
    /// Threads the solver used.
    pub threads: u64,
    /// Start time (RFC 3339, UTC).
    pub started_at: String,
    /// End time (RFC 3339, UTC).
    pub ended_at: String,
    /// Wall-clock seconds.
    pub wall_seconds: f64,
    /// Steps taken.
    pub steps: u64,
    /// Simulated time reached, in units of H/U_c.
    pub t: f64,
    /// How the run ended.
    pub outcome: SolverOutcome,
    /// Every output file but this one, by name, with its size and hash.
    pub outputs: BTreeMap<String, OutputFile>,
    /// The checkpoint this attempt resumed from (absent: it started at step 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resumed_from: Option<ResumedFrom>,
    /// Checkpoints this attempt wrote.
    #[serde(default)]
    pub checkpoints_written: u64,
    /// The estimate of the whole run from step 0 on the calibration the run was given,
    /// beside the actual `wall_seconds` of this attempt; its `wall_seconds` is absent where
    /// the run had no calibration. Absent in provenance written before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate: Option<crate::Estimate>,
}

/// The build that ran the case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BuildInfo {
    /// Crate version of the solver.
    pub version: String,
    /// Git commit of the source tree (`unknown` outside a checkout).
    pub git_commit: String,
    /// Whether tracked files differed from the commit.
    pub git_dirty: bool,
    /// Cargo profile (`release`, `debug`).
    pub profile: String,
    /// Target architecture.
    pub arch: String,
    /// SIMD features compiled in.
    pub target_features: Vec<String>,
}

/// The machine that ran the case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HostInfo {
    /// Host name.
    pub hostname: String,
    /// CPU model name.
    pub cpu_model: String,
    /// Logical CPUs.
    pub logical_cpus: u64,
    /// The instruction set the solver's row kernels ran with (`avx2`, `sse2`); empty in
    /// provenance written before it was recorded.
    #[serde(default)]
    pub simd: String,
}

/// How the solver's run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "outcome", rename_all = "kebab-case")]
pub enum SolverOutcome {
    /// Reached `t_end`.
    Completed,
    /// Stopped on request (Ctrl-C, cancel); the outputs hold every sample up to the stop.
    Interrupted,
    /// A field blew up; nothing after the last healthy sample was written.
    Diverged(#[schema(inline)] Divergence),
}

/// One output file with its size and hash.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct OutputFile {
    /// Bytes.
    pub bytes: u64,
    /// `blake3:` + hex.
    pub blake3: String,
}

/// The checkpoint an attempt resumed from, as the solver records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ResumedFrom {
    /// File name (`ckpt-{step:012}.sfck`).
    pub file: String,
    /// Step it held.
    pub step: u64,
    /// Simulated time it held.
    pub t: f64,
    /// `blake3:` + hex of the file.
    pub blake3: String,
}

/// The platform's provenance record of a run (`GET /v1/runs/{id}/provenance`; the bundle's
/// `provenance.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunProvenance {
    /// Format tag, `shearflow-run-provenance/2`.
    pub format: String,
    /// The run as the platform records it.
    pub run: ProvenanceRun,
    /// The resolved case, as stored (its canonical JSON is what `case_hash` hashes).
    pub case: ResolvedCase,
    /// `blake3:` hash of the resolved case: the run's identity.
    pub case_hash: String,
    /// The server that composed the record.
    pub server: ServerInfo,
    /// Every attempt, oldest first.
    pub attempts: Vec<ProvenanceAttempt>,
    /// Every state transition, in order.
    pub transitions: Vec<StateChange>,
    /// Every checkpoint skipped or restored, in order.
    pub checkpoint_events: Vec<CheckpointLogEntry>,
    /// Every artifact, with its size and hash.
    pub artifacts: Vec<ArtifactView>,
}

/// The run in its provenance record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProvenanceRun {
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
    /// When it was submitted (RFC 3339).
    pub created_at: String,
    /// When it reached a terminal state (RFC 3339).
    pub ended_at: Option<String>,
    /// Attempts so far.
    pub attempts: u32,
    /// Leases that expired without the worker finishing.
    pub lost_leases: u32,
    /// The run this one extends (`POST /v1/runs/{id}/extend`), whose checkpoint its first
    /// attempt resumed from; absent for a run submitted as a case.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extends: Option<i64>,
}

/// The server that composed a provenance record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ServerInfo {
    /// `shearflow-server`.
    pub name: String,
    /// Its crate version.
    pub version: String,
}

/// One attempt in a provenance record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProvenanceAttempt {
    /// 1 for the first lease, then one more per lease.
    pub attempt: u32,
    /// The worker's id.
    pub worker: String,
    /// The worker's host name.
    pub host: String,
    /// The worker's build and machine, as sent with its lease request.
    pub worker_info: Option<WorkerInfo>,
    /// When the lease was granted (RFC 3339).
    pub started_at: String,
    /// When the attempt ended, if it has (RFC 3339).
    pub ended_at: Option<String>,
    /// How it ended (see `AttemptView.exit`).
    pub exit: Option<String>,
    /// The checkpoint it resumed from, as its worker reported after verifying it.
    pub resumed_from: Option<CheckpointRef>,
    /// Its state transitions.
    pub transitions: Vec<StateChange>,
    /// The solver's `provenance.json` of this attempt, once uploaded.
    pub solver: Option<SolverProvenance>,
}

/// A checkpoint event in a provenance record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CheckpointLogEntry {
    /// The event's name (`checkpoint_skipped`, `restored`).
    pub event: String,
    /// The event.
    pub data: CheckpointEvent,
}
