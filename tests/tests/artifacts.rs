//! The artifact store, checkpoints, resume, provenance, the SSE stream's keep-alive and end,
//! canonical run ids, the Host and Origin checks and /metrics, over HTTP
//! against a server in this process (port 0, a real SQLite file in a temp dir). The worker is
//! played by the test, so every case (a corrupt blob, a full disk) is reached exactly; the
//! end-to-end runs with the real worker are in `checkpoints.rs` beside this file.

use std::io::Read;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use shearflow_protocol::{
    ArtifactKind, LeaseGrant, LogEvent, ProblemDetails, RunState, RunView, SseMessage, SseParser,
};
use shearflow_server::{Config, Server};
use shearflow_tests::{TestApp, blake3_of};

fn case() -> String {
    r#"{"name":"ckpt","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
        "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
        "numerics":{"cells":8},"run":{"t_end":1.0,"sample_every":0.1}}"#
        .to_string()
}

/// A server in this process (the harness's [`TestApp::in_process`]).
async fn start(configure: impl FnOnce(&mut Config)) -> TestApp {
    TestApp::in_process(configure).await
}

/// What these tests do beyond the harness: play the worker, read the raw log and streams.
trait Played {
    async fn lease(&self) -> LeaseGrant;

    async fn put(&self, path: &str, token: &str, data: &[u8], hash: &str) -> reqwest::Response;

    async fn checkpoint(&self, g: &LeaseGrant, step: u64, data: &[u8]) -> reqwest::Response;

    async fn post(&self, path: &str, token: &str, body: serde_json::Value) -> reqwest::Response;

    async fn get_bytes(&self, path: &str) -> (u16, reqwest::header::HeaderMap, Vec<u8>);

    /// Every event of the run's log so far (a replay that stops when nothing new comes).
    async fn raw_log(&self, id: i64) -> Vec<(String, String)>;

    /// Every event of run `id` after `last` (all without it) up to the end of the stream,
    /// which must end within `DEADLINE`.
    async fn stream_to_end(&self, id: i64, last: Option<i64>) -> Vec<SseMessage>;

    /// `POST /v1/runs` with a body that is not JSON, with extra headers: 400 if the request
    /// got past the Host and Origin checks, 403 if not; nothing is stored either way.
    async fn post_with(&self, headers: &[(&str, &str)]) -> (u16, ProblemDetails);
}

impl Played for TestApp {
    async fn lease(&self) -> LeaseGrant {
        let r = self
            .req(reqwest::Method::POST, "/v1/worker/lease")
            .json(&serde_json::json!({"worker_id": "t", "host": "h", "wait_ms": 5000}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        r.json().await.unwrap()
    }

    async fn put(&self, path: &str, token: &str, data: &[u8], hash: &str) -> reqwest::Response {
        self.req(reqwest::Method::PUT, path)
            .header("lease-token", token)
            .header("content-blake3", hash)
            .body(data.to_vec())
            .send()
            .await
            .unwrap()
    }

    async fn checkpoint(&self, g: &LeaseGrant, step: u64, data: &[u8]) -> reqwest::Response {
        let path = format!(
            "/v1/worker/runs/{}/checkpoints/ckpt-{step:012}.sfck?step={step}&t={}",
            g.run_id,
            step as f64 * 0.01
        );
        self.put(&path, &g.lease_token, data, &blake3_of(data))
            .await
    }

    async fn post(&self, path: &str, token: &str, body: serde_json::Value) -> reqwest::Response {
        self.req(reqwest::Method::POST, path)
            .header("lease-token", token)
            .json(&body)
            .send()
            .await
            .unwrap()
    }

    async fn get_bytes(&self, path: &str) -> (u16, reqwest::header::HeaderMap, Vec<u8>) {
        let r = self.req(reqwest::Method::GET, path).send().await.unwrap();
        let status = r.status().as_u16();
        let headers = r.headers().clone();
        (status, headers, r.bytes().await.unwrap().to_vec())
    }

    /// Every event of the run's log so far (a replay that stops when nothing new comes).
    async fn raw_log(&self, id: i64) -> Vec<(String, String)> {
        let r = self
            .req(reqwest::Method::GET, &format!("/v1/runs/{id}/events"))
            .send()
            .await
            .unwrap();
        let mut body = r.bytes_stream();
        let mut parser = SseParser::default();
        let mut out = Vec::new();
        while let Ok(Some(Ok(chunk))) =
            tokio::time::timeout(Duration::from_millis(300), body.next()).await
        {
            for m in parser.feed(&chunk) {
                LogEvent::from_parts(&m.event, &m.data).expect("every logged event parses");
                out.push((m.event, m.data));
            }
        }
        out
    }

    /// Every event of run `id` after `last` (all without it) up to the end of the stream,
    /// which must end within `DEADLINE`.
    async fn stream_to_end(&self, id: i64, last: Option<i64>) -> Vec<SseMessage> {
        let mut req = self.req(reqwest::Method::GET, &format!("/v1/runs/{id}/events"));
        if let Some(last) = last {
            req = req.header("last-event-id", last.to_string());
        }
        let r = req.send().await.unwrap();
        assert_eq!(r.status(), 200);
        let mut body = r.bytes_stream();
        let mut parser = SseParser::default();
        let mut out = Vec::new();
        let read = async {
            while let Some(chunk) = body.next().await {
                out.extend(parser.feed(&chunk.unwrap()));
            }
        };
        tokio::time::timeout(DEADLINE, read)
            .await
            .unwrap_or_else(|_| {
                panic!(
                    "the stream after {last:?} did not end ({} keep-alives)",
                    parser.comments
                )
            });
        out
    }

    /// `POST /v1/runs` with a body that is not JSON, with extra headers: 400 if the request
    /// got past the Host and Origin checks, 403 if not; nothing is stored either way.
    async fn post_with(&self, headers: &[(&str, &str)]) -> (u16, ProblemDetails) {
        let mut req = self
            .req(reqwest::Method::POST, "/v1/runs")
            .header("content-type", "application/json")
            .body("{");
        for (name, value) in headers {
            req = req.header(*name, *value);
        }
        let r = req.send().await.unwrap();
        let status = r.status().as_u16();
        assert_eq!(r.headers()["content-type"], "application/problem+json");
        (status, r.json().await.unwrap())
    }
}

/// How long a stream that must end may take.
const DEADLINE: Duration = Duration::from_secs(10);

fn checkpoint_bytes(step: u64) -> Vec<u8> {
    let mut data = format!("SHFLCKPT test checkpoint of step {step}\n").into_bytes();
    data.resize(4096 + step as usize, b'x');
    data
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sse_sends_keep_alive_comments() {
    let s = start(|c| c.keep_alive = Duration::from_millis(50)).await;
    let run = s.submit(&case()).await;
    let r = s
        .req(reqwest::Method::GET, &format!("/v1/runs/{}/events", run.id))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut body = r.bytes_stream();
    let mut parser = SseParser::default();
    let started = Instant::now();
    let mut events = 0;
    while parser.comments < 3 {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "only {} keep-alive comments in 10 s",
            parser.comments
        );
        let chunk = tokio::time::timeout(Duration::from_secs(10), body.next())
            .await
            .expect("the idle stream sends something")
            .expect("the stream stays open")
            .unwrap();
        events += parser.feed(&chunk).len();
    }
    // The submission's state event, then only comments while the run waits.
    assert_eq!(events, 1);
}

#[test]
fn the_default_keep_alive_is_shorter_than_httpx_read_timeout() {
    let config = Config::new("unused".into(), "127.0.0.1:0".parse().unwrap());
    if std::env::var_os("SHEARFLOW_SSE_KEEP_ALIVE_MS").is_none() {
        assert!(
            config.keep_alive < Duration::from_secs(5),
            "{:?}",
            config.keep_alive
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sse_reconnect_at_or_past_the_end_ends_at_once() {
    let s = start(|c| c.keep_alive = Duration::from_millis(20)).await;
    let run = s.submit(&case()).await;
    s.cancel(run.id).await;
    let log = s.stream_to_end(run.id, None).await;
    let end = log.last().unwrap();
    assert_eq!(end.event, "end", "{log:?}");
    let end_id = end.seq().unwrap();
    assert_eq!(end_id, log.len() as i64);
    // An earlier id: the rest of the log, then the stream ends (this worked before).
    assert_eq!(
        s.stream_to_end(run.id, Some(end_id - 1)).await,
        std::slice::from_ref(end)
    );
    // The end's id, or any id past it: nothing to send, the stream ends.
    for last in [end_id, end_id + 1, end_id + 1000] {
        assert_eq!(
            s.stream_to_end(run.id, Some(last)).await,
            Vec::<SseMessage>::new(),
            "after {last}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_canonical_decimal_id_names_a_run() {
    let s = start(|_| {}).await;
    let run = s.submit(&case()).await;
    assert_eq!(run.id, 1);
    assert_eq!(s.get_bytes("/v1/runs/1").await.0, 200);
    for raw in ["01", "+1", "%201", "1.0", "0x1"] {
        for path in [
            format!("/v1/runs/{raw}"),
            format!("/v1/runs/{raw}/events"),
            format!("/v1/runs/{raw}/artifacts"),
        ] {
            let (status, headers, _) = s.get_bytes(&path).await;
            assert_eq!(status, 404, "{path}");
            assert_eq!(headers["content-type"], "application/problem+json");
        }
        let r = s
            .req(reqwest::Method::POST, &format!("/v1/runs/{raw}/cancel"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 404, "{raw}");
    }
    let view: RunView = s
        .req(reqwest::Method::GET, "/v1/runs/1")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(view.state, RunState::Queued, "no alias cancelled run 1");
}

fn pointers(p: &ProblemDetails) -> Vec<&str> {
    p.problems.iter().map(|x| x.pointer.as_str()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_site_requests_and_foreign_hosts_are_refused() {
    let s = start(|_| {}).await;
    let port = s.url.rsplit(':').next().unwrap().to_string();
    let run = s.submit(&case()).await;
    let own = s.url.clone();
    // The issue's attack: a text/plain cancel from another site.
    let r = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/runs/{}/cancel", run.id),
        )
        .header("origin", "http://evil.example")
        .header("content-type", "text/plain")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/cross-site");
    assert_eq!(pointers(&p), ["/headers/origin"]);
    for origin in [
        "http://evil.example",
        "null",
        "https://127.0.0.1:1",
        "http://localhost",
    ] {
        let (status, p) = s.post_with(&[("origin", origin)]).await;
        assert_eq!(
            (status, pointers(&p)),
            (403, vec!["/headers/origin"]),
            "{origin}"
        );
    }
    for origin in [
        own.clone(),
        format!("http://localhost:{port}"),
        format!("http://[::1]:{port}"),
    ] {
        assert_eq!(s.post_with(&[("origin", &origin)]).await.0, 400, "{origin}");
    }
    // DNS rebinding: the attacker's name resolved to 127.0.0.1, in any method.
    for host in [
        format!("evil.example:{port}"),
        "localhost".into(),
        "localhost:1".into(),
    ] {
        let (status, p) = s.post_with(&[("host", &host)]).await;
        assert_eq!(
            (status, pointers(&p)),
            (403, vec!["/headers/host"]),
            "{host}"
        );
        let r = s
            .req(reqwest::Method::GET, &format!("/v1/runs/{}", run.id))
            .header("host", &host)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 403, "{host}");
    }
    for host in [
        format!("localhost:{port}"),
        format!("LOCALHOST:{port}"),
        format!("127.0.0.1:{port}"),
        format!("[::1]:{port}"),
    ] {
        assert_eq!(s.post_with(&[("host", &host)]).await.0, 400, "{host}");
    }
    // Both at once: both listed.
    let (status, p) = s
        .post_with(&[
            ("host", &format!("evil.example:{port}")),
            ("origin", &format!("http://evil.example:{port}")),
        ])
        .await;
    assert_eq!(status, 403);
    assert_eq!(pointers(&p), ["/headers/host", "/headers/origin"]);
    // A safe method with a foreign Origin is answered (the browser keeps the answer from
    // the page: no CORS headers).
    let r = s
        .req(reqwest::Method::GET, &format!("/v1/runs/{}", run.id))
        .header("origin", "http://evil.example")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().get("access-control-allow-origin").is_none());
    let view: RunView = r.json().await.unwrap();
    assert_eq!(
        view.state,
        RunState::Queued,
        "no refused request cancelled it"
    );

    // Configured otherwise: extra hosts (with or without the port) and origins.
    let s = start(|c| {
        c.allowed_hosts = vec!["lab.example".into()];
        c.allowed_origins = vec!["https://ui.example/".into()];
    })
    .await;
    let port = s.url.rsplit(':').next().unwrap().to_string();
    for host in ["lab.example".to_string(), format!("lab.example:{port}")] {
        assert_eq!(s.post_with(&[("host", &host)]).await.0, 400, "{host}");
    }
    for origin in ["https://ui.example", &format!("http://lab.example:{port}")] {
        assert_eq!(s.post_with(&[("origin", origin)]).await.0, 400, "{origin}");
    }
    assert_eq!(s.post_with(&[("host", "evil.example")]).await.0, 403);
    assert_eq!(
        s.post_with(&[("origin", "https://evil.example")]).await.0,
        403
    );
    let s = start(|c| {
        c.allowed_hosts = vec!["*".into()];
        c.allowed_origins = vec!["*".into()];
    })
    .await;
    let (status, _) = s
        .post_with(&[("host", "any.example"), ("origin", "http://any.example")])
        .await;
    assert_eq!(status, 400);
}

/// The value of the series `series` (name and labels, exactly) in a metrics text.
fn metric(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_labels_are_bounded_and_times_are_histograms() {
    let s = start(|_| {}).await;
    // One run leased and failed by its worker, one cancelled while queued (never leased).
    let leased = s.submit(&case()).await;
    let g = s.lease().await;
    assert_eq!(g.run_id, leased.id);
    let fail = serde_json::json!({"reason": "worker_error", "message": "test"});
    let r = s
        .post(
            &format!("/v1/worker/runs/{}/fail", g.run_id),
            &g.lease_token,
            fail,
        )
        .await;
    assert_eq!(r.status(), 200);
    let queued = s.submit(&case()).await;
    s.cancel(queued.id).await;
    for i in 0..20 {
        let method = reqwest::Method::from_bytes(format!("FOO{i}").as_bytes()).unwrap();
        s.req(method, "/healthz").send().await.unwrap();
    }
    for path in [
        "/healthz",
        "/v1/runs/12345",
        "/v1/runs/777/artifacts",
        "/no/such/path",
    ] {
        s.get_bytes(path).await;
    }
    let (status, _, body) = s.get_bytes("/metrics").await;
    assert_eq!(status, 200);
    let text = String::from_utf8(body).unwrap();
    assert!(!text.contains("FOO"), "{text}");
    // Only the label sets: a sample's value (a duration sum such as 0.000777) may hold any digits.
    let labels: Vec<&str> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| Some(l.split_once('{')?.1.rsplit_once('}')?.0))
        .collect();
    assert!(!labels.is_empty(), "{text}");
    for raw in ["12345", "777", "/no/such/path"] {
        assert!(
            labels.iter().all(|l| !l.contains(raw)),
            "{raw} is a label: {text}"
        );
    }
    let other = r#"method="other",route="/healthz",status="405""#;
    assert_eq!(
        metric(&text, &format!("shearflow_http_requests_total{{{other}}}")),
        Some(20.0),
        "{text}"
    );
    for labels in [
        r#"method="GET",route="/v1/runs/{id}",status="404""#,
        r#"method="GET",route="/v1/runs/{id}/artifacts",status="404""#,
        r#"method="GET",route="unmatched",status="404""#,
        r#"method="GET",route="/healthz",status="200""#,
        other,
    ] {
        let count = metric(&text, &format!("shearflow_http_requests_total{{{labels}}}"));
        assert!(count.is_some(), "{labels}: {text}");
        let histogram = "shearflow_http_request_duration_seconds";
        assert_eq!(
            metric(&text, &format!("{histogram}_count{{{labels}}}")),
            count
        );
        assert_eq!(
            metric(
                &text,
                &format!("{histogram}_bucket{{{labels},le=\"+Inf\"}}")
            ),
            count
        );
        let buckets: Vec<f64> = text
            .lines()
            .filter(|l| l.starts_with(&format!("{histogram}_bucket{{{labels},")))
            .map(|l| l.rsplit(' ').next().unwrap().parse().unwrap())
            .collect();
        assert!(buckets.len() > 2, "{labels}: {text}");
        assert!(buckets.windows(2).all(|w| w[0] <= w[1]), "{buckets:?}");
    }
    assert!(text.contains("# TYPE shearflow_http_request_duration_seconds histogram"));
    for (histogram, count) in [
        ("shearflow_queue_wait_seconds", 1.0),
        (r#"shearflow_run_duration_seconds{state="failed"}"#, 1.0),
    ] {
        let (name, labels) = histogram.split_once('{').unwrap_or((histogram, ""));
        let labels = labels.trim_end_matches('}');
        let sep = if labels.is_empty() { "" } else { "," };
        assert_eq!(
            metric(&text, &format!("{name}_count{{{labels}}}")),
            Some(count),
            "{text}"
        );
        let inf = format!("{name}_bucket{{{labels}{sep}le=\"+Inf\"}}");
        assert_eq!(metric(&text, &inf), Some(count), "{text}");
    }
    assert!(!text.contains(r#"shearflow_run_duration_seconds_count{state="cancelled"}"#));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_need_a_token_beyond_loopback() {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().to_path_buf(), "0.0.0.0:0".parse().unwrap());
    let store = shearflow_server::Store::open(&config.database_path())
        .await
        .unwrap();
    let token =
        shearflow_server::create_token(&store, "prometheus", shearflow_server::Role::Worker)
            .await
            .unwrap();
    store.close().await;
    let server = Server::build(config).await.unwrap();
    let url = format!("http://127.0.0.1:{}/metrics", server.local_addr().port());
    tokio::spawn(async move { server.run_until(std::future::pending()).await.unwrap() });
    let http = reqwest::Client::new();
    let anonymous = http.get(&url).send().await.unwrap();
    assert_eq!(anonymous.status(), 401);
    assert_eq!(
        anonymous.headers()["content-type"],
        "application/problem+json"
    );
    let wrong = http.get(&url).bearer_auth("sf_wrong").send().await.unwrap();
    assert_eq!(wrong.status(), 401);
    let scraped = http.get(&url).bearer_auth(&token).send().await.unwrap();
    assert_eq!(scraped.status(), 200);
    assert!(
        scraped
            .text()
            .await
            .unwrap()
            .contains("shearflow_runs_submitted_total")
    );
    // On loopback it stays open.
    let s = start(|_| {}).await;
    assert_eq!(s.get_bytes("/metrics").await.0, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn checkpoints_are_registered_pruned_served_and_checked() {
    let s = start(|c| {
        c.fault_injection = true;
        c.keep_checkpoints = 3;
    })
    .await;
    let run = s.submit(&case()).await;
    let g = s.lease().await;
    assert_eq!(g.run_id, run.id);
    assert!(g.checkpoints.is_empty());
    let id = run.id;

    // A wrong hash: 422, nothing stored.
    let data = checkpoint_bytes(10);
    let path = format!("/v1/worker/runs/{id}/checkpoints/ckpt-000000000010.sfck?step=10&t=0.1");
    let r = s
        .put(&path, &g.lease_token, &data, &blake3_of(b"other"))
        .await;
    assert_eq!(r.status(), 422);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/hash-mismatch");
    assert!(s.artifacts(id).await.is_empty());
    // Bad step: 400.
    let bad = format!("/v1/worker/runs/{id}/checkpoints/ckpt-x.sfck?step=-1&t=0.1");
    assert_eq!(
        s.put(&bad, &g.lease_token, &data, &blake3_of(&data))
            .await
            .status(),
        400
    );

    // Five checkpoints; the newest three are kept, their blobs and only theirs on disk.
    for step in [10, 20, 30, 40, 50] {
        let r = s.checkpoint(&g, step, &checkpoint_bytes(step)).await;
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    }
    let list = s.artifacts(id).await;
    let steps: Vec<_> = list.iter().filter_map(|a| a.step).collect();
    assert_eq!(steps, [30, 40, 50]);
    assert!(list.iter().all(|a| a.kind == ArtifactKind::Checkpoint));
    let blobs = walk(&s.data.as_path().join("artifacts/blobs"));
    assert_eq!(blobs.len(), 3, "{blobs:?}");
    let events = s.raw_log(id).await;
    let announced: Vec<_> = events.iter().filter(|(k, _)| k == "checkpoint").collect();
    assert_eq!(announced.len(), 5);
    assert!(announced[4].1.contains("\"step\":50"), "{:?}", announced[4]);

    // Downloads: ETag, 304, Range, 416, and bytes that match the listed hash.
    let newest = list.iter().find(|a| a.step == Some(50)).unwrap();
    let (status, headers, body) = s.get_bytes(&newest.href).await;
    assert_eq!(status, 200);
    assert_eq!(blake3_of(&body), newest.blake3);
    assert_eq!(headers["etag"], format!("\"{}\"", newest.blake3));
    assert_eq!(headers["accept-ranges"], "bytes");
    let r = s
        .req(reqwest::Method::GET, &newest.href)
        .header("if-none-match", format!("\"{}\"", newest.blake3))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 304);
    let r = s
        .req(reqwest::Method::GET, &newest.href)
        .header("range", "bytes=5-12")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 206);
    assert_eq!(
        r.headers()["content-range"],
        format!("bytes 5-12/{}", body.len())
    );
    assert_eq!(r.bytes().await.unwrap().as_ref(), &body[5..=12]);
    let r = s
        .req(reqwest::Method::GET, &newest.href)
        .header("range", "bytes=-4")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 206);
    assert_eq!(r.bytes().await.unwrap().as_ref(), &body[body.len() - 4..]);
    let r = s
        .req(reqwest::Method::GET, &newest.href)
        .header("range", format!("bytes={}-", body.len()))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 416);
    assert_eq!(
        r.headers()["content-range"],
        format!("bytes */{}", body.len())
    );
    assert_eq!(r.headers()["content-type"], "application/problem+json");

    // The disk fills up: 507 with the reason, nothing stored, the earlier ones intact.
    let fault = |f: serde_json::Value| {
        s.req(reqwest::Method::PUT, "/v1/admin/faults")
            .json(&serde_json::json!({ "artifact_writes": f }))
            .send()
    };
    assert_eq!(
        fault(serde_json::json!("full")).await.unwrap().status(),
        200
    );
    let r = s.checkpoint(&g, 60, &checkpoint_bytes(60)).await;
    assert_eq!(r.status(), 507);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/storage-full");
    assert!(p.detail.contains("No space left on device"), "{p:?}");
    assert_eq!(
        fault(serde_json::json!("read_only"))
            .await
            .unwrap()
            .status(),
        200
    );
    let r = s.checkpoint(&g, 60, &checkpoint_bytes(60)).await;
    assert_eq!(r.status(), 507);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/storage-unwritable");
    assert!(p.detail.contains("Read-only file system"), "{p:?}");
    assert_eq!(fault(serde_json::Value::Null).await.unwrap().status(), 200);
    assert_eq!(s.artifacts(id).await, list, "nothing earlier lost");
    for a in &list {
        let (status, _, body) = s.get_bytes(&a.href).await;
        assert_eq!(status, 200);
        assert_eq!(blake3_of(&body), a.blake3);
    }
    assert!(walk(&s.data.as_path().join("artifacts/tmp")).is_empty());

    // A flipped byte in the newest blob: never served, neither to users nor to workers.
    let blob = s
        .data
        .as_path()
        .join("artifacts/blobs")
        .join(&newest.blake3[7..9])
        .join(&newest.blake3[7..]);
    let mut bytes = std::fs::read(&blob).unwrap();
    bytes[100] ^= 0x01;
    std::fs::write(&blob, bytes).unwrap();
    let (status, headers, body) = s.get_bytes(&newest.href).await;
    assert_eq!(status, 500);
    assert_eq!(headers["content-type"], "application/problem+json");
    let p: ProblemDetails = serde_json::from_slice(&body).unwrap();
    assert_eq!(p.kind, "/problems/artifact-corrupt");
    let r = s
        .req(
            reqwest::Method::GET,
            &format!("/v1/worker/runs/{id}/checkpoints/{}", newest.name),
        )
        .header("lease-token", &g.lease_token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 500);

    // The worker goes; the next lease lists the checkpoints newest first.
    let r = s
        .post(
            &format!("/v1/worker/runs/{id}/release"),
            &g.lease_token,
            serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let g2 = s.lease().await;
    assert_eq!(g2.attempt, 2);
    let listed: Vec<_> = g2.checkpoints.iter().map(|c| c.step).collect();
    assert_eq!(listed, [50, 40, 30]);
    // The stale token may not fetch them.
    let r = s
        .req(
            reqwest::Method::GET,
            &format!(
                "/v1/worker/runs/{id}/checkpoints/{}",
                g2.checkpoints[1].name
            ),
        )
        .header("lease-token", &g.lease_token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    // It names a checkpoint the run does not have: 422.
    let r = s
        .post(
            &format!("/v1/worker/runs/{id}/started"),
            &g2.lease_token,
            serde_json::json!({"resumed_from": "ckpt-nope.sfck"}),
        )
        .await;
    assert_eq!(r.status(), 422);
    let r = s
        .post(
            &format!("/v1/worker/runs/{id}/started"),
            &g2.lease_token,
            serde_json::json!({
                "resumed_from": g2.checkpoints[1].name,
                "skipped": [{"name": g2.checkpoints[0].name, "reason": "the server answered 500"}],
            }),
        )
        .await;
    assert_eq!(r.status(), 200);
    let events = s.raw_log(id).await;
    let kinds: Vec<_> = events.iter().map(|(k, _)| k.as_str()).collect();
    let skipped = kinds
        .iter()
        .position(|k| *k == "checkpoint_skipped")
        .unwrap();
    assert_eq!(kinds[skipped + 1], "restored");
    assert!(events[skipped].1.contains("\"step\":50"));
    assert!(events[skipped + 1].1.contains("\"step\":40"));
    let view: RunView = s
        .req(reqwest::Method::GET, &format!("/v1/runs/{id}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let resumed = view.attempts[1].resumed_from.as_ref().unwrap();
    assert_eq!(
        (resumed.step, resumed.name.as_str()),
        (40, g2.checkpoints[1].name.as_str())
    );

    // Resume: refused while running; cancel; resume; refused again (idempotent-safe).
    let resume = || {
        s.req(reqwest::Method::POST, &format!("/v1/runs/{id}/resume"))
            .send()
    };
    let r = resume().await.unwrap();
    assert_eq!(r.status(), 409);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/not-resumable");
    s.req(reqwest::Method::POST, &format!("/v1/runs/{id}/cancel"))
        .send()
        .await
        .unwrap();
    let r = s
        .post(
            &format!("/v1/worker/runs/{id}/complete"),
            &g2.lease_token,
            serde_json::json!({"outcome": {"outcome": "interrupted"}, "steps": 45, "wall_seconds": 0.1}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let r = resume().await.unwrap();
    assert_eq!(r.status(), 202);
    let view: RunView = r.json().await.unwrap();
    assert_eq!(view.state, RunState::Queued);
    assert!(view.outcome.is_none());
    assert_eq!(resume().await.unwrap().status(), 409);
    let g3 = s.lease().await;
    assert_eq!(g3.attempt, 3);
    assert_eq!(g3.checkpoints.len(), 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn provenance_and_bundle_describe_every_artifact() {
    let s = start(|_| {}).await;
    let run = s.submit(&case()).await;
    let id = run.id;
    // No checkpoint yet: cancelled, then resume is refused with the reason.
    s.req(reqwest::Method::POST, &format!("/v1/runs/{id}/cancel"))
        .send()
        .await
        .unwrap();
    let r = s
        .req(reqwest::Method::POST, &format!("/v1/runs/{id}/resume"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/no-checkpoint");
    // ... unless told to start again: a bad `from` is refused by name, a good one queues it
    let r = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/runs/{id}/resume?from=scratch"),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.problems[0].pointer, "/from", "{p:?}");
    let r = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/runs/{id}/resume?from=checkpoint-or-start"),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["state"], "queued", "{v}");
    // queued again: a second request is refused, so it never queues twice
    let r = s
        .req(
            reqwest::Method::POST,
            &format!("/v1/runs/{id}/resume?from=checkpoint-or-start"),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    s.req(reqwest::Method::POST, &format!("/v1/runs/{id}/cancel"))
        .send()
        .await
        .unwrap();

    let run = s.submit(&case()).await;
    let id = run.id;
    let r = s
        .req(reqwest::Method::POST, "/v1/worker/lease")
        .json(
            &serde_json::json!({"worker_id": "w-1", "host": "node-7", "wait_ms": 5000,
            "worker_info": {"version": "0.1.0", "git_commit": "abc123", "git_dirty": false,
                "profile": "release", "arch": "x86_64", "target_features": ["sse2", "avx2"],
                "cpu_model": "Test CPU", "logical_cpus": 2, "threads": 1}}),
        )
        .send()
        .await
        .unwrap();
    let g: LeaseGrant = r.json().await.unwrap();
    assert_eq!(g.run_id, id);
    let ckpt = checkpoint_bytes(7);
    assert_eq!(s.checkpoint(&g, 7, &ckpt).await.status(), 200);
    let series = b"t,step,wall_shear_stress,n1,max_divergence,min_eig_b\n0,0,1,0,0,1\n".to_vec();
    let solver = serde_json::json!({"format": "shearflow-provenance/1", "threads": 1,
        "outputs": {"series.csv": {"bytes": series.len(), "blake3": blake3_of(&series)}}});
    let solver = serde_json::to_vec(&solver).unwrap();
    for (name, data) in [("series.csv", &series), ("provenance.json", &solver)] {
        let r = s
            .put(
                &format!("/v1/worker/runs/{id}/artifacts/{name}"),
                &g.lease_token,
                data,
                &blake3_of(data),
            )
            .await;
        assert_eq!(r.status(), 200);
    }
    let r = s
        .post(
            &format!("/v1/worker/runs/{id}/complete"),
            &g.lease_token,
            serde_json::json!({"outcome": {"outcome": "completed"}, "steps": 50, "wall_seconds": 0.1}),
        )
        .await;
    assert_eq!(r.status(), 200);

    let prov: serde_json::Value = s
        .req(reqwest::Method::GET, &format!("/v1/runs/{id}/provenance"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(prov["format"], "shearflow-run-provenance/2");
    assert_eq!(prov["case_hash"], run.case_hash);
    let attempt = &prov["attempts"][0];
    assert_eq!(attempt["worker"], "w-1");
    assert_eq!(attempt["host"], "node-7");
    assert_eq!(attempt["worker_info"]["git_commit"], "abc123");
    assert_eq!(attempt["worker_info"]["cpu_model"], "Test CPU");
    assert_eq!(attempt["exit"], "completed");
    assert_eq!(attempt["solver"]["threads"], 1);
    assert!(attempt["transitions"].as_array().unwrap().len() >= 2);
    let listed = prov["artifacts"].as_array().unwrap();
    assert_eq!(listed.len(), 3);
    for a in listed {
        let (status, _, body) = s.get_bytes(a["href"].as_str().unwrap()).await;
        assert_eq!(status, 200);
        assert_eq!(blake3_of(&body), a["blake3"].as_str().unwrap());
        assert_eq!(body.len() as u64, a["bytes"].as_u64().unwrap());
    }

    let (status, headers, archive) = s.get_bytes(&format!("/v1/runs/{id}/bundle")).await;
    assert_eq!(status, 200);
    assert_eq!(headers["content-type"], "application/x-tar");
    let mut files = std::collections::BTreeMap::new();
    let mut tar = tar::Archive::new(archive.as_slice());
    for entry in tar.entries().unwrap() {
        let mut entry = entry.unwrap();
        let name = entry.path().unwrap().to_string_lossy().into_owned();
        let mut data = Vec::new();
        entry.read_to_end(&mut data).unwrap();
        files.insert(name, data);
    }
    let prefix = format!("run-{id}/");
    assert_eq!(files[&format!("{prefix}series.csv")], series);
    let meta: serde_json::Value =
        serde_json::from_slice(&files[&format!("{prefix}ro-crate-metadata.json")]).unwrap();
    let graph = meta["@graph"].as_array().unwrap();
    let entity = |id: &str| {
        graph
            .iter()
            .find(|e| e["@id"] == id)
            .unwrap_or_else(|| panic!("no entity {id}"))
    };
    assert_eq!(meta["@context"][0], "https://w3id.org/ro/crate/1.1/context");
    let descriptor = entity("ro-crate-metadata.json");
    assert_eq!(
        descriptor["conformsTo"]["@id"],
        "https://w3id.org/ro/crate/1.1"
    );
    assert_eq!(descriptor["about"]["@id"], "./");
    let root = entity("./");
    assert_eq!(root["@type"], "Dataset");
    for key in ["name", "description", "datePublished"] {
        assert!(root[key].is_string(), "root {key}");
    }
    for part in root["hasPart"].as_array().unwrap() {
        let name = part["@id"].as_str().unwrap();
        let file = entity(name);
        assert_eq!(file["@type"], "File");
        let data = &files[&format!("{prefix}{name}")];
        assert_eq!(file["contentSize"], data.len().to_string());
        assert_eq!(file["blake3"], blake3::hash(data).to_hex().to_string());
        assert_eq!(file["sha256"].as_str().unwrap().len(), 64);
    }
    let action = graph.iter().find(|e| e["@type"] == "CreateAction").unwrap();
    let solver = entity(action["instrument"]["@id"].as_str().unwrap());
    assert_eq!(solver["@type"], "SoftwareApplication");
    assert_eq!(solver["identifier"], "git:abc123");
    assert_eq!(
        entity(action["agent"]["@id"].as_str().unwrap())["@type"],
        "Person"
    );
    assert_eq!(action["object"][0]["@id"], "case.json");
    assert!(action["startTime"].is_string() && action["endTime"].is_string());
    let results: Vec<_> = action["result"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["@id"].as_str().unwrap())
        .collect();
    assert!(results.contains(&"series.csv") && results.contains(&"provenance.json"));
    // Checkpoints are listed among the artifacts but not bundled.
    assert!(!files.keys().any(|k| k.ends_with(".sfck")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_read_only_artifact_folder_fails_the_write_and_keeps_the_rest() {
    if std::fs::read_to_string("/proc/self/status")
        .unwrap_or_default()
        .lines()
        .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"))
    {
        eprintln!("skipped: root ignores permissions (the fault switch covers this case)");
        return;
    }
    use std::os::unix::fs::PermissionsExt;
    let s = start(|_| {}).await;
    let run = s.submit(&case()).await;
    let g = s.lease().await;
    assert_eq!(
        s.checkpoint(&g, 1, &checkpoint_bytes(1)).await.status(),
        200
    );
    let before = s.artifacts(run.id).await;
    let dirs = ["artifacts/tmp", "artifacts/blobs"].map(|d| s.data.as_path().join(d));
    for d in &dirs {
        std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o555)).unwrap();
    }
    let r = s.checkpoint(&g, 2, &checkpoint_bytes(2)).await;
    for d in &dirs {
        std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    assert_eq!(r.status(), 507);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/storage-unwritable");
    assert!(p.detail.contains("Permission denied"), "{p:?}");
    assert_eq!(s.artifacts(run.id).await, before);
    let (status, _, body) = s.get_bytes(&before[0].href).await;
    assert_eq!(status, 200);
    assert_eq!(blake3_of(&body), before[0].blake3);
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
