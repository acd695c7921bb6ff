//! `mcr sim` as a ROS 2 node: the stand-in cell behind the real cell's topics, on a real-time or
//! a lock-step clock.
//!
//! Sensors are published on simulated-time ticks (joint states every physics step at 500 Hz,
//! images at 30 Hz) with header stamps on the simulated clock, anchored to the wall clock when
//! the node starts. On the real-time clock a hold-up of more than a quarter second (the first
//! render, a loaded machine) moves the anchor forward: the world pauses, and stamps stay the wall
//! time at which their state was simulated, as a consumer's stamp-age guard assumes. Each command
//! interface keeps what its real controller keeps: a twist until Servo's incoming-command
//! timeout, a raw joint velocity forever (the forward velocity controller has no timeout), a
//! joint trajectory until its last point's time. With a view (`mcr sim --rerun`) every frame
//! published is drawn with the arm and the task object, which only the stand-in knows.
//!
//! A reset request on the stand-in's own topic places the task's objects from the seed it names
//! and puts the arm back at home, as an operator resetting the real cell does; the clock runs
//! on (stamps never go back), and the new scene is announced with its number, so one run of the
//! node serves any number of episodes.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::Vector3;

use super::{Cell, Drive, SimError, Start, TaskKind};
use crate::config::{ClockMode, SimSetup};
use crate::msg;
use crate::robot::kinematics;
use crate::ros::cell::{
    CellNode, CellNodeSpec, ExpertStep, Inbox, Motion, StandInScene, TrajectoryPoint,
};
use crate::ros::RosError;
use crate::spaces::JOINT_NAMES;
use crate::view::{Frame, Level, StepView, View};

#[derive(Debug, thiserror::Error)]
pub enum SimNodeError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Ros(#[from] RosError),
}

/// What a run of the node did, for its last log line.
#[derive(Debug, Default, Clone)]
pub struct SimNodeStats {
    pub sim_s: f64,
    pub wall_s: f64,
    pub images: u64,
    pub joint_states: u64,
    pub motions: u64,
    pub refused: u64,
    /// Motion and gripper commands that came while a reset had the arm in hand (`reset_hands_on_ms`).
    pub ignored_hands_on: u64,
    pub publish_failed: u64,
    /// Times the real-time clock fell more than a quarter second behind and paused the world.
    pub fell_behind: u64,
    /// Times the wall clock stepped away from the monotonic one and the stamps followed it.
    pub wall_steps: u64,
    /// Resets asked for over ROS.
    pub resets: u64,
    /// In the current scene.
    pub success_at_s: Option<f64>,
}

impl SimNodeStats {
    pub fn summary(&self) -> String {
        format!(
            "simulated {:.1} s in {:.1} s; published {} images, {} joint states ({} publishes failed); {} motion commands ({} refused, {} commands ignored with the arm in hand after a reset); fell behind {} times; followed {} wall-clock steps; {} resets; task {}",
            self.sim_s,
            self.wall_s,
            self.images,
            self.joint_states,
            self.publish_failed,
            self.motions,
            self.refused,
            self.ignored_hands_on,
            self.fell_behind,
            self.wall_steps,
            self.resets,
            self.success_at_s.map_or("not done".into(), |t| format!("succeeded at {t:.1} s"))
        )
    }
}

/// Sensor streams on the simulated clock.
struct Ticks {
    joints_period_s: f64,
    image_period_s: f64,
    expert_period_s: f64,
    next_joints_s: f64,
    next_image_s: f64,
    next_expert_s: f64,
}

struct SimNode<'a> {
    setup: &'a SimSetup,
    cell: Cell,
    ros: CellNode,
    ticks: Ticks,
    /// The wall time of simulated time zero, as an instant and in nanoseconds since the epoch.
    anchor: (Instant, i64),
    active: Active,
    gripper: f64,
    last_joints: Option<msg::JointState>,
    last_image: Option<(msg::Image, msg::CameraInfo)>,
    /// When the last joint state and image went out, for repeating them in lock-step.
    joints_sent: Instant,
    image_sent: Instant,
    stats: SimNodeStats,
    scene: StandInScene,
    /// The scene last announced, and when: a reset's scene is announced once the hands are off.
    scene_said: (u64, Instant),
    /// Simulated time of the scenes before this one (each reset restarts the cell's clock).
    earlier_scenes_s: f64,
    /// Until this simulated time of the scene, a reset has the arm in hand: motion commands
    /// are ignored.
    hands_on_until_s: f64,
    /// Where each frame is drawn with the arm and the task object (`--rerun`).
    view: Option<&'a View>,
}

/// How a run of the node differs from the default.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Stop after this much simulated time.
    pub duration_s: Option<f64>,
    /// Only the robot's topics, none of the stand-in's own (scene, reset, expert).
    pub as_real_cell: bool,
}

/// Run the stand-in node for `task` from `start` until `stop` is set or the options' duration
/// of simulated time has passed.
pub fn run(
    setup: &SimSetup,
    task: TaskKind,
    start: Start,
    domain_id: u16,
    stop: &AtomicBool,
    options: &Options,
    view: Option<&View>,
) -> Result<SimNodeStats, SimNodeError> {
    let duration_s = options.duration_s;
    let c = &setup.config;
    let mut cell = Cell::new(task, &setup.camera, &setup.home)?;
    cell.reset(start);
    let ros = CellNode::create(&CellNodeSpec {
        domain_id,
        node_name: c.ros.node_name.clone(),
        image_topic: c.camera.image_topic.clone(),
        info_topic: c.camera.info_topic.clone(),
        joints_topic: c.joints.topic.clone(),
        twist_topic: c.commands.twist_topic.clone(),
        joint_velocity_topic: c.commands.joint_velocity_topic.clone(),
        trajectory_topic: c.commands.trajectory_topic.clone(),
        pose_topic: c.commands.pose_topic.clone(),
        gripper_topic: c.gripper.command_topic.clone(),
        stand_in_topics: !options.as_real_cell,
    })?;
    let ticks = Ticks {
        joints_period_s: 1.0 / c.joints.rate_hz,
        image_period_s: 1.0 / c.camera.rate_hz,
        expert_period_s: c.clock.lock_step_period_s,
        next_joints_s: 0.0,
        next_image_s: 0.0,
        next_expert_s: 0.0,
    };
    let mut node = SimNode {
        setup,
        cell,
        ros,
        ticks,
        anchor: (Instant::now(), crate::wire::wall_ns()),
        active: Active::Still,
        gripper: 0.0,
        last_joints: None,
        last_image: None,
        joints_sent: Instant::now(),
        image_sent: Instant::now(),
        stats: SimNodeStats::default(),
        scene: StandInScene {
            number: 0,
            task: task.name().into(),
            seed: start.seed,
            spread: start.spread(),
        },
        scene_said: (0, Instant::now()),
        earlier_scenes_s: 0.0,
        hands_on_until_s: 0.0,
        view,
    };
    tracing::info!(
        "stand-in: task {task}, seed {}, start spread {}, {:?} clock, physics step {} ms",
        start.seed,
        start.spread(),
        c.clock.mode,
        node.cell.timestep() * 1e3
    );
    node.announce_scene();
    node.publish_due()?;
    let started = Instant::now();
    let done = |n: &SimNode| {
        stop.load(Ordering::SeqCst) || duration_s.is_some_and(|d| n.simulated_s() >= d - 1e-9)
    };
    let mut last_summary = Instant::now();
    while !done(&node) {
        match c.clock.mode {
            ClockMode::RealTime => node.real_time_tick()?,
            ClockMode::LockStep => node.lock_step_tick()?,
        }
        let (said, at) = node.scene_said;
        if !node.hands_on() && (said != node.scene.number || at.elapsed() >= Duration::from_secs(1))
        {
            node.announce_scene();
        }
        if last_summary.elapsed() >= Duration::from_secs(5) {
            node.fill_stats(started);
            tracing::info!("{}", node.stats.summary());
            last_summary = Instant::now();
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    node.fill_stats(started);
    Ok(node.stats)
}

impl SimNode<'_> {
    fn announce_scene(&mut self) {
        self.ros.publish_scene(&self.scene);
        self.scene_said = (self.scene.number, Instant::now());
    }

    /// Simulated time since the node started, over every scene.
    fn simulated_s(&self) -> f64 {
        self.earlier_scenes_s + self.cell.time()
    }

    fn fill_stats(&mut self, started: Instant) {
        self.stats.sim_s = self.simulated_s();
        self.stats.wall_s = started.elapsed().as_secs_f64();
        self.stats.refused = self.ros.rejected;
        self.stats.publish_failed = self.ros.publish_failed;
    }

    fn stamp_ns(&self) -> i64 {
        self.anchor.1 + (self.cell.time() * 1e9).round() as i64
    }

    fn stamp(&self) -> msg::Time {
        msg::Time::from_nanos(self.stamp_ns())
    }

    /// Take in a reset and the gripper command; return the motion commands, in order.
    fn receive(&mut self, inbox: Inbox) -> Result<Vec<(Motion, Instant)>, SimNodeError> {
        if let Some(seed) = inbox.reset_seed {
            self.reset(seed)?;
        }
        if let Some(g) = inbox.gripper_rad {
            if self.hands_on() {
                self.stats.ignored_hands_on += 1;
            } else {
                self.gripper = (g / self.setup.config.gripper.closed_position_rad).clamp(0.0, 1.0);
            }
        }
        self.stats.motions += inbox.motions.len() as u64;
        Ok(inbox.motions)
    }

    /// The scene of `seed` at this run's spread, the arm at home, and the first readings of it.
    fn reset(&mut self, seed: u64) -> Result<(), SimNodeError> {
        let start = match Start::with_spread(seed, self.scene.spread) {
            Ok(s) => s,
            Err(why) => {
                tracing::warn!("refused a reset to seed {seed}: {why}");
                return Ok(());
            }
        };
        // Simulated time restarts at zero; the anchor moves on by what has passed so that stamps
        // keep increasing and the real-time clock stays caught up. The new scene's first stamp
        // is one timestep after the old scene's last (equal, it would be refused as a repeat).
        let passed = Duration::from_secs_f64(self.cell.time() + self.cell.timestep());
        self.earlier_scenes_s += self.cell.time();
        self.anchor.0 += passed;
        self.anchor.1 += passed.as_nanos() as i64;
        self.cell.reset(start);
        self.active = Active::Still;
        self.hands_on_until_s = self.setup.config.commands.reset_hands_on_ms as f64 * 1e-3;
        self.gripper = 0.0;
        self.stats.success_at_s = None;
        self.stats.resets += 1;
        self.ticks.next_joints_s = 0.0;
        self.ticks.next_image_s = 0.0;
        self.ticks.next_expert_s = 0.0;
        self.scene = StandInScene { number: self.scene.number + 1, seed, ..self.scene.clone() };
        let said = format!(
            "reset: scene {} of task {}, seed {seed}, the arm put home by hand (commands ignored for {} ms)",
            self.scene.number, self.scene.task, self.setup.config.commands.reset_hands_on_ms
        );
        tracing::info!("{said}");
        if let Some(view) = self.view {
            view.event(self.stamp_ns(), Level::Info, said);
        }
        self.publish_due()
    }

    fn step(&mut self, drive: Drive) -> Result<(), SimNodeError> {
        let dt = self.cell.timestep();
        self.cell.physics_step(&drive, self.gripper, dt);
        if self.stats.success_at_s.is_none() && self.cell.success() {
            self.stats.success_at_s = Some(self.cell.time());
            let said = format!(
                "task {} succeeded at {:.2} s simulated",
                self.cell.task().kind(),
                self.cell.time()
            );
            tracing::info!("{said}");
            if let Some(view) = self.view {
                view.event(self.stamp_ns(), Level::Info, said);
            }
        }
        self.publish_due()
    }

    /// Publish the sensor readings (and the expert's action) whose ticks simulated time has reached.
    fn publish_due(&mut self) -> Result<(), SimNodeError> {
        let t = self.cell.time() + 1e-9;
        if t >= self.ticks.next_expert_s {
            let a = self.cell.expert_action(self.ticks.expert_period_s);
            let (p, r) = (a.delta_position_m, a.delta_rotation_rad);
            let step = ExpertStep {
                scene: self.scene.number,
                success: self.cell.success(),
                action: [p.x, p.y, p.z, r.x, r.y, r.z, a.gripper],
            };
            self.ros.publish_expert(&step);
            while self.ticks.next_expert_s <= t {
                self.ticks.next_expert_s += self.ticks.expert_period_s;
            }
        }
        if t >= self.ticks.next_joints_s {
            let m = self.joint_state();
            self.ros.publish_joints(m.clone());
            self.last_joints = Some(m);
            self.joints_sent = Instant::now();
            self.stats.joint_states += 1;
            while self.ticks.next_joints_s <= t {
                self.ticks.next_joints_s += self.ticks.joints_period_s;
            }
        }
        if t >= self.ticks.next_image_s {
            let frame = self.cell.render()?;
            if let Some(view) = self.view {
                self.draw(view, &frame);
            }
            let (image, info) = self.image(frame);
            self.ros.publish_image(image.clone(), info.clone());
            self.last_image = Some((image, info));
            self.image_sent = Instant::now();
            self.stats.images += 1;
            while self.ticks.next_image_s <= t {
                self.ticks.next_image_s += self.ticks.image_period_s;
            }
        }
        Ok(())
    }

    /// Whether a reset has the arm in hand: its commands were (or may have been) made for where
    /// the arm was before.
    fn hands_on(&self) -> bool {
        self.cell.time() < self.hands_on_until_s
    }

    /// `m` takes over from the command in force, unless a reset has the arm in hand.
    fn take_command(&mut self, m: Motion) {
        if self.hands_on() {
            self.stats.ignored_hands_on += 1;
            return;
        }
        let commands = &self.setup.config.commands;
        let timing = CommandTiming {
            servo_timeout_s: commands.servo_timeout_ms as f64 * 1e-3,
            pose_reach_s: commands.pose_reach_ms as f64 * 1e-3,
        };
        self.active =
            Active::from_motion(m, self.cell.time(), &timing, &self.cell.joint_positions());
    }

    /// Real time: catch simulated time up with the wall clock, under the newest command.
    fn real_time_tick(&mut self) -> Result<(), SimNodeError> {
        let inbox = self.ros.take();
        if let Some((m, _)) = self.receive(inbox)?.pop() {
            self.take_command(m);
        }
        self.follow_the_wall_clock(Instant::now(), crate::wire::wall_ns());
        let dt = self.cell.timestep();
        let behind = self.anchor.0.elapsed().as_secs_f64() - self.cell.time();
        let mut steps = (behind / dt).floor() as i64;
        if behind > 0.25 {
            // Rendering or a loaded machine held us up: pause the world rather than race to catch
            // up, and keep the stamps on the wall clock (left behind, every later reading would
            // look stale by the deficit).
            let pause = Duration::from_secs_f64(behind - dt);
            self.anchor.0 += pause;
            self.anchor.1 += pause.as_nanos() as i64;
            self.stats.fell_behind += 1;
            steps = 1;
            if self.stats.fell_behind == 1 || self.stats.fell_behind.is_multiple_of(100) {
                tracing::warn!(
                    "the stand-in is {behind:.2} s behind real time ({} times so far); lock_step mode keeps a slow machine deterministic",
                    self.stats.fell_behind
                );
            }
        }
        for _ in 0..steps.max(0) {
            let drive = self.active.drive_at(self.cell.time());
            self.step(drive)?;
        }
        Ok(())
    }

    /// Stamps are the wall time at which their state is simulated, kept by the monotonic clock
    /// from the anchor. When the wall clock steps away from it (NTP setting the clock, a virtual
    /// machine resumed after a pause, which CLOCK_MONOTONIC does not count), the stamps follow the
    /// wall clock as a driver stamping with its PC's clock does; left on the old anchor, every
    /// reading would look stale (or from the future) to mcr by the step, for the rest of the run.
    fn follow_the_wall_clock(&mut self, mono: Instant, wall_ns: i64) {
        let Some(step_ns) = wall_clock_step(self.anchor, mono, wall_ns) else { return };
        self.anchor.1 += step_ns;
        self.stats.wall_steps += 1;
        tracing::warn!(
            "the wall clock stepped {:+.3} s against the monotonic clock; the stamps follow it{}",
            step_ns as f64 * 1e-9,
            if step_ns < 0 {
                " (back: consumers refuse readings older than their last until it passes)"
            } else {
                ""
            }
        );
    }

    /// Lock-step: one period of simulated time per motion command; between commands the
    /// sensors repeat their last reading at their wall-clock rates, as a paused world would show
    /// (with the same stamps: mcr refuses the repeats, so its configs for this mode allow old
    /// readings).
    fn lock_step_tick(&mut self) -> Result<(), SimNodeError> {
        let inbox = self.ros.take();
        let mut motions = self.receive(inbox)?;
        if motions.is_empty() {
            self.repeat_sensors();
            return Ok(());
        }
        // The gripper command of the same control step follows on its own topic.
        std::thread::sleep(Duration::from_millis(3));
        let inbox = self.ros.take();
        motions.extend(self.receive(inbox)?);
        let dt = self.cell.timestep();
        let n = (self.setup.config.clock.lock_step_period_s / dt).round().max(1.0) as usize;
        for (m, _) in motions {
            self.take_command(m);
            for _ in 0..n {
                let drive = self.active.drive_at(self.cell.time());
                self.step(drive)?;
            }
        }
        Ok(())
    }

    fn repeat_sensors(&mut self) {
        if self.joints_sent.elapsed().as_secs_f64() >= self.ticks.joints_period_s {
            if let Some(m) = self.last_joints.clone() {
                self.ros.publish_joints(m);
                self.joints_sent = Instant::now();
            }
        }
        if self.image_sent.elapsed().as_secs_f64() >= self.ticks.image_period_s {
            if let Some((image, info)) = self.last_image.clone() {
                self.ros.publish_image(image, info);
                self.image_sent = Instant::now();
            }
        }
    }

    fn joint_state(&self) -> msg::JointState {
        let g = &self.setup.config.gripper;
        joint_state(
            &self.cell,
            msg::Header { stamp: self.stamp(), frame_id: String::new() },
            &g.joint_name,
            g.closed_position_rad,
        )
    }

    fn image(&self, frame: crate::spaces::ImageFrame) -> (msg::Image, msg::CameraInfo) {
        let cam = &self.setup.camera;
        let header = msg::Header { stamp: self.stamp(), frame_id: cam.frame_id.clone() };
        (image(frame, header.clone()), camera_info(cam, header))
    }

    /// The cell as of `frame`: the frame, the arm, the gripper, the task object; one step of
    /// the view per frame published.
    fn draw(&self, view: &View, frame: &crate::spaces::ImageFrame) {
        let p = self.cell.task_object_position();
        view.step(StepView {
            step: self.stats.images,
            stamp_ns: self.stamp_ns(),
            frame: Some(Frame::Recorded(frame.clone(), None)),
            joints: Some(self.cell.joint_positions()),
            gripper: Some(self.cell.gripper()),
            object: Some([p.x, p.y, p.z]),
            ..StepView::default()
        });
    }
}

/// The cell's joints as the UR driver publishes them, plus the gripper's knuckle.
pub fn joint_state(
    cell: &Cell,
    header: msg::Header,
    gripper_joint: &str,
    gripper_closed_rad: f64,
) -> msg::JointState {
    let mut name: Vec<String> = JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect();
    name.push(gripper_joint.to_owned());
    let mut position = cell.joint_positions().to_vec();
    position.push(cell.gripper() * gripper_closed_rad);
    let mut velocity = cell.joint_velocities().to_vec();
    velocity.push(0.0);
    msg::JointState { header, name, position, velocity, effort: Vec::new() }
}

/// A rendered frame as realsense2_camera publishes it.
pub fn image(frame: crate::spaces::ImageFrame, header: msg::Header) -> msg::Image {
    msg::Image {
        header,
        height: frame.height,
        width: frame.width,
        encoding: frame.encoding,
        is_bigendian: 0,
        step: frame.step,
        data: frame.data,
    }
}

/// CameraInfo for the stand-in's pinhole camera: the calibration, without distortion.
pub fn camera_info(cam: &crate::config::CameraCalibration, header: msg::Header) -> msg::CameraInfo {
    msg::CameraInfo {
        header,
        height: cam.height,
        width: cam.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        ..Default::default()
    }
}

/// The command in force, on the simulated clock.
#[derive(Debug, Clone, PartialEq)]
enum Active {
    Still,
    /// Servo stops the arm when no twist came for its timeout.
    Twist {
        drive: Drive,
        until_s: f64,
    },
    /// The forward velocity controller keeps its last command, however old.
    Velocity(Drive),
    /// Followed by position from where the arm was on receipt, as the UR driver's
    /// position-commanded joint trajectory controller follows one.
    Trajectory {
        from_s: f64,
        start: [f64; 6],
        points: Vec<TrajectoryPoint>,
    },
}

/// How far the stamps may drift from the wall clock before they are moved to it: well above a
/// clock's slewing over a run, well below what a consumer's stamp guard notices.
const WALL_CLOCK_TOLERANCE_NS: i64 = 20_000_000;

/// By how much the wall clock at `wall_ns` has stepped from the one the anchor (`mono` instant,
/// wall ns at the same moment) implies at `now`, when that is beyond the tolerance.
fn wall_clock_step(anchor: (Instant, i64), now: Instant, wall_ns: i64) -> Option<i64> {
    let implied = anchor.1 + now.saturating_duration_since(anchor.0).as_nanos() as i64;
    let step = wall_ns - implied;
    (step.abs() > WALL_CLOCK_TOLERANCE_NS).then_some(step)
}

/// How long the robot's side carries what: Servo's timeout, a pose target's reach.
struct CommandTiming {
    servo_timeout_s: f64,
    pose_reach_s: f64,
}

impl Active {
    /// `m` arriving at `now_s` with the arm at `joints`.
    fn from_motion(m: Motion, now_s: f64, timing: &CommandTiming, joints: &[f64; 6]) -> Active {
        match m {
            Motion::Twist { linear, angular } => Active::Twist {
                drive: Drive::Twist {
                    linear: Vector3::from(linear),
                    angular: Vector3::from(angular),
                },
                until_s: now_s + timing.servo_timeout_s,
            },
            Motion::JointVelocities(v) => Active::Velocity(Drive::JointVelocities(v)),
            Motion::Trajectory(points) => {
                Active::Trajectory { from_s: now_s, start: *joints, points }
            }
            // The twist that reaches the target from where the flange is in the reach time, then
            // nothing: the arm stays at the target.
            Motion::Pose(target) => {
                let flange = kinematics::forward(joints);
                let linear =
                    (target.translation.vector - flange.translation.vector) / timing.pose_reach_s;
                let angular = (target.rotation * flange.rotation.inverse()).scaled_axis()
                    / timing.pose_reach_s;
                Active::Twist {
                    drive: Drive::Twist { linear, angular },
                    until_s: now_s + timing.pose_reach_s,
                }
            }
        }
    }

    /// The drive at simulated time `t_s`. A trajectory is a cubic in each joint between its
    /// points (positions and velocities, from where the arm was at the first point's velocity);
    /// past the last point the arm is held at it.
    fn drive_at(&self, t_s: f64) -> Drive {
        match self {
            Active::Still => Drive::STILL,
            Active::Twist { drive, until_s } => {
                if t_s < *until_s {
                    *drive
                } else {
                    Drive::STILL
                }
            }
            Active::Velocity(drive) => *drive,
            Active::Trajectory { from_s, start, points } => {
                let tau = t_s - from_s;
                // Past the last point (at once, for one point at time 0), the controller holds
                // the last point's positions, wherever the arm is.
                let Some(k) = points.iter().position(|p| p.time_from_start_s > tau) else {
                    return points
                        .last()
                        .map_or(Drive::STILL, |p| Drive::JointPositions(p.positions));
                };
                let next = &points[k];
                let (t0, p0, v0) = match k {
                    0 => (0.0, *start, next.velocities),
                    _ => (
                        points[k - 1].time_from_start_s,
                        points[k - 1].positions,
                        points[k - 1].velocities,
                    ),
                };
                let dt = next.time_from_start_s - t0;
                let s = ((tau - t0) / dt).clamp(0.0, 1.0);
                let (h00, h10, h01, h11) = (
                    2.0 * s.powi(3) - 3.0 * s * s + 1.0,
                    s.powi(3) - 2.0 * s * s + s,
                    -2.0 * s.powi(3) + 3.0 * s * s,
                    s.powi(3) - s * s,
                );
                Drive::JointPositions(std::array::from_fn(|i| {
                    h00 * p0[i]
                        + h10 * dt * v0[i]
                        + h01 * next.positions[i]
                        + h11 * dt * next.velocities[i]
                }))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TIMING: CommandTiming = CommandTiming { servo_timeout_s: 0.25, pose_reach_s: 0.1 };

    #[test]
    fn a_wall_clock_step_is_followed_and_slewing_is_not() {
        let t0 = Instant::now();
        let anchor = (t0, 1_000_000_000_000);
        let now = t0 + Duration::from_secs(3);
        let implied = anchor.1 + 3_000_000_000;
        assert_eq!(wall_clock_step(anchor, now, implied), None);
        assert_eq!(wall_clock_step(anchor, now, implied + 5_000_000), None, "5 ms of slew");
        // A VM paused for 17.5 s: the wall clock is that far ahead of the monotonic one.
        assert_eq!(wall_clock_step(anchor, now, implied + 17_500_000_000), Some(17_500_000_000));
        assert_eq!(wall_clock_step(anchor, now, implied - 1_000_000_000), Some(-1_000_000_000));
    }

    #[test]
    fn each_interface_keeps_what_its_controller_keeps() {
        let here = [0.1, -1.4, 1.5, -1.6, -1.57, 0.2];
        let twist = Active::from_motion(
            Motion::Twist { linear: [0.1, 0.0, 0.0], angular: [0.0; 3] },
            1.0,
            &TIMING,
            &here,
        );
        assert_ne!(twist.drive_at(1.2), Drive::STILL);
        assert_eq!(twist.drive_at(1.3), Drive::STILL, "Servo's timeout");
        let raw = Active::from_motion(
            Motion::JointVelocities([0.0, 0.0, 0.0, 0.0, 0.0, 0.3]),
            1.0,
            &TIMING,
            &here,
        );
        assert_eq!(
            raw.drive_at(1000.0),
            Drive::JointVelocities([0.0, 0.0, 0.0, 0.0, 0.0, 0.3]),
            "a raw velocity never times out"
        );
        // A trajectory is followed by position: along the line at 0.2 rad/s for a period, then
        // the ramp to rest where its last point is.
        let points = |t: &msg::JointTrajectory| {
            t.points
                .iter()
                .map(|p| TrajectoryPoint {
                    time_from_start_s: p.time_from_start.as_secs_f64(),
                    positions: std::array::from_fn(|i| p.positions[i]),
                    velocities: std::array::from_fn(|i| p.velocities[i]),
                })
                .collect()
        };
        let traj = Active::from_motion(
            Motion::Trajectory(points(&crate::control::trajectory(&here, &[0.2; 6], 0.1, 2.0))),
            1.0,
            &TIMING,
            &here,
        );
        let Drive::JointPositions(q) = traj.drive_at(1.05) else { panic!("positions") };
        assert!((q[0] - (here[0] + 0.01)).abs() < 1e-9, "half a period at 0.2 rad/s: {q:?}");
        let Drive::JointPositions(q) = traj.drive_at(1.1999) else { panic!("positions") };
        assert!((q[0] - (here[0] + 0.03)).abs() < 1e-4, "at rest where the ramp ends: {q:?}");
        let last =
            crate::control::trajectory(&here, &[0.2; 6], 0.1, 2.0).points[1].positions.clone();
        assert_eq!(
            traj.drive_at(1.2001),
            Drive::JointPositions(std::array::from_fn(|i| last[i])),
            "held at the last point past it"
        );
        // A hold at a position away from the arm drives it there, as the real controller would:
        // why a hold must be built from where the arm is.
        let away = [here[0] + 0.2, here[1], here[2], here[3], here[4], here[5]];
        let hold = Active::from_motion(
            Motion::Trajectory(points(&crate::control::trajectory(&away, &[0.0; 6], 0.1, 2.0))),
            1.0,
            &TIMING,
            &here,
        );
        let Drive::JointPositions(q) = hold.drive_at(1.0999) else { panic!("positions") };
        assert!((q[0] - away[0]).abs() < 1e-3, "{q:?}");
        assert_eq!(hold.drive_at(5.0), Drive::JointPositions(away), "and held there");
        // One point at time 0: the controller's reference is the point at once.
        let mut now = points(&crate::control::trajectory(&away, &[0.0; 6], 0.1, 2.0));
        now[0].time_from_start_s = 0.0;
        let at_once = Active::from_motion(Motion::Trajectory(now), 1.0, &TIMING, &here);
        assert_eq!(at_once.drive_at(1.0), Drive::JointPositions(away));
        // A pose target 1 cm along x: reached in 0.1 s, then held.
        let flange = kinematics::forward(&here);
        let target = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(flange.translation.vector + Vector3::new(0.01, 0.0, 0.0)),
            flange.rotation,
        );
        let pose = Active::from_motion(Motion::Pose(target), 1.0, &TIMING, &here);
        let Drive::Twist { linear, angular } = pose.drive_at(1.05) else {
            panic!("a twist towards the target")
        };
        assert!(
            (linear - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-9 && angular.norm() < 1e-9,
            "{linear} {angular}"
        );
        assert_eq!(pose.drive_at(1.1001), Drive::STILL, "held at the target");
    }
}
