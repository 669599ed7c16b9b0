//! Interpolation and spreading between the MAC grid and the Lagrangian nodes with a
//! regularised delta function (solver.md §2.5): the paper's trilinear function (the default)
//! or one of two smoother kernels, chosen per case ([`Kernel`], `numerics.transfer_kernel`).
//!
//! `δ_h(x) = φ(x/h) φ(y/h) φ(z/h) / h³` with one of
//!
//! | [`Kernel`]  | `φ(r)`                                                                                   | support | points |
//! |-------------|------------------------------------------------------------------------------------------|---------|--------|
//! | `trilinear` | `1 − \|r\|` for `\|r\| ≤ 1`                                                             | 2h      | 8      |
//! | `roma3`     | `(1 + √(1 − 3r²))/3` for `\|r\| ≤ ½`; `(5 − 3\|r\| − √(1 − 3(1 − \|r\|)²))/6` for `½ ≤ \|r\| ≤ 3/2` | 3h | 27 |
//! | `peskin4`   | `(3 − 2\|r\| + √(1 + 4\|r\| − 4r²))/8` for `\|r\| ≤ 1`; `(5 − 2\|r\| − √(−7 + 12\|r\| − 4r²))/8` for `1 ≤ \|r\| ≤ 2` | 4h | 64 |
//!
//! (`φ = 0` beyond the support). `roma3` is Roma, Peskin & Berger (1999), `peskin4` Peskin
//! (2002). All three satisfy the discrete moment conditions `Σ_j φ(r − j) = 1` and
//! `Σ_j (r − j) φ(r − j) = 0` for every `r` (so they conserve force and torque and interpolate a
//! linear field exactly); the two smooth ones also `Σ_j φ(r − j)² = C` independent of `r`
//! (`C = ½` for `roma3`, `3/8` for `peskin4`), which makes the coupling nearly
//! translation-invariant on the lattice.
//!
//! Done per velocity component on that component's own staggered lattice (see [`crate::grid`]):
//!
//! | component | x points     | y points                        | z points     |
//! |-----------|--------------|---------------------------------|--------------|
//! | `u`       | `i h`        | `y_j = −ly/2 + (j+½)h`, `j < ny` | `(k+½)h`     |
//! | `v`       | `(i+½)h`     | `−ly/2 + j h`, `j = 0..=ny`      | `(k+½)h`     |
//! | `w`       | `(i+½)h`     | `y_j`                           | `k h`        |
//!
//! Periodic in x and z (indices wrap). At the walls a stencil point beyond the wall is a ghost
//! whose value is the mirror rule of the wall condition; its weight is folded onto the mirror
//! point, so a stencil only ever names interior unknowns:
//! * `u`, `w` (cell-centred in y): the ghost at distance `d` beyond the wall mirrors the point
//!   at distance `d` inside, `u_g = 2U_w − u_mirror` (`U_w = ∓½` for `u` at `y = ∓ly/2`,
//!   `params::WALL_SPEED`; `0` for `w`). Row `j = −1 − m` mirrors row `m` at the bottom,
//!   `j = 2ny − 1 − m` at the top. The trilinear stencil reaches only the first ghost
//!   (`j = −1`, `ny`), `roma3` and `peskin4` two (`j = −2`, `ny + 1` too). In the stencil the
//!   ghost weight `w_g` is folded onto `u_mirror` with sign −1 and `2U_w w_g` is kept apart as
//!   the affine wall term ([`Stencil::wall`]), which carries no unknown.
//! * `v` (face-centred in y): the wall planes hold `v = 0`; their weights are 0, so
//!   interpolation uses 0 there and spreading discards what would land on them. A plane
//!   beyond the wall (only the smooth kernels reach one) mirrors across the wall plane with
//!   sign −1: `v_{−m} = −v_m`, `v_{ny+m} = −v_{ny−m}`, folded with weight `−w_g`.
//!
//! Spreading uses the same folded weights, i.e. it is exactly the adjoint of the linear part
//! of interpolation, whatever the kernel and however close to a wall the node is. (Needs
//! `ny ≥ 4`, `model::MIN_CELLS_Y`, so that a mirror point is never itself a ghost.)
//!
//! A [`Stencil`] per node and component holds the indices and weights (8, 27 or 64), computed
//! once per node position ([`Stencils::update`]) and reused by interpolation and spreading,
//! which the DF/FD step (solver.md §2.3 steps 2, 4, 6) does at the same positions `X_lⁿ`. The
//! trilinear stencil is computed by its own closed-form code (the paper's kernel, unchanged
//! bit for bit); the smooth ones by the general code below.
//!
//! Interpolation `I`: `(I u)_l = Σ_ijk u_ijk φφφ` (+ wall term). Spreading `S`:
//! `(S F)_ijk = Σ_l F_l ΔV_l φφφ / h³`. With `⟨u, g⟩_E = Σ u g h³` and
//! `⟨F, G⟩_L = Σ_l ΔV_l F_l G_l` the linear parts are adjoint, `⟨I u, F⟩_L = ⟨u, S F⟩_E`, and away
//! from the walls `Σ_ijk (S F)_ijk h³ = Σ_l F_l ΔV_l` (the weights sum to 1).

use serde::{Deserialize, Serialize};

use super::Vec3;
use crate::Grid;
use crate::params::WALL_SPEED;

/// The regularised delta function of interpolation and spreading (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernel {
    /// The paper's trilinear function `1 − |r|`: 2 points per direction, 8 per stencil.
    #[default]
    Trilinear,
    /// Roma, Peskin & Berger's three-point function: 3 points per direction, 27 per stencil.
    Roma3,
    /// Peskin's four-point function: 4 points per direction, 64 per stencil.
    Peskin4,
}

impl Kernel {
    /// The three kernels.
    pub const ALL: [Self; 3] = [Self::Trilinear, Self::Roma3, Self::Peskin4];

    /// The name as written in a case (`"roma3"`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Trilinear => "trilinear",
            Self::Roma3 => "roma3",
            Self::Peskin4 => "peskin4",
        }
    }

    /// Grid points per direction: the support in units of h.
    pub fn width(self) -> usize {
        match self {
            Self::Trilinear => 2,
            Self::Roma3 => 3,
            Self::Peskin4 => 4,
        }
    }

    /// Grid points per stencil (per node and component), `width³`.
    pub fn points(self) -> usize {
        self.width().pow(3)
    }

    /// Bytes of one stencil of this kernel.
    pub fn stencil_bytes(self) -> usize {
        match self {
            Self::Trilinear => std::mem::size_of::<Stencil<8>>(),
            Self::Roma3 => std::mem::size_of::<Stencil<27>>(),
            Self::Peskin4 => std::mem::size_of::<Stencil<64>>(),
        }
    }

    /// `φ(r)` (`r` in units of h); 0 beyond the support.
    pub fn phi(self, r: f64) -> f64 {
        let a = r.abs();
        match self {
            Self::Trilinear => (1.0 - a).max(0.0),
            Self::Roma3 => roma3(a),
            Self::Peskin4 => peskin4(a),
        }
    }
}

impl std::fmt::Display for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Roma, Peskin & Berger (1999), of `a = |r|`.
#[inline]
fn roma3(a: f64) -> f64 {
    if a <= 0.5 {
        (1.0 + (1.0 - 3.0 * a * a).sqrt()) / 3.0
    } else if a <= 1.5 {
        let b = 1.0 - a;
        (5.0 - 3.0 * a - (1.0 - 3.0 * b * b).max(0.0).sqrt()) / 6.0
    } else {
        0.0
    }
}

/// Peskin's four-point function, of `a = |r|`.
#[inline]
fn peskin4(a: f64) -> f64 {
    if a <= 1.0 {
        (3.0 - 2.0 * a + (1.0 + 4.0 * a - 4.0 * a * a).sqrt()) / 8.0
    } else if a <= 2.0 {
        (5.0 - 2.0 * a - (-7.0 + 12.0 * a - 4.0 * a * a).max(0.0).sqrt()) / 8.0
    } else {
        0.0
    }
}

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
            Self::U | Self::W => grid.cell_len(),
        }
    }
}

/// The stencil of one component at one point: `N` field indices and weights (the wall
/// fold-back already applied, so an index may appear twice) and the affine wall term. `N` is
/// 8 for the trilinear kernel (the default), 27 for `roma3`, 64 for `peskin4`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stencil<const N: usize = 8> {
    /// Field indices [`Grid::idx`] (`j · stride + k · nx + i`).
    pub idx: [usize; N],
    /// Weights `φφφ` of the linear part (ghost weights folded with sign −1).
    pub wt: [f64; N],
    /// The affine wall term `Σ_g 2U_w w_g` of the ghost rule (0 away from the walls and for
    /// `v`).
    pub wall: f64,
}

/// A borrowed view of one stencil, whatever its kernel ([`Stencils::get`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StencilView<'a> {
    /// Field indices.
    pub idx: &'a [usize],
    /// Weights of the linear part.
    pub wt: &'a [f64],
    /// The affine wall term.
    pub wall: f64,
}

/// The lattice offsets `(s_x, s_z)` of a component in x and z, in cells.
#[inline]
fn shifts(comp: Component) -> (f64, f64) {
    match comp {
        Component::U => (0.0, 0.5),
        Component::V => (0.5, 0.5),
        Component::W => (0.5, 0.0),
    }
}

/// The first lattice point of a kernel `width` points wide around `xi` (lattice units).
#[inline]
fn first_point(xi: f64, width: usize) -> i64 {
    (xi - 0.5 * width as f64).floor() as i64 + 1
}

/// `width` periodic indices around `xi` (in lattice units) and their weights `φ(xi − j)`.
#[inline]
fn periodic_wide(kernel: Kernel, xi: f64, n: usize) -> ([usize; 4], [f64; 4]) {
    let width = kernel.width();
    let j0 = first_point(xi, width);
    let (mut idx, mut w) = ([0; 4], [0.0; 4]);
    for m in 0..width {
        let j = j0 + m as i64;
        idx[m] = j.rem_euclid(n as i64) as usize;
        w[m] = kernel.phi(xi - j as f64);
    }
    (idx, w)
}

/// y indices, weights and wall term of a wide kernel on a cell-centred lattice (`u`, `w`):
/// ghost rows mirror the interior ones, `u_g = 2U_w − u_mirror`.
#[inline]
fn cell_centred_y_wide(
    kernel: Kernel,
    eta: f64,
    ny: usize,
    walls: [f64; 2],
) -> ([usize; 4], [f64; 4], f64) {
    let eta = eta.clamp(-0.5, ny as f64 - 0.5);
    let width = kernel.width();
    let j0 = first_point(eta, width);
    let n = ny as i64;
    let (mut idx, mut w, mut wall) = ([0; 4], [0.0; 4], 0.0);
    for m in 0..width {
        let j = j0 + m as i64;
        let p = kernel.phi(eta - j as f64);
        if j < 0 {
            // the ghost −1 − r mirrors row r across the bottom wall
            idx[m] = (-1 - j) as usize;
            w[m] = -p;
            wall += 2.0 * walls[0] * p;
        } else if j >= n {
            // the ghost ny + r mirrors row ny − 1 − r across the top wall
            idx[m] = (2 * n - 1 - j) as usize;
            w[m] = -p;
            wall += 2.0 * walls[1] * p;
        } else {
            idx[m] = j as usize;
            w[m] = p;
        }
    }
    (idx, w, wall)
}

/// y indices and weights of a wide kernel on the face-centred lattice of `v`: the wall planes
/// weighted 0, the planes beyond them mirrored across them with sign −1.
#[inline]
fn face_centred_y_wide(kernel: Kernel, eta: f64, ny: usize) -> ([usize; 4], [f64; 4]) {
    let eta = eta.clamp(0.0, ny as f64);
    let width = kernel.width();
    let j0 = first_point(eta, width);
    let n = ny as i64;
    let (mut idx, mut w) = ([0; 4], [0.0; 4]);
    for m in 0..width {
        let j = j0 + m as i64;
        let p = kernel.phi(eta - j as f64);
        if j <= 0 {
            idx[m] = (-j) as usize;
            w[m] = if j == 0 { 0.0 } else { -p };
        } else if j >= n {
            idx[m] = (2 * n - j) as usize;
            w[m] = if j == n { 0.0 } else { -p };
        } else {
            idx[m] = j as usize;
            w[m] = p;
        }
    }
    (idx, w)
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
    /// The trilinear stencil of `comp` at the point `x` (space frame; x and z may lie outside the box,
    /// they are wrapped). A `y` beyond a wall is clamped onto the wall (a node outside the fluid
    /// is excluded by the wall contact force, §5.3; the clamp only keeps the indices valid).
    #[inline]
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
                    idx[n] = grid.idx(ix[c], jy[a], kz[b]);
                    wt[n] = wy[a] * wz[b] * wx[c];
                    n += 1;
                }
            }
        }
        Self { idx, wt, wall }
    }
}

impl<const N: usize> Stencil<N> {
    /// The stencil of a smooth kernel (`roma3` with `N = 27`, `peskin4` with `N = 64`) of
    /// `comp` at `x`, with the mirror rule of the module doc at the walls; x and z are wrapped,
    /// a `y` beyond a wall is clamped onto it as in [`Stencil::new`].
    ///
    /// # Panics
    /// If `kernel` is the trilinear one (use [`Stencil::new`]) or `N` is not its point count.
    #[inline]
    pub fn regularised(grid: &Grid, comp: Component, x: Vec3, kernel: Kernel) -> Self {
        assert!(
            kernel != Kernel::Trilinear && kernel.points() == N,
            "a {N}-point stencil of the {kernel} kernel"
        );
        let (nx, ny, nz, h) = (grid.nx, grid.ny, grid.nz, grid.h);
        assert!(nx > 0 && ny > 0 && nz > 0, "empty grid");
        let (sx, sz) = shifts(comp);
        let (ix, wx) = periodic_wide(kernel, x[0] / h - sx, nx);
        let (kz, wz) = periodic_wide(kernel, x[2] / h - sz, nz);
        let yl = (x[1] + 0.5 * grid.ly()) / h;
        let (jy, wy, wall) = match comp {
            Component::V => {
                let (j, w) = face_centred_y_wide(kernel, yl, ny);
                (j, w, 0.0)
            }
            Component::U | Component::W => {
                cell_centred_y_wide(kernel, yl - 0.5, ny, comp.wall_speeds())
            }
        };
        let width = kernel.width();
        let mut idx = [0; N];
        let mut wt = [0.0; N];
        let mut n = 0;
        for a in 0..width {
            for b in 0..width {
                for c in 0..width {
                    idx[n] = grid.idx(ix[c], jy[a], kz[b]);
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
        for n in 0..N {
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
        for n in 0..N {
            field[self.idx[n]] += self.wt[n] * value;
        }
    }
}

/// The stencils of each node, per kernel (one array of three per node).
#[derive(Debug, Clone, PartialEq)]
enum PerNode {
    Trilinear(Vec<[Stencil<8>; 3]>),
    Roma3(Vec<[Stencil<27>; 3]>),
    Peskin4(Vec<[Stencil<64>; 3]>),
}

impl Default for PerNode {
    fn default() -> Self {
        Self::Trilinear(Vec::new())
    }
}

/// Runs `$body` with `$v` bound to the node stencils, whatever their kernel.
macro_rules! with_nodes {
    ($per:expr, $v:ident => $body:expr) => {
        match $per {
            PerNode::Trilinear($v) => $body,
            PerNode::Roma3($v) => $body,
            PerNode::Peskin4($v) => $body,
        }
    };
}

fn view<const N: usize>(s: &Stencil<N>) -> StencilView<'_> {
    StencilView {
        idx: &s.idx,
        wt: &s.wt,
        wall: s.wall,
    }
}

fn interpolate_nodes<const N: usize>(
    per_node: &[[Stencil<N>; 3]],
    (u, v, w): (&[f64], &[f64], &[f64]),
    out: &mut [Vec3],
) {
    for (o, s) in out.iter_mut().zip(per_node) {
        *o = [
            s[0].interpolate(u),
            s[1].interpolate(v),
            s[2].interpolate(w),
        ];
    }
}

fn interpolate_linear_nodes<const N: usize>(
    per_node: &[[Stencil<N>; 3]],
    (u, v, w): (&[f64], &[f64], &[f64]),
    out: &mut [Vec3],
) {
    for (o, s) in out.iter_mut().zip(per_node) {
        *o = [
            s[0].interpolate_linear(u),
            s[1].interpolate_linear(v),
            s[2].interpolate_linear(w),
        ];
    }
}

fn spread_nodes<const N: usize>(
    per_node: &[[Stencil<N>; 3]],
    (forces, dv, inv_h3): (&[Vec3], &[f64], f64),
    (u, v, w): (&mut [f64], &mut [f64], &mut [f64]),
) {
    for ((s, f), &d) in per_node.iter().zip(forces).zip(dv) {
        let c = d * inv_h3;
        s[0].spread(u, f[0] * c);
        s[1].spread(v, f[1] * c);
        s[2].spread(w, f[2] * c);
    }
}

/// The lowest and highest y-plane (of the component's field) that the stencils of `c` add
/// to; `None` without nodes.
fn span_nodes<const N: usize>(
    per_node: &[[Stencil<N>; 3]],
    c: usize,
    width: usize,
    stride: usize,
) -> Option<(usize, usize)> {
    let group = width * width;
    let mut lo = usize::MAX;
    let mut hi = 0;
    for s in per_node {
        for a in 0..width {
            let i = s[c].idx[a * group];
            lo = lo.min(i);
            hi = hi.max(i);
        }
    }
    (!per_node.is_empty()).then(|| (lo / stride, hi / stride))
}

/// The part of [`spread_nodes`] that falls in one block of y-planes of each field (see
/// [`Stencils::spread_block`]); `W` points per direction, `N = W³`. The points of a stencil
/// are stored row group by row group (the y offset slowest, then z, then x; see
/// [`Stencil::new`]), so the `W²` points of group `a` lie in one y-plane: a group is added
/// whole where its first point lies in the block, and skipped otherwise.
fn spread_block_nodes<const N: usize, const W: usize>(
    per_node: &[[Stencil<N>; 3]],
    (forces, dv, inv_h3): (&[Vec3], &[f64], f64),
    (bounds, grid): ([(usize, usize); 3], &Grid),
    out: [&mut [f64]; 3],
    mut rows: Option<[&mut [bool]; 3]>,
) {
    let group = W * W;
    for ((s, f), &d) in per_node.iter().zip(forces).zip(dv) {
        for c in 0..3 {
            let (lo, hi) = bounds[c];
            let s = &s[c];
            // the same product as spread_nodes and Stencil::spread, added in the same order
            let value = f[c] * (d * inv_h3);
            let out = &mut *out[c];
            for a in 0..W {
                let first = s.idx[a * group];
                if first < lo || first >= hi {
                    continue;
                }
                let points = a * group..(a + 1) * group;
                for (&i, &wt) in s.idx[points.clone()].iter().zip(&s.wt[points]) {
                    out[i - lo] += wt * value;
                }
                if let Some(rows) = rows.as_mut() {
                    for b in 0..W {
                        rows[c][grid.row_of(s.idx[a * group + b * W] - lo)] = true;
                    }
                }
            }
        }
    }
}

/// The stencils of a set of nodes for the three components, with one [`Kernel`], rebuilt in
/// place when the nodes move (no allocation once the capacity is there).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stencils {
    per_node: PerNode,
}

impl Stencils {
    /// Trilinear stencils of the nodes at `positions`.
    pub fn new(grid: &Grid, positions: &[Vec3]) -> Self {
        Self::with_kernel(grid, Kernel::Trilinear, positions)
    }

    /// Stencils of `kernel` at `positions`.
    pub fn with_kernel(grid: &Grid, kernel: Kernel, positions: &[Vec3]) -> Self {
        let mut s = Self::empty(kernel);
        s.update(grid, positions);
        s
    }

    /// No nodes yet; [`Stencils::update`] fills them in with `kernel`.
    pub fn empty(kernel: Kernel) -> Self {
        Self {
            per_node: match kernel {
                Kernel::Trilinear => PerNode::Trilinear(Vec::new()),
                Kernel::Roma3 => PerNode::Roma3(Vec::new()),
                Kernel::Peskin4 => PerNode::Peskin4(Vec::new()),
            },
        }
    }

    /// The kernel.
    pub fn kernel(&self) -> Kernel {
        match self.per_node {
            PerNode::Trilinear(_) => Kernel::Trilinear,
            PerNode::Roma3(_) => Kernel::Roma3,
            PerNode::Peskin4(_) => Kernel::Peskin4,
        }
    }

    /// Recomputes the stencils for the nodes at `positions`, each written in its slot (an
    /// iterator of `[Stencil; 3]` values built them on the stack and copied them, 408 bytes a
    /// node for the trilinear kernel: 5 % of a 54-spheroid step's CPU in `memmove`).
    pub fn update(&mut self, grid: &Grid, positions: &[Vec3]) {
        fn fill<const N: usize>(
            p: &mut Vec<[Stencil<N>; 3]>,
            positions: &[Vec3],
            build: impl Fn(Component, Vec3) -> Stencil<N>,
        ) {
            let empty = Stencil {
                idx: [0; N],
                wt: [0.0; N],
                wall: 0.0,
            };
            p.resize(positions.len(), [empty; 3]);
            for (slot, &x) in p.iter_mut().zip(positions) {
                for (s, c) in slot.iter_mut().zip(Component::ALL) {
                    *s = build(c, x);
                }
            }
        }
        match &mut self.per_node {
            PerNode::Trilinear(p) => fill(p, positions, |c, x| Stencil::new(grid, c, x)),
            PerNode::Roma3(p) => fill(p, positions, |c, x| {
                Stencil::regularised(grid, c, x, Kernel::Roma3)
            }),
            PerNode::Peskin4(p) => fill(p, positions, |c, x| {
                Stencil::regularised(grid, c, x, Kernel::Peskin4)
            }),
        }
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        with_nodes!(&self.per_node, p => p.len())
    }

    /// Whether there are no nodes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The stencil of node `l` for `comp`.
    pub fn get(&self, l: usize, comp: Component) -> StencilView<'_> {
        with_nodes!(&self.per_node, p => view(&p[l][comp as usize]))
    }

    fn check(&self, grid: &Grid, u: usize, v: usize, w: usize) {
        assert_eq!(u, grid.cell_len(), "u field length");
        assert_eq!(v, grid.v_len(), "v field length");
        assert_eq!(w, grid.cell_len(), "w field length");
    }

    /// `out[l] = (u, v, w)(X_l)`, with the wall terms (the velocity the particle sees).
    pub fn interpolate(&self, grid: &Grid, u: &[f64], v: &[f64], w: &[f64], out: &mut [Vec3]) {
        self.check(grid, u.len(), v.len(), w.len());
        assert_eq!(out.len(), self.len(), "one output per node");
        with_nodes!(&self.per_node, p => interpolate_nodes(p, (u, v, w), out));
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
        with_nodes!(&self.per_node, p => interpolate_linear_nodes(p, (u, v, w), out));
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
        with_nodes!(&self.per_node, p => spread_nodes(p, (forces, dv, inv_h3), (u, v, w)));
    }

    /// The lowest and highest y-plane of the field of `comp` that [`Stencils::spread`] adds
    /// to (zero weights included); `None` without nodes.
    pub fn plane_span(&self, grid: &Grid, comp: Component) -> Option<(usize, usize)> {
        let width = self.kernel().width();
        let stride = grid.stride();
        with_nodes!(&self.per_node, p => span_nodes(p, comp as usize, width, stride))
    }

    /// The part of [`Stencils::spread`] of `forces` that falls in a block of y-planes of each
    /// field, added to `out`: `out[c]` holds the planes `first[c]..` of component `c`'s field,
    /// as many as its length says. The same products, added to each value in the same order
    /// (node, then stencil point), so spreading block by block gives the whole-field spread bit
    /// for bit, however the planes are split, and blocks can be spread in parallel. Marks in
    /// `rows` (the blocks' x-rows, `nz` per plane), if given, every row that it adds to, zero
    /// weights included.
    pub fn spread_block(
        &self,
        grid: &Grid,
        (forces, dv): (&[Vec3], &[f64]),
        first: [usize; 3],
        out: [&mut [f64]; 3],
        rows: Option<[&mut [bool]; 3]>,
    ) {
        let plane = grid.stride();
        assert_eq!(forces.len(), self.len(), "one force per node");
        assert_eq!(dv.len(), self.len(), "one weight per node");
        let mut bounds = [(0, 0); 3];
        for (c, (b, o)) in bounds.iter_mut().zip(&out).enumerate() {
            assert_eq!(o.len() % plane, 0, "whole y-planes of field {c}");
            let end = first[c] * plane + o.len();
            assert!(
                end <= Component::ALL[c].field_len(grid),
                "the planes of field {c}"
            );
            *b = (first[c] * plane, end);
        }
        if let Some(rows) = &rows {
            for (r, o) in rows.iter().zip(&out) {
                assert_eq!(r.len(), grid.rows_in(o.len()), "one flag per x-row");
            }
        }
        let inv_h3 = 1.0 / (grid.h * grid.h * grid.h);
        let spread = (forces, dv, inv_h3);
        let at = (bounds, grid);
        match &self.per_node {
            PerNode::Trilinear(p) => spread_block_nodes::<8, 2>(p, spread, at, out, rows),
            PerNode::Roma3(p) => spread_block_nodes::<27, 3>(p, spread, at, out, rows),
            PerNode::Peskin4(p) => spread_block_nodes::<64, 4>(p, spread, at, out, rows),
        }
    }
}
