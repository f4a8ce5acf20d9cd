//! SplitMix64, the generator behind `uniform` picks.
//!
//! The wire contract fixes the generator so that a Python reference, the npz offline mode and the
//! service all draw the same tasks from the same seed: a tiny, well-known, platform-independent
//! generator beats a library RNG whose stream may change between versions.

/// SplitMix64 (Steele, Lea & Flood 2014), exactly as in the reference implementation.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A draw in `0..n` by Lemire's multiply-shift (no modulo bias worth the name, no loop).
    /// `n` must be ≥ 1.
    pub(crate) fn index(&mut self, n: usize) -> usize {
        ((u128::from(self.next_u64()) * n as u128) >> 64) as usize
    }
}

/// `n` test values in [−0.5, 0.5) from seed `seed` (the unit tests' random embeddings).
#[cfg(test)]
pub(crate) fn test_uniforms(n: usize, seed: u64) -> Vec<f32> {
    let mut r = SplitMix64::new(seed);
    (0..n)
        .map(|_| (r.next_u64() >> 11) as f32 / (1u64 << 53) as f32 - 0.5)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_zero_matches_published_outputs() {
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(r.next_u64(), 0x06C4_5D18_8009_454F);
    }

    #[test]
    fn index_stays_in_range() {
        let mut r = SplitMix64::new(42);
        for n in 1..50 {
            for _ in 0..100 {
                assert!(r.index(n) < n);
            }
        }
    }
}
