//! Trilinear interpolation and spreading between the MAC grid and the Lagrangian nodes
//! (solver.md §2.5; the paper's "tri-linear function").
//!
//! `δ_h(x) = φ(x/h) φ(y/h) φ(z/h) / h³`, `φ(r) = 1 − |r|` for `|r| ≤ 1`: an 8-point stencil,
//! done per velocity component on that component's own staggered lattice (see [`crate::grid`]):
//!
//! | component | x points     | y points                        | z points     |
//! |-----------|--------------|---------------------------------|--------------|
//! | `u`       | `i h`        | `y_j = −ly/2 + (j+½)h`, `j < ny` | `(k+½)h`     |
//! | `v`       | `(i+½)h`     | `−ly/2 + j h`, `j = 0..=ny`      | `(k+½)h`     |
//! | `w`       | `(i+½)h`     | `y_j`                           | `k h`        |
//!
//! Periodic in x and z (indices wrap). At the walls:
//! * `u`, `w` (cell-centred in y): the point beyond the wall is the ghost `u_g = 2U_w − u_0`
//!   (`U_w = ∓½` for `u` at `y = ∓ly/2`, `params::WALL_SPEED`; `0` for `w`). In the stencil the
//!   ghost weight `w_g` is folded onto `u_0` with sign −1 and `2U_w w_g` is kept apart as the
//!   affine wall term ([`Stencil::wall`]), which carries no unknown. Spreading uses the same
//!   folded weights, i.e. the adjoint of the linear part.
//! * `v` (face-centred in y): the wall planes hold `v = 0`; their weights are 0, so
//!   interpolation uses 0 there and spreading discards what would land on them.
//!
//! A [`Stencil`] per node and component holds the 8 indices and weights, computed once per
//! node position ([`Stencils::update`]) and reused by interpolation and spreading, which the
//! DF/FD step (solver.md §2.3 steps 2, 4, 6) does at the same positions `X_lⁿ`.
//!
//! Interpolation `I`: `(I u)_l = Σ_ijk u_ijk φφφ` (+ wall term). Spreading `S`:
//! `(S F)_ijk = Σ_l F_l ΔV_l φφφ / h³`. With `⟨u, g⟩_E = Σ u g h³` and
//! `⟨F, G⟩_L = Σ_l ΔV_l F_l G_l` the linear parts are adjoint, `⟨I u, F⟩_L = ⟨u, S F⟩_E`, and away
//! from the walls `Σ_ijk (S F)_ijk h³ = Σ_l F_l ΔV_l` (the weights sum to 1).

use super::Vec3;
use crate::Grid;
use crate::params::WALL_SPEED;

/// A velocity component of the MAC grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Component {
    /// `u` on x-faces.
    U,
    /// `v` on y-faces (`ny + 1` planes, the walls hold 0).
    V,
    /// `w` on z-faces.
    W,
}

impl Component {
    /// The three components in order.
    pub const ALL: [Self; 3] = [Self::U, Self::V, Self::W];

    /// Wall velocities of the component at `y = −ly/2` and `y = +ly/2`.
    pub fn wall_speeds(self) -> [f64; 2] {
        match self {
            Self::U => [-WALL_SPEED, WALL_SPEED],
            Self::V | Self::W => [0.0, 0.0],
        }
    }

    /// Length of the component's field on `grid`.
    pub fn field_len(self, grid: &Grid) -> usize {
        match self {
            Self::V => grid.v_len(),
            Self::U | Self::W => grid.cells(),
        }
    }
}

/// The trilinear stencil of one component at one point: 8 field indices and weights (the wall
/// fold-back already applied, so an index may appear twice) and the affine wall term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stencil {
    /// Field indices `(j · nz + k) · nx + i`.
    pub idx: [usize; 8],
    /// Weights `φφφ` of the linear part (ghost weights folded with sign −1).
    pub wt: [f64; 8],
    /// The affine wall term `2U_w w_g` of the ghost rule (0 away from the walls and for `v`).
    pub wall: f64,
}

/// Two periodic indices around `xi` (in lattice units) and their weights.
#[inline]
fn periodic(xi: f64, n: usize) -> ([usize; 2], [f64; 2]) {
    let f = xi.floor();
    let t = xi - f;
    let i0 = (f as i64).rem_euclid(n as i64) as usize;
    let i1 = if i0 + 1 == n { 0 } else { i0 + 1 };
    ([i0, i1], [1.0 - t, t])
}

/// y indices, weights and wall term for a cell-centred lattice (`u`, `w`) with the ghost rule.
#[inline]
fn cell_centred_y(eta: f64, ny: usize, walls: [f64; 2]) -> ([usize; 2], [f64; 2], f64) {
    let eta = eta.clamp(-0.5, ny as f64 - 0.5);
    let f = eta.floor();
    let t = eta - f;
    let j0 = f as i64;
    if j0 < 0 {
        // Lower point is the ghost below the bottom wall: u_g = 2U_b − u_0.
        ([0, 0], [-(1.0 - t), t], 2.0 * walls[0] * (1.0 - t))
    } else if j0 as usize >= ny - 1 {
        // Upper point is the ghost above the top wall: u_g = 2U_t − u_{ny−1}.
        ([ny - 1, ny - 1], [1.0 - t, -t], 2.0 * walls[1] * t)
    } else {
        let j0 = j0 as usize;
        ([j0, j0 + 1], [1.0 - t, t], 0.0)
    }
}

/// y indices and weights for the face-centred lattice of `v` (wall planes weighted 0).
#[inline]
fn face_centred_y(eta: f64, ny: usize) -> ([usize; 2], [f64; 2]) {
    let eta = eta.clamp(0.0, ny as f64);
    let j0 = (eta.floor() as usize).min(ny - 1);
    let t = eta - j0 as f64;
    let mut w = [1.0 - t, t];
    if j0 == 0 {
        w[0] = 0.0;
    }
    if j0 + 1 == ny {
        w[1] = 0.0;
    }
    ([j0, j0 + 1], w)
}

impl Stencil {
    /// The stencil of `comp` at the point `x` (space frame; x and z may lie outside the box,
    /// they are wrapped). A `y` beyond a wall is clamped onto the wall (a node outside the fluid
    /// is excluded by the wall contact force, §5.3; the clamp only keeps the indices valid).
    pub fn new(grid: &Grid, comp: Component, x: Vec3) -> Self {
        let (nx, ny, nz, h) = (grid.nx, grid.ny, grid.nz, grid.h);
        assert!(nx > 0 && ny > 0 && nz > 0, "empty grid");
        let (sx, sz) = match comp {
            Component::U => (0.0, 0.5),
            Component::V => (0.5, 0.5),
            Component::W => (0.5, 0.0),
        };
        let (ix, wx) = periodic(x[0] / h - sx, nx);
        let (kz, wz) = periodic(x[2] / h - sz, nz);
        let yl = (x[1] + 0.5 * grid.ly()) / h;
        let (jy, wy, wall) = match comp {
            Component::V => {
                let (j, w) = face_centred_y(yl, ny);
                (j, w, 0.0)
            }
            Component::U | Component::W => cell_centred_y(yl - 0.5, ny, comp.wall_speeds()),
        };
        let mut idx = [0; 8];
        let mut wt = [0.0; 8];
        let mut n = 0;
        for a in 0..2 {
            for b in 0..2 {
                for c in 0..2 {
                    idx[n] = (jy[a] * nz + kz[b]) * nx + ix[c];
                    wt[n] = wy[a] * wz[b] * wx[c];
                    n += 1;
                }
            }
        }
        Self { idx, wt, wall }
    }

    /// The linear part `Σ wt · field[idx]` (the interpolant with `U_w = 0`).
    #[inline]
    pub fn interpolate_linear(&self, field: &[f64]) -> f64 {
        let mut s = 0.0;
        for n in 0..8 {
            s += self.wt[n] * field[self.idx[n]];
        }
        s
    }

    /// The interpolated value, linear part plus the wall term of the ghost rule.
    #[inline]
    pub fn interpolate(&self, field: &[f64]) -> f64 {
        self.interpolate_linear(field) + self.wall
    }

    /// Adds `value · wt` to the stencil's points (the adjoint of
    /// [`Stencil::interpolate_linear`]; pass `value = F ΔV / h³` for spreading).
    #[inline]
    pub fn spread(&self, field: &mut [f64], value: f64) {
        for n in 0..8 {
            field[self.idx[n]] += self.wt[n] * value;
        }
    }
}

/// The stencils of a set of nodes for the three components, rebuilt in place when the nodes
/// move (no allocation once the capacity is there).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stencils {
    per_node: Vec<[Stencil; 3]>,
}

impl Stencils {
    /// Stencils of the nodes at `positions`.
    pub fn new(grid: &Grid, positions: &[Vec3]) -> Self {
        let mut s = Self::default();
        s.update(grid, positions);
        s
    }

    /// Recomputes the stencils for the nodes at `positions`.
    pub fn update(&mut self, grid: &Grid, positions: &[Vec3]) {
        self.per_node.clear();
        self.per_node.extend(
            positions
                .iter()
                .map(|&x| Component::ALL.map(|c| Stencil::new(grid, c, x))),
        );
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.per_node.len()
    }

    /// Whether there are no nodes.
    pub fn is_empty(&self) -> bool {
        self.per_node.is_empty()
    }

    /// The stencil of node `l` for `comp`.
    pub fn get(&self, l: usize, comp: Component) -> &Stencil {
        &self.per_node[l][comp as usize]
    }

    fn check(&self, grid: &Grid, u: usize, v: usize, w: usize) {
        assert_eq!(u, grid.cells(), "u field length");
        assert_eq!(v, grid.v_len(), "v field length");
        assert_eq!(w, grid.cells(), "w field length");
    }

    /// `out[l] = (u, v, w)(X_l)`, with the wall terms (the velocity the particle sees).
    pub fn interpolate(&self, grid: &Grid, u: &[f64], v: &[f64], w: &[f64], out: &mut [Vec3]) {
        self.check(grid, u.len(), v.len(), w.len());
        assert_eq!(out.len(), self.len(), "one output per node");
        for (o, s) in out.iter_mut().zip(&self.per_node) {
            *o = [
                s[0].interpolate(u),
                s[1].interpolate(v),
                s[2].interpolate(w),
            ];
        }
    }

    /// The linear part of [`Stencils::interpolate`] (wall speeds taken as 0): the operator `I`
    /// whose adjoint is [`Stencils::spread`].
    pub fn interpolate_linear(
        &self,
        grid: &Grid,
        u: &[f64],
        v: &[f64],
        w: &[f64],
        out: &mut [Vec3],
    ) {
        self.check(grid, u.len(), v.len(), w.len());
        assert_eq!(out.len(), self.len(), "one output per node");
        for (o, s) in out.iter_mut().zip(&self.per_node) {
            *o = [
                s[0].interpolate_linear(u),
                s[1].interpolate_linear(v),
                s[2].interpolate_linear(w),
            ];
        }
    }

    /// Spreading, added to the fields: `f_ijk += Σ_l F_l ΔV_l φφφ / h³` (solver.md §2.3 steps
    /// 2 and 6). The nodes are visited in order, so the result does not depend on threads.
    pub fn spread(
        &self,
        grid: &Grid,
        forces: &[Vec3],
        dv: &[f64],
        u: &mut [f64],
        v: &mut [f64],
        w: &mut [f64],
    ) {
        self.check(grid, u.len(), v.len(), w.len());
        assert_eq!(forces.len(), self.len(), "one force per node");
        assert_eq!(dv.len(), self.len(), "one weight per node");
        let inv_h3 = 1.0 / (grid.h * grid.h * grid.h);
        for ((s, f), &d) in self.per_node.iter().zip(forces).zip(dv) {
            let c = d * inv_h3;
            s[0].spread(u, f[0] * c);
            s[1].spread(v, f[1] * c);
            s[2].spread(w, f[2] * c);
        }
    }
}
