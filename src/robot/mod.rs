//! The robot's side of the math: UR5e kinematics, reading joint states, and the safety filter
//! every command passes through. No I/O and no clock.

pub mod joints;
pub mod kinematics;
pub mod safety;
