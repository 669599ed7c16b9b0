//! The worker registry: `GET /v1/workers`, and why a queued run is not leased.

use axum::Json;
use axum::extract::State;
use shearflow_protocol::{AttemptView, ProblemDetails, WorkerList, WorkerView};

use crate::AppState;
use crate::auth::Auth;
use crate::clock::rfc3339;
use crate::error::ApiError;
use crate::store::LiveCapacity;

/// Most workers listed.
const MAX_LISTED: u32 = 500;

/// The workers.
///
/// Every worker seen within the last day (each worker process is one), live ones first, with
/// the capacity and build of its latest lease request and the run it holds. A worker is live
/// while seen (lease request, heartbeat) within `liveness_window_ms` (the lease length) or
/// while it waits in a lease request. Any token may read it.
#[utoipa::path(
    get,
    path = "/v1/workers",
    tag = "worker",
    responses(
        (status = 200, description = "The workers", body = WorkerList),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn list_workers(
    State(state): State<AppState>,
    _auth: Auth,
) -> Result<Json<WorkerList>, ApiError> {
    let window = state.liveness_window();
    let rows = state.store.workers(window, MAX_LISTED).await?;
    let counts = state.store.worker_counts(window).await?;
    Ok(Json(WorkerList {
        workers: rows
            .into_iter()
            .map(|w| WorkerView {
                id: w.id,
                host: w.host,
                live: w.live,
                capacity: w.capacity,
                info: w.info,
                run_id: w.run_id,
                first_seen: rfc3339(w.first_seen),
                last_seen: rfc3339(w.last_seen),
            })
            .collect(),
        live: counts.live,
        total: counts.total,
        liveness_window_ms: window.as_millis() as u64,
    }))
}

fn gib(bytes: u64) -> String {
    format!("{:.2} GiB", bytes as f64 / (1u64 << 30) as f64)
}

/// Why a queued run that needs `need` bytes (unknown: `None`) and has these attempts is not
/// leased by the `live` workers: none is live, every live one refused it, or none that did
/// not refuse it offers the memory. `None` when a live worker can take it.
pub(crate) fn queued_reason(
    need: Option<u64>,
    attempts: &[AttemptView],
    live: &[LiveCapacity],
) -> Option<String> {
    if live.is_empty() {
        return Some(
            "no live worker: the run is leased when a worker that can hold it asks for work".into(),
        );
    }
    let refused = |id: &str| {
        attempts
            .iter()
            .any(|a| a.worker == id && a.exit.as_deref() == Some("refused"))
    };
    let candidates: Vec<&LiveCapacity> = live.iter().filter(|w| !refused(&w.id)).collect();
    let last_refusal = || {
        attempts
            .iter()
            .rev()
            .find_map(|a| a.exit_reason.as_deref())
            .map_or(String::new(), |r| format!(" (latest: {r})"))
    };
    if candidates.is_empty() {
        return Some(format!(
            "every live worker ({}) refused it{}",
            live.len(),
            last_refusal()
        ));
    }
    let need = need?;
    // A worker that announced no capacity may take any run.
    if candidates
        .iter()
        .any(|w| w.memory_bytes.is_none_or(|m| m >= need))
    {
        return None;
    }
    let largest = candidates
        .iter()
        .filter_map(|w| w.memory_bytes)
        .max()
        .unwrap_or(0);
    Some(format!(
        "it needs {} of memory and no live worker that has not refused it offers that much \
         (the largest of {} offers {})",
        gib(need),
        candidates.len(),
        gib(largest)
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn live(id: &str, memory: Option<u64>) -> LiveCapacity {
        LiveCapacity {
            id: id.into(),
            memory_bytes: memory,
        }
    }

    fn refused_by(worker: &str) -> AttemptView {
        AttemptView {
            attempt: 1,
            worker: worker.into(),
            host: "h".into(),
            started_at: String::new(),
            ended_at: None,
            exit: Some("refused".into()),
            exit_reason: Some("the run needs 2.00 GiB".into()),
            resumed_from: None,
        }
    }

    #[test]
    fn a_queued_run_says_which_worker_could_hold_it() {
        let gib = 1u64 << 30;
        let reason = queued_reason(Some(gib), &[], &[]).unwrap();
        assert!(reason.starts_with("no live worker"), "{reason}");
        let small = [live("a", Some(gib / 2)), live("b", Some(gib / 4))];
        let reason = queued_reason(Some(gib), &[], &small).unwrap();
        assert!(
            reason.contains("needs 1.00 GiB") && reason.contains("largest of 2 offers 0.50 GiB"),
            "{reason}"
        );
        assert_eq!(queued_reason(Some(gib / 4), &[], &small), None);
        // A worker of unknown capacity may hold it; a need unknown fits anyone.
        assert_eq!(queued_reason(Some(gib), &[], &[live("c", None)]), None);
        assert_eq!(queued_reason(None, &[], &small), None);
        // A worker that refused the run does not count.
        let big = [live("a", Some(2 * gib))];
        let reason = queued_reason(Some(gib), &[refused_by("a")], &big).unwrap();
        assert!(
            reason.contains("every live worker (1) refused it (latest: the run needs 2.00 GiB)"),
            "{reason}"
        );
        let both = [live("a", Some(2 * gib)), live("b", Some(gib / 2))];
        let reason = queued_reason(Some(gib), &[refused_by("a")], &both).unwrap();
        assert!(reason.contains("largest of 1 offers 0.50 GiB"), "{reason}");
    }
}
