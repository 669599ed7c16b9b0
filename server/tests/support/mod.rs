//! The two backends for the store's tests: a SQLite file in a temp dir, and a fresh database
//! in the PostgreSQL that `SHEARFLOW_TEST_POSTGRES` names (a URL: `.ci/postgres.sh start`
//! prints one). Without that URL the PostgreSQL tests are skipped, loudly (on the terminal,
//! past the test harness's capture), except under CI (`CI=true`), where they fail: in CI they
//! must run.

#![allow(dead_code, unreachable_pub)]

use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};

use shearflow_protocol::{CALIBRATION_FORMAT, Calibration, CalibrationPoint};
use shearflow_server::Store;
use sqlx::Connection;

/// The variable with the PostgreSQL URL of the tests.
pub const POSTGRES_ENV: &str = "SHEARFLOW_TEST_POSTGRES";

/// The server PostgreSQL the tests use, or `None` (after saying so) when there is none to
/// use outside CI. Panics in CI without one.
pub fn postgres_url(test: &str) -> Option<String> {
    match std::env::var(POSTGRES_ENV) {
        Ok(url) if !url.is_empty() => Some(url),
        _ => {
            let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
            assert!(
                !ci,
                "{test}: {POSTGRES_ENV} is unset under CI=true: the PostgreSQL tests must run \
                 in CI (.ci/run starts PostgreSQL with .ci/postgres.sh)"
            );
            // Straight to the terminal: the harness captures only print!/eprint!.
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {test} on PostgreSQL: {POSTGRES_ENV} is unset \
                 (eval \"$(bash .ci/postgres.sh start)\" starts one)"
            );
            None
        }
    }
}

/// `url` with its database name replaced by `name`.
pub fn with_database(url: &str, name: &str) -> String {
    let (base, query) = match url.split_once('?') {
        Some((b, q)) => (b, Some(q)),
        None => (url, None),
    };
    let (scheme, rest) = base.split_once("://").expect("a URL with a scheme");
    let authority = rest.split('/').next().unwrap_or("");
    let mut out = format!("{scheme}://{authority}/{name}");
    if let Some(q) = query {
        out.push('?');
        out.push_str(q);
    }
    out
}

/// A new empty database on the server of `url`: its URL and name.
pub async fn fresh_database(url: &str) -> (String, String) {
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let name = format!(
        "sf_test_{}_{}_{nanos}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    );
    let mut admin = sqlx::PgConnection::connect(url)
        .await
        .unwrap_or_else(|e| panic!("connecting to {POSTGRES_ENV}: {e}"));
    sqlx::query(&format!("CREATE DATABASE \"{name}\""))
        .execute(&mut admin)
        .await
        .unwrap();
    admin.close().await.unwrap();
    (with_database(url, &name), name)
}

/// Drops database `name` of the server of `url` (closing whatever still uses it).
pub async fn drop_database(url: &str, name: &str) {
    let mut admin = sqlx::PgConnection::connect(url).await.unwrap();
    sqlx::query(&format!("DROP DATABASE IF EXISTS \"{name}\" WITH (FORCE)"))
        .execute(&mut admin)
        .await
        .unwrap();
    let _ = admin.close().await;
}

/// A store under test and what it needs to be opened again.
pub struct TestStore {
    pub store: Store,
    /// The SQLite file's folder (also the data folder of servers on it).
    pub dir: tempfile::TempDir,
    /// The database's URL: `sqlite://…` or `postgres…`.
    pub url: String,
    /// The PostgreSQL server's URL and the test database's name, to drop it.
    postgres: Option<(String, String)>,
}

impl TestStore {
    /// A SQLite store in a fresh temp dir.
    pub async fn sqlite() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.db");
        let store = Store::open(&path).await.unwrap();
        Self {
            store,
            url: format!("sqlite://{}", path.display()),
            dir,
            postgres: None,
        }
    }

    /// A PostgreSQL store in a fresh database, or `None` when the tests have no PostgreSQL.
    pub async fn postgres(test: &str) -> Option<Self> {
        let server = postgres_url(test)?;
        let (url, name) = fresh_database(&server).await;
        let store = Store::open_url(&url).await.unwrap();
        assert_eq!(store.backend_name(), "postgres");
        Some(Self {
            store,
            url,
            dir: tempfile::tempdir().unwrap(),
            postgres: Some((server, name)),
        })
    }

    /// Another store on the same database (a restart, or a second server).
    pub async fn reopen(&self) -> Store {
        Store::open_url(&self.url).await.unwrap()
    }

    /// Closes the store and drops a PostgreSQL test database.
    pub async fn finish(self) {
        self.store.close().await;
        if let Some((server, name)) = &self.postgres {
            drop_database(server, name).await;
        }
    }
}

/// Runs each named `async fn NAME(t: &TestStore)` once per backend: `sqlite::NAME` and
/// `postgres::NAME` (skipped without PostgreSQL outside CI).
#[macro_export]
macro_rules! on_both_backends {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
                async fn $name() {
                    let t = $crate::support::TestStore::sqlite().await;
                    super::$name(&t).await;
                    t.finish().await;
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
                async fn $name() {
                    let Some(t) =
                        $crate::support::TestStore::postgres(concat!("postgres::", stringify!($name))).await
                    else {
                        return;
                    };
                    super::$name(&t).await;
                    t.finish().await;
                }
            )*
        }
    };
}

/// A calibration as `shearflow bench --calibrate` writes one, measured with `threads` solver
/// threads: one Giesekus point at 64 cells (the store's and the lease tests' announcements).
pub fn calibration(threads: u32) -> Calibration {
    Calibration {
        format: CALIBRATION_FORMAT.into(),
        version: "0.1.0".into(),
        git_commit: "unknown".into(),
        cpu_model: "test cpu".into(),
        logical_cpus: 2,
        simd: "generic".into(),
        threads,
        measured_at: "2026-12-25T00:00:00+00:00".into(),
        checkpoint_bytes_per_second: 2e8,
        points: vec![CalibrationPoint {
            model: "giesekus".into(),
            cells: 64,
            ns_per_cell_step: 47.1,
            sample_ns_per_cell: 10.0,
            setup_ns_per_cell: 100.0,
            particle_nodes: Some(24),
            particle_ns_per_step: Some(1e5),
        }],
        log_points: Vec::new(),
    }
}
