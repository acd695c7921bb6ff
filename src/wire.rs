//! What crosses between the ROS thread and the control loop, in both directions: messages as
//! they arrived (`Received`), camera frames with their stamps, the commands the loop hands out
//! (`Outbound`), and the wall clock both stamp with. Below `ros` and `control`, so neither has
//! to import the other for its vocabulary.

use std::time::Instant;

use crate::msg;
use crate::spaces::{ImageFrame, Sight};

/// A message as it arrived: when, and its place in the sequence of accepted ones.
#[derive(Debug, Clone)]
pub struct Received<T> {
    pub msg: T,
    pub at: Instant,
    pub seq: u64,
}

/// A camera frame, or the features an encoder host made of one, with the source image's
/// header stamp: a step ages both by when the camera took the picture.
#[derive(Debug, Clone)]
pub struct StampedFrame {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub sight: Sight,
}

impl StampedFrame {
    /// A camera frame as it arrived.
    pub fn camera(stamp_ns: i64, frame_id: String, frame: ImageFrame) -> StampedFrame {
        StampedFrame { stamp_ns, frame_id, sight: Sight::Frame(std::sync::Arc::new(frame)) }
    }
}

/// What the loop asks the ROS thread to publish.
#[derive(Debug, Clone)]
pub enum Outbound {
    Twist(msg::TwistStamped),
    JointVelocities(msg::Float64MultiArray),
    Trajectory(msg::JointTrajectory),
    Pose(msg::PoseStamped),
    Gripper(msg::Float64MultiArray),
}

/// Wall-clock nanoseconds since the Unix epoch, for message stamps (0 if the clock is before it).
pub fn wall_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Log times for recordings: the wall clock as it read the first time this was called, moved on
/// by the monotonic clock since. Recorded samples are paired by log time (frames with actions),
/// so an NTP step of the wall clock mid-episode must not move some of them; message stamps keep
/// the wall clock ([`wall_ns`]).
pub fn log_ns() -> i64 {
    static ANCHOR: std::sync::OnceLock<(std::time::Instant, i64)> = std::sync::OnceLock::new();
    let (mono, wall) = *ANCHOR.get_or_init(|| (std::time::Instant::now(), wall_ns()));
    wall.saturating_add(mono.elapsed().as_nanos() as i64)
}
