//! Parameter sweeps over HTTP against a server in this process (port 0, a real SQLite file in
//! a temp dir): expansion, refusals, idempotency, whole-sweep actions and the summary. The
//! worker is played by the test, so the samples behind the summary's numbers are known
//! exactly; `tests/tests/sweeps.rs` runs a sweep with the real worker and solver.

use serde_json::{Value, json};
use shearflow_protocol::{
    LeaseGrant, ProblemDetails, RunList, RunState, RunView, SweepAction, SweepList, SweepView,
};
use shearflow_server::{Config, Server};

/// A fluid-only case on an 8-cell grid.
fn base() -> Value {
    json!({"name": "swept", "domain": {"lx": 0.5, "ly": 1.0, "lz": 0.5}, "flow": {"re": 0.5},
        "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091},
        "numerics": {"cells": 8}, "run": {"t_end": 1.0, "sample_every": 0.25}})
}

fn blake3_of(data: &[u8]) -> String {
    format!("blake3:{}", blake3::hash(data).to_hex())
}

struct Running {
    url: String,
    http: reqwest::Client,
    _data: tempfile::TempDir,
    _task: tokio::task::JoinHandle<()>,
}

async fn start() -> Running {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().to_path_buf(), "127.0.0.1:0".parse().unwrap());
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

    /// Posts a sweep (`Value` or text: `json!` sorts an object's keys, text keeps its order).
    async fn post_sweep(&self, body: &impl ToString, key: Option<&str>) -> reqwest::Response {
        let mut r = self
            .req(reqwest::Method::POST, "/v1/sweeps")
            .header("content-type", "application/json")
            .body(body.to_string());
        if let Some(key) = key {
            r = r.header("idempotency-key", key);
        }
        r.send().await.unwrap()
    }

    /// Submits a sweep that must be accepted: checks 202 and the Location.
    async fn sweep(&self, body: &impl ToString) -> SweepView {
        let r = self.post_sweep(body, None).await;
        assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
        let location = r.headers()["location"].to_str().unwrap().to_string();
        let view: SweepView = r.json().await.unwrap();
        assert_eq!(location, format!("/v1/sweeps/{}", view.id));
        view
    }

    /// Submits a sweep that must be refused: checks the 422 problem+json answer.
    async fn refused(&self, body: &Value) -> ProblemDetails {
        let r = self.post_sweep(body, None).await;
        assert_eq!(r.status(), 422);
        assert_eq!(r.headers()["content-type"], "application/problem+json");
        r.json().await.unwrap()
    }

    async fn get<T: serde::de::DeserializeOwned>(&self, path: &str) -> T {
        let r = self.req(reqwest::Method::GET, path).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        r.json().await.unwrap()
    }

    async fn act(&self, id: i64, what: &str) -> SweepAction {
        let r = self
            .req(reqwest::Method::POST, &format!("/v1/sweeps/{id}/{what}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202, "{what}");
        r.json().await.unwrap()
    }

    async fn summary(&self, id: i64) -> String {
        let r = self
            .req(
                reqwest::Method::GET,
                &format!("/v1/sweeps/{id}/summary.csv"),
            )
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["content-type"], "text/csv");
        r.text().await.unwrap()
    }

    async fn lease(&self) -> LeaseGrant {
        let r = self
            .req(reqwest::Method::POST, "/v1/worker/lease")
            .json(&json!({"worker_id": "t", "host": "h", "wait_ms": 5000}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        r.json().await.unwrap()
    }

    async fn worker_post(&self, g: &LeaseGrant, what: &str, body: Value) -> reqwest::Response {
        self.req(
            reqwest::Method::POST,
            &format!("/v1/worker/runs/{}/{what}", g.run_id),
        )
        .header("lease-token", &g.lease_token)
        .json(&body)
        .send()
        .await
        .unwrap()
    }

    async fn put(&self, g: &LeaseGrant, path: &str, data: &[u8]) {
        let r = self
            .req(
                reqwest::Method::PUT,
                &format!("/v1/worker/runs/{}/{path}", g.run_id),
            )
            .header("lease-token", &g.lease_token)
            .header("content-blake3", blake3_of(data))
            .body(data.to_vec())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    }

    /// Plays the worker to a successful end, reporting `samples`.
    async fn succeed(&self, g: &LeaseGrant, samples: Value) {
        let r = self
            .worker_post(g, "progress", json!({ "samples": samples }))
            .await;
        assert_eq!(r.status(), 200);
        self.put(g, "artifacts/series.csv", b"t\n").await;
        self.put(g, "artifacts/provenance.json", b"{}").await;
        let done = json!({"outcome": {"outcome": "completed"}, "steps": 50, "wall_seconds": 0.1});
        assert_eq!(self.worker_post(g, "complete", done).await.status(), 200);
    }

    async fn fail(&self, g: &LeaseGrant) {
        let fail = json!({"reason": "worker_error", "message": "the test fails it"});
        assert_eq!(self.worker_post(g, "fail", fail).await.status(), 200);
    }

    async fn run(&self, id: i64) -> RunView {
        self.get(&format!("/v1/runs/{id}")).await
    }
}

fn sample(t: f64, pz: f64, yp: f64, tau: f64, n1: f64) -> Value {
    json!({"t": t, "step": (t * 50.0) as u64, "wall_shear_stress": tau, "n1": n1,
        "max_divergence": 1e-12, "min_eig_b": 1.0, "mean_abs_yp": yp, "mean_abs_pz": pz})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grid_takes_the_product_and_zip_goes_in_lockstep() {
    let s = start().await;
    // Written out of alphabetical order: the order of the document is the order of the axes.
    let body = format!(
        r#"{{"base": {}, "name": "product",
            "grid": {{"/numerics/cells": [8, 10], "/fluid/de": [0.5, 1.0, 1.5]}},
            "zip": {{"/run/t_end": [1.0, 2.0], "/run/sample_every": [0.1, 0.2]}}}}"#,
        base()
    );
    let sweep = s.sweep(&body).await;
    assert_eq!(sweep.member_count, 12);
    assert_eq!(sweep.counts.queued, 12);
    assert_eq!(
        sweep.parameters,
        [
            "/numerics/cells",
            "/fluid/de",
            "/run/t_end",
            "/run/sample_every"
        ]
    );
    let members = sweep.members.clone().unwrap();
    assert_eq!(members.len(), 12);
    // The first grid pointer varies slowest, the zip fastest, its lists in lockstep.
    let mut expected = Vec::new();
    for cells in [8, 10] {
        for de in [0.5, 1.0, 1.5] {
            for (t_end, every) in [(1.0, 0.1), (2.0, 0.2)] {
                expected.push((de, cells, t_end, every));
            }
        }
    }
    for (m, (de, cells, t_end, every)) in members.iter().zip(&expected) {
        assert_eq!(m.params["/fluid/de"], *de, "{m:?}");
        assert_eq!(m.params["/numerics/cells"], *cells, "{m:?}");
        assert_eq!(m.params["/run/t_end"], *t_end, "{m:?}");
        assert_eq!(m.params["/run/sample_every"], *every, "{m:?}");
        assert_eq!(m.state, RunState::Queued);
        // Each member is an ordinary run that names its sweep and values.
        let run = s.run(m.run_id).await;
        let carried = run.sweep.expect("a member names its sweep");
        assert_eq!((carried.id, carried.index), (sweep.id, m.index));
        assert_eq!(carried.params, m.params);
        let provenance: Value = s.get(&format!("/v1/runs/{}/provenance", m.run_id)).await;
        let case = &provenance["case"];
        assert_eq!(case["fluid"]["de"], *de, "{case}");
        assert_eq!(case["cells"], *cells, "{case}");
        assert_eq!(case["t_end"], *t_end, "{case}");
    }
    let got: SweepView = s.get(&format!("/v1/sweeps/{}", sweep.id)).await;
    assert_eq!(got, sweep);
    let list: SweepList = s.get("/v1/sweeps").await;
    assert_eq!(list.sweeps.len(), 1);
    assert_eq!(list.sweeps[0].member_count, 12);
    assert_eq!(list.sweeps[0].name.as_deref(), Some("product"));
    assert!(list.sweeps[0].members.is_none());
    // A run submitted on its own names no sweep.
    let r = s
        .req(reqwest::Method::POST, "/v1/runs")
        .header("content-type", "application/json")
        .body(base().to_string())
        .send()
        .await
        .unwrap();
    let alone: RunView = r.json().await.unwrap();
    assert!(alone.sweep.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_sweep_is_refused_whole_with_every_problem_listed() {
    let s = start().await;
    let p = s
        .refused(&json!({
            "base": base(),
            "grid": {"/fluid/dee": [1.0], "/fluid/de": [0.5, -1.0, 2000.0]},
            "zip": {"/run/t_end": [1.0, 2.0], "/numerics/cells": [8]},
            "seeds": [1, 2],
        }))
        .await;
    let pointers: Vec<&str> = p.problems.iter().map(|x| x.pointer.as_str()).collect();
    assert_eq!(
        pointers,
        [
            "/grid/~1fluid~1dee",
            "/zip",
            "/seeds",
            "/base/fluid/de",
            "/base/fluid/de"
        ],
        "{p:#?}"
    );
    assert_eq!(p.kind, "/problems/invalid-sweep");
    assert!(
        p.problems[0].message.contains("unknown field `dee`"),
        "{p:#?}"
    );
    assert!(
        p.problems[1]
            .message
            .contains("/numerics/cells has 1, /run/t_end has 2")
    );
    assert!(p.problems[2].message.contains("random_particles"), "{p:#?}");
    // Each refused member is named, with its values and the reason.
    assert!(
        p.problems[3]
            .message
            .starts_with("member 1 (/fluid/de = -1.0): de must satisfy"),
        "{p:#?}"
    );
    assert!(
        p.problems[4]
            .message
            .starts_with("member 2 (/fluid/de = 2000.0)")
    );

    // More than 10 000 members: refused before any member is built.
    let many: Vec<f64> = (0..101).map(|i| 0.01 * i as f64).collect();
    let cells: Vec<u32> = (0..100).map(|i| 8 + 2 * i).collect();
    let p = s
        .refused(&json!({"base": base(), "grid": {"/fluid/de": many, "/numerics/cells": cells}}))
        .await;
    assert_eq!(p.problems.len(), 1, "{p:#?}");
    assert_eq!(p.problems[0].pointer, "");
    assert!(
        p.problems[0]
            .message
            .contains("10100 members; at most 10000"),
        "{p:#?}"
    );
    // Members whose cases would store too much together.
    let mut big = base();
    big["name"] = Value::from("x".repeat(7000));
    let de: Vec<f64> = (0..10_000).map(|i| 1e-4 * i as f64).collect();
    let p = s
        .refused(&json!({"base": big, "grid": {"/fluid/de": de}}))
        .await;
    assert_eq!(p.problems.len(), 1, "{p:#?}");
    assert!(
        p.problems[0]
            .message
            .contains("at most 67108864 are allowed"),
        "{p:#?}"
    );
    // A pointer into a particle the base does not have, an empty list, a window past t_end.
    let p = s
        .refused(
            &json!({"base": base(), "grid": {"/particles/0/a": [0.2], "/fluid/alpha": []},
            "window": {"t_from": 5.0}}),
        )
        .await;
    let pointers: Vec<&str> = p.problems.iter().map(|x| x.pointer.as_str()).collect();
    assert_eq!(
        pointers,
        ["/grid/~1fluid~1alpha", "/grid/~1particles~10~1a"],
        "{p:#?}"
    );
    let p = s
        .refused(&json!({"base": base(), "grid": {"/run/t_end": [1.0, 10.0]},
            "window": {"t_from": 5.0}}))
        .await;
    assert_eq!(p.problems.len(), 1, "{p:#?}");
    assert_eq!(p.problems[0].pointer, "/window/t_from");
    assert!(
        p.problems[0]
            .message
            .starts_with("member 0 (/run/t_end = 1.0)")
    );

    // Nothing of any of them was stored.
    let list: SweepList = s.get("/v1/sweeps").await;
    assert!(list.sweeps.is_empty());
    let runs: RunList = s.get("/v1/runs").await;
    assert!(runs.runs.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idempotency_key_gives_the_same_sweep_back() {
    let s = start().await;
    let body = json!({"base": base(), "grid": {"/fluid/de": [0.5, 1.0]}});
    let first = s.post_sweep(&body, Some("k-1")).await;
    assert_eq!(first.status(), 202);
    let first: SweepView = first.json().await.unwrap();
    let again = s.post_sweep(&body, Some("k-1")).await;
    assert_eq!(again.status(), 202);
    assert_eq!(
        again.headers()["location"],
        format!("/v1/sweeps/{}", first.id).as_str()
    );
    let again: SweepView = again.json().await.unwrap();
    assert_eq!(again, first);
    let runs: RunList = s.get("/v1/runs").await;
    assert_eq!(runs.runs.len(), 2, "the replay queued no more runs");
    let other = json!({"base": base(), "grid": {"/fluid/de": [0.5, 1.5]}});
    let r = s.post_sweep(&other, Some("k-1")).await;
    assert_eq!(r.status(), 422);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/idempotency-key-reused");
    // Another key is another sweep.
    let r = s.post_sweep(&body, Some("k-2")).await;
    let second: SweepView = r.json().await.unwrap();
    assert_ne!(second.id, first.id);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn summary_has_a_row_per_member_and_a_failure_stops_no_other() {
    let s = start().await;
    let body = json!({"base": base(), "grid": {"/fluid/de": [0.5, 1.0, 2.0]},
        "window": {"t_from": 0.5}});
    let sweep = s.sweep(&body).await;
    let members = sweep.members.unwrap();
    // Member 0 fails; members 1 and 2 are leased and run after it.
    let g0 = s.lease().await;
    assert_eq!(g0.run_id, members[0].run_id);
    assert!(
        matches!(g0.case.fluid, shearflow_api::ResolvedFluid::Giesekus { de, .. } if de == 0.5),
        "{:?}",
        g0.case.fluid
    );
    s.fail(&g0).await;
    let g1 = s.lease().await;
    assert_eq!(g1.run_id, members[1].run_id);
    let samples = json!([
        sample(0.0, 0.1, 0.0, 1.0, 0.0),
        sample(0.25, 0.2, 0.1, 1.1, 0.1),
        sample(0.5, 0.4, 0.2, 1.2, 0.2),
        sample(0.75, 0.6, 0.3, 1.4, 0.4),
        sample(1.0, 0.7, 0.25, 1.5, 0.5),
    ]);
    s.succeed(&g1, samples).await;
    let g2 = s.lease().await;
    assert_eq!(g2.run_id, members[2].run_id);
    let got: SweepView = s.get(&format!("/v1/sweeps/{}", sweep.id)).await;
    assert_eq!(
        (got.counts.failed, got.counts.succeeded, got.counts.running),
        (1, 1, 1)
    );

    let csv = s.summary(sweep.id).await;
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(
        rows[0],
        [
            "member",
            "run_id",
            "/fluid/de",
            "state",
            "attempts",
            "wall_seconds",
            "t_final",
            "window_t_from",
            "window_samples",
            "final_mean_abs_pz",
            "avg_mean_abs_pz",
            "final_mean_abs_yp",
            "avg_mean_abs_yp",
            "final_wall_shear_stress",
            "avg_wall_shear_stress",
            "final_n1",
            "avg_n1",
            "outcome"
        ]
    );
    assert_eq!(rows.len(), 4, "{csv}");
    let col = |name: &str| rows[0].iter().position(|c| *c == name).unwrap();
    let failed = &rows[1];
    assert_eq!(failed[col("member")], "0");
    assert_eq!(failed[col("run_id")], members[0].run_id.to_string());
    assert_eq!(failed[col("/fluid/de")], "0.5");
    assert_eq!(failed[col("state")], "failed");
    assert_eq!(failed[col("outcome")], "worker_error");
    assert_eq!(failed[col("t_final")], "", "no sample");
    let done = &rows[2];
    assert_eq!(done[col("/fluid/de")], "1.0");
    assert_eq!(done[col("state")], "succeeded");
    assert_eq!(done[col("outcome")], "completed");
    assert_eq!(done[col("attempts")], "1");
    assert!(done[col("wall_seconds")].parse::<f64>().unwrap() >= 0.0);
    let num = |name: &str| done[col(name)].parse::<f64>().unwrap();
    assert_eq!(num("t_final"), 1.0);
    assert_eq!(num("window_t_from"), 0.5);
    assert_eq!(num("window_samples"), 3.0);
    assert_eq!(num("final_mean_abs_pz"), 0.7);
    assert_eq!(num("final_mean_abs_yp"), 0.25);
    assert_eq!(num("final_wall_shear_stress"), 1.5);
    assert_eq!(num("final_n1"), 0.5);
    // Trapezoids over t = 0.5, 0.75, 1.0 (the window), divided by its length 0.5.
    let close = |got: f64, want: f64| assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    close(num("avg_mean_abs_pz"), (0.5 * 0.25 + 0.65 * 0.25) / 0.5);
    close(num("avg_mean_abs_yp"), (0.25 * 0.25 + 0.275 * 0.25) / 0.5);
    close(
        num("avg_wall_shear_stress"),
        (1.3 * 0.25 + 1.45 * 0.25) / 0.5,
    );
    close(num("avg_n1"), (0.3 * 0.25 + 0.45 * 0.25) / 0.5);
    let running = &rows[3];
    assert_eq!(running[col("state")], "running");
    assert_eq!(running[col("outcome")], "");
}

fn checkpoint_bytes(step: u64) -> Vec<u8> {
    let mut data = format!("SHFLCKPT test checkpoint of step {step}\n").into_bytes();
    data.resize(4096 + step as usize, b'x');
    data
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_resume_and_retry_failed_act_on_the_whole_sweep() {
    let s = start().await;
    let body = json!({"base": base(), "grid": {"/fluid/de": [0.5, 1.0, 1.5, 2.0]}});
    let sweep = s.sweep(&body).await;
    let ids: Vec<i64> = sweep.members.unwrap().iter().map(|m| m.run_id).collect();
    // Member 0 runs and writes a checkpoint, member 1 fails, member 2 succeeds, member 3 waits.
    let g0 = s.lease().await;
    s.put(
        &g0,
        "checkpoints/ckpt-000000000010.sfck?step=10&t=0.2",
        &checkpoint_bytes(10),
    )
    .await;
    let g1 = s.lease().await;
    s.fail(&g1).await;
    let g2 = s.lease().await;
    s.succeed(&g2, json!([sample(1.0, 0.5, 0.1, 1.0, 0.1)]))
        .await;

    let cancelled = s.act(sweep.id, "cancel").await;
    assert_eq!(cancelled.runs, [ids[0], ids[3]]);
    assert!(s.run(ids[0]).await.cancel_requested);
    assert_eq!(s.run(ids[3]).await.state, RunState::Cancelled);
    assert_eq!(s.run(ids[1]).await.state, RunState::Failed);
    assert_eq!(s.run(ids[2]).await.state, RunState::Succeeded);
    // Repeating it changes nothing more.
    assert!(s.act(sweep.id, "cancel").await.runs.is_empty());
    // The worker of member 0 stops on the request.
    let stop = json!({"outcome": {"outcome": "interrupted"}, "steps": 10, "wall_seconds": 0.1});
    assert_eq!(s.worker_post(&g0, "complete", stop).await.status(), 200);
    let c = s.act(sweep.id, "resume").await;
    assert_eq!(
        c.runs,
        [ids[0], ids[3]],
        "resume takes the cancelled members"
    );
    assert_eq!(
        (
            c.sweep.counts.queued,
            c.sweep.counts.failed,
            c.sweep.counts.succeeded
        ),
        (2, 1, 1)
    );
    let r = s.act(sweep.id, "retry-failed").await;
    assert_eq!(r.runs, [ids[1]]);
    assert_eq!(r.sweep.counts.queued, 3);
    assert!(s.act(sweep.id, "retry-failed").await.runs.is_empty());
    assert!(s.act(sweep.id, "resume").await.runs.is_empty());
    // Member 0 continues from its checkpoint; the others, without one, start again.
    let again = s.lease().await;
    assert_eq!(again.run_id, ids[0]);
    assert_eq!(again.attempt, 2);
    assert_eq!(again.checkpoints.len(), 1);
    let next = s.lease().await;
    assert_eq!(next.run_id, ids[1]);
    assert!(next.checkpoints.is_empty());
    assert_eq!(
        s.run(ids[2]).await.attempt,
        1,
        "the succeeded member is left alone"
    );
    // A sweep that does not exist, or another id form, is not found.
    for path in ["/v1/sweeps/99/cancel", "/v1/sweeps/01/resume"] {
        let r = s.req(reqwest::Method::POST, path).send().await.unwrap();
        assert_eq!(r.status(), 404, "{path}");
    }
}
