//! `shearflow submit`, `watch`, `cancel`, `resume`, `runs`, `fetch`: the lab's client of the
//! service.

use std::borrow::Cow;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use futures_util::StreamExt;
use indicatif::{ProgressBar, ProgressStyle};
use shearflow_api::Case;
use shearflow_protocol::{
    ArtifactList, ArtifactView, CheckpointEvent, LogEvent, ProblemDetails, RunEvent, RunList,
    RunState, RunStorage, RunView, SseMessage, SseParser,
};

use crate::out::{eoutln, outln};

#[derive(Args, Debug)]
pub(crate) struct ServerArgs {
    /// The server.
    #[arg(
        long,
        env = "SHEARFLOW_SERVER",
        default_value = "http://127.0.0.1:8640"
    )]
    pub(crate) server: String,
    /// Bearer token (needed once the server has tokens).
    #[arg(long, env = "SHEARFLOW_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<String>,
}

#[derive(Args, Debug)]
pub(crate) struct SubmitArgs {
    /// The case file (TOML or JSON).
    case: PathBuf,
    /// Sent as Idempotency-Key: submitting again with the same key gives the same run.
    #[arg(long)]
    idempotency_key: Option<String>,
    /// Follow the run's progress after submitting.
    #[arg(long)]
    watch: bool,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct WatchArgs {
    /// The run id.
    run: i64,
    /// No progress bar: print each event as a JSON line instead.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct CancelArgs {
    /// The run id.
    run: i64,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct ResumeArgs {
    /// The run id (cancelled or failed, with a checkpoint).
    run: i64,
    /// Start the run again from t = 0 when it stored no checkpoint (e.g. cancelled while
    /// still queued), instead of refusing.
    #[arg(long)]
    or_start: bool,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct ExtendArgs {
    /// The run id (succeeded, cancelled or failed, with a checkpoint before its end).
    run: i64,
    /// The new end, later than the run's.
    #[arg(long)]
    t_end: f64,
    /// Sent as Idempotency-Key: extending again with the same key gives the same run.
    #[arg(long)]
    idempotency_key: Option<String>,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct FetchArgs {
    /// The run id.
    run: i64,
    /// Artifacts to download (`series.csv`, `provenance.json`, a checkpoint's name); all
    /// when none is named.
    names: Vec<String>,
    /// Directory to write them into (created if missing); default `./run-<id>/`.
    #[arg(long)]
    dir: Option<PathBuf>,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct RunsArgs {
    /// Only runs in this state.
    #[arg(long)]
    state: Option<String>,
    /// At most this many runs (newest first).
    #[arg(long, default_value_t = 50)]
    limit: u32,
    /// Print the JSON page instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    server: ServerArgs,
}

pub(crate) struct Client {
    http: reqwest::Client,
    pub(crate) base: String,
    token: Option<String>,
}

impl Client {
    pub(crate) fn new(args: &ServerArgs) -> Result<Self> {
        Ok(Self {
            http: reqwest::Client::builder()
                .connect_timeout(Duration::from_secs(10))
                .build()?,
            base: args.server.trim_end_matches('/').to_owned(),
            token: args.token.clone(),
        })
    }

    pub(crate) fn req(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let r = self.http.request(method, format!("{}{path}", self.base));
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    /// A JSON `POST` to `path`, with `Idempotency-Key` where one is given.
    pub(crate) fn post_json(
        &self,
        path: &str,
        body: String,
        idempotency_key: Option<&str>,
    ) -> reqwest::RequestBuilder {
        let req = self
            .req(reqwest::Method::POST, path)
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .body(body);
        match idempotency_key {
            Some(key) => req.header("idempotency-key", key),
            None => req,
        }
    }

    pub(crate) async fn send(&self, req: reqwest::RequestBuilder) -> Result<reqwest::Response> {
        req.send()
            .await
            .with_context(|| format!("cannot reach the server at {}", self.base))
    }
}

/// Text from the server made safe for a terminal: control characters (C0, DEL, C1: ESC starts
/// the sequences that recolour, retitle or clear a terminal) and the bidirectional overrides
/// are written as `\u{1b}`, and a backslash as `\\`, so that nothing a user named a run (or
/// a server sent) acts on the terminal, and the escaped text reads back unambiguously.
pub(crate) fn printable(text: &str) -> Cow<'_, str> {
    let unsafe_char = |c: char| {
        c.is_control()
            || c == '\\'
            || matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
    };
    if !text.chars().any(unsafe_char) {
        return Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            c if unsafe_char(c) => {
                let _ = write!(out, "\\u{{{:x}}}", u32::from(c));
            }
            c => out.push(c),
        }
    }
    Cow::Owned(out)
}

/// Prints a problem answer; returns the exit code for it.
pub(crate) async fn refused(response: reqwest::Response) -> Result<ExitCode> {
    let status = response.status();
    let text = response.text().await.unwrap_or_default();
    match serde_json::from_str::<ProblemDetails>(&text) {
        Ok(p) => {
            eoutln!(
                "{} {}: {}",
                p.status,
                printable(&p.title),
                printable(&p.detail)
            );
            for problem in &p.problems {
                let at = if problem.pointer.is_empty() {
                    "(document)"
                } else {
                    &problem.pointer
                };
                eoutln!("  {}: {}", printable(at), printable(&problem.message));
            }
        }
        Err(_) => eoutln!("the server answered {status}: {}", printable(&text)),
    }
    Ok(ExitCode::from(if status.as_u16() == 422 { 2 } else { 1 }))
}

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

pub(crate) fn submit(args: &SubmitArgs) -> Result<ExitCode> {
    let case = match Case::from_path(&args.case) {
        Ok(case) => case,
        Err(e) if !e.problems().is_empty() => {
            eoutln!("{}: {e}", args.case.display());
            return Ok(ExitCode::from(2));
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", args.case.display())),
    };
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let req = client.post_json(
            "/v1/runs",
            case.canonical_json(),
            args.idempotency_key.as_deref(),
        );
        let response = client.send(req).await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let run: RunView = response.json().await.context("reading the answer")?;
        outln!("{}", run.id)?;
        eoutln!(
            "run {} {}: {}{}",
            run.id,
            run.state.as_str(),
            client.base,
            run.links.this
        );
        for w in &run.warnings {
            eoutln!(
                "  warning: {}: {}",
                printable(&w.pointer),
                printable(&w.message)
            );
        }
        // The estimate is for the server's fastest calibrated worker; a server that cannot
        // give one does not fail the submit.
        match crate::estimate::ask_server(&client, &case).await {
            Ok(Ok(view)) => {
                for line in shearflow_runner::describe_estimate(&view.estimate).lines() {
                    eoutln!("  {}", printable(line));
                }
                if let Some(note) = &view.note {
                    eoutln!("  note: {}", printable(note));
                }
            }
            Ok(Err(response)) => {
                eoutln!(
                    "  estimate: none (the server answered {})",
                    response.status()
                )
            }
            Err(e) => eoutln!("  estimate: none ({e:#})"),
        }
        if args.watch {
            follow(&client, run.id, false).await
        } else {
            Ok(ExitCode::SUCCESS)
        }
    })
}

pub(crate) fn watch(args: &WatchArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        follow(&client, args.run, args.json).await
    })
}

/// Exit code of a finished run: 0 succeeded, 3 failed, 130 cancelled.
fn exit_for(state: RunState) -> ExitCode {
    match state {
        RunState::Succeeded => ExitCode::SUCCESS,
        RunState::Cancelled => ExitCode::from(130),
        _ => ExitCode::from(3),
    }
}

/// Follows a run's events to its end, reconnecting with Last-Event-ID when the stream drops.
async fn follow(client: &Client, run_id: i64, json: bool) -> Result<ExitCode> {
    let response = client
        .send(client.req(reqwest::Method::GET, &format!("/v1/runs/{run_id}")))
        .await?;
    if !response.status().is_success() {
        return refused(response).await;
    }
    let run: RunView = response.json().await.context("reading the answer")?;
    // The case's `run.t_end`; absent only where the stored case does not read back, and then
    // the bar shows the simulated time against 1.
    let t_end = run.t_end.filter(|t| *t > 0.0).unwrap_or(1.0);
    let bar = if json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(1000)
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {wide_bar} {percent}% {msg}")
            .expect("valid template"),
    );
    bar.set_message(format!("run {run_id}"));
    if let Some(storage) = &run.storage {
        say(
            &bar,
            json,
            &format!("run {run_id}: {}", storage_line(storage)),
        );
    }
    let mut last: Option<i64> = None;
    let mut failures = 0u32;
    // The state of the `end` event last received, if nothing came after it.
    let mut ended: Option<RunState> = None;
    loop {
        let mut req = client.req(reqwest::Method::GET, &format!("/v1/runs/{run_id}/events"));
        if let Some(id) = last {
            req = req.header("last-event-id", id.to_string());
        }
        let response = match req.send().await {
            Ok(r) if r.status().is_success() => r,
            Ok(r) => {
                bar.finish_and_clear();
                return refused(r).await;
            }
            Err(e) => {
                failures += 1;
                if failures > 30 {
                    bail!("lost the server: {e}");
                }
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
        };
        let mut parser = SseParser::default();
        let mut body = response.bytes_stream();
        while let Some(chunk) = body.next().await {
            let Ok(chunk) = chunk else { break };
            failures = 0;
            for message in parser.feed(&chunk) {
                if let Some(seq) = message.seq() {
                    last = Some(seq);
                }
                // Events of kinds this build does not know are skipped (newer servers).
                let Ok(event) = LogEvent::from_parts(&message.event, &message.data) else {
                    continue;
                };
                ended = None;
                if json {
                    outln!("{}", json_line(&message)?)?;
                }
                let event = match event {
                    LogEvent::Run(e) => e,
                    LogEvent::Checkpoint(c) => {
                        say(&bar, json, &checkpoint_line(run_id, &c));
                        continue;
                    }
                };
                match event {
                    RunEvent::Progress(p) => {
                        let s = &p.sample;
                        bar.set_position(((s.t / t_end).clamp(0.0, 1.0) * 1000.0) as u64);
                        bar.set_message(format!(
                            "run {run_id}: t = {:.4}/{t_end}, step {}, wall stress {:.5}, N1 {:.5}",
                            s.t, s.step, s.wall_shear_stress, s.n1
                        ));
                    }
                    RunEvent::State(change) => {
                        say(
                            &bar,
                            json,
                            &format!(
                                "run {run_id}: {} ({}, attempt {})",
                                change.to.as_str(),
                                printable(&change.reason),
                                change.attempt
                            ),
                        );
                    }
                    RunEvent::CancelRequested(_) => {
                        say(&bar, json, &format!("run {run_id}: cancel requested"))
                    }
                    RunEvent::Artifact(a) => say(
                        &bar,
                        json,
                        &format!(
                            "run {run_id}: stored {} ({} bytes, {})",
                            printable(&a.name),
                            a.bytes,
                            printable(&a.blake3)
                        ),
                    ),
                    // Not necessarily the last: a resumed run's log goes on after the end of
                    // the attempt it resumes, and the server then keeps the stream open.
                    RunEvent::End(end) => {
                        let outcome = serde_json::to_string(&end.outcome)?;
                        say(
                            &bar,
                            json,
                            &format!("run {run_id} {}: {outcome}", end.state.as_str()),
                        );
                        ended = Some(end.state);
                    }
                }
            }
        }
        // The server closes the stream after an `end` event with nothing after it.
        if let Some(state) = ended {
            bar.finish_and_clear();
            return Ok(exit_for(state));
        }
        // The stream ended without the end event: reconnect after the last id seen.
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The line `watch --json` prints for an event: `{"id", "event", "data"}`, serialised here
/// (the server's text is never passed through), so it is one line of valid JSON whatever the
/// server sent, with every control character escaped: serde_json escapes U+0000 to U+001F,
/// and [`escape_controls`] the rest (DEL, the C1 controls) and the bidi overrides.
fn json_line(message: &SseMessage) -> Result<String> {
    let data: serde_json::Value =
        serde_json::from_str(&message.data).context("reading an event's data")?;
    let id = match (message.seq(), &message.id) {
        (Some(seq), _) => serde_json::Value::from(seq),
        (None, Some(id)) => serde_json::Value::from(id.as_str()),
        (None, None) => serde_json::Value::Null,
    };
    let line = serde_json::json!({ "id": id, "event": message.event, "data": data });
    Ok(escape_controls(&serde_json::to_string(&line)?))
}

/// `json` (serialised by serde_json) with the characters [`printable`] escapes that serde_json
/// leaves raw written as `\uXXXX`. Outside its strings JSON is ASCII, so each one is in a
/// string, where the escape means the same character.
fn escape_controls(json: &str) -> String {
    let mut out = String::with_capacity(json.len());
    for c in json.chars() {
        if c.is_control() || matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}') {
            let _ = write!(out, "\\u{:04x}", u32::from(c));
        } else {
            out.push(c);
        }
    }
    out
}

/// One line of `watch` on stderr, above the bar (not in `--json` mode, which prints every
/// event on stdout). `ProgressBar::println` would drop it when stderr is not a terminal.
fn say(bar: &ProgressBar, json: bool, line: &str) {
    if !json {
        bar.suspend(|| eoutln!("{line}"));
    }
}

/// The line `watch` prints for a checkpoint event.
fn checkpoint_line(run_id: i64, event: &CheckpointEvent) -> String {
    match event {
        CheckpointEvent::Checkpoint(c) => format!(
            "run {run_id}: checkpoint {} (step {}, t = {}, {} bytes, attempt {})",
            printable(&c.name),
            c.step,
            c.t,
            c.bytes,
            c.attempt
        ),
        CheckpointEvent::CheckpointSkipped(s) => format!(
            "run {run_id}: skipped checkpoint {} (step {}, attempt {}): {}",
            printable(&s.name),
            s.step,
            s.attempt,
            printable(&s.reason)
        ),
        CheckpointEvent::Restored(r) => format!(
            "run {run_id}: attempt {} resumed from {} (step {}, t = {})",
            r.attempt,
            printable(&r.checkpoint.name),
            r.checkpoint.step,
            r.checkpoint.t
        ),
    }
}

pub(crate) fn cancel(args: &CancelArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let response = client
            .send(client.req(
                reqwest::Method::POST,
                &format!("/v1/runs/{}/cancel", args.run),
            ))
            .await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let run: RunView = response.json().await?;
        let note = if run.cancel_requested {
            " (cancel requested: the worker stops within one heartbeat)"
        } else {
            ""
        };
        outln!("run {} {}{note}", run.id, run.state.as_str())?;
        Ok(ExitCode::SUCCESS)
    })
}

pub(crate) fn resume(args: &ResumeArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let response = client
            .send(client.req(
                reqwest::Method::POST,
                &format!(
                    "/v1/runs/{}/resume{}",
                    args.run,
                    if args.or_start {
                        "?from=checkpoint-or-start"
                    } else {
                        ""
                    }
                ),
            ))
            .await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let run: RunView = response.json().await.context("reading the answer")?;
        outln!("run {} {}", run.id, run.state.as_str())?;
        Ok(ExitCode::SUCCESS)
    })
}

/// `POST /v1/runs/{id}/extend`: prints the new run's id on stdout, what it continues on stderr.
pub(crate) fn extend(args: &ExtendArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let body = serde_json::to_string(&shearflow_protocol::ExtendRequest { t_end: args.t_end })
            .context("writing the request")?;
        let req = client.post_json(
            &format!("/v1/runs/{}/extend", args.run),
            body,
            args.idempotency_key.as_deref(),
        );
        let response = client.send(req).await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let run: RunView = response.json().await.context("reading the answer")?;
        outln!("{}", run.id)?;
        eoutln!(
            "run {} {}: run {} continued to t_end = {}: {}{}",
            run.id,
            run.state.as_str(),
            args.run,
            args.t_end,
            client.base,
            run.links.this
        );
        Ok(ExitCode::SUCCESS)
    })
}

/// Whether a name from the server can be a file name in the download directory: one plain
/// component, no control characters (never trust a path from the other side).
fn safe_file_name(name: &str) -> bool {
    !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains(['/', '\\'])
        && !name.chars().any(char::is_control)
}

pub(crate) fn fetch(args: &FetchArgs) -> Result<ExitCode> {
    let dir = args
        .dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("run-{}", args.run)));
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let response = client
            .send(client.req(
                reqwest::Method::GET,
                &format!("/v1/runs/{}/artifacts", args.run),
            ))
            .await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let list: ArtifactList = response.json().await.context("reading the artifact list")?;
        let wanted: Vec<&ArtifactView> = if args.names.is_empty() {
            list.artifacts.iter().collect()
        } else {
            let missing: Vec<&str> = args
                .names
                .iter()
                .filter(|n| !list.artifacts.iter().any(|a| &a.name == *n))
                .map(String::as_str)
                .collect();
            if !missing.is_empty() {
                let have: Vec<String> = list
                    .artifacts
                    .iter()
                    .map(|a| printable(&a.name).into_owned())
                    .collect();
                eoutln!(
                    "run {} has no artifact named {}; it has: {}",
                    args.run,
                    missing
                        .iter()
                        .map(|n| printable(n))
                        .collect::<Vec<_>>()
                        .join(", "),
                    if have.is_empty() {
                        "none".to_string()
                    } else {
                        have.join(", ")
                    }
                );
                return Ok(ExitCode::from(2));
            }
            list.artifacts
                .iter()
                .filter(|a| args.names.contains(&a.name))
                .collect()
        };
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for artifact in wanted {
            if !safe_file_name(&artifact.name) {
                bail!(
                    "the server named an artifact {:?}, which is not a file name",
                    printable(&artifact.name)
                );
            }
            let response = client
                .send(client.req(reqwest::Method::GET, &artifact.href))
                .await?;
            if !response.status().is_success() {
                return refused(response).await;
            }
            let bytes = response
                .bytes()
                .await
                .with_context(|| format!("downloading {}", artifact.name))?;
            let hash = format!("blake3:{}", blake3::hash(&bytes).to_hex());
            if hash != artifact.blake3 {
                bail!(
                    "{}: the download hashes to {hash}, the server listed {}",
                    artifact.name,
                    printable(&artifact.blake3)
                );
            }
            let path = dir.join(&artifact.name);
            let partial = dir.join(format!(".{}.part", artifact.name));
            std::fs::write(&partial, &bytes)
                .with_context(|| format!("writing {}", partial.display()))?;
            std::fs::rename(&partial, &path)
                .with_context(|| format!("writing {}", path.display()))?;
            eoutln!(
                "{} ({} bytes, {})",
                path.display(),
                bytes.len(),
                printable(&artifact.blake3)
            );
            outln!("{}", path.display())?;
        }
        Ok(ExitCode::SUCCESS)
    })
}

pub(crate) fn runs(args: &RunsArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let mut req = client
            .req(reqwest::Method::GET, "/v1/runs")
            .query(&[("limit", args.limit.to_string())]);
        if let Some(state) = &args.state {
            req = req.query(&[("state", state)]);
        }
        let response = client.send(req).await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let page: RunList = response.json().await?;
        if args.json {
            outln!("{}", serde_json::to_string_pretty(&page)?)?;
            return Ok(ExitCode::SUCCESS);
        }
        outln!(
            "{:>6}  {:<10} {:>7}  {:>12}  {:>10}  {:>9}  {:<24}  NAME",
            "ID",
            "STATE",
            "ATTEMPT",
            "T",
            "T_END",
            "ETA",
            "CREATED"
        )?;
        for run in &page.runs {
            let t = run
                .progress
                .map_or_else(|| "-".to_string(), |p| format!("{:.4}", p.sample.t));
            let t_end = run
                .t_end
                .map_or_else(|| "-".to_string(), |t| format!("{t}"));
            outln!(
                "{:>6}  {:<10} {:>7}  {:>12}  {:>10}  {:>9}  {:<24}  {}",
                run.id,
                run.state.as_str(),
                run.attempt,
                t,
                t_end,
                run.eta_seconds.map_or_else(|| "-".to_string(), duration),
                printable(&run.created_at),
                printable(run.name.as_deref().unwrap_or(""))
            )?;
            if let Some(storage) = &run.storage {
                outln!("{:>6}  {}", "", storage_line(storage))?;
            }
        }
        Ok(ExitCode::SUCCESS)
    })
}

/// What a running run waits for (`RunView::storage`), as `runs` and `watch` print it:
/// `waiting for storage: 2 uploads pending since T: last error`, the server's text escaped.
fn storage_line(storage: &RunStorage) -> String {
    let n = storage.pending_uploads;
    format!(
        "waiting for storage: {n} upload{} pending since {}: {}",
        if n == 1 { "" } else { "s" },
        printable(&storage.since),
        printable(&storage.last_error)
    )
}

/// A duration in seconds as the `ETA` column shows it: `45s`, `12m05s`, `3h07m`, `2d04h`.
fn duration(seconds: f64) -> String {
    if !seconds.is_finite() || seconds < 0.0 {
        return "-".into();
    }
    let s = seconds.round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m{:02}s", s / 60, s % 60),
        3600..86400 => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
        _ => format!("{}d{:02}h", s / 86400, s % 86400 / 3600),
    }
}

#[cfg(test)]
mod tests {
    use super::{duration, escape_controls, printable, storage_line};
    use shearflow_protocol::RunStorage;

    #[test]
    fn a_storage_wait_reads_as_one_line_with_the_error_escaped() {
        let mut storage = RunStorage {
            pending_uploads: 2,
            last_error: "507 storage-full: the artifact store is full\u{1b}[2J".into(),
            since: "2026-12-24T13:00:00Z".into(),
            reported_at: "2026-12-24T13:00:10Z".into(),
        };
        assert_eq!(
            storage_line(&storage),
            "waiting for storage: 2 uploads pending since 2026-12-24T13:00:00Z: \
             507 storage-full: the artifact store is full\\u{1b}[2J"
        );
        storage.pending_uploads = 1;
        assert!(storage_line(&storage).starts_with("waiting for storage: 1 upload pending since"));
    }

    #[test]
    fn eta_durations_read_at_a_glance() {
        assert_eq!(duration(44.6), "45s");
        assert_eq!(duration(725.0), "12m05s");
        assert_eq!(duration(3.0 * 3600.0 + 7.0 * 60.0 + 20.0), "3h07m");
        assert_eq!(duration(2.0 * 86400.0 + 4.5 * 3600.0), "2d04h");
        assert_eq!(duration(f64::NAN), "-");
        assert_eq!(duration(-1.0), "-");
    }

    #[test]
    fn escape_controls_keeps_json_valid_and_escapes_what_serde_json_leaves_raw() {
        let text = "a\u{1b}[2J\u{7f}\u{9b}31m\u{202e}é\n";
        let json = escape_controls(&serde_json::to_string(text).unwrap());
        assert_eq!(json, r#""a\u001b[2J\u007f\u009b31m\u202eé\n""#);
        assert_eq!(serde_json::from_str::<String>(&json).unwrap(), text);
    }

    #[test]
    fn printable_escapes_control_characters_and_bidi_overrides_only() {
        assert_eq!(printable("De 1.8, α = 0.2"), "De 1.8, α = 0.2");
        assert_eq!(
            printable("a\u{1b}[2Jb\u{7}\n\u{9b}c"),
            "a\\u{1b}[2Jb\\u{7}\\u{a}\\u{9b}c"
        );
        assert_eq!(printable("x\u{202e}y\u{7f}"), "x\\u{202e}y\\u{7f}");
        // A backslash is doubled, so an escaped name cannot pass for another one.
        assert_eq!(printable("a\\u{1b}"), "a\\\\u{1b}");
        assert!(
            !printable("\u{1b}]0;owned\u{7}")
                .chars()
                .any(char::is_control)
        );
    }
}
