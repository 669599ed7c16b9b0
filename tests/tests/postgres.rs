//! The real `shearflow up --database postgres://…` end to end (issue 18 §4), on a fresh
//! database of the PostgreSQL that `SHEARFLOW_TEST_POSTGRES` names (`.ci/postgres.sh start`
//! prints one; `.ci/run` starts it before the test command): a small case submitted over HTTP
//! runs to success on `up`'s local worker and its artifacts download; `up` is stopped
//! (SIGTERM) and started again on the same database and still lists the run, its events and
//! its artifacts; a second `up` on the same database and the same data folder (the shared
//! artifact folder docs/service.md requires) on another port sees the same queue: a run
//! submitted to one is queued on the other, runs on a worker of the other, and its events
//! and artifacts are the same through both. Skipped (loudly) without `SHEARFLOW_TEST_POSTGRES`
//! outside CI; failed without it under `CI=true` (`server/tests/support/mod.rs`, whose
//! database helpers this file shares).

#[path = "../../server/tests/support/mod.rs"]
mod support;

use std::process::Command;
use std::time::{Duration, Instant};

use shearflow_protocol::{ArtifactKind, RunEvent, RunList, RunState, SseMessage};
use shearflow_tests::{TestApp, Up};

/// A fluid-only case on an 8-cell grid (about 50 steps per time unit), with a checkpoint.
fn case(name: &str) -> String {
    format!(
        r#"{{"name":"{name}","domain":{{"lx":0.5,"ly":1.0,"lz":0.5}},"flow":{{"re":0.5}},
        "fluid":{{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091}},
        "numerics":{{"cells":8}},
        "run":{{"t_end":0.5,"sample_every":0.1,"checkpoint_every":0.25}}}}"#
    )
}

/// `shearflow up` on `database` with `workers` local workers, its data in `data`.
fn up(data: &std::path::Path, database: &str, workers: usize) -> TestApp {
    let mut app = Up::new(data)
        .workers(workers)
        .lease_ttl(3.0)
        .args(&["--database", database])
        .start();
    // `up` and its worker share the loaded test machine with the rest of the suite.
    app.deadline = Duration::from_secs(120);
    app
}

/// The run list of `app` (one page).
async fn runs(app: &TestApp) -> RunList {
    let r = app
        .req(reqwest::Method::GET, "/v1/runs")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

/// What identifies an event: its sequence number, its name and its data.
fn events(messages: &[SseMessage]) -> Vec<(Option<String>, String, String)> {
    messages
        .iter()
        .map(|m| (m.id.clone(), m.event.clone(), m.data.clone()))
        .collect()
}

/// Each artifact of run `id` on `app`: name, kind, hash and the downloaded bytes (checked
/// against the listed hash).
async fn downloads(app: &TestApp, id: i64) -> Vec<(String, ArtifactKind, String, Vec<u8>)> {
    let mut out = Vec::new();
    for a in app.artifacts(id).await {
        let bytes = app.download(&a.href).await;
        assert_eq!(shearflow_tests::blake3_of(&bytes), a.blake3, "{}", a.name);
        out.push((a.name, a.kind, a.blake3, bytes));
    }
    out
}

/// SIGTERM to `app`'s `up` and its clean exit (within `limit`, a bound that detects a hang).
async fn stop(app: &mut TestApp, limit: Duration) {
    let sent = Command::new("kill")
        .args(["-TERM", &app.pid().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let start = Instant::now();
    let status = loop {
        if let Some(status) = app.child().try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < limit,
            "shearflow up still running {limit:?} after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(status.success(), "up exited with {status}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn up_on_postgres_runs_restarts_and_shares_its_queue_with_a_second_up() {
    let Some(pg) = support::postgres_url("postgres::up_on_postgres") else {
        return;
    };
    let (database, name) = support::fresh_database(&pg).await;
    let data = tempfile::tempdir().unwrap();

    // 1. A run submitted over HTTP runs to success on `up`'s local worker.
    let mut first = up(data.path(), &database, 1);
    assert!(
        !data.path().join("shearflow.db").exists(),
        "no SQLite file beside a PostgreSQL database"
    );
    let run = first.submit(&case("on-postgres")).await;
    assert_eq!(run.state, RunState::Queued);
    let done = first
        .wait_for(run.id, "finished", |r| r.state.is_terminal())
        .await;
    assert_eq!(done.state, RunState::Succeeded, "{done:?}");
    let log = first.events(run.id, None, usize::MAX).await;
    let states: Vec<RunState> = log
        .iter()
        .filter_map(|m| match m.run_event() {
            // The log also holds `checkpoint` records, which are not run events.
            Ok(RunEvent::State(s)) => Some(s.to),
            _ => None,
        })
        .collect();
    assert_eq!(
        states,
        [RunState::Queued, RunState::Running, RunState::Succeeded]
    );
    let artifacts = downloads(&first, run.id).await;
    let names: Vec<&str> = artifacts.iter().map(|a| a.0.as_str()).collect();
    for output in ["series.csv", "provenance.json"] {
        assert!(names.contains(&output), "{output} in {names:?}");
    }
    assert!(
        artifacts.iter().any(|a| a.1 == ArtifactKind::Checkpoint),
        "a checkpoint in {names:?}"
    );
    // The series has the header and the samples t = 0, 0.1, …, 0.5.
    let series = &artifacts.iter().find(|a| a.0 == "series.csv").unwrap().3;
    assert_eq!(String::from_utf8_lossy(series).lines().count(), 1 + 6);

    // 2. Stopped and started again on the same database: the run, its events and its
    //    artifacts are all there, unchanged.
    stop(&mut first, Duration::from_secs(30)).await;
    drop(first);
    let again = up(data.path(), &database, 0);
    let listed = runs(&again).await;
    assert_eq!(
        listed.runs.iter().map(|r| r.id).collect::<Vec<_>>(),
        [run.id]
    );
    assert_eq!(listed.runs[0].state, RunState::Succeeded);
    assert_eq!(again.run(run.id).await, done);
    assert_eq!(
        events(&again.events(run.id, None, usize::MAX).await),
        events(&log)
    );
    assert_eq!(downloads(&again, run.id).await, artifacts);

    // 3. A second `up` on the same database (another port, the same data folder) sees the
    //    same queue: a run submitted to the first is queued on the second, a worker of the
    //    second runs it, and both serve its record, events and artifacts alike.
    let mut second = up(data.path(), &database, 0);
    assert_ne!(second.url, again.url);
    let queued = again.submit(&case("shared-queue")).await;
    let seen = second.run(queued.id).await;
    assert_eq!(seen.state, RunState::Queued);
    assert_eq!(
        runs(&second)
            .await
            .runs
            .iter()
            .map(|r| r.id)
            .collect::<Vec<_>>(),
        runs(&again)
            .await
            .runs
            .iter()
            .map(|r| r.id)
            .collect::<Vec<_>>()
    );
    second.start_worker();
    let finished = again
        .wait_for(queued.id, "finished", |r| r.state.is_terminal())
        .await;
    assert_eq!(finished.state, RunState::Succeeded, "{finished:?}");
    assert_eq!(second.run(queued.id).await, finished);
    assert_eq!(
        events(&second.events(queued.id, None, usize::MAX).await),
        events(&again.events(queued.id, None, usize::MAX).await)
    );
    let through_second = downloads(&second, queued.id).await;
    assert!(!through_second.is_empty());
    assert_eq!(downloads(&again, queued.id).await, through_second);

    drop((again, second));
    support::drop_database(&pg, &name).await;
}
