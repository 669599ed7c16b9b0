//! Runs: submit, list, get, cancel, artifacts, provenance.

use axum::Json;
use axum::body::Body;
use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use shearflow_api::{Case, CaseError, ResolvedCase};
use shearflow_protocol::{
    ArtifactList, ArtifactView, ExtendRequest, FieldProblem, FieldWarning, ProblemDetails,
    RunLinks, RunList, RunState, RunStorage, RunView,
};
use utoipa::IntoParams;

use crate::AppState;
use crate::auth::Auth;
use crate::clock::{now_ms, parse_rfc3339, rfc3339};
use crate::error::ApiError;
use crate::extract::{body_bytes, parse_json, require_json};
use crate::routes::provenance::media_of;
use crate::routes::{canonical_id, run_id};
use crate::store::{NewRun, Role, RunFilter, RunRow};

/// Longest accepted `Idempotency-Key`.
const MAX_IDEMPOTENCY_KEY: usize = 255;

pub(crate) async fn view(state: &AppState, row: RunRow) -> Result<RunView, ApiError> {
    let attempts = state.store.attempts(row.id).await?;
    view_with(state, row, attempts).await
}

/// The view of `row` with these attempts (and, for a queued run, why it is not leased).
async fn view_with(
    state: &AppState,
    row: RunRow,
    attempts: Vec<shearflow_protocol::AttemptView>,
) -> Result<RunView, ApiError> {
    let case = match ResolvedCase::from_json_str(&row.case_json) {
        Ok(case) => Some(case),
        Err(e) => {
            tracing::warn!(run_id = row.id, error.message = %e, "stored case does not read back");
            None
        }
    };
    let warnings = case.as_ref().map(warnings_of).unwrap_or_default();
    let t_end = case.as_ref().map(|c| c.t_end);
    let eta_seconds = match (row.state, row.progress, t_end, row.started_at) {
        (RunState::Running, Some(sample), Some(t_end), Some(started)) => {
            // The current attempt began at the checkpoint it resumed from, or at t = 0.
            let t0 = attempts
                .iter()
                .find(|a| a.attempt == row.attempt)
                .and_then(|a| a.resumed_from.as_ref())
                .map_or(0.0, |c| c.t);
            let elapsed = (now_ms() - started) as f64 / 1000.0;
            eta(sample.sample.t, t0, t_end, elapsed)
        }
        _ => None,
    };
    let queued_reason = if row.state == RunState::Queued {
        let live = state.store.live_capacities(state.liveness_window()).await?;
        crate::routes::workers::queued_reason(row.memory_bytes, &attempts, &live)
    } else {
        None
    };
    Ok(RunView {
        id: row.id,
        name: row.name,
        owner: row.owner,
        state: row.state,
        outcome: row.outcome,
        cancel_requested: row.cancel_requested,
        attempt: row.attempt,
        lost_leases: row.lost_leases,
        case_hash: row.case_hash,
        created_at: rfc3339(row.created_at),
        started_at: row.started_at.map(rfc3339),
        ended_at: row.ended_at.map(rfc3339),
        progress: row.progress,
        t_end,
        eta_seconds,
        attempts,
        warnings,
        memory_bytes: row.memory_bytes,
        queued_reason,
        storage: row
            .storage
            .filter(|_| row.state == RunState::Running)
            .map(|wait| RunStorage {
                pending_uploads: wait.pending_uploads,
                last_error: wait.last_error,
                since: rfc3339(wait.since_ms),
                reported_at: rfc3339(wait.reported_ms),
            }),
        links: RunLinks::of(row.id),
        sweep: row.sweep,
        extends: row.extends,
    })
}

/// Seconds left at the rate so far: `t` reached after `elapsed` seconds from `t0`, ending at
/// `t_end`. `None` before any simulated time passed (no rate yet).
fn eta(t: f64, t0: f64, t_end: f64, elapsed: f64) -> Option<f64> {
    let done = t - t0;
    (done > 0.0 && elapsed > 0.0 && t.is_finite() && t_end.is_finite())
        .then(|| (t_end - t).max(0.0) * elapsed / done)
}

/// The warnings of the plan of a stored (already planned) case.
fn warnings_of(case: &ResolvedCase) -> Vec<FieldWarning> {
    shearflow_runner::plan_warnings(case)
        .into_iter()
        .map(|w| FieldWarning {
            pointer: w.pointer,
            message: w.message,
        })
        .collect()
}

/// The run `raw` if it exists and `auth` may see it (404 otherwise: another user's run is
/// not even acknowledged).
pub(crate) async fn visible_run(
    state: &AppState,
    auth: &Auth,
    raw: &str,
) -> Result<RunRow, ApiError> {
    let id = run_id(raw)?;
    match state.store.run(id).await? {
        Some(row) if auth.may_see(&row.owner) => Ok(row),
        _ => Err(ApiError::NotFound(format!("no run {id}"))),
    }
}

pub(crate) fn path_error(e: PathRejection) -> ApiError {
    ApiError::NotFound(format!("no such resource: {e}"))
}

/// Submit a case.
///
/// The body is a case (JSON, `docs/case-format.md`). It is parsed, validated and planned
/// (every limit that does not depend on a machine: memory is checked by the worker that
/// leases it) before anything is stored; every problem is listed with its JSON pointer.
#[utoipa::path(
    post,
    path = "/v1/runs",
    tag = "runs",
    request_body(content = shearflow_api::Case, content_type = "application/json",
        description = "A case, as in docs/case-format.md"),
    params(
        ("Idempotency-Key" = Option<String>, Header,
            description = "Same key and same case: the same run back; same key, other case: 422"),
    ),
    responses(
        (status = 202, description = "Queued (or the run an earlier request with the same key made)",
            body = RunView, headers(("Location" = String, description = "/v1/runs/{id}"))),
        (status = 400, description = "Not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not submit", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Every problem of the case", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 507, description = "The database's disk is full: nothing was stored; retry (with the same Idempotency-Key) once there is space", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn submit(
    State(state): State<AppState>,
    auth: Auth,
    req: Request,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let key = idempotency_key(req.headers())?;
    require_json(req.headers())?;
    let bytes = body_bytes(req, state.config.max_body_bytes).await?;
    let text = json_text(&bytes)?;
    let prepared = prepare_case(text).map_err(ApiError::invalid_case)?;
    let new = NewRun {
        owner: &auth.0.name,
        name: prepared.name.as_deref(),
        case_json: &prepared.case_json,
        case_hash: &prepared.case_hash,
        request_hash: &prepared.request_hash,
        idempotency_key: key.as_deref(),
        memory_bytes: Some(prepared.memory_bytes),
    };
    let (row, created) = state.store.submit(&new).await?;
    if created {
        state.metrics.run_submitted();
        state.queued.notify_waiters();
        state.changed(row.id);
    }
    let id = row.id;
    // A run created just now has no attempt yet: no need to ask the store.
    let body = if created {
        view_with(&state, row, Vec::new()).await?
    } else {
        view(&state, row).await?
    };
    let mut response = (StatusCode::ACCEPTED, Json(body)).into_response();
    response.headers_mut().insert(
        header::LOCATION,
        HeaderValue::from_str(&format!("/v1/runs/{id}")).expect("ascii"),
    );
    Ok(response)
}

/// A case that was parsed, validated and planned: what a run stores. Every submission (a run
/// on its own, each member of a sweep) goes through [`prepare_case`].
#[derive(Debug, Clone)]
pub(crate) struct PreparedCase {
    /// The case's name.
    pub(crate) name: Option<String>,
    /// The resolved case, canonical JSON.
    pub(crate) case_json: String,
    /// Its hash: the run's identity.
    pub(crate) case_hash: String,
    /// Hash of the submitted document (to compare repeated idempotency keys).
    pub(crate) request_hash: String,
    /// The resolved `t_end`.
    pub(crate) t_end: f64,
    /// Memory the run needs, bytes: leased only to a worker that announces as much.
    pub(crate) memory_bytes: u64,
}

/// A request body as JSON text: 400 where it is not UTF-8 or not JSON.
pub(crate) fn json_text(bytes: &[u8]) -> Result<&str, ApiError> {
    let text = std::str::from_utf8(bytes).map_err(|e| ApiError::BadRequest {
        detail: "the request body is not UTF-8".into(),
        problems: vec![FieldProblem {
            pointer: String::new(),
            message: e.to_string(),
        }],
    })?;
    if let Err(e) = serde_json::from_str::<serde::de::IgnoredAny>(text) {
        return Err(ApiError::BadRequest {
            detail: "the request body is not valid JSON".into(),
            problems: vec![FieldProblem {
                pointer: String::new(),
                message: e.to_string(),
            }],
        });
    }
    Ok(text)
}

/// Parses, validates and plans a case (JSON text) as a run submission does; every problem,
/// with its JSON pointer, when it cannot run.
pub(crate) fn prepare_case(text: &str) -> Result<PreparedCase, Vec<FieldProblem>> {
    let case = Case::from_json_str(text)
        .map_err(|e: CaseError| e.problems().into_iter().map(Into::into).collect::<Vec<_>>())?;
    let resolved = case
        .validate()
        .map_err(|ps| ps.into_iter().map(Into::into).collect::<Vec<_>>())?;
    // Only the limits that hold on any machine: memory is each worker's to check, and the
    // queue leases the run only to a worker that announces enough of it.
    let plan = shearflow_runner::plan_portable(&resolved)
        .map_err(|ps| ps.into_iter().map(Into::into).collect::<Vec<_>>())?;
    Ok(PreparedCase {
        memory_bytes: plan.memory_bytes(),
        name: resolved.name.clone(),
        case_json: resolved.canonical_json(),
        case_hash: resolved.hash(),
        request_hash: case.hash(),
        t_end: resolved.t_end,
    })
}

pub(crate) fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(value) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let key = value
        .to_str()
        .ok()
        .filter(|k| !k.is_empty() && k.len() <= MAX_IDEMPOTENCY_KEY)
        .ok_or_else(|| {
            ApiError::bad_request(format!(
                "Idempotency-Key must be 1 to {MAX_IDEMPOTENCY_KEY} visible ASCII characters"
            ))
        })?;
    Ok(Some(key.to_owned()))
}

/// Filters and page of the run list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub(crate) struct ListQuery {
    /// Only runs in this state (`queued`, `running`, `succeeded`, `failed`, `cancelled`).
    state: Option<String>,
    /// Only runs submitted at or after this time (RFC 3339).
    created_after: Option<String>,
    /// Only runs submitted before this time (RFC 3339).
    created_before: Option<String>,
    /// `next_cursor` of the previous page.
    cursor: Option<String>,
    /// Page size, 1 to 100 (default 50).
    limit: Option<String>,
}

fn query_problem(parameter: &str, message: String) -> ApiError {
    ApiError::BadRequest {
        detail: format!("bad query parameter `{parameter}`"),
        problems: vec![FieldProblem {
            pointer: format!("/{parameter}"),
            message,
        }],
    }
}

/// List runs, newest first.
///
/// Users see their own runs; admins see every run.
#[utoipa::path(
    get,
    path = "/v1/runs",
    tag = "runs",
    params(ListQuery),
    responses(
        (status = 200, description = "A page of runs", body = RunList),
        (status = 400, description = "Bad filter", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not list runs", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn list_runs(
    State(state): State<AppState>,
    auth: Auth,
    query: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Json<RunList>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Query(q) = query.map_err(|e| ApiError::bad_request(e.body_text()))?;
    let state_filter = q
        .state
        .as_deref()
        .map(|s| {
            RunState::parse(s).ok_or_else(|| {
                query_problem(
                    "state",
                    format!("{s:?} is not a state (queued, running, succeeded, failed, cancelled)"),
                )
            })
        })
        .transpose()?;
    let time = |name: &str, v: &Option<String>| {
        v.as_deref()
            .map(|s| {
                parse_rfc3339(s)
                    .ok_or_else(|| query_problem(name, format!("{s:?} is not an RFC 3339 time")))
            })
            .transpose()
    };
    let created_after = time("created_after", &q.created_after)?;
    let created_before = time("created_before", &q.created_before)?;
    let before_id = q
        .cursor
        .as_deref()
        .map(|c| {
            canonical_id(c).ok_or_else(|| query_problem("cursor", format!("{c:?} is not a cursor")))
        })
        .transpose()?;
    let limit = match q.limit.as_deref() {
        None => 50,
        Some(s) => s
            .parse::<u32>()
            .ok()
            .filter(|n| (1..=100).contains(n))
            .ok_or_else(|| query_problem("limit", format!("{s:?} is not in 1..=100")))?,
    };
    let filter = RunFilter {
        owner: (auth.0.role != Role::Admin).then(|| auth.0.name.clone()),
        state: state_filter,
        created_after,
        created_before,
        before_id,
        limit,
    };
    let rows = state.store.list(&filter).await?;
    let next_cursor = (rows.len() == limit as usize)
        .then(|| rows.last().map(|r| r.id.to_string()))
        .flatten();
    let mut runs = Vec::with_capacity(rows.len());
    for row in rows {
        runs.push(view(&state, row).await?);
    }
    Ok(Json(RunList { runs, next_cursor }))
}

/// One run: state, outcome, latest progress sample, attempts, links.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The run", body = RunView),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read runs", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn get_run(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Json<RunView>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_run(&state, &auth, &raw).await?;
    Ok(Json(view(&state, row).await?))
}

/// Cancel a run (idempotent).
///
/// A queued run is cancelled at once; a running run is flagged and its worker stops within
/// one heartbeat; a finished run is left as it is.
#[utoipa::path(
    post,
    path = "/v1/runs/{id}/cancel",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 202, description = "The run after the request", body = RunView),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not cancel", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn cancel(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_run(&state, &auth, &raw).await?;
    let row = state.store.cancel(row.id).await?;
    state.changed(row.id);
    Ok((StatusCode::ACCEPTED, Json(view(&state, row).await?)).into_response())
}

pub(crate) fn artifact_view(run_id: i64, a: &crate::store::ArtifactRow) -> ArtifactView {
    ArtifactView {
        name: a.name.clone(),
        kind: a.kind,
        step: a.step,
        t: a.t,
        bytes: a.bytes,
        blake3: a.blake3.clone(),
        attempt: a.attempt,
        href: format!("/v1/runs/{run_id}/artifacts/{}", a.name),
    }
}

/// Where a resumed run starts.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub(crate) struct ResumeQuery {
    /// `checkpoint` (the default): from the run's newest checkpoint, 409 `no-checkpoint` when
    /// it stored none; `checkpoint-or-start`: the same, or from t = 0 (as the same run) when
    /// it stored none, e.g. a run cancelled while still queued.
    from: Option<String>,
}

/// Resume a cancelled or failed run from its newest checkpoint, as a new attempt.
///
/// The run goes back to the queue (`resumed` transition) and the worker that leases it gets
/// the run's checkpoints, newest first. A queued, running or succeeded run answers 409
/// (`not-resumable`), so repeating the request never queues it twice; a run without a
/// checkpoint answers 409 (`no-checkpoint`), unless `from=checkpoint-or-start`: then it starts
/// again from t = 0.
#[utoipa::path(
    post,
    path = "/v1/runs/{id}/resume",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id"), ResumeQuery),
    responses(
        (status = 202, description = "Queued again", body = RunView),
        (status = 400, description = "Bad `from`", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not resume", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "Not cancelled or failed, or no checkpoint", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn resume(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
    query: Result<Query<ResumeQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let Query(q) = query.map_err(|e| ApiError::bad_request(e.body_text()))?;
    let or_start = match q.from.as_deref() {
        None | Some("checkpoint") => false,
        Some("checkpoint-or-start") => true,
        Some(other) => {
            return Err(query_problem(
                "from",
                format!("{other:?} is not `checkpoint` or `checkpoint-or-start`"),
            ));
        }
    };
    let row = visible_run(&state, &auth, &raw).await?;
    let row = state.store.resume(row.id, or_start).await?;
    state.queued.notify_waiters();
    state.changed(row.id);
    Ok((StatusCode::ACCEPTED, Json(view(&state, row).await?)).into_response())
}

/// Continue a finished run to a later `t_end`, as a new run that extends it.
///
/// The new run's case is this run's with `t_end` moved and the time step fixed to the one
/// this run took (for `dt = "auto"` it depends on `t_end`), so that it takes the same steps:
/// its outputs are the bytes a run of its case from t = 0 writes. It inherits this run's
/// checkpoints before its last step and its first attempt resumes from the newest of them
/// (`RunView.extends` names this run, `attempts[0].resumed_from` the checkpoint). Every
/// limit of a case is checked again for the new `t_end`. A run that is queued or running
/// answers 409 `not-extendable`; one that kept no checkpoint before its end, 409
/// `no-checkpoint` (submit the longer case instead).
#[utoipa::path(
    post,
    path = "/v1/runs/{id}/extend",
    tag = "runs",
    request_body(content = ExtendRequest, content_type = "application/json",
        description = "The new end"),
    params(
        ("id" = i64, Path, description = "Run id"),
        ("Idempotency-Key" = Option<String>, Header,
            description = "Same key and same request: the same run back; same key, other request: 422"),
    ),
    responses(
        (status = 202, description = "The extension, queued (or the run an earlier request with the same key made)",
            body = RunView, headers(("Location" = String, description = "/v1/runs/{id}"))),
        (status = 400, description = "Not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not submit", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, description = "The run is not finished, or kept no checkpoint before its end", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Every problem of the body or of the extended case", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 507, description = "The database's disk is full: nothing was stored; retry (with the same Idempotency-Key) once there is space", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn extend(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
    req: Request,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let key = idempotency_key(req.headers())?;
    require_json(req.headers())?;
    let bytes = body_bytes(req, state.config.max_body_bytes).await?;
    let request: ExtendRequest = parse_json(&bytes)?;
    let parent = visible_run(&state, &auth, &raw).await?;
    let stored = ResolvedCase::from_json_str(&parent.case_json).map_err(|e| {
        ApiError::Internal(format!(
            "the stored case of run {} does not read back: {e}",
            parent.id
        ))
    })?;
    let planned = shearflow_runner::plan_portable(&stored).map_err(|_| {
        ApiError::Internal(format!(
            "the stored case of run {} no longer plans",
            parent.id
        ))
    })?;
    let case = stored
        .extended(request.t_end, planned.model.dt)
        .map_err(|ps| ApiError::invalid_case(ps.into_iter().map(Into::into).collect()))?;
    let plan = shearflow_runner::plan_portable(&case)
        .map_err(|ps| ApiError::invalid_case(ps.into_iter().map(Into::into).collect()))?;
    let (case_json, case_hash) = (case.canonical_json(), case.hash());
    // the request: this run, continued to this case
    let request_hash = format!(
        "blake3:{}",
        blake3::hash(format!("extend {} {case_hash}", parent.id).as_bytes()).to_hex()
    );
    let new = NewRun {
        owner: &auth.0.name,
        name: case.name.as_deref(),
        case_json: &case_json,
        case_hash: &case_hash,
        request_hash: &request_hash,
        idempotency_key: key.as_deref(),
        memory_bytes: Some(plan.memory_bytes()),
    };
    let (row, created) = state
        .store
        .extend(parent.id, &parent.case_hash, planned.total_steps, &new)
        .await?;
    if created {
        tracing::info!(
            run_id = row.id,
            extends = parent.id,
            t_end = request.t_end,
            "extension submitted"
        );
        state.metrics.run_submitted();
        state.queued.notify_waiters();
        state.changed(row.id);
    }
    let id = row.id;
    let mut response = (StatusCode::ACCEPTED, Json(view(&state, row).await?)).into_response();
    response.headers_mut().insert(
        header::LOCATION,
        HeaderValue::from_str(&format!("/v1/runs/{id}")).expect("ascii"),
    );
    Ok(response)
}

/// The artifacts of a run (outputs and checkpoints), each with its size and BLAKE3 hash.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/artifacts",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The artifacts", body = ArtifactList),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read runs", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn artifacts(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Json<ArtifactList>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_run(&state, &auth, &raw).await?;
    let list = state.store.artifacts(row.id).await?;
    Ok(Json(ArtifactList {
        artifacts: list.iter().map(|a| artifact_view(row.id, a)).collect(),
    }))
}

/// Download an artifact. The ETag is its BLAKE3 hash (`If-None-Match` with it gives 304);
/// a single `Range` (`bytes=a-b`, `bytes=a-`, `bytes=-n`) gives 206, one past the end 416.
///
/// Only names recorded for the run are served, from the path the server chose when it
/// stored them: a name never becomes part of a file path. The stored blob is re-hashed
/// before it is served; one that no longer matches answers 500 `artifact-corrupt`.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/artifacts/{name}",
    tag = "runs",
    params(
        ("id" = i64, Path, description = "Run id"),
        ("name" = String, Path, description = "Artifact name"),
    ),
    responses(
        (status = 200, description = "The file: `text/csv` for the series, `application/json` for provenance.json, `application/octet-stream` for checkpoints",
            content(("text/csv"), (shearflow_protocol::SolverProvenance = "application/json"), ("application/octet-stream")),
            headers(("ETag" = String, description = "\"blake3:<hex>\""),
                ("Accept-Ranges" = String, description = "bytes"))),
        (status = 206, description = "The requested range (same types)",
            content(("text/csv"), ("application/json"), ("application/octet-stream")),
            headers(("Content-Range" = String, description = "bytes first-last/size"))),
        (status = 304, description = "Unchanged (If-None-Match)"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read runs", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run or artifact", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 416, description = "Range not satisfiable", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 500, description = "The stored blob does not match its hash", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn artifact(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<(String, String)>, PathRejection>,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path((raw, name)) = path.map_err(path_error)?;
    let row = visible_run(&state, &auth, &raw).await?;
    let list = state.store.artifacts(row.id).await?;
    let Some(found) = list.into_iter().find(|a| a.name == name) else {
        return Err(ApiError::NotFound(format!(
            "run {} has no artifact {name:?}",
            row.id
        )));
    };
    serve_artifact(&state, &headers, &found).await
}

/// A byte range of a file of `len` bytes: `Ok(None)` for the whole file (no Range, or one we
/// ignore: other units, several ranges, bad syntax), `Err` when it names no byte of the file.
fn byte_range(value: Option<&str>, len: u64) -> Result<Option<(u64, u64)>, ()> {
    let Some(spec) = value.and_then(|v| v.trim().strip_prefix("bytes=")) else {
        return Ok(None);
    };
    if spec.contains(',') {
        return Ok(None);
    }
    let Some((a, b)) = spec.trim().split_once('-') else {
        return Ok(None);
    };
    let (a, b) = (a.trim(), b.trim());
    let num = |s: &str| {
        (!s.is_empty() && s.bytes().all(|c| c.is_ascii_digit()))
            .then(|| s.parse::<u64>().ok())
            .flatten()
    };
    match (a.is_empty(), b.is_empty()) {
        (true, true) => Ok(None),
        (true, false) => {
            let Some(n) = num(b) else { return Ok(None) };
            if n == 0 || len == 0 {
                return Err(());
            }
            Ok(Some((len - n.min(len), len - 1)))
        }
        (false, _) => {
            let Some(first) = num(a) else { return Ok(None) };
            let last = if b.is_empty() {
                u64::MAX
            } else {
                match num(b) {
                    Some(l) if l >= first => l,
                    _ => return Ok(None),
                }
            };
            if first >= len {
                return Err(());
            }
            Ok(Some((first, last.min(len - 1))))
        }
    }
}

/// Serves a stored artifact: ETag, `If-None-Match`, `Range`/`If-Range`, after checking the
/// blob against its hash.
pub(crate) async fn serve_artifact(
    state: &AppState,
    headers: &HeaderMap,
    found: &crate::store::ArtifactRow,
) -> Result<Response, ApiError> {
    let etag = format!("\"{}\"", found.blake3);
    let etag_value = HeaderValue::from_str(&etag)
        .map_err(|_| ApiError::Internal(format!("stored hash {:?}", found.blake3)))?;
    if headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag || t.trim() == "*"))
    {
        let mut response = StatusCode::NOT_MODIFIED.into_response();
        response.headers_mut().insert(header::ETAG, etag_value);
        return Ok(response);
    }
    let path = state.blobs.verify(&found.stored_as, &found.blake3).await?;
    let len = found.bytes;
    // If-Range with another validator: the whole file.
    let if_range_ok = headers
        .get(header::IF_RANGE)
        .and_then(|v| v.to_str().ok())
        .is_none_or(|v| v.trim() == etag);
    let range_header = headers.get(header::RANGE).and_then(|v| v.to_str().ok());
    let range = if if_range_ok {
        match byte_range(range_header, len) {
            Ok(r) => r,
            Err(()) => {
                let mut response = ApiError::RangeNotSatisfiable(format!(
                    "{:?} names no byte of {} ({len} bytes)",
                    range_header.unwrap_or(""),
                    found.name
                ))
                .into_response();
                let h = response.headers_mut();
                h.insert(
                    header::CONTENT_RANGE,
                    HeaderValue::from_str(&format!("bytes */{len}")).expect("ascii"),
                );
                h.insert(header::ETAG, etag_value);
                return Ok(response);
            }
        }
    } else {
        None
    };
    let (first, count) = match range {
        Some((a, b)) => (a, b - a + 1),
        None => (0, len),
    };
    let mut file = tokio::fs::File::open(&path)
        .await
        .map_err(|e| ApiError::Internal(format!("opening {}: {e}", path.display())))?;
    if first > 0 {
        use tokio::io::AsyncSeekExt;
        file.seek(std::io::SeekFrom::Start(first))
            .await
            .map_err(|e| ApiError::Internal(format!("seeking {}: {e}", path.display())))?;
    }
    let stream = futures_util::stream::unfold((file, count), |(mut file, left)| async move {
        use tokio::io::AsyncReadExt;
        if left == 0 {
            return None;
        }
        let mut buf = vec![0u8; (64 * 1024).min(left as usize)];
        match file.read(&mut buf).await {
            Ok(0) => Some((
                Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "the artifact is shorter than recorded",
                )),
                (file, 0),
            )),
            Ok(n) => {
                buf.truncate(n);
                Some((
                    Ok::<_, std::io::Error>(axum::body::Bytes::from(buf)),
                    (file, left - n as u64),
                ))
            }
            Err(e) => Some((Err(e), (file, 0))),
        }
    });
    let content_type = media_of(&found.name);
    let mut response = Response::new(Body::from_stream(stream));
    let h = response.headers_mut();
    h.insert(header::ETAG, etag_value);
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::CONTENT_LENGTH, HeaderValue::from(count));
    h.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
    if let Some((a, b)) = range {
        *response.status_mut() = StatusCode::PARTIAL_CONTENT;
        response.headers_mut().insert(
            header::CONTENT_RANGE,
            HeaderValue::from_str(&format!("bytes {a}-{b}/{len}")).expect("ascii"),
        );
    }
    Ok(response)
}

#[cfg(test)]
mod tests {
    use super::{byte_range, eta, media_of};

    #[test]
    fn the_eta_is_the_time_left_at_the_rate_so_far() {
        // 2 time units in 10 s from the start: 8 more take 40 s.
        assert_eq!(eta(2.0, 0.0, 10.0, 10.0), Some(40.0));
        // Resumed from t = 4: 1 unit in 5 s, 5 left.
        assert_eq!(eta(5.0, 4.0, 10.0, 5.0), Some(25.0));
        // At the end: nothing left.
        assert_eq!(eta(10.0, 0.0, 10.0, 3.0), Some(0.0));
        // No rate yet.
        assert_eq!(eta(0.0, 0.0, 10.0, 3.0), None);
        assert_eq!(eta(4.0, 4.0, 10.0, 3.0), None);
        assert_eq!(eta(1.0, 0.0, 10.0, 0.0), None);
    }

    #[test]
    fn the_document_lists_the_type_of_every_artifact() {
        let doc: serde_json::Value = serde_json::from_str(&crate::openapi::openapi_json()).unwrap();
        let responses = &doc["paths"]["/v1/runs/{id}/artifacts/{name}"]["get"]["responses"];
        for status in ["200", "206"] {
            let content = &responses[status]["content"];
            for name in [
                "series.csv",
                "particles.csv",
                "provenance.json",
                "ckpt-000000000050.sfck",
            ] {
                let served = media_of(name);
                assert!(
                    content[served].is_object(),
                    "{name} is served as {served}; {status} documents {content}"
                );
            }
        }
    }

    #[test]
    fn ranges() {
        assert_eq!(byte_range(None, 10), Ok(None));
        assert_eq!(byte_range(Some("bytes=0-3"), 10), Ok(Some((0, 3))));
        assert_eq!(byte_range(Some("bytes=4-"), 10), Ok(Some((4, 9))));
        assert_eq!(byte_range(Some("bytes=5-100"), 10), Ok(Some((5, 9))));
        assert_eq!(byte_range(Some("bytes=-3"), 10), Ok(Some((7, 9))));
        assert_eq!(byte_range(Some("bytes=-30"), 10), Ok(Some((0, 9))));
        assert_eq!(byte_range(Some("bytes=10-"), 10), Err(()));
        assert_eq!(byte_range(Some("bytes=-0"), 10), Err(()));
        assert_eq!(byte_range(Some("bytes=0-0"), 0), Err(()));
        // Ignored: the whole file.
        assert_eq!(byte_range(Some("bytes=3-1"), 10), Ok(None));
        assert_eq!(byte_range(Some("bytes=0-1,4-5"), 10), Ok(None));
        assert_eq!(byte_range(Some("items=0-1"), 10), Ok(None));
        assert_eq!(byte_range(Some("bytes=x-"), 10), Ok(None));
        assert_eq!(byte_range(Some("bytes=+1-2"), 10), Ok(None));
    }
}
