//! `shearflow`: run, validate and benchmark simulation cases.

// Every line goes through `out.rs`: a closed stdout or stderr never panics.
#![deny(clippy::print_stdout, clippy::print_stderr)]

mod bench;
mod client;
mod estimate;
mod out;
mod service;
mod sweep;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use out::{eout, eoutln, out, outln};
use shearflow_api::{Case, CaseError, Problem};
use shearflow_runner::{
    CHECKPOINT_DIR, CheckpointError, CheckpointInfo, CheckpointPolicy, Outcome, Resources,
    RunOptions, RunPlan, list_checkpoints, newest_valid_checkpoint, verify_checkpoint,
};

#[derive(Parser, Debug)]
#[command(
    name = "shearflow",
    version,
    about = "Particle-laden viscoelastic Couette flow"
)]
struct Cli {
    /// Log format on stderr.
    #[arg(long, value_enum, default_value_t = LogFormat::Text, global = true)]
    log_format: LogFormat,
    /// Solver threads (default: RAYON_NUM_THREADS, else every core).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a case (TOML or JSON) and write series.csv, particles.csv (with a particle),
    /// provenance.json and checkpoints (DIR/checkpoints, every run.checkpoint_every) into DIR.
    Run {
        /// The case file.
        case: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Continue from the newest valid checkpoint in DIR/checkpoints (refused if there is
        /// none of this case).
        #[arg(long)]
        resume: bool,
        /// Write no checkpoints.
        #[arg(long)]
        no_checkpoints: bool,
        /// Checkpoints kept (the newest).
        #[arg(long, default_value_t = shearflow_runner::DEFAULT_KEEP, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
        keep_checkpoints: usize,
        /// Write into DIR even when it holds the outputs of another case.
        #[arg(long)]
        force: bool,
    },
    /// Check a case: print every problem, or the plan of the run (exit status 2 when refused).
    Validate {
        /// The case file.
        case: PathBuf,
        /// Print JSON on stdout: the plan, or `{"problems": [{"pointer", "message"}, ...]}`.
        #[arg(long)]
        json: bool,
    },
    /// Measure the solver: ns per cell per step for each grid, model and thread count
    /// (`--calibrate`: this machine's calibration for estimates).
    Bench(bench::BenchArgs),
    /// Estimate a case before running it: wall time on a calibrated machine, steps, memory,
    /// checkpoint disk use and the expected error class.
    Estimate(estimate::EstimateArgs),
    /// Start the service: the server (SQLite and artifacts under --data) and N local workers.
    Up(service::UpArgs),
    /// Run a worker: lease runs from a server and run them.
    Worker(service::WorkerArgs),
    /// Submit a case to a server; prints the run id.
    Submit(client::SubmitArgs),
    /// Follow a run's progress (server-sent events) to its end.
    Watch(client::WatchArgs),
    /// Cancel a run (queued: at once; running: within one heartbeat).
    Cancel(client::CancelArgs),
    /// Queue a cancelled or failed run again, from its newest checkpoint.
    Resume(client::ResumeArgs),
    /// Continue a finished run to a later t_end, as a new run that resumes from its newest
    /// checkpoint before its end (the same steps: the bytes of the longer case run from t = 0).
    Extend(client::ExtendArgs),
    /// List runs, newest first.
    Runs(client::RunsArgs),
    /// Download a run's artifacts (all, or those named) into a directory, checking each hash.
    Fetch(client::FetchArgs),
    /// Submit a parameter sweep: the case with each combination of the --set values (and
    /// the --zip values in lockstep); prints the sweep id.
    Sweep(sweep::SweepArgs),
    /// List sweeps, newest first, with their members' counts by state.
    Sweeps(sweep::SweepsArgs),
    /// Cancel every unfinished member of a sweep; prints the runs it changed.
    SweepCancel(sweep::SweepIdArgs),
    /// Queue every cancelled member of a sweep again (from its newest checkpoint).
    SweepResume(sweep::SweepIdArgs),
    /// Queue every failed member of a sweep again (from its newest checkpoint).
    SweepRetryFailed(sweep::SweepIdArgs),
    /// Manage the server's bearer tokens.
    Token(service::TokenArgs),
}

/// mimalloc rather than glibc's malloc.
///
/// The solver: glibc gave every field above its `mmap` threshold a page-aligned mapping of its
/// own, so the rows a stencil streams side by side from several fields fell into the same cache
/// sets, and the first model of a process ran 15-20 % slower than a second one unless the
/// threshold was raised first, which in turn made glibc keep up to 64 MiB of freed heap in the
/// server. Under mimalloc the first model is as fast as the second and about 5 % faster than
/// glibc's best (docs/performance.md, "Where the fields sit"). The bits of every result are the
/// same under either allocator: only addresses change.
///
/// The server: its RSS in a 30-minute soak still rises (docs/reliability.md, "The soak's
/// slope, looked into", soak D), as it did under glibc.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Before any thread starts (the rayon pool below, the runtime later): they inherit it.
    let priority_note = match &cli.command {
        Command::Worker(args) => match service::lower_priority(args) {
            Ok(note) => note,
            Err(e) => {
                eoutln!("error: {e:#}");
                return ExitCode::FAILURE;
            }
        },
        _ => None,
    };
    init_logging(cli.log_format);
    if let Some(note) = priority_note {
        tracing::warn!("{note}");
    }
    if let Some(n) = cli.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
    {
        eoutln!("error: setting {n} threads: {e}");
        return ExitCode::from(2);
    }
    let result = match cli.command {
        Command::Run {
            case,
            out,
            quiet,
            resume,
            no_checkpoints,
            keep_checkpoints,
            force,
        } => run(
            &case,
            &out,
            RunFlags {
                quiet,
                resume,
                checkpoints: !no_checkpoints,
                keep: keep_checkpoints,
                force,
            },
        ),
        Command::Validate { case, json } => validate(&case, json),
        Command::Bench(args) => bench::bench(&args).map(|()| ExitCode::SUCCESS),
        Command::Estimate(args) => estimate::estimate(&args),
        Command::Up(args) => service::up(&args, cli.threads),
        Command::Worker(args) => service::worker(&args),
        Command::Submit(args) => client::submit(&args),
        Command::Watch(args) => client::watch(&args),
        Command::Cancel(args) => client::cancel(&args),
        Command::Resume(args) => client::resume(&args),
        Command::Extend(args) => client::extend(&args),
        Command::Runs(args) => client::runs(&args),
        Command::Fetch(args) => client::fetch(&args),
        Command::Token(args) => service::token(&args),
        Command::Sweep(args) => sweep::sweep(&args),
        Command::Sweeps(args) => sweep::sweeps(&args),
        Command::SweepCancel(args) => sweep::act(&args, sweep::SweepVerb::Cancel),
        Command::SweepResume(args) => sweep::act(&args, sweep::SweepVerb::Resume),
        Command::SweepRetryFailed(args) => sweep::act(&args, sweep::SweepVerb::RetryFailed),
    };
    match result {
        Ok(code) => code,
        // The reader of stdout went away (`shearflow runs | head -3`): it has what it wanted.
        Err(e) if out::is_closed(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eoutln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // A log line that cannot be written is dropped: by default tracing-subscriber reports
    // the failure with `eprintln!`, which panics on the same closed stderr.
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .log_internal_errors(false);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// Reads, validates and plans a case; `Err(problems)` lists everything wrong with it.
fn load(path: &Path) -> Result<std::result::Result<RunPlan, Vec<Problem>>> {
    let case = match Case::from_path(path) {
        Ok(c) => c,
        Err(e @ CaseError::Io { .. }) => {
            return Err(e).with_context(|| format!("reading {}", path.display()));
        }
        Err(e) => {
            let problems = e.problems();
            if problems.is_empty() {
                return Err(e).with_context(|| format!("reading {}", path.display()));
            }
            return Ok(Err(problems));
        }
    };
    let resolved = match case.validate() {
        Ok(r) => r,
        Err(problems) => return Ok(Err(problems)),
    };
    Ok(shearflow_runner::plan(&resolved, &Resources::detect()))
}

fn print_problems(path: &Path, problems: &[Problem]) {
    eoutln!("{}: {} problem(s):", path.display(), problems.len());
    for p in problems {
        eoutln!("  {p}");
    }
}

fn validate(path: &Path, json: bool) -> Result<ExitCode> {
    match load(path)? {
        Ok(plan) => {
            if json {
                outln!("{}", serde_json::to_string_pretty(&plan)?)?;
            } else {
                out!("{}", plan.describe())?;
                let calibration = estimate::local_calibration(None)?;
                let e = estimate::local_estimate(
                    &plan,
                    shearflow_runner::DEFAULT_KEEP,
                    calibration.as_ref(),
                );
                out!("{}", shearflow_runner::describe_estimate(&e))?;
            }
            Ok(ExitCode::SUCCESS)
        }
        Err(problems) => {
            if json {
                let refused = serde_json::json!({ "problems": problems });
                outln!("{}", serde_json::to_string_pretty(&refused)?)?;
            } else {
                print_problems(path, &problems);
            }
            Ok(ExitCode::from(2))
        }
    }
}

/// Options of `shearflow run`.
#[derive(Debug, Clone, Copy)]
struct RunFlags {
    quiet: bool,
    resume: bool,
    checkpoints: bool,
    keep: usize,
    force: bool,
}

/// Why `out` holds the outputs of a case other than `plan`'s, if it does: its
/// `provenance.json` names another case hash, one of its checkpoints is of another case, or it
/// has a `series.csv` and nothing that says whose it is.
fn other_case_in(out: &Path, plan: &RunPlan) -> Option<String> {
    let provenance = out.join(shearflow_runner::PROVENANCE_NAME);
    if let Ok(text) = std::fs::read_to_string(&provenance) {
        let hash = serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| v["case_hash"].as_str().map(str::to_owned));
        return match hash {
            Some(hash) if hash == plan.case_hash => None,
            Some(hash) => Some(format!("{} is of case {hash}", provenance.display())),
            None => Some(format!("{} names no case", provenance.display())),
        };
    }
    let checkpoints = list_checkpoints(&out.join(CHECKPOINT_DIR)).unwrap_or_default();
    for (_, path) in &checkpoints {
        if let Err(CheckpointError::CaseMismatch { found, .. }) = verify_checkpoint(path, plan) {
            return Some(format!("{} is of case {found}", path.display()));
        }
    }
    let series = out.join(shearflow_runner::SERIES_NAME);
    (checkpoints.is_empty() && series.exists()).then(|| {
        format!(
            "{} is there with no provenance.json or checkpoint to say whose it is",
            series.display()
        )
    })
}

fn run(path: &Path, out: &Path, flags: RunFlags) -> Result<ExitCode> {
    let plan = match load(path)? {
        Ok(plan) => plan,
        Err(problems) => {
            print_problems(path, &problems);
            return Ok(ExitCode::from(2));
        }
    };
    if !flags.force
        && let Some(why) = other_case_in(out, &plan)
    {
        eoutln!(
            "error: {} holds the outputs of another case ({why}; this case is {}): use another --out, or --force to write over them",
            out.display(),
            plan.case_hash
        );
        return Ok(ExitCode::from(2));
    }
    eout!("{}", plan.describe());
    eoutln!("  threads: {}", rayon::current_num_threads());
    let calibration = estimate::local_calibration(None)?;
    let estimated = estimate::local_estimate(&plan, flags.keep, calibration.as_ref());
    eout!("{}", shearflow_runner::describe_estimate(&estimated));
    let checkpoint = flags.checkpoints.then(|| CheckpointPolicy {
        keep: flags.keep,
        ..CheckpointPolicy::from_plan(&plan)
    });
    match checkpoint {
        Some(p) => eoutln!(
            "  checkpoints: every {} steps (t = {}) into {}, the newest {} kept",
            p.every_steps,
            plan.case.checkpoint_every,
            out.join(CHECKPOINT_DIR).display(),
            p.keep
        ),
        None => eoutln!("  checkpoints: none (--no-checkpoints)"),
    }
    let resume_from = if flags.resume {
        let dir = out.join(CHECKPOINT_DIR);
        let (newest, skipped) = newest_valid_checkpoint(&dir, &plan);
        for s in &skipped {
            eoutln!("skipped checkpoint {}: {}", s.path.display(), s.reason);
        }
        match newest {
            Some(p) => {
                let step = p
                    .file_name()
                    .and_then(|n| n.to_str())
                    .and_then(shearflow_runner::checkpoint_step)
                    .unwrap_or(0);
                eoutln!(
                    "resuming from {} (step {step} of {}, t = {})",
                    p.display(),
                    plan.total_steps,
                    step as f64 * plan.model.dt
                );
                Some(p)
            }
            None => {
                eoutln!(
                    "error: nothing to resume: no valid checkpoint of this case ({}) in {}{}",
                    plan.case_hash,
                    dir.display(),
                    if skipped.is_empty() {
                        String::new()
                    } else {
                        format!(" ({} skipped, see above)", skipped.len())
                    }
                );
                return Ok(ExitCode::from(2));
            }
        }
    } else {
        None
    };
    let quiet = flags.quiet;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(plan.total_steps)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} steps, {per_sec}, ETA {eta} {msg}",
        )
        .expect("valid template"),
    );
    let t_end = plan.case.t_end;
    let mut last_checkpoint: Option<CheckpointInfo> = None;
    let opts = RunOptions {
        stop,
        on_sample: Box::new(|s, _| {
            bar.set_message(format!(
                "t = {:.4}/{t_end}, wall stress {:.5}, N1 {:.5}",
                s.t, s.wall_shear_stress, s.n1
            ))
        }),
        on_step: Box::new(|step, _t| bar.set_position(step)),
        checkpoint,
        resume_from,
        on_checkpoint: Box::new(|info| last_checkpoint = Some(info.clone())),
        calibration,
        ..RunOptions::default()
    };
    let report = shearflow_runner::run(&plan, out, opts)?;
    bar.finish_and_clear();
    eoutln!(
        "{}: {} steps, {} samples in {:.2} s ({:.1} steps/s{}); outputs in {}",
        report.outcome.name(),
        report.steps,
        report.samples,
        report.wall_seconds,
        report.steps as f64 / report.wall_seconds.max(1e-9),
        estimated
            .wall_seconds
            .map_or(String::new(), |w| format!("; estimated {w:.2} s")),
        out.display()
    );
    if let Some(c) = &last_checkpoint {
        eoutln!(
            "last checkpoint: {} (step {}, t = {}, {:.1} MiB)",
            c.path.display(),
            c.step,
            c.t,
            c.bytes as f64 / 1048576.0
        );
    }
    Ok(match report.outcome {
        Outcome::Completed => ExitCode::SUCCESS,
        Outcome::Interrupted => ExitCode::from(130),
        Outcome::Diverged(d) => {
            eoutln!("{d}");
            ExitCode::from(3)
        }
    })
}
