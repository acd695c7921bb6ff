//! The stand-in's tasks: their objects, start conditions drawn from a seed, success checks, and
//! a scripted expert that emits the same 7-d actions an operator or a policy would.
//!
//! Implemented so far: `lift` (a soft, sandbag-like block on a plate; success when it is held
//! at least 10 cm above the plate for 1 s).

use mujoco_rs::prelude::*;
use nalgebra::{UnitQuaternion, Vector3};

use super::{Data, SimError};
use crate::spaces::Action;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    Lift,
}

impl std::str::FromStr for TaskKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lift" => Ok(TaskKind::Lift),
            other => Err(format!("unknown task {other:?}; the stand-in has: lift")),
        }
    }
}

/// Height the bag must clear above the plate's top, and for how long.
pub const LIFT_HEIGHT_M: f64 = 0.10;
pub const LIFT_HOLD_S: f64 = 1.0;
const PLATE_TOP_M: f64 = 0.01;
const BAG_HALF_M: [f64; 3] = [0.022, 0.03, 0.022];

/// Where the expert is in its script.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Above,
    Descend,
    Close { steps: u32 },
    Lift,
}

#[derive(Debug, Clone, Copy, Default)]
struct Addr {
    bag_qpos: usize,
    plate_qpos: usize,
    bag_body: usize,
    plate_body: usize,
}

pub struct Task {
    kind: TaskKind,
    addr: Addr,
    held_s: f64,
    done: bool,
    phase: Phase,
    grasp_at: Vector3<f64>,
}

/// What the expert sees: privileged state, as a person watching the scene would.
pub struct ExpertView {
    pub tcp: Vector3<f64>,
    pub tool_rotation: UnitQuaternion<f64>,
}

impl Task {
    pub fn new(kind: TaskKind) -> Task {
        Task { kind, addr: Addr::default(), held_s: 0.0, done: false, phase: Phase::Above, grasp_at: Vector3::zeros() }
    }

    pub fn kind(&self) -> TaskKind {
        self.kind
    }

    /// The task's bodies, in MJCF.
    pub fn mjcf(&self) -> String {
        let [bx, by, bz] = BAG_HALF_M;
        format!(
            r#"<body name="plate" pos="0.45 0.13 0.005"><freejoint name="plate_free"/>
  <geom name="plate" type="cylinder" size="0.09 0.005" mass="0.8" rgba="0.92 0.92 0.9 1"/></body>
<body name="bag" pos="0.45 0.13 0.04"><freejoint name="bag_free"/>
  <geom name="bag" type="box" size="{bx} {by} {bz}" mass="0.15" rgba="0.75 0.6 0.3 1" friction="1.5 0.01 0.001" solref="0.02 1" solimp="0.8 0.95 0.005"/></body>
"#
        )
    }

    pub(super) fn bind(&mut self, model: &MjModel) -> Result<(), SimError> {
        let joint = |name: &str| {
            model.name_to_id(MjtObjBase::mjOBJ_JOINT, name).map(|j| model.jnt_qposadr()[j] as usize).ok_or_else(|| SimError::Missing { kind: "joint", name: name.into() })
        };
        let body = |name: &str| model.name_to_id(MjtObjBase::mjOBJ_BODY, name).ok_or_else(|| SimError::Missing { kind: "body", name: name.into() });
        self.addr = Addr { bag_qpos: joint("bag_free")?, plate_qpos: joint("plate_free")?, bag_body: body("bag")?, plate_body: body("plate")? };
        Ok(())
    }

    /// Start conditions from `seed`: plate anywhere in a 20 x 30 cm patch under the camera, the
    /// bag on it, off-centre by up to 3 cm and turned by up to ±0.4 rad.
    pub(super) fn place(&mut self, data: &mut Data, seed: u64) {
        let mut rng = SplitMix(seed);
        let plate = Vector3::new(0.38 + 0.2 * rng.unit(), 0.0 + 0.3 * rng.unit(), 0.005);
        let bag = plate + Vector3::new(0.06 * rng.unit() - 0.03, 0.06 * rng.unit() - 0.03, 0.0);
        let yaw = 0.8 * rng.unit() - 0.4;
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let a = self.addr;
        let qpos = data.qpos_mut();
        qpos[a.plate_qpos..a.plate_qpos + 7].copy_from_slice(&[plate.x, plate.y, plate.z, 1.0, 0.0, 0.0, 0.0]);
        qpos[a.bag_qpos..a.bag_qpos + 7].copy_from_slice(&[bag.x, bag.y, PLATE_TOP_M + BAG_HALF_M[2] + 0.001, q.w, q.i, q.j, q.k]);
        self.held_s = 0.0;
        self.done = false;
        self.phase = Phase::Above;
    }

    fn bag_pose(&self, data: &Data) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let p = data.xpos()[self.addr.bag_body];
        let q = data.xquat()[self.addr.bag_body];
        (Vector3::new(p[0], p[1], p[2]), UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3])))
    }

    pub(super) fn object_position(&self, data: &Data) -> Vector3<f64> {
        self.bag_pose(data).0
    }

    fn plate_top(&self, data: &Data) -> f64 {
        data.xpos()[self.addr.plate_body][2] + 0.005
    }

    /// Update the success check after a control period.
    pub(super) fn observe(&mut self, data: &Data, period_s: f64) {
        let (bag, _) = self.bag_pose(data);
        let bottom = bag.z - BAG_HALF_M[2];
        if bottom - self.plate_top(data) >= LIFT_HEIGHT_M {
            self.held_s += period_s;
        } else {
            self.held_s = 0.0;
        }
        self.done |= self.held_s >= LIFT_HOLD_S - 1e-9;
    }

    pub fn success(&self) -> bool {
        self.done
    }

    /// The scripted expert's next action for a control period of `period_s`.
    pub(super) fn expert(&mut self, data: &Data, view: &ExpertView, period_s: f64) -> Action {
        let (bag, bag_rot) = self.bag_pose(data);
        let max_step = 0.15 * period_s;
        let toward = |target: Vector3<f64>| {
            let d = target - view.tcp;
            if d.norm() > max_step { d * (max_step / d.norm()) } else { d }
        };
        // Tool pointing down, fingers across the bag's short side (its local x).
        let yaw = bag_rot.euler_angles().2;
        let down = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw + std::f64::consts::FRAC_PI_2)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        // Of the two finger orientations a half-turn apart, take the nearer one.
        let flipped = down * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
        let goal = if (flipped * view.tool_rotation.inverse()).angle() < (down * view.tool_rotation.inverse()).angle() { flipped } else { down };
        let mut rot = (goal * view.tool_rotation.inverse()).scaled_axis();
        let max_rot = 1.0 * period_s;
        if rot.norm() > max_rot {
            rot *= max_rot / rot.norm();
        }
        let (delta, gripper) = match self.phase {
            Phase::Above => {
                let target = bag + Vector3::new(0.0, 0.0, 0.10);
                if (target - view.tcp).norm() < 0.01 && rot.norm() < 0.05 {
                    self.phase = Phase::Descend;
                }
                (toward(target), 0.0)
            }
            Phase::Descend => {
                let target = bag + Vector3::new(0.0, 0.0, 0.005);
                if (target - view.tcp).norm() < 0.006 {
                    self.phase = Phase::Close { steps: 0 };
                    self.grasp_at = view.tcp;
                }
                (toward(target), 0.0)
            }
            Phase::Close { steps } => {
                let n = (0.6 / period_s).ceil() as u32;
                self.phase = if steps + 1 >= n { Phase::Lift } else { Phase::Close { steps: steps + 1 } };
                (Vector3::zeros(), 1.0)
            }
            Phase::Lift => (toward(self.grasp_at + Vector3::new(0.0, 0.0, 0.2)), 1.0),
        };
        Action { delta_position_m: delta, delta_rotation_rad: rot, gripper }
    }
}

/// A small, seedable generator so start conditions are the same on every machine.
struct SplitMix(u64);

impl SplitMix {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}
