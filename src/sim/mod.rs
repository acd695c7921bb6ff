//! The MuJoCo stand-in of the robot cell: the UR5e (from the DH table), a parallel gripper, the
//! table, the RealSense (where `calib/` puts it) and a task's objects, driven by the same 7-d
//! end-effector actions as the real arm.
//!
//! mujoco-rs enters mcr here and nowhere else. Actions become joint targets through the same
//! damped-least-squares IK the real path uses, interpolated over the physics steps of one
//! control period; the position actuators then track them.

pub mod episode;
pub mod node;
pub mod play;
pub mod scene;
pub mod task;
pub mod variation;

use std::sync::Arc;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::config::{CameraCalibration, Home};
use crate::robot::kinematics;
use crate::spaces::{Action, ImageFrame, Proprio, JOINT_NAMES};
pub use task::{Failure, SpreadError, Start, Task, TaskKind};

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("the stand-in scene does not compile: {0}")]
    Model(String),
    #[error("the scene has no {kind} named {name:?}")]
    Missing { kind: &'static str, name: String },
    #[error("offscreen rendering failed: {0}; the stand-in renders with EGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri)")]
    Render(String),
}

/// The simulation state, owning a handle on its model.
type Data = MjData<Arc<MjModel>>;

/// Where the robot's parts live in MuJoCo's arrays.
struct Ids {
    arm_qpos: [usize; 6],
    arm_dof: [usize; 6],
    arm_ctrl: [usize; 6],
    finger_qpos: [usize; 2],
    finger_ctrl: [usize; 2],
    tool0: usize,
    tcp: usize,
    camera: usize,
}

/// How the arm is driven between physics steps: the two command interfaces of the real cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drive {
    /// Flange velocity in the base frame (MoveIt Servo's TwistStamped): m/s and rad/s.
    Twist { linear: Vector3<f64>, angular: Vector3<f64> },
    /// Joint velocities, rad/s (the forward velocity controller).
    JointVelocities([f64; 6]),
    /// Joint positions to be at after this step (a joint trajectory controller's position
    /// command interface).
    JointPositions([f64; 6]),
}

impl Drive {
    pub const STILL: Drive = Drive::JointVelocities([0.0; 6]);
}

/// The IK damping the stand-in uses between control steps.
const IK_DAMPING: f64 = 0.02;
/// How far the joint targets may lead the measured joints before planning restarts from them.
const MAX_TARGET_LAG_RAD: f64 = 0.05;

pub struct Cell {
    model: Arc<MjModel>,
    data: Data,
    renderer: Option<MjRenderer>,
    /// Depth only, for [`Cell::render_mask`].
    mask_renderer: Option<MjRenderer>,
    ids: Ids,
    task: Task,
    home: [f64; 6],
    camera: CameraCalibration,
    /// The arm's joint targets, held between steps.
    target: [f64; 6],
    /// Where the commands so far put the flange.
    ee_target: Isometry3<f64>,
    gripper_command: f64,
}

fn id(
    model: &MjModel,
    kind: MjtObjBase,
    label: &'static str,
    name: &str,
) -> Result<usize, SimError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| SimError::Missing { kind: label, name: name.to_owned() })
}

impl Cell {
    /// Build the cell for `task`, with the camera from `camera` and the start pose from `home`.
    pub fn new(kind: TaskKind, camera: &CameraCalibration, home: &Home) -> Result<Cell, SimError> {
        let task = Task::new(kind);
        let xml = scene::cell_mjcf(camera, &task.mjcf(), &scene::Look::default());
        Cell::build(task, &xml, camera, home)
    }

    /// [`Cell::new`] with the look of `variation` (colours, distractors, lights, a nudged
    /// camera); physics and the task are unchanged.
    pub fn varied(
        kind: TaskKind,
        camera: &CameraCalibration,
        home: &Home,
        variation: &variation::Variation,
    ) -> Result<Cell, SimError> {
        let task = Task::new(kind);
        let camera = variation.camera(camera);
        let xml = scene::cell_mjcf(&camera, &variation.objects(&task.mjcf()), variation.look());
        Cell::build(task, &xml, &camera, home)
    }

    fn build(
        task: Task,
        xml: &str,
        camera: &CameraCalibration,
        home: &Home,
    ) -> Result<Cell, SimError> {
        let model =
            Arc::new(MjModel::from_xml_string(xml).map_err(|e| SimError::Model(format!("{e:?}")))?);
        let mut ids = Ids {
            arm_qpos: [0; 6],
            arm_dof: [0; 6],
            arm_ctrl: [0; 6],
            finger_qpos: [0; 2],
            finger_ctrl: [0; 2],
            tool0: id(&model, MjtObjBase::mjOBJ_SITE, "site", "tool0")?,
            tcp: id(&model, MjtObjBase::mjOBJ_SITE, "site", "tcp")?,
            camera: id(&model, MjtObjBase::mjOBJ_CAMERA, "camera", "realsense")?,
        };
        for (i, name) in JOINT_NAMES.iter().enumerate() {
            let j = id(&model, MjtObjBase::mjOBJ_JOINT, "joint", name)?;
            ids.arm_qpos[i] = model.jnt_qposadr()[j] as usize;
            ids.arm_dof[i] = model.jnt_dofadr()[j] as usize;
            ids.arm_ctrl[i] = id(&model, MjtObjBase::mjOBJ_ACTUATOR, "actuator", name)?;
        }
        for (i, side) in ["left", "right"].iter().enumerate() {
            let j = id(&model, MjtObjBase::mjOBJ_JOINT, "joint", &format!("{side}_finger_joint"))?;
            ids.finger_qpos[i] = model.jnt_qposadr()[j] as usize;
            ids.finger_ctrl[i] =
                id(&model, MjtObjBase::mjOBJ_ACTUATOR, "actuator", &format!("{side}_finger"))?;
        }
        let data = MjData::new(Arc::clone(&model));
        let mut cell = Cell {
            model,
            data,
            renderer: None,
            mask_renderer: None,
            ids,
            task,
            home: home.joint_positions_rad,
            camera: camera.clone(),
            target: home.joint_positions_rad,
            ee_target: kinematics::forward(&home.joint_positions_rad),
            gripper_command: 0.0,
        };
        cell.task.bind(&cell.model)?;
        cell.reset(Start::seed(0));
        Ok(cell)
    }

    pub fn task(&self) -> &Task {
        &self.task
    }

    /// Start an episode: arm at home, gripper open, objects placed as `start` draws them.
    pub fn reset(&mut self, start: Start) {
        self.data.reset();
        let home = self.home;
        {
            let qpos = self.data.qpos_mut();
            for i in 0..6 {
                qpos[self.ids.arm_qpos[i]] = home[i];
            }
            for &a in &self.ids.finger_qpos {
                qpos[a] = scene::FINGER_TRAVEL_M;
            }
        }
        self.task.place(&mut self.data, start);
        self.target = home;
        self.ee_target = kinematics::forward(&home);
        self.gripper_command = 0.0;
        self.apply_controls(&home);
        self.data.forward();
    }

    fn apply_controls(&mut self, target: &[f64; 6]) {
        let finger =
            scene::FINGER_TRAVEL_M * (1.0 - self.gripper_command) - 0.01 * self.gripper_command;
        let ids = &self.ids;
        let ctrl = self.data.ctrl_mut();
        for i in 0..6 {
            ctrl[ids.arm_ctrl[i]] = target[i];
        }
        for &c in &ids.finger_ctrl {
            ctrl[c] = finger;
        }
    }

    /// Put the arm at `q` at rest (targets too), as a reset or a replay does.
    pub fn set_joint_positions(&mut self, q: &[f64; 6]) {
        let ids = &self.ids;
        let qpos = self.data.qpos_mut();
        for i in 0..6 {
            qpos[ids.arm_qpos[i]] = q[i];
        }
        let qvel = self.data.qvel_mut();
        for &d in &ids.arm_dof {
            qvel[d] = 0.0;
        }
        self.target = *q;
        self.ee_target = kinematics::forward(q);
        self.apply_controls(q);
        self.data.forward();
    }

    /// Physics step, seconds.
    pub fn timestep(&self) -> f64 {
        self.model.opt().timestep
    }

    /// Simulated time, seconds.
    pub fn time(&self) -> f64 {
        self.data.time()
    }

    pub fn joint_positions(&self) -> [f64; 6] {
        let q = self.data.qpos();
        std::array::from_fn(|i| q[self.ids.arm_qpos[i]])
    }

    /// Gripper opening: 0 open … 1 closed, from the finger positions.
    pub fn gripper(&self) -> f64 {
        let q = self.data.qpos();
        let mean = self.ids.finger_qpos.iter().map(|&a| q[a]).sum::<f64>() / 2.0;
        (1.0 - mean / scene::FINGER_TRAVEL_M).clamp(0.0, 1.0)
    }

    fn site_pose(&self, site: usize) -> Isometry3<f64> {
        let p = self.data.site_xpos()[site];
        let m = self.data.site_xmat()[site];
        let r = Matrix3::new(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
        Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), UnitQuaternion::from_matrix(&r))
    }

    /// `tool0` in the base frame, as MuJoCo computes it.
    pub fn tool0_pose(&self) -> Isometry3<f64> {
        self.site_pose(self.ids.tool0)
    }

    /// The point between the finger pads.
    pub fn tcp_position(&self) -> Vector3<f64> {
        self.site_pose(self.ids.tcp).translation.vector
    }

    pub fn proprio(&self) -> Proprio {
        let pose = self.tool0_pose();
        Proprio {
            joint_positions_rad: self.joint_positions(),
            ee_position_m: pose.translation.vector,
            base_from_ee: pose.rotation.to_rotation_matrix(),
            gripper: self.gripper(),
        }
    }

    /// Execute one action over `period_s`: the flange displacement it asks for, spread evenly
    /// over the period's physics steps, as a velocity-controlled arm would execute it.
    pub fn step(&mut self, action: &Action, period_s: f64) {
        self.step_observed(action, period_s, |_| {});
    }

    /// [`Cell::step`], calling `after_each` after every physics step (to record at 500 Hz).
    pub fn step_observed(
        &mut self,
        action: &Action,
        period_s: f64,
        mut after_each: impl FnMut(&mut Cell),
    ) {
        let dt = self.timestep();
        let n = (period_s / dt).round().max(1.0) as usize;
        let per = period_s / n as f64;
        let drive = Drive::Twist {
            linear: action.delta_position_m / period_s,
            angular: action.delta_rotation_rad / period_s,
        };
        for _ in 0..n {
            self.physics_step(&drive, action.gripper, per);
            after_each(self);
        }
    }

    /// One physics step of `dt` (the model's timestep, or a fraction of a period close to it)
    /// under `drive`, with the gripper commanded to `gripper` (0 open … 1 closed).
    pub fn physics_step(&mut self, drive: &Drive, gripper: f64, dt: f64) {
        // Plan from the commanded configuration, as a position-controlled arm does, so actuator
        // lag does not eat into the commanded motion; fall back to the measured one when the arm
        // is held back (by contact) far enough that the targets would run away from it.
        let measured = self.joint_positions();
        let lag = (0..6).map(|i| (self.target[i] - measured[i]).abs()).fold(0.0, f64::max);
        let q = if lag < MAX_TARGET_LAG_RAD {
            self.target
        } else {
            self.ee_target = kinematics::forward(&measured);
            measured
        };
        let goal: [f64; 6] = match drive {
            Drive::Twist { linear, angular } => {
                self.ee_target = Isometry3::from_parts(
                    Translation3::from(self.ee_target.translation.vector + linear * dt),
                    UnitQuaternion::from_scaled_axis(angular * dt) * self.ee_target.rotation,
                );
                // Resolved rate toward the flange target, closing the loop on it every step so
                // linearisation errors do not add up.
                let planned = kinematics::forward(&q);
                let p_err = self.ee_target.translation.vector - planned.translation.vector;
                let r_err = (self.ee_target.rotation * planned.rotation.inverse()).scaled_axis();
                let twist = Vector6::new(p_err.x, p_err.y, p_err.z, r_err.x, r_err.y, r_err.z) / dt;
                let qd = kinematics::dls_joint_velocities(&q, &twist, IK_DAMPING);
                std::array::from_fn(|i| q[i] + qd[i] * dt)
            }
            Drive::JointVelocities(qd) => {
                let goal = std::array::from_fn(|i| q[i] + qd[i] * dt);
                self.ee_target = kinematics::forward(&goal);
                goal
            }
            Drive::JointPositions(goal) => {
                self.ee_target = kinematics::forward(goal);
                *goal
            }
        };
        self.gripper_command = gripper.clamp(0.0, 1.0);
        self.target = goal;
        self.apply_controls(&goal);
        self.data.step();
        let opening = self.gripper();
        self.task.observe(&self.data, opening, dt);
        let tcp = self.tcp_position();
        self.task.watch(&self.data, tcp, opening);
    }

    /// Joint velocities, rad/s, as MuJoCo integrates them.
    pub fn joint_velocities(&self) -> [f64; 6] {
        let v = self.data.qvel();
        std::array::from_fn(|i| v[self.ids.arm_dof[i]])
    }

    /// Where the task's object is: the bag, the trash, the pot.
    pub fn task_object_position(&self) -> Vector3<f64> {
        self.task.object_position(&self.data)
    }

    /// Pixel coordinates of a base-frame point through the calibrated pinhole camera, or
    /// `None` when it is behind the camera or outside the frame. MuJoCo renders with the
    /// principal point at the image centre, so this matches the picture when cx, cy do.
    pub fn project(&self, p_in_base: &Vector3<f64>) -> Option<(f64, f64)> {
        let c = &self.camera;
        let [x, y, z, w] = c.base_from_camera_rotation_xyzw;
        let base_from_camera =
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let p = base_from_camera.inverse()
            * (p_in_base - Vector3::from(c.base_from_camera_translation_m));
        if p.z <= 0.0 {
            return None;
        }
        let (u, v) = (c.fx * p.x / p.z + c.cx, c.fy * p.y / p.z + c.cy);
        (u >= 0.0 && v >= 0.0 && u < f64::from(c.width) && v < f64::from(c.height))
            .then_some((u, v))
    }

    /// Whether the task is done, by its own check.
    pub fn success(&self) -> bool {
        self.task.success()
    }

    /// Where the episode went wrong so far, for a task that sorts its failures (rearrange);
    /// `None` once it has succeeded.
    pub fn failure(&self) -> Option<Failure> {
        self.task.failure(&self.data, self.gripper())
    }

    /// The RealSense's view as an rgb8 frame of the calibrated size.
    pub fn render(&mut self) -> Result<ImageFrame, SimError> {
        let renderer =
            camera_renderer(&mut self.renderer, &self.model, &self.camera, self.ids.camera, false)?;
        renderer.sync_data(&mut self.data).map_err(render_error)?;
        renderer.render().map_err(render_error)?;
        let rgb = renderer.rgb_flat().ok_or_else(|| SimError::Render("no RGB buffer".into()))?;
        Ok(ImageFrame::rgb8(self.camera.width, self.camera.height, rgb.to_vec()))
    }

    /// Which pixels of the camera's view show the gripper or the objects the task moves (the
    /// geoms of [`scene::MASK_GROUP`]): a mono8 frame, 255 there and 0 elsewhere. Depth is
    /// rendered twice, with every geom and with only those, and a pixel is masked where one of
    /// them is the nearest surface, so what the arm or another object hides is not masked.
    pub fn render_mask(&mut self) -> Result<ImageFrame, SimError> {
        let renderer = camera_renderer(
            &mut self.mask_renderer,
            &self.model,
            &self.camera,
            self.ids.camera,
            true,
        )?;
        let mut depth = |groups: [u8; 6]| -> Result<Vec<f32>, SimError> {
            renderer.opts_mut().geomgroup = groups;
            renderer.sync_data(&mut self.data).map_err(render_error)?;
            renderer.render().map_err(render_error)?;
            Ok(renderer
                .depth_flat()
                .ok_or_else(|| SimError::Render("no depth buffer".into()))?
                .to_vec())
        };
        let all = depth([1, 1, 1, 0, 0, 0])?;
        let mut only = [0u8; 6];
        only[scene::MASK_GROUP] = 1;
        let masked = depth(only)?;
        // Nothing drawn reads as the far plane; depth is exact to well under a millimetre here.
        let far = masked.iter().copied().fold(0.0f32, f32::max);
        let data = all
            .iter()
            .zip(&masked)
            .map(|(&a, &m)| if m < far * 0.999 && m <= a + 1e-3 + a * 1e-3 { 255 } else { 0 })
            .collect();
        Ok(ImageFrame {
            width: self.camera.width,
            height: self.camera.height,
            encoding: "mono8".into(),
            step: self.camera.width,
            data,
        })
    }
}

/// The fixed camera's renderer in `slot`, built on first use: RGB, or depth alone.
fn camera_renderer<'r>(
    slot: &'r mut Option<MjRenderer>,
    model: &Arc<MjModel>,
    camera: &CameraCalibration,
    id: usize,
    depth: bool,
) -> Result<&'r mut MjRenderer, SimError> {
    if slot.is_none() {
        let r = MjRenderer::builder()
            .width(camera.width)
            .height(camera.height)
            .camera(MjvCamera::new_fixed(id))
            .rgb(!depth)
            .depth(depth)
            .build(model)
            .map_err(render_error)?;
        *slot = Some(r);
    }
    slot.as_mut().ok_or_else(|| SimError::Render("the renderer was not created".into()))
}

fn render_error(e: impl std::fmt::Debug) -> SimError {
    SimError::Render(format!("{e:?}"))
}

impl Cell {
    /// The task's scripted expert, acting for one period on the cell's current state.
    pub fn expert_action(&mut self, period_s: f64) -> Action {
        let view = task::ExpertView {
            tcp: self.tcp_position(),
            tool_rotation: self.tool0_pose().rotation,
            period_s,
        };
        self.task.expert(&self.data, &view)
    }
}
