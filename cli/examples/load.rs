//! Load client for a running shearflow service (issue 4, "Load"): the same load, checks and
//! JSON result as `bench/load/load.py`, in Rust, so that on a small shared machine the client
//! takes less of the CPU it shares with the server and the workers (the Python client used
//! about as much CPU as the server during the submit phase).
//!
//! N submissions (`POST /v1/runs`) from C concurrent clients, each with its own keep-alive
//! connection, closed loop (the next request as soon as the previous answer is read), while S
//! SSE subscribers each follow every k-th submitted run (`GET /v1/runs/{id}/events`, no
//! `Last-Event-ID`, so from event 1) until its `end` event. Afterwards every followed run's log
//! is replayed in full and compared with what the live subscriber received: same ids, kinds
//! and data, ids 1..n with no gap or repeat, `end` last.
//!
//! Submit latency is from sending the request to having read the whole 202 body. An error is
//! any non-2xx answer, any connection or protocol error, any stream that ends without `end`.
//! Everything is bounded by `--deadline`. Loopback URLs only.
//!
//! ```sh
//! cargo build --release -p shearflow --example load
//! bench/load/run.sh target/release/shearflow --client target/release/examples/load
//! ```

use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, HashMap};
use std::rc::Rc;
use std::time::{Duration, Instant};

use clap::Parser;
use futures_util::StreamExt;
use serde_json::{Value, json};

#[derive(Parser, Debug, Clone)]
#[command(about = "Load client for a running shearflow service")]
struct Args {
    #[arg(long)]
    url: String,
    #[arg(long, default_value_t = 1000)]
    submissions: usize,
    #[arg(long, default_value_t = 50)]
    clients: usize,
    #[arg(long, default_value_t = 200)]
    subscribers: usize,
    /// Seconds for the whole load.
    #[arg(long, default_value_t = 600.0)]
    deadline: f64,
    #[arg(long, default_value_t = 8)]
    cells: u32,
    #[arg(long, default_value_t = 0.5)]
    lx: f64,
    #[arg(long, default_value_t = 0.05)]
    t_end: f64,
    #[arg(long, default_value_t = 0.01)]
    sample_every: f64,
    /// Write the result here as JSON.
    #[arg(long)]
    json: Option<String>,
}

/// One SSE event: (id, event, data).
type Ev = (Option<String>, String, String);

fn case_json(i: usize, a: &Args) -> String {
    json!({
        "name": format!("load-{i}"),
        "domain": {"lx": a.lx, "ly": 1.0, "lz": a.lx},
        "flow": {"re": 0.5},
        "fluid": {"model": "newtonian"},
        "numerics": {"cells": a.cells},
        "run": {"t_end": a.t_end, "sample_every": a.sample_every},
    })
    .to_string()
}

/// Nearest-rank percentile (p in 0..100) of a non-empty sorted list.
fn pct(sorted: &[f64], p: f64) -> f64 {
    let n = sorted.len();
    let k = ((p / 100.0 * n as f64).ceil() as isize - 1).clamp(0, n as isize - 1) as usize;
    sorted[k]
}

fn round2(x: f64) -> f64 {
    (x * 100.0).round() / 100.0
}

fn summary_ms(xs: &[f64]) -> Value {
    if xs.is_empty() {
        return Value::Null;
    }
    let mut s = xs.to_vec();
    s.sort_by(f64::total_cmp);
    json!({
        "n": s.len(),
        "p50_ms": round2(pct(&s, 50.0) * 1e3),
        "p90_ms": round2(pct(&s, 90.0) * 1e3),
        "p99_ms": round2(pct(&s, 99.0) * 1e3),
        "max_ms": round2(s[s.len() - 1] * 1e3),
        "mean_ms": round2(s.iter().sum::<f64>() / s.len() as f64 * 1e3),
    })
}

#[derive(Default)]
struct Stats {
    submit_lat: Vec<f64>,
    submit_err: Vec<String>,
    sse_connect_lat: Vec<f64>,
    sse_err: Vec<String>,
    open_streams: usize,
    peak_streams: usize,
    live: BTreeMap<i64, Vec<Ev>>,
    outcomes: HashMap<i64, String>,
    last_end: Option<Instant>,
}

/// Reads a whole event stream; returns the events and whether it ended with `end`.
async fn read_sse(resp: reqwest::Response, deadline: Instant) -> Result<(Vec<Ev>, bool), String> {
    let mut events = Vec::new();
    let (mut id, mut kind, mut data): (Option<String>, String, Vec<String>) =
        (None, "message".into(), Vec::new());
    let mut saw_end = false;
    let mut buf: Vec<u8> = Vec::new();
    let mut stream = resp.bytes_stream();
    loop {
        let chunk = match tokio::time::timeout_at(deadline.into(), stream.next()).await {
            Err(_) => return Err("deadline while reading the stream".into()),
            Ok(None) => break,
            Ok(Some(Err(e))) => return Err(format!("reading the stream: {e}")),
            Ok(Some(Ok(c))) => c,
        };
        buf.extend_from_slice(&chunk);
        while let Some(nl) = buf.iter().position(|b| *b == b'\n') {
            let raw: Vec<u8> = buf.drain(..=nl).collect();
            let line = std::str::from_utf8(&raw[..nl])
                .map_err(|e| format!("not UTF-8: {e}"))?
                .trim_end_matches('\r');
            if line.is_empty() {
                if !data.is_empty() || id.is_some() {
                    let ev = (id.take(), std::mem::take(&mut kind), data.join("\n"));
                    if saw_end {
                        return Err(format!("event after `end`: {:?} {}", ev.0, ev.1));
                    }
                    saw_end = ev.1 == "end";
                    events.push(ev);
                }
                id = None;
                kind = "message".into();
                data.clear();
                continue;
            }
            if line.starts_with(':') {
                continue; // keep-alive comment
            }
            let (field, value) = line.split_once(':').unwrap_or((line, ""));
            let value = value.strip_prefix(' ').unwrap_or(value);
            match field {
                "id" => id = Some(value.to_owned()),
                "event" => kind = value.to_owned(),
                "data" => data.push(value.to_owned()),
                "retry" => {}
                other => return Err(format!("unknown SSE field {other:?}")),
            }
        }
    }
    Ok((events, saw_end))
}

fn check_ids(events: &[Ev]) -> Vec<String> {
    let mut problems = Vec::new();
    let ids: Option<Vec<i64>> = events
        .iter()
        .map(|e| e.0.as_deref().and_then(|s| s.parse().ok()))
        .collect();
    let Some(ids) = ids else {
        return vec!["non-integer id".into()];
    };
    if ids.is_empty() {
        return vec!["no events".into()];
    }
    if ids[0] != 1 {
        problems.push(format!("first id {}, not 1", ids[0]));
    }
    for w in ids.windows(2) {
        if w[1] == w[0] {
            problems.push(format!("repeat of id {}", w[0]));
        } else if w[1] != w[0] + 1 {
            problems.push(format!("gap {} -> {}", w[0], w[1]));
        }
    }
    if events[events.len() - 1].1 != "end" {
        problems.push(format!(
            "last event is {:?}, not end",
            events[events.len() - 1].1
        ));
    }
    problems
}

async fn follow(
    client: reqwest::Client,
    url: Rc<str>,
    run_id: i64,
    stats: Rc<RefCell<Stats>>,
    deadline: Instant,
) {
    let t0 = Instant::now();
    let sent = client
        .get(format!("{url}/v1/runs/{run_id}/events"))
        .header("accept", "text/event-stream")
        .send();
    let resp = match tokio::time::timeout_at(deadline.into(), sent).await {
        Err(_) => {
            stats
                .borrow_mut()
                .sse_err
                .push(format!("{run_id}: deadline before headers"));
            return;
        }
        Ok(Err(e)) => {
            stats.borrow_mut().sse_err.push(format!("{run_id}: {e}"));
            return;
        }
        Ok(Ok(r)) => r,
    };
    stats
        .borrow_mut()
        .sse_connect_lat
        .push(t0.elapsed().as_secs_f64());
    if resp.status() != 200 {
        let status = resp.status();
        let body = resp.text().await.unwrap_or_default();
        stats.borrow_mut().sse_err.push(format!(
            "{run_id}: HTTP {status}: {}",
            body.chars().take(200).collect::<String>()
        ));
        return;
    }
    let ctype = resp
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned();
    if !ctype.starts_with("text/event-stream") {
        stats
            .borrow_mut()
            .sse_err
            .push(format!("{run_id}: content-type {ctype:?}"));
        return;
    }
    {
        let mut s = stats.borrow_mut();
        s.open_streams += 1;
        s.peak_streams = s.peak_streams.max(s.open_streams);
    }
    let read = read_sse(resp, deadline).await;
    let mut s = stats.borrow_mut();
    s.open_streams -= 1;
    match read {
        Err(e) => s.sse_err.push(format!("{run_id}: {e}")),
        Ok((events, saw_end)) => {
            let last = events.last().map(|e| e.2.clone());
            s.live.insert(run_id, events);
            s.last_end = Some(Instant::now());
            if !saw_end {
                s.sse_err
                    .push(format!("{run_id}: stream closed without an `end` event"));
            } else if let Some(last) = last {
                s.outcomes.insert(run_id, last);
            }
        }
    }
}

async fn scrape_metrics(
    client: &reqwest::Client,
    url: &str,
) -> Result<HashMap<String, f64>, String> {
    let resp = client
        .get(format!("{url}/metrics"))
        .send()
        .await
        .map_err(|e| format!("/metrics: {e}"))?;
    if resp.status() != 200 {
        return Err(format!("/metrics: HTTP {}", resp.status()));
    }
    let text = resp.text().await.map_err(|e| format!("/metrics: {e}"))?;
    Ok(text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| {
            let (name, value) = l.rsplit_once(' ')?;
            Some((name.to_owned(), value.parse().ok()?))
        })
        .collect())
}

async fn run(args: Args) -> Result<Value, String> {
    let url: Rc<str> = args.url.trim_end_matches('/').into();
    let host = reqwest::Url::parse(&url)
        .map_err(|e| format!("--url: {e}"))?
        .host_str()
        .unwrap_or("")
        .to_owned();
    if !matches!(host.as_str(), "127.0.0.1" | "localhost" | "[::1]") {
        return Err(format!("refusing to load {host:?}: loopback only"));
    }
    let start = Instant::now();
    let deadline = start + Duration::from_secs_f64(args.deadline);
    let follow_every = (args.submissions / args.subscribers).max(1);
    let stats = Rc::new(RefCell::new(Stats::default()));
    let misc = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .map_err(|e| e.to_string())?;
    let sub_client = reqwest::Client::builder()
        .connect_timeout(Duration::from_secs(10))
        .build()
        .map_err(|e| e.to_string())?;
    let health = misc
        .get(format!("{url}/healthz"))
        .send()
        .await
        .map_err(|e| format!("/healthz: {e}"))?;
    if health.status() != 200 {
        return Err(format!("/healthz answered {}", health.status()));
    }
    let before = scrape_metrics(&misc, &url).await?;
    let bodies: Vec<String> = (0..args.submissions).map(|i| case_json(i, &args)).collect();
    let bodies = Rc::new(bodies);

    let counter = Rc::new(Cell::new(0usize));
    let followers: Rc<RefCell<Vec<tokio::task::JoinHandle<()>>>> = Rc::default();
    let t_submit = Instant::now();
    let mut submitters = Vec::new();
    for _ in 0..args.clients {
        // One client, so one keep-alive connection, per submitter (as separate clients).
        let client = reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .connect_timeout(Duration::from_secs(10))
            .pool_max_idle_per_host(1)
            .build()
            .map_err(|e| e.to_string())?;
        let (url, counter, stats, bodies, followers, sub_client) = (
            url.clone(),
            counter.clone(),
            stats.clone(),
            bodies.clone(),
            followers.clone(),
            sub_client.clone(),
        );
        let subscribers = args.subscribers;
        submitters.push(tokio::task::spawn_local(async move {
            loop {
                let i = counter.get();
                if i >= bodies.len() {
                    return;
                }
                counter.set(i + 1);
                let t0 = Instant::now();
                let answer = async {
                    let resp = client
                        .post(format!("{url}/v1/runs"))
                        .header("content-type", "application/json")
                        .body(bodies[i].clone())
                        .send()
                        .await
                        .map_err(|e| e.to_string())?;
                    let status = resp.status();
                    let text = resp.text().await.map_err(|e| e.to_string())?;
                    Ok::<_, String>((status, text))
                }
                .await;
                let dt = t0.elapsed().as_secs_f64();
                let (status, text) = match answer {
                    Ok(a) => a,
                    Err(e) => {
                        stats.borrow_mut().submit_err.push(format!("{i}: {e}"));
                        continue;
                    }
                };
                if !status.is_success() {
                    stats.borrow_mut().submit_err.push(format!(
                        "{i}: HTTP {status}: {}",
                        text.chars().take(200).collect::<String>()
                    ));
                    continue;
                }
                stats.borrow_mut().submit_lat.push(dt);
                let id = serde_json::from_str::<Value>(&text)
                    .ok()
                    .and_then(|v| v["id"].as_i64());
                let Some(id) = id else {
                    stats
                        .borrow_mut()
                        .submit_err
                        .push(format!("{i}: no id in {text:.200}"));
                    continue;
                };
                if i % follow_every == 0 && followers.borrow().len() < subscribers {
                    let task = tokio::task::spawn_local(follow(
                        sub_client.clone(),
                        url.clone(),
                        id,
                        stats.clone(),
                        deadline,
                    ));
                    followers.borrow_mut().push(task);
                }
            }
        }));
    }
    for s in submitters {
        s.await.map_err(|e| e.to_string())?;
    }
    let submit_wall = t_submit.elapsed().as_secs_f64();
    // The server's writer during the submit phase (the workers' writes included).
    let at_submit_end = scrape_metrics(&misc, &url).await?;
    let n_followers = followers.borrow().len();
    eprintln!(
        "load: {} submitted in {submit_wall:.2} s, {} errors; {n_followers} subscribers following",
        stats.borrow().submit_lat.len(),
        stats.borrow().submit_err.len()
    );
    let tasks: Vec<_> = followers.borrow_mut().drain(..).collect();
    for t in tasks {
        t.await.map_err(|e| e.to_string())?;
    }
    let t_followed = Instant::now();

    // Then for the whole queue to drain (bounded by the deadline).
    let mut drained = None;
    while Instant::now() < deadline {
        let m = scrape_metrics(&misc, &url).await?;
        let active = m.get("shearflow_runs{state=\"queued\"}").unwrap_or(&0.0)
            + m.get("shearflow_runs{state=\"running\"}").unwrap_or(&0.0);
        if active == 0.0 {
            drained = Some(Instant::now());
            break;
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }

    // Full replay of every followed run, compared with the live stream (20 at a time).
    let live: Vec<(i64, Vec<Ev>)> = stats
        .borrow()
        .live
        .iter()
        .map(|(k, v)| (*k, v.clone()))
        .collect();
    let replay_deadline = deadline + Duration::from_secs(30);
    let mut mismatches: Vec<(i64, Vec<String>)> = Vec::new();
    let mut replay_errors: Vec<(i64, String)> = Vec::new();
    let mut replays = futures_util::stream::iter(live.into_iter().map(|(run_id, live)| {
        let misc = misc.clone();
        let url = url.clone();
        async move {
            let got = async {
                let resp = misc
                    .get(format!("{url}/v1/runs/{run_id}/events"))
                    .send()
                    .await
                    .map_err(|e| format!("replay: {e}"))?;
                if resp.status() != 200 {
                    return Err(format!("replay HTTP {}", resp.status()));
                }
                read_sse(resp, replay_deadline).await
            }
            .await;
            (run_id, live, got)
        }
    }))
    .buffer_unordered(20);
    while let Some((run_id, live, got)) = replays.next().await {
        match got {
            Err(e) => replay_errors.push((run_id, e)),
            Ok((events, saw_end)) => {
                let mut problems = check_ids(&live);
                if !saw_end {
                    problems.push("replay without end".into());
                }
                if events != live {
                    problems.push(format!(
                        "live stream ({} events) differs from the replay ({} events)",
                        live.len(),
                        events.len()
                    ));
                }
                if !problems.is_empty() {
                    mismatches.push((run_id, problems));
                }
            }
        }
    }
    let after = scrape_metrics(&misc, &url).await?;

    let s = stats.borrow();
    let delta = |name: &str| after.get(name).unwrap_or(&0.0) - before.get(name).unwrap_or(&0.0);
    let during =
        |name: &str| at_submit_end.get(name).unwrap_or(&0.0) - before.get(name).unwrap_or(&0.0);
    let submit_phase = json!({
        "write_batches": during("shearflow_write_batches_total"),
        "writes": during("shearflow_writes_total"),
        "write_run_s": during("shearflow_write_batch_seconds_sum{phase=\"run\"}"),
        "write_commit_s": during("shearflow_write_batch_seconds_sum{phase=\"commit\"}"),
        "leases_granted": during("shearflow_leases_granted_total"),
    });
    let k_cnt = "shearflow_http_requests_total{method=\"POST\",route=\"/v1/runs\",status=\"202\"}";
    let k_sum = "shearflow_http_request_duration_seconds_sum{method=\"POST\",route=\"/v1/runs\",status=\"202\"}";
    let server_submit =
        (delta(k_cnt) > 0.0).then(|| (delta(k_sum) / delta(k_cnt) * 1e6).round() / 1e3);
    let non2xx: BTreeMap<&String, f64> = after
        .iter()
        .filter(|(k, v)| {
            k.starts_with("shearflow_http_requests_total")
                && !(k.contains("status=\"2") || k.contains("status=\"3"))
                && **v - before.get(*k).unwrap_or(&0.0) > 0.0
        })
        .map(|(k, v)| (k, *v))
        .collect();
    let bad: Vec<i64> = mismatches
        .iter()
        .map(|m| m.0)
        .chain(replay_errors.iter().map(|e| e.0))
        .collect();
    let complete = s
        .live
        .keys()
        .filter(|r| s.outcomes.contains_key(r) && !bad.contains(r))
        .count();
    let errors = s.submit_err.len() + s.sse_err.len() + replay_errors.len();
    let mut outcomes: BTreeMap<String, u64> = BTreeMap::new();
    for data in s.outcomes.values() {
        let key = match serde_json::from_str::<Value>(data) {
            Ok(d) => format!("{}/{}", d["state"].as_str().unwrap_or("?"), d["outcome"]),
            Err(_) => "unparsable".into(),
        };
        *outcomes.entry(key).or_default() += 1;
    }
    let mut sorted = s.submit_lat.clone();
    sorted.sort_by(f64::total_cmp);
    let p99_ok = !sorted.is_empty() && pct(&sorted, 99.0) < 0.050;
    let counts: Vec<usize> = s.live.values().map(Vec::len).collect();
    let per_run = if counts.is_empty() {
        Value::Null
    } else {
        json!({
            "min": counts.iter().min(),
            "max": counts.iter().max(),
            "total": counts.iter().sum::<usize>(),
        })
    };
    let examples: Vec<String> = s
        .submit_err
        .iter()
        .chain(s.sse_err.iter())
        .cloned()
        .chain(replay_errors.iter().map(|(r, e)| format!("{r}: {e}")))
        .take(10)
        .collect();
    let mut result = json!({
        "client": "rust (cli/examples/load.rs)",
        "url": &*url,
        "submissions": args.submissions,
        "clients": args.clients,
        "subscribers": n_followers,
        "case": serde_json::from_str::<Value>(&case_json(0, &args)).unwrap_or(Value::Null),
        "submit": summary_ms(&s.submit_lat),
        "submit_wall_s": (submit_wall * 1e3).round() / 1e3,
        "submit_rate_per_s": (s.submit_lat.len() as f64 / submit_wall * 10.0).round() / 10.0,
        "server_mean_submit_ms": server_submit,
        "sse_connect": summary_ms(&s.sse_connect_lat),
        "peak_open_streams_client": s.peak_streams,
        "followed_runs_ended_after_s": round2(
            (s.last_end.unwrap_or(t_followed) - t_submit).as_secs_f64()),
        "queue_drained_after_s": drained.map(|d| round2((d - t_submit).as_secs_f64())),
        "errors": {
            "total": errors,
            "submit": s.submit_err.len(),
            "sse": s.sse_err.len(),
            "replay": replay_errors.len(),
            "examples": examples,
        },
        "sse_complete": complete,
        "sse_incomplete": n_followers - complete,
        "sse_mismatches": mismatches.iter().take(10).map(|(r, p)| json!([r, p])).collect::<Vec<_>>(),
        "events_per_followed_run": per_run,
        "followed_outcomes": outcomes,
        "runs_by_state_at_end": after.iter()
            .filter(|(k, _)| k.starts_with("shearflow_runs{"))
            .map(|(k, v)| (k.split('"').nth(1).unwrap_or("?").to_owned(), *v as i64))
            .collect::<BTreeMap<_, _>>(),
        "server": {
            "leases_granted": delta("shearflow_leases_granted_total"),
            "leases_expired": delta("shearflow_leases_expired_total"),
            "stale_lease_writes": delta("shearflow_stale_lease_writes_total"),
            "progress_samples": delta("shearflow_progress_samples_total"),
            "write_batches": delta("shearflow_write_batches_total"),
            "writes": delta("shearflow_writes_total"),
            "non_2xx_3xx_responses": non2xx,
            "during_submit_phase": submit_phase,
        },
        "target": {
            "zero_errors": errors == 0,
            "p99_submit_under_50ms": p99_ok,
            "every_subscriber_every_event": complete == args.subscribers,
        },
        "elapsed_s": round2(start.elapsed().as_secs_f64()),
    });
    let met = result["target"]
        .as_object()
        .is_some_and(|t| t.values().all(|v| v.as_bool() == Some(true)));
    result["target"]["met"] = json!(met);
    Ok(result)
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    if !(args.subscribers > 0 && args.subscribers <= args.submissions && args.clients > 0) {
        eprintln!("load: need 0 < subscribers <= submissions and clients > 0");
        return std::process::ExitCode::from(2);
    }
    if args.submissions > 100_000 || args.deadline > 3600.0 {
        eprintln!("load: bounded loads only: at most 100000 submissions and a 3600 s deadline");
        return std::process::ExitCode::from(2);
    }
    // One thread: the client should take as little as possible of the cores it shares.
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("load: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let local = tokio::task::LocalSet::new();
    let json_path = args.json.clone();
    match local.block_on(&rt, run(args)) {
        Ok(result) => {
            let text = serde_json::to_string_pretty(&result).unwrap_or_default();
            println!("{text}");
            if let Some(path) = json_path
                && let Err(e) = std::fs::write(&path, text + "\n")
            {
                eprintln!("load: writing {path}: {e}");
                return std::process::ExitCode::FAILURE;
            }
            if result["target"]["met"] == json!(true) {
                std::process::ExitCode::SUCCESS
            } else {
                std::process::ExitCode::FAILURE
            }
        }
        Err(e) => {
            eprintln!("load: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
