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
//! `f64` only: the `f32` arithmetic is the conformation form's.

use rayon::prelude::*;

use crate::conformation::{
    self, ConfLayout, Inputs, PointRow, RowUpdate, VelRows, XX, XY, XZ, YY, YZ, ZZ,
};
use crate::eigen::sym_eigen;
use crate::grid::Grid;
use crate::params::Polymer;
use crate::rows::RowScratch;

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
/// eigenvalues, `1/√(λ_i λ_j) · x/sinh x` with `x = (s_j − s_i)/2`.
#[inline(always)]
fn log_quotient(si: f64, sj: f64, li: f64, lj: f64) -> f64 {
    let d = sj - si;
    if d.abs() > 1e-2 {
        d / (lj - li)
    } else {
        // x/sinh x = 1 − x²/6 + 7x⁴/360 − …; the next term is below 1e-16 for |x| ≤ 0.005
        let x2 = 0.25 * d * d;
        (1.0 - x2 / 6.0 + 7.0 * x2 * x2 / 360.0) / (li * lj).sqrt()
    }
}

/// The log update of one cell: `psi` holds `Ψⁿ` on entry and `Ψⁿ⁺¹` on return; `adv` is the
/// flux divergence `∇·(u Ψ)` and `l[a][b] = ∂u_a/∂x_b`, whose trace is taken as `∇·u` (the
/// transport `u·∇Ψ = ∇·(u Ψ) − Ψ ∇·u`, as in the conformation form).
#[inline]
pub fn update_point(psi: &mut [f64; 6], l: &[[f64; 3]; 3], adv: &[f64; 6], dt: f64, p: &Polymer) {
    *psi = point(psi, l, adv, &LogCoefficients::new(dt, p));
}

#[inline(always)]
fn point(psi: &[f64; 6], l: &[[f64; 3]; 3], adv: &[f64; 6], k: &LogCoefficients) -> [f64; 6] {
    let (eig, _) = decompose(psi);
    point_with(&eig, psi, l, adv, k)
}

/// Values per cell of a kept decomposition ([`decompose`]): the eigenvalues `s` of `Ψ`,
/// `y = exp s − 1`, and the three eigenvectors.
pub(crate) const EIG_VALUES: usize = 15;

/// The eigen-decomposition of `Ψ` that the update needs, `[s (3), exp s − 1 (3), e_0, e_1,
/// e_2]`, and `C = exp Ψ − I` from it: the recovery computes both at once and keeps the first
/// for the next step's update ([`LogWork`]).
#[inline(always)]
fn decompose(psi: &[f64; 6]) -> ([f64; EIG_VALUES], [f64; 6]) {
    let eig = sym_eigen(psi);
    let s = eig.values;
    let y = s.map(f64::exp_m1);
    let r = eig.vectors;
    let at = |a: usize, b: usize| {
        r[0][a] * r[0][b] * y[0] + r[1][a] * r[1][b] * y[1] + r[2][a] * r[2][b] * y[2]
    };
    let mut c = [0.0; 6];
    c[XX] = at(0, 0);
    c[YY] = at(1, 1);
    c[ZZ] = at(2, 2);
    c[XY] = at(0, 1);
    c[XZ] = at(0, 2);
    c[YZ] = at(1, 2);
    let mut e = [0.0; EIG_VALUES];
    e[..3].copy_from_slice(&s);
    e[3..6].copy_from_slice(&y);
    for (i, v) in r.iter().enumerate() {
        e[6 + 3 * i..9 + 3 * i].copy_from_slice(v);
    }
    (e, c)
}

/// The log update of one cell from its kept decomposition `eig` of `Ψⁿ = psi` ([`decompose`]).
#[inline(always)]
fn point_with(
    eig: &[f64; EIG_VALUES],
    psi: &[f64; 6],
    l: &[[f64; 3]; 3],
    adv: &[f64; 6],
    k: &LogCoefficients,
) -> [f64; 6] {
    let s = [eig[0], eig[1], eig[2]];
    let y0s = [eig[3], eig[4], eig[5]];
    let r: [[f64; 3]; 3] =
        std::array::from_fn(|i| [eig[6 + 3 * i], eig[7 + 3 * i], eig[8 + 3 * i]]);
    let lam = s.map(f64::exp);
    // L e_j, then m_ij = e_i · L e_j
    let le: [[f64; 3]; 3] = std::array::from_fn(|j| {
        let e = r[j];
        std::array::from_fn(|a| l[a][0] * e[0] + l[a][1] * e[1] + l[a][2] * e[2])
    });
    let m = |i: usize, j: usize| r[i][0] * le[j][0] + r[i][1] * le[j][1] + r[i][2] * le[j][2];
    let (dt, alpha) = (k.dt, k.alpha);
    // the eigenbasis matrix: exact relaxation, then Δt times the deformation rate
    let diag: [f64; 3] = std::array::from_fn(|i| {
        let y0 = y0s[i];
        let y = y0 * k.e / (1.0 + alpha * y0 * k.one_minus_e);
        y.ln_1p() + 2.0 * dt * m(i, i)
    });
    let off = |i: usize, j: usize| {
        dt * (lam[j] * m(i, j) + lam[i] * m(j, i)) * log_quotient(s[i], s[j], lam[i], lam[j])
    };
    let (d01, d02, d12) = (off(0, 1), off(0, 2), off(1, 2));
    let d = [
        [diag[0], d01, d02],
        [d01, diag[1], d12],
        [d02, d12, diag[2]],
    ];
    // R d Rᵀ: component (a, b) = Σ_ij e_i[a] d_ij e_j[b]
    let back = |a: usize, b: usize| {
        let mut sum = 0.0;
        for (i, ei) in r.iter().enumerate() {
            let row = d[i][0] * r[0][b] + d[i][1] * r[1][b] + d[i][2] * r[2][b];
            sum += ei[a] * row;
        }
        sum
    };
    let div = l[0][0] + l[1][1] + l[2][2];
    let pairs = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)];
    std::array::from_fn(|n| {
        let (a, b) = pairs[n];
        back(a, b) - dt * (adv[n] - psi[n] * div)
    })
}

/// `C = exp Ψ − I` of one cell: `R diag(exp s − 1) Rᵀ` (exactly 0 at `Ψ = 0`).
#[inline]
pub fn conformation_of(psi: &[f64; 6]) -> [f64; 6] {
    decompose(psi).1
}

/// The pointwise part of the log update for [`conformation::convect`]: the kept
/// decompositions `eig` of `Ψⁿ` ([`EIG_VALUES`] per cell, cell `(j·nz + k)·nx + i`).
struct LogUpdate<'a> {
    coef: LogCoefficients,
    eig: &'a [f64],
    nx: usize,
    nz: usize,
}

impl RowUpdate<f64> for LogUpdate<'_> {
    fn row(&self, r: PointRow<'_, f64>) {
        let start = (r.j * self.nz + r.k) * self.nx * EIG_VALUES;
        let eig = &self.eig[start..start + self.nx * EIG_VALUES];
        match (r.north, r.south) {
            (true, true) => log_row::<true, true>(r, eig, &self.coef),
            (true, false) => log_row::<true, false>(r, eig, &self.coef),
            (false, true) => log_row::<false, true>(r, eig, &self.coef),
            (false, false) => unreachable!("ny ≥ 2 cells between the walls"),
        }
    }
}

/// The velocity gradient and the log update of one x-row, from the row's kept
/// decompositions `eig`. Scalar code: `exp` and `ln_1p` are library calls.
#[inline(never)]
fn log_row<const NORTH: bool, const SOUTH: bool>(
    r: PointRow<'_, f64>,
    eig: &[f64],
    k: &LogCoefficients,
) {
    let PointRow {
        out,
        c,
        adv,
        rows,
        ih,
        ..
    } = r;
    let nx = out[0].len();
    let vel = VelRows::cut::<NORTH, SOUTH>(&rows, nx);
    let [o0, o1, o2, o3, o4, o5] = out;
    macro_rules! at {
        ($i:expr, $im:expr, $ip:expr) => {{
            let i = $i;
            let l = conformation::gradient::<f64, NORTH, SOUTH>(&vel, i, $im, $ip, ih);
            let psi: [f64; 6] = std::array::from_fn(|n| c[n][i]);
            let a: [f64; 6] = std::array::from_fn(|n| adv[n * nx + i]);
            let e: &[f64; EIG_VALUES] = eig[i * EIG_VALUES..(i + 1) * EIG_VALUES]
                .try_into()
                .expect("EIG_VALUES per cell");
            let new = point_with(e, &psi, &l, &a, k);
            o0[i] = new[0];
            o1[i] = new[1];
            o2[i] = new[2];
            o3[i] = new[3];
            o4[i] = new[4];
            o5[i] = new[5];
        }};
    }
    conformation::for_each_cell!(nx, at);
}

/// The log form's workspace: the decomposition of every cell's `Ψⁿ`, which the recovery of
/// `C` from `Ψⁿ` computed at the end of the previous step and the update of `Ψⁿ` reuses, so
/// each cell is decomposed once per step (not twice: in the update and in the recovery).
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

/// The decomposition of every cell's `Ψ` into `eig`, and `C = exp Ψ − I` into `conf` where
/// given. Parallel over y-planes, pointwise: the result does not depend on the split.
fn each_cell(grid: &Grid, psi: &[f64], eig: &mut [f64], conf: Option<&mut [f64]>) {
    let stride = ConfLayout::of(grid).stride();
    let plane = grid.plane();
    let one = |(inp, e): (&[f64], &mut [f64]), out: Option<&mut [f64]>| {
        let mut out = out;
        for q in 0..plane {
            let p: [f64; 6] = std::array::from_fn(|n| inp[n * stride + q]);
            let (d, c) = decompose(&p);
            e[q * EIG_VALUES..(q + 1) * EIG_VALUES].copy_from_slice(&d);
            if let Some(out) = out.as_deref_mut() {
                for n in 0..6 {
                    out[n * stride + q] = c[n];
                }
            }
        }
    };
    let planes = psi
        .par_chunks(6 * stride)
        .zip(eig.par_chunks_mut(plane * EIG_VALUES));
    match conf {
        Some(conf) => conf
            .par_chunks_mut(6 * stride)
            .zip(planes)
            .for_each(|(out, pe)| one(pe, Some(out))),
        None => planes.for_each(|pe| one(pe, None)),
    }
}

/// `C = exp Ψ − I` of every cell, into `conf` (the same layout; the padding is left as it is,
/// zero). Parallel over y-planes, pointwise: the result does not depend on the split.
pub(crate) fn recover(grid: &Grid, psi: &[f64], conf: &mut [f64]) {
    let layout = ConfLayout::of(grid);
    let stride = layout.stride();
    let plane = grid.plane();
    conf.par_chunks_mut(6 * stride)
        .zip(psi.par_chunks(6 * stride))
        .for_each(|(out, inp)| {
            for q in 0..plane {
                let p: [f64; 6] = std::array::from_fn(|n| inp[n * stride + q]);
                let c = conformation_of(&p);
                for n in 0..6 {
                    out[n * stride + q] = c[n];
                }
            }
        });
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
