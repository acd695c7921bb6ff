//! The encoder host of a split deployment (`mcr serve`): the newest camera frame its ROS thread
//! admitted → the bundle's frozen encoder → features stamped with that frame's stamp, out to the
//! robot PC, where `mcr run` applies the head and the safety filter.
//!
//! Nothing here decides about the arm: a dead, slow or wrong encoder host shows on the robot PC
//! as features that stop, age past `camera.max_age_ms` by their source stamp, or carry another
//! encoder's hash, and each holds the arm there.
//!
//! It encodes at the robot's control rate, as `mcr run` steps: the first frame that lands 0.9
//! periods or more after the last one it took (frames between are skipped; the newest wins). The
//! robot PC uses one features message a period; encoding every camera frame would keep a CPU
//! host busy with frames nobody uses, so a new scene would wait for it (on the reaction
//! benchmark, +38 ms p50 over one process that way, +29 ms with this rule: docs/split.md).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::fault::Fault;
use crate::policy::Policy;
use crate::rng::Rng;
use crate::ros::features::{self, EncoderNode};
use crate::stats::{LogLimiter, Percentiles};

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("the ROS thread of mcr serve stopped; nothing reaches the robot PC any more")]
    RosThreadDied,
}

/// What the loop did, for its summaries.
#[derive(Debug, Default)]
pub struct ServeStats {
    pub encoded: u64,
    /// Frames the encoder refused (encoding, size), or that failed in libtorch.
    pub failed: u64,
    /// Features the publish queue had no room for.
    pub dropped: u64,
    /// Features not sent because an injected fault said so (tests only).
    pub lost_by_fault: u64,
    latencies: Vec<Duration>,
}

impl ServeStats {
    /// One line: the counts so far, and frame arrival → features handed to DDS since the last
    /// summary.
    pub fn summary_and_reset(&mut self) -> String {
        let timing = Percentiles::of(&self.latencies)
            .map(|p| {
                format!("arrival to send median {:.1} ms, p90 {:.1} ms", p.median_ms, p.p90_ms)
            })
            .unwrap_or_else(|| "no frames".into());
        self.latencies.clear();
        let lost = if self.lost_by_fault > 0 {
            format!(", {} lost by the injected fault", self.lost_by_fault)
        } else {
            String::new()
        };
        format!(
            "{} frames encoded, {} failed, {} dropped{lost}; {timing}",
            self.encoded, self.failed, self.dropped
        )
    }
}

/// Encode and publish until `stop` is raised or the ROS thread dies, one frame per control
/// `period` at most. `fault`: an injected one (`features-delay`, `features-loss`; tests only).
pub fn serve(
    policy: &mut Policy,
    node: &EncoderNode,
    stop: &AtomicBool,
    period: Duration,
    summary_period: Duration,
    fault: Option<Fault>,
) -> Result<ServeStats, ServeError> {
    let mut stats = ServeStats::default();
    let mut log = LogLimiter::new(Duration::from_secs(2));
    let mut rng = Rng::new(0x5e7e);
    let mut next_summary = Instant::now() + summary_period;
    let mut after = Instant::now();
    while !stop.load(Ordering::SeqCst) {
        if !node.alive() {
            return Err(ServeError::RosThreadDied);
        }
        if Instant::now() >= next_summary {
            tracing::info!("{}", stats.summary_and_reset());
            next_summary += summary_period;
        }
        node.frames.wait_arrival(after, Instant::now() + Duration::from_millis(100));
        let Some(r) = node.frames.get() else { continue };
        if r.at < after {
            continue;
        }
        after = Instant::now() + period - period / 10;
        let (stamp_ns, camera_frame, frame) = &r.msg;
        let features = match policy.remote_features(frame) {
            Ok(f) => f,
            Err(e) => {
                stats.failed += 1;
                log.warn(
                    "encode",
                    Instant::now(),
                    &format!("frame stamped {stamp_ns} not encoded: {e}"),
                );
                continue;
            }
        };
        match fault {
            Some(Fault::FeaturesDelay { delay, jitter }) => {
                let held = rng.around(delay.as_secs_f64(), jitter.as_secs_f64());
                std::thread::sleep(Duration::from_secs_f64(held.max(0.0)));
            }
            Some(Fault::FeaturesLoss { percent }) if rng.unit() * 100.0 < f64::from(percent) => {
                stats.lost_by_fault += 1;
                continue;
            }
            _ => {}
        }
        if node.publish(features::to_message(*stamp_ns, camera_frame, &features)) {
            stats.encoded += 1;
            stats.latencies.push(r.at.elapsed());
        } else {
            stats.dropped += 1;
        }
    }
    Ok(stats)
}
