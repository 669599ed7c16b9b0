//! The uniform MAC grid (solver.md §3.1).
//!
//! Cell centres `x_i = (i + ½)h`, `y_j = −ly/2 + (j + ½)h`, `z_k = (k + ½)h`. Pressure and the
//! conformation tensor live at cell centres; `u` on x-faces `(ih, y_j, z_k)`, `v` on y-faces
//! `(x_i, −ly/2 + jh, z_k)` with `j = 0..=ny` (the planes `j = 0` and `j = ny` are the walls and
//! hold 0), `w` on z-faces. Every cell and face field is one `Vec<f64>` indexed
//! `j · stride + k · nx + i` ([`Grid::idx`]): the `nx · nz` values of a y-plane, then
//! `stride − nx · nz` values of padding ([`Grid::plane_pad`]), zero, never written by a kernel
//! and never read into a result. Checkpoints and outputs hold the values without the padding.

use serde::{Deserialize, Serialize};

/// The set period of the L2 cache that the plane padding is chosen for, in `f64`s: 64 KiB,
/// a 1 MiB 16-way cache of 64-byte lines (Zen 5; a 2 MiB 16-way L2 has 128 KiB, a multiple).
const SET_PERIOD: usize = 8192;

/// Values appended to each y-plane whose size is a multiple of [`SET_PERIOD`]: a sixteenth of
/// the period and one cache line (4160 B). Without it, at 128 × 128 cells per plane (128 KiB),
/// the same row of every plane falls into the same 16 sets, and the conformation update's
/// block of 16 planes reads 16–18 rows of one velocity field at one `z` that then cycle 16 ways
/// (bench/cachesim/conformation_l2.py: +44–66 B/cell of L2 misses); with it, consecutive planes
/// start 4160 B apart in the period, further than the few rows (1 KiB each at 128 cells) that a
/// kernel reads around one `z`, so the rows of a block spread over the sets. Planes of other
/// sizes already spread (96 × 96: 72 KiB) or meet only a few times (64 × 64: 32 KiB, two
/// positions) and are not padded. The model's gain was not resolved in wall time (the 128³
/// step within 1 % either way: docs/performance.md, "Padding the velocity planes"); set this
/// rule to 0 to turn the padding off, no result changes.
pub const VELOCITY_PLANE_PAD: usize = SET_PERIOD / 16 + 8;

/// Grid dimensions and spacing.
///
/// The plane padding is not part of the grid's serialised form: a grid read back, or made by
/// [`Grid::new`], pads by the rule of [`Grid::plane_pad`]; [`Grid::with_plane_pad`] sets it
/// (tests and benchmarks compare layouts).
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
    /// Padding after each plane, if set; `None`: the rule of [`Grid::plane_pad`].
    #[serde(skip)]
    pad: Option<usize>,
}

impl Grid {
    /// A grid of `nx × ny × nz` cells of size `h`.
    pub fn new(nx: usize, ny: usize, nz: usize, h: f64) -> Self {
        Self {
            nx,
            ny,
            nz,
            h,
            pad: None,
        }
    }

    /// The same grid with `pad` values of padding after each plane instead of the rule's
    /// (the results do not depend on it: tests compare paddings).
    pub fn with_plane_pad(self, pad: usize) -> Self {
        Self {
            pad: Some(pad),
            ..self
        }
    }

    /// Number of cells.
    pub fn cells(&self) -> usize {
        self.nx * self.ny * self.nz
    }

    /// Values in one y-plane (without the padding).
    pub fn plane(&self) -> usize {
        self.nx * self.nz
    }

    /// Padding after each y-plane: the one set by [`Grid::with_plane_pad`], else
    /// [`VELOCITY_PLANE_PAD`] where the plane is a multiple of the L2 set period (64 KiB), else 0.
    pub fn plane_pad(&self) -> usize {
        self.pad
            .unwrap_or(if self.plane().is_multiple_of(SET_PERIOD) {
                VELOCITY_PLANE_PAD
            } else {
                0
            })
    }

    /// Values from one y-plane to the next (the plane and its padding).
    #[inline]
    pub fn stride(&self) -> usize {
        self.plane() + self.plane_pad()
    }

    /// Length of a cell-centred field's vector (`ny` planes, padding included).
    pub fn cell_len(&self) -> usize {
        self.ny * self.stride()
    }

    /// Length of the face-centred v field's vector (`ny + 1` planes, padding included).
    pub fn v_len(&self) -> usize {
        (self.ny + 1) * self.stride()
    }

    /// Values of the face-centred v field without the padding (`(ny + 1) · nx · nz`).
    pub fn v_values(&self) -> usize {
        (self.ny + 1) * self.plane()
    }

    /// Linear index of `(i, j, k)`.
    #[inline]
    pub fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        j * self.stride() + k * self.nx + i
    }

    /// The x-row `j · nz + k` that the linear index `at` of `(i, j, k)` lies in.
    #[inline]
    pub fn row_of(&self, at: usize) -> usize {
        let stride = self.stride();
        at / stride * self.nz + at % stride / self.nx
    }

    /// x-rows (`nz` per plane) of a field of `len` values (whole planes).
    pub fn rows_in(&self, len: usize) -> usize {
        len / self.stride() * self.nz
    }

    /// The `nx · nz` values of plane `j` (without the padding).
    #[inline]
    pub fn plane_range(&self, j: usize) -> std::ops::Range<usize> {
        let start = j * self.stride();
        start..start + self.plane()
    }

    /// The values of a field (`planes` y-planes of the layout) without the padding, plane by
    /// plane: what checkpoints and outputs store.
    pub fn unpad(&self, field: &[f64]) -> Vec<f64> {
        let (plane, stride) = (self.plane(), self.stride());
        assert!(field.len().is_multiple_of(stride), "whole planes");
        let mut out = Vec::with_capacity(field.len() / stride * plane);
        for p in field.chunks_exact(stride) {
            out.extend_from_slice(&p[..plane]);
        }
        out
    }

    /// `values` (whole planes without padding, as [`Grid::unpad`] gives them) in the layout,
    /// the padding zero.
    pub fn pad_planes(&self, values: &[f64]) -> Vec<f64> {
        let (plane, stride) = (self.plane(), self.stride());
        assert!(values.len().is_multiple_of(plane), "whole planes");
        let mut out = vec![0.0; values.len() / plane * stride];
        for (dst, src) in out.chunks_exact_mut(stride).zip(values.chunks_exact(plane)) {
            dst[..plane].copy_from_slice(src);
        }
        out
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planes_of_a_multiple_of_the_set_period_are_padded() {
        for (nx, nz, pad) in [
            (128, 128, VELOCITY_PLANE_PAD),
            (256, 32, VELOCITY_PLANE_PAD),
            (256, 256, VELOCITY_PLANE_PAD),
            (64, 64, 0),
            (96, 96, 0),
            (120, 120, 0),
            (136, 136, 0),
            (32, 16, 0),
        ] {
            let g = Grid::new(nx, 4, nz, 0.1);
            assert_eq!(g.plane_pad(), pad, "{nx} x {nz}");
            assert_eq!(g.stride(), nx * nz + pad);
            assert_eq!(g.with_plane_pad(7).stride(), nx * nz + 7);
        }
        // 4160 B: a sixteenth of the 64 KiB set period and one line; rows stay line-aligned
        assert_eq!(8 * VELOCITY_PLANE_PAD, 4160);
        assert_eq!((8 * Grid::new(128, 4, 128, 0.1).stride()) % 64, 0);
    }

    #[test]
    fn indices_rows_and_planes_agree_with_the_stride() {
        let g = Grid::new(5, 3, 4, 0.1).with_plane_pad(7);
        assert_eq!(
            (g.stride(), g.cell_len(), g.v_len(), g.v_values()),
            (27, 81, 108, 80)
        );
        let mut seen = vec![false; g.cell_len()];
        for j in 0..g.ny {
            for k in 0..g.nz {
                for i in 0..g.nx {
                    let at = g.idx(i, j, k);
                    assert!(g.plane_range(j).contains(&at));
                    assert_eq!(g.row_of(at), j * g.nz + k);
                    assert!(!seen[at]);
                    seen[at] = true;
                }
            }
        }
        assert_eq!(g.rows_in(g.cell_len()), g.ny * g.nz);
        assert_eq!(g.rows_in(g.v_len()), (g.ny + 1) * g.nz);
        // the padding is what no index reaches
        assert_eq!(seen.iter().filter(|&&s| !s).count(), g.ny * 7);
        let values: Vec<f64> = (0..g.cells()).map(|q| q as f64).collect();
        let padded = g.pad_planes(&values);
        assert_eq!(padded.len(), g.cell_len());
        assert_eq!(padded[g.idx(3, 2, 1)], ((2 * g.nz + 1) * g.nx + 3) as f64);
        assert_eq!(g.unpad(&padded), values);
    }
}
