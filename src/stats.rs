//! Latency statistics: percentiles over a run of samples, as benchmarks and loop reports print them.

use std::time::Duration;

/// Summary of a set of durations, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Percentiles {
    pub count: usize,
    pub median_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles; `None` for no samples.
    pub fn of(samples: &[Duration]) -> Option<Percentiles> {
        if samples.is_empty() {
            return None;
        }
        let mut ms: Vec<f64> = samples.iter().map(|d| d.as_secs_f64() * 1e3).collect();
        ms.sort_by(f64::total_cmp);
        let rank =
            |p: f64| ms[((p / 100.0 * ms.len() as f64).ceil() as usize).clamp(1, ms.len()) - 1];
        Some(Percentiles {
            count: ms.len(),
            median_ms: rank(50.0),
            p90_ms: rank(90.0),
            p99_ms: rank(99.0),
            max_ms: ms[ms.len() - 1],
        })
    }
}

/// Logs a warning per key at most once per interval, saying how many were held back.
pub struct LogLimiter {
    interval: Duration,
    seen: std::collections::HashMap<&'static str, (std::time::Instant, u64)>,
}

impl LogLimiter {
    pub fn new(interval: Duration) -> Self {
        LogLimiter { interval, seen: Default::default() }
    }

    /// Warn about `key` now, unless it was warned about within the interval (then count it).
    pub fn warn(&mut self, key: &'static str, now: std::time::Instant, message: &str) {
        match self.seen.get_mut(key) {
            Some((last, held)) if now.duration_since(*last) < self.interval => *held += 1,
            Some((last, held)) => {
                if *held > 0 {
                    tracing::warn!("{message} (and {held} more like it since the last report)");
                } else {
                    tracing::warn!("{message}");
                }
                *last = now;
                *held = 0;
            }
            None => {
                tracing::warn!("{message}");
                self.seen.insert(key, (now, 0));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank() {
        let s: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        let p = Percentiles::of(&s).expect("non-empty");
        assert_eq!((p.median_ms, p.p90_ms, p.p99_ms, p.max_ms), (50.0, 90.0, 99.0, 100.0));
        assert_eq!(Percentiles::of(&[]), None);
    }
}
