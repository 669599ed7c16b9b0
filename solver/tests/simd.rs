//! The row kernels' two instruction sets (`shearflow_solver::simd`): the AVX2 copy that runs
//! where the CPU has it and the generic SSE2 copy compute the same numbers bit for bit. Its own
//! test binary, so that switching the process-wide choice touches no other test.

use shearflow_solver::particles::{Motion, ParticleSpec, WallContact};
use shearflow_solver::{
    ConformationArithmetic, Fluid, Formulation, Grid, InitialFlow, Model, ModelConfig, Polymer,
    Scene, State, simd,
};

/// A model of `n³` cells with the paper's spheroid, free and tilted, so that after a few steps
/// every velocity row has mixed signs and the upwind selects of every kernel variant run.
fn model(
    n: usize,
    polymer: Option<Polymer>,
    (conformation, formulation): (ConformationArithmetic, Formulation),
) -> Model {
    let cfg = ModelConfig {
        grid: Grid::new(n, n, n, 1.0 / n as f64),
        fluid: Fluid {
            re: 0.5,
            eta_r: if polymer.is_some() { 0.091 } else { 1.0 },
            polymer,
        },
        initial: InitialFlow::Couette,
        dt: 2e-3,
        conformation,
        formulation,
    };
    let scene = Scene {
        particles: vec![ParticleSpec {
            a: 1.0 / 6.0,
            b: 1.0 / 24.0,
            position: [0.45, 0.05, 0.55],
            axis: [0.3, 0.31, 0.9],
            motion: Motion::Free,
            density_ratio: 1.0,
        }],
        spacing: 1.0,
        contact: WallContact::default(),
        kernel: Default::default(),
    };
    Model::with_scene(cfg, &scene).expect("valid test case")
}

fn bits(a: &[f64]) -> Vec<u64> {
    a.iter().map(|x| x.to_bits()).collect()
}

/// Every field of the state, as bits, in a fixed order.
fn state_bits(s: &State) -> Vec<(String, Vec<u64>)> {
    let mut out = vec![
        ("u".to_string(), bits(&s.u)),
        ("v".to_string(), bits(&s.v)),
        ("w".to_string(), bits(&s.w)),
        ("p".to_string(), bits(&s.p)),
    ];
    if let Some(c) = &s.conf {
        out.push(("conf".to_string(), bits(c)));
    }
    if let Some(c) = &s.log_conf {
        out.push(("log_conf".to_string(), bits(c)));
    }
    if let Some(g) = &s.g_prev {
        for (n, g) in g.iter().enumerate() {
            out.push((format!("g_prev[{n}]"), bits(g)));
        }
    }
    out.push((
        "particles".to_string(),
        format!("{:?}", s.particles)
            .bytes()
            .map(u64::from)
            .collect(),
    ));
    out
}

fn run(
    enabled: bool,
    n: usize,
    (polymer, conformation): (Option<Polymer>, (ConformationArithmetic, Formulation)),
    steps: usize,
) -> Vec<(String, Vec<u64>)> {
    simd::set_enabled(enabled);
    let mut m = model(n, polymer, conformation);
    for _ in 0..steps {
        m.step();
    }
    simd::set_enabled(true);
    state_bits(m.state())
}

#[test]
fn the_vector_paths_are_bit_identical() {
    simd::set_enabled(false);
    let generic = simd::level();
    simd::set_enabled(true);
    let wide = simd::level();
    // On a CPU without AVX2 both runs take the generic path and the comparison is trivial: say so.
    eprintln!("comparing {generic:?} with {wide:?}");
    let giesekus = Some(Polymer {
        de: 1.0,
        alpha: 0.2,
    });
    let (double, single) = (ConformationArithmetic::F64, ConformationArithmetic::F32);
    let (conformation, log) = (Formulation::Conformation, Formulation::Log);
    let oldroyd_b = Some(Polymer {
        de: 1.0,
        alpha: 0.0,
    });
    let fluids = [
        ("Giesekus", giesekus, (double, conformation)),
        (
            "Giesekus in f32 arithmetic",
            giesekus,
            (single, conformation),
        ),
        ("Oldroyd-B", oldroyd_b, (double, conformation)),
        ("Newtonian", None, (double, conformation)),
        // the log form's lane-wise decomposition, update and recovery (crate::lanes)
        ("Giesekus, log form", giesekus, (double, log)),
        ("Oldroyd-B, log form", oldroyd_b, (double, log)),
    ];
    // 24 cells: rows whose length is not a multiple of the vector width (4 doubles, 8 floats)
    // leave a tail; 25 leaves an odd one.
    for (name, polymer, conformation) in fluids {
        for n in [24, 25] {
            let a = run(false, n, (polymer, conformation), 8);
            let b = run(true, n, (polymer, conformation), 8);
            for ((field, x), (_, y)) in a.iter().zip(&b) {
                let differ = x.iter().zip(y).filter(|(p, q)| p != q).count();
                assert_eq!(
                    differ, 0,
                    "{name}, {n}³: {field} differs in {differ} values between the paths"
                );
            }
        }
    }
}
