//! The shearflow service: an axum HTTP API over one database (runs, attempts, leases, cancel
//! requests, idempotency keys, the per-run event log, artifact records, tokens): an embedded
//! SQLite file by default, or a PostgreSQL database that several servers share
//! ([`Config::database`], [`store`]), with server-sent progress events and a reaper that
//! returns expired leases to the queue.
//!
//! The server never runs the solver: workers (`shearflow-worker`) lease runs over HTTP and
//! write back only under their lease token. The protocol is in `design/service.md`; the wire
//! types are in `shearflow-protocol`.
//!
//! ```no_run
//! # async fn demo() -> Result<(), shearflow_server::ServerError> {
//! let config = shearflow_server::Config::new("data".into(), "127.0.0.1:0".parse().unwrap());
//! let server = shearflow_server::Server::build(config).await?;
//! println!("listening on {}", server.url());
//! server.run_until(std::future::pending()).await?;
//! # Ok(()) }
//! ```

mod auth;
pub mod blobs;
mod clock;
mod error;
mod extract;
mod group_commit;
mod guard;
mod metrics;
mod openapi;
mod routes;
pub mod store;
mod watch;

use std::future::{Future, IntoFuture};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use tokio::net::TcpListener;
use tokio::sync::{Notify, watch as signal};

pub use auth::{create_token, hash_token};
pub use error::ApiError;
pub use openapi::openapi_json;
pub use store::{Role, Store, StoreError, TokenRow};

/// Interval of SSE keep-alive comments by default: under the 5 s default read timeout of
/// common HTTP clients (httpx), so that an idle stream is never taken for a dead one.
pub const DEFAULT_KEEP_ALIVE: Duration = Duration::from_secs(4);

/// How long a stopping server waits for its open requests by default (event streams and lease
/// long-polls end at once; see [`Config::shutdown_grace`]).
pub const DEFAULT_SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Settings of a server.
#[derive(Debug, Clone)]
pub struct Config {
    /// Holds `shearflow.db` (unless [`Config::database`] names another database) and
    /// `artifacts/`.
    pub data_dir: PathBuf,
    /// The database: `None` for the SQLite file `DATA/shearflow.db`, or a URL
    /// (`postgres://…`, `postgresql://…`, `sqlite://PATH`; [`Store::open_url`]). Servers that
    /// share a PostgreSQL database share its queue; they must also share the artifact folder
    /// (the same `data_dir/artifacts` path, e.g. on a shared file system).
    pub database: Option<String>,
    /// Address to listen on (port 0: any free port).
    pub bind: SocketAddr,
    /// Length of a lease; a heartbeat renews it by this much.
    pub lease_ttl: Duration,
    /// How often workers are told to heartbeat (a third of the lease by default).
    pub heartbeat_interval: Duration,
    /// How often the reaper looks for expired leases.
    pub reap_interval: Duration,
    /// Interval of SSE keep-alive comments.
    pub keep_alive: Duration,
    /// Largest JSON request body, in bytes.
    pub max_body_bytes: usize,
    /// Largest artifact upload, in bytes.
    pub max_artifact_bytes: u64,
    /// Refuse requests without a token even while no token exists (set for non-loopback
    /// binds).
    pub require_tokens: bool,
    /// Checkpoints kept per run (the newest by step); older ones are pruned as new ones
    /// arrive.
    pub keep_checkpoints: usize,
    /// Whether the artifact store's fault switch (`PUT /v1/admin/faults`) exists: for tests
    /// of a full or read-only data directory. Off unless `SHEARFLOW_FAULT_INJECTION=1`.
    pub fault_injection: bool,
    /// `Host` values accepted besides the bound address and `localhost`, `127.0.0.1`, `[::1]`
    /// with the bound port (`name`: with or without the port; `name:port`; `*`: any). Given
    /// any, `Host` is checked on a non-loopback bind too (`crate::guard`).
    pub allowed_hosts: Vec<String>,
    /// Origins whose unsafe requests (POST, PUT, PATCH, DELETE) are accepted besides the
    /// server's own (`scheme://host[:port]`; `*`: any).
    pub allowed_origins: Vec<String>,
    /// Once the shutdown of [`Server::run_until`] begins, how long requests still open may
    /// take to finish before the server stops anyway. Event streams and lease long-polls do
    /// not wait for it: they end as the shutdown begins.
    pub shutdown_grace: Duration,
    /// The calibration of the server's own machine (`shearflow bench --calibrate`; `shearflow
    /// up` reads it): `POST /v1/estimates` answers for it when no registered worker announced
    /// one. `None`: none.
    pub calibration: Option<shearflow_protocol::Calibration>,
}

impl Config {
    /// Defaults: 30 s leases with 10 s heartbeats, 1 s reaper, 4 s keep-alive, 1 MiB JSON
    /// bodies, 4 GiB artifacts, 3 checkpoints kept per run, 10 s shutdown grace. Then the
    /// environment:
    /// `SHEARFLOW_FAULT_INJECTION=1` enables the artifact store's fault switch,
    /// `SHEARFLOW_KEEP_CHECKPOINTS=N` sets the checkpoints kept (at least 1),
    /// `SHEARFLOW_SSE_KEEP_ALIVE_MS=N` the keep-alive interval (at least 10 ms).
    pub fn new(data_dir: PathBuf, bind: SocketAddr) -> Self {
        let env_u64 = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<u64>().ok());
        Self {
            data_dir,
            database: None,
            bind,
            lease_ttl: Duration::from_secs(30),
            heartbeat_interval: Duration::from_secs(10),
            reap_interval: Duration::from_secs(1),
            keep_alive: env_u64("SHEARFLOW_SSE_KEEP_ALIVE_MS")
                .map_or(DEFAULT_KEEP_ALIVE, |ms| Duration::from_millis(ms.max(10))),
            max_body_bytes: 1 << 20,
            max_artifact_bytes: 4 << 30,
            require_tokens: !bind.ip().is_loopback(),
            keep_checkpoints: env_u64("SHEARFLOW_KEEP_CHECKPOINTS")
                .map_or(3, |n| n.max(1) as usize),
            fault_injection: std::env::var("SHEARFLOW_FAULT_INJECTION").is_ok_and(|v| v == "1"),
            allowed_hosts: Vec::new(),
            allowed_origins: Vec::new(),
            shutdown_grace: DEFAULT_SHUTDOWN_GRACE,
            calibration: None,
        }
    }

    /// Sets the lease length, with heartbeats at a third of it and the reaper at a quarter
    /// (at most 1 s).
    pub fn with_lease_ttl(mut self, ttl: Duration) -> Self {
        self.lease_ttl = ttl;
        self.heartbeat_interval = ttl / 3;
        self.reap_interval = (ttl / 4).min(Duration::from_secs(1));
        self
    }

    /// The SQLite database file (when [`Config::database`] is `None`).
    pub fn database_path(&self) -> PathBuf {
        self.data_dir.join("shearflow.db")
    }

    /// The artifact folder.
    pub fn artifacts_dir(&self) -> PathBuf {
        self.data_dir.join("artifacts")
    }
}

/// Why a server could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Binding, serving or the data folder failed.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// Cause.
        source: std::io::Error,
    },
    /// Bound to a non-loopback address while no token exists.
    #[error(
        "refusing to listen on {0} without tokens: create one with `shearflow token create` \
         (or bind to 127.0.0.1)"
    )]
    NoTokens(SocketAddr),
}

/// Shared state of the handlers.
#[derive(Debug, Clone)]
pub(crate) struct AppState {
    pub(crate) store: Store,
    pub(crate) blobs: blobs::BlobStore,
    pub(crate) config: Arc<Config>,
    /// Followers of runs, woken when their run's event log grew.
    pub(crate) watchers: Arc<watch::RunWatchers>,
    /// A run became queued.
    pub(crate) queued: Arc<Notify>,
    pub(crate) metrics: Arc<metrics::Metrics>,
    /// The accepted `Host` values and origins.
    pub(crate) guard: Arc<guard::Guard>,
    /// Becomes `true` when the server's shutdown begins ([`Server::run_until`]).
    pub(crate) stopping: signal::Receiver<bool>,
}

impl AppState {
    /// A worker is live while seen within this window (the lease length: a busy worker
    /// heartbeats every third of it) or while it waits in a lease request.
    pub(crate) fn liveness_window(&self) -> Duration {
        self.config.lease_ttl
    }

    pub(crate) fn changed(&self, run_id: i64) {
        self.watchers.changed(run_id);
    }

    /// Resolves once the server's shutdown has begun (at once if it has, or if the server is
    /// gone): what requests that would otherwise wait on (event streams, lease long-polls)
    /// watch, so that they end and the server can stop.
    pub(crate) fn shutting_down(&self) -> impl Future<Output = ()> + Send + 'static {
        let mut stopping = self.stopping.clone();
        async move {
            let _ = stopping.wait_for(|stop| *stop).await;
        }
    }

    /// Counts the duration of run `run_id` if it has ended (after a worker finished it or
    /// the reaper ended it; a requeued run has not).
    pub(crate) async fn observe_end(&self, run_id: i64) {
        match self.store.run(run_id).await {
            Ok(Some(row)) if row.state.is_terminal() => {
                if let Some(ended) = row.ended_at {
                    self.metrics.run_ended(row.state, ended - row.created_at);
                }
            }
            Ok(_) => {}
            Err(e) => tracing::warn!(run_id, error.message = %e, "reading a run for metrics"),
        }
    }
}

/// A server bound to its address, ready to serve.
#[derive(Debug)]
pub struct Server {
    listener: TcpListener,
    state: AppState,
    /// The task that hears of other servers' writes to a shared database (PostgreSQL).
    changes: Option<tokio::task::JoinHandle<()>>,
    /// Set to `true` when the shutdown begins (the handlers hold its receiver).
    stop: signal::Sender<bool>,
}

impl Server {
    /// Opens the store (applying migrations), checks the auth rule and binds the listener.
    pub async fn build(mut config: Config) -> Result<Self, ServerError> {
        let io = |context: String| move |source| ServerError::Io { context, source };
        std::fs::create_dir_all(config.artifacts_dir())
            .map_err(io(format!("creating {}", config.artifacts_dir().display())))?;
        let store = match &config.database {
            Some(url) => Store::open_url(url).await?,
            None => Store::open(&config.database_path()).await?,
        };
        if !config.bind.ip().is_loopback() {
            config.require_tokens = true;
            if !store.any_active_token().await? {
                return Err(ServerError::NoTokens(config.bind));
            }
        }
        let listener = TcpListener::bind(config.bind)
            .await
            .map_err(io(format!("binding {}", config.bind)))?;
        let blobs = blobs::BlobStore::new(config.artifacts_dir(), config.fault_injection);
        if config.fault_injection {
            tracing::warn!("fault injection is enabled (SHEARFLOW_FAULT_INJECTION=1)");
        }
        let local = listener
            .local_addr()
            .map_err(io(format!("reading the address bound for {}", config.bind)))?;
        let (stop, stopping) = signal::channel(false);
        let state = AppState {
            stopping,
            store,
            blobs,
            guard: Arc::new(guard::Guard::new(local, &config)),
            config: Arc::new(config),
            watchers: Arc::default(),
            queued: Arc::new(Notify::new()),
            metrics: Arc::new(metrics::Metrics::default()),
        };
        let changes = state.store.listen(store::ChangeSink {
            on_event: {
                let watchers = state.watchers.clone();
                Arc::new(move |run_id| watchers.changed(run_id))
            },
            on_queued: {
                let queued = state.queued.clone();
                Arc::new(move || queued.notify_waiters())
            },
            on_lost: {
                let (watchers, queued) = (state.watchers.clone(), state.queued.clone());
                Arc::new(move || {
                    watchers.changed_all();
                    queued.notify_waiters();
                })
            },
        });
        Ok(Self {
            listener,
            state,
            stop,
            changes,
        })
    }

    /// The bound address (with the real port when the config said 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// `http://ADDR`.
    pub fn url(&self) -> String {
        format!("http://{}", self.local_addr())
    }

    /// The store (for tools running beside the server, e.g. token creation).
    pub fn store(&self) -> &Store {
        &self.state.store
    }

    /// Serves until `shutdown` completes, with the reaper running beside it. Then it stops
    /// accepting connections, ends the open event streams (their clients reconnect to the
    /// next server with `Last-Event-ID`) and lease long-polls (answered 204), and waits for
    /// the other open requests up to [`Config::shutdown_grace`] before it returns anyway.
    pub async fn run_until(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServerError> {
        let Self {
            listener,
            state,
            stop,
            changes,
        } = self;
        let reaper = tokio::spawn(reap_forever(state.clone()));
        let app = app(state.clone());
        let serving = axum::serve(listener, app).with_graceful_shutdown(state.shutting_down());
        let grace = state.config.shutdown_grace;
        let served = tokio::select! {
            served = serving.into_future() => served,
            () = async {
                shutdown.await;
                tracing::info!(grace_s = grace.as_secs_f64(), "shutting down");
                stop.send_replace(true);
                tokio::time::sleep(grace).await;
            } => {
                tracing::warn!(
                    grace_s = grace.as_secs_f64(),
                    "requests still open after the shutdown grace period; stopping anyway"
                );
                Ok(())
            }
        };
        reaper.abort();
        if let Some(changes) = changes {
            changes.abort();
        }
        state.store.close().await;
        served.map_err(|source| ServerError::Io {
            context: "serving".into(),
            source,
        })
    }
}

/// The router.
fn app(state: AppState) -> Router {
    routes::router(state)
}

async fn reap_forever(state: AppState) {
    let mut tick = tokio::time::interval(state.config.reap_interval);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        match state.store.reap().await {
            Ok(reaped) => {
                if reaped.requeued > 0 {
                    state.queued.notify_waiters();
                }
                for id in &reaped.runs {
                    state.observe_end(*id).await;
                    state.changed(*id);
                }
                if !reaped.runs.is_empty() {
                    tracing::warn!(
                        requeued = reaped.requeued,
                        failed = reaped.failed,
                        cancelled = reaped.cancelled,
                        "reaped expired leases"
                    );
                }
                state.metrics.leases_expired(reaped.runs.len() as u64);
            }
            Err(e) => tracing::error!(error.message = %e, "reaper failed"),
        }
    }
}
