//! Deterministic pseudo-random signals for tests and benchmarks (xorshift64), so that every crate's tests draw the
//! same reproducible values without a random-number dependency.

/// `n` values uniform in [0, 1) from `seed`.
pub fn uniform(seed: u64, n: usize) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        })
        .collect()
}

/// [`uniform`] as f32.
pub fn uniform_f32(seed: u64, n: usize) -> Vec<f32> {
    uniform(seed, n).into_iter().map(|v| v as f32).collect()
}
