//! The one harness of the end-to-end tests (`tests/tests/`): [`TestApp`], a service under
//! test, either the real `shearflow up` (server and local workers as processes, a real SQLite
//! file in a data directory, port 0) or a server in this process (`shearflow_server::Server`,
//! the same), with its tokens, its workers (`shearflow worker` processes) and its tear-down
//! (workers killed, then the server, when it is dropped). Tests poll with deadlines, never
//! sleep as synchronisation.
//!
//! The `shearflow` binary is the one cargo built beside these tests (README's
//! `cargo test --release --workspace` builds it, as the `shearflow` package's own tests need
//! it), or `SHEARFLOW_BIN`; [`bin`] refuses a binary older than any source it is built from,
//! so that a test never runs yesterday's code (`cargo build --release -p shearflow` first when
//! running this package alone).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime};

use futures_util::StreamExt;
use shearflow_protocol::{
    ArtifactKind, ArtifactList, ArtifactView, LogEvent, ProblemDetails, RunView, SseMessage,
    SseParser,
};
use shearflow_server::{Config, Server};

/// The `shearflow` binary under test (checked once per process: it exists and no source of
/// the workspace is newer).
pub fn bin() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let path = match std::env::var_os("SHEARFLOW_BIN") {
            Some(p) => PathBuf::from(p),
            None => {
                // target/<profile>/deps/<this test> → target/<profile>/shearflow
                let exe = std::env::current_exe().expect("the test's own path");
                let profile = exe
                    .parent()
                    .and_then(Path::parent)
                    .expect("the test runs from target/<profile>/deps");
                profile.join(format!("shearflow{}", std::env::consts::EXE_SUFFIX))
            }
        };
        let built = std::fs::metadata(&path)
            .and_then(|m| m.modified())
            .unwrap_or_else(|e| {
                panic!(
                    "no shearflow binary at {} ({e}): build it with `cargo build --release -p \
                     shearflow` (README's `cargo test --release --workspace` does)",
                    path.display()
                )
            });
        let root = Path::new(env!("CARGO_MANIFEST_DIR"))
            .parent()
            .expect("tests/ is in the workspace");
        if let Some(newer) = newer_source(root, built) {
            panic!(
                "{} is older than {}: rebuild it (`cargo build --release -p shearflow`)",
                path.display(),
                newer.display()
            );
        }
        path
    })
}

/// A source of the binary (Rust files, manifests, migrations, the dashboard) modified after
/// `built`, if any.
fn newer_source(root: &Path, built: SystemTime) -> Option<PathBuf> {
    let crates = [
        "api",
        "solver",
        "runner",
        "protocol",
        "server",
        "worker",
        "cli",
        "migrations",
    ];
    let mut stack: Vec<PathBuf> = crates.iter().map(|c| root.join(c)).collect();
    stack.push(root.join("Cargo.lock"));
    while let Some(path) = stack.pop() {
        let Ok(meta) = std::fs::metadata(&path) else {
            continue;
        };
        if meta.is_dir() {
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            // the crates' own tests, benches and examples are not part of the binary
            if matches!(name, "tests" | "benches" | "examples" | "target") {
                continue;
            }
            if let Ok(entries) = std::fs::read_dir(&path) {
                stack.extend(entries.filter_map(|e| e.ok().map(|e| e.path())));
            }
        } else if builds_into_the_binary(&path) && meta.modified().is_ok_and(|m| m > built) {
            return Some(path);
        }
    }
    None
}

/// Whether cargo rebuilds the binary when the file changes: Rust sources, manifests, the lock
/// file, the migrations (`server/build.rs`) and the dashboard (`include_str!`); not the
/// snapshot `server/openapi.json` or the examples.
fn builds_into_the_binary(path: &Path) -> bool {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    matches!(ext, "rs" | "toml" | "lock" | "sql")
        || path.components().any(|c| c.as_os_str() == "dashboard")
}

/// `blake3:` + hex of `data`.
pub fn blake3_of(data: &[u8]) -> String {
    format!("blake3:{}", blake3::hash(data).to_hex())
}

/// Spawns `cmd` (a `shearflow up …` command) with stdout piped and waits until it has printed
/// `shearflow: serving URL …` and `shearflow: ready`; returns the child and the URL.
fn start_up(mut cmd: Command, stderr: Stdio) -> (Child, String) {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("starting shearflow up");
    let stdout = child.stdout.take().expect("stdout is piped");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut url = None;
    loop {
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("shearflow up printed its URL and `ready`");
        if let Some(rest) = line.strip_prefix("shearflow: serving ") {
            url = rest.split_whitespace().next().map(str::to_owned);
        }
        if line == "shearflow: ready" {
            break;
        }
    }
    (child, url.expect("a serving line"))
}

/// How to start `shearflow up` ([`TestApp::up`] is the plain one).
#[derive(Debug)]
pub struct Up {
    data: PathBuf,
    workers: usize,
    bind: String,
    lease_ttl: Option<f64>,
    args: Vec<String>,
    envs: Vec<(String, String)>,
    stderr: Option<Stdio>,
}

impl Up {
    /// `shearflow up --workers 0 --bind 127.0.0.1:0 --data DATA`, `RUST_LOG=warn`, no token in
    /// the environment.
    pub fn new(data: &Path) -> Self {
        Self {
            data: data.to_path_buf(),
            workers: 0,
            bind: "127.0.0.1:0".into(),
            lease_ttl: None,
            args: Vec::new(),
            envs: Vec::new(),
            stderr: None,
        }
    }

    /// `--workers N`.
    pub fn workers(mut self, n: usize) -> Self {
        self.workers = n;
        self
    }

    /// `--bind ADDR`.
    pub fn bind(mut self, bind: &str) -> Self {
        self.bind = bind.into();
        self
    }

    /// `--lease-ttl SECONDS`.
    pub fn lease_ttl(mut self, seconds: f64) -> Self {
        self.lease_ttl = Some(seconds);
        self
    }

    /// More arguments to `up`.
    pub fn args(mut self, args: &[&str]) -> Self {
        self.args.extend(args.iter().map(|a| a.to_string()));
        self
    }

    /// An environment variable of `up` (and so of its local workers).
    pub fn env(mut self, name: &str, value: &str) -> Self {
        self.envs.push((name.into(), value.into()));
        self
    }

    /// `up`'s stderr (inherited by default).
    pub fn stderr(mut self, stderr: Stdio) -> Self {
        self.stderr = Some(stderr);
        self
    }

    /// Starts it and waits until it is ready.
    pub fn start(self) -> TestApp {
        let mut cmd = Command::new(bin());
        cmd.args(["up", "--workers", &self.workers.to_string()])
            .args(["--bind", &self.bind])
            .arg("--data")
            .arg(&self.data)
            .env("RUST_LOG", "warn")
            .env_remove("SHEARFLOW_TOKEN");
        if let Some(ttl) = self.lease_ttl {
            cmd.args(["--lease-ttl", &ttl.to_string()]);
        }
        cmd.args(&self.args);
        for (name, value) in &self.envs {
            cmd.env(name, value);
        }
        let (child, url) = start_up(cmd, self.stderr.unwrap_or_else(Stdio::inherit));
        TestApp::new(url, self.data, Service::Process(child), None)
    }
}

/// What serves a [`TestApp`].
#[derive(Debug)]
enum Service {
    /// `shearflow up`.
    Process(Child),
    /// A server in this process.
    InProcess(tokio::task::JoinHandle<()>),
}

/// A service under test: where it listens, a client (with a bearer token when one is set),
/// its data directory, and the worker processes started for it. Dropping it kills the
/// workers, then the server.
#[derive(Debug)]
pub struct TestApp {
    /// `http://127.0.0.1:PORT`.
    pub url: String,
    /// The client of every request.
    pub http: reqwest::Client,
    /// Sent as the bearer token of [`TestApp::req`] and to the CLI, when set.
    pub token: Option<String>,
    /// The server's data directory.
    pub data: PathBuf,
    /// How long [`TestApp::wait_for`] and the event readers wait.
    pub deadline: Duration,
    service: Service,
    workers: Vec<Child>,
    work: tempfile::TempDir,
    /// The data directory, when the harness made it.
    _data_dir: Option<tempfile::TempDir>,
}

impl Drop for TestApp {
    fn drop(&mut self) {
        for w in &mut self.workers {
            let _ = w.kill();
            let _ = w.wait();
        }
        match &mut self.service {
            Service::Process(child) => {
                let _ = child.kill();
                let _ = child.wait();
            }
            Service::InProcess(task) => task.abort(),
        }
    }
}

impl TestApp {
    fn new(url: String, data: PathBuf, service: Service, dir: Option<tempfile::TempDir>) -> Self {
        Self {
            url,
            http: reqwest::Client::new(),
            token: None,
            data,
            deadline: Duration::from_secs(60),
            service,
            workers: Vec::new(),
            work: tempfile::tempdir().expect("a temporary folder"),
            _data_dir: dir,
        }
    }

    /// `shearflow up` on `data` with `workers` local workers, bound to `bind`, leases of
    /// `lease_ttl` seconds ([`Up`] for more).
    pub fn up(data: &Path, workers: usize, bind: &str, lease_ttl: f64) -> Self {
        Up::new(data)
            .workers(workers)
            .bind(bind)
            .lease_ttl(lease_ttl)
            .start()
    }

    /// A server in this process on port 0 of the loopback, in a temporary data directory,
    /// with `configure` applied to its default configuration.
    pub async fn in_process(configure: impl FnOnce(&mut Config)) -> Self {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let mut config = Config::new(
            dir.path().to_path_buf(),
            "127.0.0.1:0".parse().expect("an address"),
        );
        configure(&mut config);
        let server = Server::build(config).await.expect("the server starts");
        let url = server.url();
        let task = tokio::spawn(async move {
            server
                .run_until(std::future::pending())
                .await
                .expect("the server runs");
        });
        let data = dir.path().to_path_buf();
        Self::new(url, data, Service::InProcess(task), Some(dir))
    }

    /// The `shearflow up` process.
    ///
    /// # Panics
    /// For a server in this process.
    pub fn child(&mut self) -> &mut Child {
        match &mut self.service {
            Service::Process(child) => child,
            Service::InProcess(_) => panic!("a server in this process has no child"),
        }
    }

    /// The id of the `shearflow up` process.
    ///
    /// # Panics
    /// For a server in this process.
    pub fn pid(&self) -> u32 {
        match &self.service {
            Service::Process(child) => child.id(),
            Service::InProcess(_) => panic!("a server in this process has no pid"),
        }
    }

    /// A token made by `shearflow token create` in this service's data directory.
    pub fn create_token(&self, name: &str, role: &str) -> String {
        create_token(&self.data, name, role)
    }

    /// Starts a `shearflow worker` process for this service (one solver thread, its own work
    /// folder, [`TestApp::token`] as its token); returns its index for
    /// [`TestApp::kill_worker`].
    pub fn start_worker(&mut self) -> usize {
        let n = self.workers.len();
        let mut cmd = Command::new(bin());
        cmd.args(["worker", "--server", &self.url])
            .arg("--work-dir")
            .arg(self.work.path().join(format!("w{n}")))
            .env("RUST_LOG", "warn")
            .env("RAYON_NUM_THREADS", "1");
        match &self.token {
            Some(t) => cmd.env("SHEARFLOW_TOKEN", t),
            None => cmd.env_remove("SHEARFLOW_TOKEN"),
        };
        self.workers
            .push(cmd.spawn().expect("starting shearflow worker"));
        n
    }

    /// The worker process of index `n`.
    pub fn worker(&mut self, n: usize) -> &mut Child {
        &mut self.workers[n]
    }

    /// SIGKILL of worker `n`: no release, no last upload; only the lease's expiry frees its
    /// run.
    pub fn kill_worker(&mut self, n: usize) {
        self.workers[n].kill().expect("the worker is ours");
        self.workers[n].wait().expect("the worker is reaped");
    }

    /// A request to `path`, with the bearer token when one is set.
    pub fn req(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let r = self.http.request(method, format!("{}{path}", self.url));
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    /// Posts a case (JSON) to `/v1/runs`.
    pub async fn post_case(&self, body: &str) -> reqwest::Response {
        self.req(reqwest::Method::POST, "/v1/runs")
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .expect("the server answers")
    }

    /// Submits a case that must be accepted (202, `Location` naming the run).
    pub async fn submit(&self, body: &str) -> RunView {
        let response = self.post_case(body).await;
        let status = response.status();
        assert_eq!(status, 202, "{}", response.text().await.unwrap_or_default());
        let location = response.headers()["location"]
            .to_str()
            .expect("ASCII")
            .to_string();
        let run: RunView = response.json().await.expect("a run view");
        assert_eq!(location, format!("/v1/runs/{}", run.id));
        run
    }

    /// `GET /v1/runs/{id}` (must answer 200).
    pub async fn run(&self, id: i64) -> RunView {
        let response = self
            .req(reqwest::Method::GET, &format!("/v1/runs/{id}"))
            .send()
            .await
            .expect("the server answers");
        assert_eq!(response.status(), 200);
        response.json().await.expect("a run view")
    }

    /// Polls run `id` until `done` holds, or panics at the deadline.
    pub async fn wait_for(&self, id: i64, what: &str, done: impl Fn(&RunView) -> bool) -> RunView {
        let start = Instant::now();
        loop {
            let run = self.run(id).await;
            if done(&run) {
                return run;
            }
            assert!(
                start.elapsed() < self.deadline,
                "run {id} never became {what}: {run:?}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// `GET /v1/runs/{id}/artifacts`.
    pub async fn artifact_list(&self, id: i64) -> ArtifactList {
        self.req(reqwest::Method::GET, &format!("/v1/runs/{id}/artifacts"))
            .send()
            .await
            .expect("the server answers")
            .json()
            .await
            .expect("an artifact list")
    }

    /// The artifacts of run `id`.
    pub async fn artifacts(&self, id: i64) -> Vec<ArtifactView> {
        self.artifact_list(id).await.artifacts
    }

    /// Submits a case that must be refused: asserts the 422 problem+json answer, returns it.
    pub async fn refused(&self, body: &str) -> ProblemDetails {
        let response = self.post_case(body).await;
        assert_eq!(response.status(), 422);
        assert_eq!(
            response.headers()["content-type"],
            "application/problem+json"
        );
        response.json().await.expect("a problem")
    }

    /// `POST /v1/runs/{id}/cancel` (must answer 202).
    pub async fn cancel(&self, id: i64) -> RunView {
        let response = self
            .req(reqwest::Method::POST, &format!("/v1/runs/{id}/cancel"))
            .send()
            .await
            .expect("the server answers");
        assert_eq!(response.status(), 202);
        response.json().await.expect("a run view")
    }

    /// The status of a request with these extra headers (and `body`, as JSON, if given).
    pub async fn status(
        &self,
        method: reqwest::Method,
        path: &str,
        headers: &[(&str, &str)],
        body: Option<&str>,
    ) -> u16 {
        let mut req = self.req(method, path);
        for (name, value) in headers {
            req = req.header(*name, *value);
        }
        if let Some(body) = body {
            req = req
                .header("content-type", "application/json")
                .body(body.to_string());
        }
        req.send()
            .await
            .expect("the server answers")
            .status()
            .as_u16()
    }

    /// Reads run `id`'s events after `last`, up to `max` events or the end of the stream.
    pub async fn events(&self, id: i64, last: Option<i64>, max: usize) -> Vec<SseMessage> {
        let mut req = self.req(reqwest::Method::GET, &format!("/v1/runs/{id}/events"));
        if let Some(last) = last {
            req = req.header("last-event-id", last.to_string());
        }
        let response = req.send().await.expect("the server answers");
        assert_eq!(response.status(), 200);
        assert!(
            response.headers()["content-type"]
                .to_str()
                .expect("ASCII")
                .starts_with("text/event-stream")
        );
        let mut body = response.bytes_stream();
        let mut parser = SseParser::default();
        let mut out = Vec::new();
        let read = async {
            while let Some(chunk) = body.next().await {
                out.extend(parser.feed(&chunk.expect("a chunk")));
                if out.len() >= max {
                    out.truncate(max);
                    break;
                }
            }
        };
        tokio::time::timeout(self.deadline, read)
            .await
            .expect("events within the deadline");
        out
    }

    /// The run's checkpoints, newest first.
    pub async fn checkpoints(&self, id: i64) -> Vec<ArtifactView> {
        let mut c: Vec<_> = self
            .artifacts(id)
            .await
            .into_iter()
            .filter(|a| a.kind == ArtifactKind::Checkpoint)
            .collect();
        c.sort_by_key(|a| std::cmp::Reverse(a.step));
        c
    }

    /// The bytes at `href` (must answer 200).
    pub async fn download(&self, href: &str) -> Vec<u8> {
        let r = self
            .req(reqwest::Method::GET, href)
            .send()
            .await
            .expect("the server answers");
        assert_eq!(r.status(), 200, "{href}");
        r.bytes().await.expect("a body").to_vec()
    }

    /// The output `name` of run `id` as the server serves it, checked against its listed hash.
    pub async fn output(&self, id: i64, name: &str) -> Vec<u8> {
        let a = self
            .artifacts(id)
            .await
            .into_iter()
            .find(|a| a.name == name)
            .unwrap_or_else(|| panic!("{name} stored"));
        let data = self.download(&a.href).await;
        assert_eq!(blake3_of(&data), a.blake3);
        data
    }

    /// The run's whole log, read from the SSE route until nothing comes for `quiet`.
    pub async fn log(&self, id: i64, quiet: Duration) -> Vec<LogEvent> {
        let r = self
            .req(reqwest::Method::GET, &format!("/v1/runs/{id}/events"))
            .send()
            .await
            .expect("the server answers");
        assert_eq!(r.status(), 200);
        let mut body = r.bytes_stream();
        let mut parser = SseParser::default();
        let mut out = Vec::new();
        while let Ok(Some(Ok(chunk))) = tokio::time::timeout(quiet, body.next()).await {
            for m in parser.feed(&chunk) {
                out.push(LogEvent::from_parts(&m.event, &m.data).expect("a log event"));
            }
        }
        out
    }

    /// Where the artifact store keeps the blob of this hash.
    pub fn blob_path(&self, blake3: &str) -> PathBuf {
        let hex = blake3.strip_prefix("blake3:").expect("a blake3: hash");
        self.data.join("artifacts/blobs").join(&hex[..2]).join(hex)
    }

    /// Runs `shearflow ARGS --server URL` (with the token, where there is one) as a client.
    pub fn cli(&self, args: &[&str]) -> std::process::Output {
        self.cli_in(Path::new("."), args)
    }

    /// [`TestApp::cli`] in the working directory `dir`.
    pub fn cli_in(&self, dir: &Path, args: &[&str]) -> std::process::Output {
        let mut cmd = Command::new(bin());
        cmd.current_dir(dir)
            .args(args)
            .args(["--server", &self.url]);
        match &self.token {
            Some(t) => cmd.env("SHEARFLOW_TOKEN", t),
            None => cmd.env_remove("SHEARFLOW_TOKEN"),
        };
        cmd.output().expect("running shearflow")
    }
}

/// A token made by `shearflow token create` in the data directory `data`.
pub fn create_token(data: &Path, name: &str, role: &str) -> String {
    let out = Command::new(bin())
        .args(["token", "create", "--name", name, "--role", role])
        .arg("--data")
        .arg(data)
        .output()
        .expect("running shearflow token create");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .expect("UTF-8")
        .trim()
        .to_string()
}

/// A `shearflow worker` of `url` that the test manages itself (one solver thread).
pub fn spawn_worker(url: &str, token: Option<&str>) -> Child {
    let mut cmd = Command::new(bin());
    cmd.args(["worker", "--server", url])
        .env("RUST_LOG", "warn")
        .env("RAYON_NUM_THREADS", "1");
    match token {
        Some(t) => cmd.env("SHEARFLOW_TOKEN", t),
        None => cmd.env_remove("SHEARFLOW_TOKEN"),
    };
    cmd.spawn().expect("starting shearflow worker")
}
