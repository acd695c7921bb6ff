//! The robot's side of the math: UR5e kinematics, reading joint states, the safety filter every
//! command passes through, and the way home between episodes. No I/O and no clock.

pub mod homing;
pub mod joints;
pub mod kinematics;
pub mod safety;
