//! Small 3-vector and 3×3 helpers on plain arrays (row-major matrices).
//!
//! Kept hand-rolled although the solver depends on nalgebra (`closest.rs` uses it): nalgebra's
//! Cholesky solve, its quaternion product and its quaternion rotation round in another order
//! than these helpers and `quaternion.rs` (compared bit for bit on 10 000 random inputs, they
//! differed on about a third, most and nearly all of them), so moving the particle stages onto
//! them would change the particle trajectories in the last bits; `add`, `dot`, `cross` and
//! `mat_vec` agreed bit for bit, but moving only those buys nothing.

use super::{Mat3, Vec3};

#[inline]
pub(crate) fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub(crate) fn scale(s: f64, a: Vec3) -> Vec3 {
    [s * a[0], s * a[1], s * a[2]]
}

#[inline]
pub(crate) fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
pub(crate) fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// `M x`.
#[inline]
pub(crate) fn mat_vec(m: &Mat3, x: Vec3) -> Vec3 {
    [dot(m[0], x), dot(m[1], x), dot(m[2], x)]
}

/// `Mᵀ x`.
#[inline]
pub(crate) fn mat_t_vec(m: &Mat3, x: Vec3) -> Vec3 {
    [
        m[0][0] * x[0] + m[1][0] * x[1] + m[2][0] * x[2],
        m[0][1] * x[0] + m[1][1] * x[1] + m[2][1] * x[2],
        m[0][2] * x[0] + m[1][2] * x[1] + m[2][2] * x[2],
    ]
}

/// `Aᵀ diag(d) A`: a body-frame diagonal tensor expressed in the space frame when `A` maps
/// space → body.
pub(crate) fn congruence_diag(a: &Mat3, d: Vec3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[k][i] * d[k] * a[k][j]).sum();
        }
    }
    m
}

/// Solves `M x = r` for a symmetric positive definite `M` by Cholesky (`M = L Lᵀ`); `None`
/// if a pivot is not positive (the matrix is not SPD to working precision).
pub(crate) fn solve_spd(m: &Mat3, r: Vec3) -> Option<Vec3> {
    let mut l = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let s: f64 = m[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                // Refuses zero, negative and NaN pivots.
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; 3];
    for i in 0..3 {
        y[i] = (r[i] - (0..i).map(|k| l[i][k] * y[k]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0; 3];
    for i in (0..3).rev() {
        x[i] = (y[i] - (i + 1..3).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_an_spd_system() {
        let m = [[4.0, 1.0, 0.5], [1.0, 3.0, -0.2], [0.5, -0.2, 2.0]];
        let x = [0.3, -1.2, 2.5];
        let r = mat_vec(&m, x);
        let y = solve_spd(&m, r).unwrap();
        for i in 0..3 {
            assert!((x[i] - y[i]).abs() < 1e-14, "{x:?} vs {y:?}");
        }
        assert!(solve_spd(&[[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], r).is_none());
    }

    #[test]
    fn congruence_matches_explicit_product() {
        // A rotation about z by 0.7 and a diagonal tensor.
        let (s, c) = 0.7f64.sin_cos();
        let a = [[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]];
        let d = [1.0, 2.0, 3.0];
        let m = congruence_diag(&a, d);
        // Mx = Aᵀ(d ∘ (A x)).
        let x = [0.2, -0.4, 0.9];
        let ax = mat_vec(&a, x);
        let want = mat_t_vec(&a, [d[0] * ax[0], d[1] * ax[1], d[2] * ax[2]]);
        let got = mat_vec(&m, x);
        for i in 0..3 {
            assert!((want[i] - got[i]).abs() < 1e-15);
        }
    }
}
