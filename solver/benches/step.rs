//! Kernel benchmarks (criterion). The full-step table with thread counts comes from
//! `shearflow bench`; these isolate the pieces for profiling work.

use criterion::{Criterion, criterion_group, criterion_main};
use shearflow_solver::spectral::{Operator, SpectralSolver, YBoundary};
use shearflow_solver::{Fluid, Grid, InitialFlow, Model, ModelConfig, Polymer};

fn spectral(c: &mut Criterion) {
    for n in [32usize, 64, 128] {
        let mut solver = SpectralSolver::new(n, n, n, 1.0 / n as f64);
        let mut data: Vec<f64> = (0..n * n * n).map(|i| (i % 17) as f64).collect();
        let op = Operator {
            a: 1.0,
            b: -1e-3,
            ybc: YBoundary::DirichletCell,
        };
        c.bench_function(&format!("helmholtz solve {n}^3"), |b| {
            b.iter(|| solver.solve(&mut data, op))
        });
    }
}

fn step(c: &mut Criterion) {
    let giesekus = Fluid {
        re: 0.5,
        eta_r: 0.091,
        polymer: Some(Polymer {
            de: 1.0,
            alpha: 0.2,
        }),
    };
    for (name, fluid) in [("newtonian", Fluid::newtonian(0.5)), ("giesekus", giesekus)] {
        for n in [32usize, 64] {
            let mut model = Model::new(ModelConfig {
                grid: Grid::new(n, n, n, 1.0 / n as f64),
                fluid,
                initial: InitialFlow::Couette,
                dt: 5e-4,
                conformation: Default::default(),
                formulation: Default::default(),
            })
            .unwrap();
            model.step();
            c.bench_function(&format!("step {name} {n}^3"), |b| b.iter(|| model.step()));
        }
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = spectral, step
}
criterion_main!(benches);
