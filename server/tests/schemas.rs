//! The OpenAPI document describes the JSON the service really speaks: real wire values (the
//! example cases of `examples/` and `docs/case-format.md`, every variant of the tagged unions,
//! and what a server in this process answers through a whole run played by the test with the
//! solver's real `provenance.json`) are validated against the document's schemas with a JSON
//! Schema 2020-12 validator, every object closed (no property the document does not name).
//! Mutated cases (an unknown field, a wrong enum value, a wrong type, a missing section, a
//! value out of range) are refused by the schema, by `shearflow_api` and by the server.
//! A wire type that changes without the document changing fails here.

use std::path::{Path, PathBuf};
use std::time::Duration;

use futures_util::StreamExt;
use serde_json::{Value, json};
use shearflow_api::{Case, ResolvedFluid, TimeStep};
use shearflow_protocol::{
    CheckpointEvent, CheckpointRef, CheckpointSkipped, Divergence, FieldProblem, LeaseGrant,
    ProgressSample, Restored, RunEnded, RunEvent, RunOutcome, RunState, SolverOutcome, SseParser,
    StateChange, WorkerOutcome,
};
use shearflow_server::{Config, Server};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The document's schemas, each usable as the root of a validator.
struct Schemas {
    components: Value,
}

/// Sets `additionalProperties: false` on every object schema that names properties and says
/// nothing of others, at any depth: a value with a field the document does not name fails.
/// A composition (`allOf`, the schema of a `#[serde(flatten)]` field) is closed as a whole
/// with `unevaluatedProperties: false` instead, since each part names only its own fields;
/// so are the parts it names by reference (`Sample` in `ProgressSample`): closed alone they
/// would refuse the other parts' fields.
fn close(components: &mut Value) {
    let mut parts = Vec::new();
    composed_refs(components, &mut parts);
    if let Some(schemas) = components["schemas"].as_object_mut() {
        for (name, schema) in schemas.iter_mut() {
            if !parts.contains(name) {
                close_schema(schema, false);
            }
        }
    }
}

/// The component names that an `allOf` refers to, anywhere.
fn composed_refs(schema: &Value, out: &mut Vec<String>) {
    match schema {
        Value::Object(map) => {
            for part in map
                .get("allOf")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
            {
                if let Some(name) = part["$ref"].as_str().and_then(|r| r.rsplit('/').next()) {
                    out.push(name.to_owned());
                }
            }
            map.values().for_each(|v| composed_refs(v, out));
        }
        Value::Array(items) => items.iter().for_each(|v| composed_refs(v, out)),
        _ => {}
    }
}

fn close_schema(schema: &mut Value, part_of_composition: bool) {
    match schema {
        Value::Object(map) => {
            let composed = map.contains_key("allOf");
            if composed && !map.contains_key("unevaluatedProperties") {
                map.insert("unevaluatedProperties".into(), Value::Bool(false));
            }
            if !part_of_composition
                && map.contains_key("properties")
                && !map.contains_key("additionalProperties")
            {
                map.insert("additionalProperties".into(), Value::Bool(false));
            }
            for (key, value) in map.iter_mut() {
                match (key.as_str(), value) {
                    ("allOf", Value::Array(parts)) => {
                        parts.iter_mut().for_each(|p| close_schema(p, true))
                    }
                    (_, value) => close_schema(value, false),
                }
            }
        }
        Value::Array(items) => items.iter_mut().for_each(|v| close_schema(v, false)),
        _ => {}
    }
}

impl Schemas {
    fn of_document() -> Self {
        let doc: Value = serde_json::from_str(&shearflow_server::openapi_json()).unwrap();
        let mut components = doc["components"].clone();
        close(&mut components);
        Self { components }
    }

    /// Every error of `value` against the component schema `name`.
    fn errors(&self, name: &str, value: &Value) -> Vec<String> {
        assert!(
            self.components["schemas"][name].is_object(),
            "the document has a schema {name}"
        );
        let root = json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "$ref": format!("#/components/schemas/{name}"),
            "components": self.components,
        });
        let validator = jsonschema::draft202012::new(&root).expect("the schema compiles");
        validator
            .iter_errors(value)
            .map(|e| format!("{} at {}", e, e.instance_path()))
            .collect()
    }

    #[track_caller]
    fn assert_valid(&self, name: &str, value: &Value) {
        let errors = self.errors(name, value);
        assert!(
            errors.is_empty(),
            "{name} does not describe {value}:\n{}",
            errors.join("\n")
        );
    }

    #[track_caller]
    fn assert_valid_as<T: serde::Serialize>(&self, name: &str, value: &T) {
        self.assert_valid(name, &serde_json::to_value(value).unwrap());
    }
}

/// Every example case: the `.toml` files of `examples/` and the TOML and JSON blocks of
/// `docs/case-format.md` that are whole cases, each as a JSON document (as a client sends it).
fn example_cases() -> Vec<(String, Value)> {
    let mut out = Vec::new();
    let mut files: Vec<_> = std::fs::read_dir(repo().join("examples"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    for path in files {
        let text = std::fs::read_to_string(&path).unwrap();
        let doc: toml::Table = toml::from_str(&text).unwrap();
        out.push((
            path.display().to_string(),
            serde_json::to_value(doc).unwrap(),
        ));
    }
    let docs = std::fs::read_to_string(repo().join("docs/case-format.md")).unwrap();
    let blocks = docs.split("```").skip(1).step_by(2);
    let mut n = 0;
    for block in blocks {
        n += 1;
        let (lang, body) = block.split_once('\n').unwrap_or((block, ""));
        let doc = match lang.trim() {
            "toml" if Case::from_toml_str(body).is_ok() => {
                serde_json::to_value(toml::from_str::<toml::Table>(body).unwrap()).unwrap()
            }
            "json" if Case::from_json_str(body).is_ok() => serde_json::from_str(body).unwrap(),
            _ => continue,
        };
        out.push((format!("docs/case-format.md block {n}"), doc));
    }
    out
}

#[test]
fn every_example_case_and_its_resolved_form_match_the_document() {
    let schemas = Schemas::of_document();
    let examples = example_cases();
    let from_docs = examples
        .iter()
        .filter(|(name, _)| name.starts_with("docs/"))
        .count();
    assert!(
        examples.len() >= 6 && from_docs >= 2,
        "{} examples",
        examples.len()
    );
    for (name, doc) in &examples {
        let errors = schemas.errors("Case", doc);
        assert!(errors.is_empty(), "{name}: {}", errors.join("\n"));
        // As the CLI sends it (the parsed case written back), and resolved.
        let case = Case::from_json_str(&doc.to_string()).unwrap();
        schemas.assert_valid_as("Case", &case);
        let resolved = case.validate().unwrap();
        schemas.assert_valid_as("ResolvedCase", &resolved);
    }
    // The document's own example is a case that validates.
    let example = &schemas.components["schemas"]["Case"]["examples"][0];
    schemas.assert_valid("Case", example);
    Case::from_json_str(&example.to_string())
        .unwrap()
        .validate()
        .unwrap();
}

/// A change to a case: what it does, and the pointer the refusal names.
type Mutation = (&'static str, &'static str, fn(&mut Value));

fn mutations() -> Vec<Mutation> {
    vec![
        ("an unknown top-level field", "/colour", |c| {
            c["colour"] = json!("blue")
        }),
        ("an unknown field in a section", "/fluid/dee", |c| {
            c["fluid"]["dee"] = json!(1.0)
        }),
        ("a wrong fluid model", "/fluid/model", |c| {
            c["fluid"]["model"] = json!("maxwell")
        }),
        ("a wrong initial flow", "/initial/flow", |c| {
            c["initial"]["flow"] = json!("poiseuille")
        }),
        (
            "a wrong transfer kernel",
            "/numerics/transfer_kernel",
            |c| c["numerics"]["transfer_kernel"] = json!("gauss"),
        ),
        (
            "a dt that is neither auto nor a number",
            "/numerics/dt",
            |c| c["numerics"]["dt"] = json!("fast"),
        ),
        ("a zero dt", "/numerics/dt", |c| {
            c["numerics"]["dt"] = json!(0.0)
        }),
        ("a string for a number", "/flow/re", |c| {
            c["flow"]["re"] = json!("0.5")
        }),
        // serde names the document itself (`missing field `run``).
        ("a missing section", "", |c| {
            c.as_object_mut().unwrap().remove("run");
        }),
        ("too few cells", "/numerics/cells", |c| {
            c["numerics"]["cells"] = json!(2)
        }),
        ("a negative cell count", "/numerics/cells", |c| {
            c["numerics"]["cells"] = json!(-32)
        }),
        ("alpha above 0.5", "/fluid/alpha", |c| {
            c["fluid"]["alpha"] = json!(0.7)
        }),
        ("a negative t_end", "/run/t_end", |c| {
            c["run"]["t_end"] = json!(-1.0)
        }),
        ("a position of two numbers", "/particles/0/position", |c| {
            c["particles"] = json!([{"a": 0.1, "b": 0.05, "position": [0.0, 0.0],
                "orientation": [1.0, 0.0, 0.0]}])
        }),
        ("a wrong particle motion", "/particles/0/motion", |c| {
            c["particles"] = json!([{"a": 0.1, "b": 0.05, "position": [0.0, 0.0, 0.0],
                "orientation": [1.0, 0.0, 0.0], "motion": "spinning"}])
        }),
    ]
}

fn base_case() -> Value {
    let text = std::fs::read_to_string(repo().join("examples/giesekus-couette-de1.toml")).unwrap();
    serde_json::to_value(toml::from_str::<toml::Table>(&text).unwrap()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutated_cases_are_refused_by_the_schema_the_parser_and_the_server() {
    let schemas = Schemas::of_document();
    let s = start().await;
    let base = base_case();
    schemas.assert_valid("Case", &base);
    let (status, _) = s.submit(&base).await;
    assert_eq!(status, 202, "the unchanged case is accepted");
    for (what, pointer, mutate) in mutations() {
        let mut case = base.clone();
        mutate(&mut case);
        assert!(
            !schemas.errors("Case", &case).is_empty(),
            "the schema accepts {what}: {case}"
        );
        let parsed = Case::from_json_str(&case.to_string())
            .map_err(|e| e.problems())
            .and_then(|c| c.validate().map(|_| ()));
        assert!(parsed.is_err(), "shearflow_api accepts {what}");
        let (status, body) = s.submit(&case).await;
        assert_eq!(status, 422, "the server accepts {what}: {body}");
        let pointers: Vec<&str> = body["problems"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["pointer"].as_str().unwrap())
            .collect();
        assert!(
            pointers.iter().any(|p| p.starts_with(pointer)),
            "{what}: the server names {pointers:?}, not {pointer}"
        );
        schemas.assert_valid("ProblemDetails", &body);
    }
}

/// The closed document still refuses a field it does not name, inside a composition too: a
/// progress sample (the solver's `Sample` flattened beside the particle means) with a stray
/// field, or without a field of either part.
#[test]
fn a_closed_composition_refuses_unnamed_and_missing_fields() {
    let schemas = Schemas::of_document();
    let mut sample = serde_json::to_value(ProgressSample {
        mean_abs_pz: Some(0.5),
        ..ProgressSample::default()
    })
    .unwrap();
    schemas.assert_valid("ProgressSample", &sample);
    sample["bogus"] = json!(1);
    assert!(!schemas.errors("ProgressSample", &sample).is_empty());
    sample.as_object_mut().unwrap().remove("bogus");
    sample.as_object_mut().unwrap().remove("n1");
    assert!(!schemas.errors("ProgressSample", &sample).is_empty());
    sample["n1"] = json!(0.0);
    sample["mean_abs_pz"] = json!("half");
    assert!(!schemas.errors("ProgressSample", &sample).is_empty());
}

#[test]
fn every_variant_of_the_tagged_unions_matches_its_schema_and_the_tag_is_the_discriminator() {
    let schemas = Schemas::of_document();
    let problem = FieldProblem {
        pointer: "/numerics/cells".into(),
        message: "too many".into(),
    };
    let outcomes = [
        RunOutcome::Completed,
        RunOutcome::Cancelled { by: "user".into() },
        RunOutcome::Diverged(Divergence {
            time: 1.5,
            step: 300,
            field: "min_eig_b".into(),
            cell: [1, 2, 3],
            value: -0.5,
        }),
        // a NaN or infinite value is reported as null
        RunOutcome::Diverged(Divergence {
            time: 1.5,
            step: 300,
            field: "u".into(),
            cell: [1, 2, 3],
            value: f64::NAN,
        }),
        RunOutcome::Invalid {
            problems: vec![problem.clone()],
        },
        RunOutcome::WorkerError {
            message: "disk".into(),
        },
        RunOutcome::LeaseLostTooOften { lost_leases: 3 },
    ];
    for o in &outcomes {
        schemas.assert_valid_as("RunOutcome", o);
    }
    for o in [
        WorkerOutcome::Completed,
        WorkerOutcome::Interrupted,
        WorkerOutcome::Diverged(Divergence {
            time: 1.0,
            step: 2,
            field: "u".into(),
            cell: [0, 0, 0],
            value: 1e300,
        }),
        WorkerOutcome::Diverged(Divergence {
            time: 1.0,
            step: 2,
            field: "u".into(),
            cell: [0, 0, 0],
            value: f64::NAN,
        }),
    ] {
        schemas.assert_valid_as("WorkerOutcome", &o);
    }
    for o in [
        SolverOutcome::Completed,
        SolverOutcome::Interrupted,
        SolverOutcome::Diverged(Divergence {
            time: 1.0,
            step: 2,
            field: "u".into(),
            cell: [0, 0, 0],
            value: 1e300,
        }),
        SolverOutcome::Diverged(Divergence {
            time: 5e-324,
            step: 1,
            field: "u".into(),
            cell: [0, 0, 0],
            value: f64::NAN,
        }),
    ] {
        schemas.assert_valid_as("SolverOutcome", &o);
    }
    for f in [
        ResolvedFluid::Newtonian,
        ResolvedFluid::OldroydB {
            de: 1.0,
            eta_r: 0.5,
        },
        ResolvedFluid::Giesekus {
            de: 1.0,
            alpha: 0.2,
            eta_r: 0.091,
        },
    ] {
        schemas.assert_valid_as("ResolvedFluid", &f);
    }
    schemas.assert_valid_as("TimeStep", &TimeStep::Auto);
    schemas.assert_valid_as("TimeStep", &TimeStep::Fixed(5e-4));
    let checkpoint = CheckpointRef {
        name: "ckpt-000000000010.sfck".into(),
        step: 10,
        t: 0.1,
        bytes: 100,
        blake3: "blake3:00".into(),
        attempt: 1,
    };
    let events = [
        RunEvent::State(StateChange {
            from: None,
            to: RunState::Queued,
            reason: "submitted".into(),
            attempt: 0,
            at: "2026-01-01T00:00:00Z".into(),
        }),
        RunEvent::Progress(ProgressSample {
            pz: Some(0.5),
            ..ProgressSample::default()
        }),
        RunEvent::End(RunEnded {
            state: RunState::Failed,
            outcome: outcomes[2].clone(),
        }),
    ];
    for e in &events {
        schemas.assert_valid_as("RunEvent", e);
    }
    for e in [
        CheckpointEvent::Checkpoint(checkpoint.clone()),
        CheckpointEvent::CheckpointSkipped(CheckpointSkipped {
            name: checkpoint.name.clone(),
            step: 10,
            reason: "hash".into(),
            attempt: 2,
        }),
        CheckpointEvent::Restored(Restored {
            attempt: 2,
            checkpoint,
        }),
    ] {
        schemas.assert_valid_as("CheckpointEvent", &e);
    }

    // The tag is the discriminator, and each value maps to its variant's schema.
    for (union, tag, values) in [
        (
            "RunOutcome",
            "reason",
            &[
                "completed",
                "cancelled",
                "diverged",
                "invalid",
                "worker_error",
                "lease_lost_too_often",
            ][..],
        ),
        (
            "WorkerOutcome",
            "outcome",
            &["completed", "interrupted", "diverged"][..],
        ),
        (
            "SolverOutcome",
            "outcome",
            &["completed", "interrupted", "diverged"][..],
        ),
        (
            "ResolvedFluid",
            "model",
            &["newtonian", "oldroyd-b", "giesekus"][..],
        ),
        (
            "RunEvent",
            "kind",
            &["state", "progress", "cancel_requested", "artifact", "end"][..],
        ),
        (
            "CheckpointEvent",
            "kind",
            &["checkpoint", "checkpoint_skipped", "restored"][..],
        ),
    ] {
        let schema = &schemas.components["schemas"][union];
        assert_eq!(schema["discriminator"]["propertyName"], tag, "{union}");
        let mapping = schema["discriminator"]["mapping"].as_object().unwrap();
        let mut keys: Vec<&str> = mapping.keys().map(String::as_str).collect();
        let mut want = values.to_vec();
        keys.sort_unstable();
        want.sort_unstable();
        assert_eq!(keys, want, "{union}");
        for target in mapping.values() {
            let name = target
                .as_str()
                .unwrap()
                .strip_prefix("#/components/schemas/")
                .unwrap();
            assert!(schemas.components["schemas"][name].is_object(), "{target}");
        }
        // A tag value the union does not have is refused.
        let mut wrong = serde_json::to_value(match union {
            "RunOutcome" => json!({"reason": "completed"}),
            _ => json!({}),
        })
        .unwrap();
        wrong[tag] = json!("exploded");
        assert!(!schemas.errors(union, &wrong).is_empty(), "{union}");
    }
}

// ---------------------------------------------------------------------------------------------
// A server in this process, the worker played by the test.

struct Running {
    url: String,
    http: reqwest::Client,
    _data: tempfile::TempDir,
    _task: tokio::task::JoinHandle<()>,
}

async fn start() -> Running {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().to_path_buf(), "127.0.0.1:0".parse().unwrap());
    let server = Server::build(config).await.unwrap();
    let url = server.url();
    let task = tokio::spawn(async move {
        server.run_until(std::future::pending()).await.unwrap();
    });
    Running {
        url,
        http: reqwest::Client::new(),
        _data: data,
        _task: task,
    }
}

impl Running {
    fn req(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        self.http.request(method, format!("{}{path}", self.url))
    }

    async fn submit(&self, case: &Value) -> (u16, Value) {
        let r = self
            .req(reqwest::Method::POST, "/v1/runs")
            .header("content-type", "application/json")
            .body(case.to_string())
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.json().await.unwrap())
    }

    async fn estimate(&self, case: &Value) -> (u16, Value) {
        let r = self
            .req(reqwest::Method::POST, "/v1/estimates")
            .header("content-type", "application/json")
            .body(case.to_string())
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.json().await.unwrap())
    }

    async fn get(&self, path: &str) -> Value {
        let r = self.req(reqwest::Method::GET, path).send().await.unwrap();
        assert_eq!(r.status(), 200, "GET {path}");
        r.json().await.unwrap()
    }

    /// A worker write with the lease token; returns the answer's JSON.
    async fn worker(&self, g: &LeaseGrant, what: &str, body: Value) -> Value {
        let r = self
            .req(
                reqwest::Method::POST,
                &format!("/v1/worker/runs/{}/{what}", g.run_id),
            )
            .header("lease-token", &g.lease_token)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{what}");
        r.json().await.unwrap()
    }

    async fn upload(&self, g: &LeaseGrant, name: &str, data: &[u8]) {
        let r = self
            .req(
                reqwest::Method::PUT,
                &format!("/v1/worker/runs/{}/artifacts/{name}", g.run_id),
            )
            .header("lease-token", &g.lease_token)
            .header(
                "content-blake3",
                format!("blake3:{}", blake3::hash(data).to_hex()),
            )
            .body(data.to_vec())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "upload {name}");
    }
}

/// A calibration of the Giesekus model on 4 and 8 cells, as `shearflow bench --calibrate`
/// writes one (numbers made up: the schema is what is checked).
fn calibration() -> Value {
    let point = |cells: u32, ns: f64| {
        json!({"model": "giesekus", "cells": cells, "ns_per_cell_step": ns,
            "sample_ns_per_cell": 10.0, "setup_ns_per_cell": 100.0})
    };
    json!({"format": shearflow_protocol::CALIBRATION_FORMAT, "version": "0.0.0",
        "git_commit": "unknown", "cpu_model": "Test CPU", "logical_cpus": 2, "simd": "sse2",
        "threads": 1, "measured_at": "2026-12-18T00:00:00+00:00",
        "checkpoint_bytes_per_second": 1e8, "points": [point(4, 300.0), point(8, 250.0)]})
}

/// A fluid-only case on a 4-cell grid: a few steps.
fn small_case() -> Value {
    json!({"name": "schemas", "domain": {"lx": 1.0, "ly": 1.0, "lz": 1.0}, "flow": {"re": 0.5},
        "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091},
        "numerics": {"cells": 4}, "run": {"t_end": 0.02, "sample_every": 0.01}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_answer_of_a_run_and_a_sweep_matches_the_document() {
    let schemas = Schemas::of_document();
    let s = start().await;
    let (status, run) = s.submit(&small_case()).await;
    assert_eq!(status, 202, "{run}");
    schemas.assert_valid("RunView", &run);
    let id = run["id"].as_i64().unwrap();

    // The worker's side, with the solver's real outputs.
    let lease = json!({"worker_id": "w-1", "host": "node-1", "wait_ms": 5000,
        "capacity": {"cores": 1, "memory_bytes": 1u64 << 32},
        "worker_info": {"version": "0.1.0", "git_commit": "abc", "git_dirty": false,
            "profile": "release", "arch": "x86_64", "target_features": ["sse2"],
            "cpu_model": "Test CPU", "logical_cpus": 2, "threads": 1}});
    schemas.assert_valid("LeaseRequest", &lease);
    let r = s
        .req(reqwest::Method::POST, "/v1/worker/lease")
        .json(&lease)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let grant: Value = r.json().await.unwrap();
    schemas.assert_valid("LeaseGrant", &grant);
    let g: LeaseGrant = serde_json::from_value(grant).unwrap();
    assert_eq!(g.run_id, id);
    schemas.assert_valid("Accepted", &s.worker(&g, "started", json!({})).await);
    let reply = s
        .worker(&g, "heartbeat", json!({"step": 1, "t": 0.01}))
        .await;
    schemas.assert_valid("HeartbeatReply", &reply);

    let out = tempfile::tempdir().unwrap();
    let plan = shearflow_runner::plan_portable(&g.case).unwrap();
    let report = tokio::task::spawn_blocking({
        let dir = out.path().to_path_buf();
        move || {
            let options = shearflow_runner::RunOptions {
                calibration: Some(serde_json::from_value(calibration()).unwrap()),
                ..Default::default()
            };
            shearflow_runner::run(&plan, &dir, options)
        }
    })
    .await
    .unwrap()
    .unwrap();
    let series = std::fs::read(out.path().join("series.csv")).unwrap();
    let solver = std::fs::read(out.path().join("provenance.json")).unwrap();
    let solver_json: Value = serde_json::from_slice(&solver).unwrap();
    assert!(
        solver_json["estimate"]["wall_seconds"].is_number(),
        "{solver_json}"
    );
    schemas.assert_valid("SolverProvenance", &solver_json);
    let batch = json!({"samples": [{"t": 0.01, "step": 1, "wall_shear_stress": 1.0, "n1": 0.1,
        "max_divergence": 1e-14, "min_eig_b": 1.0}]});
    schemas.assert_valid("ProgressBatch", &batch);
    schemas.assert_valid("Accepted", &s.worker(&g, "progress", batch).await);
    s.upload(&g, "series.csv", &series).await;
    s.upload(&g, "provenance.json", &solver).await;
    let complete = json!({"outcome": {"outcome": "completed"}, "steps": report.steps,
        "wall_seconds": 0.1});
    schemas.assert_valid("CompleteRequest", &complete);
    schemas.assert_valid("Accepted", &s.worker(&g, "complete", complete).await);

    // The client's side.
    let run = s.get(&format!("/v1/runs/{id}")).await;
    assert_eq!(run["state"], "succeeded");
    schemas.assert_valid("RunView", &run);
    schemas.assert_valid("RunList", &s.get("/v1/runs").await);
    let artifacts = s.get(&format!("/v1/runs/{id}/artifacts")).await;
    schemas.assert_valid("ArtifactList", &artifacts);
    let provenance = s.get(&format!("/v1/runs/{id}/provenance")).await;
    assert_eq!(provenance["attempts"][0]["solver"], solver_json);
    schemas.assert_valid("RunProvenance", &provenance);
    let downloaded = s
        .get(&format!("/v1/runs/{id}/artifacts/provenance.json"))
        .await;
    schemas.assert_valid("SolverProvenance", &downloaded);

    // Every event of the log, as the stream sends it.
    let r = s
        .req(reqwest::Method::GET, &format!("/v1/runs/{id}/events"))
        .send()
        .await
        .unwrap();
    let mut body = r.bytes_stream();
    let mut parser = SseParser::default();
    let mut kinds = Vec::new();
    let read = async {
        while let Some(chunk) = body.next().await {
            for m in parser.feed(&chunk.unwrap()) {
                let event = json!({"kind": m.event, "data": serde_json::from_str::<Value>(&m.data).unwrap()});
                let union = match m.event.as_str() {
                    "checkpoint" | "checkpoint_skipped" | "restored" => "CheckpointEvent",
                    _ => "RunEvent",
                };
                schemas.assert_valid(union, &event);
                kinds.push(m.event);
            }
        }
    };
    tokio::time::timeout(Duration::from_secs(20), read)
        .await
        .expect("the stream of an ended run ends");
    for kind in ["state", "progress", "artifact", "end"] {
        assert!(kinds.iter().any(|k| k == kind), "{kinds:?}");
    }

    // Sweeps, workers, health, and an error answer.
    let request = json!({"base": small_case(), "grid": {"/fluid/de": [0.5, 1.0]},
        "name": "schemas", "window": {"last_fraction": 0.5}});
    schemas.assert_valid("SweepRequest", &request);
    let r = s
        .req(reqwest::Method::POST, "/v1/sweeps")
        .json(&request)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let sweep: Value = r.json().await.unwrap();
    schemas.assert_valid("SweepView", &sweep);
    let sweep_id = sweep["id"].as_i64().unwrap();
    schemas.assert_valid("SweepView", &s.get(&format!("/v1/sweeps/{sweep_id}")).await);
    schemas.assert_valid("SweepList", &s.get("/v1/sweeps").await);
    let r = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/sweeps/{sweep_id}/cancel"),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    schemas.assert_valid("SweepAction", &r.json().await.unwrap());
    let member = s
        .get(&format!(
            "/v1/runs/{}",
            sweep["members"][0]["run_id"].as_i64().unwrap()
        ))
        .await;
    assert!(member["sweep"].is_object());
    schemas.assert_valid("RunView", &member);
    let workers = s.get("/v1/workers").await;
    assert_eq!(workers["total"], 1);
    schemas.assert_valid("WorkerList", &workers);

    // Estimates: without a calibration, for a calibrated worker, and a case that cannot run.
    let (status, view) = s.estimate(&small_case()).await;
    assert_eq!(status, 200, "{view}");
    assert!(view["estimate"]["wall_seconds"].is_null(), "{view}");
    schemas.assert_valid("EstimateView", &view);
    let lease = json!({"worker_id": "w-2", "host": "node-2", "wait_ms": 0,
        "capacity": {"cores": 1, "memory_bytes": 1u64 << 32, "calibration": calibration()}});
    schemas.assert_valid("LeaseRequest", &lease);
    let r = s
        .req(reqwest::Method::POST, "/v1/worker/lease")
        .json(&lease)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let (status, view) = s.estimate(&small_case()).await;
    assert_eq!(status, 200, "{view}");
    assert_eq!(view["estimate"]["basis"]["worker_id"], "w-2", "{view}");
    schemas.assert_valid("EstimateView", &view);
    schemas.assert_valid("WorkerList", &s.get("/v1/workers").await);
    let mut bad = small_case();
    bad["numerics"]["cells"] = json!(2);
    bad["flow"]["re"] = json!(-1.0);
    let (status, body) = s.estimate(&bad).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["problems"].as_array().unwrap().len(), 2, "{body}");
    schemas.assert_valid("ProblemDetails", &body);
    schemas.assert_valid("Health", &s.get("/healthz").await);
    let r = s
        .req(reqwest::Method::GET, "/v1/runs/999")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    schemas.assert_valid("ProblemDetails", &r.json().await.unwrap());

    // The closed schemas catch a field the document does not name.
    let mut drifted = run.clone();
    drifted["progress_percent"] = json!(100);
    assert!(!schemas.errors("RunView", &drifted).is_empty());
    let mut drifted = provenance.clone();
    drifted["attempts"][0]["solver"]["build"]["rustc"] = json!("1.95");
    assert!(!schemas.errors("RunProvenance", &drifted).is_empty());
}
