//! Explicit momentum terms and the right-hand sides of the Crank–Nicolson Helmholtz problems
//! (solver.md §2.3 steps 1 and 3).
//!
//! `G = −∇·(u u) + (1 − η_r)/(Re De) ∇·C` on each component's own faces (advection in the
//! divergence form with the averages of Harlow & Welch; the polymer force from the cell-centred
//! `C = B − I` through 4-cell edge averages, solver.md §4.1), then
//! `rhs = uⁿ + Δt[−∇pⁿ⁻½ + (3Gⁿ − Gⁿ⁻¹)/2 + (η_r/2Re)∇²uⁿ]` plus the wall terms of both
//! Crank–Nicolson halves.

use rayon::prelude::*;

use crate::conformation::{Conf, XX, YY, ZZ};
use crate::grid::{Grid, dec, inc};
use crate::params::WALL_SPEED;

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
    let Grid { nx, ny, nz, h } = *grid;
    let (u, v, w) = (vel.u, vel.v, vel.w);
    let ih = 1.0 / h;
    let ih2 = ih * ih;
    let (ub, ut) = (-WALL_SPEED, WALL_SPEED);
    let beta = k.beta;
    let plane = grid.plane();
    g.par_chunks_mut(plane)
        .zip(rhs.par_chunks_mut(plane))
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
                    let mut r =
                        uc + k.dt * (-dpdx + k.ab_new * gi + k.ab_old * gpv + k.nu_explicit * lap);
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
    let Grid { nx, ny, nz, h } = *grid;
    let (u, v, w) = (vel.u, vel.v, vel.w);
    let ih = 1.0 / h;
    let ih2 = ih * ih;
    let plane = grid.plane();
    g.par_chunks_mut(plane)
        .zip(rhs.par_chunks_mut(plane))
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
                        let div = c.edge_xy(ip, j, kk) - c.edge_xy(i, j, kk) + c.get(YY, i, j, kk)
                            - c.get(YY, i, j - 1, kk)
                            + c.edge_yz(i, j, kp)
                            - c.edge_yz(i, j, kk);
                        gi += k.polymer * div * ih;
                    }
                    let lap = (vxm + vxp + vym + vyp + vzm + vzp - 6.0 * vc) * ih2;
                    let dpdy = (at(p, i, j, kk) - at(p, i, j - 1, kk)) * ih;
                    let gpv = g_prev[grid.idx(i, j, kk)];
                    g[kk * nx + i] = gi;
                    rhs[kk * nx + i] =
                        vc + k.dt * (-dpdy + k.ab_new * gi + k.ab_old * gpv + k.nu_explicit * lap);
                }
            }
        });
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
    let Grid { nx, ny, nz, h } = *grid;
    let (u, v, w) = (vel.u, vel.v, vel.w);
    let ih = 1.0 / h;
    let ih2 = ih * ih;
    let plane = grid.plane();
    g.par_chunks_mut(plane)
        .zip(rhs.par_chunks_mut(plane))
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
                    rhs[kk * nx + i] =
                        wc + k.dt * (-dpdz + k.ab_new * gi + k.ab_old * gpv + k.nu_explicit * lap);
                }
            }
        });
}
