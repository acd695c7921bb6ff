//! The way back to the start pose between episodes on a real cell (`mcr teleop`, `mcr eval
//! --robot`): a straight line in joint space to `calib/home.toml`'s pose at that file's own speed
//! limit, the gripper open, and a watch for arrival and for a stall (time passed in). The actor
//! that drives it is `control::Homeward`.
//!
//! Each step's joint motion is handed on as the flange motion it makes (`J(q)·Δq`), so it goes
//! through the safety filter and the output interface like every other command: the workspace
//! box, the joint limits, the streams' watchdog and the emergency stop hold it as they hold the
//! keyboard or a policy, and a silent mcr stops the arm as it always does. The filter's
//! differential IK turns it back into the same joint motion (the arm has six joints: `J` is
//! square; its damping only slows the approach where `J` is badly conditioned).

use std::time::{Duration, Instant};

use nalgebra::Vector6;

use super::kinematics;
use crate::spaces::{Action, JOINT_NAMES};

/// Of the way still to go, the share one step covers near home (where the speed limit does not
/// bind): a command takes a period to show in the joint states, so a whole step would overshoot.
const APPROACH: f64 = 0.5;
/// Moving time without getting closer (by at least [`PROGRESS_RAD`]) that makes a stall.
const STALL_AFTER: Duration = Duration::from_secs(3);
const PROGRESS_RAD: f64 = 1e-3;

/// Where home is and how the arm goes there.
#[derive(Debug, Clone, PartialEq)]
pub struct HomeMotion {
    pub target_rad: [f64; 6],
    pub speed_rad_s: f64,
    pub tolerance_rad: f64,
}

impl HomeMotion {
    /// The joint farthest from home at `q`, and how far; a joint that is not a number is
    /// infinitely far, so it is never taken for home.
    pub fn farthest(&self, q: &[f64; 6]) -> (usize, f64) {
        let distance = |i: usize| match (self.target_rad[i] - q[i]).abs() {
            d if d.is_nan() => f64::INFINITY,
            d => d,
        };
        (0..6).map(|i| (i, distance(i))).fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a })
    }

    pub fn arrived(&self, q: &[f64; 6]) -> bool {
        self.farthest(q).1 <= self.tolerance_rad
    }

    /// The step of a period `period_s` from `q` towards home, as the flange motion it makes: every
    /// joint on the straight line, none faster than the speed limit, the gripper open. Zero
    /// motion once home.
    pub fn action(&self, q: &[f64; 6], period_s: f64) -> Action {
        if self.arrived(q) {
            return Action::hold(0.0);
        }
        let error = Vector6::from_fn(|i, _| self.target_rad[i] - q[i]);
        let farthest = error.amax();
        let dq = error * APPROACH.min(self.speed_rad_s * period_s / farthest);
        let motion = kinematics::jacobian(q) * dq;
        Action {
            delta_position_m: motion.fixed_rows::<3>(0).into(),
            delta_rotation_rad: motion.fixed_rows::<3>(3).into(),
            gripper: 0.0,
        }
    }
}

/// Why the arm did not get home.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HomingError {
    #[error(
        "the arm stopped short of home: {joint} is {remaining_rad:.3} rad from calib/home.toml's pose and came no closer in {} s of motion \
         (the safety filter's workspace box or a joint limit on the joint-space path, or a singularity); \
         move the arm nearer home (teach pendant or the keys), then start again",
        STALL_AFTER.as_secs()
    )]
    Stalled { joint: &'static str, remaining_rad: f64 },
}

/// Where a return home stands after a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress {
    Arrived { after: Duration },
    OnTheWay { joint: &'static str, remaining_rad: f64 },
}

impl std::fmt::Display for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Progress::Arrived { after } => write!(f, "at home after {:.1} s", after.as_secs_f64()),
            Progress::OnTheWay { remaining_rad, .. } if remaining_rad.is_nan() => {
                write!(f, "returning to home: waiting for a joint state")
            }
            Progress::OnTheWay { joint, remaining_rad } => {
                write!(f, "returning to home: {joint} is {remaining_rad:.3} rad away")
            }
        }
    }
}

/// A return home under way: how close it has come, and for how long of moving it has not come
/// closer. Held steps (an emergency stop, stale streams) do not count towards a stall.
#[derive(Debug, Clone)]
pub struct Homing {
    motion: HomeMotion,
    started: Instant,
    last: Instant,
    closest_rad: f64,
    without_progress: Duration,
}

impl Homing {
    pub fn start(motion: &HomeMotion, now: Instant) -> Homing {
        Homing {
            motion: motion.clone(),
            started: now,
            last: now,
            closest_rad: f64::INFINITY,
            without_progress: Duration::ZERO,
        }
    }

    /// After the step at `now`, with the arm's joints then (`None` before the first joint state)
    /// and whether the step moved (no hold).
    pub fn watch(
        &mut self,
        now: Instant,
        q: Option<&[f64; 6]>,
        moved: bool,
    ) -> Result<Progress, HomingError> {
        let since = now.saturating_duration_since(self.last);
        self.last = now;
        let Some(q) = q else {
            return Ok(Progress::OnTheWay { joint: JOINT_NAMES[0], remaining_rad: f64::NAN });
        };
        let (i, remaining_rad) = self.motion.farthest(q);
        if self.motion.arrived(q) {
            return Ok(Progress::Arrived { after: now.saturating_duration_since(self.started) });
        }
        if remaining_rad < self.closest_rad - PROGRESS_RAD {
            self.closest_rad = remaining_rad;
            self.without_progress = Duration::ZERO;
        } else if moved {
            self.without_progress += since;
        }
        if self.without_progress > STALL_AFTER {
            return Err(HomingError::Stalled { joint: JOINT_NAMES[i], remaining_rad });
        }
        Ok(Progress::OnTheWay { joint: JOINT_NAMES[i], remaining_rad })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::safety::{test_limits, Horizon, SafetyFilter, Workspace};

    fn motion() -> HomeMotion {
        use std::f64::consts::{FRAC_PI_2, PI};
        HomeMotion {
            target_rad: [PI, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0],
            speed_rad_s: 0.2,
            tolerance_rad: 0.005,
        }
    }

    /// Steps the filtered command in joint space, as a perfect arm would, from `q`.
    fn drive(q: &mut [f64; 6], filter: &SafetyFilter, period_s: f64, steps: usize) -> (usize, f64) {
        let m = motion();
        let mut fastest: f64 = 0.0;
        for n in 0..steps {
            if m.arrived(q) {
                return (n, fastest);
            }
            let cmd = filter.filter(&m.action(q, period_s), q, period_s).expect("filtered");
            for (i, qi) in q.iter_mut().enumerate() {
                fastest = fastest.max(cmd.joint_velocities_rad_s[i].abs());
                *qi += cmd.joint_velocities_rad_s[i] * period_s;
            }
            assert_eq!(cmd.gripper, Some(0.0), "the gripper opens on the way home");
        }
        (steps, fastest)
    }

    #[test]
    fn through_the_safety_filter_the_arm_goes_home_in_a_straight_joint_line_at_the_speed_limit() {
        let filter = SafetyFilter::new(
            test_limits(),
            Workspace { min_m: [-2.0; 3], max_m: [2.0; 3], tool_length_m: 0.0 },
            Horizon::ONE_PERIOD,
        );
        let home = motion().target_rad;
        let start =
            [home[0] - 0.4, home[1] + 0.2, home[2] - 0.3, home[3] + 0.1, home[4], home[5] + 0.25];
        let mut q = start;
        let period = 0.1;
        // Midway the arm is on the straight line between start and home.
        drive(&mut q, &filter, period, 5);
        let done: Vec<f64> = (0..6)
            .map(|i| (q[i] - start[i]) / (home[i] - start[i]))
            .filter(|f| f.is_finite())
            .collect();
        let spread = done.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - done.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(spread < 0.02, "joints are at different shares of their way home, {done:?}: not a straight line in joint space");
        let (steps, fastest) = drive(&mut q, &filter, period, 200);
        assert!(motion().arrived(&q), "not home after 200 steps: {q:?}");
        assert!(
            fastest <= 0.2 + 1e-3,
            "a joint moved at {fastest} rad/s, above the homing speed 0.2"
        );
        // 0.4 rad at 0.2 rad/s is 2 s at least, and the approach adds a few periods.
        let seconds = (steps + 5) as f64 * period;
        assert!((2.0..4.0).contains(&seconds), "home in {seconds} s; expected a little over 2");
    }

    #[test]
    fn at_home_the_motion_is_zero_and_a_blocked_arm_is_a_stall_but_a_held_one_is_not() {
        let m = motion();
        let a = m.action(&m.target_rad, 0.1);
        assert_eq!((a.delta_position_m.norm(), a.delta_rotation_rad.norm()), (0.0, 0.0));
        let t0 = Instant::now();
        let away = [
            m.target_rad[0] - 0.3,
            m.target_rad[1],
            m.target_rad[2],
            m.target_rad[3],
            m.target_rad[4],
            m.target_rad[5],
        ];
        let mut h = Homing::start(&m, t0);
        // Held (an emergency stop) for a minute: waiting, not stalled.
        for s in 1..=600 {
            let p = h
                .watch(t0 + Duration::from_millis(100 * s), Some(&away), false)
                .expect("a held arm is not stalled");
            assert!(matches!(p, Progress::OnTheWay { joint: "shoulder_pan_joint", .. }), "{p:?}");
        }
        // Moving but not getting closer: a stall after 3 s, naming the joint.
        let e = (601..=700)
            .find_map(|s| h.watch(t0 + Duration::from_millis(100 * s), Some(&away), true).err())
            .expect("a stall");
        assert!(e.to_string().contains("shoulder_pan_joint is 0.300 rad"), "{e}");
        let mut h = Homing::start(&m, t0);
        assert_eq!(
            h.watch(t0 + Duration::from_secs(2), Some(&m.target_rad), true),
            Ok(Progress::Arrived { after: Duration::from_secs(2) })
        );
        // A joint that is not a number is not home, and its step is one the filter refuses.
        let mut nan = m.target_rad;
        nan[4] = f64::NAN;
        assert!(!m.arrived(&nan) && m.farthest(&nan) == (4, f64::INFINITY));
        assert!(m.action(&nan, 0.1).to_vector().iter().any(|x| !x.is_finite()));
    }
}
