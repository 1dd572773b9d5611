//! Seeded Gaussian noise, bit-for-bit reproducible on every platform: xoshiro256** seeded through
//! SplitMix64, Box–Muller on f64 (only IEEE `ln`, `sqrt`, `sin`/`cos`; rounded to f32 at the end).

/// A xoshiro256** generator with a Box–Muller normal sampler.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Noise {
    s: [u64; 4],
    spare: Option<u64>,
}

fn splitmix(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Noise {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let s = [
            splitmix(&mut x),
            splitmix(&mut x),
            splitmix(&mut x),
            splitmix(&mut x),
        ];
        Self { s, spare: None }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let r = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        r
    }

    /// Uniform in (0, 1]: 53 random bits, never 0 (safe for `ln`).
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// One standard normal sample.
    pub fn normal(&mut self) -> f64 {
        if let Some(bits) = self.spare.take() {
            return f64::from_bits(bits);
        }
        let u1 = self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = std::f64::consts::TAU * u2;
        self.spare = Some((r * th.sin()).to_bits());
        r * th.cos()
    }

    /// Fills `out` with standard normal samples (no allocation).
    pub fn fill_normal(&mut self, out: &mut [f32]) {
        for v in out {
            *v = self.normal() as f32;
        }
    }
}

/// How an integration's initial noise is chosen each tick (`[pipeline] world_noise` /
/// `policy_noise`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseMode {
    /// A new draw from the seeded generator every tick: a sample of the learned distribution
    /// (the paper's sampling).
    #[default]
    Fresh,
    /// One draw per run (at load and at every reseed), reused every tick: the output is a
    /// fixed function of the observation, so a decision does not flicker from tick to tick
    /// with the noise, yet a run is still one sample of the distribution.
    Fixed,
    /// Zero initial noise every tick: the deterministic path from the prior's mean (for a
    /// one-dimensional flow, its median).
    Zero,
}
