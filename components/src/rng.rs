//! A tiny deterministic random source and hash, so that every random choice (a generated scenario's bytes,
//! the optimizer's keyframe sampling) is a function of a seed alone, with no platform- or version-dependent
//! generator from a crate.

/// SplitMix64 (Steele, Lea & Flood 2014): one 64-bit state, a full period, and good enough statistics for
/// noise and layout jitter. Streams for independent purposes are made by seeding with [`mix`] of a key.
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// A stream keyed by several values, e.g. (seed, frame, object).
    pub fn keyed(parts: &[u64]) -> Self {
        Self::new(mix(parts))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        finalize(self.state)
    }

    /// Uniform in [0, 1) with 24 bits, the full precision of an f32 mantissa.
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Uniform in [0, 1) with 53 bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range_f32(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.next_f32()
    }

    /// Uniform integer in [lo, hi] (inclusive).
    pub fn range_i32(&mut self, lo: i32, hi: i32) -> i32 {
        if hi <= lo {
            return lo;
        }
        let span = (hi - lo) as u64 + 1;
        lo + (self.next_u64() % span) as i32
    }

    /// Uniform index in [0, n); 0 when n is 0.
    pub fn index(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next_u64() % n as u64) as usize }
    }

    /// True with probability p.
    pub fn chance(&mut self, p: f32) -> bool {
        p > 0.0 && self.next_f32() < p
    }

    /// Standard normal by Box–Muller (one of the pair; the other is discarded to keep streams simple).
    pub fn gaussian(&mut self) -> f32 {
        // 1 − u keeps the argument of ln in (0, 1].
        let u1 = 1.0 - self.next_f64();
        let u2 = self.next_f64();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }

    /// Poisson-distributed count with the given mean (Knuth's product method; means here are small).
    pub fn poisson(&mut self, mean: f32) -> u32 {
        // Also catches NaN.
        if mean.is_nan() || mean <= 0.0 {
            return 0;
        }
        let limit = (-(mean as f64)).exp();
        let mut product = self.next_f64();
        let mut count = 0;
        // The cap only guards against absurd means; at mean 50 the chance of reaching it is negligible.
        while product > limit && count < 1000 {
            product *= self.next_f64();
            count += 1;
        }
        count
    }
}

/// The SplitMix64 output function: a bijective avalanche of 64 bits.
pub fn finalize(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Combines values into one well-mixed key (order matters).
pub fn mix(parts: &[u64]) -> u64 {
    let mut h = 0x6A09_E667_F3BC_C908u64;
    for &p in parts {
        h = finalize(h ^ finalize(p.wrapping_add(0x9E37_79B9_7F4A_7C15)));
    }
    h
}

/// FNV-1a 64 of bytes: a stable hash for names and file contents.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A key for a string, for use in [`mix`].
pub fn key(text: &str) -> u64 {
    fnv1a(text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_keyed() {
        let a: Vec<u64> = (0..4)
            .map({
                let mut r = SplitMix64::keyed(&[1, 2, 3]);
                move |_| r.next_u64()
            })
            .collect();
        let mut r = SplitMix64::keyed(&[1, 2, 3]);
        assert!(a.iter().all(|&v| v == r.next_u64()));
        assert_ne!(mix(&[1, 2, 3]), mix(&[1, 3, 2]));
    }

    #[test]
    fn moments_are_right() {
        let mut r = SplitMix64::new(42);
        let n = 20000;
        let mean_u: f64 = (0..n).map(|_| r.next_f32() as f64).sum::<f64>() / n as f64;
        assert!((mean_u - 0.5).abs() < 0.01, "{mean_u}");
        let g: Vec<f64> = (0..n).map(|_| r.gaussian() as f64).collect();
        let mean = g.iter().sum::<f64>() / n as f64;
        let var = g.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "{mean} {var}");
        let p: f64 = (0..n).map(|_| r.poisson(0.7) as f64).sum::<f64>() / n as f64;
        assert!((p - 0.7).abs() < 0.03, "{p}");
        for _ in 0..1000 {
            let v = r.range_i32(-2, 2);
            assert!((-2..=2).contains(&v));
        }
    }
}
