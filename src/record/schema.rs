//! The ROS 2 message definitions (`ros2msg` text, dependencies appended the way rosbag2 writes
//! them) that MCAP files carry as schemas, so any reader can decode the CDR without mcr.

use crate::msg::{self, RosMessage};

const SEPARATOR: &str =
    "================================================================================";

const TIME: &str = "int32 sec\nuint32 nanosec";
const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id";
const ROI: &str = "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify";
const POINT: &str = "float64 x\nfloat64 y\nfloat64 z";
const QUATERNION: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1";
const POSE: &str = "Point position\nQuaternion orientation";
const LAYOUT: &str = "MultiArrayDimension[] dim\nuint32 data_offset";
const DIMENSION: &str = "string label\nuint32 size\nuint32 stride";

/// The full definition of a message type mcr records: its own fields, then each type it uses.
pub trait Schema: RosMessage {
    const FIELDS: &'static str;
    const USES: &'static [(&'static str, &'static str)];

    /// `sensor_msgs/msg/Image`, as ROS 2 names types in bags.
    fn type_name() -> String {
        format!("{}/msg/{}", Self::PACKAGE, Self::NAME)
    }

    fn definition() -> String {
        let mut text = Self::FIELDS.to_owned();
        for (name, fields) in Self::USES {
            text.push('\n');
            text.push_str(SEPARATOR);
            text.push_str(&format!("\nMSG: {name}\n{fields}"));
        }
        text
    }
}

const STAMPED: &[(&str, &str)] = &[("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)];

impl Schema for msg::Image {
    const FIELDS: &'static str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data";
    const USES: &'static [(&'static str, &'static str)] = STAMPED;
}

impl Schema for msg::CompressedImage {
    const FIELDS: &'static str = "std_msgs/Header header\nstring format\nuint8[] data";
    const USES: &'static [(&'static str, &'static str)] = STAMPED;
}

impl Schema for msg::CameraInfo {
    const FIELDS: &'static str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi";
    const USES: &'static [(&'static str, &'static str)] = &[
        ("std_msgs/Header", HEADER),
        ("builtin_interfaces/Time", TIME),
        ("sensor_msgs/RegionOfInterest", ROI),
    ];
}

impl Schema for msg::JointState {
    const FIELDS: &'static str = "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort";
    const USES: &'static [(&'static str, &'static str)] = STAMPED;
}

impl Schema for msg::PoseStamped {
    const FIELDS: &'static str = "std_msgs/Header header\nPose pose";
    const USES: &'static [(&'static str, &'static str)] = &[
        ("std_msgs/Header", HEADER),
        ("builtin_interfaces/Time", TIME),
        ("geometry_msgs/Pose", POSE),
        ("geometry_msgs/Point", POINT),
        ("geometry_msgs/Quaternion", QUATERNION),
    ];
}

impl Schema for msg::Float64MultiArray {
    const FIELDS: &'static str = "MultiArrayLayout layout\nfloat64[] data";
    const USES: &'static [(&'static str, &'static str)] =
        &[("std_msgs/MultiArrayLayout", LAYOUT), ("std_msgs/MultiArrayDimension", DIMENSION)];
}
