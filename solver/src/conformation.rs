//! The conformation tensor: storage, the paper's semi-implicit update (eq. 15) and MUSCL
//! convection (solver.md §4).
//!
//! We store `C = B − I` (six components at cell centres) rather than `B`: the update is the same
//! scheme, `C` is small where the polymer is near equilibrium, and `∇·B = ∇·C`. Storage is one
//! `Vec<f64>` with the six components of a y-plane side by side: component `c` of cell
//! `(i, j, k)` sits at `(6j + c)·stride + k·nx + i` ([`ConfLayout`]), so one y-plane of all
//! components is one contiguous chunk (the unit of parallel work). `stride` is the plane's
//! `nx·nz` values, padded by [`PLANE_PAD`] zeros where the plane is a multiple of 4 KiB (every
//! grid of 32, 64, 96 or 128 cells), so that the rows the kernel streams side by side (six
//! components, planes `j − 2..=j + 2`) do not all fall into the same cache sets; the padding
//! is never read into a result, and the checkpoint stores the values without it.
//!
//! Update (paper eq. 15 in terms of `C`), with `L_ab = ∂u_a/∂x_b` at the cell centre:
//! `Cⁿ⁺¹ = {Cⁿ + Δt[−u·∇Cⁿ + L Cⁿ + Cⁿ Lᵀ + L + Lᵀ − (α/De)(Cⁿ)²]} / (1 + Δt/De)`.
//! The transport is eq. 15's non-conservative `u·∇C`, computed as `∇·(u C) − C ∇·u` from
//! Koren-limited κ = ⅓ MUSCL face values (third order where smooth, TVD near steep layers) and
//! the discrete divergence of the same face velocities; the wall faces carry `v = 0`, so no
//! flux crosses them. The conservative `∇·(u C)` alone would add `−Δt C ∇·u` where `uⁿ⁺¹` is
//! not divergence-free: in the shell about the particle that the rigid-body correction
//! (eq. 12) leaves (docs/verification.md, "Conformation transport").
//!
//! The kernels are generic over the arithmetic ([`Real`]): `f64` (the default) or `f32`
//! (`ConformationArithmetic::F32`), where the fluxes, the velocity gradient and the rate run
//! in single precision on `f32` copies of `Cⁿ` and of the velocity, eight lanes per AVX2
//! instruction, and only the final `Cⁿ⁺¹ = (Cⁿ + Δt·rate)/(1 + Δt/De)` is accumulated in
//! `f64` on the stored `Cⁿ` (it also writes the `f32` copy of `Cⁿ⁺¹` for the next step).
//! Instantiated for `f64` the kernels perform exactly the operations they always did.

use rayon::prelude::*;

use crate::grid::{Grid, dec, inc};
use crate::params::{Polymer, WALL_SPEED};
use crate::real::Real;
use crate::rows::{RowScratch, row};
use crate::simd;

/// Component indices.
pub const XX: usize = 0;
/// `C_yy`.
pub const YY: usize = 1;
/// `C_zz`.
pub const ZZ: usize = 2;
/// `C_xy`.
pub const XY: usize = 3;
/// `C_xz`.
pub const XZ: usize = 4;
/// `C_yz`.
pub const YZ: usize = 5;

/// Zeros appended to each component plane whose size is a multiple of [`PAD_PERIOD`] values.
/// 64 `f64`s (512 bytes): consecutive component planes then start eight cache lines apart in
/// the 4 KiB set period, as they do unpadded at 120 or 136 cells, where the conformation
/// update runs 10–15 % faster per cell than at 128 (docs/performance.md).
pub const PLANE_PAD: usize = 64;

/// Planes of a multiple of this many `f64`s (4 KiB) are padded by [`PLANE_PAD`].
const PAD_PERIOD: usize = 512;

/// Where a conformation field's values sit: component `c` of cell `(i, j, k)` at
/// `(6j + c)·stride + k·nx + i`. The `stride − nx·nz` values after each component plane are
/// padding: zero, never written by the update and never read into a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConfLayout {
    nx: usize,
    ny: usize,
    nz: usize,
    stride: usize,
}

impl ConfLayout {
    /// The layout the model uses on `grid`: planes padded by [`PLANE_PAD`] where their size
    /// is a multiple of 4 KiB.
    pub fn of(grid: &Grid) -> Self {
        let plane = grid.plane();
        let pad = if plane.is_multiple_of(PAD_PERIOD) {
            PLANE_PAD
        } else {
            0
        };
        Self::with_pad(grid, pad)
    }

    /// A layout with `pad` values after each component plane (the kernels' tests compare
    /// layouts).
    pub(crate) fn with_pad(grid: &Grid, pad: usize) -> Self {
        Self {
            nx: grid.nx,
            ny: grid.ny,
            nz: grid.nz,
            stride: grid.plane() + pad,
        }
    }

    /// Values from one component plane to the next.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Length of the field's vector, padding included.
    pub fn field_len(&self) -> usize {
        6 * self.ny * self.stride
    }

    /// Index of component `c` of cell `(i, j, k)`.
    #[inline(always)]
    pub fn index(&self, c: usize, i: usize, j: usize, k: usize) -> usize {
        (6 * j + c) * self.stride + k * self.nx + i
    }

    /// The `nx·nz` values of component `c` in cell plane `j` (without the padding).
    #[inline]
    pub fn component_plane(&self, c: usize, j: usize) -> std::ops::Range<usize> {
        let start = (6 * j + c) * self.stride;
        start..start + self.nx * self.nz
    }

    /// Every component plane in storage order (plane `j` outer, component inner): the order
    /// in which the checkpoint stores the values.
    pub fn component_planes(&self) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        (0..self.ny).flat_map(move |j| (0..6).map(move |c| self.component_plane(c, j)))
    }

    /// Values without the padding (`6·nx·ny·nz`).
    pub fn values(&self) -> usize {
        6 * self.nx * self.ny * self.nz
    }

    /// `values` in storage order without padding, placed in a padded vector.
    pub fn pad(&self, values: &[f64]) -> Vec<f64> {
        assert_eq!(values.len(), self.values(), "6·nx·ny·nz values");
        let mut out = vec![0.0; self.field_len()];
        let plane = self.nx * self.nz;
        for (range, src) in self.component_planes().zip(values.chunks_exact(plane)) {
            out[range].copy_from_slice(src);
        }
        out
    }
}

/// A read-only view of a conformation field.
#[derive(Clone, Copy)]
pub(crate) struct Conf<'a> {
    pub data: &'a [f64],
    pub grid: &'a Grid,
    pub layout: ConfLayout,
}

impl<'a> Conf<'a> {
    /// The field `data`, in the model's layout on `grid`.
    pub(crate) fn new(data: &'a [f64], grid: &'a Grid) -> Self {
        Self {
            data,
            grid,
            layout: ConfLayout::of(grid),
        }
    }

    #[inline]
    pub(crate) fn get(&self, c: usize, i: usize, j: usize, k: usize) -> f64 {
        self.data[self.layout.index(c, i, j, k)]
    }

    /// Row `k` of component `c` in plane `j`.
    #[inline(always)]
    pub(crate) fn row(&self, c: usize, j: usize, k: usize) -> &'a [f64] {
        let start = self.layout.index(c, 0, j, k);
        &self.data[start..start + self.grid.nx]
    }
}

/// Per-cell edge values, used by the reference kernels of the unit tests.
#[cfg(test)]
impl Conf<'_> {
    /// Value on the wall below cell row 0 (`jf = 0`) or above row `ny − 1` (`jf = ny`), by
    /// linear extrapolation `(3C₀ − C₁)/2`.
    #[inline]
    fn wall(&self, c: usize, i: usize, jf: usize, k: usize) -> f64 {
        let ny = self.grid.ny;
        if jf == 0 {
            1.5 * self.get(c, i, 0, k) - 0.5 * self.get(c, i, 1, k)
        } else {
            1.5 * self.get(c, i, ny - 1, k) - 0.5 * self.get(c, i, ny - 2, k)
        }
    }

    /// `C_xy` on the z-directed edge of x-face `i` and y-face `jf` (4-cell average; wall edges
    /// extrapolated).
    #[inline]
    pub(crate) fn edge_xy(&self, i: usize, jf: usize, k: usize) -> f64 {
        let im = dec(i, self.grid.nx);
        if jf == 0 || jf == self.grid.ny {
            0.5 * (self.wall(XY, im, jf, k) + self.wall(XY, i, jf, k))
        } else {
            0.25 * (self.get(XY, im, jf - 1, k)
                + self.get(XY, i, jf - 1, k)
                + self.get(XY, im, jf, k)
                + self.get(XY, i, jf, k))
        }
    }

    /// `C_xz` on the y-directed edge of x-face `i` and z-face `kf`.
    #[inline]
    pub(crate) fn edge_xz(&self, i: usize, j: usize, kf: usize) -> f64 {
        let im = dec(i, self.grid.nx);
        let km = dec(kf, self.grid.nz);
        0.25 * (self.get(XZ, im, j, km)
            + self.get(XZ, i, j, km)
            + self.get(XZ, im, j, kf)
            + self.get(XZ, i, j, kf))
    }

    /// `C_yz` on the x-directed edge of y-face `jf` and z-face `kf` (wall edges extrapolated).
    #[inline]
    pub(crate) fn edge_yz(&self, i: usize, jf: usize, kf: usize) -> f64 {
        let km = dec(kf, self.grid.nz);
        if jf == 0 || jf == self.grid.ny {
            0.5 * (self.wall(YZ, i, jf, km) + self.wall(YZ, i, jf, kf))
        } else {
            0.25 * (self.get(YZ, i, jf - 1, km)
                + self.get(YZ, i, jf - 1, kf)
                + self.get(YZ, i, jf, km)
                + self.get(YZ, i, jf, kf))
        }
    }
}

/// `a < b ? a : b`: the `minpd` instruction, and `f64::min` for non-NaN arguments (the limiter
/// only compares magnitudes, so signed zeros do not matter).
#[inline(always)]
fn min<T: Real>(a: T, b: T) -> T {
    if a < b { a } else { b }
}

/// Sign pattern of a row of face velocities: mixed, all `≥ 0`, or all `< 0` (see [`direction`]).
const MIXED: u8 = 0;
/// Every face velocity of the row is `≥ 0`.
const FORWARD: u8 = 1;
/// No face velocity of the row is `≥ 0`.
const BACKWARD: u8 = 2;

/// The sign pattern of a row of face velocities. Where the whole row flows one way (most rows
/// of a shear flow in x, and wherever v or w vanish), [`flux_in`] needs no per-face select: the
/// same formula, fewer instructions.
#[inline(always)]
fn direction<T: Real>(vel: &[T]) -> u8 {
    let forward = vel.iter().filter(|&&v| v >= T::ZERO).count();
    if forward == vel.len() {
        FORWARD
    } else if forward == 0 {
        BACKWARD
    } else {
        MIXED
    }
}

/// Upwind MUSCL flux through the face between cells `c0` and `c1` (with their outer neighbours
/// `cm` and `c2`) at face velocity `vel`:
/// `vel ≥ 0`: `vel (c0 + koren(c0 − cm, c1 − c0))`, else `vel (c1 + koren(c1 − c2, c0 − c1))`.
/// The upwind side is chosen by selecting the three cells first, so only one limited face value
/// is computed, without branches.
///
/// `D` is the sign pattern of the face velocities of the row ([`direction`]): with `FORWARD` or
/// `BACKWARD` the select is known at compile time.
#[inline(always)]
fn flux_in<T: Real, const D: u8>(cm: T, c0: T, c1: T, c2: T, vel: T) -> T {
    let pos = match D {
        FORWARD => true,
        BACKWARD => false,
        _ => vel >= T::ZERO,
    };
    let far = if pos { cm } else { c2 };
    let up = if pos { c0 } else { c1 };
    let down = if pos { c1 } else { c0 };
    vel * (up + koren(up - far, down - up))
}

/// `koren(d_up, d_down) = ½ φ(r) d_up`, the Koren-limited slope term: `d_up` is the difference
/// across the upwind cell, `d_down` across the face, `φ(r) = max(0, min(2r, (1 + 2r)/3, 2))`,
/// `r = d_down/d_up`. Written without branches (`min`, `copysign`, a select) so that the row
/// loops vectorise; bit for bit the branching form (`koren_branching` in the tests) for every
/// non-NaN input.
#[inline(always)]
fn koren<T: Real>(d_up: T, d_down: T) -> T {
    let (a, b) = (d_up.abs(), d_down.abs());
    let lim =
        (T::HALF * min(min(T::TWO * b, (a + T::TWO * b) / T::THREE), T::TWO * a)).copysign(d_up);
    if d_up * d_down <= T::ZERO {
        T::ZERO
    } else {
        lim
    }
}

/// Fluxes of a row of faces: `out[i] = flux_in(cm[i], c0[i], c1[i], c2[i], vel[i])`, `dir` the
/// sign pattern of `vel`.
fn flux_row<T: Real>(out: &mut [T], cm: &[T], c0: &[T], c1: &[T], c2: &[T], vel: &[T], dir: u8) {
    match dir {
        FORWARD => flux_row_in::<T, FORWARD>(out, cm, c0, c1, c2, vel),
        BACKWARD => flux_row_in::<T, BACKWARD>(out, cm, c0, c1, c2, vel),
        _ => flux_row_in::<T, MIXED>(out, cm, c0, c1, c2, vel),
    }
}

/// [`flux_row`] for one sign pattern. A function of its own so that the output is a `noalias`
/// argument and the loop vectorises without run-time overlap checks; compiled for the widest
/// instruction set the CPU has ([`simd::vectorized`]).
#[inline(never)]
fn flux_row_in<T: Real, const D: u8>(
    out: &mut [T],
    cm: &[T],
    c0: &[T],
    c1: &[T],
    c2: &[T],
    vel: &[T],
) {
    simd::vectorized(
        #[inline(always)]
        || flux_row_body::<T, D>(out, cm, c0, c1, c2, vel),
    );
}

#[inline(always)]
fn flux_row_body<T: Real, const D: u8>(
    out: &mut [T],
    cm: &[T],
    c0: &[T],
    c1: &[T],
    c2: &[T],
    vel: &[T],
) {
    let n = out.len();
    let (cm, c0, c1, c2, vel) = (&cm[..n], &c0[..n], &c1[..n], &c2[..n], &vel[..n]);
    for i in 0..n {
        out[i] = flux_in::<T, D>(cm[i], c0[i], c1[i], c2[i], vel[i]);
    }
}

/// `∇·(u C)` of one component on one x-row, from the row's x-face fluxes `xf` (`nx + 1`, the
/// last repeating the first), its y-face flux below (`ys`, carried from the row below, 0 at the
/// wall) and z-face flux below (`zb`, carried from the previous z-row). Computes the fluxes of
/// the faces above (the y-face only below the upper wall, `NORTH`) and leaves them in `ys` and
/// `zb` for the next rows. `DY`, `DZ`: the sign patterns of `vn` and `wt` ([`direction`]).
#[inline(never)]
fn divergence_row<T: Real, const NORTH: bool, const DY: u8, const DZ: u8>(
    adv: &mut [T],
    ys: &mut [T],
    zb: &mut [T],
    xf: &[T],
    c0: &[T],
    yrows: (&[T], &[T], &[T], &[T]),
    zrows: (&[T], &[T], &[T], &[T]),
    ih: T,
) {
    simd::vectorized(
        #[inline(always)]
        || {
            divergence_row_body::<T, NORTH, DY, DZ>(adv, ys, zb, xf, c0, yrows, zrows, ih);
        },
    );
}

#[inline(always)]
fn divergence_row_body<T: Real, const NORTH: bool, const DY: u8, const DZ: u8>(
    adv: &mut [T],
    ys: &mut [T],
    zb: &mut [T],
    xf: &[T],
    c0: &[T],
    (cym, cyp, cypp, vn): (&[T], &[T], &[T], &[T]),
    (czm, czp, czpp, wt): (&[T], &[T], &[T], &[T]),
    ih: T,
) {
    let n = adv.len();
    let (ys, zb, xf, c0) = (&mut ys[..n], &mut zb[..n], &xf[..n + 1], &c0[..n]);
    let (cym, cyp, cypp, vn) = (&cym[..n], &cyp[..n], &cypp[..n], &vn[..n]);
    let (czm, czp, czpp, wt) = (&czm[..n], &czp[..n], &czpp[..n], &wt[..n]);
    for i in 0..n {
        let fx = xf[i + 1] - xf[i];
        let fyn = if NORTH {
            flux_in::<T, DY>(cym[i], c0[i], cyp[i], cypp[i], vn[i])
        } else {
            T::ZERO
        };
        let top = flux_in::<T, DZ>(czm[i], c0[i], czp[i], czpp[i], wt[i]);
        let fz = top - zb[i];
        adv[i] = (fx + fyn - ys[i] + fz) * ih;
        ys[i] = fyn;
        zb[i] = top;
    }
}

/// Calls [`divergence_row`] with the wall switch and the sign patterns known at compile time.
#[inline(always)]
fn divergence_dispatch<T: Real>(
    north: bool,
    dy: u8,
    dz: u8,
    (adv, ys, zb): (&mut [T], &mut [T], &mut [T]),
    xf: &[T],
    c0: &[T],
    yrows: (&[T], &[T], &[T], &[T]),
    zrows: (&[T], &[T], &[T], &[T]),
    ih: T,
) {
    macro_rules! go {
        ($n:expr, $dy:expr) => {
            match dz {
                FORWARD => {
                    divergence_row::<T, $n, $dy, FORWARD>(adv, ys, zb, xf, c0, yrows, zrows, ih)
                }
                BACKWARD => {
                    divergence_row::<T, $n, $dy, BACKWARD>(adv, ys, zb, xf, c0, yrows, zrows, ih)
                }
                _ => divergence_row::<T, $n, $dy, MIXED>(adv, ys, zb, xf, c0, yrows, zrows, ih),
            }
        };
    }
    match (north, dy) {
        (true, FORWARD) => go!(true, FORWARD),
        (true, BACKWARD) => go!(true, BACKWARD),
        (true, _) => go!(true, MIXED),
        // no y-face above: its sign pattern does not matter
        (false, _) => go!(false, MIXED),
    }
}

/// The pointwise part of the update: transport, stretching, Giesekus term and implicit
/// relaxation. `c` holds `Cⁿ` on entry and `Cⁿ⁺¹` on return; `adv` is the flux divergence
/// `∇·(u C)` and `l[a][b] = ∂u_a/∂x_b`, whose trace is taken as `∇·u`: the update transports
/// with `u·∇C = ∇·(u C) − C ∇·u`, the non-conservative form of eq. 15.
#[inline]
pub fn update_point(c: &mut [f64; 6], l: &[[f64; 3]; 3], adv: &[f64; 6], dt: f64, p: &Polymer) {
    let k = PointCoefficients::new(dt, p);
    let inc = if p.alpha != 0.0 {
        increments::<f64, true>(c, l, adv, k.q)
    } else {
        increments::<f64, false>(c, l, adv, k.q)
    };
    for n in 0..6 {
        c[n] = (c[n] + k.dt * inc[n]) * k.relax;
    }
}

/// The step's constants of [`update_point`], computed once per step.
#[derive(Debug, Clone, Copy)]
struct PointCoefficients {
    dt: f64,
    /// `α / De`.
    q: f64,
    /// `1 / (1 + Δt/De)`.
    relax: f64,
}

impl PointCoefficients {
    fn new(dt: f64, p: &Polymer) -> Self {
        Self {
            dt,
            q: p.alpha / p.de,
            relax: 1.0 / (1.0 + dt / p.de),
        }
    }
}

/// The rate of the update without its relaxation, `L C + C Lᵀ + L + Lᵀ − q C² − u·∇C`, with
/// the Giesekus term present (`GIESEKUS`, α ≠ 0, `q = α/De`) or absent (Oldroyd-B): the update
/// is then `Cⁿ⁺¹ = (Cⁿ + Δt·rate) / (1 + Δt/De)`, always accumulated in `f64`.
#[inline(always)]
fn increments<T: Real, const GIESEKUS: bool>(
    c: &[T; 6],
    l: &[[T; 3]; 3],
    adv: &[T; 6],
    q: T,
) -> [T; 6] {
    let m = |a: usize, b: usize| -> T {
        // (L C)_ab with C symmetric
        let col = |k: usize| -> T {
            match (k, b) {
                (0, 0) => c[XX],
                (1, 1) => c[YY],
                (2, 2) => c[ZZ],
                (0, 1) | (1, 0) => c[XY],
                (0, 2) | (2, 0) => c[XZ],
                _ => c[YZ],
            }
        };
        l[a][0] * col(0) + l[a][1] * col(1) + l[a][2] * col(2)
    };
    let two = T::TWO;
    let mut rate = [
        two * m(0, 0) + two * l[0][0],
        two * m(1, 1) + two * l[1][1],
        two * m(2, 2) + two * l[2][2],
        m(0, 1) + m(1, 0) + l[0][1] + l[1][0],
        m(0, 2) + m(2, 0) + l[0][2] + l[2][0],
        m(1, 2) + m(2, 1) + l[1][2] + l[2][1],
    ];
    if GIESEKUS {
        let (xx, yy, zz, xy, xz, yz) = (c[XX], c[YY], c[ZZ], c[XY], c[XZ], c[YZ]);
        rate[XX] = rate[XX] - q * (xx * xx + xy * xy + xz * xz);
        rate[YY] = rate[YY] - q * (xy * xy + yy * yy + yz * yz);
        rate[ZZ] = rate[ZZ] - q * (xz * xz + yz * yz + zz * zz);
        rate[XY] = rate[XY] - q * (xx * xy + xy * yy + xz * yz);
        rate[XZ] = rate[XZ] - q * (xx * xz + xy * yz + xz * zz);
        rate[YZ] = rate[YZ] - q * (xy * xz + yy * yz + yz * zz);
    }
    // u·∇C = ∇·(u C) − C ∇·u, with ∇·u the discrete divergence of the cell's own face
    // velocities (the trace of the compact diagonal of L): the same faces the fluxes use, so a
    // uniform C is transported exactly (to rounding) by any velocity, divergence-free or not.
    let div = l[0][0] + l[1][1] + l[2][2];
    std::array::from_fn(|n| rate[n] - (adv[n] - c[n] * div))
}

/// The velocity rows around cell row `(j, k)` that the velocity gradient needs; the rows
/// across a wall are absent (`None`) and replaced by the wall ghosts of solver.md §4.1.
pub(crate) struct GradientRows<'a, T> {
    ue: &'a [T],
    u_up: Option<&'a [T]>,
    u_dn: Option<&'a [T]>,
    u_zp: &'a [T],
    u_zm: &'a [T],
    vs: &'a [T],
    vn: &'a [T],
    vs_zp: &'a [T],
    vn_zp: &'a [T],
    vs_zm: &'a [T],
    vn_zm: &'a [T],
    wb: &'a [T],
    wt: &'a [T],
    w_up: Option<(&'a [T], &'a [T])>,
    w_dn: Option<(&'a [T], &'a [T])>,
}

/// The velocity rows of [`GradientRows`] cut to the row length, those across a wall empty.
pub(crate) struct VelRows<'a, T> {
    ue: &'a [T],
    u_up: &'a [T],
    u_dn: &'a [T],
    u_zp: &'a [T],
    u_zm: &'a [T],
    vs: &'a [T],
    vn: &'a [T],
    vs_zp: &'a [T],
    vn_zp: &'a [T],
    vs_zm: &'a [T],
    vn_zm: &'a [T],
    wb: &'a [T],
    wt: &'a [T],
    w_up0: &'a [T],
    w_up1: &'a [T],
    w_dn0: &'a [T],
    w_dn1: &'a [T],
}

impl<'a, T: Real> VelRows<'a, T> {
    /// The rows of `r` cut to `nx` (so that the loops need no bounds checks).
    #[inline(always)]
    pub(crate) fn cut<const NORTH: bool, const SOUTH: bool>(
        r: &GradientRows<'a, T>,
        nx: usize,
    ) -> Self {
        let empty: &[T] = &[];
        let cut = |a: &'a [T]| &a[..nx];
        let (w_up0, w_up1) = match r.w_up {
            Some((a, b)) if NORTH => (cut(a), cut(b)),
            _ => (empty, empty),
        };
        let (w_dn0, w_dn1) = match r.w_dn {
            Some((a, b)) if SOUTH => (cut(a), cut(b)),
            _ => (empty, empty),
        };
        Self {
            ue: cut(r.ue),
            u_up: if NORTH {
                cut(r.u_up.unwrap_or(empty))
            } else {
                empty
            },
            u_dn: if SOUTH {
                cut(r.u_dn.unwrap_or(empty))
            } else {
                empty
            },
            u_zp: cut(r.u_zp),
            u_zm: cut(r.u_zm),
            vs: cut(r.vs),
            vn: cut(r.vn),
            vs_zp: cut(r.vs_zp),
            vn_zp: cut(r.vn_zp),
            vs_zm: cut(r.vs_zm),
            vn_zm: cut(r.vn_zm),
            wb: cut(r.wb),
            wt: cut(r.wt),
            w_up0,
            w_up1,
            w_dn0,
            w_dn1,
        }
    }
}

/// `L_ab = ∂u_a/∂x_b` at the centre of cell `i` of a row (solver.md §4.1), with its periodic
/// x-neighbours `im`, `ip`; the wall ghosts where `NORTH`/`SOUTH` is false.
#[inline(always)]
pub(crate) fn gradient<T: Real, const NORTH: bool, const SOUTH: bool>(
    r: &VelRows<'_, T>,
    i: usize,
    im: usize,
    ip: usize,
    ih: T,
) -> [[T; 3]; 3] {
    let half = T::HALF * ih;
    let wall = T::TWO * T::narrow(WALL_SPEED);
    let (ue, vs, vn, wb, wt) = (r.ue, r.vs, r.vn, r.wb, r.wt);
    let ub = T::HALF * (ue[i] + ue[ip]);
    let uy_p = if NORTH {
        T::HALF * (r.u_up[i] + r.u_up[ip])
    } else {
        wall - ub
    };
    let uy_m = if SOUTH {
        T::HALF * (r.u_dn[i] + r.u_dn[ip])
    } else {
        -wall - ub
    };
    let wbar = T::HALF * (wb[i] + wt[i]);
    let wy_p = if NORTH {
        T::HALF * (r.w_up0[i] + r.w_up1[i])
    } else {
        -wbar
    };
    let wy_m = if SOUTH {
        T::HALF * (r.w_dn0[i] + r.w_dn1[i])
    } else {
        -wbar
    };
    [
        [
            (ue[ip] - ue[i]) * ih,
            (uy_p - uy_m) * half,
            T::HALF * (r.u_zp[i] + r.u_zp[ip] - r.u_zm[i] - r.u_zm[ip]) * half,
        ],
        [
            T::HALF * (vs[ip] + vn[ip] - vs[im] - vn[im]) * half,
            (vn[i] - vs[i]) * ih,
            T::HALF * (r.vs_zp[i] + r.vn_zp[i] - r.vs_zm[i] - r.vn_zm[i]) * half,
        ],
        [
            T::HALF * (wb[ip] + wt[ip] - wb[im] - wt[im]) * half,
            (wy_p - wy_m) * half,
            (wt[i] - wb[i]) * ih,
        ],
    ]
}

/// Calls `$at!(i, im, ip)` for every cell of a row of `$nx`, with its periodic neighbours: the
/// two ends apart, so that the interior loop vectorises. The fused per-cell form, now the
/// tests' reference of the tiled kernels.
#[cfg(test)]
macro_rules! for_each_cell {
    ($nx:expr, $at:ident) => {{
        let nx = $nx;
        if nx < 3 {
            for i in 0..nx {
                $at!(i, (i + nx - 1) % nx, (i + 1) % nx);
            }
        } else {
            $at!(0, nx - 1, 1);
            for i in 1..nx - 1 {
                $at!(i, i - 1, i + 1);
            }
            $at!(nx - 1, nx - 2, 0);
        }
    }};
}

/// Velocity gradient (solver.md §4.1) and the pointwise update of one x-row: `o*` receive
/// `Cⁿ⁺¹` from the rows `c` of `Cⁿ` and the advective divergences `adv` (six rows of `nx`).
/// `NORTH`/`SOUTH`: whether a cell row lies above/below (otherwise the wall ghosts apply). A
/// tile of [`TILE`] cells at a time: the gradient into `tile`, then the update reading it (the
/// same operations as the fused per-cell form, so the same bits). The `f64` path; the `f32`
/// one splits the row in [`increment_row`] and [`accumulate_row`].
///
/// The six output rows are separate `&mut` parameters (not an array of them) so that each is a
/// `noalias` argument: only then does the loop vectorise. Compiled for the widest instruction
/// set the CPU has ([`simd::vectorized`]).
#[inline(never)]
fn update_row<T: Real, const NORTH: bool, const SOUTH: bool, const GIESEKUS: bool>(
    o0: &mut [f64],
    o1: &mut [f64],
    o2: &mut [f64],
    o3: &mut [f64],
    o4: &mut [f64],
    o5: &mut [f64],
    c: &[&[T]; 6],
    adv: &[T],
    r: &GradientRows<'_, T>,
    (k, tile): (&PointCoefficients, &mut GradientTile<T>),
    ih: T,
) {
    simd::vectorized(
        #[inline(always)]
        || {
            update_row_body::<T, NORTH, SOUTH, GIESEKUS>(
                o0, o1, o2, o3, o4, o5, c, adv, r, k, tile, ih,
            );
        },
    );
}

#[inline(always)]
fn update_row_body<T: Real, const NORTH: bool, const SOUTH: bool, const GIESEKUS: bool>(
    o0: &mut [f64],
    o1: &mut [f64],
    o2: &mut [f64],
    o3: &mut [f64],
    o4: &mut [f64],
    o5: &mut [f64],
    c: &[&[T]; 6],
    adv: &[T],
    r: &GradientRows<'_, T>,
    k: &PointCoefficients,
    l: &mut GradientTile<T>,
    ih: T,
) {
    let nx = o0.len();
    let vel = VelRows::cut::<NORTH, SOUTH>(r, nx);
    let q = T::narrow(k.q);
    let mut t0 = 0;
    while t0 < nx {
        let len = (nx - t0).min(TILE);
        gradient_tile::<T, NORTH, SOUTH>(l, &vel, t0, len, ih);
        let t = t0..t0 + len;
        let (o0, o1, o2, o3, o4, o5) = (
            &mut o0[t.clone()],
            &mut o1[t.clone()],
            &mut o2[t.clone()],
            &mut o3[t.clone()],
            &mut o4[t.clone()],
            &mut o5[t.clone()],
        );
        let c: [&[T]; 6] = std::array::from_fn(|n| &c[n][t.clone()]);
        let adv: [&[T]; 6] = std::array::from_fn(|n| &adv[n * nx + t0..n * nx + t0 + len]);
        for ii in 0..len {
            let g = tile_gradient(l, ii);
            let cc: [T; 6] = std::array::from_fn(|n| c[n][ii]);
            let a: [T; 6] = std::array::from_fn(|n| adv[n][ii]);
            let inc = increments::<T, GIESEKUS>(&cc, &g, &a, q);
            let new = |n: usize| (cc[n].widen() + k.dt * inc[n].widen()) * k.relax;
            o0[ii] = new(0);
            o1[ii] = new(1);
            o2[ii] = new(2);
            o3[ii] = new(3);
            o4[ii] = new(4);
            o5[ii] = new(5);
        }
        t0 += len;
    }
}

/// Cells per tile of the split pointwise update ([`update_row`], [`increment_row`]): a row is
/// done a tile at a time, first the nine components of the velocity gradient of the tile's
/// cells into a [`GradientTile`] (4.5 KiB in `f64`, which stays in L1), then the pointwise
/// update reading them. Each loop streams fewer rows than the fused one did (17 velocity rows
/// in the first; `Cⁿ`, the divergences and the outputs in the second), so fewer pointers and
/// live values than registers; the tile's rows sit at fixed offsets from one stack address.
pub(crate) const TILE: usize = 64;

/// The velocity gradient of a tile of [`TILE`] cells: `L_ab` of cell `t0 + ii` at
/// `(3a + b)·TILE + ii`. Part of the per-thread scratch ([`block_scratch_len`]), so that it is
/// neither allocated nor cleared per row.
pub(crate) type GradientTile<T> = [T; 9 * TILE];

/// Fills `l` with the velocity gradient ([`gradient`]) of cells `t0..t0 + len` of a row of
/// `vel.ue.len()` cells (`len ≤ TILE`), with the periodic x-neighbours; the two ends of the row
/// apart, so that the interior loop vectorises.
#[inline(always)]
pub(crate) fn gradient_tile<T: Real, const NORTH: bool, const SOUTH: bool>(
    l: &mut GradientTile<T>,
    vel: &VelRows<'_, T>,
    t0: usize,
    len: usize,
    ih: T,
) {
    let nx = vel.ue.len();
    let end = t0 + len;
    assert!(len <= TILE && end <= nx, "a tile of the row");
    macro_rules! put {
        ($i:expr, $im:expr, $ip:expr) => {{
            let i = $i;
            let g = gradient::<T, NORTH, SOUTH>(vel, i, $im, $ip, ih);
            let ii = i - t0;
            for a in 0..3 {
                for b in 0..3 {
                    l[(3 * a + b) * TILE + ii] = g[a][b];
                }
            }
        }};
    }
    if nx < 3 {
        for i in t0..end {
            put!(i, (i + nx - 1) % nx, (i + 1) % nx);
        }
        return;
    }
    let lo = if t0 == 0 { 1 } else { t0 };
    let hi = if end == nx { nx - 1 } else { end };
    if t0 == 0 {
        put!(0, nx - 1, 1);
    }
    for i in lo..hi {
        put!(i, i - 1, i + 1);
    }
    if end == nx {
        put!(nx - 1, nx - 2, 0);
    }
}

/// `L` of cell `ii` of a tile.
#[inline(always)]
fn tile_gradient<T: Real>(l: &GradientTile<T>, ii: usize) -> [[T; 3]; 3] {
    std::array::from_fn(|a| std::array::from_fn(|b| l[(3 * a + b) * TILE + ii]))
}

/// The first half of the split pointwise update (the `f32` path): the velocity gradient and
/// the rate ([`increments`]) of one x-row in `T` alone, so that the loop runs at `T`'s vector
/// width. `a*` hold the advective divergences on entry and the rates on return.
#[inline(never)]
fn increment_row<T: Real, const NORTH: bool, const SOUTH: bool, const GIESEKUS: bool>(
    [a0, a1, a2, a3, a4, a5]: [&mut [T]; 6],
    c: &[&[T]; 6],
    r: &GradientRows<'_, T>,
    (q, tile): (T, &mut GradientTile<T>),
    ih: T,
) {
    simd::vectorized(
        #[inline(always)]
        || {
            increment_row_body::<T, NORTH, SOUTH, GIESEKUS>(
                a0, a1, a2, a3, a4, a5, c, r, q, tile, ih,
            );
        },
    );
}

#[inline(always)]
fn increment_row_body<T: Real, const NORTH: bool, const SOUTH: bool, const GIESEKUS: bool>(
    a0: &mut [T],
    a1: &mut [T],
    a2: &mut [T],
    a3: &mut [T],
    a4: &mut [T],
    a5: &mut [T],
    c: &[&[T]; 6],
    r: &GradientRows<'_, T>,
    q: T,
    l: &mut GradientTile<T>,
    ih: T,
) {
    let nx = a0.len();
    let vel = VelRows::cut::<NORTH, SOUTH>(r, nx);
    let mut t0 = 0;
    while t0 < nx {
        let len = (nx - t0).min(TILE);
        gradient_tile::<T, NORTH, SOUTH>(l, &vel, t0, len, ih);
        let t = t0..t0 + len;
        let (a0, a1, a2, a3, a4, a5) = (
            &mut a0[t.clone()],
            &mut a1[t.clone()],
            &mut a2[t.clone()],
            &mut a3[t.clone()],
            &mut a4[t.clone()],
            &mut a5[t.clone()],
        );
        let c: [&[T]; 6] = std::array::from_fn(|n| &c[n][t.clone()]);
        for ii in 0..len {
            let g = tile_gradient(l, ii);
            let cc: [T; 6] = std::array::from_fn(|n| c[n][ii]);
            let a = [a0[ii], a1[ii], a2[ii], a3[ii], a4[ii], a5[ii]];
            let inc = increments::<T, GIESEKUS>(&cc, &g, &a, q);
            a0[ii] = inc[0];
            a1[ii] = inc[1];
            a2[ii] = inc[2];
            a3[ii] = inc[3];
            a4[ii] = inc[4];
            a5[ii] = inc[5];
        }
        t0 += len;
    }
}

/// The second half of the split update: `o_n = (Cⁿ_n + Δt·rate_n)/(1 + Δt/De)` in `f64`, from
/// the `f64` rows `c64` of `Cⁿ` and the rates `inc` (six rows of `nx`) of [`increment_row`].
/// `o32` receives `Cⁿ⁺¹` rounded to `T`: the next step's input, so that it need not be rounded
/// from the whole field again.
#[inline(never)]
fn accumulate_row<T: Real>(
    o: [&mut [f64]; 6],
    o32: [&mut [T]; 6],
    c64: &[&[f64]; 6],
    inc: &[T],
    k: &PointCoefficients,
) {
    simd::vectorized(
        #[inline(always)]
        || {
            for (n, (o, o32)) in o.into_iter().zip(o32).enumerate() {
                let nx = o.len();
                accumulate_one(o, o32, c64[n], &inc[n * nx..(n + 1) * nx], k);
            }
        },
    );
}

#[inline(always)]
fn accumulate_one<T: Real>(
    o: &mut [f64],
    o32: &mut [T],
    c: &[f64],
    inc: &[T],
    k: &PointCoefficients,
) {
    let n = o.len();
    let (o32, c, inc) = (&mut o32[..n], &c[..n], &inc[..n]);
    for i in 0..n {
        let x = (c[i] + k.dt * inc[i].widen()) * k.relax;
        o[i] = x;
        o32[i] = T::narrow(x);
    }
}

/// `ext[q] = c[(q − 2) mod n]` for `q` in `0..n + 3`.
#[inline(always)]
fn periodic_extension<T: Real>(ext: &mut [T], c: &[T]) {
    let n = c.len();
    if n >= 2 {
        ext[..2].copy_from_slice(&c[n - 2..]);
        ext[2..n + 2].copy_from_slice(c);
        ext[n + 2] = c[0];
    } else {
        ext[..n + 3].fill(c[0]);
    }
}

/// y-planes per parallel task of [`advance`]: a task walks its planes in order and carries
/// the y-face fluxes from one plane to the next, so only its first plane computes the faces
/// below it a second time. A function of `ny` alone (the split never changes the numbers, but
/// this keeps the work identical for every thread count).
fn block_planes(ny: usize) -> usize {
    (ny / 8).clamp(1, 16)
}

/// Scratch values per thread that [`advance`] needs on a grid.
pub(crate) fn scratch_len(grid: &Grid) -> usize {
    block_scratch_len(grid.nx, block_planes(grid.ny))
}

/// Scratch values of a task of `block` planes of rows of `nx` cells: the periodic extension
/// of a row, its x-face fluxes, six rows of divergences, the six y-face rows carried upwards,
/// the velocity gradient of a tile ([`GradientTile`]) and the six z-face rows carried along z
/// for each plane.
fn block_scratch_len(nx: usize, block: usize) -> usize {
    (nx + 3) + (nx + 1) + 12 * nx + 9 * TILE + 6 * nx * block
}

/// The inputs of [`advance`] in the arithmetic `T`: the velocity components and `Cⁿ`, either
/// the state's own `f64` fields or their `f32` copies ([`crate::real::narrow_into`]).
pub(crate) struct Inputs<'a, T> {
    /// `u`, `v`, `w` at `tⁿ⁺¹`.
    pub(crate) vel: [&'a [T]; 3],
    /// `Cⁿ` in `T`.
    pub(crate) conf: &'a [T],
}

/// Advances the conformation field `old` into `new` with the velocity `(u, v, w)` at `tⁿ⁺¹`:
/// [`convect`] with the conformation form's pointwise update ([`UpperConvected`]).
///
/// The arithmetic is `T`'s: with `f64` the inputs are the state's fields (`input.conf` is
/// `old`); with `f32` they are its rounded copies, the fluxes, the velocity gradient and the
/// rate are computed in `f32` (eight lanes per AVX2 instruction), and only the final
/// `Cⁿ⁺¹ = (Cⁿ + Δt·rate)/(1 + Δt/De)` is accumulated in `f64`, on the `f64` `old`, so the
/// state keeps its precision and only the increment carries `f32` rounding. Then `new32`
/// (required) receives `Cⁿ⁺¹` rounded to `f32`, the next step's `input.conf`; with `f64` it is
/// not used (pass `None`).
pub(crate) fn advance<T: Real>(
    grid: &Grid,
    polymer: &Polymer,
    dt: f64,
    input: Inputs<'_, T>,
    old: &[f64],
    (new, new32): (&mut [f64], Option<&mut [T]>),
    scratch: &RowScratch<T>,
) {
    let update = UpperConvected::new(dt, polymer);
    convect(grid, &update, input, old, (new, new32), scratch);
}

/// [`advance`] with `block` planes per task and the fields in `layout` (the result depends on
/// neither).
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
fn advance_in_blocks<T: Real>(
    grid: &Grid,
    layout: ConfLayout,
    polymer: &Polymer,
    dt: f64,
    input: Inputs<'_, T>,
    old: &[f64],
    (new, new32): (&mut [f64], Option<&mut [T]>),
    scratch: &RowScratch<T>,
    block: usize,
) {
    let update = UpperConvected::new(dt, polymer);
    convect_in_blocks(
        grid,
        layout,
        &update,
        input,
        old,
        (new, new32),
        scratch,
        block,
    );
}

/// The pointwise part of a tensor field's update, applied by [`convect`] to each cell row once
/// its advective divergences are known: the constitutive model's seam. The conformation form
/// ([`UpperConvected`]) and the log form (`crate::logconf`) implement it.
pub(crate) trait RowUpdate<T: Real>: Sync {
    /// Writes the new values of one cell row into `row.out` (and `row.out32`).
    fn row(&self, row: PointRow<'_, T>);
}

/// One cell row `(j, k)` handed to a [`RowUpdate`].
pub(crate) struct PointRow<'a, T> {
    /// Whether a cell row lies above (otherwise the upper wall's ghosts apply).
    pub(crate) north: bool,
    /// Whether a cell row lies below.
    pub(crate) south: bool,
    /// The row's plane `j` and its index `k` along z.
    pub(crate) j: usize,
    pub(crate) k: usize,
    /// The six components of the new field on this row.
    pub(crate) out: [&'a mut [f64]; 6],
    /// Their copy rounded to `T`, where `T` is narrower than `f64` (`None` for `f64`).
    pub(crate) out32: Option<[&'a mut [T]; 6]>,
    /// The six components of the old field in `T`.
    pub(crate) c: [&'a [T]; 6],
    /// The six components of the old field in `f64`.
    pub(crate) c64: [&'a [f64]; 6],
    /// `∇·(u X)` of the six components (six rows of `nx`); scratch the update may overwrite.
    pub(crate) adv: &'a mut [T],
    /// The velocity rows of the velocity gradient.
    pub(crate) rows: GradientRows<'a, T>,
    /// Scratch for the velocity gradient of a tile of the row ([`TILE`]).
    pub(crate) tile: &'a mut GradientTile<T>,
    /// `1/h`.
    pub(crate) ih: T,
}

/// The conformation form's pointwise update (paper eq. 15): [`update_point`] row by row.
pub(crate) struct UpperConvected {
    coef: PointCoefficients,
    giesekus: bool,
}

impl UpperConvected {
    fn new(dt: f64, polymer: &Polymer) -> Self {
        Self {
            coef: PointCoefficients::new(dt, polymer),
            giesekus: polymer.alpha != 0.0,
        }
    }
}

impl<T: Real> RowUpdate<T> for UpperConvected {
    #[inline(always)]
    fn row(&self, r: PointRow<'_, T>) {
        let PointRow {
            north,
            south,
            j: _,
            k: _,
            out: [o0, o1, o2, o3, o4, o5],
            out32,
            c,
            c64,
            adv,
            rows,
            tile,
            ih,
        } = r;
        let (coef, giesekus) = (&self.coef, self.giesekus);
        if let Some(o32) = out32 {
            // split: the rate at T's width, then the f64 accumulation
            let mut a = adv.chunks_exact_mut(c[0].len());
            let a: [&mut [T]; 6] = std::array::from_fn(|_| a.next().expect("six rows"));
            let q = (T::narrow(coef.q), tile);
            match (north, south, giesekus) {
                (true, true, true) => increment_row::<T, true, true, true>(a, &c, &rows, q, ih),
                (true, false, true) => increment_row::<T, true, false, true>(a, &c, &rows, q, ih),
                (false, true, true) => increment_row::<T, false, true, true>(a, &c, &rows, q, ih),
                (true, true, false) => increment_row::<T, true, true, false>(a, &c, &rows, q, ih),
                (true, false, false) => increment_row::<T, true, false, false>(a, &c, &rows, q, ih),
                (false, true, false) => increment_row::<T, false, true, false>(a, &c, &rows, q, ih),
                (false, false, _) => unreachable!("ny ≥ 2 cells between the walls"),
            }
            accumulate_row([o0, o1, o2, o3, o4, o5], o32, &c64, adv, coef);
            return;
        }
        let cs = &c;
        let adv = &*adv;
        let coef = (coef, tile);
        match (north, south, giesekus) {
            (true, true, true) => {
                update_row::<T, true, true, true>(o0, o1, o2, o3, o4, o5, cs, adv, &rows, coef, ih)
            }
            (true, false, true) => {
                update_row::<T, true, false, true>(o0, o1, o2, o3, o4, o5, cs, adv, &rows, coef, ih)
            }
            (false, true, true) => {
                update_row::<T, false, true, true>(o0, o1, o2, o3, o4, o5, cs, adv, &rows, coef, ih)
            }
            (true, true, false) => {
                update_row::<T, true, true, false>(o0, o1, o2, o3, o4, o5, cs, adv, &rows, coef, ih)
            }
            (true, false, false) => update_row::<T, true, false, false>(
                o0, o1, o2, o3, o4, o5, cs, adv, &rows, coef, ih,
            ),
            (false, true, false) => update_row::<T, false, true, false>(
                o0, o1, o2, o3, o4, o5, cs, adv, &rows, coef, ih,
            ),
            (false, false, _) => unreachable!("ny ≥ 2 cells between the walls"),
        }
    }
}

/// MUSCL convection of a symmetric tensor field `old` (six components in [`ConfLayout`]) into
/// `new` with the velocity `(u, v, w)` at `tⁿ⁺¹`, the pointwise part of the update being
/// `update`'s: the conformation `C` ([`advance`]) and the log-conformation `Ψ`
/// (`crate::logconf::advance`) share it.
///
/// Parallel over blocks of y-planes ([`block_planes`]); within a block, z-rows outside and the
/// block's planes inside. Per cell row two passes: the six advective divergences into a row
/// buffer (each face flux computed once: x-faces per row, z-faces carried along z per plane,
/// y-faces carried along y), then [`RowUpdate::row`] (the velocity gradient and the pointwise
/// update). `input` holds the fields in `T` (see [`advance`]); `new32` is `Some` exactly
/// when `T` is narrower than `f64`.
pub(crate) fn convect<T: Real, U: RowUpdate<T>>(
    grid: &Grid,
    update: &U,
    input: Inputs<'_, T>,
    old: &[f64],
    (new, new32): (&mut [f64], Option<&mut [T]>),
    scratch: &RowScratch<T>,
) {
    let block = block_planes(grid.ny);
    let layout = ConfLayout::of(grid);
    convect_in_blocks(
        grid,
        layout,
        update,
        input,
        old,
        (new, new32),
        scratch,
        block,
    );
}

/// [`convect`] with `block` planes per task and the fields in `layout` (the result depends on
/// neither).
#[allow(clippy::too_many_arguments)]
fn convect_in_blocks<T: Real, U: RowUpdate<T>>(
    grid: &Grid,
    layout: ConfLayout,
    update: &U,
    input: Inputs<'_, T>,
    old: &[f64],
    (new, new32): (&mut [f64], Option<&mut [T]>),
    scratch: &RowScratch<T>,
    block: usize,
) {
    assert_eq!(
        new32.is_none(),
        T::IS_F64,
        "the rounded copy of Cⁿ⁺¹ is written exactly when the arithmetic is narrower than f64"
    );
    let Grid { nx, ny, nz, h, .. } = *grid;
    let ih = T::narrow(1.0 / h);
    let stride = layout.stride();
    // the velocity fields' plane stride (`Grid::stride`), not the conformation's
    let vstride = grid.stride();
    for field in [old.len(), new.len(), input.conf.len()] {
        assert_eq!(
            field,
            layout.field_len(),
            "conformation fields in the layout"
        );
    }
    let [u, v, w] = input.vel;
    let conf = input.conf;
    let crow = |n: usize, j: usize, k: usize| {
        let start = layout.index(n, 0, j, k);
        &conf[start..start + nx]
    };
    let crow64 = |n: usize, j: usize, k: usize| {
        let start = layout.index(n, 0, j, k);
        &old[start..start + nx]
    };
    let chunk = 6 * stride * block;
    let body = |b: usize, out: &mut [f64], out32: &mut [T]| {
        let j0 = b * block;
        let planes = out.len() / (6 * stride);
        scratch.with(|buf| {
            let (ext, rest) = buf.split_at_mut(nx + 3);
            let (xf, rest) = rest.split_at_mut(nx + 1);
            let (adv, rest) = rest.split_at_mut(6 * nx);
            let (ys, rest) = rest.split_at_mut(6 * nx);
            let (tile, rest) = rest.split_at_mut(9 * TILE);
            let tile: &mut GradientTile<T> = tile.try_into().expect("9·TILE values");
            let zb = &mut rest[..6 * nx * planes];
            for k in 0..nz {
                let km = dec(k, nz);
                let kmm = dec(km, nz);
                let kp = inc(k, nz);
                let kpp = inc(kp, nz);
                // y-faces below the block's first plane (none at the wall)
                if j0 == 0 {
                    ys.fill(T::ZERO);
                } else {
                    let j = j0;
                    let vs = row(v, nx, vstride, j, k);
                    let dir = direction(vs);
                    for n in 0..6 {
                        flux_row(
                            &mut ys[n * nx..(n + 1) * nx],
                            crow(n, j.saturating_sub(2), k),
                            crow(n, j - 1, k),
                            crow(n, j, k),
                            crow(n, (j + 1).min(ny - 1), k),
                            vs,
                            dir,
                        );
                    }
                }
                for jl in 0..planes {
                    let j = j0 + jl;
                    let jm = j.saturating_sub(1);
                    let jp = (j + 1).min(ny - 1);
                    let jpp = (j + 2).min(ny - 1);
                    let (north, south) = (j + 1 < ny, j > 0);
                    let ue = row(u, nx, vstride, j, k);
                    let vn = row(v, nx, vstride, j + 1, k);
                    let wb = row(w, nx, vstride, j, k);
                    let wt = row(w, nx, vstride, j, kp);
                    let zb = &mut zb[6 * nx * jl..6 * nx * (jl + 1)];
                    let (dx, dy, dz) = (direction(ue), direction(vn), direction(wt));
                    let db = if k == 0 { direction(wb) } else { MIXED };
                    // pass 1: ∇·(u C) for each component
                    for n in 0..6 {
                        let c0 = crow(n, j, k);
                        // x-faces: face i between cells i − 1 and i, from the periodic
                        // extension ext[q] = c0[q − 2]
                        periodic_extension(ext, c0);
                        flux_row(&mut xf[..nx], ext, &ext[1..], &ext[2..], &ext[3..], ue, dx);
                        xf[nx] = xf[0];
                        let zb = &mut zb[n * nx..(n + 1) * nx];
                        if k == 0 {
                            flux_row(
                                zb,
                                crow(n, j, kmm),
                                crow(n, j, km),
                                c0,
                                crow(n, j, kp),
                                wb,
                                db,
                            );
                        }
                        let yrows = (crow(n, jm, k), crow(n, jp, k), crow(n, jpp, k), vn);
                        let zrows = (crow(n, j, km), crow(n, j, kp), crow(n, j, kpp), wt);
                        let (adv, ys) = (
                            &mut adv[n * nx..(n + 1) * nx],
                            &mut ys[n * nx..(n + 1) * nx],
                        );
                        divergence_dispatch(north, dy, dz, (adv, ys, zb), xf, c0, yrows, zrows, ih);
                    }
                    // pass 2: velocity gradient and the pointwise update
                    let rows = GradientRows {
                        ue,
                        u_up: north.then(|| row(u, nx, vstride, j + 1, k)),
                        u_dn: south.then(|| row(u, nx, vstride, j - 1, k)),
                        u_zp: row(u, nx, vstride, j, kp),
                        u_zm: row(u, nx, vstride, j, km),
                        vs: row(v, nx, vstride, j, k),
                        vn,
                        vs_zp: row(v, nx, vstride, j, kp),
                        vn_zp: row(v, nx, vstride, j + 1, kp),
                        vs_zm: row(v, nx, vstride, j, km),
                        vn_zm: row(v, nx, vstride, j + 1, km),
                        wb,
                        wt,
                        w_up: north.then(|| {
                            (
                                row(w, nx, vstride, j + 1, k),
                                row(w, nx, vstride, j + 1, kp),
                            )
                        }),
                        w_dn: south.then(|| {
                            (
                                row(w, nx, vstride, j - 1, k),
                                row(w, nx, vstride, j - 1, kp),
                            )
                        }),
                    };
                    let c: [&[T]; 6] = std::array::from_fn(|n| crow(n, j, k));
                    let mut planes_out = out[6 * stride * jl..6 * stride * (jl + 1)]
                        .chunks_exact_mut(stride)
                        .map(|p| &mut p[k * nx..(k + 1) * nx]);
                    let out: [&mut [f64]; 6] =
                        std::array::from_fn(|_| planes_out.next().expect("six components"));
                    let out32 = (!T::IS_F64).then(|| {
                        let mut planes32 = out32[6 * stride * jl..6 * stride * (jl + 1)]
                            .chunks_exact_mut(stride)
                            .map(|p| &mut p[k * nx..(k + 1) * nx]);
                        std::array::from_fn(|_| planes32.next().expect("six components"))
                    });
                    update.row(PointRow {
                        north,
                        south,
                        j,
                        k,
                        out,
                        out32,
                        c,
                        c64: std::array::from_fn(|n| crow64(n, j, k)),
                        adv,
                        rows,
                        tile: &mut *tile,
                        ih,
                    });
                }
            }
        })
    };
    match new32 {
        Some(new32) => new
            .par_chunks_mut(chunk)
            .zip(new32.par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(b, (out, out32))| body(b, out, out32)),
        None => new
            .par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(b, out)| body(b, out, &mut [])),
    }
}

#[cfg(test)]
mod tests {
    //! The row-wise kernel against the plain per-cell transcription of the same formulas, on
    //! random three-dimensional fields (the physics tests only exercise one-dimensional flows).
    use super::*;
    use crate::testing::noise;

    /// [`advance`] in `f64` on the state's own fields.
    fn advance64(
        grid: &Grid,
        polymer: &Polymer,
        dt: f64,
        vel: [&[f64]; 3],
        old: &[f64],
        new: &mut [f64],
        scratch: &RowScratch,
    ) {
        let input = Inputs { vel, conf: old };
        advance(grid, polymer, dt, input, old, (new, None), scratch);
    }

    /// `v` rounded to `f32`.
    fn narrow(v: &[f64]) -> Vec<f32> {
        let mut out = vec![0.0; v.len()];
        crate::real::narrow_into(&mut out, v);
        out
    }

    /// [`advance`] in `f32` arithmetic on rounded copies of the fields, with `block` planes
    /// per task: `Cⁿ⁺¹` and its `f32` copy.
    fn advance32(
        grid: &Grid,
        polymer: &Polymer,
        dt: f64,
        vel: [&[f64]; 3],
        old: &[f64],
        block: usize,
    ) -> (Vec<f64>, Vec<f32>) {
        let vel32 = vel.map(narrow);
        let old32 = narrow(old);
        let input = Inputs {
            vel: [&vel32[0], &vel32[1], &vel32[2]],
            conf: &old32,
        };
        let scratch = RowScratch::<f32>::new(block_scratch_len(grid.nx, block));
        let mut new = vec![0.0; old.len()];
        let mut new32 = vec![0.0_f32; old.len()];
        advance_in_blocks(
            grid,
            ConfLayout::of(grid),
            polymer,
            dt,
            input,
            old,
            (&mut new, Some(&mut new32)),
            &scratch,
            block,
        );
        (new, new32)
    }

    /// The limiter as first written, with branches: the definition the kernel must reproduce.
    fn koren_branching(d_up: f64, d_down: f64) -> f64 {
        if d_up * d_down <= 0.0 {
            return 0.0;
        }
        let (a, b) = (d_up.abs(), d_down.abs());
        0.5 * d_up.signum() * (2.0 * b).min((a + 2.0 * b) / 3.0).min(2.0 * a)
    }

    /// The upwind flux as first written, with branches.
    fn flux_branching(cm: f64, c0: f64, c1: f64, c2: f64, vel: f64) -> f64 {
        if vel >= 0.0 {
            vel * (c0 + koren_branching(c0 - cm, c1 - c0))
        } else {
            vel * (c1 + koren_branching(c1 - c2, c0 - c1))
        }
    }

    /// Advances the conformation field `old` into `new` with the velocity `(u, v, w)` at `tⁿ⁺¹`.
    fn advance_reference(
        grid: &Grid,
        polymer: &Polymer,
        dt: f64,
        u: &[f64],
        v: &[f64],
        w: &[f64],
        old: &[f64],
        new: &mut [f64],
    ) {
        let Grid { nx, ny, nz, h, .. } = *grid;
        let ih = 1.0 / h;
        let conf = Conf::new(old, grid);
        let stride = conf.layout.stride();
        new.chunks_mut(6 * stride).enumerate().for_each(|(j, out)| {
            let at = |a: &[f64], i: usize, j: usize, k: usize| a[grid.idx(i, j, k)];
            let jm = j.saturating_sub(1);
            let jmm = j.saturating_sub(2);
            let jp = (j + 1).min(ny - 1);
            let jpp = (j + 2).min(ny - 1);
            for k in 0..nz {
                let km = dec(k, nz);
                let kmm = dec(km, nz);
                let kp = inc(k, nz);
                let kpp = inc(kp, nz);
                for i in 0..nx {
                    let im = dec(i, nx);
                    let imm = dec(im, nx);
                    let ip = inc(i, nx);
                    let ipp = inc(ip, nx);
                    let ue = at(u, ip, j, k);
                    let uw = at(u, i, j, k);
                    let vn = at(v, i, j + 1, k);
                    let vs = at(v, i, j, k);
                    let wt = at(w, i, j, kp);
                    let wb = at(w, i, j, k);
                    let mut adv = [0.0; 6];
                    let mut cc = [0.0; 6];
                    for n in 0..6 {
                        let g = |i: usize, j: usize, k: usize| conf.get(n, i, j, k);
                        let c0 = g(i, j, k);
                        cc[n] = c0;
                        let fx = flux_branching(g(im, j, k), c0, g(ip, j, k), g(ipp, j, k), ue)
                            - flux_branching(g(imm, j, k), g(im, j, k), c0, g(ip, j, k), uw);
                        let fy_n = if j + 1 < ny {
                            flux_branching(g(i, jm, k), c0, g(i, jp, k), g(i, jpp, k), vn)
                        } else {
                            0.0
                        };
                        let fy_s = if j > 0 {
                            flux_branching(g(i, jmm, k), g(i, jm, k), c0, g(i, jp, k), vs)
                        } else {
                            0.0
                        };
                        let fz = flux_branching(g(i, j, km), c0, g(i, j, kp), g(i, j, kpp), wt)
                            - flux_branching(g(i, j, kmm), g(i, j, km), c0, g(i, j, kp), wb);
                        adv[n] = (fx + fy_n - fy_s + fz) * ih;
                    }
                    let l = velocity_gradient(grid, u, v, w, i, j, k);
                    update_point(&mut cc, &l, &adv, dt, polymer);
                    for n in 0..6 {
                        out[n * stride + k * nx + i] = cc[n];
                    }
                }
            }
        });
    }

    /// `L_ab = ∂u_a/∂x_b` at the centre of cell `(i, j, k)` (solver.md §4.1): compact differences on
    /// the diagonal, central differences of cell-averaged velocities off it, wall ghosts
    /// `ū₋₁ = 2U_w − ū₀` (and `w̄₋₁ = −w̄₀`).
    #[inline]
    fn velocity_gradient(
        grid: &Grid,
        u: &[f64],
        v: &[f64],
        w: &[f64],
        i: usize,
        j: usize,
        k: usize,
    ) -> [[f64; 3]; 3] {
        let Grid { nx, ny, nz, h, .. } = *grid;
        let ih = 1.0 / h;
        let at = |a: &[f64], i: usize, j: usize, k: usize| a[grid.idx(i, j, k)];
        let (im, ip) = (dec(i, nx), inc(i, nx));
        let (km, kp) = (dec(k, nz), inc(k, nz));
        let ubar = |i: usize, j: usize, k: usize| 0.5 * (at(u, i, j, k) + at(u, inc(i, nx), j, k));
        let vbar = |i: usize, j: usize, k: usize| 0.5 * (at(v, i, j, k) + at(v, i, j + 1, k));
        let wbar = |i: usize, j: usize, k: usize| 0.5 * (at(w, i, j, k) + at(w, i, j, inc(k, nz)));
        let uc = ubar(i, j, k);
        let wc = wbar(i, j, k);
        let u_up = if j + 1 < ny {
            ubar(i, j + 1, k)
        } else {
            2.0 * WALL_SPEED - uc
        };
        let u_dn = if j > 0 {
            ubar(i, j - 1, k)
        } else {
            -2.0 * WALL_SPEED - uc
        };
        let w_up = if j + 1 < ny { wbar(i, j + 1, k) } else { -wc };
        let w_dn = if j > 0 { wbar(i, j - 1, k) } else { -wc };
        let half = 0.5 * ih;
        [
            [
                (at(u, ip, j, k) - at(u, i, j, k)) * ih,
                (u_up - u_dn) * half,
                (ubar(i, j, kp) - ubar(i, j, km)) * half,
            ],
            [
                (vbar(ip, j, k) - vbar(im, j, k)) * half,
                (at(v, i, j + 1, k) - at(v, i, j, k)) * ih,
                (vbar(i, j, kp) - vbar(i, j, km)) * half,
            ],
            [
                (wbar(ip, j, k) - wbar(im, j, k)) * half,
                (w_up - w_dn) * half,
                (at(w, i, j, kp) - at(w, i, j, k)) * ih,
            ],
        ]
    }

    /// `L C + C Lᵀ + L + Lᵀ − (α/De) C²` with full 3 × 3 matrices: an independent
    /// transcription of the update's pointwise terms (no transport, no relaxation).
    fn pointwise_rate(c: &[f64; 6], l: &[[f64; 3]; 3], p: &Polymer) -> [f64; 6] {
        let m = [
            [c[XX], c[XY], c[XZ]],
            [c[XY], c[YY], c[YZ]],
            [c[XZ], c[YZ], c[ZZ]],
        ];
        let mul = |a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]| -> [[f64; 3]; 3] {
            std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum())
            })
        };
        let lc = mul(l, &m);
        let cc = mul(&m, &m);
        let r = |a: usize, b: usize| {
            lc[a][b] + lc[b][a] + l[a][b] + l[b][a] - p.alpha / p.de * cc[a][b]
        };
        [r(0, 0), r(1, 1), r(2, 2), r(0, 1), r(0, 2), r(1, 2)]
    }

    /// Transport of a uniform `C` is exact under the velocity of a particle case, whose
    /// divergence after the rigid-body correction of eq. 12 is far from zero in a shell about
    /// the particle: the update of every cell is the pointwise update with no transport, to
    /// 1e-13, at each of several steps. (The conservative `∇·(u C)` alone misses by
    /// `Δt C ∇·u`.)
    #[test]
    fn a_uniform_conformation_is_transported_exactly_by_a_particle_flow() {
        use crate::particles::{Motion, ParticleSpec, WallContact};
        use crate::{Fluid, InitialFlow, Model, ModelConfig, Scene};
        let n = 16;
        let grid = Grid::new(n, n, n, 1.0 / n as f64);
        let polymer = Polymer {
            de: 1.0,
            alpha: 0.2,
        };
        let dt = 2e-3;
        let cfg = ModelConfig {
            grid,
            fluid: Fluid {
                re: 0.5,
                eta_r: 0.091,
                polymer: Some(polymer),
            },
            initial: InitialFlow::Couette,
            dt,
            conformation: Default::default(),
            formulation: Default::default(),
        };
        let scene = Scene {
            particles: vec![ParticleSpec {
                a: 0.25,
                b: 0.125,
                position: [0.5, 0.05, 0.5],
                axis: [0.0, 0.31, 0.95],
                motion: Motion::Free,
                density_ratio: 1.0,
            }],
            spacing: 1.0,
            contact: WallContact::default(),
            kernel: Default::default(),
        };
        let mut model = Model::with_scene(cfg, &scene).unwrap();
        let uniform = [0.3, 0.2, 0.1, 0.15, -0.05, 0.07];
        let layout = ConfLayout::of(&grid);
        let mut old = vec![0.0; layout.field_len()];
        for (q, component) in layout.component_planes().enumerate() {
            old[component].fill(uniform[q % 6]);
        }
        let scratch = RowScratch::new(scratch_len(&grid));
        for _ in 0..5 {
            model.step();
            let s = model.state();
            let divergence = crate::diagnostics::max_divergence(&grid, &s.u, &s.v, &s.w);
            assert!(divergence > 0.05, "max |div u| {divergence}: not a test");
            let mut new = vec![0.0; layout.field_len()];
            advance64(
                &grid,
                &polymer,
                dt,
                [&s.u, &s.v, &s.w],
                &old,
                &mut new,
                &scratch,
            );
            // the largest distance of an updated field from the exact update of the uniform C
            let worst = |new: &[f64]| {
                let conf = Conf::new(new, &grid);
                let mut worst = 0.0_f64;
                for j in 0..n {
                    for k in 0..n {
                        for i in 0..n {
                            let l = velocity_gradient(&grid, &s.u, &s.v, &s.w, i, j, k);
                            let rate = pointwise_rate(&uniform, &l, &polymer);
                            for c in 0..6 {
                                let expected =
                                    (uniform[c] + dt * rate[c]) / (1.0 + dt / polymer.de);
                                worst = worst.max((conf.get(c, i, j, k) - expected).abs());
                            }
                        }
                    }
                }
                worst
            };
            let worst64 = worst(&new);
            assert!(worst64 < 1e-13, "step {}: {worst64:e}", s.step);
            // The f32 arithmetic: the same, to its rounding (the conservative form alone would
            // miss by Δt C ∇·u ≈ 3e-5 here).
            let (new32, _) = advance32(
                &grid,
                &polymer,
                dt,
                [&s.u, &s.v, &s.w],
                &old,
                block_planes(n),
            );
            let worst32 = worst(&new32);
            assert!(worst32 < 1e-8, "f32, step {}: {worst32:e}", s.step);
        }
    }

    /// Fourth-order central difference of `f` along `axis` at `x`.
    fn derivative(f: &dyn Fn([f64; 3]) -> f64, x: [f64; 3], axis: usize) -> f64 {
        let d = 1e-3;
        let at = |s: f64| {
            let mut y = x;
            y[axis] += s * d;
            f(y)
        };
        (8.0 * (at(1.0) - at(-1.0)) - (at(2.0) - at(-2.0))) / (12.0 * d)
    }

    /// The residual of the whole constitutive update, `[(1 + Δt/De)Cⁿ⁺¹ − Cⁿ]/Δt`, against
    /// the exact `−u·∇C + L C + C Lᵀ + L + Lᵀ − (α/De) C²` of a manufactured field on an
    /// `n³` grid: root mean square and maximum over all cells and components.
    fn manufactured_residual(n: usize, f32_arithmetic: bool) -> (f64, f64) {
        use std::f64::consts::PI;
        let grid = Grid::new(n, n, n, 1.0 / n as f64);
        let h = grid.h;
        let tau = 2.0 * PI;
        let amp = 0.3;
        // s = y + ½ runs 0..1 between the walls: u = ±½, v = w = 0 there, and u'' = w'' = 0
        // at the walls (the ghosts of solver.md §4.1 are then second order).
        let vel: [Box<dyn Fn([f64; 3]) -> f64>; 3] = [
            Box::new(move |[x, y, z]: [f64; 3]| {
                y + amp * (tau * x).sin() * (tau * z).cos() * (PI * (y + 0.5)).sin()
            }),
            Box::new(move |[x, y, z]: [f64; 3]| {
                amp * (tau * x).cos() * (tau * z).sin() * (PI * (y + 0.5)).sin().powi(2)
            }),
            Box::new(move |[x, y, z]: [f64; 3]| {
                amp * (tau * (x + z)).sin() * (PI * (y + 0.5)).sin()
            }),
        ];
        let base = [0.6, 0.4, 0.5, 0.2, -0.1, 0.15];
        let conf = |c: usize, [x, y, z]: [f64; 3]| {
            let ph = c as f64;
            base[c]
                + 0.25
                    * (tau * x + 0.7 * ph).cos()
                    * (tau * z + 1.3 * ph).sin()
                    * (1.0 + 0.5 * (PI * (y + 0.5) + 0.4 * ph).sin())
        };
        let (nx, ny, nz) = (n, n, n);
        let mut u = vec![0.0; grid.cells()];
        let mut v = vec![0.0; grid.v_len()];
        let mut w = vec![0.0; grid.cells()];
        let layout = ConfLayout::of(&grid);
        let mut old = vec![0.0; layout.field_len()];
        let centre =
            |i: usize, j: usize, k: usize| [(i as f64 + 0.5) * h, grid.yc(j), (k as f64 + 0.5) * h];
        for j in 0..ny {
            for k in 0..nz {
                for i in 0..nx {
                    let [x, y, z] = centre(i, j, k);
                    u[grid.idx(i, j, k)] = vel[0]([i as f64 * h, y, z]);
                    w[grid.idx(i, j, k)] = vel[2]([x, y, k as f64 * h]);
                    for c in 0..6 {
                        old[layout.index(c, i, j, k)] = conf(c, [x, y, z]);
                    }
                }
            }
        }
        for j in 1..ny {
            for k in 0..nz {
                for i in 0..nx {
                    let [x, _, z] = centre(i, j, k);
                    v[grid.idx(i, j, k)] = vel[1]([x, grid.yf(j), z]);
                }
            }
        }
        let polymer = Polymer {
            de: 0.7,
            alpha: 0.2,
        };
        let dt = 1e-3;
        let new = if f32_arithmetic {
            advance32(&grid, &polymer, dt, [&u, &v, &w], &old, block_planes(ny)).0
        } else {
            let mut new = vec![0.0; layout.field_len()];
            let scratch = RowScratch::new(scratch_len(&grid));
            advance64(&grid, &polymer, dt, [&u, &v, &w], &old, &mut new, &scratch);
            new
        };
        let (mut sum, mut max) = (0.0_f64, 0.0_f64);
        for j in 0..ny {
            for k in 0..nz {
                for i in 0..nx {
                    let x = centre(i, j, k);
                    let l: [[f64; 3]; 3] = std::array::from_fn(|a| {
                        std::array::from_fn(|b| derivative(&*vel[a], x, b))
                    });
                    let c_exact: [f64; 6] = std::array::from_fn(|c| conf(c, x));
                    let rate = pointwise_rate(&c_exact, &l, &polymer);
                    for c in 0..6 {
                        let f = |p: [f64; 3]| conf(c, p);
                        let transport: f64 = (0..3).map(|b| vel[b](x) * derivative(&f, x, b)).sum();
                        let got = new[layout.index(c, i, j, k)];
                        let residual = ((1.0 + dt / polymer.de) * got - c_exact[c]) / dt;
                        let e = (residual - (rate[c] - transport)).abs();
                        sum += e * e;
                        max = max.max(e);
                    }
                }
            }
        }
        ((sum / (6 * grid.cells()) as f64).sqrt(), max)
    }

    /// The whole constitutive update on a three-dimensional manufactured solution: all three
    /// velocity components non-zero and varying in x, y and z, with a divergence that is not
    /// zero (so the transport must be `u·∇C`, not `∇·(u C)`), and `C` varying in all three.
    /// The residual converges at second order on 16/32/64 cells.
    #[test]
    fn the_constitutive_update_converges_at_second_order_on_a_manufactured_solution() {
        for f32_arithmetic in [false, true] {
            let errors: Vec<(f64, f64)> = [16, 32, 64]
                .map(|n| manufactured_residual(n, f32_arithmetic))
                .to_vec();
            assert_second_order(&errors, f32_arithmetic);
        }
    }

    fn assert_second_order(errors: &[(f64, f64)], f32_arithmetic: bool) {
        for pair in errors.windows(2) {
            let rms_order = (pair[0].0 / pair[1].0).log2();
            let max_order = (pair[0].1 / pair[1].1).log2();
            eprintln!(
                "rms {:.3e} -> {:.3e} (order {rms_order:.2}), max {:.3e} -> {:.3e} (order {max_order:.2})",
                pair[0].0, pair[1].0, pair[0].1, pair[1].1
            );
            assert!(rms_order >= 1.8, "f32 {f32_arithmetic}: {errors:?}");
        }
    }

    /// The velocity gradient and the rate of one row as first written, fused per cell: the
    /// definition that the tiled kernels ([`update_row`], [`increment_row`]) must reproduce.
    fn fused_rates<T: Real, const NORTH: bool, const SOUTH: bool, const GIESEKUS: bool>(
        c: &[&[T]; 6],
        adv: &[T],
        r: &GradientRows<'_, T>,
        q: T,
        ih: T,
    ) -> Vec<[T; 6]> {
        let nx = c[0].len();
        let vel = VelRows::cut::<NORTH, SOUTH>(r, nx);
        let mut out = vec![[T::ZERO; 6]; nx];
        macro_rules! at {
            ($i:expr, $im:expr, $ip:expr) => {{
                let i = $i;
                let l = gradient::<T, NORTH, SOUTH>(&vel, i, $im, $ip, ih);
                let cc: [T; 6] = std::array::from_fn(|n| c[n][i]);
                let a: [T; 6] = std::array::from_fn(|n| adv[n * nx + i]);
                out[i] = increments::<T, GIESEKUS>(&cc, &l, &a, q);
            }};
        }
        for_each_cell!(nx, at);
        out
    }

    /// One row variant of the tiled kernels against [`fused_rates`], bit for bit: the `f64`
    /// update ([`update_row`]) where `T` is `f64`, the rate ([`increment_row`]) in any `T`.
    fn check_tiled_row<T: Real, const NORTH: bool, const SOUTH: bool, const GIESEKUS: bool>(
        nx: usize,
        seed: u64,
    ) {
        let rows: Vec<Vec<T>> = (0..30)
            .map(|s| {
                noise(nx, seed + s, 0.5)
                    .into_iter()
                    .map(T::narrow)
                    .collect()
            })
            .collect();
        let adv: Vec<T> = noise(6 * nx, seed + 40, 3.0)
            .into_iter()
            .map(T::narrow)
            .collect();
        let r = GradientRows {
            ue: &rows[0],
            u_up: NORTH.then_some(&rows[1][..]),
            u_dn: SOUTH.then_some(&rows[2][..]),
            u_zp: &rows[3],
            u_zm: &rows[4],
            vs: &rows[5],
            vn: &rows[6],
            vs_zp: &rows[7],
            vn_zp: &rows[8],
            vs_zm: &rows[9],
            vn_zm: &rows[10],
            wb: &rows[11],
            wt: &rows[12],
            w_up: NORTH.then_some((&rows[13][..], &rows[14][..])),
            w_dn: SOUTH.then_some((&rows[15][..], &rows[16][..])),
        };
        let c: [&[T]; 6] = std::array::from_fn(|n| &rows[20 + n][..]);
        let p = Polymer {
            de: 0.7,
            alpha: 0.2,
        };
        let k = PointCoefficients::new(1e-2, &p);
        let (q, ih) = (T::narrow(k.q), T::narrow(1.0 / 0.1));
        let want = fused_rates::<T, NORTH, SOUTH, GIESEKUS>(&c, &adv, &r, q, ih);
        // a tile left over from another row must not matter
        let mut tile: GradientTile<T> = [T::narrow(7.0); 9 * TILE];
        let mut rates = adv.clone();
        {
            let mut a = rates.chunks_exact_mut(nx);
            let a: [&mut [T]; 6] = std::array::from_fn(|_| a.next().unwrap());
            increment_row::<T, NORTH, SOUTH, GIESEKUS>(a, &c, &r, (q, &mut tile), ih);
        }
        for i in 0..nx {
            for n in 0..6 {
                assert_eq!(
                    rates[n * nx + i].widen().to_bits(),
                    want[i][n].widen().to_bits(),
                    "rate, nx {nx}, cell {i}, component {n}"
                );
            }
        }
        if T::IS_F64 {
            let mut o = vec![vec![0.0; nx]; 6];
            let [o0, o1, o2, o3, o4, o5] = &mut o[..] else {
                unreachable!()
            };
            update_row::<T, NORTH, SOUTH, GIESEKUS>(
                o0,
                o1,
                o2,
                o3,
                o4,
                o5,
                &c,
                &adv,
                &r,
                (&k, &mut tile),
                ih,
            );
            for i in 0..nx {
                for n in 0..6 {
                    let x = (c[n][i].widen() + k.dt * want[i][n].widen()) * k.relax;
                    assert_eq!(o[n][i].to_bits(), x.to_bits(), "nx {nx}, cell {i}, {n}");
                }
            }
        }
    }

    /// The tiled row kernels compute what the fused per-cell form computes, bit for bit, for
    /// rows shorter than a tile, of one tile, and crossing tiles (with a short last tile), in
    /// every wall variant, with and without the Giesekus term, in both arithmetics.
    #[test]
    fn the_tiled_row_update_is_bit_identical_to_the_fused_form() {
        fn all<T: Real>(nx: usize) {
            let s = nx as u64 * 100;
            check_tiled_row::<T, true, true, true>(nx, s);
            check_tiled_row::<T, true, false, true>(nx, s + 1);
            check_tiled_row::<T, false, true, true>(nx, s + 2);
            check_tiled_row::<T, true, true, false>(nx, s + 3);
            check_tiled_row::<T, true, false, false>(nx, s + 4);
            check_tiled_row::<T, false, true, false>(nx, s + 5);
        }
        for nx in [
            1,
            2,
            3,
            5,
            TILE - 1,
            TILE,
            TILE + 1,
            2 * TILE,
            2 * TILE + 3,
            200,
        ] {
            all::<f64>(nx);
            all::<f32>(nx);
        }
    }

    #[test]
    fn row_kernel_equals_the_per_cell_formulas() {
        // (32, 5, 16): a padded layout (noise in the padding of `old`, which nothing reads);
        // velocity planes padded by 5 (noise in their padding too)
        for ((nx, ny, nz), vpad) in [(7, 6, 5), (3, 4, 2), (16, 8, 9), (32, 5, 16)]
            .into_iter()
            .flat_map(|dims| [(dims, 0), (dims, 5)])
        {
            let grid = Grid::new(nx, ny, nz, 0.1).with_plane_pad(vpad);
            let n = grid.cell_len();
            let len = ConfLayout::of(&grid).field_len();
            assert_eq!(len > 6 * grid.cells(), nx == 32);
            let u = noise(n, 1, 0.5);
            let mut v = noise(grid.v_len(), 2, 0.5);
            let plane = grid.stride();
            v[..plane].fill(0.0);
            let nv = v.len();
            v[nv - plane..].fill(0.0);
            let w = noise(n, 3, 0.5);
            let old = noise(len, 4, 0.3);
            let p = Polymer {
                de: 0.7,
                alpha: 0.2,
            };
            let mut a = vec![0.0; len];
            let mut b = vec![0.0; len];
            advance_reference(&grid, &p, 1e-2, &u, &v, &w, &old, &mut a);
            let scratch = RowScratch::new(scratch_len(&grid));
            advance64(&grid, &p, 1e-2, [&u, &v, &w], &old, &mut b, &scratch);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-14 * x.abs().max(1.0), "{x} vs {y}");
            }
        }
    }

    /// The padding between component planes changes no bit of the update, in either
    /// arithmetic, and the update never writes it.
    #[test]
    fn the_update_is_bit_identical_for_every_plane_padding() {
        let grid = Grid::new(8, 6, 4, 0.1);
        let n = grid.cells();
        let u = noise(n, 21, 0.5);
        let mut v = noise(grid.v_len(), 22, 0.5);
        let plane = grid.plane();
        v[..plane].fill(0.0);
        let nv = v.len();
        v[nv - plane..].fill(0.0);
        let w = noise(n, 23, 0.5);
        let values = noise(6 * n, 24, 0.3);
        let p = Polymer {
            de: 0.7,
            alpha: 0.2,
        };
        let vel32 = [&u, &v, &w].map(|f| narrow(f));
        // (cells in storage order, the padding after the update) of a layout
        let run = |pad: usize, f32_arithmetic: bool| {
            let layout = ConfLayout::with_pad(&grid, pad);
            let old = layout.pad(&values);
            let mut new = vec![f64::NAN; layout.field_len()];
            for range in layout.component_planes() {
                new[range].fill(0.0);
            }
            let block = block_planes(grid.ny);
            let scratch64 = RowScratch::<f64>::new(block_scratch_len(grid.nx, block));
            let scratch32 = RowScratch::<f32>::new(block_scratch_len(grid.nx, block));
            if f32_arithmetic {
                let old32 = narrow(&old);
                let mut new32 = vec![0.0_f32; layout.field_len()];
                let input = Inputs {
                    vel: [&vel32[0], &vel32[1], &vel32[2]],
                    conf: &old32,
                };
                let out = (&mut new[..], Some(&mut new32[..]));
                advance_in_blocks(&grid, layout, &p, 1e-2, input, &old, out, &scratch32, block);
            } else {
                let input = Inputs {
                    vel: [&u, &v, &w],
                    conf: &old,
                };
                let out = (&mut new[..], None);
                advance_in_blocks(&grid, layout, &p, 1e-2, input, &old, out, &scratch64, block);
            }
            let cells: Vec<u64> = layout
                .component_planes()
                .flat_map(|r| new[r].iter().map(|x| x.to_bits()).collect::<Vec<_>>())
                .collect();
            let untouched = new.iter().filter(|x| x.is_nan()).count();
            (cells, untouched)
        };
        for f32_arithmetic in [false, true] {
            let (reference, none) = run(0, f32_arithmetic);
            assert_eq!(none, 0);
            for pad in [1, 3, PLANE_PAD] {
                let (cells, untouched) = run(pad, f32_arithmetic);
                assert!(cells == reference, "pad {pad}, f32 {f32_arithmetic}");
                assert_eq!(untouched, 6 * grid.ny * pad, "the padding is never written");
            }
        }
    }

    #[test]
    fn the_layout_pads_planes_of_a_multiple_of_4_kib() {
        for (nx, nz, padded) in [
            (32, 16, true),
            (64, 64, true),
            (96, 96, true),
            (128, 128, true),
        ]
        .into_iter()
        .chain([
            (48, 48, false),
            (16, 16, false),
            (120, 120, false),
            (8, 8, false),
        ]) {
            let grid = Grid::new(nx, 4, nz, 0.1);
            let layout = ConfLayout::of(&grid);
            let pad = layout.stride() - grid.plane();
            assert_eq!(pad, if padded { PLANE_PAD } else { 0 }, "{nx} x {nz}");
            assert_eq!(layout.field_len(), 6 * 4 * layout.stride());
            assert_eq!(layout.values(), 6 * grid.cells());
            let last = layout.component_plane(5, 3);
            assert_eq!(last.end + pad, layout.field_len());
            assert_eq!(
                layout.index(2, 1, 3, 1),
                layout.component_plane(2, 3).start + nx + 1
            );
        }
    }

    #[test]
    fn branch_free_flux_is_bit_identical_to_the_branching_form() {
        let r = noise(5 * 4000, 7, 2.0);
        let special = [0.0, -0.0, 1.0, -1.0, 0.5, 1e-300, -3.0];
        let mut cases: Vec<[f64; 5]> = r
            .chunks_exact(5)
            .map(|c| [c[0], c[1], c[2], c[3], c[4]])
            .collect();
        for &a in &special {
            for &b in &special {
                for &v in &[0.0, -0.0, 0.7, -0.7] {
                    cases.push([a, b, a, b, v]);
                    cases.push([a, a, b, b, v]);
                    cases.push([b, a, a, 0.0, v]);
                    cases.push([a, b, 2.0 * b - a, b, v]);
                }
            }
        }
        for [cm, c0, c1, c2, vel] in cases {
            let y = flux_branching(cm, c0, c1, c2, vel);
            let known = if vel >= 0.0 {
                flux_in::<f64, FORWARD>(cm, c0, c1, c2, vel)
            } else {
                flux_in::<f64, BACKWARD>(cm, c0, c1, c2, vel)
            };
            assert_eq!(known.to_bits(), y.to_bits());
            let x = flux_in::<f64, MIXED>(cm, c0, c1, c2, vel);
            assert_eq!(
                x.to_bits(),
                y.to_bits(),
                "{cm} {c0} {c1} {c2} {vel}: {x} vs {y}"
            );
        }
    }

    #[test]
    fn row_kernel_is_bit_identical_for_every_block_split_and_thread_count() {
        for (nx, ny, nz) in [(7, 6, 5), (3, 4, 2), (6, 40, 5), (5, 21, 3), (1, 9, 1)] {
            let grid = Grid::new(nx, ny, nz, 0.1);
            let n = grid.cells();
            let u = noise(n, 11, 0.5);
            let mut v = noise(grid.v_len(), 12, 0.5);
            let plane = grid.plane();
            v[..plane].fill(0.0);
            let nv = v.len();
            v[nv - plane..].fill(0.0);
            let w = noise(n, 13, 0.5);
            let old = noise(6 * n, 14, 0.3);
            for alpha in [0.2, 0.0] {
                let p = Polymer { de: 0.7, alpha };
                let mut reference = vec![0.0; 6 * n];
                assert_eq!(ConfLayout::of(&grid).field_len(), 6 * n, "unpadded grids");
                advance_reference(&grid, &p, 1e-2, &u, &v, &w, &old, &mut reference);
                let mut first: Option<Vec<f64>> = None;
                let mut first32: Option<Vec<f64>> = None;
                for threads in [1, 2, 3] {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    for block in [1, 2, 3, ny, block_planes(ny)] {
                        let b = pool.install(|| {
                            let scratch = RowScratch::new(block_scratch_len(nx, block));
                            let mut b = vec![0.0; 6 * n];
                            let input = Inputs {
                                vel: [&u, &v, &w],
                                conf: &old,
                            };
                            advance_in_blocks(
                                &grid,
                                ConfLayout::of(&grid),
                                &p,
                                1e-2,
                                input,
                                &old,
                                (&mut b, None),
                                &scratch,
                                block,
                            );
                            b
                        });
                        for (x, y) in reference.iter().zip(&b) {
                            assert!((x - y).abs() <= 1e-14 * x.abs().max(1.0), "{x} vs {y}");
                        }
                        let (b32, copy) =
                            pool.install(|| advance32(&grid, &p, 1e-2, [&u, &v, &w], &old, block));
                        for (x, y) in b.iter().zip(&b32) {
                            // the increments Δt·rate of these noise fields reach ~0.1; f32
                            // carries ~1e-7 of them (a wrong row would miss by ~1e-2)
                            assert!((x - y).abs() <= 1e-6, "f32: {x} vs {y}");
                        }
                        for (x, y) in b32.iter().zip(&copy) {
                            assert_eq!((*x as f32).to_bits(), y.to_bits(), "the f32 copy");
                        }
                        match &first32 {
                            None => first32 = Some(b32),
                            Some(a) => {
                                for (x, y) in a.iter().zip(&b32) {
                                    assert_eq!(
                                        x.to_bits(),
                                        y.to_bits(),
                                        "f32 {nx}x{ny}x{nz}: {threads} threads, blocks of {block}"
                                    );
                                }
                            }
                        }
                        match &first {
                            None => first = Some(b),
                            Some(a) => {
                                for (x, y) in a.iter().zip(&b) {
                                    assert_eq!(
                                        x.to_bits(),
                                        y.to_bits(),
                                        "{nx}x{ny}x{nz}: {threads} threads, blocks of {block}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// A model in `f32` arithmetic resumed from its encoded state steps on bit for bit: the
    /// `f32` copy of `Cⁿ` that the update writes is the one a restored model rounds afresh.
    /// And it is another computation than the `f64` one (else the test would prove nothing).
    #[test]
    fn a_restored_model_in_f32_arithmetic_steps_bit_identically() {
        use crate::params::ConformationArithmetic;
        use crate::particles::{Motion, ParticleSpec, WallContact};
        use crate::{Fluid, InitialFlow, Model, ModelConfig, Scene};
        let n = 8;
        let cfg = |conformation| ModelConfig {
            grid: Grid::new(n, n, n, 1.0 / n as f64),
            fluid: Fluid {
                re: 0.5,
                eta_r: 0.091,
                polymer: Some(Polymer {
                    de: 1.0,
                    alpha: 0.2,
                }),
            },
            initial: InitialFlow::Couette,
            dt: 2e-3,
            conformation,
            formulation: Default::default(),
        };
        let scene = Scene {
            particles: vec![ParticleSpec {
                a: 0.25,
                b: 0.125,
                position: [0.5, 0.05, 0.5],
                axis: [0.0, 0.31, 0.95],
                motion: Motion::Free,
                density_ratio: 1.0,
            }],
            spacing: 1.0,
            contact: WallContact::default(),
            kernel: Default::default(),
        };
        let encode = |m: &Model| {
            let mut out = Vec::new();
            m.encode_state(&mut out).unwrap();
            out
        };
        let f32_cfg = cfg(ConformationArithmetic::F32);
        let mut a = Model::with_scene(f32_cfg, &scene).unwrap();
        let mut reference = Model::with_scene(cfg(ConformationArithmetic::F64), &scene).unwrap();
        for _ in 0..6 {
            a.step();
            reference.step();
        }
        assert_ne!(
            encode(&a),
            encode(&reference),
            "f32 arithmetic changed nothing"
        );
        let mut b = Model::restore(f32_cfg, &scene, &encode(&a)).unwrap();
        for _ in 0..4 {
            a.step();
            b.step();
        }
        assert_eq!(encode(&a), encode(&b));
        // Changing the state from outside rebuilds the copy as well.
        let mut c = Model::restore(f32_cfg, &scene, &encode(&a)).unwrap();
        for _ in 0..2 {
            a.step();
        }
        let conf = c.state().conf.clone();
        c.state_mut().conf = conf;
        a.state_mut();
        for _ in 0..2 {
            c.step();
        }
        assert_eq!(encode(&a), encode(&c));
    }
}
