//! Pair collisions in the full step (issue 15 §3): two spheroids in contact in a sheared
//! Giesekus fluid give the same bits on one and on two threads; and (ignored, long) the
//! paper's dense suspension of 54 spheroids keeps every pair from overlapping by 0.1 h.

use shearflow_solver::particles::{
    ClosestOptions, Motion, ParticleSpec, Placed, Proximity, RandomPlacement, Spheroid,
    WallContact, closest_points, place_random,
};
use shearflow_solver::{Fluid, Grid, InitialFlow, Model, ModelConfig, Polymer, Scene};

fn giesekus(n: usize, dt: f64) -> ModelConfig {
    ModelConfig {
        grid: Grid::new(n, n, n, 1.0 / n as f64),
        fluid: Fluid {
            re: 0.5,
            eta_r: 0.091,
            polymer: Some(Polymer {
                de: 1.0,
                alpha: 0.2,
            }),
        },
        initial: InitialFlow::Couette,
        dt,
        conformation: Default::default(),
        formulation: Default::default(),
    }
}

fn free(position: [f64; 3], axis: [f64; 3]) -> ParticleSpec {
    ParticleSpec {
        a: 0.2,
        b: 0.1,
        position,
        axis,
        motion: Motion::Free,
        density_ratio: 1.0,
    }
}

/// Two spheroids above and below the mid-plane, overlapping in x, a gap of 0.04 < d_c = h
/// between them: the shear carries them past each other in contact.
fn crossing_pair() -> Scene {
    Scene {
        particles: vec![
            free([0.58, -0.12, 0.5], [1.0, 0.0, 0.0]),
            free([0.42, 0.12, 0.52], [0.96, 0.28, 0.0]),
        ],
        spacing: 1.0,
        contact: WallContact::default(),
        kernel: Default::default(),
    }
}

fn state_bytes(m: &Model) -> Vec<u8> {
    let mut out = Vec::new();
    m.encode_state(&mut out).unwrap();
    out
}

fn run_on(threads: usize, steps: usize) -> (Vec<u8>, usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut m = Model::with_scene(giesekus(16, 5e-3), &crossing_pair()).unwrap();
        let mut in_contact = 0;
        for _ in 0..steps {
            m.step();
            if m.state().pairs.iter().any(|p| p.spring != [0.0; 3]) {
                in_contact += 1;
            }
        }
        (state_bytes(&m), in_contact)
    })
}

/// The same state, bit for bit, after 30 steps on one thread and on two, with the pair in
/// contact (its tangential spring loaded) on most of them.
#[test]
fn a_colliding_pair_gives_the_same_bits_on_one_and_two_threads() {
    let (one, contact_one) = run_on(1, 30);
    let (two, contact_two) = run_on(2, 30);
    assert!(contact_one >= 20, "in contact on {contact_one} of 30 steps");
    assert_eq!(contact_one, contact_two);
    assert!(one == two, "the states differ between 1 and 2 threads");
}

/// About how deep two overlapping spheroids overlap: `2δ` for the smallest `δ` (bisected)
/// by which both semi-axes must shrink for the bodies to separate.
fn overlap_depth(a: &Placed, b: &Placed) -> f64 {
    let shrunk = |p: &Placed, d: f64| Placed {
        shape: Spheroid::new(p.shape.a - d, p.shape.b - d).unwrap(),
        ..*p
    };
    let (mut lo, mut hi) = (0.0, 0.999 * a.shape.b.min(b.shape.b));
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        match closest_points(
            &shrunk(a, mid),
            &shrunk(b, mid),
            None,
            &ClosestOptions::default(),
        ) {
            Ok(Proximity::Separated(_)) => hi = mid,
            _ => lo = mid,
        }
    }
    2.0 * hi
}

/// The smallest surface gap over all pairs (periodic images in x and z), negative for an
/// overlap ([`overlap_depth`]).
fn smallest_gap(m: &Model, shapes: &[Spheroid]) -> f64 {
    let s = m.state();
    let (lx, lz) = (1.0, 1.0);
    let mut smallest = f64::INFINITY;
    for i in 0..s.particles.len() {
        for j in i + 1..s.particles.len() {
            for sx in [-1.0, 0.0, 1.0] {
                for sz in [-1.0, 0.0, 1.0] {
                    let (p, q) = (&s.particles[i], &s.particles[j]);
                    let c = [
                        q.position[0] + sx * lx,
                        q.position[1],
                        q.position[2] + sz * lz,
                    ];
                    let d = [
                        c[0] - p.position[0],
                        c[1] - p.position[1],
                        c[2] - p.position[2],
                    ];
                    if (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
                        > shapes[i].a + shapes[j].a + 0.1
                    {
                        continue;
                    }
                    let a = Placed {
                        shape: shapes[i],
                        centre: p.position,
                        orientation: p.orientation,
                    };
                    let b = Placed {
                        shape: shapes[j],
                        centre: c,
                        orientation: q.orientation,
                    };
                    let gap = match closest_points(&a, &b, None, &ClosestOptions::default()) {
                        Ok(Proximity::Separated(c)) => c.distance,
                        _ => -overlap_depth(&a, &b),
                    };
                    smallest = smallest.min(gap);
                }
            }
        }
    }
    smallest
}

/// The paper's dense suspension (issue 15 §3): 54 of its spheroids (a = 1/6, b = 1/24, 6.54 %
/// by volume) placed at random with gaps ≥ d_c, in a Giesekus fluid at De = 1, 32 cells
/// (b = 1.33 h), for 20 time units: no pair ever overlaps by 0.1 h. Hours on a small machine,
/// hence ignored; it prints its progress every time unit.
#[test]
#[ignore]
fn a_dense_54_particle_suspension_never_overlaps_by_a_tenth_of_h() {
    let n = 32;
    let h = 1.0 / n as f64;
    let dt = 2e-3;
    let shape = Spheroid::new(1.0 / 6.0, 1.0 / 24.0).unwrap();
    let placed = place_random(
        [1.0, 1.0, 1.0],
        &[],
        &RandomPlacement {
            count: 54,
            a: shape.a,
            b: shape.b,
            seed: 54,
            gap: h,
        },
    )
    .unwrap();
    let scene = Scene {
        particles: placed
            .iter()
            .map(|p| ParticleSpec {
                a: shape.a,
                b: shape.b,
                position: p.position,
                axis: p.axis,
                motion: Motion::Free,
                density_ratio: 1.0,
            })
            .collect(),
        spacing: 1.0,
        contact: WallContact::default(),
        kernel: Default::default(),
    };
    let shapes = vec![shape; 54];
    let mut m = Model::with_scene(giesekus(n, dt), &scene).unwrap();
    let steps_per_unit = (1.0 / dt).round() as u64;
    let mut smallest = f64::INFINITY;
    let started = std::time::Instant::now();
    while m.time() < 20.0 - 0.5 * dt {
        m.step();
        if m.state().step.is_multiple_of(10) {
            smallest = smallest.min(smallest_gap(&m, &shapes));
            assert!(
                smallest > -0.1 * h,
                "t = {}: an overlap of {:.3e} h",
                m.time(),
                -smallest / h
            );
        }
        if m.state().step.is_multiple_of(steps_per_unit) {
            m.check_health(None).unwrap();
            let open = m.state().pairs.len();
            let loaded = m
                .state()
                .pairs
                .iter()
                .filter(|p| p.spring != [0.0; 3])
                .count();
            println!(
                "t = {:>5.1}: smallest gap so far {:+.4} h; {open} candidate pairs, {loaded} in contact; {:.0} s",
                m.time(),
                smallest / h,
                started.elapsed().as_secs_f64()
            );
        }
    }
}
