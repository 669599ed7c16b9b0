//! The worker protocol: lease, heartbeat, progress, artifact upload, complete, fail, release.
//! Every write after the lease carries the lease token (`lease-token` header) and is refused
//! with 409 unless that token is the run's live, unexpired lease.

use std::time::Duration;

use axum::Json;
use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use shearflow_api::ResolvedCase;
use shearflow_protocol::{
    Accepted, ArtifactKind, ArtifactView, AttemptStarted, CONTENT_HASH_HEADER, CompleteRequest,
    FailReason, FailRequest, FieldProblem, Heartbeat, HeartbeatReply, LEASE_TOKEN_HEADER,
    LeaseGrant, LeaseRefusal, LeaseRequest, ProblemDetails, ProgressBatch, RunOutcome, RunState,
    WorkerCapacity, WorkerOutcome,
};
use utoipa::IntoParams;

use crate::AppState;
use crate::auth::Auth;
use crate::clock::{now_ms, rfc3339};
use crate::error::ApiError;
use crate::extract::JsonBody;
use crate::routes::run_id;
use crate::routes::runs::{artifact_view, path_error, serve_artifact};
use crate::store::{ArtifactRow, Finish, LeaseState, Role, WorkerSeen};

/// Longest lease long-poll.
const MAX_WAIT_MS: u64 = 30_000;
/// Most samples in one progress batch.
const MAX_SAMPLES: usize = 10_000;
/// Artifacts a run must have before it may complete as `succeeded`.
const REQUIRED_ARTIFACTS: [&str; 2] = [
    shearflow_runner::SERIES_NAME,
    shearflow_runner::PROVENANCE_NAME,
];
/// Longest reason of a lease refusal, in bytes.
const MAX_REFUSAL: usize = 1000;

/// Every problem of an announced capacity, under `pointer` (`/capacity`).
fn capacity_problems(capacity: &WorkerCapacity, pointer: &str) -> Vec<FieldProblem> {
    let mut problems = Vec::new();
    if capacity.cores == 0 {
        problems.push(FieldProblem {
            pointer: format!("{pointer}/cores"),
            message: "cores must be at least 1".into(),
        });
    }
    if let Some(c) = &capacity.calibration {
        problems.extend(c.problems(&format!("{pointer}/calibration")));
    }
    problems
}

fn refuse_body(problems: Vec<FieldProblem>) -> Result<(), ApiError> {
    if problems.is_empty() {
        Ok(())
    } else {
        Err(ApiError::Unprocessable {
            detail: "the request body is not acceptable".into(),
            problems,
            kind: "invalid-body",
        })
    }
}

fn worker_auth(auth: &Auth) -> Result<(), ApiError> {
    auth.require(&[Role::Worker, Role::Admin])
}

fn lease_token(headers: &HeaderMap) -> Result<String, ApiError> {
    headers
        .get(LEASE_TOKEN_HEADER)
        .and_then(|v| v.to_str().ok())
        .filter(|t| !t.is_empty())
        .map(str::to_owned)
        .ok_or_else(|| ApiError::bad_request("the lease-token header is required"))
}

fn accepted(lease: LeaseState) -> Json<Accepted> {
    Json(Accepted {
        state: lease.state,
        cancel_requested: lease.cancel_requested,
    })
}

/// Ask for a run.
///
/// Registers the worker (`GET /v1/workers`: live while it waits here) and grants the oldest
/// queued run that fits its announced `capacity` (a run needing more memory than it offers
/// stays queued for another worker, and a run it refused before is not offered again) with a
/// fresh lease token, or waits up to `wait_ms` for one to be queued and answers 204 if none
/// was (at once when the server is shutting down).
#[utoipa::path(
    post,
    path = "/v1/worker/lease",
    tag = "worker",
    request_body = LeaseRequest,
    responses(
        (status = 200, description = "A run and its lease", body = LeaseGrant),
        (status = 204, description = "Nothing queued"),
        (status = 400, description = "Not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad request body", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn lease(
    State(state): State<AppState>,
    auth: Auth,
    JsonBody(req): JsonBody<LeaseRequest>,
) -> Result<Response, ApiError> {
    worker_auth(&auth)?;
    if req.worker_id.is_empty() || req.worker_id.len() > 200 || req.host.len() > 200 {
        return Err(ApiError::invalid_body(
            "/worker_id".into(),
            "worker_id must be 1 to 200 characters, host at most 200".into(),
        ));
    }
    if let Some(capacity) = &req.capacity {
        refuse_body(capacity_problems(capacity, "/capacity"))?;
    }
    let wait = Duration::from_millis(req.wait_ms.min(MAX_WAIT_MS));
    let deadline = tokio::time::Instant::now() + wait;
    state
        .store
        .register_worker(WorkerSeen {
            id: req.worker_id.clone(),
            host: req.host.clone(),
            capacity: req.capacity.clone(),
            info: req.worker_info.clone(),
            polling_until: now_ms() + wait.as_millis() as i64,
        })
        .await?;
    let ttl = state.config.lease_ttl;
    let memory = req.capacity.as_ref().map(|c| c.memory_bytes);
    loop {
        let notified = state.queued.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        let claim = state
            .store
            .claim_fitting(
                &req.worker_id,
                &req.host,
                req.worker_info.as_ref(),
                memory,
                ttl,
            )
            .await?;
        if let Some(claim) = claim {
            state.metrics.lease_granted(claim.queued_ms);
            state.changed(claim.run_id);
            let case = match ResolvedCase::from_json_str(&claim.case_json) {
                Ok(case) => case,
                Err(e) => {
                    // A stored case this server cannot read back: fail that run (naming
                    // every problem) rather than lease it or leave it leased to nobody.
                    tracing::error!(run_id = claim.run_id, error.message = %e, "stored case does not read back");
                    let outcome = RunOutcome::Invalid {
                        problems: e.problems().into_iter().map(Into::into).collect(),
                    };
                    state
                        .store
                        .finish(
                            claim.run_id,
                            &claim.lease_token,
                            Finish::Terminal(RunState::Failed, outcome),
                        )
                        .await?;
                    state.observe_end(claim.run_id).await;
                    state.changed(claim.run_id);
                    continue;
                }
            };
            let grant = LeaseGrant {
                run_id: claim.run_id,
                attempt: claim.attempt,
                lease_token: claim.lease_token,
                lease_expires_at: rfc3339(claim.lease_expires_at),
                lease_ttl_ms: ttl.as_millis() as u64,
                heartbeat_interval_ms: state.config.heartbeat_interval.as_millis() as u64,
                case,
                checkpoints: claim.checkpoints,
                continues: claim.continues,
            };
            return Ok(Json(grant).into_response());
        }
        // No run by the deadline, or the server is shutting down: no run (204).
        tokio::select! {
            woken = tokio::time::timeout_at(deadline, notified) => {
                if woken.is_err() {
                    return Ok(StatusCode::NO_CONTENT.into_response());
                }
            }
            () = state.shutting_down() => return Ok(StatusCode::NO_CONTENT.into_response()),
        }
    }
}

/// Renew a lease; the answer says whether a cancel was requested. A `storage` in the body
/// (uploads the worker could not store yet) is shown in the run's view until a heartbeat
/// without it.
#[utoipa::path(
    post,
    path = "/v1/worker/runs/{id}/heartbeat",
    tag = "worker",
    request_body = Heartbeat,
    params(
        ("id" = i64, Path, description = "Run id"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "Renewed", body = HeartbeatReply),
        (status = 400, description = "No lease token, or not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease: stop and discard", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad request body", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn heartbeat(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
    JsonBody(beat): JsonBody<Heartbeat>,
) -> Result<Json<HeartbeatReply>, ApiError> {
    worker_auth(&auth)?;
    let Path(raw) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    let ttl = state.config.lease_ttl;
    let lease = state
        .store
        .worker_heartbeat(id, &token, ttl, beat.storage.as_ref())
        .await?;
    Ok(Json(HeartbeatReply {
        cancel_requested: lease.cancel_requested,
        lease_expires_at: rfc3339(lease.lease_expires_at.unwrap_or_default()),
        lease_ttl_ms: ttl.as_millis() as u64,
    }))
}

/// Store progress samples (the numbers of `series.csv` rows), in order.
#[utoipa::path(
    post,
    path = "/v1/worker/runs/{id}/progress",
    tag = "worker",
    request_body = ProgressBatch,
    params(
        ("id" = i64, Path, description = "Run id"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "Stored", body = Accepted),
        (status = 400, description = "No lease token, or not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease: stop and discard", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad request body", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn progress(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
    JsonBody(batch): JsonBody<ProgressBatch>,
) -> Result<Json<Accepted>, ApiError> {
    worker_auth(&auth)?;
    let Path(raw) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    if batch.samples.len() > MAX_SAMPLES {
        return Err(ApiError::invalid_body(
            "/samples".into(),
            format!("at most {MAX_SAMPLES} samples per batch"),
        ));
    }
    let lease = state.store.progress(id, &token, &batch.samples).await?;
    state.metrics.progress_samples(batch.samples.len() as u64);
    state.changed(id);
    Ok(accepted(lease))
}

/// Whether `name` may name an artifact: 1 to 128 of `[A-Za-z0-9._-]`, starting with a
/// letter or digit (so never `..`, never a path).
pub(crate) fn valid_artifact_name(name: &str) -> bool {
    (1..=128).contains(&name.len())
        && name
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_alphanumeric())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

/// Upload an output (the raw bytes), with its BLAKE3 hash in `content-blake3`.
///
/// The server streams the body into its content-addressed store (temporary file, fsync,
/// hash check, rename), then registers it under the lease; a stale lease registers nothing.
/// A full or read-only data directory answers 507 and stores nothing.
#[utoipa::path(
    put,
    path = "/v1/worker/runs/{id}/artifacts/{name}",
    tag = "worker",
    request_body(content = Vec<u8>, content_type = "application/octet-stream"),
    params(
        ("id" = i64, Path, description = "Run id"),
        ("name" = String, Path, description = "Artifact name: 1 to 128 of [A-Za-z0-9._-], starting with a letter or digit"),
        ("lease-token" = String, Header, description = "The lease token"),
        ("content-blake3" = String, Header, description = "blake3:<hex> of the body"),
    ),
    responses(
        (status = 200, description = "Stored", body = ArtifactView),
        (status = 400, description = "No lease token or hash header", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease: stop and discard", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Larger than the server accepts", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad name, or the hash does not match", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 507, description = "The artifact store is full or refuses writes; nothing was stored", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn upload_artifact(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<(String, String)>, PathRejection>,
    req: Request,
) -> Result<Json<ArtifactView>, ApiError> {
    worker_auth(&auth)?;
    let Path((raw, name)) = path.map_err(path_error)?;
    store_upload(&state, &raw, name, ArtifactKind::Output, None, req).await
}

/// Step and simulated time of an uploaded checkpoint.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct CheckpointQuery {
    /// The step the checkpoint holds the state after.
    step: String,
    /// The simulated time it holds.
    t: String,
}

/// Upload a checkpoint (`ckpt-{step:012}.sfck`), with its BLAKE3 hash in `content-blake3`.
///
/// Stored like an output, registered as a checkpoint of the attempt and announced as a
/// `checkpoint` event; only the newest few of the run are kept.
#[utoipa::path(
    put,
    path = "/v1/worker/runs/{id}/checkpoints/{name}",
    tag = "worker",
    request_body(content = Vec<u8>, content_type = "application/octet-stream"),
    params(
        ("id" = i64, Path, description = "Run id"),
        ("name" = String, Path, description = "Checkpoint name: 1 to 128 of [A-Za-z0-9._-], starting with a letter or digit"),
        ("lease-token" = String, Header, description = "The lease token"),
        ("content-blake3" = String, Header, description = "blake3:<hex> of the body"),
        CheckpointQuery,
    ),
    responses(
        (status = 200, description = "Stored", body = ArtifactView),
        (status = 400, description = "No lease token or hash header, bad step or t", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease: stop and discard", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Larger than the server accepts", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad name, or the hash does not match", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 507, description = "The artifact store is full or refuses writes; nothing was stored", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn upload_checkpoint(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<(String, String)>, PathRejection>,
    query: Result<Query<CheckpointQuery>, QueryRejection>,
    req: Request,
) -> Result<Json<ArtifactView>, ApiError> {
    worker_auth(&auth)?;
    let Path((raw, name)) = path.map_err(path_error)?;
    let Query(q) = query.map_err(|e| ApiError::bad_request(e.body_text()))?;
    let step = q
        .step
        .parse::<u64>()
        .ok()
        .filter(|s| *s <= i64::MAX as u64)
        .ok_or_else(|| ApiError::bad_request(format!("step {:?} is not a step count", q.step)))?;
    let t =
        q.t.parse::<f64>()
            .ok()
            .filter(|t| t.is_finite())
            .ok_or_else(|| ApiError::bad_request(format!("t {:?} is not a finite number", q.t)))?;
    store_upload(
        &state,
        &raw,
        name,
        ArtifactKind::Checkpoint,
        Some((step, t)),
        req,
    )
    .await
}

async fn store_upload(
    state: &AppState,
    raw: &str,
    name: String,
    kind: ArtifactKind,
    checkpoint: Option<(u64, f64)>,
    req: Request,
) -> Result<Json<ArtifactView>, ApiError> {
    let id = run_id(raw)?;
    let token = lease_token(req.headers())?;
    if !valid_artifact_name(&name) {
        return Err(ApiError::invalid_body(
            String::new(),
            format!(
                "{name:?} is not an artifact name (1 to 128 of [A-Za-z0-9._-], starting with a letter or digit)"
            ),
        ));
    }
    let claimed = req
        .headers()
        .get(CONTENT_HASH_HEADER)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned)
        .ok_or_else(|| ApiError::bad_request("the content-blake3 header is required"))?;
    // Cheap fence first, so a stale worker does not even upload; the registration below is
    // fenced again in its own transaction.
    state
        .store
        .heartbeat(id, &token, state.config.lease_ttl)
        .await?;
    let gate = state.blobs.hold().await;
    let blob = match state
        .blobs
        .put(req.into_body(), &claimed, state.config.max_artifact_bytes)
        .await
    {
        Ok(blob) => blob,
        Err(e) => {
            state.metrics.artifact_write_failed();
            return Err(e.into());
        }
    };
    // The solver's provenance.json is also kept in the attempt's record.
    let solver_provenance =
        if kind == ArtifactKind::Output && name == shearflow_runner::PROVENANCE_NAME {
            let path = state.blobs.path_of(&blob.stored_as)?;
            tokio::fs::read_to_string(&path)
                .await
                .ok()
                .filter(|text| serde_json::from_str::<serde_json::Value>(text).is_ok())
        } else {
            None
        };
    let row = ArtifactRow {
        name,
        kind,
        step: checkpoint.map(|c| c.0),
        t: checkpoint.map(|c| c.1),
        attempt: 0,
        bytes: blob.bytes,
        blake3: blob.blake3,
        stored_as: blob.stored_as,
    };
    let registered = state
        .store
        .register_artifact(
            id,
            &token,
            &row,
            state.config.keep_checkpoints,
            solver_provenance.as_deref(),
        )
        .await;
    drop(gate);
    let registered = match registered {
        Ok(r) => r,
        Err(e) => {
            // Not registered: the blob may be orphaned (unless another record shares it).
            state
                .blobs
                .remove_unreferenced(&state.store, std::slice::from_ref(&row.stored_as))
                .await;
            return Err(e.into());
        }
    };
    state
        .blobs
        .remove_unreferenced(&state.store, &registered.unreferenced)
        .await;
    state.changed(id);
    let attempt = state.store.run(id).await?.map_or(0, |r| r.attempt);
    Ok(Json(artifact_view(id, &ArtifactRow { attempt, ..row })))
}

/// Download one of the run's checkpoints under the lease (to resume from it).
///
/// Served like `GET /v1/runs/{id}/artifacts/{name}` (ETag, Range), after the stored blob is
/// checked against its hash: a corrupt one answers 500 `artifact-corrupt`, never the bytes.
#[utoipa::path(
    get,
    path = "/v1/worker/runs/{id}/checkpoints/{name}",
    tag = "worker",
    params(
        ("id" = i64, Path, description = "Run id"),
        ("name" = String, Path, description = "Checkpoint name"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "The checkpoint", content_type = "application/octet-stream",
            headers(("ETag" = String, description = "\"blake3:<hex>\""))),
        (status = 206, description = "Part of it (Range)", content_type = "application/octet-stream"),
        (status = 304, description = "Unchanged (If-None-Match)"),
        (status = 400, description = "No lease token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run or checkpoint", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 416, description = "Range not satisfiable", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 500, description = "The stored blob does not match its hash", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn download_checkpoint(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<(String, String)>, PathRejection>,
) -> Result<Response, ApiError> {
    worker_auth(&auth)?;
    let Path((raw, name)) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    state
        .store
        .heartbeat(id, &token, state.config.lease_ttl)
        .await?;
    let found = state
        .store
        .artifacts(id)
        .await?
        .into_iter()
        .find(|a| a.name == name && a.kind == ArtifactKind::Checkpoint)
        .ok_or_else(|| ApiError::NotFound(format!("run {id} has no checkpoint {name:?}")))?;
    serve_artifact(&state, &headers, &found).await
}

/// Say what the attempt starts from: the checkpoint it resumed from (after checking its hash
/// and verifying it) and the ones it passed over, with the reasons. Appends a `restored`
/// event and a `checkpoint_skipped` event per skipped checkpoint.
#[utoipa::path(
    post,
    path = "/v1/worker/runs/{id}/started",
    tag = "worker",
    request_body = AttemptStarted,
    params(
        ("id" = i64, Path, description = "Run id"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "Recorded", body = Accepted),
        (status = 400, description = "No lease token, or not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Names a checkpoint the run does not have", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn started(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
    JsonBody(req): JsonBody<AttemptStarted>,
) -> Result<Json<Accepted>, ApiError> {
    worker_auth(&auth)?;
    let Path(raw) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    if req.skipped.len() > 1000 {
        return Err(ApiError::invalid_body(
            "/skipped".into(),
            "at most 1000 skipped checkpoints".into(),
        ));
    }
    let lease = state.store.attempt_started(id, &token, &req).await?;
    state.changed(id);
    Ok(accepted(lease))
}

/// The solver's run ended: `completed` (needs `series.csv` and `provenance.json` uploaded)
/// makes the run `succeeded`, `diverged` makes it `failed`, `interrupted` makes it
/// `cancelled` when a cancel was requested (otherwise it goes back to the queue).
#[utoipa::path(
    post,
    path = "/v1/worker/runs/{id}/complete",
    tag = "worker",
    request_body = CompleteRequest,
    params(
        ("id" = i64, Path, description = "Run id"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "Recorded", body = Accepted),
        (status = 400, description = "No lease token, or not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease: the result is discarded", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad body, or artifacts missing", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn complete(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
    JsonBody(req): JsonBody<CompleteRequest>,
) -> Result<Json<Accepted>, ApiError> {
    worker_auth(&auth)?;
    let Path(raw) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    // Fences (and renews) before looking at anything else.
    let lease = state
        .store
        .heartbeat(id, &token, state.config.lease_ttl)
        .await?;
    let finish = match req.outcome {
        WorkerOutcome::Completed => {
            let stored = state.store.artifacts(id).await?;
            let run = state
                .store
                .run(id)
                .await?
                .ok_or(ApiError::NotFound(format!("no run {id}")))?;
            let missing: Vec<_> = REQUIRED_ARTIFACTS
                .iter()
                .filter(|n| {
                    !stored
                        .iter()
                        .any(|a| a.name == **n && a.attempt == run.attempt)
                })
                .collect();
            if !missing.is_empty() {
                return Err(ApiError::Unprocessable {
                    detail: format!("upload {missing:?} before completing"),
                    problems: Vec::new(),
                    kind: "artifacts-missing",
                });
            }
            Finish::Terminal(RunState::Succeeded, RunOutcome::Completed)
        }
        WorkerOutcome::Interrupted if lease.cancel_requested => Finish::Terminal(
            RunState::Cancelled,
            RunOutcome::Cancelled { by: "user".into() },
        ),
        WorkerOutcome::Interrupted => Finish::Release,
        WorkerOutcome::Diverged(d) => Finish::Terminal(RunState::Failed, RunOutcome::Diverged(d)),
    };
    let released = finish == Finish::Release;
    let lease = state.store.finish(id, &token, finish).await?;
    if released {
        state.queued.notify_waiters();
    } else {
        state.observe_end(id).await;
    }
    state.changed(id);
    Ok(accepted(lease))
}

/// The worker gives the run up for good: it fails with the reason.
#[utoipa::path(
    post,
    path = "/v1/worker/runs/{id}/fail",
    tag = "worker",
    request_body = FailRequest,
    params(
        ("id" = i64, Path, description = "Run id"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "Recorded", body = Accepted),
        (status = 400, description = "No lease token, or not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad request body", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn fail(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
    JsonBody(req): JsonBody<FailRequest>,
) -> Result<Json<Accepted>, ApiError> {
    worker_auth(&auth)?;
    let Path(raw) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    let outcome = match req.reason {
        FailReason::Invalid => RunOutcome::Invalid {
            problems: req.problems,
        },
        FailReason::WorkerError => RunOutcome::WorkerError {
            message: req.message,
        },
    };
    let lease = state
        .store
        .finish(id, &token, Finish::Terminal(RunState::Failed, outcome))
        .await?;
    state.observe_end(id).await;
    state.changed(id);
    Ok(accepted(lease))
}

/// The worker stops without finishing (e.g. SIGTERM): the run goes back to the queue.
#[utoipa::path(
    post,
    path = "/v1/worker/runs/{id}/release",
    tag = "worker",
    params(
        ("id" = i64, Path, description = "Run id"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "Back in the queue", body = Accepted),
        (status = 400, description = "No lease token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn release(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
) -> Result<Json<Accepted>, ApiError> {
    worker_auth(&auth)?;
    let Path(raw) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    let lease = state.store.finish(id, &token, Finish::Release).await?;
    state.queued.notify_waiters();
    state.changed(id);
    Ok(accepted(lease))
}

/// The worker cannot hold the run it was granted (it planned the case against its own
/// memory before allocating anything): the attempt ends `refused` with the reason, the run
/// goes back to the queue without counting as a lost lease, and it is not leased to this
/// worker again. A capacity in the body replaces the one of the worker's lease request. With
/// a cancel pending, the run is cancelled instead.
#[utoipa::path(
    post,
    path = "/v1/worker/runs/{id}/refuse",
    tag = "worker",
    request_body = LeaseRefusal,
    params(
        ("id" = i64, Path, description = "Run id"),
        ("lease-token" = String, Header, description = "The lease token"),
    ),
    responses(
        (status = 200, description = "Back in the queue", body = Accepted),
        (status = 400, description = "No lease token, or not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Not a worker token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Stale lease", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Bad request body", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn refuse(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
    JsonBody(req): JsonBody<LeaseRefusal>,
) -> Result<Json<Accepted>, ApiError> {
    worker_auth(&auth)?;
    let Path(raw) = path.map_err(path_error)?;
    let id = run_id(&raw)?;
    let token = lease_token(&headers)?;
    let mut problems = Vec::new();
    if req.message.is_empty() || req.message.len() > MAX_REFUSAL {
        problems.push(FieldProblem {
            pointer: "/message".into(),
            message: format!("message must be 1 to {MAX_REFUSAL} bytes"),
        });
    }
    if let Some(capacity) = &req.capacity {
        problems.extend(capacity_problems(capacity, "/capacity"));
    }
    refuse_body(problems)?;
    // The worker the lease names; `finish` fences the token, so it is this lease's.
    let worker = state.store.run(id).await?.and_then(|r| r.lease_worker);
    let lease = state
        .store
        .finish(id, &token, Finish::Refused(req.message.clone()))
        .await?;
    if let (Some(worker), Some(capacity)) = (&worker, req.capacity) {
        state.store.update_capacity(worker, capacity).await?;
    }
    tracing::warn!(run_id = id, worker = worker.as_deref().unwrap_or(""), reason = %req.message, "lease refused");
    state.metrics.lease_refused();
    if lease.state.is_terminal() {
        state.observe_end(id).await;
    } else {
        state.queued.notify_waiters();
    }
    state.changed(id);
    Ok(accepted(lease))
}
