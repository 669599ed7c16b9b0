//! Sweeps: submit, list, get, cancel, resume, retry-failed, summary.csv.
//!
//! A sweep is a base case and parameters (JSON pointers into the case, each with a list of
//! values): `grid` takes the product of its lists, `zip` takes its lists in lockstep, `seeds`
//! multiplies the members once more. Every member is an ordinary run: its case is parsed,
//! validated and planned by the run submission's own [`prepare_case`], and stored by the
//! store's own run insert, in one transaction with the sweep, so that a sweep is refused
//! whole or stored whole.

use axum::Json;
use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Map, Value};
use shearflow_api::ResolvedCase;
use shearflow_protocol::{
    FieldProblem, MAX_SWEEP_MEMBERS, ProblemDetails, ProgressSample, SEED_POINTER, SweepAction,
    SweepCounts, SweepLinks, SweepList, SweepMember, SweepRequest, SweepView, SweepWindow,
};
use utoipa::IntoParams;

use crate::AppState;
use crate::auth::Auth;
use crate::clock::{now_ms, parse_rfc3339, rfc3339};
use crate::error::ApiError;
use crate::extract::{body_bytes, parse_json, require_json};
use crate::routes::canonical_id;
use crate::routes::runs::{PreparedCase, idempotency_key, path_error, prepare_case};
use crate::store::{NewMember, NewSweep, Role, SweepMemberRow, SweepRequeue, SweepRow};

/// Most problems one refusal lists; past it, one more entry says how many were left out.
pub(crate) const MAX_LISTED_PROBLEMS: usize = 1000;

/// The window when the request names none: the last half of each member's `t_end`.
const DEFAULT_LAST_FRACTION: f64 = 0.5;

/// `pointer` as one token of a JSON pointer (RFC 6901: `~` as `~0`, `/` as `~1`).
fn token(pointer: &str) -> String {
    pointer.replace('~', "~0").replace('/', "~1")
}

fn problem(pointer: impl Into<String>, message: impl Into<String>) -> FieldProblem {
    FieldProblem {
        pointer: pointer.into(),
        message: message.into(),
    }
}

/// Sets `value` at `pointer` in `doc`, creating missing objects on the way (never a list
/// element: an index must name an element the base has).
fn set_pointer(doc: &mut Value, pointer: &str, value: Value) -> Result<(), String> {
    let tokens: Vec<String> = pointer
        .strip_prefix('/')
        .unwrap_or(pointer)
        .split('/')
        .map(|t| t.replace("~1", "/").replace("~0", "~"))
        .collect();
    let mut at = doc;
    let mut walked = String::new();
    for (i, key) in tokens.iter().enumerate() {
        let last = i + 1 == tokens.len();
        let next_is_index = tokens
            .get(i + 1)
            .is_some_and(|t| t.bytes().all(|b| b.is_ascii_digit()));
        let here = walked.clone();
        walked.push('/');
        walked.push_str(&token(key));
        at = match at {
            Value::Object(map) => {
                if last {
                    map.insert(key.clone(), value);
                    return Ok(());
                }
                if !map.contains_key(key.as_str()) {
                    if next_is_index {
                        return Err(format!("the base has no {walked}"));
                    }
                    map.insert(key.clone(), Value::Object(Map::new()));
                }
                map.get_mut(key.as_str()).expect("present")
            }
            Value::Array(items) => {
                let len = items.len();
                let Some(item) = key.parse::<usize>().ok().and_then(|n| items.get_mut(n)) else {
                    return Err(format!(
                        "the base has no {walked} ({} has {len} element(s))",
                        if here.is_empty() { "/" } else { &here }
                    ));
                };
                if last {
                    *item = value;
                    return Ok(());
                }
                item
            }
            _ => {
                return Err(format!(
                    "{} is a value in the base, it has no field {key:?}",
                    if here.is_empty() { "/" } else { &here }
                ));
            }
        };
    }
    Ok(())
}

/// Whether [`set_pointer`] would succeed on `doc`, without changing (or copying) it.
fn check_settable(doc: &Value, pointer: &str) -> Result<(), String> {
    let tokens: Vec<String> = pointer
        .strip_prefix('/')
        .unwrap_or(pointer)
        .split('/')
        .map(|t| t.replace("~1", "/").replace("~0", "~"))
        .collect();
    // `None`: an object that setting would create.
    let mut at = Some(doc);
    let mut walked = String::new();
    for (i, key) in tokens.iter().enumerate() {
        let last = i + 1 == tokens.len();
        let next_is_index = tokens
            .get(i + 1)
            .is_some_and(|t| t.bytes().all(|b| b.is_ascii_digit()));
        let here = if walked.is_empty() {
            "/".to_string()
        } else {
            walked.clone()
        };
        walked.push('/');
        walked.push_str(&token(key));
        at = match at {
            None | Some(Value::Object(_)) if last => return Ok(()),
            None => {
                if next_is_index {
                    return Err(format!("the base has no {walked}"));
                }
                None
            }
            Some(Value::Object(map)) => match map.get(key.as_str()) {
                Some(v) => Some(v),
                None if next_is_index => return Err(format!("the base has no {walked}")),
                None => None,
            },
            Some(Value::Array(items)) => {
                let len = items.len();
                let Some(item) = key.parse::<usize>().ok().and_then(|n| items.get(n)) else {
                    return Err(format!(
                        "the base has no {walked} ({here} has {len} element(s))"
                    ));
                };
                if last {
                    return Ok(());
                }
                Some(item)
            }
            Some(_) => {
                return Err(format!(
                    "{here} is a value in the base, it has no field {key:?}"
                ));
            }
        };
    }
    Ok(())
}

/// Most bytes of case JSON the members of one sweep may store together (each member is a run
/// with its own copy of its case).
pub(crate) const MAX_SWEEP_CASE_BYTES: u64 = 64 << 20;

/// One axis of the expansion: the pointer and its values.
#[derive(Debug)]
struct Axis<'a> {
    pointers: Vec<&'a str>,
    /// `values[k][p]`: value k of pointer p (one pointer except for the zip axis).
    values: Vec<Vec<Value>>,
}

/// A sweep request, expanded and every member prepared.
#[derive(Debug)]
pub(crate) struct Expanded {
    /// The varied pointers, in column order.
    pub(crate) parameters: Vec<String>,
    /// The resolved window.
    pub(crate) window: SweepWindow,
    /// The members, by index: their values and their prepared case.
    pub(crate) members: Vec<(Map<String, Value>, PreparedCase)>,
}

/// `a * b` as a member count, saturating past the limit.
fn times(a: u64, b: u64) -> u64 {
    a.saturating_mul(b)
}

/// Expands a sweep request into its members and prepares each as a run; every problem of the
/// request when it cannot be stored whole (pointers into the request: `/grid/~1fluid~1de`,
/// `/base/fluid/de` for a member's case, with the member named in the message).
pub(crate) fn expand(request: &SweepRequest) -> Result<Expanded, Vec<FieldProblem>> {
    let mut problems = Vec::new();
    if !request.base.is_object() {
        problems.push(problem(
            "/base",
            "the base must be a case: a JSON object (docs/case-format.md)",
        ));
    }
    let mut seen: Vec<String> = Vec::new();
    let mut check = |section: &str,
                     pointer: &str,
                     values: &[Value],
                     problems: &mut Vec<FieldProblem>|
     -> bool {
        let at = format!("/{section}/{}", token(pointer));
        let mut ok = true;
        if let Err(why) = shearflow_api::check_case_pointer(pointer) {
            problems.push(problem(&at, format!("unknown pointer {pointer:?}: {why}")));
            ok = false;
        } else if seen.iter().any(|s| s == pointer) {
            problems.push(problem(
                &at,
                format!(
                    "{pointer} is set twice (each pointer may appear once in grid, zip and seeds)"
                ),
            ));
            ok = false;
        } else if request.base.is_object()
            && !values.is_empty()
            && let Err(why) = check_settable(&request.base, pointer)
        {
            problems.push(problem(&at, why));
            ok = false;
        }
        if values.is_empty() {
            problems.push(problem(&at, "an empty list gives no member"));
            ok = false;
        }
        seen.push(pointer.to_string());
        ok
    };
    let mut axes: Vec<Axis<'_>> = Vec::new();
    let mut count: u64 = 1;
    for (pointer, values) in &request.grid.0 {
        count = times(count, values.len() as u64);
        if check("grid", pointer, values, &mut problems) {
            axes.push(Axis {
                pointers: vec![pointer],
                values: values.iter().map(|v| vec![v.clone()]).collect(),
            });
        }
    }
    if !request.zip.is_empty() {
        let lengths: Vec<usize> = request.zip.0.iter().map(|(_, v)| v.len()).collect();
        let zip_len = lengths.iter().copied().max().unwrap_or(0);
        if lengths.iter().any(|n| *n != zip_len) {
            let each: Vec<String> = request
                .zip
                .0
                .iter()
                .map(|(p, v)| format!("{p} has {}", v.len()))
                .collect();
            problems.push(problem(
                "/zip",
                format!(
                    "the zip lists go in lockstep and must have one length: {}",
                    each.join(", ")
                ),
            ));
        }
        count = times(count, zip_len as u64);
        let mut zipped = Axis {
            pointers: Vec::new(),
            values: vec![Vec::new(); zip_len],
        };
        let mut all_ok = true;
        for (pointer, values) in &request.zip.0 {
            if check("zip", pointer, values, &mut problems) {
                zipped.pointers.push(pointer);
                for (k, v) in values.iter().enumerate() {
                    zipped.values[k].push(v.clone());
                }
            } else {
                all_ok = false;
            }
        }
        if all_ok && lengths.iter().all(|n| *n == zip_len) {
            axes.push(zipped);
        }
    }
    if !request.seeds.is_empty() {
        count = times(count, request.seeds.len() as u64);
        let has_random = request
            .base
            .get("random_particles")
            .is_some_and(Value::is_object);
        if !has_random {
            problems.push(problem(
                "/seeds",
                format!(
                    "a seed sets {SEED_POINTER}, the only seeded field of the case format, and \
                     the base has no random_particles section; nothing else in a case is \
                     random, so a seed would change nothing"
                ),
            ));
        } else if seen.iter().any(|s| s == SEED_POINTER) {
            problems.push(problem(
                "/seeds",
                format!("{SEED_POINTER} is set twice (by seeds and by grid or zip)"),
            ));
        } else {
            axes.push(Axis {
                pointers: vec![SEED_POINTER],
                values: request
                    .seeds
                    .iter()
                    .map(|s| vec![Value::from(*s)])
                    .collect(),
            });
        }
    }
    let window = match request.window {
        None => SweepWindow {
            t_from: None,
            last_fraction: Some(DEFAULT_LAST_FRACTION),
        },
        Some(w) => {
            match (w.t_from, w.last_fraction) {
                (Some(_), Some(_)) => {
                    problems.push(problem("/window", "give t_from or last_fraction, not both"))
                }
                (Some(t), None) if !(t.is_finite() && t >= 0.0) => problems.push(problem(
                    "/window/t_from",
                    format!("t_from must be a finite time >= 0; got {t}"),
                )),
                (None, Some(f)) if !(f > 0.0 && f <= 1.0) => problems.push(problem(
                    "/window/last_fraction",
                    format!("last_fraction must be in (0, 1]; got {f}"),
                )),
                _ => {}
            }
            match w {
                SweepWindow {
                    t_from: None,
                    last_fraction: None,
                } => SweepWindow {
                    t_from: None,
                    last_fraction: Some(DEFAULT_LAST_FRACTION),
                },
                w => w,
            }
        }
    };
    if count > MAX_SWEEP_MEMBERS {
        let shown = if count == u64::MAX {
            "more than 18446744073709551615".to_string()
        } else {
            count.to_string()
        };
        problems.push(problem(
            "",
            format!("the sweep has {shown} members; at most {MAX_SWEEP_MEMBERS} are allowed"),
        ));
    }
    // Each member stores its case: a large base times many members is refused before any
    // member is built.
    let base_bytes = serde_json::to_string(&request.base).map_or(0, |t| t.len() as u64);
    let case_bytes = times(count, base_bytes);
    if count <= MAX_SWEEP_MEMBERS && case_bytes > MAX_SWEEP_CASE_BYTES {
        problems.push(problem(
            "",
            format!(
                "{count} members of a {base_bytes}-byte case would store {case_bytes} bytes of \
                 cases; at most {MAX_SWEEP_CASE_BYTES} are allowed per sweep"
            ),
        ));
    }
    let mut parameters: Vec<String> = request.grid.0.iter().map(|(p, _)| p.clone()).collect();
    parameters.extend(request.zip.0.iter().map(|(p, _)| p.clone()));
    if !request.seeds.is_empty() {
        parameters.push(SEED_POINTER.to_string());
    }
    // Members are expanded when there are not too many and the base is a document, with the
    // axes that are sound: a member's own problems are listed beside the request's.
    let mut members = Vec::new();
    let mut refused_members = 0u64;
    if (1..=MAX_SWEEP_MEMBERS).contains(&count)
        && case_bytes <= MAX_SWEEP_CASE_BYTES
        && request.base.is_object()
    {
        let sizes: Vec<usize> = axes.iter().map(|a| a.values.len()).collect();
        let expanded: usize = sizes.iter().product();
        for index in 0..expanded {
            // Mixed radix, the first axis slowest.
            let mut rest = index;
            let mut digits = vec![0usize; sizes.len()];
            for (d, size) in digits.iter_mut().zip(&sizes).rev() {
                *d = rest % size;
                rest /= size;
            }
            let mut doc = request.base.clone();
            let mut params = Map::new();
            for (axis, digit) in axes.iter().zip(&digits) {
                for (pointer, value) in axis.pointers.iter().zip(&axis.values[*digit]) {
                    // Checked on the first value above; an index is the same for every value.
                    if set_pointer(&mut doc, pointer, value.clone()).is_ok() {
                        params.insert((*pointer).to_string(), value.clone());
                    }
                }
            }
            let text = serde_json::to_string(&doc).expect("a JSON value serialises");
            let label = || {
                let values: Vec<String> =
                    params.iter().map(|(p, v)| format!("{p} = {v}")).collect();
                if values.is_empty() {
                    format!("member {index}")
                } else {
                    format!("member {index} ({})", values.join(", "))
                }
            };
            match prepare_case(&text) {
                Ok(prepared) => {
                    if let Some(t_from) = window.t_from
                        && t_from > prepared.t_end
                    {
                        refused_members += 1;
                        problems.push(problem(
                            "/window/t_from",
                            format!(
                                "{}: t_from = {t_from} is past its t_end = {}, so its window \
                                 holds no sample",
                                label(),
                                prepared.t_end
                            ),
                        ));
                    }
                    members.push((params, prepared));
                }
                Err(ps) => {
                    refused_members += 1;
                    for p in ps {
                        problems.push(problem(
                            format!("/base{}", p.pointer),
                            format!("{}: {}", label(), p.message),
                        ));
                    }
                }
            }
        }
    }
    if problems.is_empty() {
        return Ok(Expanded {
            parameters,
            window,
            members,
        });
    }
    if problems.len() > MAX_LISTED_PROBLEMS {
        let left = problems.len() - MAX_LISTED_PROBLEMS;
        problems.truncate(MAX_LISTED_PROBLEMS);
        problems.push(problem(
            "",
            format!(
                "{left} more problem(s) not listed (at most {MAX_LISTED_PROBLEMS} are); \
                 {refused_members} member(s) refused in all"
            ),
        ));
    }
    Err(problems)
}

fn invalid_sweep(problems: Vec<FieldProblem>) -> ApiError {
    let detail = match problems.len() {
        1 => "the sweep cannot be run: 1 problem".to_string(),
        n => format!("the sweep cannot be run: {n} problems"),
    };
    ApiError::Unprocessable {
        detail,
        problems,
        kind: "invalid-sweep",
    }
}

/// The view of a sweep: counts (from `members` when given, else from the store).
async fn view(
    state: &AppState,
    row: SweepRow,
    members: Option<Vec<SweepMemberRow>>,
) -> Result<SweepView, ApiError> {
    let mut counts = SweepCounts::default();
    match &members {
        Some(members) => members.iter().for_each(|m| counts.add(m.run.state)),
        None => {
            for (s, n) in state.store.sweep_counts(row.id).await? {
                for _ in 0..n {
                    counts.add(s);
                }
            }
        }
    }
    let members = members.map(|ms| {
        ms.into_iter()
            .map(|m| SweepMember {
                index: m.index,
                run_id: m.run.id,
                state: m.run.state,
                params: m.run.sweep.map(|s| s.params).unwrap_or_default(),
                href: format!("/v1/runs/{}", m.run.id),
            })
            .collect()
    });
    Ok(SweepView {
        id: row.id,
        name: row.name,
        owner: row.owner,
        created_at: rfc3339(row.created_at),
        parameters: row.parameters,
        window: row.window,
        member_count: row.member_count,
        counts,
        members,
        links: SweepLinks::of(row.id),
    })
}

/// The sweep `raw` if it exists and `auth` may see it (404 otherwise).
async fn visible_sweep(state: &AppState, auth: &Auth, raw: &str) -> Result<SweepRow, ApiError> {
    let id = canonical_id(raw).ok_or_else(|| ApiError::NotFound(format!("no sweep {raw:?}")))?;
    match state.store.sweep(id).await? {
        Some(row) if auth.may_see(&row.owner) => Ok(row),
        _ => Err(ApiError::NotFound(format!("no sweep {id}"))),
    }
}

/// Submit a sweep.
///
/// Every member is parsed, validated and planned as a run before anything is stored; a sweep
/// with any problem (an unknown pointer, a member that cannot run, more than 10 000 members)
/// is refused whole, every problem listed (at most 1000, then a count). Each member becomes an
/// ordinary run that names its sweep (`RunView.sweep`).
#[utoipa::path(
    post,
    path = "/v1/sweeps",
    tag = "sweeps",
    request_body = SweepRequest,
    params(
        ("Idempotency-Key" = Option<String>, Header,
            description = "Same key and same request: the same sweep back; same key, other request: 422"),
    ),
    responses(
        (status = 202, description = "Every member queued (or the sweep an earlier request with the same key made)",
            body = SweepView, headers(("Location" = String, description = "/v1/sweeps/{id}"))),
        (status = 400, description = "Not JSON", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not submit", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Every problem of the sweep and its members", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn submit_sweep(
    State(state): State<AppState>,
    auth: Auth,
    req: Request,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let key = idempotency_key(req.headers())?;
    require_json(req.headers())?;
    let bytes = body_bytes(req, state.config.max_body_bytes).await?;
    let request: SweepRequest = parse_json(&bytes)?;
    let request_json = serde_json::to_string(&request).expect("a request serialises");
    let request_hash = format!("blake3:{}", blake3::hash(request_json.as_bytes()).to_hex());
    // Up to 10 000 members to validate and plan: off the async threads.
    let expanded = tokio::task::spawn_blocking(move || expand(&request).map(|e| (e, request)))
        .await
        .map_err(|e| ApiError::Internal(format!("expanding a sweep: {e}")))?;
    let (expanded, request) = expanded.map_err(invalid_sweep)?;
    let members: Vec<NewMember> = expanded
        .members
        .into_iter()
        .map(|(params, p)| NewMember {
            name: p.name,
            case_json: p.case_json,
            case_hash: p.case_hash,
            request_hash: p.request_hash,
            memory_bytes: p.memory_bytes,
            params_json: serde_json::to_string(&params).expect("a map serialises"),
        })
        .collect();
    let count = members.len();
    let new = NewSweep {
        owner: auth.0.name.clone(),
        name: request.name.clone(),
        request_json,
        request_hash,
        parameters_json: serde_json::to_string(&expanded.parameters).expect("serialises"),
        window_json: serde_json::to_string(&expanded.window).expect("serialises"),
        idempotency_key: key,
        members,
    };
    let (row, created) = state.store.submit_sweep(new).await?;
    if created {
        for _ in 0..count {
            state.metrics.run_submitted();
        }
        state.queued.notify_waiters();
        tracing::info!(sweep_id = row.id, members = count, "sweep submitted");
    }
    let id = row.id;
    let members = state.store.sweep_members(id).await?;
    let body = view(&state, row, Some(members)).await?;
    let mut response = (StatusCode::ACCEPTED, Json(body)).into_response();
    response.headers_mut().insert(
        header::LOCATION,
        HeaderValue::from_str(&format!("/v1/sweeps/{id}")).expect("ascii"),
    );
    Ok(response)
}

/// The page of the sweep list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub(crate) struct SweepListQuery {
    /// `next_cursor` of the previous page.
    cursor: Option<String>,
    /// Page size, 1 to 100 (default 50).
    limit: Option<String>,
}

fn query_problem(parameter: &str, message: String) -> ApiError {
    ApiError::BadRequest {
        detail: format!("bad query parameter `{parameter}`"),
        problems: vec![problem(format!("/{parameter}"), message)],
    }
}

/// List sweeps, newest first, with their counts (not their members).
///
/// Users see their own sweeps; admins see every sweep.
#[utoipa::path(
    get,
    path = "/v1/sweeps",
    tag = "sweeps",
    params(SweepListQuery),
    responses(
        (status = 200, description = "A page of sweeps", body = SweepList),
        (status = 400, description = "Bad cursor or limit", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not list sweeps", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn list_sweeps(
    State(state): State<AppState>,
    auth: Auth,
    query: Result<Query<SweepListQuery>, QueryRejection>,
) -> Result<Json<SweepList>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Query(q) = query.map_err(|e| ApiError::bad_request(e.body_text()))?;
    let before_id = q
        .cursor
        .as_deref()
        .map(|c| {
            canonical_id(c).ok_or_else(|| query_problem("cursor", format!("{c:?} is not a cursor")))
        })
        .transpose()?;
    let limit = match q.limit.as_deref() {
        None => 50,
        Some(s) => s
            .parse::<u32>()
            .ok()
            .filter(|n| (1..=100).contains(n))
            .ok_or_else(|| query_problem("limit", format!("{s:?} is not in 1..=100")))?,
    };
    let owner = (auth.0.role != Role::Admin).then_some(auth.0.name.as_str());
    let rows = state.store.sweeps(owner, before_id, limit).await?;
    let next_cursor = (rows.len() == limit as usize)
        .then(|| rows.last().map(|r| r.id.to_string()))
        .flatten();
    let mut sweeps = Vec::with_capacity(rows.len());
    for row in rows {
        sweeps.push(view(&state, row, None).await?);
    }
    Ok(Json(SweepList {
        sweeps,
        next_cursor,
    }))
}

/// One sweep: counts by state and every member with its parameters.
#[utoipa::path(
    get,
    path = "/v1/sweeps/{id}",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 200, description = "The sweep", body = SweepView),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read sweeps", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such sweep visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn get_sweep(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Json<SweepView>, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_sweep(&state, &auth, &raw).await?;
    let members = state.store.sweep_members(row.id).await?;
    Ok(Json(view(&state, row, Some(members)).await?))
}

/// What a sweep action answers: the members it changed and the sweep after it.
async fn action(state: &AppState, row: SweepRow, runs: Vec<i64>) -> Result<Response, ApiError> {
    let members = state.store.sweep_members(row.id).await?;
    let sweep = view(state, row, Some(members)).await?;
    Ok((StatusCode::ACCEPTED, Json(SweepAction { runs, sweep })).into_response())
}

/// Cancel every unfinished member of a sweep (idempotent).
///
/// A queued member is cancelled at once; a running one is flagged and its worker stops within
/// one heartbeat; finished members are left as they are.
#[utoipa::path(
    post,
    path = "/v1/sweeps/{id}/cancel",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 202, description = "The members it changed and the sweep after the request", body = SweepAction),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not cancel", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such sweep visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn cancel_sweep(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_sweep(&state, &auth, &raw).await?;
    let changed = state.store.cancel_sweep(row.id).await?;
    for id in &changed {
        state.changed(*id);
    }
    action(&state, row, changed).await
}

async fn requeue(
    state: &AppState,
    auth: &Auth,
    raw: &str,
    how: SweepRequeue,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let row = visible_sweep(state, auth, raw).await?;
    let changed = state.store.requeue_sweep(row.id, how).await?;
    if !changed.is_empty() {
        state.queued.notify_waiters();
    }
    for id in &changed {
        state.changed(*id);
    }
    action(state, row, changed).await
}

/// Queue every cancelled member of a sweep again (idempotent: none left, nothing changes).
///
/// Each continues from its newest checkpoint as a new attempt of the same run, or starts
/// again from t = 0 where it has none.
#[utoipa::path(
    post,
    path = "/v1/sweeps/{id}/resume",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 202, description = "The members queued again and the sweep after the request", body = SweepAction),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not resume", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such sweep visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn resume_sweep(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    let Path(raw) = path.map_err(path_error)?;
    requeue(&state, &auth, &raw, SweepRequeue::Resume).await
}

/// Queue every failed member of a sweep again (idempotent: none left, nothing changes).
///
/// Each continues from its newest checkpoint as a new attempt of the same run, or starts
/// again from t = 0 where it has none. Cancelled members are left alone (`resume` takes them).
#[utoipa::path(
    post,
    path = "/v1/sweeps/{id}/retry-failed",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 202, description = "The members queued again and the sweep after the request", body = SweepAction),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not retry", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such sweep visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn retry_failed(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    let Path(raw) = path.map_err(path_error)?;
    requeue(&state, &auth, &raw, SweepRequeue::RetryFailed).await
}

/// The terminal metrics of a member, from its progress samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Metrics {
    /// Simulated time of the last sample.
    pub(crate) t_final: Option<f64>,
    /// Start of the window.
    pub(crate) t_from: f64,
    /// Samples in the window.
    pub(crate) samples: usize,
    /// Final and time-averaged values: mean |p_z|, mean |y_p|, wall shear stress, N1.
    pub(crate) final_values: [Option<f64>; 4],
    /// The time averages over the window.
    pub(crate) averages: [Option<f64>; 4],
}

/// The samples of the run's current trajectory: a resumed or restarted attempt reports
/// again from an earlier time, and its samples replace those of the attempt before from
/// that time on.
pub(crate) fn trajectory(samples: Vec<ProgressSample>) -> Vec<ProgressSample> {
    let mut out: Vec<ProgressSample> = Vec::with_capacity(samples.len());
    for s in samples {
        while out.last().is_some_and(|last| last.sample.t >= s.sample.t) {
            out.pop();
        }
        out.push(s);
    }
    out
}

/// The final values and the time averages over the samples at `t >= t_from` (the
/// trapezoidal rule between the first and the last of them; one sample: its value).
pub(crate) fn metrics(samples: &[ProgressSample], t_from: f64) -> Metrics {
    let pick = |s: &ProgressSample| {
        [
            s.mean_abs_pz,
            s.mean_abs_yp,
            Some(s.sample.wall_shear_stress),
            Some(s.sample.n1),
        ]
    };
    let window: Vec<&ProgressSample> = samples.iter().filter(|s| s.sample.t >= t_from).collect();
    let mut averages = [None; 4];
    for (q, avg) in averages.iter_mut().enumerate() {
        let points: Vec<(f64, f64)> = window
            .iter()
            .filter_map(|s| pick(s)[q].map(|v| (s.sample.t, v)))
            .collect();
        *avg = match points.as_slice() {
            [] => None,
            [(_, v)] => Some(*v),
            [first, .., last] => {
                let area: f64 = points
                    .windows(2)
                    .map(|w| 0.5 * (w[0].1 + w[1].1) * (w[1].0 - w[0].0))
                    .sum();
                Some(area / (last.0 - first.0))
            }
        };
    }
    Metrics {
        t_final: samples.last().map(|s| s.sample.t),
        t_from,
        samples: window.len(),
        final_values: samples.last().map_or([None; 4], pick),
        averages,
    }
}

/// A CSV field: quoted when it holds a comma, a quote or a line break.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

fn csv_value(value: Option<&Value>) -> String {
    match value {
        None => String::new(),
        Some(Value::String(s)) => csv_field(s),
        Some(v) => csv_field(&v.to_string()),
    }
}

fn csv_number(x: Option<f64>) -> String {
    x.map_or_else(String::new, |x| x.to_string())
}

/// Seconds the run's attempts held a lease, summed (a running attempt up to now); `None`
/// before its first attempt.
fn wall_seconds(attempts: &[shearflow_protocol::AttemptView]) -> Option<f64> {
    if attempts.is_empty() {
        return None;
    }
    let now = now_ms();
    let ms: i64 = attempts
        .iter()
        .filter_map(|a| {
            let start = parse_rfc3339(&a.started_at)?;
            let end = a.ended_at.as_deref().and_then(parse_rfc3339).unwrap_or(now);
            Some((end - start).max(0))
        })
        .sum();
    Some(ms as f64 / 1000.0)
}

/// The summary's columns after the parameters.
const SUMMARY_COLUMNS: [&str; 15] = [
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
    "outcome",
];

/// One row per member: its parameters, state, wall time and terminal metrics, as CSV.
///
/// Columns: `member`, `run_id`, one per parameter (its pointer), then `state`, `attempts`,
/// `wall_seconds`, `t_final`, `window_t_from`, `window_samples`, the final and time-averaged
/// (`avg_`) mean |p_z|, mean |y_p|, wall shear stress and N1, and `outcome` (the reason a
/// member ended). The metrics come from the member's stored progress samples; those of an
/// unfinished member are its values so far; a quantity the run does not have (|p_z| without
/// a particle) is empty.
#[utoipa::path(
    get,
    path = "/v1/sweeps/{id}/summary.csv",
    tag = "sweeps",
    params(("id" = i64, Path, description = "Sweep id")),
    responses(
        (status = 200, description = "One row per member", content_type = "text/csv", body = String),
        (status = 401, description = "No or unknown token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Role may not read sweeps", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "No such sweep visible to this token", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = []), ()),
)]
pub(crate) async fn summary(
    State(state): State<AppState>,
    auth: Auth,
    path: Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    auth.require(&[Role::User, Role::Admin])?;
    let Path(raw) = path.map_err(path_error)?;
    let row = visible_sweep(&state, &auth, &raw).await?;
    let members = state.store.sweep_members(row.id).await?;
    let mut header: Vec<String> = vec!["member".into(), "run_id".into()];
    header.extend(row.parameters.iter().map(|p| csv_field(p)));
    header.extend(SUMMARY_COLUMNS.iter().map(|c| c.to_string()));
    let mut out = header.join(",");
    out.push('\n');
    for m in members {
        let run = &m.run;
        let attempts = state.store.attempts(run.id).await?;
        let samples = trajectory(state.store.progress_samples(run.id).await?);
        let t_end = ResolvedCase::from_json_str(&run.case_json)
            .map(|c| c.t_end)
            .map_err(|e| ApiError::Internal(format!("run {}: stored case: {e}", run.id)))?;
        let t_from = match row.window {
            SweepWindow {
                t_from: Some(t), ..
            } => t,
            SweepWindow {
                last_fraction: f, ..
            } => t_end * (1.0 - f.unwrap_or(DEFAULT_LAST_FRACTION)),
        };
        let metrics = metrics(&samples, t_from);
        let params = run.sweep.as_ref().map(|s| &s.params);
        let mut fields: Vec<String> = vec![m.index.to_string(), run.id.to_string()];
        fields.extend(
            row.parameters
                .iter()
                .map(|p| csv_value(params.and_then(|ps| ps.get(p)))),
        );
        fields.push(run.state.as_str().to_string());
        fields.push(run.attempt.to_string());
        fields.push(csv_number(wall_seconds(&attempts)));
        fields.push(csv_number(metrics.t_final));
        fields.push(metrics.t_from.to_string());
        fields.push(metrics.samples.to_string());
        for q in 0..4 {
            fields.push(csv_number(metrics.final_values[q]));
            fields.push(csv_number(metrics.averages[q]));
        }
        let outcome = run.outcome.as_ref().map(|o| {
            serde_json::to_value(o)
                .ok()
                .and_then(|v| v["reason"].as_str().map(str::to_owned))
                .unwrap_or_default()
        });
        fields.push(csv_field(outcome.as_deref().unwrap_or("")));
        out.push_str(&fields.join(","));
        out.push('\n');
    }
    let mut response = out.into_response();
    let h = response.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static("text/csv"));
    h.insert(
        header::CONTENT_DISPOSITION,
        HeaderValue::from_str(&format!(
            "attachment; filename=\"sweep-{}-summary.csv\"",
            row.id
        ))
        .expect("ascii"),
    );
    Ok(response)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t: f64, pz: Option<f64>, tau: f64) -> ProgressSample {
        ProgressSample {
            sample: shearflow_protocol::Sample {
                t,
                wall_shear_stress: tau,
                n1: 2.0 * tau,
                ..Default::default()
            },
            mean_abs_pz: pz,
            ..Default::default()
        }
    }

    #[test]
    fn time_averages_use_the_trapezoidal_rule_over_the_window() {
        let s: Vec<_> = [0.0, 1.0, 2.0, 3.0, 4.0]
            .iter()
            .map(|&t| sample(t, Some(t), 1.0 + t * t))
            .collect();
        let m = metrics(&s, 2.0);
        assert_eq!(m.samples, 3);
        assert_eq!(m.t_final, Some(4.0));
        assert_eq!(m.final_values[0], Some(4.0));
        assert_eq!(m.averages[0], Some(3.0));
        // tau = 5, 10, 17: (7.5 + 13.5) / 2.
        assert_eq!(m.averages[2], Some(10.5));
        assert_eq!(m.averages[3], Some(21.0));
        // No particle: no |y_p|.
        assert_eq!(m.final_values[1], None);
        assert_eq!(m.averages[1], None);
        let one = metrics(&s, 4.0);
        assert_eq!(one.averages[0], Some(4.0));
        assert_eq!(metrics(&s, 5.0).averages[0], None);
    }

    #[test]
    fn a_later_attempt_replaces_the_samples_from_where_it_restarted() {
        let s = vec![
            sample(0.0, None, 1.0),
            sample(1.0, None, 2.0),
            sample(2.0, None, 3.0),
            sample(1.0, None, 20.0),
            sample(2.0, None, 30.0),
        ];
        let t: Vec<f64> = trajectory(s)
            .iter()
            .map(|s| s.sample.wall_shear_stress)
            .collect();
        assert_eq!(t, [1.0, 20.0, 30.0]);
    }

    #[test]
    fn set_pointer_creates_sections_but_not_list_elements() {
        let mut doc = serde_json::json!({"fluid": {"de": 1.0}, "particles": [{"a": 0.2}]});
        set_pointer(&mut doc, "/fluid/de", 2.0.into()).unwrap();
        set_pointer(&mut doc, "/numerics/cells", 8.into()).unwrap();
        set_pointer(&mut doc, "/particles/0/a", 0.3.into()).unwrap();
        assert_eq!(doc["fluid"]["de"], 2.0);
        assert_eq!(doc["numerics"]["cells"], 8);
        assert_eq!(doc["particles"][0]["a"], 0.3);
        assert!(set_pointer(&mut doc, "/particles/1/a", 0.3.into()).is_err());
        let mut bare = serde_json::json!({});
        assert!(set_pointer(&mut bare, "/particles/0/a", 0.3.into()).is_err());
        // The dry run agrees with the setter.
        let doc = serde_json::json!({"fluid": {"de": 1.0}, "particles": [{"a": 0.2}]});
        for (pointer, ok) in [
            ("/fluid/de", true),
            ("/numerics/cells", true),
            ("/particles/0/a", true),
            ("/particles/0", true),
            ("/particles/1/a", false),
            ("/fluid/de/x", false),
            ("/random_particles/seed", true),
        ] {
            assert_eq!(check_settable(&doc, pointer).is_ok(), ok, "{pointer}");
            let mut copy = doc.clone();
            assert_eq!(
                set_pointer(&mut copy, pointer, 1.into()).is_ok(),
                ok,
                "{pointer}"
            );
        }
        assert!(check_settable(&serde_json::json!({}), "/particles/0/a").is_err());
    }

    #[test]
    fn csv_fields_are_quoted_only_when_needed() {
        assert_eq!(csv_field("giesekus"), "giesekus");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"x\""), "\"say \"\"x\"\"\"");
        assert_eq!(
            csv_value(Some(&serde_json::json!([0.0, 0.1, 0.0]))),
            "\"[0.0,0.1,0.0]\""
        );
    }
}
