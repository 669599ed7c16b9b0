//! Orientation by unit quaternions, with the corrected convention of solver.md §6 (the paper's
//! eqs. 13–14 with the sign of entry (1,3) of eq. 13 fixed).
//!
//! `q = (q1, q2, q3, q4)` with `q4` the scalar part (Evans/Rapaport ordering).
//!
//! * [`Quaternion::a_matrix`] is `A(q)` of the paper's eq. 14. It maps **space → body**:
//!   `x_body = A x_space`; body → space is `Aᵀ`.
//! * The particle axis (body `e1`) in space is `p = Aᵀ e1`, the first row of `A`:
//!   `p = 2 (q1² + q4² − ½, q1q2 + q3q4, q1q3 − q2q4)` ([`Quaternion::axis`]).
//! * Kinematics (corrected eq. 13, [`Quaternion::rate`]):
//!   ```text
//!   d/dt (q1,q2,q3,q4)ᵀ = ½ [[ q4, −q3,  q2, q1],
//!                            [ q3,  q4, −q1, q2],
//!                            [−q2,  q1,  q4, q3],
//!                            [−q1, −q2, −q3, q4]] (ω_bx, ω_by, ω_bz, 0)ᵀ,   ω_b = A ω_space.
//!   ```
//!
//! **Product form (derived here, tested in this module).** Write a quaternion as `(v, s)` and the
//! Hamilton product `(v1, s1) ⊗ (v2, s2) = (s1 v2 + s2 v1 + v1 × v2, s1 s2 − v1·v2)`. Row by row,
//! the matrix above is `W(q)(ω, 0) = q ⊗ (ω, 0)`, so `dq/dt = ½ q ⊗ (ω_b, 0)`. The Hamilton
//! rotation `R(q)`, `(R x, 0) = q ⊗ (x, 0) ⊗ q*`, is `R = Aᵀ` (compare eq. 14 entry by entry),
//! hence `q ⊗ (A ω, 0) = q ⊗ (Rᵀ ω, 0) = (ω, 0) ⊗ q` and
//! `dq/dt = ½ (ω_space, 0) ⊗ q`. For `ω_space` constant over `[t, t + Δt]` the exact solution is
//! `q(t + Δt) = e ⊗ q(t)` with `e = (sin(θ/2) ω̂, cos(θ/2))`, `θ = |ω_space| Δt`
//! ([`Quaternion::rotated_space`]). With `ω` evaluated at `t + Δt/2` this increment is a
//! second-order integrator ([`Quaternion::advance_midpoint`]; solver.md §2.3 step 8 uses
//! `ω^{n+½} = (ωⁿ + ωⁿ⁺¹)/2`).

use super::linalg::{add, cross, dot, norm, scale};
use super::{Mat3, Vec3};
use serde::{Deserialize, Serialize};

/// A unit quaternion `(q1, q2, q3, q4)`, `q4` the scalar part (solver.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// Components `(q1, q2, q3, q4)`; `q4` is the scalar part.
    pub q: [f64; 4],
}

impl Default for Quaternion {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// Hamilton product `a ⊗ b` in the scalar-last layout.
#[inline]
fn product(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let (va, sa) = ([a[0], a[1], a[2]], a[3]);
    let (vb, sb) = ([b[0], b[1], b[2]], b[3]);
    let v = add(add(scale(sa, vb), scale(sb, va)), cross(va, vb));
    [v[0], v[1], v[2], sa * sb - dot(va, vb)]
}

/// The unit quaternion `(sin(θ/2) ω̂, cos(θ/2))` of a rotation by `θ = |ω| dt` about `ω̂`.
#[inline]
fn increment(omega: Vec3, dt: f64) -> [f64; 4] {
    let w = norm(omega);
    let half = 0.5 * w * dt;
    // sin(half)/w without the 0/0 at w = 0 (series to O(half⁴), exact to round-off below 1e-4).
    let s = if half.abs() < 1e-4 {
        0.5 * dt * (1.0 - half * half / 6.0)
    } else {
        half.sin() / w
    };
    [s * omega[0], s * omega[1], s * omega[2], half.cos()]
}

impl Quaternion {
    /// No rotation: the body frame is the space frame, `p = e1`.
    pub const IDENTITY: Self = Self {
        q: [0.0, 0.0, 0.0, 1.0],
    };

    /// `q / |q|`; `None` if `q` is zero or not finite.
    pub fn normalized(q: [f64; 4]) -> Option<Self> {
        let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
        if n.is_finite() && n > 0.0 {
            Some(Self {
                q: q.map(|c| c / n),
            })
        } else {
            None
        }
    }

    /// Divides by the norm (undoes the round-off drift of a step). A unit quaternion stays
    /// unit to round-off.
    pub fn renormalize(&mut self) {
        let n = self.q.iter().map(|c| c * c).sum::<f64>().sqrt();
        self.q = self.q.map(|c| c / n);
    }

    /// An orientation whose axis is `p` (normalised here): the shortest-arc rotation taking `e1`
    /// to `p̂`, `q ∝ (e1 × p̂, 1 + e1·p̂)`; for `p̂ = −e1`, the half turn about `e3`. `None` if `p`
    /// is zero or not finite. The spin about the axis is therefore fixed by this choice (the
    /// body y axis of the result is the rotated `e2`).
    pub fn from_axis(p: Vec3) -> Option<Self> {
        let n = norm(p);
        if !(n.is_finite() && n > 0.0) {
            return None;
        }
        let p = scale(1.0 / n, p);
        // 1 + p_x, without the cancellation near p = −e1: 1 + p_x = (p_y² + p_z²)/(1 − p_x).
        let t = p[1] * p[1] + p[2] * p[2];
        let s = if p[0] >= 0.0 {
            1.0 + p[0]
        } else {
            t / (1.0 - p[0])
        };
        if s == 0.0 {
            return Some(Self {
                q: [0.0, 0.0, 1.0, 0.0],
            });
        }
        // e1 × p = (0, −p_z, p_y).
        Self::normalized([0.0, -p[2], p[1], s])
    }

    /// `A(q)` of the paper's eq. 14: space → body (`x_body = A x_space`), orthogonal, det 1.
    pub fn a_matrix(&self) -> Mat3 {
        let [q1, q2, q3, q4] = self.q;
        [
            [
                2.0 * (q1 * q1 + q4 * q4 - 0.5),
                2.0 * (q1 * q2 + q3 * q4),
                2.0 * (q1 * q3 - q2 * q4),
            ],
            [
                2.0 * (q1 * q2 - q3 * q4),
                2.0 * (q2 * q2 + q4 * q4 - 0.5),
                2.0 * (q2 * q3 + q1 * q4),
            ],
            [
                2.0 * (q1 * q3 + q2 * q4),
                2.0 * (q2 * q3 - q1 * q4),
                2.0 * (q3 * q3 + q4 * q4 - 0.5),
            ],
        ]
    }

    /// The particle axis in space, `p = Aᵀ e1` (first row of `A`), solver.md §6.
    pub fn axis(&self) -> Vec3 {
        let [q1, q2, q3, q4] = self.q;
        [
            2.0 * (q1 * q1 + q4 * q4 - 0.5),
            2.0 * (q1 * q2 + q3 * q4),
            2.0 * (q1 * q3 - q2 * q4),
        ]
    }

    /// A space-frame vector in the body frame, `A x`.
    pub fn to_body(&self, x: Vec3) -> Vec3 {
        super::linalg::mat_vec(&self.a_matrix(), x)
    }

    /// A body-frame vector in the space frame, `Aᵀ s`.
    pub fn to_space(&self, s: Vec3) -> Vec3 {
        super::linalg::mat_t_vec(&self.a_matrix(), s)
    }

    /// `dq/dt = ½ W(q) (ω_b, 0)ᵀ`, the corrected eq. 13 of solver.md §6, for the
    /// **body-frame** angular velocity `ω_b = A ω_space`.
    pub fn rate(&self, omega_body: Vec3) -> [f64; 4] {
        let [q1, q2, q3, q4] = self.q;
        let [wx, wy, wz] = omega_body;
        [
            0.5 * (q4 * wx - q3 * wy + q2 * wz),
            0.5 * (q3 * wx + q4 * wy - q1 * wz),
            0.5 * (-q2 * wx + q1 * wy + q4 * wz),
            0.5 * (-q1 * wx - q2 * wy - q3 * wz),
        ]
    }

    /// The exact solution of eq. 13 after `dt` for a constant **space-frame** angular velocity:
    /// `e ⊗ q`, `e = (sin(θ/2) ω̂, cos(θ/2))`, `θ = |ω| dt` (module docs), renormalised.
    pub fn rotated_space(&self, omega_space: Vec3, dt: f64) -> Self {
        let mut r = Self {
            q: product(increment(omega_space, dt), self.q),
        };
        r.renormalize();
        r
    }

    /// The exact solution of eq. 13 after `dt` for a constant **body-frame** angular velocity:
    /// `q ⊗ e` (since `dq/dt = ½ q ⊗ (ω_b, 0)`), renormalised.
    pub fn rotated_body(&self, omega_body: Vec3, dt: f64) -> Self {
        let mut r = Self {
            q: product(self.q, increment(omega_body, dt)),
        };
        r.renormalize();
        r
    }

    /// One explicit midpoint (RK2) step of `dq/dt = ½ (ω(q), 0) ⊗ q` for an orientation-
    /// dependent space-frame angular velocity `omega(q)`: `q½ = rotated_space(ω(qⁿ), Δt/2)`,
    /// `qⁿ⁺¹ = rotated_space(ω(q½), Δt)`. Second order; each sub-step is an exact rotation, so
    /// `q` stays unit and `A` orthogonal to round-off.
    pub fn advance_midpoint(&self, dt: f64, mut omega: impl FnMut(&Self) -> Vec3) -> Self {
        let half = self.rotated_space(omega(self), 0.5 * dt);
        self.rotated_space(omega(&half), dt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q_of(seed: u64) -> Quaternion {
        // Deterministic pseudo-random components in (−1, 1).
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        Quaternion::normalized([next(), next(), next(), next()]).unwrap()
    }

    /// `W(q)(ω, 0) = q ⊗ (ω, 0)`: the matrix of eq. 13 is the Hamilton product (module docs).
    #[test]
    fn rate_is_half_the_right_product() {
        for seed in 1..20 {
            let q = q_of(seed);
            let w = q_of(seed + 100).axis();
            let r = q.rate(w);
            let p = product(q.q, [w[0], w[1], w[2], 0.0]);
            for i in 0..4 {
                assert!((r[i] - 0.5 * p[i]).abs() < 1e-15);
            }
        }
    }

    /// The Hamilton rotation of `q` is `Aᵀ`: `q ⊗ (x, 0) ⊗ q* = (Aᵀ x, 0)`.
    #[test]
    fn hamilton_rotation_is_a_transpose() {
        for seed in 1..20 {
            let q = q_of(seed);
            let x = [0.3, -0.7, 1.1];
            let conj = [-q.q[0], -q.q[1], -q.q[2], q.q[3]];
            let r = product(product(q.q, [x[0], x[1], x[2], 0.0]), conj);
            let want = q.to_space(x);
            for i in 0..3 {
                assert!((r[i] - want[i]).abs() < 1e-14);
            }
            assert!(r[3].abs() < 1e-14);
        }
    }
}
