//! The operators of pre-training data (`mcr dataset`), beside the clean scripted expert: the
//! expert with injected noise and pushes it has to recover from (DART-style), and free "play"
//! that wanders over the table, visits the task's objects and opens and closes the gripper.
//!
//! Both act through the same 7-d actions and the same safety filter as every other operator;
//! what they record is what was executed, so an episode replays like a demo.

use nalgebra::{UnitQuaternion, Vector3};

use super::episode::Script;
use super::Cell;
use crate::rng::Rng;
use crate::spaces::Action;

/// The scripted expert with noise on every action and, now and then, a push of a few periods
/// in a random direction; the expert then corrects from wherever the arm ended up, which is the
/// recovery data a clean expert never shows.
pub struct NoisyExpert {
    pub period_s: f64,
    rng: Rng,
    push: Option<(Vector3<f64>, u32)>,
}

/// Noise on each period's motion (the expert moves up to 15 mm a period at 10 Hz).
const NOISE_M: f64 = 0.004;
const NOISE_RAD: f64 = 0.03;
/// Chance per period that a push starts, how long it lasts and how far it moves per period.
const PUSH_CHANCE: f64 = 0.04;
const PUSH_PERIODS: (u32, u32) = (3, 7);
const PUSH_M: f64 = 0.01;

impl NoisyExpert {
    pub fn new(seed: u64, period_s: f64) -> NoisyExpert {
        NoisyExpert { period_s, rng: Rng::new(seed ^ 0xDA27_0000_0000_0001), push: None }
    }
}

fn random_direction(rng: &mut Rng) -> Vector3<f64> {
    let v = Vector3::new(rng.gaussian(), rng.gaussian(), rng.gaussian());
    v / v.norm().max(1e-9)
}

impl Script for NoisyExpert {
    fn next_action(&mut self, cell: &mut Cell) -> Result<Action, crate::control::ActorError> {
        // The expert runs every period, so its phase follows the scene even during a push.
        let mut a = cell.expert_action(self.period_s);
        if self.push.is_none() && self.rng.unit() < PUSH_CHANCE {
            let periods = PUSH_PERIODS.0
                + (self.rng.unit() * f64::from(PUSH_PERIODS.1 - PUSH_PERIODS.0)) as u32;
            self.push = Some((random_direction(&mut self.rng) * PUSH_M, periods));
        }
        if let Some((delta, left)) = self.push {
            a.delta_position_m = delta;
            a.delta_rotation_rad = Vector3::zeros();
            self.push = (left > 1).then_some((delta, left - 1));
        }
        let noise = |rng: &mut Rng, s: f64| {
            Vector3::new(rng.gaussian(), rng.gaussian(), rng.gaussian()) * s
        };
        a.delta_position_m += noise(&mut self.rng, NOISE_M);
        a.delta_rotation_rad += noise(&mut self.rng, NOISE_RAD);
        Ok(a)
    }
}

/// Free play: the fingertips go to one waypoint after another (above the table, often at or
/// just above the task's object), turning the tool about the vertical, and the gripper opens or
/// closes at some of them.
pub struct Play {
    pub period_s: f64,
    rng: Rng,
    waypoint: Option<Waypoint>,
    gripper: f64,
    /// The tool's heading at the start: play turns it up to [`PLAY_TURN_RAD`] either way.
    home_yaw: Option<f64>,
}

struct Waypoint {
    tcp: Vector3<f64>,
    yaw: f64,
    speed_m_s: f64,
    periods_left: u32,
}

const PLAY_TURN_RAD: f64 = 1.2;
const PLAY_TURN_RAD_S: f64 = 0.6;

/// Where play goes: fingertip positions over the tasks' start regions, table level upwards.
const PLAY_X_M: (f64, f64) = (0.33, 0.64);
const PLAY_Y_M: (f64, f64) = (-0.12, 0.42);
const PLAY_Z_M: (f64, f64) = (0.035, 0.30);
/// Share of waypoints at the task's object rather than anywhere.
const OBJECT_VISITS: f64 = 0.4;
const GRIPPER_TOGGLE: f64 = 0.35;

impl Play {
    pub fn new(seed: u64, period_s: f64) -> Play {
        Play {
            period_s,
            rng: Rng::new(seed ^ 0x91A7_0000_0000_0002),
            waypoint: None,
            gripper: 0.0,
            home_yaw: None,
        }
    }

    fn next_waypoint(&mut self, cell: &Cell, home_yaw: f64) -> Waypoint {
        let r = &mut self.rng;
        let mid = |(lo, hi): (f64, f64)| ((lo + hi) / 2.0, (hi - lo) / 2.0);
        let tcp = if r.unit() < OBJECT_VISITS {
            let o = cell.task_object_position();
            Vector3::new(
                o.x + r.around(0.0, 0.03),
                o.y + r.around(0.0, 0.03),
                (o.z + r.around(0.04, 0.04)).max(PLAY_Z_M.0),
            )
        } else {
            let ((x, hx), (y, hy), (z, hz)) = (mid(PLAY_X_M), mid(PLAY_Y_M), mid(PLAY_Z_M));
            Vector3::new(r.around(x, hx), r.around(y, hy), r.around(z, hz))
        };
        Waypoint {
            tcp,
            yaw: r.around(home_yaw, PLAY_TURN_RAD),
            speed_m_s: r.around(0.1, 0.05),
            periods_left: 40,
        }
    }
}

impl Script for Play {
    fn next_action(&mut self, cell: &mut Cell) -> Result<Action, crate::control::ActorError> {
        let tool = cell.tool0_pose().rotation;
        let heading = tool * Vector3::x();
        let yaw = heading.y.atan2(heading.x);
        let home_yaw = *self.home_yaw.get_or_insert(yaw);
        let reached = self
            .waypoint
            .as_ref()
            .is_none_or(|w| (w.tcp - cell.tcp_position()).norm() < 0.01 || w.periods_left == 0);
        if reached {
            if self.waypoint.is_some() && self.rng.unit() < GRIPPER_TOGGLE {
                self.gripper = 1.0 - self.gripper;
            }
            self.waypoint = Some(self.next_waypoint(cell, home_yaw));
        }
        let w = self.waypoint.as_mut().ok_or(crate::control::ActorError::NoInput("no waypoint"))?;
        w.periods_left = w.periods_left.saturating_sub(1);
        let d = w.tcp - cell.tcp_position();
        let max = w.speed_m_s * self.period_s;
        let delta = if d.norm() > max { d * (max / d.norm()) } else { d };
        // Keep the tool pointing down: only the vertical turn is free.
        let down = tool * Vector3::z();
        let tilt = UnitQuaternion::rotation_between(&down, &-Vector3::z())
            .map_or(Vector3::zeros(), |q| q.scaled_axis())
            * 0.5;
        let turn = (w.yaw - yaw).rem_euclid(std::f64::consts::TAU);
        let turn = if turn > std::f64::consts::PI { turn - std::f64::consts::TAU } else { turn };
        let max_turn = PLAY_TURN_RAD_S * self.period_s;
        let rot = Vector3::new(0.0, 0.0, turn.clamp(-max_turn, max_turn)) + tilt;
        Ok(Action { delta_position_m: delta, delta_rotation_rad: rot, gripper: self.gripper })
    }
}
