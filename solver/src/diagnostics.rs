//! Sampled quantities of a run (the `series.csv` columns) and the health check.
//!
//! Every reduction is done per y-plane in parallel and the plane results are combined in plane
//! order, so the numbers do not depend on the thread count.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::conformation::{Conf, XX, XY, XZ, YY, YZ, ZZ};
use crate::grid::{Grid, inc};
use crate::params::WALL_SPEED;

/// One sample of a run. Stresses are in units of `η₀ γ̇` (γ̇ = 1, the shear rate of the
/// undisturbed flow). Defined once: the service's progress record
/// (`shearflow_protocol::ProgressSample`) carries it as it is, beside the particle means.
#[derive(Debug, Default, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct Sample {
    /// Simulated time.
    pub t: f64,
    /// Steps taken.
    pub step: u64,
    /// Mean over both walls of the total x-y stress `η_r ∂u/∂y + (1 − η_r) C_xy / De`.
    pub wall_shear_stress: f64,
    /// Domain mean of the polymer first normal stress difference `(1 − η_r)(C_xx − C_yy)/De`.
    pub n1: f64,
    /// Largest `|∇·u|` over the cells.
    pub max_divergence: f64,
    /// Smallest eigenvalue of `B = I + C` over the cells (1 for a Newtonian fluid).
    pub min_eig_b: f64,
}

/// Smallest eigenvalue of the symmetric matrix `[[a, d, e], [d, b, f], [e, f, c]]`
/// (trigonometric solution of the characteristic cubic).
pub fn min_eigenvalue(a: f64, b: f64, c: f64, d: f64, e: f64, f: f64) -> f64 {
    let p1 = d * d + e * e + f * f;
    if p1 == 0.0 {
        return a.min(b).min(c);
    }
    let q = (a + b + c) / 3.0;
    let p2 = (a - q).powi(2) + (b - q).powi(2) + (c - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let (ba, bb, bc) = ((a - q) / p, (b - q) / p, (c - q) / p);
    let (bd, be, bf) = (d / p, e / p, f / p);
    let det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be);
    let r = (det / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    // eigenvalues q + 2p cos(phi + 2πk/3); the smallest is k = 1
    q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()
}

/// Largest `|∇·u|` over the cells.
pub(crate) fn max_divergence(grid: &Grid, u: &[f64], v: &[f64], w: &[f64]) -> f64 {
    let Grid { nx, ny, nz, h, .. } = *grid;
    let ih = 1.0 / h;
    let per_plane: Vec<f64> = (0..ny)
        .into_par_iter()
        .map(|j| {
            let mut m = 0.0f64;
            for k in 0..nz {
                for i in 0..nx {
                    let d = (u[grid.idx(inc(i, nx), j, k)] - u[grid.idx(i, j, k)]
                        + v[grid.idx(i, j + 1, k)]
                        - v[grid.idx(i, j, k)]
                        + w[grid.idx(i, j, inc(k, nz))]
                        - w[grid.idx(i, j, k)])
                        * ih;
                    m = m.max(d.abs());
                }
            }
            m
        })
        .collect();
    per_plane.into_iter().fold(0.0, f64::max)
}

/// Mean over both walls of `∂u/∂y` (one-sided, from the first cell to the wall).
pub(crate) fn wall_velocity_gradient(grid: &Grid, u: &[f64]) -> f64 {
    let Grid { nx, ny, nz, h, .. } = *grid;
    let plane = grid.plane();
    let bottom: f64 = u[grid.plane_range(0)]
        .iter()
        .map(|&u0| (u0 + WALL_SPEED) * 2.0 / h)
        .sum();
    let top: f64 = u[grid.plane_range(ny - 1)]
        .iter()
        .map(|&un| (WALL_SPEED - un) * 2.0 / h)
        .sum();
    let _ = (nx, nz);
    (bottom + top) / (2.0 * plane as f64)
}

/// Polymer statistics: mean wall `C_xy` (extrapolated), mean `C_xx − C_yy`, smallest
/// eigenvalue of `B`.
pub(crate) fn polymer_stats(grid: &Grid, data: &[f64]) -> (f64, f64, f64) {
    let Grid { nx, ny, nz, .. } = *grid;
    let conf = Conf::new(data, grid);
    let per_plane: Vec<(f64, f64)> = (0..ny)
        .into_par_iter()
        .map(|j| {
            let mut n1 = 0.0;
            let mut lmin = f64::INFINITY;
            for k in 0..nz {
                for i in 0..nx {
                    let g = |c| conf.get(c, i, j, k);
                    n1 += g(XX) - g(YY);
                    let l =
                        min_eigenvalue(1.0 + g(XX), 1.0 + g(YY), 1.0 + g(ZZ), g(XY), g(XZ), g(YZ));
                    lmin = lmin.min(l);
                }
            }
            (n1, lmin)
        })
        .collect();
    let (mut n1, mut lmin) = (0.0, f64::INFINITY);
    for (a, b) in per_plane {
        n1 += a;
        lmin = lmin.min(b);
    }
    let mut wall = 0.0;
    for k in 0..nz {
        for i in 0..nx {
            wall += 1.5 * conf.get(XY, i, 0, k) - 0.5 * conf.get(XY, i, 1, k);
            wall += 1.5 * conf.get(XY, i, ny - 1, k) - 0.5 * conf.get(XY, i, ny - 2, k);
        }
    }
    let plane = grid.plane() as f64;
    (wall / (2.0 * plane), n1 / grid.cells() as f64, lmin)
}
