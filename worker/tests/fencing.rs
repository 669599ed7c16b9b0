//! A worker whose lease is refused (409) writes nothing more (found by the net-cut trials of
//! the fault campaign, docs/reliability.md: the cut worker's first refused heartbeat was
//! followed by more heartbeats and by the upload of the checkpoint its stop wrote, every one
//! refused).
//!
//! A proxy between the worker and a real server forwards everything until it has seen two
//! heartbeats of the run, then answers 409 to every write of the run, as the server does for a
//! lease that expired while the worker was cut off. A checkpoint upload it refuses is answered
//! late (a request in flight across a cut), so that a worker that goes on heartbeating while it
//! waits has time to.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::http::{Method, StatusCode};
use axum::response::{IntoResponse, Response};
use shearflow_server::{Config, Server};
use shearflow_worker::{Executed, Tried, Worker, WorkerConfig};
use tokio::sync::watch;

/// A run of several seconds here (16 cells), with a checkpoint every 0.25 time units.
const CASE: &str = r#"{"name":"fenced","flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":16},
    "run":{"t_end":20.0,"sample_every":0.05,"checkpoint_every":0.25}}"#;

#[derive(Default)]
struct Seen {
    /// Heartbeats forwarded before the proxy turned to refusing.
    heartbeats: u32,
    /// When the first 409 was answered.
    refused_at: Option<Instant>,
    /// Worker writes (method, path) that arrived after the first 409 was answered.
    after: Vec<(Method, String)>,
}

#[derive(Clone)]
struct Proxy {
    upstream: String,
    http: reqwest::Client,
    seen: Arc<Mutex<Seen>>,
}

async fn forward(State(p): State<Proxy>, req: Request) -> Response {
    let method = req.method().clone();
    let path = req
        .uri()
        .path_and_query()
        .map_or_else(|| req.uri().path().to_owned(), |pq| pq.as_str().to_owned());
    let write = path.starts_with("/v1/worker/runs/");
    let refuse = {
        let mut seen = p.seen.lock().unwrap();
        if write && seen.refused_at.is_some() {
            seen.after.push((method.clone(), path.clone()));
        }
        if write && path.ends_with("/heartbeat") && seen.refused_at.is_none() {
            seen.heartbeats += 1;
        }
        write && seen.heartbeats > 2
    };
    if refuse {
        if path.contains("/checkpoints/") {
            tokio::time::sleep(Duration::from_secs(2)).await;
        }
        let mut seen = p.seen.lock().unwrap();
        seen.refused_at.get_or_insert_with(Instant::now);
        return (
            StatusCode::CONFLICT,
            [("content-type", "application/problem+json")],
            r#"{"type":"about:blank","title":"the lease is not held","status":409}"#,
        )
            .into_response();
    }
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
    let mut response = Response::builder().status(answer.status());
    for (name, value) in answer.headers() {
        if name != "content-length" && name != "transfer-encoding" {
            response = response.header(name, value);
        }
    }
    response
        .body(Body::from(answer.bytes().await.unwrap()))
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_lease_ends_every_write_of_the_attempt() {
    let data = tempfile::tempdir().unwrap();
    let mut config = Config::new(data.path().join("server"), "127.0.0.1:0".parse().unwrap());
    config.lease_ttl = Duration::from_millis(1500);
    config.heartbeat_interval = Duration::from_millis(300);
    let server = Server::build(config).await.unwrap();
    let upstream = server.url();
    tokio::spawn(async move { server.run_until(std::future::pending()).await.unwrap() });

    let proxy = Proxy {
        upstream: upstream.clone(),
        http: reqwest::Client::new(),
        seen: Arc::default(),
    };
    let seen = proxy.seen.clone();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let proxy_url = format!("http://{}", listener.local_addr().unwrap());
    let app = axum::Router::new().fallback(forward).with_state(proxy);
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });

    let submitted = reqwest::Client::new()
        .post(format!("{upstream}/v1/runs"))
        .header("content-type", "application/json")
        .body(CASE)
        .send()
        .await
        .unwrap();
    assert_eq!(submitted.status(), 202);
    let id = submitted.json::<serde_json::Value>().await.unwrap()["id"]
        .as_i64()
        .unwrap();

    let mut wc = WorkerConfig::new(&proxy_url, None);
    wc.worker_id = "fenced".into();
    wc.work_dir = data.path().join("worker");
    wc.lease_wait = Duration::from_millis(500);
    let worker = Worker::new(wc).unwrap();
    let (_keep, shutdown) = watch::channel(false);
    let tried = worker
        .try_execute_one(Duration::from_secs(5), shutdown)
        .await
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::LeaseLost { run_id: id }));

    let seen = seen.lock().unwrap();
    assert!(seen.refused_at.is_some(), "the proxy never refused");
    // A checkpoint upload already under way when the first refusal came may still arrive;
    // nothing else may.
    let late: Vec<_> = seen
        .after
        .iter()
        .filter(|(_, path)| !path.contains("/checkpoints/"))
        .collect();
    let late_checkpoints = seen.after.len() - late.len();
    assert!(
        late.is_empty() && late_checkpoints <= 1,
        "writes after the lease was refused: {:?}",
        seen.after
    );
}
