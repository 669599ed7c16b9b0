//! The FFT + tridiagonal solver: inverse of the discrete operator to round-off, second-order
//! convergence to manufactured solutions, moving-wall rows and the singular mean mode.

use shearflow_solver::spectral::{Operator, SpectralSolver, YBoundary, apply_operator};
use std::f64::consts::PI;

/// Deterministic pseudo-random numbers in [-1, 1) (xorshift).
fn noise(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        })
        .collect()
}

fn max_abs(a: &[f64]) -> f64 {
    a.iter().fold(0.0, |m, x| m.max(x.abs()))
}

#[test]
fn inverts_the_discrete_operator_to_round_off() {
    let (nx, ny, nz, h) = (12, 10, 8, 0.1);
    let mut solver = SpectralSolver::new(nx, ny, nz, h);
    let cases = [
        (YBoundary::DirichletCell, 1.0, -3e-3, ny),
        (YBoundary::DirichletCell, 1.0, -0.7, ny),
        (YBoundary::DirichletFace, 1.0, -3e-3, ny - 1),
        (YBoundary::Neumann, 1.0, -0.02, ny),
        (YBoundary::Neumann, 0.0, 1.0, ny),
        (YBoundary::DirichletCell, 0.0, 1.0, ny),
    ];
    for (n, (ybc, a, b, planes)) in cases.into_iter().enumerate() {
        let op = Operator { a, b, ybc };
        let len = nx * planes * nz;
        let mut rhs = noise(len, n as u64 + 1);
        if a == 0.0 && ybc == YBoundary::Neumann {
            // compatible right-hand side: zero mean
            let mean = rhs.iter().sum::<f64>() / len as f64;
            rhs.iter_mut().for_each(|r| *r -= mean);
        }
        let mut x = rhs.clone();
        solver.solve(&mut x, op);
        let mut back = vec![0.0; len];
        apply_operator((nx, planes, nz), h, op, &x, &mut back);
        let scale = max_abs(&rhs);
        let err = back
            .iter()
            .zip(&rhs)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(
            err < 1e-12 * scale.max(1.0),
            "{ybc:?} a={a} b={b}: residual {err:e}"
        );
    }
}

#[test]
fn singular_poisson_mode_returns_the_zero_mean_solution() {
    let (nx, ny, nz, h) = (8, 8, 8, 0.125);
    let mut solver = SpectralSolver::new(nx, ny, nz, h);
    let op = Operator {
        a: 0.0,
        b: 1.0,
        ybc: YBoundary::Neumann,
    };
    let exact: Vec<f64> = noise(nx * ny * nz, 42);
    let mean = exact.iter().sum::<f64>() / exact.len() as f64;
    let exact: Vec<f64> = exact.iter().map(|x| x - mean).collect();
    let mut rhs = vec![0.0; exact.len()];
    apply_operator((nx, ny, nz), h, op, &exact, &mut rhs);
    let mut x = rhs.clone();
    solver.solve(&mut x, op);
    let err = x
        .iter()
        .zip(&exact)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max);
    assert!(err < 1e-12, "error {err:e}");
    let m = x.iter().sum::<f64>() / x.len() as f64;
    assert!(m.abs() < 1e-14, "mean {m:e}");
}

#[test]
fn moving_wall_rows_reproduce_the_linear_couette_profile() {
    // (I − β∇²)u = u with u = y: the wall terms 2U_w β/h² on the boundary rows carry the wall
    // speeds ±½; the linear profile is an exact discrete solution.
    let (nx, ny, nz) = (4, 16, 4);
    let h = 1.0 / ny as f64;
    let beta = 0.37;
    let mut solver = SpectralSolver::new(nx, ny, nz, h);
    let y = |j: usize| -0.5 + (j as f64 + 0.5) * h;
    let mut rhs = vec![0.0; nx * ny * nz];
    for j in 0..ny {
        let mut r = y(j);
        if j == 0 {
            r += beta * 2.0 * (-0.5) / (h * h);
        }
        if j == ny - 1 {
            r += beta * 2.0 * 0.5 / (h * h);
        }
        rhs[j * nx * nz..(j + 1) * nx * nz].fill(r);
    }
    solver.solve(
        &mut rhs,
        Operator {
            a: 1.0,
            b: -beta,
            ybc: YBoundary::DirichletCell,
        },
    );
    for j in 0..ny {
        for v in &rhs[j * nx * nz..(j + 1) * nx * nz] {
            assert!((v - y(j)).abs() < 1e-13, "row {j}: {v} vs {}", y(j));
        }
    }
}

/// Max error of the discrete solution of `(a + b∇²)x = f` against a manufactured `x` on an
/// `n³` grid of the unit box.
fn mms_error(n: usize, ybc: YBoundary, a: f64, b: f64) -> f64 {
    let h = 1.0 / n as f64;
    let planes = if ybc == YBoundary::DirichletFace {
        n - 1
    } else {
        n
    };
    let y_of = |j: usize| match ybc {
        YBoundary::DirichletFace => -0.5 + (j + 1) as f64 * h,
        _ => -0.5 + (j as f64 + 0.5) * h,
    };
    // cos(πy) vanishes on the walls (Dirichlet); sin(πy) has zero slope there (Neumann).
    let fy = |y: f64| match ybc {
        YBoundary::Neumann => (PI * y).sin(),
        _ => (PI * y).cos(),
    };
    let exact = |i: usize, j: usize, k: usize| {
        let x = (i as f64 + 0.5) * h;
        let z = k as f64 * h;
        (2.0 * PI * x).sin() * (2.0 * PI * z).cos() * fy(y_of(j))
    };
    let lap_factor = -(4.0 * PI * PI + 4.0 * PI * PI + PI * PI);
    let mut data = vec![0.0; n * planes * n];
    for j in 0..planes {
        for k in 0..n {
            for i in 0..n {
                data[(j * n + k) * n + i] = (a + b * lap_factor) * exact(i, j, k);
            }
        }
    }
    let mut solver = SpectralSolver::new(n, n, n, h);
    solver.solve(&mut data, Operator { a, b, ybc });
    let mut err: f64 = 0.0;
    for j in 0..planes {
        for k in 0..n {
            for i in 0..n {
                err = err.max((data[(j * n + k) * n + i] - exact(i, j, k)).abs());
            }
        }
    }
    err
}

#[test]
fn manufactured_solutions_converge_at_second_order() {
    for (ybc, a, b) in [
        (YBoundary::Neumann, 0.0, 1.0),
        (YBoundary::DirichletCell, 1.0, -0.05),
        (YBoundary::DirichletFace, 1.0, -0.05),
    ] {
        let errs: Vec<f64> = [16, 32, 64]
            .iter()
            .map(|&n| mms_error(n, ybc, a, b))
            .collect();
        for w in errs.windows(2) {
            let order = (w[0] / w[1]).log2();
            println!("{ybc:?}: errors {errs:?}, order {order:.3}");
            assert!(
                (1.8..=2.2).contains(&order),
                "{ybc:?}: order {order} ({errs:?})"
            );
        }
    }
}
