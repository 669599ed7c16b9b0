//! `shearflow bench --calibrate`, `shearflow estimate` and the estimate in `provenance.json`,
//! end to end through the binary.

use std::path::Path;
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_shearflow");

/// A Newtonian case on 16 cells, thin in x and z: 100 steps of 5e-3.
const CASE: &str = r#"
name = "estimate"
[domain]
lx = 0.25
lz = 0.25
[flow]
re = 0.5
[fluid]
model = "newtonian"
[numerics]
cells = 16
dt = 0.005
[run]
t_end = 0.5
sample_every = 0.05
checkpoint_every = 0.2
"#;

fn shearflow(args: &[&str], calibration: &Path) -> Output {
    Command::new(BIN)
        .args(["--threads", "1"])
        .args(args)
        .env("SHEARFLOW_CALIBRATION", calibration)
        .output()
        .unwrap()
}

fn json(out: &Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{e}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

#[test]
fn a_calibrated_estimate_is_recorded_beside_the_actual_wall_time() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case.toml");
    std::fs::write(&case, CASE).unwrap();
    let calibration = dir.path().join("state/calibration.json");
    let case = case.to_str().unwrap();

    // no calibration yet: everything but the wall time
    let out = shearflow(&["estimate", case, "--json"], &calibration);
    assert!(out.status.success());
    let e = json(&out);
    assert_eq!(e["wall_seconds"], serde_json::Value::Null);
    assert_eq!(e["steps"], 100);
    assert_eq!(e["samples"], 11);
    assert_eq!(e["checkpoints"], 2);
    assert!(e["memory_bytes"].as_u64().unwrap() > 0);
    assert_eq!(
        e["checkpoint_bytes"].as_u64().unwrap(),
        2 * e["checkpoint_file_bytes"].as_u64().unwrap()
    );
    assert_eq!(e["error_class"], "resolved");

    // calibrate on one small grid (seconds), then the estimate has a wall time
    let out = shearflow(&["bench", "--calibrate", "--sizes", "16"], &calibration);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&calibration).unwrap()).unwrap();
    assert_eq!(cal["format"], "shearflow-calibration/1");
    assert_eq!(cal["threads"], 1);
    let models: Vec<&str> = cal["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["model"].as_str().unwrap())
        .collect();
    assert_eq!(models, ["newtonian", "oldroyd-b", "giesekus"]);
    let out = shearflow(&["estimate", case, "--json"], &calibration);
    let e = json(&out);
    let estimated = e["wall_seconds"].as_f64().unwrap();
    assert!(estimated > 0.0);
    assert_eq!(e["basis"]["source"], "local");
    assert!(e["basis"].get("stale").is_none(), "{e}");

    // validate prints it; the run records it beside its wall time
    let out = shearflow(&["validate", case], &calibration);
    assert!(String::from_utf8_lossy(&out.stdout).contains("error class: resolved"));
    let run = dir.path().join("out");
    let out = shearflow(
        &["run", case, "--out", run.to_str().unwrap(), "--quiet"],
        &calibration,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov["estimate"]["wall_seconds"].as_f64(), Some(estimated));
    assert_eq!(prov["estimate"]["steps"], prov["steps"]);
    assert!(prov["wall_seconds"].as_f64().unwrap() > 0.0);
}

#[test]
fn an_estimate_of_a_case_that_cannot_run_lists_every_problem() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case.toml");
    std::fs::write(
        &case,
        CASE.replace("re = 0.5", "re = -1.0")
            .replace("cells = 16", "cells = 0"),
    )
    .unwrap();
    let out = shearflow(
        &["estimate", case.to_str().unwrap(), "--json"],
        &dir.path().join("none.json"),
    );
    assert_eq!(out.status.code(), Some(2));
    let problems = json(&out);
    let pointers: Vec<&str> = problems["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["pointer"].as_str().unwrap())
        .collect();
    assert!(pointers.contains(&"/flow/re"), "{pointers:?}");
    assert!(pointers.contains(&"/numerics/cells"), "{pointers:?}");
}
