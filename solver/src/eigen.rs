//! The eigen-decomposition of a symmetric 3×3 matrix in closed form, per cell of the
//! log-conformation update ([`crate::logconf`]), four cells at a time ([`crate::lanes`]).
//!
//! The matrix is shifted and scaled, `M = (A − q I)/p` with `q = tr A / 3` and
//! `p² = tr (A − q I)² / 6`, so that its eigenvalues are the roots of the depressed cubic
//! `β³ − 3β − det M = 0`, `2 cos(φ + 2πk/3)` with `φ = acos(det M / 2)/3` (Smith 1961). Of the
//! largest and the smallest, the one farther from the middle eigenvalue is at least √3 from it
//! (the largest where `det M ≥ 0`, the smallest otherwise), whatever the spread of the other
//! two: it is found as the root in `[√3, 2]` of `β³ − 3β − |det M| = 0` by two Newton steps
//! from a cubic fit ([`root`]; no `acos`, no `cos`), and its eigenvector, the longest cross
//! product of two rows of `M − β I`, is well conditioned. The other two are the eigenpairs of
//! the 2×2 restriction of `M` to the plane orthogonal to it, diagonalised by one Jacobi
//! rotation, which is exact to rounding for equal, nearly equal and distinct eigenvalues alike
//! (Eberly's robust variant of the trigonometric solver). No iteration on a tolerance and no
//! branch: every choice (the longest cross product, the basis of the plane, no rotation where
//! the 2×2 block is diagonal, a diagonal matrix, every off-diagonal entry exactly 0 as at
//! `B = I`, being its own decomposition) is a select, so that the group function
//! [`sym_eigen_lanes`] vectorises. `nalgebra::SymmetricEigen` is the reference of the tests.

use crate::conformation::{XX, XY, XZ, YY, YZ, ZZ};
use crate::lanes::{LANES, Lanes, select};

/// Eigenvalues and orthonormal eigenvectors of a symmetric 3×3 matrix: `A = Σ λ_i e_i e_iᵀ`.
/// The order is not sorted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SymEigen {
    /// `λ_i`.
    pub values: [f64; 3],
    /// `e_i` (Cartesian components).
    pub vectors: [[f64; 3]; 3],
}

#[inline(always)]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a` if `c`, else `b`, component by component (selects).
#[inline(always)]
fn pick(c: bool, a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        select(c, a[0], b[0]),
        select(c, a[1], b[1]),
        select(c, a[2], b[2]),
    ]
}

/// `M x` for the symmetric `M` of rows `m`.
#[inline(always)]
fn apply(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    [dot(m[0], x), dot(m[1], x), dot(m[2], x)]
}

/// The eigen-decompositions of a group of [`LANES`] symmetric matrices, component `n` of cell
/// `l` at `a[n][l]`: `(values, vectors)` with `values[i][l]` and `vectors[i][c][l]` cell `l`'s
/// `λ_i` and `e_i[c]` ([`sym_eigen_lane`] per lane, a loop the compiler vectorises).
#[inline(always)]
pub(crate) fn sym_eigen_lanes(a: &[Lanes; 6]) -> ([Lanes; 3], [[Lanes; 3]; 3]) {
    let mut values = [[0.0; LANES]; 3];
    let mut vectors = [[[0.0; LANES]; 3]; 3];
    for l in 0..LANES {
        let mut cell = [0.0; 6];
        for n in 0..6 {
            cell[n] = a[n][l];
        }
        let e = sym_eigen_lane(&cell);
        for i in 0..3 {
            values[i][l] = e.values[i];
            for c in 0..3 {
                vectors[i][c][l] = e.vectors[i][c];
            }
        }
    }
    (values, vectors)
}

/// The eigen-decomposition of the symmetric matrix of components `a` (in the conformation's
/// order `xx, yy, zz, xy, xz, yz`). Finite input gives finite output. The group function
/// [`sym_eigen_lanes`] with `a` in lane 0 (zeros in the others), so that its bits are those of
/// any lane of any group.
pub fn sym_eigen(a: &[f64; 6]) -> SymEigen {
    let mut group = [[0.0; LANES]; 6];
    for (g, &x) in group.iter_mut().zip(a) {
        g[0] = x;
    }
    let (values, vectors) = sym_eigen_lanes(&group);
    SymEigen {
        values: values.map(|v| v[0]),
        vectors: vectors.map(|e| e.map(|c| c[0])),
    }
}

/// The cubic `B[0] + B[1] r + B[2] r² + B[3] r³` nearest (minimax, by Remez exchange) to
/// `β(r) = 2 cos(acos(r)/3)`, the largest root of `β³ − 3β − 2r` for `r` in `[0, 1]`: within
/// 6.6e-5 of it, the start of [`root`].
const B: [f64; 4] = [
    1.732_115_813_387_33,
    0.330_950_589_201_945_6,
    -0.082_140_439_855_705_1,
    0.019_139_043_084_882_096,
];

/// Newton steps of [`root`]: from within 6.6e-5, the error after each is at most
/// `0.87 e²` (`g″/2g′` with `g′ = 3β² − 3 ≥ 6` on `[√3, 2]`): 3.7e-9, then rounding.
const NEWTON_STEPS: usize = 2;

/// The largest root of the depressed cubic `β³ − 3β − 2r = 0`, `0 ≤ r ≤ 1` (in `[√3, 2]`), by
/// [`NEWTON_STEPS`] Newton steps from a cubic fit ([`B`]): no `acos`, no `cos`, no branch. The tests
/// check that one more step changes nothing beyond an ulp and that it is within 2 ulp of
/// `2 cos(acos(r)/3)` over `[0, 1]`.
#[inline(always)]
pub(crate) fn root(r: f64) -> f64 {
    let mut b = (B[0] + B[1] * r) + r * r * (B[2] + B[3] * r);
    for _ in 0..NEWTON_STEPS {
        let b2 = b * b;
        let g = b * (b2 - 3.0) - 2.0 * r;
        let dg = 3.0 * (b2 - 1.0);
        b -= g / dg;
    }
    b
}

/// The eigen-decomposition of one cell of a group: straight-line and branch-free (every choice
/// a select), for the lane loops of [`sym_eigen_lanes`] and `logconf`'s group functions; on
/// its own it is scalar code. Finite input gives finite output.
#[inline(always)]
pub(crate) fn sym_eigen_lane(input: &[f64; 6]) -> SymEigen {
    let off = input[XY] * input[XY] + input[XZ] * input[XZ] + input[YZ] * input[YZ];
    // a diagonal matrix (every off-diagonal entry 0, as at B = I) is its own decomposition,
    // selected at the end; the general path then runs on a harmless stand-in (eigenvalues 2,
    // −1, −1), so that no lane divides by a zero p
    let diagonal = off == 0.0;
    const STAND_IN: [f64; 6] = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
    let mut a = [0.0; 6];
    for n in 0..6 {
        a[n] = select(diagonal, STAND_IN[n], input[n]);
    }
    let off = a[XY] * a[XY] + a[XZ] * a[XZ] + a[YZ] * a[YZ];
    // multiplications by the rounded 1/3 and 1/6, not divisions: a shorter chain
    let q = (a[XX] + a[YY] + a[ZZ]) * (1.0 / 3.0);
    let (dx, dy, dz) = (a[XX] - q, a[YY] - q, a[ZZ] - q);
    // off > 0, so p > 0 (p² ≥ off/3)
    let p = ((dx * dx + dy * dy + dz * dz + 2.0 * off) * (1.0 / 6.0)).sqrt();
    let ip = 1.0 / p;
    let m = [
        [dx * ip, a[XY] * ip, a[XZ] * ip],
        [a[XY] * ip, dy * ip, a[YZ] * ip],
        [a[XZ] * ip, a[YZ] * ip, dz * ip],
    ];
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[1][2])
        - m[0][1] * (m[0][1] * m[2][2] - m[1][2] * m[0][2])
        + m[0][2] * (m[0][1] * m[1][2] - m[1][1] * m[0][2]);
    let r = 0.5 * det;
    let r = select(r > 1.0, 1.0, r);
    let r = select(r < -1.0, -1.0, r);
    // the eigenvalue of M farthest from the middle one: the largest for det ≥ 0, else the
    // smallest (the roots for −r are those for r negated)
    let b = root(r.abs());
    let beta = select(r >= 0.0, b, -b);
    let rows = [
        [m[0][0] - beta, m[0][1], m[0][2]],
        [m[1][0], m[1][1] - beta, m[1][2]],
        [m[2][0], m[2][1], m[2][2] - beta],
    ];
    // the longest of the three cross products (the first of equal ones)
    let c0 = cross(rows[0], rows[1]);
    let c1 = cross(rows[0], rows[2]);
    let c2 = cross(rows[1], rows[2]);
    let (n0, n1, n2) = (dot(c0, c0), dot(c1, c1), dot(c2, c2));
    let take1 = n1 > n0;
    let best = pick(take1, c1, c0);
    let norm = select(take1, n1, n0);
    let take2 = n2 > norm;
    let best = pick(take2, c2, best);
    let norm = select(take2, n2, norm);
    let v = scale(best, 1.0 / norm.sqrt());
    // an orthonormal basis (u, w) of the plane orthogonal to v: (−v₂, 0, v₀) or (0, v₂, −v₁)
    let first = v[0].abs() > v[1].abs();
    let x = select(first, v[0], v[1]);
    let u = [
        select(first, -v[2], 0.0),
        select(first, 0.0, v[2]),
        select(first, v[0], -v[1]),
    ];
    let u = scale(u, 1.0 / (x * x + v[2] * v[2]).sqrt());
    let w = cross(v, u);
    let (mu, mw) = (apply(&m, u), apply(&m, w));
    let (b00, b01, b11) = (dot(u, mu), dot(u, mw), dot(w, mw));
    // one Jacobi rotation of [[b00, b01], [b01, b11]]; none where b01 = 0
    let rotate = b01 != 0.0;
    let theta = (b11 - b00) / (2.0 * select(rotate, b01, 1.0));
    let t = 1.0 / (theta.abs() + (theta * theta + 1.0).sqrt());
    let t = select(theta < 0.0, -t, t);
    let t = select(rotate, t, 0.0);
    let c = select(rotate, 1.0 / (t * t + 1.0).sqrt(), 1.0);
    let s = t * c;
    let e1 = [
        c * u[0] - s * w[0],
        c * u[1] - s * w[1],
        c * u[2] - s * w[2],
    ];
    let e2 = [
        s * u[0] + c * w[0],
        s * u[1] + c * w[1],
        s * u[2] + c * w[2],
    ];
    let mv = apply(&m, v);
    let beta_v = dot(v, mv);
    let values = [
        q + p * beta_v,
        q + p * (b00 - t * b01),
        q + p * (b11 + t * b01),
    ];
    SymEigen {
        values: [
            select(diagonal, input[XX], values[0]),
            select(diagonal, input[YY], values[1]),
            select(diagonal, input[ZZ], values[2]),
        ],
        vectors: [
            pick(diagonal, [1.0, 0.0, 0.0], v),
            pick(diagonal, [0.0, 1.0, 0.0], e1),
            pick(diagonal, [0.0, 0.0, 1.0], e2),
        ],
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, SymmetricEigen};
    use rand_chacha::ChaCha8Rng;
    use rand_core::{RngCore, SeedableRng};

    fn full(a: &[f64; 6]) -> Matrix3<f64> {
        Matrix3::new(
            a[XX], a[XY], a[XZ], a[XY], a[YY], a[YZ], a[XZ], a[YZ], a[ZZ],
        )
    }

    fn reconstruct(e: &SymEigen) -> Matrix3<f64> {
        let mut m = Matrix3::zeros();
        for (l, v) in e.values.iter().zip(&e.vectors) {
            let v = nalgebra::Vector3::new(v[0], v[1], v[2]);
            m += *l * v * v.transpose();
        }
        m
    }

    fn uniform(rng: &mut ChaCha8Rng) -> f64 {
        (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A random rotation (from a random unit quaternion).
    fn rotation(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            uniform(rng) - 0.5,
            uniform(rng) - 0.5,
            uniform(rng) - 0.5,
            uniform(rng) - 0.5,
        ));
        *q.to_rotation_matrix().matrix()
    }

    fn components(m: &Matrix3<f64>) -> [f64; 6] {
        [
            m[(0, 0)],
            m[(1, 1)],
            m[(2, 2)],
            m[(0, 1)],
            m[(0, 2)],
            m[(1, 2)],
        ]
    }

    /// Checks `e` against nalgebra on `a`: eigenvalues (sorted) within `tol·‖A‖`, the
    /// reconstruction within `tol·‖A‖`, orthonormal vectors within `tol`, and each vector
    /// an eigenvector (`|A e − λ e| ≤ tol·‖A‖`). Returns the worst relative deviation.
    fn check(a: &[f64; 6], tol: f64) -> f64 {
        let e = sym_eigen(a);
        let m = full(a);
        let norm = m.norm().max(f64::MIN_POSITIVE);
        let reference = SymmetricEigen::new(m);
        let mut ours = e.values;
        ours.sort_by(f64::total_cmp);
        let mut theirs = [
            reference.eigenvalues[0],
            reference.eigenvalues[1],
            reference.eigenvalues[2],
        ];
        theirs.sort_by(f64::total_cmp);
        let mut worst: f64 = 0.0;
        for (x, y) in ours.iter().zip(&theirs) {
            worst = worst.max((x - y).abs() / norm);
        }
        worst = worst.max((reconstruct(&e) - m).norm() / norm);
        for i in 0..3 {
            let vi = nalgebra::Vector3::from(e.vectors[i]);
            worst = worst.max((m * vi - e.values[i] * vi).norm() / norm);
            for j in 0..3 {
                let vj = nalgebra::Vector3::from(e.vectors[j]);
                let expected = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((vi.dot(&vj) - expected).abs());
            }
        }
        assert!(
            worst <= tol,
            "deviation {worst:e} > {tol:e} for {a:?}: {e:?}"
        );
        worst
    }

    #[test]
    fn random_spd_matrices_match_nalgebra() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let mut worst: f64 = 0.0;
        for _ in 0..20_000 {
            let r = rotation(&mut rng);
            // eigenvalues spread over decades, as log B's are exponents of them
            let l = [0, 1, 2].map(|_| (20.0 * (uniform(&mut rng) - 0.5)).exp());
            let a = r * Matrix3::from_diagonal(&nalgebra::Vector3::from(l)) * r.transpose();
            worst = worst.max(check(&components(&a), 1e-13));
        }
        println!("worst relative deviation over 20 000 random SPD matrices: {worst:e}");
    }

    #[test]
    fn degenerate_and_nearly_degenerate_spectra_are_exact_to_rounding() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut worst: f64 = 0.0;
        for gap in [0.0, 1e-15, 1e-12, 1e-8, 1e-4, 1e-2] {
            for _ in 0..2_000 {
                let r = rotation(&mut rng);
                let base = 0.1 + 10.0 * uniform(&mut rng);
                // two equal (or nearly), and all three equal (or nearly)
                for l in [
                    [base, base * (1.0 + gap), 3.0 * base],
                    [base, base * (1.0 + gap), base * (1.0 - gap)],
                    [base * 0.2, base, base * (1.0 + gap)],
                ] {
                    let a = r * Matrix3::from_diagonal(&nalgebra::Vector3::from(l)) * r.transpose();
                    worst = worst.max(check(&components(&a), 1e-13));
                }
            }
        }
        println!("worst relative deviation, degenerate spectra: {worst:e}");
        // exactly diagonal, the identity, and zero: their own decomposition
        for a in [
            [2.0, 3.0, 5.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            [0.0; 6],
        ] {
            let e = sym_eigen(&a);
            assert_eq!(e.values, [a[0], a[1], a[2]]);
            check(&a, 0.0);
        }
        // a multiple of the identity plus a tiny off-diagonal part, and indefinite matrices
        for a in [
            [1.0, 1.0, 1.0, 1e-300, 0.0, 0.0],
            [1.0, 1.0, 1.0, 1e-9, -1e-9, 1e-9],
            [-3.0, 0.5, 2.0, 1.0, -0.25, 4.0],
            [1e6, 1e-6, 1.0, 1e2, 1e-3, -1e-1],
        ] {
            check(&a, 1e-13);
        }
    }

    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64).abs_diff(b.to_bits() as i64)
    }

    #[test]
    fn the_cubic_root_is_converged_and_matches_the_trigonometric_form() {
        let n = 1_000_000;
        let (mut step, mut trig) = ((0, 0.0), (0, 0.0));
        for i in 0..=n {
            let r = i as f64 / n as f64;
            let b = root(r);
            let b2 = b * b;
            let next = b - (b * (b2 - 3.0) - 2.0 * r) / (3.0 * (b2 - 1.0));
            let d = ulps(b, next);
            if d > step.0 {
                step = (d, r);
            }
            let d = ulps(b, 2.0 * (r.acos() / 3.0).cos());
            if d > trig.0 {
                trig = (d, r);
            }
        }
        println!(
            "root: one more Newton step moves it by at most {} ulp (r = {}); at most {} ulp \
             from 2 cos(acos(r)/3) (r = {})",
            step.0, step.1, trig.0, trig.1
        );
        assert!(step.0 <= 1, "not converged at r = {}", step.1);
        assert!(
            trig.0 <= 2,
            "{} ulp from the trigonometric root at r = {}",
            trig.0,
            trig.1
        );
        assert_eq!(root(1.0), 2.0);
    }

    /// A cell's bits do not depend on its lane, on the other lanes of its group or on the
    /// instruction set of the copy that computes it ([`crate::simd::vectorized`]).
    #[test]
    fn a_matrix_has_the_same_bits_in_any_lane_and_either_instruction_set() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut cells: Vec<[f64; 6]> = (0..4_000)
            .map(|_| {
                let r = rotation(&mut rng);
                let l = [0, 1, 2].map(|_| 40.0 * (uniform(&mut rng) - 0.5));
                components(
                    &(r * Matrix3::from_diagonal(&nalgebra::Vector3::from(l)) * r.transpose()),
                )
            })
            .collect();
        // diagonal matrices and zero between them, so that groups mix the two paths
        for i in (0..cells.len()).step_by(3) {
            let c = &mut cells[i];
            c[XY] = 0.0;
            c[XZ] = 0.0;
            c[YZ] = 0.0;
        }
        cells[7] = [0.0; 6];
        let one: Vec<SymEigen> = cells.iter().map(sym_eigen).collect();
        let bits = |e: &SymEigen| {
            let mut b = e.values.map(f64::to_bits).to_vec();
            b.extend(e.vectors.iter().flat_map(|v| v.map(f64::to_bits)));
            b
        };
        for shift in 0..LANES {
            for (g, chunk) in cells[shift..].chunks(LANES).enumerate() {
                let mut group = [[0.0; LANES]; 6];
                for (l, c) in chunk.iter().enumerate() {
                    for n in 0..6 {
                        group[n][l] = c[n];
                    }
                }
                let plain = sym_eigen_lanes(&group);
                let wide = crate::simd::vectorized(
                    #[inline(always)]
                    || sym_eigen_lanes(&group),
                );
                for (l, _) in chunk.iter().enumerate() {
                    let i = shift + g * LANES + l;
                    for (values, vectors) in [plain, wide] {
                        let e = SymEigen {
                            values: values.map(|v| v[l]),
                            vectors: vectors.map(|e| e.map(|c| c[l])),
                        };
                        assert_eq!(bits(&e), bits(&one[i]), "cell {i} in lane {l}");
                    }
                }
            }
        }
    }
}
