//! `shearflow sweep CASE --set ... --watch` against a real `shearflow up` with a local worker:
//! every member runs the solver to its end and the summary has a row of metrics for each.

use std::process::Command;

use shearflow_protocol::{RunState, SweepView};
use shearflow_tests::{TestApp, Up, bin};

/// A fluid-only case on an 8-cell grid: about 50 steps per time unit.
const CASE: &str = r#"
name = "swept"
[domain]
lx = 0.5
ly = 1.0
lz = 0.5
[flow]
re = 0.5
[fluid]
model = "giesekus"
de = 1.0
alpha = 0.2
eta_r = 0.091
[numerics]
cells = 8
[run]
t_end = 0.4
sample_every = 0.1
"#;

/// `shearflow up` with `workers` local workers of one solver thread each.
fn up(data: &std::path::Path, workers: usize) -> TestApp {
    Up::new(data)
        .workers(workers)
        .env("RAYON_NUM_THREADS", "1")
        .start()
}

fn run_sweep(url: &str, dir: &std::path::Path, args: &[&str]) -> std::process::Output {
    Command::new(bin())
        .current_dir(dir)
        .arg("sweep")
        .args(args)
        .args(["--server", url])
        .env_remove("SHEARFLOW_TOKEN")
        .output()
        .expect("running shearflow sweep")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sweep_set_submits_the_product_and_watch_follows_it_to_the_end() {
    let data = tempfile::tempdir().unwrap();
    let work = tempfile::tempdir().unwrap();
    std::fs::write(work.path().join("case.toml"), CASE).unwrap();
    let up = up(data.path(), 1);
    let out = run_sweep(
        &up.url,
        work.path(),
        &[
            "case.toml",
            "--set",
            "fluid.de=0.5,1",
            "--set",
            "numerics.cells=8,10",
            "--name",
            "cli",
            "--window-fraction",
            "0.5",
            "--watch",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let id: i64 = String::from_utf8(out.stdout)
        .unwrap()
        .trim()
        .parse()
        .expect("the sweep id on stdout");
    assert!(
        stderr.contains(&format!("sweep {id}: 0 queued, 0 running, 4 succeeded")),
        "{stderr}"
    );

    let http = reqwest::Client::new();
    let sweep: SweepView = http
        .get(format!("{}/v1/sweeps/{id}", up.url))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(sweep.name.as_deref(), Some("cli"));
    assert_eq!(sweep.parameters, ["/fluid/de", "/numerics/cells"]);
    let members = sweep.members.unwrap();
    let values: Vec<(f64, u64)> = members
        .iter()
        .map(|m| {
            assert_eq!(m.state, RunState::Succeeded);
            (
                m.params["/fluid/de"].as_f64().unwrap(),
                m.params["/numerics/cells"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(values, [(0.5, 8), (0.5, 10), (1.0, 8), (1.0, 10)]);

    let csv = http
        .get(format!("{}/v1/sweeps/{id}/summary.csv", up.url))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 5, "{csv}");
    let col = |name: &str| rows[0].iter().position(|c| *c == name).unwrap();
    for row in &rows[1..] {
        assert_eq!(row[col("state")], "succeeded");
        // Samples at t = 0.2, 0.3, 0.4: the last half of t_end = 0.4.
        assert_eq!(row[col("t_final")].parse::<f64>().unwrap(), 0.4, "{csv}");
        assert_eq!(row[col("window_t_from")].parse::<f64>().unwrap(), 0.2);
        assert_eq!(row[col("window_samples")], "3", "{csv}");
        let tau: f64 = row[col("avg_wall_shear_stress")].parse().unwrap();
        assert!(tau.is_finite() && tau > 0.0, "{csv}");
        assert!(row[col("final_n1")].parse::<f64>().unwrap().is_finite());
        assert_eq!(row[col("final_mean_abs_pz")], "", "no particle, no p_z");
    }
    // The two De (on the same grid) give different wall stresses.
    let tau = |r: usize| {
        rows[r][col("final_wall_shear_stress")]
            .parse::<f64>()
            .unwrap()
    };
    assert_ne!(tau(1), tau(3));

    // A bad --set is refused by the server (422: exit 2) with the pointer named; a --set
    // without `=` by the CLI itself.
    let out = run_sweep(
        &up.url,
        work.path(),
        &["case.toml", "--set", "fluid.dee=1,2"],
    );
    assert_eq!(out.status.code(), Some(2));
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        said.contains("/grid/~1fluid~1dee") && said.contains("unknown field `dee`"),
        "{said}"
    );
    let out = run_sweep(&up.url, work.path(), &["case.toml", "--set", "fluid.de"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("FIELD=V1,V2"));
}

/// Runs `shearflow ARGS --server URL` and returns (exit code, stdout, stderr).
fn shearflow(url: &str, dir: &std::path::Path, args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(bin())
        .current_dir(dir)
        .args(args)
        .args(["--server", url])
        .env_remove("SHEARFLOW_TOKEN")
        .output()
        .expect("running shearflow");
    (
        out.status.code(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn ids(stdout: &str) -> Vec<i64> {
    stdout.lines().map(|l| l.trim().parse().unwrap()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sweeps_lists_and_cancel_resume_retry_failed_act_on_every_member() {
    let data = tempfile::tempdir().unwrap();
    let work = tempfile::tempdir().unwrap();
    std::fs::write(work.path().join("case.toml"), CASE).unwrap();
    // No local worker: the test leases and fails a member itself, so every state is exact.
    let up = up(data.path(), 0);
    let out = run_sweep(
        &up.url,
        work.path(),
        &[
            "case.toml",
            "--set",
            "fluid.de=0.5,1,1.5",
            "--name",
            "acted",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let id: i64 = String::from_utf8(out.stdout)
        .unwrap()
        .trim()
        .parse()
        .unwrap();

    let (code, table, stderr) = shearflow(&up.url, work.path(), &["sweeps"]);
    assert_eq!(code, Some(0), "{stderr}");
    let lines: Vec<&str> = table.lines().collect();
    assert_eq!(lines.len(), 2, "{table}");
    for column in ["ID", "MEMBERS", "QUEUED", "FAILED", "PARAMETERS", "NAME"] {
        assert!(lines[0].contains(column), "{table}");
    }
    let row: Vec<&str> = lines[1].split_whitespace().collect();
    assert_eq!(
        row[..7],
        [&id.to_string(), "3", "3", "0", "0", "0", "0"],
        "{table}"
    );
    assert!(
        lines[1].contains("/fluid/de") && lines[1].ends_with("acted"),
        "{table}"
    );

    // Member 0 is leased and fails.
    let http = reqwest::Client::new();
    let grant: shearflow_protocol::LeaseGrant = http
        .post(format!("{}/v1/worker/lease", up.url))
        .json(&serde_json::json!({"worker_id": "test", "host": "here", "wait_ms": 5000}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let r = http
        .post(format!("{}/v1/worker/runs/{}/fail", up.url, grant.run_id))
        .header("lease-token", &grant.lease_token)
        .json(&serde_json::json!({"reason": "worker_error", "message": "the test fails it"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let sweep = |http: reqwest::Client, url: String| async move {
        let view: SweepView = http
            .get(format!("{url}/v1/sweeps/{id}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        view
    };
    let before = sweep(http.clone(), up.url.clone()).await;
    assert_eq!((before.counts.failed, before.counts.queued), (1, 2));
    let runs: Vec<i64> = before.members.unwrap().iter().map(|m| m.run_id).collect();

    // retry-failed queues the failed member again, and only it.
    let (code, stdout, stderr) = shearflow(
        &up.url,
        work.path(),
        &["sweep-retry-failed", &id.to_string()],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert_eq!(ids(&stdout), [grant.run_id]);
    assert!(
        stderr.contains(&format!("sweep {id}: 1 member(s) queued again")),
        "{stderr}"
    );
    assert!(
        stderr.contains(&format!(
            "sweep {id}: 3 queued, 0 running, 0 succeeded, 0 failed"
        )),
        "{stderr}"
    );
    // Nothing failed is left: nothing changes.
    let (code, stdout, _) = shearflow(
        &up.url,
        work.path(),
        &["sweep-retry-failed", &id.to_string()],
    );
    assert_eq!((code, stdout.as_str()), (Some(0), ""));

    // cancel takes every unfinished member; resume queues every cancelled one again.
    let (code, stdout, stderr) =
        shearflow(&up.url, work.path(), &["sweep-cancel", &id.to_string()]);
    assert_eq!(code, Some(0), "{stderr}");
    assert_eq!(ids(&stdout), runs);
    assert!(stderr.contains("0 failed, 3 cancelled"), "{stderr}");
    let (code, stdout, stderr) =
        shearflow(&up.url, work.path(), &["sweep-resume", &id.to_string()]);
    assert_eq!(code, Some(0), "{stderr}");
    assert_eq!(ids(&stdout), runs);
    assert_eq!(sweep(http.clone(), up.url.clone()).await.counts.queued, 3);

    // --json prints the page as the API gives it.
    let (code, json, _) = shearflow(&up.url, work.path(), &["sweeps", "--json"]);
    assert_eq!(code, Some(0));
    let page: shearflow_protocol::SweepList = serde_json::from_str(&json).unwrap();
    assert_eq!(page.sweeps.len(), 1);
    assert_eq!(page.sweeps[0].counts.queued, 3);

    // An unknown sweep: the server's 404 problem, exit 1.
    let (code, _, stderr) = shearflow(&up.url, work.path(), &["sweep-cancel", "999"]);
    assert_eq!(code, Some(1));
    assert!(stderr.contains("404"), "{stderr}");
}
