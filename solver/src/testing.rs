//! Helpers shared by the unit tests.

/// Deterministic pseudo-random numbers in `[-amp, amp)` (xorshift).
pub(crate) fn noise(n: usize, seed: u64, amp: f64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            amp * ((s >> 11) as f64 / (1u64 << 52) as f64 - 1.0)
        })
        .collect()
}
