//! `POST /v1/estimates`: what a case will cost and how good its result will be, before it is
//! submitted (`shearflow_runner::estimate`, docs/service.md).

use axum::Json;
use axum::extract::{Request, State};
use shearflow_api::Case;
use shearflow_protocol::{Calibration, EstimateView, ProblemDetails};
use shearflow_runner::{CheckpointPolicy, RunPlan};

use crate::AppState;
use crate::auth::Auth;
use crate::error::ApiError;
use crate::extract::{body_bytes, require_json};
use crate::routes::runs::json_text;
use crate::store::Role;

/// Most workers whose calibrations are compared.
const MAX_COMPARED: u32 = 500;

/// Estimate a case.
///
/// The body is a case, as for `POST /v1/runs`; it is parsed, validated and planned the same
/// way (every problem listed), and nothing is stored. The estimate's wall time is for the
/// registered worker with a calibration that would run it soonest (live workers first), else
/// for the server's own machine where it was given a calibration, else absent (`note` says
/// why); steps, samples, memory, checkpoint disk use (with the server's checkpoints kept per
/// run) and the error class are given either way.
#[utoipa::path(
    post,
    path = "/v1/estimates",
    tag = "runs",
    request_body(content = Object, content_type = "application/json",
        description = "A case, as in docs/case-format.md"),
    responses(
        (status = 200, description = "The estimate", body = EstimateView),
        (status = 400, description = "Not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not submit", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Every problem of the case", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn estimate(
    State(state): State<AppState>,
    auth: Auth,
    req: Request,
) -> Result<Json<EstimateView>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    require_json(req.headers())?;
    let bytes = body_bytes(req, state.config.max_body_bytes).await?;
    let plan = plan_of(json_text(&bytes)?).map_err(ApiError::invalid_case)?;
    let policy = CheckpointPolicy {
        keep: state.config.keep_checkpoints.max(1),
        ..CheckpointPolicy::from_plan(&plan)
    };
    let rows = state
        .store
        .workers(state.liveness_window(), MAX_COMPARED)
        .await?;
    // the soonest finish among the live calibrated workers, else among all registered ones
    let fastest = [true, false].into_iter().find_map(|live_only| {
        rows.iter()
            .filter(|w| w.live || !live_only)
            .filter_map(|w| {
                let c = w.capacity.as_ref()?.calibration.as_ref()?;
                let e = shearflow_runner::estimate(&plan, Some(policy), Some(c));
                Some((e.wall_seconds?, w, e))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
    });
    let (estimate, note) = match (fastest, state.config.calibration.as_ref()) {
        (Some((_, worker, mut e)), _) => {
            if let Some(b) = e.basis.as_mut() {
                b.source = "worker".into();
                b.worker_id = Some(worker.id.clone());
            }
            let note = (!worker.live).then(|| {
                format!(
                    "for worker {}, calibrated but not live now (no live worker announced a calibration)",
                    worker.id
                )
            });
            (e, note)
        }
        (None, Some(c)) => (local(&plan, policy, c), Some(
            "for the server's machine: no registered worker announced a calibration".to_string(),
        )),
        (None, None) => (
            shearflow_runner::estimate(&plan, Some(policy), None),
            Some(
                "no calibration: no registered worker announced one and the server's machine has none (`shearflow bench --calibrate`)"
                    .to_string(),
            ),
        ),
    };
    Ok(Json(EstimateView {
        case_hash: plan.case_hash.clone(),
        estimate,
        note,
    }))
}

/// The estimate on the server's own calibration, with its staleness here.
fn local(
    plan: &RunPlan,
    policy: CheckpointPolicy,
    c: &Calibration,
) -> shearflow_protocol::Estimate {
    let mut e = shearflow_runner::estimate(plan, Some(policy), Some(c));
    if let Some(b) = e.basis.as_mut() {
        b.source = "local".into();
        b.stale = shearflow_runner::stale_here(c);
    }
    e
}

/// The portable plan of a case in JSON, or every problem of it (as `POST /v1/runs` finds them).
fn plan_of(text: &str) -> Result<RunPlan, Vec<shearflow_protocol::FieldProblem>> {
    let all = |ps: Vec<shearflow_api::Problem>| ps.into_iter().map(Into::into).collect::<Vec<_>>();
    let case = Case::from_json_str(text).map_err(|e| all(e.problems()))?;
    let resolved = case.validate().map_err(all)?;
    shearflow_runner::plan_portable(&resolved).map_err(all)
}
