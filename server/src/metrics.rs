//! Prometheus metrics, rendered by hand in the text exposition format (a few counters and
//! gauges do not need a metrics library). Labels are low-cardinality: route templates
//! (`/v1/runs/{id}`), methods, status codes, states; never run ids.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use shearflow_protocol::RunState;

use crate::AppState;
use crate::store::WriteBatches;

/// Requests and seconds spent, by (method, route template, status).
type HttpCounts = BTreeMap<(String, String, u16), (u64, f64)>;

/// Counters of the process.
#[derive(Debug, Default)]
pub(crate) struct Metrics {
    /// (method, route, status) -> (requests, seconds).
    http: Mutex<HttpCounts>,
    runs_submitted: AtomicU64,
    leases_granted: AtomicU64,
    leases_expired: AtomicU64,
    stale_lease_writes: AtomicU64,
    progress_samples: AtomicU64,
    artifact_write_failures: AtomicU64,
    sse_streams: AtomicI64,
}

impl Metrics {
    pub(crate) fn run_submitted(&self) {
        self.runs_submitted.fetch_add(1, Ordering::Relaxed);
    }
    pub(crate) fn lease_granted(&self) {
        self.leases_granted.fetch_add(1, Ordering::Relaxed);
    }
    pub(crate) fn leases_expired(&self, n: u64) {
        self.leases_expired.fetch_add(n, Ordering::Relaxed);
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

    /// The exposition text, with the run counts by state.
    pub(crate) fn render(&self, runs: &[(RunState, i64)], writes: WriteBatches) -> String {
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
        for ((method, route, status), (count, _)) in http.iter() {
            let _ = writeln!(
                out,
                "shearflow_http_requests_total{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}} {count}"
            );
        }
        let _ = writeln!(
            out,
            "# HELP shearflow_http_request_duration_seconds_sum Time spent answering HTTP requests.\n\
             # TYPE shearflow_http_request_duration_seconds_sum counter"
        );
        for ((method, route, status), (_, seconds)) in http.iter() {
            let _ = writeln!(
                out,
                "shearflow_http_request_duration_seconds_sum{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}} {seconds}"
            );
        }
        drop(http);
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
    let method = req.method().as_str().to_owned();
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
    let entry = http.entry((method, route, status)).or_default();
    entry.0 += 1;
    entry.1 += seconds;
    response
}
