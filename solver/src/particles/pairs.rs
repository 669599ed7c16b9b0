//! Particle pairs: the pair-search stage ([`crate::Stage::PairSearch`]), the history of each
//! pair contact ([`PairState`], part of the prognostic state) and the gap of a pair, for the
//! contact stage of [`super::contact`].
//!
//! **Search.** A cell list over the box (cells of side at least the largest search radius,
//! periodic in x and z, one fewer pass when a direction holds fewer than three cells) finds,
//! for each particle, the others whose bounding spheres come within
//! `a_i + a_j + 2 d_c + Δt (s_i + s_j)` of it, `s = |U| + a|ω|` the fastest surface speed of
//! the step's hydrodynamic motion (and of the last step's), and keeps those whose bounding
//! capsules (radius `b` about the axis segment of half-length `a - b`, which holds the
//! spheroid) come within `b_i + b_j + 2 d_c + Δt (s_i + s_j)`: a pair that is not found cannot
//! come within `d_c` over the step, with a margin of `d_c` for what the contacts themselves
//! add to the speed. The capsules matter for slender bodies: the paper's spheroids
//! (a = 4 b) side by side or crossed are candidates by their spheres far more often than by
//! their capsules, and every candidate links a contact cluster and adds to the damping rate
//! that sets its sub-steps. Each particle looks at the particles of the 27 cells around its own, so
//! the work grows linearly with the count at a given volume fraction. Every periodic image of
//! the partner within reach is its own pair (`PairKey::image`): in a box wider than twice
//! the search radius there is at most one. A particle never meets its own images (only
//! possible in a box narrower than `2a + d_c`), and two held particles (`fixed`,
//! `fixed-center`) never meet. The candidates are sorted by key, so the contact stage visits
//! them in a fixed order.
//!
//! **History.** Each candidate pair keeps its Mindlin tangential spring (zero while the gap is
//! above `d_c`), the last contact normal and the Lin–Han witness points in the bodies' frames
//! (the warm start of the next closest-point call): [`PairState`], sorted by key in
//! [`crate::State::pairs`] and in the checkpoint. A pair that leaves the candidate list
//! forgets its history.
//!
//! **Gap.** [`pair_gap`]: a support-plane test first (the bodies are at least
//! `u·Δc − h_i(u) − h_j(u)` apart along the line of centres `u`), then Lin & Han's closest
//! points warm-started from the history; the normal is the connector of the two witness
//! points (the paper's §2.2), the contact point their midpoint. An overlap (which the contact,
//! acting from a gap of `d_c`, should prevent) or a closest-point call that does not converge
//! falls back to the support planes along the last normal (solver.md §5.3 pitfall 6): a signed
//! gap, negative for an overlap, continuous in the motion; these fallbacks are counted.

use serde::{Deserialize, Serialize};

use super::closest::{ClosestOptions, Placed, Proximity, WarmStart, closest_points};
use super::linalg::{add, dot, mat_vec, norm, scale, sub};
use super::{Quaternion, Spheroid, Vec3};

/// A pair of particles `i < j` (scene indices), with the periodic image of `j` that meets `i`:
/// `j`'s centre shifted by `image[0] · lx` in x and `image[1] · lz` in z. Ordered by `i`, then
/// `j`, then the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct PairKey {
    /// The first particle.
    pub i: usize,
    /// The second particle, `j > i`.
    pub j: usize,
    /// Periods by which `j` is shifted in x and z.
    pub image: [i64; 2],
}

/// The contact history of one candidate pair (a checkpoint holds it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairState {
    /// The pair.
    pub key: PairKey,
    /// Mindlin tangential spring `δ_t` of `j` against `i` (zero while the contact is open).
    pub spring: Vec3,
    /// The last contact normal from `i` to `j` (zero before the first closest-point answer).
    pub normal: Vec3,
    /// The last Lin–Han witness points in the frames of `i` and `j` (zero: start cold).
    pub warm: [Vec3; 2],
}

impl PairState {
    /// A pair without history.
    pub fn new(key: PairKey) -> Self {
        Self {
            key,
            spring: [0.0; 3],
            normal: [0.0; 3],
            warm: [[0.0; 3]; 2],
        }
    }
}

/// One body of a pair as the search and the gap see it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Reach {
    /// Centre.
    pub(super) centre: Vec3,
    /// Semi-major axis (the bounding sphere's radius).
    pub(super) a: f64,
    /// Semi-minor axis (the bounding capsule's radius).
    pub(super) b: f64,
    /// Unit symmetry axis.
    pub(super) axis: Vec3,
    /// How far its surface may move over the step.
    pub(super) travel: f64,
    /// Whether it is held (`fixed` or `fixed-center`).
    pub(super) held: bool,
}

/// The pair-search workspace: the cell list and the sorted candidates.
#[derive(Debug, Clone, Default)]
pub(super) struct PairSearch {
    /// Candidates of the last search, sorted.
    pub(super) candidates: Vec<PairKey>,
    cell_of: Vec<usize>,
    start: Vec<usize>,
    sorted: Vec<usize>,
    cells: Vec<usize>,
}

impl PairSearch {
    /// Finds the candidate pairs of `bodies` in the box `size = [lx, ly, lz]` (centres with
    /// `x ∈ [0, lx)`, `y` from the mid-plane, `z ∈ [0, lz)`) for the activation gap `d_c`.
    pub(super) fn search(&mut self, bodies: &[Reach], size: [f64; 3], d_c: f64) {
        self.candidates.clear();
        let [lx, ly, lz] = size;
        let radius = |p: &Reach, q: &Reach| p.a + q.a + 2.0 * d_c + p.travel + q.travel;
        let largest = bodies.iter().map(|b| b.a + b.travel).fold(0.0, f64::max);
        let side = 2.0 * (largest + d_c);
        let n = [lx, ly, lz].map(|l| ((l / side).floor() as usize).clamp(1, 1 << 10));
        let count = n[0] * n[1] * n[2];
        let at =
            |x: f64, l: f64, m: usize| ((x / l * m as f64).floor().max(0.0) as usize).min(m - 1);
        let cell = |c: Vec3| {
            [
                at(c[0].rem_euclid(lx), lx, n[0]),
                at(c[1] + 0.5 * ly, ly, n[1]),
                at(c[2].rem_euclid(lz), lz, n[2]),
            ]
        };
        let index = |[i, j, k]: [usize; 3]| (j * n[2] + k) * n[0] + i;
        // counting sort of the particles by cell: `sorted[start[c]..start[c + 1]]`, each
        // cell's particles in index order
        self.cell_of.clear();
        self.cell_of
            .extend(bodies.iter().map(|b| index(cell(b.centre))));
        self.start.clear();
        self.start.resize(count + 1, 0);
        for &c in &self.cell_of {
            self.start[c + 1] += 1;
        }
        for c in 0..count {
            self.start[c + 1] += self.start[c];
        }
        self.sorted.clear();
        self.sorted.resize(bodies.len(), 0);
        let mut fill = self.start.clone();
        for (p, &c) in self.cell_of.iter().enumerate() {
            self.sorted[fill[c]] = p;
            fill[c] += 1;
        }
        let wrap = |x: usize, d: isize, m: usize| (x as isize + d).rem_euclid(m as isize) as usize;
        // the images within the largest search radius `side` of a partner whose wrapped
        // offset is below one period
        let periods = |l: f64| (side / l).ceil() as i64;
        let (kx, kz) = (periods(lx), periods(lz));
        for (p, body) in bodies.iter().enumerate() {
            let [i, j, k] = cell(body.centre);
            self.cells.clear();
            for dj in -1..=1isize {
                let jj = j as isize + dj;
                if jj < 0 || jj >= n[1] as isize {
                    continue;
                }
                for dk in -1..=1 {
                    for di in -1..=1 {
                        self.cells
                            .push(index([wrap(i, di, n[0]), jj as usize, wrap(k, dk, n[2])]));
                    }
                }
            }
            self.cells.sort_unstable();
            self.cells.dedup();
            for &c in &self.cells {
                for &q in &self.sorted[self.start[c]..self.start[c + 1]] {
                    let other = &bodies[q];
                    if q <= p || (body.held && other.held) {
                        continue;
                    }
                    let reach = radius(body, other);
                    let d = sub(wrapped(other.centre, lx, lz), wrapped(body.centre, lx, lz));
                    for sx in -kx..=kx {
                        for sz in -kz..=kz {
                            let dx = d[0] + sx as f64 * lx;
                            let dz = d[2] + sz as f64 * lz;
                            if (dx * dx + d[1] * d[1] + dz * dz).sqrt() < reach
                                && capsules_within(body, other, [dx, d[1], dz], d_c)
                            {
                                self.candidates.push(PairKey {
                                    i: p,
                                    j: q,
                                    image: [sx, sz],
                                });
                            }
                        }
                    }
                }
            }
        }
        self.candidates.sort_unstable();
    }
}

/// Whether two bodies, the second's centre `d` from the first's, may come within `d_c` over
/// the step by their bounding capsules: a prolate spheroid lies inside the capsule of radius
/// `b` about its axis segment of half-length `a - b` (the squared distance of a surface point
/// from the segment, less `b²`, is a convex quadratic in the axial coordinate that is negative
/// at both ends of that stretch), and over the step no point of the segment moves further
/// than the body's `travel`. The margin is the bounding-sphere test's: `2 d_c + travel_i +
/// travel_j` beyond the radii. A sphere's capsule is its bounding sphere.
fn capsules_within(first: &Reach, second: &Reach, d: Vec3, d_c: f64) -> bool {
    let reach = first.b + second.b + 2.0 * d_c + first.travel + second.travel;
    segment_distance(
        ([0.0; 3], first.axis, first.a - first.b),
        (d, second.axis, second.a - second.b),
    ) < reach
}

/// The distance between the segments `c + s u`, `|s| <= e` (`u` a unit vector, `e >= 0`):
/// the minimiser of the convex `|c1 + s u1 - c2 - t u2|²` over the rectangle, found as
/// Ericson's Real-Time Collision Detection (§5.1.9) does: the unconstrained `s` clamped, `t`
/// from it, and where `t` had to be clamped, `s` again from the clamped `t`. Parallel
/// segments (`1 - (u1·u2)² <= 1e-12`) take `s = 0` first.
pub(super) fn segment_distance(
    (c1, u1, e1): (Vec3, Vec3, f64),
    (c2, u2, e2): (Vec3, Vec3, f64),
) -> f64 {
    let r = sub(c1, c2);
    let (b, c, f) = (dot(u1, u2), dot(u1, r), dot(u2, r));
    let denom = 1.0 - b * b;
    let mut s = if denom > 1e-12 {
        ((b * f - c) / denom).clamp(-e1, e1)
    } else {
        0.0
    };
    let mut t = b * s + f;
    if t.abs() > e2 {
        t = t.clamp(-e2, e2);
        s = (b * t - c).clamp(-e1, e1);
    }
    norm(sub(add(r, scale(s, u1)), scale(t, u2)))
}

/// A centre with x and z wrapped into `[0, lx)`, `[0, lz)`.
pub(super) fn wrapped(c: Vec3, lx: f64, lz: f64) -> Vec3 {
    [c[0].rem_euclid(lx), c[1], c[2].rem_euclid(lz)]
}

/// The shift that carries `j`'s centre `xj` to the image of `key` as seen from `i`'s centre
/// `xi` (the image counts periods between the wrapped centres).
pub(super) fn image_offset(key: &PairKey, xi: Vec3, xj: Vec3, lx: f64, lz: f64) -> Vec3 {
    let (wi, wj) = (wrapped(xi, lx, lz), wrapped(xj, lx, lz));
    [
        (wj[0] - xj[0]) - (wi[0] - xi[0]) + key.image[0] as f64 * lx,
        0.0,
        (wj[2] - xj[2]) - (wi[2] - xi[2]) + key.image[1] as f64 * lz,
    ]
}

/// The gap of a pair, its normal from the first body to the second and the contact point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct PairGap {
    pub(super) gap: f64,
    pub(super) normal: Vec3,
    pub(super) point: Vec3,
}

/// The support point `c + M n / h(n)` of a spheroid (centre `c`, unit axis `p`) along the
/// unit direction `n`, and its half-width `h(n)`.
fn support(shape: &Spheroid, c: Vec3, p: Vec3, n: Vec3) -> (Vec3, f64) {
    let h = shape.half_width(p, n);
    (
        add(c, scale(1.0 / h, mat_vec(&shape.shape_matrix(p), n))),
        h,
    )
}

/// The gap between two placed spheroids where it matters for a contact of activation gap
/// `d_c`: `None` when the support planes along the line of centres already keep them `d_c`
/// apart; otherwise Lin & Han's closest points warm-started from `history` (which is
/// updated), or the support-plane fallback along the last normal (`fallbacks` counts it).
pub(super) fn pair_gap(
    first: &Placed,
    second: &Placed,
    d_c: f64,
    history: &mut PairState,
    fallbacks: &mut u64,
) -> Option<PairGap> {
    let d = sub(second.centre, first.centre);
    let dist = norm(d);
    let (p1, p2) = (first.orientation.axis(), second.orientation.axis());
    if dist > 0.0 {
        let u = scale(1.0 / dist, d);
        let apart = dist - first.shape.half_width(p1, u) - second.shape.half_width(p2, u);
        if apart >= d_c {
            return None;
        }
    }
    let warm = (history.warm != [[0.0; 3]; 2]).then_some(WarmStart { body: history.warm });
    if let Ok(Proximity::Separated(c)) =
        closest_points(first, second, warm.as_ref(), &ClosestOptions::default())
    {
        history.warm = c.warm.body;
        history.normal = c.normal;
        return Some(PairGap {
            gap: c.distance,
            normal: c.normal,
            point: scale(0.5, add(c.points[0], c.points[1])),
        });
    }
    *fallbacks += 1;
    let n = if history.normal != [0.0; 3] {
        history.normal
    } else if dist > 0.0 {
        scale(1.0 / dist, d)
    } else {
        [1.0, 0.0, 0.0]
    };
    let (s1, h1) = support(&first.shape, first.centre, p1, n);
    let (s2, h2) = support(&second.shape, second.centre, p2, scale(-1.0, n));
    Some(PairGap {
        gap: dot(n, d) - h1 - h2,
        normal: n,
        point: scale(0.5, add(s1, s2)),
    })
}

/// A spheroid at a centre and orientation, for the closest points.
pub(super) fn placed(shape: Spheroid, centre: Vec3, orientation: Quaternion) -> Placed {
    Placed {
        shape,
        centre,
        orientation,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    fn reach(centre: Vec3) -> Reach {
        Reach {
            centre,
            a: 0.1,
            b: 0.1,
            axis: [0.0, 0.0, 1.0],
            travel: 0.0,
            held: false,
        }
    }

    /// The cell list finds exactly the pairs (and images) that a test of every pair against
    /// every image finds, in key order, for random boxes and counts, small boxes included.
    #[test]
    fn the_cell_list_finds_what_all_pairs_find() {
        let d_c = 0.02;
        for (case, (size, count)) in [
            ([1.0, 1.0, 1.0], 60),
            ([2.0, 1.0, 0.5], 40),
            ([0.3, 1.0, 0.3], 6),
            ([1.5, 0.6, 1.0], 30),
        ]
        .into_iter()
        .enumerate()
        {
            let xs = noise(3 * count, 17 + case as u64, 1.0);
            let axes = noise(3 * count, 31 + case as u64, 1.0);
            let bodies: Vec<Reach> = (0..count)
                .map(|p| {
                    let mut b = reach([
                        (0.5 + 0.5 * xs[3 * p]) * size[0],
                        (0.45 * xs[3 * p + 1]) * size[1],
                        (0.5 + 0.5 * xs[3 * p + 2]) * size[2],
                    ]);
                    b.travel = 0.01 * (p % 3) as f64;
                    b.held = p % 7 == 3;
                    // every other one a prolate spheroid with a random axis (b = a / 4)
                    if p % 2 == 1 {
                        b.b = 0.025;
                        b.axis = unit([axes[3 * p], axes[3 * p + 1], axes[3 * p + 2] + 1e-3]);
                    }
                    b
                })
                .collect();
            let mut search = PairSearch::default();
            search.search(&bodies, size, d_c);
            let (mut all, mut spheres) = (Vec::new(), 0);
            for p in 0..count {
                for q in p + 1..count {
                    if bodies[p].held && bodies[q].held {
                        continue;
                    }
                    let r =
                        bodies[p].a + bodies[q].a + 2.0 * d_c + bodies[p].travel + bodies[q].travel;
                    for sx in -3..=3i64 {
                        for sz in -3..=3i64 {
                            let d = sub(bodies[q].centre, bodies[p].centre);
                            let (dx, dz) = (d[0] + sx as f64 * size[0], d[2] + sz as f64 * size[2]);
                            let near = (dx * dx + d[1] * d[1] + dz * dz).sqrt() < r;
                            spheres += usize::from(near);
                            if near && capsules_within(&bodies[p], &bodies[q], [dx, d[1], dz], d_c)
                            {
                                all.push(PairKey {
                                    i: p,
                                    j: q,
                                    image: [sx, sz],
                                });
                            }
                        }
                    }
                }
            }
            all.sort_unstable();
            assert_eq!(search.candidates, all, "box {size:?}");
            assert!(!all.is_empty(), "box {size:?}: no pair to find");
            if case == 0 {
                assert!(
                    spheres > all.len(),
                    "box {size:?}: the capsules pruned nothing"
                );
            }
        }
    }

    fn unit(v: Vec3) -> Vec3 {
        scale(1.0 / norm(v), v)
    }

    /// The distance of two segments against a dense sampling of both (a grid of 401 x 401
    /// parameter pairs, then a finer grid about its best pair): never above the sampled
    /// minimum, and within the sampling's resolution of it, for random segments in general
    /// position, parallel and anti-parallel ones, crossing ones, and points (`e = 0`).
    #[test]
    fn the_segment_distance_is_the_sampled_minimum() {
        let xs = noise(12 * 300, 5, 1.0);
        let sampled = |(c1, u1, e1): (Vec3, Vec3, f64), (c2, u2, e2): (Vec3, Vec3, f64)| {
            let at = |c: Vec3, u: Vec3, s: f64| add(c, scale(s, u));
            let grid = |s0: f64, t0: f64, w1: f64, w2: f64| {
                let mut best = (f64::INFINITY, s0, t0);
                for i in 0..=400 {
                    let s = (s0 + w1 * (i as f64 / 200.0 - 1.0)).clamp(-e1, e1);
                    for j in 0..=400 {
                        let t = (t0 + w2 * (j as f64 / 200.0 - 1.0)).clamp(-e2, e2);
                        let d = norm(sub(at(c1, u1, s), at(c2, u2, t)));
                        if d < best.0 {
                            best = (d, s, t);
                        }
                    }
                }
                best
            };
            let (_, s, t) = grid(0.0, 0.0, e1, e2);
            grid(s, t, e1 / 100.0, e2 / 100.0).0
        };
        for k in 0..300 {
            let x = &xs[12 * k..12 * k + 12];
            let u1 = unit([x[0], x[1], x[2] + 1e-3]);
            let mut u2 = unit([x[3], x[4], x[5] + 1e-3]);
            let c1 = [x[6], x[7], x[8]];
            let mut c2 = [x[9], x[10], x[11]];
            let (e1, mut e2) = (0.5 * (x[0].abs() + 0.1), 0.5 * (x[5].abs() + 0.1));
            match k % 5 {
                1 => u2 = u1,
                2 => u2 = scale(-1.0, u1),
                3 => c2 = add(c1, scale(0.3 * x[3], u1)), // crossing: c2 on the first line
                4 => e2 = 0.0,
                _ => {}
            }
            let d = segment_distance((c1, u1, e1), (c2, u2, e2));
            let m = sampled((c1, u1, e1), (c2, u2, e2));
            assert!(d <= m + 1e-12, "case {k}: {d} above the sampled {m}");
            assert!(
                m - d < 2e-4 * (e1 + e2),
                "case {k}: {d} far below the sampled {m}"
            );
            let swapped = segment_distance((c2, u2, e2), (c1, u1, e1));
            assert!(
                (swapped - d).abs() < 1e-12,
                "case {k}: {d} against {swapped} swapped"
            );
        }
    }

    /// The bounding capsule holds the spheroid: every surface point of the paper's spheroid
    /// (and of flatter and rounder ones) lies within `b` of the axis segment of half-length
    /// `a - b`; and two spheroids are never closer than their capsules, by Lin & Han's
    /// closest points, over random placements, near-touching ones included.
    #[test]
    fn the_capsule_holds_the_spheroid_and_never_overstates_the_gap() {
        for (a, b) in [
            (1.0 / 6.0, 1.0 / 24.0),
            (0.3, 0.05),
            (0.2, 0.15),
            (0.1, 0.1),
        ] {
            let axis = unit([0.3, -0.5, 0.8]);
            let shape = Spheroid::new(a, b).unwrap();
            let xs = noise(2 * 2000, 9, 1.0);
            for k in 0..2000 {
                // a surface point: axial coordinate x, radius b sqrt(1 - x²/a²), any azimuth
                let x = a * xs[2 * k];
                let phi = std::f64::consts::PI * xs[2 * k + 1];
                let r = b * (1.0 - x * x / (a * a)).max(0.0).sqrt();
                let e1 = unit([axis[1], -axis[0], 0.0]);
                let e2 = [
                    axis[1] * e1[2] - axis[2] * e1[1],
                    axis[2] * e1[0] - axis[0] * e1[2],
                    axis[0] * e1[1] - axis[1] * e1[0],
                ];
                let point = add(
                    scale(x, axis),
                    add(scale(r * phi.cos(), e1), scale(r * phi.sin(), e2)),
                );
                let d = segment_distance(([0.0; 3], axis, a - b), (point, axis, 0.0));
                assert!(
                    d <= b * (1.0 + 1e-12),
                    "a = {a}, b = {b}: surface point {d} from the segment"
                );
            }
            let xs = noise(9 * 200, 21, 1.0);
            for k in 0..200 {
                let x = &xs[9 * k..9 * k + 9];
                let (p1, p2) = (
                    unit([x[0], x[1], x[2] + 1e-3]),
                    unit([x[3], x[4], x[5] + 1e-3]),
                );
                let dir = unit([x[6], x[7], x[8] + 1e-3]);
                // centres from just touching (bounding spheres) outward
                let dist = 2.0 * a * (0.3 + 0.8 * (k as f64 / 200.0));
                let c2 = scale(dist, dir);
                let (s1, s2) = (
                    placed(shape, [0.0; 3], Quaternion::from_axis(p1).unwrap()),
                    placed(shape, c2, Quaternion::from_axis(p2).unwrap()),
                );
                let capsule_gap =
                    segment_distance(([0.0; 3], p1, a - b), (c2, p2, a - b)) - 2.0 * b;
                if let Ok(Proximity::Separated(c)) =
                    closest_points(&s1, &s2, None, &ClosestOptions::default())
                {
                    assert!(
                        c.distance >= capsule_gap - 1e-9,
                        "a = {a}, b = {b}, case {k}: gap {} below the capsules' {capsule_gap}",
                        c.distance
                    );
                }
            }
        }
    }

    /// Spheres: the gap is the distance of the centres minus the radii, the normal the line of
    /// centres, the contact point in the middle of the gap; the support test skips a pair
    /// that is far.
    #[test]
    fn the_gap_of_two_spheres_is_exact() {
        let s = Spheroid::new(0.1, 0.1).unwrap();
        let q = Quaternion::from_axis([1.0, 0.0, 0.0]).unwrap();
        let (c1, c2) = ([0.2, 0.1, 0.3], [0.42, 0.13, 0.34]);
        let mut h = PairState::new(PairKey {
            i: 0,
            j: 1,
            image: [0, 0],
        });
        let mut fallbacks = 0;
        let g = pair_gap(
            &placed(s, c1, q),
            &placed(s, c2, q),
            0.05,
            &mut h,
            &mut fallbacks,
        )
        .unwrap();
        let d = sub(c2, c1);
        let dist = norm(d);
        assert!((g.gap - (dist - 0.2)).abs() < 1e-12, "{g:?}");
        for k in 0..3 {
            assert!((g.normal[k] - d[k] / dist).abs() < 1e-6, "{g:?}");
            let mid = c1[k] + d[k] / dist * (0.1 + 0.5 * (dist - 0.2));
            assert!((g.point[k] - mid).abs() < 1e-6, "{g:?}");
        }
        assert_eq!(fallbacks, 0);
        assert_ne!(h.warm, [[0.0; 3]; 2]);
        let far = [0.2 + 0.2 + 0.05 + 1e-9, 0.1, 0.3];
        assert!(
            pair_gap(
                &placed(s, c1, q),
                &placed(s, far, q),
                0.05,
                &mut h,
                &mut fallbacks
            )
            .is_none()
        );
        // overlapping spheres: the fallback along the last normal gives the (negative) gap
        let close = add(c1, scale(0.15 / dist, d));
        let g = pair_gap(
            &placed(s, c1, q),
            &placed(s, close, q),
            0.05,
            &mut h,
            &mut fallbacks,
        )
        .unwrap();
        assert_eq!(fallbacks, 1);
        assert!((g.gap + 0.05).abs() < 1e-6, "{g:?}");
    }
}
