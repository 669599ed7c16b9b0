//! Health, metrics and the OpenAPI document.

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use shearflow_protocol::{Health, ProblemDetails};

use crate::AppState;
use crate::auth::Auth;
use crate::error::ApiError;

/// Health: 200 when the database answers, with `status` `ok`, or `degraded` and the reason
/// in `warnings` when no worker is live (runs are queued but none progresses).
///
/// No live worker is not a 503: the server still accepts, stores and serves, and a probe
/// that restarted it or took it out of service would not bring a worker back
/// (docs/service.md).
#[utoipa::path(
    get,
    path = "/healthz",
    tag = "meta",
    responses(
        (status = 200, description = "The database answers: `ok`, or `degraded` with the reason", body = Health),
        (status = 500, description = "The database does not answer", body = ProblemDetails, content_type = "application/problem+json"),
    ),
)]
pub(crate) async fn healthz(State(state): State<AppState>) -> Result<Json<Health>, ApiError> {
    state.store.ping().await?;
    let workers = state.store.worker_counts(state.liveness_window()).await?;
    let warnings: Vec<String> = (workers.live == 0)
        .then(|| "no live worker".to_string())
        .into_iter()
        .collect();
    Ok(Json(Health {
        status: if warnings.is_empty() {
            "ok"
        } else {
            "degraded"
        }
        .into(),
        version: env!("CARGO_PKG_VERSION").into(),
        live_workers: workers.live,
        warnings,
    }))
}

/// Prometheus metrics (text exposition format). Every label has a bounded set of values
/// (no run ids, raw paths or client-chosen methods).
///
/// Open on a loopback bind; bound beyond loopback (where every request needs a token) it
/// needs a token of any role.
#[utoipa::path(
    get,
    path = "/metrics",
    tag = "meta",
    responses(
        (status = 200, description = "The metrics", content_type = "text/plain", body = String),
        (status = 401, description = "Bound beyond loopback, and no or an unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 500, description = "The database does not answer", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn metrics(
    State(state): State<AppState>,
    auth: Result<Auth, ApiError>,
) -> Result<Response, ApiError> {
    if state.config.require_tokens {
        auth?;
    }
    let counts = state.store.count_by_state().await?;
    let workers = state.store.worker_counts(state.liveness_window()).await?;
    let text = state
        .metrics
        .render(&counts, state.store.write_batches(), workers);
    let mut response = (StatusCode::OK, text).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    Ok(response)
}

/// This document.
#[utoipa::path(
    get,
    path = "/openapi.json",
    tag = "meta",
    responses((status = 200, description = "The OpenAPI document", body = Object)),
)]
pub(crate) async fn openapi() -> Response {
    let mut response = (StatusCode::OK, crate::openapi::openapi_json()).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    response
}
