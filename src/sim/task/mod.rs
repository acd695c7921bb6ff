//! The stand-in's tasks: their objects, start conditions drawn from a seed, success checks, and
//! a scripted expert per task that emits the same 7-d actions an operator or a policy would.
//!
//! Each task is a [`Scenario`]; this file owns what they share: the seeded generator, reading and
//! placing free bodies, the hold-for-a-while success rule, and the expert's motion primitives.

mod lift;
mod rearrange;
mod sweep;

use mujoco_rs::prelude::*;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::{Data, SimError};
use crate::rng::Rng;
use crate::spaces::Action;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    Lift,
    Sweep,
    Rearrange,
}

impl TaskKind {
    pub const ALL: [TaskKind; 3] = [TaskKind::Lift, TaskKind::Sweep, TaskKind::Rearrange];

    /// How long an episode may take before it counts as failed: three times the expert's time.
    pub fn time_limit_s(self) -> f64 {
        match self {
            TaskKind::Lift => 15.0,
            TaskKind::Sweep | TaskKind::Rearrange => 22.0,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Lift => "lift",
            TaskKind::Sweep => "sweep",
            TaskKind::Rearrange => "rearrange",
        }
    }
}

impl std::fmt::Display for TaskKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for TaskKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TaskKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| format!("unknown task {s:?}; the stand-in has: lift, sweep, rearrange"))
    }
}

/// What the expert sees: privileged state, as a person watching the scene would.
pub struct ExpertView {
    pub tcp: Vector3<f64>,
    pub tool_rotation: UnitQuaternion<f64>,
    pub period_s: f64,
}

/// One task's objects, placement, success condition and expert.
trait Scenario: Send {
    /// The task's bodies, in MJCF.
    fn mjcf(&self) -> String;
    fn bind(&mut self, model: &MjModel) -> Result<(), SimError>;
    /// Put the objects at a start drawn from `rng`, and restart the expert.
    fn place(&mut self, data: &mut Data, rng: &mut SplitMix);
    /// Whether the scene shows the goal at this instant; `gripper` is the measured opening.
    fn satisfied(&self, data: &Data, gripper: f64) -> bool;
    /// For how long the goal must hold to count.
    fn hold_s(&self) -> f64;
    fn expert(&mut self, data: &Data, view: &ExpertView) -> Action;
    /// The object the task is about (the bag, the trash, the pot).
    fn object_position(&self, data: &Data) -> Vector3<f64>;
    /// Keep what a failure would be sorted by, after every physics step (`tcp`: the grasp
    /// point; `gripper`: the measured opening). Tasks without a failure taxonomy ignore it.
    fn watch(&mut self, _data: &Data, _tcp: Vector3<f64>, _gripper: f64) {}
    /// Where an episode that did not succeed went wrong, by what [`Scenario::watch`] saw and the
    /// scene now; `None` for tasks without a taxonomy.
    fn failure(&self, _data: &Data, _gripper: f64) -> Option<Failure> {
        None
    }
}

/// Where a failed episode went wrong, in the order a rollout gets there (rearrange's taxonomy:
/// the phases of a pick and place by a handle).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Failure {
    /// The grasp point never came within reach of the handle.
    NeverReachesTheHandle,
    /// It reached the handle but closed the gripper only away from it.
    ClosesOffTheBar,
    /// It reached the handle and never closed the gripper there or anywhere.
    NeverCloses,
    /// It closed on the handle and rose, but the pot stayed on the table.
    SlipsWhileLifting,
    /// It closed on the handle and never rose with it.
    NeverLifts,
    /// The pot was lifted and then went over the table's edge.
    KnockedOffTheTable,
    /// The pot was lifted and came to rest on the table again (standing or tipped over).
    DropsInCarry,
    /// The pot was put on the stove, but off the spot or tipped.
    MissesTheSpot,
    /// The pot stands on the spot, and the gripper still holds it.
    DoesNotLetGo,
    /// None of these: still holding the pot, in the air or moving, when time ran out.
    TimesOut,
}

impl Failure {
    pub fn name(self) -> &'static str {
        match self {
            Failure::NeverReachesTheHandle => "never reaches the handle",
            Failure::ClosesOffTheBar => "closes off the bar",
            Failure::NeverCloses => "never closes",
            Failure::SlipsWhileLifting => "slips while lifting",
            Failure::NeverLifts => "never lifts",
            Failure::KnockedOffTheTable => "knocked off the table",
            Failure::DropsInCarry => "drops in carry",
            Failure::MissesTheSpot => "misses the spot",
            Failure::DoesNotLetGo => "does not let go",
            Failure::TimesOut => "times out",
        }
    }
}

pub struct Task {
    kind: TaskKind,
    scenario: Box<dyn Scenario>,
    held_s: f64,
    done: bool,
}

impl Task {
    pub fn new(kind: TaskKind) -> Task {
        let scenario: Box<dyn Scenario> = match kind {
            TaskKind::Lift => Box::<lift::Lift>::default(),
            TaskKind::Sweep => Box::<sweep::Sweep>::default(),
            TaskKind::Rearrange => Box::<rearrange::Rearrange>::default(),
        };
        Task { kind, scenario, held_s: 0.0, done: false }
    }

    pub fn kind(&self) -> TaskKind {
        self.kind
    }

    pub(super) fn mjcf(&self) -> String {
        self.scenario.mjcf()
    }

    pub(super) fn bind(&mut self, model: &MjModel) -> Result<(), SimError> {
        self.scenario.bind(model)
    }

    pub(super) fn place(&mut self, data: &mut Data, start: Start) {
        self.scenario
            .place(data, &mut SplitMix { rng: Rng::new(start.seed), spread: start.spread() });
        self.held_s = 0.0;
        self.done = false;
    }

    /// Update the success check after a control period. Success is sticky: an episode that
    /// reached the goal succeeded, whatever happens after.
    pub(super) fn observe(&mut self, data: &Data, gripper: f64, period_s: f64) {
        self.held_s =
            if self.scenario.satisfied(data, gripper) { self.held_s + period_s } else { 0.0 };
        self.done |= self.held_s >= self.scenario.hold_s() - 1e-9;
    }

    pub fn success(&self) -> bool {
        self.done
    }

    /// After every physics step: what a failure would be sorted by.
    pub(super) fn watch(&mut self, data: &Data, tcp: Vector3<f64>, gripper: f64) {
        self.scenario.watch(data, tcp, gripper);
    }

    /// Where the episode went wrong, if it has not succeeded and the task sorts its failures.
    pub(super) fn failure(&self, data: &Data, gripper: f64) -> Option<Failure> {
        if self.done {
            return None;
        }
        self.scenario.failure(data, gripper)
    }

    pub(super) fn expert(&mut self, data: &Data, view: &ExpertView) -> Action {
        self.scenario.expert(data, view)
    }

    pub(super) fn object_position(&self, data: &Data) -> Vector3<f64> {
        self.scenario.object_position(data)
    }
}

/// A start spread outside (0, 1].
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("start spread is {0}, expected 0 < spread ≤ 1 (1: the task's full start ranges)")]
pub struct SpreadError(pub f64);

/// Where an episode starts: the seed its object placement is drawn from, and how much of each
/// task's start ranges those draws span.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    pub seed: u64,
    spread: f64,
}

impl Start {
    /// The task's full start ranges.
    pub fn seed(seed: u64) -> Start {
        Start { seed, spread: 1.0 }
    }

    /// Ranges shrunk to `spread` of their width around their centres, as when an operator
    /// resets the scene near a mark (1: the full ranges).
    pub fn with_spread(seed: u64, spread: f64) -> Result<Start, SpreadError> {
        if spread.is_finite() && spread > 0.0 && spread <= 1.0 {
            Ok(Start { seed, spread })
        } else {
            Err(SpreadError(spread))
        }
    }

    pub fn spread(&self) -> f64 {
        self.spread
    }
}

/// Start-condition draws: [`Rng`] with every range scaled by the start spread.
struct SplitMix {
    rng: Rng,
    spread: f64,
}

impl SplitMix {
    /// Uniform in `centre ± half × spread`.
    fn around(&mut self, centre: f64, half: f64) -> f64 {
        self.rng.around(centre, half * self.spread)
    }
}

/// A free body of the task: where its joint's qpos starts, and its body id.
#[derive(Debug, Clone, Copy, Default)]
struct FreeBody {
    qpos: usize,
    body: usize,
}

impl FreeBody {
    /// Looks up body `name` and its free joint `<name>_free`.
    fn bind(model: &MjModel, name: &str) -> Result<FreeBody, SimError> {
        let joint = format!("{name}_free");
        let j = model
            .name_to_id(MjtObjBase::mjOBJ_JOINT, &joint)
            .ok_or(SimError::Missing { kind: "joint", name: joint })?;
        let body = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .ok_or_else(|| SimError::Missing { kind: "body", name: name.into() })?;
        Ok(FreeBody { qpos: model.jnt_qposadr()[j] as usize, body })
    }

    /// Place the body at `pos`, turned by `yaw` about the vertical, at rest.
    fn set(&self, data: &mut Data, pos: Vector3<f64>, yaw: f64) {
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        data.qpos_mut()[self.qpos..self.qpos + 7]
            .copy_from_slice(&[pos.x, pos.y, pos.z, q.w, q.i, q.j, q.k]);
    }

    fn position(&self, data: &Data) -> Vector3<f64> {
        Vector3::from(data.xpos()[self.body])
    }

    fn rotation(&self, data: &Data) -> UnitQuaternion<f64> {
        let q = data.xquat()[self.body];
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
    }

    /// Heading of the body's local x axis in the table plane.
    fn yaw(&self, data: &Data) -> f64 {
        let x = self.rotation(data) * Vector3::x();
        x.y.atan2(x.x)
    }

    /// Linear speed of the body's origin.
    fn speed(&self, data: &Data) -> f64 {
        let v = data.object_velocity(MjtObjBase::mjOBJ_BODY, self.body, false);
        Vector3::new(v[3], v[4], v[5]).norm()
    }
}

/// Hand speeds of the scripted experts: unhurried, well inside the safety filter's limits.
const EXPERT_SPEED_M_S: f64 = 0.15;
/// On the way down to a grasp the expert slows, as an operator does before contact: each period
/// covers at most this fraction of the distance left. Then a policy that stops one period late
/// overshoots by millimetres, not by a full-speed step (1.5 cm at 10 Hz). Waypoints in free space
/// are passed at full speed: a pause there would look, to a policy, like the pause before closing.
const EXPERT_APPROACH_FRACTION: f64 = 0.5;
const EXPERT_TURN_RAD_S: f64 = 1.0;
/// How long the experts wait for the fingers to close or open.
const GRIP_WAIT_S: f64 = 0.6;

impl ExpertView {
    /// The tool displacement for this period that heads straight for `target` at the expert's speed.
    fn toward(&self, target: Vector3<f64>) -> Vector3<f64> {
        self.capped(target, EXPERT_SPEED_M_S * self.period_s)
    }

    /// [`ExpertView::toward`], slowing down as `target` nears.
    fn approach(&self, target: Vector3<f64>) -> Vector3<f64> {
        let left = (target - self.tcp).norm();
        self.capped(target, (left * EXPERT_APPROACH_FRACTION).min(EXPERT_SPEED_M_S * self.period_s))
    }

    fn capped(&self, target: Vector3<f64>, max_step: f64) -> Vector3<f64> {
        let d = target - self.tcp;
        if d.norm() > max_step {
            d * (max_step / d.norm())
        } else {
            d
        }
    }

    /// Tool pointing down with the fingers closing along the table-plane heading `closing`; of
    /// the two such orientations a half-turn apart, the nearer one. (The fingers slide along the
    /// tool's y axis, which `Rz(h)·Rx(π)` points at heading h − π/2.)
    fn grasp_rotation(&self, closing: f64) -> UnitQuaternion<f64> {
        let heading = closing + std::f64::consts::FRAC_PI_2;
        let down = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let flipped =
            down * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
        if flipped.angle_to(&self.tool_rotation) < down.angle_to(&self.tool_rotation) {
            flipped
        } else {
            down
        }
    }

    /// The rotation for this period toward `goal`, at the expert's turn rate.
    fn turn_to(&self, goal: &UnitQuaternion<f64>) -> Vector3<f64> {
        let rot = (goal * self.tool_rotation.inverse()).scaled_axis();
        let max_rot = EXPERT_TURN_RAD_S * self.period_s;
        if rot.norm() > max_rot {
            rot * (max_rot / rot.norm())
        } else {
            rot
        }
    }

    /// Control periods in `seconds`.
    fn periods(&self, seconds: f64) -> u32 {
        (seconds / self.period_s).ceil() as u32
    }
}

/// The reach-and-grasp every expert starts with: to 10 cm above the grasp point with the
/// fingers turned, straight down onto it, then close and wait for the fingers.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
enum Reach {
    #[default]
    Above,
    Descend,
    Close(u32),
    Holding,
}

impl Reach {
    /// The next action of the reach, or `None` once the object is held.
    fn act(&mut self, view: &ExpertView, grasp: Vector3<f64>, closing: f64) -> Option<Action> {
        let rot = view.turn_to(&view.grasp_rotation(closing));
        let act = |delta, rot, gripper| {
            Some(Action { delta_position_m: delta, delta_rotation_rad: rot, gripper })
        };
        match *self {
            Reach::Above => {
                let target = grasp + Vector3::new(0.0, 0.0, 0.10);
                if (target - view.tcp).norm() < 0.01 && rot.norm() < 0.05 {
                    *self = Reach::Descend;
                }
                act(view.toward(target), rot, 0.0)
            }
            Reach::Descend => {
                if (grasp - view.tcp).norm() < 0.005 {
                    *self = Reach::Close(0);
                }
                act(view.approach(grasp), rot, 0.0)
            }
            Reach::Close(n) => {
                *self = if n + 1 >= view.periods(GRIP_WAIT_S) {
                    Reach::Holding
                } else {
                    Reach::Close(n + 1)
                };
                act(Vector3::zeros(), Vector3::zeros(), 1.0)
            }
            Reach::Holding => None,
        }
    }
}

/// Wrap an angle into (−π, π].
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r - t
    } else {
        r
    }
}
