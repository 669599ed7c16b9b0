//! A worker handed a run it cannot hold refuses it before it allocates anything, against a
//! server in this process: the lease is obtained by the test with a larger capacity than the
//! worker has (what an older server, or a run stored before the server planned its memory,
//! would hand out), then given to the worker.

use std::time::Duration;

use shearflow_protocol::{LeaseGrant, RunState, RunView};
use shearflow_server::{Config, Server};
use shearflow_worker::{Api, Executed, WorkerConfig, execute};

const CASE: &str = r#"{"name":"too-big","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":8},"run":{"t_end":1.0,"sample_every":0.1}}"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_refuses_a_run_it_cannot_hold_before_allocating() {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().to_path_buf(), "127.0.0.1:0".parse().unwrap());
    let server = Server::build(config).await.unwrap();
    let url = server.url();
    tokio::spawn(async move { server.run_until(std::future::pending()).await.unwrap() });
    let http = reqwest::Client::new();
    let run: RunView = http
        .post(format!("{url}/v1/runs"))
        .header("content-type", "application/json")
        .body(CASE)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let need = run.memory_bytes.unwrap();

    let work = tempfile::tempdir().unwrap();
    let mut worker = WorkerConfig::new(&url, None);
    worker.worker_id = "small".into();
    worker.work_dir = work.path().join("runs");
    worker.memory_limit = Some(need / 2);
    assert_eq!(worker.capacity().memory_bytes, need / 2);

    let grant: LeaseGrant = http
        .post(format!("{url}/v1/worker/lease"))
        .json(&serde_json::json!({
            "worker_id": "small", "host": "h", "wait_ms": 0,
            "capacity": {"cores": 1, "memory_bytes": need},
        }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let api = Api::new(&url, None).unwrap();
    let (_stop, shutdown) = tokio::sync::watch::channel(false);
    let done = tokio::time::timeout(
        Duration::from_secs(30),
        execute(&api, &worker, grant, shutdown),
    )
    .await
    .expect("the worker answers at once")
    .unwrap();
    let Executed::Refused { run_id, reason } = done else {
        panic!("not refused: {done:?}");
    };
    assert_eq!(run_id, run.id);
    assert!(reason.contains("GiB are available"), "{reason}");
    // Nothing was allocated: no output folder, no checkpoint download, no solver.
    assert!(!worker.work_dir.exists(), "the worker made its run folder");

    let view: RunView = http
        .get(format!("{url}/v1/runs/{}", run.id))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(view.state, RunState::Queued, "{view:?}");
    assert_eq!(view.outcome, None);
    assert_eq!(view.attempts[0].exit.as_deref(), Some("refused"));
    assert_eq!(
        view.attempts[0].exit_reason.as_deref(),
        Some(reason.as_str())
    );
    assert!(view.progress.is_none());
    // The worker's next lease request (its true capacity) is not offered the run.
    let again = http
        .post(format!("{url}/v1/worker/lease"))
        .json(&serde_json::json!({
            "worker_id": "small", "host": "h", "wait_ms": 0,
            "capacity": worker.capacity(),
        }))
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 204);
}
