//! The worker registry and capacity-aware leasing, over HTTP against a server in this
//! process (port 0, a real SQLite file in a temp dir). The workers are played by the test:
//! their capacity announcements, long polls and refusals are reached exactly.

mod support;

use std::time::{Duration, Instant};

use shearflow_protocol::{Health, LeaseGrant, RunState, RunView, WorkerList};
use shearflow_server::{Config, Server};

/// The lease length (and liveness window) of the tests that watch liveness come and go:
/// long enough that a request or two on a loaded machine stays well inside it.
const WINDOW: Duration = Duration::from_secs(2);

/// A Giesekus case on `cells` cells across the gap: more cells, more memory.
fn case(name: &str, cells: u32) -> String {
    format!(
        r#"{{"name":"{name}","domain":{{"lx":0.5,"ly":1.0,"lz":0.5}},"flow":{{"re":0.5}},
        "fluid":{{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091}},
        "numerics":{{"cells":{cells}}},"run":{{"t_end":1.0,"sample_every":0.1}}}}"#
    )
}

struct Running {
    url: String,
    http: reqwest::Client,
    _data: tempfile::TempDir,
    _task: tokio::task::JoinHandle<()>,
}

async fn start(lease_ttl: Duration) -> Running {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().to_path_buf(), "127.0.0.1:0".parse().unwrap())
        .with_lease_ttl(lease_ttl);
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

    async fn submit(&self, body: String) -> RunView {
        let r = self
            .req(reqwest::Method::POST, "/v1/runs")
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202);
        r.json().await.unwrap()
    }

    async fn run(&self, id: i64) -> RunView {
        self.get(&format!("/v1/runs/{id}")).await
    }

    async fn get<T: serde::de::DeserializeOwned>(&self, path: &str) -> T {
        let r = self.req(reqwest::Method::GET, path).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        r.json().await.unwrap()
    }

    /// A lease request of worker `id` offering `memory` bytes: the grant, or `None` (204).
    async fn lease(&self, id: &str, memory: u64, wait_ms: u64) -> Option<LeaseGrant> {
        let r = self
            .req(reqwest::Method::POST, "/v1/worker/lease")
            .json(&serde_json::json!({
                "worker_id": id, "host": "h", "wait_ms": wait_ms,
                "capacity": {"cores": 2, "memory_bytes": memory},
            }))
            .send()
            .await
            .unwrap();
        match r.status().as_u16() {
            200 => Some(r.json().await.unwrap()),
            204 => None,
            s => panic!("lease answered {s}: {}", r.text().await.unwrap()),
        }
    }

    async fn metric(&self, series: &str) -> f64 {
        let text = self
            .req(reqwest::Method::GET, "/metrics")
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
            .unwrap_or_else(|| panic!("{series} in\n{text}"))
            .parse()
            .unwrap()
    }
}

/// The pointers of the problems a 422 answer lists, in order.
async fn refused_pointers(r: reqwest::Response) -> Vec<String> {
    assert_eq!(r.status(), 422);
    let problems: shearflow_protocol::ProblemDetails = r.json().await.unwrap();
    problems.problems.into_iter().map(|p| p.pointer).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_capacity_announcement_is_listed_with_liveness() {
    let s = start(WINDOW).await;
    let empty: WorkerList = s.get("/v1/workers").await;
    assert_eq!((empty.workers.len(), empty.live, empty.total), (0, 0, 0));
    assert_eq!(empty.liveness_window_ms, 2000);

    assert!(s.lease("w-1", 3 << 30, 0).await.is_none());
    let list: WorkerList = s.get("/v1/workers").await;
    assert_eq!((list.live, list.total), (1, 1));
    let w = &list.workers[0];
    assert_eq!((w.id.as_str(), w.host.as_str(), w.live), ("w-1", "h", true));
    let capacity = w.capacity.as_ref().expect("the capacity is recorded");
    assert_eq!((capacity.cores, capacity.memory_bytes), (2, 3 << 30));
    assert_eq!(capacity.calibration, None);
    assert_eq!(w.run_id, None);

    // Not seen for longer than the window: no longer live, still listed.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let list: WorkerList = s.get("/v1/workers").await;
        if !list.workers[0].live {
            assert_eq!((list.live, list.total), (0, 1));
            break;
        }
        assert!(Instant::now() < deadline, "the worker stays live");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    // A worker waiting in a lease request longer than the window is live all along.
    let poller = {
        let (url, http) = (s.url.clone(), s.http.clone());
        tokio::spawn(async move {
            http.post(format!("{url}/v1/worker/lease"))
                .json(&serde_json::json!({
                    "worker_id": "w-2", "host": "h2", "wait_ms": 5000,
                    "capacity": {"cores": 1, "memory_bytes": 1 << 30},
                }))
                .send()
                .await
                .unwrap()
                .status()
        })
    };
    let seen = Instant::now();
    loop {
        let list: WorkerList = s.get("/v1/workers").await;
        if let Some(w) = list.workers.iter().find(|w| w.id == "w-2") {
            assert!(w.live, "a worker in a lease request is live");
            if seen.elapsed() > WINDOW + Duration::from_millis(500) {
                break;
            }
        }
        assert!(!poller.is_finished(), "the long poll ended early");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(poller.await.unwrap(), 204);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn healthz_and_the_live_worker_gauge_follow_the_registry() {
    let s = start(WINDOW).await;
    let health: Health = s.get("/healthz").await;
    assert_eq!(health.status, "degraded");
    assert_eq!(health.warnings, ["no live worker"]);
    assert_eq!(health.live_workers, 0);
    assert_eq!(s.metric("shearflow_workers_live").await, 0.0);

    assert!(s.lease("w-1", 1 << 30, 0).await.is_none());
    assert!(s.lease("w-2", 1 << 30, 0).await.is_none());
    let health: Health = s.get("/healthz").await;
    assert_eq!(health.status, "ok");
    assert!(health.warnings.is_empty());
    assert_eq!(health.live_workers, 2);
    assert_eq!(s.metric("shearflow_workers_live").await, 2.0);
    assert_eq!(s.metric("shearflow_workers_registered").await, 2.0);

    // Both gone quiet: degraded again, the gauge back to 0, both still registered.
    let deadline = Instant::now() + Duration::from_secs(10);
    while s.get::<Health>("/healthz").await.status != "degraded" {
        assert!(Instant::now() < deadline, "the workers stay live");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(s.metric("shearflow_workers_live").await, 0.0);
    assert_eq!(s.metric("shearflow_workers_registered").await, 2.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_bigger_than_every_worker_stays_queued_while_a_small_one_is_leased() {
    let s = start(Duration::from_secs(30)).await;
    // Submitted first, so a queue blind to capacity would lease it first.
    let big = s.submit(case("big", 16)).await;
    let small = s.submit(case("small", 8)).await;
    let (need_big, need_small) = (big.memory_bytes.unwrap(), small.memory_bytes.unwrap());
    assert!(need_big > need_small, "{need_big} > {need_small}");
    let reason = s.run(big.id).await.queued_reason.unwrap();
    assert!(reason.starts_with("no live worker"), "{reason}");

    let grant = s.lease("small-worker", need_small, 0).await.unwrap();
    assert_eq!(grant.run_id, small.id);
    // The grant carries the typed resolved case.
    assert_eq!(grant.case.name.as_deref(), Some("small"));
    assert_eq!((grant.case.nx, grant.case.ny, grant.case.nz), (4, 8, 4));
    assert_eq!(
        grant.case.hash(),
        small.case_hash,
        "the run's identity survives the wire"
    );
    assert!(s.lease("small-worker", need_small, 0).await.is_none());

    let view = s.run(big.id).await;
    assert_eq!(view.state, RunState::Queued);
    assert_eq!(view.attempt, 0);
    let reason = view.queued_reason.unwrap();
    assert!(
        reason.contains("needs") && reason.contains("no live worker") && reason.contains("offers"),
        "{reason}"
    );
    // The small run is running: no reason.
    assert_eq!(s.run(small.id).await.queued_reason, None);

    // A worker that can hold it gets it, and the reason goes.
    let grant = s.lease("big-worker", need_big, 0).await.unwrap();
    assert_eq!(grant.run_id, big.id);
    assert_eq!(s.run(big.id).await.queued_reason, None);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_run_is_requeued_and_not_leased_to_that_worker_again() {
    let s = start(Duration::from_secs(30)).await;
    let run = s.submit(case("r", 8)).await;
    let need = run.memory_bytes.unwrap();
    let grant = s.lease("w-1", need, 0).await.unwrap();
    let r = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/worker/runs/{}/refuse", run.id),
        )
        .header("lease-token", &grant.lease_token)
        .json(&serde_json::json!({
            "message": "the run needs 1.00 GiB but 0.50 GiB are available",
            "capacity": {"cores": 2, "memory_bytes": need / 2},
        }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let view = s.run(run.id).await;
    assert_eq!(view.state, RunState::Queued);
    assert_eq!(view.lost_leases, 0);
    assert_eq!(view.outcome, None);
    let attempt = &view.attempts[0];
    assert_eq!(attempt.exit.as_deref(), Some("refused"));
    assert_eq!(
        attempt.exit_reason.as_deref(),
        Some("the run needs 1.00 GiB but 0.50 GiB are available")
    );
    assert!(
        view.queued_reason
            .unwrap()
            .contains("every live worker (1) refused it")
    );
    // The refusal's capacity replaced the announced one.
    let list: WorkerList = s.get("/v1/workers").await;
    assert_eq!(
        list.workers[0].capacity.as_ref().unwrap().memory_bytes,
        need / 2
    );

    // The same worker, even announcing enough again, is not offered it; another one is.
    assert!(s.lease("w-1", need, 0).await.is_none());
    let again = s.lease("w-2", need, 0).await.unwrap();
    assert_eq!((again.run_id, again.attempt), (run.id, 2));

    // A refusal with a stale token changes nothing; a bad body lists every problem.
    let stale = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/worker/runs/{}/refuse", run.id),
        )
        .header("lease-token", &grant.lease_token)
        .json(&serde_json::json!({"message": "x"}))
        .send()
        .await
        .unwrap();
    assert_eq!(stale.status(), 409);
    let bad = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/worker/runs/{}/refuse", run.id),
        )
        .header("lease-token", &again.lease_token)
        .json(&serde_json::json!({
            "message": "",
            "capacity": {"cores": 0, "memory_bytes": 1, "calibration": {
                "format": "x", "version": "0", "git_commit": "unknown", "cpu_model": "c",
                "logical_cpus": 2, "simd": "generic", "threads": 1,
                "measured_at": "2026-12-18T00:00:00Z", "checkpoint_bytes_per_second": -1.0,
                "points": [],
            }},
        }))
        .send()
        .await
        .unwrap();
    let pointers = refused_pointers(bad).await;
    assert_eq!(
        pointers,
        [
            "/message",
            "/capacity/cores",
            "/capacity/calibration/format",
            "/capacity/calibration/checkpoint_bytes_per_second",
            "/capacity/calibration/points"
        ]
    );
    assert_eq!(s.run(run.id).await.state, RunState::Running);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_heartbeating_its_run_stays_live_and_lists_it() {
    let s = start(WINDOW).await;
    let run = s.submit(case("hb", 8)).await;
    let grant = s.lease("busy", run.memory_bytes.unwrap(), 0).await.unwrap();
    // Heartbeats (every third of the lease) for well over the window: live throughout.
    let started = Instant::now();
    while started.elapsed() < WINDOW * 2 {
        let r = s
            .req(
                reqwest::Method::POST,
                &format!("/v1/worker/runs/{}/heartbeat", run.id),
            )
            .header("lease-token", &grant.lease_token)
            .json(&serde_json::json!({}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let list: WorkerList = s.get("/v1/workers").await;
        assert!(list.workers[0].live, "a heartbeating worker is live");
        assert_eq!(list.workers[0].run_id, Some(run.id));
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

/// The worker protocol's evolution (docs/service.md): a newer worker's fields that this
/// server does not know are ignored in every worker body (a lease request, a heartbeat with
/// its `storage`, progress, started, complete), while a case with an unknown field is still
/// refused with problem+json naming it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_newer_workers_unknown_fields_are_ignored_but_a_cases_are_refused() {
    let s = start(Duration::from_secs(30)).await;
    let run = s.submit(case("newer", 8)).await;
    let r = s
        .req(reqwest::Method::POST, "/v1/worker/lease")
        .json(&serde_json::json!({
            "worker_id": "newer", "host": "h", "wait_ms": 0, "gpus": 1,
            "capacity": {"cores": 2, "memory_bytes": run.memory_bytes.unwrap(), "gpu_memory": 0},
        }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let grant: LeaseGrant = r.json().await.unwrap();
    let write = |what: &str, body: serde_json::Value| {
        s.req(
            reqwest::Method::POST,
            &format!("/v1/worker/runs/{}/{what}", run.id),
        )
        .header("lease-token", &grant.lease_token)
        .json(&body)
        .send()
    };
    let r = write(
        "started",
        serde_json::json!({"resumed_from": null, "skipped": [], "restore_ms": 3}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let r = write(
        "heartbeat",
        serde_json::json!({
            "step": 4, "t": 0.1, "gpu_util": 0.5,
            "storage": {"pending_uploads": 2, "last_error": "507 storage-full",
                        "waiting_ms": 1500, "bytes_pending": 1024},
        }),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let storage = s
        .run(run.id)
        .await
        .storage
        .expect("the storage wait is shown");
    assert_eq!(
        (storage.pending_uploads, storage.last_error.as_str()),
        (2, "507 storage-full")
    );
    let r = write(
        "progress",
        serde_json::json!({"samples": [{
            "t": 0.1, "step": 4, "wall_shear_stress": 1.0, "n1": 0.0,
            "max_divergence": 0.0, "min_eig_b": 1.0, "kinetic_energy": 0.5,
        }], "compressed": false}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let r = write(
        "complete",
        serde_json::json!({
            "outcome": {"outcome": "diverged", "time": 0.1, "step": 4, "field": "u",
                        "cell": [1, 2, 3], "value": null, "residual": 1e3},
            "steps": 4, "wall_seconds": 0.5, "peak_rss": 1,
        }),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let ended = s.run(run.id).await;
    assert_eq!(ended.state, RunState::Failed);
    assert!(
        matches!(
            ended.outcome,
            Some(shearflow_protocol::RunOutcome::Diverged(
                shearflow_protocol::Divergence { step: 4, .. }
            ))
        ),
        "{:?}",
        ended.outcome
    );

    // What a user writes is not the worker protocol: a typo is named.
    let mut typo: serde_json::Value = serde_json::from_str(&case("typo", 8)).unwrap();
    typo["fluid"]["dee"] = serde_json::json!(1.0);
    let r = s
        .req(reqwest::Method::POST, "/v1/runs")
        .json(&typo)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    assert_eq!(
        r.headers()["content-type"],
        shearflow_protocol::PROBLEM_JSON
    );
    let problem: shearflow_protocol::ProblemDetails = r.json().await.unwrap();
    assert!(
        problem
            .problems
            .iter()
            .any(|p| p.pointer == "/fluid/dee" && p.message.contains("unknown field `dee`")),
        "{problem:?}"
    );
}

/// The calibration a worker announces with its lease request (`shearflow bench --calibrate`)
/// is recorded as sent and listed; a request with an unusable one is refused whole, each
/// problem named by its pointer, and records nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_announced_with_a_lease_request_is_listed_and_a_bad_one_refused() {
    let s = start(WINDOW).await;
    let calibration = support::calibration(2);
    let lease = |id: &str, calibration: serde_json::Value| {
        s.req(reqwest::Method::POST, "/v1/worker/lease")
            .json(&serde_json::json!({
                "worker_id": id, "host": "h", "wait_ms": 0,
                "capacity": {"cores": 2, "memory_bytes": 1u64 << 30, "calibration": calibration},
            }))
            .send()
    };
    let r = lease("w-cal", serde_json::to_value(&calibration).unwrap())
        .await
        .unwrap();
    assert_eq!(r.status(), 204, "{}", r.text().await.unwrap());
    let list: WorkerList = s.get("/v1/workers").await;
    let w = list.workers.iter().find(|w| w.id == "w-cal").unwrap();
    let listed = w.capacity.as_ref().and_then(|c| c.calibration.as_ref());
    assert_eq!(listed, Some(&calibration));

    let mut bad = serde_json::to_value(&calibration).unwrap();
    bad["format"] = "shearflow-calibration/0".into();
    bad["checkpoint_bytes_per_second"] = (-1.0).into();
    let r = lease("w-bad", bad).await.unwrap();
    let pointers = refused_pointers(r).await;
    assert_eq!(
        pointers,
        [
            "/capacity/calibration/format",
            "/capacity/calibration/checkpoint_bytes_per_second"
        ]
    );
    let list: WorkerList = s.get("/v1/workers").await;
    assert!(
        list.workers.iter().all(|w| w.id != "w-bad"),
        "nothing recorded"
    );
}
