//! `sweep`: a broom (a square handle standing on a brush head), a piece of trash on the table and
//! a dustpan; success when the trash has stayed inside the dustpan for 0.3 s.
//!
//! The dustpan's lip is flush with the table, as a real one's is: its floor is drawn, not
//! collided with, so the trash slides in over the table rather than climbing a step.

use mujoco_rs::prelude::*;
use nalgebra::{UnitQuaternion, Vector2, Vector3};

use super::{wrap, ExpertView, FreeBody, Reach, Scenario, SplitMix};
use crate::sim::{Data, SimError};
use crate::spaces::Action;

const HEAD_HALF_M: [f64; 3] = [0.06, 0.02, 0.015];
const HANDLE_HALF_M: [f64; 3] = [0.018, 0.018, 0.05];
/// Grasp point on the handle, above the head's centre.
const GRASP_HEIGHT_M: f64 = 0.07;
/// Half the side of the trash, a crumpled-paper-sized cube.
const TRASH_HALF_M: f64 = 0.0125;
/// The dustpan's floor (local x runs from the open mouth to the back wall).
const PAN_HALF_M: [f64; 2] = [0.07, 0.09];
const PAN_FLOOR_HALF_M: f64 = 0.002;
const PAN_WALL_HEIGHT_M: f64 = 0.03;
/// Head height above the table while it carries the broom, and while it sweeps.
const CARRY_CLEARANCE_M: f64 = 0.05;
const SWEEP_CLEARANCE_M: f64 = 0.007;

#[derive(Debug, Clone, Copy, PartialEq, Default)]
enum Phase {
    #[default]
    Reach,
    Raise,
    Line,
    Lower,
    Push,
}

#[derive(Default)]
pub struct Sweep {
    broom: FreeBody,
    trash: FreeBody,
    pan: FreeBody,
    phase: Phase,
    reach: Reach,
}

impl Sweep {
    /// The trash in the dustpan's frame.
    fn trash_in_pan(&self, data: &Data) -> Vector3<f64> {
        self.pan.rotation(data).inverse() * (self.trash.position(data) - self.pan.position(data))
    }

    /// Table-plane direction from the trash to the middle of the dustpan.
    fn sweep_direction(&self, data: &Data) -> Vector2<f64> {
        let d = self.pan.position(data) - self.trash.position(data);
        Vector2::new(d.x, d.y).normalize()
    }
}

impl Scenario for Sweep {
    fn mjcf(&self) -> String {
        let [hx, hy, hz] = HEAD_HALF_M;
        let [gx, gy, gz] = HANDLE_HALF_M;
        let [px, py] = PAN_HALF_M;
        let f = PAN_FLOOR_HALF_M;
        let wz = PAN_WALL_HEIGHT_M / 2.0;
        let t = TRASH_HALF_M;
        format!(
            r#"<body name="broom" pos="0.47 -0.08 {hz}"><freejoint name="broom_free"/>
  <geom name="broom_head" group="2" type="box" size="{hx} {hy} {hz}" mass="0.12" friction="0.4 0.005 0.0001" rgba="0.2 0.55 0.25 1"/>
  <geom name="broom_handle" group="2" type="box" pos="0 0 {handle_z}" size="{gx} {gy} {gz}" mass="0.06" friction="1.5 0.01 0.001" rgba="0.85 0.75 0.2 1"/></body>
<body name="trash" pos="0.47 0.15 {t}"><freejoint name="trash_free"/>
  <geom name="trash" group="2" type="box" size="{t} {t} {t}" mass="0.02" friction="0.5 0.005 0.0001" rgba="0.95 0.95 0.95 1"/></body>
<body name="pan" pos="0.47 0.38 {f}"><freejoint name="pan_free"/>
  <geom name="pan_floor" class="visual" type="box" size="{px} {py} {f}" rgba="0.8 0.2 0.2 1"/>
  <geom name="pan_back" type="box" pos="{px} 0 {wz}" size="0.003 {py} {wz}" mass="0.4" rgba="0.8 0.2 0.2 1"/>
  <geom name="pan_left" type="box" pos="0 {py} {wz}" size="{px} 0.003 {wz}" mass="0.3" rgba="0.8 0.2 0.2 1"/>
  <geom name="pan_right" type="box" pos="0 -{py} {wz}" size="{px} 0.003 {wz}" mass="0.3" rgba="0.8 0.2 0.2 1"/></body>
"#,
            handle_z = hz + gz
        )
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), SimError> {
        self.broom = FreeBody::bind(model, "broom")?;
        self.trash = FreeBody::bind(model, "trash")?;
        self.pan = FreeBody::bind(model, "pan")?;
        Ok(())
    }

    /// The broom near the robot's right (−y), turned by up to ±0.4 rad; the trash in the middle
    /// of the table; the dustpan at the left with its mouth toward the trash, give or take.
    fn place(&mut self, data: &mut Data, rng: &mut SplitMix) {
        let broom =
            Vector3::new(rng.around(0.47, 0.04), rng.around(-0.08, 0.02), HEAD_HALF_M[2] + 0.001);
        let broom_yaw = rng.around(0.0, 0.4);
        let trash =
            Vector3::new(rng.around(0.47, 0.04), rng.around(0.15, 0.03), TRASH_HALF_M + 0.001);
        let pan = Vector3::new(rng.around(0.47, 0.03), rng.around(0.38, 0.02), 0.0005);
        let pan_yaw = rng.around(std::f64::consts::FRAC_PI_2, 0.15);
        self.broom.set(data, broom, broom_yaw);
        self.trash.set(data, trash, rng.around(0.0, 0.8));
        self.pan.set(data, pan, pan_yaw);
        self.phase = Phase::Reach;
        self.reach = Reach::default();
    }

    fn satisfied(&self, data: &Data, _gripper: f64) -> bool {
        let t = self.trash_in_pan(data);
        t.x.abs() < PAN_HALF_M[0] && t.y.abs() < PAN_HALF_M[1] && t.z < PAN_WALL_HEIGHT_M
    }

    fn hold_s(&self) -> f64 {
        0.3
    }

    fn expert(&mut self, data: &Data, view: &ExpertView) -> Action {
        let broom = self.broom.position(data);
        let broom_rot = self.broom.rotation(data);
        let head_bottom = broom.z - HEAD_HALF_M[2];
        // Keeps the head at `clearance` above the table, wherever the hand holds it.
        let at_height = |clearance: f64| Vector3::new(0.0, 0.0, clearance - head_bottom);
        let u = self.sweep_direction(data);
        // The head sweeps broadside: its long axis (local x) across the sweep direction. It is
        // symmetric, so a half-turn either way is as good.
        let yaw_error = {
            let e = wrap(u.y.atan2(u.x) + std::f64::consts::FRAC_PI_2 - self.broom.yaw(data));
            if e > std::f64::consts::FRAC_PI_2 {
                e - std::f64::consts::PI
            } else if e < -std::f64::consts::FRAC_PI_2 {
                e + std::f64::consts::PI
            } else {
                e
            }
        };
        let turn_head = view.turn_to(
            &(UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_error) * view.tool_rotation),
        );
        let grasp = broom + broom_rot * Vector3::new(0.0, 0.0, GRASP_HEIGHT_M);
        // A broom that slipped out of the hand is picked up again rather than chased.
        if self.phase != Phase::Reach && (grasp - view.tcp).norm() > 0.03 {
            self.phase = Phase::Reach;
            self.reach = Reach::default();
        }
        let hold = |rot: Vector3<f64>, delta: Vector3<f64>| Action {
            delta_position_m: delta,
            delta_rotation_rad: rot,
            gripper: 1.0,
        };
        match self.phase {
            Phase::Reach => match self.reach.act(
                view,
                grasp,
                self.broom.yaw(data) + std::f64::consts::FRAC_PI_2,
            ) {
                Some(a) => a,
                None => {
                    self.phase = Phase::Raise;
                    hold(Vector3::zeros(), Vector3::zeros())
                }
            },
            Phase::Raise => {
                let lift = at_height(CARRY_CLEARANCE_M);
                if lift.norm() < 0.005 {
                    self.phase = Phase::Line;
                }
                hold(Vector3::zeros(), view.toward(view.tcp + lift))
            }
            Phase::Line => {
                // Behind the trash, a hand's breadth back from it, head turned broadside.
                let trash = self.trash.position(data);
                let back = TRASH_HALF_M + HEAD_HALF_M[1] + 0.04;
                let goal = Vector3::new(trash.x - u.x * back, trash.y - u.y * back, 0.0);
                let off = Vector3::new(goal.x - broom.x, goal.y - broom.y, 0.0)
                    + at_height(CARRY_CLEARANCE_M);
                if off.norm() < 0.008 && yaw_error.abs() < 0.04 {
                    self.phase = Phase::Lower;
                }
                hold(turn_head, view.toward(view.tcp + off))
            }
            Phase::Lower => {
                let down = at_height(SWEEP_CLEARANCE_M);
                if down.norm() < 0.003 {
                    self.phase = Phase::Push;
                }
                hold(turn_head, view.toward(view.tcp + down))
            }
            Phase::Push => {
                // On until the head's front edge is just past the middle of the dustpan.
                let pan = self.pan.position(data);
                let stop = HEAD_HALF_M[1] + TRASH_HALF_M;
                let goal = Vector3::new(pan.x - u.x * stop, pan.y - u.y * stop, 0.0);
                let off = Vector3::new(goal.x - broom.x, goal.y - broom.y, 0.0)
                    + at_height(SWEEP_CLEARANCE_M);
                hold(turn_head, view.toward(view.tcp + off))
            }
        }
    }

    fn object_position(&self, data: &Data) -> Vector3<f64> {
        self.trash.position(data)
    }
}
