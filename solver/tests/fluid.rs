//! The fluid core against exact solutions (solver.md §7.1, 7.2, 7.4, 7.5).

use shearflow_solver::conformation::{XX, XY, YY, update_point};
use shearflow_solver::params::steady_conformation;
use shearflow_solver::{Fluid, Grid, InitialFlow, Model, ModelConfig, Polymer, Stage};
use std::f64::consts::PI;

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

fn newtonian_series(y: f64, t: f64, re: f64) -> f64 {
    let mut u = y;
    for n in 1..2000 {
        let n = n as f64;
        let k = 2.0 * n * PI;
        u += (-1f64).powf(n) / (n * PI) * (k * y).sin() * (-(k * k) * t / re).exp();
    }
    u
}

#[test]
fn series_solution_is_the_reference_table() {
    // solver.md §7.1 values, to make sure the test compares against the right formula
    assert!((newtonian_series(0.25, 0.01, 0.5) - 0.10556136).abs() < 1e-8);
    assert!((newtonian_series(0.375, 0.05, 0.5) - 0.37065678).abs() < 1e-8);
}

#[test]
fn newtonian_startup_converges_at_second_order_in_space() {
    let re = 0.5;
    let t = 0.05;
    let mut errs = Vec::new();
    for ny in [16, 32, 64] {
        let grid = thin(ny, 4);
        let mut m = Model::new(ModelConfig {
            grid,
            fluid: Fluid::newtonian(re),
            initial: InitialFlow::Rest,
            dt: 1e-5,
            conformation: Default::default(),
            formulation: Default::default(),
        })
        .unwrap();
        run_to(&mut m, t);
        let u = &m.state().u;
        let err = (0..ny)
            .map(|j| (row_mean(&grid, u, j) - newtonian_series(grid.yc(j), t, re)).abs())
            .fold(0.0, f64::max);
        errs.push(err);
    }
    println!("Newtonian start-up, t = {t}: max errors for ny = 16, 32, 64: {errs:?}");
    for w in errs.windows(2) {
        let order = (w[0] / w[1]).log2();
        println!("order {order:.3}");
        assert!(
            (1.8..=2.2).contains(&order),
            "order {order}, errors {errs:?}"
        );
    }
    assert!(errs[2] < 1e-4);
}

#[test]
fn projection_leaves_a_discretely_divergence_free_velocity() {
    let grid = Grid::new(8, 12, 6, 1.0 / 12.0);
    let mut m = Model::new(ModelConfig {
        grid,
        fluid: Fluid::newtonian(5.0),
        initial: InitialFlow::Couette,
        dt: 1e-3,
        conformation: Default::default(),
        formulation: Default::default(),
    })
    .unwrap();
    // perturb every component with a non-solenoidal field
    let s = m.state_mut();
    for (n, x) in s.u.iter_mut().enumerate() {
        *x += 0.1 * ((n * 7919 % 113) as f64 / 113.0 - 0.5);
    }
    let plane = grid.plane();
    let nv = s.v.len();
    for (n, x) in s.v.iter_mut().enumerate() {
        if n >= plane && n < nv - plane {
            *x += 0.1 * ((n * 104729 % 97) as f64 / 97.0 - 0.5);
        }
    }
    for (n, x) in s.w.iter_mut().enumerate() {
        *x += 0.1 * ((n * 1299709 % 89) as f64 / 89.0 - 0.5);
    }
    assert!(m.sample().max_divergence > 1.0);
    m.step();
    let div = m.sample().max_divergence;
    assert!(div < 1e-12, "max |div u| = {div:e}");
}

/// solver.md §7.2 (Oldroyd-B, De = 1, Re = 0.5, η_r = 0.091): t, u(0.25), B_xy(0.25), u(0.375).
const OLDROYD_B: [(f64, f64, f64, f64); 6] = [
    (0.05, 0.04419907, 0.01168961, 0.21884899),
    (0.10, 0.15268390, 0.06145390, 0.33741514),
    (0.25, 0.33499329, 0.21867808, 0.44282080),
    (0.50, 0.26697666, 0.39362141, 0.38688787),
    (1.00, 0.25225927, 0.63212064, 0.37659756),
    (2.00, 0.25008623, 0.86466472, 0.37506098),
];

/// The start-up from rest of solver.md §7.2–7.3: De = 1, Re = 0.5, η_r = 0.091, 64 cells,
/// Δt = 1e-4, with mobility `alpha` (0: Oldroyd-B).
fn viscoelastic_startup(alpha: f64) -> (Grid, Model) {
    let grid = thin(64, 4);
    let model = Model::new(ModelConfig {
        grid,
        fluid: Fluid {
            re: 0.5,
            eta_r: 0.091,
            polymer: Some(Polymer { de: 1.0, alpha }),
        },
        initial: InitialFlow::Rest,
        dt: 1e-4,
        conformation: Default::default(),
        formulation: Default::default(),
    })
    .unwrap();
    (grid, model)
}

/// Mean of conformation component `c` over the x-z plane of cell row j.
fn conf_row_mean(grid: &Grid, s: &shearflow_solver::State, c: usize, j: usize) -> f64 {
    let plane = grid.plane();
    let conf = s.conf.as_ref().expect("a viscoelastic model");
    let layout = shearflow_solver::conformation::ConfLayout::of(grid);
    conf[layout.component_plane(c, j)].iter().sum::<f64>() / plane as f64
}

#[test]
fn oldroyd_b_startup_follows_the_modal_solution_through_the_overshoot() {
    let (grid, mut m) = viscoelastic_startup(0.0);
    let mut worst: f64 = 0.0;
    for (t, u25, bxy25, u375) in OLDROYD_B {
        run_to(&mut m, t);
        let s = m.state();
        let u = |j| row_mean(&grid, &s.u, j);
        let cxy = |j| conf_row_mean(&grid, s, XY, j);
        let e = [
            (at_y(&grid, u, 0.25) - u25).abs(),
            (at_y(&grid, cxy, 0.25) - bxy25).abs(),
            (at_y(&grid, u, 0.375) - u375).abs(),
        ];
        println!(
            "t = {t}: errors u(0.25) {:.2e}, B_xy(0.25) {:.2e}, u(0.375) {:.2e}",
            e[0], e[1], e[2]
        );
        worst = worst.max(e[0]).max(e[1]).max(e[2]);
    }
    assert!(worst < 1e-3, "largest error {worst:e}");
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
    let (grid, mut m) = viscoelastic_startup(0.2);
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

fn homogeneous(de: f64, t: f64, dt: f64) -> [f64; 6] {
    let mut l = [[0.0; 3]; 3];
    l[0][1] = 1.0;
    let p = Polymer { de, alpha: 0.2 };
    let mut c = [0.0; 6];
    let n = (t / dt).round() as usize;
    for _ in 0..n {
        update_point(&mut c, &l, &[0.0; 6], dt, &p);
    }
    c
}

#[test]
fn constitutive_kernel_matches_homogeneous_startup_at_first_order() {
    for (de, t, bxx, bxy, byy) in HOMOGENEOUS {
        let err = |dt: f64| {
            let c = homogeneous(de, t, dt);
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
    // Oldroyd-B exact at De = 1, t = 1 (α = 0 skips the quadratic term)
    let mut l = [[0.0; 3]; 3];
    l[0][1] = 1.0;
    let mut c = [0.0; 6];
    let p = Polymer {
        de: 1.0,
        alpha: 0.0,
    };
    for _ in 0..10000 {
        update_point(&mut c, &l, &[0.0; 6], 1e-4, &p);
    }
    assert!((c[XY] - 0.63212056).abs() < 1e-4);
    assert!((c[XX] + 1.0 - 1.52848224).abs() < 1e-4);
}

#[test]
fn giesekus_couette_reaches_the_steady_viscometric_functions() {
    for (de, t_end) in [(0.1, 4.0), (1.0, 40.0), (4.0, 120.0)] {
        let grid = thin(16, 4);
        let fluid = Fluid {
            re: 0.5,
            eta_r: 0.091,
            polymer: Some(Polymer { de, alpha: 0.2 }),
        };
        let dt = shearflow_solver::auto_dt(&grid, &fluid).dt_max;
        let mut m = Model::new(ModelConfig {
            grid,
            fluid,
            initial: InitialFlow::Rest,
            dt,
            conformation: Default::default(),
            formulation: Default::default(),
        })
        .unwrap();
        run_to(&mut m, t_end);
        let s = m.sample();
        let [cxx, cyy, cxy] = steady_conformation(0.2, de);
        let sigma = 0.091 + 0.909 * cxy / de;
        let n1 = 0.909 * (cxx - cyy) / de;
        let (es, en) = (
            (s.wall_shear_stress - sigma).abs() / sigma,
            (s.n1 - n1).abs() / n1,
        );
        println!(
            "De = {de}: wall shear stress {:.6} vs {sigma:.6} ({:.2e}), N1 {:.6} vs {n1:.6} ({:.2e}), dt {dt:.2e}",
            s.wall_shear_stress, es, s.n1, en
        );
        assert!(es < 5e-3 && en < 5e-3);
        assert!(s.min_eig_b > 0.0);
    }
}

#[test]
fn plans_allocate_only_what_the_fluid_needs() {
    let grid = Grid::new(8, 8, 8, 0.125);
    let n = grid.cells();
    let extra_v = 4 * grid.plane(); // v, G_v (twice) and rhs_v carry one more plane
    let fluids = [
        ("newtonian", Fluid::newtonian(0.5), 14),
        (
            "oldroyd-b",
            Fluid {
                re: 0.5,
                eta_r: 0.091,
                polymer: Some(Polymer {
                    de: 1.0,
                    alpha: 0.0,
                }),
            },
            26,
        ),
        (
            "giesekus",
            Fluid {
                re: 0.5,
                eta_r: 0.091,
                polymer: Some(Polymer {
                    de: 1.0,
                    alpha: 0.2,
                }),
            },
            26,
        ),
    ];
    for (name, fluid, fields) in fluids {
        let cfg = ModelConfig {
            grid,
            fluid,
            initial: InitialFlow::Couette,
            dt: 1e-3,
            conformation: Default::default(),
            formulation: Default::default(),
        };
        let mut model = Model::new(cfg).unwrap();
        model.step(); // allocates G previous
        let plan = model.plan();
        assert_eq!(
            plan,
            cfg.plan(),
            "{name}: the estimate is what gets allocated"
        );
        assert_eq!(plan.model, name);
        assert_eq!(plan.field_bytes, (fields * n + extra_v) * 8, "{name}");
        let mut stages = vec![
            Stage::Explicit,
            Stage::Helmholtz,
            Stage::Pressure,
            Stage::Projection,
        ];
        if name != "newtonian" {
            stages.push(Stage::Conformation);
        }
        assert_eq!(plan.stage_list(), stages, "{name}");
        let has_conf = model.state().conf.is_some();
        assert_eq!(has_conf, name != "newtonian");
    }
}
