//! Two servers on one PostgreSQL database (issue 18 §4), both in this process on port 0 with
//! one shared artifact folder, the workers played by the test over HTTP: they share one queue
//! (no run is leased twice, whichever server the lease requests go to), fencing holds across
//! them (a lease reaped by one is stale on both; the new lease is honoured by both), a lease
//! long-poll on one server is woken by a submission on the other (`NOTIFY`), and an event
//! stream on either server sees every event of a run whose worker writes to the other.
//! Skipped without `SHEARFLOW_TEST_POSTGRES` outside CI (`support/mod.rs`).

mod support;

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use shearflow_protocol::{LeaseGrant, RunState, RunView};
use shearflow_server::{Config, Server};

/// A small Newtonian case (never run: the workers are the test).
fn case(name: &str) -> String {
    format!(
        r#"{{"name":"{name}","domain":{{"lx":0.5,"ly":1.0,"lz":0.5}},"flow":{{"re":0.5}},
        "fluid":{{"model":"newtonian"}},"numerics":{{"cells":8}},
        "run":{{"t_end":0.2,"sample_every":0.1}}}}"#
    )
}

struct Running {
    url: String,
    http: reqwest::Client,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Running {
    fn drop(&mut self) {
        self.task.abort();
    }
}

async fn start(data: &std::path::Path, database: &str, lease_ttl: Duration) -> Running {
    let mut config =
        Config::new(data.to_path_buf(), "127.0.0.1:0".parse().unwrap()).with_lease_ttl(lease_ttl);
    config.database = Some(database.to_owned());
    let server = Server::build(config).await.unwrap();
    let url = server.url();
    let task = tokio::spawn(async move {
        server.run_until(std::future::pending()).await.unwrap();
    });
    Running {
        url,
        http: reqwest::Client::new(),
        task,
    }
}

impl Running {
    fn req(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        self.http.request(method, format!("{}{path}", self.url))
    }

    async fn submit(&self, name: &str) -> RunView {
        let r = self
            .req(reqwest::Method::POST, "/v1/runs")
            .header("content-type", "application/json")
            .body(case(name))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
        r.json().await.unwrap()
    }

    async fn run(&self, id: i64) -> RunView {
        let r = self
            .req(reqwest::Method::GET, &format!("/v1/runs/{id}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        r.json().await.unwrap()
    }

    async fn lease(&self, worker: &str, wait_ms: u64) -> Option<LeaseGrant> {
        let r = self
            .req(reqwest::Method::POST, "/v1/worker/lease")
            .json(&serde_json::json!({"worker_id": worker, "host": "h", "wait_ms": wait_ms}))
            .send()
            .await
            .unwrap();
        match r.status().as_u16() {
            200 => Some(r.json().await.unwrap()),
            204 => None,
            s => panic!("lease answered {s}: {}", r.text().await.unwrap()),
        }
    }

    /// A worker write under `token`: its status.
    async fn worker_post(&self, id: i64, what: &str, token: &str, body: serde_json::Value) -> u16 {
        self.req(
            reqwest::Method::POST,
            &format!("/v1/worker/runs/{id}/{what}"),
        )
        .header("lease-token", token)
        .json(&body)
        .send()
        .await
        .unwrap()
        .status()
        .as_u16()
    }
}

fn samples(from: u64, n: u64) -> serde_json::Value {
    let samples: Vec<_> = (from..from + n)
        .map(|step| {
            serde_json::json!({"t": step as f64 * 0.01, "step": step, "wall_shear_stress": 1.0,
                "n1": 0.0, "max_divergence": 0.0, "min_eig_b": 1.0})
        })
        .collect();
    serde_json::json!({ "samples": samples })
}

/// The ids of the events of run `id`'s stream on `server` until `until` ids were seen (or the
/// deadline), each with the time it arrived.
async fn follow(url: &str, id: i64, until: usize, deadline: Duration) -> Vec<(i64, Instant)> {
    let r = reqwest::Client::new()
        .get(format!("{url}/v1/runs/{id}/events"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut body = r.bytes_stream();
    let mut text = String::new();
    let mut seen = Vec::new();
    let read = async {
        while let Some(chunk) = body.next().await {
            text.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
            while let Some(end) = text.find("\n\n") {
                let message: String = text.drain(..end + 2).collect();
                if let Some(id) = message
                    .lines()
                    .find_map(|l| l.strip_prefix("id:"))
                    .and_then(|v| v.trim().parse::<i64>().ok())
                {
                    seen.push((id, Instant::now()));
                }
            }
            if seen.len() >= until {
                break;
            }
        }
    };
    let _ = tokio::time::timeout(deadline, read).await;
    seen
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_servers_share_one_queue_fence_across_and_stream_each_others_events() {
    let Some(pg) = support::postgres_url("postgres::two_servers") else {
        return;
    };
    let (database, name) = support::fresh_database(&pg).await;
    let data = tempfile::tempdir().unwrap();
    let ttl = Duration::from_secs(3);
    let a = start(data.path(), &database, ttl).await;
    let b = start(data.path(), &database, ttl).await;
    let servers = [&a, &b];

    // 1. One queue: 16 runs submitted alternately to A and B, drained by 8 workers whose
    //    lease requests alternate between the servers: each run leased once.
    let mut ids = BTreeSet::new();
    for i in 0..16 {
        ids.insert(servers[i % 2].submit(&format!("q{i}")).await.id);
    }
    let mut workers = Vec::new();
    for w in 0..8usize {
        let (a_url, b_url) = (a.url.clone(), b.url.clone());
        workers.push(tokio::spawn(async move {
            let http = reqwest::Client::new();
            let mut got = Vec::new();
            for k in 0.. {
                let url = if (w + k) % 2 == 0 { &a_url } else { &b_url };
                let r = http
                    .post(format!("{url}/v1/worker/lease"))
                    .json(&serde_json::json!({"worker_id": format!("w{w}"), "host": "h", "wait_ms": 0}))
                    .send()
                    .await
                    .unwrap();
                match r.status().as_u16() {
                    200 => got.push(r.json::<LeaseGrant>().await.unwrap()),
                    204 => break,
                    s => panic!("lease answered {s}"),
                }
            }
            got
        }));
    }
    let mut grants = Vec::new();
    for w in workers {
        grants.extend(w.await.unwrap());
    }
    let leased: Vec<i64> = grants.iter().map(|g| g.run_id).collect();
    let unique: BTreeSet<i64> = leased.iter().copied().collect();
    assert_eq!(leased.len(), 16, "16 leases: {leased:?}");
    assert_eq!(unique, ids, "each run leased once");
    // Each server reports every run as running, with one attempt.
    for id in &ids {
        for s in servers {
            let view = s.run(*id).await;
            assert_eq!(view.state, RunState::Running, "run {id}");
            assert_eq!(view.attempts.len(), 1, "run {id}");
        }
    }
    // End them all (a worker error, through either server) so the queue is empty again.
    for (i, g) in grants.iter().enumerate() {
        let status = servers[i % 2]
            .worker_post(
                g.run_id,
                "fail",
                &g.lease_token,
                serde_json::json!({"reason": "worker_error", "message": "test"}),
            )
            .await;
        assert_eq!(status, 200);
    }

    // 2. A long poll on B is woken by a submission on A (NOTIFY), well before its wait ends.
    let poll = {
        let b_url = b.url.clone();
        tokio::spawn(async move {
            let started = Instant::now();
            let r = reqwest::Client::new()
                .post(format!("{b_url}/v1/worker/lease"))
                .json(&serde_json::json!({"worker_id": "poller", "host": "h", "wait_ms": 20_000}))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200, "a grant, not the end of the wait");
            (r.json::<LeaseGrant>().await.unwrap(), started.elapsed())
        })
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let submitted = a.submit("woken").await;
    let (grant, waited) = poll.await.unwrap();
    assert_eq!(grant.run_id, submitted.id);
    assert!(
        waited < Duration::from_secs(10),
        "the long poll on B was woken by A's submission after {waited:?} (its wait: 20 s)"
    );
    eprintln!("long poll on B woken {waited:?} after it began (A submitted at ~0.5 s)");

    // 3. Events written through A reach a follower on B, and the other way round, in order.
    let id = grant.run_id;
    let follower_b = {
        let url = b.url.clone();
        tokio::spawn(async move { follow(&url, id, 2 + 12, Duration::from_secs(30)).await })
    };
    let follower_a = {
        let url = a.url.clone();
        tokio::spawn(async move { follow(&url, id, 2 + 12, Duration::from_secs(30)).await })
    };
    // Let both streams replay the log so far (submitted, leased) and wait for more.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut posted = Vec::new();
    for k in 0..6u64 {
        let (via, from) = if k % 2 == 0 { (&a, k * 2) } else { (&b, k * 2) };
        // A heartbeat (which appends nothing) keeps the lease.
        assert_eq!(
            via.worker_post(id, "heartbeat", &grant.lease_token, serde_json::json!({}))
                .await,
            200
        );
        assert_eq!(
            via.worker_post(id, "progress", &grant.lease_token, samples(from, 2))
                .await,
            200
        );
        posted.push(Instant::now());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for (who, follower) in [("B", follower_b), ("A", follower_a)] {
        let seen = follower.await.unwrap();
        let seqs: Vec<i64> = seen.iter().map(|(s, _)| *s).collect();
        assert_eq!(
            seqs,
            (1..=14).collect::<Vec<_>>(),
            "the follower on {who} sees every event once, in order"
        );
        // The latest progress batch reached it within (noisy, loaded machine) seconds.
        let late = seen[13].1.saturating_duration_since(posted[5]);
        eprintln!("follower on {who}: last event {late:?} after its write");
    }

    // 4. Fencing across the servers: the poller's lease expires and is reaped (by either
    //    server's reaper); a new lease goes to another worker through B. The old token is
    //    refused by both; the new one is honoured by both.
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if a.run(id).await.state == RunState::Queued {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the lease of run {id} was reaped"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let renewed = b.lease("second", 0).await.expect("the requeued run");
    assert_eq!((renewed.run_id, renewed.attempt), (id, 2));
    for s in servers {
        for what in ["heartbeat", "progress", "release"] {
            let body = if what == "progress" {
                samples(100, 1)
            } else {
                serde_json::json!({})
            };
            assert_eq!(
                s.worker_post(id, what, &grant.lease_token, body).await,
                409,
                "{what} of the reaped lease on {}",
                s.url
            );
        }
        assert_eq!(
            s.worker_post(id, "heartbeat", &renewed.lease_token, serde_json::json!({}))
                .await,
            200
        );
    }
    let view = b.run(id).await;
    assert_eq!(view.state, RunState::Running);
    assert_eq!(view.attempts.len(), 2);
    assert_eq!(view.attempts[0].exit.as_deref(), Some("lease_expired"));

    drop((a, b));
    support::drop_database(&pg, &name).await;
}
