//! The committed `server/openapi.json` is the document the code generates. After an API
//! change, regenerate it with `UPDATE_OPENAPI=1 cargo test -p shearflow-server --test openapi`
//! and review the diff.

#[test]
fn openapi_json_matches_the_committed_snapshot() {
    let generated = shearflow_server::openapi_json();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi.json");
    if std::env::var_os("UPDATE_OPENAPI").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "server/openapi.json is stale: run UPDATE_OPENAPI=1 cargo test -p shearflow-server --test openapi"
    );
    let doc: serde_json::Value = serde_json::from_str(&generated).unwrap();
    for path in [
        "/v1/runs",
        "/v1/runs/{id}",
        "/v1/runs/{id}/events",
        "/v1/runs/{id}/cancel",
        "/v1/runs/{id}/artifacts",
        "/v1/runs/{id}/artifacts/{name}",
        "/v1/runs/{id}/provenance",
        "/v1/runs/{id}/resume",
        "/v1/runs/{id}/bundle",
        "/v1/estimates",
        "/v1/sweeps",
        "/v1/sweeps/{id}",
        "/v1/sweeps/{id}/cancel",
        "/v1/sweeps/{id}/resume",
        "/v1/sweeps/{id}/retry-failed",
        "/v1/sweeps/{id}/summary.csv",
        "/v1/worker/lease",
        "/v1/worker/runs/{id}/heartbeat",
        "/v1/worker/runs/{id}/started",
        "/v1/worker/runs/{id}/checkpoints/{name}",
        "/v1/worker/runs/{id}/refuse",
        "/v1/workers",
        "/healthz",
        "/metrics",
        "/openapi.json",
        "/",
        "/dashboard/{file}",
    ] {
        assert!(doc["paths"][path].is_object(), "{path} is documented");
    }
}

/// The names of the component schemas `schema` reaches through `$ref`, itself included.
fn reachable(doc: &serde_json::Value, schema: &serde_json::Value) -> Vec<String> {
    fn walk(
        doc: &serde_json::Value,
        v: &serde_json::Value,
        seen: &mut std::collections::BTreeSet<String>,
    ) {
        match v {
            serde_json::Value::Object(map) => {
                if let Some(name) = map
                    .get("$ref")
                    .and_then(|r| r.as_str())
                    .and_then(|r| r.strip_prefix("#/components/schemas/"))
                    && seen.insert(name.to_owned())
                {
                    walk(doc, &doc["components"]["schemas"][name], seen);
                }
                map.values().for_each(|x| walk(doc, x, seen));
            }
            serde_json::Value::Array(items) => items.iter().for_each(|x| walk(doc, x, seen)),
            _ => {}
        }
    }
    let mut seen = std::collections::BTreeSet::new();
    walk(doc, schema, &mut seen);
    seen.into_iter().collect()
}

/// Every object schema (one that names properties) inside `v`, with what it says of the
/// properties it does not name.
fn objects(v: &serde_json::Value, out: &mut Vec<Option<serde_json::Value>>) {
    match v {
        serde_json::Value::Object(map) => {
            if map.contains_key("properties") {
                out.push(map.get("additionalProperties").cloned());
            }
            map.values().for_each(|x| objects(x, out));
        }
        serde_json::Value::Array(items) => items.iter().for_each(|x| objects(x, out)),
        _ => {}
    }
}

/// The rule of the worker protocol's evolution (docs/service.md, "How the worker protocol
/// evolves"): no schema a worker's JSON body reaches refuses unknown fields, while every
/// object of what a user writes (a case, a sweep) does.
#[test]
fn worker_bodies_are_open_and_user_input_is_closed() {
    let doc: serde_json::Value = serde_json::from_str(&shearflow_server::openapi_json()).unwrap();
    // The JSON body a path takes (null: none, or not JSON).
    let body = |path: &str| {
        doc["paths"][path]
            .as_object()
            .unwrap_or_else(|| panic!("{path} is documented"))
            .values()
            .find_map(|op| op.get("requestBody"))
            .map_or(serde_json::Value::Null, |b| {
                b["content"]["application/json"]["schema"].clone()
            })
    };
    let mut worker_paths = 0;
    for (path, _) in doc["paths"].as_object().unwrap() {
        if !path.starts_with("/v1/worker/") {
            continue;
        }
        let schema = body(path);
        if schema.is_null() {
            continue; // no body (release), or an octet-stream upload
        }
        worker_paths += 1;
        let names = reachable(&doc, &schema);
        assert!(!names.is_empty(), "{path}: its body names a component");
        for name in names {
            let mut found = Vec::new();
            objects(&doc["components"]["schemas"][&name], &mut found);
            assert!(
                found
                    .iter()
                    .all(|a| a != &Some(serde_json::Value::Bool(false))),
                "{path}: {name} refuses unknown fields; a worker body must not (an older \
                 server would refuse a newer worker)"
            );
        }
    }
    assert_eq!(
        worker_paths, 7,
        "lease, heartbeat, progress, started, complete, fail, refuse"
    );
    for path in ["/v1/runs", "/v1/sweeps"] {
        let names = reachable(&doc, &body(path));
        assert!(names.iter().any(|n| n == "Case"), "{path} reaches the case");
        for name in names {
            let mut found = Vec::new();
            objects(&doc["components"]["schemas"][&name], &mut found);
            for additional in found {
                assert_eq!(
                    additional,
                    Some(serde_json::Value::Bool(false)),
                    "{path}: {name} must refuse unknown fields (a typo in a case is caught)"
                );
            }
        }
    }
}
