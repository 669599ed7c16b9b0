//! The `shearflow` binary end to end.

use std::path::Path;
use std::process::{Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_shearflow");

/// A small 3-D Giesekus case: 16³ cells, started from rest.
const CASE_3D: &str = r#"
name = "determinism"
[flow]
re = 0.5
[fluid]
model = "giesekus"
de = 1.0
alpha = 0.2
eta_r = 0.091
[initial]
flow = "rest"
[numerics]
cells = 16
[run]
t_end = 0.5
sample_every = 0.05
"#;

fn write_case(dir: &Path, text: &str) -> std::path::PathBuf {
    let path = dir.join("case.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn series_is_bit_identical_for_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let case = write_case(dir.path(), CASE_3D);
    let mut outputs = Vec::new();
    for threads in ["1", "2"] {
        let out = dir.path().join(format!("out{threads}"));
        let status = Command::new(BIN)
            .args([
                "run",
                case.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--quiet",
            ])
            .env("RAYON_NUM_THREADS", threads)
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success());
        let prov: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("provenance.json")).unwrap())
                .unwrap();
        assert_eq!(prov["threads"].as_u64().unwrap().to_string(), threads);
        outputs.push(std::fs::read(out.join("series.csv")).unwrap());
    }
    assert!(outputs[0].len() > 100);
    assert!(
        outputs[0] == outputs[1],
        "series.csv differs between 1 and 2 threads"
    );
}

#[test]
fn validate_lists_every_problem_with_its_pointer() {
    let dir = tempfile::tempdir().unwrap();
    let bad = CASE_3D
        .replace("alpha = 0.2", "alpha = 0.7")
        .replace("re = 0.5", "re = -1")
        .replace("cells = 16", "cells = 16\ndt = 10.0");
    let case = write_case(dir.path(), &bad);
    let out = Command::new(BIN)
        .args(["validate", case.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("/fluid/alpha"), "{text}");
    assert!(text.contains("/flow/re"), "{text}");
}

#[test]
fn validate_prints_the_plan() {
    let dir = tempfile::tempdir().unwrap();
    let case = write_case(dir.path(), CASE_3D);
    let out = Command::new(BIN)
        .args(["validate", case.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("giesekus") && text.contains("elastic shear wave"),
        "{text}"
    );
    assert!(text.contains("conformation"), "{text}");
}

#[test]
fn ctrl_c_stops_cleanly_with_the_outputs_intact() {
    let dir = tempfile::tempdir().unwrap();
    let case = write_case(
        dir.path(),
        &CASE_3D
            .replace("t_end = 0.5", "t_end = 1000.0")
            .replace("sample_every = 0.05", "sample_every = 0.01"),
    );
    let out = dir.path().join("out");
    let mut child = Command::new(BIN)
        .args([
            "run",
            case.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // wait until a few samples are on disk
    let series = out.join("series.csv");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        let rows = std::fs::read_to_string(&series)
            .map(|s| s.lines().count())
            .unwrap_or(0);
        if rows >= 4 {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "no progress");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let code = child.wait().unwrap().code();
    assert_eq!(code, Some(130));
    let text = std::fs::read_to_string(&series).unwrap();
    assert!(text.ends_with('\n'));
    for line in text.lines().skip(1) {
        assert_eq!(line.split(',').count(), 6, "incomplete row {line:?}");
    }
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov["outcome"]["outcome"], "interrupted");
}
