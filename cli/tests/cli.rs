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

fn run_cli(args: &[&str]) -> std::process::Output {
    Command::new(BIN).args(args).output().unwrap()
}

/// Ctrl-C writes a checkpoint; `--resume` continues from the newest valid one (skipping a
/// corrupt newest one, saying so) and the outputs equal those of a run never stopped.
#[test]
fn resume_continues_from_the_newest_valid_checkpoint_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let text = CASE_3D
        .replace("t_end = 0.5", "t_end = 3.0\ncheckpoint_every = 0.05")
        .replace("sample_every = 0.05", "sample_every = 0.02");
    let case = write_case(dir.path(), &text);
    let case_s = case.to_str().unwrap();
    // the reference, never stopped, without checkpoints
    let reference = dir.path().join("reference");
    let out = run_cli(&[
        "run",
        case_s,
        "--out",
        reference.to_str().unwrap(),
        "--quiet",
        "--no-checkpoints",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!reference.join("checkpoints").exists());
    let expected = std::fs::read(reference.join("series.csv")).unwrap();

    // stopped with Ctrl-C after 10 samples
    let stopped = dir.path().join("stopped");
    let stopped_s = stopped.to_str().unwrap();
    let mut child = Command::new(BIN)
        .args(["run", case_s, "--out", stopped_s, "--quiet"])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let series = stopped.join("series.csv");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while std::fs::read_to_string(&series).map_or(0, |s| s.lines().count()) < 11 {
        assert!(std::time::Instant::now() < deadline, "no progress");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(child.wait().unwrap().code(), Some(130));
    let mut ckpts: Vec<_> = std::fs::read_dir(stopped.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    ckpts.sort();
    assert!(ckpts.len() >= 2, "{ckpts:?}");
    assert!(std::fs::read(&series).unwrap().len() < expected.len());
    // corrupt the newest (the one written on Ctrl-C)
    let newest = ckpts.last().unwrap();
    let mut bytes = std::fs::read(newest).unwrap();
    let at = bytes.len() - 100;
    bytes[at] ^= 1;
    std::fs::write(newest, bytes).unwrap();
    let out = run_cli(&["run", case_s, "--out", stopped_s, "--quiet", "--resume"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let name = newest.file_name().unwrap().to_str().unwrap();
    assert!(
        err.contains("skipped checkpoint") && err.contains(name) && err.contains("checksum"),
        "{err}"
    );
    let used = ckpts[ckpts.len() - 2]
        .file_name()
        .unwrap()
        .to_str()
        .unwrap();
    assert!(err.contains("resuming from") && err.contains(used), "{err}");
    assert!(
        std::fs::read(&series).unwrap() == expected,
        "resumed series.csv differs from the run never stopped"
    );
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stopped.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov["outcome"]["outcome"], "completed");
    assert_eq!(prov["resumed_from"]["file"], used);

    // nothing to resume: refused
    let empty = dir.path().join("empty");
    let out = run_cli(&["run", case_s, "--out", empty.to_str().unwrap(), "--resume"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to resume"));
    // another case in the same directory: refused, naming the reason
    let other = dir.path().join("other.toml");
    std::fs::write(&other, text.replace("de = 1.0", "de = 2.0")).unwrap();
    let out = run_cli(&[
        "run",
        other.to_str().unwrap(),
        "--out",
        stopped_s,
        "--resume",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("belongs to case") && err.contains("nothing to resume"),
        "{err}"
    );
}
