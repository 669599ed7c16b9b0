//! Health, metrics and the OpenAPI document.

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use shearflow_protocol::{Health, ProblemDetails};

use crate::AppState;
use crate::auth::Auth;
use crate::error::ApiError;

/// Health: 200 when the database answers.
#[utoipa::path(
    get,
    path = "/healthz",
    tag = "meta",
    responses(
        (status = 200, description = "Healthy", body = Health),
        (status = 500, description = "The database does not answer", body = ProblemDetails, content_type = "application/problem+json"),
    ),
)]
pub(crate) async fn healthz(State(state): State<AppState>) -> Result<Json<Health>, ApiError> {
    state.store.ping().await?;
    Ok(Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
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
    let text = state.metrics.render(&counts, state.store.write_batches());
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
