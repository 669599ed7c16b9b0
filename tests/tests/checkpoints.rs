//! Checkpoints and resume through the service, with real processes: `shearflow up` (no local
//! workers), `shearflow worker` processes killed with SIGKILL, a real SQLite file in a temp
//! dir, port 0, short leases, polling with deadlines (never a sleep as synchronisation).
//! Every finished run's `series.csv`, downloaded from the server, is compared byte for byte
//! with `shearflow run` of the same case, never interrupted.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use shearflow_protocol::{ArtifactView, LogEvent, ProblemDetails, RunEvent, RunOutcome, RunState};
use shearflow_tests::{TestApp, Up, bin, blake3_of};

const DEADLINE: Duration = Duration::from_secs(120);
/// Lease length of these tests: a killed worker's run is back in the queue within it.
const LEASE_TTL: f64 = 1.5;

/// A Giesekus case on a 16-cell grid: about 4000 steps, a few seconds of one core, a
/// checkpoint every time unit (100 steps, 40 in the run).
fn case(name: &str) -> String {
    format!(
        r#"{{"name":"{name}","domain":{{"lx":0.5,"ly":1.0,"lz":0.5}},"flow":{{"re":0.5}},
        "fluid":{{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091}},
        "numerics":{{"cells":16}},
        "run":{{"t_end":40.0,"sample_every":0.05,"checkpoint_every":1.0}}}}"#
    )
}

/// `series.csv` of the case run by `shearflow run`, never interrupted (once per process).
fn reference_series() -> &'static [u8] {
    static REFERENCE: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    REFERENCE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let case_path = dir.path().join("case.json");
        std::fs::write(&case_path, case("reference")).unwrap();
        let out = dir.path().join("out");
        let started = Instant::now();
        let status = Command::new(bin())
            .arg("run")
            .arg(&case_path)
            .arg("--out")
            .arg(&out)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success(), "shearflow run failed: {status:?}");
        eprintln!("reference run: {:?}", started.elapsed());
        std::fs::read(out.join("series.csv")).unwrap()
    })
}

/// A deterministic generator for the kill points (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in `[lo, hi)`.
    fn between(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `shearflow up` without local workers, leases of [`LEASE_TTL`], fault injection on (the
/// tests corrupt checkpoints), the deadline of these longer runs.
fn spawn_up(data: &Path) -> TestApp {
    let mut up = Up::new(data)
        .lease_ttl(LEASE_TTL)
        .env("SHEARFLOW_FAULT_INJECTION", "1")
        .start();
    up.deadline = DEADLINE;
    up
}

fn steps_of(series: &[u8]) -> u64 {
    let text = std::str::from_utf8(series).unwrap();
    let last = text.lines().last().unwrap();
    last.split(',').nth(1).unwrap().parse().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_killed_at_random_moments_resume_bit_for_bit() {
    let reference = reference_series();
    let total = steps_of(reference);
    let data = tempfile::tempdir().unwrap();
    let mut up = spawn_up(data.path());
    let mut rng = Rng(0x5eed_c0ff_ee15_2026);
    let started = Instant::now();
    // Two runs, two kills each (a third lost lease would fail the run: MAX_LOST_LEASES).
    for r in 0..2 {
        let run = up.submit(&case(&format!("killed-{r}"))).await;
        let mut worker = up.start_worker();
        let mut kills = Vec::new();
        for k in 0..2 {
            let from = if k == 0 { 0.1 } else { 0.55 };
            let target = (rng.between(from, from + 0.35) * total as f64) as u64;
            let seen = up
                .wait_for(run.id, &format!("past step {target}"), |v| {
                    v.state.is_terminal()
                        || (v.state == RunState::Running
                            && v.progress.is_some_and(|p| p.sample.step >= target))
                })
                .await;
            assert_eq!(seen.state, RunState::Running, "finished before the kill");
            up.kill_worker(worker);
            kills.push(seen.progress.unwrap().sample.step);
            // The next worker waits for the lease to expire, then resumes.
            worker = up.start_worker();
        }
        let done = up
            .wait_for(run.id, "finished", |v| v.state.is_terminal())
            .await;
        assert_eq!(done.state, RunState::Succeeded, "{done:?}");
        assert_eq!(done.attempts.len(), 3, "{done:?}");
        for (a, kill) in done.attempts.iter().zip(&kills) {
            assert_eq!(a.exit.as_deref(), Some("lease_expired"));
            eprintln!(
                "run {}: attempt {} killed near step {kill}",
                run.id, a.attempt
            );
        }
        for a in &done.attempts[1..] {
            let from = a.resumed_from.as_ref().expect("resumed from a checkpoint");
            eprintln!("  attempt {} resumed from step {}", a.attempt, from.step);
        }
        assert_eq!(
            up.output(run.id, "series.csv").await,
            reference,
            "run {}",
            run.id
        );
        up.kill_worker(worker);
    }
    eprintln!("4 kills in {:?}", started.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupt_newest_checkpoint_is_skipped_for_the_one_before() {
    let reference = reference_series();
    let data = tempfile::tempdir().unwrap();
    let mut up = spawn_up(data.path());
    let run = up.submit(&case("corrupt")).await;
    let w = up.start_worker();
    let id = run.id;
    let start = Instant::now();
    while up.checkpoints(id).await.len() < 2 {
        assert!(start.elapsed() < DEADLINE, "no two checkpoints");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    up.kill_worker(w);
    // An upload the worker sent before it died may still be landing on the server (seen on a
    // loaded machine: a third checkpoint stored after the list was read): take the list once
    // it has stopped changing.
    let names = |l: &[ArtifactView]| -> Vec<String> { l.iter().map(|c| c.name.clone()).collect() };
    let mut listed = up.checkpoints(id).await;
    loop {
        tokio::time::sleep(Duration::from_millis(300)).await;
        let again = up.checkpoints(id).await;
        if names(&again) == names(&listed) {
            break;
        }
        listed = again;
    }
    let (newest, older) = (&listed[0], &listed[1]);
    let blob = up.blob_path(&newest.blake3);
    let mut bytes = std::fs::read(&blob).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x40;
    std::fs::write(&blob, bytes).unwrap();
    // Never served as good.
    let r = up
        .req(reqwest::Method::GET, &newest.href)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 500);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(p.kind, "/problems/artifact-corrupt");

    let w = up.start_worker();
    let done = up.wait_for(id, "finished", |v| v.state.is_terminal()).await;
    assert_eq!(done.state, RunState::Succeeded, "{done:?}");
    let resumed = done.attempts[1].resumed_from.as_ref().unwrap();
    assert_eq!(resumed.name, older.name);
    let log = up.log(id, Duration::from_secs(2)).await;
    let skipped = log
        .iter()
        .find_map(|e| match e {
            LogEvent::Checkpoint(shearflow_protocol::CheckpointEvent::CheckpointSkipped(s)) => {
                Some(s.clone())
            }
            _ => None,
        })
        .expect("the log says a checkpoint was skipped");
    assert_eq!(
        (skipped.name.as_str(), skipped.attempt),
        (newest.name.as_str(), 2)
    );
    assert!(skipped.reason.contains("500"), "{skipped:?}");
    assert_eq!(up.output(id, "series.csv").await, reference);
    up.kill_worker(w);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_run_resumes_from_its_checkpoint_with_provenance_and_bundle() {
    let reference = reference_series();
    let total = steps_of(reference);
    let data = tempfile::tempdir().unwrap();
    let mut up = spawn_up(data.path());
    let run = up.submit(&case("resumed")).await;
    let id = run.id;
    let w = up.start_worker();
    up.wait_for(id, "a third done", |v| {
        v.progress.is_some_and(|p| p.sample.step >= total / 3)
    })
    .await;
    let r = up
        .req(reqwest::Method::POST, &format!("/v1/runs/{id}/cancel"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let cancelled = up
        .wait_for(id, "cancelled", |v| v.state.is_terminal())
        .await;
    assert_eq!(cancelled.state, RunState::Cancelled, "{cancelled:?}");
    // The stop wrote (and the worker uploaded) a checkpoint of the step it stopped at.
    let newest = up.checkpoints(id).await[0].clone();
    let stopped_at = newest.step.unwrap();
    assert!(stopped_at < total);
    let log_before = up.log(id, Duration::from_secs(2)).await.len();

    let r = up
        .req(reqwest::Method::POST, &format!("/v1/runs/{id}/resume"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let again = up
        .req(reqwest::Method::POST, &format!("/v1/runs/{id}/resume"))
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 409, "a second resume queues nothing");
    let done = up
        .wait_for(id, "finished", |v| v.state.is_terminal() && v.attempt == 2)
        .await;
    assert_eq!(done.state, RunState::Succeeded, "{done:?}");
    assert_eq!(done.outcome, Some(RunOutcome::Completed));
    let resumed = done.attempts[1].resumed_from.as_ref().unwrap();
    assert_eq!(resumed.step, stopped_at);

    // Continued, not restarted: the new attempt's first sample is after the checkpoint.
    let log = up.log(id, Duration::from_secs(2)).await;
    let first = log[log_before..]
        .iter()
        .find_map(|e| match e {
            LogEvent::Run(RunEvent::Progress(p)) => Some(p.sample.step),
            _ => None,
        })
        .unwrap();
    assert!(
        first > stopped_at,
        "first step {first} after resuming at {stopped_at}"
    );
    assert_eq!(up.output(id, "series.csv").await, reference);

    // `shearflow watch` replays the whole log of a finished run, checkpoints included, in
    // both modes, and exits with the run's outcome (0: succeeded).
    let watch = |json: bool| {
        let mut cmd = Command::new(bin());
        cmd.args(["watch", &id.to_string(), "--server", &up.url])
            .env_remove("SHEARFLOW_TOKEN");
        if json {
            cmd.arg("--json");
        }
        cmd.output().expect("running shearflow watch")
    };
    let text = watch(false);
    assert!(text.status.success(), "{text:?}");
    let lines = String::from_utf8(text.stderr).unwrap();
    let checkpoint_lines = lines.lines().filter(|l| l.contains(": checkpoint ckpt-"));
    assert!(checkpoint_lines.count() >= 2, "{lines}");
    assert!(
        lines.contains(&format!(
            "attempt 2 resumed from {} (step {stopped_at}",
            newest.name
        )),
        "{lines}"
    );
    assert!(lines.contains(&format!("run {id}: cancelled")), "{lines}");
    assert!(lines.contains(&format!("run {id} succeeded: ")), "{lines}");
    let json = watch(true);
    assert!(json.status.success(), "{json:?}");
    let events: Vec<serde_json::Value> = String::from_utf8(json.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let kinds: Vec<&str> = events
        .iter()
        .map(|e| e["event"].as_str().unwrap())
        .collect();
    for kind in ["state", "progress", "checkpoint", "restored", "end"] {
        assert!(kinds.contains(&kind), "{kind} in {kinds:?}");
    }
    assert_eq!(*kinds.last().unwrap(), "end");
    let ids: Vec<i64> = events.iter().map(|e| e["id"].as_i64().unwrap()).collect();
    assert!(
        ids.windows(2).all(|w| w[1] == w[0] + 1),
        "ids in order, no gap"
    );

    // Provenance: per attempt, captured by the platform; every hash matches what is served.
    let prov: serde_json::Value = up
        .req(reqwest::Method::GET, &format!("/v1/runs/{id}/provenance"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let attempts = prov["attempts"].as_array().unwrap();
    assert_eq!(attempts.len(), 2);
    assert_eq!(attempts[0]["exit"], "cancelled");
    assert_eq!(attempts[1]["resumed_from"]["step"], stopped_at);
    assert_eq!(attempts[1]["solver"]["resumed_from"]["step"], stopped_at);
    for a in attempts {
        let info = &a["worker_info"];
        for key in ["git_commit", "profile", "cpu_model", "version"] {
            assert!(info[key].is_string(), "worker_info.{key}: {info}");
        }
        assert!(info["git_dirty"].is_boolean() && info["threads"] == 1);
        assert_eq!(a["solver"]["case_hash"], prov["case_hash"]);
    }
    for a in prov["artifacts"].as_array().unwrap() {
        let data = up.download(a["href"].as_str().unwrap()).await;
        assert_eq!(blake3_of(&data), a["blake3"].as_str().unwrap(), "{a}");
    }

    let r = up
        .req(reqwest::Method::GET, &format!("/v1/runs/{id}/bundle"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let archive = r.bytes().await.unwrap();
    let names = tar_names(&archive);
    for n in [
        "ro-crate-metadata.json",
        "series.csv",
        "provenance.json",
        "case.json",
    ] {
        assert!(names.contains(&format!("run-{id}/{n}")), "{n} in {names:?}");
    }
    up.kill_worker(w);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_data_directory_that_refuses_writes_keeps_the_run_waiting_and_loses_nothing() {
    let reference = reference_series();
    let data = tempfile::tempdir().unwrap();
    let mut up = spawn_up(data.path());
    let run = up.submit(&case("full")).await;
    let id = run.id;
    let w = up.start_worker();
    let start = Instant::now();
    while up.checkpoints(id).await.is_empty() {
        assert!(start.elapsed() < DEADLINE, "no checkpoint");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let fault = |f: serde_json::Value| {
        up.req(reqwest::Method::PUT, "/v1/admin/faults")
            .json(&serde_json::json!({ "artifact_writes": f }))
            .send()
    };
    assert_eq!(
        fault(serde_json::json!("full")).await.unwrap().status(),
        200
    );
    let kept = up.checkpoints(id).await;
    // The solver runs to its end while nothing can be stored; the run waits for space, still
    // running under its first lease (heartbeats go on), instead of failing.
    let ended = up
        .wait_for(id, "at its end", |v| {
            v.state.is_terminal()
                || v.progress
                    .as_ref()
                    .is_some_and(|p| p.sample.t >= 40.0 - 1e-9)
        })
        .await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    let waiting = up.run(id).await;
    assert_eq!(ended.state, RunState::Running, "{ended:?}");
    assert_eq!(waiting.state, RunState::Running, "{waiting:?}");
    assert_eq!(
        (waiting.attempt, waiting.lost_leases),
        (1, 0),
        "{waiting:?}"
    );
    // Everything stored before the fault is listed, served and intact.
    let after = up.checkpoints(id).await;
    assert_eq!(after, kept);
    for a in &after {
        assert_eq!(blake3_of(&up.download(&a.href).await), a.blake3);
    }
    assert_eq!(
        up.req(reqwest::Method::GET, "/healthz")
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    // Space again: the worker stores what it kept and completes the run, byte for byte, with
    // no resume.
    assert_eq!(fault(serde_json::Value::Null).await.unwrap().status(), 200);
    let done = up.wait_for(id, "finished", |v| v.state.is_terminal()).await;
    assert_eq!(done.state, RunState::Succeeded, "{done:?}");
    assert_eq!(done.attempt, 1, "{done:?}");
    assert_eq!(up.output(id, "series.csv").await, reference);
    up.kill_worker(w);
}

fn tar_names(archive: &[u8]) -> Vec<String> {
    // ustar headers: 512-byte blocks, name in the first 100 bytes, size (octal) at 124.
    let mut names = Vec::new();
    let mut at = 0;
    while at + 512 <= archive.len() {
        let header = &archive[at..at + 512];
        if header.iter().all(|b| *b == 0) {
            break;
        }
        let name_end = header[..100].iter().position(|b| *b == 0).unwrap_or(100);
        let prefix_end = header[345..500].iter().position(|b| *b == 0).unwrap_or(155);
        let name = String::from_utf8_lossy(&header[..name_end]).into_owned();
        let prefix = String::from_utf8_lossy(&header[345..345 + prefix_end]).into_owned();
        names.push(if prefix.is_empty() {
            name
        } else {
            format!("{prefix}/{name}")
        });
        let size_text = String::from_utf8_lossy(&header[124..136]);
        let size = u64::from_str_radix(size_text.trim_matches(|c: char| c == '\0' || c == ' '), 8)
            .unwrap() as usize;
        at += 512 + size.div_ceil(512) * 512;
    }
    names
}
