//! One episode in-process: reset from a seed, then at each control step observe (render the
//! camera, read the joints), ask an actor for an action, pass it through the safety filter and
//! execute what the filter allows, optionally recording everything as the real cell would be
//! recorded. Scripted demos, policy rollouts and replays all run through here.

use nalgebra::Vector3;

use super::{node, Cell, SimError};
use crate::config::CameraCalibration;
use crate::msg;
use crate::record::{RecorderHandle, Sample};
use crate::robot::safety::SafetyFilter;
use crate::spaces::{Action, ImageFrame, Observation, JOINT_NAMES};

/// Who decides the actions.
pub trait EpisodeActor {
    /// The next action, from what the camera and joints show now (and, for the scripted expert,
    /// the scene itself).
    fn act(&mut self, cell: &mut Cell, obs: &Observation) -> Result<Action, crate::control::ActorError>;
}

/// The task's scripted expert.
pub struct Expert {
    pub period_s: f64,
}

impl EpisodeActor for Expert {
    fn act(&mut self, cell: &mut Cell, _obs: &Observation) -> Result<Action, crate::control::ActorError> {
        Ok(cell.expert_action(self.period_s))
    }
}

/// Recorded actions, played back open-loop.
pub struct Playback {
    pub actions: std::vec::IntoIter<Action>,
}

impl EpisodeActor for Playback {
    fn act(&mut self, _cell: &mut Cell, _obs: &Observation) -> Result<Action, crate::control::ActorError> {
        self.actions.next().ok_or(crate::control::ActorError::NoInput("no recorded actions left"))
    }
}

/// What the recording needs to know besides the scene.
pub struct RecordSetup<'a> {
    pub recorder: RecorderHandle,
    pub camera: &'a CameraCalibration,
    pub gripper_joint: &'a str,
    pub gripper_closed_rad: f64,
    /// The simulated clock's zero, as Unix nanoseconds.
    pub start_ns: i64,
}

#[derive(Debug, Clone)]
pub struct EpisodeOutcome {
    pub success: bool,
    pub steps: usize,
    /// Steps the safety filter refused (the arm held still instead).
    pub refused: usize,
    /// Steps the actor could not act on.
    pub actor_errors: usize,
    pub final_object_position: Vector3<f64>,
    /// The flange position at each control step, before its action.
    pub ee_path: Vec<Vector3<f64>>,
    pub duration_s: f64,
}

pub struct EpisodeSpec {
    pub start: super::Start,
    pub period_s: f64,
    pub max_steps: usize,
    /// Keep going this many steps after success (0: stop at once).
    pub steps_after_success: usize,
    pub camera_rate_hz: f64,
}

/// Run one episode of `cell`'s task with `actor`.
pub fn run_episode(
    cell: &mut Cell,
    spec: &EpisodeSpec,
    actor: &mut dyn EpisodeActor,
    filter: &SafetyFilter,
    record: Option<&RecordSetup>,
) -> Result<EpisodeOutcome, SimError> {
    cell.reset(spec.start);
    let mut out =
        EpisodeOutcome { success: false, steps: 0, refused: 0, actor_errors: 0, final_object_position: Vector3::zeros(), ee_path: Vec::new(), duration_s: 0.0 };
    let camera_period = 1.0 / spec.camera_rate_hz;
    let mut next_frame_s = 0.0;
    let mut image = cell.render()?;
    if let Some(r) = record {
        record_joints(cell, r);
        record_image(cell, r, &image);
        next_frame_s += camera_period;
    }
    let mut after_success = 0;
    let mut render_error = None;
    // The frame recorded at the end of a period is the next step's observation too.
    let mut last_frame: Option<(f64, ImageFrame)> = None;
    while out.steps < spec.max_steps {
        let q = cell.joint_positions();
        let obs = Observation { image: image.clone(), proprio: cell.proprio() };
        out.ee_path.push(obs.proprio.ee_position_m);
        let action = match actor.act(cell, &obs) {
            Ok(a) => a,
            Err(why) => {
                out.actor_errors += 1;
                tracing::warn!("actor failed at step {}: {why}; holding still", out.steps);
                Action::hold(cell.gripper())
            }
        };
        let commanded = match filter.filter(&action, &q, spec.period_s) {
            Ok(c) => Action {
                delta_position_m: c.linear_m_s * spec.period_s,
                delta_rotation_rad: c.angular_rad_s * spec.period_s,
                gripper: c.gripper.unwrap_or(action.gripper),
            },
            Err(stop) => {
                out.refused += 1;
                tracing::warn!("safety filter refused step {}: {stop}; holding still", out.steps);
                Action::hold(cell.gripper())
            }
        };
        if let Some(r) = record {
            r.recorder.record(stamp_ns(cell, r), Sample::Action(commanded.to_array()));
        }
        cell.step_observed(&commanded, spec.period_s, |c| {
            if let Some(r) = record {
                record_joints(c, r);
                if c.time() + 1e-9 >= next_frame_s {
                    match c.render() {
                        Ok(frame) => {
                            record_image(c, r, &frame);
                            last_frame = Some((c.time(), frame));
                        }
                        Err(e) => render_error = Some(e),
                    }
                    next_frame_s += camera_period;
                }
            }
        });
        if let Some(e) = render_error.take() {
            return Err(e);
        }
        out.steps += 1;
        image = match last_frame.take() {
            Some((t, frame)) if (t - cell.time()).abs() < 1e-9 => frame,
            _ => cell.render()?,
        };
        if cell.success() {
            out.success = true;
            if after_success >= spec.steps_after_success {
                break;
            }
            after_success += 1;
        }
    }
    out.final_object_position = cell.task_object_position();
    out.duration_s = cell.time();
    Ok(out)
}

fn stamp_ns(cell: &Cell, r: &RecordSetup) -> i64 {
    r.start_ns + (cell.time() * 1e9).round() as i64
}

fn header(cell: &Cell, r: &RecordSetup, frame_id: &str) -> msg::Header {
    msg::Header { stamp: msg::Time::from_nanos(stamp_ns(cell, r)), frame_id: frame_id.to_owned() }
}

/// Joint states as the UR driver publishes them (plus the knuckle), the flange pose, the gripper.
fn record_joints(cell: &Cell, r: &RecordSetup) {
    let t = stamp_ns(cell, r);
    let joints = node::joint_state(cell, header(cell, r, ""), r.gripper_joint, r.gripper_closed_rad);
    let knuckle = joints.position[JOINT_NAMES.len()];
    r.recorder.record(t, Sample::Joints(joints));
    r.recorder.record(t, Sample::EePose(msg::PoseStamped { header: header(cell, r, "base_link"), pose: msg::Pose::from(&cell.tool0_pose()) }));
    r.recorder.record(
        t,
        Sample::Gripper(msg::JointState {
            header: header(cell, r, ""),
            name: vec![r.gripper_joint.to_owned()],
            position: vec![knuckle],
            velocity: Vec::new(),
            effort: Vec::new(),
        }),
    );
}

fn record_image(cell: &Cell, r: &RecordSetup, frame: &ImageFrame) {
    let t = stamp_ns(cell, r);
    let h = header(cell, r, &r.camera.frame_id);
    r.recorder.record(t, Sample::Image(node::image(frame.clone(), h.clone())));
    r.recorder.record(t, Sample::CameraInfo(Box::new(node::camera_info(r.camera, h))));
}
