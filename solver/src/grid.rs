//! The uniform MAC grid (solver.md §3.1).
//!
//! Cell centres `x_i = (i + ½)h`, `y_j = −ly/2 + (j + ½)h`, `z_k = (k + ½)h`. Pressure and the
//! conformation tensor live at cell centres; `u` on x-faces `(ih, y_j, z_k)`, `v` on y-faces
//! `(x_i, −ly/2 + jh, z_k)` with `j = 0..=ny` (the planes `j = 0` and `j = ny` are the walls and
//! hold 0), `w` on z-faces. Every field is one `Vec<f64>` indexed `(j · nz + k) · nx + i`.

use serde::{Deserialize, Serialize};

/// Grid dimensions and spacing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// Cells along x (flow, periodic).
    pub nx: usize,
    /// Cells along y (gradient, between the walls).
    pub ny: usize,
    /// Cells along z (vorticity, periodic).
    pub nz: usize,
    /// Cell size, the same in every direction.
    pub h: f64,
}

impl Grid {
    /// A grid of `nx × ny × nz` cells of size `h`.
    pub fn new(nx: usize, ny: usize, nz: usize, h: f64) -> Self {
        Self { nx, ny, nz, h }
    }

    /// Number of cells.
    pub fn cells(&self) -> usize {
        self.nx * self.ny * self.nz
    }

    /// Values in one y-plane.
    pub fn plane(&self) -> usize {
        self.nx * self.nz
    }

    /// Values of the face-centred v field (`ny + 1` planes).
    pub fn v_len(&self) -> usize {
        (self.ny + 1) * self.plane()
    }

    /// Linear index of `(i, j, k)`.
    #[inline]
    pub fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        (j * self.nz + k) * self.nx + i
    }

    /// Gap height `ny · h`.
    pub fn ly(&self) -> f64 {
        self.ny as f64 * self.h
    }

    /// y of the cell centre `j`.
    pub fn yc(&self, j: usize) -> f64 {
        -0.5 * self.ly() + (j as f64 + 0.5) * self.h
    }

    /// y of the face `j` (0 and `ny` are the walls).
    pub fn yf(&self, j: usize) -> f64 {
        -0.5 * self.ly() + j as f64 * self.h
    }
}

/// Periodic neighbour below `i` in `0..n`.
#[inline]
pub(crate) fn dec(i: usize, n: usize) -> usize {
    if i == 0 { n - 1 } else { i - 1 }
}

/// Periodic neighbour above `i` in `0..n`.
#[inline]
pub(crate) fn inc(i: usize, n: usize) -> usize {
    if i + 1 == n { 0 } else { i + 1 }
}
