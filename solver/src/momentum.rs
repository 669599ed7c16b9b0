//! Explicit momentum terms and the right-hand sides of the Crank–Nicolson Helmholtz problems
//! (solver.md §2.3 steps 1 and 3).
//!
//! `G = −∇·(u u) + (1 − η_r)/(Re De) ∇·C` on each component's own faces (advection in the
//! divergence form with the averages of Harlow & Welch; the polymer force from the cell-centred
//! `C = B − I` through 4-cell edge averages, solver.md §4.1), then
//! `rhs = uⁿ + Δt[−∇pⁿ⁻½ + (3Gⁿ − Gⁿ⁻¹)/2 + (η_r/2Re)∇²uⁿ]` plus the wall terms of both
//! Crank–Nicolson halves.

use rayon::prelude::*;

use crate::conformation::{Conf, XX, XY, XZ, YY, YZ, ZZ};
use crate::grid::{Grid, dec, inc};
use crate::params::WALL_SPEED;
use crate::rows::row;
use crate::simd;

/// Coefficients shared by the three components.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Coefficients {
    pub dt: f64,
    /// Viscosity of the explicit side: `η_r / (2 Re)` (Crank–Nicolson), 0 on start-up steps.
    pub nu_explicit: f64,
    /// `Δt ν` of the implicit side: `Δt η_r / (2 Re)`, or `Δt η_r / Re` on start-up steps.
    pub beta: f64,
    /// `(1 − η_r)/(Re De)`, 0 without polymer.
    pub polymer: f64,
    /// Weights of `Gⁿ` and `Gⁿ⁻¹` (3/2 and −1/2, or 1 and 0 on the first step).
    pub ab_new: f64,
    pub ab_old: f64,
}

/// Velocity fields of the step's start.
#[derive(Clone, Copy)]
pub(crate) struct Velocity<'a> {
    pub u: &'a [f64],
    pub v: &'a [f64],
    pub w: &'a [f64],
}

/// A component row of the conformation at `(j, k)`.
#[inline(always)]
fn crow<'a>(c: &Conf<'a>, n: usize, j: usize, k: usize) -> &'a [f64] {
    c.row(n, j, k)
}

/// The rows of `C_n` on the two sides of y-face `jf` at z-row `k`: cell rows `jf − 1` and
/// `jf` inside; at a wall face the wall row and the one next to it (`C₀`, `C₁`), whose edge
/// value is the extrapolation `(3C₀ − C₁)/2` (the kernels pick the formula by `NORTH`/`SOUTH`).
#[inline(always)]
fn ypair<'a>(c: &Conf<'a>, n: usize, jf: usize, k: usize) -> (&'a [f64], &'a [f64]) {
    let ny = c.grid.ny;
    if jf == 0 {
        (crow(c, n, 0, k), crow(c, n, 1, k))
    } else if jf == ny {
        (crow(c, n, ny - 1, k), crow(c, n, ny - 2, k))
    } else {
        (crow(c, n, jf - 1, k), crow(c, n, jf, k))
    }
}

/// `a[i] + a[im] + b[i] + b[im]` for the rows of an inner y-face, `3(C₀[i] + C₀[im]) −
/// (C₁[i] + C₁[im])` for a wall face: four times the edge average over the face.
#[inline(always)]
fn sum2<const INNER: bool>((a, b): (&[f64], &[f64]), i: usize, im: usize) -> f64 {
    if INNER {
        a[i] + a[im] + b[i] + b[im]
    } else {
        3.0 * (a[i] + a[im]) - (b[i] + b[im])
    }
}

/// `a[i] + b[i]` for an inner y-face, `3C₀[i] − C₁[i]` for a wall face.
#[inline(always)]
fn sum1<const INNER: bool>((a, b): (&[f64], &[f64]), i: usize) -> f64 {
    if INNER {
        a[i] + b[i]
    } else {
        3.0 * a[i] - b[i]
    }
}

/// Rebinds rows to their first `n` values, so that every index below `n` is known to be in
/// bounds. Absent rows (across a wall, or without polymer) hold a placeholder row that the
/// kernel never reads.
macro_rules! cut_rows {
    ($n:expr; $($a:ident),*) => {
        $(let $a = cut($a, $n);)*
    };
}

/// [`cut_rows`] for pairs of rows.
macro_rules! cut_pairs {
    ($n:expr; $($a:ident),*) => {
        $(let $a = cut2($a, $n);)*
    };
}

/// Cuts a row (or a pair of rows) to `n` values, so the kernels index without bounds checks.
#[inline(always)]
fn cut(a: &[f64], n: usize) -> &[f64] {
    &a[..n]
}

#[inline(always)]
fn cut2<'a>((a, b): (&'a [f64], &'a [f64]), n: usize) -> (&'a [f64], &'a [f64]) {
    (&a[..n], &b[..n])
}

/// Runs `cell(i, im, ip)` over a periodic row of `n` cells: the two ends with the wrapped
/// neighbours, the interior as a plain loop the compiler can vectorise.
macro_rules! periodic_row {
    ($n:expr, $cell:ident) => {{
        let n = $n;
        if n < 3 {
            for i in 0..n {
                $cell!(i, (i + n - 1) % n, (i + 1) % n);
            }
        } else {
            $cell!(0, n - 1, 1);
            for i in 1..n - 1 {
                $cell!(i, i - 1, i + 1);
            }
            $cell!(n - 1, n - 2, 0);
        }
    }};
}

/// Calls `$f::<POLY, NORTH, SOUTH>(args)` with the booleans known at compile time.
macro_rules! dispatch {
    ($f:ident, $poly:expr, $north:expr, $south:expr, ($($arg:expr),*)) => {
        match ($poly, $north, $south) {
            (true, true, true) => $f::<true, true, true>($($arg),*),
            (true, true, false) => $f::<true, true, false>($($arg),*),
            (true, false, true) => $f::<true, false, true>($($arg),*),
            (true, false, false) => $f::<true, false, false>($($arg),*),
            (false, true, true) => $f::<false, true, true>($($arg),*),
            (false, true, false) => $f::<false, true, false>($($arg),*),
            (false, false, true) => $f::<false, false, true>($($arg),*),
            (false, false, false) => $f::<false, false, false>($($arg),*),
        }
    };
}

/// Rows of one x-row of the u-kernel, cut to `nx` (absent ones empty).
struct URows<'a> {
    uc: &'a [f64],
    u_up: &'a [f64],
    u_dn: &'a [f64],
    u_zp: &'a [f64],
    u_zm: &'a [f64],
    vt: &'a [f64],
    vb: &'a [f64],
    wt: &'a [f64],
    wb: &'a [f64],
    pc: &'a [f64],
    gp: &'a [f64],
    xx: &'a [f64],
    top: (&'a [f64], &'a [f64]),
    bot: (&'a [f64], &'a [f64]),
    xz_m: &'a [f64],
    xz_p: &'a [f64],
}

/// One x-row of [`rhs_u`]: `POLY` with the polymer force, `NORTH`/`SOUTH` whether a cell row
/// lies above/below (otherwise the wall ghost `u = 2U_w − u₀` and the extrapolated edge).
#[inline(never)]
fn rhs_u_row<const POLY: bool, const NORTH: bool, const SOUTH: bool>(
    g: &mut [f64],
    rhs: &mut [f64],
    r: &URows<'_>,
    k: &Coefficients,
    wall: f64,
    ih: f64,
) {
    simd::vectorized(
        #[inline(always)]
        || rhs_u_body::<POLY, NORTH, SOUTH>(g, rhs, r, k, wall, ih),
    );
}

/// The loop of [`rhs_u_row`], inlined into each instruction set's copy.
#[inline(always)]
fn rhs_u_body<const POLY: bool, const NORTH: bool, const SOUTH: bool>(
    g: &mut [f64],
    rhs: &mut [f64],
    r: &URows<'_>,
    k: &Coefficients,
    wall: f64,
    ih: f64,
) {
    let nx = g.len();
    let rhs = &mut rhs[..nx];
    let ih2 = ih * ih;
    let (ub, ut) = (-WALL_SPEED, WALL_SPEED);
    let URows {
        uc,
        u_up,
        u_dn,
        u_zp,
        u_zm,
        vt,
        vb,
        wt,
        wb,
        pc,
        gp,
        xx,
        top,
        bot,
        xz_m,
        xz_p,
    } = *r;
    cut_rows!(nx; uc, u_up, u_dn, u_zp, u_zm, vt, vb, wt, wb, pc, gp, xx, xz_m, xz_p);
    cut_pairs!(nx; top, bot);
    macro_rules! cell {
        ($i:expr, $im:expr, $ip:expr) => {{
            let (i, im, ip) = ($i, $im, $ip);
            let c = uc[i];
            let uyp = if NORTH { u_up[i] } else { 2.0 * ut - c };
            let uym = if SOUTH { u_dn[i] } else { 2.0 * ub - c };
            let ue = 0.5 * (c + uc[ip]);
            let uw = 0.5 * (uc[im] + c);
            let adv = ue * ue - uw * uw + 0.25 * (vt[im] + vt[i]) * (c + uyp)
                - 0.25 * (vb[im] + vb[i]) * (uym + c)
                + 0.25 * (wt[im] + wt[i]) * (c + u_zp[i])
                - 0.25 * (wb[im] + wb[i]) * (u_zm[i] + c);
            let mut gi = -adv * ih;
            if POLY {
                let div = xx[i] - xx[im]
                    + 0.25 * (sum2::<NORTH>(top, i, im) - sum2::<SOUTH>(bot, i, im))
                    + 0.25 * (xz_p[i] + xz_p[im] - xz_m[i] - xz_m[im]);
                gi += k.polymer * div * ih;
            }
            let lap = (uc[im] + uc[ip] + uym + uyp + u_zm[i] + u_zp[i] - 6.0 * c) * ih2;
            let dpdx = (pc[i] - pc[im]) * ih;
            g[i] = gi;
            rhs[i] =
                c + k.dt * (-dpdx + k.ab_new * gi + k.ab_old * gp[i] + k.nu_explicit * lap) + wall;
        }};
    }
    periodic_row!(nx, cell);
}

/// Computes `Gⁿ` of the u-component into `g` and the Helmholtz right-hand side into `rhs`.
pub(crate) fn rhs_u(
    grid: &Grid,
    k: Coefficients,
    vel: Velocity<'_>,
    p: &[f64],
    conf: Option<Conf<'_>>,
    g_prev: &[f64],
    g: &mut [f64],
    rhs: &mut [f64],
) {
    let Grid { nx, ny, nz, h, .. } = *grid;
    let (u, v, w) = (vel.u, vel.v, vel.w);
    let ih = 1.0 / h;
    let ih2 = ih * ih;
    let (ub, ut) = (-WALL_SPEED, WALL_SPEED);
    let plane = grid.stride();
    g.par_chunks_mut(plane)
        .zip(rhs.par_chunks_mut(plane))
        .enumerate()
        .for_each(|(j, (g, rhs))| {
            let wall = if j == 0 { k.beta * 2.0 * ub * ih2 } else { 0.0 }
                + if j + 1 == ny {
                    k.beta * 2.0 * ut * ih2
                } else {
                    0.0
                };
            let (north, south) = (j + 1 < ny, j > 0);
            for kk in 0..nz {
                let km = dec(kk, nz);
                let kp = inc(kk, nz);
                let ph = row(u, nx, plane, j, kk);
                let mut r = URows {
                    uc: row(u, nx, plane, j, kk),
                    u_up: if north {
                        row(u, nx, plane, j + 1, kk)
                    } else {
                        ph
                    },
                    u_dn: if south {
                        row(u, nx, plane, j - 1, kk)
                    } else {
                        ph
                    },
                    u_zp: row(u, nx, plane, j, kp),
                    u_zm: row(u, nx, plane, j, km),
                    vt: row(v, nx, plane, j + 1, kk),
                    vb: row(v, nx, plane, j, kk),
                    wt: row(w, nx, plane, j, kp),
                    wb: row(w, nx, plane, j, kk),
                    pc: row(p, nx, plane, j, kk),
                    gp: row(g_prev, nx, plane, j, kk),
                    xx: ph,
                    top: (ph, ph),
                    bot: (ph, ph),
                    xz_m: ph,
                    xz_p: ph,
                };
                if let Some(c) = &conf {
                    r.xx = crow(c, XX, j, kk);
                    r.top = cut2(ypair(c, XY, j + 1, kk), nx);
                    r.bot = cut2(ypair(c, XY, j, kk), nx);
                    r.xz_m = crow(c, XZ, j, km);
                    r.xz_p = crow(c, XZ, j, kp);
                }
                let g = &mut g[kk * nx..(kk + 1) * nx];
                let rhs = &mut rhs[kk * nx..(kk + 1) * nx];
                dispatch!(
                    rhs_u_row,
                    conf.is_some(),
                    north,
                    south,
                    (g, rhs, &r, &k, wall, ih)
                );
            }
        });
}

/// Rows of one x-row of the v-kernel, cut to `nx` (absent ones empty).
struct VRows<'a> {
    vc: &'a [f64],
    v_yp: &'a [f64],
    v_ym: &'a [f64],
    v_zp: &'a [f64],
    v_zm: &'a [f64],
    u_lo: &'a [f64],
    u_hi: &'a [f64],
    wt_lo: &'a [f64],
    wt_hi: &'a [f64],
    wb_lo: &'a [f64],
    wb_hi: &'a [f64],
    p_hi: &'a [f64],
    p_lo: &'a [f64],
    gp: &'a [f64],
    xy: (&'a [f64], &'a [f64]),
    yy: (&'a [f64], &'a [f64]),
    yz_m: (&'a [f64], &'a [f64]),
    yz_p: (&'a [f64], &'a [f64]),
}

/// One x-row of [`rhs_v`] on an interior face plane (`NORTH`/`SOUTH` are always true there:
/// the y-faces of a v-row are never wall faces).
#[inline(never)]
fn rhs_v_row<const POLY: bool, const NORTH: bool, const SOUTH: bool>(
    g: &mut [f64],
    rhs: &mut [f64],
    r: &VRows<'_>,
    k: &Coefficients,
    ih: f64,
) {
    simd::vectorized(
        #[inline(always)]
        || rhs_v_body::<POLY, NORTH, SOUTH>(g, rhs, r, k, ih),
    );
}

/// The loop of [`rhs_v_row`], inlined into each instruction set's copy.
#[inline(always)]
fn rhs_v_body<const POLY: bool, const NORTH: bool, const SOUTH: bool>(
    g: &mut [f64],
    rhs: &mut [f64],
    r: &VRows<'_>,
    k: &Coefficients,
    ih: f64,
) {
    let nx = g.len();
    let rhs = &mut rhs[..nx];
    let ih2 = ih * ih;
    let VRows {
        vc,
        v_yp,
        v_ym,
        v_zp,
        v_zm,
        u_lo,
        u_hi,
        wt_lo,
        wt_hi,
        wb_lo,
        wb_hi,
        p_hi,
        p_lo,
        gp,
        xy: (xy_lo, xy_hi),
        yy: (yy_lo, yy_hi),
        yz_m,
        yz_p,
    } = *r;
    cut_rows!(nx; vc, v_yp, v_ym, v_zp, v_zm, u_lo, u_hi, wt_lo, wt_hi, wb_lo, wb_hi, p_hi, p_lo, gp);
    cut_rows!(nx; xy_lo, xy_hi, yy_lo, yy_hi);
    cut_pairs!(nx; yz_m, yz_p);
    macro_rules! cell {
        ($i:expr, $im:expr, $ip:expr) => {{
            let (i, im, ip) = ($i, $im, $ip);
            let c = vc[i];
            let ur = 0.5 * (u_lo[ip] + u_hi[ip]);
            let ul = 0.5 * (u_lo[i] + u_hi[i]);
            let vt = 0.5 * (c + v_yp[i]);
            let vb = 0.5 * (v_ym[i] + c);
            let adv = ur * 0.5 * (c + vc[ip]) - ul * 0.5 * (vc[im] + c) + vt * vt - vb * vb
                + 0.25 * (wt_lo[i] + wt_hi[i]) * (c + v_zp[i])
                - 0.25 * (wb_lo[i] + wb_hi[i]) * (v_zm[i] + c);
            let mut gi = -adv * ih;
            if POLY {
                // edge averages of C_xy on x-faces ip and i, of C_yz on z-faces kp and k: the
                // shared cells cancel
                let exy = 0.25 * (xy_lo[ip] + xy_hi[ip] - xy_lo[im] - xy_hi[im]);
                let eyz = 0.25 * (sum1::<true>(yz_p, i) - sum1::<true>(yz_m, i));
                let div = exy + yy_hi[i] - yy_lo[i] + eyz;
                gi += k.polymer * div * ih;
            }
            let lap = (vc[im] + vc[ip] + v_ym[i] + v_yp[i] + v_zm[i] + v_zp[i] - 6.0 * c) * ih2;
            let dpdy = (p_hi[i] - p_lo[i]) * ih;
            g[i] = gi;
            rhs[i] = c + k.dt * (-dpdy + k.ab_new * gi + k.ab_old * gp[i] + k.nu_explicit * lap);
        }};
    }
    periodic_row!(nx, cell);
}

/// Computes `Gⁿ` and the right-hand side of the v-component on the interior faces
/// `j = 1..ny`; the wall planes of `g` and `rhs` are set to 0.
pub(crate) fn rhs_v(
    grid: &Grid,
    k: Coefficients,
    vel: Velocity<'_>,
    p: &[f64],
    conf: Option<Conf<'_>>,
    g_prev: &[f64],
    g: &mut [f64],
    rhs: &mut [f64],
) {
    let Grid { nx, ny, nz, h, .. } = *grid;
    let (u, v, w) = (vel.u, vel.v, vel.w);
    let ih = 1.0 / h;
    let plane = grid.stride();
    g.par_chunks_mut(plane)
        .zip(rhs.par_chunks_mut(plane))
        .enumerate()
        .for_each(|(j, (g, rhs))| {
            if j == 0 || j == ny {
                g.fill(0.0);
                rhs.fill(0.0);
                return;
            }
            for kk in 0..nz {
                let km = dec(kk, nz);
                let kp = inc(kk, nz);
                let ph = row(v, nx, plane, j, kk);
                let mut r = VRows {
                    vc: row(v, nx, plane, j, kk),
                    v_yp: row(v, nx, plane, j + 1, kk),
                    v_ym: row(v, nx, plane, j - 1, kk),
                    v_zp: row(v, nx, plane, j, kp),
                    v_zm: row(v, nx, plane, j, km),
                    u_lo: row(u, nx, plane, j - 1, kk),
                    u_hi: row(u, nx, plane, j, kk),
                    wt_lo: row(w, nx, plane, j - 1, kp),
                    wt_hi: row(w, nx, plane, j, kp),
                    wb_lo: row(w, nx, plane, j - 1, kk),
                    wb_hi: row(w, nx, plane, j, kk),
                    p_hi: row(p, nx, plane, j, kk),
                    p_lo: row(p, nx, plane, j - 1, kk),
                    gp: row(g_prev, nx, plane, j, kk),
                    xy: (ph, ph),
                    yy: (ph, ph),
                    yz_m: (ph, ph),
                    yz_p: (ph, ph),
                };
                if let Some(c) = &conf {
                    r.xy = cut2((crow(c, XY, j - 1, kk), crow(c, XY, j, kk)), nx);
                    r.yy = cut2((crow(c, YY, j - 1, kk), crow(c, YY, j, kk)), nx);
                    r.yz_m = cut2(ypair(c, YZ, j, km), nx);
                    r.yz_p = cut2(ypair(c, YZ, j, kp), nx);
                }
                let g = &mut g[kk * nx..(kk + 1) * nx];
                let rhs = &mut rhs[kk * nx..(kk + 1) * nx];
                if conf.is_some() {
                    rhs_v_row::<true, true, true>(g, rhs, &r, &k, ih);
                } else {
                    rhs_v_row::<false, true, true>(g, rhs, &r, &k, ih);
                }
            }
        });
}

/// Rows of one x-row of the w-kernel, cut to `nx` (absent ones empty).
struct WRows<'a> {
    wc: &'a [f64],
    w_up: &'a [f64],
    w_dn: &'a [f64],
    w_zp: &'a [f64],
    w_zm: &'a [f64],
    u_lo: &'a [f64],
    u_hi: &'a [f64],
    vt_lo: &'a [f64],
    vt_hi: &'a [f64],
    vb_lo: &'a [f64],
    vb_hi: &'a [f64],
    p_hi: &'a [f64],
    p_lo: &'a [f64],
    gp: &'a [f64],
    xz: (&'a [f64], &'a [f64]),
    yt_m: (&'a [f64], &'a [f64]),
    yt_0: (&'a [f64], &'a [f64]),
    yb_m: (&'a [f64], &'a [f64]),
    yb_0: (&'a [f64], &'a [f64]),
    zz: (&'a [f64], &'a [f64]),
}

/// One x-row of [`rhs_w`]: `POLY` with the polymer force, `NORTH`/`SOUTH` whether a cell row
/// lies above/below (otherwise the wall ghost `w = −w₀` and the extrapolated edge).
#[inline(never)]
fn rhs_w_row<const POLY: bool, const NORTH: bool, const SOUTH: bool>(
    g: &mut [f64],
    rhs: &mut [f64],
    r: &WRows<'_>,
    k: &Coefficients,
    ih: f64,
) {
    simd::vectorized(
        #[inline(always)]
        || rhs_w_body::<POLY, NORTH, SOUTH>(g, rhs, r, k, ih),
    );
}

/// The loop of [`rhs_w_row`], inlined into each instruction set's copy.
#[inline(always)]
fn rhs_w_body<const POLY: bool, const NORTH: bool, const SOUTH: bool>(
    g: &mut [f64],
    rhs: &mut [f64],
    r: &WRows<'_>,
    k: &Coefficients,
    ih: f64,
) {
    let nx = g.len();
    let rhs = &mut rhs[..nx];
    let ih2 = ih * ih;
    let WRows {
        wc,
        w_up,
        w_dn,
        w_zp,
        w_zm,
        u_lo,
        u_hi,
        vt_lo,
        vt_hi,
        vb_lo,
        vb_hi,
        p_hi,
        p_lo,
        gp,
        xz: (xz_lo, xz_hi),
        yt_m,
        yt_0,
        yb_m,
        yb_0,
        zz: (zz_lo, zz_hi),
    } = *r;
    cut_rows!(nx; wc, w_up, w_dn, w_zp, w_zm, u_lo, u_hi, vt_lo, vt_hi, vb_lo, vb_hi, p_hi, p_lo, gp);
    cut_rows!(nx; xz_lo, xz_hi, zz_lo, zz_hi);
    cut_pairs!(nx; yt_m, yt_0, yb_m, yb_0);
    macro_rules! cell {
        ($i:expr, $im:expr, $ip:expr) => {{
            let (i, im, ip) = ($i, $im, $ip);
            let c = wc[i];
            let wyp = if NORTH { w_up[i] } else { -c };
            let wym = if SOUTH { w_dn[i] } else { -c };
            let ur = 0.5 * (u_lo[ip] + u_hi[ip]);
            let ul = 0.5 * (u_lo[i] + u_hi[i]);
            let wt = 0.5 * (c + w_zp[i]);
            let wb = 0.5 * (w_zm[i] + c);
            let adv = ur * 0.5 * (c + wc[ip]) - ul * 0.5 * (wc[im] + c)
                + 0.25 * (vt_lo[i] + vt_hi[i]) * (c + wyp)
                - 0.25 * (vb_lo[i] + vb_hi[i]) * (wym + c)
                + wt * wt
                - wb * wb;
            let mut gi = -adv * ih;
            if POLY {
                let exz = 0.25 * (xz_lo[ip] + xz_hi[ip] - xz_lo[im] - xz_hi[im]);
                let eyz = 0.25
                    * (sum1::<NORTH>(yt_m, i) + sum1::<NORTH>(yt_0, i)
                        - sum1::<SOUTH>(yb_m, i)
                        - sum1::<SOUTH>(yb_0, i));
                let div = exz + eyz + zz_hi[i] - zz_lo[i];
                gi += k.polymer * div * ih;
            }
            let lap = (wc[im] + wc[ip] + wym + wyp + w_zm[i] + w_zp[i] - 6.0 * c) * ih2;
            let dpdz = (p_hi[i] - p_lo[i]) * ih;
            g[i] = gi;
            rhs[i] = c + k.dt * (-dpdz + k.ab_new * gi + k.ab_old * gp[i] + k.nu_explicit * lap);
        }};
    }
    periodic_row!(nx, cell);
}

/// Computes `Gⁿ` and the right-hand side of the w-component.
pub(crate) fn rhs_w(
    grid: &Grid,
    k: Coefficients,
    vel: Velocity<'_>,
    p: &[f64],
    conf: Option<Conf<'_>>,
    g_prev: &[f64],
    g: &mut [f64],
    rhs: &mut [f64],
) {
    let Grid { nx, ny, nz, h, .. } = *grid;
    let (u, v, w) = (vel.u, vel.v, vel.w);
    let ih = 1.0 / h;
    let plane = grid.stride();
    g.par_chunks_mut(plane)
        .zip(rhs.par_chunks_mut(plane))
        .enumerate()
        .for_each(|(j, (g, rhs))| {
            let (north, south) = (j + 1 < ny, j > 0);
            for kk in 0..nz {
                let km = dec(kk, nz);
                let kp = inc(kk, nz);
                let ph = row(w, nx, plane, j, kk);
                let mut r = WRows {
                    wc: row(w, nx, plane, j, kk),
                    w_up: if north {
                        row(w, nx, plane, j + 1, kk)
                    } else {
                        ph
                    },
                    w_dn: if south {
                        row(w, nx, plane, j - 1, kk)
                    } else {
                        ph
                    },
                    w_zp: row(w, nx, plane, j, kp),
                    w_zm: row(w, nx, plane, j, km),
                    u_lo: row(u, nx, plane, j, km),
                    u_hi: row(u, nx, plane, j, kk),
                    vt_lo: row(v, nx, plane, j + 1, km),
                    vt_hi: row(v, nx, plane, j + 1, kk),
                    vb_lo: row(v, nx, plane, j, km),
                    vb_hi: row(v, nx, plane, j, kk),
                    p_hi: row(p, nx, plane, j, kk),
                    p_lo: row(p, nx, plane, j, km),
                    gp: row(g_prev, nx, plane, j, kk),
                    xz: (ph, ph),
                    yt_m: (ph, ph),
                    yt_0: (ph, ph),
                    yb_m: (ph, ph),
                    yb_0: (ph, ph),
                    zz: (ph, ph),
                };
                if let Some(c) = &conf {
                    r.xz = cut2((crow(c, XZ, j, km), crow(c, XZ, j, kk)), nx);
                    r.yt_m = cut2(ypair(c, YZ, j + 1, km), nx);
                    r.yt_0 = cut2(ypair(c, YZ, j + 1, kk), nx);
                    r.yb_m = cut2(ypair(c, YZ, j, km), nx);
                    r.yb_0 = cut2(ypair(c, YZ, j, kk), nx);
                    r.zz = cut2((crow(c, ZZ, j, km), crow(c, ZZ, j, kk)), nx);
                }
                let g = &mut g[kk * nx..(kk + 1) * nx];
                let rhs = &mut rhs[kk * nx..(kk + 1) * nx];
                dispatch!(
                    rhs_w_row,
                    conf.is_some(),
                    north,
                    south,
                    (g, rhs, &r, &k, ih)
                );
            }
        });
}

#[cfg(test)]
mod tests {
    //! The row-wise kernels against the plain per-cell transcription of the same formulas, on
    //! random three-dimensional fields.
    use super::*;
    use crate::conformation::ConfLayout;
    use crate::testing::noise;

    /// Computes `Gⁿ` of the u-component into `g` and the Helmholtz right-hand side into `rhs`.
    fn rhs_u_reference(
        grid: &Grid,
        k: Coefficients,
        vel: Velocity<'_>,
        p: &[f64],
        conf: Option<Conf<'_>>,
        g_prev: &[f64],
        g: &mut [f64],
        rhs: &mut [f64],
    ) {
        let Grid { nx, ny, nz, h, .. } = *grid;
        let (u, v, w) = (vel.u, vel.v, vel.w);
        let ih = 1.0 / h;
        let ih2 = ih * ih;
        let (ub, ut) = (-WALL_SPEED, WALL_SPEED);
        let beta = k.beta;
        let plane = grid.stride();
        g.chunks_mut(plane)
            .zip(rhs.chunks_mut(plane))
            .enumerate()
            .for_each(|(j, (g, rhs))| {
                let at = |a: &[f64], i: usize, j: usize, kk: usize| a[grid.idx(i, j, kk)];
                for kk in 0..nz {
                    let km = dec(kk, nz);
                    let kp = inc(kk, nz);
                    for i in 0..nx {
                        let im = dec(i, nx);
                        let ip = inc(i, nx);
                        let uc = at(u, i, j, kk);
                        // advection
                        let ue = 0.5 * (uc + at(u, ip, j, kk));
                        let uw = 0.5 * (at(u, im, j, kk) + uc);
                        let mut adv = ue * ue - uw * uw;
                        let vt = 0.5 * (at(v, im, j + 1, kk) + at(v, i, j + 1, kk));
                        let vb = 0.5 * (at(v, im, j, kk) + at(v, i, j, kk));
                        let uyp = if j + 1 < ny {
                            at(u, i, j + 1, kk)
                        } else {
                            2.0 * ut - uc
                        };
                        let uym = if j > 0 {
                            at(u, i, j - 1, kk)
                        } else {
                            2.0 * ub - uc
                        };
                        adv += vt * 0.5 * (uc + uyp) - vb * 0.5 * (uym + uc);
                        let wt = 0.5 * (at(w, im, j, kp) + at(w, i, j, kp));
                        let wb = 0.5 * (at(w, im, j, kk) + at(w, i, j, kk));
                        let uzp = at(u, i, j, kp);
                        let uzm = at(u, i, j, km);
                        adv += wt * 0.5 * (uc + uzp) - wb * 0.5 * (uzm + uc);
                        let mut gi = -adv * ih;
                        if let Some(c) = conf {
                            let div = c.get(XX, i, j, kk) - c.get(XX, im, j, kk)
                                + c.edge_xy(i, j + 1, kk)
                                - c.edge_xy(i, j, kk)
                                + c.edge_xz(i, j, kp)
                                - c.edge_xz(i, j, kk);
                            gi += k.polymer * div * ih;
                        }
                        let lap = (at(u, im, j, kk) + at(u, ip, j, kk) + uym + uyp + uzm + uzp
                            - 6.0 * uc)
                            * ih2;
                        let dpdx = (at(p, i, j, kk) - at(p, im, j, kk)) * ih;
                        let gpv = g_prev[grid.idx(i, j, kk)];
                        let mut r = uc
                            + k.dt * (-dpdx + k.ab_new * gi + k.ab_old * gpv + k.nu_explicit * lap);
                        if j == 0 {
                            r += beta * 2.0 * ub * ih2;
                        }
                        if j + 1 == ny {
                            r += beta * 2.0 * ut * ih2;
                        }
                        g[kk * nx + i] = gi;
                        rhs[kk * nx + i] = r;
                    }
                }
            });
    }

    /// Computes `Gⁿ` and the right-hand side of the v-component on the interior faces
    /// `j = 1..ny`; the wall planes of `g` and `rhs` are set to 0.
    fn rhs_v_reference(
        grid: &Grid,
        k: Coefficients,
        vel: Velocity<'_>,
        p: &[f64],
        conf: Option<Conf<'_>>,
        g_prev: &[f64],
        g: &mut [f64],
        rhs: &mut [f64],
    ) {
        let Grid { nx, ny, nz, h, .. } = *grid;
        let (u, v, w) = (vel.u, vel.v, vel.w);
        let ih = 1.0 / h;
        let ih2 = ih * ih;
        let plane = grid.stride();
        g.chunks_mut(plane)
            .zip(rhs.chunks_mut(plane))
            .enumerate()
            .for_each(|(j, (g, rhs))| {
                if j == 0 || j == ny {
                    g.fill(0.0);
                    rhs.fill(0.0);
                    return;
                }
                let at = |a: &[f64], i: usize, j: usize, kk: usize| a[grid.idx(i, j, kk)];
                for kk in 0..nz {
                    let km = dec(kk, nz);
                    let kp = inc(kk, nz);
                    for i in 0..nx {
                        let im = dec(i, nx);
                        let ip = inc(i, nx);
                        let vc = at(v, i, j, kk);
                        let vxp = at(v, ip, j, kk);
                        let vxm = at(v, im, j, kk);
                        let ur = 0.5 * (at(u, ip, j - 1, kk) + at(u, ip, j, kk));
                        let ul = 0.5 * (at(u, i, j - 1, kk) + at(u, i, j, kk));
                        let mut adv = ur * 0.5 * (vc + vxp) - ul * 0.5 * (vxm + vc);
                        let vyp = at(v, i, j + 1, kk);
                        let vym = at(v, i, j - 1, kk);
                        let vt = 0.5 * (vc + vyp);
                        let vb = 0.5 * (vym + vc);
                        adv += vt * vt - vb * vb;
                        let vzp = at(v, i, j, kp);
                        let vzm = at(v, i, j, km);
                        let wt = 0.5 * (at(w, i, j - 1, kp) + at(w, i, j, kp));
                        let wb = 0.5 * (at(w, i, j - 1, kk) + at(w, i, j, kk));
                        adv += wt * 0.5 * (vc + vzp) - wb * 0.5 * (vzm + vc);
                        let mut gi = -adv * ih;
                        if let Some(c) = conf {
                            let div = c.edge_xy(ip, j, kk) - c.edge_xy(i, j, kk)
                                + c.get(YY, i, j, kk)
                                - c.get(YY, i, j - 1, kk)
                                + c.edge_yz(i, j, kp)
                                - c.edge_yz(i, j, kk);
                            gi += k.polymer * div * ih;
                        }
                        let lap = (vxm + vxp + vym + vyp + vzm + vzp - 6.0 * vc) * ih2;
                        let dpdy = (at(p, i, j, kk) - at(p, i, j - 1, kk)) * ih;
                        let gpv = g_prev[grid.idx(i, j, kk)];
                        g[kk * nx + i] = gi;
                        rhs[kk * nx + i] = vc
                            + k.dt * (-dpdy + k.ab_new * gi + k.ab_old * gpv + k.nu_explicit * lap);
                    }
                }
            });
    }

    /// Computes `Gⁿ` and the right-hand side of the w-component.
    fn rhs_w_reference(
        grid: &Grid,
        k: Coefficients,
        vel: Velocity<'_>,
        p: &[f64],
        conf: Option<Conf<'_>>,
        g_prev: &[f64],
        g: &mut [f64],
        rhs: &mut [f64],
    ) {
        let Grid { nx, ny, nz, h, .. } = *grid;
        let (u, v, w) = (vel.u, vel.v, vel.w);
        let ih = 1.0 / h;
        let ih2 = ih * ih;
        let plane = grid.stride();
        g.chunks_mut(plane)
            .zip(rhs.chunks_mut(plane))
            .enumerate()
            .for_each(|(j, (g, rhs))| {
                let at = |a: &[f64], i: usize, j: usize, kk: usize| a[grid.idx(i, j, kk)];
                for kk in 0..nz {
                    let km = dec(kk, nz);
                    let kp = inc(kk, nz);
                    for i in 0..nx {
                        let im = dec(i, nx);
                        let ip = inc(i, nx);
                        let wc = at(w, i, j, kk);
                        let wxp = at(w, ip, j, kk);
                        let wxm = at(w, im, j, kk);
                        let ur = 0.5 * (at(u, ip, j, km) + at(u, ip, j, kk));
                        let ul = 0.5 * (at(u, i, j, km) + at(u, i, j, kk));
                        let mut adv = ur * 0.5 * (wc + wxp) - ul * 0.5 * (wxm + wc);
                        let vt = 0.5 * (at(v, i, j + 1, km) + at(v, i, j + 1, kk));
                        let vb = 0.5 * (at(v, i, j, km) + at(v, i, j, kk));
                        let wyp = if j + 1 < ny { at(w, i, j + 1, kk) } else { -wc };
                        let wym = if j > 0 { at(w, i, j - 1, kk) } else { -wc };
                        adv += vt * 0.5 * (wc + wyp) - vb * 0.5 * (wym + wc);
                        let wzp = at(w, i, j, kp);
                        let wzm = at(w, i, j, km);
                        let wt = 0.5 * (wc + wzp);
                        let wb = 0.5 * (wzm + wc);
                        adv += wt * wt - wb * wb;
                        let mut gi = -adv * ih;
                        if let Some(c) = conf {
                            let div = c.edge_xz(ip, j, kk) - c.edge_xz(i, j, kk)
                                + c.edge_yz(i, j + 1, kk)
                                - c.edge_yz(i, j, kk)
                                + c.get(ZZ, i, j, kk)
                                - c.get(ZZ, i, j, km);
                            gi += k.polymer * div * ih;
                        }
                        let lap = (wxm + wxp + wym + wyp + wzm + wzp - 6.0 * wc) * ih2;
                        let dpdz = (at(p, i, j, kk) - at(p, i, j, km)) * ih;
                        let gpv = g_prev[grid.idx(i, j, kk)];
                        g[kk * nx + i] = gi;
                        rhs[kk * nx + i] = wc
                            + k.dt * (-dpdz + k.ab_new * gi + k.ab_old * gpv + k.nu_explicit * lap);
                    }
                }
            });
    }

    #[test]
    fn row_kernels_equal_the_per_cell_formulas() {
        // (32, 5, 16): the conformation in a padded layout
        // pad 5: padded planes (noise in the inputs' padding, which nothing reads)
        for ((nx, ny, nz), pad) in [(7, 6, 5), (3, 4, 2), (16, 8, 9), (32, 5, 16)]
            .into_iter()
            .flat_map(|dims| [(dims, 0), (dims, 5)])
        {
            let grid = Grid::new(nx, ny, nz, 0.1).with_plane_pad(pad);
            let n = grid.cell_len();
            let nv = grid.v_len();
            let plane = grid.stride();
            let (u, w, p) = (noise(n, 1, 1.0), noise(n, 3, 1.0), noise(n, 5, 1.0));
            let mut v = noise(nv, 2, 1.0);
            v[..plane].fill(0.0);
            v[nv - plane..].fill(0.0);
            let conf = noise(ConfLayout::of(&grid).field_len(), 4, 1.0);
            let vel = Velocity {
                u: &u,
                v: &v,
                w: &w,
            };
            let k = Coefficients {
                dt: 1e-2,
                nu_explicit: 0.3,
                beta: 0.003,
                polymer: 0.7,
                ab_new: 1.5,
                ab_old: -0.5,
            };
            type Kernel = fn(
                &Grid,
                Coefficients,
                Velocity<'_>,
                &[f64],
                Option<Conf<'_>>,
                &[f64],
                &mut [f64],
                &mut [f64],
            );
            let pairs: [(Kernel, Kernel, usize); 3] = [
                (rhs_u, rhs_u_reference, n),
                (rhs_v, rhs_v_reference, nv),
                (rhs_w, rhs_w_reference, n),
            ];
            for (fast, reference, len) in pairs {
                for with_polymer in [false, true] {
                    let c = with_polymer.then_some(Conf::new(&conf, &grid));
                    let gp = noise(len, 6, 1.0);
                    let (mut g1, mut r1) = (vec![0.0; len], vec![0.0; len]);
                    let (mut g2, mut r2) = (vec![0.0; len], vec![0.0; len]);
                    fast(&grid, k, vel, &p, c, &gp, &mut g1, &mut r1);
                    reference(&grid, k, vel, &p, c, &gp, &mut g2, &mut r2);
                    for (a, b) in g1.iter().zip(&g2).chain(r1.iter().zip(&r2)) {
                        assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{a} vs {b}");
                    }
                }
            }
        }
    }
}
