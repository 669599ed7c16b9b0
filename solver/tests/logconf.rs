//! The log-conformation formulation (`Formulation::Log`) against the closed forms and
//! references the conformation form is tested against (solver.md §7.3–7.5), against the
//! conformation form itself in a 3-D flow with a particle, and where the conformation form
//! loses positive definiteness.

use shearflow_solver::conformation::{ConfLayout, XX, XY, YY, ZZ};
use shearflow_solver::logconf::{conformation_of, update_point};
use shearflow_solver::params::steady_conformation;
use shearflow_solver::particles::{Motion, ParticleSpec, WallContact};
use shearflow_solver::{
    Fluid, Formulation, Grid, InitialFlow, Model, ModelConfig, Polymer, Scene, conformation,
};

/// A thin channel: `nxz × ny × nxz` cells of size 1/ny (the flow is one-dimensional).
fn thin(ny: usize, nxz: usize) -> Grid {
    Grid::new(nxz, ny, nxz, 1.0 / ny as f64)
}

fn run_to(model: &mut Model, t: f64) {
    let n = (t / model.config().dt).round() as u64;
    while model.state().step < n {
        model.step();
    }
}

/// Simple shear of rate 1: `L_xy = ∂u/∂y = 1`.
fn shear() -> [[f64; 3]; 3] {
    let mut l = [[0.0; 3]; 3];
    l[0][1] = 1.0;
    l
}

/// `C = B − I` after homogeneous shear from `B = I` to `t` with steps `dt`, in the log form.
fn homogeneous_log(p: &Polymer, t: f64, dt: f64) -> [f64; 6] {
    let mut psi = [0.0; 6];
    let l = shear();
    for _ in 0..(t / dt).round() as usize {
        update_point(&mut psi, &l, &[0.0; 6], dt, p);
    }
    conformation_of(&psi)
}

/// The largest deviation of `c` from the steady Giesekus shear closed form at `Wi = de`,
/// relative to the largest component of the closed form.
fn steady_error(c: &[f64; 6], alpha: f64, de: f64) -> f64 {
    let [cxx, cyy, cxy] = steady_conformation(alpha, de);
    let scale = cxx.abs().max(cyy.abs()).max(cxy.abs());
    let e = (c[XX] - cxx)
        .abs()
        .max((c[YY] - cyy).abs())
        .max((c[XY] - cxy).abs())
        .max(c[ZZ].abs());
    e / scale
}

#[test]
fn steady_homogeneous_shear_converges_to_the_giesekus_closed_form() {
    // The exact relaxation balances an explicit deformation: the steady state carries an
    // O(Δt/De) error, halved with Δt.
    let alpha = 0.2;
    for de in [1.0, 10.0, 100.0] {
        let p = Polymer { de, alpha };
        // long enough for the slowest mode, exp(−t/De) ≪ 1e-12 at least
        let t = 40.0 * de;
        let dt = 2e-3 * de.min(10.0);
        let (e1, e2) = (
            steady_error(&homogeneous_log(&p, t, dt), alpha, de),
            steady_error(&homogeneous_log(&p, t, dt / 2.0), alpha, de),
        );
        let order = (e1 / e2).log2();
        println!(
            "De = {de}: steady relative errors {e1:.3e} (dt = {dt}), {e2:.3e}, order {order:.3}"
        );
        assert!(e2 < 2e-3, "De = {de}: error {e2:e}");
        assert!((0.9..=1.1).contains(&order), "De = {de}: order {order}");
    }
}

/// solver.md §7.4: homogeneous start-up of shear, Giesekus α = 0.2: (De, t, B_xx, B_xy, B_yy).
const HOMOGENEOUS: [(f64, f64, f64, f64, f64); 6] = [
    (1.0, 1.0, 1.48486414, 0.61108585, 0.97515238),
    (1.0, 2.0, 1.94072504, 0.75611293, 0.92531091),
    (1.0, 5.0, 2.12370766, 0.74125403, 0.88792293),
    (3.0, 2.0, 3.23849513, 1.31104306, 0.91670087),
    (3.0, 5.0, 5.14207991, 1.34074358, 0.71205311),
    (4.0, 5.0, 6.44560757, 1.55928591, 0.68088500),
];

#[test]
fn homogeneous_startup_converges_at_first_order() {
    for (de, t, bxx, bxy, byy) in HOMOGENEOUS {
        let p = Polymer { de, alpha: 0.2 };
        let err = |dt: f64| {
            let c = homogeneous_log(&p, t, dt);
            (c[XX] + 1.0 - bxx)
                .abs()
                .max((c[XY] - bxy).abs())
                .max((c[YY] + 1.0 - byy).abs())
        };
        let (e1, e2, e3) = (err(2e-3), err(1e-3), err(5e-4));
        let (o1, o2) = ((e1 / e2).log2(), (e2 / e3).log2());
        println!("De = {de}, t = {t}: errors {e1:.2e} {e2:.2e} {e3:.2e}, orders {o1:.3} {o2:.3}");
        assert!(e3 < 2e-3, "error {e3:e}");
        assert!(
            (0.9..=1.1).contains(&o1) && (0.9..=1.1).contains(&o2),
            "orders {o1} {o2}"
        );
    }
}

/// Mean of u over the x-z plane of cell row j.
fn row_mean(grid: &Grid, f: &[f64], j: usize) -> f64 {
    let p = grid.plane();
    f[j * p..(j + 1) * p].iter().sum::<f64>() / p as f64
}

/// Value at y (linear interpolation between the cell centres around it).
fn at_y(grid: &Grid, f: impl Fn(usize) -> f64, y: f64) -> f64 {
    let s = (y + 0.5) / grid.h - 0.5;
    let j = s.floor() as usize;
    let w = s - j as f64;
    (1.0 - w) * f(j) + w * f(j + 1)
}

/// Mean of conformation component `c` over the x-z plane of cell row j.
fn conf_row_mean(grid: &Grid, s: &shearflow_solver::State, c: usize, j: usize) -> f64 {
    let conf = s.conf.as_ref().expect("a viscoelastic model");
    let layout = ConfLayout::of(grid);
    conf[layout.component_plane(c, j)].iter().sum::<f64>() / grid.plane() as f64
}

/// solver.md §7.3 (Giesekus start-up, De = 1, α = 0.2, 1-D reference with error ≲ 1e-5):
/// t, u(0.25), u(0.375), B_xy(0.25), B_xx(0.25).
const GIESEKUS_STARTUP: [(f64, f64, f64, f64, f64); 5] = [
    (0.10, 0.152676, 0.337381, 0.061451, 1.003833),
    (0.25, 0.334761, 0.442555, 0.218439, 1.050424),
    (0.50, 0.266677, 0.386650, 0.391188, 1.173795),
    (1.00, 0.252019, 0.376391, 0.610948, 1.484339),
    (2.00, 0.250037, 0.375010, 0.756033, 1.940334),
];

#[test]
fn giesekus_startup_follows_the_one_dimensional_reference() {
    let grid = thin(64, 4);
    let mut m = Model::new(ModelConfig {
        grid,
        fluid: Fluid {
            re: 0.5,
            eta_r: 0.091,
            polymer: Some(Polymer {
                de: 1.0,
                alpha: 0.2,
            }),
        },
        initial: InitialFlow::Rest,
        dt: 1e-4,
        conformation: Default::default(),
        formulation: Formulation::Log,
    })
    .unwrap();
    let mut worst: f64 = 0.0;
    for (t, u25, u375, bxy25, bxx25) in GIESEKUS_STARTUP {
        run_to(&mut m, t);
        let s = m.state();
        let u = |j| row_mean(&grid, &s.u, j);
        let comp = |c: usize| move |j| conf_row_mean(&grid, s, c, j);
        let e = [
            (at_y(&grid, u, 0.25) - u25).abs(),
            (at_y(&grid, u, 0.375) - u375).abs(),
            (at_y(&grid, comp(XY), 0.25) - bxy25).abs(),
            (at_y(&grid, comp(XX), 0.25) + 1.0 - bxx25).abs(),
        ];
        println!(
            "t = {t}: errors u(0.25) {:.2e}, u(0.375) {:.2e}, B_xy(0.25) {:.2e}, B_xx(0.25) {:.2e}",
            e[0], e[1], e[2], e[3]
        );
        worst = e.iter().fold(worst, |a, &b| a.max(b));
    }
    assert!(worst < 1e-3, "largest error {worst:e}");
    assert!(m.sample().min_eig_b > 0.0);
}

/// A `n³` box with the paper's spheroid, free and tilted, in a Giesekus fluid.
fn particle_model(n: usize, de: f64, alpha: f64, dt: f64, formulation: Formulation) -> Model {
    let cfg = ModelConfig {
        grid: Grid::new(n, n, n, 1.0 / n as f64),
        fluid: Fluid {
            re: 0.5,
            eta_r: 0.091,
            polymer: Some(Polymer { de, alpha }),
        },
        initial: InitialFlow::Couette,
        dt,
        conformation: Default::default(),
        formulation,
    };
    let scene = Scene {
        particles: vec![ParticleSpec {
            a: 0.25,
            b: 0.0625,
            position: [0.5, 0.05, 0.5],
            axis: [0.6, 0.5, 0.62],
            motion: Motion::Free,
            density_ratio: 1.0,
        }],
        spacing: 1.0,
        contact: WallContact::default(),
        kernel: Default::default(),
    };
    Model::with_scene(cfg, &scene).expect("valid test case")
}

/// Largest `|a − b|` over the cell values of two conformation fields, and the largest `|a|`.
fn field_difference(grid: &Grid, a: &[f64], b: &[f64]) -> (f64, f64) {
    let layout = ConfLayout::of(grid);
    let (mut diff, mut size): (f64, f64) = (0.0, 0.0);
    for range in layout.component_planes() {
        for (x, y) in a[range.clone()].iter().zip(&b[range]) {
            diff = diff.max((x - y).abs());
            size = size.max(x.abs());
        }
    }
    (diff, size)
}

#[test]
fn the_log_form_gives_the_conformation_forms_answer_around_a_particle_at_de_1() {
    // 16³ cells, the spheroid free in a Giesekus fluid, to t = 0.5: the two formulations
    // differ by their discretisation errors, which shrink with the step (both are first
    // order in time; the transport of Ψ and of C differ at the MUSCL scheme's order in space).
    let t = 0.5;
    let mut diffs = Vec::new();
    for dt in [4e-3, 2e-3] {
        let mut conf = particle_model(16, 1.0, 0.2, dt, Formulation::Conformation);
        let mut log = particle_model(16, 1.0, 0.2, dt, Formulation::Log);
        run_to(&mut conf, t);
        run_to(&mut log, t);
        let grid = *conf.grid();
        let (c, l) = (conf.state(), log.state());
        let (dc, size) =
            field_difference(&grid, c.conf.as_ref().unwrap(), l.conf.as_ref().unwrap());
        let (pc, pl) = (&conf.particle_samples()[0], &log.particle_samples()[0]);
        let axis = (0..3)
            .map(|n| (pc.axis[n] - pl.axis[n]).abs())
            .fold(0.0, f64::max);
        let omega = (0..3)
            .map(|n| (pc.omega[n] - pl.omega[n]).abs())
            .fold(0.0, f64::max);
        let (sc, sl) = (conf.sample(), log.sample());
        let stress = (sc.wall_shear_stress - sl.wall_shear_stress).abs();
        println!(
            "dt = {dt}: max |C_log - C_conf| = {dc:.3e} (max |C| {size:.3}), axis {axis:.2e}, omega {omega:.2e}, wall stress {stress:.2e} ({:.5} vs {:.5}), min eig B {:.4} vs {:.4}",
            sc.wall_shear_stress, sl.wall_shear_stress, sc.min_eig_b, sl.min_eig_b
        );
        assert!(sl.min_eig_b > 0.0);
        diffs.push((dc / size, axis, omega, stress));
    }
    let (dc, axis, omega, stress) = diffs[1];
    assert!(dc < 0.05, "relative field difference {dc:e}");
    assert!(
        axis < 1e-3 && omega < 1e-2,
        "axis {axis:e}, omega {omega:e}"
    );
    assert!(stress < 1e-3, "wall stress difference {stress:e}");
}

#[test]
fn a_nearly_singular_b_under_rotation_stays_positive_definite_only_in_the_log_form() {
    // B = diag(1e4, 1e-6, 1): the anisotropy strong extension at high Wi builds up, then one
    // step of a rotation of rate 1. The conformation form's explicit stretching turns B by
    // Δt(WB − BW), whose off-diagonal Δt(Λ − ε) exceeds √(Λε) for Δt > 1e-5: B loses
    // positive definiteness in one step. The log form rotates Ψ = log B, and B = exp Ψ is
    // positive definite whatever Ψ.
    let p = Polymer {
        de: 100.0,
        alpha: 0.0,
    };
    let mut l = [[0.0; 3]; 3];
    l[0][1] = 1.0;
    l[1][0] = -1.0;
    let dt = 1e-3;
    let (big, small) = (1e4_f64, 1e-6_f64);
    let mut c = [big - 1.0, small - 1.0, 0.0, 0.0, 0.0, 0.0];
    conformation::update_point(&mut c, &l, &[0.0; 6], dt, &p);
    let lmin_c = shearflow_solver::diagnostics::min_eigenvalue(
        1.0 + c[XX],
        1.0 + c[YY],
        1.0 + c[ZZ],
        c[XY],
        c[conformation::XZ],
        c[conformation::YZ],
    );
    let mut psi = [big.ln(), small.ln(), 0.0, 0.0, 0.0, 0.0];
    update_point(&mut psi, &l, &[0.0; 6], dt, &p);
    let eig = shearflow_solver::eigen::sym_eigen(&psi);
    let lmin_log = eig
        .values
        .iter()
        .fold(f64::INFINITY, |m, &s| m.min(s))
        .exp();
    // the rotation keeps the eigenvalues; the relaxation over Δt/De = 1e-5 takes the small
    // one from 1e-6 to 1 + (1e-6 − 1) exp(−Δt/De) ≈ 1.1e-5, exactly
    let exact = 1.0 + (small - 1.0) * (-dt / p.de).exp();
    println!(
        "min eig B after one step: conformation form {lmin_c:.3e}, log form {lmin_log:.6e}, exact {exact:.6e}"
    );
    assert!(lmin_c < 0.0, "{lmin_c}");
    assert!(
        (lmin_log / exact - 1.0).abs() < 1e-3,
        "{lmin_log} vs {exact}"
    );
}

#[test]
fn a_resumed_log_model_steps_bit_identically_on_any_thread_count() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut a = particle_model(12, 1.0, 0.2, 2e-3, Formulation::Log);
            for _ in 0..5 {
                a.step();
            }
            let mut bytes = Vec::new();
            a.encode_state(&mut bytes).unwrap();
            let cfg = *a.config();
            let scene = Scene {
                particles: a
                    .particle_samples()
                    .iter()
                    .map(|_| ParticleSpec {
                        a: 0.25,
                        b: 0.0625,
                        position: [0.5, 0.05, 0.5],
                        axis: [0.6, 0.5, 0.62],
                        motion: Motion::Free,
                        density_ratio: 1.0,
                    })
                    .collect(),
                spacing: 1.0,
                contact: WallContact::default(),
                kernel: Default::default(),
            };
            let mut b = Model::restore(cfg, &scene, &bytes).unwrap();
            assert_eq!(
                b.state(),
                a.state(),
                "the restored state, C recovered from Ψ"
            );
            for _ in 0..5 {
                a.step();
                b.step();
            }
            assert_eq!(a.state(), b.state());
            // the conformation form refuses the log form's state
            let other = ModelConfig {
                formulation: Formulation::Conformation,
                ..cfg
            };
            assert!(Model::restore(other, &scene, &bytes).is_err());
            let mut out = Vec::new();
            a.encode_state(&mut out).unwrap();
            out
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn the_log_plan_names_its_field_and_refuses_f32() {
    let mut m = particle_model(16, 1.0, 0.2, 2e-3, Formulation::Log);
    m.step();
    let plan = m.plan();
    assert_eq!(
        plan,
        m.config()
            .plan_scene(&Scene {
                particles: vec![ParticleSpec {
                    a: 0.25,
                    b: 0.0625,
                    position: [0.5, 0.05, 0.5],
                    axis: [0.6, 0.5, 0.62],
                    motion: Motion::Free,
                    density_ratio: 1.0,
                }],
                spacing: 1.0,
                contact: WallContact::default(),
                kernel: Default::default(),
            })
            .unwrap()
    );
    assert!(plan.fields.iter().any(|f| f.name.contains("Psi = log B")));
    let conformation_plan = particle_model(16, 1.0, 0.2, 2e-3, Formulation::Conformation).plan();
    let layout = ConfLayout::of(m.grid());
    assert_eq!(
        plan.field_bytes,
        conformation_plan.field_bytes + 8 * layout.field_len()
    );
    let cfg = ModelConfig {
        conformation: shearflow_solver::ConformationArithmetic::F32,
        ..*m.config()
    };
    let err = cfg.check().unwrap_err();
    assert!(
        err.problems
            .iter()
            .any(|p| p.contains("f64 arithmetic only")),
        "{err:?}"
    );
}
