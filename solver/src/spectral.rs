//! Direct solver for `(a I + b ∇²_h) x = r` on the MAC grid: FFT in x and z, tridiagonal in y.
//!
//! `∇²_h` is the 7-point Laplacian with periodic x and z and one of three wall closures in y
//! (solver.md §3.2–3.3):
//!
//! * [`YBoundary::DirichletCell`]: cell-centred unknowns (u, w) with the ghost `x₋₁ = −x₀`, so the
//!   boundary row reads `(x₁ − 3x₀)/h²`. The inhomogeneous wall part (`2U_w/h²`) belongs to the
//!   caller's right-hand side.
//! * [`YBoundary::Neumann`]: cell-centred unknowns (p, φ) with the ghost `x₋₁ = x₀`.
//! * [`YBoundary::DirichletFace`]: face-centred unknowns (v) strictly between the walls, which hold 0.
//!
//! Per Fourier mode `(l, n)` the y-operator is `a + b(λ_l + λ_n) + b δ_yy/h²` with
//! `λ_m h² = −4 sin²(π m / N)`, solved by the Thomas algorithm. The Neumann Poisson problem
//! (`a = 0`) is singular in the mode (0, 0); it is pinned and the solution returned with zero mean.
//!
//! Data layout of the physical field: index `j · stride + k · nx + i` (x fastest; `stride ≥
//! nx · nz`, the padding after each plane neither read nor written: [`crate::Grid::stride`],
//! [`SpectralSolver::solve_strided`]; [`SpectralSolver::solve`] takes unpadded planes). The solve works in
//! three passes, each parallel over independent, contiguous blocks (the result does not depend
//! on the thread count): per y-plane, r2c along x, an in-plane transpose to `[kx][z]` and the
//! FFT along z; per kx, the Thomas algorithm in y vectorised across kz, whose forward sweep reads
//! the slab's rows `[y][z]` (contiguous runs of nz) straight from the first pass's buffer, and
//! the inverse FFT along z while the slab is in cache; per y-plane again, one gather of the plane
//! `[z][kx]` from the slabs and c2r along x. Between the transforms each value is copied twice:
//! by the in-plane transpose on the way in and by the gather on the way out.
//! Plans and buffers are made once in [`SpectralSolver::new`]; `solve` allocates nothing. The
//! Thomas factors (the reciprocal pivots) depend only on the grid and the operator: they are
//! computed on the first solve with an operator and kept for the three most recently used.

use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

/// Wall closure of the y-direction (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YBoundary {
    /// Cell-centred unknowns, homogeneous Dirichlet at the wall through the ghost `x₋₁ = −x₀`.
    DirichletCell,
    /// Cell-centred unknowns, homogeneous Neumann through the ghost `x₋₁ = x₀`.
    Neumann,
    /// Face-centred unknowns between the walls; the wall faces hold 0.
    DirichletFace,
}

/// Per-thread scratch of one solve.
struct Scratch {
    real_fft: Vec<Complex64>,
    z_fft: Vec<Complex64>,
    /// Thomas forward-sweep coefficients, `ny · nz` (factorisation and the singular mean mode).
    thomas: Vec<f64>,
    /// One y-plane of half spectra `[z][kx]`, gathered from the slabs for the inverse along x.
    plane: Vec<Complex64>,
}

/// One operator `(a I + b ∇²_h)` with its wall closure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Operator {
    /// Coefficient of the identity.
    pub a: f64,
    /// Coefficient of the Laplacian.
    pub b: f64,
    /// Closure in y.
    pub ybc: YBoundary,
}

/// Planned transforms and buffers for `nx × ny × nz` fields (and for `nx × (ny − 1) × nz` face
/// fields, the v-component): one instance serves every operator of a run.
pub struct SpectralSolver {
    nx: usize,
    ny: usize,
    nz: usize,
    nkx: usize,
    h2inv: f64,
    lam_x: Vec<f64>,
    lam_z: Vec<f64>,
    r2c: Arc<dyn RealToComplex<f64>>,
    c2r: Arc<dyn ComplexToReal<f64>>,
    fz: Arc<dyn Fft<f64>>,
    iz: Arc<dyn Fft<f64>>,
    /// Half spectra along x, layout `[y][kx][z]` (after the in-plane transpose).
    half: Vec<Complex64>,
    /// Slabs, layout `[kx][y][z]`.
    slab: Vec<Complex64>,
    scratch: Vec<Mutex<Scratch>>,
    /// Thomas factors of the operators last used (they depend only on the grid and the
    /// operator, so a run computes them once per operator instead of in every solve).
    factors: Vec<Factors>,
    /// Solves so far (the age of a factor slot, for replacing the least recently used).
    solves: u64,
}

/// Operators whose Thomas factors are kept: a step uses three (the Helmholtz operators of the
/// cell- and face-centred components and the Poisson operator).
const FACTOR_SLOTS: usize = 3;

/// The Thomas factors of one operator on fields of `ny` planes, per kx `(ny + 1) · nz` values:
/// the first row's `norm/d₀` and `c₀ = off/d₀`, then `1/(d_j − off·c_{j−1})` for
/// `j = 1..ny` (`c_j` is `off` times that). Exactly the numbers the sweep computed on the fly.
struct Factors {
    key: Option<(Operator, usize)>,
    last_used: u64,
    data: Vec<f64>,
}

impl std::fmt::Debug for SpectralSolver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SpectralSolver")
            .field("nx", &self.nx)
            .field("ny", &self.ny)
            .field("nz", &self.nz)
            .finish_non_exhaustive()
    }
}

/// Eigenvalues `λ_m = −4 sin²(π m / n) / h²` of the periodic second difference.
fn periodic_eigenvalues(n: usize, count: usize, h2inv: f64) -> Vec<f64> {
    (0..count)
        .map(|m| {
            let s = (std::f64::consts::PI * m as f64 / n as f64).sin();
            -4.0 * s * s * h2inv
        })
        .collect()
}

impl SpectralSolver {
    /// Plans the solver for fields of at most `ny` planes in y.
    pub fn new(nx: usize, ny: usize, nz: usize, h: f64) -> Self {
        assert!(nx >= 1 && ny >= 1 && nz >= 1, "empty grid");
        let h2inv = 1.0 / (h * h);
        let nkx = nx / 2 + 1;
        let mut rplanner = RealFftPlanner::<f64>::new();
        let r2c = rplanner.plan_fft_forward(nx);
        let c2r = rplanner.plan_fft_inverse(nx);
        let mut planner = FftPlanner::<f64>::new();
        let fz = planner.plan_fft_forward(nz);
        let iz = planner.plan_fft_inverse(nz);
        let real_len = r2c.get_scratch_len().max(c2r.get_scratch_len());
        let z_len = fz
            .get_inplace_scratch_len()
            .max(iz.get_inplace_scratch_len());
        let threads = rayon::current_num_threads().max(1);
        let scratch = (0..threads)
            .map(|_| {
                Mutex::new(Scratch {
                    real_fft: vec![Complex64::default(); real_len],
                    z_fft: vec![Complex64::default(); z_len],
                    thomas: vec![0.0; ny * nz],
                    plane: vec![Complex64::default(); nz * nkx],
                })
            })
            .collect();
        Self {
            nx,
            ny,
            nz,
            nkx,
            h2inv,
            lam_x: periodic_eigenvalues(nx, nkx, h2inv),
            lam_z: periodic_eigenvalues(nz, nz, h2inv),
            r2c,
            c2r,
            fz,
            iz,
            half: vec![Complex64::default(); ny * nz * nkx],
            slab: vec![Complex64::default(); nkx * ny * nz],
            scratch,
            factors: (0..FACTOR_SLOTS)
                .map(|_| Factors {
                    key: None,
                    last_used: 0,
                    data: vec![0.0; nkx * (ny + 1) * nz],
                })
                .collect(),
            solves: 0,
        }
    }

    /// Lengths of the FFT scratch of the x- and z-transforms.
    #[cfg(test)]
    fn scratch_lens(&self) -> (usize, usize) {
        (
            self.r2c.get_scratch_len().max(self.c2r.get_scratch_len()),
            self.fz
                .get_inplace_scratch_len()
                .max(self.iz.get_inplace_scratch_len()),
        )
    }

    /// Bytes held by the solver's buffers (for the plan's memory estimate).
    pub fn bytes(&self) -> usize {
        (self.half.len() + self.slab.len()) * std::mem::size_of::<Complex64>()
            + self.scratch.len()
                * (self.ny * self.nz * 8 + self.nz * self.nkx * std::mem::size_of::<Complex64>())
            + self.factors.iter().map(|f| f.data.len() * 8).sum::<usize>()
    }

    /// Bytes [`SpectralSolver::new`] will allocate for these dimensions in the current thread
    /// pool (the FFT scratch of a few rows is left out).
    pub fn estimate_bytes(nx: usize, ny: usize, nz: usize) -> usize {
        let nkx = nx / 2 + 1;
        2 * nkx * ny * nz * std::mem::size_of::<Complex64>()
            + rayon::current_num_threads().max(1)
                * (ny * nz * 8 + nz * nkx * std::mem::size_of::<Complex64>())
            + FACTOR_SLOTS * nkx * (ny + 1) * nz * 8
    }

    /// The slot holding the Thomas factors of `op` on `ny` planes, computed first if no slot
    /// holds them (replacing the least recently used).
    fn factor_slot(&mut self, op: Operator, ny: usize) -> usize {
        self.solves += 1;
        let key = Some((op, ny));
        let slot = match self.factors.iter().position(|f| f.key == key) {
            Some(i) => i,
            None => {
                let i = (0..self.factors.len())
                    .min_by_key(|&i| self.factors[i].last_used)
                    .expect("factor slots");
                let (nz, nkx) = (self.nz, self.nkx);
                let norm = 1.0 / (self.nx * nz) as f64;
                let (lam_x, lam_z, h2inv, scratch) =
                    (&self.lam_x, &self.lam_z, self.h2inv, &self.scratch);
                let f = &mut self.factors[i];
                f.data[..nkx * (ny + 1) * nz]
                    .par_chunks_mut((ny + 1) * nz)
                    .enumerate()
                    .for_each(|(kx, out)| {
                        with_scratch(scratch, ny, nz, nkx, |s| {
                            thomas_factors(
                                out,
                                &mut s.thomas,
                                ny,
                                nz,
                                &ThomasParams {
                                    a: op.a,
                                    b: op.b,
                                    h2inv,
                                    ybc: op.ybc,
                                    lam_x: lam_x[kx],
                                    lam_z,
                                    norm,
                                    pin_mean: kx == 0,
                                },
                            );
                        });
                    });
                f.key = key;
                i
            }
        };
        self.factors[slot].last_used = self.solves;
        slot
    }

    /// Solves `op · x = rhs` in place: `data` holds the right-hand side on entry and the
    /// solution on return, its y-planes of `nx · nz` values one after another. Its length fixes
    /// the number of planes in y (at most the planned `ny`).
    pub fn solve(&mut self, data: &mut [f64], op: Operator) {
        let plane = self.nx * self.nz;
        self.solve_strided(data, plane, op);
    }

    /// [`SpectralSolver::solve`] on a field whose y-planes are `stride` values apart (`nx · nz` values, then padding
    /// that is neither read nor written: [`crate::Grid::stride`]). Its length fixes the number
    /// of planes in y (at most the planned `ny`).
    pub fn solve_strided(&mut self, data: &mut [f64], stride: usize, op: Operator) {
        let (nx, nz, nkx) = (self.nx, self.nz, self.nkx);
        let plane = nx * nz;
        let ny = data.len() / stride.max(1);
        assert!(
            stride >= plane && ny >= 1 && ny <= self.ny && ny * stride == data.len(),
            "field size does not match the solver"
        );
        let slot = self.factor_slot(op, ny);
        let factors = &self.factors[slot].data[..nkx * (ny + 1) * nz];
        let half_buf = &mut self.half[..ny * nz * nkx];
        let slab_buf = &mut self.slab[..nkx * ny * nz];
        let scratch = &self.scratch;
        let plane_c = nz * nkx;
        // A. Per y-plane: r2c along x, transpose [z][kx] -> [kx][z] inside the plane, FFT along z.
        {
            let (r2c, fz) = (&self.r2c, &self.fz);
            data.par_chunks_mut(stride)
                .zip(half_buf.par_chunks_mut(plane_c))
                .for_each(|(values, half)| {
                    with_scratch(scratch, ny, nz, nkx, |s| {
                        let rows = &mut s.plane[..plane_c];
                        for (row, out) in values[..plane]
                            .chunks_exact_mut(nx)
                            .zip(rows.chunks_exact_mut(nkx))
                        {
                            r2c.process_with_scratch(row, out, &mut s.real_fft)
                                .expect("buffer lengths match the plan");
                        }
                        for (kx, dst) in half.chunks_exact_mut(nz).enumerate() {
                            for (k, d) in dst.iter_mut().enumerate() {
                                *d = rows[k * nkx + kx];
                            }
                        }
                        fz.process_with_scratch(half, &mut s.z_fft);
                    });
                });
        }
        // B. Per kx: Thomas in y reading the slab's rows [y][z] (contiguous runs of nz) from the
        //    half spectra, inverse FFT along z.
        {
            let half = &*half_buf;
            let (lam_x, lam_z) = (&self.lam_x, &self.lam_z);
            let (a, b, h2inv, ybc) = (op.a, op.b, self.h2inv, op.ybc);
            let norm = 1.0 / (nx * nz) as f64;
            let iz = &self.iz;
            slab_buf
                .par_chunks_mut(ny * nz)
                .enumerate()
                .for_each(|(kx, slab)| {
                    let rhs = Rows {
                        data: &half[kx * nz..],
                        stride: nkx * nz,
                    };
                    with_scratch(scratch, ny, nz, nkx, |s| {
                        thomas_slab(
                            slab,
                            rhs,
                            &factors[kx * (ny + 1) * nz..(kx + 1) * (ny + 1) * nz],
                            &mut s.thomas,
                            ny,
                            nz,
                            &ThomasParams {
                                a,
                                b,
                                h2inv,
                                ybc,
                                lam_x: lam_x[kx],
                                lam_z,
                                norm,
                                pin_mean: kx == 0,
                            },
                        );
                        iz.process_with_scratch(slab, &mut s.z_fft);
                    });
                });
        }
        // C. Per y-plane: gather [z][kx] from the slabs, c2r along x.
        {
            let slab = &*slab_buf;
            let c2r = &self.c2r;
            let even = nx % 2 == 0;
            data.par_chunks_mut(stride)
                .enumerate()
                .for_each(|(j, values)| {
                    with_scratch(scratch, ny, nz, nkx, |s| {
                        let rows = &mut s.plane[..plane_c];
                        gather_columns(rows, nkx, |kx| {
                            let at = (kx * ny + j) * nz;
                            &slab[at..at + nz]
                        });
                        for (row, spec) in values[..plane]
                            .chunks_exact_mut(nx)
                            .zip(rows.chunks_exact_mut(nkx))
                        {
                            // The mean and Nyquist coefficients of a real row are real; drop the
                            // round-off the z-transforms left in their imaginary parts.
                            spec[0].im = 0.0;
                            if even {
                                spec[nkx - 1].im = 0.0;
                            }
                            c2r.process_with_scratch(spec, row, &mut s.real_fft)
                                .expect("buffer lengths match the plan");
                        }
                    });
                });
        }
    }
}

/// Columns written together by [`gather_columns`]: one bounds check and one write of four
/// neighbouring values per row instead of four strided writes.
const COPY_BLOCK: usize = 4;

/// `dst[r][c] = column(c)[r]` for `dst` of rows of `cols` values: a transpose whose columns
/// are taken from wherever `column` finds them (the kx slabs).
fn gather_columns<'a>(
    dst: &mut [Complex64],
    cols: usize,
    column: impl Fn(usize) -> &'a [Complex64],
) {
    let blocks = cols / COPY_BLOCK;
    for blk in 0..blocks {
        let c0 = blk * COPY_BLOCK;
        let (s0, s1, s2, s3) = (column(c0), column(c0 + 1), column(c0 + 2), column(c0 + 3));
        for ((((d, a), b), c), e) in dst.chunks_exact_mut(cols).zip(s0).zip(s1).zip(s2).zip(s3) {
            let d = &mut d[c0..c0 + COPY_BLOCK];
            (d[0], d[1], d[2], d[3]) = (*a, *b, *c, *e);
        }
    }
    for c in blocks * COPY_BLOCK..cols {
        for (d, s) in dst.chunks_exact_mut(cols).zip(column(c)) {
            d[c] = *s;
        }
    }
}

/// Runs `f` with this thread's preallocated scratch (or a fresh one on a foreign thread pool).
fn with_scratch(
    pool: &[Mutex<Scratch>],
    ny: usize,
    nz: usize,
    nkx: usize,
    f: impl FnOnce(&mut Scratch),
) {
    match rayon::current_thread_index().and_then(|i| pool.get(i)) {
        Some(slot) => f(&mut slot.lock().expect("scratch lock poisoned")),
        None => {
            // Outside the pool the solver was planned for: still correct, just allocates.
            let mut s = Scratch {
                real_fft: vec![Complex64::default(); pool_real_len(pool)],
                z_fft: vec![Complex64::default(); pool_z_len(pool)],
                thomas: vec![0.0; ny * nz],
                plane: vec![Complex64::default(); nz * nkx],
            };
            f(&mut s)
        }
    }
}

fn pool_real_len(pool: &[Mutex<Scratch>]) -> usize {
    pool.first()
        .map(|s| s.lock().expect("scratch lock poisoned").real_fft.len())
        .unwrap_or(0)
}

fn pool_z_len(pool: &[Mutex<Scratch>]) -> usize {
    pool.first()
        .map(|s| s.lock().expect("scratch lock poisoned").z_fft.len())
        .unwrap_or(0)
}

struct ThomasParams<'a> {
    a: f64,
    b: f64,
    h2inv: f64,
    ybc: YBoundary,
    lam_x: f64,
    lam_z: &'a [f64],
    norm: f64,
    /// Whether this slab holds the (0, 0) mode of a possibly singular operator.
    pin_mean: bool,
}

impl ThomasParams<'_> {
    /// `b/h²`, the off-diagonal.
    fn off(&self) -> f64 {
        self.b * self.h2inv
    }

    /// Diagonal correction of the boundary rows relative to the interior `−2b/h²`.
    fn edge(&self) -> f64 {
        match self.ybc {
            YBoundary::DirichletCell => -self.off(),
            YBoundary::Neumann => self.off(),
            YBoundary::DirichletFace => 0.0,
        }
    }

    /// The Neumann Poisson operator (a = 0) is singular in the mode (0, 0): solved apart.
    fn singular(&self) -> bool {
        self.pin_mean && self.a == 0.0 && self.ybc == YBoundary::Neumann
    }
}

/// The Thomas factors of one kx slab (layout of [`Factors`]); `cp` is `ny · nz` scratch.
fn thomas_factors(out: &mut [f64], cp: &mut [f64], ny: usize, nz: usize, p: &ThomasParams<'_>) {
    let off = p.off();
    let edge = p.edge();
    let diag_at = |j: usize, m: usize| -> f64 {
        let mut d = p.a + p.b * (p.lam_x + p.lam_z[m]) - 2.0 * off;
        if j == 0 {
            d += edge;
        }
        if j == ny - 1 {
            d += edge;
        }
        d
    };
    let m0 = usize::from(p.singular());
    out.fill(0.0);
    let (first, inv) = out.split_at_mut(2 * nz);
    let (s0, c0) = first.split_at_mut(nz);
    for m in m0..nz {
        let d = diag_at(0, m);
        c0[m] = off / d;
        s0[m] = p.norm / d;
        cp[m] = c0[m];
    }
    for j in 1..ny {
        let inv = &mut inv[(j - 1) * nz..j * nz];
        for m in m0..nz {
            let v = 1.0 / (diag_at(j, m) - off * cp[(j - 1) * nz + m]);
            inv[m] = v;
            cp[j * nz + m] = off * v;
        }
    }
}

/// Rows `j · stride .. j · stride + nz` of `data`: the right-hand side of one kx slab `[y][z]`
/// where it lies in the half spectra `[y][kx][z]`.
#[derive(Clone, Copy)]
struct Rows<'a> {
    data: &'a [Complex64],
    stride: usize,
}

impl Rows<'_> {
    fn row(&self, j: usize, nz: usize) -> &[Complex64] {
        &self.data[j * self.stride..j * self.stride + nz]
    }
}

/// Thomas algorithm along y for every kz of one slab `[y][z]` with its precomputed factors
/// `f` ([`Factors`]), vectorised across kz: the forward sweep reads the right-hand side `rhs`
/// where the first pass left it and writes the slab (the gather and the sweep in one pass);
/// `cp` is scratch for the singular mean mode.
fn thomas_slab(
    slab: &mut [Complex64],
    rhs: Rows<'_>,
    f: &[f64],
    cp: &mut [f64],
    ny: usize,
    nz: usize,
    p: &ThomasParams<'_>,
) {
    let off = p.off();
    let singular = p.singular();
    let m0 = usize::from(singular);
    if singular {
        for j in 0..ny {
            slab[j * nz] = rhs.row(j, nz)[0];
        }
        solve_mean_mode(slab, cp, ny, nz, off, p.edge(), p.norm);
    }
    let (first, inv) = f.split_at(2 * nz);
    let (s0, c0) = first.split_at(nz);
    // Forward sweep.
    {
        let (cur, src) = (&mut slab[..nz], rhs.row(0, nz));
        for m in m0..nz {
            cur[m] = src[m] * s0[m];
        }
    }
    for j in 1..ny {
        let (prev, cur) = slab.split_at_mut(j * nz);
        let prev = &prev[(j - 1) * nz..];
        let cur = &mut cur[..nz];
        let src = rhs.row(j, nz);
        let inv = &inv[(j - 1) * nz..j * nz];
        for m in m0..nz {
            cur[m] = (src[m] * p.norm - prev[m] * off) * inv[m];
        }
    }
    // Back substitution, with c_j = off · inv_j (c₀ stored).
    for j in (0..ny.saturating_sub(1)).rev() {
        let (cur, next) = slab.split_at_mut((j + 1) * nz);
        let cur = &mut cur[j * nz..];
        let next = &next[..nz];
        if j == 0 {
            for m in m0..nz {
                cur[m] -= c0[m] * next[m];
            }
        } else {
            let inv = &inv[(j - 1) * nz..j * nz];
            for m in m0..nz {
                cur[m] -= (off * inv[m]) * next[m];
            }
        }
    }
}

/// The (0, 0) mode of the Neumann Poisson operator, `off·(x_{j−1} − 2x_j + x_{j+1}) = r_j` with
/// mirrored ends, has the constants as its null space. Its first row is replaced by `x₀ = 0`
/// (the rows sum to zero, so for a compatible right-hand side the dropped row holds anyway) and
/// the mean is removed afterwards. Works on column `m = 0` of the slab and of `cp`.
fn solve_mean_mode(
    slab: &mut [Complex64],
    cp: &mut [f64],
    ny: usize,
    nz: usize,
    off: f64,
    edge: f64,
    norm: f64,
) {
    slab[0] = Complex64::default();
    cp[0] = 0.0;
    for j in 1..ny {
        let mut d = -2.0 * off;
        if j == ny - 1 {
            d += edge;
        }
        let inv = 1.0 / (d - off * cp[(j - 1) * nz]);
        cp[j * nz] = off * inv;
        slab[j * nz] = (slab[j * nz] * norm - slab[(j - 1) * nz] * off) * inv;
    }
    for j in (0..ny.saturating_sub(1)).rev() {
        let next = slab[(j + 1) * nz];
        slab[j * nz] -= cp[j * nz] * next;
    }
    let mean = (0..ny).map(|j| slab[j * nz]).sum::<Complex64>() / ny as f64;
    for j in 0..ny {
        slab[j * nz] -= mean;
    }
}

/// Applies `(a I + b ∇²_h)` to `x` (same layout and closures as the solver); for tests and for
/// residual checks.
pub fn apply_operator(
    dims: (usize, usize, usize),
    h: f64,
    op: Operator,
    x: &[f64],
    out: &mut [f64],
) {
    let (nx, ny, nz) = dims;
    let Operator { a, b, ybc } = op;
    let h2inv = 1.0 / (h * h);
    let at = |i: usize, j: usize, k: usize| x[(j * nz + k) * nx + i];
    for j in 0..ny {
        for k in 0..nz {
            for i in 0..nx {
                let c = at(i, j, k);
                let xm = at((i + nx - 1) % nx, j, k);
                let xp = at((i + 1) % nx, j, k);
                let zm = at(i, j, (k + nz - 1) % nz);
                let zp = at(i, j, (k + 1) % nz);
                let ghost = |inside: f64| match ybc {
                    YBoundary::DirichletCell => -inside,
                    YBoundary::Neumann => inside,
                    YBoundary::DirichletFace => 0.0,
                };
                let ym = if j == 0 { ghost(c) } else { at(i, j - 1, k) };
                let yp = if j == ny - 1 {
                    ghost(c)
                } else {
                    at(i, j + 1, k)
                };
                let lap = (xm + xp + ym + yp + zm + zp - 6.0 * c) * h2inv;
                out[(j * nz + k) * nx + i] = a * c + b * lap;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// The solve as it was before the copies were cut (commit fcf410c): the same transforms and
    /// Thomas factors, the slab gathered into its own buffer, the Thomas sweep in place, the
    /// inverse z-transform in the third pass, copies one value at a time. Serial.
    fn reference_solve(s: &mut SpectralSolver, data: &mut [f64], op: Operator) {
        let (nx, nz, nkx) = (s.nx, s.nz, s.nkx);
        let ny = data.len() / (nx * nz);
        let slot = s.factor_slot(op, ny);
        let plane_c = nz * nkx;
        let mut real_fft = vec![Complex64::default(); s.scratch_lens().0];
        let mut z_fft = vec![Complex64::default(); s.scratch_lens().1];
        let mut rows = vec![Complex64::default(); plane_c];
        let mut half = vec![Complex64::default(); ny * plane_c];
        let mut slab = vec![Complex64::default(); nkx * ny * nz];
        let mut cp = vec![0.0; ny * nz];
        for (plane, half) in data
            .chunks_exact_mut(nx * nz)
            .zip(half.chunks_exact_mut(plane_c))
        {
            for (row, out) in plane.chunks_exact_mut(nx).zip(rows.chunks_exact_mut(nkx)) {
                s.r2c.process_with_scratch(row, out, &mut real_fft).unwrap();
            }
            for kx in 0..nkx {
                for k in 0..nz {
                    half[kx * nz + k] = rows[k * nkx + kx];
                }
            }
            s.fz.process_with_scratch(half, &mut z_fft);
        }
        for (kx, slab) in slab.chunks_exact_mut(ny * nz).enumerate() {
            for j in 0..ny {
                for k in 0..nz {
                    slab[j * nz + k] = half[(j * nkx + kx) * nz + k];
                }
            }
            let p = ThomasParams {
                a: op.a,
                b: op.b,
                h2inv: s.h2inv,
                ybc: op.ybc,
                lam_x: s.lam_x[kx],
                lam_z: &s.lam_z,
                norm: 1.0 / (nx * nz) as f64,
                pin_mean: kx == 0,
            };
            let f = &s.factors[slot].data[kx * (ny + 1) * nz..(kx + 1) * (ny + 1) * nz];
            reference_thomas(slab, f, &mut cp, ny, nz, &p);
        }
        for (j, plane) in data.chunks_exact_mut(nx * nz).enumerate() {
            let half = &mut half[j * plane_c..(j + 1) * plane_c];
            for kx in 0..nkx {
                for k in 0..nz {
                    half[kx * nz + k] = slab[(kx * ny + j) * nz + k];
                }
            }
            s.iz.process_with_scratch(half, &mut z_fft);
            for kx in 0..nkx {
                for k in 0..nz {
                    rows[k * nkx + kx] = half[kx * nz + k];
                }
            }
            for (row, spec) in plane.chunks_exact_mut(nx).zip(rows.chunks_exact_mut(nkx)) {
                spec[0].im = 0.0;
                if nx % 2 == 0 {
                    spec[nkx - 1].im = 0.0;
                }
                s.c2r
                    .process_with_scratch(spec, row, &mut real_fft)
                    .unwrap();
            }
        }
    }

    /// The Thomas sweep of the reference, in place on a gathered slab.
    fn reference_thomas(
        slab: &mut [Complex64],
        f: &[f64],
        cp: &mut [f64],
        ny: usize,
        nz: usize,
        p: &ThomasParams<'_>,
    ) {
        let off = p.off();
        let m0 = usize::from(p.singular());
        if p.singular() {
            solve_mean_mode(slab, cp, ny, nz, off, p.edge(), p.norm);
        }
        let (first, inv) = f.split_at(2 * nz);
        let (s0, c0) = first.split_at(nz);
        for m in m0..nz {
            slab[m] *= s0[m];
        }
        for j in 1..ny {
            for m in m0..nz {
                slab[j * nz + m] = (slab[j * nz + m] * p.norm - slab[(j - 1) * nz + m] * off)
                    * inv[(j - 1) * nz + m];
            }
        }
        for j in (0..ny - 1).rev() {
            for m in m0..nz {
                let c = if j == 0 {
                    c0[m]
                } else {
                    off * inv[(j - 1) * nz + m]
                };
                let next = slab[(j + 1) * nz + m];
                slab[j * nz + m] -= c * next;
            }
        }
    }

    /// The solver gives bit for bit the numbers of the reference transcription above (the
    /// repository's rule: a faster solve must not change a result), for every wall closure and
    /// the singular Poisson operator, on odd and even sizes in each direction (kx counts that
    /// are and are not multiples of the copy block) and on 1, 2 and 3 threads.
    #[test]
    fn solves_bit_for_bit_like_the_reference_transcription() {
        let ops = [
            (YBoundary::DirichletCell, 1.0, -3e-3),
            (YBoundary::DirichletCell, 0.0, 1.0),
            (YBoundary::DirichletFace, 1.0, -3e-3),
            (YBoundary::Neumann, 1.0, -0.02),
            (YBoundary::Neumann, 0.0, 1.0),
        ];
        let dims = [
            (8, 8, 8),
            (7, 9, 5),
            (6, 5, 4),
            (12, 5, 9),
            (9, 6, 16),
            (16, 11, 6),
            (2, 4, 3),
        ];
        for (nx, ny, nz) in dims {
            let h = 1.0 / nx as f64;
            for (n, &(ybc, a, b)) in ops.iter().enumerate() {
                let op = Operator { a, b, ybc };
                let planes = if ybc == YBoundary::DirichletFace {
                    ny - 1
                } else {
                    ny
                };
                let rhs = noise(nx * planes * nz, n as u64 + 1, 1.0);
                let mut want = rhs.clone();
                reference_solve(&mut SpectralSolver::new(nx, ny, nz, h), &mut want, op);
                for threads in 1..=3 {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .expect("thread pool");
                    let got = pool.install(|| {
                        let mut solver = SpectralSolver::new(nx, ny, nz, h);
                        let mut x = rhs.clone();
                        solver.solve(&mut x, op);
                        // and again, on buffers a solve has used
                        x.copy_from_slice(&rhs);
                        solver.solve(&mut x, op);
                        x
                    });
                    for (i, (x, y)) in got.iter().zip(&want).enumerate() {
                        assert_eq!(
                            x.to_bits(),
                            y.to_bits(),
                            "{nx}x{ny}x{nz}, {op:?}, {threads} threads, value {i}"
                        );
                    }
                    // planes padded by `pad` values of noise (more than a row: 2·nx + 1),
                    // which the solve neither reads nor writes
                    let pad = 2 * nx + 1;
                    let stride = nx * nz + pad;
                    let mut x = noise(stride * planes, 99, 1.0);
                    let before = x.clone();
                    for (dst, src) in x.chunks_exact_mut(stride).zip(rhs.chunks_exact(nx * nz)) {
                        dst[..nx * nz].copy_from_slice(src);
                    }
                    pool.install(|| {
                        SpectralSolver::new(nx, ny, nz, h).solve_strided(&mut x, stride, op)
                    });
                    for (j, (p, b)) in x
                        .chunks_exact(stride)
                        .zip(before.chunks_exact(stride))
                        .enumerate()
                    {
                        let w = &want[j * nx * nz..(j + 1) * nx * nz];
                        assert!(
                            p[..nx * nz]
                                .iter()
                                .zip(w)
                                .all(|(x, y)| x.to_bits() == y.to_bits()),
                            "{nx}x{ny}x{nz}, {op:?}, {threads} threads, padded plane {j}"
                        );
                        assert_eq!(&p[nx * nz..], &b[nx * nz..], "the padding is untouched");
                    }
                }
            }
        }
    }

    /// The cached Thomas factors give bit for bit the solution of a fresh solver, whichever
    /// operators were used before (more than the slots hold, so some were replaced), for each
    /// wall closure and for the singular Poisson operator.
    #[test]
    fn cached_factors_solve_like_a_fresh_solver() {
        let (nx, ny, nz, h) = (8, 6, 5, 0.125);
        let ops = [
            Operator {
                a: 1.0,
                b: -0.01,
                ybc: YBoundary::DirichletCell,
            },
            Operator {
                a: 1.0,
                b: -0.01,
                ybc: YBoundary::DirichletFace,
            },
            Operator {
                a: 0.0,
                b: 1.0,
                ybc: YBoundary::Neumann,
            },
            Operator {
                a: 1.0,
                b: -0.02,
                ybc: YBoundary::DirichletCell,
            },
        ];
        let rhs = noise(nx * ny * nz, 3, 1.0);
        let mut cached = SpectralSolver::new(nx, ny, nz, h);
        for (n, &op) in ops.iter().chain(&ops).chain(ops.iter().rev()).enumerate() {
            // the face-centred component has one plane fewer
            let len = if op.ybc == YBoundary::DirichletFace {
                nx * (ny - 1) * nz
            } else {
                nx * ny * nz
            };
            let mut a = rhs[..len].to_vec();
            cached.solve(&mut a, op);
            let mut b = rhs[..len].to_vec();
            SpectralSolver::new(nx, ny, nz, h).solve(&mut b, op);
            for (x, y) in a.iter().zip(&b) {
                assert_eq!(x.to_bits(), y.to_bits(), "solve {n}: {op:?}");
            }
        }
    }
}
