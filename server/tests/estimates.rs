//! `POST /v1/estimates` over HTTP against a server in this process: a case that cannot run
//! (every problem listed), no calibration anywhere, the server's own calibration, and the
//! fastest of the workers' calibrations announced with their lease requests.

use shearflow_protocol::{
    CALIBRATION_FORMAT, Calibration, CalibrationPoint, ErrorClass, EstimateView, ProblemDetails,
    WorkerList,
};
use shearflow_server::{Config, Server};

/// A Giesekus case on 16 cells, thin in x and z, with one particle 2.24 h thick (coarse).
const CASE: &str = r#"{"name":"e","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
    "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
    "numerics":{"cells":16,"dt":0.001},"run":{"t_end":0.5,"sample_every":0.1,"checkpoint_every":0.2},
    "particles":[{"a":0.25,"b":0.14,"position":[0.25,0.0,0.25],"orientation":[0.0,0.31,0.95]}]}"#;

fn calibration(ns: f64) -> Calibration {
    Calibration {
        format: CALIBRATION_FORMAT.into(),
        version: "0.0.0".into(),
        git_commit: "unknown".into(),
        cpu_model: format!("cpu {ns}"),
        logical_cpus: 2,
        simd: "generic".into(),
        threads: 1,
        measured_at: "2026-12-18T00:00:00+00:00".into(),
        checkpoint_bytes_per_second: 1e8,
        points: vec![CalibrationPoint {
            model: "giesekus".into(),
            cells: 16,
            ns_per_cell_step: ns,
            sample_ns_per_cell: 10.0,
            setup_ns_per_cell: 100.0,
            particle_nodes: Some(24),
            particle_ns_per_step: Some(1e5),
        }],
        log_points: Vec::new(),
    }
}

struct Running {
    url: String,
    http: reqwest::Client,
    _data: tempfile::TempDir,
    _task: tokio::task::JoinHandle<()>,
}

async fn start(local: Option<Calibration>) -> Running {
    let data = tempfile::tempdir().unwrap();
    let mut config = Config::new(data.path().to_path_buf(), "127.0.0.1:0".parse().unwrap());
    config.calibration = local;
    let server = Server::build(config).await.unwrap();
    let url = server.url();
    let task = tokio::spawn(async move {
        server.run_until(std::future::pending()).await.unwrap();
    });
    Running {
        url,
        http: reqwest::Client::new(),
        _data: data,
        _task: task,
    }
}

impl Running {
    async fn estimate(&self, body: &str) -> reqwest::Response {
        self.http
            .post(format!("{}/v1/estimates", self.url))
            .header("content-type", "application/json")
            .body(body.to_owned())
            .send()
            .await
            .unwrap()
    }

    async fn ok(&self, body: &str) -> EstimateView {
        let r = self.estimate(body).await;
        assert_eq!(r.status(), 200);
        r.json().await.unwrap()
    }

    async fn lease(&self, id: &str, calibration: Option<&Calibration>) -> reqwest::Response {
        self.http
            .post(format!("{}/v1/worker/lease", self.url))
            .json(&serde_json::json!({
                "worker_id": id, "host": "h", "wait_ms": 0,
                "capacity": {"cores": 1, "memory_bytes": 1u64 << 30, "calibration": calibration},
            }))
            .send()
            .await
            .unwrap()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_case_that_cannot_run_is_refused_with_every_problem() {
    let s = start(None).await;
    let bad = CASE
        .replace(r#""re":0.5"#, r#""re":-1"#)
        .replace(r#""cells":16"#, r#""cells":0"#);
    let r = s.estimate(&bad).await;
    assert_eq!(r.status(), 422);
    assert_eq!(
        r.headers()["content-type"].to_str().unwrap(),
        "application/problem+json"
    );
    let p: ProblemDetails = r.json().await.unwrap();
    let pointers: Vec<&str> = p.problems.iter().map(|p| p.pointer.as_str()).collect();
    assert!(pointers.contains(&"/flow/re"), "{pointers:?}");
    assert!(pointers.contains(&"/numerics/cells"), "{pointers:?}");
    assert_eq!(s.estimate("{").await.status(), 400);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_calibration_the_estimate_has_no_wall_time_but_everything_else() {
    let s = start(None).await;
    let v = s.ok(CASE).await;
    let e = &v.estimate;
    assert_eq!(e.wall_seconds, None);
    assert_eq!(e.basis, None);
    assert!(
        v.note.as_deref().unwrap().contains("no calibration"),
        "{v:?}"
    );
    assert_eq!((e.steps, e.samples, e.checkpoints), (500, 6, 2));
    assert_eq!(e.checkpoints_kept, 2);
    assert_eq!(e.checkpoint_bytes, 2 * e.checkpoint_file_bytes);
    assert!(e.memory_bytes > 0);
    assert_eq!(e.error_class, ErrorClass::Coarse);
    assert!(v.case_hash.starts_with("blake3:"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_answers_for_its_own_machine_then_for_the_fastest_worker() {
    let s = start(Some(calibration(300.0))).await;
    let v = s.ok(CASE).await;
    let local = v.estimate.basis.clone().unwrap();
    assert_eq!(local.source, "local");
    assert!(!local.stale.is_empty(), "version 0.0.0 is not this build's");
    let local_wall = v.estimate.wall_seconds.unwrap();

    // an invalid calibration is refused with its problems
    let mut broken = calibration(100.0);
    broken.points[0].ns_per_cell_step = -1.0;
    let r = s.lease("w-bad", Some(&broken)).await;
    assert_eq!(r.status(), 422);
    let p: ProblemDetails = r.json().await.unwrap();
    assert_eq!(
        p.problems[0].pointer,
        "/capacity/calibration/points/0/ns_per_cell_step"
    );

    assert_eq!(
        s.lease("w-slow", Some(&calibration(200.0))).await.status(),
        204
    );
    assert_eq!(
        s.lease("w-fast", Some(&calibration(100.0))).await.status(),
        204
    );
    assert_eq!(s.lease("w-none", None).await.status(), 204);
    let v = s.ok(CASE).await;
    let basis = v.estimate.basis.clone().unwrap();
    assert_eq!(basis.source, "worker");
    assert_eq!(basis.worker_id.as_deref(), Some("w-fast"));
    assert_eq!(basis.cpu_model, "cpu 100");
    assert!(v.estimate.wall_seconds.unwrap() < local_wall);
    assert_eq!(v.note, None);
    // the calibration went through the database and back whole
    let list: WorkerList = s
        .http
        .get(format!("{}/v1/workers", s.url))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let fast = list.workers.iter().find(|w| w.id == "w-fast").unwrap();
    assert_eq!(
        fast.capacity.as_ref().unwrap().calibration,
        Some(calibration(100.0))
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_wall_time_is_the_fastest_workers_calibrated_cost_of_every_step_sample_and_checkpoint()
{
    let s = start(None).await;
    assert_eq!(
        s.lease("w-slow", Some(&calibration(200.0))).await.status(),
        204
    );
    assert_eq!(
        s.lease("w-fast", Some(&calibration(100.0))).await.status(),
        204
    );
    // CASE without its particle: 8 × 16 × 8 cells, under the calibrated 16³, so the costs of
    // the 16-cell point hold (docs/case-format.md, "The estimate of a run").
    let fluid: serde_json::Value = {
        let mut v: serde_json::Value = serde_json::from_str(CASE).unwrap();
        v.as_object_mut().unwrap().remove("particles");
        v
    };
    let v = s.ok(&fluid.to_string()).await;
    let e = &v.estimate;
    assert_eq!(
        e.basis.as_ref().unwrap().worker_id.as_deref(),
        Some("w-fast")
    );
    assert_eq!(
        (e.cells, e.steps, e.samples, e.checkpoints),
        (1024, 500, 6, 2)
    );
    // The server keeps 3 checkpoints per run by default; the run writes only 2.
    assert_eq!(e.checkpoints_kept, 2);
    // set-up 100 ns, step 100 ns, sample 10 ns per cell; 6 samples and 5 health checks;
    // 2 checkpoint files at 1e8 bytes/s
    let ns = 1024.0 * 100.0 + 500.0 * 1024.0 * 100.0 + (6.0 + 5.0) * 1024.0 * 10.0;
    let want = ns * 1e-9 + 2.0 * e.checkpoint_file_bytes as f64 / 1e8;
    let got = e.wall_seconds.unwrap();
    assert!(
        (got - want).abs() <= 1e-12 * want,
        "estimated {got} s, the calibration gives {want} s"
    );
}
