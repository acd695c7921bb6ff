//! The ROS face of the stand-in (`mcr sim`): it publishes what realsense2_camera and the UR
//! driver publish and takes the commands MoveIt Servo, the forward velocity controller, the
//! scaled joint trajectory controller and the gripper controller take, checking them as a driver
//! would.
//!
//! Unlike the policy node's thread this is called from the simulation loop itself: publishing
//! never blocks (`WhenFull::Fail`), and commands are taken without waiting.
//!
//! [`StandInFeed`] is the other end of the stand-in's own topics (its expert, its scene and its
//! reset): the scripted operator's input and the teleop's way to the next episode, on a node of
//! its own, so the robot's link never carries them.

use std::time::Instant;

use ros2_client::{Context, Node, Publisher, Subscription};

use super::{advertise, new_node, publisher_qos, subscribe, subscription_qos, RosError};
use crate::config::QosChoice;
use crate::msg;
use crate::stats::LogLimiter;

/// The stand-in's own topics, beside the real cell's. Its scripted expert's step once per control
/// period: `[scene, success, dx, dy, dz, drx, dry, drz, gripper]` (the scene number, the success
/// check, the expert's action for the current state), one message so that a step can never be
/// paired with another scene's success. `mcr teleop --operator scripted` drives the cell with it.
pub const EXPERT_TOPIC: &str = "/mcr_sim/expert";
const EXPERT_LABEL: &str = "scene,success,dx,dy,dz,drx,dry,drz,gripper";
/// The scene the stand-in shows, as JSON ([`StandInScene`]): on every reset and once a second, so a
/// late subscriber learns it within a second.
pub const SCENE_TOPIC: &str = "/mcr_sim/scene";
/// A reset request (std_msgs/UInt64: the seed of the next scene): the task's objects placed from
/// that seed at the stand-in's spread, the arm at home, the clock running on.
pub const RESET_TOPIC: &str = "/mcr_sim/reset";

/// The scene a stand-in shows: the `number`-th since it started (0 for its `--seed`), which is
/// what an episode recorded in it must carry to replay.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StandInScene {
    pub number: u64,
    pub task: String,
    pub seed: u64,
    pub spread: f64,
}

/// One step of the stand-in's expert, as published.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertStep {
    pub scene: u64,
    pub success: bool,
    /// In [`crate::record::ACTION_LABEL`] order.
    pub action: [f64; 7],
}

impl ExpertStep {
    fn to_msg(&self) -> msg::Float64MultiArray {
        let mut data = vec![self.scene as f64, if self.success { 1.0 } else { 0.0 }];
        data.extend(self.action);
        msg::Float64MultiArray::vector(EXPERT_LABEL, data)
    }

    fn from_msg(m: &msg::Float64MultiArray) -> Result<ExpertStep, String> {
        let values: [f64; 9] = m
            .data
            .as_slice()
            .try_into()
            .map_err(|_| format!("{} values, expected 9 ({EXPERT_LABEL})", m.data.len()))?;
        let [scene, success, action @ ..] = values;
        let whole_scene = scene.is_finite() && scene >= 0.0 && scene.fract() == 0.0;
        if !(whole_scene && action.iter().all(|v| v.is_finite())) {
            return Err(format!("non-finite or fractional values {:?}", m.data));
        }
        Ok(ExpertStep { scene: scene as u64, success: success > 0.5, action })
    }
}

/// The scripted operator's and the teleop's end of the stand-in's own topics, taken without
/// waiting on a DDS node of its own.
pub struct StandInFeed {
    _context: Context,
    _node: Node,
    expert: Subscription<msg::Float64MultiArray>,
    scene: Subscription<msg::StringMsg>,
    reset: Publisher<msg::UInt64>,
    /// The newest expert step of the newest scene, numbered in arrival order.
    latest: Option<(u64, ExpertStep)>,
    arrived: u64,
    newest_scene: Option<StandInScene>,
    log: LogLimiter,
}

impl StandInFeed {
    pub fn open(domain_id: u16, node_name: &str) -> Result<StandInFeed, RosError> {
        let (context, mut node) = new_node(domain_id, node_name)?;
        let reliable = || subscription_qos(QosChoice::Reliable);
        let expert = subscribe(&mut node, EXPERT_TOPIC, reliable())?;
        let scene = subscribe(&mut node, SCENE_TOPIC, reliable())?;
        let reset = advertise(&mut node, RESET_TOPIC, publisher_qos())?;
        Ok(StandInFeed {
            _context: context,
            _node: node,
            expert,
            scene,
            reset,
            latest: None,
            arrived: 0,
            newest_scene: None,
            log: LogLimiter::new(std::time::Duration::from_secs(2)),
        })
    }

    /// Take what has arrived since the last call. Steps of an older scene than the newest one
    /// announced are dropped: they describe a world that has been reset.
    pub fn poll(&mut self) {
        while let Ok(Some((m, _))) = self.scene.take() {
            match serde_json::from_str::<StandInScene>(&m.data) {
                Ok(s) if self.newest_scene.as_ref().is_none_or(|n| s.number >= n.number) => {
                    self.newest_scene = Some(s)
                }
                Ok(_) => {}
                Err(e) => self.log.warn(
                    "scene",
                    Instant::now(),
                    &format!("ignoring an unreadable {SCENE_TOPIC} message {:?}: {e}", m.data),
                ),
            }
        }
        while let Ok(Some((m, _))) = self.expert.take() {
            match ExpertStep::from_msg(&m) {
                Ok(step) => {
                    self.arrived += 1;
                    if self.latest.as_ref().is_none_or(|(_, l)| step.scene >= l.scene) {
                        self.latest = Some((self.arrived, step));
                    }
                }
                Err(e) => self.log.warn(
                    "expert",
                    Instant::now(),
                    &format!("ignoring a malformed {EXPERT_TOPIC} message: {e}"),
                ),
            }
        }
    }

    /// The scene the stand-in last announced (None: no stand-in heard, e.g. the real cell).
    pub fn scene(&self) -> Option<&StandInScene> {
        self.newest_scene.as_ref()
    }

    /// The newest expert step of the announced scene and its number (1 for the first to arrive).
    pub fn latest(&self) -> Option<(u64, &ExpertStep)> {
        let scene = self.newest_scene.as_ref()?.number;
        self.latest.as_ref().filter(|(_, s)| s.scene == scene).map(|(n, s)| (*n, s))
    }

    /// Whether the stand-in's own check last said the announced scene's task is done.
    pub fn succeeded(&self) -> bool {
        self.latest().is_some_and(|(_, s)| s.success)
    }

    /// Ask the stand-in for the scene of `seed`; [`StandInFeed::scene`] says when it is there.
    pub fn request_reset(&mut self, seed: u64) -> Result<(), RosError> {
        self.reset
            .publish(msg::UInt64 { data: seed })
            .map_err(|e| RosError::Setup(format!("publishing on {RESET_TOPIC}: {e}")))
    }
}

/// The topics of the stand-in node.
#[derive(Debug, Clone)]
pub struct CellNodeSpec {
    pub domain_id: u16,
    pub node_name: String,
    pub image_topic: String,
    pub info_topic: String,
    pub joints_topic: String,
    pub twist_topic: String,
    pub joint_velocity_topic: String,
    pub trajectory_topic: String,
    pub pose_topic: String,
    pub gripper_topic: String,
    /// The stand-in's own topics (expert, scene, reset); without them it speaks only the robot's,
    /// and looks like a real cell.
    pub stand_in_topics: bool,
}

/// One point of a joint trajectory as the stand-in follows it.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryPoint {
    pub time_from_start_s: f64,
    /// In [`JOINT_NAMES`] order.
    pub positions: [f64; 6],
    pub velocities: [f64; 6],
}

/// A motion command as it arrived.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    /// Flange linear (m/s) and angular (rad/s) velocity in the base frame.
    Twist {
        linear: [f64; 3],
        angular: [f64; 3],
    },
    JointVelocities([f64; 6]),
    /// Followed from receipt until its last point's time, then the arm holds there.
    Trajectory(Vec<TrajectoryPoint>),
    /// A flange target in the base frame, reached and then held.
    Pose(nalgebra::Isometry3<f64>),
}

/// What arrived since the last call.
#[derive(Debug, Default)]
pub struct Inbox {
    /// Motion commands in arrival order (lock-step advances one period for each).
    pub motions: Vec<(Motion, Instant)>,
    /// The newest gripper knuckle position, radians.
    pub gripper_rad: Option<f64>,
    /// The seed of the newest reset request ([`RESET_TOPIC`]).
    pub reset_seed: Option<u64>,
}

pub struct CellNode {
    // Dropping the node and context shuts DDS down; they must outlive the entities.
    _context: Context,
    _node: Node,
    image: Publisher<msg::Image>,
    info: Publisher<msg::CameraInfo>,
    joints: Publisher<msg::JointState>,
    own: Option<OwnTopics>,
    twist: Subscription<msg::TwistStamped>,
    joint_velocities: Subscription<msg::Float64MultiArray>,
    trajectory: Subscription<msg::JointTrajectory>,
    pose: Subscription<msg::PoseStamped>,
    gripper: Subscription<msg::Float64MultiArray>,
    log: LogLimiter,
    /// Commands refused (malformed, non-finite, wrong frame or length) and failed publishes.
    pub rejected: u64,
    pub publish_failed: u64,
}

/// The stand-in's topics outside the robot's set.
struct OwnTopics {
    expert: Publisher<msg::Float64MultiArray>,
    scene: Publisher<msg::StringMsg>,
    reset: Subscription<msg::UInt64>,
}

/// Commands are reliable, keep-last 10: a command is not lost to a burst of sensor traffic.
fn command_qos() -> ros2_client::QosProfile {
    subscription_qos(QosChoice::Reliable).history(ros2_client::qos::History::KeepLast { depth: 10 })
}

impl CellNode {
    pub fn create(spec: &CellNodeSpec) -> Result<CellNode, RosError> {
        let (context, mut node) = new_node(spec.domain_id, &spec.node_name)?;
        let own = match spec.stand_in_topics {
            true => Some(OwnTopics {
                expert: advertise(&mut node, EXPERT_TOPIC, publisher_qos())?,
                scene: advertise(&mut node, SCENE_TOPIC, publisher_qos())?,
                reset: subscribe(&mut node, RESET_TOPIC, command_qos())?,
            }),
            false => None,
        };
        let n = CellNode {
            image: advertise(&mut node, &spec.image_topic, publisher_qos())?,
            info: advertise(&mut node, &spec.info_topic, publisher_qos())?,
            joints: advertise(&mut node, &spec.joints_topic, publisher_qos())?,
            own,
            twist: subscribe(&mut node, &spec.twist_topic, command_qos())?,
            joint_velocities: subscribe(&mut node, &spec.joint_velocity_topic, command_qos())?,
            trajectory: subscribe(&mut node, &spec.trajectory_topic, command_qos())?,
            pose: subscribe(&mut node, &spec.pose_topic, command_qos())?,
            gripper: subscribe(&mut node, &spec.gripper_topic, command_qos())?,
            _context: context,
            _node: node,
            log: LogLimiter::new(std::time::Duration::from_secs(2)),
            rejected: 0,
            publish_failed: 0,
        };
        tracing::info!(
            "ROS 2 node /{} on domain {}: images → {} (+ {}), joints → {}; commands ← {} (twist), {} (joint velocities), {} (trajectories), {} (poses), {} (gripper); {}",
            spec.node_name,
            spec.domain_id,
            spec.image_topic,
            spec.info_topic,
            spec.joints_topic,
            spec.twist_topic,
            spec.joint_velocity_topic,
            spec.trajectory_topic,
            spec.pose_topic,
            spec.gripper_topic,
            if spec.stand_in_topics {
                format!("its own: {EXPERT_TOPIC}, {SCENE_TOPIC}, {RESET_TOPIC}")
            } else {
                "none of its own (--as-real-cell: no scene, reset or expert)".to_owned()
            }
        );
        Ok(n)
    }

    pub fn publish_image(&mut self, image: msg::Image, info: msg::CameraInfo) {
        let r = self
            .image
            .publish(image)
            .map_err(|e| e.to_string())
            .and_then(|_| self.info.publish(info).map_err(|e| e.to_string()));
        self.note_publish(r);
    }

    pub fn publish_joints(&mut self, joints: msg::JointState) {
        let r = self.joints.publish(joints).map_err(|e| e.to_string());
        self.note_publish(r);
    }

    /// The expert's next step: its action for the current state and the success check.
    /// (Nothing without the stand-in's own topics, as from here on.)
    pub fn publish_expert(&mut self, step: &ExpertStep) {
        let Some(own) = &self.own else { return };
        let r = own.expert.publish(step.to_msg()).map_err(|e| e.to_string());
        self.note_publish(r);
    }

    pub fn publish_scene(&mut self, scene: &StandInScene) {
        let Some(own) = &self.own else { return };
        let text = serde_json::to_string(scene).unwrap_or_default();
        let r = own.scene.publish(msg::StringMsg { data: text }).map_err(|e| e.to_string());
        self.note_publish(r);
    }

    fn note_publish(&mut self, r: Result<(), String>) {
        if let Err(e) = r {
            self.publish_failed += 1;
            self.log.warn("publish", Instant::now(), &format!("publish failed: {e}"));
        }
    }

    fn refuse(&mut self, key: &'static str, why: String) {
        refuse(&mut self.rejected, &mut self.log, key, why);
    }

    /// Everything that arrived since the last call. Bad commands are refused (counted and
    /// logged) and count as a stop: a driver that cannot read its command does not move.
    pub fn take(&mut self) -> Inbox {
        let mut inbox = Inbox::default();
        let mut refused = |key, why| refuse(&mut self.rejected, &mut self.log, key, why);
        let motions = &mut inbox.motions;
        let stop = Some(Motion::JointVelocities([0.0; 6]));
        drain(
            &self.twist,
            ["twist", "twist-decode"],
            check_twist,
            stop.clone(),
            &mut refused,
            motions,
        );
        let velocities =
            |m: &msg::Float64MultiArray| finite_array::<6>(&m.data, "joint velocity command");
        let velocities = |m: &_| velocities(m).map(Motion::JointVelocities);
        let keys = ["joint-velocities", "joint-velocities-decode"];
        drain(&self.joint_velocities, keys, velocities, stop.clone(), &mut refused, motions);
        // A joint trajectory controller ignores a trajectory it rejects: the one it follows
        // goes on (ros2_controllers' topic_callback, docs/real-cell.md).
        let trajectory = |m: &_| check_trajectory(m).map(Motion::Trajectory);
        let keys = ["trajectory", "trajectory-decode"];
        drain(&self.trajectory, keys, trajectory, None, &mut refused, motions);
        let pose = |m: &_| check_pose(m).map(Motion::Pose);
        drain(&self.pose, ["pose", "pose-decode"], pose, stop, &mut refused, motions);
        loop {
            match self.gripper.take() {
                Ok(Some((m, _))) => match finite_array::<1>(&m.data, "gripper command") {
                    Ok([g]) => inbox.gripper_rad = Some(g),
                    Err(why) => self.refuse("gripper", why),
                },
                Ok(None) => break,
                Err(e) => {
                    self.refuse("gripper-decode", format!("undecodable Float64MultiArray: {e}"))
                }
            }
        }
        while let Some(own) = &self.own {
            match own.reset.take() {
                Ok(Some((m, _))) => inbox.reset_seed = Some(m.data),
                Ok(None) => break,
                Err(e) => {
                    self.refuse("reset-decode", format!("undecodable UInt64 on {RESET_TOPIC}: {e}"))
                }
            }
        }
        inbox
    }
}

/// A refused command: counted, and logged (rate-limited per `key`).
fn refuse(rejected: &mut u64, log: &mut LogLimiter, key: &'static str, why: String) {
    *rejected += 1;
    log.warn(key, Instant::now(), &format!("refused a command, holding still instead: {why}"));
}

/// Every motion command waiting on `sub`, in arrival order, each checked by `check`: one that
/// fails it is refused under `keys[0]` and becomes `instead` (a stop, or nothing where the
/// controller ignores what it rejects); one that does not decode is refused under `keys[1]`.
fn drain<M: serde::de::DeserializeOwned + 'static>(
    sub: &Subscription<M>,
    keys: [&'static str; 2],
    check: impl Fn(&M) -> Result<Motion, String>,
    instead: Option<Motion>,
    refused: &mut impl FnMut(&'static str, String),
    motions: &mut Vec<(Motion, Instant)>,
) {
    loop {
        match sub.take() {
            Ok(Some((m, _))) => {
                let motion = check(&m).map(Some).unwrap_or_else(|why| {
                    refused(keys[0], why);
                    instead.clone()
                });
                motions.extend(motion.map(|m| (m, Instant::now())));
            }
            Ok(None) => break,
            Err(e) => {
                let name = std::any::type_name::<M>().rsplit("::").next().unwrap_or_default();
                refused(keys[1], format!("undecodable {name}: {e}"))
            }
        }
    }
}

fn check_twist(m: &msg::TwistStamped) -> Result<Motion, String> {
    let frame = m.header.frame_id.as_str();
    if !(frame.is_empty() || frame == "base_link" || frame == "base") {
        return Err(format!("twist in frame {frame:?}; the stand-in takes base_link twists only"));
    }
    let (l, a) = (&m.twist.linear, &m.twist.angular);
    let linear = [l.x, l.y, l.z];
    let angular = [a.x, a.y, a.z];
    if linear.iter().chain(&angular).any(|v| !v.is_finite()) {
        return Err(format!("non-finite twist {linear:?} {angular:?}"));
    }
    Ok(Motion::Twist { linear, angular })
}

fn check_pose(m: &msg::PoseStamped) -> Result<nalgebra::Isometry3<f64>, String> {
    let frame = m.header.frame_id.as_str();
    if !(frame.is_empty() || frame == "base_link" || frame == "base") {
        return Err(format!("pose in frame {frame:?}; the stand-in takes base_link targets only"));
    }
    let (p, q) = (&m.pose.position, &m.pose.orientation);
    let values = [p.x, p.y, p.z, q.x, q.y, q.z, q.w];
    if values.iter().any(|v| !v.is_finite()) {
        return Err(format!("non-finite pose {values:?}"));
    }
    let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(format!("the orientation's quaternion has norm {norm}, expected 1"));
    }
    let rotation =
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
    Ok(nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(p.x, p.y, p.z), rotation))
}

/// The trajectory's points in the UR joint order, checked as the controller checks a goal for
/// position-commanded joints (the UR driver's): the six arm joints named once each, positions and
/// velocities finite, times strictly increasing.
fn check_trajectory(m: &msg::JointTrajectory) -> Result<Vec<TrajectoryPoint>, String> {
    use crate::spaces::JOINT_NAMES;
    let order: Vec<usize> = JOINT_NAMES
        .iter()
        .map(|j| match m.joint_names.iter().filter(|n| n == j).count() {
            1 => m
                .joint_names
                .iter()
                .position(|n| n == j)
                .ok_or_else(|| format!("trajectory lacks joint {j}")),
            0 => Err(format!("trajectory lacks joint {j}")),
            _ => Err(format!("trajectory names joint {j} twice")),
        })
        .collect::<Result<_, _>>()?;
    if m.joint_names.len() != 6 {
        return Err(format!(
            "trajectory names {} joints, expected the six UR joints",
            m.joint_names.len()
        ));
    }
    // As the joint trajectory controller validates one (validate_trajectory_msg): no points is
    // an error, not "hold", and the last point must be at rest.
    if m.points.is_empty() {
        return Err("trajectory has no points (a controller rejects it and keeps the trajectory it follows)".into());
    }
    if m.points
        .last()
        .is_some_and(|p| p.velocities.iter().any(|v| v.abs() > f64::from(f32::EPSILON)))
    {
        return Err("trajectory's last point is not at rest (allow_nonzero_velocity_at_trajectory_end is false by default)".into());
    }
    let mut last_t = 0.0;
    m.points
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let t = p.time_from_start.as_secs_f64();
            if !(t > last_t || (k == 0 && t >= 0.0)) {
                return Err(format!(
                    "trajectory point {k} at {t} s does not come after the one before"
                ));
            }
            last_t = t;
            let velocities =
                finite_array::<6>(&p.velocities, &format!("trajectory point {k} velocities"))?;
            let positions =
                finite_array::<6>(&p.positions, &format!("trajectory point {k} positions"))?;
            Ok(TrajectoryPoint {
                time_from_start_s: t,
                positions: std::array::from_fn(|i| positions[order[i]]),
                velocities: std::array::from_fn(|i| velocities[order[i]]),
            })
        })
        .collect()
}

fn finite_array<const N: usize>(data: &[f64], what: &str) -> Result<[f64; N], String> {
    let v: [f64; N] =
        data.try_into().map_err(|_| format!("{what} has {} values, expected {N}", data.len()))?;
    if v.iter().any(|x| !x.is_finite()) {
        return Err(format!("non-finite {what} {v:?}"));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_steps_round_trip_and_malformed_ones_are_named() {
        let step =
            ExpertStep { scene: 3, success: true, action: [0.01, -0.02, 0.0, 0.0, 0.0, 0.1, 1.0] };
        assert_eq!(ExpertStep::from_msg(&step.to_msg()), Ok(step.clone()));
        let mut short = step.to_msg();
        short.data.pop();
        assert!(ExpertStep::from_msg(&short).is_err_and(|e| e.contains("8 values, expected 9")));
        let mut nan = step.to_msg();
        nan.data[4] = f64::NAN;
        assert!(ExpertStep::from_msg(&nan).is_err());
        let mut fractional_scene = step.to_msg();
        fractional_scene.data[0] = 1.5;
        assert!(ExpertStep::from_msg(&fractional_scene).is_err());
    }

    #[test]
    fn bad_commands_are_named() {
        let mut t = msg::TwistStamped::default();
        t.header.frame_id = "tool0".into();
        assert!(check_twist(&t).expect_err("frame").contains("tool0"));
        t.header.frame_id = "base_link".into();
        t.twist.linear.y = f64::NAN;
        assert!(check_twist(&t).expect_err("nan").contains("non-finite"));
        t.twist.linear.y = 0.1;
        assert_eq!(
            check_twist(&t),
            Ok(Motion::Twist { linear: [0.0, 0.1, 0.0], angular: [0.0; 3] })
        );
        assert!(finite_array::<6>(&[0.0; 5], "joint velocity command")
            .expect_err("short")
            .contains("5 values, expected 6"));
        assert!(finite_array::<1>(&[f64::INFINITY], "gripper command")
            .expect_err("inf")
            .contains("non-finite"));
    }

    #[test]
    #[allow(clippy::float_cmp)] // the values are moved between joints, never computed
    fn trajectories_are_reordered_and_checked() {
        // What the control step sends: one period at speed, then a ramp to rest.
        let point = |t: f64, velocities: [f64; 6]| msg::JointTrajectoryPoint {
            positions: velocities.map(|v| v * 10.0).to_vec(),
            velocities: velocities.to_vec(),
            time_from_start: msg::Duration::from_secs_f64(t),
            ..Default::default()
        };
        let mut t = msg::JointTrajectory {
            header: msg::Header::default(),
            joint_names: crate::spaces::JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
            points: vec![point(0.1, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]), point(0.2, [0.0; 6])],
        };
        // The driver takes any joint order; the stand-in puts them back in the UR order.
        t.joint_names.swap(0, 5);
        for p in &mut t.points {
            p.velocities.swap(0, 5);
            p.positions.swap(0, 5);
        }
        let points = check_trajectory(&t).expect("valid");
        assert_eq!(points[0].velocities, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        assert_eq!(points[0].positions, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(points[1].velocities, [0.0; 6]);
        let mut bad = t.clone();
        bad.joint_names[1] = bad.joint_names[0].clone();
        let e = check_trajectory(&bad).expect_err("duplicate");
        assert!(e.contains("twice") || e.contains("lacks joint shoulder_lift_joint"), "{e}");
        let mut bad = t.clone();
        bad.points[1].time_from_start = bad.points[0].time_from_start;
        assert!(check_trajectory(&bad).expect_err("times").contains("does not come after"));
        let mut bad = t.clone();
        bad.points[0].velocities[2] = f64::NAN;
        assert!(check_trajectory(&bad).expect_err("nan").contains("non-finite"));
        // Position-commanded joints need positions: a trajectory of velocities alone is refused.
        let mut bad = t;
        bad.points[1].positions.clear();
        assert!(check_trajectory(&bad)
            .expect_err("no positions")
            .contains("positions has 0 values"));
    }
}
