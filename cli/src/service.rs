//! `shearflow up`, `shearflow worker` and `shearflow token create|list|revoke`: the service's
//! processes and their tokens.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{ExitCode, Stdio};
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use shearflow_server::{Config, Role, Server, Store};
use shearflow_worker::WorkerConfig;
use tokio::io::AsyncReadExt;
use tokio::sync::watch;

use crate::out::{self, eoutln, out, outln};

/// Name of the worker tokens `up` mints for its own workers.
const LOCAL_WORKER: &str = "up-local-workers";

#[derive(Args, Debug)]
pub(crate) struct UpArgs {
    /// Local worker processes to start (each uses cores / N solver threads).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Data directory: holds shearflow.db (unless --database names another) and artifacts/.
    #[arg(long, default_value = "shearflow-data")]
    data: PathBuf,
    /// The database instead of DATA/shearflow.db: `postgres://USER@HOST/DB` (or
    /// `postgresql:///DB?host=/run/postgresql` on a unix socket), which several servers may
    /// share as one queue, each with the same artifact folder (DATA/artifacts on a shared file
    /// system); or `sqlite://PATH` (docs/service.md, "Several servers on PostgreSQL").
    #[arg(long, env = "SHEARFLOW_DATABASE", hide_env_values = true)]
    database: Option<String>,
    /// Address to listen on. Anything but loopback needs tokens (`shearflow token create`).
    #[arg(long, default_value = "127.0.0.1:8640")]
    bind: SocketAddr,
    /// Lease length in seconds (workers heartbeat every third of it).
    #[arg(long, default_value_t = 30.0)]
    lease_ttl: f64,
    /// Run the local workers this many nice levels below the server (0 to 19; 0: the same
    /// priority), so that the solver yields the cores to the API and to other work on the
    /// machine (measured: docs/performance.md, "Service under load").
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(i32).range(0..=19))]
    worker_nice: i32,
    /// Also accept requests whose Host header is HOST (`name`, with or without the port, or
    /// `name:port`; `*`: any). By default only the bound address and localhost, 127.0.0.1,
    /// [::1] with the bound port are (DNS rebinding; docs/service.md). Repeatable.
    #[arg(long = "allowed-host", value_name = "HOST")]
    allowed_hosts: Vec<String>,
    /// Also accept POST/PUT/PATCH/DELETE requests from web pages of ORIGIN
    /// (`scheme://host[:port]`; `*`: any). By default a request with another site's Origin
    /// header is refused (cross-site requests; docs/service.md). Repeatable.
    #[arg(long = "allowed-origin", value_name = "ORIGIN")]
    allowed_origins: Vec<String>,
}

#[derive(Args, Debug)]
pub(crate) struct WorkerArgs {
    /// The server, e.g. http://127.0.0.1:8640.
    #[arg(long, env = "SHEARFLOW_SERVER")]
    server: String,
    /// Bearer token with the worker role (needed once the server has tokens).
    #[arg(long, env = "SHEARFLOW_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Where runs write their outputs before upload (default: a folder in the temp dir).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Stop (as on SIGTERM) when standard input closes: set by `shearflow up` for its
    /// children, so they never outlive it.
    #[arg(long, hide = true)]
    stop_on_stdin_eof: bool,
    /// Lower this worker's CPU priority by N nice levels (0 to 19, like `nice -n N`) before
    /// it starts: batch compute that yields the cores to interactive work on the machine.
    /// Under autogroup scheduling the worker's session group is lowered too, when the worker
    /// leads its session (`setsid shearflow worker --nice N`, or started by `shearflow up`).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(i32).range(0..=19))]
    nice: i32,
    /// Memory a run may use on this worker, in GiB: announced with each lease request (the
    /// server leases only runs that fit) and checked against each granted run before it
    /// allocates. Default: the machine's available memory at that moment; set it where the
    /// worker gets less (a Slurm allocation, a container).
    #[arg(long, value_name = "GIB")]
    memory_gib: Option<f64>,
    /// This machine's calibration (`shearflow bench --calibrate`), announced with each lease
    /// request so that the server estimates runs for this worker. Default: the file `bench
    /// --calibrate` writes, if there is one; a stale one (another CPU, core count, row
    /// kernels or version) is not announced.
    #[arg(long, value_name = "PATH")]
    calibration: Option<PathBuf>,
    /// Exit (status 0) after N runs: every leased run counts, however it ended, but one
    /// refused for its memory.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    max_runs: Option<u64>,
    /// Exit (status 0) after SECONDS without a run, counted from the start or from the end of
    /// the last run (0: as soon as the queue is found empty).
    #[arg(long, value_name = "SECONDS")]
    idle_exit: Option<f64>,
    /// Exit (status 0) at this time: an RFC 3339 time (2026-12-18T11:00:00Z) or SECONDS from
    /// now. A run still going then is stopped at its next step, checkpointed and released,
    /// so another worker resumes it bit for bit; leave it the time to upload a checkpoint
    /// before a hard limit (SIGTERM and SIGUSR1 do the same at once).
    #[arg(long, value_name = "RFC3339|SECONDS")]
    deadline: Option<String>,
}

/// Reads `--deadline`: an RFC 3339 time or a number of seconds from `now`, in the future.
fn parse_deadline(arg: &str, now: std::time::SystemTime) -> Result<std::time::SystemTime> {
    let at = match arg.parse::<f64>() {
        Ok(secs) => {
            anyhow::ensure!(
                secs.is_finite() && secs > 0.0 && secs < 1e10,
                "--deadline must be a positive number of seconds or an RFC 3339 time, not {arg}"
            );
            now + Duration::from_secs_f64(secs)
        }
        Err(_) => chrono::DateTime::parse_from_rfc3339(arg)
            .map(std::time::SystemTime::from)
            .with_context(|| {
                format!("--deadline must be an RFC 3339 time or a number of seconds, not {arg:?}")
            })?,
    };
    anyhow::ensure!(at > now, "--deadline {arg} is already past");
    Ok(at)
}

/// Applies `worker --nice`. Called first thing in `main`, before any thread exists: on Linux
/// a nice value belongs to a thread, and new threads inherit it from the thread creating them.
///
/// Where the kernel schedules by autogroup (`/proc/sys/kernel/sched_autogroup_enabled` = 1, the
/// default of most desktop and many server kernels), a nice value orders a thread only against
/// the threads of its own session: each session's group gets an equal share of the CPU,
/// whatever the nice values inside it, so a worker at nice 10 still took half of the cores from
/// a build started in another shell (measured on 2026-12-18: a `shearflow up` worker at nice 10
/// got 5.5 % of a core beside four `nice -n 19` cargo builds of other sessions, and 94 % once
/// autogroup was off). So the group's nice is set too: a worker that `shearflow up` starts
/// (`--stop-on-stdin-eof`) first leaves `up`'s session for one of its own (it needs no
/// terminal: `up` stops it through its stdin), and a worker that already leads its session
/// (`setsid shearflow worker …`) sets its group's nice. Any other worker shares its session
/// with its shell, whose group it must not lower: the returned note says so, for the log.
pub(crate) fn lower_priority(args: &WorkerArgs) -> Result<Option<String>> {
    if args.nice == 0 {
        return Ok(None);
    }
    rustix::process::nice(args.nice)
        .with_context(|| format!("lowering the worker's priority by {}", args.nice))?;
    let enabled = std::fs::read_to_string("/proc/sys/kernel/sched_autogroup_enabled")
        .is_ok_and(|s| s.trim() == "1");
    if !enabled {
        return Ok(None);
    }
    if args.stop_on_stdin_eof {
        // Fails only where the worker already leads a process group, which it then keeps.
        let _ = rustix::process::setsid();
    }
    if rustix::process::getsid(None).ok() == Some(rustix::process::getpid()) {
        std::fs::write("/proc/self/autogroup", args.nice.to_string()).with_context(|| {
            format!(
                "lowering the worker's autogroup priority by {} (/proc/self/autogroup)",
                args.nice
            )
        })?;
        Ok(None)
    } else {
        Ok(Some(format!(
            "the kernel schedules by autogroup: --nice {} orders this worker only against \
             the processes of its own session (this shell); start it as `setsid shearflow \
             worker --nice {} ...` to yield the CPU to other sessions as well",
            args.nice, args.nice
        )))
    }
}

#[derive(Args, Debug)]
pub(crate) struct TokenArgs {
    #[command(subcommand)]
    command: TokenCommand,
}

#[derive(Subcommand, Debug)]
enum TokenCommand {
    /// Create a token and print it (only its hash is stored; it is shown this once).
    Create {
        /// Data directory of the server.
        #[arg(long, default_value = "shearflow-data")]
        data: PathBuf,
        /// The server's database, when it is not DATA/shearflow.db (`up --database`).
        #[arg(long, env = "SHEARFLOW_DATABASE", hide_env_values = true)]
        database: Option<String>,
        /// Who the token speaks for: runs submitted with it belong to this name.
        #[arg(long)]
        name: String,
        /// What it may do.
        #[arg(long, value_enum, default_value_t = RoleArg::User)]
        role: RoleArg,
    },
    /// List the tokens (id, name, role, created; never the secrets).
    List {
        /// Data directory of the server.
        #[arg(long, default_value = "shearflow-data")]
        data: PathBuf,
        /// The server's database, when it is not DATA/shearflow.db (`up --database`).
        #[arg(long, env = "SHEARFLOW_DATABASE", hide_env_values = true)]
        database: Option<String>,
        /// Revoked tokens too (with the time of revocation).
        #[arg(long)]
        all: bool,
    },
    /// Revoke tokens by id (from `token list`); a running server refuses them at once. Once
    /// no token is active, a server on loopback is open again (docs/service.md).
    Revoke {
        /// Data directory of the server.
        #[arg(long, default_value = "shearflow-data")]
        data: PathBuf,
        /// The server's database, when it is not DATA/shearflow.db (`up --database`).
        #[arg(long, env = "SHEARFLOW_DATABASE", hide_env_values = true)]
        database: Option<String>,
        /// The ids to revoke.
        #[arg(required = true)]
        ids: Vec<i64>,
    },
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum RoleArg {
    /// Submits, reads and cancels its own runs.
    User,
    /// Leases runs and writes only the runs it holds.
    Worker,
    /// Everything.
    Admin,
}

impl From<RoleArg> for Role {
    fn from(r: RoleArg) -> Self {
        match r {
            RoleArg::User => Role::User,
            RoleArg::Worker => Role::Worker,
            RoleArg::Admin => Role::Admin,
        }
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Resolves on SIGTERM or SIGINT.
async fn terminated() {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).expect("installing the SIGTERM handler");
    let mut int = signal(SignalKind::interrupt()).expect("installing the SIGINT handler");
    tokio::select! {
        _ = term.recv() => {}
        _ = int.recv() => {}
    }
}

/// The service's lines on stdout are for whoever started it; a reader that went away does not
/// stop the service (it keeps serving; its logs are on stderr).
fn banner(written: Result<()>) -> Result<()> {
    match written {
        Err(e) if !out::is_closed(&e) => Err(e),
        _ => Ok(()),
    }
}

pub(crate) fn up(args: &UpArgs, threads: Option<usize>) -> Result<ExitCode> {
    runtime()?.block_on(up_async(args, threads))
}

async fn up_async(args: &UpArgs, threads: Option<usize>) -> Result<ExitCode> {
    anyhow::ensure!(
        args.lease_ttl.is_finite() && args.lease_ttl >= 0.3,
        "--lease-ttl must be at least 0.3 s"
    );
    let mut config = Config::new(args.data.clone(), args.bind)
        .with_lease_ttl(Duration::from_secs_f64(args.lease_ttl));
    config.database.clone_from(&args.database);
    config.allowed_hosts.clone_from(&args.allowed_hosts);
    config.allowed_origins.clone_from(&args.allowed_origins);
    // POST /v1/estimates answers for this machine while no worker announced a calibration
    config.calibration = crate::estimate::local_calibration(None)?;
    let server = Server::build(config)
        .await
        .with_context(|| format!("starting the server in {}", args.data.display()))?;
    let url = server.url();
    // Local workers need a token once the server has any; mint a fresh one per start.
    let worker_token = if args.workers > 0 && server.store().any_active_token().await? {
        server
            .store()
            .revoke_tokens(LOCAL_WORKER, Role::Worker)
            .await?;
        Some(shearflow_server::create_token(server.store(), LOCAL_WORKER, Role::Worker).await?)
    } else {
        None
    };
    banner(out!(
        "shearflow: serving {url} (data in {})\n  dashboard: {url}/\n  submit:    shearflow submit CASE --server {url}\n  \
         API:       {url}/v1/runs\n  OpenAPI:   {url}/openapi.json\n  metrics:   {url}/metrics\n  \
         workers:   {} (nice +{})\n",
        args.data.display(),
        args.workers,
        args.worker_nice
    ))?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut stop_server = stop_rx.clone();
    let serving = tokio::spawn(server.run_until(async move {
        let _ = stop_server.wait_for(|stop| *stop).await;
    }));

    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per_worker = threads.unwrap_or_else(|| (cores / args.workers.max(1)).max(1));
    let exe = std::env::current_exe().context("finding the shearflow executable")?;
    let spawn_worker = {
        let (url, nice) = (url.clone(), args.worker_nice);
        move || {
            let mut cmd = tokio::process::Command::new(&exe);
            cmd.arg("worker")
                .arg("--server")
                .arg(&url)
                .arg("--stop-on-stdin-eof")
                .arg("--nice")
                .arg(nice.to_string())
                .env("RAYON_NUM_THREADS", per_worker.to_string())
                .stdin(Stdio::piped())
                .kill_on_drop(true);
            match &worker_token {
                Some(token) => cmd.env("SHEARFLOW_TOKEN", token),
                None => cmd.env_remove("SHEARFLOW_TOKEN"),
            };
            cmd.spawn()
        }
    };
    let spawn_worker = std::sync::Arc::new(spawn_worker);
    // The first start of each worker must succeed; after that a supervisor restarts it.
    let (stop_workers_tx, stop_workers) = watch::channel(false);
    let mut supervisors = Vec::new();
    for i in 0..args.workers {
        let child = spawn_worker().with_context(|| format!("starting worker {i}"))?;
        let spawn = std::sync::Arc::clone(&spawn_worker);
        supervisors.push(tokio::spawn(supervise(
            i,
            child,
            move || spawn(),
            stop_workers.clone(),
        )));
    }
    banner(outln!("shearflow: ready"))?;

    terminated().await;
    eoutln!("shearflow: stopping {} worker(s)", supervisors.len());
    // The supervisors close their workers' stdin (the workers' SIGTERM: they release their
    // runs and exit) and wait for them.
    let _ = stop_workers_tx.send(true);
    for supervisor in supervisors {
        let _ = supervisor.await;
    }
    let _ = stop_tx.send(true);
    serving
        .await
        .context("the server task failed")?
        .context("serving")?;
    Ok(ExitCode::SUCCESS)
}

/// The first restart of a local worker waits this long; each further one twice as long, up to
/// [`RESTART_MAX`].
const RESTART_FIRST: Duration = Duration::from_secs(1);
/// The longest wait before restarting a local worker.
const RESTART_MAX: Duration = Duration::from_secs(60);
/// A worker that lived this long before it died is restarted after [`RESTART_FIRST`] again.
const RESTART_RESET: Duration = Duration::from_secs(120);

/// Keeps local worker `i` running until `stop`: reaps it when it exits (killed, crashed, out of
/// memory) and starts it again with [`RESTART_FIRST`]…[`RESTART_MAX`] backoff, logging each
/// restart; on `stop` closes its stdin (its SIGTERM) and waits up to 30 s before killing it.
/// Its run, if it had one, is resumed by the next worker once the lease expires.
async fn supervise(
    i: usize,
    mut child: tokio::process::Child,
    spawn: impl Fn() -> std::io::Result<tokio::process::Child>,
    mut stop: watch::Receiver<bool>,
) {
    let mut wait = RESTART_FIRST;
    loop {
        let started = std::time::Instant::now();
        // Held here: `Child::wait` closes the stdin it still owns, and a closed stdin is the
        // worker's signal to stop.
        let stdin = child.stdin.take();
        let exited = tokio::select! {
            status = child.wait() => Some(status),
            _ = stop.wait_for(|s| *s) => None,
        };
        let Some(status) = exited else {
            drop(stdin);
            if tokio::time::timeout(Duration::from_secs(30), child.wait())
                .await
                .is_err()
            {
                let _ = child.start_kill();
                let _ = child.wait().await;
            }
            return;
        };
        if started.elapsed() >= RESTART_RESET {
            wait = RESTART_FIRST;
        }
        tracing::warn!(
            worker = i,
            status = ?status.ok(),
            restart_in_s = wait.as_secs_f64(),
            "local worker exited; restarting it"
        );
        loop {
            tokio::select! {
                () = tokio::time::sleep(wait) => {}
                _ = stop.wait_for(|s| *s) => return,
            }
            wait = (wait * 2).min(RESTART_MAX);
            match spawn() {
                Ok(c) => {
                    child = c;
                    tracing::info!(worker = i, "local worker restarted");
                    break;
                }
                Err(e) => tracing::error!(
                    worker = i,
                    error = %e,
                    retry_in_s = wait.as_secs_f64(),
                    "restarting a local worker failed"
                ),
            }
        }
    }
}

pub(crate) fn worker(args: &WorkerArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let mut config = WorkerConfig::new(&args.server, args.token.clone());
        if let Some(dir) = &args.work_dir {
            config.work_dir = dir.clone();
        }
        if let Some(gib) = args.memory_gib {
            anyhow::ensure!(
                gib.is_finite() && gib > 0.0 && gib < 1e9,
                "--memory-gib must be a positive number of GiB, not {gib}"
            );
            config.memory_limit = Some((gib * (1u64 << 30) as f64) as u64);
        }
        config.calibration = crate::estimate::local_calibration(args.calibration.as_deref())?
            .filter(|c| shearflow_runner::stale_here(c).is_empty());
        tracing::info!(
            calibrated = config.calibration.is_some(),
            "worker calibration"
        );
        config.max_runs = args.max_runs;
        if let Some(secs) = args.idle_exit {
            anyhow::ensure!(
                (0.0..1e10).contains(&secs),
                "--idle-exit must be a number of seconds, not {secs}"
            );
            config.idle_exit = Some(Duration::from_secs_f64(secs));
        }
        if let Some(arg) = &args.deadline {
            let now = std::time::SystemTime::now();
            let at = parse_deadline(arg, now)?;
            let left = at.duration_since(now).unwrap_or_default();
            config.deadline = Some(std::time::Instant::now() + left);
        }
        let (stop_tx, stop_rx) = watch::channel(false);
        let on_stdin = args.stop_on_stdin_eof;
        // SIGUSR1 is what a Slurm job gets from `--signal=B:USR1@SECONDS` before its time
        // limit: like SIGTERM, checkpoint and release the run, and exit 0.
        let mut usr1 =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::user_defined1())
                .context("installing the SIGUSR1 handler")?;
        tokio::spawn(async move {
            let stdin_closed = async {
                if on_stdin {
                    let mut stdin = tokio::io::stdin();
                    let mut buf = [0u8; 64];
                    while matches!(stdin.read(&mut buf).await, Ok(n) if n > 0) {}
                } else {
                    std::future::pending::<()>().await;
                }
            };
            tokio::select! {
                _ = terminated() => {}
                _ = usr1.recv() => {}
                _ = stdin_closed => {}
            }
            let _ = stop_tx.send(true);
        });
        let stopped = shearflow_worker::run_until_stopped(config, stop_rx)
            .await
            .context("the worker failed")?;
        tracing::info!(?stopped, "worker exits");
        Ok(ExitCode::SUCCESS)
    })
}

/// Opens the store of the data directory `data` (creating both when `create`), or the
/// database `database` names.
async fn open_store(data: &std::path::Path, database: Option<&str>, create: bool) -> Result<Store> {
    if let Some(url) = database {
        return Store::open_url(url)
            .await
            .context("opening the database --database names");
    }
    let path = data.join("shearflow.db");
    if create {
        std::fs::create_dir_all(data).with_context(|| format!("creating {}", data.display()))?;
    } else {
        anyhow::ensure!(path.exists(), "no database at {}", path.display());
    }
    Store::open(&path)
        .await
        .with_context(|| format!("opening {}", path.display()))
}

pub(crate) fn token(args: &TokenArgs) -> Result<ExitCode> {
    match &args.command {
        TokenCommand::Create {
            data,
            database,
            name,
            role,
        } => runtime()?.block_on(async {
            anyhow::ensure!(
                !name.is_empty() && name.len() <= 100,
                "--name must be 1 to 100 characters"
            );
            let store = open_store(data, database.as_deref(), true).await?;
            let token = shearflow_server::create_token(&store, name, (*role).into()).await?;
            store.close().await;
            outln!("{token}")?;
            eoutln!(
                "token for {name} ({}) created; it is not stored, keep it now",
                Role::from(*role).as_str()
            );
            Ok(ExitCode::SUCCESS)
        }),
        TokenCommand::List {
            data,
            database,
            all,
        } => runtime()?.block_on(async {
            let store = open_store(data, database.as_deref(), false).await?;
            let tokens = store.tokens().await;
            store.close().await;
            let mut out = String::from("id\tname\trole\tcreated\trevoked\n");
            for t in tokens? {
                if t.revoked_at.is_some() && !all {
                    continue;
                }
                let revoked = t.revoked_at.as_deref().unwrap_or("-");
                out.push_str(&format!(
                    "{}\t{}\t{}\t{}\t{revoked}\n",
                    t.id,
                    t.principal.escape_debug(),
                    t.role.as_str(),
                    t.created_at
                ));
            }
            out!("{out}")?;
            Ok(ExitCode::SUCCESS)
        }),
        TokenCommand::Revoke {
            data,
            database,
            ids,
        } => runtime()?.block_on(async {
            let store = open_store(data, database.as_deref(), false).await?;
            let mut failed = false;
            for &id in ids {
                match store.revoke_token(id).await {
                    Ok(true) => eoutln!("token {id} revoked"),
                    Ok(false) => eoutln!("token {id} was revoked already"),
                    Err(shearflow_server::StoreError::NotFound) => {
                        eoutln!("error: no token {id}");
                        failed = true;
                    }
                    Err(e) => {
                        store.close().await;
                        return Err(e).with_context(|| format!("revoking token {id}"));
                    }
                }
            }
            store.close().await;
            Ok(if failed {
                ExitCode::FAILURE
            } else {
                ExitCode::SUCCESS
            })
        }),
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, SystemTime};

    use super::parse_deadline;

    #[test]
    fn a_deadline_is_seconds_from_now_or_an_rfc3339_time_in_the_future() {
        let now = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        assert_eq!(
            parse_deadline("90", now).unwrap(),
            now + Duration::from_secs(90)
        );
        assert_eq!(
            parse_deadline("0.5", now).unwrap(),
            now + Duration::from_millis(500)
        );
        // 1_800_000_000 s after the epoch is 2027-01-15T08:00:00Z.
        assert_eq!(
            parse_deadline("2027-01-15T09:00:30+01:00", now).unwrap(),
            now + Duration::from_secs(30)
        );
        for bad in [
            "0",
            "-5",
            "NaN",
            "inf",
            "1e30",
            "tomorrow",
            "2027-01-15 08:00",
        ] {
            assert!(parse_deadline(bad, now).is_err(), "{bad} accepted");
        }
        let past = parse_deadline("2027-01-15T07:59:59Z", now).unwrap_err();
        assert!(past.to_string().contains("already past"), "{past}");
    }
}
