//! `rearrange`: a pot with a bail handle on the table and a stove with a marked spot; success when
//! the pot rests upright on the spot (within 2.5 cm) for 0.5 s with the gripper open.

use mujoco_rs::prelude::*;
use nalgebra::Vector3;

use super::{ExpertView, Failure, FreeBody, Reach, Scenario, SplitMix, GRIP_WAIT_S};
use crate::sim::{Data, SimError};
use crate::spaces::Action;

const POT_RADIUS_M: f64 = 0.06;
const POT_HALF_HEIGHT_M: f64 = 0.035;
/// The handle's bar, across the top of the pot: half length, half width, half thickness.
const BAR_HALF_M: [f64; 3] = [0.05, 0.015, 0.008];
/// Height of the bar's centre above the pot's centre.
const BAR_HEIGHT_M: f64 = 0.093;
const STOVE_HALF_M: [f64; 3] = [0.12, 0.12, 0.01];
const SPOT_RADIUS_M: f64 = 0.07;
/// How far off the spot's centre the pot may stand.
pub const SPOT_TOLERANCE_M: f64 = 0.025;
/// Gripper opening (0 open … 1 closed) below which the pot counts as let go.
const RELEASED: f64 = 0.3;
/// Gripper opening above which it counts as closed (on the bar, the fingers stop near 0.6).
const CLOSED: f64 = 0.45;
/// How near the bar (its axis, end to end) the grasp point must come to count as on it.
const REACHED_M: f64 = 0.025;
/// How far the pot (or the hand, after closing) must rise to count as lifted.
const LIFTED_M: f64 = 0.02;

#[derive(Debug, Clone, Copy, PartialEq, Default)]
enum Phase {
    #[default]
    Reach,
    Lift,
    Carry,
    Lower,
    Release(u32),
    Retreat,
}

/// What an episode has done so far, for sorting a failure by the phase it went wrong in.
#[derive(Debug, Default, Clone, Copy)]
struct Progress {
    start_z: f64,
    reached: bool,
    closed_on_bar: bool,
    closed_off_bar: bool,
    /// The grasp point's height when it first closed on the bar, and its highest since.
    closed_at_z: f64,
    highest_after_close_z: f64,
    lifted: bool,
    /// The pot came to rest off the stove, let go, after it had been lifted.
    dropped: bool,
    /// Whether the gripper was closed at the last physics step.
    closed: bool,
}

#[derive(Default)]
pub struct Rearrange {
    pot: FreeBody,
    stove: FreeBody,
    phase: Phase,
    reach: Reach,
    retreat_to: Vector3<f64>,
    progress: Progress,
    /// The grasp point at the last physics step.
    tcp: Vector3<f64>,
}

impl Rearrange {
    fn stove_top(&self, data: &Data) -> f64 {
        self.stove.position(data).z + STOVE_HALF_M[2]
    }

    fn bar(&self, data: &Data) -> Vector3<f64> {
        self.pot.position(data) + self.pot.rotation(data) * Vector3::new(0.0, 0.0, BAR_HEIGHT_M)
    }

    /// How far `p` is from the bar's axis, a segment of its length: a grasp anywhere along the
    /// bar is on it.
    fn distance_to_bar(&self, data: &Data, p: Vector3<f64>) -> f64 {
        let local = self.pot.rotation(data).inverse() * (p - self.bar(data));
        let along = local.x.clamp(-BAR_HALF_M[0], BAR_HALF_M[0]);
        (local - Vector3::new(along, 0.0, 0.0)).norm()
    }

    /// Whether the pot stands still with its bottom on a surface at `top` (upright).
    fn resting_on(&self, data: &Data, top: f64) -> bool {
        (self.pot.position(data).z - POT_HALF_HEIGHT_M - top).abs() < 0.005
            && self.pot.speed(data) < 0.02
    }

    /// Whether the pot's centre is over the stove's top (in the stove's own frame).
    fn over_stove(&self, data: &Data) -> bool {
        let local = self.stove.rotation(data).inverse()
            * (self.pot.position(data) - self.stove.position(data));
        local.x.abs() < STOVE_HALF_M[0] && local.y.abs() < STOVE_HALF_M[1]
    }

    fn off_spot(&self, data: &Data) -> f64 {
        let (pot, spot) = (self.pot.position(data), self.stove.position(data));
        Vector3::new(pot.x - spot.x, pot.y - spot.y, 0.0).norm()
    }
}

impl Scenario for Rearrange {
    fn mjcf(&self) -> String {
        let (r, h) = (POT_RADIUS_M, POT_HALF_HEIGHT_M);
        let [bx, by, bz] = BAR_HALF_M;
        let post_half = (BAR_HEIGHT_M - h) / 2.0;
        let post_z = h + post_half;
        let [sx, sy, sz] = STOVE_HALF_M;
        format!(
            r#"<body name="pot" pos="0.47 0 {h}"><freejoint name="pot_free"/>
  <geom name="pot" group="2" type="cylinder" size="{r} {h}" mass="0.2" rgba="0.55 0.57 0.6 1"/>
  <geom name="pot_post_a" group="2" type="box" pos="{bx} 0 {post_z}" size="0.005 0.008 {post_half}" mass="0.01" rgba="0.2 0.2 0.2 1"/>
  <geom name="pot_post_b" group="2" type="box" pos="-{bx} 0 {post_z}" size="0.005 0.008 {post_half}" mass="0.01" rgba="0.2 0.2 0.2 1"/>
  <geom name="pot_handle" group="2" type="box" pos="0 0 {BAR_HEIGHT_M}" size="{bx} {by} {bz}" mass="0.03" friction="1.5 0.01 0.001" rgba="0.2 0.2 0.2 1"/></body>
<body name="stove" pos="0.47 0.3 {sz}"><freejoint name="stove_free"/>
  <geom name="stove" type="box" size="{sx} {sy} {sz}" mass="3" rgba="0.95 0.95 0.95 1"/>
  <geom name="stove_spot" class="visual" type="cylinder" pos="0 0 {sz}" size="{SPOT_RADIUS_M} 0.0006" rgba="0.85 0.15 0.1 1"/></body>
"#
        )
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), SimError> {
        self.pot = FreeBody::bind(model, "pot")?;
        self.stove = FreeBody::bind(model, "stove")?;
        Ok(())
    }

    /// The pot in front of the robot, its handle turned by up to ±0.6 rad; the stove to its left.
    fn place(&mut self, data: &mut Data, rng: &mut SplitMix) {
        let pot =
            Vector3::new(rng.around(0.47, 0.05), rng.around(0.0, 0.04), POT_HALF_HEIGHT_M + 0.001);
        let pot_yaw = rng.around(0.0, 0.6);
        let stove =
            Vector3::new(rng.around(0.47, 0.04), rng.around(0.3, 0.03), STOVE_HALF_M[2] + 0.0005);
        let stove_yaw = rng.around(0.0, 0.2);
        self.pot.set(data, pot, pot_yaw);
        self.stove.set(data, stove, stove_yaw);
        self.phase = Phase::Reach;
        self.reach = Reach::default();
        self.progress = Progress { start_z: pot.z, ..Progress::default() };
    }

    fn satisfied(&self, data: &Data, gripper: f64) -> bool {
        let upright = (self.pot.rotation(data) * Vector3::z()).z > 0.98;
        self.off_spot(data) < SPOT_TOLERANCE_M
            && self.resting_on(data, self.stove_top(data))
            && upright
            && gripper < RELEASED
    }

    fn watch(&mut self, data: &Data, tcp: Vector3<f64>, gripper: f64) {
        self.tcp = tcp;
        let near = self.distance_to_bar(data, tcp) < REACHED_M;
        let closed = gripper > CLOSED;
        // A pot at rest off the stove with the hand away from its handle: it was let go or fell
        // (standing or tipped over), not carried.
        let loose = self.pot.speed(data) < 0.02
            && !self.over_stove(data)
            && self.distance_to_bar(data, tcp) > 2.0 * REACHED_M;
        let lifted = self.pot.position(data).z - self.progress.start_z > LIFTED_M;
        let p = &mut self.progress;
        p.reached |= near;
        // Where the fingers closed, not where closed fingers arrived.
        if closed && !p.closed {
            if near && !p.closed_on_bar {
                p.closed_on_bar = true;
                p.closed_at_z = tcp.z;
                p.highest_after_close_z = tcp.z;
            } else if !near {
                p.closed_off_bar = true;
            }
        }
        p.closed = closed;
        if p.closed_on_bar {
            p.highest_after_close_z = p.highest_after_close_z.max(tcp.z);
        }
        p.dropped |= p.lifted && loose;
        p.lifted |= lifted;
    }

    fn failure(&self, data: &Data, gripper: f64) -> Option<Failure> {
        let p = &self.progress;
        let pot = self.pot.position(data);
        let still = self.pot.speed(data) < 0.02;
        let upright = (self.pot.rotation(data) * Vector3::z()).z > 0.98;
        let over_stove = self.over_stove(data);
        // Set down on the stove: its bottom within a centimetre of the top, or tipped there.
        let set_down = over_stove
            && (pot.z - POT_HALF_HEIGHT_M - self.stove_top(data) < 0.01 || (still && !upright));
        let let_go = still && !over_stove && self.distance_to_bar(data, self.tcp) > 2.0 * REACHED_M;
        Some(if !p.reached {
            Failure::NeverReachesTheHandle
        } else if !p.closed_on_bar && p.closed_off_bar {
            Failure::ClosesOffTheBar
        } else if !p.closed_on_bar {
            Failure::NeverCloses
        } else if !p.lifted && p.highest_after_close_z - p.closed_at_z > LIFTED_M {
            Failure::SlipsWhileLifting
        } else if !p.lifted {
            Failure::NeverLifts
        } else if pot.z < -0.05 {
            Failure::KnockedOffTheTable
        } else if set_down
            && self.off_spot(data) < SPOT_TOLERANCE_M
            && upright
            && gripper >= RELEASED
        {
            Failure::DoesNotLetGo
        } else if set_down {
            Failure::MissesTheSpot
        } else if p.dropped || let_go {
            Failure::DropsInCarry
        } else {
            Failure::TimesOut
        })
    }

    fn hold_s(&self) -> f64 {
        0.5
    }

    fn expert(&mut self, data: &Data, view: &ExpertView) -> Action {
        let pot = self.pot.position(data);
        let bar = self.bar(data);
        let spot = self.stove.position(data);
        // The pot's bottom at `clearance` above the stove, wherever the hand holds it.
        let at_height = |clearance: f64| {
            Vector3::new(0.0, 0.0, self.stove_top(data) + clearance - (pot.z - POT_HALF_HEIGHT_M))
        };
        let act = |delta: Vector3<f64>, rot: Vector3<f64>, gripper: f64| Action {
            delta_position_m: delta,
            delta_rotation_rad: rot,
            gripper,
        };
        match self.phase {
            // Fingers across the bar (its local y).
            Phase::Reach => {
                match self.reach.act(view, bar, self.pot.yaw(data) + std::f64::consts::FRAC_PI_2) {
                    Some(a) => a,
                    None => {
                        self.phase = Phase::Lift;
                        act(Vector3::zeros(), Vector3::zeros(), 1.0)
                    }
                }
            }
            Phase::Lift => {
                let up = at_height(0.04);
                if up.z < 0.005 {
                    self.phase = Phase::Carry;
                }
                act(view.toward(view.tcp + up.map(|z| z.max(0.0))), Vector3::zeros(), 1.0)
            }
            Phase::Carry => {
                let off = Vector3::new(spot.x - pot.x, spot.y - pot.y, 0.0) + at_height(0.04);
                if off.norm() < 0.004 {
                    self.phase = Phase::Lower;
                }
                act(view.toward(view.tcp + off), Vector3::zeros(), 1.0)
            }
            Phase::Lower => {
                let off = Vector3::new(spot.x - pot.x, spot.y - pot.y, 0.0) + at_height(0.002);
                if off.norm() < 0.003 {
                    self.phase = Phase::Release(0);
                }
                act(view.toward(view.tcp + off), Vector3::zeros(), 1.0)
            }
            Phase::Release(n) => {
                if n + 1 >= view.periods(GRIP_WAIT_S) {
                    self.phase = Phase::Retreat;
                    self.retreat_to = view.tcp + Vector3::new(0.0, 0.0, 0.12);
                } else {
                    self.phase = Phase::Release(n + 1);
                }
                act(Vector3::zeros(), Vector3::zeros(), 0.0)
            }
            Phase::Retreat => act(view.toward(self.retreat_to), Vector3::zeros(), 0.0),
        }
    }

    fn object_position(&self, data: &Data) -> Vector3<f64> {
        self.pot.position(data)
    }
}
