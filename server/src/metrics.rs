//! Prometheus metrics, rendered by hand in the text exposition format (a few counters,
//! gauges and histograms do not need a metrics library). Every label has a bounded set of
//! values: route templates (`/v1/runs/{id}`, `unmatched` for the rest), the known methods
//! (`other` for the rest), status codes, states; never run ids, raw paths or client strings.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::Method;
use axum::middleware::Next;
use axum::response::Response;
use shearflow_protocol::RunState;

use crate::AppState;
use crate::store::{WorkerCounts, WriteBatches};

/// The latency of requests, by (method, route template, status).
type HttpCounts = BTreeMap<(&'static str, String, u16), Histogram>;

/// Upper bounds of the buckets of the request latency histogram, in seconds.
const LATENCY_BUCKETS: [f64; 14] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];

/// Upper bounds of the buckets of the queue-wait and run-duration histograms, in seconds
/// (1 s to a week).
const LONG_BUCKETS: [f64; 13] = [
    1.0, 10.0, 60.0, 300.0, 900.0, 1800.0, 3600.0, 7200.0, 14400.0, 43200.0, 86400.0, 259200.0,
    604800.0,
];

/// Observations in buckets (one per bound, one past them: above the last), their sum and
/// count.
#[derive(Debug, Clone)]
struct Histogram {
    bounds: &'static [f64],
    buckets: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            buckets: vec![0; bounds.len() + 1],
            sum: 0.0,
            count: 0,
        }
    }

    fn observe(&mut self, seconds: f64) {
        let bucket = self.bounds.partition_point(|le| *le < seconds);
        self.buckets[bucket] += 1;
        self.sum += seconds;
        self.count += 1;
    }

    /// `NAME_bucket` (cumulative, with `le`), `NAME_sum` and `NAME_count` with `labels`
    /// (`a="b",…`, or empty).
    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cumulative = 0;
        for (le, n) in self.bounds.iter().zip(&self.buckets) {
            cumulative += n;
            let _ = writeln!(
                out,
                "{name}_bucket{{{labels}{sep}le=\"{le}\"}} {cumulative}"
            );
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}\n{name}_sum{{{labels}}} {}\n\
             {name}_count{{{labels}}} {}",
            self.count, self.sum, self.count
        );
    }
}

/// The label of a method: the methods the API knows, `other` for any other (a client can
/// send any token as a method: each must not become a series).
fn method_label(method: &Method) -> &'static str {
    [
        Method::GET,
        Method::HEAD,
        Method::POST,
        Method::PUT,
        Method::PATCH,
        Method::DELETE,
        Method::OPTIONS,
    ]
    .iter()
    .find(|known| *known == method)
    .map_or("other", |known| known.as_str())
}

/// Counters of the process.
#[derive(Debug)]
pub(crate) struct Metrics {
    /// (method, route, status) -> latency.
    http: Mutex<HttpCounts>,
    runs_submitted: AtomicU64,
    leases_granted: AtomicU64,
    leases_expired: AtomicU64,
    leases_refused: AtomicU64,
    stale_lease_writes: AtomicU64,
    progress_samples: AtomicU64,
    artifact_write_failures: AtomicU64,
    sse_streams: AtomicI64,
    /// Time from becoming queued (submitted, requeued, resumed) to the lease.
    queue_wait: Mutex<Histogram>,
    /// Time from submission to the end, of runs that were leased, by terminal state.
    run_durations: Mutex<BTreeMap<&'static str, Histogram>>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            http: Mutex::default(),
            runs_submitted: AtomicU64::default(),
            leases_granted: AtomicU64::default(),
            leases_expired: AtomicU64::default(),
            leases_refused: AtomicU64::default(),
            stale_lease_writes: AtomicU64::default(),
            progress_samples: AtomicU64::default(),
            artifact_write_failures: AtomicU64::default(),
            sse_streams: AtomicI64::default(),
            queue_wait: Mutex::new(Histogram::new(&LONG_BUCKETS)),
            run_durations: Mutex::default(),
        }
    }
}

impl Metrics {
    pub(crate) fn run_submitted(&self) {
        self.runs_submitted.fetch_add(1, Ordering::Relaxed);
    }
    /// A lease of a run that waited `queued_ms` in the queue.
    pub(crate) fn lease_granted(&self, queued_ms: i64) {
        self.leases_granted.fetch_add(1, Ordering::Relaxed);
        self.queue_wait
            .lock()
            .expect("metrics lock")
            .observe(queued_ms.max(0) as f64 / 1000.0);
    }
    /// A leased run ended in `state`, `ms` after its submission.
    pub(crate) fn run_ended(&self, state: RunState, ms: i64) {
        self.run_durations
            .lock()
            .expect("metrics lock")
            .entry(state.as_str())
            .or_insert_with(|| Histogram::new(&LONG_BUCKETS))
            .observe(ms.max(0) as f64 / 1000.0);
    }
    pub(crate) fn leases_expired(&self, n: u64) {
        self.leases_expired.fetch_add(n, Ordering::Relaxed);
    }
    /// A worker gave a lease back because it cannot hold the run.
    pub(crate) fn lease_refused(&self) {
        self.leases_refused.fetch_add(1, Ordering::Relaxed);
    }
    pub(crate) fn stale_lease_write(&self) {
        self.stale_lease_writes.fetch_add(1, Ordering::Relaxed);
    }
    pub(crate) fn artifact_write_failed(&self) {
        self.artifact_write_failures.fetch_add(1, Ordering::Relaxed);
    }
    pub(crate) fn progress_samples(&self, n: u64) {
        self.progress_samples.fetch_add(n, Ordering::Relaxed);
    }
    /// Counts an open SSE stream until the guard drops.
    pub(crate) fn sse_stream(self: &std::sync::Arc<Self>) -> StreamGuard {
        self.sse_streams.fetch_add(1, Ordering::Relaxed);
        StreamGuard(self.clone())
    }

    /// The exposition text, with the run counts by state and the worker registry's counts.
    pub(crate) fn render(
        &self,
        runs: &[(RunState, i64)],
        writes: WriteBatches,
        workers: WorkerCounts,
    ) -> String {
        let mut out = String::new();
        let counter = |out: &mut String, name: &str, help: &str, value: u64| {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}"
            );
        };
        let _ = writeln!(
            out,
            "# HELP shearflow_http_requests_total HTTP requests answered.\n\
             # TYPE shearflow_http_requests_total counter"
        );
        let http = self.http.lock().expect("metrics lock");
        let labels = |(method, route, status): &(&str, String, u16)| {
            format!("method=\"{method}\",route=\"{route}\",status=\"{status}\"")
        };
        for (key, latency) in http.iter() {
            let _ = writeln!(
                out,
                "shearflow_http_requests_total{{{}}} {}",
                labels(key),
                latency.count
            );
        }
        let _ = writeln!(
            out,
            "# HELP shearflow_http_request_duration_seconds Time to answer HTTP requests (to \
             the response head; an event stream or a lease long-poll counts until it starts).\n\
             # TYPE shearflow_http_request_duration_seconds histogram"
        );
        for (key, latency) in http.iter() {
            latency.render(
                &mut out,
                "shearflow_http_request_duration_seconds",
                &labels(key),
            );
        }
        drop(http);
        let _ = writeln!(
            out,
            "# HELP shearflow_queue_wait_seconds Time a run waited in the queue (since it was \
             submitted, requeued or resumed) before a lease.\n\
             # TYPE shearflow_queue_wait_seconds histogram"
        );
        self.queue_wait.lock().expect("metrics lock").render(
            &mut out,
            "shearflow_queue_wait_seconds",
            "",
        );
        let _ = writeln!(
            out,
            "# HELP shearflow_run_duration_seconds Time from submission to the end of runs \
             that were leased, by terminal state.\n\
             # TYPE shearflow_run_duration_seconds histogram"
        );
        for (state, durations) in self.run_durations.lock().expect("metrics lock").iter() {
            durations.render(
                &mut out,
                "shearflow_run_duration_seconds",
                &format!("state=\"{state}\""),
            );
        }
        counter(
            &mut out,
            "shearflow_runs_submitted_total",
            "Runs accepted by POST /v1/runs.",
            self.runs_submitted.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "shearflow_leases_granted_total",
            "Leases granted to workers.",
            self.leases_granted.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "shearflow_leases_expired_total",
            "Leases the reaper found expired.",
            self.leases_expired.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "shearflow_leases_refused_total",
            "Leases given back by workers that cannot hold the run (too little memory).",
            self.leases_refused.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "shearflow_stale_lease_writes_total",
            "Worker writes refused with 409 (stale lease token).",
            self.stale_lease_writes.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "shearflow_progress_samples_total",
            "Progress samples stored.",
            self.progress_samples.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "shearflow_artifact_write_failures_total",
            "Artifact uploads that were not stored (hash mismatch, full or unwritable store).",
            self.artifact_write_failures.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "shearflow_write_batches_total",
            "Write transactions (group commits, one fsync each) of the store.",
            writes.batches,
        );
        counter(
            &mut out,
            "shearflow_writes_total",
            "Writes run in those transactions.",
            writes.writes,
        );
        let _ = writeln!(
            out,
            "# HELP shearflow_write_batch_seconds_sum Time the writer spent per phase of its \
             transactions (run: the writes, commit: writing and syncing the WAL).\n\
             # TYPE shearflow_write_batch_seconds_sum counter\n\
             shearflow_write_batch_seconds_sum{{phase=\"run\"}} {}\n\
             shearflow_write_batch_seconds_sum{{phase=\"commit\"}} {}",
            writes.run_seconds, writes.commit_seconds
        );
        counter(
            &mut out,
            "shearflow_write_batches_failed_total",
            "Write transactions whose COMMIT failed (none of their writes stored).",
            writes.failed,
        );
        let _ = writeln!(
            out,
            "# HELP shearflow_sse_streams Open server-sent event streams.\n\
             # TYPE shearflow_sse_streams gauge\nshearflow_sse_streams {}",
            self.sse_streams.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP shearflow_workers_live Workers seen within the liveness window (the lease \
             length) or waiting in a lease request.\n\
             # TYPE shearflow_workers_live gauge\nshearflow_workers_live {}\n\
             # HELP shearflow_workers_registered Workers in the registry (seen within a day).\n\
             # TYPE shearflow_workers_registered gauge\nshearflow_workers_registered {}",
            workers.live, workers.total
        );
        let _ = writeln!(
            out,
            "# HELP shearflow_runs Runs in the database, by state.\n# TYPE shearflow_runs gauge"
        );
        for (state, count) in runs {
            let _ = writeln!(
                out,
                "shearflow_runs{{state=\"{}\"}} {count}",
                state.as_str()
            );
        }
        out
    }
}

/// Decrements the open-stream gauge on drop.
#[derive(Debug)]
pub(crate) struct StreamGuard(std::sync::Arc<Metrics>);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.sse_streams.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Middleware counting every answered request by route template.
pub(crate) async fn track(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let method = method_label(req.method());
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let started = Instant::now();
    let response = next.run(req).await;
    let seconds = started.elapsed().as_secs_f64();
    let status = response.status().as_u16();
    if status == 409 && route.starts_with("/v1/worker/") {
        state.metrics.stale_lease_write();
    }
    let mut http = state.metrics.http.lock().expect("metrics lock");
    http.entry((method, route, status))
        .or_insert_with(|| Histogram::new(&LATENCY_BUCKETS))
        .observe(seconds);
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_cumulative_and_end_with_the_count() {
        let mut h = Histogram::new(&LATENCY_BUCKETS);
        for seconds in [0.0005, 0.001, 0.2, 0.3, 100.0] {
            h.observe(seconds);
        }
        let mut out = String::new();
        h.render(&mut out, "x", "a=\"b\"");
        let value = |series: &str| -> f64 {
            let line = out.lines().find(|l| l.starts_with(series)).expect(series);
            line.rsplit(' ').next().unwrap().parse().unwrap()
        };
        assert_eq!(value("x_bucket{a=\"b\",le=\"0.001\"}"), 2.0);
        assert_eq!(value("x_bucket{a=\"b\",le=\"0.1\"}"), 2.0);
        assert_eq!(value("x_bucket{a=\"b\",le=\"0.25\"}"), 3.0);
        assert_eq!(value("x_bucket{a=\"b\",le=\"0.5\"}"), 4.0);
        assert_eq!(value("x_bucket{a=\"b\",le=\"30\"}"), 4.0);
        assert_eq!(value("x_bucket{a=\"b\",le=\"+Inf\"}"), 5.0);
        assert_eq!(value("x_count{a=\"b\"}"), 5.0);
        assert!((value("x_sum{a=\"b\"}") - 100.5015).abs() < 1e-9);
    }

    #[test]
    fn unknown_methods_share_one_label() {
        assert_eq!(method_label(&Method::POST), "POST");
        for raw in ["FOO", "get", "PROPFIND", "X1"] {
            let method = Method::from_bytes(raw.as_bytes()).unwrap();
            assert_eq!(method_label(&method), "other", "{raw}");
        }
    }
}
