//! One rigid particle in Couette flow through the whole pipeline (issue 3's CI checks).

use shearflow_api::{Case, Problem};
use shearflow_runner::{Outcome, Resources, RunOptions, RunPlan, plan, run};
use shearflow_solver::Stage;

fn plan_of(toml: &str) -> Result<RunPlan, Vec<Problem>> {
    let case = Case::from_toml_str(toml).map_err(|e| e.problems())?;
    let resolved = case.validate()?;
    plan(&resolved, &Resources::detect())
}

fn case(fluid: &str, re: f64, cells: u32, t_end: f64, particle: &str) -> String {
    format!(
        r#"
[flow]
re = {re}
[fluid]
{fluid}
[numerics]
cells = {cells}
[run]
t_end = {t_end}
sample_every = 0.1
[[particles]]
{particle}
"#
    )
}

/// particles.csv rows: t, id, x, y, z, px, py, pz, ux, uy, uz, wx, wy, wz.
fn particle_rows(dir: &std::path::Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(dir.join("particles.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), shearflow_runner::PARTICLES_HEADER);
    lines
        .map(|l| l.split(',').map(|x| x.parse::<f64>().unwrap()).collect())
        .collect()
}

fn run_case(toml: &str) -> (RunPlan, tempfile::TempDir, Vec<Vec<f64>>) {
    let plan = plan_of(toml).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let report = run(&plan, dir.path(), RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Completed);
    let rows = particle_rows(dir.path());
    (plan, dir, rows)
}

#[test]
fn a_sphere_at_the_mid_plane_spins_at_half_the_shear_rate_and_stays_put() {
    let sphere = "a = 0.125\nb = 0.125\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"";
    let mut last = 0.0;
    for cells in [16, 24, 32] {
        let (_, dir, rows) = run_case(&case("model = \"newtonian\"", 0.1, cells, 2.0, sphere));
        let end = rows.last().unwrap();
        let drift = ((end[2] - 0.5).powi(2) + end[3].powi(2) + (end[4] - 0.5).powi(2)).sqrt();
        println!(
            "sphere a = 0.125, {cells} cells: omega_z = {:.5} ({:+.2} % from -0.5), centre drift {drift:.2e}",
            end[13],
            (end[13] / -0.5 - 1.0) * 100.0
        );
        assert!(drift < 1e-6, "centre drifted by {drift}");
        let series = std::fs::read_to_string(dir.path().join("series.csv")).unwrap();
        assert!(
            series
                .lines()
                .next()
                .unwrap()
                .ends_with("mean_abs_yp,mean_abs_px,mean_abs_py,mean_abs_pz")
        );
        last = end[13];
    }
    assert!((last / -0.5 - 1.0).abs() < 0.03, "omega_z = {last}");
}

#[test]
fn a_free_spheroid_at_the_mid_plane_stays_there() {
    let spheroid = "a = 0.125\nb = 0.05\nposition = [0.5, 0.0, 0.5]\norientation = [0.0, 0.31, 0.95]\nmotion = \"free\"";
    let (_, _, rows) = run_case(&case("model = \"newtonian\"", 0.1, 24, 5.0, spheroid));
    let max_y = rows.iter().map(|r| r[3].abs()).fold(0.0, f64::max);
    println!("free spheroid at the mid-plane: max |y_p| over 5 time units = {max_y:.2e}");
    assert!(max_y < 1e-6);
}

/// Tumbling of a = 0.125, b = 0.05 (aspect ratio 2.5) with the centre fixed, in the
/// flow-gradient plane, Newtonian: the half period (φ advancing by π) against Jeffery's
/// T = 2π(2.5 + 1/2.5) = 18.22, converging with the grid.
///
/// Re = 0.5, the paper's value (Re_p = Re (2a)² = 0.03, Stokes-like), rather than 0.1: the
/// particle-coupling limit ν_s Δt/h² ≤ 5 of `dt = "auto"` makes Re = 0.1 take 5× the steps
/// (measured at 32 cells: period 17.306 at Re = 0.1, docs/verification.md).
#[test]
fn a_tumbling_spheroid_has_the_jeffery_period_within_8_percent() {
    let jeffery = 2.0 * std::f64::consts::PI * (2.5 + 1.0 / 2.5);
    let mut periods = Vec::new();
    for cells in [24, 32, 40] {
        let spheroid = "a = 0.125\nb = 0.05\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"fixed-center\"";
        let toml = case("model = \"newtonian\"", 0.5, cells, 11.0, spheroid)
            .replace("sample_every = 0.1", "sample_every = 0.02");
        let (plan, _, rows) = run_case(&toml);
        assert!(plan.solver.runs(Stage::RigidProjection));
        assert!(
            !plan.solver.runs(Stage::Contact),
            "fixed-center: no contact"
        );
        let half = half_turn_time(&rows);
        let period = 2.0 * half;
        println!(
            "tumbling a/b = 2.5, {cells} cells: period {period:.3} vs Jeffery {jeffery:.3} ({:+.2} %)",
            (period / jeffery - 1.0) * 100.0
        );
        assert!(period.is_finite(), "{cells} cells: did not turn by pi");
        periods.push(period);
    }
    let errors: Vec<f64> = periods.iter().map(|p| (p / jeffery - 1.0).abs()).collect();
    assert!(
        errors.windows(2).all(|w| w[1] < w[0]),
        "the period error does not shrink with the grid: {errors:?}"
    );
    assert!(errors[2] < 0.08, "finest period {}", periods[2]);
}

#[test]
fn plans_model_only_what_the_scene_requires() {
    let fluid_only =
        plan_of(&case("model = \"newtonian\"", 0.5, 16, 1.0, "").replace("[[particles]]", ""))
            .unwrap();
    use Stage::*;
    let fluid = [Explicit, Helmholtz, Pressure, Projection];
    assert_eq!(fluid_only.solver.stage_list(), fluid);
    assert!(fluid_only.solver.particle_nodes.is_empty());
    assert!(
        fluid_only
            .solver
            .fields
            .iter()
            .all(|f| !f.name.contains("particle"))
    );

    let fixed_center = plan_of(&case(
        "model = \"newtonian\"",
        0.5,
        32,
        1.0,
        "a = 0.125\nb = 0.05\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"fixed-center\"",
    ))
    .unwrap();
    // no wall contact for a particle that does not translate
    let rigid = [
        Spread,
        Explicit,
        Helmholtz,
        Pressure,
        Projection,
        RigidProjection,
        Correction,
        Kinematics,
    ];
    assert_eq!(fixed_center.solver.stage_list(), rigid);
    assert_eq!(fixed_center.solver.particle_nodes.len(), 1);

    let free = plan_of(&case(
        "model = \"newtonian\"",
        0.5,
        32,
        1.0,
        "a = 0.125\nb = 0.05\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"",
    ))
    .unwrap();
    let with_contact = [
        Spread,
        Explicit,
        Helmholtz,
        Pressure,
        Projection,
        RigidProjection,
        Contact,
        Correction,
        Kinematics,
    ];
    assert_eq!(free.solver.stage_list(), with_contact);
    // a polymer adds its stage after the particle correction, before the kinematics
    let giesekus = plan_of(&case(
        "model = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091",
        0.5,
        32,
        1.0,
        "a = 0.125\nb = 0.05\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"",
    ))
    .unwrap();
    let all_but_pairs: Vec<Stage> = Stage::ALL
        .into_iter()
        .filter(|&s| s != PairSearch)
        .collect();
    assert_eq!(giesekus.solver.stage_list(), all_but_pairs);
}

#[test]
fn particles_the_grid_cannot_carry_or_that_overlap_are_refused() {
    let thin = "a = 0.1\nb = 0.02\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]";
    let problems = plan_of(&case("model = \"newtonian\"", 0.5, 32, 1.0, thin)).unwrap_err();
    assert!(
        problems.iter().any(
            |p| p.pointer == "/particles/0/b" && p.message.contains("cell per semi-minor axis")
        ),
        "{problems:?}"
    );
    let pair = |x0: f64, x1: f64| {
        case(
            "model = \"newtonian\"",
            0.5,
            32,
            1.0,
            &format!(
                "a = 0.1\nb = 0.05\nposition = [{x0}, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\""
            ),
        ) + &format!(
            "\n[[particles]]\na = 0.1\nb = 0.05\nposition = [{x1}, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"\n"
        )
    };
    // apart: planned, and the pair search runs before the contact
    let plan = plan_of(&pair(0.3, 0.7)).unwrap();
    let stages = plan.solver.stage_list();
    let at = |s: Stage| stages.iter().position(|&x| x == s).unwrap();
    assert!(at(Stage::RigidProjection) < at(Stage::PairSearch));
    assert!(at(Stage::PairSearch) < at(Stage::Contact));
    // overlapping (tip over tip), also through the periodic image in x
    for (x0, x1) in [(0.3, 0.45), (0.05, 0.9)] {
        let problems = plan_of(&pair(x0, x1)).unwrap_err();
        assert!(
            problems
                .iter()
                .any(|p| p.pointer == "/particles/1" && p.message.contains("overlaps particle 0")),
            "x = {x0}, {x1}: {problems:?}"
        );
    }
}

/// Giesekus De = 1: a free spheroid started off-centre (y = 0.2) migrates toward the nearer
/// wall (the paper's Fig. 4), faster than in the Newtonian fluid, and never crosses the wall.
#[test]
fn an_off_centre_spheroid_migrates_toward_the_nearer_wall_in_giesekus() {
    let spheroid = "a = 0.125\nb = 0.05\nposition = [0.5, 0.2, 0.5]\norientation = [0.0, 0.309, 0.951]\nmotion = \"free\"";
    let mut growth = Vec::new();
    for fluid in [
        "model = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091",
        "model = \"newtonian\"",
    ] {
        let (_, _, rows) = run_case(&case(fluid, 0.5, 24, 6.0, spheroid));
        let y0 = rows[0][3];
        let y_end = rows.last().unwrap()[3];
        for r in &rows {
            // top-wall gap of the spheroid (closed form, solver.md §5.2)
            let (a, b) = (0.125f64, 0.05f64);
            let half = (b * b + (a * a - b * b) * r[6] * r[6]).sqrt();
            assert!(0.5 - r[3] - half > 0.0, "crossed the wall at t = {}", r[0]);
        }
        println!(
            "{}: y_p from {y0} to {y_end:.5} over 6 time units",
            fluid.lines().next().unwrap()
        );
        growth.push(y_end - y0);
    }
    assert!(growth[0] > 0.004, "Giesekus: y_p grew by {}", growth[0]);
    assert!(
        growth[0] > growth[1],
        "Giesekus {} vs Newtonian {}",
        growth[0],
        growth[1]
    );
}

/// Time for φ = atan2(p_y, p_x) to turn by −π (clockwise), linearly interpolated between
/// samples; NaN if it never does.
fn half_turn_time(rows: &[Vec<f64>]) -> f64 {
    turn(rows, std::f64::consts::PI).map_or(f64::NAN, |(t, _)| t)
}

/// When the unwrapped φ = atan2(p_y, p_x) has turned clockwise by `angle`: the time and the
/// axis there, linearly interpolated between samples.
fn turn(rows: &[Vec<f64>], angle: f64) -> Option<(f64, [f64; 3])> {
    use std::f64::consts::PI;
    let mut phi_prev = rows[0][6].atan2(rows[0][5]);
    let mut turned = 0.0;
    for w in rows.windows(2) {
        let phi = w[1][6].atan2(w[1][5]);
        let mut d = phi - phi_prev;
        if d > PI {
            d -= 2.0 * PI;
        }
        if d < -PI {
            d += 2.0 * PI;
        }
        let before = turned;
        turned += d;
        phi_prev = phi;
        if turned <= -angle {
            let s = (-angle - before) / (turned - before);
            let p = [5, 6, 7].map(|k| w[0][k] + s * (w[1][k] - w[0][k]));
            return Some((w[0][0] + s * (w[1][0] - w[0][0]), p));
        }
    }
    None
}

/// The paper's spheroid (a = 1/6, b = 1/24, aspect ratio 4), centre fixed at the mid-plane,
/// tumbling in the flow-gradient plane of Newtonian Couette flow at the paper's Re = 0.5:
/// the period against cells, next to Jeffery's 2π(4 + 1/4) = 26.70. A validation (several
/// minutes at 64 cells), run by hand:
/// `cargo test --release -p shearflow-runner --test particles -- --ignored --nocapture paper_spheroid`.
/// At the particle-coupling step the periods are 25.74 / 22.81 / 24.92 at 32 / 48 / 64 cells
/// (−3.6 / −14.6 / −6.7 %; measured with `validation/tumbling.py`, which also runs 40, 56 and
/// 72 cells): not monotone, the node lattice's effect on a 1.3–2.7-cell minor axis
/// (docs/verification.md). The bound on the finest grid is the 8 % of the aspect-ratio-2.5
/// tumbling test; the 5 % it had held only at the earlier advective step.
#[test]
#[ignore = "validation: prints the period table of docs/verification.md"]
fn the_paper_spheroid_tumbling_period_against_cells() {
    let jeffery = 2.0 * std::f64::consts::PI * (4.0 + 0.25);
    let spheroid = "a = 0.16666666666666666\nb = 0.041666666666666664\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"fixed-center\"";
    let mut finest = f64::NAN;
    for cells in [32u32, 48, 64] {
        let toml = case("model = \"newtonian\"", 0.5, cells, 16.0, spheroid)
            .replace("sample_every = 0.1", "sample_every = 0.02");
        let (_, _, rows) = run_case(&toml);
        let period = 2.0 * half_turn_time(&rows);
        println!(
            "paper spheroid a/b = 4, {cells} cells (b = {:.2} h): period {period:.3} vs Jeffery {jeffery:.3} ({:+.2} %)",
            cells as f64 / 24.0,
            (period / jeffery - 1.0) * 100.0
        );
        finest = period;
    }
    assert!(
        (finest / jeffery - 1.0).abs() < 0.08,
        "finest period {finest}"
    );
}

/// An orbit started out of the flow-gradient plane (p0 = (0, 0.31, 0.95)): Jeffery's orbit
/// constant C = tanθ √(cos²φ + r² sin²φ)/r, compared after one full turn of φ (the same φ, so
/// the comparison does not depend on the aspect ratio used in C), drifts less than 5 % over
/// one period at 48 cells, and less than at 32 cells, at `dt = "auto"` (ν_s Δt/h² = 4.6, set
/// by the particle-coupling limit).
///
/// The box is 0.5 × 1 × 0.5 (x and z periodic, half the default lengths) so that 48 cells
/// across the gap fit the CI budget (24 × 48 × 24 cells, about a minute and a half on 2
/// cores). The periodic images change the period (confinement) much more than the drift: the
/// full box gives +5.2 % at 32 cells (the same) and +4.3 % at 48 (+3.9 % here;
/// docs/verification.md). The
/// drift is a spatial error of the lattice particle (b = 1.6 h at 32 cells) that falls with h;
/// at the advective step (ν_s Δt/h² = 32) the orbit is lost, which the coupling limit prevents.
#[test]
fn the_orbit_constant_drifts_less_than_5_percent_over_a_period_at_48_cells() {
    let r = 2.5f64;
    let spheroid = "a = 0.125\nb = 0.05\nposition = [0.25, 0.0, 0.25]\norientation = [0.0, 0.31, 0.95]\nmotion = \"fixed-center\"";
    let c = |p: [f64; 3]| {
        let st = (p[0] * p[0] + p[1] * p[1]).sqrt();
        let phi = p[1].atan2(p[0]);
        (st / p[2]).abs() * (phi.cos().powi(2) + r * r * phi.sin().powi(2)).sqrt() / r
    };
    let drift_at = |cells: u32| {
        let toml = format!(
            "[domain]\nlx = 0.5\nlz = 0.5\n{}",
            case("model = \"newtonian\"", 0.5, cells, 21.0, spheroid)
        )
        .replace("sample_every = 0.1", "sample_every = 0.02");
        let (plan, _, rows) = run_case(&toml);
        assert!(matches!(
            plan.dt_choice,
            shearflow_runner::DtChoice::Auto {
                binding: shearflow_solver::Limit::ParticleCoupling,
                ..
            }
        ));
        let c0 = c([rows[0][5], rows[0][6], rows[0][7]]);
        let after = turn(&rows, 2.0 * std::f64::consts::PI).map(|(t, p)| (t, c(p)));
        let (period, c1) = after.expect("the spheroid completes an orbit within 21 time units");
        let drift = (c1 / c0 - 1.0).abs();
        println!(
            "{cells} cells: C = {c0:.4} at t = 0, {c1:.4} after one orbit (t = {period:.3}): drift {drift:.4}"
        );
        drift
    };
    let (coarse, fine) = (drift_at(32), drift_at(48));
    assert!(fine < 0.05, "C drifted by {fine} at 48 cells");
    assert!(
        fine < coarse,
        "the drift grew with the grid: {coarse} -> {fine}"
    );
}

/// The particle-coupling limit ν_s Δt/h² ≤ 10 holds only where there are particles: `auto`
/// binds on it for a Newtonian particle case at Re = 0.5 and the same fluid without the particle
/// keeps the advective step. It is an accuracy limit: a fixed step above it is planned, with a
/// warning that names it and quotes the ratio, and a step at it has no warning.
#[test]
fn particle_cases_respect_the_coupling_limit() {
    use shearflow_runner::DtChoice;
    use shearflow_solver::{COUPLING_CRITICAL, Limit};
    let sphere = "a = 0.125\nb = 0.125\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"";
    let toml = case("model = \"newtonian\"", 0.5, 32, 1.0, sphere);
    let with = plan_of(&toml).unwrap();
    let nu = 1.0 / 0.5;
    let h = 1.0 / 32.0;
    assert!(matches!(
        with.dt_choice,
        DtChoice::Auto {
            binding: Limit::ParticleCoupling,
            ..
        }
    ));
    assert!(with.model.dt * nu / (h * h) <= 0.5 * COUPLING_CRITICAL);
    assert!(with.warnings.is_empty(), "{:?}", with.warnings);
    let fluid_only = plan_of(&toml[..toml.find("[[particles]]").unwrap()]).unwrap();
    assert!(
        !fluid_only
            .limits
            .iter()
            .any(|l| l.limit == Limit::ParticleCoupling)
    );
    assert!(fluid_only.model.dt > 4.0 * with.model.dt);
    let fixed = |dt: f64| plan_of(&toml.replace("cells = 32", &format!("cells = 32\ndt = {dt}")));
    let at_bound = fixed(COUPLING_CRITICAL * h * h / nu).unwrap();
    assert!(at_bound.warnings.is_empty(), "{:?}", at_bound.warnings);
    let too_big = fixed(1.5 * COUPLING_CRITICAL * h * h / nu).unwrap();
    assert_eq!(too_big.dt_choice, DtChoice::Fixed);
    let [w] = &too_big.warnings[..] else {
        panic!("one warning expected: {:?}", too_big.warnings);
    };
    assert_eq!(w.pointer, "/numerics/dt");
    assert_eq!(w.limit, Limit::ParticleCoupling);
    assert!((w.value - 15.0).abs() < 1e-9 && w.bound == COUPLING_CRITICAL);
    assert!(
        w.message.contains("nu_s dt/h^2 = 15 ")
            && w.message
                .contains("particle-coupling accuracy bound nu_s dt/h^2 <= 10"),
        "{}",
        w.message
    );
    // 15 lies between the measured rows at 10 and 16.4: both are quoted, no number of its own.
    assert!(
        w.message.contains("-11.7 % at nu_s dt/h^2 = 10")
            && w.message.contains("-31.1 % at nu_s dt/h^2 = 16.4"),
        "{}",
        w.message
    );
    assert!(too_big.describe().contains(&format!("warning: {w}")));
    // The fluid's stability limits still refuse: above the advective limit is a problem.
    let problems = fixed(0.05).unwrap_err();
    assert!(
        problems
            .iter()
            .any(|p| p.pointer == "/numerics/dt" && p.message.contains("advective")),
        "{problems:?}"
    );
}

/// The paper's numerics (`fidelity = "paper"`: h = H/128, Δt = 5e-4) plan at every De of its
/// Fig. 3 with the Fig. 3 spheroid (centre fixed, a = H/6, b = H/24, p0 = (0, 0.31, 0.95)),
/// Giesekus α = 0.2, η_r = 0.091, Re = 0.5. Only De = 0 (Newtonian, ν_s = 2) exceeds the
/// particle-coupling accuracy bound (ν_s Δt/h² = 16.384; 1.49 with η_r = 0.091), and only it
/// carries the warning, which quotes the drift measured at that ratio.
#[test]
fn the_papers_numerics_plan_at_every_deborah_number_of_fig_3() {
    use shearflow_solver::{COUPLING_CRITICAL, Limit};
    for de in [0.0, 1.0, 1.5, 1.8, 2.0, 2.7, 3.0, 4.0] {
        let fluid = if de == 0.0 {
            "model = \"newtonian\"".to_string()
        } else {
            format!("model = \"giesekus\"\nde = {de}\nalpha = 0.2\neta_r = 0.091")
        };
        let toml = format!(
            "[flow]\nre = 0.5\n[fluid]\n{fluid}\n[numerics]\nfidelity = \"paper\"\n[run]\nt_end = 200.0\nsample_every = 0.25\n[[particles]]\na = 0.16666666666666666\nb = 0.041666666666666664\nposition = [0.5, 0.0, 0.5]\norientation = [0.0, 0.31, 0.95]\nmotion = \"fixed-center\"\n"
        );
        let resolved = Case::from_toml_str(&toml).unwrap().validate().unwrap();
        // Memory is the machine's business, not the numerics': plan as if it were ample.
        let ample = Resources {
            memory_bytes: u64::MAX,
        };
        let plan = plan(&resolved, &ample).unwrap_or_else(|p| panic!("De = {de}: {p:?}"));
        let g = &plan.model.grid;
        assert_eq!((g.nx, g.ny, g.nz), (128, 128, 128));
        assert_eq!(plan.model.dt, 5e-4);
        let fluid = &plan.model.fluid;
        let ratio = fluid.eta_r / fluid.re * plan.model.dt / (g.h * g.h);
        let coupling = plan
            .limits
            .iter()
            .find(|l| l.limit == Limit::ParticleCoupling)
            .unwrap();
        assert_eq!(ratio > COUPLING_CRITICAL, plan.model.dt > coupling.dt_max);
        if ratio > COUPLING_CRITICAL {
            let [w] = &plan.warnings[..] else {
                panic!("De = {de}: one warning expected: {:?}", plan.warnings);
            };
            assert_eq!(de, 0.0);
            assert_eq!(w.limit, Limit::ParticleCoupling);
            assert!((w.value - 16.384).abs() < 1e-9, "{}", w.value);
            assert!(
                w.message.contains("nu_s dt/h^2 = 16.384")
                    && w.message
                        .contains("-31.1 % at nu_s dt/h^2 = 16.4 (measured at this ratio)"),
                "{}",
                w.message
            );
        } else {
            assert!(plan.warnings.is_empty(), "De = {de}: {:?}", plan.warnings);
        }
        assert_eq!(shearflow_runner::plan_warnings(&resolved), plan.warnings);
    }
}

/// General density ratio (solver.md §2.3 step 4, paper eqs. 9–10): a free sphere at rest at the
/// mid-plane of Couette flow at Re = 5 is spun up by the fluid; four times denser, it spins up
/// more slowly, to the same torque-free spin (ω_z → −½, independent of the density), and
/// both stay at the centre. A density ratio of ½ or less is refused naming the instability.
#[test]
fn a_denser_sphere_spins_up_more_slowly_to_the_same_spin() {
    let sphere = |rho: f64| {
        format!(
            "a = 0.125\nb = 0.125\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"\ndensity_ratio = {rho}"
        )
    };
    let spin = |rho: f64| {
        // dt = 0.01, a third of the auto step: the explicit coupling of a dense sphere
        // overshoots the torque-free spin at the auto step (ω_z = -0.519 at t = 0.12).
        let toml = case("model = \"newtonian\"", 5.0, 16, 1.5, &sphere(rho))
            .replace("sample_every = 0.1", "sample_every = 0.01")
            .replace("cells = 16", "cells = 16\ndt = 0.01");
        let (_, _, rows) = run_case(&toml);
        let drift = rows
            .iter()
            .map(|r| ((r[2] - 0.5).powi(2) + r[3].powi(2) + (r[4] - 0.5).powi(2)).sqrt())
            .fold(0.0, f64::max);
        assert!(drift < 1e-9, "centre drifted by {drift}");
        rows.iter().map(|r| (r[0], r[13])).collect::<Vec<_>>()
    };
    let (light, dense) = (spin(1.0), spin(4.0));
    for (l, d) in light.iter().zip(&dense).take(5) {
        println!(
            "t = {:.2}: omega_z {:.5} (rho_r 1), {:.5} (rho_r 4)",
            l.0, l.1, d.1
        );
    }
    let (l_end, d_end) = (light.last().unwrap().1, dense.last().unwrap().1);
    println!("t = 1.5: omega_z {l_end:.5} (rho_r 1), {d_end:.5} (rho_r 4)");
    // spin-up: the denser sphere lags at every early sample
    for (l, d) in light.iter().zip(&dense).skip(1).take(5) {
        assert!(d.1 > l.1 && d.1 < 0.0, "t = {}: {} vs {}", l.0, d.1, l.1);
    }
    assert!((d_end / l_end - 1.0).abs() < 0.01, "{d_end} vs {l_end}");
    assert!((l_end / -0.5 - 1.0).abs() < 0.05, "{l_end}");
    let problems = plan_of(&case("model = \"newtonian\"", 5.0, 16, 1.0, &sphere(0.5))).unwrap_err();
    assert!(
        problems
            .iter()
            .any(|p| p.pointer == "/particles/0/density_ratio" && p.message.contains("unstable")),
        "{problems:?}"
    );
}

/// The paper's spheroid (b = H/24) at `cells`, centre fixed at the mid-plane, in `fluid`.
fn paper_spheroid_plan(fluid: &str, cells: u32) -> shearflow_runner::RunPlan {
    let toml = format!(
        r#"
[flow]
re = 0.5
[fluid]
{fluid}
[numerics]
cells = {cells}
[run]
t_end = 1
[[particles]]
a = 0.16666666666666666
b = 0.041666666666666664
position = [0.5, 0.0, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "fixed-center"
"#
    );
    let case = shearflow_api::Case::from_toml_str(&toml).unwrap();
    shearflow_runner::plan(
        &case.validate().unwrap(),
        &shearflow_runner::Resources::detect(),
    )
    .unwrap()
}

const GIESEKUS: &str = "model = \"giesekus\"\nde = 2\nalpha = 0.2\neta_r = 0.091";

/// Issue 17 §2: the plan warns where a particle is too coarse for its measured orientation
/// dynamics to be qualitatively right: below 2 cells per semi-minor axis in any fluid (the
/// lattice orientations at 32 and 40 cells), and below 4 in an elastic fluid (the first swing
/// of Fig. 3 at 48 and 64 cells against 96); from 96 cells on, and from 48 cells on in a
/// Newtonian fluid, not.
#[test]
fn the_plan_warns_where_the_measured_orientation_is_qualitatively_wrong() {
    // (fluid, cells, lattice warning, Fig. 3 warning)
    for (fluid, cells, lattice, swing) in [
        (GIESEKUS, 32, true, false),
        (GIESEKUS, 40, true, false),
        (GIESEKUS, 48, false, true),
        (GIESEKUS, 64, false, true),
        (GIESEKUS, 96, false, false),
        (GIESEKUS, 128, false, false),
        ("model = \"newtonian\"", 32, true, false),
        ("model = \"newtonian\"", 48, false, false),
        ("model = \"newtonian\"", 64, false, false),
    ] {
        let plan = paper_spheroid_plan(fluid, cells);
        let warnings = plan.resolution_warnings();
        let what = format!("{fluid}, {cells} cells: {warnings:?}");
        assert_eq!(warnings.len(), usize::from(lattice || swing), "{what}");
        let described = plan.describe();
        assert_eq!(
            described.contains("lattice orientations"),
            lattice,
            "{what}"
        );
        assert_eq!(
            described.contains("first swing of the Fig. 3 cases"),
            swing,
            "{what}"
        );
        if let Some(w) = warnings.first() {
            assert!(w.starts_with("/particles/0/b:"), "{w}");
            let least = if lattice { 48 } else { 96 };
            assert!(w.contains(&format!("use at least {least} cells")), "{w}");
        }
    }
}

/// `[random_particles]` of one particle: placed by the seed (the same seed, the same place;
/// another seed, another), free, clear of the walls by d_c = h, and planned with the wall
/// contact; a particle that cannot keep d_c from the walls is refused with the reason.
#[test]
fn a_random_particle_is_placed_from_its_seed() {
    let random = |seed: u64, a: f64, b: f64| {
        case("model = \"newtonian\"", 0.5, 16, 1.0, "").replace(
            "[[particles]]",
            &format!("[random_particles]\ncount = 1\na = {a}\nb = {b}\nseed = {seed}"),
        )
    };
    let a = plan_of(&random(11, 0.125, 0.07)).unwrap();
    assert_eq!(a.scene, plan_of(&random(11, 0.125, 0.07)).unwrap().scene);
    assert_ne!(a.scene, plan_of(&random(12, 0.125, 0.07)).unwrap().scene);
    let p = a.scene.particles[0];
    assert_eq!(a.scene.particles.len(), 1);
    assert_eq!(p.motion, shearflow_solver::particles::Motion::Free);
    let shape = shearflow_solver::particles::Spheroid::new(p.a, p.b).unwrap();
    assert!(shape.wall_gaps(p.position[1], p.axis, 1.0).min() >= 1.0 / 16.0);
    assert!(a.solver.runs(Stage::Contact));
    assert!(!a.solver.runs(Stage::PairSearch), "one particle: no pairs");
    assert!(
        a.limits
            .iter()
            .any(|l| l.limit == shearflow_solver::Limit::ParticleCoupling)
    );
    // a sphere of radius 0.44 in a 2 x 1 x 2 box passes validation (2b < ly, 9 % of the
    // volume), but no centre keeps h = 1/16 from both walls
    let wide = format!("[domain]\nlx = 2.0\nlz = 2.0\n{}", random(11, 0.44, 0.44));
    let problems = plan_of(&wide).unwrap_err();
    assert!(
        problems
            .iter()
            .any(|p| p.pointer == "/random_particles" && p.message.contains("found no centre")),
        "{problems:?}"
    );
}

/// Issue 17 §2: the plan states the measured error class of its numerics, the rows of
/// docs/accuracy.md that apply, for the fluid and for the particle.
#[test]
fn the_plan_states_the_measured_error_class() {
    let plan = paper_spheroid_plan(GIESEKUS, 64);
    assert_eq!(plan.accuracy.len(), 2, "{:?}", plan.accuracy);
    assert!(
        plan.accuracy[0].contains("Giesekus start-up")
            && plan.accuracy[0].ends_with("2.81e-4 / 2.82e-3 (measured at cells = 64)"),
        "{}",
        plan.accuracy[0]
    );
    assert!(
        plan.accuracy[1].contains("Fig. 3")
            && plan.accuracy[1].ends_with("0.236 / 0.342 (measured at b/h = 2.67)"),
        "{}",
        plan.accuracy[1]
    );
    assert!(
        plan.describe()
            .contains("  accuracy: fluid alone: the Giesekus start-up")
    );
    let json = serde_json::to_value(&plan).unwrap();
    assert_eq!(
        json["accuracy"].as_array().map(Vec::len),
        Some(2),
        "the plan in provenance.json carries it"
    );

    let newtonian = paper_spheroid_plan("model = \"newtonian\"", 56);
    assert!(newtonian.accuracy[0].ends_with("between the measured rows 4.78e-4 at cells = 32 and 1.22e-4 at cells = 64 (cells = 56 is not measured)"), "{}", newtonian.accuracy[0]);
    assert!(
        newtonian.accuracy[1].contains("tumbling")
            && newtonian.accuracy[1].ends_with("-3.2 % (measured at b/h = 2.33)"),
        "{}",
        newtonian.accuracy[1]
    );

    // 96 cells in the elastic fluid is measured against 128 cells, the reference grid itself.
    let fine = paper_spheroid_plan(GIESEKUS, 96);
    assert!(
        fine.accuracy[1].ends_with("0.042 / 0.055 (measured at b/h = 4)"),
        "{}",
        fine.accuracy[1]
    );
    let paper = paper_spheroid_plan(GIESEKUS, 128);
    assert!(
        paper.accuracy[1].contains("the reference grid (128 cells"),
        "{}",
        paper.accuracy[1]
    );
}
