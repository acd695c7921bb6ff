//! The fixed-rate control step: newest image + newest joint state → observation → actor →
//! safety filter → command, with the watchdog that stops the arm when a stream goes stale.
//!
//! Time is passed in (`step(now, …)`), so the real cell, the stand-in and replay drive the same
//! code and tests are deterministic. This file knows nothing of DDS: `ros` fills the inputs and
//! sends the outputs.

use std::time::{Duration, Instant};

use nalgebra::Isometry3;

use crate::config::OutputInterface;
use crate::msg;
use crate::robot::joints::JointMap;
use crate::robot::kinematics;
use crate::robot::safety::{SafeCommand, SafetyFilter};
use crate::ros::{Outbound, Received, StampedFrame};
use crate::spaces::{Action, Observation};
use crate::stats::Percentiles;

/// Whatever turns an observation into an action: the learned policy, or a scripted stand-in.
pub trait Actor {
    fn act(&mut self, obs: &Observation) -> Result<Action, String>;
}

impl Actor for crate::policy::Policy {
    fn act(&mut self, obs: &Observation) -> Result<Action, String> {
        crate::policy::Policy::act(self, obs).map_err(|e| e.to_string())
    }
}

/// Why a step commanded zero motion.
#[derive(Debug, Clone, PartialEq)]
pub enum Hold {
    NoImage,
    NoJoints,
    StaleImage { age_ms: u128 },
    StaleJoints { age_ms: u128 },
    BadJoints(String),
    Actor(String),
    Unsafe(String),
}

impl Hold {
    /// One key per kind, for rate-limited logs and counts.
    pub fn key(&self) -> &'static str {
        match self {
            Hold::NoImage => "no-image",
            Hold::NoJoints => "no-joints",
            Hold::StaleImage { .. } => "stale-image",
            Hold::StaleJoints { .. } => "stale-joints",
            Hold::BadJoints(_) => "bad-joints",
            Hold::Actor(_) => "actor",
            Hold::Unsafe(_) => "unsafe",
        }
    }
}

/// The limits and topics the step needs.
#[derive(Debug, Clone)]
pub struct StepConfig {
    pub period: Duration,
    pub max_image_age: Duration,
    pub max_joint_age: Duration,
    pub image_topic: String,
    pub joints_topic: String,
}

impl std::fmt::Display for Hold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Hold::NoImage => write!(f, "no image has arrived yet"),
            Hold::NoJoints => write!(f, "no joint state has arrived yet"),
            Hold::StaleImage { age_ms } => write!(f, "the newest image is {age_ms} ms old"),
            Hold::StaleJoints { age_ms } => write!(f, "the newest joint state is {age_ms} ms old"),
            Hold::BadJoints(e) => write!(f, "joint state rejected: {e}"),
            Hold::Actor(e) => write!(f, "the policy failed: {e}"),
            Hold::Unsafe(e) => write!(f, "the safety filter refused: {e}"),
        }
    }
}

/// What one step produced.
#[derive(Debug, Clone)]
pub struct StepOutput {
    pub command: SafeCommand,
    /// `None` when the command is the actor's (filtered); otherwise why the arm holds still.
    pub hold: Option<Hold>,
    pub image_age: Option<Duration>,
    pub inference: Option<Duration>,
}

pub struct ControlStep<A: Actor> {
    actor: A,
    filter: SafetyFilter,
    joint_map: JointMap,
    config: StepConfig,
    last_pose: Isometry3<f64>,
}

impl<A: Actor> ControlStep<A> {
    pub fn new(actor: A, filter: SafetyFilter, joint_map: JointMap, config: StepConfig) -> Self {
        ControlStep { actor, filter, joint_map, config, last_pose: Isometry3::identity() }
    }

    /// The actor, to hand it what it acts on next (teleop's keys).
    pub fn actor_mut(&mut self) -> &mut A {
        &mut self.actor
    }

    /// The flange pose from the last joint state read.
    pub fn last_pose(&self) -> Isometry3<f64> {
        self.last_pose
    }

    fn hold(&self, hold: Hold) -> StepOutput {
        StepOutput { command: SafeCommand::zero(self.last_pose), hold: Some(hold), image_age: None, inference: None }
    }

    /// One control step at `now`.
    pub fn step(&mut self, now: Instant, image: Option<&Received<StampedFrame>>, joints: Option<&Received<msg::JointState>>) -> StepOutput {
        let Some(joints) = joints else { return self.hold(Hold::NoJoints) };
        let reading = match self.joint_map.read(&joints.msg) {
            Ok(r) => r,
            Err(e) => return self.hold(Hold::BadJoints(e.to_string())),
        };
        let pose = kinematics::forward(&reading.positions_rad);
        self.last_pose = pose;
        let joint_age = now.saturating_duration_since(joints.at);
        if joint_age > self.config.max_joint_age {
            return self.hold(Hold::StaleJoints { age_ms: joint_age.as_millis() });
        }
        let Some(image) = image else { return self.hold(Hold::NoImage) };
        let image_age = now.saturating_duration_since(image.at);
        if image_age > self.config.max_image_age {
            return self.hold(Hold::StaleImage { age_ms: image_age.as_millis() });
        }
        let obs = Observation { image: image.msg.frame.clone(), proprio: kinematics::proprio(&reading.positions_rad, reading.gripper.unwrap_or(0.0)) };
        let started = Instant::now();
        let action = match self.actor.act(&obs) {
            Ok(a) => a,
            Err(e) => return self.hold(Hold::Actor(e)),
        };
        let inference = started.elapsed();
        match self.filter.filter(&action, &reading.positions_rad, self.config.period.as_secs_f64()) {
            Ok(command) => StepOutput { command, hold: None, image_age: Some(image_age), inference: Some(inference) },
            Err(stop) => StepOutput { inference: Some(inference), ..self.hold(Hold::Unsafe(stop.to_string())) },
        }
    }
}

/// The messages that carry a command on the configured interface, stamped `stamp_ns`.
pub fn to_outbound(cmd: &SafeCommand, interface: OutputInterface, frame_id: &str, stamp_ns: i64, gripper_closed_rad: f64) -> Vec<Outbound> {
    let header = msg::Header { stamp: msg::Time::from_nanos(stamp_ns), frame_id: frame_id.to_owned() };
    let v = |x: &nalgebra::Vector3<f64>| msg::Vector3 { x: x.x, y: x.y, z: x.z };
    let mut out = vec![match interface {
        OutputInterface::Twist => Outbound::Twist(msg::TwistStamped {
            header,
            twist: msg::Twist { linear: v(&cmd.linear_m_s), angular: v(&cmd.angular_rad_s) },
        }),
        OutputInterface::JointVelocity => Outbound::JointVelocities(msg::Float64MultiArray::vector("joints", cmd.joint_velocities_rad_s.to_vec())),
        OutputInterface::Pose => Outbound::Pose(msg::PoseStamped { header, pose: msg::Pose::from(&cmd.target_in_base) }),
    }];
    if let Some(g) = cmd.gripper {
        out.push(Outbound::Gripper(msg::Float64MultiArray::vector("gripper", vec![g * gripper_closed_rad])));
    }
    out
}

/// How commands leave the loop.
#[derive(Debug, Clone)]
pub struct OutputSettings {
    pub interface: OutputInterface,
    pub frame_id: String,
    pub gripper_closed_rad: f64,
    pub summary_period: Duration,
}

/// What one iteration of [`run_loop`] did, for callers that measure it.
#[derive(Debug, Clone)]
pub struct StepRecord {
    pub started: Instant,
    /// The stamp put on the step's command.
    pub stamp_ns: i64,
    /// When the image the step used arrived.
    pub image_at: Option<Instant>,
    pub inference: Option<Duration>,
    pub held: bool,
}

/// Wall-clock nanoseconds, for message stamps.
pub fn wall_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
}

/// Run the control step at its period on the ROS link until `stop` is set (or `max_steps`
/// steps), then send a zero command. Logs holds when they start and end, and a timing summary
/// every `summary_period` and at the end.
pub fn run_loop<A: Actor>(
    control: &mut ControlStep<A>,
    link: &crate::ros::RosLink,
    out: &OutputSettings,
    stop: &std::sync::atomic::AtomicBool,
    max_steps: Option<u64>,
    mut on_step: impl FnMut(&StepRecord),
) -> LoopStats {
    use std::sync::atomic::Ordering;
    let period = control.config.period;
    let mut stats = LoopStats::default();
    let mut total = LoopStats::default();
    let mut log = crate::stats::LogLimiter::new(Duration::from_secs(2));
    let mut last_summary = Instant::now();
    let mut holding = false;
    let mut last_tick: Option<Instant> = None;
    let mut pacer = Pacer::new(period);
    let mut steps = 0u64;
    while !stop.load(Ordering::SeqCst) && max_steps.is_none_or(|m| steps < m) {
        let now = Instant::now();
        let image = link.images.get();
        let result = control.step(now, image.as_deref(), link.joints.get().as_deref());
        let stamp_ns = wall_ns();
        for m in to_outbound(&result.command, out.interface, &out.frame_id, stamp_ns, out.gripper_closed_rad) {
            link.send(m);
        }
        on_step(&StepRecord { started: now, stamp_ns, image_at: image.map(|i| i.at), inference: result.inference, held: result.hold.is_some() });
        match (&result.hold, holding) {
            (Some(h), false) => {
                tracing::warn!("holding still: {h}; check {} and {}", control.config.image_topic, control.config.joints_topic);
                holding = true;
            }
            (Some(h), true) => log.warn(h.key(), now, &format!("still holding: {h}")),
            (None, true) => {
                tracing::info!("streams fresh again; resuming motion");
                holding = false;
            }
            (None, false) => {}
        }
        let dt = last_tick.map(|t| now - t);
        stats.record(&result, dt, period);
        total.record(&result, dt, period);
        last_tick = Some(now);
        steps += 1;
        if now.duration_since(last_summary) >= out.summary_period {
            tracing::info!("{}; {}", stats.summary_and_reset(), link.counters.summary());
            last_summary = now;
        }
        if pacer.wait() {
            stats.overruns += 1;
            total.overruns += 1;
        }
    }
    tracing::info!("stopping: sending a zero command");
    send_zero(link, control.last_pose, out);
    total
}

/// Queue a zero command (the gripper left alone) at once: stops, emergency stops, exits.
pub fn send_zero(link: &crate::ros::RosLink, pose: Isometry3<f64>, out: &OutputSettings) {
    for m in to_outbound(&SafeCommand::zero(pose), out.interface, &out.frame_id, wall_ns(), out.gripper_closed_rad) {
        link.send(m);
    }
}

/// Fixed-rate pacing: sleeps to the next tick; a tick already past is an overrun, and the
/// schedule restarts from now rather than racing to catch up.
pub struct Pacer {
    next: Instant,
    period: Duration,
}

impl Pacer {
    pub fn new(period: Duration) -> Pacer {
        Pacer { next: Instant::now(), period }
    }

    /// Wait for the next tick; true when this one overran.
    pub fn wait(&mut self) -> bool {
        self.next += self.period;
        let now = Instant::now();
        if self.next > now {
            std::thread::sleep(self.next - now);
            false
        } else {
            self.next = now;
            true
        }
    }
}

/// Per-step timing, summarised every few seconds and at exit.
#[derive(Debug, Default)]
pub struct LoopStats {
    pub image_age: Vec<Duration>,
    pub inference: Vec<Duration>,
    pub period: Vec<Duration>,
    pub jitter: Vec<Duration>,
    pub holds: std::collections::BTreeMap<&'static str, u64>,
    pub overruns: u64,
    pub steps: u64,
}

impl LoopStats {
    pub fn record(&mut self, out: &StepOutput, period: Option<Duration>, nominal: Duration) {
        self.steps += 1;
        if let Some(a) = out.image_age {
            self.image_age.push(a);
        }
        if let Some(i) = out.inference {
            self.inference.push(i);
        }
        if let Some(p) = period {
            self.period.push(p);
            self.jitter.push(p.abs_diff(nominal));
        }
        if let Some(h) = &out.hold {
            *self.holds.entry(h.key()).or_default() += 1;
        }
    }

    /// One line for the log, then start over.
    pub fn summary_and_reset(&mut self) -> String {
        let fmt = |name: &str, v: &[Duration]| match Percentiles::of(v) {
            Some(p) => format!("{name} p50 {:.1} / p99 {:.1} ms", p.median_ms, p.p99_ms),
            None => format!("{name} -"),
        };
        let holds = if self.holds.is_empty() { "none".to_owned() } else { format!("{:?}", self.holds) };
        let line = format!(
            "{} steps: {}, {}, {}, {}; holds {holds}; overruns {}",
            self.steps,
            fmt("image age", &self.image_age),
            fmt("inference", &self.inference),
            fmt("period", &self.period),
            fmt("jitter", &self.jitter),
            self.overruns
        );
        *self = LoopStats::default();
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::safety::Workspace;
    use crate::spaces::{ImageFrame, JOINT_NAMES};
    use nalgebra::Vector3;

    struct Constant(Action);
    impl Actor for Constant {
        fn act(&mut self, _: &Observation) -> Result<Action, String> {
            Ok(self.0)
        }
    }

    fn step_fn() -> ControlStep<Constant> {
        let limits = crate::robot::safety::test_limits();
        let action = Action { delta_position_m: Vector3::new(0.01, 0.0, 0.0), delta_rotation_rad: Vector3::zeros(), gripper: 1.0 };
        ControlStep::new(
            Constant(action),
            SafetyFilter::new(limits, Workspace { min_m: [-2.0; 3], max_m: [2.0; 3], tool_length_m: 0.0 }),
            JointMap { gripper_joint: "g".into(), gripper_closed_rad: 0.8, ignored: vec![] },
            StepConfig {
                period: Duration::from_millis(100),
                max_image_age: Duration::from_millis(200),
                max_joint_age: Duration::from_millis(50),
                image_topic: "/img".into(),
                joints_topic: "/joint_states".into(),
            },
        )
    }

    fn joints(at: Instant, q2: f64) -> Received<msg::JointState> {
        let m = msg::JointState {
            name: JOINT_NAMES.iter().map(|s| s.to_string()).collect(),
            position: vec![0.0, -1.57, q2, -1.57, -1.57, 0.0],
            ..Default::default()
        };
        Received { msg: m, at, seq: 0 }
    }

    fn image(at: Instant) -> Received<StampedFrame> {
        Received { msg: StampedFrame { stamp_ns: 0, frame_id: "cam".into(), frame: ImageFrame::rgb8(4, 4, vec![0; 48]) }, at, seq: 0 }
    }

    #[test]
    fn fresh_streams_give_the_filtered_action() {
        let t0 = Instant::now();
        let out = step_fn().step(t0 + Duration::from_millis(10), Some(&image(t0)), Some(&joints(t0, 1.57)));
        assert_eq!(out.hold, None);
        assert!((out.command.linear_m_s - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn stale_or_missing_streams_hold_still() {
        let t0 = Instant::now();
        let mut s = step_fn();
        let late = t0 + Duration::from_millis(300);
        let out = s.step(late, Some(&image(t0)), Some(&joints(late, 1.57)));
        assert_eq!(out.hold, Some(Hold::StaleImage { age_ms: 300 }));
        assert!(out.command.is_zero() && out.command.gripper.is_none());
        let out = s.step(late, Some(&image(late)), Some(&joints(t0, 1.57)));
        assert_eq!(out.hold, Some(Hold::StaleJoints { age_ms: 300 }));
        assert_eq!(s.step(t0, None, Some(&joints(t0, 1.57))).hold, Some(Hold::NoImage));
        assert_eq!(s.step(t0, Some(&image(t0)), None).hold, Some(Hold::NoJoints));
        // Fresh again: motion resumes.
        assert_eq!(s.step(late, Some(&image(late)), Some(&joints(late, 1.57))).hold, None);
    }

    #[test]
    fn nan_joints_hold_still() {
        let t0 = Instant::now();
        let out = step_fn().step(t0, Some(&image(t0)), Some(&joints(t0, f64::NAN)));
        assert!(matches!(out.hold, Some(Hold::BadJoints(_))));
        assert!(out.command.is_zero());
    }

    #[test]
    fn outbound_messages_follow_the_interface() {
        let t0 = Instant::now();
        let out = step_fn().step(t0, Some(&image(t0)), Some(&joints(t0, 1.57)));
        let msgs = to_outbound(&out.command, OutputInterface::Twist, "base_link", 1_500_000_000, 0.8);
        match &msgs[..] {
            [Outbound::Twist(t), Outbound::Gripper(g)] => {
                assert_eq!(t.header.frame_id, "base_link");
                assert_eq!(t.header.stamp, msg::Time { sec: 1, nanosec: 500_000_000 });
                assert!((t.twist.linear.x - 0.1).abs() < 1e-9);
                assert!((g.data[0] - 0.8).abs() < 1e-12);
            }
            other => panic!("unexpected messages {other:?}"),
        }
        match &to_outbound(&out.command, OutputInterface::JointVelocity, "base_link", 0, 0.8)[0] {
            Outbound::JointVelocities(m) => {
                assert_eq!(m.data, out.command.joint_velocities_rad_s.to_vec());
                assert_eq!(m.layout.dim[0].size, 6);
            }
            other => panic!("unexpected {other:?}"),
        }
        match &to_outbound(&out.command, OutputInterface::Pose, "base_link", 0, 0.8)[0] {
            Outbound::Pose(p) => {
                let t = out.command.target_in_base.translation;
                assert!((p.pose.position.x - t.x).abs() < 1e-12 && (p.pose.position.z - t.z).abs() < 1e-12);
            }
            other => panic!("unexpected {other:?}"),
        }
        let zero = SafeCommand::zero(Isometry3::identity());
        assert_eq!(to_outbound(&zero, OutputInterface::JointVelocity, "base_link", 0, 0.8).len(), 1, "a hold leaves the gripper alone");
    }
}
