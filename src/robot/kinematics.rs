//! UR5e kinematics from its DH table: forward kinematics to `tool0`, the geometric Jacobian,
//! and damped-least-squares differential IK for end-effector velocity commands.
//!
//! Pure math on nalgebra types; knows nothing of messages or time.

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// Universal Robots' published DH parameters for the UR5e (metres, radians).
pub const UR5E_A: [f64; 6] = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0];
pub const UR5E_D: [f64; 6] = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996];
pub const UR5E_ALPHA: [f64; 6] = [
    std::f64::consts::FRAC_PI_2,
    0.0,
    0.0,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

/// One standard-DH link transform: Rz(θ) · Tz(d) · Tx(a) · Rx(α).
fn dh(theta: f64, d: f64, a: f64, alpha: f64) -> Isometry3<f64> {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = alpha.sin_cos();
    let r = Matrix3::new(ct, -st * ca, st * sa, st, ct * ca, -ct * sa, 0.0, sa, ca);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Isometry3::from_parts(Translation3::new(a * ct, a * st, d), rot)
}

/// Frames of joints 1..6 and the flange: `base_from_frame[i]` for i in 0..=6 (0 is the base).
pub fn joint_frames(q: &[f64; 6]) -> [Isometry3<f64>; 7] {
    let mut out = [Isometry3::identity(); 7];
    for i in 0..6 {
        out[i + 1] = out[i] * dh(q[i], UR5E_D[i], UR5E_A[i], UR5E_ALPHA[i]);
    }
    out
}

/// What the policy is told about the arm: the joints, the flange pose they give, the gripper.
pub fn proprio(q: &[f64; 6], gripper: f64) -> crate::spaces::Proprio {
    let pose = forward(q);
    crate::spaces::Proprio {
        joint_positions_rad: *q,
        ee_position_m: pose.translation.vector,
        base_from_ee: pose.rotation.to_rotation_matrix(),
        gripper,
    }
}

/// Pose of `tool0` in `base`.
pub fn forward(q: &[f64; 6]) -> Isometry3<f64> {
    joint_frames(q)[6]
}

/// Geometric Jacobian of `tool0` in the base frame: rows are (linear; angular) velocity.
pub fn jacobian(q: &[f64; 6]) -> Matrix6<f64> {
    let f = joint_frames(q);
    let p_end = f[6].translation.vector;
    let mut j = Matrix6::zeros();
    for (i, frame) in f.iter().take(6).enumerate() {
        let z: Vector3<f64> = frame.rotation * Vector3::z();
        let p = frame.translation.vector;
        let lin = z.cross(&(p_end - p));
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
    }
    j
}

/// The shoulder singularity's factor of det J (metres): the wrist's signed distance from the
/// shoulder pan axis in the arm's plane. det J = sin q3 · sin q5 · a2 · a3 · this, so the elbow
/// (q3), the wrist (q5) and this are the UR5e's three singularities.
pub fn shoulder_singularity_distance(q: &[f64; 6]) -> f64 {
    UR5E_A[1] * q[1].cos()
        + UR5E_A[2] * (q[1] + q[2]).cos()
        + UR5E_D[4] * (q[1] + q[2] + q[3]).sin()
}

/// Joint velocities that best produce the end-effector `twist` (linear; angular, base frame),
/// by damped least squares: `Jᵀ (J Jᵀ + λ² I)⁻¹ v`. The damping keeps the answer bounded near
/// singularities, at the price of tracking error there.
pub fn dls_joint_velocities(q: &[f64; 6], twist: &Vector6<f64>, damping: f64) -> Vector6<f64> {
    let j = jacobian(q);
    let jjt = j * j.transpose() + Matrix6::identity() * damping * damping;
    match jjt.cholesky() {
        Some(c) => j.transpose() * c.solve(twist),
        // J Jᵀ + λ²I is positive definite for λ > 0; with λ = 0 at a singularity, stop.
        None => Vector6::zeros(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_pose_matches_the_dh_table() {
        // At q = 0 the arm lies along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5, and tool0
        // points along -y.
        let t = forward(&[0.0; 6]);
        let p = t.translation.vector;
        assert!(
            (p - Vector3::new(-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997)).norm() < 1e-12,
            "{p}"
        );
        let tool_z = t.rotation * Vector3::z();
        assert!((tool_z - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12, "{tool_z}");
    }

    #[test]
    fn known_pose_shoulder_lift_up() {
        // Shoulder lift -90° points the upper arm straight up: the elbow sits d1 + |a2| above
        // the base, the wrist d1 + |a2| + |a3| above it.
        let f = joint_frames(&[0.0, -std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0, 0.0]);
        assert!((f[2].translation.vector - Vector3::new(0.0, 0.0, 0.1625 + 0.425)).norm() < 1e-12);
        assert!(
            (f[3].translation.vector - Vector3::new(0.0, 0.0, 0.1625 + 0.425 + 0.3922)).norm()
                < 1e-12
        );
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.3, -1.2, 1.1, -1.4, -1.5, 0.4];
        let j = jacobian(&q);
        let h = 1e-6;
        let t0 = forward(&q);
        for i in 0..6 {
            let mut qh = q;
            qh[i] += h;
            let t1 = forward(&qh);
            let lin = (t1.translation.vector - t0.translation.vector) / h;
            let ang = (t1.rotation * t0.rotation.inverse()).scaled_axis() / h;
            assert!((lin - j.fixed_view::<3, 1>(0, i)).norm() < 1e-5, "linear column {i}");
            assert!((ang - j.fixed_view::<3, 1>(3, i)).norm() < 1e-5, "angular column {i}");
        }
    }

    #[test]
    fn the_jacobian_vanishes_exactly_at_the_elbow_wrist_and_shoulder_singularities() {
        let mut rng = crate::rng::Rng::new(7);
        for _ in 0..50 {
            let q: [f64; 6] = std::array::from_fn(|_| rng.around(0.0, 3.0));
            let factored =
                q[2].sin() * q[4].sin() * UR5E_A[1] * UR5E_A[2] * shoulder_singularity_distance(&q);
            let det = jacobian(&q).determinant();
            assert!((det - factored).abs() < 1e-12, "{q:?}: det {det} vs {factored}");
        }
    }

    #[test]
    fn dls_tracks_away_from_singularities_and_stays_bounded_at_them() {
        let q = [0.3, -1.2, 1.1, -1.4, -1.5, 0.4];
        let twist = Vector6::new(0.05, -0.02, 0.03, 0.0, 0.1, 0.0);
        let qd = dls_joint_velocities(&q, &twist, 1e-3);
        assert!((jacobian(&q) * qd - twist).norm() < 1e-4);

        // Wrist singularity: joint 5 at 0 aligns joints 4 and 6.
        let singular = [0.3, -1.2, 1.1, -1.4, 0.0, 0.4];
        let qd = dls_joint_velocities(&singular, &twist, 0.05);
        assert!(qd.iter().all(|v| v.is_finite()) && qd.norm() < 10.0, "{qd}");
        // Undamped, the same request explodes (that is what the damping is for).
        let j = jacobian(&singular);
        assert!(j.determinant().abs() < 1e-9);
    }
}
