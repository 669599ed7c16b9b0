//! A server whose data directory is full (507 to every upload) does not lose the run (issue 19
//! §1): the worker keeps its newest checkpoint here, retries with backoff while heartbeats
//! keep its lease, and stores what it has once there is space; told to stop while the store
//! is still full, it releases the run, which another worker finishes.
//!
//! While it waits, the run's view says so (`storage`: uploads waiting, the last error, since
//! when), from the worker's heartbeats, until an upload is stored.
//!
//! A proxy between the worker and a real server answers 507 `storage-full` (the server's own
//! problem) to every checkpoint and artifact upload while its switch is on, and forwards
//! everything else.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use shearflow_protocol::{ArtifactKind, ArtifactList, ArtifactView, RunState, RunView};
use shearflow_server::{Config, Server};
use shearflow_worker::{Executed, Tried, Worker, WorkerConfig};
use tokio::sync::watch;

/// 8 cells, about 440 steps, a checkpoint every 0.5 time units (20 in all).
const CASE: &str = r#"{"name":"full","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":8},
    "run":{"t_end":10.0,"sample_every":0.05,"checkpoint_every":0.5}}"#;
const T_END: f64 = 10.0;

/// The same case run 6 times longer (about 2 700 steps), so that the store can be freed while
/// the solver still runs.
const LONG_CASE: &str = r#"{"name":"full-long","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":8},
    "run":{"t_end":60.0,"sample_every":0.05,"checkpoint_every":0.5}}"#;

const DEADLINE: Duration = Duration::from_secs(120);

#[derive(Default)]
struct Seen {
    /// Answer 507 to every upload.
    full: bool,
    /// Answer 507 to this many more output uploads even when not full.
    refuse_outputs: u32,
    /// The checkpoints refused (names, in order, repeats included).
    refused_checkpoints: Vec<String>,
    /// Output uploads refused.
    refused_outputs: u32,
    /// The most checkpoints staged for upload in the worker's folder at any refusal.
    most_staged: usize,
    /// The latest simulated time of a progress sample forwarded.
    progress_t: f64,
    /// Heartbeats forwarded while uploads were being refused.
    heartbeats_while_full: u32,
}

#[derive(Clone)]
struct Proxy {
    upstream: String,
    http: reqwest::Client,
    seen: Arc<Mutex<Seen>>,
    /// The worker's work folder (for counting its staged checkpoints).
    work_dir: PathBuf,
}

/// Checkpoint files under `work_dir/*/upload/`.
fn staged_checkpoints(work_dir: &Path) -> usize {
    let Ok(attempts) = std::fs::read_dir(work_dir) else {
        return 0;
    };
    attempts
        .flatten()
        .filter_map(|a| std::fs::read_dir(a.path().join("upload")).ok())
        .flat_map(|d| d.flatten())
        .filter(|f| f.file_name().to_string_lossy().ends_with(".sfck"))
        .count()
}

async fn forward(State(p): State<Proxy>, req: Request) -> Response {
    let method = req.method().clone();
    let path = req
        .uri()
        .path_and_query()
        .map_or_else(|| req.uri().path().to_owned(), |pq| pq.as_str().to_owned());
    let checkpoint = path.contains("/checkpoints/") && method == "PUT";
    let artifact = path.contains("/artifacts/") && method == "PUT";
    let headers = req.headers().clone();
    let body: Bytes = axum::body::to_bytes(req.into_body(), usize::MAX)
        .await
        .unwrap();
    let refuse = {
        let mut seen = p.seen.lock().unwrap();
        let output_refused = artifact && seen.refuse_outputs > 0;
        let refuse = (checkpoint || artifact) && (seen.full || output_refused);
        if refuse {
            if output_refused && !seen.full {
                seen.refuse_outputs -= 1;
            }
            if checkpoint {
                let name = path.rsplit('/').next().unwrap_or_default();
                let name = name.split('?').next().unwrap_or_default().to_owned();
                seen.refused_checkpoints.push(name);
            } else {
                seen.refused_outputs += 1;
            }
            seen.most_staged = seen.most_staged.max(staged_checkpoints(&p.work_dir));
        }
        if path.ends_with("/heartbeat") && seen.full {
            seen.heartbeats_while_full += 1;
        }
        if path.ends_with("/progress") {
            let batch: serde_json::Value = serde_json::from_slice(&body).unwrap();
            for s in batch["samples"].as_array().unwrap() {
                seen.progress_t = seen.progress_t.max(s["t"].as_f64().unwrap());
            }
        }
        refuse
    };
    if refuse {
        return (
            StatusCode::INSUFFICIENT_STORAGE,
            [("content-type", "application/problem+json")],
            r#"{"type":"/problems/storage-full","title":"insufficient storage","status":507,
                "detail":"No space left on device (os error 28); nothing was stored"}"#,
        )
            .into_response();
    }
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

/// A server (1.5 s leases, so that a wait without heartbeats would lose the lease), a proxy
/// in front of it, and a client.
struct Harness {
    upstream: String,
    proxy_url: String,
    seen: Arc<Mutex<Seen>>,
    http: reqwest::Client,
    data: tempfile::TempDir,
}

impl Harness {
    async fn start() -> Self {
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
            work_dir: data.path().join("behind-proxy"),
        };
        let seen = proxy.seen.clone();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let proxy_url = format!("http://{}", listener.local_addr().unwrap());
        let app = axum::Router::new().fallback(forward).with_state(proxy);
        tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
        Self {
            upstream,
            proxy_url,
            seen,
            http: reqwest::Client::new(),
            data,
        }
    }

    /// A worker of the server (`direct`) or of the proxy.
    fn worker(&self, direct: bool) -> Worker {
        let (url, name) = if direct {
            (&self.upstream, "direct")
        } else {
            (&self.proxy_url, "behind-proxy")
        };
        let mut wc = WorkerConfig::new(url, None);
        wc.worker_id = name.into();
        wc.work_dir = self.data.path().join(name);
        wc.lease_wait = Duration::from_millis(500);
        Worker::new(wc).unwrap()
    }

    async fn submit(&self) -> i64 {
        self.submit_case(CASE).await
    }

    async fn submit_case(&self, case: &'static str) -> i64 {
        let r = self
            .http
            .post(format!("{}/v1/runs", self.upstream))
            .header("content-type", "application/json")
            .body(case)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
        r.json::<RunView>().await.unwrap().id
    }

    async fn run(&self, id: i64) -> RunView {
        let url = format!("{}/v1/runs/{id}", self.upstream);
        self.http
            .get(url)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    async fn artifacts(&self, id: i64) -> Vec<ArtifactView> {
        let url = format!("{}/v1/runs/{id}/artifacts", self.upstream);
        let list: ArtifactList = self
            .http
            .get(url)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        list.artifacts
    }

    async fn download(&self, a: &ArtifactView) -> Vec<u8> {
        let r = self
            .http
            .get(format!("{}{}", self.upstream, a.href))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", a.href);
        r.bytes().await.unwrap().to_vec()
    }

    /// `series.csv` and the newest checkpoint (name, bytes) of a finished run.
    async fn outputs(&self, id: i64) -> (Vec<u8>, Option<(String, Vec<u8>)>) {
        let artifacts = self.artifacts(id).await;
        let series = artifacts.iter().find(|a| a.name == "series.csv").unwrap();
        let newest = artifacts
            .iter()
            .filter(|a| a.kind == ArtifactKind::Checkpoint)
            .max_by_key(|a| a.step);
        let newest = match newest {
            Some(a) => Some((a.name.clone(), self.download(a).await)),
            None => None,
        };
        (self.download(series).await, newest)
    }

    /// Waits until `ready` holds of what the proxy has seen.
    async fn until(&self, what: &str, ready: impl Fn(&Seen) -> bool) {
        let start = Instant::now();
        while !ready(&self.seen.lock().unwrap()) {
            assert!(start.elapsed() < DEADLINE, "never: {what}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_full_for_the_whole_run_delays_the_run_and_loses_nothing() {
    let h = Harness::start().await;
    let (_keep, shutdown) = watch::channel(false);
    let reference = h.submit().await;
    let tried = h
        .worker(true)
        .try_execute_one(Duration::from_secs(5), shutdown.clone())
        .await
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: reference }));
    let (ref_series, ref_checkpoint) = h.outputs(reference).await;

    // Full from before the lease to after the solver's end (past several lease lengths), and
    // then the outputs refused twice more.
    h.seen.lock().unwrap().full = true;
    h.seen.lock().unwrap().refuse_outputs = 2;
    let id = h.submit().await;
    let worker = h.worker(false);
    let running = tokio::spawn(async move {
        worker
            .try_execute_one(Duration::from_secs(5), shutdown)
            .await
            .unwrap()
    });
    h.until("the run's end", |s| s.progress_t >= T_END - 1e-9)
        .await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert!(!running.is_finished(), "the worker gave up while full");
    // The user sees why the run does not end: the outputs wait for space.
    let view = h.run(id).await;
    assert_eq!(view.state, RunState::Running, "{view:?}");
    let wait = view.storage.expect("the run shows its wait for storage");
    assert!(wait.pending_uploads >= 1, "{wait:?}");
    assert!(wait.last_error.contains("507"), "{wait:?}");
    assert!(wait.since < wait.reported_at, "{wait:?}");
    h.seen.lock().unwrap().full = false;
    let tried = tokio::time::timeout(DEADLINE, running)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: id }));

    let view = h.run(id).await;
    assert_eq!(view.state, RunState::Succeeded, "{view:?}");
    assert_eq!(view.storage, None);
    assert_eq!(view.attempts.len(), 1, "the lease was kept: {view:?}");
    assert_eq!(view.lost_leases, 0);
    let (series, checkpoint) = h.outputs(id).await;
    assert_eq!(series, ref_series, "series.csv byte-identical");
    // The newest checkpoint, kept on the worker while the store was full, is the one stored.
    assert_eq!(checkpoint, ref_checkpoint);
    let seen = h.seen.lock().unwrap();
    let mut distinct = seen.refused_checkpoints.clone();
    distinct.dedup();
    assert!(
        distinct.len() >= 2,
        "checkpoints written while full: {distinct:?}"
    );
    assert!(seen.refused_outputs >= 2, "{}", seen.refused_outputs);
    assert!(
        seen.most_staged <= 2,
        "{} checkpoints staged at once",
        seen.most_staged
    );
    assert!(
        seen.heartbeats_while_full >= 5,
        "{}",
        seen.heartbeats_while_full
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_stopped_while_the_store_is_full_releases_the_run() {
    let h = Harness::start().await;
    let (_keep, no_shutdown) = watch::channel(false);
    let reference = h.submit().await;
    let tried = h
        .worker(true)
        .try_execute_one(Duration::from_secs(5), no_shutdown.clone())
        .await
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: reference }));
    let (ref_series, _) = h.outputs(reference).await;

    h.seen.lock().unwrap().full = true;
    let id = h.submit().await;
    let (stop, shutdown) = watch::channel(false);
    let worker = h.worker(false);
    let running = tokio::spawn(async move {
        worker
            .try_execute_one(Duration::from_secs(5), shutdown)
            .await
            .unwrap()
    });
    h.until("two checkpoints refused", |s| {
        s.refused_checkpoints.len() >= 2
    })
    .await;
    stop.send(true).unwrap();
    let tried = tokio::time::timeout(Duration::from_secs(30), running)
        .await
        .expect("a stopped worker gives up on a full store")
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Released { run_id: id }));
    let view = h.run(id).await;
    assert_eq!(view.state, RunState::Queued, "{view:?}");

    // Another worker, with space, finishes it byte-identical.
    let tried = h
        .worker(true)
        .try_execute_one(Duration::from_secs(5), no_shutdown)
        .await
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: id }));
    let view = h.run(id).await;
    assert_eq!(view.state, RunState::Succeeded, "{view:?}");
    assert_eq!(h.outputs(id).await.0, ref_series);
}

/// `GET /v1/runs/{id}` shows a run waiting for storage while the store is full (reported with
/// the heartbeats: uploads waiting, the server's 507, since when, renewed at each heartbeat),
/// and no longer once an upload is stored, while the run goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wait_for_storage_is_shown_in_the_run_until_an_upload_is_stored() {
    let h = Harness::start().await;
    let (_keep, shutdown) = watch::channel(false);
    h.seen.lock().unwrap().full = true;
    let id = h.submit_case(LONG_CASE).await;
    let worker = h.worker(false);
    let running = tokio::spawn(async move {
        worker
            .try_execute_one(Duration::from_secs(5), shutdown)
            .await
            .unwrap()
    });
    let start = Instant::now();
    let first = loop {
        let view = h.run(id).await;
        if let Some(wait) = view.storage {
            assert_eq!(view.state, RunState::Running, "{wait:?}");
            break wait;
        }
        assert!(
            start.elapsed() < DEADLINE,
            "no storage wait shown: {view:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(first.pending_uploads >= 1, "{first:?}");
    assert!(first.last_error.contains("507"), "{first:?}");
    assert!(first.since <= first.reported_at, "{first:?}");
    // Renewed by the next heartbeats: the same wait, reported later.
    let renewed = loop {
        let view = h.run(id).await;
        let wait = view.storage.expect("still waiting while full");
        if wait.reported_at > first.reported_at {
            break wait;
        }
        assert!(start.elapsed() < DEADLINE, "not renewed: {wait:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(
        renewed.since <= first.reported_at,
        "{first:?} then {renewed:?}"
    );

    h.seen.lock().unwrap().full = false;
    loop {
        let view = h.run(id).await;
        if view.storage.is_none() {
            assert_eq!(
                view.state,
                RunState::Running,
                "the wait must clear with the store's space, not with the run's end: {view:?}"
            );
            let t = view.progress.map_or(0.0, |p| p.sample.t);
            assert!(t < 60.0, "{view:?}");
            break;
        }
        assert!(
            start.elapsed() < DEADLINE,
            "the wait never cleared: {view:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let tried = tokio::time::timeout(DEADLINE, running)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: id }));
    let view = h.run(id).await;
    assert_eq!(view.state, RunState::Succeeded, "{view:?}");
    assert_eq!(view.storage, None);
    assert_eq!(view.lost_leases, 0);
}
