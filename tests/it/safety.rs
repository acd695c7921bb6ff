//! The safety filter against the robot's side, modelled here on its own: for each output
//! interface, the motion the robot makes of a command over the whole time it carries it when mcr
//! goes silent (its deadman horizon), integrated through the UR5e's forward kinematics. Whatever
//! the filter passes, the flange and the fingertips stay in the box and the joints within their
//! limits at every instant of that motion.
//!
//! The models: a joint trajectory is followed as ros2_controllers' JTC follows one (cubic Hermite
//! between the message's points, from the arm's state); raw joint velocities run unchanged until
//! the external watchdog; a twist is what MoveIt Servo makes of it (the flange moves along the
//! twist, the joints by the exact inverse Jacobian, and Servo halts where the Jacobian's
//! condition number reaches its hard stop); a pose target is reached along a straight line and a
//! slerp in one period.

use std::f64::consts::{FRAC_PI_2, PI};
use std::time::Duration;

use mcr::config::OutputInterface;
use mcr::control::{trajectory, OutputSettings};
use mcr::rng::Rng;
use mcr::robot::kinematics;
use mcr::robot::safety::{Limits, SafeCommand, SafetyFilter, StopReason, Workspace};
use mcr::spaces::Action;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3, Vector6};

const PERIOD_S: f64 = 0.1;
/// How far past the box or a joint limit the realised motion may get: the safety review's bounds.
const BOX_TOLERANCE_M: f64 = 0.001;
const JOINT_TOLERANCE_RAD: f64 = 0.005;
/// MoveIt Servo's default `hard_stop_singularity_threshold`: beyond it, Servo does not move.
const SERVO_HARD_STOP_CONDITION: f64 = 30.0;

/// The shipped limits (speeds, damping, singularity margins), with joint limits tighter than
/// the UR5e's ±2π so that random configurations meet them.
fn limits() -> Limits {
    let shipped: Limits =
        mcr::config::read_toml(&super::common::repo().join("calib/ur5e_limits.toml"))
            .expect("calib/ur5e_limits.toml");
    Limits {
        joint_min_rad: [-3.0, -3.1, -2.8, -3.1, -3.1, -3.1],
        joint_max_rad: [3.0, 0.1, 2.8, 0.5, 3.1, 3.1],
        ..shipped
    }
}

const TOOL_M: f64 = 0.165;

fn settings(
    interface: OutputInterface,
    trajectory_horizon_periods: f64,
    carried_for_s: f64,
) -> OutputSettings {
    OutputSettings {
        interface,
        frame_id: "base_link".into(),
        gripper_closed_rad: 0.8,
        summary_period: Duration::from_secs(5),
        period: Duration::from_secs_f64(PERIOD_S),
        trajectory_horizon_periods,
        carried_for: Duration::from_secs_f64(carried_for_s),
    }
}

/// The arm's joints over the robot side's execution of `c` from `q`, sampled densely (the flange
/// follows by forward kinematics, except where a model says otherwise).
fn realised(
    out: &OutputSettings,
    q: &[f64; 6],
    c: &SafeCommand,
) -> Vec<([f64; 6], Isometry3<f64>)> {
    let with_fk =
        |qs: Vec<[f64; 6]>| qs.into_iter().map(|q| (q, kinematics::forward(&q))).collect();
    let qd = c.joint_velocities_rad_s;
    match out.interface {
        OutputInterface::JointVelocity => {
            let h = out.carried_for.as_secs_f64();
            with_fk(
                (0..=400)
                    .map(|k| std::array::from_fn(|i| q[i] + qd[i] * h * k as f64 / 400.0))
                    .collect(),
            )
        }
        OutputInterface::JointTrajectory => {
            let msg = trajectory(q, &qd, PERIOD_S, out.trajectory_horizon_periods);
            // JTC's spline: cubic Hermite from the arm's state (here, moving at qd) through each point.
            let mut knots = vec![(0.0, *q, qd)];
            for p in &msg.points {
                knots.push((
                    p.time_from_start.as_secs_f64(),
                    std::array::from_fn(|i| p.positions[i]),
                    std::array::from_fn(|i| p.velocities[i]),
                ));
            }
            let mut qs = Vec::new();
            for w in knots.windows(2) {
                let ((t0, p0, v0), (t1, p1, v1)) = (w[0], w[1]);
                let dt = t1 - t0;
                for k in 0..=100 {
                    let s = k as f64 / 100.0;
                    let (h00, h10, h01, h11) = (
                        2.0 * s.powi(3) - 3.0 * s * s + 1.0,
                        s.powi(3) - 2.0 * s * s + s,
                        -2.0 * s.powi(3) + 3.0 * s * s,
                        s.powi(3) - s * s,
                    );
                    qs.push(std::array::from_fn(|i| {
                        h00 * p0[i] + h10 * dt * v0[i] + h01 * p1[i] + h11 * dt * v1[i]
                    }));
                }
            }
            with_fk(qs)
        }
        OutputInterface::Twist => {
            servo(q, &c.linear_m_s, &c.angular_rad_s, out.carried_for.as_secs_f64())
        }
        OutputInterface::Pose => {
            // The target, reached in one period along the straight line and the slerp.
            let start = kinematics::forward(q);
            let v = (c.target_in_base.translation.vector - start.translation.vector) / PERIOD_S;
            let w = (c.target_in_base.rotation * start.rotation.inverse()).scaled_axis() / PERIOD_S;
            servo(q, &v, &w, PERIOD_S)
        }
    }
}

/// MoveIt Servo's execution of a twist for `h` seconds: the flange along the twist, the joints by
/// the exact inverse Jacobian (RK4), halting where the Jacobian's condition number reaches the
/// hard stop.
fn servo(
    q: &[f64; 6],
    v: &Vector3<f64>,
    w: &Vector3<f64>,
    h: f64,
) -> Vec<([f64; 6], Isometry3<f64>)> {
    let twist = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
    let start = kinematics::forward(q);
    let velocity = |q: &[f64; 6]| kinematics::jacobian(q).lu().solve(&twist);
    let halted = |q: &[f64; 6]| {
        let sv = kinematics::jacobian(q).singular_values();
        sv.max() / sv.min() >= SERVO_HARD_STOP_CONDITION
    };
    // 5 ms steps at most: 1.25 mm of flange travel at the speed limit.
    let steps = 100;
    let dt = h / steps as f64;
    let mut out = vec![(*q, start)];
    let mut qk = Vector6::from(*q);
    for k in 1..=steps {
        let arr = |x: &Vector6<f64>| -> [f64; 6] { (*x).into() };
        if halted(&arr(&qk)) {
            break;
        }
        let Some(k1) = velocity(&arr(&qk)) else { break };
        let Some(k2) = velocity(&arr(&(qk + k1 * dt / 2.0))) else { break };
        let Some(k3) = velocity(&arr(&(qk + k2 * dt / 2.0))) else { break };
        let Some(k4) = velocity(&arr(&(qk + k3 * dt))) else { break };
        qk += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * dt / 6.0;
        let t = dt * k as f64;
        let flange = Isometry3::from_parts(
            Translation3::from(start.translation.vector + v * t),
            UnitQuaternion::from_scaled_axis(w * t) * start.rotation,
        );
        out.push((arr(&qk), flange));
    }
    out
}

/// How far `x` is outside the box.
fn outside(ws: &Workspace, x: &Vector3<f64>) -> f64 {
    (0..3)
        .map(|i| (ws.min_m[i] - x[i]).max(x[i] - ws.max_m[i]).max(0.0))
        .map(|d| d * d)
        .sum::<f64>()
        .sqrt()
}

fn beyond(l: &Limits, q: &[f64; 6]) -> f64 {
    (0..6).map(|i| (l.joint_min_rad[i] - q[i]).max(q[i] - l.joint_max_rad[i])).fold(0.0, f64::max)
}

fn tip(flange: &Isometry3<f64>) -> Vector3<f64> {
    (flange * Point3::new(0.0, 0.0, TOOL_M)).coords
}

/// Everything wrong with the realised motion of `c` from `q`: further out of the box than the
/// start by more than 1 mm, past a joint limit by more than 0.005 rad.
fn violations(
    out: &OutputSettings,
    ws: &Workspace,
    l: &Limits,
    q: &[f64; 6],
    c: &SafeCommand,
) -> Option<String> {
    let motion = realised(out, q, c);
    let (q0, f0) = &motion[0];
    let (flange0, tip0, joint0) =
        (outside(ws, &f0.translation.vector), outside(ws, &tip(f0)), beyond(l, q0));
    for (k, (qk, fk)) in motion.iter().enumerate() {
        let (flange, tip, joint) =
            (outside(ws, &fk.translation.vector), outside(ws, &tip(fk)), beyond(l, qk));
        if flange > flange0 + BOX_TOLERANCE_M
            || tip > tip0 + BOX_TOLERANCE_M
            || joint > joint0 + JOINT_TOLERANCE_RAD
        {
            return Some(format!(
                "sample {k}/{}: flange {:.2} mm out (start {:.2}), fingertips {:.2} mm out (start {:.2}), joints {:.4} rad past a limit (start {:.4}) at {qk:?}",
                motion.len() - 1,
                flange * 1e3,
                flange0 * 1e3,
                tip * 1e3,
                tip0 * 1e3,
                joint,
                joint0
            ));
        }
    }
    None
}

/// The joints with the tool pointing straight down (q2 + q3 + q4 = -π/2) or horizontal.
fn tool_down(q: &mut [f64; 6]) {
    q[3] = -FRAC_PI_2 - q[1] - q[2];
    q[4] = -FRAC_PI_2;
}

/// A box with one face at `at` along `axis` (the other faces far), or the shipped-size box.
fn box_with_face(axis: usize, lower: bool, at: f64) -> Workspace {
    let mut ws =
        Workspace { min_m: [-0.8, -0.8, -0.1], max_m: [0.8, 0.8, 1.0], tool_length_m: TOOL_M };
    if lower {
        ws.min_m[axis] = at.min(ws.max_m[axis] - 0.01);
    } else {
        ws.max_m[axis] = at.max(ws.min_m[axis] + 0.01);
    }
    ws
}

/// The interfaces and their horizons, as a cell might configure them.
fn random_output(rng: &mut Rng) -> OutputSettings {
    match rng.below(0, 4) {
        0 => settings(OutputInterface::JointTrajectory, 1.5 + rng.unit() * 3.5, PERIOD_S),
        1 => settings(OutputInterface::JointVelocity, 2.0, 0.05 + rng.unit() * 0.95),
        2 => settings(OutputInterface::Twist, 2.0, 0.05 + rng.unit() * 0.45),
        _ => settings(OutputInterface::Pose, 2.0, PERIOD_S),
    }
}

#[test]
fn no_command_the_filter_passes_takes_the_arm_out_of_the_box_or_past_a_limit_within_its_horizon() {
    let cases: u64 =
        std::env::var("MCR_PROPERTY_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(20_000);
    let l = limits();
    let mut rng = Rng::new(0x005a_fe25);
    let home = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];
    let wild = |rng: &mut Rng| match rng.below(0, 60) {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => rng.around(0.0, 1e6),
        3 => 0.0,
        4..=9 => rng.around(0.0, 1.0),
        _ => rng.around(0.0, 0.03),
    };
    let (mut checked, mut refused, mut near_singular, mut at_faces) = (0u64, 0u64, 0u64, 0u64);
    let mut failures = Vec::new();
    for case in 0..cases {
        let spread = if rng.below(0, 2) == 0 { 0.4 } else { 1.5 };
        let mut q: [f64; 6] = std::array::from_fn(|i| rng.around(home[i], spread));
        match rng.below(0, 6) {
            0 => {
                // Within 0.05 rad of a straight elbow.
                q[2] = rng.around(0.0, 0.05);
                near_singular += 1;
            }
            1 => {
                // Within 0.05 rad of the wrist singularity.
                let straight =
                    if rng.below(0, 2) == 0 { 0.0 } else { PI.copysign(rng.around(0.0, 1.0)) };
                q[4] = rng.around(straight, 0.05).clamp(-3.1, 3.1);
                near_singular += 1;
            }
            2 => tool_down(&mut q),
            3 => {
                // The tool horizontal.
                q[3] = -q[1] - q[2] + if rng.below(0, 2) == 0 { 0.0 } else { -PI };
                q[4] = -FRAC_PI_2;
            }
            _ => {}
        }
        let pose = kinematics::forward(&q);
        // A face of the box at, just beyond or just inside the flange or the fingertips.
        let ws = if rng.below(0, 4) == 0 {
            Workspace { min_m: [-0.8, -0.8, 0.02], max_m: [0.8, 0.8, 0.8], tool_length_m: TOOL_M }
        } else {
            at_faces += 1;
            let point = if rng.below(0, 2) == 0 { pose.translation.vector } else { tip(&pose) };
            let axis = rng.below(0, 3);
            let lower = rng.below(0, 2) == 0;
            let offset = rng.around(0.0, 0.02) * if lower { -1.0 } else { 1.0 };
            box_with_face(axis, lower, point[axis] + offset)
        };
        let a = Action {
            delta_position_m: Vector3::new(wild(&mut rng), wild(&mut rng), wild(&mut rng)),
            delta_rotation_rad: Vector3::new(wild(&mut rng), wild(&mut rng), wild(&mut rng)),
            gripper: wild(&mut rng),
        };
        let out = random_output(&mut rng);
        let filter = SafetyFilter::new(l.clone(), ws.clone(), out.safety_horizon());
        let c = match filter.filter(&a, &q, PERIOD_S) {
            Ok(c) => c,
            Err(StopReason::NonFiniteAction) => {
                assert!(
                    a.to_vector().iter().any(|x| !x.is_finite()) || !a.gripper.is_finite(),
                    "case {case}: refused a finite action"
                );
                refused += 1;
                continue;
            }
            Err(StopReason::NonFiniteJoints) => panic!("case {case}: finite joints refused"),
        };
        checked += 1;
        assert!(
            c.linear_m_s.norm() <= l.max_linear_m_s * (1.0 + 1e-9),
            "case {case}: linear speed {}",
            c.linear_m_s.norm()
        );
        assert!(
            c.angular_rad_s.norm() <= l.max_angular_rad_s * (1.0 + 1e-9),
            "case {case}: angular speed {}",
            c.angular_rad_s.norm()
        );
        assert!(
            (0..6)
                .all(|i| c.joint_velocities_rad_s[i].abs()
                    <= l.joint_speed_max_rad_s[i] * (1.0 + 1e-9)),
            "case {case}: joint speed {:?}",
            c.joint_velocities_rad_s
        );
        if let Some(why) = violations(&out, &ws, &l, &q, &c) {
            failures.push(format!(
                "case {case}, {:?} (H {:.0} ms), q {q:?}, action {a:?}: {why}",
                out.interface,
                out.deadman_horizon().as_secs_f64() * 1e3
            ));
        }
    }
    println!("{cases} cases: {checked} commands checked over their horizons ({near_singular} near a singularity, {at_faces} at a face), {refused} refused");
    assert!(
        failures.is_empty(),
        "{} of {checked} commands leave the box or pass a limit; the first:\n{}",
        failures.len(),
        failures[..failures.len().min(5)].join("\n")
    );
    assert!(
        checked > cases / 2 && refused > 0 && near_singular > cases / 5 && at_faces > cases / 2,
        "the generator misses the interesting cases"
    );
}

/// Cases a safety review reproduced, each driven in closed loop for its stated time: every period the
/// filter sees where the arm is, the robot carries out one period of the command, and every
/// command is also checked over its whole horizon.
///
/// Run through the filter as it was before (ab0f00d, one period of travel for twist and joint
/// velocity, the box checked on the requested twist, the linear part alone rescaled): the
/// horizontal tool's swing put the fingertips under the table on all four interfaces at the
/// first step; the elbow near straight crossed it under joint_trajectory (step 14) and put the
/// fingertips under the floor under joint_velocity (step 1); the outward push left the shipped
/// box under joint_velocity and twist (1.4 mm within the first command's horizon).
/// `must_move`: the command has a part that stays in the box (sliding along a face), which the
/// filter must let through rather than stand still.
fn closed_loop(
    name: &str,
    q0: [f64; 6],
    ws: &Workspace,
    a: &Action,
    seconds: f64,
    must_move: bool,
) -> Vec<String> {
    // The shipped joint limits (±2π, the elbow ±π): the cases sit where the random ones' tighter
    // limits would stop them.
    let l: Limits = mcr::config::read_toml(&super::common::repo().join("calib/ur5e_limits.toml"))
        .expect("calib/ur5e_limits.toml");
    let mut failures = Vec::new();
    for out in [
        settings(OutputInterface::JointTrajectory, 2.0, PERIOD_S),
        settings(OutputInterface::JointVelocity, 2.0, 1.0),
        settings(OutputInterface::Twist, 2.0, 0.25),
        settings(OutputInterface::Pose, 2.0, PERIOD_S),
    ] {
        let filter = SafetyFilter::new(l.clone(), ws.clone(), out.safety_horizon());
        let mut q = q0;
        let failed = failures.len();
        for step in 0..(seconds / PERIOD_S).round() as usize {
            let c = filter.filter(a, &q, PERIOD_S).expect("finite");
            if let Some(why) = violations(&out, ws, &l, &q, &c) {
                failures.push(format!("{name}, {:?}, step {step}: {why}", out.interface));
                break;
            }
            // One period of the robot's motion: where the next step starts.
            let one = settings(out.interface, out.trajectory_horizon_periods, PERIOD_S);
            let motion = realised(&one, &q, &c);
            let end = match out.interface {
                OutputInterface::JointTrajectory => motion[100].0,
                _ => motion[motion.len() - 1].0,
            };
            if end[2].signum() != q0[2].signum() {
                failures.push(format!(
                    "{name}, {:?}, step {step}: the elbow crossed straight ({} → {})",
                    out.interface, q0[2], end[2]
                ));
                break;
            }
            q = end;
        }
        // Not a case that proves nothing by standing still.
        let moved = (kinematics::forward(&q).translation.vector
            - kinematics::forward(&q0).translation.vector)
            .norm();
        if must_move && failures.len() == failed && moved < 0.01 {
            failures.push(format!(
                "{name}, {:?}: the flange moved only {:.1} mm in {seconds} s",
                out.interface,
                moved * 1e3
            ));
        }
    }
    failures
}

#[test]
fn the_fixed_cases_of_issue_25_stay_in_the_box() {
    // Item 3: the tool horizontal, the table 0.5 mm under the fingertips, a sideways push at the
    // speed limit with a 1 rad/s swing of the tip towards the table, for 15 periods.
    let q = [PI, -FRAC_PI_2, FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0];
    let pose = kinematics::forward(&q);
    let r = pose.rotation * Vector3::new(0.0, 0.0, TOOL_M);
    let tip_z = tip(&pose).z;
    let ws = Workspace {
        min_m: [-0.8, -0.8, tip_z - 0.0005],
        max_m: [0.8, 0.8, 1.0],
        tool_length_m: TOOL_M,
    };
    let swing = Vector3::z().cross(&r).normalize();
    let sideways = Action {
        delta_position_m: Vector3::new(0.0, 0.025, 0.0),
        delta_rotation_rad: swing * 0.1,
        gripper: 0.0,
    };
    let mut failures =
        closed_loop("tool horizontal, swing to the table", q, &ws, &sideways, 1.5, true);

    // Item 4: the elbow at 0.02 rad from straight, a steady push along the floor face for 3 s.
    let mut q = [0.0, -0.3, 0.02, 0.0, -FRAC_PI_2, 0.0];
    tool_down(&mut q);
    let floor = tip(&kinematics::forward(&q)).z;
    let ws =
        Workspace { min_m: [-0.9, -0.9, floor], max_m: [0.9, 0.9, 1.0], tool_length_m: TOOL_M };
    let along = Action {
        delta_position_m: Vector3::new(0.0, 0.02, -0.005),
        delta_rotation_rad: Vector3::zeros(),
        gripper: 0.0,
    };
    failures.extend(closed_loop(
        "elbow near straight, along the floor",
        q,
        &ws,
        &along,
        3.0,
        false,
    ));

    // Item 4, the shipped box: the flange 2 cm inside its x face with the fingertips 1 cm above
    // its floor, pushed outward and down for 3 s (towards the straight elbow).
    let mut q = [0.0, -0.725, 1.115, 0.0, -FRAC_PI_2, 0.0];
    tool_down(&mut q);
    let shipped =
        Workspace { min_m: [-0.8, -0.8, 0.02], max_m: [0.8, 0.8, 0.8], tool_length_m: TOOL_M };
    let outward = Action {
        delta_position_m: Vector3::new(-0.025, 0.0, -0.01),
        delta_rotation_rad: Vector3::zeros(),
        gripper: 0.0,
    };
    failures.extend(closed_loop(
        "outward at the shipped box's face",
        q,
        &shipped,
        &outward,
        3.0,
        true,
    ));
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
