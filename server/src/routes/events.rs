//! Server-sent events of a run: the stored log after `Last-Event-ID`, then live events, then
//! the stream ends after the `end` event.
//!
//! Every event comes from the `run_events` table, so a replay and a live stream are the same
//! bytes. The handler subscribes to the run's in-process change notification
//! ([`crate::watch`]) *before* it reads the log, so an event appended between the read and the
//! wait is never missed; it also re-reads the log every few seconds regardless.
//!
//! A stream also ends when the server's shutdown begins (an open stream would otherwise keep
//! the server from stopping): its client reconnects to the next server with `Last-Event-ID`.

use std::collections::VecDeque;
use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::time::Duration;

use axum::extract::rejection::PathRejection;
use axum::extract::{Path, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::Stream;
use shearflow_protocol::ProblemDetails;

use crate::AppState;
use crate::auth::Auth;
use crate::error::ApiError;
use crate::metrics::StreamGuard;
use crate::routes::runs::{path_error, visible_run};
use crate::store::{Role, StoredEvent};
use crate::watch::RunWatch;

/// Events read from the log per query.
const PAGE: u32 = 500;
/// Re-read the log at least this often while waiting.
const RECHECK: Duration = Duration::from_secs(5);

struct Follow {
    state: AppState,
    run_id: i64,
    last: i64,
    buffer: VecDeque<StoredEvent>,
    changes: RunWatch,
    ended: bool,
    /// Resolves when the server's shutdown begins.
    stopping: Pin<Box<dyn Future<Output = ()> + Send>>,
    _guard: StreamGuard,
}

/// Follow a run's events (server-sent events).
///
/// Each event has `id` (the per-run sequence number, from 1), `event` (`state`, `progress`,
/// `cancel_requested`, `artifact`, `end`, and for checkpoints `checkpoint`,
/// `checkpoint_skipped`, `restored`) and `data` (the JSON of the matching schema in
/// `RunEvent` or `CheckpointEvent`). Reconnecting with `Last-Event-ID: N` replays everything
/// after N. Keep-alive comments are sent every 4 s while idle (under the 5 s read timeout
/// of common clients); the stream ends after the `end` event, and a reconnect with the `end`
/// event's id or a later one ends at once (a resumed run's log goes on after it: reconnect
/// with its id to follow the next attempt). The stream also ends, without an `end` event,
/// when the server shuts down: reconnect with `Last-Event-ID` to go on.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/events",
    tag = "runs",
    params(
        ("id" = i64, Path, description = "Run id"),
        ("Last-Event-ID" = Option<i64>, Header, description = "Replay only the events after this id"),
    ),
    responses(
        (status = 200, description = "The event stream (`text/event-stream`): each event's `id:` is its sequence number in the run's log, `event:` its `kind` and `data:` the JSON of its `data`, as the `RunEvent` and `CheckpointEvent` schemas give them (`state`, `progress`, `cancel_requested`, `artifact`, `end`; `checkpoint`, `checkpoint_skipped`, `restored`); comment lines are keep-alives. It ends after an `end` event with nothing after it.", content_type = "text/event-stream", body = String),
        (status = 400, description = "Bad Last-Event-ID", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read runs", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such run visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn events(
    State(state): State<AppState>,
    auth: Auth,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let id = crate::routes::run_id(&raw)?;
    let changes = state.watchers.watch(id);
    let row = visible_run(&state, &auth, &raw).await?;
    let last = match headers.get("last-event-id") {
        None => 0,
        Some(v) => v
            .to_str()
            .ok()
            .and_then(|s| s.trim().parse::<i64>().ok())
            .filter(|n| *n >= 0)
            .ok_or_else(|| ApiError::bad_request("Last-Event-ID must be a non-negative integer"))?,
    };
    // A reconnect at or past the `end` that closes the log so far has nothing to wait for:
    // the stream ends at once (unless the run is resumed before the first read).
    let ended = state
        .store
        .last_event(row.id)
        .await?
        .is_some_and(|newest| newest.seq <= last && newest.event.is_end());
    let keep_alive = state.config.keep_alive;
    let guard = state.metrics.sse_stream();
    let follow = Follow {
        stopping: Box::pin(state.shutting_down()),
        state,
        run_id: row.id,
        last,
        buffer: VecDeque::new(),
        changes,
        ended,
        _guard: guard,
    };
    let stream = futures_util::stream::unfold(follow, next_event);
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(keep_alive)))
}

async fn next_event(mut f: Follow) -> Option<(Result<Event, Infallible>, Follow)> {
    loop {
        if let Some(stored) = f.buffer.pop_front() {
            f.last = stored.seq;
            if stored.event.is_end() {
                f.ended = true;
            }
            let event = Event::default()
                .id(stored.seq.to_string())
                .event(stored.event.kind())
                .data(stored.event.data_json());
            return Some((Ok(event), f));
        }
        // After an `end` event the stream ends, unless the log goes on (the run was resumed
        // after it ended: its next attempt's events follow, up to the next `end`).
        match f.state.store.events_after(f.run_id, f.last, PAGE).await {
            Ok(page) if !page.is_empty() => {
                f.ended = false;
                f.buffer.extend(page);
                continue;
            }
            Ok(_) if f.ended => return None,
            Ok(_) => {}
            Err(e) => {
                tracing::error!(error.message = %e, run_id = f.run_id, "reading events");
                return None;
            }
        }
        // Wait for this run to change (or re-read after RECHECK regardless); the server's
        // shutdown ends the stream.
        tokio::select! {
            _ = tokio::time::timeout(RECHECK, f.changes.changed()) => {}
            () = f.stopping.as_mut() => return None,
        }
    }
}
