//! The OpenAPI document, generated from the handlers' annotations. A copy is committed as
//! `server/openapi.json` and a test fails when the two differ.

use shearflow_protocol as p;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use crate::routes::*;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "shearflow",
        description = "Simulations of viscoelastic Couette flow as a service: submit cases, follow their progress, download their outputs. Workers lease runs through the /v1/worker routes.",
        license(name = "MIT OR Apache-2.0"),
    ),
    paths(
        submit, estimate, list_runs, get_run, cancel, resume, events, artifacts, artifact, provenance,
        bundle, lease, heartbeat, started, progress, upload_artifact, upload_checkpoint,
        download_checkpoint, complete, fail, release, refuse, list_workers,
        healthz, metrics, openapi, index, file,
        submit_sweep, list_sweeps, get_sweep, cancel_sweep, resume_sweep, retry_failed, summary,
    ),
    components(schemas(
        p::RunState, p::RunOutcome, p::ProgressSample, p::AttemptView, p::RunLinks, p::RunView,
        p::RunList, p::ArtifactKind, p::ArtifactView, p::ArtifactList, p::RunEvent,
        p::StateChange, p::CancelRequested, p::ArtifactStored, p::RunEnded, p::CheckpointRef,
        p::CheckpointEvent, p::CheckpointSkipped, p::Restored, p::ProblemDetails,
        p::FieldProblem, p::FieldWarning, p::Health, p::LeaseRequest, p::WorkerInfo, p::LeaseGrant,
        p::AttemptStarted, p::SkippedCheckpoint, p::Heartbeat, p::HeartbeatReply,
        p::ProgressBatch, p::WorkerOutcome, p::CompleteRequest, p::FailReason, p::FailRequest,
        p::Accepted, p::WorkerCapacity, p::LeaseRefusal, p::WorkerView, p::WorkerList,
        p::SweepRequest, p::Parameters, p::SweepWindow, p::SweepCounts, p::SweepMember,
        p::SweepLinks, p::SweepView, p::SweepList, p::SweepAction, p::RunSweep,
        p::Calibration, p::CalibrationPoint, p::Estimate, p::EstimateBasis, p::EstimateView,
        p::ErrorClass,
    )),
    modifiers(&Bearer),
    tags(
        (name = "runs", description = "Submit, follow, cancel and download runs"),
        (name = "sweeps", description = "Parameter sweeps: one run per member, acted on whole"),
        (name = "worker", description = "The worker protocol: leases and fenced writes"),
        (name = "meta", description = "Health, metrics, this document"),
        (name = "dashboard", description = "The web dashboard (HTML, JavaScript, CSS) served at /"),
    ),
)]
struct ApiDoc;

struct Bearer;

impl Modify for Bearer {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The OpenAPI document as pretty JSON (with a final newline).
pub fn openapi_json() -> String {
    let mut text = ApiDoc::openapi()
        .to_pretty_json()
        .expect("the OpenAPI document serialises");
    text.push('\n');
    text
}
