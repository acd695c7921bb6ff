//! The seeded generator behind every reproducible draw in mcr: the stand-in's start
//! conditions and scene variations, and pre-training's sampling and crops. SplitMix64: tiny,
//! fast, and the same sequence on every machine. For tests, also the fuzz drivers' seeded
//! mutations of a corpus (`rng::fuzz`, compiled for tests only).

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

/// Fuzz-style drivers on stable Rust: seeded mutations of a corpus, run by unit tests for
/// `MCR_FUZZ_CASES` cases (a few thousand by default; docs/real-cell.md has the long run).
#[cfg(test)]
pub mod fuzz {
    use std::time::{Duration, Instant};

    use super::Rng;

    /// Cases per driver: `MCR_FUZZ_CASES`, or `default`.
    pub fn cases(default: u64) -> u64 {
        std::env::var("MCR_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
    }

    /// One mutation of `seed`: flipped bits, overwritten bytes (often the edge values length
    /// fields hate), a truncation, a duplicated or deleted span.
    pub fn mutate(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
        let mut b = seed.to_vec();
        for _ in 0..rng.below(1, 5) {
            if b.is_empty() {
                b.push(0);
            }
            let at = rng.below(0, b.len());
            match rng.below(0, 6) {
                0 => b[at] ^= 1 << rng.below(0, 8),
                1 => b[at] = [0x00, 0x01, 0x7f, 0x80, 0xff][rng.below(0, 5)],
                2 => {
                    let end = (at + 4).min(b.len());
                    b[at..end].fill(if rng.unit() < 0.5 { 0xff } else { 0x00 });
                }
                3 => b.truncate(at),
                4 => {
                    let end = rng.below(at, b.len().min(at + 64) + 1);
                    let span = b[at..end].to_vec();
                    b.splice(at..at, span);
                }
                _ => {
                    let end = rng.below(at, b.len().min(at + 64) + 1);
                    b.drain(at..end);
                }
            }
        }
        b
    }

    /// Run `target` on `cases` mutations spread over the seeds; a panic fails the test naming
    /// the case and saving its input. Returns (cases run, how many `target` accepted, slowest).
    pub fn run(
        name: &str,
        seeds: &[Vec<u8>],
        cases: u64,
        mut target: impl FnMut(&[u8]) -> bool,
    ) -> (u64, u64, Duration) {
        let mut rng = Rng::new(0x5EED ^ name.len() as u64);
        let (mut accepted, mut slowest) = (0, Duration::ZERO);
        for case in 0..cases {
            let input = mutate(&mut rng, &seeds[case as usize % seeds.len()]);
            let started = Instant::now();
            match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| target(&input))) {
                Ok(ok) => accepted += u64::from(ok),
                Err(_) => {
                    let saved = std::env::temp_dir().join(format!("mcr-fuzz-{name}-{case}.bin"));
                    let _ = std::fs::write(&saved, &input);
                    panic!(
                        "fuzz {name}: case {case} panicked; its input is in {}",
                        saved.display()
                    );
                }
            }
            slowest = slowest.max(started.elapsed());
        }
        println!(
            "fuzz {name}: {cases} cases, {accepted} accepted, slowest {:.1} ms",
            slowest.as_secs_f64() * 1e3
        );
        (cases, accepted, slowest)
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
