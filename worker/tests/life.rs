//! The worker's life against a server in this process (port 0, a temporary data directory):
//! one lease at a time (`Worker::try_execute_one`), the deadline that checkpoints and releases
//! a run for another worker to finish bit for bit, and the ends of `run_until_stopped`
//! (`max_runs`, `idle_exit`, the deadline with nothing to do).

use std::time::{Duration, Instant};

use shearflow_protocol::{ArtifactKind, ArtifactList, ArtifactView, RunState, RunView};
use shearflow_server::{Config, Server};
use shearflow_worker::{Executed, Stopped, Tried, Worker, WorkerConfig, run_until_stopped};
use tokio::sync::watch;

/// A run of a fraction of a second: 8 cells, 100 steps.
const SMALL: &str = r#"{"name":"small","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":8},"run":{"t_end":1.0,"sample_every":0.1}}"#;

/// A longer run: 8 cells, about 440 steps, a checkpoint every 0.5 time units (about 22
/// steps).
const LONG: &str = r#"{"name":"long","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":8},
    "run":{"t_end":10.0,"sample_every":0.05,"checkpoint_every":0.5}}"#;

/// A server on port 0 with its data in a temporary directory, and a client of it.
struct Harness {
    url: String,
    http: reqwest::Client,
    data: tempfile::TempDir,
}

impl Harness {
    async fn start() -> Self {
        let data = tempfile::tempdir().unwrap();
        let config = Config::new(data.path().join("server"), "127.0.0.1:0".parse().unwrap());
        let server = Server::build(config).await.unwrap();
        let url = server.url();
        tokio::spawn(async move { server.run_until(std::future::pending()).await.unwrap() });
        Self {
            url,
            http: reqwest::Client::new(),
            data,
        }
    }

    /// A worker of this server, `name`, with its own work folder and short long-polls.
    fn worker(&self, name: &str) -> WorkerConfig {
        let mut config = WorkerConfig::new(&self.url, None);
        config.worker_id = name.into();
        config.work_dir = self.data.path().join(name);
        config.lease_wait = Duration::from_millis(500);
        config
    }

    async fn submit(&self, case: &str) -> i64 {
        let r = self
            .http
            .post(format!("{}/v1/runs", self.url))
            .header("content-type", "application/json")
            .body(case.to_owned())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
        r.json::<RunView>().await.unwrap().id
    }

    async fn run(&self, id: i64) -> RunView {
        let url = format!("{}/v1/runs/{id}", self.url);
        self.http
            .get(url)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    async fn artifacts(&self, id: i64) -> Vec<ArtifactView> {
        let url = format!("{}/v1/runs/{id}/artifacts", self.url);
        let list: ArtifactList = self
            .http
            .get(url)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        list.artifacts
    }

    async fn download(&self, a: &ArtifactView) -> Vec<u8> {
        let r = self
            .http
            .get(format!("{}{}", self.url, a.href))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", a.href);
        let bytes = r.bytes().await.unwrap().to_vec();
        assert_eq!(
            format!("blake3:{}", blake3::hash(&bytes).to_hex()),
            a.blake3
        );
        bytes
    }

    /// `series.csv` and the newest checkpoint of a finished run, as the server serves them.
    async fn finished_outputs(&self, id: i64) -> (Vec<u8>, ArtifactView, Vec<u8>) {
        let artifacts = self.artifacts(id).await;
        let series = artifacts.iter().find(|a| a.name == "series.csv").unwrap();
        let newest = artifacts
            .iter()
            .filter(|a| a.kind == ArtifactKind::Checkpoint)
            .max_by_key(|a| a.step)
            .unwrap()
            .clone();
        (
            self.download(series).await,
            newest.clone(),
            self.download(&newest).await,
        )
    }
}

fn no_shutdown() -> (watch::Sender<bool>, watch::Receiver<bool>) {
    watch::channel(false)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn try_execute_one_says_empty_queue_then_runs_a_queued_run() {
    let h = Harness::start().await;
    let worker = Worker::new(h.worker("one")).unwrap();
    let (_keep, shutdown) = no_shutdown();
    let asked = Instant::now();
    let tried = worker
        .try_execute_one(Duration::from_millis(300), shutdown.clone())
        .await
        .unwrap();
    assert_eq!(tried, Tried::EmptyQueue);
    assert!(
        asked.elapsed() >= Duration::from_millis(250),
        "no long-poll"
    );

    let id = h.submit(SMALL).await;
    let tried = worker
        .try_execute_one(Duration::from_secs(5), shutdown)
        .await
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: id }));
    let view = h.run(id).await;
    assert_eq!(view.state, RunState::Succeeded, "{view:?}");
    assert_eq!(view.attempts.len(), 1);
    assert_eq!(view.attempts[0].worker, "one");
    // The attempt's folder is gone once its outputs are on the server.
    assert_eq!(
        std::fs::read_dir(&worker.config().work_dir)
            .unwrap()
            .count(),
        0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_deadline_releases_a_run_that_another_worker_finishes_byte_identical() {
    let h = Harness::start().await;
    let (_keep, shutdown) = no_shutdown();

    // Never interrupted; how long it takes here sets the deadline below.
    let reference = h.submit(LONG).await;
    let whole = Worker::new(h.worker("whole")).unwrap();
    let started = Instant::now();
    let tried = whole
        .try_execute_one(Duration::from_secs(5), shutdown.clone())
        .await
        .unwrap();
    let took = started.elapsed();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: reference }));
    let (ref_series, ref_ckpt, ref_ckpt_bytes) = h.finished_outputs(reference).await;
    let last_periodic = ref_ckpt.step.unwrap();

    // The same case, stopped by the first worker's deadline, finished by a second worker.
    // The deadline is a fraction of the uninterrupted run's time; on a machine whose load
    // changed enough that the run ends before it anyway, again with a smaller fraction.
    let mut released = None;
    for fraction in [4, 16, 64] {
        let id = h.submit(LONG).await;
        let mut first = h.worker("first");
        first.deadline = Some(Instant::now() + took / fraction);
        let first = Worker::new(first).unwrap();
        let tried = first
            .try_execute_one(Duration::from_secs(5), shutdown.clone())
            .await
            .unwrap();
        match tried {
            Tried::Ran(Executed::Released { run_id }) if run_id == id => {
                released = Some(id);
                break;
            }
            Tried::Ran(Executed::Finished { run_id }) if run_id == id => {
                eprintln!("the run ended before a deadline of 1/{fraction} of {took:?}");
            }
            other => panic!("run {id}: {other:?}"),
        }
    }
    let id = released.expect("no deadline fell inside the run");
    let view = h.run(id).await;
    assert_eq!(
        view.state,
        RunState::Queued,
        "a release, not a failure: {view:?}"
    );
    assert_eq!(view.outcome, None);
    assert_eq!(view.attempts[0].exit.as_deref(), Some("released"));
    // The stop wrote and uploaded a checkpoint of the step it stopped at, mid-way.
    let stop = h
        .artifacts(id)
        .await
        .into_iter()
        .filter(|a| a.kind == ArtifactKind::Checkpoint)
        .max_by_key(|a| a.step)
        .expect("the release left a checkpoint");
    let stop_step = stop.step.unwrap();
    assert!(
        stop_step > 0 && stop_step < last_periodic,
        "stopped at step {stop_step}, not mid-way"
    );

    let second = Worker::new(h.worker("second")).unwrap();
    let tried = second
        .try_execute_one(Duration::from_secs(5), shutdown)
        .await
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: id }));
    let view = h.run(id).await;
    assert_eq!(view.state, RunState::Succeeded, "{view:?}");
    let resumed = view.attempts[1].resumed_from.as_ref().expect("resumed");
    assert_eq!(
        (resumed.name.as_str(), resumed.step),
        (stop.name.as_str(), stop_step)
    );

    let (series, ckpt, ckpt_bytes) = h.finished_outputs(id).await;
    assert_eq!(
        (ckpt.name.as_str(), ckpt.attempt),
        (ref_ckpt.name.as_str(), 2)
    );
    assert!(series == ref_series, "series.csv differs after the release");
    assert!(
        ckpt_bytes == ref_ckpt_bytes,
        "the final checkpoint differs after the release"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn max_runs_idle_exit_and_the_deadline_end_the_worker_as_stated() {
    let h = Harness::start().await;
    let (_keep, shutdown) = no_shutdown();
    let ids = [
        h.submit(SMALL).await,
        h.submit(SMALL).await,
        h.submit(SMALL).await,
    ];

    // Two runs, then it exits, leaving the third queued.
    let mut two = h.worker("two");
    two.max_runs = Some(2);
    let stopped = tokio::time::timeout(
        Duration::from_secs(60),
        run_until_stopped(two, shutdown.clone()),
    )
    .await
    .expect("max_runs ends the worker")
    .unwrap();
    assert_eq!(stopped, Stopped::MaxRuns);
    let mut states = Vec::new();
    for id in ids {
        states.push(h.run(id).await.state);
    }
    assert_eq!(
        states,
        [RunState::Succeeded, RunState::Succeeded, RunState::Queued]
    );

    // Idle for a second after its last run: it takes the third and exits.
    let mut idle = h.worker("idle");
    idle.idle_exit = Some(Duration::from_secs(1));
    let started = Instant::now();
    let stopped = tokio::time::timeout(
        Duration::from_secs(60),
        run_until_stopped(idle, shutdown.clone()),
    )
    .await
    .expect("idle_exit ends the worker")
    .unwrap();
    let lived = started.elapsed();
    assert_eq!(stopped, Stopped::Idle);
    assert_eq!(h.run(ids[2]).await.state, RunState::Succeeded);
    let view = h.run(ids[2]).await;
    assert_eq!(view.attempts[0].worker, "idle");
    assert!(lived >= Duration::from_secs(1), "exited after {lived:?}");

    // An idle limit of 0 drains the queue: nothing is queued, so it exits at the first answer.
    let mut drain = h.worker("drain");
    drain.lease_wait = Duration::from_secs(30);
    drain.idle_exit = Some(Duration::ZERO);
    let started = Instant::now();
    let stopped = run_until_stopped(drain, shutdown.clone()).await.unwrap();
    assert_eq!(stopped, Stopped::Idle);
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "{:?}",
        started.elapsed()
    );

    // Nothing to do and a deadline: it exits then, without waiting out a long-poll.
    let mut late = h.worker("late");
    late.lease_wait = Duration::from_secs(30);
    late.deadline = Some(Instant::now() + Duration::from_millis(800));
    let started = Instant::now();
    let stopped = run_until_stopped(late, shutdown.clone()).await.unwrap();
    let lived = started.elapsed();
    assert_eq!(stopped, Stopped::Deadline);
    assert!(
        lived >= Duration::from_millis(700) && lived < Duration::from_secs(10),
        "exited after {lived:?}"
    );

    // Shutdown while idle ends it at once.
    let (stop, shutdown) = watch::channel(false);
    let mut plain = h.worker("plain");
    plain.lease_wait = Duration::from_secs(30);
    let life = tokio::spawn(run_until_stopped(plain, shutdown));
    tokio::time::sleep(Duration::from_millis(200)).await;
    let asked = Instant::now();
    stop.send(true).unwrap();
    let stopped = tokio::time::timeout(Duration::from_secs(10), life)
        .await
        .expect("shutdown ends the worker")
        .unwrap()
        .unwrap();
    assert_eq!(stopped, Stopped::Shutdown);
    assert!(asked.elapsed() < Duration::from_secs(5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_suspension_statistics_of_a_run_are_uploaded_as_artifacts() {
    let h = Harness::start().await;
    let worker = Worker::new(h.worker("stats")).unwrap();
    let (_keep, shutdown) = no_shutdown();
    let case = r#"{"name":"stats","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
        "fluid":{"model":"newtonian"},"numerics":{"cells":16,"dt":0.01},
        "run":{"t_end":0.1,"sample_every":0.02},
        "output":{"particle_windows":[[0.0,0.04],[0.06,0.1]],"phi_bins":4},
        "particles":[{"a":0.2,"b":0.1,"position":[0.25,0.0,0.25],"orientation":[1,0.5,0]}]}"#;
    let id = h.submit(case).await;
    let tried = worker
        .try_execute_one(Duration::from_secs(5), shutdown)
        .await
        .unwrap();
    assert_eq!(tried, Tried::Ran(Executed::Finished { run_id: id }));
    let artifacts = h.artifacts(id).await;
    for (name, rows) in [
        (shearflow_runner::ALPHA_PDF_NAME, 2 * 9),
        (shearflow_runner::PHI_PROFILE_NAME, 2 * 4),
        (shearflow_runner::WINDOW_PARTICLES_NAME, 2),
    ] {
        let a = artifacts
            .iter()
            .find(|a| a.name == name)
            .unwrap_or_else(|| panic!("{name} in {artifacts:?}"));
        let text = String::from_utf8(h.download(a).await).unwrap();
        assert_eq!(text.lines().count(), 1 + rows, "{name}: {text}");
    }
}
