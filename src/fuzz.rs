//! Fuzz-style drivers on stable Rust: seeded mutations of a corpus, run by unit tests for
//! `MCR_FUZZ_CASES` cases (a few thousand by default; docs/real-cell.md has the long run).
//! Compiled for tests only.

use std::time::{Duration, Instant};

use crate::rng::Rng;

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
                panic!("fuzz {name}: case {case} panicked; its input is in {}", saved.display());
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
