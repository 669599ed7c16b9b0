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
