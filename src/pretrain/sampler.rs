//! What one pre-training sample is made of, drawn from a seeded generator: five frames of one
//! episode, the episodes of a batch, the in-batch shuffles that give time contrast its
//! negatives, the state-action window around a frame, and the random resized crop. Pure index
//! arithmetic: no images, no libtorch.

use crate::policy::CropBox;
use crate::rng::Rng;

/// Frames of a sample, in the authors' order: a start frame from the first 20 % of the
/// episode (index 0), an end frame from the last 20 % (1), and s0 < s1 ≤ s2 between them.
pub const S0: usize = 2;
pub const S1: usize = 3;
pub const S2: usize = 4;
pub const FRAMES: usize = 5;
/// In-batch shuffles per anchor for time contrast (R3M's `num_negatives`).
pub const SHUFFLES: usize = 3;
/// Shortest episode a sample can be drawn from.
pub const MIN_EPISODE_STEPS: usize = FRAMES;

/// One sample: an episode and five of its step indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    pub episode: usize,
    pub frames: [usize; FRAMES],
}

/// Five frames of an episode of `n ≥ 5` steps.
pub fn draw_frames(n: usize, rng: &mut Rng) -> [usize; FRAMES] {
    debug_assert!(n >= MIN_EPISODE_STEPS);
    let first = n.div_ceil(5).max(1); // the first 20 %, at least one step
    let last = (n * 4 / 5).max(first + 2).min(n - 1); // where the last 20 % begins
    let start = rng.below(0, first);
    let end = rng.below(last, n);
    let s0 = rng.below(start, end);
    let s1 = rng.below(s0 + 1, end + 1);
    let s2 = rng.below(s1, end + 1);
    [start, end, s0, s1, s2]
}

/// `batch` samples from as many different episodes (of the given lengths), so every in-batch
/// negative comes from another episode. Needs `lengths.len() ≥ batch`.
pub fn draw_batch(lengths: &[usize], batch: usize, rng: &mut Rng) -> Vec<Sample> {
    // A partial Fisher-Yates shuffle picks `batch` distinct episodes.
    let mut order: Vec<usize> = (0..lengths.len()).collect();
    (0..batch.min(order.len()))
        .map(|i| {
            let j = rng.below(i, order.len());
            order.swap(i, j);
            let episode = order[i];
            Sample { episode, frames: draw_frames(lengths[episode], rng) }
        })
        .collect()
}

/// A permutation of `0..n` that moves every index (n ≥ 2): R3M shuffles with `randperm`, whose
/// fixed points compare a frame with itself and count it as a negative; these never do.
pub fn derangement(n: usize, rng: &mut Rng) -> Vec<i64> {
    // Sattolo's algorithm: a uniformly random single cycle, which has no fixed point.
    let mut p: Vec<i64> = (0..n as i64).collect();
    for i in (1..n).rev() {
        let j = rng.below(0, i);
        p.swap(i, j);
    }
    p
}

/// The steps of the state-action window around step `t` of an `n`-step episode: t−1, t, t+1,
/// clipped to the episode.
pub fn window(t: usize, n: usize) -> [usize; 3] {
    [t.saturating_sub(1), t, (t + 1).min(n - 1)]
}

/// torchvision's `RandomResizedCrop` box: area scale in `scale`, aspect ratio log-uniform in
/// [3/4, 4/3], ten tries, then the largest centred box of an allowed ratio.
pub fn random_resized_crop(width: u32, height: u32, scale: (f64, f64), rng: &mut Rng) -> CropBox {
    let (w, h) = (f64::from(width), f64::from(height));
    let (lo, hi) = ((3.0f64 / 4.0).ln(), (4.0f64 / 3.0).ln());
    for _ in 0..10 {
        let area = w * h * (scale.0 + (scale.1 - scale.0) * rng.unit());
        let ratio = (lo + (hi - lo) * rng.unit()).exp();
        let cw = (area * ratio).sqrt().round() as u32;
        let ch = (area / ratio).sqrt().round() as u32;
        if cw > 0 && ch > 0 && cw <= width && ch <= height {
            let left = rng.below(0, (width - cw + 1) as usize) as u32;
            let top = rng.below(0, (height - ch + 1) as usize) as u32;
            return CropBox { left, top, width: cw, height: ch };
        }
    }
    let ratio = w / h;
    let (cw, ch) = if ratio < 3.0 / 4.0 {
        (width, (w / (3.0 / 4.0)).round() as u32)
    } else if ratio > 4.0 / 3.0 {
        ((h * 4.0 / 3.0).round() as u32, height)
    } else {
        (width, height)
    };
    CropBox { left: (width - cw) / 2, top: (height - ch) / 2, width: cw, height: ch }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_fall_in_their_ranges_and_order() {
        let mut rng = Rng::new(1);
        for n in [5usize, 6, 7, 10, 37, 150] {
            for _ in 0..2000 {
                let [start, end, s0, s1, s2] = draw_frames(n, &mut rng);
                assert!(start < n.div_ceil(5).max(1), "n {n}: start {start} not in the first 20 %");
                assert!(
                    end >= (n * 4 / 5).max(n.div_ceil(5) + 2).min(n - 1),
                    "n {n}: end {end} not in the last 20 %"
                );
                assert!(end < n);
                assert!(
                    start <= s0 && s0 < s1 && s1 <= s2 && s2 <= end,
                    "n {n}: {start} {s0} {s1} {s2} {end}"
                );
            }
        }
    }

    #[test]
    fn a_batch_takes_each_episode_once() {
        let mut rng = Rng::new(2);
        let lengths = vec![5, 40, 12, 9, 80, 6, 7, 30];
        for _ in 0..200 {
            let batch = draw_batch(&lengths, 6, &mut rng);
            let mut episodes: Vec<usize> = batch.iter().map(|s| s.episode).collect();
            episodes.sort();
            episodes.dedup();
            assert_eq!(episodes.len(), 6, "one episode per sample");
            assert!(batch.iter().all(|s| s.frames.iter().all(|&f| f < lengths[s.episode])));
        }
    }

    #[test]
    fn shuffles_never_pair_a_sample_with_itself() {
        let mut rng = Rng::new(3);
        for n in 2..40 {
            let p = derangement(n, &mut rng);
            let mut sorted = p.clone();
            sorted.sort();
            assert_eq!(sorted, (0..n as i64).collect::<Vec<_>>(), "a permutation");
            assert!(p.iter().enumerate().all(|(i, &j)| i as i64 != j), "no fixed point: {p:?}");
        }
    }

    #[test]
    fn windows_are_clipped_to_the_episode() {
        assert_eq!(window(0, 10), [0, 0, 1]);
        assert_eq!(window(5, 10), [4, 5, 6]);
        assert_eq!(window(9, 10), [8, 9, 9]);
    }

    #[test]
    fn crops_cover_half_to_all_of_the_frame_inside_it() {
        let mut rng = Rng::new(4);
        for _ in 0..2000 {
            let c = random_resized_crop(341, 256, (0.5, 1.0), &mut rng);
            assert!(c.left + c.width <= 341 && c.top + c.height <= 256);
            let area = f64::from(c.width * c.height) / (341.0 * 256.0);
            assert!((0.45..=1.0).contains(&area), "area share {area}");
            let ratio = f64::from(c.width) / f64::from(c.height);
            assert!((0.74..=1.34).contains(&ratio), "ratio {ratio}");
        }
    }
}
