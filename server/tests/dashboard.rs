//! The dashboard's server side: the page and its files at `/` and `/dashboard/{file}`, with
//! their content types and a CSP that allows only this origin; the run view's `t_end` and
//! `eta_seconds`, which its runs list shows. (The pages themselves are tested in headless
//! Chromium by `.ci/dashboard.sh`.)

use std::time::{Duration, Instant};

use shearflow_protocol::{LeaseGrant, ProblemDetails, RunList, RunView};
use shearflow_server::{Config, Server};

async fn start() -> (String, tempfile::TempDir) {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().to_path_buf(), "127.0.0.1:0".parse().unwrap());
    let server = Server::build(config).await.unwrap();
    let url = server.url();
    tokio::spawn(async move {
        server.run_until(std::future::pending()).await.unwrap();
    });
    (url, data)
}

fn header<'a>(r: &'a reqwest::Response, name: &str) -> &'a str {
    r.headers()
        .get(name)
        .unwrap_or_else(|| panic!("no {name}"))
        .to_str()
        .unwrap()
}

#[tokio::test]
async fn the_dashboard_is_served_from_this_origin_only() {
    let (url, _data) = start().await;
    let http = reqwest::Client::new();
    let r = http.get(format!("{url}/")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(header(&r, "content-type"), "text/html; charset=utf-8");
    let csp = header(&r, "content-security-policy").to_owned();
    assert_eq!(header(&r, "x-content-type-options"), "nosniff");
    let page = r.text().await.unwrap();
    assert!(
        page.contains(r#"<script src="/dashboard/app.js""#),
        "{page}"
    );
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "connect-src 'self'",
        "frame-ancestors 'none'",
    ] {
        assert!(csp.contains(directive), "{csp} lacks {directive}");
    }
    assert!(!csp.contains("unsafe"), "{csp}");
    for (file, content_type, text) in [
        ("app.js", "text/javascript; charset=utf-8", "readEvents"),
        ("app.css", "text/css; charset=utf-8", "table.runs"),
        ("icon.svg", "image/svg+xml", "<svg"),
    ] {
        let r = http
            .get(format!("{url}/dashboard/{file}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{file}");
        assert_eq!(header(&r, "content-type"), content_type, "{file}");
        assert_eq!(header(&r, "content-security-policy"), csp, "{file}");
        assert!(r.text().await.unwrap().contains(text), "{file}");
    }
    let r = http
        .get(format!("{url}/dashboard/..%2Fshearflow.db"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(header(&r, "content-type"), "application/problem+json");
    let problem: ProblemDetails = r.json().await.unwrap();
    assert!(problem.detail.contains("no file"), "{}", problem.detail);
    let r = http.head(format!("{url}/")).send().await.unwrap();
    assert_eq!(r.status(), 200);
}

const CASE: &str = r#"{"name":"eta","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":8},"run":{"t_end":2.0,"sample_every":0.1}}"#;

fn sample(t: f64) -> serde_json::Value {
    serde_json::json!({"t": t, "step": 10, "wall_shear_stress": 1.0, "n1": 0.0,
        "max_divergence": 0.0, "min_eig_b": 1.0})
}

#[tokio::test]
async fn a_running_run_has_an_eta_from_its_rate_so_far() {
    let (url, _data) = start().await;
    let http = reqwest::Client::new();
    let r = http
        .post(format!("{url}/v1/runs"))
        .header("content-type", "application/json")
        .body(CASE)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let queued: RunView = r.json().await.unwrap();
    assert_eq!(queued.t_end, Some(2.0));
    assert_eq!(queued.eta_seconds, None);

    let before_lease = Instant::now();
    let grant: LeaseGrant = http
        .post(format!("{url}/v1/worker/lease"))
        .json(&serde_json::json!({"worker_id": "t", "host": "h", "wait_ms": 5000}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let id = grant.run_id;
    let post = |path: String, body: serde_json::Value| {
        http.post(format!("{url}{path}"))
            .header("lease-token", &grant.lease_token)
            .json(&body)
            .send()
    };
    let get = || async {
        let r = http
            .get(format!("{url}/v1/runs/{id}"))
            .send()
            .await
            .unwrap();
        r.json::<RunView>().await.unwrap()
    };
    // Leased, no sample yet: no rate, no ETA.
    assert_eq!(get().await.eta_seconds, None);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let r = post(
        format!("/v1/worker/runs/{id}/progress"),
        serde_json::json!({"samples": [sample(0.5)]}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let running = get().await;
    let elapsed = before_lease.elapsed().as_secs_f64();
    // 0.5 of 2.0 done in the wall time since the lease (at least the 100 ms slept, at most
    // `elapsed`): 1.5 more take three times as long.
    let eta = running.eta_seconds.expect("an ETA while running");
    assert!(
        (3.0 * 0.099..=3.0 * elapsed + 0.01).contains(&eta),
        "eta {eta} s after {elapsed} s"
    );
    let list: RunList = http
        .get(format!("{url}/v1/runs"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(list.runs[0].t_end, Some(2.0));
    assert!(list.runs[0].eta_seconds.is_some());

    let r = post(
        format!("/v1/worker/runs/{id}/fail"),
        serde_json::json!({"reason": "worker_error", "message": "the test ends it"}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let done = get().await;
    assert_eq!(done.state, shearflow_protocol::RunState::Failed);
    assert_eq!(done.eta_seconds, None);
    assert_eq!(done.t_end, Some(2.0));
}
