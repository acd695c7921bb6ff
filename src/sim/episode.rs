//! One episode in-process, on the same control runtime as the robot (`control::runtime`): reset
//! from a seed, then the runtime's loop observes (the rendered camera and the joint state, as
//! messages), asks the actor, passes its action through the safety filter and hands the command
//! to [`CellLink`], which executes it on the cell for one period of simulated time, recording
//! everything as the real cell would be recorded. Scripted demos, policy rollouts and replays all
//! run through here; only the edges (the cell instead of DDS, simulated instead of wall time)
//! differ from `mcr run`.

use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Vector3;

use super::{node, Cell, SimError};
use crate::config::{CameraCalibration, GripperSection, OutputInterface};
use crate::control::runtime::{self, Directive, Ending, Hooks, Link, RuntimeError, Tick};
use crate::control::{Actor, ActorError, ControlStep, Hold, Now, OutputSettings, StepConfig};
use crate::msg;
use crate::record::{RecorderHandle, Sample};
use crate::robot::joints::JointMap;
use crate::robot::safety::SafetyFilter;
use crate::spaces::{Action, ImageFrame, Observation, JOINT_NAMES};
use crate::view::{View, Viewed};
use crate::wire::{Outbound, Received, StampedFrame};

/// An operator that reads the scene itself rather than the camera: the scripted experts, play,
/// recorded actions.
pub trait Script {
    fn next_action(&mut self, cell: &mut Cell) -> Result<Action, ActorError>;
}

/// Who decides an episode's actions.
pub enum Driver<'a> {
    /// Acts on what the loop observes, as on the robot: the policy.
    Observing(&'a mut dyn Actor),
    Scripted(&'a mut dyn Script),
}

/// The task's scripted expert.
pub struct Expert {
    pub period_s: f64,
}

impl Script for Expert {
    fn next_action(&mut self, cell: &mut Cell) -> Result<Action, ActorError> {
        Ok(cell.expert_action(self.period_s))
    }
}

/// Recorded actions, played back open-loop.
pub struct Playback {
    pub actions: std::vec::IntoIter<Action>,
}

impl Script for Playback {
    fn next_action(&mut self, _cell: &mut Cell) -> Result<Action, ActorError> {
        self.actions.next().ok_or(ActorError::NoInput("no recorded actions left"))
    }
}

/// What the recording needs to know besides the scene.
pub struct RecordSetup<'a> {
    pub recorder: RecorderHandle,
    pub camera: &'a CameraCalibration,
    /// Record a segmentation mask with every frame ([`Cell::render_mask`]).
    pub segmentation: bool,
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
    /// The turn the arm was commanded through the safety filter in the [`TURN_WINDOW_S`] after
    /// the gripper was first commanded closed (None: it never was). Lift's and rearrange's demos
    /// turn the tool before the grasp and never after it (sweep's turn the broom as they sweep);
    /// a head that goes on turning with the pot in the hand is how most rearrange trials fail
    /// (docs/results.md).
    pub turn_after_close_rad: Option<f64>,
}

/// How long after the first close [`EpisodeOutcome::turn_after_close_rad`] adds up.
pub const TURN_WINDOW_S: f64 = 3.0;

/// The rotation commanded over a window of periods that opens at the first close.
#[derive(Debug)]
struct TurnWatch {
    window: usize,
    /// Periods of the window still to come; None until the first close.
    left: Option<usize>,
    turned_rad: f64,
}

impl TurnWatch {
    fn new(period_s: f64) -> TurnWatch {
        TurnWatch {
            window: (TURN_WINDOW_S / period_s).round() as usize,
            left: None,
            turned_rad: 0.0,
        }
    }

    /// One period's command: its turn in radians and its gripper (None: left as it is).
    fn see(&mut self, turn_rad: f64, gripper: Option<f64>) {
        if self.left.is_none() && gripper.is_some_and(|g| g >= 0.5) {
            self.left = Some(self.window);
        }
        if let Some(left) = self.left.as_mut().filter(|n| **n > 0) {
            self.turned_rad += turn_rad;
            *left -= 1;
        }
    }

    fn turn_after_close_rad(&self) -> Option<f64> {
        self.left.map(|_| self.turned_rad)
    }
}

pub struct EpisodeSpec {
    pub start: super::Start,
    pub period_s: f64,
    pub max_steps: usize,
    /// Keep going this many steps after success (0: stop at once).
    pub steps_after_success: usize,
    pub camera_rate_hz: f64,
    /// The gripper's joint in the joint states and its position when closed.
    pub gripper: GripperSection,
    /// Draw every step here (`--rerun`).
    pub view: Option<View>,
}

#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("interrupted by signal {0}")]
    Interrupted(i32),
    #[error("{0}")]
    Runtime(String),
}

/// Run one episode of `cell`'s task with `driver`, through `filter`.
pub fn run_episode(
    cell: &mut Cell,
    spec: &EpisodeSpec,
    driver: Driver<'_>,
    filter: &SafetyFilter,
    record: Option<&RecordSetup>,
) -> Result<EpisodeOutcome, EpisodeError> {
    let period = Duration::from_secs_f64(spec.period_s);
    // Lock-step: the cell waits for the actor and its clock stands still meanwhile, so a
    // reading's age is what the camera's rate makes it (a frame is at most a period old when a
    // step reads it), never what inference took; the bounds catch a broken link.
    let lock_step = period * 2;
    let config = StepConfig {
        period,
        trigger: crate::config::Trigger::Tick,
        max_image_age: lock_step,
        max_joint_age: lock_step,
        max_gripper_age: lock_step,
        clock_tolerance: Duration::ZERO,
        image_topic: "the in-process camera".into(),
        joints_topic: "the in-process joint states".into(),
        remote_features: false,
    };
    let joint_map = JointMap {
        gripper_joint: spec.gripper.joint_name.clone(),
        gripper_closed_rad: spec.gripper.closed_position_rad,
        ignored: Vec::new(),
    };
    let mut control =
        ControlStep::new(Acting { driver, next: None }, filter.clone(), joint_map, config);
    // The cell takes the gripper as its 0–1 command, so the message carries that.
    let out = OutputSettings {
        interface: OutputInterface::Twist,
        frame_id: "base_link".into(),
        gripper_closed_rad: 1.0,
        summary_period: Duration::MAX,
        period,
        trajectory_horizon_periods: 2.0,
        carried_for: period,
    };
    let mut link = CellLink::start(cell, spec, record)?;
    let mut judge = Judge {
        spec,
        outcome: EpisodeOutcome::empty(),
        after_success: 0,
        turn: TurnWatch::new(spec.period_s),
    };
    let max_steps = Some(spec.max_steps as u64);
    let finished = match &spec.view {
        Some(view) => runtime::run_on(
            &mut control,
            &mut link,
            &out,
            &mut Viewed::new(&mut judge, view),
            max_steps,
        ),
        None => runtime::run_on(&mut control, &mut link, &out, &mut judge, max_steps),
    };
    if let Some(e) = link.failure.take() {
        return Err(e.into());
    }
    match finished {
        Ok(f) => {
            if let Ending::Signal(s) = f.ending {
                return Err(EpisodeError::Interrupted(s));
            }
        }
        Err(RuntimeError::Hook(never)) => match never {},
        Err(e) => return Err(EpisodeError::Runtime(e.to_string())),
    }
    let mut outcome = judge.outcome;
    outcome.turn_after_close_rad = judge.turn.turn_after_close_rad();
    outcome.success |= link.cell.success();
    outcome.final_object_position = link.cell.task_object_position();
    outcome.duration_s = link.cell.time();
    Ok(outcome)
}

impl EpisodeOutcome {
    fn empty() -> EpisodeOutcome {
        EpisodeOutcome {
            success: false,
            steps: 0,
            refused: 0,
            actor_errors: 0,
            final_object_position: Vector3::zeros(),
            ee_path: Vec::new(),
            duration_s: 0.0,
            turn_after_close_rad: None,
        }
    }
}

/// The runtime's actor in an episode: the policy acts inside the step, on the step's
/// observation; a script's action is drawn from the scene before the step (`next`) and handed
/// over.
struct Acting<'a> {
    driver: Driver<'a>,
    next: Option<Result<Action, ActorError>>,
}

impl Actor for Acting<'_> {
    fn act(&mut self, obs: &Observation) -> Result<Action, ActorError> {
        match &mut self.driver {
            Driver::Observing(actor) => actor.act(obs),
            Driver::Scripted(_) => self
                .next
                .take()
                .unwrap_or(Err(ActorError::NoInput("the script had no action for this step"))),
        }
    }
}

/// The episode's hooks: the flange path, the script's turn, the counts, the turn after the
/// grasp, and the verdict that ends the loop.
struct Judge<'s> {
    spec: &'s EpisodeSpec,
    outcome: EpisodeOutcome,
    after_success: usize,
    turn: TurnWatch,
}

impl<'a> Hooks<Acting<'a>, CellLink<'_>> for Judge<'_> {
    type Error = std::convert::Infallible;

    fn before_step(
        &mut self,
        _now: Instant,
        actor: &mut Acting<'a>,
        link: &mut CellLink<'_>,
    ) -> Result<Directive, Self::Error> {
        let cell = &mut *link.cell;
        if self.outcome.steps > 0 && cell.success() {
            self.outcome.success = true;
            if self.after_success >= self.spec.steps_after_success {
                return Ok(Directive::Quit);
            }
            self.after_success += 1;
        }
        self.outcome.ee_path.push(cell.tool0_pose().translation.vector);
        if let Driver::Scripted(script) = &mut actor.driver {
            actor.next = Some(script.next_action(cell));
        }
        Ok(Directive::Continue)
    }

    fn after_step(&mut self, tick: &Tick<'_>) -> Result<(), Self::Error> {
        self.outcome.steps += 1;
        let command = &tick.output.command;
        self.turn.see(command.angular_rad_s.norm() * self.spec.period_s, command.gripper);
        match tick.output.hold {
            Some(Hold::Unsafe(_)) => self.outcome.refused += 1,
            Some(Hold::Actor(_)) => self.outcome.actor_errors += 1,
            _ => {}
        }
        Ok(())
    }
}

/// The runtime's link to the in-process cell: observations as the stand-in node would publish
/// them, stamped on the simulated clock, and each tick's twist executed over one period of
/// physics, with the recorder fed every physics step.
pub struct CellLink<'c> {
    cell: &'c mut Cell,
    record: Option<&'c RecordSetup<'c>>,
    stamps: Stamps,
    period_s: f64,
    camera_period_s: f64,
    next_frame_s: f64,
    /// The episode's zero on the monotonic clock.
    mono_zero: Instant,
    image: Option<Arc<Received<StampedFrame>>>,
    joints: Option<Arc<Received<msg::JointState>>>,
    seq: u64,
    /// This tick's command, and the gripper's last one (a hold leaves it alone).
    twist: Option<msg::Twist>,
    gripper: f64,
    failure: Option<SimError>,
}

/// How the cell's state becomes stamped messages.
struct Stamps {
    /// The simulated clock's zero, as Unix nanoseconds.
    wall_zero_ns: i64,
    gripper_joint: String,
    gripper_closed_rad: f64,
}

impl Stamps {
    fn stamp_ns(&self, cell: &Cell) -> i64 {
        self.wall_zero_ns + (cell.time() * 1e9).round() as i64
    }

    fn header(&self, cell: &Cell, frame_id: &str) -> msg::Header {
        msg::Header {
            stamp: msg::Time::from_nanos(self.stamp_ns(cell)),
            frame_id: frame_id.to_owned(),
        }
    }

    fn joint_state(&self, cell: &Cell) -> msg::JointState {
        node::joint_state(cell, self.header(cell, ""), &self.gripper_joint, self.gripper_closed_rad)
    }

    /// Joint states as the UR driver publishes them (plus the knuckle), the flange pose, the gripper.
    fn record_joints(&self, cell: &Cell, r: &RecordSetup) {
        let t = self.stamp_ns(cell);
        let joints = self.joint_state(cell);
        let knuckle = joints.position[JOINT_NAMES.len()];
        r.recorder.record(t, Sample::Joints(joints));
        r.recorder.record(
            t,
            Sample::EePose(msg::PoseStamped {
                header: self.header(cell, "base_link"),
                pose: msg::Pose::from(&cell.tool0_pose()),
            }),
        );
        r.recorder.record(
            t,
            Sample::Gripper(msg::JointState {
                header: self.header(cell, ""),
                name: vec![self.gripper_joint.clone()],
                position: vec![knuckle],
                velocity: Vec::new(),
                effort: Vec::new(),
            }),
        );
    }

    fn record_image(
        &self,
        cell: &mut Cell,
        r: &RecordSetup,
        frame: &ImageFrame,
    ) -> Result<(), SimError> {
        let t = self.stamp_ns(cell);
        let h = self.header(cell, &r.camera.frame_id);
        r.recorder.record(t, Sample::Image(node::image(frame.clone(), h.clone())));
        r.recorder.record(t, Sample::CameraInfo(Box::new(node::camera_info(r.camera, h.clone()))));
        if r.segmentation {
            r.recorder.record(t, Sample::Mask(node::image(cell.render_mask()?, h)));
        }
        Ok(())
    }
}

impl<'c> CellLink<'c> {
    fn start(
        cell: &'c mut Cell,
        spec: &EpisodeSpec,
        record: Option<&'c RecordSetup<'c>>,
    ) -> Result<CellLink<'c>, SimError> {
        cell.reset(spec.start);
        let gripper = cell.gripper();
        let stamps = Stamps {
            wall_zero_ns: record.map_or_else(crate::wire::wall_ns, |r| r.start_ns),
            gripper_joint: spec.gripper.joint_name.clone(),
            gripper_closed_rad: spec.gripper.closed_position_rad,
        };
        let mut link = CellLink {
            cell,
            record,
            stamps,
            period_s: spec.period_s,
            camera_period_s: 1.0 / spec.camera_rate_hz,
            next_frame_s: 0.0,
            mono_zero: Instant::now(),
            image: None,
            joints: None,
            seq: 0,
            twist: None,
            gripper,
            failure: None,
        };
        let frame = link.cell.render()?;
        if let Some(r) = link.record {
            link.stamps.record_joints(link.cell, r);
            link.stamps.record_image(link.cell, r, &frame)?;
            link.next_frame_s += link.camera_period_s;
        }
        link.observe(frame);
        Ok(link)
    }

    /// What the loop reads next: `frame` and the joints, as of now.
    fn observe(&mut self, frame: ImageFrame) {
        let at = self.now().mono;
        self.seq += 1;
        let stamp_ns = self.stamps.stamp_ns(self.cell);
        let frame_id = self.record.map_or_else(String::new, |r| r.camera.frame_id.clone());
        self.image = Some(Arc::new(Received {
            msg: StampedFrame::camera(stamp_ns, frame_id, frame),
            at,
            seq: self.seq,
        }));
        self.joints =
            Some(Arc::new(Received { msg: self.stamps.joint_state(self.cell), at, seq: self.seq }));
    }

    /// One period of physics under this tick's command; frames at the camera's rate.
    fn execute(&mut self) -> Result<(), SimError> {
        let (linear, angular) =
            self.twist.take().map_or((Vector3::zeros(), Vector3::zeros()), |t| {
                (
                    Vector3::new(t.linear.x, t.linear.y, t.linear.z),
                    Vector3::new(t.angular.x, t.angular.y, t.angular.z),
                )
            });
        let action = Action {
            delta_position_m: linear * self.period_s,
            delta_rotation_rad: angular * self.period_s,
            gripper: self.gripper,
        };
        let (stamps, record) = (&self.stamps, self.record);
        if let Some(r) = record {
            r.recorder.record(stamps.stamp_ns(self.cell), Sample::Action(action.to_array()));
        }
        let (camera_period_s, next_frame_s) = (self.camera_period_s, &mut self.next_frame_s);
        let mut render_error = None;
        // The frame recorded at the end of a period is the next step's observation too.
        let mut last_frame: Option<(f64, ImageFrame)> = None;
        self.cell.step_observed(&action, self.period_s, |c| {
            let Some(r) = record else { return };
            stamps.record_joints(c, r);
            if c.time() + 1e-9 >= *next_frame_s {
                match c.render().and_then(|frame| stamps.record_image(c, r, &frame).map(|()| frame))
                {
                    Ok(frame) => last_frame = Some((c.time(), frame)),
                    Err(e) => render_error = Some(e),
                }
                *next_frame_s += camera_period_s;
            }
        });
        if let Some(e) = render_error {
            return Err(e);
        }
        let frame = match last_frame {
            Some((t, frame)) if (t - self.cell.time()).abs() < 1e-9 => frame,
            _ => self.cell.render()?,
        };
        self.observe(frame);
        Ok(())
    }
}

impl Link for CellLink<'_> {
    fn now(&self) -> Now {
        Now {
            mono: self.mono_zero + Duration::from_secs_f64(self.cell.time()),
            wall_ns: self.stamps.stamp_ns(self.cell),
        }
    }

    fn image(&self) -> Option<Arc<Received<StampedFrame>>> {
        self.image.clone()
    }

    fn joints(&self) -> Option<Arc<Received<msg::JointState>>> {
        self.joints.clone()
    }

    fn send(&mut self, m: Outbound) {
        match m {
            Outbound::Twist(t) => self.twist = Some(t.twist),
            Outbound::Gripper(g) => {
                if let Some(&v) = g.data.first() {
                    self.gripper = v;
                }
            }
            other => tracing::error!(
                "the in-process cell takes twists and gripper commands, not {other:?}; ignored"
            ),
        }
    }

    /// Nothing outlives an episode: the cell stops with it.
    fn set_final(&mut self, _messages: Vec<Outbound>) {}

    fn broken(&self) -> Option<String> {
        self.failure.as_ref().map(|e| format!("the in-process cell failed: {e}"))
    }

    fn next_tick(&mut self) -> bool {
        if let Err(e) = self.execute() {
            self.failure = Some(e);
        }
        false
    }

    fn summary(&self) -> String {
        format!("cell time {:.2} s", self.cell.time())
    }

    fn object_position(&self) -> Option<[f64; 3]> {
        let p = self.cell.task_object_position();
        Some([p.x, p.y, p.z])
    }
}

#[cfg(test)]
mod tests {
    use super::TurnWatch;

    #[test]
    fn the_turn_is_counted_only_in_the_window_after_the_first_close() {
        let mut watch = TurnWatch::new(0.1);
        for _ in 0..10 {
            watch.see(0.1, Some(0.0));
        }
        assert_eq!(watch.turn_after_close_rad(), None, "not closed yet");
        // 30 periods at 10 Hz: the close's own period, then 29 more; a period that leaves the
        // gripper alone or opens it does not end the window, and nothing after the window counts.
        watch.see(0.05, Some(1.0));
        for _ in 0..29 {
            watch.see(0.01, None);
        }
        for _ in 0..20 {
            watch.see(0.1, Some(1.0));
        }
        let turned = watch.turn_after_close_rad().expect("it closed");
        assert!((turned - (0.05 + 29.0 * 0.01)).abs() < 1e-12, "turned {turned}");
    }
}
