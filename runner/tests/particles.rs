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
        WallContact,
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
    assert_eq!(giesekus.solver.stage_list(), Stage::ALL);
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
    let pair = |x: f64| {
        case(
            "model = \"newtonian\"",
            0.5,
            32,
            1.0,
            "a = 0.1\nb = 0.05\nposition = [0.3, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"",
        ) + &format!(
            "\n[[particles]]\na = 0.1\nb = 0.05\nposition = [{x}, 0.0, 0.5]\norientation = [1, 0, 0]\nmotion = \"free\"\n"
        )
    };
    // apart: planned, and the pair search runs before the contact
    let plan = plan_of(&pair(0.7)).unwrap();
    let stages = plan.solver.stage_list();
    let at = |s: Stage| stages.iter().position(|&x| x == s).unwrap();
    assert!(at(Stage::RigidProjection) < at(Stage::PairSearch));
    assert!(at(Stage::PairSearch) < at(Stage::Contact));
    // overlapping (tip over tip), also through the periodic image in x
    for x in [0.45, 0.3 + 1.0 - 0.15] {
        let problems = plan_of(&pair(x)).unwrap_err();
        assert!(
            problems
                .iter()
                .any(|p| p.pointer == "/particles/1" && p.message.contains("overlaps particle 0")),
            "x = {x}: {problems:?}"
        );
    }
}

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
            && plan.accuracy[1].ends_with("0.210 / 0.287 (measured at b/h = 2.67)"),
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

    // 96 cells in the elastic fluid is the reference grid itself.
    let fine = paper_spheroid_plan(GIESEKUS, 96);
    assert!(
        fine.accuracy[1].contains("the reference grid"),
        "{}",
        fine.accuracy[1]
    );
}
