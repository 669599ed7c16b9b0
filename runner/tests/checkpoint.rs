//! Checkpoints and resume (issue 5): a run stopped at any step and resumed from its
//! checkpoint writes the same bytes as the run that was never stopped; corrupt, foreign,
//! other-version and truncated checkpoints are refused with a typed error; keep-K pruning;
//! a failing checkpoint write is a typed error that leaves the earlier checkpoints valid.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use shearflow_api::{Case, TransferKernel};
use shearflow_runner::{
    CHECKPOINT_DIR, CheckpointError, CheckpointInfo, CheckpointPolicy, Outcome, Provenance,
    Resources, RunError, RunOptions, RunPlan, RunReport, checkpoint_path, list_checkpoints,
    newest_valid_checkpoint, plan, run, verify_checkpoint,
};

/// Giesekus from rest on 16³ cells, a sample every 5 steps; with a free spheroid off the
/// mid-plane when `particle`.
fn plan_of(particle: bool, de: f64) -> RunPlan {
    let mut toml = format!(
        r#"
[flow]
re = 0.5
[fluid]
model = "giesekus"
de = {de}
alpha = 0.2
eta_r = 0.091
[initial]
flow = "rest"
[numerics]
cells = 16
dt = 0.004
[run]
t_end = 0.1
sample_every = 0.02
checkpoint_every = 0.012
"#
    );
    if particle {
        toml += r#"
[[particles]]
a = 0.25
b = 0.125
position = [0.5, 0.1, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "free"
"#;
    }
    let case = Case::from_toml_str(&toml).unwrap();
    let plan = plan(&case.validate().unwrap(), &Resources::detect()).unwrap();
    assert_eq!(plan.total_steps, 25);
    assert_eq!(plan.samples, 6, "t = 0 and every 5 steps");
    plan
}

fn policy(every_steps: u64, keep: usize) -> Option<CheckpointPolicy> {
    Some(CheckpointPolicy { every_steps, keep })
}

/// Runs (or resumes) with `policy`, stopping after step `stop_at` when given.
fn run_to(
    plan: &RunPlan,
    out: &Path,
    policy: Option<CheckpointPolicy>,
    resume_from: Option<PathBuf>,
    stop_at: Option<u64>,
) -> Result<(RunReport, Vec<CheckpointInfo>), RunError> {
    let stop = Arc::new(AtomicBool::new(stop_at == Some(0)));
    let mut infos = Vec::new();
    let report = {
        let flag = stop.clone();
        let opts = RunOptions {
            stop,
            on_step: Box::new(move |step, _| {
                if Some(step) == stop_at {
                    flag.store(true, Ordering::Relaxed);
                }
            }),
            checkpoint: policy,
            resume_from,
            on_checkpoint: Box::new(|info| infos.push(info.clone())),
            ..RunOptions::default()
        };
        run(plan, out, opts)?
    };
    Ok((report, infos))
}

fn outputs(dir: &Path) -> (Vec<u8>, Option<Vec<u8>>) {
    (
        std::fs::read(dir.join("series.csv")).unwrap(),
        std::fs::read(dir.join("particles.csv")).ok(),
    )
}

fn provenance(dir: &Path) -> Provenance {
    serde_json::from_str(&std::fs::read_to_string(dir.join("provenance.json")).unwrap()).unwrap()
}

/// The reference run, never stopped, with and without checkpoints (which change nothing).
fn reference(plan: &RunPlan) -> (Vec<u8>, Option<Vec<u8>>) {
    let plain = tempfile::tempdir().unwrap();
    run_to(plan, plain.path(), None, None, None).unwrap();
    let with = tempfile::tempdir().unwrap();
    let (report, infos) = run_to(plan, with.path(), policy(3, 3), None, None).unwrap();
    assert_eq!(report.outcome, Outcome::Completed);
    assert_eq!(
        infos.iter().map(|i| i.step).collect::<Vec<_>>(),
        [3, 6, 9, 12, 15, 18, 21, 24]
    );
    assert_eq!(outputs(plain.path()), outputs(with.path()));
    assert!(!with.path().join("particles.csv").exists() || !plan.scene.particles.is_empty());
    outputs(plain.path())
}

fn stops_and_resumes_bit_identically(particle: bool) {
    let plan = plan_of(particle, 1.0);
    let expected = reference(&plan);
    assert_eq!(expected.1.is_some(), particle);
    // 0: before any step; 1, 2, 3: backward-Euler start-up; 7, 13: between samples; 10: on
    // a sample; 23: two steps before the end.
    for stop in [0, 1, 2, 3, 7, 10, 13, 23] {
        let dir = tempfile::tempdir().unwrap();
        let (report, infos) = run_to(&plan, dir.path(), policy(3, 3), None, Some(stop)).unwrap();
        assert_eq!(report.outcome, Outcome::Interrupted, "stop at {stop}");
        assert_eq!(report.steps, stop);
        // checkpoint before the kill (unless the stop step had one already)
        assert_eq!(infos.last().unwrap().step, stop);
        let ckpt = checkpoint_path(&dir.path().join(CHECKPOINT_DIR), stop);
        // the file alone, as another machine would get it (the resumed run below prunes it)
        let other = tempfile::tempdir().unwrap();
        let copy = other.path().join("downloaded.sfck");
        std::fs::copy(&ckpt, &copy).unwrap();
        // resume in place
        let (report, _) =
            run_to(&plan, dir.path(), policy(3, 3), Some(ckpt.clone()), None).unwrap();
        assert_eq!(report.outcome, Outcome::Completed);
        assert_eq!(report.steps, plan.total_steps);
        assert!(
            outputs(dir.path()) == expected,
            "outputs differ after a stop at step {stop} (particle: {particle})"
        );
        let prov = provenance(dir.path());
        let from = prov.resumed_from.expect("provenance names the checkpoint");
        assert_eq!(from.step, stop);
        assert_eq!(from.file, format!("ckpt-{stop:012}.sfck"));
        assert_eq!(from.blake3, infos.last().unwrap().blake3);
        assert_eq!(prov.outputs["series.csv"].bytes, expected.0.len() as u64);
        // resume elsewhere from the checkpoint file alone
        let out = other.path().join("out");
        run_to(&plan, &out, None, Some(copy), None).unwrap();
        assert!(outputs(&out) == expected, "elsewhere, stop at {stop}");
    }
    // stopped twice: at 2, then at 11
    let dir = tempfile::tempdir().unwrap();
    let ckpts = dir.path().join(CHECKPOINT_DIR);
    run_to(&plan, dir.path(), policy(3, 3), None, Some(2)).unwrap();
    let (report, _) = run_to(
        &plan,
        dir.path(),
        policy(3, 3),
        Some(checkpoint_path(&ckpts, 2)),
        Some(11),
    )
    .unwrap();
    assert_eq!((report.outcome, report.steps), (Outcome::Interrupted, 11));
    let (newest, skipped) = newest_valid_checkpoint(&ckpts, &plan);
    assert!(skipped.is_empty());
    assert_eq!(newest, Some(checkpoint_path(&ckpts, 11)));
    run_to(&plan, dir.path(), policy(3, 3), newest, None).unwrap();
    assert!(outputs(dir.path()) == expected, "stopped twice");
}

#[test]
fn giesekus_with_a_free_particle_resumes_bit_for_bit() {
    stops_and_resumes_bit_identically(true);
}

#[test]
fn giesekus_fluid_only_resumes_bit_for_bit() {
    stops_and_resumes_bit_identically(false);
}

#[test]
fn a_corrupt_newest_checkpoint_is_skipped_for_the_one_before() {
    let plan = plan_of(true, 1.0);
    let expected = reference(&plan);
    let dir = tempfile::tempdir().unwrap();
    let ckpts = dir.path().join(CHECKPOINT_DIR);
    run_to(&plan, dir.path(), policy(3, 3), None, Some(10)).unwrap();
    let newest = checkpoint_path(&ckpts, 10);
    let mut bytes = std::fs::read(&newest).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x10;
    std::fs::write(&newest, &bytes).unwrap();
    assert!(matches!(
        verify_checkpoint(&newest, &plan),
        Err(CheckpointError::Checksum { .. })
    ));
    let (found, skipped) = newest_valid_checkpoint(&ckpts, &plan);
    assert_eq!(found, Some(checkpoint_path(&ckpts, 9)));
    assert_eq!(skipped.len(), 1);
    assert_eq!(skipped[0].path, newest);
    assert!(
        skipped[0].reason.contains("checksum"),
        "{}",
        skipped[0].reason
    );
    // resuming from it directly is refused; from the one before, the result is unchanged
    assert!(matches!(
        run_to(&plan, dir.path(), None, Some(newest.clone()), None),
        Err(RunError::Checkpoint(CheckpointError::Checksum { .. }))
    ));
    run_to(&plan, dir.path(), policy(3, 3), found, None).unwrap();
    assert!(outputs(dir.path()) == expected);
    // the corrupt step-10 file (not a multiple of 3, so never rewritten) was pruned with the
    // older ones; the newest three remain
    let steps: Vec<u64> = list_checkpoints(&ckpts)
        .unwrap()
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(steps, [24, 21, 18]);
}

#[test]
fn checkpoints_of_another_case_version_or_truncated_are_refused() {
    let plan = plan_of(false, 1.0);
    let other = plan_of(false, 2.0);
    assert_ne!(plan.case_hash, other.case_hash);
    let dir = tempfile::tempdir().unwrap();
    let ckpts = dir.path().join(CHECKPOINT_DIR);
    run_to(&plan, dir.path(), policy(3, 3), None, Some(4)).unwrap();
    let ckpt = checkpoint_path(&ckpts, 4);
    let header = verify_checkpoint(&ckpt, &plan).unwrap();
    assert_eq!(header.step, 4);
    assert_eq!(header.t.to_bits(), (4.0 * plan.model.dt).to_bits());
    assert_eq!(header.case_hash, plan.case_hash);
    match verify_checkpoint(&ckpt, &other) {
        Err(CheckpointError::CaseMismatch {
            found, expected, ..
        }) => {
            assert_eq!(found, plan.case_hash);
            assert_eq!(expected, other.case_hash);
        }
        r => panic!("{r:?}"),
    }
    let (found, skipped) = newest_valid_checkpoint(&ckpts, &other);
    assert_eq!(found, None);
    assert_eq!(skipped.len(), 2, "{skipped:?}");
    assert!(skipped.iter().all(|s| s.reason.contains("belongs to case")));
    let out = tempfile::tempdir().unwrap();
    let err = run_to(&other, out.path(), None, Some(ckpt.clone()), None).unwrap_err();
    assert!(
        matches!(
            err,
            RunError::Checkpoint(CheckpointError::CaseMismatch { .. })
        ),
        "{err}"
    );
    assert!(err.to_string().contains("belongs to case"), "{err}");

    let bytes = std::fs::read(&ckpt).unwrap();
    let probe = dir.path().join("probe.sfck");
    let mut v2 = bytes.clone();
    v2[8] = 2;
    std::fs::write(&probe, &v2).unwrap();
    assert!(matches!(
        verify_checkpoint(&probe, &plan),
        Err(CheckpointError::Version {
            found: 2,
            expected: 1,
            ..
        })
    ));
    for keep in [bytes.len() - 1, bytes.len() / 3, 40, 10, 3] {
        std::fs::write(&probe, &bytes[..keep]).unwrap();
        assert!(
            matches!(
                verify_checkpoint(&probe, &plan),
                Err(CheckpointError::Truncated { .. })
            ),
            "{keep} bytes: {:?}",
            verify_checkpoint(&probe, &plan)
        );
    }
    std::fs::write(&probe, b"series.csv,is,not,a,checkpoint\n").unwrap();
    assert!(matches!(
        verify_checkpoint(&probe, &plan),
        Err(CheckpointError::NotACheckpoint { .. })
    ));
    let (none, skipped) = newest_valid_checkpoint(&dir.path().join("missing"), &plan);
    assert_eq!((none, skipped.len()), (None, 0));
}

#[test]
fn the_newest_k_are_kept_and_each_reported_once_durable() {
    let plan = plan_of(true, 1.0);
    let dir = tempfile::tempdir().unwrap();
    let ckpts = dir.path().join(CHECKPOINT_DIR);
    let mut seen = Vec::new();
    {
        let opts = RunOptions {
            checkpoint: policy(2, 2),
            on_checkpoint: Box::new(|info: &CheckpointInfo| {
                // the file is complete when the hook runs: its bytes and hash are the ones told
                let data = std::fs::read(&info.path).unwrap();
                assert_eq!(data.len() as u64, info.bytes);
                assert_eq!(
                    info.blake3,
                    format!("blake3:{}", blake3::hash(&data).to_hex())
                );
                assert!(info.path.starts_with(&ckpts));
                // the previous one is still there (keep = 2)
                if info.step > 2 {
                    assert!(checkpoint_path(&ckpts, info.step - 2).exists());
                }
                seen.push(info.step);
            }),
            ..RunOptions::default()
        };
        run(&plan, dir.path(), opts).unwrap();
    }
    assert_eq!(seen, (1..=12).map(|k| 2 * k).collect::<Vec<_>>());
    let kept = list_checkpoints(&ckpts).unwrap();
    assert_eq!(
        kept.iter().map(|(s, _)| *s).collect::<Vec<_>>(),
        [24, 22],
        "{kept:?}"
    );
    let names: Vec<String> = std::fs::read_dir(&ckpts)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "no temporary files left: {names:?}");
    assert_eq!(provenance(dir.path()).checkpoints_written, 12);
    // from the case: checkpoint_every = 0.012 at dt = 0.004 is 3 steps, keep 3
    assert_eq!(
        CheckpointPolicy::from_plan(&plan),
        CheckpointPolicy {
            every_steps: 3,
            keep: 3
        }
    );
}

#[test]
fn a_failing_checkpoint_write_is_a_typed_error_and_keeps_the_earlier_ones() {
    let plan = plan_of(true, 1.0);
    let dir = tempfile::tempdir().unwrap();
    let ckpts = dir.path().join(CHECKPOINT_DIR);
    // fault injection that works as root too: a directory where the temporary file of the
    // checkpoint of step 6 must go
    let blocked = ckpts.join("ckpt-000000000006.sfck.tmp");
    std::fs::create_dir_all(&blocked).unwrap();
    let err = run_to(&plan, dir.path(), policy(3, 3), None, None).unwrap_err();
    match &err {
        RunError::Checkpoint(CheckpointError::Io { path, .. }) => assert_eq!(path, &blocked),
        e => panic!("{e:?}"),
    }
    assert!(
        err.to_string().contains("ckpt-000000000006.sfck.tmp"),
        "{err}"
    );
    let earlier = checkpoint_path(&ckpts, 3);
    assert_eq!(verify_checkpoint(&earlier, &plan).unwrap().step, 3);
    assert!(!checkpoint_path(&ckpts, 6).exists());
    let (newest, skipped) = newest_valid_checkpoint(&ckpts, &plan);
    assert_eq!((newest, skipped.len()), (Some(earlier), 0));
    // the rows written so far are intact: header + samples at steps 0 and 5
    let series = std::fs::read_to_string(dir.path().join("series.csv")).unwrap();
    assert_eq!(series.lines().count(), 3, "{series}");
}

/// `plan` with another transfer kernel (`numerics.transfer_kernel`), planned again.
fn with_kernel(plan: &RunPlan, kernel: TransferKernel) -> RunPlan {
    let mut case = plan.case.clone();
    case.transfer_kernel = kernel;
    shearflow_runner::plan(&case, &Resources::detect()).unwrap()
}

/// The transfer kernel is part of the case's identity: each kernel is another case hash, so a
/// checkpoint of one is refused by the others; a run with a smooth kernel stops and resumes
/// bit for bit, as the trilinear one does, and its outputs differ from the trilinear run's.
#[test]
fn each_transfer_kernel_is_its_own_case_and_resumes_bit_for_bit() {
    let trilinear = plan_of(true, 1.0);
    assert_eq!(
        trilinear.scene.kernel,
        shearflow_solver::particles::Kernel::Trilinear
    );
    let roma3 = with_kernel(&trilinear, TransferKernel::Roma3);
    let peskin4 = with_kernel(&trilinear, TransferKernel::Peskin4);
    assert_eq!(
        roma3.scene.kernel,
        shearflow_solver::particles::Kernel::Roma3
    );
    assert_eq!(
        peskin4.scene.kernel,
        shearflow_solver::particles::Kernel::Peskin4
    );
    assert_eq!(
        with_kernel(&trilinear, TransferKernel::Trilinear).case_hash,
        trilinear.case_hash
    );
    assert_ne!(roma3.case_hash, trilinear.case_hash);
    assert_ne!(peskin4.case_hash, trilinear.case_hash);
    assert_ne!(peskin4.case_hash, roma3.case_hash);
    for (plan, name, points) in [(&roma3, "roma3", 27), (&peskin4, "peskin4", 64)] {
        assert!(
            plan.describe().contains(&format!(
                "({name} kernel, {points} points per node and component)"
            )),
            "{}",
            plan.describe()
        );
        assert!(plan.solver.solver_bytes > trilinear.solver.solver_bytes);
    }
    let expected = reference(&roma3);
    assert_ne!(
        expected.1,
        reference(&trilinear).1,
        "the kernel changes the run"
    );
    let dir = tempfile::tempdir().unwrap();
    let ckpts = dir.path().join(CHECKPOINT_DIR);
    run_to(&roma3, dir.path(), policy(3, 3), None, Some(7)).unwrap();
    let ckpt = checkpoint_path(&ckpts, 7);
    for other in [&trilinear, &peskin4] {
        assert!(matches!(
            verify_checkpoint(&ckpt, other),
            Err(CheckpointError::CaseMismatch { .. })
        ));
        let (found, _) = newest_valid_checkpoint(&ckpts, other);
        assert_eq!(found, None);
    }
    run_to(&roma3, dir.path(), policy(3, 3), Some(ckpt), None).unwrap();
    assert!(outputs(dir.path()) == expected, "roma3 resumed from step 7");
}

/// A checkpoint of the same case written at another time step (an `"auto"` step that a later
/// build chooses differently: the case hash is the same) is refused, not resumed at the new
/// step: its header time is not `step · dt` of this plan.
#[test]
fn a_checkpoint_of_another_time_step_is_refused() {
    let plan = plan_of(false, 1.0);
    let dir = tempfile::tempdir().unwrap();
    let ckpts = dir.path().join(CHECKPOINT_DIR);
    run_to(&plan, dir.path(), policy(3, 3), None, Some(4)).unwrap();
    let ckpt = checkpoint_path(&ckpts, 3);
    let mut other = plan.clone();
    other.model.dt *= 1.0 + 1e-9;
    assert_eq!(other.case_hash, plan.case_hash);
    match verify_checkpoint(&ckpt, &other) {
        Err(CheckpointError::StepMismatch { step, t, dt, .. }) => {
            assert_eq!(step, 3);
            assert_eq!(t.to_bits(), (3.0 * plan.model.dt).to_bits());
            assert_eq!(dt.to_bits(), other.model.dt.to_bits());
        }
        r => panic!("{r:?}"),
    }
    let (found, skipped) = newest_valid_checkpoint(&ckpts, &other);
    assert_eq!(found, None);
    assert!(
        !skipped.is_empty()
            && skipped
                .iter()
                .all(|s| s.reason.contains("another time step")),
        "{skipped:?}"
    );
    let out = tempfile::tempdir().unwrap();
    let err = run_to(&other, out.path(), None, Some(ckpt), None).unwrap_err();
    assert!(
        matches!(
            err,
            RunError::Checkpoint(CheckpointError::StepMismatch { .. })
        ),
        "{err}"
    );
    // the plan that wrote it still resumes from it
    assert!(verify_checkpoint(&checkpoint_path(&ckpts, 3), &plan).is_ok());
}

/// An extension (`POST /v1/runs/{id}/extend`): the case of a finished run moved to a later
/// `t_end` with the step fixed to the run's own (here an `"auto"` one, which depends on
/// `t_end`) resumes from the shorter run's newest checkpoint before its end and writes the
/// bytes of the longer case run from t = 0; without the grant's `continues` the checkpoint is
/// another case's.
#[test]
fn an_extension_resumes_the_shorter_runs_checkpoint_bit_identically() {
    let toml = r#"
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
t_end = 0.1
sample_every = 0.02
checkpoint_every = 0.012
[[particles]]
a = 0.25
b = 0.125
position = [0.5, 0.1, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "free"
"#;
    let short = plan(
        &Case::from_toml_str(toml).unwrap().validate().unwrap(),
        &Resources::detect(),
    )
    .unwrap();
    let longer_case = short.case.extended(0.2, short.model.dt).unwrap();
    let mut longer = plan(&longer_case, &Resources::detect()).unwrap();
    assert_eq!(longer.model.dt.to_bits(), short.model.dt.to_bits());
    assert!(longer.total_steps > short.total_steps);
    let expected = {
        let dir = tempfile::tempdir().unwrap();
        run_to(&longer, dir.path(), None, None, None).unwrap();
        outputs(dir.path())
    };
    // the shorter run to its end; its newest checkpoint before the end
    let first = tempfile::tempdir().unwrap();
    let (report, infos) = run_to(&short, first.path(), policy(3, 3), None, None).unwrap();
    assert_eq!(report.outcome, Outcome::Completed);
    let last = infos
        .iter()
        .rfind(|i| i.step < short.total_steps)
        .expect("a checkpoint before the end");
    let ckpt = checkpoint_path(&first.path().join(CHECKPOINT_DIR), last.step);
    // another case's checkpoint until the plan says whose run it continues
    assert!(matches!(
        verify_checkpoint(&ckpt, &longer),
        Err(CheckpointError::CaseMismatch { .. })
    ));
    longer.continues = Some(short.case_hash.clone());
    assert_eq!(verify_checkpoint(&ckpt, &longer).unwrap().step, last.step);
    let second = tempfile::tempdir().unwrap();
    let (report, _) = run_to(&longer, second.path(), policy(3, 3), Some(ckpt), None).unwrap();
    assert_eq!(report.outcome, Outcome::Completed);
    assert!(
        outputs(second.path()) == expected,
        "the extension differs from the longer case run from t = 0"
    );
    assert_eq!(provenance(second.path()).case_hash, longer.case_hash);
}
