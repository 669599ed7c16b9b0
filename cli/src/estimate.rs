//! `shearflow estimate`: what a case will cost (wall time on a calibrated machine, steps,
//! memory, checkpoint disk use) and how good its result will be (the error class), before it
//! runs; and the calibration file `shearflow bench --calibrate` writes and `validate`, `run`
//! and `worker` read.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;
use shearflow_api::Case;
use shearflow_protocol::{Calibration, Estimate, EstimateView};
use shearflow_runner::{CheckpointPolicy, RunPlan};

use crate::client::{Client, ServerArgs, printable, refused, runtime};
use crate::out::{eoutln, out, outln};

#[derive(Args, Debug)]
pub(crate) struct EstimateArgs {
    /// The case file (TOML or JSON).
    case: PathBuf,
    /// Print one JSON object on stdout: the estimate (`wall_seconds`, null without a
    /// calibration, `steps`, `memory_bytes`, `checkpoint_bytes`, `error_class`, ...), or
    /// `{"problems": [...]}` for a case that cannot run.
    #[arg(long)]
    json: bool,
    /// The calibration to estimate for (default: the one `shearflow bench --calibrate`
    /// writes, if there is one).
    #[arg(long, value_name = "PATH", conflicts_with = "server")]
    calibration: Option<PathBuf>,
    /// Ask this server instead (`POST /v1/estimates`: for its fastest calibrated worker).
    #[arg(long, value_name = "URL")]
    server: Option<String>,
    /// Bearer token for `--server`.
    #[arg(long, env = "SHEARFLOW_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

/// Where the calibration of this machine lives: `$SHEARFLOW_CALIBRATION`, else
/// `$XDG_STATE_HOME/shearflow/calibration.json`, else
/// `~/.local/state/shearflow/calibration.json`.
pub(crate) fn default_calibration_path() -> Result<PathBuf> {
    let var = |name: &str| std::env::var_os(name).filter(|v| !v.is_empty());
    if let Some(p) = var("SHEARFLOW_CALIBRATION") {
        return Ok(PathBuf::from(p));
    }
    let state = match var("XDG_STATE_HOME") {
        Some(s) => PathBuf::from(s),
        None => PathBuf::from(var("HOME").context(
            "no calibration path: set SHEARFLOW_CALIBRATION, XDG_STATE_HOME or HOME, or pass --calibration",
        )?)
        .join(".local/state"),
    };
    Ok(state.join("shearflow").join("calibration.json"))
}

/// Reads and checks a calibration file.
pub(crate) fn read_calibration(path: &Path) -> Result<Calibration> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let calibration: Calibration = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a calibration", path.display()))?;
    let problems = calibration.problems("");
    anyhow::ensure!(
        problems.is_empty(),
        "{} is not a usable calibration: {}",
        path.display(),
        problems
            .iter()
            .map(|p| format!("{}: {}", p.pointer, p.message))
            .collect::<Vec<_>>()
            .join("; ")
    );
    Ok(calibration)
}

/// The calibration at `path` (an error when it cannot be read), or the one at the default
/// path where there is one (`None`: none there, or one that cannot be read, with a warning);
/// a stale one is used with a warning.
pub(crate) fn local_calibration(path: Option<&Path>) -> Result<Option<Calibration>> {
    let calibration = match path {
        Some(p) => read_calibration(p)?,
        None => {
            let Ok(p) = default_calibration_path() else {
                return Ok(None);
            };
            if !p.exists() {
                return Ok(None);
            }
            match read_calibration(&p) {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!(error.message = %format!("{e:#}"), "calibration ignored");
                    return Ok(None);
                }
            }
        }
    };
    for why in shearflow_runner::stale_here(&calibration) {
        tracing::warn!(
            stale = %why,
            "the calibration is of another machine or build; measure again with `shearflow bench --calibrate`"
        );
    }
    Ok(Some(calibration))
}

/// Writes `calibration` to `path` (its folder created), through a temporary file.
pub(crate) fn save_calibration(path: &Path, calibration: &Calibration) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = path.with_extension("json.tmp");
    let mut text = serde_json::to_string_pretty(calibration)?;
    text.push('\n');
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The estimate of `plan` with its checkpoints (`keep` kept) on this machine's calibration.
pub(crate) fn local_estimate(
    plan: &RunPlan,
    keep: usize,
    calibration: Option<&Calibration>,
) -> Estimate {
    let policy = CheckpointPolicy {
        keep,
        ..CheckpointPolicy::from_plan(plan)
    };
    let mut e = shearflow_runner::estimate(plan, Some(policy), calibration);
    if let (Some(b), Some(c)) = (e.basis.as_mut(), calibration) {
        b.source = "local".into();
        b.stale = shearflow_runner::stale_here(c);
    }
    e
}

pub(crate) fn estimate(args: &EstimateArgs) -> Result<ExitCode> {
    if let Some(server) = &args.server {
        return estimate_remote(args, server);
    }
    let plan = match crate::load(&args.case)? {
        Ok(plan) => plan,
        Err(problems) => {
            if args.json {
                let refused = serde_json::json!({ "problems": problems });
                outln!("{}", serde_json::to_string_pretty(&refused)?)?;
            } else {
                crate::print_problems(&args.case, &problems);
            }
            return Ok(ExitCode::from(2));
        }
    };
    let calibration = local_calibration(args.calibration.as_deref())?;
    let e = local_estimate(&plan, shearflow_runner::DEFAULT_KEEP, calibration.as_ref());
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&e)?)?;
    } else {
        out!("{}", shearflow_runner::describe_estimate(&e))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn estimate_remote(args: &EstimateArgs, server: &str) -> Result<ExitCode> {
    let case = match Case::from_path(&args.case) {
        Ok(case) => case,
        Err(e) if !e.problems().is_empty() => {
            eoutln!("{}: {e}", args.case.display());
            return Ok(ExitCode::from(2));
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", args.case.display())),
    };
    runtime()?.block_on(async {
        let client = Client::new(&ServerArgs {
            server: server.to_owned(),
            token: args.token.clone(),
        })?;
        match ask_server(&client, &case).await? {
            Ok(view) => {
                if args.json {
                    outln!("{}", serde_json::to_string_pretty(&view.estimate)?)?;
                } else {
                    out!("{}", shearflow_runner::describe_estimate(&view.estimate))?;
                }
                if let Some(note) = &view.note {
                    eoutln!("note: {}", printable(note));
                }
                Ok(ExitCode::SUCCESS)
            }
            Err(response) => refused(response).await,
        }
    })
}

/// `POST /v1/estimates` of `case`: the answer, or the response of a refusal.
pub(crate) async fn ask_server(
    client: &Client,
    case: &Case,
) -> Result<std::result::Result<EstimateView, reqwest::Response>> {
    let req = client
        .req(reqwest::Method::POST, "/v1/estimates")
        .header(reqwest::header::CONTENT_TYPE, "application/json")
        .body(case.canonical_json());
    let response = client.send(req).await?;
    if !response.status().is_success() {
        return Ok(Err(response));
    }
    Ok(Ok(response.json().await.context("reading the estimate")?))
}
