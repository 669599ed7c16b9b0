//! The two floating-point types the conformation kernels run in: `f64` (the default, the
//! state's own type) and `f32` (the opt-in arithmetic of
//! [`crate::params::ConformationArithmetic::F32`]: eight lanes per AVX2 instruction instead
//! of four).
//!
//! The kernels are written once, generic over [`Real`]; instantiated for `f64` they perform
//! exactly the operations they performed before they were generic (same constants, same
//! order), so the default path's results are unchanged bit for bit.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// A floating-point type the row kernels are written for.
pub(crate) trait Real:
    Copy
    + Send
    + Sync
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + 'static
{
    /// Whether this is `f64` (the state's type: then [`Real::widen`] is the identity).
    const IS_F64: bool;
    /// `0`.
    const ZERO: Self;
    /// `½`.
    const HALF: Self;
    /// `2`.
    const TWO: Self;
    /// `3`.
    const THREE: Self;
    /// The nearest value of this type (round to nearest even).
    fn narrow(x: f64) -> Self;
    /// The exact `f64` of this value.
    fn widen(self) -> f64;
    /// `|self|`.
    fn abs(self) -> Self;
    /// `|self|` with the sign of `sign`.
    fn copysign(self, sign: Self) -> Self;
}

/// `Real` for a primitive float: `$narrow`/`$widen` convert from/to `f64`.
macro_rules! impl_real {
    ($t:ty, $is_f64:expr, $narrow:expr, $widen:expr) => {
        impl Real for $t {
            const IS_F64: bool = $is_f64;
            const ZERO: Self = 0.0;
            const HALF: Self = 0.5;
            const TWO: Self = 2.0;
            const THREE: Self = 3.0;
            #[inline(always)]
            fn narrow(x: f64) -> Self {
                $narrow(x)
            }
            #[inline(always)]
            fn widen(self) -> f64 {
                $widen(self)
            }
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn copysign(self, sign: Self) -> Self {
                <$t>::copysign(self, sign)
            }
        }
    };
}

impl_real!(f64, true, |x: f64| x, |x: f64| x);
impl_real!(f32, false, |x: f64| x as f32, f64::from);

/// `dst[i] = src[i]` rounded to the nearest `f32`, in parallel chunks (element-wise: the
/// result does not depend on the split).
pub(crate) fn narrow_into(dst: &mut [f32], src: &[f64]) {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 14;
    dst.par_chunks_mut(CHUNK)
        .zip(src.par_chunks(CHUNK))
        .for_each(|(d, s)| {
            for (d, s) in d.iter_mut().zip(s) {
                *d = *s as f32;
            }
        });
}
