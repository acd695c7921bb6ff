//! The control step: newest image + newest joint state → observation → actor → safety filter →
//! command, with the watchdog that stops the arm when a stream goes stale. The messages a
//! command becomes on each output interface are `outbound`'s; the loop around it is `runtime`.
//!
//! Time is passed in (`step(now, …)`), so the real cell, the stand-in and replay drive the same
//! code and tests are deterministic. This file knows nothing of DDS: `ros` fills the inputs and
//! sends the outputs.

mod outbound;
pub mod runtime;

pub use outbound::{stop_outbound, to_outbound, trajectory, OutputSettings};

use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;

use crate::fault::Fault;
use crate::msg;
use crate::robot::homing::HomeMotion;
use crate::robot::joints::{JointError, JointMap};
use crate::robot::kinematics;
use crate::robot::safety::{SafeCommand, SafetyFilter, StopReason};
use crate::spaces::{Action, Observation, Sight};
use crate::wire::{Received, StampedFrame};

/// Why an actor produced no action.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    /// The actor's own input (keys, a script, recorded actions) had nothing for this step.
    #[error("{0}")]
    NoInput(&'static str),
}

/// Whatever turns an observation into an action: the learned policy, the keyboard, a script.
pub trait Actor {
    fn act(&mut self, obs: &Observation) -> Result<Action, ActorError>;
}

impl Actor for crate::policy::Policy {
    fn act(&mut self, obs: &Observation) -> Result<Action, ActorError> {
        Ok(crate::policy::Policy::act(self, obs)?)
    }
}

/// An actor that, while a return home is on (`homing`), drives the arm home instead of asking
/// `inner`: between episodes on a real cell, through the same filter as every command.
pub struct Homeward<A> {
    pub inner: A,
    motion: HomeMotion,
    period_s: f64,
    pub homing: bool,
}

impl<A> Homeward<A> {
    pub fn new(inner: A, motion: HomeMotion, period: Duration) -> Homeward<A> {
        Homeward { inner, motion, period_s: period.as_secs_f64(), homing: false }
    }

    pub fn motion(&self) -> &HomeMotion {
        &self.motion
    }
}

impl<A: Actor> Actor for Homeward<A> {
    fn act(&mut self, obs: &Observation) -> Result<Action, ActorError> {
        if self.homing {
            Ok(self.motion.action(&obs.proprio.joint_positions_rad, self.period_s))
        } else {
            self.inner.act(obs)
        }
    }
}

/// Why a step commanded zero motion.
#[derive(Debug)]
pub enum Hold {
    NoImage,
    NoJoints,
    StaleImage {
        age_ms: u128,
    },
    /// By its header stamp against this PC's clock (beyond the clock tolerance).
    StaleImageStamp {
        age_ms: i64,
    },
    /// Features from an encoder host, aged by their source image's stamp: the camera, the
    /// network both ways and the remote encoder together took longer than `camera.max_age_ms`.
    StaleFeatures {
        age_ms: i64,
    },
    /// The image was fresh when the actor started, but not when it finished.
    StaleAfterInference {
        age_ms: u128,
    },
    StaleJoints {
        age_ms: u128,
    },
    /// A new joint-state message whose stamp is not newer than the last accepted one (a relay
    /// republishing a cached state, a `ros2 topic pub` of a fixed message), or whose stamp is too
    /// old or ahead of this PC's clock.
    JointStamp(JointStampFault),
    BadJoints(JointError),
    /// The joint state lacks the gripper's knuckle (and no gripper state came on a topic of
    /// its own): the gripper's state is unknown.
    NoGripper {
        joint: String,
    },
    /// The gripper's own joint-state stream (`joints.gripper_topic`) is stale or refused.
    Gripper(GripperHold),
    Actor(ActorError),
    Unsafe(StopReason),
    /// Latched by the operator; only they release it.
    EmergencyStop,
}

impl Hold {
    /// One key per kind, for rate-limited logs and counts.
    pub fn key(&self) -> &'static str {
        match self {
            Hold::NoImage => "no-image",
            Hold::NoJoints => "no-joints",
            Hold::StaleImage { .. } => "stale-image",
            Hold::StaleImageStamp { .. } => "stale-image-stamp",
            Hold::StaleFeatures { .. } => "stale-features",
            Hold::StaleAfterInference { .. } => "stale-after-inference",
            Hold::StaleJoints { .. } => "stale-joints",
            Hold::JointStamp(_) => "joint-stamp",
            Hold::BadJoints(_) => "bad-joints",
            Hold::NoGripper { .. } => "no-gripper",
            Hold::Gripper(_) => "gripper-state",
            Hold::Actor(_) => "actor",
            Hold::Unsafe(_) => "unsafe",
            Hold::EmergencyStop => "emergency-stop",
        }
    }
}

impl Hold {
    /// Whether the camera or joint streams are why (rather than the actor, the filter or the
    /// operator), so that is where to look.
    pub fn blames_streams(&self) -> bool {
        matches!(
            self,
            Hold::NoImage
                | Hold::NoJoints
                | Hold::StaleImage { .. }
                | Hold::StaleImageStamp { .. }
                | Hold::StaleFeatures { .. }
                | Hold::StaleJoints { .. }
                | Hold::JointStamp(_)
                | Hold::BadJoints(_)
                | Hold::NoGripper { .. }
                | Hold::Gripper(_)
        )
    }
}

impl std::fmt::Display for Hold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Hold::NoImage => write!(f, "no image has arrived yet"),
            Hold::NoJoints => write!(f, "no joint state has arrived yet"),
            Hold::StaleImage { age_ms } => write!(f, "the newest image is {age_ms} ms old"),
            Hold::StaleImageStamp { age_ms } => {
                write!(f, "the newest image's stamp is {age_ms} ms old by this PC's clock (a camera clock behind, or a frozen driver)")
            }
            Hold::StaleFeatures { age_ms } => write!(
                f,
                "the newest features answer an image taken {age_ms} ms ago by this PC's clock (camera, network, encoder host, network; or the clocks disagree)"
            ),
            Hold::StaleAfterInference { age_ms } => write!(f, "the image was {age_ms} ms old once the actor had answered; its action is not sent"),
            Hold::StaleJoints { age_ms } => write!(f, "the newest joint state is {age_ms} ms old"),
            Hold::JointStamp(fault) => write!(f, "joint state refused by its stamp: {fault}"),
            Hold::BadJoints(e) => write!(f, "joint state rejected: {e}"),
            Hold::NoGripper { joint } => write!(f, "the joint state has no {joint:?}: the gripper's state is unknown (the gripper keeps its last command)"),
            Hold::Gripper(h) => write!(f, "the gripper's own joint state: {h} (the gripper keeps its last command)"),
            Hold::Actor(e) => write!(f, "the actor failed: {e}"),
            Hold::Unsafe(e) => write!(f, "the safety filter refused: {e}"),
            Hold::EmergencyStop => write!(f, "EMERGENCY STOP (latched until the operator resumes)"),
        }
    }
}

/// Why the gripper's own joint-state stream holds the arm.
#[derive(Debug)]
pub enum GripperHold {
    Stale { age_ms: u128 },
    Stamp(JointStampFault),
    Bad(JointError),
}

impl std::fmt::Display for GripperHold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GripperHold::Stale { age_ms } => write!(f, "the newest is {age_ms} ms old"),
            GripperHold::Stamp(fault) => write!(f, "refused by its stamp: {fault}"),
            GripperHold::Bad(e) => write!(f, "rejected: {e}"),
        }
    }
}

/// Why a stream's newest message is not fresh.
enum Staleness {
    /// By arrival, in ms.
    Arrival(u128),
    Stamp(JointStampFault),
}

/// One stream's freshness, by arrival and by header stamp: the last message accepted (its
/// sequence number and stamp), which the next new one must be stamped after.
#[derive(Debug, Default)]
struct Freshness {
    accepted: Option<(u64, i64)>,
}

impl Freshness {
    /// Whether `m` is fresh at `now` within `max_age` (and the clock `tolerance` for its stamp);
    /// a fresh one is accepted.
    fn check(
        &mut self,
        now: Now,
        m: &Received<msg::JointState>,
        max_age: Duration,
        tolerance: Duration,
    ) -> Result<(), Staleness> {
        let age = now.mono.saturating_duration_since(m.at);
        if age > max_age {
            return Err(Staleness::Arrival(age.as_millis()));
        }
        let stamp_ns = m.msg.header.stamp.as_nanos();
        match self.accepted {
            // The same message as last time, seen again: its age by arrival decides.
            Some((seq, _)) if seq == m.seq => {}
            Some((_, last)) if stamp_ns == last => {
                return Err(Staleness::Stamp(JointStampFault::Repeated { stamp_ns }))
            }
            Some((_, last)) if stamp_ns < last => {
                return Err(Staleness::Stamp(JointStampFault::Older {
                    by_ms: (last - stamp_ns) / 1_000_000,
                }))
            }
            _ => {}
        }
        let tolerance = tolerance.as_nanos() as i64;
        let age_ns = now.wall_ns.saturating_sub(stamp_ns);
        if age_ns > max_age.as_nanos() as i64 + tolerance {
            return Err(Staleness::Stamp(JointStampFault::Stale { age_ms: age_ns / 1_000_000 }));
        }
        if -age_ns > tolerance {
            return Err(Staleness::Stamp(JointStampFault::Future {
                ahead_ms: -age_ns / 1_000_000,
            }));
        }
        self.accepted = Some((m.seq, stamp_ns));
        Ok(())
    }
}

/// What is wrong with a joint state's header stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointStampFault {
    /// A new message with the stamp of the last accepted one: a repeat, not a new reading.
    Repeated { stamp_ns: i64 },
    /// A new message stamped before the last accepted one.
    Older { by_ms: i64 },
    /// Older than `joints.max_age_ms` plus the clock tolerance by this PC's clock.
    Stale { age_ms: i64 },
    /// Ahead of this PC's clock by more than the clock tolerance.
    Future { ahead_ms: i64 },
}

impl std::fmt::Display for JointStampFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            JointStampFault::Repeated { stamp_ns } => {
                write!(f, "a new message repeats the stamp {stamp_ns} ns of the last one (a relay or a fixed publisher, not the driver's live state)")
            }
            JointStampFault::Older { by_ms } => write!(f, "stamped {by_ms} ms before the last accepted one (stamps must increase)"),
            JointStampFault::Stale { age_ms } => write!(f, "the stamp is {age_ms} ms old by this PC's clock (a frozen driver, or a clock behind)"),
            JointStampFault::Future { ahead_ms } => write!(f, "the stamp is {ahead_ms} ms ahead of this PC's clock (the clocks disagree)"),
        }
    }
}

/// The newest message of each stream a step reads.
#[derive(Debug, Clone, Copy, Default)]
pub struct Streams<'a> {
    pub image: Option<&'a Received<StampedFrame>>,
    pub joints: Option<&'a Received<msg::JointState>>,
    /// The gripper's own joint state (`joints.gripper_topic`), where it has one.
    pub gripper: Option<&'a Received<msg::JointState>>,
}

/// The limits and topics the step needs.
#[derive(Debug, Clone)]
pub struct StepConfig {
    pub period: Duration,
    /// What starts a step on the wall-clock link (in-process episodes step on simulated time).
    pub trigger: crate::config::Trigger,
    pub max_image_age: Duration,
    pub max_joint_age: Duration,
    /// The gripper's own joint-state stream, where it has one (`joints.gripper_topic`).
    pub max_gripper_age: Duration,
    /// Clock offset allowed between the camera's or the driver's PC and this one, on top of
    /// `max_image_age` and `max_joint_age`.
    pub clock_tolerance: Duration,
    pub image_topic: String,
    pub joints_topic: String,
    /// The image slot carries an encoder host's features (split deployment): a frame-triggered
    /// step also takes those that landed early, one period after the last step, since they come
    /// at the host's pace and jitter by its inference time (`runtime::Paced::Features`).
    pub remote_features: bool,
}

impl StepConfig {
    /// The limits a launch config sets, for the stream on `image_topic` (camera frames, or an
    /// encoder host's features where `remote_features`).
    pub fn for_config(
        c: &crate::config::RobotConfig,
        image_topic: String,
        remote_features: bool,
    ) -> StepConfig {
        StepConfig {
            period: Duration::from_secs_f64(1.0 / c.control.rate_hz),
            trigger: c.control.trigger,
            max_image_age: Duration::from_millis(c.camera.max_age_ms),
            max_joint_age: Duration::from_millis(c.joints.max_age_ms),
            max_gripper_age: Duration::from_millis(c.joints.gripper_max_age_ms),
            clock_tolerance: Duration::from_millis(c.camera.clock_tolerance_ms),
            image_topic,
            joints_topic: c.joints.topic.clone(),
            remote_features,
        }
    }
}

/// The two clocks a step reads, passed in: monotonic for ages by arrival, wall for stamps.
#[derive(Debug, Clone, Copy)]
pub struct Now {
    pub mono: Instant,
    pub wall_ns: i64,
}

impl Now {
    pub fn read() -> Now {
        Now { mono: Instant::now(), wall_ns: crate::wire::wall_ns() }
    }
}

/// What a step reads again once the actor has answered (on the robot, the link's clock and its
/// joint slot): the arm kept moving under the last command while the actor thought, so the new
/// command is checked from where the arm is when it goes out, not from where it was.
pub struct Reread<'a> {
    pub clock: &'a dyn Fn() -> Now,
    pub joints: &'a dyn Fn() -> Option<Arc<Received<msg::JointState>>>,
}

/// What one step produced.
#[derive(Debug)]
pub struct StepOutput {
    pub command: SafeCommand,
    /// `None` when the command is the actor's (filtered); otherwise why the arm holds still.
    pub hold: Option<Hold>,
    /// The arm's joints from the newest joint state that is valid and fresh (by arrival and by
    /// stamp) now: where a hold holds. `None` when there is no such reading: a hold then sends
    /// no position at all.
    pub joints: Option<[f64; 6]>,
    pub image_age: Option<Duration>,
    pub inference: Option<Duration>,
    /// What the actor answered, before the filter (None when it was not asked or failed).
    pub action: Option<Action>,
}

/// Zero motion, the gripper left alone, for `hold`, where the arm is by `joints` (a fresh
/// reading, or none).
fn hold_at(hold: Hold, joints: Option<[f64; 6]>) -> StepOutput {
    let pose = joints.as_ref().map(kinematics::forward).unwrap_or_else(Isometry3::identity);
    StepOutput {
        command: SafeCommand::zero(pose),
        hold: Some(hold),
        joints,
        image_age: None,
        inference: None,
        action: None,
    }
}

pub struct ControlStep<A: Actor> {
    actor: A,
    filter: SafetyFilter,
    joint_map: JointMap,
    config: StepConfig,
    joints_fresh: Freshness,
    gripper_fresh: Freshness,
    fault: Option<Fault>,
    steps: u64,
}

impl<A: Actor> ControlStep<A> {
    pub fn new(actor: A, filter: SafetyFilter, joint_map: JointMap, config: StepConfig) -> Self {
        ControlStep {
            actor,
            filter,
            joint_map,
            config,
            joints_fresh: Freshness::default(),
            gripper_fresh: Freshness::default(),
            fault: None,
            steps: 0,
        }
    }

    /// Arm an injected fault in the actor (the fail-safe tests).
    pub fn with_fault(mut self, fault: Option<Fault>) -> Self {
        self.fault = fault;
        self
    }

    /// The actor, to hand it what it acts on next (teleop's keys).
    pub fn actor_mut(&mut self) -> &mut A {
        &mut self.actor
    }

    pub fn config(&self) -> &StepConfig {
        &self.config
    }

    /// The newest joint reading, if it is valid and fresh at `now`: by arrival, and by its stamp
    /// (newer than the last accepted message's, not too old or ahead by this PC's clock). A
    /// fresh one is accepted: the next message must be stamped after it.
    fn fresh_joints(
        &mut self,
        now: Now,
        joints: Option<&Received<msg::JointState>>,
    ) -> Result<crate::robot::joints::JointReading, Hold> {
        let joints = joints.ok_or(Hold::NoJoints)?;
        let reading = self.joint_map.read(&joints.msg).map_err(Hold::BadJoints)?;
        self.joints_fresh
            .check(now, joints, self.config.max_joint_age, self.config.clock_tolerance)
            .map_err(|s| match s {
                Staleness::Arrival(age_ms) => Hold::StaleJoints { age_ms },
                Staleness::Stamp(fault) => Hold::JointStamp(fault),
            })?;
        Ok(reading)
    }

    /// The gripper's opening: from the arm's joint state when it carries the knuckle, else from
    /// the gripper's own stream, fresh by its own bounds.
    fn gripper_opening(
        &mut self,
        now: Now,
        in_arm_state: Option<f64>,
        own: Option<&Received<msg::JointState>>,
    ) -> Result<f64, Hold> {
        if let Some(g) = in_arm_state {
            return Ok(g);
        }
        let own =
            own.ok_or_else(|| Hold::NoGripper { joint: self.joint_map.gripper_joint.clone() })?;
        let opening = self
            .joint_map
            .read_gripper(&own.msg)
            .map_err(|e| Hold::Gripper(GripperHold::Bad(e)))?;
        self.gripper_fresh
            .check(now, own, self.config.max_gripper_age, self.config.clock_tolerance)
            .map_err(|s| {
                Hold::Gripper(match s {
                    Staleness::Arrival(age_ms) => GripperHold::Stale { age_ms },
                    Staleness::Stamp(fault) => GripperHold::Stamp(fault),
                })
            })?;
        Ok(opening)
    }

    /// The arm's joints by the newest reading, if it is fresh at `now`.
    pub fn live_joints(
        &mut self,
        now: Now,
        joints: Option<&Received<msg::JointState>>,
    ) -> Option<[f64; 6]> {
        self.fresh_joints(now, joints).ok().map(|r| r.positions_rad)
    }

    /// A hold at `now` without running the step (the emergency stop, a refused tick): where it
    /// holds comes from the newest fresh joint reading, never from one remembered from before.
    pub fn hold(
        &mut self,
        now: Now,
        joints: Option<&Received<msg::JointState>>,
        hold: Hold,
    ) -> StepOutput {
        let here = self.live_joints(now, joints);
        hold_at(hold, here)
    }

    /// One control step at `now` on the newest of each stream (`gripper`: the gripper's own
    /// joint state, where it has a topic of its own); `later` reads the clock and the joints
    /// again after inference, and the filter starts from that reading.
    pub fn step(&mut self, now: Now, later: &Reread<'_>, streams: Streams<'_>) -> StepOutput {
        let Streams { image, joints, gripper } = streams;
        self.steps += 1;
        let reading = match self.fresh_joints(now, joints) {
            Ok(r) => r,
            Err(hold) => return hold_at(hold, None),
        };
        let here = Some(reading.positions_rad);
        let gripper = match self.gripper_opening(now, reading.gripper, gripper) {
            Ok(g) => g,
            Err(hold) => return hold_at(hold, here),
        };
        let Some(image) = image else { return hold_at(Hold::NoImage, here) };
        let mut image_age = now.mono.saturating_duration_since(image.at);
        if image_age > self.config.max_image_age {
            return hold_at(Hold::StaleImage { age_ms: image_age.as_millis() }, here);
        }
        let stamp_age_ns = now.wall_ns.saturating_sub(image.msg.stamp_ns);
        if let Sight::Features(_) = image.msg.sight {
            // Arrival says little here (the features are news the moment they land): the source
            // image's stamp says how old the scene is, and the whole remote path must fit in
            // max_image_age, with no clock tolerance on top.
            image_age = image_age.max(Duration::from_nanos(stamp_age_ns.max(0) as u64));
            if image_age > self.config.max_image_age {
                return hold_at(Hold::StaleFeatures { age_ms: stamp_age_ns / 1_000_000 }, here);
            }
        } else if stamp_age_ns
            > (self.config.max_image_age + self.config.clock_tolerance).as_nanos() as i64
        {
            return hold_at(Hold::StaleImageStamp { age_ms: stamp_age_ns / 1_000_000 }, here);
        }
        let obs = Observation {
            sight: image.msg.sight.clone(),
            proprio: kinematics::proprio(&reading.positions_rad, gripper),
        };
        self.inject_fault();
        let action = match self.actor.act(&obs) {
            Ok(a) => a,
            Err(e) => return hold_at(Hold::Actor(e), here),
        };
        let after = (later.clock)();
        let inference = after.mono.saturating_duration_since(now.mono);
        let answered = |hold: Hold, joints: Option<[f64; 6]>| StepOutput {
            inference: Some(inference),
            action: Some(action),
            ..hold_at(hold, joints)
        };
        // Where the arm is now, by the same rules as before inference; with no such reading the
        // arm holds (and a hold then names no position).
        let moved = match self.fresh_joints(after, (later.joints)().as_deref()) {
            Ok(r) => r.positions_rad,
            Err(hold) => return answered(hold, None),
        };
        // The action answers the image it saw: too old by now, it is not sent.
        if image_age + inference > self.config.max_image_age {
            let age_ms = (image_age + inference).as_millis();
            return answered(Hold::StaleAfterInference { age_ms }, Some(moved));
        }
        match self.filter.filter(&action, &moved, self.config.period.as_secs_f64()) {
            Ok(command) => StepOutput {
                command,
                hold: None,
                joints: Some(moved),
                image_age: Some(image_age),
                inference: Some(inference),
                action: Some(action),
            },
            Err(stop) => answered(Hold::Unsafe(stop), Some(moved)),
        }
    }

    fn inject_fault(&self) {
        match self.fault {
            Some(Fault::ActorPanic { step }) if step == self.steps => {
                panic!("injected fault: the actor panics at step {step}")
            }
            Some(Fault::ActorStall { step, stall }) if step == self.steps => {
                tracing::warn!(
                    "injected fault: the actor stalls for {} ms at step {step}",
                    stall.as_millis()
                );
                std::thread::sleep(stall);
            }
            Some(Fault::ActorDelay { delay }) => std::thread::sleep(delay),
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::OutputInterface;
    use crate::robot::safety::{Horizon, Realised, Workspace};
    use crate::spaces::ImageFrame;
    use crate::spaces::JOINT_NAMES;
    use crate::wire::Outbound;
    use nalgebra::Vector3;

    struct Constant(Action);
    impl Actor for Constant {
        fn act(&mut self, _: &Observation) -> Result<Action, ActorError> {
            Ok(self.0)
        }
    }

    fn step_fn() -> ControlStep<Constant> {
        let limits = crate::robot::safety::test_limits();
        let action = Action {
            delta_position_m: Vector3::new(0.01, 0.0, 0.0),
            delta_rotation_rad: Vector3::zeros(),
            gripper: 1.0,
        };
        ControlStep::new(
            Constant(action),
            SafetyFilter::new(
                limits,
                Workspace { min_m: [-2.0; 3], max_m: [2.0; 3], tool_length_m: 0.0 },
                Horizon::ONE_PERIOD,
            ),
            JointMap { gripper_joint: "g".into(), gripper_closed_rad: 0.8, ignored: vec![] },
            StepConfig {
                period: Duration::from_millis(100),
                trigger: crate::config::Trigger::Tick,
                max_image_age: Duration::from_millis(200),
                max_joint_age: Duration::from_millis(50),
                max_gripper_age: Duration::from_millis(100),
                clock_tolerance: Duration::from_millis(100),
                image_topic: "/img".into(),
                joints_topic: "/joint_states".into(),
                remote_features: false,
            },
        )
    }

    const WALL: i64 = 1_765_000_000_000_000_000;

    fn now(t: Instant) -> Now {
        Now { mono: t, wall_ns: WALL }
    }

    /// A joint state that arrived at `at`, stamped `stamp_ns`, as message number `seq`.
    fn joints_stamped(at: Instant, q2: f64, stamp_ns: i64, seq: u64) -> Received<msg::JointState> {
        let mut name: Vec<String> = JOINT_NAMES.iter().map(|s| s.to_string()).collect();
        name.push("g".into());
        let header =
            msg::Header { stamp: msg::Time::from_nanos(stamp_ns), frame_id: String::new() };
        let m = msg::JointState {
            header,
            name,
            position: vec![0.0, -1.57, q2, -1.57, -1.57, 0.0, 0.4],
            ..Default::default()
        };
        Received { msg: m, at, seq }
    }

    /// A joint state stamped as it arrives, `at` on the monotonic clock against [`WALL`] at `t0`
    /// of the test: each call a new message.
    fn joints(at: Instant, q2: f64) -> Received<msg::JointState> {
        static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        let seq = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        // Stamps increase by a nanosecond a message, as a live driver's do.
        joints_stamped(at, q2, WALL + seq as i64, seq)
    }

    /// The step's clock: time stands still during inference unless a test says otherwise.
    fn step(
        s: &mut ControlStep<Constant>,
        at: Now,
        image: Option<&Received<StampedFrame>>,
        joints: Option<&Received<msg::JointState>>,
    ) -> StepOutput {
        step_after(s, at, at, Streams { image, joints, gripper: None })
    }

    /// A step whose clock reads `after` once the actor has answered, the arm then where
    /// `streams.joints` said before inference: the same reading when no time passed, else a new
    /// one (the driver's next message) arrived just then.
    fn step_after(
        s: &mut ControlStep<Constant>,
        at: Now,
        after: Now,
        streams: Streams<'_>,
    ) -> StepOutput {
        let moved = streams.joints.map(|j| {
            let mut next = j.clone();
            if after.mono > at.mono {
                next.at = after.mono;
                next.seq += 1_000_000;
                let stamp = next.msg.header.stamp.as_nanos() + 1;
                next.msg.header.stamp = msg::Time::from_nanos(stamp);
            }
            Arc::new(next)
        });
        s.step(at, &Reread { clock: &|| after, joints: &|| moved.clone() }, streams)
    }

    fn image(at: Instant, stamp_ns: i64) -> Received<StampedFrame> {
        Received {
            msg: StampedFrame::camera(stamp_ns, "cam".into(), ImageFrame::rgb8(4, 4, vec![0; 48])),
            at,
            seq: 0,
        }
    }

    fn settings(interface: OutputInterface) -> OutputSettings {
        OutputSettings {
            interface,
            frame_id: "base_link".into(),
            gripper_closed_rad: 0.8,
            summary_period: Duration::from_secs(5),
            period: Duration::from_millis(100),
            trajectory_horizon_periods: 2.0,
            carried_for: Duration::from_millis(200),
        }
    }

    #[test]
    fn a_trajectory_comes_to_rest_where_the_filter_looked() {
        let qd = [0.1, -0.2, 0.3, 0.0, 0.5, -0.6];
        for horizon in [1.5, 2.0, 5.0] {
            let out = OutputSettings {
                trajectory_horizon_periods: horizon,
                ..settings(OutputInterface::JointTrajectory)
            };
            let t = trajectory(&[0.0; 6], &qd, 0.1, horizon);
            let last = t.points.last().expect("points");
            let reach = out.safety_horizon().reach_s;
            for (p, v) in last.positions.iter().zip(qd) {
                assert!(
                    (p - v * reach).abs() < 1e-12,
                    "horizon {horizon}: ends at {p}, the filter checked {}",
                    v * reach
                );
            }
        }
        // A twist runs at full speed until Servo's timeout; a pose target is one period away.
        assert_eq!(
            settings(OutputInterface::Twist).safety_horizon(),
            Horizon { realised: Realised::Twist, reach_s: 0.2 }
        );
        assert_eq!(
            settings(OutputInterface::JointVelocity).safety_horizon(),
            Horizon { realised: Realised::JointLine, reach_s: 0.2 }
        );
        assert_eq!(settings(OutputInterface::Pose).safety_horizon(), Horizon::ONE_PERIOD);
    }

    #[test]
    fn fresh_streams_give_the_filtered_action() {
        let t0 = Instant::now();
        let out = step(
            &mut step_fn(),
            now(t0 + Duration::from_millis(10)),
            Some(&image(t0, WALL)),
            Some(&joints(t0, 1.57)),
        );
        assert!(out.hold.is_none(), "{:?}", out.hold);
        assert!((out.command.linear_m_s - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn stale_or_missing_streams_hold_still() {
        let t0 = Instant::now();
        let mut s = step_fn();
        let late = t0 + Duration::from_millis(300);
        let out = step(&mut s, now(late), Some(&image(t0, WALL)), Some(&joints(late, 1.57)));
        assert!(matches!(out.hold, Some(Hold::StaleImage { age_ms: 300 })), "{:?}", out.hold);
        assert!(out.command.is_zero() && out.command.gripper.is_none());
        let out = step(&mut s, now(late), Some(&image(late, WALL)), Some(&joints(t0, 1.57)));
        assert!(matches!(out.hold, Some(Hold::StaleJoints { age_ms: 300 })), "{:?}", out.hold);
        assert!(matches!(
            step(&mut s, now(t0), None, Some(&joints(t0, 1.57))).hold,
            Some(Hold::NoImage)
        ));
        assert!(matches!(
            step(&mut s, now(t0), Some(&image(t0, WALL)), None).hold,
            Some(Hold::NoJoints)
        ));
        // Fresh again: motion resumes.
        assert!(step(&mut s, now(late), Some(&image(late, WALL)), Some(&joints(late, 1.57)))
            .hold
            .is_none());
    }

    #[test]
    fn features_are_aged_by_their_source_stamp_without_the_clock_tolerance() {
        let t0 = Instant::now();
        let features = |stamp_ns: i64| {
            let f = crate::spaces::RemoteFeatures {
                values: vec![0.0; 4],
                encoder_sha256: "e".into(),
                preprocess: "p".into(),
                precision: "fp32".into(),
            };
            Received {
                msg: StampedFrame {
                    stamp_ns,
                    frame_id: "cam".into(),
                    sight: Sight::Features(std::sync::Arc::new(f)),
                },
                at: t0,
                seq: 0,
            }
        };
        let mut s = step_fn();
        // Just arrived, but the picture is 250 ms old: the remote path took longer than 200 ms.
        // A camera frame that old by its stamp would pass (200 ms + 100 ms of tolerance).
        let out =
            step(&mut s, now(t0), Some(&features(WALL - 250_000_000)), Some(&joints(t0, 1.57)));
        assert!(matches!(out.hold, Some(Hold::StaleFeatures { age_ms: 250 })), "{:?}", out.hold);
        assert!(out.hold.as_ref().is_some_and(|h| h.to_string().contains("250 ms ago")));
        assert!(step(
            &mut s,
            now(t0),
            Some(&image(t0, WALL - 250_000_000)),
            Some(&joints(t0, 1.57))
        )
        .hold
        .is_none());
        // 150 ms old: the head acts, and the step reports the whole path's age.
        let out =
            step(&mut s, now(t0), Some(&features(WALL - 150_000_000)), Some(&joints(t0, 1.57)));
        assert!(out.hold.is_none(), "{:?}", out.hold);
        assert_eq!(out.image_age, Some(Duration::from_millis(150)));
        // And the action answers that old picture: 150 ms + 60 ms of inference is too late.
        let late = Now { mono: t0 + Duration::from_millis(60), wall_ns: WALL + 60_000_000 };
        let out = step_after(
            &mut s,
            now(t0),
            late,
            Streams {
                image: Some(&features(WALL - 150_000_000)),
                joints: Some(&joints(t0, 1.57)),
                gripper: None,
            },
        );
        assert!(
            matches!(out.hold, Some(Hold::StaleAfterInference { age_ms: 210 })),
            "{:?}",
            out.hold
        );
    }

    #[test]
    fn an_image_arriving_now_with_an_old_stamp_is_stale() {
        // Arrival says fresh; the stamp says 400 ms old, beyond 200 ms + 100 ms of clock tolerance.
        let t0 = Instant::now();
        let out = step(
            &mut step_fn(),
            now(t0),
            Some(&image(t0, WALL - 400_000_000)),
            Some(&joints(t0, 1.57)),
        );
        assert!(matches!(out.hold, Some(Hold::StaleImageStamp { age_ms: 400 })), "{:?}", out.hold);
        // Within the tolerance it moves.
        assert!(step(
            &mut step_fn(),
            now(t0),
            Some(&image(t0, WALL - 250_000_000)),
            Some(&joints(t0, 1.57))
        )
        .hold
        .is_none());
    }

    #[test]
    fn an_action_that_took_too_long_is_not_sent() {
        // The step's own clock says inference took 150 ms: 100 + 150 ms is past the 200 ms bound.
        let t0 = Instant::now();
        let mut s = step_fn();
        let at = now(t0 + Duration::from_millis(100));
        let after = now(t0 + Duration::from_millis(250));
        let (img, j) = (image(t0, WALL), joints(t0 + Duration::from_millis(100), 1.57));
        let out = step_after(
            &mut s,
            at,
            after,
            Streams { image: Some(&img), joints: Some(&j), gripper: None },
        );
        assert!(
            matches!(out.hold, Some(Hold::StaleAfterInference { age_ms: 250 })),
            "{:?}",
            out.hold
        );
        assert_eq!(
            out.inference,
            Some(Duration::from_millis(150)),
            "inference is timed on the step's clock"
        );
        assert!(out.command.is_zero());
    }

    #[test]
    fn the_gripper_can_come_on_a_topic_of_its_own_judged_by_its_own_age() {
        let t0 = Instant::now();
        let arm_only = |at: Instant| {
            let mut j = joints(at, 1.57);
            j.msg.name.pop();
            j.msg.position.pop();
            j
        };
        // The Robotiq driver's own joint state: the knuckle among its mimic joints.
        let own = |at: Instant, stamp_ns: i64, seq: u64, knuckle: f64| Received {
            msg: msg::JointState {
                header: msg::Header {
                    stamp: msg::Time::from_nanos(stamp_ns),
                    frame_id: String::new(),
                },
                name: vec!["g_mimic".into(), "g".into()],
                position: vec![0.1, knuckle],
                ..Default::default()
            },
            at,
            seq,
        };
        let go = |s: &mut ControlStep<Constant>,
                  at: Instant,
                  joints: &Received<msg::JointState>,
                  gripper: Option<&Received<msg::JointState>>| {
            step_after(
                s,
                now(at),
                now(at),
                Streams { image: Some(&image(at, WALL)), joints: Some(joints), gripper },
            )
        };
        let mut s = step_fn();
        let g = own(t0, WALL, 1, 0.4);
        let out = go(&mut s, t0, &arm_only(t0), Some(&g));
        assert!(out.hold.is_none(), "{:?}", out.hold);
        assert!(
            go(&mut s, t0, &joints(t0, 1.57), None).hold.is_none(),
            "the knuckle in the arm's own state needs no other"
        );
        // Older than its own 100 ms bound: the arm holds, where its own fresh reading says.
        let late = t0 + Duration::from_millis(150);
        let out = go(&mut s, late, &arm_only(late), Some(&g));
        assert!(
            matches!(out.hold, Some(Hold::Gripper(GripperHold::Stale { age_ms: 150 }))),
            "{:?}",
            out.hold
        );
        assert!(out.joints.is_some());
        // None at all, or a knuckle that is not a number.
        assert!(matches!(go(&mut s, t0, &arm_only(t0), None).hold, Some(Hold::NoGripper { .. })));
        let out = go(&mut s, t0, &arm_only(t0), Some(&own(t0, WALL + 5, 2, f64::NAN)));
        assert!(
            matches!(out.hold, Some(Hold::Gripper(GripperHold::Bad(JointError::NonFinite { .. })))),
            "{:?}",
            out.hold
        );
    }

    #[test]
    fn joint_states_are_judged_by_their_stamps_too() {
        let t0 = Instant::now();
        let img = image(t0, WALL);
        let mut s = step_fn();
        assert!(step(&mut s, now(t0), Some(&img), Some(&joints_stamped(t0, 1.57, WALL, 1)))
            .hold
            .is_none());
        // The same message seen again is fine (its arrival age decides)...
        assert!(step(&mut s, now(t0), Some(&img), Some(&joints_stamped(t0, 1.57, WALL, 1)))
            .hold
            .is_none());
        // ...a new message with the same stamp is a repeat: a relay, or `ros2 topic pub`.
        let out = step(&mut s, now(t0), Some(&img), Some(&joints_stamped(t0, 1.57, WALL, 2)));
        assert!(
            matches!(
                out.hold,
                Some(Hold::JointStamp(JointStampFault::Repeated { stamp_ns: WALL }))
            ),
            "{:?}",
            out.hold
        );
        assert!(out.joints.is_none(), "a refused reading is nowhere to hold at");
        let out =
            step(&mut s, now(t0), Some(&img), Some(&joints_stamped(t0, 1.57, WALL - 5_000_000, 3)));
        assert!(
            matches!(out.hold, Some(Hold::JointStamp(JointStampFault::Older { by_ms: 5 }))),
            "{:?}",
            out.hold
        );
        // Old or ahead by this PC's clock, beyond 50 ms + 100 ms of tolerance.
        let out = step(
            &mut step_fn(),
            now(t0),
            Some(&img),
            Some(&joints_stamped(t0, 1.57, WALL - 200_000_000, 4)),
        );
        assert!(
            matches!(out.hold, Some(Hold::JointStamp(JointStampFault::Stale { age_ms: 200 }))),
            "{:?}",
            out.hold
        );
        let out = step(
            &mut step_fn(),
            now(t0),
            Some(&img),
            Some(&joints_stamped(t0, 1.57, WALL + 150_000_000, 5)),
        );
        assert!(
            matches!(out.hold, Some(Hold::JointStamp(JointStampFault::Future { ahead_ms: 150 }))),
            "{:?}",
            out.hold
        );
        // A newer stamp again: motion resumes.
        assert!(step(
            &mut s,
            now(t0),
            Some(&img),
            Some(&joints_stamped(t0, 1.57, WALL + 1_000_000, 6))
        )
        .hold
        .is_none());
    }

    #[test]
    fn nan_joints_hold_still() {
        let t0 = Instant::now();
        let out =
            step(&mut step_fn(), now(t0), Some(&image(t0, WALL)), Some(&joints(t0, f64::NAN)));
        assert!(
            matches!(out.hold, Some(Hold::BadJoints(JointError::NonFinite { .. }))),
            "{:?}",
            out.hold
        );
        assert!(out.command.is_zero());
    }

    #[test]
    fn a_joint_state_without_the_knuckle_holds_arm_and_gripper() {
        let t0 = Instant::now();
        let mut j = joints(t0, 1.57);
        j.msg.name.pop();
        j.msg.position.pop();
        let out = step(&mut step_fn(), now(t0), Some(&image(t0, WALL)), Some(&j));
        assert!(
            matches!(&out.hold, Some(Hold::NoGripper { joint }) if joint == "g"),
            "{:?}",
            out.hold
        );
        // Nothing on the gripper topic: it keeps its last command rather than opening.
        let msgs = to_outbound(&out, &settings(OutputInterface::Twist), 0);
        assert!(matches!(&msgs[..], [Outbound::Twist(t)] if t.twist.linear.x == 0.0), "{msgs:?}");
    }

    #[test]
    fn a_hold_before_any_joint_state_publishes_no_pose_or_trajectory() {
        let mut s = step_fn();
        let out = s.hold(now(Instant::now()), None, Hold::NoJoints);
        assert!(
            to_outbound(&out, &settings(OutputInterface::Pose), 0).is_empty(),
            "a hold with no pose known must not send one (not the base origin)"
        );
        assert!(to_outbound(&out, &settings(OutputInterface::JointTrajectory), 0).is_empty());
        assert!(stop_outbound(None, &settings(OutputInterface::Pose), 0).is_empty());
        assert_eq!(
            to_outbound(&out, &settings(OutputInterface::Twist), 0).len(),
            1,
            "a zero twist needs no pose"
        );
    }

    #[test]
    fn a_hold_holds_where_the_arm_is_now_not_where_it_was() {
        let t0 = Instant::now();
        let mut s = step_fn();
        step(&mut s, now(t0), None, Some(&joints(t0, 1.0)));
        // Latched, the arm was moved (freedrive, a protective stop): the hold is built from the
        // newest fresh reading, with the elbow at 1.57, not 1.0.
        let later = t0 + Duration::from_secs(30);
        let out = s.hold(now(later), Some(&joints(later, 1.57)), Hold::EmergencyStop);
        // Without a fresh reading, there is nowhere to hold at: no pose, no trajectory.
        let stale = s.hold(now(later), Some(&joints(t0, 1.57)), Hold::EmergencyStop);
        assert!(stale.joints.is_none());
        assert!(to_outbound(&stale, &settings(OutputInterface::Pose), 0).is_empty());
        assert!(to_outbound(&stale, &settings(OutputInterface::JointTrajectory), 0).is_empty());
        assert!(stop_outbound(
            stale.joints.as_ref(),
            &settings(OutputInterface::JointTrajectory),
            0
        )
        .is_empty());
        let q = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];
        let here = kinematics::forward(&q).translation.vector;
        match &to_outbound(&out, &settings(OutputInterface::Pose), 0)[..] {
            [Outbound::Pose(p)] => assert!(
                (nalgebra::Vector3::new(p.pose.position.x, p.pose.position.y, p.pose.position.z)
                    - here)
                    .norm()
                    < 1e-12
            ),
            other => panic!("unexpected {other:?}"),
        }
        match &to_outbound(&out, &settings(OutputInterface::JointTrajectory), 0)[..] {
            [Outbound::Trajectory(t)] => {
                assert_eq!(t.points.len(), 1);
                assert_eq!(t.points[0].positions, q.to_vec());
                assert!(t.points[0].velocities.iter().all(|v| *v == 0.0));
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn the_filter_starts_from_where_the_arm_is_once_the_actor_has_answered() {
        // The actor asks for 10 mm of +x; while it thought, the arm moved a few mm of +x further
        // under the last command, and the box's +x face is 3 mm ahead of where it is now.
        let t0 = Instant::now();
        let q_before = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];
        let x = |q: &[f64; 6]| kinematics::forward(q).translation.vector;
        let lifted = |dq: f64| {
            let mut q = q_before;
            q[1] += dq;
            q
        };
        let q_after =
            [lifted(0.01), lifted(-0.01)].into_iter().max_by(|a, b| x(a).x.total_cmp(&x(b).x));
        let q_after = q_after.expect("two candidates");
        let (p_before, p_after) = (x(&q_before), x(&q_after));
        let moved_by = p_after.x - p_before.x;
        assert!(moved_by > 0.002, "the arm moved only {moved_by} m of +x");
        let face = p_after.x + 0.003;
        let mut s = step_fn();
        s.filter = SafetyFilter::new(
            crate::robot::safety::test_limits(),
            Workspace { min_m: [-2.0; 3], max_m: [face, 2.0, 2.0], tool_length_m: 0.0 },
            Horizon::ONE_PERIOD,
        );
        let before = joints(t0, 1.57);
        let mut moved = joints(t0 + Duration::from_millis(40), 1.57);
        moved.msg.position[1] = q_after[1];
        let moved = Arc::new(moved);
        let after = now(t0 + Duration::from_millis(40));
        let img = image(t0, WALL);
        let streams = Streams { image: Some(&img), joints: Some(&before), gripper: None };
        let out = s.step(
            now(t0),
            &Reread { clock: &|| after, joints: &|| Some(Arc::clone(&moved)) },
            streams,
        );
        assert!(out.hold.is_none(), "{:?}", out.hold);
        assert_eq!(out.joints, Some(q_after), "the step reports the reading it filtered from");
        let end = out.command.target_in_base.translation.vector;
        assert!(
            end.x <= face + 1e-9 && end.x - p_after.x > 0.0029,
            "the command ends {:?} from the moved flange, the face 3 mm ahead",
            end - p_after
        );
        // From the reading before inference, the command would take the moved arm past the face
        // by as far as it moved while the actor thought.
        let mut stale = step_fn();
        stale.filter = s.filter.clone();
        let from_before = step(&mut stale, now(t0), Some(&img), Some(&before));
        let stale_end = from_before.command.target_in_base.translation.vector;
        let past = p_after.x + (stale_end.x - p_before.x) - face;
        assert!((past - moved_by).abs() < 1e-6, "past the face by {past} m, moved {moved_by} m");

        // No fresh reading once it has answered (the driver stopped during inference): hold,
        // and name no position to hold at.
        let mut s = step_fn();
        let late = now(t0 + Duration::from_millis(80));
        let before = joints(t0, 1.57);
        let still = Arc::new(before.clone());
        let out = s.step(
            now(t0),
            &Reread { clock: &|| late, joints: &|| Some(Arc::clone(&still)) },
            Streams { image: Some(&img), joints: Some(&before), gripper: None },
        );
        assert!(matches!(out.hold, Some(Hold::StaleJoints { age_ms: 80 })), "{:?}", out.hold);
        assert_eq!(out.joints, None);
        assert!(out.command.is_zero() && out.action.is_some());
    }

    #[test]
    fn a_trajectory_command_ends_at_rest_within_its_horizon() {
        let q = [0.1, -1.4, 1.5, -1.6, -1.57, 0.2];
        let qd = [0.2, -0.1, 0.0, 0.0, 0.0, 0.5];
        let t = trajectory(&q, &qd, 0.1, 2.0);
        assert_eq!(t.joint_names, JOINT_NAMES.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        assert_eq!(t.header.stamp, msg::Time::default(), "starts on receipt");
        let [first, last] = &t.points[..] else { panic!("two points, got {}", t.points.len()) };
        assert!(
            (first.time_from_start.as_secs_f64() - 0.1).abs() < 1e-9
                && (last.time_from_start.as_secs_f64() - 0.2).abs() < 1e-9
        );
        assert_eq!(first.velocities, qd.to_vec());
        assert!(last.velocities.iter().all(|v| *v == 0.0), "the last point is at rest");
        for i in 0..6 {
            assert!((first.positions[i] - (q[i] + qd[i] * 0.1)).abs() < 1e-12);
            // The ramp from qd to 0 over 0.1 s covers qd * 0.05.
            assert!((last.positions[i] - (q[i] + qd[i] * 0.15)).abs() < 1e-12);
        }
        let out = settings(OutputInterface::JointTrajectory);
        assert_eq!(out.deadman_horizon(), Duration::from_millis(200));
        assert_eq!(
            settings(OutputInterface::JointVelocity).deadman_horizon(),
            Duration::from_millis(200),
            "the external watchdog's"
        );
        assert_eq!(settings(OutputInterface::Pose).deadman_horizon(), Duration::from_millis(100));
    }

    #[test]
    fn outbound_messages_follow_the_interface() {
        let t0 = Instant::now();
        let out = step(&mut step_fn(), now(t0), Some(&image(t0, WALL)), Some(&joints(t0, 1.57)));
        let msgs = to_outbound(&out, &settings(OutputInterface::Twist), 1_500_000_000);
        match &msgs[..] {
            [Outbound::Twist(t), Outbound::Gripper(g)] => {
                assert_eq!(t.header.frame_id, "base_link");
                assert_eq!(t.header.stamp, msg::Time { sec: 1, nanosec: 500_000_000 });
                assert!((t.twist.linear.x - 0.1).abs() < 1e-9);
                assert!((g.data[0] - 0.8).abs() < 1e-12);
            }
            other => panic!("unexpected messages {other:?}"),
        }
        match &to_outbound(&out, &settings(OutputInterface::JointVelocity), 0)[0] {
            Outbound::JointVelocities(m) => {
                assert_eq!(m.data, out.command.joint_velocities_rad_s.to_vec());
                assert_eq!(m.layout.dim[0].size, 6);
            }
            other => panic!("unexpected {other:?}"),
        }
        match &to_outbound(&out, &settings(OutputInterface::JointTrajectory), 0)[0] {
            Outbound::Trajectory(t) => {
                assert_eq!(t.points[0].velocities, out.command.joint_velocities_rad_s.to_vec())
            }
            other => panic!("unexpected {other:?}"),
        }
        match &to_outbound(&out, &settings(OutputInterface::Pose), 0)[0] {
            Outbound::Pose(p) => {
                let t = out.command.target_in_base.translation;
                assert!(
                    (p.pose.position.x - t.x).abs() < 1e-12
                        && (p.pose.position.z - t.z).abs() < 1e-12
                );
            }
            other => panic!("unexpected {other:?}"),
        }
        let hold = step_fn().hold(now(t0), None, Hold::NoImage);
        assert_eq!(
            to_outbound(&hold, &settings(OutputInterface::JointVelocity), 0).len(),
            1,
            "a hold leaves the gripper alone"
        );
    }
}
