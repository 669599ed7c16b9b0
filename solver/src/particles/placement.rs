//! Seeded random placement of identical spheroids without overlap (the case's
//! `[random_particles]`; issue 15 §4).
//!
//! Random sequential addition: the particles are placed one after the other; each draws an
//! axis, then candidate centres, and keeps the first centre whose gaps are at least `gap` (the
//! contact's activation distance `d_c`) from both walls and from every particle already placed
//! (the explicit particles of the case first), periodic images in x and z included. A particle
//! that finds no place in [`MAX_ATTEMPTS`] candidates refuses the whole placement
//! ([`PlacementError::Jammed`]).
//!
//! * Axes: `p = (sin θ cos φ, sin θ sin φ, cos θ)` in (x, y, z) with `θ ∈ (0, π)`,
//!   `φ ∈ (0, 2π)` as the paper states, drawn **uniformly on the unit sphere**: `cos θ`
//!   uniform in (−1, 1) and `φ` uniform (θ itself uniform would crowd the axes at the poles).
//!   Each particle draws its axis once, first, and keeps it for all its candidate centres, so
//!   the placed axes are uniform too: a candidate rejected as a whole near a wall would take
//!   its axis with it, and the axes along y would be thinned out there (measured: the mean
//!   |p_x| of the paper's 18-particle suspension came out 0.519 instead of 0.5 that way).
//! * Centres: uniform in the box for that axis (`x ∈ [0, lx)`, `z ∈ [0, lz)`, `y` uniform over
//!   the band where the spheroid keeps `gap` from both walls, `|y| ≤ ly/2 − w(p) − gap` with
//!   `w(p)` its half-width along y), redrawn until one keeps `gap` from every particle.
//! * Gaps: between two spheroids by Lin & Han's closest points ([`super::closest_points`],
//!   the certified lower bound of the distance), after a bounding-sphere test (`|Δc| ≥ 2a +
//!   gap` needs no closer look); to the walls by the closed form of [`Spheroid::wall_gaps`].
//! * Reproducible: the candidates come from ChaCha8 (`rand_chacha`, a portable stream
//!   generator) seeded with `seed` by `rand_core`'s `seed_from_u64`, two draws per particle
//!   (cos θ, φ) and three per candidate centre (x, y, z), in that order, each 52 bits made into a float in (0, 1) by exact
//!   arithmetic: the same seed gives the same particles on any machine.
//!
//! A cell list of side ≥ `2a + gap` finds the candidates' neighbours, so each candidate costs a
//! fixed amount of work whatever the count.

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

use super::closest::{ClosestOptions, Placed, Proximity, closest_points};
use super::{GeometryError, Quaternion, Spheroid, Vec3};

/// Candidates each particle may draw before the placement is refused.
pub const MAX_ATTEMPTS: u32 = 10_000;

/// What to place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandomPlacement {
    /// How many particles.
    pub count: usize,
    /// Semi-major axis.
    pub a: f64,
    /// Semi-minor axis.
    pub b: f64,
    /// Seed of the generator.
    pub seed: u64,
    /// Smallest gap to the walls and between particles (the contact's `d_c`).
    pub gap: f64,
}

/// One placed particle: centre (`x ∈ [0, lx)`, `y` from the mid-plane, `z ∈ [0, lz)`) and unit
/// axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacedParticle {
    /// Centre.
    pub position: Vec3,
    /// Unit symmetry axis.
    pub axis: Vec3,
}

/// Why a placement could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlacementError {
    /// The semi-axes are not a spheroid.
    #[error(transparent)]
    Shape(#[from] GeometryError),
    /// The box or the gap is not positive and finite.
    #[error("invalid placement input: {0}")]
    InvalidInput(&'static str),
    /// A particle found no place.
    #[error(
        "placed {placed} of {count} particles: particle {next} found no centre and axis with gaps >= {gap:e} from the walls and every other particle in {attempts} random candidates (volume fraction requested: {fraction:.4}); use fewer or smaller particles or a larger box"
    )]
    Jammed {
        /// Particles placed before the one that failed.
        placed: usize,
        /// Particles requested.
        count: usize,
        /// Index of the one that failed (from 0).
        next: usize,
        /// Candidates it drew.
        attempts: u32,
        /// The gap required.
        gap: f64,
        /// The volume fraction of the requested particles (without the explicit ones).
        fraction: f64,
    },
}

/// A float in (0, 1) from 52 random bits `k`: `(2k + 1) 2⁻⁵³`, exact (an odd integer below
/// 2⁵³ times a power of two), so never 0 or 1.
fn open_unit(rng: &mut ChaCha8Rng) -> f64 {
    let k = rng.next_u64() >> 12;
    (2 * k + 1) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// The particles already placed, bucketed by centre.
struct Cells {
    n: [usize; 3],
    side: [f64; 3],
    buckets: Vec<Vec<usize>>,
}

impl Cells {
    fn new(size: [f64; 3], reach: f64) -> Self {
        let n = size.map(|l| ((l / reach).floor() as usize).clamp(1, 1 << 10));
        let side = [
            size[0] / n[0] as f64,
            size[1] / n[1] as f64,
            size[2] / n[2] as f64,
        ];
        Self {
            n,
            side,
            buckets: vec![Vec::new(); n[0] * n[1] * n[2]],
        }
    }

    /// The cell of a centre (y measured from the bottom wall).
    fn cell(&self, c: Vec3, ly: f64) -> [usize; 3] {
        let y = c[1] + 0.5 * ly;
        let at =
            |x: f64, d: usize| ((x / self.side[d]).floor().max(0.0) as usize).min(self.n[d] - 1);
        [at(c[0], 0), at(y, 1), at(c[2], 2)]
    }

    fn index(&self, [i, j, k]: [usize; 3]) -> usize {
        (j * self.n[2] + k) * self.n[0] + i
    }

    fn insert(&mut self, c: Vec3, ly: f64, id: usize) {
        let at = self.index(self.cell(c, ly));
        self.buckets[at].push(id);
    }

    /// The particles in the cells next to that of `c` (periodic in x and z), each once, in
    /// a fixed order, into `out`.
    fn near(&self, c: Vec3, ly: f64, out: &mut Vec<usize>) {
        out.clear();
        let [i, j, k] = self.cell(c, ly);
        let wrap = |x: usize, d: isize, n: usize| (x as isize + d).rem_euclid(n as isize) as usize;
        let mut cells = Vec::with_capacity(27);
        for dj in -1..=1isize {
            let jj = j as isize + dj;
            if jj < 0 || jj >= self.n[1] as isize {
                continue;
            }
            for dk in -1..=1 {
                for di in -1..=1 {
                    cells.push(self.index([
                        wrap(i, di, self.n[0]),
                        jj as usize,
                        wrap(k, dk, self.n[2]),
                    ]));
                }
            }
        }
        cells.sort_unstable();
        cells.dedup();
        for at in cells {
            out.extend_from_slice(&self.buckets[at]);
        }
    }
}

/// Whether two placed spheroids keep a gap of at least `gap`, periodic images in x and z
/// (periods `lx`, `lz`) included; `same` skips the unshifted image (a particle and its own
/// images).
fn apart(p: &Placed, q: &Placed, (lx, lz): (f64, f64), gap: f64, same: bool) -> bool {
    let reach = p.shape.a + q.shape.a + gap;
    let options = ClosestOptions::default();
    for sx in [-1.0, 0.0, 1.0] {
        for sz in [-1.0, 0.0, 1.0] {
            if same && sx == 0.0 && sz == 0.0 {
                continue;
            }
            let c = [q.centre[0] + sx * lx, q.centre[1], q.centre[2] + sz * lz];
            let d = [c[0] - p.centre[0], c[1] - p.centre[1], c[2] - p.centre[2]];
            if (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() >= reach {
                continue;
            }
            let image = Placed { centre: c, ..*q };
            match closest_points(p, &image, None, &options) {
                Ok(Proximity::Separated(s)) if s.lower_bound >= gap => {}
                // an overlap, a gap too small, or no certified answer: not apart
                _ => return false,
            }
        }
    }
    true
}

/// Places `request.count` spheroids in the box `size = [lx, ly, lz]` (walls at `y = ±ly/2`,
/// periodic in x and z) as the module documentation says, keeping `request.gap` from the
/// `existing` particles too.
pub fn place_random(
    size: [f64; 3],
    existing: &[Placed],
    request: &RandomPlacement,
) -> Result<Vec<PlacedParticle>, PlacementError> {
    let shape = Spheroid::new(request.a, request.b)?;
    let [lx, ly, lz] = size;
    if !size.iter().all(|l| l.is_finite() && *l > 0.0) {
        return Err(PlacementError::InvalidInput("box lengths must be positive"));
    }
    let gap = request.gap;
    if !(gap.is_finite() && gap >= 0.0) {
        return Err(PlacementError::InvalidInput(
            "the gap must be finite and not negative",
        ));
    }
    let band = 0.5 * ly - shape.b - gap;
    let fraction = request.count as f64 * shape.volume() / (lx * ly * lz);
    let jammed = |placed: usize| PlacementError::Jammed {
        placed,
        count: request.count,
        next: placed,
        attempts: MAX_ATTEMPTS,
        gap,
        fraction,
    };
    if band < 0.0 && request.count > 0 {
        return Err(jammed(0));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(request.seed);
    let mut cells = Cells::new(size, 2.0 * shape.a + gap);
    let mut placed: Vec<Placed> = Vec::with_capacity(request.count);
    let mut out = Vec::with_capacity(request.count);
    let mut near = Vec::new();
    for n in 0..request.count {
        // The axis first, uniform on the sphere, kept for every candidate centre of this
        // particle: so the axes stay uniform (rejecting whole candidates near the walls would
        // thin out the axes along y there, by about 4 % in the mean |p_i| of the paper's
        // suspension).
        let cos_t = 1.0 - 2.0 * open_unit(&mut rng);
        let phi = 2.0 * std::f64::consts::PI * open_unit(&mut rng);
        let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
        let axis = [sin_t * phi.cos(), sin_t * phi.sin(), cos_t];
        // the centres that keep `gap` from both walls with this axis
        let band = 0.5 * ly - shape.half_width(axis, [0.0, 1.0, 0.0]) - gap;
        let mut found = None;
        for _ in 0..if band < 0.0 { 0 } else { MAX_ATTEMPTS } {
            let x = open_unit(&mut rng) * lx;
            let y = (2.0 * open_unit(&mut rng) - 1.0) * band;
            let z = open_unit(&mut rng) * lz;
            // rounding only: the band keeps the gap
            if shape.wall_gaps(y, axis, ly).min() < gap {
                continue;
            }
            let Some(orientation) = Quaternion::from_axis(axis) else {
                continue;
            };
            let candidate = Placed {
                shape,
                centre: [x.min(lx.next_down()), y, z.min(lz.next_down())],
                orientation,
            };
            if !apart(&candidate, &candidate, (lx, lz), gap, true) {
                continue;
            }
            if !existing
                .iter()
                .all(|e| apart(&candidate, e, (lx, lz), gap, false))
            {
                continue;
            }
            cells.near(candidate.centre, ly, &mut near);
            if near
                .iter()
                .all(|&m| apart(&candidate, &placed[m], (lx, lz), gap, false))
            {
                found = Some((candidate, axis));
                break;
            }
        }
        let Some((candidate, axis)) = found else {
            return Err(jammed(n));
        };
        cells.insert(candidate.centre, ly, n);
        placed.push(candidate);
        out.push(PlacedParticle {
            position: candidate.centre,
            axis,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's box and spheroid at 64 cells: `d_c = h = 1/64`.
    const BOX: [f64; 3] = [1.0, 1.0, 1.0];
    const GAP: f64 = 1.0 / 64.0;

    fn paper(count: usize, seed: u64) -> RandomPlacement {
        RandomPlacement {
            count,
            a: 1.0 / 6.0,
            b: 1.0 / 24.0,
            seed,
            gap: GAP,
        }
    }

    fn placed(r: &RandomPlacement, p: &PlacedParticle) -> Placed {
        Placed {
            shape: Spheroid::new(r.a, r.b).unwrap(),
            centre: p.position,
            orientation: Quaternion::from_axis(p.axis).unwrap(),
        }
    }

    /// Every pair (every periodic image, by brute force, no cell list) and every wall keeps
    /// the gap, on 1 000 seeds of the paper's 18-particle suspension (2.18 %) and 100 of its
    /// 54-particle one (6.54 %).
    #[test]
    fn no_overlap_on_a_thousand_seeds() {
        let mut axes = [0.0; 3];
        let mut centres = [0.0; 3];
        let mut n = 0.0;
        let runs = (0..1000)
            .map(|s| (18, s))
            .chain((1000..1100).map(|s| (54, s)));
        for (count, seed) in runs {
            let r = paper(count, seed);
            let ps = place_random(BOX, &[], &r).unwrap();
            assert_eq!(ps.len(), count);
            let bodies: Vec<Placed> = ps.iter().map(|p| placed(&r, p)).collect();
            for (i, p) in bodies.iter().enumerate() {
                let gaps = p.shape.wall_gaps(p.centre[1], ps[i].axis, BOX[1]);
                assert!(gaps.min() >= GAP, "seed {seed}, particle {i}: {gaps:?}");
                assert!((0.0..1.0).contains(&p.centre[0]) && (0.0..1.0).contains(&p.centre[2]));
                for q in &bodies[i + 1..] {
                    for sx in [-1.0, 0.0, 1.0] {
                        for sz in [-1.0, 0.0, 1.0] {
                            let image = Placed {
                                centre: [q.centre[0] + sx, q.centre[1], q.centre[2] + sz],
                                ..*q
                            };
                            match closest_points(p, &image, None, &ClosestOptions::default())
                                .unwrap()
                            {
                                Proximity::Separated(c) => assert!(
                                    c.distance >= GAP,
                                    "seed {seed}: gap {:.3e}",
                                    c.distance
                                ),
                                Proximity::Overlap { .. } => panic!("seed {seed}: overlap"),
                            }
                        }
                    }
                }
                for d in 0..3 {
                    axes[d] += ps[i].axis[d].abs();
                    centres[d] += p.centre[d];
                }
                n += 1.0;
            }
        }
        // uniform on the sphere: E|p_i| = 1/2 for each component; centres about the middle
        for d in 0..3 {
            assert!(
                (axes[d] / n - 0.5).abs() < 0.01,
                "mean |p_{d}| = {}",
                axes[d] / n
            );
        }
        assert!((centres[0] / n - 0.5).abs() < 0.01);
        assert!((centres[1] / n).abs() < 0.01);
        assert!((centres[2] / n - 0.5).abs() < 0.01);
    }

    /// The same seed gives the same bits; another seed another placement; and the first
    /// particle of seed 7 is pinned, so that a change of generator or of the order of the
    /// draws (which would move every seeded case) fails here.
    #[test]
    fn placement_is_reproducible_from_the_seed() {
        let a = place_random(BOX, &[], &paper(18, 7)).unwrap();
        let b = place_random(BOX, &[], &paper(18, 7)).unwrap();
        assert_eq!(a, b);
        let c = place_random(BOX, &[], &paper(18, 8)).unwrap();
        assert_ne!(a, c);
        let first = a[0];
        assert_eq!(first.position.map(f64::to_bits), PINNED_POSITION);
        assert_eq!(first.axis.map(f64::to_bits), PINNED_AXIS);
    }

    /// The first particle of seed 7 (18 paper spheroids, unit box, d_c = 1/64): centre
    /// (0.7042761280364566, 0.1695303109134401, 0.6012590152842842), axis
    /// (0.3592896189876405, 0.6344264534447086, 0.684407805958761), as bits.
    const PINNED_POSITION: [u64; 3] = [
        4604518774960858259,
        4595275993450997609,
        4603590879299651323,
    ];
    const PINNED_AXIS: [u64; 3] = [
        4600144006294669221,
        4603889625023931566,
        4604339817025047086,
    ];

    /// Explicit particles are kept clear of too.
    #[test]
    fn existing_particles_are_avoided() {
        let sphere = Spheroid::new(0.3, 0.3).unwrap();
        let big = Placed {
            shape: sphere,
            centre: [0.5, 0.0, 0.5],
            orientation: Quaternion::from_axis([1.0, 0.0, 0.0]).unwrap(),
        };
        for seed in 0..50 {
            let r = paper(10, seed);
            for p in place_random(BOX, &[big], &r).unwrap() {
                assert!(apart(&placed(&r, &p), &big, (1.0, 1.0), GAP, false));
            }
        }
    }

    /// A fraction that cannot be placed is refused with the count placed and the attempts;
    /// so is a particle too wide for the channel with the gap.
    #[test]
    fn an_impossible_fraction_is_refused() {
        // spheres of radius 0.3 need centres 0.6 + gap apart, within |y| <= 0.2 - gap: a unit
        // periodic square takes two per layer, and the band holds no second layer
        let r = RandomPlacement {
            count: 6,
            a: 0.3,
            b: 0.3,
            seed: 3,
            gap: GAP,
        };
        match place_random(BOX, &[], &r).unwrap_err() {
            PlacementError::Jammed {
                placed,
                count,
                attempts,
                ..
            } => {
                assert!((1..6).contains(&placed), "{placed}");
                assert_eq!((count, attempts), (6, MAX_ATTEMPTS));
            }
            e => panic!("{e}"),
        }
        let wide = RandomPlacement {
            count: 1,
            a: 0.49,
            b: 0.49,
            seed: 3,
            gap: GAP,
        };
        assert!(matches!(
            place_random(BOX, &[], &wide),
            Err(PlacementError::Jammed { placed: 0, .. })
        ));
        assert!(matches!(
            place_random([1.0, 0.0, 1.0], &[], &paper(1, 0)),
            Err(PlacementError::InvalidInput(_))
        ));
    }
}
