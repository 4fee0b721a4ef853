//! Small deterministic generators shared across the crate: SplitMix64 (seeded streams for
//! surface sampling, weight initialisation and random camera sets) and 64-bit FNV-1a (content
//! hashes of meshes and cache payloads, per-tensor seed mixing). Both are specified bit for bit,
//! so results are the same on every machine.

/// SplitMix64 (Steele et al. 2014): the state advances by 0x9E3779B97F4A7C15 and the output is
/// the standard mix; uniforms are the top 53 bits / 2^53.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }
    /// The current state: `SplitMix64::new(g.state())` continues the stream exactly (checkpoints).
    pub fn state(&self) -> u64 {
        self.0
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    /// Moves the stream `n` outputs ahead, as `n` calls of `next_u64` would (data-parallel
    /// ranks skip the draws of the others).
    pub fn skip(&mut self, n: u64) {
        self.0 = self.0.wrapping_add(n.wrapping_mul(0x9E3779B97F4A7C15));
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// 64-bit FNV-1a.
pub struct Fnv1a(u64);

impl Default for Fnv1a {
    fn default() -> Self {
        Fnv1a(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv1a {
    pub fn update(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    pub fn finish(&self) -> u64 {
        self.0
    }
}
