//! The OpenAPI document, generated from the handlers' annotations and the wire types' schemas
//! (`shearflow_api`, `shearflow_protocol`). A copy is committed as `server/openapi.json` and a
//! test fails when the two differ; `server/tests/schemas.rs` validates real wire values (the
//! example cases, what the server answers) against it.

use std::collections::BTreeMap;

use shearflow_protocol as p;
use utoipa::openapi::schema::{AllOf, Discriminator, Schema};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{Ref, RefOr};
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
        submit, estimate, list_runs, get_run, cancel, resume, extend, events, artifacts, artifact, provenance,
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
        p::ErrorClass, p::ExtendRequest,
        shearflow_api::Case, shearflow_api::ResolvedCase, p::RunProvenance, p::SolverProvenance,
    )),
    modifiers(&Bearer, &Discriminators),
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

/// Discriminators on the serde-tagged unions. utoipa writes a tagged enum (`#[serde(tag)]`,
/// with or without `content`) as a `oneOf` of inline objects that each hold the tag as a
/// one-value enum, and supports a discriminator only on untagged enums of references. This
/// moves each variant into a component of its own (`RunOutcomeDiverged`, named by the union
/// and the tag value) and gives the union a discriminator on the tag with their mapping, so
/// that generated clients pick the variant by the tag.
struct Discriminators;

/// The property every variant of a `oneOf` carries as a required one-value string enum (the
/// serde tag), with the value of each variant, in order.
fn tag_of(items: &[RefOr<Schema>]) -> Option<(String, Vec<String>)> {
    let objects: Vec<_> = items
        .iter()
        .map(|item| match item {
            RefOr::T(Schema::Object(o)) => Some(o),
            _ => None,
        })
        .collect::<Option<_>>()?;
    let first = objects.first()?;
    first.properties.keys().find_map(|name| {
        let values = objects
            .iter()
            .map(|o| {
                if !o.required.contains(name) {
                    return None;
                }
                match o.properties.get(name)? {
                    RefOr::T(Schema::Object(tag)) => match tag.enum_values.as_deref()? {
                        [serde_json::Value::String(v)] => Some(v.clone()),
                        _ => None,
                    },
                    _ => None,
                }
            })
            .collect::<Option<Vec<_>>>()?;
        Some((name.clone(), values))
    })
}

/// `worker_error` or `oldroyd-b` as `WorkerError`, `OldroydB`.
fn camel(value: &str) -> String {
    value
        .split(['_', '-'])
        .map(|word| {
            let mut chars = word.chars();
            chars.next().map_or_else(String::new, |c| {
                c.to_uppercase().chain(chars).collect::<String>()
            })
        })
        .collect()
}

/// A variant that holds a record of its own (`Diverged(Divergence)`, the record inlined) is
/// written by utoipa as an `allOf` of the record's object (wrapped in a one-item `oneOf` that
/// carries the variant's description) and the object of the tag; this is the one object they
/// make together (the record's properties and the tag, the record's required fields then the
/// tag, the variant's description), as the wire has it: the same schema as a variant that
/// lists the record's fields itself. `None` when an item is not an inline object.
fn merged(all: &AllOf) -> Option<Schema> {
    let mut objects = all.items.iter().map(|item| match item {
        RefOr::T(Schema::Object(o)) => Some(o),
        RefOr::T(Schema::OneOf(one)) => match one.items.as_slice() {
            [RefOr::T(Schema::Object(o))] => Some(o),
            _ => None,
        },
        _ => None,
    });
    let mut out = objects.next()??.clone();
    for o in objects {
        let o = o?;
        out.properties
            .extend(o.properties.iter().map(|(k, v)| (k.clone(), v.clone())));
        out.required.extend(o.required.iter().cloned());
    }
    out.description = all.description.clone();
    Some(Schema::Object(out))
}

impl Modify for Discriminators {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let Some(components) = openapi.components.as_mut() else {
            return;
        };
        let mut variants = BTreeMap::new();
        for (union, schema) in components.schemas.iter_mut() {
            let RefOr::T(Schema::OneOf(one_of)) = schema else {
                continue;
            };
            for item in one_of.items.iter_mut() {
                if let RefOr::T(Schema::AllOf(all)) = item
                    && let Some(object) = merged(all)
                {
                    *item = RefOr::T(object);
                }
            }
            let Some((property, values)) = tag_of(&one_of.items) else {
                continue;
            };
            let mut mapping = BTreeMap::new();
            for (item, value) in one_of.items.iter_mut().zip(values) {
                let name = format!("{union}{}", camel(&value));
                let reference = Ref::from_schema_name(&name);
                mapping.insert(value, reference.ref_location.clone());
                variants.insert(name, std::mem::replace(item, RefOr::Ref(reference)));
            }
            let mut discriminator = Discriminator::new(property);
            discriminator.mapping = mapping;
            one_of.discriminator = Some(discriminator);
        }
        for (name, schema) in variants {
            assert!(
                !components.schemas.contains_key(&name),
                "the variant schema {name} would replace a component of that name"
            );
            components.schemas.insert(name, schema);
        }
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
