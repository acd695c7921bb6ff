//! ROS 2 message types mcr speaks, as plain serde structs whose fields follow the IDL order, so
//! the CDR bytes equal what rclpy's `serialize_message` writes for the same values.
//!
//! Byte arrays use `serde_bytes`: CDR writes `sequence<uint8>` as a length and raw bytes, and a
//! 640x480 image then (de)serialises as one copy instead of 921,600 single-byte calls.
//! This file knows no DDS; `ros` carries these types over the wire.

use serde::{Deserialize, Serialize};

/// A ROS message type: its package and name, for DDS type matching.
pub trait RosMessage {
    const PACKAGE: &'static str;
    const NAME: &'static str;
}

macro_rules! ros_message {
    ($t:ty, $pkg:literal, $name:literal) => {
        impl RosMessage for $t {
            const PACKAGE: &'static str = $pkg;
            const NAME: &'static str = $name;
        }
    };
}

/// builtin_interfaces/Time
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_nanos(ns: i64) -> Time {
        Time {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }

    pub fn as_nanos(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// std_msgs/Header
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// std_msgs/MultiArrayDimension
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    pub label: String,
    pub size: u32,
    pub stride: u32,
}

/// std_msgs/MultiArrayLayout
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    pub dim: Vec<MultiArrayDimension>,
    pub data_offset: u32,
}

/// std_msgs/Float64MultiArray
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64MultiArray {
    pub layout: MultiArrayLayout,
    pub data: Vec<f64>,
}
ros_message!(Float64MultiArray, "std_msgs", "Float64MultiArray");

/// std_msgs/Bool
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Bool {
    pub data: bool,
}
ros_message!(Bool, "std_msgs", "Bool");

/// std_msgs/UInt64
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UInt64 {
    pub data: u64,
}
ros_message!(UInt64, "std_msgs", "UInt64");

/// std_msgs/String
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}
ros_message!(StringMsg, "std_msgs", "String");

impl Float64MultiArray {
    /// A 1-d array with its layout filled in, as ros2_control's forward controllers expect.
    pub fn vector(label: &str, data: Vec<f64>) -> Self {
        let n = data.len() as u32;
        Float64MultiArray {
            layout: MultiArrayLayout {
                dim: vec![MultiArrayDimension { label: label.into(), size: n, stride: n }],
                data_offset: 0,
            },
            data,
        }
    }
}

/// sensor_msgs/Image
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
ros_message!(Image, "sensor_msgs", "Image");

/// sensor_msgs/CompressedImage
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
ros_message!(CompressedImage, "sensor_msgs", "CompressedImage");

/// sensor_msgs/RegionOfInterest
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// sensor_msgs/CameraInfo
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}
ros_message!(CameraInfo, "sensor_msgs", "CameraInfo");

/// sensor_msgs/JointState
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}
ros_message!(JointState, "sensor_msgs", "JointState");

/// geometry_msgs/Point
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// geometry_msgs/Vector3
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// geometry_msgs/Quaternion
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl From<&nalgebra::Isometry3<f64>> for Pose {
    fn from(t: &nalgebra::Isometry3<f64>) -> Pose {
        let (p, q) = (&t.translation, &t.rotation);
        Pose {
            position: Point { x: p.x, y: p.y, z: p.z },
            orientation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w },
        }
    }
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
    }
}

/// geometry_msgs/Pose
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// geometry_msgs/PoseStamped
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}
ros_message!(PoseStamped, "geometry_msgs", "PoseStamped");

/// geometry_msgs/Twist
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// geometry_msgs/TwistStamped
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}
ros_message!(TwistStamped, "geometry_msgs", "TwistStamped");

/// builtin_interfaces/Duration
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Duration {
    pub sec: i32,
    pub nanosec: u32,
}

impl Duration {
    /// Rounded to the nanosecond; negative or non-finite seconds give zero.
    pub fn from_secs_f64(s: f64) -> Duration {
        let ns = if s.is_finite() && s > 0.0 { (s * 1e9).round() as i64 } else { 0 };
        Duration { sec: (ns / 1_000_000_000) as i32, nanosec: (ns % 1_000_000_000) as u32 }
    }

    pub fn as_secs_f64(&self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }
}

/// trajectory_msgs/JointTrajectoryPoint
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointTrajectoryPoint {
    pub positions: Vec<f64>,
    pub velocities: Vec<f64>,
    pub accelerations: Vec<f64>,
    pub effort: Vec<f64>,
    pub time_from_start: Duration,
}

/// trajectory_msgs/JointTrajectory: what the UR driver's `scaled_joint_trajectory_controller`
/// takes on its topic. A zero header stamp means "start on receipt".
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointTrajectory {
    pub header: Header,
    pub joint_names: Vec<String>,
    pub points: Vec<JointTrajectoryPoint>,
}
ros_message!(JointTrajectory, "trajectory_msgs", "JointTrajectory");

/// CDR encapsulation header for little-endian plain CDR, as rclpy writes it.
const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Why bytes are not (or a message could not become) a CDR message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    #[error("encapsulation {0:02x?} is not little-endian CDR")]
    Encapsulation(Vec<u8>),
    #[error("shorter than the CDR header")]
    Short,
    #[error("undecodable CDR: {0}")]
    Decode(String),
    #[error("cannot encode as CDR: {0}")]
    Encode(String),
}

/// The bytes `rclpy.serialization.serialize_message` produces (encapsulation header + CDR).
pub fn to_cdr<T: Serialize>(msg: &T) -> Result<Vec<u8>, CdrError> {
    let body = cdr_encoding::to_vec::<T, byteorder::LittleEndian>(msg)
        .map_err(|e| CdrError::Encode(e.to_string()))?;
    Ok([CDR_LE.as_slice(), &body].concat())
}

/// Decode bytes written by rclpy (or [`to_cdr`]).
pub fn from_cdr<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, CdrError> {
    match bytes.get(..4) {
        Some(h) if h == CDR_LE => {}
        Some(h) => return Err(CdrError::Encapsulation(h.to_vec())),
        None => return Err(CdrError::Short),
    }
    cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(&bytes[4..])
        .map(|(v, _)| v)
        .map_err(|e| CdrError::Decode(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_round_trips_negative_and_positive() {
        for ns in [0i64, 1, 999_999_999, 1_000_000_000, 1_765_000_000_123_456_789, -1] {
            assert_eq!(Time::from_nanos(ns).as_nanos(), ns);
        }
        assert_eq!(Time::from_nanos(-1), Time { sec: -1, nanosec: 999_999_999 });
    }

    #[test]
    fn joint_state_layout_and_round_trip() {
        let m = JointState { name: vec!["a".into()], position: vec![1.0], ..Default::default() };
        let bytes = to_cdr(&m).expect("serialises");
        // header 4 + stamp 8 + frame_id 4+1+pad 3 + name 4+4+2+pad 2 + position 4+8 + two empty seqs 8
        assert_eq!(bytes.len(), 52);
        assert_eq!(&bytes[36..44], &1.0f64.to_le_bytes());
        assert_eq!(from_cdr::<JointState>(&bytes).expect("decodes"), m);
        assert!(from_cdr::<JointState>(&bytes[..30]).is_err());
        assert!(
            from_cdr::<JointState>(&[0, 0, 0, 0]).is_err(),
            "big-endian header must be refused"
        );
    }
}
