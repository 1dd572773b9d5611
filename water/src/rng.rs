//! The scene's pseudo-random numbers: SplitMix64 (Steele, Lea & Flood 2014), written out here so
//! that a seed means the same episode on every platform and every future build.

/// SplitMix64: a 64-bit state, one add and a few multiply-xorshifts per draw.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator whose sequence is determined by `seed` alone.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next 64 uniformly distributed bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1), 53 bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi] (`lo` when the range is empty).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Two independent values uniform in [-1, 1) from one draw (32 bits each): the audio noise.
    pub fn pair_pm1(&mut self) -> (f32, f32) {
        let z = self.next_u64();
        let scale = 1.0 / (1u64 << 31) as f32;
        let a = (z >> 32) as u32 as f32 * scale - 1.0;
        let b = z as u32 as f32 * scale - 1.0;
        (a, b)
    }
}

/// Derives an independent seed for sub-stream `stream` of `seed` (one SplitMix64 step of the
/// combination), so the parameter draw, the audio noise and anything added later never share
/// numbers.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    SplitMix64::new(seed ^ stream.wrapping_mul(0xD6E8_FEB8_6659_FD93)).next_u64()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_sequence_and_ranges() {
        // Reference values of SplitMix64 from seed 0 (the published test vector).
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        let mut r = SplitMix64::new(42);
        for _ in 0..10_000 {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            let (a, b) = r.pair_pm1();
            assert!((-1.0..1.0).contains(&a) && (-1.0..1.0).contains(&b));
        }
        assert_ne!(derive_seed(1, 1), derive_seed(1, 2));
        assert_ne!(derive_seed(1, 1), derive_seed(2, 1));
    }
}
