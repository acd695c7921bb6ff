//! Launch configs (`launch_configs/*.toml`) and the calibration files they point to
//! (`calib/*.toml`): typed, unknown fields refused, ranges checked, every error naming the file
//! and the field.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::policy::Precision;
use crate::robot::homing::HomeMotion;
use crate::robot::safety::{Limits, Workspace};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error(
        "cannot find {path} in the working directory ({cwd}) or in mcr's folders ({roots}): give a path that exists, or set MCR_HOME to the folder that holds launch_configs/ and calib/",
        cwd = cwd.display(),
        roots = roots.iter().map(|r| r.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    Missing { path: PathBuf, cwd: PathBuf, roots: Vec<PathBuf> },
    #[error("{path}: {why}")]
    Parse { path: PathBuf, why: String },
    #[error("{path}: {field} {why}")]
    Field { path: PathBuf, field: String, why: String },
}

/// Delivery a subscription asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QosChoice {
    /// Matches reliable and best-effort publishers alike; keeps only the newest sample.
    BestEffort,
    Reliable,
}

/// How end-effector commands reach the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputInterface {
    /// `geometry_msgs/TwistStamped` for MoveIt Servo.
    Twist,
    /// `trajectory_msgs/JointTrajectory` from mcr's own differential IK, for the UR driver's
    /// `scaled_joint_trajectory_controller`: each command ends at rest `trajectory_horizon_periods`
    /// periods after it was sent, so a silent mcr means a stop on the robot's side.
    JointTrajectory,
    /// `std_msgs/Float64MultiArray` joint velocities for a raw forward velocity controller, which
    /// keeps the last command forever (ros2_controllers#95): only with `output.external_timeout_ms`.
    JointVelocity,
    /// `geometry_msgs/PoseStamped`: where the flange should be one period from now; a silent mcr
    /// leaves the arm at that target.
    Pose,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RosSection {
    /// DDS domain; when absent, `ROS_DOMAIN_ID` from the environment, else 0.
    pub domain_id: Option<u16>,
    pub node_name: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    pub image_topic: String,
    pub qos: QosChoice,
    /// Older images stop the arm, judged by arrival and by header stamp.
    pub max_age_ms: u64,
    /// How far the camera PC's clock may be from this one's: stamps further ahead of the wall
    /// clock are refused, and the stamp age may exceed `max_age_ms` by this much.
    pub clock_tolerance_ms: u64,
    /// Frames outside these bounds are refused in the ROS thread, before anything is allocated.
    pub max_width: u32,
    pub max_height: u32,
    /// Longer side / shorter side.
    pub max_aspect: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointsSection {
    pub topic: String,
    pub qos: QosChoice,
    /// Older joint states stop the arm.
    pub max_age_ms: u64,
    /// Joint names the driver publishes besides the arm's and the gripper's.
    #[serde(default)]
    pub ignored_names: Vec<String>,
    /// Where the gripper's knuckle joint comes from when its driver publishes it on a topic of its
    /// own (the Robotiq driver under a controller manager of its own); absent: in `topic`'s
    /// messages, beside the arm's joints.
    #[serde(default)]
    pub gripper_topic: Option<String>,
    /// That stream's own age limit, by arrival and by stamp (a gripper's state often comes
    /// slower than the arm's).
    #[serde(default = "JointsSection::default_gripper_max_age_ms")]
    pub gripper_max_age_ms: u64,
}

impl JointsSection {
    fn default_gripper_max_age_ms() -> u64 {
        100
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperSection {
    /// The knuckle joint in `/joint_states` (Robotiq 2F-85: robotiq_85_left_knuckle_joint).
    pub joint_name: String,
    pub closed_position_rad: f64,
    /// Float64MultiArray position commands (a ros2_control forward position controller).
    pub command_topic: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSection {
    pub rate_hz: f64,
    pub device: String,
    pub precision: Precision,
    /// Whether `precision = "auto"` may run the int8 encoder the bundle carries (`mcr quantize`).
    #[serde(default)]
    pub allow_int8: bool,
    /// libtorch threads; 0 leaves libtorch's default.
    pub threads: usize,
    /// How often the timing summary is logged.
    pub summary_period_s: f64,
    /// What starts a step on the cell: a new camera frame (the default) or a fixed tick.
    #[serde(default)]
    pub trigger: Trigger,
}

/// What starts a control step on the cell (in-process episodes step on simulated time).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    /// A camera frame's arrival, so a step sees the newest frame as soon as it lands: within
    /// 10 % of one period after the last step began (so frames at a multiple of the rate lock
    /// the steps onto them, and the loop never runs more than 10 % faster than the rate), or
    /// one period and 10 % after it when no frame arrives then (the watchdog still runs).
    #[default]
    Frame,
    /// Every period on a fixed schedule, whenever the frames come: a regular grid of recorded
    /// actions (what keyboard demos want).
    Tick,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSection {
    pub interface: OutputInterface,
    pub topic: String,
    pub frame_id: String,
    /// joint_trajectory: each command's last point, at rest, this many control periods after it
    /// is sent (the robot-side deadman's horizon).
    pub trajectory_horizon_periods: f64,
    /// joint_velocity only, and required there: the timeout of whatever outside mcr stops the arm
    /// when commands stop (the forward velocity controller has none).
    #[serde(default)]
    pub external_timeout_ms: Option<u64>,
    /// twist only, and required there: MoveIt Servo's `incoming_command_timeout` on this cell,
    /// how long Servo carries the last twist on its own. The safety filter checks every twist
    /// over that long, so it must be what Servo really has.
    #[serde(default)]
    pub servo_timeout_ms: Option<u64>,
}

impl OutputSection {
    /// How long the robot's side carries a twist or a joint velocity on its own once commands
    /// stop (the config's validation makes sure the interface's field is there).
    pub fn carried_for(&self, period: std::time::Duration) -> std::time::Duration {
        let ms = match self.interface {
            OutputInterface::Twist => self.servo_timeout_ms,
            OutputInterface::JointVelocity => self.external_timeout_ms,
            OutputInterface::JointTrajectory | OutputInterface::Pose => None,
        };
        ms.map_or(period, std::time::Duration::from_millis)
    }
}

/// Calibration files, relative to the launch config's folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFiles {
    pub limits: PathBuf,
    pub workspace: PathBuf,
    pub camera: PathBuf,
    pub home: PathBuf,
}

/// `launch_configs/robot.toml`: everything `mcr run` needs besides the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    pub ros: RosSection,
    pub camera: CameraSection,
    pub joints: JointsSection,
    pub gripper: GripperSection,
    pub control: ControlSection,
    pub output: OutputSection,
    pub calibration: CalibrationFiles,
    /// Only `mcr teleop` reads it (launch_configs/teleop.toml).
    #[serde(default)]
    pub teleop: Option<TeleopSection>,
    /// Where the features come from; without it, the bundle's encoder on this PC.
    #[serde(default)]
    pub encoder: Option<EncoderSection>,
}

/// The split deployment: the encoder on another host (`mcr serve`), the head and the safety
/// filter here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSection {
    pub remote: RemoteEncoder,
    /// How `mcr serve` takes the camera: `raw` (sensor_msgs/Image on camera.image_topic), or
    /// `compressed` (JPEG sensor_msgs/CompressedImage on `<camera.image_topic>/compressed`, as
    /// image_transport's compressed plugin publishes it: about a twentieth of the bytes on the
    /// LAN, decoded on the encoder host).
    #[serde(default)]
    pub image_transport: ImageTransport,
}

/// A camera stream as image_transport names its forms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageTransport {
    #[default]
    Raw,
    Compressed,
}

/// The features an encoder host publishes for this PC.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteEncoder {
    /// Where `mcr serve` publishes them (best effort, keep last 1, as the camera).
    pub topic: String,
    /// The encoder file they must come from; the bundle's when absent. Features from any other
    /// encoder hold the arm.
    #[serde(default)]
    pub sha256: Option<String>,
}

/// How `mcr teleop` drives and records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopSection {
    /// Flange speed while a motion key is held, at speed level 1 (the `=` / `-` keys scale it).
    pub linear_m_s: f64,
    pub angular_rad_s: f64,
    /// A key counts as held this long after its last repeat (terminals send no releases).
    pub key_hold_ms: u64,
    /// Subscribed for the recording.
    pub camera_info_topic: String,
    /// "jpeg" or "raw".
    pub image_format: String,
    pub jpeg_quality: u8,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimCameraSection {
    /// sensor_msgs/Image, rgb8, as realsense2_camera publishes it.
    pub image_topic: String,
    pub info_topic: String,
    pub rate_hz: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimJointsSection {
    pub topic: String,
    /// The UR driver publishes at 500 Hz.
    pub rate_hz: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimCommandsSection {
    /// geometry_msgs/TwistStamped in base_link, as MoveIt Servo takes it.
    pub twist_topic: String,
    /// std_msgs/Float64MultiArray of six joint velocities (the forward velocity controller): like
    /// the real one, it keeps the last command until the next, without a timeout.
    pub joint_velocity_topic: String,
    /// trajectory_msgs/JointTrajectory (scaled_joint_trajectory_controller): followed until its
    /// last point, then the arm holds there.
    pub trajectory_topic: String,
    /// geometry_msgs/PoseStamped targets in base_link (a Cartesian controller's target frame):
    /// each reached in `pose_reach_ms` along a straight line and a slerp, then held.
    pub pose_topic: String,
    pub pose_reach_ms: u64,
    /// MoveIt Servo's `incoming_command_timeout`: a twist older than this stops the arm.
    pub servo_timeout_ms: u64,
    /// A reset is the arm put home by hand: for this long after it the cell ignores motion
    /// commands, as a UR in freedrive ignores external control. Commands sent before the
    /// commander saw the arm at home then cannot land on a teleported arm (a hand is never that
    /// fast), while a commander that keeps sending a pose from before the move still drives it.
    pub reset_hands_on_ms: u64,
}

/// How simulated time advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClockMode {
    /// Simulated time follows the wall clock, as the real cell does.
    RealTime,
    /// Each motion command advances simulated time by one period, so a slow consumer sees the
    /// same episode as a fast one; while it waits, the sensors repeat their last reading.
    LockStep,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClockSection {
    pub mode: ClockMode,
    /// Simulated time one command buys in lock-step mode: the consumer's control period.
    pub lock_step_period_s: f64,
}

/// `launch_configs/sim.toml`: the MuJoCo stand-in as a ROS 2 node with the real cell's topics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    pub ros: RosSection,
    pub camera: SimCameraSection,
    pub joints: SimJointsSection,
    pub gripper: GripperSection,
    pub commands: SimCommandsSection,
    pub clock: ClockSection,
    pub calibration: CalibrationFiles,
}

/// A sim launch config with its calibration files read and checked.
#[derive(Debug, Clone)]
pub struct SimSetup {
    pub path: PathBuf,
    pub config: SimConfig,
    /// In-process episodes (collection, rollouts) command through the same safety filter.
    pub limits: Limits,
    pub workspace: Workspace,
    pub camera: CameraCalibration,
    pub home: Home,
}

/// calib/camera.toml: the RealSense's intrinsics and where it sits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraCalibration {
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Camera optical frame in the robot base frame.
    pub base_from_camera_translation_m: [f64; 3],
    /// Quaternion x, y, z, w.
    pub base_from_camera_rotation_xyzw: [f64; 4],
}

/// calib/home.toml: the pose episodes start from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Home {
    pub joint_positions_rad: [f64; 6],
    /// How fast a return home between episodes on a real cell moves each joint, at most.
    #[serde(default = "Home::default_speed")]
    pub speed_rad_s: f64,
    /// How near every joint must be for the arm to count as home.
    #[serde(default = "Home::default_tolerance")]
    pub tolerance_rad: f64,
}

impl Home {
    fn default_speed() -> f64 {
        0.2
    }

    fn default_tolerance() -> f64 {
        0.005
    }

    /// The return home this file describes.
    pub fn motion(&self) -> HomeMotion {
        HomeMotion {
            target_rad: self.joint_positions_rad,
            speed_rad_s: self.speed_rad_s,
            tolerance_rad: self.tolerance_rad,
        }
    }
}

/// A launch config with its calibration files read and checked.
#[derive(Debug, Clone)]
pub struct RobotSetup {
    pub path: PathBuf,
    pub config: RobotConfig,
    pub limits: Limits,
    pub workspace: Workspace,
    pub camera: CameraCalibration,
    pub home: Home,
}

/// Where mcr's own files (launch_configs/, calib/, policies/) are looked for when a relative
/// path is not under the working directory, in order: `MCR_HOME`; an install beside the binary
/// (`<prefix>/bin/mcr` with `<prefix>/share/mcr`, as scripts/install.sh lays it out); the
/// checkout whose `target/release/` (or `target/release/deps/`) holds the binary; the checkout
/// it was compiled in. So the default configs are found from any working directory.
pub fn data_roots() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> =
        std::env::var_os("MCR_HOME").map(PathBuf::from).into_iter().collect();
    if let Some(bin) = std::env::current_exe().ok().and_then(|exe| exe.parent().map(Path::to_owned))
    {
        // Only folders that are one (a shared target folder's ancestors are not).
        roots.extend(
            [bin.join("../share/mcr"), bin.join("../.."), bin.join("../../..")]
                .into_iter()
                .filter(|r| r.join("launch_configs").is_dir()),
        );
    }
    roots.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    roots.into_iter().filter_map(|r| r.canonicalize().ok()).fold(Vec::new(), |mut seen, r| {
        if !seen.contains(&r) {
            seen.push(r);
        }
        seen
    })
}

/// `path` itself where it exists (or is absolute), else the first of [`data_roots`] that holds
/// it; `None` where none does.
pub fn locate(path: &Path) -> Option<PathBuf> {
    if path.is_absolute() || path.exists() {
        return Some(path.to_owned());
    }
    let found = data_roots().into_iter().map(|root| root.join(path)).find(|p| p.exists())?;
    tracing::info!(
        "{} is not under the working directory: using {}",
        path.display(),
        found.display()
    );
    Some(found)
}

/// [`locate`]d, or the error that says where it was looked for.
fn located(path: &Path) -> Result<PathBuf, ConfigError> {
    locate(path).ok_or_else(|| ConfigError::Missing {
        path: path.to_owned(),
        cwd: std::env::current_dir().unwrap_or_default(),
        roots: data_roots(),
    })
}

/// Read a TOML file into `T` ([`locate`]d); the error names the file (toml's message names the
/// field and line).
pub fn read_toml<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let path = &located(path)?;
    let text = std::fs::read_to_string(path)
        .map_err(|cause| ConfigError::Io { path: path.to_owned(), cause })?;
    toml::from_str(&text)
        .map_err(|e| ConfigError::Parse { path: path.to_owned(), why: e.to_string() })
}

/// Range checks: `Err((field, why))`.
type Check = Result<(), (String, String)>;

/// The largest message the patched RustDDS reassembles (vendor/rustdds, `MAX_SAMPLE_BYTES`).
const MAX_DDS_SAMPLE_BYTES: u64 = 64 << 20;

/// The longest any robot-side deadman may carry a command: past this, a dead mcr is a robot
/// moving on its own for too long, whatever the filter allows per second.
const MAX_HORIZON_S: f64 = 1.0;

/// `v` finite and in `range`, or the field named with the range.
fn within(field: &str, v: f64, range: std::ops::RangeInclusive<f64>, unit: &str) -> Check {
    if v.is_finite() && range.contains(&v) {
        Ok(())
    } else {
        Err((field.into(), format!("is {v}, expected {} to {} {unit}", range.start(), range.end())))
    }
}

fn positive(field: &str, v: f64) -> Check {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err((field.into(), format!("is {v}, expected a positive number")))
    }
}

fn topic(field: &str, t: &str) -> Check {
    if t.starts_with('/') && t.len() > 1 && !t.ends_with('/') && !t.contains("//") {
        Ok(())
    } else {
        Err((
            field.into(),
            format!("is {t:?}, expected an absolute ROS topic name like /joint_states"),
        ))
    }
}

impl RobotConfig {
    fn validate(&self) -> Check {
        // Below 5 Hz every deadman horizon in periods is seconds of unsupervised motion.
        within("control.rate_hz", self.control.rate_hz, 5.0..=100.0, "Hz")?;
        positive("control.summary_period_s", self.control.summary_period_s)?;
        within(
            "gripper.closed_position_rad",
            self.gripper.closed_position_rad,
            0.01..=std::f64::consts::PI,
            "rad",
        )?;
        topic("camera.image_topic", &self.camera.image_topic)?;
        topic("joints.topic", &self.joints.topic)?;
        if let Some(t) = &self.joints.gripper_topic {
            topic("joints.gripper_topic", t)?;
            if *t == self.joints.topic {
                return Err((
                    "joints.gripper_topic".into(),
                    format!("is {t:?}, the arm's own topic: leave it out when the knuckle is in the arm's joint states"),
                ));
            }
        }
        topic("gripper.command_topic", &self.gripper.command_topic)?;
        topic("output.topic", &self.output.topic)?;
        if let Some(EncoderSection { remote, .. }) = &self.encoder {
            topic("encoder.remote.topic", &remote.topic)?;
            if remote.topic == self.camera.image_topic {
                return Err((
                    "encoder.remote.topic".into(),
                    format!(
                        "is {:?}, the camera's own topic: name the topic mcr serve publishes on",
                        remote.topic
                    ),
                ));
            }
            if let Some(sha) = &remote.sha256 {
                if sha.len() != 64
                    || !sha.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
                {
                    return Err(("encoder.remote.sha256".into(), format!("is {sha:?}, expected 64 lowercase hex digits (sha256sum of the encoder file)")));
                }
            }
        }
        let o = &self.output;
        if !(o.trajectory_horizon_periods.is_finite()
            && (1.5..=5.0).contains(&o.trajectory_horizon_periods))
        {
            return Err((
                "output.trajectory_horizon_periods".into(),
                format!(
                    "is {}, expected 1.5 to 5 (one period of motion, then a ramp to rest)",
                    o.trajectory_horizon_periods
                ),
            ));
        }
        // At 5 Hz or more, 5 periods are at most MAX_HORIZON_S: a trajectory's deadman is capped
        // in seconds by the two ranges together.
        // Each robot-side timeout is required by its interface; the external watchdog's means
        // nothing elsewhere, while a Servo timeout may stay in a config moved to another.
        let timeouts = [
            (OutputInterface::Twist, "output.servo_timeout_ms", o.servo_timeout_ms, None,
             "is missing: state MoveIt Servo's incoming_command_timeout on this cell (docs/real-cell.md's bring-up sets 200 ms); the safety filter checks every twist over that long"),
            (OutputInterface::JointVelocity, "output.external_timeout_ms", o.external_timeout_ms, Some("joint_velocity"),
             "is missing: a forward velocity controller keeps its last command if mcr dies; use interface = \"joint_trajectory\", or name the timeout of the watchdog that protects this controller"),
        ];
        for (interface, key, value, only_for, missing) in timeouts {
            match (o.interface == interface, value, only_for) {
                (true, None, _) => return Err((key.into(), missing.into())),
                (true, Some(ms), _) if ms == 0 || ms as f64 > MAX_HORIZON_S * 1e3 => {
                    return Err((
                        key.into(),
                        format!("is {ms}, expected 1 to {}", MAX_HORIZON_S * 1e3),
                    ))
                }
                (false, Some(_), Some(name)) => {
                    return Err((key.into(), format!("is only for interface = \"{name}\"")))
                }
                _ => {}
            }
        }
        let c = &self.camera;
        if c.clock_tolerance_ms > 600_000 {
            return Err((
                "camera.clock_tolerance_ms".into(),
                format!("is {}, expected at most 600000", c.clock_tolerance_ms),
            ));
        }
        if !(16..=16384).contains(&c.max_width) || !(16..=16384).contains(&c.max_height) {
            return Err((
                "camera.max_width / camera.max_height".into(),
                format!("are {} and {}, expected 16 to 16384", c.max_width, c.max_height),
            ));
        }
        // The biggest frame (4 bytes a pixel) must fit in the largest sample DDS reassembles
        // (vendor/README.md): a bigger one would be dropped below mcr, never refused by it.
        let frame_bytes = u64::from(c.max_width) * u64::from(c.max_height) * 4;
        if frame_bytes > MAX_DDS_SAMPLE_BYTES {
            return Err((
                "camera.max_width / camera.max_height".into(),
                format!(
                    "are {} and {}: a 4-byte frame of that size is {frame_bytes} bytes, above the {MAX_DDS_SAMPLE_BYTES} DDS reassembles for one message",
                    c.max_width, c.max_height
                ),
            ));
        }
        if !(c.max_aspect.is_finite() && (1.0..=16.0).contains(&c.max_aspect)) {
            return Err((
                "camera.max_aspect".into(),
                format!("is {}, expected 1 to 16", c.max_aspect),
            ));
        }
        for (field, ms) in [
            ("camera.max_age_ms", self.camera.max_age_ms),
            ("joints.max_age_ms", self.joints.max_age_ms),
            ("joints.gripper_max_age_ms", self.joints.gripper_max_age_ms),
        ] {
            if ms == 0 || ms > 5000 {
                return Err((field.into(), format!("is {ms}, expected 1 to 5000")));
            }
        }
        if let Some(t) = &self.teleop {
            positive("teleop.linear_m_s", t.linear_m_s)?;
            positive("teleop.angular_rad_s", t.angular_rad_s)?;
            topic("teleop.camera_info_topic", &t.camera_info_topic)?;
            if !(1..=2000).contains(&t.key_hold_ms) {
                return Err((
                    "teleop.key_hold_ms".into(),
                    format!("is {}, expected 1 to 2000", t.key_hold_ms),
                ));
            }
            if !matches!(t.image_format.as_str(), "jpeg" | "raw") {
                return Err((
                    "teleop.image_format".into(),
                    format!("is {:?}, expected \"jpeg\" or \"raw\"", t.image_format),
                ));
            }
            if !(1..=100).contains(&t.jpeg_quality) {
                return Err((
                    "teleop.jpeg_quality".into(),
                    format!("is {}, expected 1 to 100", t.jpeg_quality),
                ));
            }
        }
        crate::policy::parse_device(&self.control.device)
            .map(|_| ())
            .map_err(|e| ("control.device".into(), e.to_string()))
    }
}

impl SimConfig {
    fn validate(&self) -> Check {
        positive("camera.rate_hz", self.camera.rate_hz)?;
        positive("joints.rate_hz", self.joints.rate_hz)?;
        positive("clock.lock_step_period_s", self.clock.lock_step_period_s)?;
        positive("gripper.closed_position_rad", self.gripper.closed_position_rad)?;
        for (field, t) in [
            ("camera.image_topic", &self.camera.image_topic),
            ("camera.info_topic", &self.camera.info_topic),
            ("joints.topic", &self.joints.topic),
            ("gripper.command_topic", &self.gripper.command_topic),
            ("commands.twist_topic", &self.commands.twist_topic),
            ("commands.joint_velocity_topic", &self.commands.joint_velocity_topic),
            ("commands.trajectory_topic", &self.commands.trajectory_topic),
            ("commands.pose_topic", &self.commands.pose_topic),
        ] {
            topic(field, t)?;
        }
        if self.camera.rate_hz > 90.0 || self.joints.rate_hz > 1000.0 {
            return Err((
                "camera.rate_hz / joints.rate_hz".into(),
                "expected at most 90 and 1000 Hz".into(),
            ));
        }
        if !(1..=5000).contains(&self.commands.pose_reach_ms) {
            return Err((
                "commands.pose_reach_ms".into(),
                format!("is {}, expected 1 to 5000", self.commands.pose_reach_ms),
            ));
        }
        if self.commands.servo_timeout_ms == 0 || self.commands.servo_timeout_ms > 5000 {
            return Err((
                "commands.servo_timeout_ms".into(),
                format!("is {}, expected 1 to 5000", self.commands.servo_timeout_ms),
            ));
        }
        if self.commands.reset_hands_on_ms > 5000 {
            return Err((
                "commands.reset_hands_on_ms".into(),
                format!("is {}, expected 0 to 5000", self.commands.reset_hands_on_ms),
            ));
        }
        Ok(())
    }
}

/// The UR5e's own joint range (±2π, a little slack for the rounded figures people write).
const UR5E_JOINT_RANGE_RAD: f64 = std::f64::consts::TAU + 1e-3;
/// The UR5e's fastest joint speed (its data sheet: 180°/s).
const UR5E_JOINT_SPEED_RAD_S: f64 = std::f64::consts::PI;

fn validate_limits(l: &Limits) -> Check {
    let range = -UR5E_JOINT_RANGE_RAD..=UR5E_JOINT_RANGE_RAD;
    for i in 0..6 {
        within(
            &format!("joint_min_rad[{i}]"),
            l.joint_min_rad[i],
            range.clone(),
            "rad (the UR5e's ±2π)",
        )?;
        within(
            &format!("joint_max_rad[{i}]"),
            l.joint_max_rad[i],
            range.clone(),
            "rad (the UR5e's ±2π)",
        )?;
        if l.joint_min_rad[i] >= l.joint_max_rad[i] {
            return Err((
                format!("joint_min_rad[{i}]"),
                format!(
                    "{} is not below joint_max_rad[{i}] {}",
                    l.joint_min_rad[i], l.joint_max_rad[i]
                ),
            ));
        }
        within(
            &format!("joint_speed_max_rad_s[{i}]"),
            l.joint_speed_max_rad_s[i],
            0.001..=UR5E_JOINT_SPEED_RAD_S,
            "rad/s (the UR5e's maximum)",
        )?;
    }
    within(
        "max_linear_m_s",
        l.max_linear_m_s,
        0.001..=1.0,
        "m/s (1 m/s is the most mcr allows for learned policies)",
    )?;
    within("max_angular_rad_s", l.max_angular_rad_s, 0.001..=UR5E_JOINT_SPEED_RAD_S, "rad/s")?;
    // Much damping and the IK no longer goes where it is asked; none and it explodes at singularities.
    within("ik_damping", l.ik_damping, 0.001..=0.2, "")?;
    within("singularity_margin_rad", l.singularity_margin_rad, 0.01..=0.5, "rad")?;
    within("shoulder_singularity_margin_m", l.shoulder_singularity_margin_m, 0.005..=0.3, "m")?;
    Ok(())
}

fn validate_workspace(w: &Workspace) -> Check {
    for i in 0..3 {
        // The UR5e reaches 0.85 m: a face much further out is no face at all.
        within(&format!("min_m[{i}]"), w.min_m[i], -2.0..=2.0, "m")?;
        within(&format!("max_m[{i}]"), w.max_m[i], -2.0..=2.0, "m")?;
        if w.min_m[i] >= w.max_m[i] {
            return Err((
                format!("min_m[{i}]"),
                format!("{} is not below max_m[{i}] {}", w.min_m[i], w.max_m[i]),
            ));
        }
    }
    if !(w.tool_length_m.is_finite() && (0.0..1.0).contains(&w.tool_length_m)) {
        return Err((
            "tool_length_m".into(),
            format!(
                "is {}, expected the flange-to-fingertip length in metres, 0 ≤ length < 1",
                w.tool_length_m
            ),
        ));
    }
    Ok(())
}

fn validate_home(h: &Home) -> Check {
    for (i, q) in h.joint_positions_rad.iter().enumerate() {
        if !q.is_finite() {
            return Err((format!("joint_positions_rad[{i}]"), format!("is {q}, expected radians")));
        }
    }
    // A return home is slow by design: the operator must be able to reach the stop in time.
    if !(h.speed_rad_s > 0.0 && h.speed_rad_s <= 0.5) {
        return Err((
            "speed_rad_s".into(),
            format!("is {}, expected 0 < speed ≤ 0.5 rad/s", h.speed_rad_s),
        ));
    }
    if !(h.tolerance_rad > 0.0 && h.tolerance_rad <= 0.05) {
        return Err((
            "tolerance_rad".into(),
            format!("is {}, expected 0 < tolerance ≤ 0.05 rad", h.tolerance_rad),
        ));
    }
    Ok(())
}

/// A home outside the joint limits would be driven into them.
fn within_limits(h: &Home, l: &Limits) -> Check {
    for (i, q) in h.joint_positions_rad.iter().enumerate() {
        if *q < l.joint_min_rad[i] || *q > l.joint_max_rad[i] {
            return Err((
                format!("joint_positions_rad[{i}]"),
                format!(
                    "{q} is outside the joint limits [{}, {}]",
                    l.joint_min_rad[i], l.joint_max_rad[i]
                ),
            ));
        }
    }
    Ok(())
}

fn validate_camera(c: &CameraCalibration) -> Check {
    for (f, v) in [("fx", c.fx), ("fy", c.fy), ("cx", c.cx), ("cy", c.cy)] {
        positive(f, v)?;
    }
    let q = c.base_from_camera_rotation_xyzw;
    let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err((
            "base_from_camera_rotation_xyzw".into(),
            format!("has norm {norm}, expected a unit quaternion"),
        ));
    }
    Ok(())
}

fn load_checked<T: DeserializeOwned>(
    path: &Path,
    check: fn(&T) -> Check,
) -> Result<T, ConfigError> {
    let v = read_toml(path)?;
    check(&v).map_err(|(field, why)| ConfigError::Field { path: path.to_owned(), field, why })?;
    Ok(v)
}

impl RobotConfig {
    /// How the arm's joint states are read: the gripper's knuckle and the joints to ignore.
    pub fn joint_map(&self) -> crate::robot::joints::JointMap {
        crate::robot::joints::JointMap {
            gripper_joint: self.gripper.joint_name.clone(),
            gripper_closed_rad: self.gripper.closed_position_rad,
            ignored: self.joints.ignored_names.clone(),
        }
    }
}

impl RobotSetup {
    /// The topic and QoS of the stream in the policy's image slot: the camera's frames, or an
    /// encoder host's features where the config has `[encoder] remote` and `features` says the
    /// command runs a policy on them (a command that needs frames refuses the section).
    pub fn image_stream(&self, features: bool) -> Result<(String, QosChoice), ConfigError> {
        let c = &self.config;
        match (&c.encoder, features) {
            (Some(e), true) => Ok((e.remote.topic.clone(), QosChoice::BestEffort)),
            (Some(_), false) => Err(ConfigError::Field {
                path: self.path.clone(),
                field: "[encoder] remote".into(),
                why: "is for running a policy on features from mcr serve; this command needs the camera's own frames: remove the section".into(),
            }),
            (None, _) => Ok((c.camera.image_topic.clone(), c.camera.qos)),
        }
    }

    /// Read a launch config and the calibration files it names.
    pub fn load(path: &Path) -> Result<RobotSetup, ConfigError> {
        let path = &located(path)?;
        let config: RobotConfig = load_checked(path, RobotConfig::validate)?;
        let (limits, workspace, camera, home) = config.calibration.load(path)?;
        Ok(RobotSetup { path: path.to_owned(), config, limits, workspace, camera, home })
    }

    /// The DDS domain: the config's, else `ROS_DOMAIN_ID`, else 0.
    pub fn domain_id(&self) -> Result<u16, ConfigError> {
        self.config.ros.domain_id(&self.path)
    }

    /// The calibration files, as paths, for hashing into episode metadata.
    pub fn calibration_files(&self) -> Vec<PathBuf> {
        self.config.calibration.paths(&self.path).to_vec()
    }
}

impl CalibrationFiles {
    /// Limits, workspace, camera and home, resolved beside the launch config at `config`.
    fn paths(&self, config: &Path) -> [PathBuf; 4] {
        let dir = config.parent().unwrap_or(Path::new("."));
        [&self.limits, &self.workspace, &self.camera, &self.home].map(|p| dir.join(p))
    }

    /// Read and check the four files.
    fn load(
        &self,
        config: &Path,
    ) -> Result<(Limits, Workspace, CameraCalibration, Home), ConfigError> {
        let [limits, workspace, camera, home] = self.paths(config);
        let (limits_path, home_path) = (limits.clone(), home.clone());
        let (limits, home) =
            (load_checked(&limits, validate_limits)?, load_checked(&home, validate_home)?);
        within_limits(&home, &limits).map_err(|(field, why)| ConfigError::Field {
            path: home_path,
            field,
            why: format!("{why} (limits: {})", limits_path.display()),
        })?;
        Ok((
            limits,
            load_checked(&workspace, validate_workspace)?,
            load_checked(&camera, validate_camera)?,
            home,
        ))
    }
}

impl SimSetup {
    /// Read a sim launch config and the calibration files it names.
    pub fn load(path: &Path) -> Result<SimSetup, ConfigError> {
        let path = &located(path)?;
        let config: SimConfig = load_checked(path, SimConfig::validate)?;
        let (limits, workspace, camera, home) = config.calibration.load(path)?;
        Ok(SimSetup { path: path.to_owned(), config, limits, workspace, camera, home })
    }

    /// The DDS domain: the config's, else `ROS_DOMAIN_ID`, else 0.
    pub fn domain_id(&self) -> Result<u16, ConfigError> {
        self.config.ros.domain_id(&self.path)
    }

    /// The calibration files, as paths, for hashing into episode metadata.
    pub fn calibration_files(&self) -> Vec<PathBuf> {
        self.config.calibration.paths(&self.path).to_vec()
    }
}

impl RosSection {
    fn domain_id(&self, config: &Path) -> Result<u16, ConfigError> {
        if let Some(id) = self.domain_id {
            return Ok(id);
        }
        match std::env::var("ROS_DOMAIN_ID") {
            Ok(s) => s.trim().parse().map_err(|_| ConfigError::Field {
                path: config.to_owned(),
                field: "ros.domain_id".into(),
                why: format!("is unset and ROS_DOMAIN_ID={s:?} is not a number"),
            }),
            Err(_) => Ok(0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repo() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
    }

    #[test]
    fn every_shipped_launch_config_loads() {
        let mut n = 0;
        for entry in std::fs::read_dir(repo().join("launch_configs")).expect("launch_configs/") {
            let path = entry.expect("entry").path();
            if path.extension().is_some_and(|e| e == "toml") {
                let text = std::fs::read_to_string(&path).expect("readable");
                if text.contains("[clock]") {
                    SimSetup::load(&path).unwrap_or_else(|e| panic!("{e}"));
                    n += 1;
                } else if text.contains("[calibration]") {
                    RobotSetup::load(&path).unwrap_or_else(|e| panic!("{e}"));
                    n += 1;
                }
            }
        }
        assert!(n >= 2);
    }

    fn write_variant(dir: &Path, from: &str, to: &str) -> PathBuf {
        let text =
            std::fs::read_to_string(repo().join("launch_configs/robot.toml")).expect("robot.toml");
        assert!(text.contains(from), "robot.toml has no {from:?}");
        let path = dir.join("robot.toml");
        let calib = repo().join("calib");
        let text = text.replace(from, to).replace("../calib/", &format!("{}/", calib.display()));
        std::fs::write(&path, text).expect("write");
        path
    }

    #[test]
    fn wrong_fields_are_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let e = RobotSetup::load(&write_variant(dir.path(), "rate_hz = 10.0", "rate_hz = -3.0"))
            .expect_err("negative rate");
        assert!(e.to_string().contains("control.rate_hz"), "{e}");
        let e =
            RobotSetup::load(&write_variant(dir.path(), "max_age_ms = 200", "max_age_msec = 200"))
                .expect_err("unknown field");
        assert!(
            e.to_string().contains("max_age_msec") && e.to_string().contains("robot.toml"),
            "{e}"
        );
        let e = RobotSetup::load(&write_variant(
            dir.path(),
            "interface = \"twist\"",
            "interface = \"cartesian\"",
        ))
        .expect_err("bad enum");
        assert!(e.to_string().contains("cartesian"), "{e}");
        let e = RobotSetup::load(&write_variant(
            dir.path(),
            "topic = \"/joint_states\"",
            "topic = \"joint_states\"",
        ))
        .expect_err("relative topic");
        assert!(e.to_string().contains("joints.topic"), "{e}");
        let e = RobotSetup::load(&write_variant(
            dir.path(),
            "interface = \"twist\"",
            "interface = \"joint_velocity\"",
        ))
        .expect_err("raw velocity, unprotected");
        assert!(
            e.to_string().contains("output.external_timeout_ms")
                && e.to_string().contains("joint_trajectory"),
            "{e}"
        );
        RobotSetup::load(&write_variant(
            dir.path(),
            "interface = \"twist\"",
            "interface = \"joint_velocity\"\nexternal_timeout_ms = 100",
        ))
        .expect("raw velocity with its outside timeout named");
        let e = RobotSetup::load(&write_variant(
            dir.path(),
            "trajectory_horizon_periods = 2.0",
            "trajectory_horizon_periods = 60.0",
        ))
        .expect_err("long horizon");
        assert!(e.to_string().contains("trajectory_horizon_periods"), "{e}");
        let e =
            RobotSetup::load(&write_variant(dir.path(), "max_aspect = 4.0", "max_aspect = 0.5"))
                .expect_err("aspect below 1");
        assert!(e.to_string().contains("camera.max_aspect"), "{e}");
        let e = RobotSetup::load(&write_variant(dir.path(), "d435i.toml", "missing.toml"))
            .expect_err("missing calib");
        assert!(e.to_string().contains("missing.toml"), "{e}");
    }

    #[test]
    fn unsafe_values_are_refused_naming_the_file_the_field_and_the_range() {
        let dir = tempfile::tempdir().expect("tempdir");
        // The launch config: rates, horizons, the gripper, Servo's timeout.
        for (from, to, field) in [
            ("rate_hz = 10.0", "rate_hz = 0.01", "control.rate_hz"),
            (
                "closed_position_rad = 0.7929",
                "closed_position_rad = 1e9",
                "gripper.closed_position_rad",
            ),
            ("servo_timeout_ms = 250", "# no Servo timeout", "output.servo_timeout_ms"),
            ("servo_timeout_ms = 250", "servo_timeout_ms = 5000", "output.servo_timeout_ms"),
            (
                "ignored_names = []",
                "ignored_names = []\ngripper_topic = \"/joint_states\"",
                "joints.gripper_topic",
            ),
            (
                "ignored_names = []",
                "ignored_names = []\ngripper_topic = \"/g\"\ngripper_max_age_ms = 0",
                "joints.gripper_max_age_ms",
            ),
        ] {
            let e = RobotSetup::load(&write_variant(dir.path(), from, to)).expect_err(field);
            assert!(
                e.to_string().contains(field) && e.to_string().contains("robot.toml"),
                "{field}: {e}"
            );
        }
        // A trajectory's horizon: 5 periods at 5 Hz (1 s, the cap) is the longest there is.
        let path =
            write_variant(dir.path(), "interface = \"twist\"", "interface = \"joint_trajectory\"");
        let text = std::fs::read_to_string(&path).expect("read");
        std::fs::write(
            &path,
            text.replace("rate_hz = 10.0", "rate_hz = 5.0")
                .replace("trajectory_horizon_periods = 2.0", "trajectory_horizon_periods = 5.0"),
        )
        .expect("write");
        RobotSetup::load(&path).expect("5 periods at 5 Hz is 1 s: allowed");
        // The calibration files: limits and box that are not finite, not physical, or unsafe.
        let limits =
            std::fs::read_to_string(repo().join("calib/ur5e_limits.toml")).expect("limits");
        let workspace =
            std::fs::read_to_string(repo().join("calib/workspace.toml")).expect("workspace");
        let config = write_variant(
            dir.path(),
            "../calib/ur5e_limits.toml",
            &dir.path().join("limits.toml").display().to_string(),
        );
        let text = std::fs::read_to_string(&config).expect("config").replace(
            &repo().join("calib/workspace.toml").display().to_string(),
            &dir.path().join("workspace.toml").display().to_string(),
        );
        std::fs::write(&config, text).expect("config");
        std::fs::write(dir.path().join("workspace.toml"), &workspace).expect("workspace");
        std::fs::write(dir.path().join("limits.toml"), &limits).expect("limits");
        RobotSetup::load(&config).expect("the shipped calibration");
        for (from, to, field) in [
            ("joint_max_rad = [6.2832,", "joint_max_rad = [inf,", "joint_max_rad[0]"),
            ("joint_min_rad = [-6.2832,", "joint_min_rad = [-30.0,", "joint_min_rad[0]"),
            (
                "joint_speed_max_rad_s = [1.0,",
                "joint_speed_max_rad_s = [40.0,",
                "joint_speed_max_rad_s[0]",
            ),
            ("max_angular_rad_s = 1.0", "max_angular_rad_s = 100.0", "max_angular_rad_s"),
            ("ik_damping = 0.02", "ik_damping = 1e6", "ik_damping"),
            (
                "singularity_margin_rad = 0.1",
                "singularity_margin_rad = 0.0",
                "singularity_margin_rad",
            ),
        ] {
            assert!(limits.contains(from), "ur5e_limits.toml has no {from:?}");
            std::fs::write(dir.path().join("limits.toml"), limits.replace(from, to))
                .expect("write");
            let e = RobotSetup::load(&config).expect_err(field);
            assert!(
                e.to_string().contains(field)
                    && e.to_string().contains("limits.toml")
                    && e.to_string().contains("expected"),
                "{field}: {e}"
            );
        }
        std::fs::write(dir.path().join("limits.toml"), &limits).expect("limits");
        for (from, to, field) in [
            ("min_m = [-0.80,", "min_m = [-inf,", "min_m[0]"),
            ("max_m = [0.80, 0.80, 0.80]", "max_m = [0.80, 0.80, 1e9]", "max_m[2]"),
        ] {
            assert!(workspace.contains(from), "workspace.toml has no {from:?}");
            std::fs::write(dir.path().join("workspace.toml"), workspace.replace(from, to))
                .expect("write");
            let e = RobotSetup::load(&config).expect_err(field);
            assert!(
                e.to_string().contains(field) && e.to_string().contains("workspace.toml"),
                "{field}: {e}"
            );
        }
    }

    #[test]
    fn a_home_too_fast_too_loose_or_outside_the_joint_limits_is_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let home = std::fs::read_to_string(repo().join("calib/home.toml")).expect("home.toml");
        let config = write_variant(
            dir.path(),
            "../calib/home.toml",
            &dir.path().join("home.toml").display().to_string(),
        );
        let load = |from: &str, to: &str| {
            assert!(home.contains(from), "home.toml has no {from:?}");
            std::fs::write(dir.path().join("home.toml"), home.replace(from, to)).expect("write");
            RobotSetup::load(&config)
        };
        let shipped = load("", "").expect("the shipped home");
        assert_eq!((shipped.home.speed_rad_s, shipped.home.tolerance_rad), (0.2, 0.005));
        let e = load("speed_rad_s = 0.2", "speed_rad_s = 2.0").expect_err("fast");
        assert!(
            e.to_string().contains("speed_rad_s") && e.to_string().contains("home.toml"),
            "{e}"
        );
        let e = load("tolerance_rad = 0.005", "tolerance_rad = 0.5").expect_err("loose");
        assert!(e.to_string().contains("tolerance_rad"), "{e}");
        let e = load("[3.1416, -1.5708, 1.5708,", "[3.1416, -1.5708, 3.5,")
            .expect_err("elbow past its limit");
        assert!(
            e.to_string().contains("joint_positions_rad[2]")
                && e.to_string().contains("ur5e_limits.toml"),
            "{e}"
        );
        // A home.toml from before these fields still loads, with the defaults.
        let old =
            load("speed_rad_s = 0.2\ntolerance_rad = 0.005\n", "").expect("an older home.toml");
        assert_eq!((old.home.speed_rad_s, old.home.tolerance_rad), (0.2, 0.005));
    }

    #[test]
    fn wrong_sim_fields_are_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let text = std::fs::read_to_string(repo().join("launch_configs/sim.toml"))
            .expect("sim.toml")
            .replace("../calib/", &format!("{}/", repo().join("calib").display()));
        let load = |from: &str, to: &str| {
            assert!(text.contains(from), "sim.toml has no {from:?}");
            let path = dir.path().join("sim.toml");
            std::fs::write(&path, text.replace(from, to)).expect("write");
            SimSetup::load(&path)
        };
        let e = load("mode = \"real_time\"", "mode = \"fast\"").expect_err("bad clock");
        assert!(e.to_string().contains("fast"), "{e}");
        let e = load("servo_timeout_ms = 250", "servo_timeout_ms = 0").expect_err("zero timeout");
        assert!(e.to_string().contains("commands.servo_timeout_ms"), "{e}");
        let e = load("reset_hands_on_ms = 300", "reset_hands_on_ms = 60000")
            .expect_err("a minute in hand");
        assert!(e.to_string().contains("commands.reset_hands_on_ms"), "{e}");
        let e = load("rate_hz = 500.0", "rate_hz = -1.0").expect_err("negative rate");
        assert!(e.to_string().contains("joints.rate_hz"), "{e}");
    }
}
