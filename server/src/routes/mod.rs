//! The routes: one module per resource, merged here.
//!
//! JSON routes take bodies up to `Config::max_body_bytes`; the artifact upload streams up to
//! `Config::max_artifact_bytes`. No route has a timeout or compression layer, so the SSE
//! stream and the lease long-poll are never cut short.

mod admin;
mod dashboard;
mod estimates;
mod events;
mod meta;
mod provenance;
mod runs;
mod sweeps;
mod worker;
mod workers;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::middleware;
use axum::routing::{get, post, put};
use tower_http::trace::TraceLayer;

use crate::AppState;
use crate::error::ApiError;

pub(crate) use dashboard::{__path_file, __path_index};
pub(crate) use estimates::__path_estimate;
pub(crate) use events::__path_events;
pub(crate) use meta::{__path_healthz, __path_metrics, __path_openapi};
pub(crate) use provenance::{__path_bundle, __path_provenance};
pub(crate) use runs::{
    __path_artifact, __path_artifacts, __path_cancel, __path_extend, __path_get_run,
    __path_list_runs, __path_resume, __path_submit,
};
pub(crate) use sweeps::{
    __path_cancel_sweep, __path_get_sweep, __path_list_sweeps, __path_resume_sweep,
    __path_retry_failed, __path_submit_sweep, __path_summary,
};
pub(crate) use worker::{
    __path_complete, __path_download_checkpoint, __path_fail, __path_heartbeat, __path_lease,
    __path_progress, __path_refuse, __path_release, __path_started, __path_upload_artifact,
    __path_upload_checkpoint,
};
pub(crate) use workers::__path_list_workers;

pub(crate) fn router(state: AppState) -> Router {
    let uploads = Router::new()
        .route(
            "/v1/worker/runs/{id}/artifacts/{name}",
            put(worker::upload_artifact),
        )
        .route(
            "/v1/worker/runs/{id}/checkpoints/{name}",
            put(worker::upload_checkpoint).get(worker::download_checkpoint),
        );
    let api = Router::new()
        .route("/v1/runs", post(runs::submit).get(runs::list_runs))
        .route("/v1/runs/{id}", get(runs::get_run))
        .route("/v1/estimates", post(estimates::estimate))
        .route("/v1/runs/{id}/cancel", post(runs::cancel))
        .route("/v1/runs/{id}/resume", post(runs::resume))
        .route("/v1/runs/{id}/extend", post(runs::extend))
        .route("/v1/runs/{id}/bundle", get(provenance::bundle))
        .route("/v1/runs/{id}/events", get(events::events))
        .route("/v1/runs/{id}/artifacts", get(runs::artifacts))
        .route("/v1/runs/{id}/artifacts/{name}", get(runs::artifact))
        .route("/v1/runs/{id}/provenance", get(provenance::provenance))
        .route(
            "/v1/sweeps",
            post(sweeps::submit_sweep).get(sweeps::list_sweeps),
        )
        .route("/v1/sweeps/{id}", get(sweeps::get_sweep))
        .route("/v1/sweeps/{id}/cancel", post(sweeps::cancel_sweep))
        .route("/v1/sweeps/{id}/resume", post(sweeps::resume_sweep))
        .route("/v1/sweeps/{id}/retry-failed", post(sweeps::retry_failed))
        .route("/v1/sweeps/{id}/summary.csv", get(sweeps::summary))
        .route("/v1/worker/lease", post(worker::lease))
        .route("/v1/worker/runs/{id}/heartbeat", post(worker::heartbeat))
        .route("/v1/worker/runs/{id}/started", post(worker::started))
        .route("/v1/worker/runs/{id}/progress", post(worker::progress))
        .route("/v1/worker/runs/{id}/complete", post(worker::complete))
        .route("/v1/worker/runs/{id}/fail", post(worker::fail))
        .route("/v1/worker/runs/{id}/release", post(worker::release))
        .route("/v1/worker/runs/{id}/refuse", post(worker::refuse))
        .route("/v1/workers", get(workers::list_workers))
        .route("/", get(dashboard::index))
        .route("/dashboard/{file}", get(dashboard::file))
        .route("/healthz", get(meta::healthz))
        .route("/metrics", get(meta::metrics))
        .route("/openapi.json", get(meta::openapi));
    // The fault switch of the artifact store exists only where it was enabled at start
    // (SHEARFLOW_FAULT_INJECTION=1); it is a test hook and not in the OpenAPI document.
    let api = if state.blobs.faults_enabled() {
        api.route(
            "/v1/admin/faults",
            put(admin::set_faults).get(admin::faults),
        )
    } else {
        api
    };
    // Bodies are read by `extract::body_bytes` with the configured limit.
    api.merge(uploads)
        .layer(DefaultBodyLimit::disable())
        .fallback(|| async { ApiError::NotFound("no such path".into()) })
        .method_not_allowed_fallback(|| async { ApiError::MethodNotAllowed })
        .layer(middleware::from_fn_with_state(
            state.clone(),
            crate::guard::check,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            crate::metrics::track,
        ))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// A run id from the path: only the canonical decimal form of a positive integer names a
/// run (`01`, `+1`, ` 1` name none, so that one run has one URL).
pub(crate) fn run_id(raw: &str) -> Result<i64, ApiError> {
    canonical_id(raw).ok_or_else(|| ApiError::NotFound(format!("no run {raw:?}")))
}

/// `raw` as a positive integer if it is written as one canonically: ASCII digits, no sign,
/// no leading zero.
pub(crate) fn canonical_id(raw: &str) -> Option<i64> {
    let digits = raw.bytes().all(|b| b.is_ascii_digit());
    (digits && !raw.starts_with('0'))
        .then(|| raw.parse::<i64>().ok())
        .flatten()
}

#[cfg(test)]
mod tests {
    use super::canonical_id;

    #[test]
    fn only_canonical_decimal_ids_are_ids() {
        assert_eq!(canonical_id("1"), Some(1));
        assert_eq!(canonical_id("907"), Some(907));
        assert_eq!(canonical_id("9223372036854775807"), Some(i64::MAX));
        for raw in [
            "",
            "0",
            "01",
            "00",
            "+1",
            "-1",
            " 1",
            "1 ",
            "1.0",
            "1e0",
            "0x1",
            "١",
            "9223372036854775808",
        ] {
            assert_eq!(canonical_id(raw), None, "{raw:?}");
        }
    }
}
