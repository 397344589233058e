//! Seeded, platform-independent noise.
//!
//! xoshiro256** seeded by SplitMix64; Gaussians by Box–Muller through `libm`, so the same seed
//! gives the same bits on every machine. Each sensor draws from its own stream
//! ([`Rng::stream`]), so adding draws to one sensor model never changes another's noise.

/// xoshiro256** (Blackman & Vigna).
#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
    spare: Option<f64>,
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stream ids, one per consumer of randomness.
pub mod streams {
    pub const GNSS: u64 = 1;
    pub const FLOW: u64 = 2;
    pub const MAG: u64 = 3;
    pub const ODOM: u64 = 4;
    pub const MAG_CALIBRATION: u64 = 5;
    pub const TRUTH: u64 = 6;
    /// Per-seed scenario variation ([`crate::Scenario::for_seed`]).
    pub const VARIATION: u64 = 7;
    /// The bump profile of uneven ground ([`crate::ground::GroundTilt`]).
    pub const GROUND: u64 = 8;
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let s = [
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
        ];
        Self { s, spare: None }
    }

    /// An independent stream for one consumer (see [`streams`]).
    pub fn stream(seed: u64, stream: u64) -> Self {
        let mut x = seed ^ stream.wrapping_mul(0xD6E8_FEB8_6659_FD93);
        Self::new(splitmix64(&mut x))
    }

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

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal.
    pub fn gauss(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // u1 in (0, 1] so the log is finite.
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        let r = libm::sqrt(-2.0 * libm::log(u1));
        let th = 2.0 * core::f64::consts::PI * u2;
        self.spare = Some(r * libm::sin(th));
        r * libm::cos(th)
    }

    /// Normal with standard deviation `sigma`.
    pub fn normal(&mut self, sigma: f64) -> f64 {
        sigma * self.gauss()
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }
}

/// First-order Gauss–Markov process: correlated error with time constant `tau_s` and
/// stationary standard deviation `sigma` (e.g. a GNSS float solution wandering by decimetres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussMarkov {
    pub tau_s: f64,
    pub sigma: f64,
    pub value: f64,
}

impl GaussMarkov {
    /// Starts from a draw of the stationary distribution.
    pub fn new(tau_s: f64, sigma: f64, rng: &mut Rng) -> Self {
        Self {
            tau_s,
            sigma,
            value: rng.normal(sigma),
        }
    }

    /// Advances by `dt_s` (exact discretisation).
    pub fn step(&mut self, dt_s: f64, rng: &mut Rng) -> f64 {
        if self.tau_s <= 0.0 {
            self.value = rng.normal(self.sigma);
        } else {
            let phi = libm::exp(-dt_s / self.tau_s);
            self.value = phi * self.value + rng.normal(self.sigma * libm::sqrt(1.0 - phi * phi));
        }
        self.value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_bits_and_streams_are_independent() {
        let mut a = Rng::stream(42, streams::GNSS);
        let mut b = Rng::stream(42, streams::GNSS);
        let mut c = Rng::stream(42, streams::FLOW);
        for _ in 0..100 {
            let x = a.gauss();
            assert_eq!(x.to_bits(), b.gauss().to_bits());
            assert_ne!(x.to_bits(), c.gauss().to_bits());
        }
    }

    #[test]
    fn gaussian_moments_are_right() {
        let mut r = Rng::new(7);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let x = r.normal(2.0);
            s += x;
            s2 += x * x;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.02, "{mean}");
        assert!((var - 4.0).abs() < 0.05, "{var}");
    }

    #[test]
    fn gauss_markov_keeps_its_stationary_sigma() {
        let mut r = Rng::new(3);
        let mut gm = GaussMarkov::new(5.0, 0.1, &mut r);
        let mut s2 = 0.0;
        let n = 100_000;
        for _ in 0..n {
            let v = gm.step(0.2, &mut r);
            s2 += v * v;
        }
        let sd = (s2 / n as f64).sqrt();
        assert!((sd - 0.1).abs() < 0.01, "{sd}");
    }
}
