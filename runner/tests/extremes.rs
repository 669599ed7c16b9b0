//! The extremes, pinned (issue 17 §5): one table, each row a case at an extreme of the
//! parameters and the exact outcome expected of it, for each formulation of the polymer
//! (today only the conformation form, `C = B − I`): it runs stably to `t_end` (every sample
//! finite, min eig B > 0, stresses bounded), or it is refused up front with the named field
//! and reason. The same table is in docs/case-format.md ("The extremes").

use shearflow_api::{Case, Problem};
use shearflow_runner::{Outcome, Resources, RunOptions, RunPlan, plan, run};

/// What a row must do.
#[derive(Debug, Clone, Copy)]
enum Expect {
    /// Runs to `t_end` (the case's) with bounded stresses and min eig B > 0; `max_stress`
    /// bounds |wall shear stress| and |N1| over the last three quarters of the run (the
    /// start-up from rest begins with an impulsive wall stress of 1/h and more).
    Runs { max_stress: f64 },
    /// Refused before anything runs, with a problem at `pointer` whose message holds `says`.
    Refused {
        pointer: &'static str,
        says: &'static str,
    },
}

fn plan_of(toml: &str) -> Result<RunPlan, Vec<Problem>> {
    let case = Case::from_toml_str(toml).map_err(|e| e.problems())?;
    let resolved = case.validate()?;
    plan(&resolved, &Resources::detect())
}

/// A thin channel of 16 cells across the gap (4 cells in x and z, so the flow is
/// one-dimensional) started from rest.
fn channel(fluid: &str, re: f64, t_end: f64) -> String {
    channel_of(16, fluid, re, t_end)
}

fn channel_of(cells: u32, fluid: &str, re: f64, t_end: f64) -> String {
    let l = 4.0 / f64::from(cells);
    format!(
        "[domain]\nlx = {l}\nlz = {l}\n[flow]\nre = {re}\n[fluid]\n{fluid}\n[initial]\nflow = \"rest\"\n\
         [numerics]\ncells = {cells}\ndt = \"auto\"\n[run]\nt_end = {t_end}\nsample_every = {}\n",
        t_end / 20.0
    )
}

fn giesekus(de: f64, alpha: f64, eta_r: f64) -> String {
    format!("model = \"giesekus\"\nde = {de}\nalpha = {alpha}\neta_r = {eta_r}")
}

fn oldroyd(de: f64) -> String {
    format!("model = \"oldroyd-b\"\nde = {de}\neta_r = 0.091")
}

/// The paper's fluid (De = 1) in a 16³ box with one particle.
fn with_particles(particles: &str) -> String {
    format!(
        "[flow]\nre = 0.5\n[fluid]\n{}\n[numerics]\ncells = 16\n[run]\nt_end = 0.5\n\
         sample_every = 0.05\n{particles}",
        giesekus(1.0, 0.2, 0.091)
    )
}

const SPHERE: &str = "a = 0.15\nb = 0.15\norientation = [1, 0, 0]\nmotion = \"free\"";

/// A free spheroid a = 0.3, b = 0.15 (2.4 cells) at the centre of a 16³ box of Giesekus fluid
/// (α = 0.2, η_r = 0.091) at `de`, from Couette flow, to `t_end`: the polymer is stretched by
/// the particle's disturbance, which is where the conformation form loses positive
/// definiteness at high De (a 1-D channel never does: its B is exact).
fn spheroid_at(de: f64, t_end: f64) -> String {
    spheroid_in(&giesekus(de, 0.2, 0.091), t_end)
}

/// The same in the log-conformation formulation.
fn spheroid_log(de: f64, t_end: f64) -> String {
    spheroid_in(
        &format!("{}\nformulation = \"log\"", giesekus(de, 0.2, 0.091)),
        t_end,
    )
}

fn spheroid_in(fluid: &str, t_end: f64) -> String {
    format!(
        "[flow]\nre = 0.5\n[fluid]\n{fluid}\n[numerics]\ncells = 16\n[run]\nt_end = {t_end}\n\
         sample_every = {}\n[[particles]]\na = 0.3\nb = 0.15\nposition = [0.5, 0.0, 0.5]\n\
         orientation = [0.0, 0.31, 0.95]\nmotion = \"free\"\n",
        t_end / 20.0
    )
}

/// The table: label, case, expected outcome.
fn table() -> Vec<(&'static str, String, Expect)> {
    use Expect::{Refused, Runs};
    let h = 1.0 / 16.0;
    vec![
        (
            "De = 1e-3",
            channel(&giesekus(1e-3, 0.2, 0.091), 0.5, 1.0),
            Runs { max_stress: 2.0 },
        ),
        (
            "De = 8",
            channel(&giesekus(8.0, 0.2, 0.091), 0.5, 10.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "De = 16",
            channel(&giesekus(16.0, 0.2, 0.091), 0.5, 10.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "De = 100",
            channel(&giesekus(100.0, 0.2, 0.091), 0.5, 10.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "De = 1e4 (above the limit)",
            channel(&giesekus(1e4, 0.2, 0.091), 0.5, 1.0),
            Refused {
                pointer: "/fluid/de",
                says: "de",
            },
        ),
        // with a particle: stable up to the largest De measured stable on every grid, refused
        // above it (shearflow_api::MAX_DE_WITH_PARTICLES; unrefused, De = 8 lost positive
        // definiteness at t = 5.5 here and De = 100 at t = 2.2)
        (
            "De = 4, a free spheroid (the largest with particles)",
            spheroid_at(4.0, 20.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "De = 8, a free spheroid",
            spheroid_at(8.0, 20.0),
            Refused {
                pointer: "/fluid/de",
                says: "loses positive definiteness near a particle",
            },
        ),
        (
            "De = 100, a free spheroid",
            spheroid_at(100.0, 20.0),
            Refused {
                pointer: "/fluid/de",
                says: "loses positive definiteness near a particle",
            },
        ),
        // the log form keeps B positive definite by construction: the same cases run
        (
            "De = 8, a free spheroid, formulation = log",
            spheroid_log(8.0, 20.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "De = 100, a free spheroid, formulation = log",
            spheroid_log(100.0, 20.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "alpha = 0 (Oldroyd-B)",
            channel(&oldroyd(1.0), 0.5, 4.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "Oldroyd-B, De = 100",
            channel(&oldroyd(100.0), 0.5, 10.0),
            Runs { max_stress: 100.0 },
        ),
        (
            "alpha = 1e-3",
            channel(&giesekus(1.0, 1e-3, 0.091), 0.5, 4.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "alpha = 0.5",
            channel(&giesekus(1.0, 0.5, 0.091), 0.5, 4.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "alpha = 0.6 (above the limit)",
            channel(&giesekus(1.0, 0.6, 0.091), 0.5, 4.0),
            Refused {
                pointer: "/fluid/alpha",
                says: "alpha",
            },
        ),
        (
            "eta_r = 0.01",
            channel(&giesekus(1.0, 0.2, 0.01), 0.5, 4.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "eta_r = 0.999",
            channel(&giesekus(1.0, 0.2, 0.999), 0.5, 4.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "Re = 1e-3",
            channel(&giesekus(1.0, 0.2, 0.091), 1e-3, 1.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "Re = 100",
            channel(&giesekus(1.0, 0.2, 0.091), 100.0, 4.0),
            Runs { max_stress: 6.0 },
        ),
        (
            "Newtonian, Re = 1e-3",
            channel("model = \"newtonian\"", 1e-3, 1.0),
            Runs { max_stress: 2.0 },
        ),
        // at Re = 100 the shear diffuses in for ~Re time units: the wall stress is that of a
        // Stokes layer, U √(Re/(π t)) = 2.82 at t = 1 for the wall speed U = ½ (2.90 on these
        // 16 cells), not yet the steady 1
        (
            "Newtonian, Re = 100",
            channel("model = \"newtonian\"", 100.0, 4.0),
            Runs { max_stress: 6.0 },
        ),
        (
            "cells = 4 (the fewest)",
            channel_of(4, &giesekus(1.0, 0.2, 0.091), 0.5, 4.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "cells = 128",
            channel_of(128, &giesekus(1.0, 0.2, 0.091), 0.5, 1.0),
            Runs { max_stress: 10.0 },
        ),
        (
            "cells = 3 (too few)",
            channel_of(3, &giesekus(1.0, 0.2, 0.091), 0.5, 4.0),
            Refused {
                pointer: "/numerics/cells",
                says: "between 4 and 1024",
            },
        ),
        (
            "a particle within h of a wall",
            with_particles(&format!(
                "[[particles]]\n{SPHERE}\nposition = [0.5, {}, 0.5]",
                0.5 - 0.15 - 0.5 * h
            )),
            Runs { max_stress: 10.0 },
        ),
        (
            "a particle crossing a wall",
            with_particles(&format!(
                "[[particles]]\n{SPHERE}\nposition = [0.5, 0.4, 0.5]"
            )),
            Refused {
                pointer: "/particles/0/position",
                says: "crosses the top wall",
            },
        ),
        (
            "two particles h/5 apart",
            with_particles(&format!(
                "[[particles]]\n{SPHERE}\nposition = [0.35, 0.0, 0.5]\n\
                 [[particles]]\n{SPHERE}\nposition = [{}, 0.0, 0.5]",
                0.35 + 0.3 + 0.2 * h
            )),
            Runs { max_stress: 10.0 },
        ),
        (
            "two particles overlapping",
            with_particles(&format!(
                "[[particles]]\n{SPHERE}\nposition = [0.36, 0.0, 0.5]\n\
                 [[particles]]\n{SPHERE}\nposition = [0.64, 0.0, 0.5]"
            )),
            Refused {
                pointer: "/particles/1",
                says: "overlaps particle 0",
            },
        ),
    ]
}

fn series_rows(dir: &std::path::Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(dir.join("series.csv")).unwrap();
    let mut lines = text.lines();
    // a case with particles adds its particle means after the fluid's columns
    assert!(
        lines
            .next()
            .unwrap()
            .starts_with(shearflow_runner::SERIES_HEADER)
    );
    lines
        .map(|l| l.split(',').map(|x| x.parse::<f64>().unwrap()).collect())
        .collect()
}

#[test]
fn every_extreme_has_exactly_its_expected_outcome() {
    let mut failures = Vec::new();
    for (label, toml, expect) in table() {
        let planned = plan_of(&toml);
        match (expect, planned) {
            (Expect::Refused { pointer, says }, Err(problems)) => {
                println!("{label}: refused: {problems:?}");
                if !problems
                    .iter()
                    .any(|p| p.pointer == pointer && p.message.contains(says))
                {
                    failures.push(format!(
                        "{label}: refused, but not at {pointer} saying {says:?}: {problems:?}"
                    ));
                }
            }
            (Expect::Refused { pointer, .. }, Ok(_)) => {
                failures.push(format!(
                    "{label}: expected a refusal at {pointer}, but it plans"
                ));
            }
            (Expect::Runs { .. }, Err(problems)) => {
                failures.push(format!("{label}: expected to run, refused: {problems:?}"));
            }
            (Expect::Runs { max_stress }, Ok(plan)) => {
                let dir = tempfile::tempdir().unwrap();
                let report = run(&plan, dir.path(), RunOptions::default()).unwrap();
                let rows = series_rows(dir.path());
                let last = rows.last().unwrap();
                // columns: t, step, wall shear stress, N1, max divergence, min eig B, ...
                let min_eig = rows.iter().map(|r| r[5]).fold(f64::INFINITY, f64::min);
                // after the start-up from rest (whose first samples carry the impulsive wall
                // stress, 1/h and more)
                let stress = rows
                    .iter()
                    .filter(|r| r[0] >= 0.25 * plan.case.t_end)
                    .map(|r| r[2].abs().max(r[3].abs()))
                    .fold(0.0, f64::max);
                println!(
                    "{label}: {} steps of dt = {:.3e} ({:?}); final wall stress {:.5}, N1 {:.5}; \
                     min eig B {min_eig:.4}; max |stress| {stress:.4}",
                    report.steps, plan.model.dt, plan.dt_choice, last[2], last[3]
                );
                let finite = rows.iter().flatten().all(|x| x.is_finite());
                let ended = (last[0] - plan.case.t_end).abs() < 1e-9;
                if report.outcome != Outcome::Completed || !finite || !ended {
                    failures.push(format!(
                        "{label}: {:?}, ended at t = {}, finite: {finite}",
                        report.outcome, last[0]
                    ));
                } else if min_eig <= 0.0 || stress > max_stress {
                    failures.push(format!(
                        "{label}: min eig B {min_eig}, max |stress| {stress} (bound {max_stress})"
                    ));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
