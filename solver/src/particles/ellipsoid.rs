//! Prolate spheroids: geometry, analytic inertia, the body-frame Lagrangian node lattice of
//! solver.md §2.4 with its discrete volume and inertia, and the closed-form wall gap of §5.2.
//!
//! Units are those of the paper (length H, density ρ_s = ρ_f): the inertia tensors here are the
//! *geometric* second moments `J* = J/(ρ_s H⁵)` of solver.md §0.

use super::linalg::{dot, scale, sub};
use super::quaternion::Quaternion;
use super::{Mat3, Vec3};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Why a spheroid or a node lattice cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// Semi-axes must be finite with `a ≥ b > 0`.
    #[error("invalid semi-axes a = {a}, b = {b}: need finite a >= b > 0")]
    SemiAxes {
        /// Semi-major axis.
        a: f64,
        /// Semi-minor axis.
        b: f64,
    },
    /// Node spacing must be finite and positive.
    #[error("invalid node spacing {0}: need a finite spacing > 0")]
    Spacing(f64),
    /// The lattice has no node inside the spheroid (spacing too coarse for `b`).
    #[error("node spacing {spacing} leaves no node inside the spheroid (b = {b})")]
    NoNodes {
        /// Node spacing.
        spacing: f64,
        /// Semi-minor axis.
        b: f64,
    },
}

/// A prolate spheroid with semi-major axis `a` along the body x axis and semi-minor axis `b`
/// (`a = b`: a sphere). Body frame: `(s_x/a)² + (s_y/b)² + (s_z/b)² ≤ 1`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spheroid {
    /// Semi-major axis (along the symmetry axis, body x).
    pub a: f64,
    /// Semi-minor axis.
    pub b: f64,
}

/// Surface gaps to the two walls of the channel (solver.md §5.2); negative means overlap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallGaps {
    /// Gap to the wall at `y = −ly/2`.
    pub bottom: f64,
    /// Gap to the wall at `y = +ly/2`.
    pub top: f64,
}

impl WallGaps {
    /// The smaller of the two gaps.
    pub fn min(&self) -> f64 {
        self.bottom.min(self.top)
    }
}

impl Spheroid {
    /// A spheroid with semi-axes `a ≥ b > 0`.
    pub fn new(a: f64, b: f64) -> Result<Self, GeometryError> {
        if a.is_finite() && b.is_finite() && b > 0.0 && a >= b {
            Ok(Self { a, b })
        } else {
            Err(GeometryError::SemiAxes { a, b })
        }
    }

    /// Aspect ratio `r = a/b`.
    pub fn aspect_ratio(&self) -> f64 {
        self.a / self.b
    }

    /// Volume `V = (4/3) π a b²`.
    pub fn volume(&self) -> f64 {
        4.0 / 3.0 * PI * self.a * self.b * self.b
    }

    /// Diagonal of the analytic body-frame inertia (solver.md §2.3 step 4):
    /// `J_body = diag(2/5 V b², 1/5 V (a² + b²), 1/5 V (a² + b²))`.
    pub fn inertia_body(&self) -> Vec3 {
        let v = self.volume();
        let t = 0.2 * v * (self.a * self.a + self.b * self.b);
        [0.4 * v * self.b * self.b, t, t]
    }

    /// The analytic inertia in the space frame, `J = Aᵀ J_body A` (solver.md §2.3 step 4).
    pub fn inertia_space(&self, q: &Quaternion) -> Mat3 {
        super::linalg::congruence_diag(&q.a_matrix(), self.inertia_body())
    }

    /// Whether the body-frame point `s` lies in the closed spheroid.
    pub fn contains_body(&self, s: Vec3) -> bool {
        let (a2, b2) = (self.a * self.a, self.b * self.b);
        s[0] * s[0] / a2 + (s[1] * s[1] + s[2] * s[2]) / b2 <= 1.0
    }

    /// The body-frame Lagrangian node lattice of solver.md §2.4: the cell-centred cubic lattice
    /// `s = ((i+½)h_L, (j+½)h_L, (k+½)h_L)` (integers `i, j, k`, centred on the particle), keeping
    /// the nodes with `(s_x/a)² + (s_y/b)² + (s_z/b)² ≤ 1`, each with the equal weight
    /// `ΔV = V/N` so that `Σ ΔV = V` exactly. Nodes are ordered by `(i, j, k)` with `k`
    /// fastest (a fixed, body-fixed labelling for the multipliers `f_l`).
    pub fn nodes(&self, spacing: f64) -> Result<NodeSet, GeometryError> {
        if !(spacing.is_finite() && spacing > 0.0) {
            return Err(GeometryError::Spacing(spacing));
        }
        let half = |r: f64| (r / spacing).ceil() as i64 + 1;
        let (na, nb) = (half(self.a), half(self.b));
        let c = |i: i64| (i as f64 + 0.5) * spacing;
        let mut offsets = Vec::new();
        for i in -na..na {
            for j in -nb..nb {
                for k in -nb..nb {
                    let s = [c(i), c(j), c(k)];
                    if self.contains_body(s) {
                        offsets.push(s);
                    }
                }
            }
        }
        if offsets.is_empty() {
            return Err(GeometryError::NoNodes { spacing, b: self.b });
        }
        let dv = self.volume() / offsets.len() as f64;
        Ok(NodeSet {
            offsets,
            dv,
            spacing,
        })
    }

    /// `M = Q⁻¹ = b² I + (a² − b²) p pᵀ` (solver.md §5.1–5.2) for the unit axis `p`.
    pub fn shape_matrix(&self, p: Vec3) -> Mat3 {
        let (a2, b2) = (self.a * self.a, self.b * self.b);
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (a2 - b2) * p[i] * p[j] + if i == j { b2 } else { 0.0 };
            }
        }
        m
    }

    /// Support half-width along the unit direction `n`: `max_{x∈E} n·(x − c) = √(nᵀ M n)`
    /// with `nᵀ M n = b² + (a² − b²)(p·n)²` (solver.md §5.2).
    pub fn half_width(&self, p: Vec3, n: Vec3) -> f64 {
        let pn = dot(p, n);
        (self.b * self.b + (self.a * self.a - self.b * self.b) * pn * pn).sqrt()
    }

    /// Gap between the spheroid (centre `c`, unit axis `p`) and the plane through `x_w` with
    /// unit normal `n` pointing into the fluid, and the closest surface point:
    /// `gap = n·(c − x_w) − √(nᵀMn)`, `x* = c − M n / √(nᵀMn)` (solver.md §5.2).
    pub fn plane_gap(&self, c: Vec3, p: Vec3, n: Vec3, x_w: Vec3) -> (f64, Vec3) {
        let hw = self.half_width(p, n);
        let m = self.shape_matrix(p);
        let mn = super::linalg::mat_vec(&m, n);
        (dot(n, sub(c, x_w)) - hw, sub(c, scale(1.0 / hw, mn)))
    }

    /// Gaps to the walls `y = ∓ly/2` for a centre at height `y_c` and unit axis `p`
    /// (solver.md §5.2): `bottom = (y_c + ly/2) − √(b² + (a² − b²)p_y²)`,
    /// `top = (ly/2 − y_c) − √(b² + (a² − b²)p_y²)`.
    pub fn wall_gaps(&self, y_c: f64, p: Vec3, ly: f64) -> WallGaps {
        let hw = self.half_width(p, [0.0, 1.0, 0.0]);
        WallGaps {
            bottom: (y_c + 0.5 * ly) - hw,
            top: (0.5 * ly - y_c) - hw,
        }
    }
}

/// The Lagrangian nodes of one particle (solver.md §2.4): body-frame offsets `s_l` from the
/// centre and the common weight `ΔV`.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeSet {
    /// Body-frame offsets `s_l` from the particle centre.
    pub offsets: Vec<Vec3>,
    /// Weight of every node, `ΔV = V/N`.
    pub dv: f64,
    /// Lattice spacing `h_L`.
    pub spacing: f64,
}

impl NodeSet {
    /// Number of nodes `N_L`.
    pub fn len(&self) -> usize {
        self.offsets.len()
    }

    /// Whether the set is empty (never, for a set built by [`Spheroid::nodes`]).
    pub fn is_empty(&self) -> bool {
        self.offsets.is_empty()
    }

    /// The per-node weights `ΔV_l` (all equal to [`NodeSet::dv`]).
    pub fn weights(&self) -> Vec<f64> {
        vec![self.dv; self.offsets.len()]
    }

    /// Discrete volume `V_d = Σ ΔV_l` (equals `V` by construction, to round-off).
    pub fn volume(&self) -> f64 {
        self.dv * self.offsets.len() as f64
    }

    /// `Σ_l h_L³ / V`: the volume the lattice cells cover relative to `V` (table of §2.4).
    pub fn cell_volume_ratio(&self, volume: f64) -> f64 {
        self.offsets.len() as f64 * self.spacing.powi(3) / volume
    }

    /// Discrete body-frame inertia about the centre, `J_d = Σ ΔV (|s|² I − s sᵀ)`
    /// (solver.md §2.3 step 4).
    pub fn inertia_body(&self) -> Mat3 {
        super::rigid::discrete_inertia(&self.offsets, self.dv)
    }

    /// Space-frame offsets `r_l = Aᵀ(q) s_l` into `out` (resized; no allocation once it has the
    /// capacity).
    pub fn offsets_space(&self, q: &Quaternion, out: &mut Vec<Vec3>) {
        let a = q.a_matrix();
        out.clear();
        out.extend(
            self.offsets
                .iter()
                .map(|&s| super::linalg::mat_t_vec(&a, s)),
        );
    }

    /// Space-frame node positions `X_l = X + Aᵀ(q) s_l` (not wrapped: the transfer stencils
    /// wrap periodic indices) into `out`.
    pub fn positions(&self, center: Vec3, q: &Quaternion, out: &mut Vec<Vec3>) {
        let a = q.a_matrix();
        out.clear();
        out.extend(
            self.offsets
                .iter()
                .map(|&s| super::linalg::add(center, super::linalg::mat_t_vec(&a, s))),
        );
    }
}
