//! The particle sub-problem of the DF/FD step (solver.md §2.3 steps 4–5; the paper's eqs.
//! 9–11).
//!
//! With `g_l = ũ_l − Δt f_lⁿ` at the nodes (`ũ_l = u*(X_lⁿ)`, `r_l = X_l − X`):
//!
//! * `ρ_r = 1` ([`RigidBody::project`]): the L² projection of `g` onto rigid motions,
//!   `Uⁿ⁺¹ = (1/V_d)[Σ ΔV_l g_l + Δt F_c]`, `ωⁿ⁺¹ = J_d⁻¹[Σ ΔV_l r_l × g_l + Δt T_c]`,
//!   `V_d = Σ ΔV_l`, `J_d = Σ ΔV_l (|r_l|² I − r_l r_lᵀ)`.
//! * general `ρ_r` ([`RigidBody::advance`]; eqs. 9–10 multiplied by Δt):
//!   `ρ_r V Uⁿ⁺¹ = (ρ_r − 1) V Uⁿ + Σ ΔV_l g_l + Δt F_c`,
//!   `ρ_r J ωⁿ⁺¹ = (ρ_r − 1)[J ωⁿ − Δt ωⁿ × (J ωⁿ)] + Σ ΔV_l r_l × g_l + Δt T_c`,
//!   with `V`, `J` the discrete ([`RigidBody::discrete`]) or analytic
//!   ([`RigidBody::analytic`]) values.
//! * the new multiplier (eq. 11, [`update_multiplier`]):
//!   `f_lⁿ⁺¹ = (Uⁿ⁺¹ + ωⁿ⁺¹ × r_l − ũ_l)/Δt + f_lⁿ`.
//!
//! solver.md recommends the discrete `V_d`, `J_d` of the node quadrature: then a field that is
//! rigid at the nodes is reproduced exactly and the projection is idempotent.

use super::ellipsoid::Spheroid;
use super::linalg::{add, cross, mat_vec, scale, solve_spd, sub};
use super::quaternion::Quaternion;
use super::{Mat3, Vec3};
use serde::{Deserialize, Serialize};

/// A rigid-body velocity: translation of the centre and angular velocity (space frame).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RigidMotion {
    /// Velocity of the centre `U`.
    pub velocity: Vec3,
    /// Angular velocity `ω` (space frame).
    pub omega: Vec3,
}

impl RigidMotion {
    /// The rigid velocity `U + ω × r` at the offset `r` from the centre.
    #[inline]
    pub fn at(&self, r: Vec3) -> Vec3 {
        add(self.velocity, cross(self.omega, r))
    }
}

/// Collision impulses over the step, `Δt F_c` and `Δt T_c` (solver.md §2.3 step 4, §5.4);
/// zero without contact.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Impulse {
    /// `Δt F_c` (space frame).
    pub force: Vec3,
    /// `Δt T_c` about the centre (space frame).
    pub torque: Vec3,
}

/// Why the rigid-body sub-problem cannot be formed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigidError {
    /// The volume is not positive or not finite.
    #[error("volume {0} is not positive")]
    Volume(f64),
    /// The inertia tensor is not symmetric positive definite (e.g. all nodes on one line).
    #[error("inertia tensor is not positive definite: {0:?}")]
    Inertia(Mat3),
}

/// `Σ_l ΔV_l g_l` and `Σ_l ΔV_l r_l × g_l` (force and torque moments of a node field), summed in
/// node order.
pub fn moments(r: &[Vec3], dv: &[f64], g: &[Vec3]) -> (Vec3, Vec3) {
    assert_eq!(r.len(), g.len(), "one vector per node");
    assert_eq!(r.len(), dv.len(), "one weight per node");
    let mut f = [0.0; 3];
    let mut t = [0.0; 3];
    for ((&r, &d), &g) in r.iter().zip(dv).zip(g) {
        f = add(f, scale(d, g));
        t = add(t, scale(d, cross(r, g)));
    }
    (f, t)
}

/// Discrete inertia `J_d = Σ_l ΔV (|r_l|² I − r_l r_lᵀ)` for equal weights `ΔV`.
pub fn discrete_inertia(r: &[Vec3], dv: f64) -> Mat3 {
    let mut j = [[0.0; 3]; 3];
    for &r in r {
        add_inertia(&mut j, r, dv);
    }
    j
}

/// `j += d (|r|² I − r rᵀ)`, the diagonal as `d (r_b² + r_c²)` (no cancellation).
#[inline]
fn add_inertia(j: &mut Mat3, r: Vec3, d: f64) {
    let sq = [r[0] * r[0], r[1] * r[1], r[2] * r[2]];
    j[0][0] += d * (sq[1] + sq[2]);
    j[1][1] += d * (sq[0] + sq[2]);
    j[2][2] += d * (sq[0] + sq[1]);
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        let o = -d * r[a] * r[b];
        j[a][b] += o;
        j[b][a] += o;
    }
}

/// Discrete inertia `J_d = Σ_l ΔV_l (|r_l|² I − r_l r_lᵀ)` for per-node weights.
pub fn discrete_inertia_weighted(r: &[Vec3], dv: &[f64]) -> Mat3 {
    assert_eq!(r.len(), dv.len(), "one weight per node");
    let mut j = [[0.0; 3]; 3];
    for (&r, &d) in r.iter().zip(dv) {
        add_inertia(&mut j, r, d);
    }
    j
}

/// Volume and (space-frame) inertia of a particle at one orientation: the operator of the
/// rigid-body sub-problem.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBody {
    /// Volume `V` (or `V_d`).
    pub volume: f64,
    /// Space-frame inertia `J` (or `J_d`) about the centre, symmetric.
    pub inertia: Mat3,
}

impl RigidBody {
    /// From a volume and a symmetric positive definite inertia.
    pub fn new(volume: f64, inertia: Mat3) -> Result<Self, RigidError> {
        if !(volume.is_finite() && volume > 0.0) {
            return Err(RigidError::Volume(volume));
        }
        if solve_spd(&inertia, [1.0, 0.0, 0.0]).is_none() {
            return Err(RigidError::Inertia(inertia));
        }
        Ok(Self { volume, inertia })
    }

    /// The discrete `V_d = Σ ΔV_l`, `J_d = Σ ΔV_l (|r_l|² I − r_l r_lᵀ)` of the nodes at the
    /// space-frame offsets `r` (solver.md §2.3 step 4, the recommended choice).
    pub fn discrete(r: &[Vec3], dv: &[f64]) -> Result<Self, RigidError> {
        Self::new(dv.iter().sum(), discrete_inertia_weighted(r, dv))
    }

    /// The analytic `V` and `J = Aᵀ J_body A` of the spheroid at orientation `q`.
    pub fn analytic(shape: &Spheroid, q: &Quaternion) -> Result<Self, RigidError> {
        Self::new(shape.volume(), shape.inertia_space(q))
    }

    /// `J⁻¹ t`.
    fn solve(&self, t: Vec3) -> Vec3 {
        // SPD was checked on construction; a failure here would be a broken invariant.
        solve_spd(&self.inertia, t).expect("inertia checked positive definite")
    }

    /// The `ρ_r = 1` sub-problem: `U = (Σ ΔV_l g_l + Δt F_c)/V`,
    /// `ω = J⁻¹ (Σ ΔV_l r_l × g_l + Δt T_c)`. With the discrete `V_d`, `J_d` and no impulse this
    /// is the L² projection of `g` onto rigid motions.
    pub fn project(&self, r: &[Vec3], dv: &[f64], g: &[Vec3], impulse: Impulse) -> RigidMotion {
        let (f, t) = moments(r, dv, g);
        RigidMotion {
            velocity: scale(1.0 / self.volume, add(f, impulse.force)),
            omega: self.solve(add(t, impulse.torque)),
        }
    }

    /// The general-`ρ_r` sub-problem (paper eqs. 9–10 times Δt, solver.md §2.3 step 4):
    /// `ρ_r V Uⁿ⁺¹ = (ρ_r − 1) V Uⁿ + Σ ΔV_l g_l + Δt F_c` and
    /// `ρ_r J ωⁿ⁺¹ = (ρ_r − 1)[J ωⁿ − Δt ωⁿ × (J ωⁿ)] + Σ ΔV_l r_l × g_l + Δt T_c`.
    /// For `ρ_r = 1` it is [`RigidBody::project`].
    pub fn advance(
        &self,
        rho_r: f64,
        previous: &RigidMotion,
        dt: f64,
        r: &[Vec3],
        dv: &[f64],
        g: &[Vec3],
        impulse: Impulse,
    ) -> RigidMotion {
        let (f, t) = moments(r, dv, g);
        let e = rho_r - 1.0;
        let p = add(
            scale(e * self.volume, previous.velocity),
            add(f, impulse.force),
        );
        let jw = mat_vec(&self.inertia, previous.omega);
        let l = add(
            scale(e, sub(jw, scale(dt, cross(previous.omega, jw)))),
            add(t, impulse.torque),
        );
        RigidMotion {
            velocity: scale(1.0 / (rho_r * self.volume), p),
            omega: scale(1.0 / rho_r, self.solve(l)),
        }
    }
}

/// The node field `g_l = ũ_l − Δt f_lⁿ` of the particle sub-problem, into `out`.
pub fn forcing_target(u_tilde: &[Vec3], f: &[Vec3], dt: f64, out: &mut [Vec3]) {
    assert_eq!(u_tilde.len(), f.len(), "one multiplier per node");
    assert_eq!(out.len(), f.len(), "one output per node");
    for ((o, &u), &f) in out.iter_mut().zip(u_tilde).zip(f) {
        *o = sub(u, scale(dt, f));
    }
}

/// The new multiplier in place, paper eq. 11: `f_l ← (U + ω × r_l − ũ_l)/Δt + f_l`.
pub fn update_multiplier(
    motion: &RigidMotion,
    r: &[Vec3],
    u_tilde: &[Vec3],
    dt: f64,
    f: &mut [Vec3],
) {
    assert_eq!(r.len(), u_tilde.len(), "one velocity per node");
    assert_eq!(r.len(), f.len(), "one multiplier per node");
    let inv = 1.0 / dt;
    for ((f, &r), &u) in f.iter_mut().zip(r).zip(u_tilde) {
        *f = add(*f, scale(inv, sub(motion.at(r), u)));
    }
}
