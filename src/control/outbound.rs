//! How commands leave the loop: the output interface's settings and deadman horizon, and the
//! messages a step's command becomes on each interface (twist, joint velocities, a joint
//! trajectory that ends at rest, a pose target), holds and the final zero included.

use std::time::Duration;

use nalgebra::Isometry3;

use super::StepOutput;
use crate::config::OutputInterface;
use crate::msg;
use crate::robot::kinematics;
use crate::robot::safety::{Horizon, Realised, SafeCommand};
use crate::spaces::JOINT_NAMES;
use crate::wire::Outbound;

/// How commands leave the loop.
#[derive(Debug, Clone)]
pub struct OutputSettings {
    pub interface: OutputInterface,
    pub frame_id: String,
    pub gripper_closed_rad: f64,
    pub summary_period: Duration,
    /// The control period, and the trajectory's horizon in periods (joint_trajectory).
    pub period: Duration,
    pub trajectory_horizon_periods: f64,
    /// How long the robot's side carries a twist (MoveIt Servo's `incoming_command_timeout`)
    /// or a joint velocity (the external watchdog's timeout) once commands stop; the other
    /// interfaces' horizons follow from the period.
    pub carried_for: Duration,
}

impl OutputSettings {
    /// The output a launch config describes.
    pub fn for_config(c: &crate::config::RobotConfig) -> OutputSettings {
        let period = Duration::from_secs_f64(1.0 / c.control.rate_hz);
        OutputSettings {
            interface: c.output.interface,
            frame_id: c.output.frame_id.clone(),
            gripper_closed_rad: c.gripper.closed_position_rad,
            summary_period: Duration::from_secs_f64(c.control.summary_period_s),
            period,
            trajectory_horizon_periods: c.output.trajectory_horizon_periods,
            carried_for: c.output.carried_for(period),
        }
    }

    /// Says in the log what the robot's side does with the last command if mcr goes silent, and
    /// over how long the safety filter checks each command.
    pub fn log_deadman(&self) {
        let h = self.deadman_horizon().as_millis();
        match self.interface {
            OutputInterface::JointTrajectory => tracing::info!("deadman: every command ends at rest {h} ms after it is sent, on the robot's side"),
            OutputInterface::JointVelocity => {
                tracing::warn!("raw joint velocities never time out on the robot's side; relying on the external {h} ms timeout the config names")
            }
            OutputInterface::Twist => tracing::info!("deadman: MoveIt Servo's incoming_command_timeout ({h} ms by the config) stops the arm if commands stop"),
            OutputInterface::Pose => tracing::info!("pose targets: a silent mcr leaves the arm at its last target, one period of motion away"),
        }
        tracing::info!("safety filter: every command is checked over the {h} ms the robot carries it on its own");
    }

    /// The deadman horizon H: how long after the last command the robot's side moves the arm
    /// on its own, when mcr goes silent.
    pub fn deadman_horizon(&self) -> Duration {
        match self.interface {
            OutputInterface::JointTrajectory => {
                self.period.mul_f64(self.trajectory_horizon_periods)
            }
            OutputInterface::Twist | OutputInterface::JointVelocity => self.carried_for,
            OutputInterface::Pose => self.period,
        }
    }

    /// What the safety filter checks every command over: the motion the robot's side makes of
    /// it in the deadman horizon. A joint trajectory keeps the speed for a period and then ramps
    /// to rest ([`trajectory`]), so it travels (horizon + 1) / 2 periods at the commanded speed;
    /// a twist or a joint velocity runs at full speed for the whole horizon; a pose target is
    /// reached in one period.
    pub fn safety_horizon(&self) -> Horizon {
        let period = self.period.as_secs_f64();
        match self.interface {
            OutputInterface::JointTrajectory => Horizon {
                realised: Realised::JointLine,
                reach_s: period * (self.trajectory_horizon_periods + 1.0) / 2.0,
            },
            OutputInterface::JointVelocity => {
                Horizon { realised: Realised::JointLine, reach_s: self.carried_for.as_secs_f64() }
            }
            OutputInterface::Twist => {
                Horizon { realised: Realised::Twist, reach_s: self.carried_for.as_secs_f64() }
            }
            OutputInterface::Pose => Horizon::ONE_PERIOD,
        }
    }
}

/// The messages that carry a step's command, stamped `stamp_ns`. A hold is "stay where you
/// are": where that needs a pose or joints (pose, joint_trajectory) and none is known yet,
/// nothing is published on the command topic.
pub fn to_outbound(step: &StepOutput, out: &OutputSettings, stamp_ns: i64) -> Vec<Outbound> {
    let moving = step.hold.is_none();
    let mut msgs = motion(&step.command, moving, step.joints.as_ref(), out, stamp_ns)
        .into_iter()
        .collect::<Vec<_>>();
    if let Some(g) = step.command.gripper.filter(|_| moving) {
        msgs.push(Outbound::Gripper(msg::Float64MultiArray::vector(
            "gripper",
            vec![g * out.gripper_closed_rad],
        )));
    }
    msgs
}

/// The zero command for an arm last seen at `joints`: what goes out when the loop ends.
pub fn stop_outbound(
    joints: Option<&[f64; 6]>,
    out: &OutputSettings,
    stamp_ns: i64,
) -> Vec<Outbound> {
    let pose = joints.map(kinematics::forward).unwrap_or_else(Isometry3::identity);
    motion(&SafeCommand::zero(pose), false, joints, out, stamp_ns).into_iter().collect()
}

fn motion(
    cmd: &SafeCommand,
    moving: bool,
    joints: Option<&[f64; 6]>,
    out: &OutputSettings,
    stamp_ns: i64,
) -> Option<Outbound> {
    let header =
        msg::Header { stamp: msg::Time::from_nanos(stamp_ns), frame_id: out.frame_id.clone() };
    let v = |x: &nalgebra::Vector3<f64>| msg::Vector3 { x: x.x, y: x.y, z: x.z };
    let (linear, angular) =
        if moving { (v(&cmd.linear_m_s), v(&cmd.angular_rad_s)) } else { Default::default() };
    match out.interface {
        OutputInterface::Twist => Some(Outbound::Twist(msg::TwistStamped {
            header,
            twist: msg::Twist { linear, angular },
        })),
        OutputInterface::JointVelocity => {
            let qd = if moving { cmd.joint_velocities_rad_s } else { [0.0; 6] };
            Some(Outbound::JointVelocities(msg::Float64MultiArray::vector("joints", qd.to_vec())))
        }
        OutputInterface::JointTrajectory => {
            let q = joints?;
            let qd = if moving { cmd.joint_velocities_rad_s } else { [0.0; 6] };
            Some(Outbound::Trajectory(trajectory(
                q,
                &qd,
                out.period.as_secs_f64(),
                out.trajectory_horizon_periods,
            )))
        }
        OutputInterface::Pose => {
            let target = if moving { cmd.target_in_base } else { kinematics::forward(joints?) };
            Some(Outbound::Pose(msg::PoseStamped { header, pose: msg::Pose::from(&target) }))
        }
    }
}

/// Joint velocities `qd` from `q` as a trajectory that moves at `qd` for one period, then ramps
/// to rest by `horizon_periods` periods: the next command replaces it before the ramp, and if
/// none comes the controller itself brings the arm to rest. A hold (`qd` zero) is one point at
/// rest where the arm is. The header stamp is zero: the controller starts it on receipt, so
/// clock offsets between the PCs cannot shift it.
pub fn trajectory(
    q: &[f64; 6],
    qd: &[f64; 6],
    period_s: f64,
    horizon_periods: f64,
) -> msg::JointTrajectory {
    let point = |t: f64, positions: [f64; 6], velocities: [f64; 6]| msg::JointTrajectoryPoint {
        positions: positions.to_vec(),
        velocities: velocities.to_vec(),
        time_from_start: msg::Duration::from_secs_f64(t),
        ..Default::default()
    };
    let at = |t: f64| std::array::from_fn(|i| q[i] + qd[i] * t);
    let points = if qd.iter().all(|v| *v == 0.0) {
        vec![point(period_s, *q, [0.0; 6])]
    } else {
        // Linear ramp to rest: the distance is half the ramp's time at the start speed.
        let ramp_s = (horizon_periods - 1.0) * period_s;
        vec![
            point(period_s, at(period_s), *qd),
            point(horizon_periods * period_s, at(period_s + ramp_s / 2.0), [0.0; 6]),
        ]
    };
    msg::JointTrajectory {
        header: msg::Header::default(),
        joint_names: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
        points,
    }
}
