//! End-to-end tests of the service with real processes: `shearflow up` (server and local
//! workers) and `shearflow worker`, a real SQLite file in a temp dir, port 0, and polling with
//! deadlines (never a sleep as synchronisation).

use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use shearflow_protocol::{
    ArtifactKind, LeaseGrant, ProblemDetails, RunEvent, RunList, RunState, RunView, SseMessage,
    SseParser,
};

use shearflow_tests::{TestApp, Up, bin, blake3_of, create_token, spawn_worker};

const DEADLINE: Duration = Duration::from_secs(60);

/// A fluid-only case on an 8-cell grid: about 50 steps per time unit.
fn case(name: &str, t_end: f64, sample_every: f64) -> String {
    format!(
        r#"{{"name":"{name}","domain":{{"lx":0.5,"ly":1.0,"lz":0.5}},"flow":{{"re":0.5}},
        "fluid":{{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091}},
        "numerics":{{"cells":8}},"run":{{"t_end":{t_end},"sample_every":{sample_every}}}}}"#
    )
}

fn seqs(events: &[SseMessage]) -> Vec<i64> {
    events.iter().map(|e| e.seq().unwrap()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_run_stream_and_download_artifacts() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 1, "127.0.0.1:0", 3.0);
    // `ok` once the local worker has asked for work (`degraded`, "no live worker", before).
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let health: serde_json::Value = up
            .req(reqwest::Method::GET, "/healthz")
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if health["status"] == "ok" {
            assert_eq!(health["live_workers"], 1);
            break;
        }
        assert_eq!(health["warnings"][0], "no live worker", "{health}");
        assert!(Instant::now() < deadline, "{health}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let run = up.submit(&case("one", 1.0, 0.1)).await;
    assert_eq!(run.state, RunState::Queued);
    let events = up.events(run.id, None, usize::MAX).await;
    assert_eq!(seqs(&events), (1..=events.len() as i64).collect::<Vec<_>>());
    let parsed: Vec<RunEvent> = events.iter().map(|e| e.run_event().unwrap()).collect();
    let states: Vec<RunState> = parsed
        .iter()
        .filter_map(|e| match e {
            RunEvent::State(s) => Some(s.to),
            _ => None,
        })
        .collect();
    assert_eq!(
        states,
        [RunState::Queued, RunState::Running, RunState::Succeeded]
    );
    let samples: Vec<_> = parsed
        .iter()
        .filter_map(|e| match e {
            RunEvent::Progress(s) => Some(*s),
            _ => None,
        })
        .collect();
    assert_eq!(samples.len(), 11, "t = 0, 0.1, ..., 1");
    match parsed.last().unwrap() {
        RunEvent::End(end) => assert_eq!(end.state, RunState::Succeeded),
        other => panic!("the last event is {other:?}"),
    }

    let list = up.artifact_list(run.id).await;
    let names: Vec<_> = list.artifacts.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["provenance.json", "series.csv"]);
    for artifact in &list.artifacts {
        let response = up
            .req(reqwest::Method::GET, &artifact.href)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 200);
        let etag = response.headers()["etag"].to_str().unwrap().to_string();
        assert_eq!(etag, format!("\"{}\"", artifact.blake3));
        let bytes = response.bytes().await.unwrap();
        assert_eq!(bytes.len() as u64, artifact.bytes);
        assert_eq!(blake3_of(&bytes), artifact.blake3);
        let again = up
            .req(reqwest::Method::GET, &artifact.href)
            .header("if-none-match", &etag)
            .send()
            .await
            .unwrap();
        assert_eq!(again.status(), 304);
        if artifact.name == "series.csv" {
            // The SSE samples carry exactly the numbers of the series rows.
            let text = String::from_utf8(bytes.to_vec()).unwrap();
            let rows: Vec<Vec<f64>> = text
                .lines()
                .skip(1)
                .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
                .collect();
            assert_eq!(rows.len(), samples.len());
            for (row, s) in rows.iter().zip(&samples) {
                assert!((row[0] - s.sample.t).abs() < 1e-9);
                assert_eq!(row[1], s.sample.step as f64);
                assert_eq!(row[2], s.sample.wall_shear_stress);
                assert_eq!(row[3], s.sample.n1);
                assert_eq!(row[5], s.sample.min_eig_b);
            }
        }
    }
    let done = up.run(run.id).await;
    assert_eq!(done.state, RunState::Succeeded);
    assert_eq!(done.attempts.len(), 1);
    assert_eq!(done.progress.unwrap().sample.t, 1.0);
    let provenance: serde_json::Value = up
        .req(
            reqwest::Method::GET,
            &format!("/v1/runs/{}/provenance", run.id),
        )
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(provenance["case_hash"], run.case_hash);
    assert_eq!(provenance["attempts"][0]["attempt"], 1);
    assert_eq!(
        provenance["attempts"][0]["solver"]["case_hash"],
        run.case_hash
    );

    let metrics = up
        .req(reqwest::Method::GET, "/metrics")
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("shearflow_runs{state=\"succeeded\"} 1"),
        "{metrics}"
    );
    assert!(metrics.contains("shearflow_runs_submitted_total 1"));
    assert!(metrics.contains("route=\"/v1/runs/{id}\""));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sse_reconnect_with_last_event_id_misses_and_repeats_nothing() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 1, "127.0.0.1:0", 3.0);
    let run = up.submit(&case("reconnect", 30.0, 0.05)).await;
    let mut seen = up.events(run.id, None, 5).await;
    assert_eq!(seqs(&seen), [1, 2, 3, 4, 5]);
    // Reconnect (twice) in the middle of the run, each time after the last id seen.
    for _ in 0..2 {
        let last = seen.last().unwrap().seq();
        let more = up.events(run.id, last, 40).await;
        seen.extend(more);
    }
    let mid = up.run(run.id).await;
    let last = seen.last().unwrap().seq();
    seen.extend(up.events(run.id, last, usize::MAX).await);
    assert_eq!(seqs(&seen), (1..=seen.len() as i64).collect::<Vec<_>>());
    assert!(matches!(
        seen.last().unwrap().run_event().unwrap(),
        RunEvent::End(_)
    ));
    // The whole log replayed afterwards is the same, byte for byte.
    let replay = up.events(run.id, None, usize::MAX).await;
    assert_eq!(replay, seen);
    eprintln!(
        "{} events; reconnected while the run was {:?} at t = {:?}",
        seen.len(),
        mid.state,
        mid.progress.map(|p| p.sample.t)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_a_queued_and_a_running_run() {
    let data = tempfile::tempdir().unwrap();
    let lease_ttl = 1.5;
    let heartbeat = Duration::from_secs_f64(lease_ttl / 3.0);
    let up = TestApp::up(data.path(), 1, "127.0.0.1:0", lease_ttl);
    let long = up.submit(&case("long", 5000.0, 1.0)).await;
    let queued = up.submit(&case("behind", 1.0, 0.1)).await;
    up.wait_for(long.id, "running with progress", |r| {
        r.state == RunState::Running && r.progress.is_some_and(|p| p.sample.t >= 1.0)
    })
    .await;

    let cancelled = up.cancel(queued.id).await;
    assert_eq!(cancelled.state, RunState::Cancelled);
    assert_eq!(up.cancel(queued.id).await.state, RunState::Cancelled);
    assert!(cancelled.attempts.is_empty());

    let asked = Instant::now();
    let flagged = up.cancel(long.id).await;
    assert!(flagged.cancel_requested);
    let again = up.cancel(long.id).await;
    assert!(again.state == RunState::Running || again.state == RunState::Cancelled);
    let done = up
        .wait_for(long.id, "cancelled", |r| r.state.is_terminal())
        .await;
    let took = asked.elapsed();
    assert_eq!(done.state, RunState::Cancelled);
    assert!(
        took < 2 * heartbeat + Duration::from_secs(1),
        "the worker took {took:?} to stop (heartbeat {heartbeat:?})"
    );
    eprintln!("running run cancelled {took:?} after the request (heartbeat {heartbeat:?})");
    assert_eq!(up.cancel(long.id).await.state, RunState::Cancelled);
    let t = done.progress.unwrap().sample.t;
    assert!(t < 5000.0);
    // What was written up to the stop is kept.
    let list = up.artifact_list(long.id).await;
    let outputs: Vec<_> = list
        .artifacts
        .iter()
        .filter(|a| a.kind == ArtifactKind::Output)
        .map(|a| a.name.as_str())
        .collect();
    assert_eq!(outputs, ["provenance.json", "series.csv"]);
    // The stop wrote a checkpoint of the step it stopped at (at or after the last sample),
    // uploaded before the end.
    let newest = list
        .artifacts
        .iter()
        .filter(|a| a.kind == ArtifactKind::Checkpoint)
        .filter_map(|a| a.step)
        .max()
        .expect("a checkpoint of the stop");
    assert!(newest >= done.progress.unwrap().sample.step, "{list:?}");
    // The worker goes on to the next run.
    let next = up.submit(&case("after", 0.5, 0.1)).await;
    up.wait_for(next.id, "succeeded", |r| r.state == RunState::Succeeded)
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_twenty_runs_each_run_once() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 2, "127.0.0.1:0", 3.0);
    let started = Instant::now();
    let mut ids = Vec::new();
    for i in 0..20 {
        ids.push(up.submit(&case(&format!("many-{i}"), 2.0, 0.5)).await.id);
    }
    let mut workers = std::collections::BTreeSet::new();
    for id in &ids {
        let run = up
            .wait_for(*id, "finished", |r| r.state.is_terminal())
            .await;
        assert_eq!(run.state, RunState::Succeeded, "{run:?}");
        assert_eq!(
            run.attempts.len(),
            1,
            "run {id} ran more than once: {run:?}"
        );
        workers.insert(run.attempts[0].worker.clone());
    }
    eprintln!(
        "20 runs in {:?} on {} worker(s)",
        started.elapsed(),
        workers.len()
    );
    let page: RunList = up
        .req(reqwest::Method::GET, "/v1/runs?state=succeeded&limit=100")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(page.runs.len(), 20);
    // Cursor pagination covers the same runs, newest first.
    let mut paged = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let path = match &cursor {
            Some(c) => format!("/v1/runs?limit=7&cursor={c}"),
            None => "/v1/runs?limit=7".into(),
        };
        let page: RunList = up
            .req(reqwest::Method::GET, &path)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        paged.extend(page.runs.iter().map(|r| r.id));
        match page.next_cursor {
            Some(c) => cursor = Some(c),
            None => break,
        }
    }
    let mut expected = ids.clone();
    expected.reverse();
    assert_eq!(paged, expected);
}

async fn worker_post(
    up: &TestApp,
    path: &str,
    token: &str,
    body: serde_json::Value,
) -> reqwest::Response {
    up.req(reqwest::Method::POST, path)
        .header("lease-token", token)
        .json(&body)
        .send()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stale_lease_token_gets_409_and_changes_nothing() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 1.0);
    let run = up.submit(&case("stolen", 1.0, 0.1)).await;
    let lease = |worker: &'static str| {
        let up = &up;
        async move {
            let response = up
                .req(reqwest::Method::POST, "/v1/worker/lease")
                .json(&serde_json::json!({"worker_id": worker, "host": "test", "wait_ms": 5000}))
                .send()
                .await
                .unwrap();
            assert_eq!(response.status(), 200);
            response.json::<LeaseGrant>().await.unwrap()
        }
    };
    let first = lease("a").await;
    assert_eq!((first.run_id, first.attempt), (run.id, 1));
    // Worker a goes silent; the reaper returns the run to the queue and b gets it.
    up.wait_for(run.id, "requeued", |r| r.state == RunState::Queued)
        .await;
    let second = lease("b").await;
    assert_eq!((second.run_id, second.attempt), (run.id, 2));
    assert_ne!(first.lease_token, second.lease_token);
    let before = up.events(run.id, None, usize::MAX);
    let before = tokio::time::timeout(Duration::from_millis(300), before).await;
    assert!(before.is_err(), "the stream of a running run stays open");
    let count_events = || async {
        let list = up.run(run.id).await;
        (list.attempt, list.state, list.progress)
    };
    let snapshot = count_events().await;
    let id = run.id;
    let sample = serde_json::json!({"t": 0.5, "step": 3, "wall_shear_stress": 1.0, "n1": 0.0,
        "max_divergence": 0.0, "min_eig_b": 1.0});
    for (path, body) in [
        (
            format!("/v1/worker/runs/{id}/heartbeat"),
            serde_json::json!({}),
        ),
        (
            format!("/v1/worker/runs/{id}/progress"),
            serde_json::json!({"samples": [sample]}),
        ),
        (
            format!("/v1/worker/runs/{id}/complete"),
            serde_json::json!({"outcome": {"outcome": "completed"}, "steps": 5, "wall_seconds": 0.1}),
        ),
        (
            format!("/v1/worker/runs/{id}/fail"),
            serde_json::json!({"reason": "worker_error", "message": "late"}),
        ),
        (
            format!("/v1/worker/runs/{id}/release"),
            serde_json::json!({}),
        ),
    ] {
        let response = worker_post(&up, &path, &first.lease_token, body).await;
        assert_eq!(response.status(), 409, "{path}");
        let problem: ProblemDetails = response.json().await.unwrap();
        assert_eq!(problem.kind, "/problems/stale-lease");
    }
    let upload = up
        .req(
            reqwest::Method::PUT,
            &format!("/v1/worker/runs/{id}/artifacts/series.csv"),
        )
        .header("lease-token", &first.lease_token)
        .header("content-blake3", blake3_of(b"late"))
        .body("late")
        .send()
        .await
        .unwrap();
    assert_eq!(upload.status(), 409);
    assert_eq!(count_events().await, snapshot);
    // The live lease still works.
    let response = worker_post(
        &up,
        &format!("/v1/worker/runs/{id}/heartbeat"),
        &second.lease_token,
        serde_json::json!({"step": 1, "t": 0.1}),
    )
    .await;
    assert_eq!(response.status(), 200);
    let artifacts = up.artifact_list(id).await;
    assert!(artifacts.artifacts.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_problem_json_and_stores_nothing() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 3.0);
    let post = |body: Vec<u8>, content_type: &'static str| {
        let up = &up;
        async move {
            let response = up
                .req(reqwest::Method::POST, "/v1/runs")
                .header("content-type", content_type)
                .body(body)
                .send()
                .await
                .unwrap();
            let status = response.status().as_u16();
            assert_eq!(
                response.headers()["content-type"],
                "application/problem+json"
            );
            let problem: ProblemDetails = response.json().await.unwrap();
            assert_eq!(problem.status, status);
            (status, problem)
        }
    };
    let (status, p) = post(b"{\"flow\": ".to_vec(), "application/json").await;
    assert_eq!(status, 400, "{p:?}");
    let (status, p) = post(
        case("typo", 1.0, 0.1)
            .replace("\"re\"", "\"reynolds\"")
            .into_bytes(),
        "application/json",
    )
    .await;
    assert_eq!(status, 422);
    assert_eq!(p.problems[0].pointer, "/flow/reynolds", "{p:?}");
    // An unknown transfer kernel, at its field, with the allowed names.
    let (status, p) = post(
        case("kernel", 1.0, 0.1)
            .replace("\"cells\":8", "\"cells\":8,\"transfer_kernel\":\"quintic\"")
            .into_bytes(),
        "application/json",
    )
    .await;
    assert_eq!(status, 422);
    assert_eq!(p.problems[0].pointer, "/numerics/transfer_kernel", "{p:?}");
    assert!(p.problems[0].message.contains("peskin4"), "{p:?}");
    // Several problems at once, each with its pointer.
    let (status, p) = post(
        case("bad", -1.0, 0.1)
            .replace("\"alpha\":0.2", "\"alpha\":0.9")
            .into_bytes(),
        "application/json",
    )
    .await;
    assert_eq!(status, 422);
    let pointers: Vec<_> = p.problems.iter().map(|x| x.pointer.as_str()).collect();
    assert!(
        pointers.contains(&"/fluid/alpha") && pointers.contains(&"/run/t_end"),
        "{p:?}"
    );
    // A particle through the wall.
    let with_particle = case("wall", 1.0, 0.1).replace(
        "\"run\":",
        "\"particles\":[{\"a\":0.3,\"b\":0.1,\"position\":[0.25,0.4,0.25],\"orientation\":[0,1,0],\"motion\":\"fixed\"}],\"run\":",
    );
    let (status, p) = post(with_particle.into_bytes(), "application/json").await;
    assert_eq!(status, 422);
    assert!(
        p.problems
            .iter()
            .any(|x| x.pointer.starts_with("/particles/0")),
        "{p:?}"
    );
    let (status, _) = post(vec![b' '; 2 << 20], "application/json").await;
    assert_eq!(status, 413);
    let (status, _) = post(case("toml", 1.0, 0.1).into_bytes(), "text/plain").await;
    assert_eq!(status, 415);

    // Idempotency: same key and body, the same run; same key, other body: 422.
    let keyed = |body: String| {
        let up = &up;
        async move {
            up.req(reqwest::Method::POST, "/v1/runs")
                .header("content-type", "application/json")
                .header("idempotency-key", "k-1")
                .body(body)
                .send()
                .await
                .unwrap()
        }
    };
    let a: RunView = keyed(case("idem", 1.0, 0.1)).await.json().await.unwrap();
    let b: RunView = keyed(case("idem", 1.0, 0.1)).await.json().await.unwrap();
    assert_eq!(a.id, b.id);
    assert_eq!(keyed(case("idem", 2.0, 0.1)).await.status(), 422);

    for path in [
        format!("/v1/runs/{}/artifacts/..%2F..%2Fshearflow.db", a.id),
        format!("/v1/runs/{}/artifacts/%2Fetc%2Fpasswd", a.id),
        "/v1/runs/abc".to_string(),
        "/v1/runs/0".to_string(),
        "/v1/runs/999".to_string(),
        "/nowhere".to_string(),
    ] {
        let response = up.req(reqwest::Method::GET, &path).send().await.unwrap();
        assert_eq!(response.status(), 404, "{path}");
        assert_eq!(
            response.headers()["content-type"],
            "application/problem+json"
        );
    }
    let bad_query = up
        .req(reqwest::Method::GET, "/v1/runs?state=sleeping")
        .send()
        .await
        .unwrap();
    assert_eq!(bad_query.status(), 400);
    let page: RunList = up
        .req(reqwest::Method::GET, "/v1/runs")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        page.runs.len(),
        1,
        "only the idempotent submission was stored"
    );
}

/// Issue 19: the server refuses with 422 what `shearflow validate` refuses, at the same fields:
/// too many steps of a fixed dt, samples and checkpoints (validation), and too many steps of
/// the auto dt (the planner, at `/run/t_end`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cost_limits_are_refused_with_422_naming_each_field() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 3.0);
    let p = up
        .refused(
            &case("costly", 1.0, 1e-7)
                .replace("\"cells\":8", "\"cells\":8,\"dt\":1e-300")
                .replace(
                    "\"sample_every\"",
                    "\"checkpoint_every\":1e-12,\"sample_every\"",
                ),
        )
        .await;
    let pointers: Vec<_> = p.problems.iter().map(|x| x.pointer.as_str()).collect();
    assert_eq!(
        pointers,
        ["/numerics/dt", "/run/sample_every", "/run/checkpoint_every"],
        "{p:?}"
    );
    let p = up.refused(&case("long", 1e6, 100.0)).await;
    assert_eq!(p.problems.len(), 1, "{p:?}");
    assert_eq!(p.problems[0].pointer, "/run/t_end", "{p:?}");
    assert!(p.problems[0].message.contains("10000000 allowed"), "{p:?}");
}

/// Issue 16 §5: a case with three structural errors (an unknown field, a missing section, a
/// wrong type) is answered 422 with all three in the problem+json list.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn several_structural_errors_are_listed_together_in_the_422() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 3.0);
    let body = r#"{"domain": {"lx": 1.0, "colour": "red"}, "flow": {"re": "low"},
        "fluid": {"model": "newtonian"}}"#;
    let p = up.refused(body).await;
    let mut pointers: Vec<_> = p.problems.iter().map(|x| x.pointer.as_str()).collect();
    pointers.sort_unstable();
    assert_eq!(pointers, ["", "/domain/colour", "/flow/re"], "{p:?}");
    assert!(
        p.problems
            .iter()
            .any(|x| x.message.contains("missing field `run`")),
        "{p:?}"
    );
}

/// Issue 16 §5: `shearflow resume RUN` queues a cancelled run again (and is refused, 409, a
/// second time); `shearflow fetch RUN [NAME...]` downloads every artifact, or those named,
/// each checked against its hash, into `--dir` or `./run-<id>/`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resume_and_fetch_through_the_cli() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 1, "127.0.0.1:0", 3.0);
    // 16 cells, about 4000 steps: a few seconds, a checkpoint every time unit.
    let body = case("fetched", 40.0, 0.05)
        .replace("\"cells\":8", "\"cells\":16")
        .replace(
            "\"sample_every\"",
            "\"checkpoint_every\":1.0,\"sample_every\"",
        );
    let id = up.submit(&body).await.id;
    let ids = id.to_string();
    up.wait_for(id, "past a checkpoint", |v| {
        v.progress.is_some_and(|p| p.sample.t >= 2.0)
    })
    .await;
    assert!(up.cli(&["cancel", &ids]).status.success());
    let cancelled = up
        .wait_for(id, "cancelled", |v| v.state.is_terminal())
        .await;
    assert_eq!(cancelled.state, RunState::Cancelled, "{cancelled:?}");

    let out = up.cli(&["resume", &ids]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let said = String::from_utf8(out.stdout).unwrap();
    assert!(said.starts_with(&format!("run {id} ")), "{said}");
    let again = up.cli(&["resume", &ids]);
    assert_eq!(again.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("409"),
        "{again:?}"
    );
    let done = up
        .wait_for(id, "finished", |v| v.state.is_terminal() && v.attempt == 2)
        .await;
    assert_eq!(done.state, RunState::Succeeded, "{done:?}");

    let list = up.artifact_list(id).await;
    let names: Vec<&str> = list.artifacts.iter().map(|a| a.name.as_str()).collect();
    assert!(names.contains(&"series.csv") && names.iter().any(|n| n.ends_with(".sfck")));
    let work = tempfile::tempdir().unwrap();
    let out = up.cli_in(work.path(), &["fetch", &ids]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = work.path().join(format!("run-{id}"));
    let mut fetched: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    fetched.sort();
    let mut expected: Vec<String> = names.iter().map(|n| n.to_string()).collect();
    expected.sort();
    assert_eq!(fetched, expected, "every artifact, nothing else");
    for a in &list.artifacts {
        assert_eq!(
            blake3_of(&std::fs::read(dir.join(&a.name)).unwrap()),
            a.blake3
        );
    }

    let some = work.path().join("some");
    let out = up.cli(&["fetch", &ids, "series.csv", "--dir", some.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let only: Vec<_> = std::fs::read_dir(&some).unwrap().collect();
    assert_eq!(only.len(), 1);
    assert_eq!(
        std::fs::read(some.join("series.csv")).unwrap(),
        std::fs::read(dir.join("series.csv")).unwrap()
    );
    let out = up.cli(&["fetch", &ids, "nosuch.csv", "--dir", some.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        said.contains("no artifact named nosuch.csv") && said.contains("series.csv"),
        "{said}"
    );
}

/// Issue 19: a run name with control characters (a terminal escape sequence, a bell, a C1
/// CSI) reaches `shearflow runs` escaped, never raw.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_escapes_control_characters_in_run_names() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 3.0);
    let name = "evil\\u001b]0;owned\\u0007\\u001b[2J\\u009bred";
    let run = up.submit(&case(name, 1.0, 0.1)).await;
    assert_eq!(
        run.name.as_deref(),
        Some("evil\u{1b}]0;owned\u{7}\u{1b}[2J\u{9b}red")
    );
    let out = up.cli(&["runs"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        !text.contains('\u{1b}') && !text.contains('\u{7}') && !text.contains('\u{9b}'),
        "{text:?}"
    );
    // the run's end time and (queued: none yet) its ETA are columns of their own
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split_whitespace().collect();
    assert_eq!(
        header,
        [
            "ID", "STATE", "ATTEMPT", "T", "T_END", "ETA", "CREATED", "NAME"
        ]
    );
    let row: Vec<&str> = lines.next().unwrap().split_whitespace().collect();
    assert_eq!(
        &row[..6],
        [&*run.id.to_string(), "queued", "0", "-", "1", "-"]
    );
    assert!(
        text.contains("evil\\u{1b}]0;owned\\u{7}\\u{1b}[2J\\u{9b}red"),
        "{text}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_roles_and_ownership() {
    let data = tempfile::tempdir().unwrap();
    // Bound beyond loopback without tokens: refused.
    let out = Command::new(bin())
        .args(["up", "--workers", "0", "--bind", "0.0.0.0:0"])
        .arg("--data")
        .arg(data.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("without tokens"));

    let alice = create_token(data.path(), "alice", "user");
    let bob = create_token(data.path(), "bob", "user");
    let worker = create_token(data.path(), "w", "worker");
    let admin = create_token(data.path(), "root", "admin");
    assert!(alice.starts_with("sf_") && alice != bob);
    // The secret is not in the database.
    let db = std::fs::read(data.path().join("shearflow.db")).unwrap();
    assert!(!db.windows(alice.len()).any(|w| w == alice.as_bytes()));

    let mut up = TestApp::up(data.path(), 1, "127.0.0.1:0", 3.0);
    let status = |r: reqwest::Response| r.status().as_u16();
    let anonymous = up
        .http
        .get(format!("{}/v1/runs", up.url))
        .send()
        .await
        .unwrap();
    assert_eq!(status(anonymous), 401);
    let wrong = up
        .http
        .get(format!("{}/v1/runs", up.url))
        .bearer_auth("sf_wrong")
        .send()
        .await
        .unwrap();
    assert_eq!(status(wrong), 401);

    up.token = Some(alice.clone());
    let run = up.submit(&case("alice", 0.5, 0.1)).await;
    assert_eq!(run.owner, "alice");
    // up's own workers got a worker token: the run completes.
    up.wait_for(run.id, "succeeded", |r| r.state == RunState::Succeeded)
        .await;

    up.token = Some(bob.clone());
    for (method, path) in [
        (reqwest::Method::GET, format!("/v1/runs/{}", run.id)),
        (reqwest::Method::POST, format!("/v1/runs/{}/cancel", run.id)),
        (reqwest::Method::GET, format!("/v1/runs/{}/events", run.id)),
        (
            reqwest::Method::GET,
            format!("/v1/runs/{}/artifacts/series.csv", run.id),
        ),
    ] {
        assert_eq!(
            status(up.req(method, &path).send().await.unwrap()),
            404,
            "{path}"
        );
    }
    let bobs: RunList = up
        .req(reqwest::Method::GET, "/v1/runs")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(bobs.runs.is_empty());

    up.token = Some(worker.clone());
    let submit = up
        .req(reqwest::Method::POST, "/v1/runs")
        .header("content-type", "application/json")
        .body(case("w", 0.5, 0.1))
        .send()
        .await
        .unwrap();
    assert_eq!(status(submit), 403);

    up.token = Some(alice.clone());
    let lease = up
        .req(reqwest::Method::POST, "/v1/worker/lease")
        .json(&serde_json::json!({"worker_id": "x", "host": "h"}))
        .send()
        .await
        .unwrap();
    assert_eq!(status(lease), 403);

    up.token = Some(admin);
    let all: RunList = up
        .req(reqwest::Method::GET, "/v1/runs")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(all.runs.len(), 1);
}

/// `shearflow token ARGS… --data DATA`: (success, stdout, stderr).
fn token_command(data: &Path, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(bin())
        .arg("token")
        .args(args)
        .arg("--data")
        .arg(data)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

/// The rows of `token list` (id, name, role, created, revoked), checked for secrets.
fn token_rows(data: &Path, all: bool, secrets: &[&str]) -> Vec<Vec<String>> {
    let args: &[&str] = if all { &["list", "--all"] } else { &["list"] };
    let (ok, out, err) = token_command(data, args);
    assert!(ok, "{err}");
    assert!(!out.contains("blake3:"), "{out}");
    for secret in secrets {
        assert!(!out.contains(secret), "{out}");
    }
    let mut lines = out.lines();
    assert_eq!(lines.next(), Some("id\tname\trole\tcreated\trevoked"));
    lines
        .map(|l| l.split('\t').map(String::from).collect())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_are_listed_and_revoked_and_up_takes_allowed_hosts_and_origins() {
    let data = tempfile::tempdir().unwrap();
    let alice = create_token(data.path(), "alice", "user");
    let root = create_token(data.path(), "root", "admin");
    let (alice_secret, root_secret) = (alice.clone(), root.clone());
    let secrets = [alice_secret.as_str(), root_secret.as_str()];
    let rows = token_rows(data.path(), false, &secrets);
    let names: Vec<_> = rows
        .iter()
        .map(|r| (r[1].as_str(), r[2].as_str()))
        .collect();
    assert_eq!(names, [("alice", "user"), ("root", "admin")]);
    assert!(rows.iter().all(|r| r[4] == "-"), "{rows:?}");
    let alice_id = rows[0][0].clone();

    let mut up = Up::new(data.path())
        .lease_ttl(3.0)
        .args(&[
            "--allowed-host",
            "lab.example",
            "--allowed-origin",
            "https://ui.example",
        ])
        .start();
    up.token = Some(alice);
    let get = reqwest::Method::GET;
    assert_eq!(up.status(get.clone(), "/v1/runs", &[], None).await, 200);
    // Revoked while the server runs: refused at the next request.
    let (ok, _, err) = token_command(data.path(), &["revoke", &alice_id]);
    assert!(
        ok && err.contains(&format!("token {alice_id} revoked")),
        "{err}"
    );
    assert_eq!(up.status(get.clone(), "/v1/runs", &[], None).await, 401);
    up.token = Some(root);
    assert_eq!(up.status(get.clone(), "/v1/runs", &[], None).await, 200);
    let rows = token_rows(data.path(), false, &secrets);
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0][1], "root");
    let all = token_rows(data.path(), true, &secrets);
    assert_eq!(all.len(), 2);
    assert!(all[0][0] == alice_id && all[0][4] != "-", "{all:?}");
    let (ok, _, err) = token_command(data.path(), &["revoke", &alice_id]);
    assert!(ok && err.contains("revoked already"), "{err}");
    let (ok, _, err) = token_command(data.path(), &["revoke", "999"]);
    assert!(!ok && err.contains("no token 999"), "{err}");

    // `--allowed-host` and `--allowed-origin` reached the server.
    let port = up.url.rsplit(':').next().unwrap().to_string();
    let lab = format!("lab.example:{port}");
    assert_eq!(
        up.status(get.clone(), "/v1/runs", &[("host", &lab)], None)
            .await,
        200
    );
    let evil = format!("evil.example:{port}");
    assert_eq!(
        up.status(get, "/v1/runs", &[("host", &evil)], None).await,
        403
    );
    let post = reqwest::Method::POST;
    for (origin, status) in [("https://ui.example", 400), ("https://evil.example", 403)] {
        let headers = [("origin", origin)];
        let got = up
            .status(post.clone(), "/v1/runs", &headers, Some("{"))
            .await;
        assert_eq!(got, status, "{origin}");
    }
}

/// `shearflow runs | head -1`: the reader closes the pipe after the first line; the rest of
/// the table meets a closed stdout, which ends the command with status 0 and no panic.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_into_a_closed_pipe_exits_quietly() {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let up = TestApp::up(dir.path(), 0, "127.0.0.1:0", 1.0);
    for i in 0..3 {
        up.submit(&case(&format!("queued-{i}"), 0.1, 0.05)).await;
    }
    // Closed before the child writes: deterministic, every line meets the closed pipe.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(bin())
        .args(["runs", "--server", &up.url])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    // Closed after the first line, as `head -1` does.
    let mut child = Command::new(bin())
        .args(["runs", "--server", &up.url])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    assert!(first.contains("STATE"), "{first}");
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn worker_sigterm_releases_its_run() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 30.0);
    let mut worker = spawn_worker(&up.url, None);
    let run = up.submit(&case("term", 5000.0, 1.0)).await;
    up.wait_for(run.id, "running with progress", |r| {
        r.state == RunState::Running && r.progress.is_some()
    })
    .await;
    let asked = Instant::now();
    let kill = Command::new("kill")
        .args(["-TERM", &worker.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let released = up
        .wait_for(run.id, "queued again", |r| r.state == RunState::Queued)
        .await;
    // Well before the 30 s lease could have expired: released, not reaped.
    assert!(asked.elapsed() < Duration::from_secs(10));
    assert_eq!(released.attempts[0].exit.as_deref(), Some("released"));
    let status = worker.wait().unwrap();
    assert!(status.success(), "{status:?}");
    up.cancel(run.id).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_killed_and_restarted_loses_nothing() {
    let data = tempfile::tempdir().unwrap();
    let mut up = TestApp::up(data.path(), 0, "127.0.0.1:0", 4.0);
    let bind = up.url.trim_start_matches("http://").to_string();
    let mut worker = spawn_worker(&up.url, None);
    let mut ids = Vec::new();
    for i in 0..4 {
        ids.push(up.submit(&case(&format!("k{i}"), 40.0, 1.0)).await.id);
    }
    up.wait_for(ids[0], "running with progress", |r| {
        r.state == RunState::Running && r.progress.is_some()
    })
    .await;
    up.child().kill().unwrap();
    up.child().wait().unwrap();
    drop(up);
    let up = TestApp::up(data.path(), 0, &bind, 4.0);
    for id in &ids {
        let run = up
            .wait_for(*id, "finished", |r| r.state.is_terminal())
            .await;
        assert_eq!(run.state, RunState::Succeeded, "{run:?}");
        eprintln!("run {id}: {} attempt(s)", run.attempts.len());
    }
    let page: RunList = up
        .req(reqwest::Method::GET, "/v1/runs")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(page.runs.len(), ids.len());
    let _ = worker.kill();
    let _ = worker.wait();
}

/// The pids of `pid`'s child processes (Linux: `/proc/PID/task/*/children`).
fn children_of(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for task in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
        let path = task.unwrap().path().join("children");
        if let Ok(text) = std::fs::read_to_string(path) {
            out.extend(text.split_whitespace().map(|p| p.parse::<u32>().unwrap()));
        }
    }
    out
}

/// Issue 19: a local worker of `shearflow up` killed with SIGKILL is reaped and started again
/// (it used to stay a zombie, and the next run stayed queued forever).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_local_worker_is_restarted() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 1, "127.0.0.1:0", 30.0);
    // the worker child appears once `up` has started it
    let start = Instant::now();
    let worker = loop {
        if let Some(&pid) = children_of(up.pid()).first() {
            break pid;
        }
        assert!(start.elapsed() < DEADLINE, "up started no worker");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let killed = Command::new("kill")
        .args(["-KILL", &worker.to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    // a run submitted after the kill is done by the restarted worker
    let run = up.submit(&case("after-the-kill", 0.1, 0.05)).await;
    let done = up
        .wait_for(run.id, "succeeded", |r| r.state == RunState::Succeeded)
        .await;
    assert_eq!(done.state, RunState::Succeeded);
    let now = children_of(up.pid());
    assert!(
        now.len() == 1 && now[0] != worker,
        "one new worker expected, found {now:?} (the killed one was {worker})"
    );
}

/// `(session id, nice)` of a process, from `/proc/PID/stat` (fields 6 and 19).
fn session_and_nice(pid: u32) -> (i64, i64) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // the fields after the command name, which is in parentheses and may hold spaces
    let rest: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
    (rest[3].parse().unwrap(), rest[16].parse().unwrap())
}

/// `up --worker-nice 10` lowers its workers for the whole machine, not only within `up`'s
/// session: where the kernel schedules by autogroup (each session's group gets an equal
/// share, whatever the nice values inside it), the worker leaves `up`'s session for its own
/// and lowers that group's nice; elsewhere its threads' nice does it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn local_workers_yield_the_cpu_to_other_sessions() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 1, "127.0.0.1:0", 30.0);
    let autogroup = std::fs::read_to_string("/proc/sys/kernel/sched_autogroup_enabled")
        .is_ok_and(|s| s.trim() == "1");
    let (up_session, up_nice) = session_and_nice(up.pid());
    // nice values add up: under `nice -n 5 cargo test` the worker ends at 15
    let want = (up_nice + 10).min(19);
    let start = Instant::now();
    loop {
        // the worker lowers itself first thing in main; poll until it has
        if let Some(&pid) = children_of(up.pid()).first() {
            let (session, nice) = session_and_nice(pid);
            let group = std::fs::read_to_string(format!("/proc/{pid}/autogroup")).ok();
            let lowered = if autogroup {
                session != up_session
                    && session == i64::from(pid)
                    && group
                        .as_deref()
                        .is_some_and(|g| g.trim_end().ends_with("nice 10"))
            } else {
                nice == want
            };
            if nice == want && lowered {
                break;
            }
            assert!(
                start.elapsed() < DEADLINE,
                "worker {pid}: session {session} (up's {up_session}), nice {nice}, \
                 autogroup {autogroup}: {group:?}"
            );
        }
        assert!(start.elapsed() < DEADLINE, "up started no worker");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn field_snapshots_and_profiles_are_uploaded_as_artifacts() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 1, "127.0.0.1:0", 3.0);
    let body = case("fields", 0.2, 0.1).replace(
        r#""run":{"t_end":0.2,"sample_every":0.1}"#,
        r#""run":{"t_end":0.2,"sample_every":0.1},"output":{"fields_every":0.1,"profiles_every":0.1}"#,
    );
    assert!(body.contains("fields_every"), "{body}");
    let run = up.submit(&body).await;
    up.wait_for(run.id, "succeeded", |r| r.state == RunState::Succeeded)
        .await;
    let list = up.artifact_list(run.id).await;
    let names: Vec<&str> = list.artifacts.iter().map(|a| a.name.as_str()).collect();
    for name in [
        "profiles.csv",
        "fields.pvd",
        "series.csv",
        "provenance.json",
    ] {
        assert!(names.contains(&name), "{name} in {names:?}");
    }
    let snapshots: Vec<&&str> = names.iter().filter(|n| n.ends_with(".vti")).collect();
    assert_eq!(snapshots.len(), 3, "t = 0, 0.1, 0.2: {names:?}");
    let pvd = list
        .artifacts
        .iter()
        .find(|a| a.name == "fields.pvd")
        .unwrap();
    let text = up
        .req(reqwest::Method::GET, &pvd.href)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    // the series lists every snapshot by the artifact names it was uploaded under
    for name in snapshots {
        assert!(
            text.contains(&format!("file=\"{name}\"")),
            "{name} in {text}"
        );
    }
}

/// Sends SIGTERM to `pid`.
fn sigterm(pid: u32) {
    let sent = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
}

/// Waits for `up` to exit within `limit` (a bound that detects a hang); its exit status.
async fn exits_within(up: &mut TestApp, limit: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = up.child().try_wait().unwrap() {
            return status;
        }
        assert!(
            start.elapsed() < limit,
            "shearflow up still running {limit:?} after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Opens run `id`'s event stream and reads it on a task to its end: the task's result is the
/// events read and whether the stream ended cleanly (not cut by an error).
async fn follow_events(up: &TestApp, id: i64) -> tokio::task::JoinHandle<(Vec<SseMessage>, bool)> {
    let response = up
        .req(reqwest::Method::GET, &format!("/v1/runs/{id}/events"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    tokio::spawn(async move {
        let mut body = response.bytes_stream();
        let mut parser = SseParser::default();
        let mut events = Vec::new();
        while let Some(chunk) = body.next().await {
            match chunk {
                Ok(chunk) => events.extend(parser.feed(&chunk)),
                Err(_) => return (events, false),
            }
        }
        (events, true)
    })
}

/// Issue 19: an open event stream kept `shearflow up` from exiting after SIGTERM (axum's
/// graceful shutdown waited for it, and an event stream of an unfinished run never ends).
/// Now the shutdown ends the streams and the lease long-polls, and `up` exits at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_ends_open_event_streams_and_lease_polls() {
    let data = tempfile::tempdir().unwrap();
    let mut up = TestApp::up(data.path(), 0, "127.0.0.1:0", 30.0);
    let running = up.submit(&case("held", 1.0, 0.1)).await;
    let queued = up.submit(&case("waiting", 1.0, 0.1)).await;
    // A worker of the test's own holds the first run; a second lease leaves the queue empty.
    let lease = |wait_ms: u64| {
        let request = up
            .req(reqwest::Method::POST, "/v1/worker/lease")
            .json(&serde_json::json!({"worker_id": "t", "host": "test", "wait_ms": wait_ms}));
        async move { request.send().await }
    };
    for id in [running.id, queued.id] {
        let grant: LeaseGrant = lease(1000).await.unwrap().json().await.unwrap();
        assert_eq!(grant.run_id, id);
    }
    let streams = [
        follow_events(&up, running.id).await,
        follow_events(&up, queued.id).await,
    ];
    let poll = tokio::spawn(lease(30_000));
    // Both streams are open (the server counts them); the long-poll was sent before this
    // round trip.
    let metrics = up
        .req(reqwest::Method::GET, "/metrics")
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.lines().any(|l| l == "shearflow_sse_streams 2"),
        "{metrics}"
    );
    assert!(streams.iter().all(|s| !s.is_finished()));
    assert!(!poll.is_finished());
    sigterm(up.pid());
    // Well under the 30 s long-poll and the 10 s grace for other requests.
    let status = exits_within(&mut up, Duration::from_secs(8)).await;
    assert!(status.success(), "{status:?}");
    for stream in streams {
        let (events, clean) = stream.await.unwrap();
        assert!(clean, "the stream was cut, not ended");
        assert!(!events.is_empty());
        assert!(
            events.iter().all(|e| e.event != "end"),
            "the runs have not ended"
        );
    }
    let answer = poll.await.unwrap().expect("the lease long-poll answered");
    assert_eq!(answer.status(), 204);
}

/// Issue 19: on SIGTERM `shearflow up` first stops its local workers (it closes their stdin:
/// each finishes its step, releases its run to the queue and exits), then stops the server,
/// which ends the open event streams: a follower sees the release, then the end of the
/// stream, and the run is queued for the next start.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_releases_local_workers_runs_then_ends_the_streams() {
    let data = tempfile::tempdir().unwrap();
    let mut up = TestApp::up(data.path(), 1, "127.0.0.1:0", 30.0);
    let run = up.submit(&case("long", 5000.0, 1.0)).await;
    up.wait_for(run.id, "running with progress", |r| {
        r.state == RunState::Running && r.progress.is_some()
    })
    .await;
    let stream = follow_events(&up, run.id).await;
    sigterm(up.pid());
    let status = exits_within(&mut up, Duration::from_secs(30)).await;
    assert!(status.success(), "{status:?}");
    let (events, clean) = tokio::time::timeout(Duration::from_secs(10), stream)
        .await
        .expect("the stream ended with the server")
        .unwrap();
    assert!(clean, "the stream was cut, not ended");
    let last_state = events
        .iter()
        .filter_map(|e| match e.run_event() {
            Ok(RunEvent::State(change)) => Some(change),
            _ => None,
        })
        .next_back()
        .expect("state events");
    assert_eq!(
        (last_state.to, last_state.reason.as_str()),
        (RunState::Queued, "released"),
        "{events:?}"
    );
    drop(up);
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 30.0);
    let again = up.run(run.id).await;
    assert_eq!(again.state, RunState::Queued);
    assert_eq!(again.attempts[0].exit.as_deref(), Some("released"));
}

/// Whether `value` holds the string `text` anywhere.
fn holds_string(value: &serde_json::Value, text: &str) -> bool {
    match value {
        serde_json::Value::String(s) => s == text,
        serde_json::Value::Array(items) => items.iter().any(|v| holds_string(v, text)),
        serde_json::Value::Object(map) => map.values().any(|v| holds_string(v, text)),
        _ => false,
    }
}

/// Issue 19: `watch --json` printed the server's text as it came; now it prints one line of
/// valid JSON per event, serialised by the CLI, with every control character escaped: a
/// worker's failure message with ESC, BEL, DEL, a C1 CSI and a newline reaches the terminal
/// as `\u` escapes and reads back as the same string.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_json_prints_one_escaped_json_line_per_event() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 30.0);
    let run = up
        .submit(&case("evil\\u001b[2J\\u009bname", 1.0, 0.1))
        .await;
    let grant: LeaseGrant = up
        .req(reqwest::Method::POST, "/v1/worker/lease")
        .json(&serde_json::json!({"worker_id": "t", "host": "test", "wait_ms": 1000}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(grant.run_id, run.id);
    let message = "boom\u{1b}]0;owned\u{7}\u{7f}\u{9b}2J\u{202e}\nsecond line";
    let failed = worker_post(
        &up,
        &format!("/v1/worker/runs/{}/fail", run.id),
        &grant.lease_token,
        serde_json::json!({"reason": "worker_error", "message": message}),
    )
    .await;
    assert_eq!(failed.status(), 200);
    let out = up.cli(&["watch", &run.id.to_string(), "--json"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{stderr}");
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        !text
            .chars()
            .any(|c| (c.is_control() && c != '\n') || c == '\u{202e}'),
        "{text:?}"
    );
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l:?}")))
        .collect();
    let events = up.events(run.id, None, usize::MAX).await;
    assert_eq!(lines.len(), events.len(), "{text}");
    for (line, event) in lines.iter().zip(&events) {
        assert_eq!(line["id"], serde_json::json!(event.seq().unwrap()));
        assert_eq!(line["event"], serde_json::json!(event.event));
    }
    let end = lines.last().unwrap();
    assert_eq!(end["event"], "end");
    assert!(holds_string(&end["data"], message), "{end}");
}

/// Issue 19: `eprintln!` panics when stderr is closed (a broken pipe); every message of the
/// CLI, and its logs, now ignore a failed write to stderr. `up` with a closed stderr serves,
/// logs and stops on SIGTERM with status 0 (it used to panic on its "stopping" line).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_closed_stderr_never_panics() {
    let data = tempfile::tempdir().unwrap();
    let bad = data.path().join("bad.json");
    std::fs::write(&bad, r#"{"numerics": {"cells": -1}}"#).unwrap();
    // Closed before the child writes: every write to stderr fails with EPIPE.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(bin())
        .arg("validate")
        .arg(&bad)
        .stderr(writer)
        .output()
        .unwrap();
    // 2: refused, with the problems written to the closed stderr (a panic exits with 101).
    assert_eq!(out.status.code(), Some(2), "{out:?}");

    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let mut up = Up::new(&data.path().join("service"))
        .env("RUST_LOG", "debug")
        .stderr(writer.into())
        .start();
    let run = up.submit(&case("logged", 1.0, 0.1)).await;
    assert_eq!(up.run(run.id).await.state, RunState::Queued);
    sigterm(up.pid());
    let status = exits_within(&mut up, Duration::from_secs(30)).await;
    assert_eq!(status.code(), Some(0), "{status:?}");
}

/// Issue 19: a running run whose worker waits for storage (its heartbeat's `storage`, played
/// here as a worker sends it after a 507) is shown by `runs`, under its row, and by `watch`
/// when it starts: "waiting for storage: N uploads pending since T: last error".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_and_watch_show_a_wait_for_storage() {
    let data = tempfile::tempdir().unwrap();
    let up = TestApp::up(data.path(), 0, "127.0.0.1:0", 60.0);
    let run = up.submit(&case("stored-later", 1.0, 0.1)).await;
    let other = up.submit(&case("queued", 1.0, 0.1)).await;
    let grant: LeaseGrant = up
        .req(reqwest::Method::POST, "/v1/worker/lease")
        .json(&serde_json::json!({"worker_id": "t", "host": "test", "wait_ms": 1000}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(grant.run_id, run.id);
    let beat = worker_post(
        &up,
        &format!("/v1/worker/runs/{}/heartbeat", run.id),
        &grant.lease_token,
        serde_json::json!({"step": 5, "t": 0.1, "storage": {
            "pending_uploads": 2, "last_error": "507 storage-full: no space\u{1b}[2J",
            "waiting_ms": 4000}}),
    )
    .await;
    assert_eq!(beat.status(), 200);
    let since = up
        .run(run.id)
        .await
        .storage
        .expect("the wait is in the view")
        .since;
    let want = format!(
        "waiting for storage: 2 uploads pending since {since}: 507 storage-full: no space\\u{{1b}}[2J"
    );

    let out = up.cli(&["runs"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    // Newest first: the queued run, then the running one with its wait on the next line.
    assert_eq!(lines.len(), 4, "{text}");
    assert!(
        lines[1].trim_start().starts_with(&other.id.to_string()),
        "{text}"
    );
    let row: Vec<&str> = lines[2].split_whitespace().collect();
    assert_eq!(&row[..2], [&*run.id.to_string(), "running"], "{text}");
    assert_eq!(lines[3].trim(), want, "{text}");

    // `watch` says it as it starts (read from its stderr before the run ends); the run then
    // fails and `watch` ends with 3.
    let mut watch = Command::new(bin())
        .args(["watch", &run.id.to_string(), "--server", &up.url])
        .env_remove("SHEARFLOW_TOKEN")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = watch.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let first = rx.recv_timeout(DEADLINE).expect("watch says something");
    assert_eq!(first, format!("run {}: {want}", run.id));
    let failed = worker_post(
        &up,
        &format!("/v1/worker/runs/{}/fail", run.id),
        &grant.lease_token,
        serde_json::json!({"reason": "worker_error", "message": "gave up"}),
    )
    .await;
    assert_eq!(failed.status(), 200);
    let status = exits_within_child(&mut watch, DEADLINE).await;
    assert_eq!(status.code(), Some(3));
    // Once the run is not running, its view has no wait and `runs` prints none.
    assert_eq!(up.run(run.id).await.storage, None);
    let out = up.cli(&["runs"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(!text.contains("waiting for storage"), "{text}");
}

/// Waits for `child` to exit, at most `limit`.
async fn exits_within_child(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(started.elapsed() < limit, "still running after {limit:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
