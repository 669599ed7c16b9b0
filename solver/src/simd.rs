//! Run-time choice of the vector instruction set for the row kernels.
//!
//! The default build targets generic x86-64 (SSE2: two doubles per instruction). The row
//! kernels of the momentum and conformation stages are plain loops that the compiler
//! vectorises; [`vectorized`] compiles such a loop a second time with the AVX2 and FMA
//! instruction sets enabled (x86-64-v3: four doubles, and blends for the upwind selects) and
//! runs that copy where the CPU has them, through [`pulp`], whose dispatch is safe to call.
//!
//! **The results do not depend on the choice.** Both copies perform the same IEEE-754
//! operations in the same order: the compiler never fuses a multiply and an add into an FMA
//! unless the code asks for it (`mul_add`, which the solver never calls), and every other
//! operation (add, multiply, divide, `min` via compare, `abs`, `copysign`) rounds identically in
//! any vector width. The tests compare the two paths bit for bit
//! (`the_vector_paths_are_bit_identical`).

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

/// `false` forces the generic (SSE2) path even where AVX2 is present; for the bit-identity test
/// and for measuring what the wider path buys (`shearflow bench --simd generic`).
static ENABLED: AtomicBool = AtomicBool::new(true);

fn detected() -> pulp::Arch {
    static ARCH: OnceLock<pulp::Arch> = OnceLock::new();
    *ARCH.get_or_init(pulp::Arch::new)
}

/// Allows (`true`, the default) or forbids the wider instruction set for every later kernel
/// call in this process.
pub fn set_enabled(enabled: bool) {
    ENABLED.store(enabled, Ordering::Relaxed);
}

/// The instruction set the row kernels use now: `"avx2+fma (x86-64-v3)"` or
/// `"generic (sse2 on x86-64)"`.
pub fn level() -> &'static str {
    match arch() {
        pulp::Arch::Scalar => "generic (sse2 on x86-64)",
        _ => "avx2+fma (x86-64-v3)",
    }
}

fn arch() -> pulp::Arch {
    if ENABLED.load(Ordering::Relaxed) {
        detected()
    } else {
        pulp::Arch::Scalar
    }
}

/// Runs `f` compiled for the widest instruction set the CPU has (see the module docs). `f`
/// should call an `#[inline(always)]` function whose slices are its parameters, so that they
/// stay `noalias` once inlined and the loop vectorises without overlap checks.
#[inline(always)]
pub(crate) fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    arch().dispatch(f)
}
