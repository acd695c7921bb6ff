//! Reading UR joint states off the wire: joints by name (the driver's order is not
//! guaranteed), the gripper's knuckle joint, and the checks that turn a bad message into a
//! named rejection instead of a wrong pose.

use crate::msg::JointState;
use crate::spaces::JOINT_NAMES;

/// A validated joint reading.
#[derive(Debug, Clone, PartialEq)]
pub struct JointReading {
    /// In [`JOINT_NAMES`] order.
    pub positions_rad: [f64; 6],
    /// Gripper opening 0 (open) … 1 (closed), when the message carried the knuckle joint.
    pub gripper: Option<f64>,
    pub stamp_ns: i64,
}

/// How joint messages are read.
#[derive(Debug, Clone, PartialEq)]
pub struct JointMap {
    pub gripper_joint: String,
    pub gripper_closed_rad: f64,
    /// Names besides the arm's and the gripper's that may appear and are ignored.
    pub ignored: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointError {
    #[error("joint state has {names} names but {positions} positions")]
    Lengths { names: usize, positions: usize },
    #[error("joint {0:?} appears twice")]
    Duplicate(String),
    #[error("joint {0:?} is missing")]
    Missing(&'static str),
    #[error("unknown joint {0:?}; list it under joints.ignored_names if the driver publishes it")]
    Unknown(String),
    #[error("joint {name:?} position is {value}")]
    NonFinite { name: String, value: f64 },
    #[error("the gripper's joint state has no {0:?}")]
    NoKnuckle(String),
}

impl JointMap {
    /// The gripper's opening (0 open … 1 closed) from a joint state of the gripper's own: its
    /// knuckle by name, the other joints its driver publishes (the mimic joints) left alone.
    pub fn read_gripper(&self, msg: &JointState) -> Result<f64, JointError> {
        if msg.name.len() != msg.position.len() {
            return Err(JointError::Lengths {
                names: msg.name.len(),
                positions: msg.position.len(),
            });
        }
        let mut knuckles =
            msg.name.iter().zip(&msg.position).filter(|(n, _)| **n == self.gripper_joint);
        let (_, &value) =
            knuckles.next().ok_or_else(|| JointError::NoKnuckle(self.gripper_joint.clone()))?;
        if knuckles.next().is_some() {
            return Err(JointError::Duplicate(self.gripper_joint.clone()));
        }
        if !value.is_finite() {
            return Err(JointError::NonFinite { name: self.gripper_joint.clone(), value });
        }
        Ok((value / self.gripper_closed_rad).clamp(0.0, 1.0))
    }

    pub fn read(&self, msg: &JointState) -> Result<JointReading, JointError> {
        if msg.name.len() != msg.position.len() {
            return Err(JointError::Lengths {
                names: msg.name.len(),
                positions: msg.position.len(),
            });
        }
        let mut arm: [Option<f64>; 6] = [None; 6];
        let mut gripper = None;
        for (i, (name, &value)) in msg.name.iter().zip(&msg.position).enumerate() {
            if msg.name[..i].contains(name) {
                return Err(JointError::Duplicate(name.clone()));
            }
            let slot = JOINT_NAMES.iter().position(|n| n == name);
            if slot.is_none() && *name != self.gripper_joint && !self.ignored.contains(name) {
                return Err(JointError::Unknown(name.clone()));
            }
            if !value.is_finite() && (slot.is_some() || *name == self.gripper_joint) {
                return Err(JointError::NonFinite { name: name.clone(), value });
            }
            match slot {
                Some(k) => arm[k] = Some(value),
                None if *name == self.gripper_joint => {
                    gripper = Some((value / self.gripper_closed_rad).clamp(0.0, 1.0))
                }
                None => {}
            }
        }
        let mut positions_rad = [0.0; 6];
        for (k, v) in arm.iter().enumerate() {
            positions_rad[k] = v.ok_or(JointError::Missing(JOINT_NAMES[k]))?;
        }
        Ok(JointReading { positions_rad, gripper, stamp_ns: msg.header.stamp.as_nanos() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map() -> JointMap {
        JointMap {
            gripper_joint: "robotiq_85_left_knuckle_joint".into(),
            gripper_closed_rad: 0.7929,
            ignored: vec![],
        }
    }

    fn msg(names: &[&str], positions: &[f64]) -> JointState {
        JointState {
            name: names.iter().map(|s| s.to_string()).collect(),
            position: positions.to_vec(),
            ..Default::default()
        }
    }

    #[test]
    #[allow(clippy::float_cmp)] // positions are copied, not computed: exact equality is the point
    fn shuffled_order_is_read_by_name() {
        let m = msg(
            &[
                "elbow_joint",
                "robotiq_85_left_knuckle_joint",
                "shoulder_lift_joint",
                "shoulder_pan_joint",
                "wrist_1_joint",
                "wrist_2_joint",
                "wrist_3_joint",
            ],
            &[3.0, 0.39645, 2.0, 1.0, 4.0, 5.0, 6.0],
        );
        let r = map().read(&m).expect("valid");
        assert_eq!(r.positions_rad, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert!((r.gripper.expect("knuckle present") - 0.5).abs() < 1e-9);
    }

    #[test]
    fn bad_messages_are_named() {
        let all = JOINT_NAMES;
        let mut names = all.to_vec();
        names[5] = "wrist_2_joint";
        assert_eq!(
            map().read(&msg(&names, &[0.0; 6])),
            Err(JointError::Duplicate("wrist_2_joint".into()))
        );
        assert_eq!(
            map().read(&msg(&all[..5], &[0.0; 5])),
            Err(JointError::Missing("wrist_3_joint"))
        );
        let mut with_extra = all.to_vec();
        with_extra.push("finger_joint");
        assert_eq!(
            map().read(&msg(&with_extra, &[0.0; 7])),
            Err(JointError::Unknown("finger_joint".into()))
        );
        let ignoring = JointMap { ignored: vec!["finger_joint".into()], ..map() };
        assert!(ignoring.read(&msg(&with_extra, &[0.0; 7])).is_ok());
        assert!(matches!(
            map().read(&msg(&all, &[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0])),
            Err(JointError::NonFinite { .. })
        ));
        assert_eq!(
            map().read(&msg(&all, &[0.0; 5])),
            Err(JointError::Lengths { names: 6, positions: 5 })
        );
    }
}
