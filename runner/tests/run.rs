//! Runs through the whole pipeline: case text → validation → plan → run → outputs.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use shearflow_api::{Case, Problem};
use shearflow_runner::{
    Divergence, Outcome, Provenance, Resources, RunOptions, RunPlan, plan, run,
};

fn plan_of(toml: &str) -> Result<RunPlan, Vec<Problem>> {
    let case = Case::from_toml_str(toml).map_err(|e| e.problems())?;
    let resolved = case.validate()?;
    plan(&resolved, &Resources::detect())
}

/// A thin-channel case (4 cells in x and z): the flow is one-dimensional.
fn thin_case(fluid: &str, re: f64, cells: u32, t_end: f64, initial: &str) -> String {
    let l = 4.0 / cells as f64;
    format!(
        r#"
[domain]
lx = {l}
lz = {l}
[flow]
re = {re}
[fluid]
{fluid}
[initial]
flow = "{initial}"
[numerics]
cells = {cells}
dt = "auto"
[run]
t_end = {t_end}
sample_every = {sample}
"#,
        sample = t_end / 20.0
    )
}

fn series_rows(dir: &std::path::Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(dir.join("series.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), shearflow_runner::SERIES_HEADER);
    lines
        .map(|l| l.split(',').map(|x| x.parse::<f64>().unwrap()).collect())
        .collect()
}

#[test]
fn a_fixed_dt_above_the_stability_limit_is_refused_naming_the_limit() {
    let toml = thin_case(
        "model = \"giesekus\"\nde = 0.001\nalpha = 0.2\neta_r = 0.091",
        0.5,
        16,
        1.0,
        "rest",
    )
    .replace("dt = \"auto\"", "dt = 0.01");
    let problems = plan_of(&toml).unwrap_err();
    assert_eq!(problems.len(), 1, "{problems:?}");
    assert_eq!(problems[0].pointer, "/numerics/dt");
    assert!(
        problems[0].message.contains("elastic shear wave"),
        "{problems:?}"
    );
}

#[test]
fn a_diverging_run_stops_naming_time_step_field_and_cell_and_writes_no_bad_rows() {
    let toml = thin_case(
        "model = \"giesekus\"\nde = 0.01\nalpha = 0.2\neta_r = 0.091",
        0.5,
        16,
        2.0,
        "rest",
    );
    let mut plan = plan_of(&toml).unwrap();
    // force a step far beyond the elastic limit (bypassing validation on purpose)
    plan.model.dt = 8.0 * plan.limits[0].dt_max;
    plan.total_steps = (plan.case.t_end / plan.model.dt).ceil() as u64;
    plan.case.sample_every = plan.model.dt;
    let dir = tempfile::tempdir().unwrap();
    let report = run(&plan, dir.path(), RunOptions::default()).unwrap();
    match &report.outcome {
        Outcome::Diverged(Divergence {
            time, step, field, ..
        }) => {
            println!("diverged: {:?}", report.outcome);
            assert!(*time > 0.0 && *step > 0 && !field.is_empty());
        }
        other => panic!("expected divergence, got {other:?}"),
    }
    let rows = series_rows(dir.path());
    assert!(rows.iter().flatten().all(|x| x.is_finite()));
    let prov: Provenance =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov.outcome, report.outcome);
}

#[test]
fn stopping_leaves_complete_outputs_and_provenance_with_matching_hashes() {
    let toml = thin_case("model = \"newtonian\"", 0.5, 16, 1.0, "rest");
    let plan = plan_of(&toml).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let opts = RunOptions {
        stop,
        on_step: Box::new(move |step, _| {
            if step == 25 {
                flag.store(true, Ordering::Relaxed)
            }
        }),
        ..RunOptions::default()
    };
    let report = run(&plan, dir.path(), opts).unwrap();
    assert_eq!(report.outcome, Outcome::Interrupted);
    assert_eq!(report.steps, 25);
    let rows = series_rows(dir.path());
    assert!(rows.len() >= 2);
    let prov: Provenance =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov.outcome, Outcome::Interrupted);
    assert_eq!(prov.steps, 25);
    assert_eq!(prov.case_hash, plan.case.hash());
    let series = &prov.outputs["series.csv"];
    let bytes = std::fs::read(dir.path().join("series.csv")).unwrap();
    assert_eq!(series.bytes, bytes.len() as u64);
    assert_eq!(
        series.blake3,
        format!("blake3:{}", blake3::hash(&bytes).to_hex())
    );
    assert!(!prov.build.git_commit.is_empty());
    assert_eq!(prov.plan.solver.model, "newtonian");
}

/// Measures where the explicit polymer stress actually goes unstable, in units of the
/// elastic-wave limit that `plan` uses (`ELASTIC_CRITICAL`): a thin channel started from rest,
/// run for 2 time units at dt = factor × limit. Run by hand:
/// `cargo test --release -p shearflow-runner -- --ignored --nocapture stability_threshold`.
#[test]
#[ignore = "validation: prints the measured stability threshold table for docs/verification.md"]
fn stability_threshold_of_the_elastic_wave_limit() {
    println!(
        "| De | Re | eta_r | cells | limit dt | largest stable factor tried | first unstable factor |"
    );
    println!("|---|---|---|---|---|---|---|");
    for (de, re, eta_r, cells) in [
        (0.01, 0.5, 0.091, 32),
        (0.1, 0.5, 0.091, 32),
        (1.0, 0.5, 0.091, 32),
        (0.1, 0.05, 0.091, 32),
        (0.1, 0.5, 0.01, 32),
        (0.01, 0.5, 0.091, 64),
    ] {
        let toml = thin_case(
            &format!("model = \"giesekus\"\nde = {de}\nalpha = 0.2\neta_r = {eta_r}"),
            re,
            cells,
            2.0,
            "rest",
        );
        let base = plan_of(&toml).unwrap();
        let limit = base
            .limits
            .iter()
            .find(|l| l.limit == shearflow_solver::Limit::ElasticWave)
            .unwrap()
            .dt_max;
        let (mut stable, mut unstable) = (0.0, f64::NAN);
        for factor in [0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0] {
            let mut plan = base.clone();
            plan.model.dt = factor * limit;
            plan.total_steps = (plan.case.t_end / plan.model.dt).ceil() as u64;
            plan.case.sample_every = 10.0 * plan.model.dt;
            let dir = tempfile::tempdir().unwrap();
            let report = run(&plan, dir.path(), RunOptions::default()).unwrap();
            if report.outcome == Outcome::Completed {
                stable = factor;
            } else {
                unstable = factor;
                break;
            }
        }
        println!("| {de} | {re} | {eta_r} | {cells} | {limit:.3e} | {stable} | {unstable} |");
    }
}

/// Issue 19: `sample_every` never changes `dt`. `auto` is half the binding limit whatever the
/// sampling, the plan says so, and a `sample_every` shorter than `dt` samples every step.
#[test]
fn sample_every_never_changes_the_auto_dt() {
    let fluid = "model = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091";
    let base = thin_case(fluid, 0.5, 16, 0.5, "rest");
    let coarse = plan_of(&base).unwrap();
    let fine = plan_of(&base.replace("sample_every = 0.025", "sample_every = 1e-5")).unwrap();
    // Half the binding limit, shortened only so that whole steps reach t_end = 0.5.
    let auto = coarse.limits[0].dt_max * shearflow_solver::params::AUTO_SAFETY;
    let steps = (0.5 / auto).ceil();
    assert_eq!(coarse.model.dt, 0.5 / steps, "auto: {auto}");
    assert_eq!(
        fine.model.dt, coarse.model.dt,
        "sample_every = 1e-5 left dt alone"
    );
    assert!(fine.model.dt > 1e-4, "{}", fine.model.dt);
    assert_eq!(
        fine.samples,
        fine.total_steps + 1,
        "a sample after every step"
    );
    let text = fine.describe();
    assert!(text.contains("auto: 0.5 x the"), "{text}");
    assert!(
        text.contains("shorter than dt: a sample after every step"),
        "{text}"
    );
    assert!(
        coarse
            .describe()
            .contains(&format!("{} samples", coarse.samples)),
        "{}",
        coarse.describe()
    );
}

/// Samples fall at the step nearest each multiple of `sample_every` (no drift where `dt` does
/// not divide it), and at the last step.
#[test]
fn samples_are_taken_at_the_step_nearest_each_multiple_of_sample_every() {
    let fluid = "model = \"newtonian\"";
    let toml = thin_case(fluid, 0.5, 8, 1.0, "rest")
        .replace("dt = \"auto\"", "dt = 0.003")
        .replace("sample_every = 0.05", "sample_every = 0.1");
    let plan = plan_of(&toml).unwrap();
    assert_eq!(plan.model.dt, 0.003);
    assert_eq!(plan.total_steps, 334);
    assert_eq!(plan.samples, 11, "t = 0, 0.1, ..., 0.9 and the last step");
    assert!(
        plan.describe().contains("every 33 or 34 steps"),
        "{}",
        plan.describe()
    );
    let dir = tempfile::tempdir().unwrap();
    let report = run(&plan, dir.path(), RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Completed);
    let rows = series_rows(dir.path());
    let steps: Vec<u64> = rows.iter().map(|r| r[1] as u64).collect();
    assert_eq!(steps, [0, 33, 67, 100, 133, 167, 200, 233, 267, 300, 334]);
    for (k, row) in rows.iter().enumerate().take(10) {
        assert!((row[0] - 0.1 * k as f64).abs() <= 0.0015 + 1e-12, "{row:?}");
    }
}

/// Issue 19: with `dt = "auto"` only the planner knows the step count; beyond the limit it is
/// refused at `/run/t_end`, before anything is allocated.
#[test]
fn an_auto_dt_run_of_too_many_steps_is_refused_at_t_end() {
    let fluid = "model = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091";
    let toml = thin_case(fluid, 0.5, 16, 1e6, "rest");
    let problems = plan_of(&toml).unwrap_err();
    assert_eq!(problems.len(), 1, "{problems:#?}");
    assert_eq!(problems[0].pointer, "/run/t_end");
    assert!(
        problems[0]
            .message
            .contains("more than the 10000000 allowed"),
        "{problems:#?}"
    );
}
