//! Property: any case built from valid ranges validates, and its canonical JSON is a fixed
//! point of reading and writing (as is the TOML form and the resolved case's JSON).

use proptest::prelude::*;
use shearflow_api::{
    Case, Domain, Fidelity, Flow, Fluid, FluidModel, Initial, InitialFlow, MAX_STEPS, Motion,
    Numerics, Particle, RandomParticles, ResolvedCase, Run, TimeStep, TransferKernel,
};

/// A domain whose lx and lz are whole multiples of h = ly / cells, with lx, lz >= 0.4 ly.
fn domain_and_cells() -> impl Strategy<Value = (Domain, u32)> {
    (0.5_f64..2.0, 4_u32..=96)
        .prop_flat_map(|(ly, cells)| {
            let lowest = (cells / 2).max(2);
            (
                Just(ly),
                Just(cells),
                lowest..=2 * cells,
                lowest..=2 * cells,
            )
        })
        .prop_map(|(ly, cells, kx, kz)| {
            let h = ly / f64::from(cells);
            let domain = Domain {
                lx: f64::from(kx) * h,
                ly,
                lz: f64::from(kz) * h,
            };
            (domain, cells)
        })
}

fn fluid() -> impl Strategy<Value = Fluid> {
    prop_oneof![
        (
            prop::option::of(Just(0.0)),
            prop::option::of(0.01_f64..=1.0)
        )
            .prop_map(|(de, eta_r)| Fluid {
                model: FluidModel::Newtonian,
                de,
                alpha: None,
                eta_r,
                formulation: None,
            }),
        (
            0.0_f64..=1000.0,
            prop::option::of(Just(0.0)),
            0.001_f64..=1.0
        )
            .prop_map(|(de, alpha, eta_r)| Fluid {
                model: FluidModel::OldroydB,
                de: Some(de),
                alpha,
                eta_r: Some(eta_r),
                formulation: None,
            }),
        (0.0_f64..=1000.0, 0.001_f64..=0.5, 0.001_f64..=1.0).prop_map(|(de, alpha, eta_r)| {
            Fluid {
                model: FluidModel::Giesekus,
                de: Some(de),
                alpha: Some(alpha),
                eta_r: Some(eta_r),
                formulation: None,
            }
        }),
    ]
}

fn numerics(cells: u32) -> impl Strategy<Value = Numerics> {
    let fidelity = prop::option::of(prop_oneof![
        Just(Fidelity::Draft),
        Just(Fidelity::Standard),
        Just(Fidelity::Paper),
    ]);
    let dt = prop::option::of(prop_oneof![
        Just(TimeStep::Auto),
        (1e-6_f64..1.0).prop_map(TimeStep::Fixed),
    ]);
    let spacing = prop::option::of(0.26_f64..=2.0);
    let kernel = prop::option::of(prop_oneof![
        Just(TransferKernel::Trilinear),
        Just(TransferKernel::Roma3),
        Just(TransferKernel::Peskin4),
    ]);
    (fidelity, dt, spacing, kernel).prop_map(
        move |(fidelity, dt, lagrangian_spacing, transfer_kernel)| Numerics {
            fidelity,
            cells: Some(cells),
            dt,
            lagrangian_spacing,
            transfer_kernel,
            conformation_arithmetic: None,
        },
    )
}

/// `t_end`, and `sample_every` and `checkpoint_every` as fractions of it (within the sample and
/// checkpoint limits: at most 1000 samples, 10 000 checkpoints).
fn run() -> impl Strategy<Value = (f64, Option<f64>, Option<f64>)> {
    (
        0.01_f64..=1e7,
        prop::option::of(0.001_f64..=1.0),
        prop::option::of(1.0001e-4_f64..=10.0),
    )
}

/// The run of a case with a step `dt`: `t_end` shortened to the step limit with a fixed `dt`.
fn run_for(
    numerics: &Numerics,
    (t_end, sample, checkpoint): (f64, Option<f64>, Option<f64>),
) -> Run {
    let preset = numerics.fidelity.map(Fidelity::dt);
    let t_end = match numerics.dt.or(preset) {
        Some(TimeStep::Fixed(dt)) => t_end.min(dt * 0.999 * MAX_STEPS as f64),
        _ => t_end,
    };
    Run {
        t_end,
        // fraction <= 1, so fraction * t_end <= t_end exactly.
        sample_every: sample.map(|f| f * t_end),
        checkpoint_every: checkpoint.map(|f| f * t_end),
    }
}

fn motion() -> impl Strategy<Value = Motion> {
    prop_oneof![
        Just(Motion::Free),
        Just(Motion::FixedCenter),
        Just(Motion::Fixed)
    ]
}

/// A particle well inside the walls, no longer than 0.36 ly (< lx, lz).
fn particle(domain: Domain) -> impl Strategy<Value = Particle> {
    let Domain { lx, ly, lz } = domain;
    let direction = prop_oneof![-1.0_f64..=1.0, Just(0.0)];
    (
        0.02_f64..=0.06,
        1.0_f64..=3.0,
        0.0..1.0_f64,
        -1.0_f64..=1.0,
        0.0..1.0_f64,
        [direction.clone(), direction.clone(), direction],
        motion(),
    )
        .prop_filter("orientation must not be zero", |(_, _, _, _, _, p, _)| {
            p.iter().any(|&x| x != 0.0)
        })
        .prop_map(move |(b, aspect, fx, fy, fz, orientation, motion)| {
            let b = b * ly;
            let a = (aspect * b).max(b);
            // |y| + a stays below ly/2 - 0.01 ly: no wall is touched in any orientation.
            let y_max = ly / 2.0 - a - 0.01 * ly;
            Particle {
                a,
                b,
                position: [fx * lx, fy * y_max, fz * lz],
                orientation,
                motion,
                density_ratio: None,
            }
        })
}

/// Most explicit particles of a generated case (so that their volume fraction stays valid).
const EXPLICIT_PARTICLES: usize = 4;

fn random_particles(ly: f64) -> impl Strategy<Value = Option<RandomParticles>> {
    prop::option::of(
        (
            // a valid case holds at most MAX_PARTICLES particles, explicit (up to
            // EXPLICIT_PARTICLES) and random together
            1_u32..=(shearflow_api::MAX_PARTICLES - EXPLICIT_PARTICLES) as u32,
            0.01_f64..=0.02,
            1.0_f64..=3.0,
            0..=i64::MAX as u64,
        )
            .prop_map(move |(count, b, aspect, seed)| {
                let b = b * ly;
                RandomParticles {
                    count,
                    a: (aspect * b).max(b),
                    b,
                    seed,
                }
            }),
    )
}

fn case() -> impl Strategy<Value = Case> {
    domain_and_cells().prop_flat_map(|(domain, cells)| {
        (
            prop::option::of("\\PC{0,16}"),
            0.001_f64..=1e4,
            fluid(),
            prop_oneof![Just(InitialFlow::Couette), Just(InitialFlow::Rest)],
            numerics(cells),
            run(),
            prop::collection::vec(particle(domain), 0..=EXPLICIT_PARTICLES),
            random_particles(domain.ly),
        )
            .prop_map(
                move |(name, re, fluid, initial, numerics, run, particles, random_particles)| {
                    let random_particles = random_particles.filter(|_| particles.is_empty());
                    // with particles a valid de is at most MAX_DE_WITH_PARTICLES: scale it there
                    let with_particles = !particles.is_empty() || random_particles.is_some();
                    let scale = shearflow_api::MAX_DE_WITH_PARTICLES / shearflow_api::MAX_DE;
                    let fluid = Fluid {
                        de: fluid
                            .de
                            .map(|de| if with_particles { de * scale } else { de }),
                        ..fluid
                    };
                    Case {
                        name,
                        domain,
                        flow: Flow { re },
                        fluid,
                        initial: Initial { flow: initial },
                        run: run_for(&numerics, run),
                        numerics,
                        random_particles,
                        particles,
                        output: Default::default(),
                    }
                },
            )
    })
}

proptest! {
    #[test]
    fn valid_cases_validate_and_canonical_json_is_a_fixed_point(case in case()) {
        let resolved = match case.validate() {
            Ok(resolved) => resolved,
            Err(problems) => {
                return Err(TestCaseError::fail(format!("refused: {problems:#?}\n{case:#?}")));
            }
        };

        let json = case.canonical_json();
        let back = Case::from_json_str(&json).expect("canonical JSON reads back");
        prop_assert_eq!(&back, &case);
        prop_assert_eq!(back.canonical_json(), json);

        let toml = case.to_toml_string().expect("writes TOML");
        let from_toml = Case::from_toml_str(&toml).expect("TOML reads back");
        prop_assert_eq!(&from_toml, &case, "{}", toml);
        prop_assert_eq!(from_toml.hash(), case.hash());

        let resolved_json = resolved.canonical_json();
        let resolved_back = ResolvedCase::from_json_str(&resolved_json).expect("reads back");
        prop_assert_eq!(resolved_back.canonical_json(), resolved_json);
        prop_assert_eq!(&resolved_back, &resolved);
        prop_assert_eq!(back.validate().expect("still valid").hash(), resolved.hash());
    }
}
