//! The eigen-decomposition of a symmetric 3×3 matrix in closed form, per cell of the
//! log-conformation update ([`crate::logconf`]).
//!
//! The matrix is shifted and scaled, `M = (A − q I)/p` with `q = tr A / 3` and
//! `p² = tr (A − q I)² / 6`, so that its eigenvalues are `2 cos(φ + 2πk/3)`,
//! `φ = acos(det M / 2)/3` (Smith 1961). Of the largest and the smallest, the one farther from
//! the middle eigenvalue is at least √3 from it (the largest where `det M ≥ 0`, the smallest
//! otherwise), whatever the spread of the other two: its eigenvector, the longest cross
//! product of two rows of `M − β I`, is well conditioned. The other two are the eigenpairs of
//! the 2×2 restriction of `M` to the plane orthogonal to it, diagonalised by one Jacobi
//! rotation, which is exact to rounding for equal, nearly equal and distinct eigenvalues alike
//! (Eberly's robust variant of the trigonometric solver). No iteration and no branch on a
//! tolerance: a diagonal matrix (every off-diagonal entry exactly 0, as at `B = I`) is its own
//! decomposition. `nalgebra::SymmetricEigen` is the reference of the tests.

use crate::conformation::{XX, XY, XZ, YY, YZ, ZZ};

/// Eigenvalues and orthonormal eigenvectors of a symmetric 3×3 matrix: `A = Σ λ_i e_i e_iᵀ`.
/// The order is not sorted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SymEigen {
    /// `λ_i`.
    pub values: [f64; 3],
    /// `e_i` (Cartesian components).
    pub vectors: [[f64; 3]; 3],
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `M x` for the symmetric `M` of rows `m`.
fn apply(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    [dot(m[0], x), dot(m[1], x), dot(m[2], x)]
}

/// The eigen-decomposition of the symmetric matrix of components `a` (in the conformation's
/// order `xx, yy, zz, xy, xz, yz`). Finite input gives finite output.
#[inline]
pub fn sym_eigen(a: &[f64; 6]) -> SymEigen {
    let off = a[XY] * a[XY] + a[XZ] * a[XZ] + a[YZ] * a[YZ];
    if off == 0.0 {
        return SymEigen {
            values: [a[XX], a[YY], a[ZZ]],
            vectors: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
    }
    let q = (a[XX] + a[YY] + a[ZZ]) / 3.0;
    let (dx, dy, dz) = (a[XX] - q, a[YY] - q, a[ZZ] - q);
    // off > 0, so p > 0 (p² ≥ off/3)
    let p = ((dx * dx + dy * dy + dz * dz + 2.0 * off) / 6.0).sqrt();
    let ip = 1.0 / p;
    let m = [
        [dx * ip, a[XY] * ip, a[XZ] * ip],
        [a[XY] * ip, dy * ip, a[YZ] * ip],
        [a[XZ] * ip, a[YZ] * ip, dz * ip],
    ];
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[1][2])
        - m[0][1] * (m[0][1] * m[2][2] - m[1][2] * m[0][2])
        + m[0][2] * (m[0][1] * m[1][2] - m[1][1] * m[0][2]);
    let r = (0.5 * det).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    // the eigenvalue of M farthest from the middle one: the largest for det ≥ 0
    let beta = if r >= 0.0 {
        2.0 * phi.cos()
    } else {
        2.0 * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos()
    };
    let rows = [
        [m[0][0] - beta, m[0][1], m[0][2]],
        [m[1][0], m[1][1] - beta, m[1][2]],
        [m[2][0], m[2][1], m[2][2] - beta],
    ];
    let candidates = [
        cross(rows[0], rows[1]),
        cross(rows[0], rows[2]),
        cross(rows[1], rows[2]),
    ];
    let mut best = candidates[0];
    let mut norm = dot(best, best);
    for c in &candidates[1..] {
        let n = dot(*c, *c);
        if n > norm {
            best = *c;
            norm = n;
        }
    }
    let v = scale(best, 1.0 / norm.sqrt());
    // an orthonormal basis (u, w) of the plane orthogonal to v
    let u = if v[0].abs() > v[1].abs() {
        scale([-v[2], 0.0, v[0]], 1.0 / (v[0] * v[0] + v[2] * v[2]).sqrt())
    } else {
        scale([0.0, v[2], -v[1]], 1.0 / (v[1] * v[1] + v[2] * v[2]).sqrt())
    };
    let w = cross(v, u);
    let (mu, mw) = (apply(&m, u), apply(&m, w));
    let (b00, b01, b11) = (dot(u, mu), dot(u, mw), dot(w, mw));
    // one Jacobi rotation of [[b00, b01], [b01, b11]]
    let (t, c) = if b01 == 0.0 {
        (0.0, 1.0)
    } else {
        let theta = (b11 - b00) / (2.0 * b01);
        let t = 1.0 / (theta.abs() + (theta * theta + 1.0).sqrt());
        let t = if theta < 0.0 { -t } else { t };
        (t, 1.0 / (t * t + 1.0).sqrt())
    };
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
    SymEigen {
        values: [
            q + p * beta_v,
            q + p * (b00 - t * b01),
            q + p * (b11 + t * b01),
        ],
        vectors: [v, e1, e2],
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
}
