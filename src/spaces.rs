//! The observation and action layouts every part of mcr agrees on: what a camera frame is,
//! what proprioception holds and in which order, and what the 7-d action means.
//!
//! The order of the vectors defined here is what trained heads depend on; change it and every
//! policy bundle becomes wrong. Nothing here touches DDS, libtorch or MuJoCo.

use nalgebra::{Rotation3, Vector3};

/// UR5e joints, in the order mcr uses everywhere (the wire order is not guaranteed).
pub const JOINT_NAMES: [&str; 6] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

/// Length of [`Proprio::to_vector`]: joints (6) + end-effector position (3) + rotation (6) + gripper (1).
pub const PROPRIO_DIM: usize = 16;

/// What each value of [`Proprio::to_vector`] is, in order (dataset exports name their columns
/// with these): the joints (rad), the flange position in the base frame (m), the first two
/// columns of the flange's rotation matrix, the gripper (0 open … 1 closed).
pub const PROPRIO_NAMES: [&str; PROPRIO_DIM] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
    "ee_x",
    "ee_y",
    "ee_z",
    "ee_rot_r00",
    "ee_rot_r10",
    "ee_rot_r20",
    "ee_rot_r01",
    "ee_rot_r11",
    "ee_rot_r21",
    "gripper",
];

/// Length of [`Action::to_vector`].
pub const ACTION_DIM: usize = 7;

/// A camera frame as `sensor_msgs/Image` carries it.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageFrame {
    pub width: u32,
    pub height: u32,
    /// ROS encoding string: `rgb8`, `bgr8`, `rgba8` or `bgra8` are accepted downstream.
    pub encoding: String,
    /// Bytes per row, padding included.
    pub step: u32,
    pub data: Vec<u8>,
}

impl ImageFrame {
    /// A tightly packed `rgb8` frame.
    pub fn rgb8(width: u32, height: u32, data: Vec<u8>) -> Self {
        ImageFrame { width, height, encoding: "rgb8".into(), step: width * 3, data }
    }
}

/// The robot's own state at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Proprio {
    /// In [`JOINT_NAMES`] order.
    pub joint_positions_rad: [f64; 6],
    /// Tool flange position in the base frame.
    pub ee_position_m: Vector3<f64>,
    /// Tool flange orientation: maps tool coordinates into base coordinates.
    pub base_from_ee: Rotation3<f64>,
    /// 0 open … 1 closed.
    pub gripper: f64,
}

impl Proprio {
    /// The policy's proprioception vector. The rotation enters as its first two columns (the
    /// continuous 6-d representation of Zhou et al. 2019): axis-angle and quaternions jump,
    /// which a regression head cannot fit across.
    pub fn to_vector(&self) -> [f32; PROPRIO_DIM] {
        let r = self.base_from_ee.matrix();
        let mut v = [0f32; PROPRIO_DIM];
        let values = self
            .joint_positions_rad
            .iter()
            .copied()
            .chain(self.ee_position_m.iter().copied())
            .chain((0..2).flat_map(|c| (0..3).map(move |row| r[(row, c)])))
            .chain(std::iter::once(self.gripper));
        for (slot, x) in v.iter_mut().zip(values) {
            *slot = x as f32;
        }
        v
    }

    /// Whether every value is a finite number.
    pub fn is_finite(&self) -> bool {
        self.to_vector().iter().all(|x| x.is_finite())
    }
}

/// What the policy sees of the scene: the camera frame, or (split deployment) the features an
/// encoder on another host computed from it.
#[derive(Debug, Clone)]
pub enum Sight {
    /// Shared with the ROS thread's newest-frame slot: a step reads the frame where it landed.
    Frame(std::sync::Arc<ImageFrame>),
    Features(std::sync::Arc<RemoteFeatures>),
}

/// Encoder features computed on another host (`mcr serve`), with what made them: the head
/// may use them only if they come from the encoder it was trained on, preprocessed the same way.
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteFeatures {
    pub values: Vec<f32>,
    /// sha256 of the fp32 encoder file (the one a bundle records), whatever precision ran it.
    pub encoder_sha256: String,
    /// The preprocessing's identity (`policy::preprocess::VERSION` on the encoder host).
    pub preprocess: String,
    /// The precision the encoder host ran (fp32, bf16, int8): for the logs.
    pub precision: String,
}

/// What the camera and the robot report at one control step.
#[derive(Debug, Clone)]
pub struct Observation {
    pub sight: Sight,
    pub proprio: Proprio,
}

impl Observation {
    /// An observation of a camera frame.
    pub fn of_frame(image: std::sync::Arc<ImageFrame>, proprio: Proprio) -> Observation {
        Observation { sight: Sight::Frame(image), proprio }
    }
}

/// One end-effector command: the same 7-d layout the keyboard, the scripted experts and the
/// policy emit, and the label the head is trained on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Action {
    /// Translation of the tool over one control period, base frame.
    pub delta_position_m: Vector3<f64>,
    /// Rotation of the tool over one control period, axis-angle in the base frame.
    pub delta_rotation_rad: Vector3<f64>,
    /// 0 open … 1 closed.
    pub gripper: f64,
}

impl Action {
    /// No motion, gripper held at `gripper`.
    pub fn hold(gripper: f64) -> Self {
        Action { delta_position_m: Vector3::zeros(), delta_rotation_rad: Vector3::zeros(), gripper }
    }

    /// The 7-d layout in full precision (what episodes record).
    pub fn to_array(&self) -> [f64; ACTION_DIM] {
        let p = &self.delta_position_m;
        let r = &self.delta_rotation_rad;
        [p.x, p.y, p.z, r.x, r.y, r.z, self.gripper]
    }

    pub fn to_vector(&self) -> [f32; ACTION_DIM] {
        self.to_array().map(|x| x as f32)
    }

    /// Read the 7-d layout; `None` when the length is wrong or a value is not finite.
    pub fn from_vector(v: &[f32]) -> Option<Self> {
        if v.len() != ACTION_DIM || v.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let f = |i: usize| f64::from(v[i]);
        Some(Action {
            delta_position_m: Vector3::new(f(0), f(1), f(2)),
            delta_rotation_rad: Vector3::new(f(3), f(4), f(5)),
            gripper: f(6),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proprio_vector_layout() {
        let p = Proprio {
            joint_positions_rad: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
            ee_position_m: Vector3::new(1.0, 2.0, 3.0),
            base_from_ee: Rotation3::from_axis_angle(
                &Vector3::z_axis(),
                std::f64::consts::FRAC_PI_2,
            ),
            gripper: 0.25,
        };
        let v = p.to_vector();
        assert_eq!(&v[..9], &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0, 2.0, 3.0]);
        // First column of a +90° yaw is (0, 1, 0), the second (-1, 0, 0).
        let rot: Vec<f32> = v[9..15].iter().map(|x| x.round()).collect();
        assert_eq!(rot, vec![0.0, 1.0, 0.0, -1.0, 0.0, 0.0]);
        assert!((v[15] - 0.25).abs() < 1e-7);
        // The names say where each value sits.
        let at =
            |name: &str| v[PROPRIO_NAMES.iter().position(|n| *n == name).expect("named")].round();
        assert_eq!(&PROPRIO_NAMES[..6], &JOINT_NAMES);
        assert_eq!(
            (at("ee_y"), at("ee_rot_r10"), at("ee_rot_r01"), at("ee_rot_r00")),
            (2.0, 1.0, -1.0, 0.0)
        );
        assert_eq!(PROPRIO_NAMES[15], "gripper");
    }

    #[test]
    fn action_round_trips_and_rejects_bad_vectors() {
        let a = Action {
            delta_position_m: Vector3::new(0.01, -0.02, 0.0),
            delta_rotation_rad: Vector3::new(0.0, 0.1, 0.0),
            gripper: 1.0,
        };
        let back = Action::from_vector(&a.to_vector()).expect("valid");
        assert!((back.delta_position_m - a.delta_position_m).norm() < 1e-8);
        assert!(Action::from_vector(&[0.0; 6]).is_none());
        assert!(Action::from_vector(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0]).is_none());
    }
}
