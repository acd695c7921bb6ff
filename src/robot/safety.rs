//! The safety filter: every command passes here between the policy (or the keyboard) and the
//! robot. It turns a 7-d action into bounded velocities, or refuses to move.
//!
//! Every command is checked as if it were the last: over the whole time the robot's side carries
//! it on its own when mcr goes silent (the [`Horizon`]: a trajectory's ramp, Servo's timeout, the
//! external watchdog), on the motion the robot really makes (a straight line in joint space for
//! joint interfaces, the twist for Servo and pose targets, with the joints that realise it).
//!
//! Order: non-finite input → stop; speed limits (scale, keep direction); workspace box, to first
//! order (slide along a face instead of into it); joint speed limits (scale); joint position
//! limits (scale so no joint passes its limit within the horizon); then the realised motion over
//! the horizon, sampled densely through forward kinematics: the flange and the fingertips stay in
//! the box and the joints off their limits and out of the elbow, wrist and shoulder
//! singularities (where an IK leaves the requested direction), or the whole command (linear,
//! angular and joint velocities together, so no clamp is undone) is scaled to the part of its
//! motion that does. Pure function of its inputs; the watchdog for stale streams lives in the
//! control loop, which owns the clock.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use super::kinematics;
use crate::spaces::Action;

/// Joint and Cartesian limits (calib/ur5e_limits.toml).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub joint_min_rad: [f64; 6],
    pub joint_max_rad: [f64; 6],
    pub joint_speed_max_rad_s: [f64; 6],
    pub max_linear_m_s: f64,
    pub max_angular_rad_s: f64,
    /// Damped-least-squares λ for the differential IK.
    pub ik_damping: f64,
    /// How close the elbow (elbow_joint) and the wrist (wrist_2_joint) may come to straight
    /// (0 or ±π), where the IK leaves the requested direction: motion further into that band is
    /// refused.
    pub singularity_margin_rad: f64,
    /// The same for the shoulder singularity: the wrist's distance from the shoulder pan axis.
    pub shoulder_singularity_margin_m: f64,
}

/// The box the tool flange and the tool's tip must stay in, base frame (calib/workspace.toml).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    /// From the flange to the fingertips along the flange's z axis: with the tool pointing down,
    /// a box that only held the flange would let the fingers into the table.
    pub tool_length_m: f64,
}

/// How the robot's side turns a command into motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Realised {
    /// The controller moves the joints along the commanded joint velocities (a joint trajectory,
    /// a forward velocity controller): a straight line in joint space.
    JointLine,
    /// The controller moves the flange along the commanded twist and solves its own IK (MoveIt
    /// Servo, pose targets, the in-process stand-in).
    Twist,
}

/// What the robot does with a command when no other follows: how it moves, and how far, as the
/// seconds of travel at the commanded speed before it is at rest (never less than the period
/// the command is for).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Horizon {
    pub realised: Realised,
    pub reach_s: f64,
}

impl Horizon {
    /// A twist carried out for the period it is sent for and no longer (a pose target, the
    /// in-process stand-in).
    pub const ONE_PERIOD: Horizon = Horizon { realised: Realised::Twist, reach_s: 0.0 };
}

/// Why the filter would not move the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    NonFiniteAction,
    NonFiniteJoints,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            StopReason::NonFiniteAction => "the action holds NaN or infinity",
            StopReason::NonFiniteJoints => "the joint positions hold NaN or infinity",
        })
    }
}

/// Which limits shaped a command, for logs and statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Clamps {
    pub speed: bool,
    pub workspace: bool,
    pub joint_speed: bool,
    pub joint_limit: bool,
    pub singularity: bool,
}

/// A command the robot may execute for the whole of the filter's horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeCommand {
    /// Tool flange velocity in the base frame.
    pub linear_m_s: Vector3<f64>,
    pub angular_rad_s: Vector3<f64>,
    /// The same motion as joint velocities (damped least squares).
    pub joint_velocities_rad_s: [f64; 6],
    /// Where the flange should be at the end of the period.
    pub target_in_base: Isometry3<f64>,
    /// 0 open … 1 closed; `None` leaves the gripper as it is.
    pub gripper: Option<f64>,
    pub clamps: Clamps,
}

impl SafeCommand {
    /// No motion; the gripper is left alone.
    pub fn zero(pose_in_base: Isometry3<f64>) -> SafeCommand {
        SafeCommand {
            linear_m_s: Vector3::zeros(),
            angular_rad_s: Vector3::zeros(),
            joint_velocities_rad_s: [0.0; 6],
            target_in_base: pose_in_base,
            gripper: None,
            clamps: Clamps::default(),
        }
    }

    /// Whether the command moves nothing (every velocity exactly zero, as a hold sends).
    pub fn is_zero(&self) -> bool {
        self.linear_m_s
            .iter()
            .chain(&self.angular_rad_s)
            .chain(&self.joint_velocities_rad_s)
            .all(|v| *v == 0.0)
    }
}

/// How much a sampled state may exceed a limit (metres, radians): numerical slack, so an arm
/// sliding along a face is not frozen by rounding.
const SLACK: f64 = 1e-4;
/// The realised motion is sampled at least this finely in joint space (radians of the fastest
/// joint): between samples the flange strays from the chord by about L·Δθ²/8, well under 0.1 mm.
const SAMPLE_RAD: f64 = 0.004;
const MAX_SAMPLES: usize = 400;

/// The limits a state of the realised motion is checked against, each as "how far past it"
/// (≤ 0 inside).
#[derive(Debug, Clone, Copy)]
struct Excess {
    flange_m: f64,
    tip_m: f64,
    joint_rad: f64,
    elbow: f64,
    wrist: f64,
    shoulder_m: f64,
}

impl Excess {
    fn as_array(&self) -> [f64; 6] {
        [self.flange_m, self.tip_m, self.joint_rad, self.elbow, self.wrist, self.shoulder_m]
    }

    /// A state is allowed where no limit is exceeded by more than at the start (the way back in
    /// from outside is open, further out is not) plus the slack.
    fn within(&self, start: &Excess) -> bool {
        self.as_array().iter().zip(start.as_array()).all(|(x, s)| *x <= s.max(0.0) + SLACK)
    }
}

#[derive(Debug, Clone)]
pub struct SafetyFilter {
    limits: Limits,
    workspace: Workspace,
    horizon: Horizon,
}

impl SafetyFilter {
    pub fn new(limits: Limits, workspace: Workspace, horizon: Horizon) -> Self {
        let horizon = Horizon {
            reach_s: if horizon.reach_s.is_finite() && horizon.reach_s > 0.0 {
                horizon.reach_s
            } else {
                0.0
            },
            ..horizon
        };
        SafetyFilter { limits, workspace, horizon }
    }

    /// Bound `action` (a pose delta over `period_s`) for a robot at joint positions `q`.
    pub fn filter(
        &self,
        action: &Action,
        q: &[f64; 6],
        period_s: f64,
    ) -> Result<SafeCommand, StopReason> {
        if action.to_vector().iter().any(|x| !x.is_finite()) || !action.gripper.is_finite() {
            return Err(StopReason::NonFiniteAction);
        }
        if q.iter().any(|x| !x.is_finite()) {
            return Err(StopReason::NonFiniteJoints);
        }
        let l = &self.limits;
        let mut clamps = Clamps::default();
        let mut v = action.delta_position_m / period_s;
        let mut w = action.delta_rotation_rad / period_s;
        if v.norm() > l.max_linear_m_s {
            v *= l.max_linear_m_s / v.norm();
            clamps.speed = true;
        }
        if w.norm() > l.max_angular_rad_s {
            w *= l.max_angular_rad_s / w.norm();
            clamps.speed = true;
        }

        let pose = kinematics::forward(q);
        let p = pose.translation.vector;
        let into_box =
            |x: Vector3<f64>| x.zip_zip_map(&self.lo(), &self.hi(), |x, a, b| x.clamp(a, b));
        // To first order, where the command takes the arm before it comes to rest: the motion
        // into a face is taken out, so the arm slides along it (the exact check comes last).
        let reach_s = self.horizon.reach_s.max(period_s);
        let next = p + v * reach_s;
        if into_box(next) != next {
            v = (into_box(next) - p) / reach_s;
            clamps.workspace = true;
        }
        // The tip moves with the flange and swings with the rotation.
        let reach = pose.rotation * Vector3::new(0.0, 0.0, self.workspace.tool_length_m);
        let tip_next = p + reach + (v + w.cross(&reach)) * reach_s;
        if into_box(tip_next) != tip_next {
            v += (into_box(tip_next) - tip_next) / reach_s;
            clamps.workspace = true;
        }
        // From outside the box, the way back in must respect the speed limit too; the rotation
        // is scaled with it, or the tip's correction against it would be undone.
        if clamps.workspace && v.norm() > l.max_linear_m_s {
            let k = l.max_linear_m_s / v.norm();
            v *= k;
            w *= k;
        }

        let twist = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
        let mut qd = kinematics::dls_joint_velocities(q, &twist, l.ik_damping);
        let mut scale = 1.0f64;
        let speed_ratio =
            (0..6).map(|i| qd[i].abs() / l.joint_speed_max_rad_s[i]).fold(0.0, f64::max);
        if speed_ratio > 1.0 {
            scale /= speed_ratio;
            clamps.joint_speed = true;
        }
        for i in 0..6 {
            let step = qd[i] * scale * reach_s;
            if step == 0.0 {
                continue;
            }
            let limit = if step > 0.0 { l.joint_max_rad[i] } else { l.joint_min_rad[i] };
            // Distance left towards the limit this joint is moving to; ≤ 0 once past it.
            let room = (limit - q[i]) * step.signum();
            if room <= 0.0 {
                scale = 0.0;
                clamps.joint_limit = true;
            } else if step.abs() > room {
                scale *= room / step.abs();
                clamps.joint_limit = true;
            }
        }
        qd *= scale;
        v *= scale;
        w *= scale;

        // The exact check: the share of the realised motion that stays within every limit.
        let (share, limited_by) = self.safe_share(q, &qd.into(), &v, &w, reach_s);
        if share < 1.0 {
            qd *= share;
            v *= share;
            w *= share;
            match limited_by {
                Some(0 | 1) => clamps.workspace = true,
                Some(2) => clamps.joint_limit = true,
                _ => clamps.singularity = true,
            }
        }
        let target_in_base = Isometry3::from_parts(
            Translation3::from(p + v * period_s),
            UnitQuaternion::from_scaled_axis(w * period_s) * pose.rotation,
        );
        Ok(SafeCommand {
            linear_m_s: v,
            angular_rad_s: w,
            joint_velocities_rad_s: qd.into(),
            target_in_base,
            gripper: Some(action.gripper.clamp(0.0, 1.0)),
            clamps,
        })
    }

    fn lo(&self) -> Vector3<f64> {
        Vector3::from(self.workspace.min_m)
    }

    fn hi(&self) -> Vector3<f64> {
        Vector3::from(self.workspace.max_m)
    }

    /// How far the flange at `flange` (with its joints `q`) is past each limit.
    fn excess(&self, q: &[f64; 6], flange: &Isometry3<f64>) -> Excess {
        let outside = |x: Vector3<f64>| {
            (x - x.zip_zip_map(&self.lo(), &self.hi(), |x, a, b| x.clamp(a, b))).norm()
        };
        let tip = flange * Point3::new(0.0, 0.0, self.workspace.tool_length_m);
        let l = &self.limits;
        let joint_rad = (0..6)
            .map(|i| (l.joint_min_rad[i] - q[i]).max(q[i] - l.joint_max_rad[i]))
            .fold(f64::NEG_INFINITY, f64::max);
        let band = l.singularity_margin_rad.sin();
        Excess {
            flange_m: outside(flange.translation.vector),
            tip_m: outside(tip.coords),
            joint_rad,
            elbow: band - q[2].sin().abs(),
            wrist: band - q[4].sin().abs(),
            shoulder_m: l.shoulder_singularity_margin_m
                - kinematics::shoulder_singularity_distance(q).abs(),
        }
    }

    /// The realised motion of the command (`qd`, or the twist `v`, `w`) at travel `t` in
    /// `[0, reach_s]`: the joints and the flange.
    fn realised_at(
        &self,
        q: &[f64; 6],
        qd: &[f64; 6],
        v: &Vector3<f64>,
        w: &Vector3<f64>,
        t: f64,
        joints: &TwistJoints,
    ) -> ([f64; 6], Isometry3<f64>) {
        match self.horizon.realised {
            Realised::JointLine => {
                let qt: [f64; 6] = std::array::from_fn(|i| q[i] + qd[i] * t);
                (qt, kinematics::forward(&qt))
            }
            Realised::Twist => {
                let start = kinematics::forward(q);
                let flange = Isometry3::from_parts(
                    Translation3::from(start.translation.vector + v * t),
                    UnitQuaternion::from_scaled_axis(w * t) * start.rotation,
                );
                (joints.at(t), flange)
            }
        }
    }

    /// The largest share (0…1) of the command's motion over the horizon that stays within the
    /// limits, and the limit that ended it (an index into [`Excess::as_array`]). The share of a
    /// command is the same share of its motion: the path is the same, travelled more slowly.
    fn safe_share(
        &self,
        q: &[f64; 6],
        qd: &[f64; 6],
        v: &Vector3<f64>,
        w: &Vector3<f64>,
        reach_s: f64,
    ) -> (f64, Option<usize>) {
        let fastest = qd.iter().fold(0.0f64, |m, x| m.max(x.abs())) * reach_s;
        if fastest == 0.0 && v.norm() == 0.0 && w.norm() == 0.0 {
            return (1.0, None);
        }
        let samples = ((fastest / SAMPLE_RAD).ceil() as usize).clamp(8, MAX_SAMPLES);
        let joints = match self.horizon.realised {
            Realised::Twist => {
                TwistJoints::integrate(q, v, w, reach_s, samples, self.limits.ik_damping)
            }
            Realised::JointLine => TwistJoints::default(),
        };
        let start = self.excess(q, &kinematics::forward(q));
        // The limit the motion at travel `t` exceeds (an index into `Excess::as_array`), if any.
        let exceeded = |t: f64| {
            let (qt, flange) = self.realised_at(q, qd, v, w, t, &joints);
            let e = self.excess(&qt, &flange);
            if e.within(&start) {
                None
            } else {
                let a = e.as_array();
                let s = start.as_array();
                Some((0..6).find(|&i| a[i] > s[i].max(0.0) + SLACK).unwrap_or(0))
            }
        };
        for k in 1..=samples {
            let t = reach_s * k as f64 / samples as f64;
            if let Some(limit) = exceeded(t) {
                // Between the last good sample and this one: bisect to the crossing.
                let (mut good, mut bad) = (reach_s * (k - 1) as f64 / samples as f64, t);
                for _ in 0..30 {
                    let mid = 0.5 * (good + bad);
                    if exceeded(mid).is_some() {
                        bad = mid;
                    } else {
                        good = mid;
                    }
                }
                return (good / reach_s, Some(limit));
            }
        }
        (1.0, None)
    }
}

/// The joints that realise a twist over the horizon: the same damped-least-squares IK, integrated
/// (midpoint rule) at the samples' resolution; between nodes, linear.
#[derive(Debug, Default)]
struct TwistJoints {
    step_s: f64,
    nodes: Vec<[f64; 6]>,
}

impl TwistJoints {
    fn integrate(
        q: &[f64; 6],
        v: &Vector3<f64>,
        w: &Vector3<f64>,
        reach_s: f64,
        steps: usize,
        damping: f64,
    ) -> TwistJoints {
        let twist = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
        let dt = reach_s / steps as f64;
        let mut nodes = Vec::with_capacity(steps + 1);
        let mut qk = *q;
        nodes.push(qk);
        for _ in 0..steps {
            let half = kinematics::dls_joint_velocities(&qk, &twist, damping);
            let mid: [f64; 6] = std::array::from_fn(|i| qk[i] + half[i] * dt / 2.0);
            let qd = kinematics::dls_joint_velocities(&mid, &twist, damping);
            qk = std::array::from_fn(|i| qk[i] + qd[i] * dt);
            nodes.push(qk);
        }
        TwistJoints { step_s: dt, nodes }
    }

    fn at(&self, t: f64) -> [f64; 6] {
        let x = if self.step_s > 0.0 { t / self.step_s } else { 0.0 };
        let k = (x.floor() as usize).min(self.nodes.len().saturating_sub(2));
        let f = (x - k as f64).clamp(0.0, 1.0);
        let (a, b) = (self.nodes[k], self.nodes[k + 1]);
        std::array::from_fn(|i| a[i] + (b[i] - a[i]) * f)
    }
}

/// Limits for unit tests: the UR5e's ±2π joints, 1 rad/s joints, 0.25 m/s, 1 rad/s.
#[cfg(test)]
pub(crate) fn test_limits() -> Limits {
    Limits {
        joint_min_rad: [-std::f64::consts::TAU; 6],
        joint_max_rad: [std::f64::consts::TAU; 6],
        joint_speed_max_rad_s: [1.0; 6],
        max_linear_m_s: 0.25,
        max_angular_rad_s: 1.0,
        ik_damping: 0.02,
        singularity_margin_rad: 0.1,
        shoulder_singularity_margin_m: 0.05,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const Q: [f64; 6] = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

    fn filter() -> SafetyFilter {
        SafetyFilter::new(
            test_limits(),
            Workspace { min_m: [-1.0, -1.0, 0.05], max_m: [1.0, 1.0, 1.0], tool_length_m: 0.0 },
            Horizon::ONE_PERIOD,
        )
    }

    fn action(dx: f64, dy: f64, dz: f64) -> Action {
        Action {
            delta_position_m: Vector3::new(dx, dy, dz),
            delta_rotation_rad: Vector3::zeros(),
            gripper: 0.5,
        }
    }

    #[test]
    fn small_actions_pass_unchanged() {
        let c = filter().filter(&action(0.005, 0.0, -0.005), &Q, 0.1).expect("finite");
        assert!((c.linear_m_s - Vector3::new(0.05, 0.0, -0.05)).norm() < 1e-12);
        assert_eq!(c.clamps, Clamps::default());
        // The joint velocities realise the twist.
        let j = kinematics::jacobian(&Q);
        let twist = j * Vector6::from(c.joint_velocities_rad_s);
        assert!((twist.fixed_rows::<3>(0) - c.linear_m_s).norm() < 1e-3);
    }

    #[test]
    fn speed_is_scaled_keeping_direction() {
        let c = filter().filter(&action(0.3, 0.4, 0.0), &Q, 0.1).expect("finite");
        assert!((c.linear_m_s.norm() - 0.25).abs() < 1e-9);
        assert!((c.linear_m_s.normalize() - Vector3::new(0.6, 0.8, 0.0)).norm() < 1e-9);
        assert!(c.clamps.speed);
    }

    #[test]
    fn workspace_clamps_at_the_boundary() {
        let z = kinematics::forward(&Q).translation.z;
        let f = SafetyFilter::new(
            test_limits(),
            Workspace { min_m: [-1.0, -1.0, z - 0.01], max_m: [1.0, 1.0, 1.0], tool_length_m: 0.0 },
            Horizon::ONE_PERIOD,
        );
        let c = f.filter(&action(0.0, 0.0, -0.02), &Q, 0.1).expect("finite");
        assert!(c.clamps.workspace);
        assert!(
            (c.target_in_base.translation.z - (z - 0.01)).abs() < 1e-9,
            "stops on the boundary"
        );
    }

    #[test]
    fn a_command_that_coasts_is_stopped_where_its_coasting_ends() {
        let z = kinematics::forward(&Q).translation.z;
        let ws =
            Workspace { min_m: [-1.0, -1.0, z - 0.01], max_m: [1.0, 1.0, 1.0], tool_length_m: 0.0 };
        // 1 cm of room below; 2 cm asked for in one period. One period of motion may use all of
        // the room; a command that travels 1.5 periods (a trajectory's ramp) two thirds of it.
        let once = SafetyFilter::new(test_limits(), ws.clone(), Horizon::ONE_PERIOD)
            .filter(&action(0.0, 0.0, -0.02), &Q, 0.1)
            .expect("finite");
        let coasting = SafetyFilter::new(
            test_limits(),
            ws,
            Horizon { realised: Realised::Twist, reach_s: 0.15 },
        )
        .filter(&action(0.0, 0.0, -0.02), &Q, 0.1)
        .expect("finite");
        assert!((once.linear_m_s.z + 0.1).abs() < 1e-9, "{:?}", once.linear_m_s);
        assert!((coasting.linear_m_s.z * 0.15 + 0.01).abs() < 1e-9, "{:?}", coasting.linear_m_s);
        assert!(coasting.clamps.workspace);
    }

    #[test]
    fn the_fingertips_stop_at_the_floor_before_the_flange_does() {
        // At Q the tool points straight down: the tip is 16 cm below the flange.
        let pose = kinematics::forward(&Q);
        let tip_z = (pose * nalgebra::Point3::new(0.0, 0.0, 0.16)).z;
        assert!(tip_z < pose.translation.z - 0.15, "the tool should point down at Q");
        let f = SafetyFilter::new(
            test_limits(),
            Workspace {
                min_m: [-1.0, -1.0, tip_z - 0.01],
                max_m: [1.0, 1.0, 1.0],
                tool_length_m: 0.16,
            },
            Horizon::ONE_PERIOD,
        );
        let c = f.filter(&action(0.0, 0.0, -0.02), &Q, 0.1).expect("finite");
        assert!(c.clamps.workspace);
        let tip_next = (c.target_in_base * nalgebra::Point3::new(0.0, 0.0, 0.16)).z;
        assert!(
            (tip_next - (tip_z - 0.01)).abs() < 1e-9,
            "the tip stops on the floor: {tip_next} vs {}",
            tip_z - 0.01
        );
        // Sideways motion along the floor is still allowed.
        let c = f.filter(&action(0.01, 0.0, -0.02), &Q, 0.1).expect("finite");
        assert!((c.linear_m_s.x - 0.1).abs() < 1e-9, "{}", c.linear_m_s);
    }

    #[test]
    fn returning_into_the_box_respects_the_speed_limit() {
        // The flange starts 20 cm above the box's top: the clamp pulls it down, at most 0.25 m/s.
        let z = kinematics::forward(&Q).translation.z;
        let f = SafetyFilter::new(
            test_limits(),
            Workspace { min_m: [-1.0, -1.0, 0.0], max_m: [1.0, 1.0, z - 0.2], tool_length_m: 0.0 },
            Horizon::ONE_PERIOD,
        );
        let c = f.filter(&action(0.0, 0.0, 0.0), &Q, 0.1).expect("finite");
        assert!(c.clamps.workspace);
        assert!(
            (c.linear_m_s.norm() - 0.25).abs() < 1e-9 && c.linear_m_s.z < 0.0,
            "{}",
            c.linear_m_s
        );
    }

    #[test]
    fn non_finite_input_stops() {
        assert_eq!(
            filter().filter(&action(f64::NAN, 0.0, 0.0), &Q, 0.1),
            Err(StopReason::NonFiniteAction)
        );
        let mut q = Q;
        q[3] = f64::INFINITY;
        assert_eq!(
            filter().filter(&action(0.0, 0.0, 0.0), &q, 0.1),
            Err(StopReason::NonFiniteJoints)
        );
    }

    #[test]
    fn no_joint_passes_its_limit() {
        let mut limits = test_limits();
        // Joint 1 (shoulder pan) may not go beyond 0.001 rad.
        limits.joint_max_rad[0] = 0.001;
        limits.joint_min_rad[0] = -0.001;
        let f = SafetyFilter::new(
            limits,
            Workspace { min_m: [-2.0; 3], max_m: [2.0; 3], tool_length_m: 0.0 },
            Horizon::ONE_PERIOD,
        );
        // Moving sideways needs shoulder pan.
        let c = f.filter(&action(0.0, 0.02, 0.0), &Q, 0.1).expect("finite");
        assert!(c.clamps.joint_limit);
        assert!((Q[0] + c.joint_velocities_rad_s[0] * 0.1).abs() <= 0.001 + 1e-12);
    }

    #[test]
    fn a_twist_that_swings_the_tip_down_is_stopped_at_the_floor_over_the_horizon() {
        // A case a review found: the tool horizontal, the table 0.5 mm under the tip, a sideways
        // push at the speed limit while the rotation swings the tip down. The tip's first-order
        // correction was undone when the linear part alone was scaled back to the limit.
        use std::f64::consts::{FRAC_PI_2, PI};
        let q = [PI, -FRAC_PI_2, FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0];
        let pose = kinematics::forward(&q);
        let r = pose.rotation * Vector3::new(0.0, 0.0, 0.165);
        assert!(r.z.abs() < 1e-9, "the tool should be horizontal at q: {r}");
        let tip = pose.translation.vector + r;
        let ws = Workspace {
            min_m: [-2.0, -2.0, tip.z - 0.0005],
            max_m: [2.0, 2.0, 2.0],
            tool_length_m: 0.165,
        };
        let swing = Vector3::z().cross(&r).normalize();
        let a = Action {
            delta_position_m: Vector3::new(0.0, 0.025, 0.0),
            delta_rotation_rad: swing * 0.1,
            gripper: 0.0,
        };
        for horizon in [
            Horizon::ONE_PERIOD,
            Horizon { realised: Realised::Twist, reach_s: 0.25 },
            Horizon { realised: Realised::JointLine, reach_s: 0.5 },
        ] {
            let f = SafetyFilter::new(test_limits(), ws.clone(), horizon);
            let c = f.filter(&a, &q, 0.1).expect("finite");
            let reach = horizon.reach_s.max(0.1);
            for k in 0..=50 {
                let t = reach * k as f64 / 50.0;
                let flange = match horizon.realised {
                    Realised::JointLine => kinematics::forward(&std::array::from_fn(|i| {
                        q[i] + c.joint_velocities_rad_s[i] * t
                    })),
                    Realised::Twist => Isometry3::from_parts(
                        Translation3::from(pose.translation.vector + c.linear_m_s * t),
                        UnitQuaternion::from_scaled_axis(c.angular_rad_s * t) * pose.rotation,
                    ),
                };
                let z = (flange * Point3::new(0.0, 0.0, 0.165)).z;
                assert!(
                    z >= ws.min_m[2] - 2.0 * SLACK,
                    "{horizon:?}: the tip is {:.2} mm under the table at {t:.3} s",
                    (ws.min_m[2] - z) * 1e3
                );
            }
            assert!(
                c.linear_m_s.norm() > 0.01,
                "{horizon:?}: sliding sideways is still allowed, got {}",
                c.linear_m_s
            );
        }
    }

    #[test]
    fn motion_deeper_into_a_singularity_is_refused_and_out_of_it_allowed() {
        // The elbow 0.02 rad from straight, inside the 0.1 rad band.
        let q = [0.0, -0.6, 0.02, -2.5, -std::f64::consts::FRAC_PI_2, 0.0];
        let f = SafetyFilter::new(
            test_limits(),
            Workspace { min_m: [-2.0; 3], max_m: [2.0; 3], tool_length_m: 0.0 },
            Horizon { realised: Realised::JointLine, reach_s: 0.2 },
        );
        let mut rng = crate::rng::Rng::new(3);
        for _ in 0..200 {
            let a = action(rng.around(0.0, 0.03), rng.around(0.0, 0.03), rng.around(0.0, 0.03));
            let c = f.filter(&a, &q, 0.1).expect("finite");
            let elbow_end = q[2] + c.joint_velocities_rad_s[2] * 0.2;
            assert!(
                elbow_end.sin().abs() >= q[2].sin().abs() - 2.0 * SLACK,
                "{a:?}: the elbow goes from {} to {elbow_end} rad",
                q[2]
            );
        }
        // The push that bends the elbow (the twist of +0.3 rad/s on it alone) passes.
        let qd = Vector6::new(0.0, 0.0, 0.3, 0.0, 0.0, 0.0);
        let twist = kinematics::jacobian(&q) * qd * 0.1;
        let bend = Action {
            delta_position_m: twist.fixed_rows::<3>(0).into(),
            delta_rotation_rad: twist.fixed_rows::<3>(3).into(),
            gripper: 0.0,
        };
        let c = f.filter(&bend, &q, 0.1).expect("finite");
        assert!(c.joint_velocities_rad_s[2] > 0.1 && !c.clamps.singularity, "{c:?}");
    }
}
