//! The safety filter: every command passes here between the policy (or the keyboard) and the
//! robot. It turns a 7-d action into bounded velocities, or refuses to move.
//!
//! Order of checks: non-finite input → stop; speed limits (scale, keep direction); workspace box
//! (clamp the next position onto the boundary); joint speed limits (scale); joint position
//! limits (scale so no joint passes its limit). Pure function of its inputs; the watchdog for
//! stale streams lives in the control loop, which owns the clock.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};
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
}

/// A command the robot may execute for one control period.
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
        self.linear_m_s.iter().chain(&self.angular_rad_s).chain(&self.joint_velocities_rad_s).all(|v| *v == 0.0)
    }
}

#[derive(Debug, Clone)]
pub struct SafetyFilter {
    limits: Limits,
    workspace: Workspace,
    /// How many periods a command keeps moving the arm once sent (see [`Self::coasting`]).
    coast_periods: f64,
}

impl SafetyFilter {
    pub fn new(limits: Limits, workspace: Workspace) -> Self {
        SafetyFilter { limits, workspace, coast_periods: 1.0 }
    }

    /// A command that keeps moving the arm for `periods` control periods after it is sent (a
    /// joint trajectory's ramp to rest reaches (horizon + 1) / 2 periods of travel): the box and
    /// the joint limits are checked at that reach, not after one period. At least 1.
    pub fn coasting(mut self, periods: f64) -> Self {
        self.coast_periods = if periods.is_finite() { periods.max(1.0) } else { 1.0 };
        self
    }

    /// Bound `action` (a pose delta over `period_s`) for a robot at joint positions `q`.
    pub fn filter(&self, action: &Action, q: &[f64; 6], period_s: f64) -> Result<SafeCommand, StopReason> {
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
        let (lo, hi) = (Vector3::from(self.workspace.min_m), Vector3::from(self.workspace.max_m));
        let into_box = |x: Vector3<f64>| x.zip_zip_map(&lo, &hi, |x, a, b| x.clamp(a, b));
        // Where the command can take the arm before it comes to rest.
        let reach_s = period_s * self.coast_periods;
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
        // From outside the box, the way back in must respect the speed limit too.
        if clamps.workspace && v.norm() > l.max_linear_m_s {
            v *= l.max_linear_m_s / v.norm();
        }

        let twist = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
        let mut qd = kinematics::dls_joint_velocities(q, &twist, l.ik_damping);
        let mut scale = 1.0f64;
        let speed_ratio = (0..6).map(|i| qd[i].abs() / l.joint_speed_max_rad_s[i]).fold(0.0, f64::max);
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
        let target_in_base = Isometry3::from_parts(Translation3::from(p + v * period_s), UnitQuaternion::from_scaled_axis(w * period_s) * pose.rotation);
        Ok(SafeCommand {
            linear_m_s: v,
            angular_rad_s: w,
            joint_velocities_rad_s: qd.into(),
            target_in_base,
            gripper: Some(action.gripper.clamp(0.0, 1.0)),
            clamps,
        })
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const Q: [f64; 6] = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

    fn filter() -> SafetyFilter {
        SafetyFilter::new(test_limits(), Workspace { min_m: [-1.0, -1.0, 0.05], max_m: [1.0, 1.0, 1.0], tool_length_m: 0.0 })
    }

    fn action(dx: f64, dy: f64, dz: f64) -> Action {
        Action { delta_position_m: Vector3::new(dx, dy, dz), delta_rotation_rad: Vector3::zeros(), gripper: 0.5 }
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
        let f = SafetyFilter::new(test_limits(), Workspace { min_m: [-1.0, -1.0, z - 0.01], max_m: [1.0, 1.0, 1.0], tool_length_m: 0.0 });
        let c = f.filter(&action(0.0, 0.0, -0.02), &Q, 0.1).expect("finite");
        assert!(c.clamps.workspace);
        assert!((c.target_in_base.translation.z - (z - 0.01)).abs() < 1e-9, "stops on the boundary");
    }

    #[test]
    fn a_command_that_coasts_is_stopped_where_its_coasting_ends() {
        let z = kinematics::forward(&Q).translation.z;
        let ws = Workspace { min_m: [-1.0, -1.0, z - 0.01], max_m: [1.0, 1.0, 1.0], tool_length_m: 0.0 };
        // 1 cm of room below; 2 cm asked for in one period. One period of motion may use all of
        // the room; a command that travels 1.5 periods (a trajectory's ramp) two thirds of it.
        let once = SafetyFilter::new(test_limits(), ws.clone()).filter(&action(0.0, 0.0, -0.02), &Q, 0.1).expect("finite");
        let coasting = SafetyFilter::new(test_limits(), ws).coasting(1.5).filter(&action(0.0, 0.0, -0.02), &Q, 0.1).expect("finite");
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
        let f = SafetyFilter::new(test_limits(), Workspace { min_m: [-1.0, -1.0, tip_z - 0.01], max_m: [1.0, 1.0, 1.0], tool_length_m: 0.16 });
        let c = f.filter(&action(0.0, 0.0, -0.02), &Q, 0.1).expect("finite");
        assert!(c.clamps.workspace);
        let tip_next = (c.target_in_base * nalgebra::Point3::new(0.0, 0.0, 0.16)).z;
        assert!((tip_next - (tip_z - 0.01)).abs() < 1e-9, "the tip stops on the floor: {tip_next} vs {}", tip_z - 0.01);
        // Sideways motion along the floor is still allowed.
        let c = f.filter(&action(0.01, 0.0, -0.02), &Q, 0.1).expect("finite");
        assert!((c.linear_m_s.x - 0.1).abs() < 1e-9, "{}", c.linear_m_s);
    }

    #[test]
    fn returning_into_the_box_respects_the_speed_limit() {
        // The flange starts 20 cm above the box's top: the clamp pulls it down, at most 0.25 m/s.
        let z = kinematics::forward(&Q).translation.z;
        let f = SafetyFilter::new(test_limits(), Workspace { min_m: [-1.0, -1.0, 0.0], max_m: [1.0, 1.0, z - 0.2], tool_length_m: 0.0 });
        let c = f.filter(&action(0.0, 0.0, 0.0), &Q, 0.1).expect("finite");
        assert!(c.clamps.workspace);
        assert!((c.linear_m_s.norm() - 0.25).abs() < 1e-9 && c.linear_m_s.z < 0.0, "{}", c.linear_m_s);
    }

    #[test]
    fn non_finite_input_stops() {
        assert_eq!(filter().filter(&action(f64::NAN, 0.0, 0.0), &Q, 0.1), Err(StopReason::NonFiniteAction));
        let mut q = Q;
        q[3] = f64::INFINITY;
        assert_eq!(filter().filter(&action(0.0, 0.0, 0.0), &q, 0.1), Err(StopReason::NonFiniteJoints));
    }

    #[test]
    fn no_joint_passes_its_limit() {
        let mut limits = test_limits();
        // Joint 1 (shoulder pan) may not go beyond 0.001 rad.
        limits.joint_max_rad[0] = 0.001;
        limits.joint_min_rad[0] = -0.001;
        let f = SafetyFilter::new(limits, Workspace { min_m: [-2.0; 3], max_m: [2.0; 3], tool_length_m: 0.0 });
        // Moving sideways needs shoulder pan.
        let c = f.filter(&action(0.0, 0.02, 0.0), &Q, 0.1).expect("finite");
        assert!(c.clamps.joint_limit);
        assert!((Q[0] + c.joint_velocities_rad_s[0] * 0.1).abs() <= 0.001 + 1e-12);
    }

    /// Property test over seeded random inputs (a fuzz driver on stable Rust): NaN, infinities,
    /// huge and tiny actions, joints near and past their limits, flanges inside and outside the
    /// box. `MCR_PROPERTY_CASES` sets the count (5,000 by default; the README has the long run).
    #[test]
    #[allow(clippy::needless_range_loop)] // joint i indexes five arrays at once
    fn filter_properties_hold_for_any_input() {
        let cases: u64 = std::env::var("MCR_PROPERTY_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(5_000);
        let mut limits = test_limits();
        limits.joint_min_rad = [-3.0, -3.1, -2.8, -3.1, -3.1, -3.1];
        limits.joint_max_rad = [3.0, 0.1, 2.8, 0.5, 0.0, 3.1];
        let ws = Workspace { min_m: [-0.8, -0.8, 0.05], max_m: [0.8, 0.8, 0.9], tool_length_m: 0.16 };
        let filters = [1.0, 1.5, 2.5].map(|c| (c, SafetyFilter::new(limits.clone(), ws.clone()).coasting(c)));
        let mut rng = crate::rng::Rng::new(0x5afe);
        let wild = |rng: &mut crate::rng::Rng| match rng.below(0, 40) {
            0 => f64::NAN,
            1 => f64::INFINITY,
            2 => f64::NEG_INFINITY,
            3 => rng.around(0.0, 1e6),
            4 => 0.0,
            5..=9 => rng.around(0.0, 1.0),
            _ => rng.around(0.0, 0.03),
        };
        let (lo, hi) = (Vector3::from(ws.min_m), Vector3::from(ws.max_m));
        let outside = |x: &Vector3<f64>| (x - x.zip_zip_map(&lo, &hi, |x, a, b| x.clamp(a, b))).norm();
        let tip = |pose: &Isometry3<f64>| (pose * nalgebra::Point3::new(0.0, 0.0, ws.tool_length_m)).coords;
        let (mut ok, mut refused, mut inside_runs) = (0u64, 0u64, 0u64);
        for case in 0..cases {
            let spread = if rng.below(0, 2) == 0 { 0.3 } else { 1.5 };
            let mut q: [f64; 6] = std::array::from_fn(|i| rng.around(Q[i], spread));
            if rng.below(0, 20) == 0 {
                q[rng.below(0, 6)] = wild(&mut rng);
            }
            let a = Action {
                delta_position_m: Vector3::new(wild(&mut rng), wild(&mut rng), wild(&mut rng)),
                delta_rotation_rad: Vector3::new(wild(&mut rng), wild(&mut rng), wild(&mut rng)),
                gripper: wild(&mut rng),
            };
            let period = 0.1;
            // One period of motion (twist, velocity), or a trajectory's reach to rest.
            let (coast, f) = &filters[rng.below(0, 3)];
            let reach_s = period * coast;
            let c = match f.filter(&a, &q, period) {
                Ok(c) => c,
                Err(StopReason::NonFiniteAction) => {
                    assert!(a.to_vector().iter().any(|x| !x.is_finite()) || !a.gripper.is_finite(), "case {case}: refused a finite action");
                    refused += 1;
                    continue;
                }
                Err(StopReason::NonFiniteJoints) => {
                    assert!(q.iter().any(|x| !x.is_finite()), "case {case}: refused finite joints");
                    refused += 1;
                    continue;
                }
            };
            ok += 1;
            let ctx = || format!("case {case}: q {q:?}, action {a:?} → {c:?}");
            assert!(c.linear_m_s.iter().chain(&c.angular_rad_s).chain(&c.joint_velocities_rad_s).all(|v| v.is_finite()), "{}", ctx());
            assert!(c.gripper.is_some_and(|g| (0.0..=1.0).contains(&g)), "{}", ctx());
            assert!(c.linear_m_s.norm() <= limits.max_linear_m_s * (1.0 + 1e-9), "linear speed: {}", ctx());
            assert!(c.angular_rad_s.norm() <= limits.max_angular_rad_s * (1.0 + 1e-9), "angular speed: {}", ctx());
            for i in 0..6 {
                let (qd, next) = (c.joint_velocities_rad_s[i], q[i] + c.joint_velocities_rad_s[i] * reach_s);
                assert!(qd.abs() <= limits.joint_speed_max_rad_s[i] * (1.0 + 1e-9), "joint {i} speed: {}", ctx());
                let within = (limits.joint_min_rad[i]..=limits.joint_max_rad[i]).contains(&q[i]);
                if within {
                    assert!(next >= limits.joint_min_rad[i] - 1e-9 && next <= limits.joint_max_rad[i] + 1e-9, "joint {i} passes its limit: {}", ctx());
                } else {
                    // Past a limit already: never further out.
                    let beyond = |x: f64| (limits.joint_min_rad[i] - x).max(x - limits.joint_max_rad[i]);
                    assert!(beyond(next) <= beyond(q[i]) + 1e-9, "joint {i} moves further past its limit: {}", ctx());
                }
            }
            let pose = kinematics::forward(&q);
            // Where the command takes the flange before it comes to rest.
            let reached = Isometry3::from_parts(
                Translation3::from(pose.translation.vector + c.linear_m_s * reach_s),
                UnitQuaternion::from_scaled_axis(c.angular_rad_s * reach_s) * pose.rotation,
            );
            let (p, p_next) = (pose.translation.vector, reached.translation.vector);
            if outside(&p) < 1e-12 && outside(&tip(&pose)) < 1e-12 {
                inside_runs += 1;
                assert!(outside(&p_next) < 1e-9, "the flange leaves the box: {}", ctx());
                // The filter's tip prediction is first order in the rotation: off by at most
                // L (1 - cos θ) ≤ L θ² / 2 (0.8 mm over one period at the angular limit).
                let second_order = ws.tool_length_m * (limits.max_angular_rad_s * reach_s).powi(2) / 2.0;
                assert!(outside(&tip(&reached)) < second_order + 1e-6, "the fingertips leave the box by {} m: {}", outside(&tip(&reached)), ctx());
            } else {
                assert!(outside(&p_next) <= outside(&p) + 1e-9, "outside the box, the flange moves further out: {}", ctx());
            }
        }
        println!("{cases} cases: {ok} commands checked ({inside_runs} from inside the box), {refused} refused as non-finite");
        assert!(
            ok > cases / 4 && refused > 0 && inside_runs > cases / 20,
            "the generator misses the interesting cases: {ok} checked, {inside_runs} inside, {refused} refused"
        );
    }
}
