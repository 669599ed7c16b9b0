//! Lane-wise arithmetic for the log-conformation kernels ([`crate::eigen`],
//! [`crate::logconf`]): cells in groups of [`LANES`], each value of a group an array
//! `[f64; LANES]` (one lane per cell), so that the per-cell algebra, a long serial chain of
//! divisions, square roots and selects in scalar code, runs four cells per instruction.
//!
//! A group function is a loop over the lanes of one branch-free, straight-line body (selects
//! instead of branches, no calls): LLVM's loop vectoriser turns it into AVX2 instructions in
//! [`crate::simd::vectorized`] and into SSE2 pairs elsewhere. The body uses only IEEE-754
//! operations that round identically in any vector width (`+ − × ÷`, `sqrt`, `abs`,
//! `copysign`, comparisons and selects) and integer operations on the bits (`to_bits`,
//! `from_bits`, wrapping adds and shifts); never `mul_add` and never a float-to-integer
//! conversion (AVX2 has no packed `f64 → i64`). So a cell's result does not depend on its
//! lane, its group, the instruction set or the compiler's choice of vector width: the scalar
//! entry points (`eigen::sym_eigen`, `logconf::update_point`, `logconf::conformation_of`) and
//! the remainder of a row go through the same group functions, one cell in lane 0.
//!
//! This module holds the transcendentals of the log update, [`exp_m1`], [`exp`] and
//! [`ln_1p`], in that form: within 2 ulp of std's `f64::exp_m1`, `f64::exp` and `f64::ln_1p`
//! (the tests measure at most 2 ulp for `exp_m1`, 1 for `exp` and `ln_1p`, over the ranges the
//! solver meets and beyond), exact at 0 (signed zeros kept), relative-accurate for tiny
//! arguments, and NaN in, NaN out.

/// Cells per group.
pub const LANES: usize = 4;

/// One value per cell of a group.
pub type Lanes = [f64; LANES];

/// `a` if `c`, else `b`: a select, which the vectoriser turns into a blend.
#[inline(always)]
pub(crate) fn select(c: bool, a: f64, b: f64) -> f64 {
    if c { a } else { b }
}

/// `1.5 · 2^52`: `x + MAGIC − MAGIC` rounds `x` to the nearest integer (ties to even) for
/// `|x| < 2^51`, and the bits of `x + MAGIC` are `MAGIC`'s plus that integer.
const MAGIC: f64 = 6_755_399_441_055_744.0;
const INV_LN2: f64 = std::f64::consts::LOG2_E;
/// `ln 2 = LN2_HI + LN2_LO`, `LN2_HI` with 21 trailing zero bits, so that `k · LN2_HI` is exact
/// for `|k| < 2^21` (fdlibm's split).
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);

/// `1/n!` for `n = 2, …, 14`: the Taylor series of `(e^r − 1 − r)/r²`, whose truncation is
/// below `1e-19` relative for `|r| ≤ ln 2 / 2`.
const EXP_TAYLOR: [f64; 13] = [
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5_040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
    1.0 / 6_227_020_800.0,
    1.0 / 87_178_291_200.0,
];

/// The range reduction shared by [`exp_m1`] and [`exp`]: `e^x = 2^k (1 + p)` with
/// `k = round(x / ln 2)` and `p = e^r − 1`, `r = x − k ln 2`, `|r| ≤ ln 2 / 2`. Returns
/// `(k, s, p)` with `s = 2^(k−1)` (normal for the clamped `x`). `x` is clamped to
/// `[−708, 710]` (a NaN passes through and gives a NaN `p`).
#[inline(always)]
fn exp_reduced(x: f64) -> (f64, f64, f64) {
    let x = select(x < -708.0, -708.0, x);
    let x = select(x > 710.0, 710.0, x);
    let t = x * INV_LN2 + MAGIC;
    let kf = t - MAGIC;
    // exact: |k| ≤ 1025 and x − k·LN2_HI cancels (Sterbenz)
    let hi = x - kf * LN2_HI;
    let lo = kf * LN2_LO;
    let r = hi - lo;
    // r + c = hi − lo to twice the precision
    let c = (hi - r) - lo;
    // Estrin's scheme (a short dependency chain: the group's latency, not its operation
    // count, bounds the kernels)
    let a = &EXP_TAYLOR;
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let pair = |i: usize| a[i] + a[i + 1] * r;
    let q = (pair(0) + pair(2) * r2)
        + r4 * (pair(4) + pair(6) * r2)
        + r8 * ((pair(8) + pair(10) * r2) + r4 * a[12]);
    // e^(r + c) − 1 = (e^r − 1) + c e^r, to first order in c
    let p = r + (r2 * q + (c + c * r));
    // the integer k from the low bits of t (two's complement), k − 1 + 1023 into the exponent
    let k = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let s = f64::from_bits(k.wrapping_add(1022) << 52);
    (kf, s, p)
}

/// `e^x − 1`, branch-free ([`exp_reduced`]): `2^k p + (2^k − 1)`, formed as
/// `2 (s p + (s − ½))` with `s = 2^(k−1)` (exact scalings; `s − ½` exact for `k ≥ −52`),
/// and `p` itself at `k = 0` (where `s p` could lose a subnormal's bits). `−1` below about
/// `−37.4`, `+∞` above about `709.78`.
#[inline(always)]
pub(crate) fn exp_m1_1(x: f64) -> f64 {
    let (k, s, p) = exp_reduced(x);
    let y = 2.0 * (s * p + (s - 0.5));
    let y = select(k == 0.0, p, y);
    // ±0 → ±0
    select(x == 0.0, x, y)
}

/// `e^x`, branch-free ([`exp_reduced`]): `2 (s + s p)`. For `x ≥ −708` (clamped below: the
/// smallest result is `e^−708`, positive), `+∞` above about `709.78`.
#[inline(always)]
pub(crate) fn exp_1(x: f64) -> f64 {
    let (_, s, p) = exp_reduced(x);
    2.0 * (s + s * p)
}

/// fdlibm's minimax coefficients of `log(1 + f) = 2s + Lg1 s³ + …`, `s = f/(2 + f)`
/// (`e_log.c`, as musl's `log1p` uses them).
const LG: [f64; 7] = [
    f64::from_bits(0x3fe5_5555_5555_5593),
    f64::from_bits(0x3fd9_9999_9997_fa04),
    f64::from_bits(0x3fd2_4924_9422_9359),
    f64::from_bits(0x3fcc_71c5_1d8e_78af),
    f64::from_bits(0x3fc7_4664_96cb_03de),
    f64::from_bits(0x3fc3_9a09_d078_c69f),
    f64::from_bits(0x3fc2_f112_df3e_5244),
];

/// `ln(1 + y)`, branch-free: musl's `log1p` with its branches as selects. `u = 1 + y` is
/// written `2^k m` with `m` in `[√2/2, √2)` by integer arithmetic on its bits (the exponent
/// bumped where the mantissa is at least `√2`'s), `f = m − 1`, and
/// `ln(1 + y) = k ln 2 + ln(1 + f) + c` with `c = (y − (u − 1))/u` the rounding of `u`; at
/// `k = 0`, `f = y` exactly and `c = 0`. `−∞` at `−1`, NaN below, `+∞` at `+∞`.
#[inline(always)]
pub(crate) fn ln_1p_1(y: f64) -> f64 {
    let u = 1.0 + y;
    const SQRT_HALF: u64 = 0x3fe6_a09e_667f_3bcd;
    let iu = u.to_bits().wrapping_add(0x3ff0_0000_0000_0000 - SQRT_HALF);
    let kbits = iu >> 52;
    // k as a float, exactly (no conversion instruction): MAGIC's bits plus k
    let dk = f64::from_bits(MAGIC.to_bits().wrapping_add(kbits).wrapping_sub(1023)) - MAGIC;
    let m = f64::from_bits((iu & 0x000f_ffff_ffff_ffff).wrapping_add(SQRT_HALF));
    let zero_k = dk == 0.0;
    // the rounding of u = 1 + y: exact differences either way (Sterbenz)
    let c = select(dk >= 2.0, 1.0 - (u - y), y - (u - 1.0)) / u;
    let c = select(zero_k, 0.0, c);
    let f = select(zero_k, y, m - 1.0);
    let hfsq = 0.5 * f * f;
    let s = f / (2.0 + f);
    let z = s * s;
    let w = z * z;
    let t1 = w * (LG[1] + w * (LG[3] + w * LG[5]));
    let t2 = z * (LG[0] + w * (LG[2] + w * (LG[4] + w * LG[6])));
    let r = t2 + t1;
    let v = s * (hfsq + r) + (dk * LN2_LO + c) - hfsq + f + dk * LN2_HI;
    let v = select(y == f64::INFINITY, y, v);
    let v = select(y == -1.0, f64::NEG_INFINITY, v);
    let v = select(y < -1.0, f64::NAN, v);
    // ±0 → ±0
    select(y == 0.0, y, v)
}

/// [`exp_m1_1`] of each lane.
#[inline(always)]
pub fn exp_m1(x: Lanes) -> Lanes {
    x.map(exp_m1_1)
}

/// [`exp_1`] of each lane.
#[inline(always)]
pub fn exp(x: Lanes) -> Lanes {
    x.map(exp_1)
}

/// [`ln_1p_1`] of each lane.
#[inline(always)]
pub fn ln_1p(y: Lanes) -> Lanes {
    y.map(ln_1p_1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_chacha::ChaCha8Rng;
    use rand_core::{RngCore, SeedableRng};

    /// The distance in units in the last place between two finite doubles of the same sign
    /// (or ±0): the difference of their ordered bit patterns.
    fn ulps(a: f64, b: f64) -> u64 {
        let key = |x: f64| {
            let b = x.to_bits() as i64;
            if b < 0 { i64::MIN - b } else { b }
        };
        key(a).abs_diff(key(b))
    }

    fn worst(f: fn(Lanes) -> Lanes, g: fn(f64) -> f64, xs: &[f64]) -> (u64, f64) {
        let mut worst = (0, f64::NAN);
        for chunk in xs.chunks(LANES) {
            let mut x = [0.0; LANES];
            x[..chunk.len()].copy_from_slice(chunk);
            let ours = f(x);
            for (l, &x) in chunk.iter().enumerate() {
                let (a, b) = (ours[l], g(x));
                assert!(
                    a.is_finite() == b.is_finite(),
                    "{x:e}: {a:e} against std's {b:e}"
                );
                let d = if b.is_finite() { ulps(a, b) } else { 0 };
                if d > worst.0 {
                    worst = (d, x);
                }
            }
        }
        worst
    }

    fn dense(lo: f64, hi: f64, n: usize) -> Vec<f64> {
        (0..=n)
            .map(|i| lo + (hi - lo) * i as f64 / n as f64)
            .collect()
    }

    /// Random doubles of random magnitude: `±2^e (1 + u)`, `e` uniform in `[e0, e1]`.
    fn log_uniform(rng: &mut ChaCha8Rng, e0: i32, e1: i32, n: usize) -> Vec<f64> {
        (0..n)
            .map(|_| {
                let r = rng.next_u64();
                let e = e0 + (r % (e1 - e0 + 1) as u64) as i32;
                let m = 1.0 + (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
                let sign = if r >> 63 == 0 { 1.0 } else { -1.0 };
                sign * m * 2f64.powi(e)
            })
            .collect()
    }

    #[test]
    fn exp_m1_and_exp_are_within_two_ulp_of_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut xs = dense(-45.0, 45.0, 2_000_000);
        xs.extend(dense(-1.0, 1.0, 1_000_000));
        xs.extend(dense(-708.0, 709.7, 500_000));
        xs.extend(log_uniform(&mut rng, -1074, 5, 1_000_000));
        // the reduction's boundaries, k ln 2 ± ln 2 / 2
        for k in -60..60 {
            for d in [-0.5, 0.5] {
                let x = (k as f64 + d) * std::f64::consts::LN_2;
                let mut y = x;
                for _ in 0..8 {
                    xs.push(y);
                    y = y.next_up();
                }
            }
        }
        let (e, at) = worst(exp_m1, f64::exp_m1, &xs);
        println!("exp_m1: at most {e} ulp from std (at {at:e})");
        assert!(e <= 2, "exp_m1: {e} ulp at {at:e}");
        let (e, at) = worst(exp, f64::exp, &xs);
        println!("exp: at most {e} ulp from std (at {at:e})");
        assert!(e <= 2, "exp: {e} ulp at {at:e}");
    }

    #[test]
    fn ln_1p_is_within_two_ulp_of_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut ys = dense(-1.0 + 1e-12, 10.0, 2_000_000);
        ys.extend(dense(-0.3, 0.42, 1_000_000));
        ys.extend(log_uniform(&mut rng, -1074, 60, 1_000_000));
        ys.extend(
            log_uniform(&mut rng, -60, -1, 1_000_000)
                .iter()
                .map(|y| -y.abs()),
        );
        // eigenvalues of B from Ψ in [−40, 40], and the far end of the range
        ys.extend(dense(-40.0, 40.0, 500_000).iter().map(|s| s.exp_m1()));
        ys.extend([f64::MAX, 1e300, -1.0 + f64::EPSILON / 2.0]);
        // the reduction's boundaries: u = 1 + y at √2·2^k
        for k in -30..30 {
            let u = std::f64::consts::SQRT_2 * 2f64.powi(k);
            let mut y = (u - 1.0).next_down().next_down();
            for _ in 0..5 {
                ys.push(y);
                y = y.next_up();
            }
        }
        ys.retain(|&y| y > -1.0);
        let (e, at) = worst(ln_1p, f64::ln_1p, &ys);
        println!("ln_1p: at most {e} ulp from std (at {at:e})");
        assert!(e <= 2, "ln_1p: {e} ulp at {at:e}");
    }

    #[test]
    fn special_points_are_exact() {
        let bits = |x: Lanes| x.map(f64::to_bits);
        let zeros = [0.0, -0.0, 0.0, -0.0];
        assert_eq!(bits(exp_m1(zeros)), bits(zeros));
        assert_eq!(bits(ln_1p(zeros)), bits(zeros));
        assert_eq!(exp([0.0; LANES]), [1.0; LANES]);
        // tiny arguments: x itself (e^x − 1 = x + x²/2, ln(1 + x) = x − x²/2 round to x)
        let tiny = [1e-300, -1e-300, 5e-324, -3e-20];
        assert_eq!(exp_m1(tiny), tiny);
        assert_eq!(ln_1p(tiny), tiny);
        let x = [1e-10, -1e-10, 1e-8, -1e-8];
        for l in 0..LANES {
            assert!(ulps(exp_m1(x)[l], x[l].exp_m1()) <= 1);
            assert!(ulps(ln_1p(x)[l], x[l].ln_1p()) <= 1);
        }
        // the far ends and non-finite values
        let e = exp_m1([-1000.0, 1000.0, f64::NEG_INFINITY, f64::INFINITY]);
        assert_eq!(e, [-1.0, f64::INFINITY, -1.0, f64::INFINITY]);
        let l = ln_1p([-1.0, f64::INFINITY, -2.0, f64::NAN]);
        assert_eq!(l[..2], [f64::NEG_INFINITY, f64::INFINITY]);
        assert!(l[2].is_nan() && l[3].is_nan());
        let n = [f64::NAN; LANES];
        assert!(exp_m1(n).iter().chain(&exp(n)).all(|x| x.is_nan()));
    }
}
