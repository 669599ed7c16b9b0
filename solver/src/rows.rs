//! Row-wise iteration helpers for the stencil kernels.
//!
//! Kernels take whole x-rows as slices of length `nx` and run the cell body through
//! [`for_each_x`], which calls it with explicit neighbour indices: the two cells at each end
//! wrap periodically, the interior uses `i ± 1`. Inlined, the interior loop has no
//! wrap logic and no bounds checks left, so it vectorises.

use std::sync::Mutex;

/// Neighbour indices of cell `i` in a periodic row.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Nb {
    pub i: usize,
    pub im: usize,
    pub ip: usize,
}

/// Calls `f` for every cell of a periodic row of `nx` cells, in order.
#[inline(always)]
pub(crate) fn for_each_x(nx: usize, mut f: impl FnMut(Nb)) {
    let wrap = |i: usize, d: isize| ((i as isize + d).rem_euclid(nx as isize)) as usize;
    let edge = |i: usize| Nb {
        i,
        im: wrap(i, -1),
        ip: wrap(i, 1),
    };
    if nx < 4 {
        for i in 0..nx {
            f(edge(i));
        }
        return;
    }
    f(edge(0));
    f(edge(1));
    for i in 2..nx - 1 {
        f(Nb {
            i,
            im: i - 1,
            ip: i + 1,
        });
    }
    f(edge(nx - 1));
}

/// The x-row `(j, k)` of a field with `nz` rows per plane.
#[inline(always)]
pub(crate) fn row(a: &[f64], nx: usize, nz: usize, j: usize, k: usize) -> &[f64] {
    let start = (j * nz + k) * nx;
    &a[start..start + nx]
}

/// Per-thread scratch rows, made once (no allocation inside a step).
#[derive(Debug)]
pub(crate) struct RowScratch {
    slots: Vec<Mutex<Vec<f64>>>,
    len: usize,
}

impl RowScratch {
    /// `len` values for each thread of the current pool.
    pub(crate) fn new(len: usize) -> Self {
        let threads = rayon::current_num_threads().max(1);
        Self {
            slots: (0..threads).map(|_| Mutex::new(vec![0.0; len])).collect(),
            len,
        }
    }

    /// Bytes held.
    pub(crate) fn bytes(&self) -> usize {
        self.slots.len() * self.len * 8
    }

    /// Runs `f` with this thread's rows (a fresh buffer on a foreign thread pool).
    pub(crate) fn with<R>(&self, f: impl FnOnce(&mut [f64]) -> R) -> R {
        match rayon::current_thread_index().and_then(|i| self.slots.get(i)) {
            Some(slot) => f(&mut slot.lock().expect("scratch lock poisoned")),
            None => f(&mut vec![0.0; self.len]),
        }
    }
}
