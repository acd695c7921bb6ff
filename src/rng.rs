//! The seeded generator behind every reproducible draw in mcr: the stand-in's start
//! conditions and scene variations, and pre-training's sampling and crops. SplitMix64: tiny,
//! fast, and the same sequence on every machine (the fuzz drivers' mutations, `fuzz`, too).

#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `centre ± half`.
    pub fn around(&mut self, centre: f64, half: f64) -> f64 {
        centre + half * (2.0 * self.unit() - 1.0)
    }

    /// Uniform integer in `lo..hi` (`lo` when the range is empty).
    pub fn below(&mut self, lo: usize, hi: usize) -> usize {
        if hi <= lo {
            return lo;
        }
        lo + (self.next_u64() % (hi - lo) as u64) as usize
    }

    /// Standard normal (Box-Muller).
    pub fn gaussian(&mut self) -> f64 {
        let u = self.unit().max(f64::MIN_POSITIVE);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * self.unit()).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_stay_in_their_ranges_and_repeat_from_a_seed() {
        let mut r = Rng::new(3);
        for _ in 0..1000 {
            assert!((0.0..1.0).contains(&r.unit()));
            assert!((5..9).contains(&r.below(5, 9)));
            assert!((-1.0..=3.0).contains(&r.around(1.0, 2.0)));
        }
        assert_eq!(r.below(4, 4), 4);
        assert_eq!(Rng::new(9).next_u64(), Rng::new(9).next_u64());
        let mean = (0..20_000).map(|_| r.gaussian()).sum::<f64>() / 20_000.0;
        assert!(mean.abs() < 0.05, "{mean}");
    }
}
