//! Provenance of a run, composed by the platform from its own records (every attempt with
//! its worker, build, machine, times, checkpoint resumed from and exit; every transition;
//! every artifact with its hash) and the solver's `provenance.json` of each attempt; and the
//! run as one archive with an RO-Crate 1.1 `ro-crate-metadata.json`.

use axum::Json;
use axum::extract::rejection::PathRejection;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};
use sha2::Digest;
use shearflow_protocol::{ArtifactKind, LogEvent, ProblemDetails, RunEvent};

use crate::AppState;
use crate::auth::Auth;
use crate::clock::rfc3339;
use crate::error::ApiError;
use crate::routes::runs::{artifact_view, path_error, visible_run};
use crate::store::{Role, RunRow};

/// Format tag of the composed record.
pub(crate) const FORMAT: &str = "shearflow-run-provenance/2";

/// The platform's record of a run, with each attempt's solver provenance.
pub(crate) async fn compose(state: &AppState, row: &RunRow) -> Result<Value, ApiError> {
    let id = row.id;
    let mut transitions = Vec::new();
    let mut checkpoint_events = Vec::new();
    let mut after = 0;
    loop {
        let page = state.store.events_after(id, after, 1000).await?;
        let Some(last) = page.last() else { break };
        after = last.seq;
        for e in page {
            match e.event {
                LogEvent::Run(RunEvent::State(change)) => transitions.push(change),
                LogEvent::Checkpoint(c) if c.kind() != "checkpoint" => {
                    checkpoint_events.push(json!({"event": c.kind(), "data": c}))
                }
                _ => {}
            }
        }
    }
    let attempts: Vec<Value> = state
        .store
        .attempt_records(id)
        .await?
        .into_iter()
        .map(|r| {
            let n = r.view.attempt;
            let own: Vec<_> = transitions.iter().filter(|t| t.attempt == n).collect();
            json!({
                "attempt": n,
                "worker": r.view.worker,
                "host": r.view.host,
                "worker_info": r.worker_info,
                "started_at": r.view.started_at,
                "ended_at": r.view.ended_at,
                "exit": r.view.exit,
                "resumed_from": r.view.resumed_from,
                "transitions": own,
                "solver": r.solver_provenance,
            })
        })
        .collect();
    let artifacts: Vec<_> = state
        .store
        .artifacts(id)
        .await?
        .iter()
        .map(|a| artifact_view(id, a))
        .collect();
    let case: Value = serde_json::from_str(&row.case_json)
        .map_err(|e| ApiError::Internal(format!("stored case of run {id}: {e}")))?;
    Ok(json!({
        "format": FORMAT,
        "run": {
            "id": id,
            "name": row.name,
            "owner": row.owner,
            "state": row.state,
            "outcome": row.outcome,
            "created_at": rfc3339(row.created_at),
            "ended_at": row.ended_at.map(rfc3339),
            "attempts": row.attempt,
            "lost_leases": row.lost_leases,
            "extends": row.extends,
        },
        "case": case,
        "case_hash": row.case_hash,
        "server": {"name": "shearflow-server", "version": env!("CARGO_PKG_VERSION")},
        "attempts": attempts,
        "transitions": transitions,
        "checkpoint_events": checkpoint_events,
        "artifacts": artifacts,
    }))
}

/// Provenance of a run, captured by the platform.
///
/// `run` (owner, state, outcome, times), the canonical `case` and `case_hash`, every attempt
/// (worker id, host, `worker_info`: solver version, git commit and dirty flag, build profile,
/// target features, CPU model, logical CPUs, threads; start and end, exit, the checkpoint it
/// `resumed_from`, its state transitions, and the solver's own `provenance.json` as `solver`),
/// every transition with its time and reason, every skipped or restored checkpoint, and every
/// artifact with its size and BLAKE3 hash.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/provenance",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The provenance", body = shearflow_protocol::RunProvenance),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read runs", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn provenance(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Json<Value>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_run(&state, &auth, &raw).await?;
    Ok(Json(compose(&state, &row).await?))
}

/// One file of the bundle.
struct Entry {
    name: String,
    data: Vec<u8>,
    media: &'static str,
    description: String,
}

/// The bundle's copy of the canonical case.
const CASE_NAME: &str = "case.json";
/// The bundle's copy of the platform's provenance record.
const RUN_PROVENANCE_NAME: &str = "run-provenance.json";

/// The media type of an artifact, by its name: what it is served as and what the bundle
/// says it is.
pub(crate) fn media_of(name: &str) -> &'static str {
    if name.ends_with(".json") {
        "application/json"
    } else if name.ends_with(".csv") {
        "text/csv"
    } else {
        "application/octet-stream"
    }
}

fn describe(name: &str) -> String {
    match name {
        shearflow_runner::SERIES_NAME => {
            "Time series of the run: one row per sample (docs/case-format.md)".into()
        }
        shearflow_runner::PARTICLES_NAME => {
            "Particle state per sample (docs/case-format.md)".into()
        }
        shearflow_runner::PROVENANCE_NAME => {
            "The solver's provenance record of the final attempt".into()
        }
        shearflow_runner::PROFILES_NAME => {
            "x-z averaged profiles across the gap, one block per time (docs/case-format.md)".into()
        }
        shearflow_runner::ALPHA_PDF_NAME => {
            "PDF of the particle axis angle to the flow, per time window (docs/case-format.md)"
                .into()
        }
        shearflow_runner::PHI_PROFILE_NAME => {
            "Particle volume fraction across the gap, per time window (docs/case-format.md)".into()
        }
        shearflow_runner::WINDOW_PARTICLES_NAME => {
            "Particles at the last sample of each time window (docs/case-format.md)".into()
        }
        shearflow_runner::PVD_NAME => {
            "ParaView time series of the field snapshots (docs/case-format.md)".into()
        }
        other if other.ends_with(&format!(".{}", shearflow_runner::FIELDS_EXTENSION)) => {
            format!("Field snapshot {other}: VTK ImageData, cell data")
        }
        other
            if other.ends_with(&format!(
                ".{}",
                shearflow_runner::PARTICLE_SNAPSHOT_EXTENSION
            )) =>
        {
            format!("Particle snapshot {other}: VTK PolyData")
        }
        other => format!("Output {other}"),
    }
}

/// `#owner-<name>` with every byte outside `[A-Za-z0-9._-]` percent-encoded (a valid IRI
/// fragment whatever the principal's name).
fn owner_id(owner: &str) -> String {
    let mut out = String::from("#owner-");
    for b in owner.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// The RO-Crate 1.1 metadata of the bundle's files.
fn ro_crate(row: &RunRow, provenance: &Value, files: &[Entry]) -> Value {
    let id = row.id;
    let owner = owner_id(&row.owner);
    let hashes = |e: &Entry| {
        json!({
            "@id": e.name,
            "@type": "File",
            "name": e.name,
            "description": e.description,
            "encodingFormat": e.media,
            "contentSize": e.data.len().to_string(),
            "sha256": format!("{:x}", sha2::Sha256::digest(&e.data)),
            "blake3": blake3::hash(&e.data).to_hex().to_string(),
        })
    };
    let attempts = provenance["attempts"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let last_solver = attempts
        .iter()
        .rev()
        .find_map(|a| a.get("worker_info").filter(|w| !w.is_null()))
        .cloned()
        .unwrap_or(Value::Null);
    let solver_version = last_solver["version"]
        .as_str()
        .unwrap_or(env!("CARGO_PKG_VERSION"))
        .to_owned();
    let mut solver = json!({
        "@id": "#shearflow",
        "@type": "SoftwareApplication",
        "name": "shearflow",
        "description": "Incompressible Navier-Stokes solver for rigid spheroids in planar Couette flow of Newtonian, Oldroyd-B and Giesekus fluids",
        "version": solver_version,
    });
    if let Some(commit) = last_solver["git_commit"].as_str() {
        let dirty = last_solver["git_dirty"].as_bool().unwrap_or(false);
        solver["identifier"] = json!(format!(
            "git:{commit}{}",
            if dirty { " (dirty)" } else { "" }
        ));
    }
    let start = attempts
        .first()
        .and_then(|a| a["started_at"].as_str())
        .map(str::to_owned);
    let end = row.ended_at.map(rfc3339);
    let published = end
        .clone()
        .unwrap_or_else(|| rfc3339(crate::clock::now_ms()));
    let outputs: Vec<Value> = files
        .iter()
        .filter(|f| f.name != CASE_NAME && f.name != RUN_PROVENANCE_NAME)
        .map(|f| json!({"@id": f.name}))
        .collect();
    let status = match row.state {
        shearflow_protocol::RunState::Succeeded => "http://schema.org/CompletedActionStatus",
        shearflow_protocol::RunState::Failed | shearflow_protocol::RunState::Cancelled => {
            "http://schema.org/FailedActionStatus"
        }
        _ => "http://schema.org/ActiveActionStatus",
    };
    let title = match &row.name {
        Some(n) => format!("shearflow run {id}: {n}"),
        None => format!("shearflow run {id}"),
    };
    let mut action = json!({
        "@id": format!("#run-{id}"),
        "@type": "CreateAction",
        "name": format!("Simulation of case {} (run {id}, {} attempt(s))", row.case_hash, row.attempt),
        "instrument": {"@id": "#shearflow"},
        "agent": {"@id": owner},
        "object": [{"@id": CASE_NAME}],
        "result": outputs,
        "actionStatus": {"@id": status},
    });
    if let Some(start) = start {
        action["startTime"] = json!(start);
    }
    if let Some(end) = end {
        action["endTime"] = json!(end);
    }
    let mut graph = vec![
        json!({
            "@id": "ro-crate-metadata.json",
            "@type": "CreativeWork",
            "conformsTo": {"@id": "https://w3id.org/ro/crate/1.1"},
            "about": {"@id": "./"},
        }),
        json!({
            "@id": "./",
            "@type": "Dataset",
            "name": title,
            "description": format!(
                "Outputs of shearflow run {id} (case hash {}), state {}, with the case, the \
                 platform's provenance record and the solver's",
                row.case_hash,
                row.state.as_str()
            ),
            "datePublished": published,
            "identifier": row.case_hash,
            "hasPart": files.iter().map(|f| json!({"@id": f.name})).collect::<Vec<_>>(),
            "mentions": {"@id": format!("#run-{id}")},
        }),
    ];
    graph.extend(files.iter().map(hashes));
    graph.push(solver);
    graph.push(json!({
        "@id": owner,
        "@type": "Person",
        "name": row.owner,
        "description": "The principal that submitted the run",
    }));
    graph.push(action);
    json!({
        "@context": [
            "https://w3id.org/ro/crate/1.1/context",
            {
                "sha256": "https://w3id.org/ro/terms#sha256",
                "blake3": "https://github.com/BLAKE3-team/BLAKE3#blake3",
            },
        ],
        "@graph": graph,
    })
}

/// The run as one archive (POSIX tar): its outputs, `case.json` (the canonical case),
/// `run-provenance.json` (as `GET .../provenance`) and an RO-Crate 1.1
/// `ro-crate-metadata.json` describing them (File entities with sha256, blake3 and
/// contentSize; a CreateAction with the solver as instrument, the owner as agent, start and
/// end time, the case as object and the outputs as result), all under `run-{id}/`.
/// Checkpoints are not included. Every output is checked against its hash first.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/bundle",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The archive", content_type = "application/x-tar", body = Vec<u8>,
            headers(("Content-Disposition" = String, description = "attachment; filename=\"run-{id}.tar\""))),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read runs", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 500, description = "A stored output does not match its hash", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn bundle(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_run(&state, &auth, &raw).await?;
    let provenance = compose(&state, &row).await?;
    let mut files = vec![Entry {
        name: CASE_NAME.into(),
        data: row.case_json.clone().into_bytes(),
        media: "application/json",
        description: "The canonical case (every default applied) the run was made from".into(),
    }];
    for a in state.store.artifacts(row.id).await? {
        // The bundle is built in memory: field snapshots (up to 1 000 of up to hundreds of MiB
        // each) stay out of it; `shearflow fetch` downloads them.
        if a.kind != ArtifactKind::Output || shearflow_runner::is_snapshot_output(&a.name) {
            continue;
        }
        let path = state.blobs.verify(&a.stored_as, &a.blake3).await?;
        let data = tokio::fs::read(&path)
            .await
            .map_err(|e| ApiError::Internal(format!("reading {}: {e}", path.display())))?;
        files.push(Entry {
            media: media_of(&a.name),
            description: describe(&a.name),
            name: a.name,
            data,
        });
    }
    files.push(Entry {
        name: RUN_PROVENANCE_NAME.into(),
        data: serde_json::to_vec_pretty(&provenance).expect("serialises"),
        media: "application/json",
        description: "The platform's provenance record: attempts, workers, builds, hosts, \
                      transitions, checkpoints, artifact hashes"
            .into(),
    });
    let crate_meta = ro_crate(&row, &provenance, &files);
    files.push(Entry {
        name: "ro-crate-metadata.json".into(),
        data: serde_json::to_vec_pretty(&crate_meta).expect("serialises"),
        media: "application/ld+json",
        description: String::new(),
    });
    let id = row.id;
    let mtime = (row.ended_at.unwrap_or(row.created_at) / 1000).max(0) as u64;
    let archive = tokio::task::spawn_blocking(move || -> std::io::Result<Vec<u8>> {
        let mut builder = tar::Builder::new(Vec::new());
        for f in &files {
            let mut h = tar::Header::new_ustar();
            h.set_size(f.data.len() as u64);
            h.set_mode(0o644);
            h.set_mtime(mtime);
            h.set_entry_type(tar::EntryType::Regular);
            builder.append_data(&mut h, format!("run-{id}/{}", f.name), f.data.as_slice())?;
        }
        builder.into_inner()
    })
    .await
    .map_err(|e| ApiError::Internal(format!("building the bundle: {e}")))?
    .map_err(|e| ApiError::Internal(format!("building the bundle: {e}")))?;
    let mut response = (StatusCode::OK, archive).into_response();
    let h = response.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/x-tar"),
    );
    h.insert(
        header::CONTENT_DISPOSITION,
        HeaderValue::from_str(&format!("attachment; filename=\"run-{id}.tar\"")).expect("ascii"),
    );
    Ok(response)
}
