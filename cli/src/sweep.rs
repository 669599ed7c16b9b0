//! `shearflow sweep CASE --set fluid.de=1.5,1.8,2 --set numerics.cells=64,96 [--watch]`: a
//! parameter sweep submitted to a server (`POST /v1/sweeps`), followed to its end on request;
//! `shearflow sweeps` lists them, and `sweep-cancel`, `sweep-resume`, `sweep-retry-failed` act
//! on every member of one.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::Value;
use shearflow_api::Case;
use shearflow_protocol::{
    Parameters, SweepAction, SweepCounts, SweepList, SweepRequest, SweepView, SweepWindow,
};

use crate::client::{Client, ServerArgs, printable, refused, runtime};
use crate::out::{eoutln, outln};

#[derive(Args, Debug)]
pub(crate) struct SweepArgs {
    /// The base case file (TOML or JSON).
    case: PathBuf,
    /// A parameter of the product: `FIELD=V1,V2,...`, FIELD dotted (`fluid.de`,
    /// `particles.0.a`) or a JSON pointer (`/fluid/de`); each value is read as JSON where it
    /// is (`2`, `1.5`, `[0.25,0,0.25]`, `"x"`), else as a string (`oldroyd-b`). Repeatable;
    /// the first varies slowest.
    #[arg(long = "set", value_name = "FIELD=V1,V2,...")]
    set: Vec<String>,
    /// A parameter that goes in lockstep with the other --zip ones (same syntax, all lists of
    /// one length).
    #[arg(long = "zip", value_name = "FIELD=V1,V2,...")]
    zip: Vec<String>,
    /// Seeds (`1,2,3`): each multiplies the members and sets random_particles.seed.
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// A name for the sweep.
    #[arg(long)]
    name: Option<String>,
    /// The summary's time averages start at this simulated time (default: the last half of
    /// each member's t_end).
    #[arg(long, conflicts_with = "window_fraction")]
    window_from: Option<f64>,
    /// The summary's time averages cover the last this fraction of each member's t_end.
    #[arg(long)]
    window_fraction: Option<f64>,
    /// Sent as Idempotency-Key: submitting again with the same key gives the same sweep.
    #[arg(long)]
    idempotency_key: Option<String>,
    /// Follow the members' states until every one has ended (exit 0 when all succeeded, 3
    /// when any failed, 130 when any was cancelled and none failed).
    #[arg(long)]
    watch: bool,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct SweepsArgs {
    /// At most this many sweeps (newest first), 1 to 100.
    #[arg(long, default_value_t = 50)]
    limit: u32,
    /// Print the JSON page instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Args, Debug)]
pub(crate) struct SweepIdArgs {
    /// The sweep id.
    sweep: i64,
    #[command(flatten)]
    server: ServerArgs,
}

/// What `sweep-cancel`, `sweep-resume` and `sweep-retry-failed` ask of the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SweepVerb {
    /// Cancel every unfinished member.
    Cancel,
    /// Queue every cancelled member again.
    Resume,
    /// Queue every failed member again.
    RetryFailed,
}

impl SweepVerb {
    /// The path segment of the action (`/v1/sweeps/{id}/…`).
    fn path(self) -> &'static str {
        match self {
            SweepVerb::Cancel => "cancel",
            SweepVerb::Resume => "resume",
            SweepVerb::RetryFailed => "retry-failed",
        }
    }

    /// What happened to the members it changed.
    fn done(self) -> &'static str {
        match self {
            SweepVerb::Cancel => "cancelled (a running one stops within one heartbeat)",
            SweepVerb::Resume | SweepVerb::RetryFailed => "queued again",
        }
    }
}

/// `fluid.de` (or `/fluid/de`) as a JSON pointer.
fn pointer_of(field: &str) -> String {
    if field.starts_with('/') {
        return field.to_string();
    }
    field
        .split('.')
        .map(|t| format!("/{}", t.replace('~', "~0").replace('/', "~1")))
        .collect()
}

/// Splits `V1,V2,...` at the commas outside brackets, braces and quotes.
fn split_values(list: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let (mut depth, mut quoted, mut start) = (0i32, false, 0);
    let bytes = list.as_bytes();
    for (i, &b) in bytes.iter().enumerate() {
        match b {
            b'"' if i == 0 || bytes[i - 1] != b'\\' => quoted = !quoted,
            b'[' | b'{' if !quoted => depth += 1,
            b']' | b'}' if !quoted => depth -= 1,
            b',' if !quoted && depth == 0 => {
                out.push(&list[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    out.push(&list[start..]);
    out
}

/// One `FIELD=V1,V2,...` as a pointer and its values.
fn parameter(spec: &str) -> Result<(String, Vec<Value>)> {
    let Some((field, list)) = spec.split_once('=') else {
        bail!("{spec:?}: write FIELD=V1,V2,... (e.g. fluid.de=1.5,1.8,2)");
    };
    let field = field.trim();
    if field.is_empty() {
        bail!("{spec:?}: no field before `=`");
    }
    let values = split_values(list)
        .into_iter()
        .map(|v| {
            let v = v.trim();
            serde_json::from_str::<Value>(v).unwrap_or_else(|_| Value::String(v.to_string()))
        })
        .collect();
    Ok((pointer_of(field), values))
}

fn counts_line(id: i64, c: &SweepCounts) -> String {
    format!(
        "sweep {id}: {} queued, {} running, {} succeeded, {} failed, {} cancelled",
        c.queued, c.running, c.succeeded, c.failed, c.cancelled
    )
}

pub(crate) fn sweep(args: &SweepArgs) -> Result<ExitCode> {
    let case = match Case::from_path(&args.case) {
        Ok(case) => case,
        Err(e) if !e.problems().is_empty() => {
            eoutln!("{}: {e}", args.case.display());
            return Ok(ExitCode::from(2));
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", args.case.display())),
    };
    let base: Value = serde_json::from_str(&case.canonical_json()).context("the case as JSON")?;
    let grid = args
        .set
        .iter()
        .map(|s| parameter(s))
        .collect::<Result<Vec<_>>>()
        .context("--set")?;
    let zip = args
        .zip
        .iter()
        .map(|s| parameter(s))
        .collect::<Result<Vec<_>>>()
        .context("--zip")?;
    let window =
        (args.window_from.is_some() || args.window_fraction.is_some()).then_some(SweepWindow {
            t_from: args.window_from,
            last_fraction: args.window_fraction,
        });
    let request = SweepRequest {
        base,
        grid: Parameters(grid),
        zip: Parameters(zip),
        seeds: args.seeds.clone(),
        name: args.name.clone(),
        window,
    };
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let mut req = client
            .req(reqwest::Method::POST, "/v1/sweeps")
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .body(serde_json::to_string(&request)?);
        if let Some(key) = &args.idempotency_key {
            req = req.header("idempotency-key", key);
        }
        let response = client.send(req).await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let sweep: SweepView = response.json().await.context("reading the answer")?;
        outln!("{}", sweep.id)?;
        eoutln!(
            "sweep {} of {} member(s) over {}: {}{}",
            sweep.id,
            sweep.member_count,
            if sweep.parameters.is_empty() {
                "no parameter".to_string()
            } else {
                printable(&sweep.parameters.join(", ")).into_owned()
            },
            client.base,
            sweep.links.this
        );
        if !args.watch {
            return Ok(ExitCode::SUCCESS);
        }
        watch(&client, sweep).await
    })
}

/// `shearflow sweeps`: a page of sweeps, newest first, with their counts.
pub(crate) fn sweeps(args: &SweepsArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let req = client
            .req(reqwest::Method::GET, "/v1/sweeps")
            .query(&[("limit", args.limit.to_string())]);
        let response = client.send(req).await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let page: SweepList = response.json().await.context("reading the sweeps")?;
        if args.json {
            outln!("{}", serde_json::to_string_pretty(&page)?)?;
            return Ok(ExitCode::SUCCESS);
        }
        outln!(
            "{:>6}  {:>7}  {:>6} {:>7} {:>9} {:>6} {:>9}  {:<24}  {:<32}  NAME",
            "ID",
            "MEMBERS",
            "QUEUED",
            "RUNNING",
            "SUCCEEDED",
            "FAILED",
            "CANCELLED",
            "CREATED",
            "PARAMETERS"
        )?;
        for sweep in &page.sweeps {
            let c = sweep.counts;
            outln!(
                "{:>6}  {:>7}  {:>6} {:>7} {:>9} {:>6} {:>9}  {:<24}  {:<32}  {}",
                sweep.id,
                sweep.member_count,
                c.queued,
                c.running,
                c.succeeded,
                c.failed,
                c.cancelled,
                printable(&sweep.created_at),
                printable(&sweep.parameters.join(",")),
                printable(sweep.name.as_deref().unwrap_or(""))
            )?;
        }
        Ok(ExitCode::SUCCESS)
    })
}

/// `shearflow sweep-cancel|sweep-resume|sweep-retry-failed ID`: the action on every member;
/// prints the runs it changed (one id a line) on stdout, and the sweep's counts after it.
pub(crate) fn act(args: &SweepIdArgs, verb: SweepVerb) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let client = Client::new(&args.server)?;
        let path = format!("/v1/sweeps/{}/{}", args.sweep, verb.path());
        let response = client
            .send(client.req(reqwest::Method::POST, &path))
            .await?;
        if !response.status().is_success() {
            return refused(response).await;
        }
        let action: SweepAction = response.json().await.context("reading the answer")?;
        for run in &action.runs {
            outln!("{run}")?;
        }
        eoutln!(
            "sweep {}: {} member(s) {}",
            action.sweep.id,
            action.runs.len(),
            verb.done()
        );
        eoutln!("{}", counts_line(action.sweep.id, &action.sweep.counts));
        Ok(ExitCode::SUCCESS)
    })
}

/// Polls the sweep until every member has ended, printing its counts when they change.
async fn watch(client: &Client, mut sweep: SweepView) -> Result<ExitCode> {
    let mut last: Option<SweepCounts> = None;
    let mut failures = 0u32;
    loop {
        if last != Some(sweep.counts) {
            eoutln!("{}", counts_line(sweep.id, &sweep.counts));
            last = Some(sweep.counts);
        }
        if sweep.counts.terminal() >= sweep.member_count {
            eoutln!(
                "sweep {} ended; its summary: {}{}",
                sweep.id,
                client.base,
                sweep.links.summary
            );
            let c = sweep.counts;
            return Ok(if c.failed > 0 {
                ExitCode::from(3)
            } else if c.cancelled > 0 {
                ExitCode::from(130)
            } else {
                ExitCode::SUCCESS
            });
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
        let path = format!("/v1/sweeps/{}", sweep.id);
        match client.send(client.req(reqwest::Method::GET, &path)).await {
            Ok(r) if r.status().is_success() => {
                failures = 0;
                sweep = r.json().await.context("reading the sweep")?;
            }
            Ok(r) => return refused(r).await,
            Err(e) => {
                failures += 1;
                if failures > 30 {
                    return Err(e);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_specs_become_pointers_and_json_values() {
        let (p, v) = parameter("fluid.de=1.5,1.8,2").unwrap();
        assert_eq!(p, "/fluid/de");
        assert_eq!(v, [Value::from(1.5), Value::from(1.8), Value::from(2)]);
        let (p, v) = parameter("/fluid/model=giesekus,oldroyd-b").unwrap();
        assert_eq!(p, "/fluid/model");
        assert_eq!(v, [Value::from("giesekus"), Value::from("oldroyd-b")]);
        let (p, v) = parameter("particles.0.position=[0.25,0,0.25],[0.25,0.1,0.25]").unwrap();
        assert_eq!(p, "/particles/0/position");
        assert_eq!(v.len(), 2);
        assert_eq!(v[1], serde_json::json!([0.25, 0.1, 0.25]));
        assert!(parameter("fluid.de").is_err());
        assert!(parameter("=1").is_err());
    }
}
