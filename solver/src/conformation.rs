//! The conformation tensor: storage, the paper's semi-implicit update (eq. 15) and MUSCL
//! convection (solver.md §4).
//!
//! We store `C = B − I` (six components at cell centres) rather than `B`: the update is the same
//! scheme, `C` is small where the polymer is near equilibrium, and `∇·B = ∇·C`. Storage is one
//! `Vec<f64>` with the six components of a y-plane side by side: component `c` of cell
//! `(i, j, k)` sits at `(6j + c)·nx·nz + k·nx + i`, so one y-plane of all components is one
//! contiguous chunk (the unit of parallel work).
//!
//! Update (paper eq. 15 in terms of `C`), with `L_ab = ∂u_a/∂x_b` at the cell centre:
//! `Cⁿ⁺¹ = {Cⁿ + Δt[−∇·(u Cⁿ) + L Cⁿ + Cⁿ Lᵀ + L + Lᵀ − (α/De)(Cⁿ)²]} / (1 + Δt/De)`.
//! Convection is conservative with Koren-limited κ = ⅓ MUSCL face values (third order where
//! smooth, TVD near steep layers); the wall faces carry `v = 0`, so no flux crosses them.

use rayon::prelude::*;

use crate::grid::{Grid, dec, inc};
use crate::params::{Polymer, WALL_SPEED};
use crate::rows::{Nb, RowScratch, for_each_x, row};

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

/// A read-only view of a conformation field.
#[derive(Clone, Copy)]
pub(crate) struct Conf<'a> {
    pub data: &'a [f64],
    pub grid: &'a Grid,
}

impl Conf<'_> {
    #[inline]
    pub(crate) fn get(&self, c: usize, i: usize, j: usize, k: usize) -> f64 {
        let g = self.grid;
        self.data[(6 * j + c) * g.plane() + k * g.nx + i]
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

/// Koren-limited slope term: the face value is `upwind + koren(d_up, d_down)` where `d_up` is the
/// difference across the upwind cell and `d_down` across the face (Koren φ(r) with
/// `r = d_down/d_up`: `½ φ(r) d_up`, φ(r) = max(0, min(2r, (1 + 2r)/3, 2))).
#[inline]
fn koren(d_up: f64, d_down: f64) -> f64 {
    if d_up * d_down <= 0.0 {
        return 0.0;
    }
    let (a, b) = (d_up.abs(), d_down.abs());
    0.5 * d_up.signum() * (2.0 * b).min((a + 2.0 * b) / 3.0).min(2.0 * a)
}

/// Upwind MUSCL flux through the face between cells `c0` and `c1` (with their outer neighbours
/// `cm` and `c2`) at face velocity `vel`.
#[inline]
fn flux(cm: f64, c0: f64, c1: f64, c2: f64, vel: f64) -> f64 {
    if vel >= 0.0 {
        vel * (c0 + koren(c0 - cm, c1 - c0))
    } else {
        vel * (c1 + koren(c1 - c2, c0 - c1))
    }
}

/// The pointwise part of the update: stretching, Giesekus term and implicit relaxation.
/// `c` holds `Cⁿ` on entry and `Cⁿ⁺¹` on return; `adv` is `∇·(u C)`; `l[a][b] = ∂u_a/∂x_b`.
#[inline]
pub fn update_point(c: &mut [f64; 6], l: &[[f64; 3]; 3], adv: &[f64; 6], dt: f64, p: &Polymer) {
    let m = |a: usize, b: usize| -> f64 {
        // (L C)_ab with C symmetric
        let col = |k: usize| -> f64 {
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
    let mut rate = [
        2.0 * m(0, 0) + 2.0 * l[0][0],
        2.0 * m(1, 1) + 2.0 * l[1][1],
        2.0 * m(2, 2) + 2.0 * l[2][2],
        m(0, 1) + m(1, 0) + l[0][1] + l[1][0],
        m(0, 2) + m(2, 0) + l[0][2] + l[2][0],
        m(1, 2) + m(2, 1) + l[1][2] + l[2][1],
    ];
    if p.alpha != 0.0 {
        let q = p.alpha / p.de;
        let (xx, yy, zz, xy, xz, yz) = (c[XX], c[YY], c[ZZ], c[XY], c[XZ], c[YZ]);
        rate[XX] -= q * (xx * xx + xy * xy + xz * xz);
        rate[YY] -= q * (xy * xy + yy * yy + yz * yz);
        rate[ZZ] -= q * (xz * xz + yz * yz + zz * zz);
        rate[XY] -= q * (xx * xy + xy * yy + xz * yz);
        rate[XZ] -= q * (xx * xz + xy * yz + xz * zz);
        rate[YZ] -= q * (xy * xz + yy * yz + yz * zz);
    }
    let relax = 1.0 / (1.0 + dt / p.de);
    for n in 0..6 {
        c[n] = (c[n] + dt * (rate[n] - adv[n])) * relax;
    }
}

/// Advances the conformation field `old` into `new` with the velocity `(u, v, w)` at `tⁿ⁺¹`.
///
/// Two passes per x-row: the six advective divergences into a row buffer, then the velocity
/// gradient and the pointwise update.
pub(crate) fn advance(
    grid: &Grid,
    polymer: &Polymer,
    dt: f64,
    u: &[f64],
    v: &[f64],
    w: &[f64],
    old: &[f64],
    new: &mut [f64],
    scratch: &RowScratch,
) {
    let Grid { nx, ny, nz, h } = *grid;
    let ih = 1.0 / h;
    let half = 0.5 * ih;
    let plane = grid.plane();
    new.par_chunks_mut(6 * plane)
        .enumerate()
        .for_each(|(j, out)| {
            scratch.with(|buf| {
                let (adv_rows, rest) = buf.split_at_mut(6 * nx);
                let (ztop_rows, rest) = rest.split_at_mut(6 * nx);
                let xface = &mut rest[..nx];
                let jm = j.saturating_sub(1);
                let jmm = j.saturating_sub(2);
                let jp = (j + 1).min(ny - 1);
                let jpp = (j + 2).min(ny - 1);
                let (north, south) = (j + 1 < ny, j > 0);
                for k in 0..nz {
                    let km = dec(k, nz);
                    let kmm = dec(km, nz);
                    let kp = inc(k, nz);
                    let kpp = inc(kp, nz);
                    let ue = row(u, nx, nz, j, k);
                    let vs = row(v, nx, nz, j, k);
                    let vn = row(v, nx, nz, j + 1, k);
                    let wb = row(w, nx, nz, j, k);
                    let wt = row(w, nx, nz, j, kp);
                    // pass 1: ∇·(u C) for each component
                    for n in 0..6 {
                        let c = |jj: usize, kk: usize| {
                            let start = ((6 * jj + n) * nz + kk) * nx;
                            &old[start..start + nx]
                        };
                        let (c0, cym, cymm, cyp, cypp) =
                            (c(j, k), c(jm, k), c(jmm, k), c(jp, k), c(jpp, k));
                        let (czm, czmm, czp, czpp) = (c(j, km), c(j, kmm), c(j, kp), c(j, kpp));
                        let adv = &mut adv_rows[n * nx..(n + 1) * nx];
                        // x-fluxes once per face: face i lies between cells i − 1 and i
                        for_each_x(nx, |nb| {
                            xface[nb.i] =
                                flux(c0[nb.im2], c0[nb.im], c0[nb.i], c0[nb.ip], ue[nb.i]);
                        });
                        let xface = &*xface;
                        // z-fluxes once per face: the top face of row k is the bottom face of
                        // row k + 1 (rows run in order within a plane); row 0 computes its own
                        let ztop = &mut ztop_rows[n * nx..(n + 1) * nx];
                        if k == 0 {
                            for_each_x(nx, |nb| {
                                let i = nb.i;
                                ztop[i] = flux(czmm[i], czm[i], c0[i], czp[i], wb[i]);
                            });
                        }
                        for_each_x(nx, |nb| {
                            let i = nb.i;
                            let fx = xface[nb.ip] - xface[i];
                            let fyn = if north {
                                flux(cym[i], c0[i], cyp[i], cypp[i], vn[i])
                            } else {
                                0.0
                            };
                            let fys = if south {
                                flux(cymm[i], cym[i], c0[i], cyp[i], vs[i])
                            } else {
                                0.0
                            };
                            let top = flux(czm[i], c0[i], czp[i], czpp[i], wt[i]);
                            let fz = top - ztop[i];
                            ztop[i] = top;
                            adv[i] = (fx + fyn - fys + fz) * ih;
                        });
                    }
                    // pass 2: velocity gradient (solver.md §4.1) and the pointwise update
                    let u_up = north.then(|| row(u, nx, nz, j + 1, k));
                    let u_dn = south.then(|| row(u, nx, nz, j - 1, k));
                    let (u_zp, u_zm) = (row(u, nx, nz, j, kp), row(u, nx, nz, j, km));
                    let (vs_zp, vn_zp) = (row(v, nx, nz, j, kp), row(v, nx, nz, j + 1, kp));
                    let (vs_zm, vn_zm) = (row(v, nx, nz, j, km), row(v, nx, nz, j + 1, km));
                    let w_up = north.then(|| (row(w, nx, nz, j + 1, k), row(w, nx, nz, j + 1, kp)));
                    let w_dn = south.then(|| (row(w, nx, nz, j - 1, k), row(w, nx, nz, j - 1, kp)));
                    let cc_rows: [&[f64]; 6] = std::array::from_fn(|n| {
                        let start = ((6 * j + n) * nz + k) * nx;
                        &old[start..start + nx]
                    });
                    let adv_rows = &*adv_rows;
                    for_each_x(nx, |nb| {
                        let Nb { i, im, ip, .. } = nb;
                        let ub = 0.5 * (ue[i] + ue[ip]);
                        let uy_p = match u_up {
                            Some(r) => 0.5 * (r[i] + r[ip]),
                            None => 2.0 * WALL_SPEED - ub,
                        };
                        let uy_m = match u_dn {
                            Some(r) => 0.5 * (r[i] + r[ip]),
                            None => -2.0 * WALL_SPEED - ub,
                        };
                        let wbar = 0.5 * (wb[i] + wt[i]);
                        let wy_p = match w_up {
                            Some((a, b)) => 0.5 * (a[i] + b[i]),
                            None => -wbar,
                        };
                        let wy_m = match w_dn {
                            Some((a, b)) => 0.5 * (a[i] + b[i]),
                            None => -wbar,
                        };
                        let l = [
                            [
                                (ue[ip] - ue[i]) * ih,
                                (uy_p - uy_m) * half,
                                0.5 * (u_zp[i] + u_zp[ip] - u_zm[i] - u_zm[ip]) * half,
                            ],
                            [
                                0.5 * (vs[ip] + vn[ip] - vs[im] - vn[im]) * half,
                                (vn[i] - vs[i]) * ih,
                                0.5 * (vs_zp[i] + vn_zp[i] - vs_zm[i] - vn_zm[i]) * half,
                            ],
                            [
                                0.5 * (wb[ip] + wt[ip] - wb[im] - wt[im]) * half,
                                (wy_p - wy_m) * half,
                                (wt[i] - wb[i]) * ih,
                            ],
                        ];
                        let mut cc: [f64; 6] = std::array::from_fn(|n| cc_rows[n][i]);
                        let adv: [f64; 6] = std::array::from_fn(|n| adv_rows[n * nx + i]);
                        update_point(&mut cc, &l, &adv, dt, polymer);
                        for n in 0..6 {
                            out[n * plane + k * nx + i] = cc[n];
                        }
                    });
                }
            })
        });
}

#[cfg(test)]
mod tests {
    //! The row-wise kernel against the plain per-cell transcription of the same formulas, on
    //! random three-dimensional fields (the physics tests only exercise one-dimensional flows).
    use super::*;
    use crate::testing::noise;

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
        let Grid { nx, ny, nz, h } = *grid;
        let ih = 1.0 / h;
        let conf = Conf { data: old, grid };
        let plane = grid.plane();
        new.chunks_mut(6 * plane).enumerate().for_each(|(j, out)| {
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
                        let fx = flux(g(im, j, k), c0, g(ip, j, k), g(ipp, j, k), ue)
                            - flux(g(imm, j, k), g(im, j, k), c0, g(ip, j, k), uw);
                        let fy_n = if j + 1 < ny {
                            flux(g(i, jm, k), c0, g(i, jp, k), g(i, jpp, k), vn)
                        } else {
                            0.0
                        };
                        let fy_s = if j > 0 {
                            flux(g(i, jmm, k), g(i, jm, k), c0, g(i, jp, k), vs)
                        } else {
                            0.0
                        };
                        let fz = flux(g(i, j, km), c0, g(i, j, kp), g(i, j, kpp), wt)
                            - flux(g(i, j, kmm), g(i, j, km), c0, g(i, j, kp), wb);
                        adv[n] = (fx + fy_n - fy_s + fz) * ih;
                    }
                    let l = velocity_gradient(grid, u, v, w, i, j, k);
                    update_point(&mut cc, &l, &adv, dt, polymer);
                    for n in 0..6 {
                        out[n * plane + k * nx + i] = cc[n];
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
        let Grid { nx, ny, nz, h } = *grid;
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

    #[test]
    fn row_kernel_equals_the_per_cell_formulas() {
        for (nx, ny, nz) in [(7, 6, 5), (3, 4, 2), (16, 8, 9)] {
            let grid = Grid::new(nx, ny, nz, 0.1);
            let n = grid.cells();
            let u = noise(n, 1, 0.5);
            let mut v = noise(grid.v_len(), 2, 0.5);
            let plane = grid.plane();
            v[..plane].fill(0.0);
            let nv = v.len();
            v[nv - plane..].fill(0.0);
            let w = noise(n, 3, 0.5);
            let old = noise(6 * n, 4, 0.3);
            let p = Polymer {
                de: 0.7,
                alpha: 0.2,
            };
            let mut a = vec![0.0; 6 * n];
            let mut b = vec![0.0; 6 * n];
            advance_reference(&grid, &p, 1e-2, &u, &v, &w, &old, &mut a);
            let scratch = RowScratch::new(16 * nx);
            advance(&grid, &p, 1e-2, &u, &v, &w, &old, &mut b, &scratch);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-14 * x.abs().max(1.0), "{x} vs {y}");
            }
        }
    }
}
