//! Extensions (`POST /v1/runs/{id}/extend`, `shearflow extend`) through `shearflow up` with one
//! local worker: a finished run continued to a later `t_end` resumes from its newest checkpoint
//! before its end and writes, byte for byte, what `shearflow run` of the longer case (its step
//! fixed to the run's) writes from t = 0; the refusals say why.

use std::process::{Command, Stdio};

use shearflow_protocol::{ProblemDetails, RunState, RunView};
use shearflow_tests::{TestApp, Up, bin};

/// Giesekus on 16 cells with `dt = "auto"` (which depends on `t_end`), a checkpoint every
/// time unit; `numerics` replaced where given.
fn case(t_end: f64, numerics: &str) -> String {
    format!(
        r#"{{"name":"extended","domain":{{"lx":0.5,"ly":1.0,"lz":0.5}},"flow":{{"re":0.5}},
        "fluid":{{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091}},
        "numerics":{numerics},
        "run":{{"t_end":{t_end},"sample_every":0.05,"checkpoint_every":1.0}}}}"#
    )
}

async fn extend(up: &TestApp, id: i64, body: &str, key: Option<&str>) -> reqwest::Response {
    let mut req = up
        .req(reqwest::Method::POST, &format!("/v1/runs/{id}/extend"))
        .header("content-type", "application/json")
        .body(body.to_string());
    if let Some(key) = key {
        req = req.header("idempotency-key", key);
    }
    req.send().await.expect("the server answers")
}

async fn problem(response: reqwest::Response, status: u16) -> ProblemDetails {
    assert_eq!(response.status(), status);
    assert_eq!(
        response.headers()["content-type"],
        "application/problem+json"
    );
    response.json().await.expect("a problem")
}

/// The run's time step, from the plan in its `provenance.json`.
async fn dt_of(up: &TestApp, id: i64) -> f64 {
    let provenance: serde_json::Value =
        serde_json::from_slice(&up.output(id, "provenance.json").await).unwrap();
    provenance["plan"]["model"]["dt"]
        .as_f64()
        .expect("the plan's dt")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_extension_writes_the_longer_case_bit_for_bit() {
    let data = tempfile::tempdir().unwrap();
    let up = Up::new(data.path()).workers(1).start();
    let first = up.submit(&case(3.5, r#"{"cells":16}"#)).await;
    // not finished yet (queued or running): refused, nothing queued
    let early = problem(extend(&up, first.id, r#"{"t_end":7.0}"#, None).await, 409).await;
    assert!(early.kind.ends_with("/not-extendable"), "{early:?}");
    let first = up
        .wait_for(first.id, "finished", |v| v.state.is_terminal())
        .await;
    assert_eq!(first.state, RunState::Succeeded, "{first:?}");

    // every problem of the body, of the extended case
    for (body, pointer) in [
        (r#"{"t_end":3.5}"#, "/run/t_end"),
        (r#"{"t_end":-1}"#, "/run/t_end"),
        (r#"{"t_end":1e9}"#, "/run/t_end"),
        (r#"{"t_end":"7"}"#, "/t_end"),
        (r#"{"t_end":7.0,"dt":1}"#, "*"),
        (r#"{}"#, "*"),
    ] {
        let p = problem(extend(&up, first.id, body, None).await, 422).await;
        assert!(
            p.problems
                .iter()
                .any(|f| pointer == "*" || f.pointer == pointer),
            "{body}: {p:?}"
        );
        assert!(!p.problems.is_empty(), "{body}: {p:?}");
    }
    assert_eq!(
        extend(&up, 999, r#"{"t_end":7.0}"#, None).await.status(),
        404
    );

    // through the CLI, twice with one key: one run
    let out = up.cli(&[
        "extend",
        &first.id.to_string(),
        "--t-end",
        "7",
        "--idempotency-key",
        "longer",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let id: i64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    let again: RunView = extend(&up, first.id, r#"{"t_end":7}"#, Some("longer"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(again.id, id);
    let other = problem(
        extend(&up, first.id, r#"{"t_end":8}"#, Some("longer")).await,
        422,
    )
    .await;
    assert!(other.kind.ends_with("/idempotency-key-reused"), "{other:?}");

    let done = up.wait_for(id, "finished", |v| v.state.is_terminal()).await;
    assert_eq!(done.state, RunState::Succeeded, "{done:?}");
    assert_eq!(done.extends, Some(first.id));
    assert_eq!(done.t_end, Some(7.0));
    assert_eq!(done.attempts.len(), 1);
    let from = done.attempts[0]
        .resumed_from
        .as_ref()
        .expect("resumed from the first run's checkpoint");
    assert_eq!(
        from.t.round(),
        3.0,
        "the newest checkpoint before t = 3.5: {from:?}"
    );
    let provenance: serde_json::Value = up
        .req(reqwest::Method::GET, &format!("/v1/runs/{id}/provenance"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(provenance["run"]["extends"], first.id);

    // the longer case, its step written out, run from t = 0 without the service
    let dt = dt_of(&up, first.id).await;
    assert_eq!(dt.to_bits(), dt_of(&up, id).await.to_bits());
    let dir = tempfile::tempdir().unwrap();
    let case_path = dir.path().join("case.json");
    std::fs::write(
        &case_path,
        case(7.0, &format!(r#"{{"cells":16,"dt":{dt}}}"#)),
    )
    .unwrap();
    let status = Command::new(bin())
        .arg("run")
        .arg(&case_path)
        .arg("--out")
        .arg(dir.path().join("out"))
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let reference: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("out/provenance.json")).unwrap())
            .unwrap();
    assert_eq!(reference["case_hash"], done.case_hash.as_str());
    assert!(
        up.output(id, "series.csv").await
            == std::fs::read(dir.path().join("out/series.csv")).unwrap(),
        "the extension's series differs from the longer case run from t = 0"
    );

    // a run that kept no checkpoint before its end (cancelled while queued)
    let blocker = up.submit(&case(3.5, r#"{"cells":16,"dt":0.0005}"#)).await;
    let queued = up.submit(&case(3.6, r#"{"cells":16}"#)).await;
    let cancelled = up.cancel(queued.id).await;
    assert_eq!(cancelled.state, RunState::Cancelled, "{cancelled:?}");
    let none = problem(extend(&up, queued.id, r#"{"t_end":7.0}"#, None).await, 409).await;
    assert!(none.kind.ends_with("/no-checkpoint"), "{none:?}");
    up.cancel(blocker.id).await;
    up.wait_for(blocker.id, "cancelled", |v| v.state.is_terminal())
        .await;
}
