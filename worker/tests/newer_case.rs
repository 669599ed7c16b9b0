//! A worker granted a run whose resolved case it cannot read (a newer server's case, with a
//! field this worker predates: issue 19) refuses the grant explicitly: the run goes back to
//! the queue at once, with no lost lease, a reason in `GET /v1/runs/{id}`, and is not offered
//! to this worker again, while another worker is leased it. Before, the grant failed to parse
//! at the worker, which dropped it: the lease ran out, was counted lost, and the next old
//! worker did the same until the run failed.
//!
//! A proxy between the worker and a real server adds a field to the case of every grant, as a
//! newer server's resolved case would hold it.

use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::response::Response;
use shearflow_protocol::{RunState, RunView};
use shearflow_server::{Config, Server};
use shearflow_worker::{Executed, Leased, Tried, Worker, WorkerConfig, read_grant};
use tokio::sync::watch;

const CASE: &str = r#"{"name":"newer","flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":8},"run":{"t_end":1.0,"sample_every":0.1}}"#;

/// The field a newer server's case holds.
const FUTURE: &str = "future_knob";

#[derive(Clone)]
struct Proxy {
    upstream: String,
    http: reqwest::Client,
}

async fn forward(State(p): State<Proxy>, req: Request) -> Response {
    let method = req.method().clone();
    let path = req
        .uri()
        .path_and_query()
        .map_or_else(|| req.uri().path().to_owned(), |pq| pq.as_str().to_owned());
    let headers = req.headers().clone();
    let body: Bytes = axum::body::to_bytes(req.into_body(), usize::MAX)
        .await
        .unwrap();
    let mut out = p
        .http
        .request(method, format!("{}{path}", p.upstream))
        .body(body);
    for (name, value) in &headers {
        if name != "host" && name != "content-length" {
            out = out.header(name, value);
        }
    }
    let answer = out.send().await.unwrap();
    let status = answer.status();
    let mut response = Response::builder().status(status);
    for (name, value) in answer.headers() {
        if name != "content-length" && name != "transfer-encoding" {
            response = response.header(name, value);
        }
    }
    let mut bytes = answer.bytes().await.unwrap().to_vec();
    if path == "/v1/worker/lease" && status == 200 {
        let mut grant: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
        grant["case"][FUTURE] = serde_json::json!(1.5);
        bytes = serde_json::to_vec(&grant).unwrap();
    }
    response.body(Body::from(bytes)).unwrap()
}

async fn view(http: &reqwest::Client, url: &str, id: i64) -> RunView {
    http.get(format!("{url}/v1/runs/{id}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grant_with_a_case_field_the_worker_predates_is_refused_not_lost() {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().join("server"), "127.0.0.1:0".parse().unwrap());
    let server = Server::build(config).await.unwrap();
    let upstream = server.url();
    tokio::spawn(async move { server.run_until(std::future::pending()).await.unwrap() });
    let proxy = Proxy {
        upstream: upstream.clone(),
        http: reqwest::Client::new(),
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let proxy_url = format!("http://{}", listener.local_addr().unwrap());
    let app = axum::Router::new().fallback(forward).with_state(proxy);
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });

    let http = reqwest::Client::new();
    let run: RunView = http
        .post(format!("{upstream}/v1/runs"))
        .header("content-type", "application/json")
        .body(CASE)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();

    let mut wc = WorkerConfig::new(&proxy_url, None);
    wc.worker_id = "old".into();
    wc.work_dir = data.path().join("worker");
    let worker = Worker::new(wc.clone()).unwrap();
    let (_keep, shutdown) = watch::channel(false);
    let tried = tokio::time::timeout(
        Duration::from_secs(30),
        worker.try_execute_one(Duration::from_secs(5), shutdown.clone()),
    )
    .await
    .expect("the worker answers at once")
    .expect("the grant is handled, not an error of the lease request");
    let Tried::Ran(Executed::Refused { run_id, reason }) = tried else {
        panic!("not refused: {tried:?}");
    };
    assert_eq!(run_id, run.id);
    assert!(
        reason.contains(FUTURE) && reason.contains("resolved case"),
        "{reason}"
    );
    // Nothing was allocated.
    assert!(!wc.work_dir.exists(), "the worker made its run folder");

    // Queued again at once, not charged a lost lease, the reason in the run's view.
    let queued = view(&http, &upstream, run.id).await;
    assert_eq!(queued.state, RunState::Queued, "{queued:?}");
    assert_eq!(queued.lost_leases, 0, "{queued:?}");
    let attempt = &queued.attempts[0];
    assert_eq!(attempt.worker, "old");
    assert_eq!(attempt.exit.as_deref(), Some("refused"), "{attempt:?}");
    assert!(
        attempt
            .exit_reason
            .as_deref()
            .is_some_and(|r| r.contains(FUTURE)),
        "{attempt:?}"
    );
    let why = queued.queued_reason.expect("a queued run says why");
    assert!(why.contains("refused") && why.contains(FUTURE), "{why}");

    // Not offered to this worker again ...
    let again = worker
        .try_execute_one(Duration::from_millis(300), shutdown.clone())
        .await
        .unwrap();
    assert!(matches!(again, Tried::EmptyQueue), "{again:?}");
    // ... but to another (a newer one, straight to the server), which reads the case whole.
    let grant = http
        .post(format!("{upstream}/v1/worker/lease"))
        .json(&serde_json::json!({"worker_id": "new", "host": "h", "wait_ms": 0}))
        .send()
        .await
        .unwrap();
    assert_eq!(grant.status(), 200);
    let body = grant.bytes().await.unwrap();
    let Leased::Grant(grant) = read_grant(&body).unwrap() else {
        panic!("the server's own grant is unreadable");
    };
    assert_eq!(grant.run_id, run.id);
    assert_eq!(grant.attempt, 2);
}

#[test]
fn a_grant_without_a_run_or_token_is_an_error() {
    assert!(read_grant(br#"{"run_id": 1}"#).is_err());
    assert!(read_grant(b"not json").is_err());
}
