//! A small deterministic random generator (PCG-XSH-RR 64/32), so that a seed gives byte-identical scenes and
//! images on every machine and with every dependency version.

/// PCG32 random generator.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

const MULTIPLIER: u64 = 6364136223846793005;
const INCREMENT: u64 = 1442695040888963407;

impl Rng {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        let mut rng = Rng { state: 0 };
        rng.next_u32();
        rng.state = rng.state.wrapping_add(seed);
        rng.next_u32();
        rng
    }

    /// An independent generator derived from this seed and a stream label (frame index, object index…).
    pub fn derive(seed: u64, stream: u64) -> Self {
        Rng::new(hash64(seed ^ hash64(stream.wrapping_add(0x9E37_79B9_7F4A_7C15))))
    }

    /// Uniform 32-bit value.
    pub fn next_u32(&mut self) -> u32 {
        let old = self.state;
        self.state = old.wrapping_mul(MULTIPLIER).wrapping_add(INCREMENT);
        let xorshifted = (((old >> 18) ^ old) >> 27) as u32;
        xorshifted.rotate_right((old >> 59) as u32)
    }

    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f64 {
        self.next_u32() as f64 / 4294967296.0
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u32() as u64 * n as u64) >> 32) as usize
    }

    /// One element of a non-empty slice.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }

    /// Standard normal sample (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(1e-300);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// A 64-bit mixing hash (SplitMix64 finaliser).
pub fn hash64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Hash of integer lattice coordinates to `[0, 1)`, for value noise.
pub fn lattice_hash(x: i64, y: i64, seed: u64) -> f32 {
    let h = hash64((x as u64).wrapping_mul(0x8DA6_B343) ^ (y as u64).wrapping_mul(0xD816_3841) ^ seed);
    (h >> 40) as f32 / (1u64 << 24) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_roughly_uniform() {
        let a: Vec<u32> = (0..5).scan(Rng::new(7), |r, _| Some(r.next_u32())).collect();
        let b: Vec<u32> = (0..5).scan(Rng::new(7), |r, _| Some(r.next_u32())).collect();
        assert_eq!(a, b);
        assert_ne!(a, (0..5).scan(Rng::new(8), |r, _| Some(r.next_u32())).collect::<Vec<_>>());
        let mut r = Rng::new(1);
        let mean = (0..10000).map(|_| r.unit()).sum::<f64>() / 10000.0;
        assert!((mean - 0.5).abs() < 0.02);
        let var = (0..10000).map(|_| r.normal().powi(2)).sum::<f64>() / 10000.0;
        assert!((var - 1.0).abs() < 0.05);
    }
}
