//! Row-wise helpers for the stencil kernels.
//!
//! Kernels take whole x-rows as slices of length `nx`, cut to that length inside the row
//! function (so no index needs a bounds check), write through `&mut` arguments of their own
//! (so the compiler knows the output aliases nothing it reads) and treat the two periodic ends
//! apart from the interior loop, which then vectorises.

use std::sync::Mutex;

/// The x-row `(j, k)` of a field whose planes are `stride` values apart ([`Grid::stride`]).
///
/// [`Grid::stride`]: crate::grid::Grid::stride
#[inline(always)]
pub(crate) fn row<T>(a: &[T], nx: usize, stride: usize, j: usize, k: usize) -> &[T] {
    let start = j * stride + k * nx;
    &a[start..start + nx]
}

/// Per-thread scratch rows, made once (no allocation inside a step).
#[derive(Debug)]
pub(crate) struct RowScratch<T = f64> {
    slots: Vec<Mutex<Vec<T>>>,
    len: usize,
}

impl<T: Copy + Default> RowScratch<T> {
    /// `len` values for each thread of the current pool.
    pub(crate) fn new(len: usize) -> Self {
        let threads = rayon::current_num_threads().max(1);
        Self {
            slots: (0..threads)
                .map(|_| Mutex::new(vec![T::default(); len]))
                .collect(),
            len,
        }
    }

    /// Bytes held.
    pub(crate) fn bytes(&self) -> usize {
        self.slots.len() * self.len * std::mem::size_of::<T>()
    }

    /// Runs `f` with this thread's rows (a fresh buffer on a foreign thread pool).
    pub(crate) fn with<R>(&self, f: impl FnOnce(&mut [T]) -> R) -> R {
        match rayon::current_thread_index().and_then(|i| self.slots.get(i)) {
            Some(slot) => f(&mut slot.lock().expect("scratch lock poisoned")),
            None => f(&mut vec![T::default(); self.len]),
        }
    }
}
