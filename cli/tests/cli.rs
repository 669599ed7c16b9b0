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
    // another case in the same directory: refused, naming the reason (the --out guard comes
    // first: the directory holds another case's outputs; the checkpoints would be refused too)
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
        err.contains("holds the outputs of another case") && err.contains("this case is"),
        "{err}"
    );
}

/// `shearflow validate` accepts the paper's numerics (`fidelity = "paper"`: h = H/128,
/// Δt = 5e-4) at every De of its Fig. 3 (the centre-fixed Fig. 3 spheroid; Giesekus α = 0.2,
/// η_r = 0.091, Re = 0.5; De = 0 Newtonian). De = 0 (ν_s Δt/h² = 16.384) is above the
/// particle-coupling accuracy bound 10, and only its plan carries the warning, with the ratio
/// and the drift measured there, in the text and in `--json`.
#[test]
fn validate_accepts_the_papers_numerics_at_every_deborah_number_of_fig_3() {
    let dir = tempfile::tempdir().unwrap();
    for de in ["0", "1", "1.5", "1.8", "2", "2.7", "3", "4"] {
        let fluid = if de == "0" {
            "model = \"newtonian\"".to_string()
        } else {
            format!("model = \"giesekus\"\nde = {de}\nalpha = 0.2\neta_r = 0.091")
        };
        let case = write_case(
            dir.path(),
            &format!(
                r#"
name = "paper-fig3-de{de}"
[flow]
re = 0.5
[fluid]
{fluid}
[numerics]
fidelity = "paper"
[run]
t_end = 200.0
sample_every = 0.25
[[particles]]
a = 0.16666666666666666
b = 0.041666666666666664
position = [0.5, 0.0, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "fixed-center"
"#
            ),
        );
        let out = Command::new(BIN)
            .args(["validate", case.to_str().unwrap()])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "De = {de}: {text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(text.contains("128 x 128 x 128 cells"), "{text}");
        assert!(text.contains("dt = 5.0000e-4 (fixed)"), "{text}");
        let warned = text.contains("warning: /numerics/dt:");
        assert_eq!(warned, de == "0", "De = {de}: {text}");
        if warned {
            assert!(
                text.contains("nu_s dt/h^2 = 16.384")
                    && text.contains("-31.1 % at nu_s dt/h^2 = 16.4 (measured at this ratio)"),
                "{text}"
            );
        }
        let out = Command::new(BIN)
            .args(["validate", "--json", case.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(out.status.success());
        let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let warnings = plan["warnings"].as_array().map_or(0, Vec::len);
        assert_eq!(warnings, usize::from(de == "0"), "De = {de}: {plan}");
        if de == "0" {
            let w = &plan["warnings"][0];
            assert_eq!(w["limit"], "particle-coupling");
            assert_eq!(w["value"], 16.384);
            assert_eq!(w["bound"], 10.0);
        }
    }
}

/// `numerics.transfer_kernel`: `shearflow validate` accepts the three kernels, names the one
/// in use in the plan (trilinear when the case names none) and in `--json`, and refuses an
/// unknown name at `/numerics/transfer_kernel`, listing the allowed ones.
#[test]
fn validate_shows_the_transfer_kernel_and_refuses_an_unknown_one() {
    let dir = tempfile::tempdir().unwrap();
    let case = |line: &str| {
        format!(
            r#"
[flow]
re = 0.5
[fluid]
model = "newtonian"
[numerics]
cells = 32
{line}
[run]
t_end = 1.0
[[particles]]
a = 0.16666666666666666
b = 0.041666666666666664
position = [0.5, 0.0, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "fixed-center"
"#
        )
    };
    for (line, name, points) in [
        ("", "trilinear", 8),
        ("transfer_kernel = \"trilinear\"", "trilinear", 8),
        ("transfer_kernel = \"roma3\"", "roma3", 27),
        ("transfer_kernel = \"peskin4\"", "peskin4", 64),
    ] {
        let path = write_case(dir.path(), &case(line));
        let out = Command::new(BIN)
            .args(["validate", path.to_str().unwrap()])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{line}: {text}");
        assert!(
            text.contains(&format!(
                "({name} kernel, {points} points per node and component)"
            )),
            "{line}: {text}"
        );
        let out = Command::new(BIN)
            .args(["validate", "--json", path.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(out.status.success());
        let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(plan["scene"]["kernel"], name, "{line}");
        let in_case = plan["case"].get("transfer_kernel").and_then(|k| k.as_str());
        assert_eq!(in_case, (name != "trilinear").then_some(name), "{line}");
    }
    let path = write_case(dir.path(), &case("transfer_kernel = \"quintic\""));
    let out = Command::new(BIN)
        .args(["validate", path.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/numerics/transfer_kernel"), "{err}");
    for allowed in ["trilinear", "roma3", "peskin4"] {
        assert!(err.contains(allowed), "{err}");
    }
}

/// Issue 19: `shearflow validate` refuses a step count, a sample count and a checkpoint count
/// above the limits, each at its field; an auto step too small for `t_end` is the planner's
/// refusal, at `/run/t_end`; and `sample_every` does not change the auto step.
#[test]
fn validate_refuses_runs_above_the_cost_limits_naming_each_field() {
    let dir = tempfile::tempdir().unwrap();
    let validate = |text: &str| {
        let case = write_case(dir.path(), text);
        Command::new(BIN)
            .args(["validate", case.to_str().unwrap()])
            .output()
            .unwrap()
    };
    let out = validate(
        &CASE_3D
            .replace("cells = 16", "cells = 16\ndt = 1e-300")
            .replace(
                "sample_every = 0.05",
                "sample_every = 1e-7\ncheckpoint_every = 1e-12",
            ),
    );
    assert_eq!(out.status.code(), Some(2));
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("3 problem(s)"), "{text}");
    for field in ["/numerics/dt", "/run/sample_every", "/run/checkpoint_every"] {
        assert!(text.contains(&format!("{field}: ")), "{field}: {text}");
    }
    assert!(!text.contains("18446744073709551615"), "{text}");

    let out = validate(
        &CASE_3D
            .replace("t_end = 0.5", "t_end = 1e6")
            .replace("sample_every = 0.05", "sample_every = 100"),
    );
    assert_eq!(out.status.code(), Some(2));
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(
        text.contains("/run/t_end: dt = \"auto\"") && text.contains("10000000 allowed"),
        "{text}"
    );

    let coarse = validate(CASE_3D);
    let fine = validate(&CASE_3D.replace("sample_every = 0.05", "sample_every = 1e-5"));
    assert!(coarse.status.success() && fine.status.success());
    let dt_line = |out: &std::process::Output| {
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .find(|l| l.trim_start().starts_with("dt = "))
            .unwrap()
            .to_string()
    };
    assert_eq!(dt_line(&coarse), dt_line(&fine));
    assert!(
        dt_line(&fine).contains("auto: 0.5 x the"),
        "{}",
        dt_line(&fine)
    );
    let text = String::from_utf8_lossy(&fine.stdout);
    assert!(text.contains("a sample after every step"), "{text}");
}

/// A case with three structural errors: an unknown field, a missing section, a wrong type.
const THREE_STRUCTURAL_ERRORS: &str = r#"
[domain]
lx = 1.0
colour = "red"
[flow]
re = "low"
[fluid]
model = "newtonian"
"#;

/// Issue 16 §5: `shearflow validate` lists every structural error, not only the first.
#[test]
fn validate_lists_every_structural_error_together() {
    let dir = tempfile::tempdir().unwrap();
    let case = write_case(dir.path(), THREE_STRUCTURAL_ERRORS);
    let out = Command::new(BIN)
        .args(["validate", case.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("3 problem(s)"), "{text}");
    assert!(
        text.contains("/domain/colour: unknown field `colour`"),
        "{text}"
    );
    assert!(
        text.contains("/flow/re: invalid type: string \"low\""),
        "{text}"
    );
    assert!(text.contains("(document): missing field `run`"), "{text}");
}

/// Issue 16 §5: `shearflow validate --json` prints the problems as JSON on stdout (exit status
/// 2), or the plan (exit status 0).
#[test]
fn validate_json_prints_the_problems_or_the_plan_on_stdout() {
    let dir = tempfile::tempdir().unwrap();
    let validate = |text: &str| {
        let case = write_case(dir.path(), text);
        Command::new(BIN)
            .args(["validate", "--json", case.to_str().unwrap()])
            .output()
            .unwrap()
    };
    let out = validate(THREE_STRUCTURAL_ERRORS);
    assert_eq!(out.status.code(), Some(2));
    let refused: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let pointers: Vec<&str> = refused["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["pointer"].as_str().unwrap())
        .collect();
    assert_eq!(pointers.len(), 3, "{refused}");
    for pointer in ["", "/domain/colour", "/flow/re"] {
        assert!(pointers.contains(&pointer), "{pointer}: {refused}");
    }
    assert!(refused["problems"][0]["message"].is_string(), "{refused}");

    let out = validate(&CASE_3D.replace("re = 0.5", "re = -1"));
    assert_eq!(out.status.code(), Some(2));
    let refused: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(refused["problems"][0]["pointer"], "/flow/re", "{refused}");

    let out = validate(CASE_3D);
    assert!(out.status.success());
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(plan["total_steps"].as_u64().unwrap() > 0, "{plan}");
    assert_eq!(plan["case"]["name"], "determinism", "{plan}");
}

/// Issue 16 §5: `shearflow run` refuses an `--out` that holds another case's outputs (exit
/// status 2, nothing written), unless `--force`; the same case may run there again.
#[test]
fn run_refuses_an_out_of_another_case_unless_forced() {
    let dir = tempfile::tempdir().unwrap();
    let short = CASE_3D.replace("t_end = 0.5", "t_end = 0.05");
    let a = write_case(dir.path(), &short);
    let b = dir.path().join("other.toml");
    std::fs::write(
        &b,
        short.replace("name = \"determinism\"", "name = \"other\""),
    )
    .unwrap();
    let out = dir.path().join("out");
    let run = |case: &Path, force: bool| {
        let mut args = vec![
            "run",
            case.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ];
        if force {
            args.push("--force");
        }
        Command::new(BIN).args(&args).output().unwrap()
    };
    assert!(run(&a, false).status.success());
    let series = std::fs::read(out.join("series.csv")).unwrap();
    let provenance = std::fs::read(out.join("provenance.json")).unwrap();

    let refused = run(&b, false);
    assert_eq!(refused.status.code(), Some(2));
    let text = String::from_utf8_lossy(&refused.stderr);
    assert!(
        text.contains("holds the outputs of another case") && text.contains("--force"),
        "{text}"
    );
    assert_eq!(std::fs::read(out.join("series.csv")).unwrap(), series);
    assert_eq!(
        std::fs::read(out.join("provenance.json")).unwrap(),
        provenance
    );

    assert!(
        run(&a, false).status.success(),
        "the same case runs there again"
    );
    assert!(run(&b, true).status.success(), "--force writes over them");
    assert_ne!(
        std::fs::read(out.join("provenance.json")).unwrap(),
        provenance
    );
    assert_eq!(run(&a, false).status.code(), Some(2), "now it holds b's");

    // Outputs with nothing that says whose they are: refused too.
    std::fs::remove_file(out.join("provenance.json")).unwrap();
    assert!(
        !out.join("checkpoints").exists(),
        "t_end is before the first checkpoint"
    );
    let text = String::from_utf8_lossy(&run(&a, false).stderr).into_owned();
    assert!(text.contains("no provenance.json or checkpoint"), "{text}");
}

/// Runs `shearflow ARGS` with stdout a pipe whose reader is already closed (`… | head -0`),
/// and asserts that it exits with status 0 and says nothing about it on stderr.
fn assert_quiet_on_closed_stdout(args: &[&str]) {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(BIN)
        .args(args)
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("panicked") && !stderr.contains("Broken pipe"),
        "{args:?}: {stderr}"
    );
    assert_eq!(out.status.code(), Some(0), "{args:?}: {stderr}");
}

#[test]
fn a_closed_stdout_ends_a_command_quietly() {
    let case = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/giesekus-couette-de1.toml");
    let case = case.to_str().unwrap();
    assert_quiet_on_closed_stdout(&["validate", case]);
    assert_quiet_on_closed_stdout(&["validate", "--json", case]);
}
