//! The suspension statistics of `[output] particle_windows` (issue 15 §6): the α-PDF of known
//! orientations, φ(y) of one spheroid against its analytic slab volumes, the planner's
//! refusal of a window without samples, and the files of a run stopped and resumed in the
//! middle of a window byte-identical to those of a run never stopped.

use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use shearflow_api::{Case, Problem};
use shearflow_runner::{
    ALPHA_PDF_HEADER, ALPHA_PDF_NAME, CHECKPOINT_DIR, CheckpointPolicy, Outcome,
    PHI_PROFILE_HEADER, PHI_PROFILE_NAME, Provenance, Resources, RunOptions, RunPlan,
    WINDOW_PARTICLES_HEADER, WINDOW_PARTICLES_NAME, WindowSteps, plan, run,
};

/// A Newtonian case on 16³ cells (unit box), dt = 0.01, from the Couette profile, with
/// `output` in `[output]` and `particles` appended.
fn case(t_end: f64, sample_every: f64, output: &str, particles: &str) -> String {
    format!(
        r#"
[flow]
re = 0.5
[fluid]
model = "newtonian"
[initial]
flow = "couette"
[numerics]
cells = 16
dt = 0.01
[run]
t_end = {t_end}
sample_every = {sample_every}
[output]
{output}
{particles}
"#
    )
}

fn particle(position: [f64; 3], orientation: [f64; 3], motion: &str) -> String {
    format!(
        "[[particles]]\na = 0.25\nb = 0.125\nposition = {position:?}\norientation = {orientation:?}\nmotion = \"{motion}\"\n"
    )
}

fn plan_of(toml: &str) -> Result<RunPlan, Vec<Problem>> {
    let case = Case::from_toml_str(toml).map_err(|e| e.problems())?;
    plan(&case.validate()?, &Resources::detect())
}

/// The rows of a CSV file under its header, split into fields.
fn rows(dir: &Path, name: &str, header: &str) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join(name)).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(header), "{name}");
    lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

fn run_plain(plan: &RunPlan) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let report = run(plan, dir.path(), RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Completed);
    dir
}

#[test]
fn the_alpha_pdf_of_fixed_orientations_lands_in_their_bins() {
    let deg = |a: f64| a.to_radians();
    let particles = [
        particle([0.25, 0.0, 0.25], [1.0, 0.0, 0.0], "fixed"),
        particle(
            [0.75, 0.0, 0.25],
            [deg(45.0).cos(), deg(45.0).sin(), 0.0],
            "fixed",
        ),
        particle(
            [0.5, 0.0, 0.75],
            [deg(89.0).cos(), 0.0, deg(89.0).sin()],
            "fixed",
        ),
    ]
    .concat();
    let plan = plan_of(&case(
        0.1,
        0.02,
        "particle_windows = [[0.0, 0.04], [0.05, 0.1]]",
        &particles,
    ))
    .unwrap();
    let dir = run_plain(&plan);
    let rows = rows(dir.path(), ALPHA_PDF_NAME, ALPHA_PDF_HEADER);
    assert_eq!(rows.len(), 2 * 9);
    // samples at t = 0, 0.02, 0.04 in the first window; 0.06, 0.08, 0.1 in the second
    for (w, window) in rows.chunks(9).enumerate() {
        for (k, row) in window.iter().enumerate() {
            assert_eq!(row[0], w.to_string());
            assert_eq!(row[3], "3", "samples of window {w}");
            assert_eq!(
                (row[4].as_str(), row[5].as_str()),
                (&*(10 * k).to_string(), &*(10 * k + 10).to_string())
            );
            let (count, fraction): (u64, f64) = (row[6].parse().unwrap(), row[7].parse().unwrap());
            if [0, 4, 8].contains(&k) {
                assert_eq!(count, 3, "window {w} bin {k}: one particle, three samples");
                assert!((fraction - 1.0 / 3.0).abs() < 1e-15, "{fraction}");
            } else {
                assert_eq!((count, fraction), (0, 0.0), "window {w} bin {k}");
            }
        }
        let sum: f64 = window.iter().map(|r| r[7].parse::<f64>().unwrap()).sum();
        assert!((sum - 1.0).abs() < 1e-15);
    }
    assert_eq!(rows[0][1..3], ["0".to_string(), "0.04".to_string()]);
    assert_eq!(rows[9][1..3], ["0.05".to_string(), "0.1".to_string()]);
    // the snapshot: the last sample of each window, every particle, held in place
    let snap = rows_of_snapshot(dir.path());
    assert_eq!(snap.len(), 2 * 3);
    assert_eq!(snap[0][1..4], ["0.04", "4", "0"].map(String::from));
    assert_eq!(snap[3][1..4], ["0.1", "10", "0"].map(String::from));
    assert_eq!(snap[5][4..7], ["0.5", "0", "0.75"].map(String::from));
    // listed in the provenance
    let prov: Provenance =
        serde_json::from_slice(&std::fs::read(dir.path().join("provenance.json")).unwrap())
            .unwrap();
    for name in [ALPHA_PDF_NAME, PHI_PROFILE_NAME, WINDOW_PARTICLES_NAME] {
        assert!(prov.outputs.contains_key(name), "{name}");
    }
}

fn rows_of_snapshot(dir: &Path) -> Vec<Vec<String>> {
    rows(dir, WINDOW_PARTICLES_NAME, WINDOW_PARTICLES_HEADER)
}

/// The volume of a spheroid (a along y, or along x) between the planes y0 < y1, from its
/// circular (or elliptic) sections, for a centre at height yc.
fn exact_slab(a: f64, b: f64, along_y: bool, yc: f64, y0: f64, y1: f64) -> f64 {
    // sections π b² (1 − u²/a²) with the axis along y, π a b (1 − u²/b²) along x
    let (h, area) = if along_y {
        (a, PI * b * b)
    } else {
        (b, PI * a * b)
    };
    let integral = |y: f64| {
        let u = (y - yc).clamp(-h, h);
        area * (u - u * u * u / (3.0 * h * h))
    };
    integral(y1) - integral(y0)
}

#[test]
fn phi_of_one_spheroid_matches_its_analytic_slab_volumes_and_the_volume_fraction() {
    let (a, b, yc) = (0.25, 0.125, 0.1);
    for (axis, along_y, bins) in [([0.0, 1.0, 0.0], true, 8u32), ([1.0, 0.0, 0.0], false, 16)] {
        let bins_line = if bins == 16 {
            String::new() // the default: one bin per cell
        } else {
            format!("phi_bins = {bins}")
        };
        let plan = plan_of(&case(
            0.04,
            0.02,
            &format!("particle_windows = [[0.0, 0.04]]\n{bins_line}"),
            &particle([0.5, yc, 0.5], axis, "fixed"),
        ))
        .unwrap();
        let dir = run_plain(&plan);
        let rows = rows(dir.path(), PHI_PROFILE_NAME, PHI_PROFILE_HEADER);
        assert_eq!(rows.len(), bins as usize);
        let dy = 1.0 / f64::from(bins);
        let mut sum = 0.0;
        for (k, row) in rows.iter().enumerate() {
            let y0: f64 = row[4].parse().unwrap();
            let y1: f64 = row[5].parse().unwrap();
            assert!((y0 - (-0.5 + k as f64 * dy)).abs() < 1e-15 && (y1 - y0 - dy).abs() < 1e-15);
            let phi: f64 = row[6].parse().unwrap();
            // the slab of the bin is lx · lz · dy = dy
            let exact = exact_slab(a, b, along_y, yc, y0, y1) / dy;
            assert!(
                (phi - exact).abs() <= 1e-13,
                "axis {axis:?}, bin {k}: phi {phi} vs {exact}"
            );
            sum += phi;
        }
        let fraction = 4.0 / 3.0 * PI * a * b * b; // over the unit box
        assert!(
            (sum / f64::from(bins) - fraction).abs() < 1e-13,
            "mean phi {} vs the volume fraction {fraction}",
            sum / f64::from(bins)
        );
    }
}

#[test]
fn a_window_without_a_sample_is_refused_when_planned() {
    let problems = plan_of(&case(
        0.2,
        0.05,
        "particle_windows = [[0.0, 0.1], [0.11, 0.14]]",
        &particle([0.5, 0.0, 0.5], [1.0, 0.0, 0.0], "free"),
    ))
    .unwrap_err();
    assert_eq!(problems.len(), 1, "{problems:#?}");
    assert_eq!(problems[0].pointer, "/output/particle_windows/1");
    assert!(
        problems[0].message.contains("holds no sample"),
        "{}",
        problems[0].message
    );
}

/// Two free spheroids, 20 steps, a sample every 2; window 0 over steps 0–6, window 1 over
/// 6–20; checkpoints every 3 steps.
fn plan_two_free() -> RunPlan {
    let particles = [
        particle([0.25, 0.1, 0.25], [1.0, 0.3, 0.2], "free"),
        particle([0.75, -0.15, 0.75], [0.2, 1.0, 0.4], "free"),
    ]
    .concat();
    let plan = plan_of(&case(
        0.2,
        0.02,
        "particle_windows = [[0.0, 0.06], [0.06, 0.2]]\nphi_bins = 10",
        &particles,
    ))
    .unwrap();
    assert_eq!(plan.total_steps, 20);
    plan
}

/// The plan's windows in steps with their sample counts (a sample every 2 steps: steps 0–6
/// hold 4, steps 6–20 hold 8, step 6 in both), and the printed plan lists each of them.
#[test]
fn the_plan_lists_the_windows_in_steps_with_their_samples() {
    let plan = plan_two_free();
    let windows = plan.particle_windows();
    assert_eq!(
        windows,
        [
            WindowSteps {
                t_start: 0.0,
                t_end: 0.06,
                first: 0,
                last: 6,
                samples: 4,
            },
            WindowSteps {
                t_start: 0.06,
                t_end: 0.2,
                first: 6,
                last: 20,
                samples: 8,
            },
        ]
    );
    let printed = plan.describe();
    for (n, w) in windows.iter().enumerate() {
        let line = format!("    - window {n}: {w}");
        assert_eq!(
            printed.lines().filter(|l| *l == line).count(),
            1,
            "{line:?} in\n{printed}"
        );
    }
    // the same case without windows: no windows, and the plan is three lines shorter
    let particles = [
        particle([0.25, 0.1, 0.25], [1.0, 0.3, 0.2], "free"),
        particle([0.75, -0.15, 0.75], [0.2, 1.0, 0.4], "free"),
    ]
    .concat();
    let none = plan_of(&case(0.2, 0.02, "", &particles)).unwrap();
    assert!(none.particle_windows().is_empty());
    assert_eq!(none.describe().lines().count() + 3, printed.lines().count());
}

fn run_to(plan: &RunPlan, out: &Path, resume_from: Option<PathBuf>, stop_at: Option<u64>) {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let opts = RunOptions {
        stop,
        on_step: Box::new(move |step, _| {
            if Some(step) == stop_at {
                flag.store(true, Ordering::Relaxed);
            }
        }),
        checkpoint: Some(CheckpointPolicy {
            every_steps: 3,
            keep: 10,
        }),
        resume_from,
        ..RunOptions::default()
    };
    run(plan, out, opts).unwrap();
}

/// The three files' bytes (as text, which they are, for a readable diff).
fn statistics(out: &Path) -> BTreeMap<&'static str, String> {
    [ALPHA_PDF_NAME, PHI_PROFILE_NAME, WINDOW_PARTICLES_NAME]
        .into_iter()
        .map(|name| {
            let bytes = std::fs::read(out.join(name)).unwrap();
            (name, String::from_utf8(bytes).unwrap())
        })
        .collect()
}

#[test]
fn statistics_resumed_in_the_middle_of_a_window_are_byte_identical() {
    let plan = plan_two_free();
    let whole = tempfile::tempdir().unwrap();
    run_to(&plan, whole.path(), None, None);
    let reference = statistics(whole.path());
    // both windows written, with their samples: 4 (t = 0 … 0.06) and 8 (0.06 … 0.2)
    let alpha = rows(whole.path(), ALPHA_PDF_NAME, ALPHA_PDF_HEADER);
    assert_eq!(alpha.len(), 18);
    assert_eq!((alpha[0][3].as_str(), alpha[9][3].as_str()), ("4", "8"));
    let counts: u64 = alpha[9..]
        .iter()
        .map(|r| r[6].parse::<u64>().unwrap())
        .sum();
    assert_eq!(counts, 8 * 2);
    // the particles moved: the snapshot of window 1 is not the one of window 0
    let snap = rows_of_snapshot(whole.path());
    assert_eq!(snap.len(), 4);
    assert_ne!(snap[0][4..], snap[2][4..]);

    // stopped after step 13 (checkpoints of steps 12 and 13, window 1 half gathered)
    let same = tempfile::tempdir().unwrap();
    run_to(&plan, same.path(), None, Some(13));
    let stopped = rows(same.path(), ALPHA_PDF_NAME, ALPHA_PDF_HEADER);
    assert_eq!(stopped.len(), 9, "only window 0 is complete at step 13");
    let ckpt = |step: u64| {
        same.path()
            .join(CHECKPOINT_DIR)
            .join(format!("ckpt-{step:012}.sfck"))
    };
    let carried = tempfile::tempdir().unwrap();
    for step in [12, 13] {
        std::fs::copy(ckpt(step), carried.path().join(format!("{step}.sfck"))).unwrap();
    }
    // resumed in place from the sampled step 12
    run_to(&plan, same.path(), Some(ckpt(12)), None);
    assert_eq!(statistics(same.path()), reference);
    // and in a fresh directory (a service worker) from step 13, between two samples
    let fresh = tempfile::tempdir().unwrap();
    run_to(
        &plan,
        fresh.path(),
        Some(carried.path().join("13.sfck")),
        None,
    );
    assert_eq!(statistics(fresh.path()), reference);
    // from step 3, inside window 0: the replay writes nothing yet, the run writes it all
    let early = tempfile::tempdir().unwrap();
    run_to(&plan, early.path(), None, Some(4));
    let from3 = early
        .path()
        .join(CHECKPOINT_DIR)
        .join("ckpt-000000000003.sfck");
    let early_fresh = tempfile::tempdir().unwrap();
    run_to(&plan, early_fresh.path(), Some(from3), None);
    assert_eq!(statistics(early_fresh.path()), reference);
}
