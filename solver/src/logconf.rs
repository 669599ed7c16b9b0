//! The log-conformation formulation (Fattal & Kupferman 2004, 2005; Hulsen, Fattal &
//! Kupferman 2005 for Giesekus): the prognostic field is `Ψ = log B`, so `B = exp Ψ` is
//! symmetric positive definite by construction at any Deborah number, and `C = B − I` is
//! recovered from it after every update for the polymer stress ([`recover`]).
//!
//! Per cell, with `Ψⁿ = R diag(s) Rᵀ` ([`crate::eigen::sym_eigen`]), `λ = exp s`, and
//! `m = Rᵀ L R` the velocity gradient `L_ab = ∂u_a/∂x_b` in the eigenbasis, the decomposition
//! `L = Ω + B_ + N B⁻¹` of Fattal & Kupferman gives the deformation rate of `Ψ` in the
//! eigenbasis: `2 m_ii` on the diagonal and `(λ_j m_ij + λ_i m_ji)(s_j − s_i)/(λ_j − λ_i)` off
//! it (the rotation `ΩΨ − ΨΩ`; the quotient is taken as `1/√(λ_i λ_j)` times the series of
//! `x/sinh x`, `x = (s_j − s_i)/2`, where the eigenvalues nearly coincide, so it is finite and
//! exact to rounding at `λ_i = λ_j`). The relaxation is solved exactly per eigenvalue: with
//! `y = λ − 1`, `dy/dt = −(y + α y²)/De` has `y = y₀E / (1 + α y₀ (1 − E))`,
//! `E = exp(−Δt/De)`, which keeps `λ > 0` for `0 ≤ α ≤ 1`. The update is
//!
//! `Ψⁿ⁺¹ = R [diag(log(1 + y)) + Δt D] Rᵀ − Δt (∇·(u Ψⁿ) − Ψⁿ ∇·u)`,
//!
//! every term taken at `Ψⁿ` as the conformation form takes its rate at `Cⁿ` (the split of the
//! step into relaxation, deformation and transport is additive, first order in Δt like the
//! conformation form's update), so one eigen-decomposition per cell serves the update; the
//! transport is the conformation form's MUSCL convection ([`crate::conformation::convect`]),
//! reused for `Ψ` unchanged. A steady state of the update differs from the exact one by
//! `O(Δt/De)` (the exact relaxation balances an explicit deformation), where the
//! conformation form's steady state is exact; the tests measure both.
//!
//! The per-cell algebra (the decomposition, `exp`, `expm1`, `log1p`, the eigenbasis update
//! and the recovery) runs four cells at a time in [`crate::lanes`]' branch-free form, inside
//! [`crate::simd::vectorized`]; a cell's bits are the same in any lane, group or instruction
//! set, and the scalar entry points ([`update_point`], [`conformation_of`]) have them.
//!
//! `f64` only: the `f32` arithmetic is the conformation form's.

use rayon::prelude::*;

use crate::conformation::{
    self, ConfLayout, GradientRows, GradientTile, Inputs, PointRow, RowUpdate, TILE, VelRows, XX,
    XY, XZ, YY, YZ, ZZ,
};
use crate::eigen::sym_eigen_lane;
use crate::grid::Grid;
use crate::lanes::{self, LANES, Lanes, select};
use crate::params::Polymer;
use crate::rows::RowScratch;
use crate::simd;

/// The step's constants of the log update.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LogCoefficients {
    dt: f64,
    alpha: f64,
    /// `E = exp(−Δt/De)`.
    e: f64,
    /// `1 − E`.
    one_minus_e: f64,
}

impl LogCoefficients {
    pub(crate) fn new(dt: f64, p: &Polymer) -> Self {
        let x = -dt / p.de;
        Self {
            dt,
            alpha: p.alpha,
            e: x.exp(),
            one_minus_e: -x.exp_m1(),
        }
    }
}

/// `(s_j − s_i)/(λ_j − λ_i)` with `λ = exp s`: the divided difference of `log` at the two
/// eigenvalues, `1/√(λ_i λ_j) · x/sinh x` with `x = (s_j − s_i)/2` where they nearly coincide
/// (`|s_j − s_i| ≤ 1e-2`). Branch-free: the numerator and the denominator of either form
/// selected, then one division.
#[inline(always)]
fn log_quotient(si: f64, sj: f64, li: f64, lj: f64) -> f64 {
    let d = sj - si;
    let direct = d.abs() > 1e-2;
    // x/sinh x = 1 − x²/6 + 7x⁴/360 − …; the next term is below 1e-16 for |x| ≤ 0.005
    let x2 = 0.25 * d * d;
    let series = 1.0 - x2 * (1.0 / 6.0) + x2 * x2 * (7.0 / 360.0);
    select(direct, d, series) / select(direct, lj - li, (li * lj).sqrt())
}

/// The log update of one cell: `psi` holds `Ψⁿ` on entry and `Ψⁿ⁺¹` on return; `adv` is the
/// flux divergence `∇·(u Ψ)` and `l[a][b] = ∂u_a/∂x_b`, whose trace is taken as `∇·u` (the
/// transport `u·∇Ψ = ∇·(u Ψ) − Ψ ∇·u`, as in the conformation form). The group functions
/// with the cell in lane 0 ([`crate::lanes`]): the bits of a cell of a row.
#[inline]
pub fn update_point(psi: &mut [f64; 6], l: &[[f64; 3]; 3], adv: &[f64; 6], dt: f64, p: &Polymer) {
    let k = LogCoefficients::new(dt, p);
    let g = lane0(psi);
    let (eig, _) = decompose_lanes(&g);
    let l: [f64; 9] = l.as_flattened().try_into().expect("nine components");
    let new = point_lanes(&eig, &g, &lane0(&l), &lane0(adv), &k);
    *psi = new.map(|v| v[0]);
}

/// Values per cell of a kept decomposition ([`decompose_lane`]): the eigenvalues `s` of `Ψ`,
/// `y = exp s − 1`, and the three eigenvectors.
pub(crate) const EIG_VALUES: usize = 15;

/// The kept decomposition of `Ψ = 0` (`B = I`): `s = y = 0`, the unit vectors. The padding of
/// a partial group.
const EIG_OF_ZERO: [f64; EIG_VALUES] = [
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0,
];

/// The eigen-decomposition of `Ψ` that the update needs, `[s (3), exp s − 1 (3), e_0, e_1,
/// e_2]`, and `C = exp Ψ − I` from it: the recovery computes both at once and keeps the first
/// for the next step's update ([`LogWork`]). One lane of [`decompose_lanes`]: branch-free.
#[inline(always)]
fn decompose_lane(psi: &[f64; 6]) -> ([f64; EIG_VALUES], [f64; 6]) {
    let eig = sym_eigen_lane(psi);
    let s = eig.values;
    let y = [
        lanes::exp_m1_1(s[0]),
        lanes::exp_m1_1(s[1]),
        lanes::exp_m1_1(s[2]),
    ];
    let r = eig.vectors;
    let mut c = [0.0; 6];
    for (n, (a, b)) in PAIRS.into_iter().enumerate() {
        c[n] = r[0][a] * r[0][b] * y[0] + r[1][a] * r[1][b] * y[1] + r[2][a] * r[2][b] * y[2];
    }
    let mut e = [0.0; EIG_VALUES];
    e[..3].copy_from_slice(&s);
    e[3..6].copy_from_slice(&y);
    for (i, v) in r.iter().enumerate() {
        e[6 + 3 * i..9 + 3 * i].copy_from_slice(v);
    }
    (e, c)
}

/// [`decompose_lane`] of a group of cells (component `n` of cell `l` at `[n][l]`).
#[inline(always)]
fn decompose_lanes(psi: &[Lanes; 6]) -> ([Lanes; EIG_VALUES], [Lanes; 6]) {
    let mut e = [[0.0; LANES]; EIG_VALUES];
    let mut c = [[0.0; LANES]; 6];
    for l in 0..LANES {
        let (el, cl) = decompose_lane(&lane(psi, l));
        put_lane(&mut e, l, &el);
        put_lane(&mut c, l, &cl);
    }
    (e, c)
}

/// The log update of one cell from its kept decomposition `eig` of `Ψⁿ = psi`
/// ([`decompose_lane`]); `l` the velocity gradient, row by row. One lane of [`point_lanes`]:
/// branch-free, `exp` and `ln_1p` from [`crate::lanes`].
#[inline(always)]
fn point_lane(
    eig: &[f64; EIG_VALUES],
    psi: &[f64; 6],
    l: &[f64; 9],
    adv: &[f64; 6],
    k: &LogCoefficients,
) -> [f64; 6] {
    let s = [eig[0], eig[1], eig[2]];
    let y0s = [eig[3], eig[4], eig[5]];
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for a in 0..3 {
            r[i][a] = eig[6 + 3 * i + a];
        }
    }
    // λ = exp s, not 1 + y: 1 + y loses the relative accuracy of a small λ (all of it below
    // λ ≈ 1e-16, where the quotients below would divide by zero)
    let lam = [lanes::exp_1(s[0]), lanes::exp_1(s[1]), lanes::exp_1(s[2])];
    // L e_j, then m_ij = e_i · L e_j
    let mut le = [[0.0; 3]; 3];
    for j in 0..3 {
        for a in 0..3 {
            le[j][a] = l[3 * a] * r[j][0] + l[3 * a + 1] * r[j][1] + l[3 * a + 2] * r[j][2];
        }
    }
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][0] * le[j][0] + r[i][1] * le[j][1] + r[i][2] * le[j][2];
        }
    }
    let dt = k.dt;
    // the eigenbasis matrix: exact relaxation, then Δt times the deformation rate
    let diag = [
        relaxed(y0s[0], k) + 2.0 * dt * m[0][0],
        relaxed(y0s[1], k) + 2.0 * dt * m[1][1],
        relaxed(y0s[2], k) + 2.0 * dt * m[2][2],
    ];
    let off = |i: usize, j: usize| {
        dt * (lam[j] * m[i][j] + lam[i] * m[j][i]) * log_quotient(s[i], s[j], lam[i], lam[j])
    };
    let (d01, d02, d12) = (off(0, 1), off(0, 2), off(1, 2));
    let d = [
        [diag[0], d01, d02],
        [d01, diag[1], d12],
        [d02, d12, diag[2]],
    ];
    let div = l[0] + l[4] + l[8];
    // R d Rᵀ: component (a, b) = Σ_ij e_i[a] d_ij e_j[b]
    let mut out = [0.0; 6];
    for (n, (a, b)) in PAIRS.into_iter().enumerate() {
        let mut sum = 0.0;
        for i in 0..3 {
            let row = d[i][0] * r[0][b] + d[i][1] * r[1][b] + d[i][2] * r[2][b];
            sum += r[i][a] * row;
        }
        out[n] = sum - dt * (adv[n] - psi[n] * div);
    }
    out
}

/// The components `(a, b)` of a symmetric tensor in the conformation's order.
const PAIRS: [(usize, usize); 6] = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)];

/// `log(1 + y)` after the exact relaxation over Δt of `y₀ = λ − 1`:
/// `y = y₀E / (1 + α y₀ (1 − E))`.
#[inline(always)]
fn relaxed(y0: f64, k: &LogCoefficients) -> f64 {
    let y = y0 * k.e / (1.0 + k.alpha * y0 * k.one_minus_e);
    lanes::ln_1p_1(y)
}

/// [`point_lane`] of a group of cells (component `n` of cell `l` at `[n][l]`; `l[3a + b]` is
/// `∂u_a/∂x_b`).
#[inline(always)]
fn point_lanes(
    eig: &[Lanes; EIG_VALUES],
    psi: &[Lanes; 6],
    l: &[Lanes; 9],
    adv: &[Lanes; 6],
    k: &LogCoefficients,
) -> [Lanes; 6] {
    let mut out = [[0.0; LANES]; 6];
    for ln in 0..LANES {
        let new = point_lane(
            &lane(eig, ln),
            &lane(psi, ln),
            &lane(l, ln),
            &lane(adv, ln),
            k,
        );
        put_lane(&mut out, ln, &new);
    }
    out
}

/// The values of lane `l` of a group: one cell's components.
#[inline(always)]
fn lane<const N: usize>(g: &[Lanes; N], l: usize) -> [f64; N] {
    std::array::from_fn(|n| g[n][l])
}

/// Writes one cell's components `v` into lane `l` of a group.
#[inline(always)]
fn put_lane<const N: usize>(g: &mut [Lanes; N], l: usize, v: &[f64; N]) {
    for (g, &v) in g.iter_mut().zip(v) {
        g[l] = v;
    }
}

/// `C = exp Ψ − I` of one cell: `R diag(exp s − 1) Rᵀ` (exactly 0 at `Ψ = 0`). The group
/// function with the cell in lane 0 (the bits of [`recover`] and of the step's recovery).
#[inline]
pub fn conformation_of(psi: &[f64; 6]) -> [f64; 6] {
    decompose_lanes(&lane0(psi)).1.map(|v| v[0])
}

/// A group of one cell, `x` in lane 0 and zeros in the others.
fn lane0<const N: usize>(x: &[f64; N]) -> [Lanes; N] {
    let mut g = [[0.0; LANES]; N];
    for (g, &x) in g.iter_mut().zip(x) {
        g[0] = x;
    }
    g
}

/// Values `at..at + n` (`n ≤ LANES`) of each of the rows `rows` as a group, the lanes past `n`
/// filled with `pad`.
#[inline(always)]
fn gather<const N: usize>(rows: &[&[f64]; N], at: usize, n: usize, pad: &[f64; N]) -> [Lanes; N] {
    let mut out = [[0.0; LANES]; N];
    for c in 0..N {
        out[c] = [pad[c]; LANES];
        out[c][..n].copy_from_slice(&rows[c][at..at + n]);
    }
    out
}

/// The pointwise part of the log update for [`conformation::convect`]: the kept
/// decompositions `eig` of `Ψⁿ` ([`LogWork`]'s layout).
struct LogUpdate<'a> {
    coef: LogCoefficients,
    eig: &'a [f64],
    nx: usize,
    nz: usize,
}

impl RowUpdate<f64> for LogUpdate<'_> {
    fn row(&self, r: PointRow<'_, f64>) {
        let plane = self.nx * self.nz;
        let start = r.j * plane * EIG_VALUES + r.k * self.nx;
        let eig: [&[f64]; EIG_VALUES] =
            std::array::from_fn(|n| &self.eig[start + n * plane..start + n * plane + self.nx]);
        match (r.north, r.south) {
            (true, true) => log_row::<true, true>(r, &eig, &self.coef),
            (true, false) => log_row::<true, false>(r, &eig, &self.coef),
            (false, true) => log_row::<false, true>(r, &eig, &self.coef),
            (false, false) => unreachable!("ny ≥ 2 cells between the walls"),
        }
    }
}

/// The velocity gradient and the log update of one x-row, from the row's kept
/// decompositions `eig` (one row per value): a tile of [`TILE`] cells at a time, the gradient
/// into the tile ([`conformation::gradient_tile`]), then the update a group of [`LANES`]
/// cells at a time, the row's last partial group padded with `Ψ = 0`, `L = 0`. Compiled for
/// the widest instruction set the CPU has ([`simd::vectorized`]).
#[inline(never)]
fn log_row<const NORTH: bool, const SOUTH: bool>(
    r: PointRow<'_, f64>,
    eig: &[&[f64]; EIG_VALUES],
    k: &LogCoefficients,
) {
    let PointRow {
        out,
        c,
        adv,
        rows,
        tile,
        ih,
        ..
    } = r;
    simd::vectorized(
        #[inline(always)]
        || log_row_body::<NORTH, SOUTH>(out, &c, adv, &rows, tile, eig, k, ih),
    );
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn log_row_body<const NORTH: bool, const SOUTH: bool>(
    out: [&mut [f64]; 6],
    c: &[&[f64]; 6],
    adv: &[f64],
    rows: &GradientRows<'_, f64>,
    tile: &mut GradientTile<f64>,
    eig: &[&[f64]; EIG_VALUES],
    k: &LogCoefficients,
    ih: f64,
) {
    let nx = out[0].len();
    let vel = VelRows::cut::<NORTH, SOUTH>(rows, nx);
    let c: [&[f64]; 6] = std::array::from_fn(|n| &c[n][..nx]);
    let adv: [&[f64]; 6] = std::array::from_fn(|n| &adv[n * nx..(n + 1) * nx]);
    let eig: [&[f64]; EIG_VALUES] = std::array::from_fn(|n| &eig[n][..nx]);
    let [o0, o1, o2, o3, o4, o5] = out;
    let mut t0 = 0;
    while t0 < nx {
        let len = (nx - t0).min(TILE);
        conformation::gradient_tile::<f64, NORTH, SOUTH>(tile, &vel, t0, len, ih);
        let tile: &GradientTile<f64> = tile;
        let mut l: [&[f64]; 9] = [&[]; 9];
        for (n, l) in l.iter_mut().enumerate() {
            *l = &tile[n * TILE..n * TILE + len];
        }
        // a macro, not a closure, so that it is inlined into the vectorised copy
        macro_rules! group {
            ($g:expr, $n:expr) => {{
                let (g, n) = ($g, $n);
                let at = t0 + g;
                let psi = gather(&c, at, n, &[0.0; 6]);
                let new = point_lanes(
                    &gather(&eig, at, n, &EIG_OF_ZERO),
                    &psi,
                    &gather(&l, g, n, &[0.0; 9]),
                    &gather(&adv, at, n, &[0.0; 6]),
                    k,
                );
                o0[at..at + n].copy_from_slice(&new[0][..n]);
                o1[at..at + n].copy_from_slice(&new[1][..n]);
                o2[at..at + n].copy_from_slice(&new[2][..n]);
                o3[at..at + n].copy_from_slice(&new[3][..n]);
                o4[at..at + n].copy_from_slice(&new[4][..n]);
                o5[at..at + n].copy_from_slice(&new[5][..n]);
            }};
        }
        // whole groups (n known, so that the copies are vector moves), then the rest
        let mut g = 0;
        while g + LANES <= len {
            group!(g, LANES);
            g += LANES;
        }
        if g < len {
            group!(g, len - g);
        }
        t0 += len;
    }
}

/// The log form's workspace: the decomposition of every cell's `Ψⁿ`, which the recovery of
/// `C` from `Ψⁿ` computed at the end of the previous step and the update of `Ψⁿ` reuses, so
/// each cell is decomposed once per step (not twice: in the update and in the recovery).
/// Per y-plane, the [`EIG_VALUES`] values of the plane's cells one value after the other:
/// value `n` of cell `q = k·nx + i` of plane `j` at `(j·EIG_VALUES + n)·plane + q`, so that a
/// group of cells reads and writes each value with one vector move.
#[derive(Debug)]
pub(crate) struct LogWork {
    eig: Vec<f64>,
    /// Whether `eig` is the decomposition of the state's `Ψ`: false until the first update,
    /// and after any change of the state from outside (`Model::state_mut`, a restore); it is
    /// then computed from `Ψ` by the same function, so the bits are those it would have kept
    /// (a resumed run continues bit for bit).
    pub(crate) valid: bool,
}

impl LogWork {
    pub(crate) fn new(grid: &Grid) -> Self {
        Self {
            eig: vec![0.0; Self::estimate_bytes(grid) / 8],
            valid: false,
        }
    }

    /// Bytes of a grid's buffer, as [`LogWork::new`] allocates it.
    pub(crate) fn estimate_bytes(grid: &Grid) -> usize {
        8 * EIG_VALUES * grid.cells()
    }

    pub(crate) fn bytes(&self) -> usize {
        8 * self.eig.len()
    }

    /// Advances `Ψ` (`psi`, swapped with `new`) with the velocity `vel` at `tⁿ⁺¹` (the
    /// conformation form's MUSCL transport and its parallel blocks; the log update per cell),
    /// then recovers `C = exp Ψⁿ⁺¹ − I` into `conf` and keeps the decomposition of `Ψⁿ⁺¹`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn advance(
        &mut self,
        grid: &Grid,
        polymer: &Polymer,
        dt: f64,
        vel: [&[f64]; 3],
        psi: &mut Vec<f64>,
        new: &mut Vec<f64>,
        conf: &mut [f64],
        scratch: &RowScratch,
    ) {
        if !self.valid {
            each_cell(grid, psi, &mut self.eig, None);
        }
        let update = LogUpdate {
            coef: LogCoefficients::new(dt, polymer),
            eig: &self.eig,
            nx: grid.nx,
            nz: grid.nz,
        };
        let input = Inputs {
            vel,
            conf: psi.as_slice(),
        };
        conformation::convect(
            grid,
            &update,
            input,
            psi.as_slice(),
            (new.as_mut_slice(), None),
            scratch,
        );
        std::mem::swap(psi, new);
        each_cell(grid, psi, &mut self.eig, Some(conf));
        self.valid = true;
    }
}

/// The decomposition of every cell's `Ψ` into `eig` ([`LogWork`]'s layout), and
/// `C = exp Ψ − I` into `conf` where given. Parallel over y-planes, pointwise: the result does
/// not depend on the split.
fn each_cell(grid: &Grid, psi: &[f64], eig: &mut [f64], conf: Option<&mut [f64]>) {
    let stride = ConfLayout::of(grid).stride();
    let plane = grid.plane();
    let planes = psi
        .par_chunks(6 * stride)
        .zip(eig.par_chunks_mut(plane * EIG_VALUES));
    match conf {
        Some(conf) => conf
            .par_chunks_mut(6 * stride)
            .zip(planes)
            .for_each(|(out, (inp, e))| decompose_plane(inp, Some(e), Some(out), stride, plane)),
        None => planes.for_each(|(inp, e)| decompose_plane(inp, Some(e), None, stride, plane)),
    }
}

/// [`decompose_lanes`] of the `plane` cells of one y-plane of `Ψ` (`inp`, the components
/// `stride` apart): the decompositions into `eig` (value `n` of cell `q` at `n·plane + q`) and
/// `C` into `conf` (the layout of `inp`), where given. A group of [`LANES`] cells at a time, the
/// last partial group padded with `Ψ = 0`; compiled for the widest instruction set the CPU has
/// ([`simd::vectorized`]).
#[inline(never)]
fn decompose_plane(
    inp: &[f64],
    eig: Option<&mut [f64]>,
    conf: Option<&mut [f64]>,
    stride: usize,
    plane: usize,
) {
    simd::vectorized(
        #[inline(always)]
        || decompose_plane_body(inp, eig, conf, stride, plane),
    );
}

#[inline(always)]
fn decompose_plane_body(
    inp: &[f64],
    mut eig: Option<&mut [f64]>,
    mut conf: Option<&mut [f64]>,
    stride: usize,
    plane: usize,
) {
    let rows: [&[f64]; 6] = std::array::from_fn(|n| &inp[n * stride..n * stride + plane]);
    // a macro, not a closure, so that it is inlined into the vectorised copy
    macro_rules! group {
        ($q:expr, $n:expr) => {{
            let (q, n) = ($q, $n);
            let (e, c) = decompose_lanes(&gather(&rows, q, n, &[0.0; 6]));
            if let Some(eig) = eig.as_deref_mut() {
                for (v, e) in e.iter().enumerate() {
                    eig[v * plane + q..v * plane + q + n].copy_from_slice(&e[..n]);
                }
            }
            if let Some(out) = conf.as_deref_mut() {
                for (v, c) in c.iter().enumerate() {
                    out[v * stride + q..v * stride + q + n].copy_from_slice(&c[..n]);
                }
            }
        }};
    }
    // whole groups (n known, so that the copies are vector moves), then the rest
    let mut q = 0;
    while q + LANES <= plane {
        group!(q, LANES);
        q += LANES;
    }
    if q < plane {
        group!(q, plane - q);
    }
}

/// `C = exp Ψ − I` of every cell, into `conf` (the same layout; the padding is left as it is,
/// zero): the step's recovery ([`each_cell`]) without the kept decomposition, so the same bits.
/// Parallel over y-planes, pointwise: the result does not depend on the split.
pub(crate) fn recover(grid: &Grid, psi: &[f64], conf: &mut [f64]) {
    let layout = ConfLayout::of(grid);
    let stride = layout.stride();
    let plane = grid.plane();
    conf.par_chunks_mut(6 * stride)
        .zip(psi.par_chunks(6 * stride))
        .for_each(|(out, inp)| decompose_plane(inp, None, Some(out), stride, plane));
}

/// The smallest eigenvalue of `B = exp Ψ` over the cells, `exp(min eig Ψ)`: positive for any
/// finite `Ψ`. Per-plane minima combined in plane order.
pub(crate) fn min_eig_b(grid: &Grid, psi: &[f64]) -> f64 {
    let layout = ConfLayout::of(grid);
    let stride = layout.stride();
    let plane = grid.plane();
    let per_plane: Vec<f64> = psi
        .par_chunks(6 * stride)
        .map(|inp| {
            let mut m = f64::INFINITY;
            for q in 0..plane {
                let g = |n: usize| inp[n * stride + q];
                m = m.min(crate::diagnostics::min_eigenvalue(
                    g(XX),
                    g(YY),
                    g(ZZ),
                    g(XY),
                    g(XZ),
                    g(YZ),
                ));
            }
            m
        })
        .collect();
    per_plane.into_iter().fold(f64::INFINITY, f64::min).exp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_chacha::ChaCha8Rng;
    use rand_core::{RngCore, SeedableRng};

    fn uniform(rng: &mut ChaCha8Rng) -> f64 {
        (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }

    /// Random Ψ (eigenvalues up to ±20), every third one diagonal and one zero, so that
    /// groups mix the paths of the decomposition.
    fn cells(rng: &mut ChaCha8Rng, n: usize) -> Vec<[f64; 6]> {
        (0..n)
            .map(|i| {
                let mut p: [f64; 6] = std::array::from_fn(|_| 20.0 * uniform(rng));
                if i % 3 == 0 {
                    p[XY] = 0.0;
                    p[XZ] = 0.0;
                    p[YZ] = 0.0;
                }
                if i == 5 {
                    p = [0.0; 6];
                }
                p
            })
            .collect()
    }

    fn bits<const N: usize>(x: &[f64; N]) -> [u64; N] {
        x.map(f64::to_bits)
    }

    /// A plane of cells decomposed in groups (both instruction sets; 7 × 3 cells, so a partial
    /// group) has each cell's bits of the scalar entry point, and its kept decomposition is the
    /// one the update of a single cell computes.
    #[test]
    fn a_plane_decomposed_in_groups_has_each_cells_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let (plane, stride) = (21, 25);
        let psi = cells(&mut rng, plane);
        let mut inp = vec![0.0; 6 * stride];
        for (q, p) in psi.iter().enumerate() {
            for n in 0..6 {
                inp[n * stride + q] = p[n];
            }
        }
        for enabled in [false, true] {
            simd::set_enabled(enabled);
            let mut eig = vec![0.0; EIG_VALUES * plane];
            let mut conf = vec![7.0; 6 * stride];
            decompose_plane(&inp, Some(&mut eig), Some(&mut conf), stride, plane);
            let mut only = vec![7.0; 6 * stride];
            decompose_plane(&inp, None, Some(&mut only), stride, plane);
            simd::set_enabled(true);
            assert!(
                conf.iter()
                    .zip(&only)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            for (q, p) in psi.iter().enumerate() {
                let c = conformation_of(p);
                let (e, c1) = decompose_lane(p);
                assert_eq!(bits(&c), bits(&c1));
                for n in 0..6 {
                    assert_eq!(conf[n * stride + q].to_bits(), c[n].to_bits(), "cell {q}");
                }
                for n in 0..EIG_VALUES {
                    assert_eq!(eig[n * plane + q].to_bits(), e[n].to_bits(), "cell {q}");
                }
            }
            // the padding between the component planes is not written
            assert!(conf[plane..stride].iter().all(|&x| x == 7.0));
        }
    }

    /// The update of cells in groups, at every offset and in either instruction set, has the
    /// bits of [`update_point`] cell by cell.
    #[test]
    fn cells_updated_in_groups_have_each_cells_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let n = 403;
        let psi = cells(&mut rng, n);
        let grad: Vec<[[f64; 3]; 3]> = (0..n)
            .map(|_| std::array::from_fn(|_| std::array::from_fn(|_| 4.0 * uniform(&mut rng))))
            .collect();
        let adv: Vec<[f64; 6]> = (0..n)
            .map(|_| std::array::from_fn(|_| uniform(&mut rng)))
            .collect();
        let (dt, p) = (
            1e-2,
            Polymer {
                de: 0.7,
                alpha: 0.3,
            },
        );
        let k = LogCoefficients::new(dt, &p);
        let one: Vec<[f64; 6]> = (0..n)
            .map(|i| {
                let mut x = psi[i];
                update_point(&mut x, &grad[i], &adv[i], dt, &p);
                x
            })
            .collect();
        let group = |at: usize, m: usize| {
            let rows = |f: &dyn Fn(usize, usize) -> f64, len: usize| -> Vec<Vec<f64>> {
                (0..len)
                    .map(|c| (0..m).map(|l| f(at + l, c)).collect())
                    .collect()
            };
            let ps = rows(&|i, c| psi[i][c], 6);
            let ls = rows(&|i, c| grad[i][c / 3][c % 3], 9);
            let ads = rows(&|i, c| adv[i][c], 6);
            let ps: [&[f64]; 6] = std::array::from_fn(|c| &ps[c][..]);
            let ls: [&[f64]; 9] = std::array::from_fn(|c| &ls[c][..]);
            let ads: [&[f64]; 6] = std::array::from_fn(|c| &ads[c][..]);
            let g = gather(&ps, 0, m, &[0.0; 6]);
            let (e, _) = decompose_lanes(&g);
            let lg = gather(&ls, 0, m, &[0.0; 9]);
            let ag = gather(&ads, 0, m, &[0.0; 6]);
            let plain = point_lanes(&e, &g, &lg, &ag, &k);
            let wide = simd::vectorized(
                #[inline(always)]
                || {
                    let (e, _) = decompose_lanes(&g);
                    point_lanes(&e, &g, &lg, &ag, &k)
                },
            );
            (plain, wide)
        };
        for shift in 0..LANES {
            let mut at = shift;
            while at < n {
                let m = (n - at).min(LANES);
                let (plain, wide) = group(at, m);
                for l in 0..m {
                    for out in [plain, wide] {
                        let new: [f64; 6] = std::array::from_fn(|c| out[c][l]);
                        assert_eq!(
                            bits(&new),
                            bits(&one[at + l]),
                            "cell {} in lane {l}",
                            at + l
                        );
                    }
                }
                at += LANES;
            }
        }
    }
}
