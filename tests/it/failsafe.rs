//! Fault injection against the stand-in over real DDS: what the arm does when `mcr` is
//! `kill -9`ed mid-motion, when the actor panics or stalls, when the ROS thread dies, and when
//! a signal ends teleop. The scripted operator (`mcr teleop --operator scripted`) drives the
//! stand-in on its real-time clock, which honours what each real controller does when commands
//! stop; a second DDS node in this process watches the joint states and the commands.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mcr::msg;
use mcr::robot::kinematics;
use mcr::ros::{new_node, subscribe, subscription_qos};
use mcr::wire::wall_ns;
use nalgebra::Vector3;

use super::common::in_private_netns;
use super::teleop::{config, keyboard_teleop, scripted_teleop, StandIn, Terminal};

const TWIST: &str = "/servo_node/delta_twist_cmds";
const TRAJECTORY: &str = "/scaled_joint_trajectory_controller/joint_trajectory";
const RAW_VELOCITY: &str = "/forward_velocity_controller/commands";
const POSE: &str = "/cartesian_motion_controller/target_frame";
const GRIPPER: &str = "/gripper_position_controller/commands";

/// What the watcher saw, each with its arrival on the wall clock.
#[derive(Default)]
pub struct Seen {
    flange: Vec<(i64, Vector3<f64>)>,
    /// Twist commands: (arrival, |linear| + |angular|).
    pub twists: Vec<(i64, f64)>,
    /// Gripper commands' arrivals.
    gripper: Vec<i64>,
    commands: usize,
    /// Joint states: (arrival, header stamp, the arm's joints).
    joints: Vec<(i64, i64, [f64; 6])>,
}

impl Seen {
    /// Over the joint states that arrived in [from, to): the fastest any joint moved over 0.1 s
    /// of their stamps (one control period: the physics' own jitter averages out), in rad/s, and
    /// the stamp time from the first such motion to the last.
    pub fn joint_motion_between(&self, from: i64, to: i64) -> (f64, f64) {
        const WINDOW_NS: i64 = 100_000_000;
        let states: Vec<_> = self
            .joints
            .iter()
            .filter(|(t, _, _)| (from..to).contains(t))
            .map(|(_, s, q)| (*s, *q))
            .collect();
        let (mut fastest, mut first_move, mut last_move) = (0.0f64, None, None);
        let mut j = 0;
        for (i, (s0, q0)) in states.iter().enumerate() {
            j = j.max(i);
            while j < states.len() && states[j].0 < s0 + WINDOW_NS {
                j += 1;
            }
            let Some((s1, q1)) = states.get(j) else { break };
            let dt = (s1 - s0) as f64 * 1e-9;
            let speed = (0..6).map(|k| (q1[k] - q0[k]).abs() / dt).fold(0.0, f64::max);
            fastest = fastest.max(speed);
            if speed > 0.01 {
                first_move.get_or_insert(*s0);
                last_move = Some(*s1);
            }
        }
        let seconds = match (first_move, last_move) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => 0.0,
        };
        (fastest, seconds)
    }

    /// For each joint state, its arrival on the wall clock minus its header stamp, seconds.
    pub fn stamp_lags_s(&self) -> Vec<f64> {
        self.joints.iter().map(|(t, s, _)| (t - s) as f64 * 1e-9).collect()
    }

    /// The flange positions that arrived in [from, to) (wall ns).
    fn flange_between(&self, from: i64, to: i64) -> Vec<Vector3<f64>> {
        self.flange.iter().filter(|(t, _)| (from..to).contains(t)).map(|(_, p)| *p).collect()
    }

    /// How far the flange travelled within [from, to).
    fn travel(&self, from: i64, to: i64) -> f64 {
        let p = self.flange_between(from, to);
        match (p.first(), p.last()) {
            (Some(a), Some(b)) => (b - a).norm(),
            _ => f64::NAN,
        }
    }
}

/// The command topic besides Servo's that the watcher counts.
enum Other {
    None,
    Trajectory(ros2_client::Subscription<msg::JointTrajectory>),
    Pose(ros2_client::Subscription<msg::PoseStamped>),
    Velocity(ros2_client::Subscription<msg::Float64MultiArray>),
}

/// A DDS node in this process recording joint states and the command topic.
pub struct Watch {
    stop: Arc<AtomicBool>,
    seen: Arc<Mutex<Seen>>,
    thread: std::thread::JoinHandle<()>,
}

impl Watch {
    pub fn start(domain: u16, command_topic: &'static str) -> Watch {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let seen = Arc::new(Mutex::new(Seen::default()));
        let shared = Arc::clone(&seen);
        let thread = std::thread::spawn(move || {
            let (_ctx, mut node) = new_node(domain, "mcr_failsafe_watch").expect("node");
            let joints = subscribe::<msg::JointState>(
                &mut node,
                "/joint_states",
                subscription_qos(mcr::config::QosChoice::BestEffort),
            )
            .expect("joints");
            let reliable = || {
                subscription_qos(mcr::config::QosChoice::Reliable)
                    .history(ros2_client::qos::History::KeepLast { depth: 100 })
            };
            let twists =
                subscribe::<msg::TwistStamped>(&mut node, TWIST, reliable()).expect("twists");
            let gripper = subscribe::<msg::Float64MultiArray>(&mut node, GRIPPER, reliable())
                .expect("gripper");
            let other = match command_topic {
                TWIST => Other::None,
                TRAJECTORY => Other::Trajectory(
                    subscribe(&mut node, command_topic, reliable()).expect("trajectories"),
                ),
                POSE => {
                    Other::Pose(subscribe(&mut node, command_topic, reliable()).expect("poses"))
                }
                _ => Other::Velocity(
                    subscribe(&mut node, command_topic, reliable()).expect("velocities"),
                ),
            };
            while !flag.load(Ordering::SeqCst) {
                let mut seen = shared.lock().expect("watch lock");
                while let Ok(Some((m, _))) = joints.take() {
                    if m.position.len() >= 6 {
                        let q: [f64; 6] = std::array::from_fn(|i| m.position[i]);
                        seen.flange.push((wall_ns(), kinematics::forward(&q).translation.vector));
                        seen.joints.push((wall_ns(), m.header.stamp.as_nanos(), q));
                    }
                }
                while let Ok(Some((m, _))) = twists.take() {
                    let (l, a) = (m.twist.linear, m.twist.angular);
                    seen.twists.push((
                        wall_ns(),
                        (l.x.abs() + l.y.abs() + l.z.abs()) + (a.x.abs() + a.y.abs() + a.z.abs()),
                    ));
                    seen.commands += 1;
                }
                while let Ok(Some(_)) = gripper.take() {
                    seen.gripper.push(wall_ns());
                }
                match &other {
                    Other::Trajectory(t) => {
                        while let Ok(Some(_)) = t.take() {
                            seen.commands += 1;
                        }
                    }
                    Other::Velocity(v) => {
                        while let Ok(Some(_)) = v.take() {
                            seen.commands += 1;
                        }
                    }
                    Other::Pose(p) => {
                        while let Ok(Some(_)) = p.take() {
                            seen.commands += 1;
                        }
                    }
                    Other::None => {}
                }
                drop(seen);
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        Watch { stop, seen, thread }
    }

    /// Commands seen so far, and how far the flange moved in the last `window`.
    fn progress(&self, window: Duration) -> (usize, f64) {
        let seen = self.seen.lock().expect("watch lock");
        let now = wall_ns();
        (seen.commands, seen.travel(now - window.as_nanos() as i64, now))
    }

    pub fn finish(self) -> Seen {
        self.stop.store(true, Ordering::SeqCst);
        self.thread.join().expect("watcher");
        std::mem::take(&mut *self.seen.lock().expect("watch lock"))
    }
}

/// The teleop config on `interface` (with `extra` lines in [output]), real-time stand-in stamps.
fn teleop_config(
    dir: &Path,
    domain: u16,
    interface: &str,
    topic: &str,
    extra: &str,
) -> std::path::PathBuf {
    let (interface, topic, extra) = (interface.to_owned(), topic.to_owned(), extra.to_owned());
    config(dir, "teleop.toml", domain, move |t| {
        t.replace("threads = 2", "threads = 1")
            .replace("interface = \"twist\"", &format!("interface = \"{interface}\"\n{extra}"))
            .replace("topic = \"/servo_node/delta_twist_cmds\"", &format!("topic = \"{topic}\""))
    })
}

pub fn wait_exit(child: &mut Child, timeout: Duration) -> std::process::ExitStatus {
    let started = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("wait") {
            return s;
        }
        if started.elapsed() > timeout {
            let _ = child.kill();
            panic!("the process did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Kill `mcr` with SIGKILL once the arm moves; return the flange's travel after the deadman
/// horizon (plus transport slack) and before it.
fn kill_nine_mid_motion(
    domain: u16,
    interface: &str,
    topic: &'static str,
    extra: &str,
) -> (f64, f64, String) {
    let dir = tempfile::tempdir().expect("tempdir");
    let sim = StandIn::start_with(dir.path(), domain, 1, "real_time");
    let watch = Watch::start(domain, topic);
    let config = teleop_config(dir.path(), domain, interface, topic, extra);
    let mut teleop = scripted_teleop(dir.path(), &config, 1, None);
    // Kill once the expert is on its way over to the block, in the open: later it descends, and
    // the table would stop a raw velocity command as well. Discovery and start-up take a second
    // or several, depending on the machine's load.
    let started = Instant::now();
    loop {
        let (commands, travel) = watch.progress(Duration::from_millis(300));
        if teleop.try_wait().expect("wait").is_some() {
            panic!(
                "teleop ended before the watcher saw it move the arm ({commands} commands, {:.1} mm in the last 0.3 s):\n{}",
                travel * 1e3,
                std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default()
            );
        }
        if commands > 10 && travel > 0.005 {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "the arm never moved:\n{}",
            std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // At once: the expert is accelerating away from home then, and its last command is a moving
    // one (later it slows over the block, and a raw velocity's hazard would be a crawl).
    let killed_at = wall_ns();
    Command::new("kill").args(["-KILL", &teleop.id().to_string()]).status().expect("kill");
    let _ = teleop.wait();
    std::thread::sleep(Duration::from_millis(1500));
    let seen = watch.finish();
    sim.stop();
    let log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();
    assert!(seen.commands > 10, "only {} commands seen:\n{log}", seen.commands);
    let recent = seen.travel(killed_at - 600_000_000, killed_at);
    let after = seen.travel(killed_at + 450_000_000, killed_at + 1_450_000_000);
    println!("{interface}: flange moved {:.1} mm in the 0.6 s before kill -9, {:.2} mm from 0.45 s to 1.45 s after", recent * 1e3, after * 1e3);
    (recent, after, log)
}

#[test]
fn kill_nine_mid_motion_leaves_a_trajectory_arm_at_rest_and_shows_the_raw_velocity_hazard() {
    if !in_private_netns("failsafe::kill_nine_mid_motion_leaves_a_trajectory_arm_at_rest_and_shows_the_raw_velocity_hazard") {
        return;
    }
    // joint_trajectory: every command ends at rest 2 periods (200 ms) after it was sent.
    let (before, after, log) = kill_nine_mid_motion(61, "joint_trajectory", TRAJECTORY, "");
    assert!(
        before > 0.005,
        "the arm was not moving when killed ({:.1} mm in 0.6 s):\n{log}",
        before * 1e3
    );
    assert!(
        after < 0.001,
        "the arm kept moving {:.2} mm after mcr was killed under joint_trajectory:\n{log}",
        after * 1e3
    );
    assert!(
        log.contains("ends at rest 200 ms after"),
        "the deadman horizon was not logged:\n{log}"
    );

    // A raw velocity controller keeps the last command forever: the hazard the config refuses
    // unless an outside timeout is named (here it is named, and nothing enforces it).
    let (before, after, log) =
        kill_nine_mid_motion(62, "joint_velocity", RAW_VELOCITY, "external_timeout_ms = 100");
    assert!(before > 0.005, "the arm was not moving when killed:\n{log}");
    assert!(after > 0.005, "a raw velocity command should keep the arm moving after kill -9 (the hazard); it moved {:.2} mm", after * 1e3);
}

#[test]
fn a_raw_velocity_config_without_an_outside_timeout_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = teleop_config(dir.path(), 60, "joint_velocity", RAW_VELOCITY, "");
    let out = Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(["teleop", "--operator", "scripted", "--task", "lift", "--episodes", "1", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(dir.path().join("demos"))
        .stdin(Stdio::null())
        .output()
        .expect("runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started a raw velocity controller with no deadman");
    assert!(
        stderr.contains("output.external_timeout_ms") && stderr.contains("joint_trajectory"),
        "{stderr}"
    );
}

/// Run scripted teleop on Servo twists against the real-time stand-in, with `fault` armed, and
/// send `signal` after the given time if it is still running, then again every 20 ms until it
/// exits (an operator pressing Ctrl-C again while it stops: none of them may kill it before its
/// episode is closed); returns (exit status, watcher, log, the run's folder).
fn run_scripted(
    domain: u16,
    fault: Option<&str>,
    signal: Option<(&str, Duration)>,
    timeout: Duration,
) -> (std::process::ExitStatus, Seen, String, tempfile::TempDir) {
    let dir = tempfile::tempdir().expect("tempdir");
    let sim = StandIn::start_with(dir.path(), domain, 1, "real_time");
    let watch = Watch::start(domain, TWIST);
    let config = teleop_config(dir.path(), domain, "twist", TWIST, "");
    let mut teleop = scripted_teleop(dir.path(), &config, 1, fault);
    if let Some((signal, after)) = signal {
        std::thread::sleep(after);
        let (pid, deadline) = (teleop.id().to_string(), Instant::now() + timeout);
        while teleop.try_wait().expect("wait").is_none() && Instant::now() < deadline {
            Command::new("kill").args([signal, &pid]).stderr(Stdio::null()).status().expect("kill");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let status = wait_exit(&mut teleop, timeout);
    std::thread::sleep(Duration::from_millis(800));
    let seen = watch.finish();
    sim.stop();
    let log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();
    (status, seen, log, dir)
}

#[test]
fn a_panicking_actor_ends_in_a_sent_zero_a_closed_episode_and_a_failure_exit() {
    if !in_private_netns(
        "failsafe::a_panicking_actor_ends_in_a_sent_zero_a_closed_episode_and_a_failure_exit",
    ) {
        return;
    }
    let (status, seen, log, dir) =
        run_scripted(63, Some("actor-panic:25"), None, Duration::from_secs(60));
    assert!(!status.success(), "a panic must exit non-zero:\n{log}");
    assert!(log.contains("panicked") && log.contains("injected fault"), "{log}");
    assert!(seen.twists.iter().any(|(_, m)| *m > 0.0), "the expert never moved the arm:\n{log}");
    let last = seen.twists.last().expect("twists");
    assert_eq!(last.1, 0.0, "the last command after the panic must be a zero twist:\n{log}");
    // The episode was closed properly, without a verdict.
    let episode = mcr::record::Episode::open(&dir.path().join("demos/lift_000.mcap"))
        .unwrap_or_else(|e| panic!("{e}\n{log}"));
    assert_eq!(episode.meta.success, None);
}

#[test]
fn a_two_second_stall_stops_the_arm_and_its_late_action_is_not_sent() {
    if !in_private_netns(
        "failsafe::a_two_second_stall_stops_the_arm_and_its_late_action_is_not_sent",
    ) {
        return;
    }
    let (status, seen, log, _dir) = run_scripted(
        64,
        Some("actor-stall:40:2000"),
        Some(("-TERM", Duration::from_secs(9))),
        Duration::from_secs(20),
    );
    assert!(status.success(), "{log}");
    // The stall is the longest gap between commands.
    let (gap_from, gap_to) = seen
        .twists
        .windows(2)
        .map(|w| (w[0].0, w[1].0))
        .max_by_key(|(a, b)| b - a)
        .expect("twists");
    let gap_s = (gap_to - gap_from) as f64 * 1e-9;
    println!("longest silence {gap_s:.2} s");
    assert!(gap_s > 1.8, "no stall seen (longest gap {gap_s:.2} s):\n{log}");
    // Servo's 250 ms timeout: at rest from then on, during the rest of the silence.
    let during = seen.travel(gap_from + 450_000_000, gap_to);
    assert!(during < 0.001, "the arm moved {:.2} mm during the stall", during * 1e3);
    assert!(
        log.contains("once the actor had answered"),
        "the stale action was not refused:\n{log}"
    );
}

#[test]
fn a_dead_ros_thread_is_noticed_said_and_exited() {
    if !in_private_netns("failsafe::a_dead_ros_thread_is_noticed_said_and_exited") {
        return;
    }
    let started = Instant::now();
    // Mid-episode: the scripted lift is done about 4.5 s after discovery.
    let (status, seen, log, _dir) =
        run_scripted(65, Some("ros-thread-panic:3500"), None, Duration::from_secs(40));
    assert!(!status.success(), "{log}");
    // Said twice: in the log when the loop notices, and as the error it exits with.
    assert!(
        log.matches("the ROS thread stopped: nothing more reaches the robot").count() >= 2,
        "{log}"
    );
    assert!(!log.contains("stale image"), "the loop blamed the camera:\n{log}");
    assert!(started.elapsed() < Duration::from_secs(30));
    // With the thread gone nothing more is sent; Servo's timeout has the arm at rest.
    let last = seen.twists.last().expect("twists").0;
    let after = seen.travel(last + 450_000_000, last + 800_000_000);
    assert!(after.is_nan() || after < 0.001, "moved {:.2} mm after the last command", after * 1e3);
}

#[test]
fn sigterm_and_sighup_end_teleop_with_a_zero_and_a_closed_episode() {
    if !in_private_netns("failsafe::sigterm_and_sighup_end_teleop_with_a_zero_and_a_closed_episode")
    {
        return;
    }
    for (domain, signal) in [(66, "-TERM"), (67, "-HUP")] {
        // Mid-episode: the scripted lift is done about 4.5 s after discovery.
        let (status, seen, log, dir) = run_scripted(
            domain,
            None,
            Some((signal, Duration::from_secs(4))),
            Duration::from_secs(20),
        );
        assert!(status.success(), "{signal}: {log}");
        assert!(seen.twists.iter().any(|(_, m)| *m > 0.0), "{signal}: the arm never moved:\n{log}");
        assert_eq!(
            seen.twists.last().map(|t| t.1),
            Some(0.0),
            "{signal}: the last command is not a zero:\n{log}"
        );
        let episode = mcr::record::Episode::open(&dir.path().join("demos/lift_000.mcap"))
            .unwrap_or_else(|e| panic!("{signal}: {e}\n{log}"));
        assert_eq!(episode.meta.success, None, "{signal}: an interrupted episode has no verdict");
        assert!(
            episode.actions().expect("actions").len() > 20,
            "{signal}: the episode lost its steps"
        );
    }
}

#[test]
fn an_emergency_stop_with_the_flange_outside_the_box_sends_zeros_and_nothing_to_the_gripper() {
    if !in_private_netns("failsafe::an_emergency_stop_with_the_flange_outside_the_box_sends_zeros_and_nothing_to_the_gripper") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // A box whose top is 19 cm below the home flange: holding still is then a move back into it,
    // which is what a latched stop must not send.
    let workspace = dir.path().join("workspace.toml");
    std::fs::write(
        &workspace,
        "min_m = [-0.80, -0.80, 0.02]\nmax_m = [0.80, 0.80, 0.30]\ntool_length_m = 0.165\n",
    )
    .expect("workspace");
    let sim = StandIn::start_with(dir.path(), 68, 1, "real_time");
    let watch = Watch::start(68, TWIST);
    let ws = workspace.display().to_string();
    let config = config(dir.path(), "teleop.toml", 68, move |t| {
        let calib = super::common::repo().join("calib/workspace.toml").display().to_string();
        t.replace("threads = 2", "threads = 1").replace(&calib, &ws)
    });
    let log = dir.path().join("teleop.log");
    let term = Terminal::start("estop", &keyboard_teleop(dir.path(), &config, 1));
    term.wait_for("streams: fresh", Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(1000));
    let pressed = wall_ns();
    term.key("e", 1500);
    let screen = term.screen();
    let stopped_at = wall_ns();
    term.key("C-c", 0);
    term.wait_exit(Duration::from_secs(20));
    let seen = watch.finish();
    sim.stop();
    let log = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(screen.contains("EMERGENCY STOP"), "{screen}");
    // Before the stop the hold pulls the flange towards the box (the motion the stop must end)…
    assert!(
        seen.twists.iter().any(|(t, m)| *t < pressed && *m > 1e-6),
        "no move into the box before the stop:\n{log}"
    );
    // …after it, once the key has reached the loop, every command is exactly zero and the
    // gripper hears nothing.
    let settle = pressed + 300_000_000;
    let after: Vec<f64> = seen
        .twists
        .iter()
        .filter(|(t, _)| (settle..stopped_at).contains(t))
        .map(|(_, m)| *m)
        .collect();
    assert!(after.len() >= 8, "only {} commands during the stop:\n{log}", after.len());
    assert!(after.iter().all(|m| *m == 0.0), "a latched stop sent motion: {after:?}\n{log}");
    assert!(
        seen.gripper.iter().any(|t| *t < pressed),
        "the gripper heard nothing before the stop either: the check proves nothing"
    );
    let late: Vec<_> = seen.gripper.iter().filter(|t| (settle..stopped_at).contains(*t)).collect();
    assert!(late.is_empty(), "{} gripper commands during the stop", late.len());
}

/// Under `interface`, every hold is a position to hold: it must be where the arm is now. The
/// stand-in's reset is the test's hand on the arm: while mcr is latched, the arm jumps home (as
/// freedrive or a protective stop and recovery would move it), and neither the holds nor the
/// final command at exit may drive it back. (The stand-in ignores commands for
/// `reset_hands_on_ms` after the reset, so a hold already on its way when the arm jumped does not
/// count against mcr: every hold after that was sent with the arm's new pose to hand.)
fn latched_then_moved(domain: u16, interface: &str, topic: &'static str) {
    let dir = tempfile::tempdir().expect("tempdir");
    let sim = StandIn::start_with(dir.path(), domain, 1, "real_time");
    let watch = Watch::start(domain, topic);
    let config = teleop_config(dir.path(), domain, interface, topic, "");
    let log = dir.path().join("teleop.log");
    let term = Terminal::start(
        if interface == "pose" { "estop-moved-pose" } else { "estop-moved-trajectory" },
        &keyboard_teleop(dir.path(), &config, 1),
    );
    term.wait_for("streams: fresh", Duration::from_secs(30));
    // Up, away from home: +z for 1.5 s at 0.1 m/s.
    term.hold("r", Duration::from_millis(1500));
    std::thread::sleep(Duration::from_millis(500));
    term.key("e", 800);
    assert!(term.screen().contains("EMERGENCY STOP"), "{}", term.screen());
    let mut hand = mcr::ros::cell::StandInFeed::open(domain, "mcr_failsafe_hand").expect("feed");
    std::thread::sleep(Duration::from_millis(1000));
    let moved_at = wall_ns();
    hand.request_reset(7).expect("reset");
    // Latched for 2 s after the move, then quit: the final command goes out too.
    std::thread::sleep(Duration::from_millis(2000));
    term.key("C-c", 0);
    term.wait_exit(Duration::from_secs(20));
    std::thread::sleep(Duration::from_millis(1000));
    let seen = watch.finish();
    sim.stop();
    let log = std::fs::read_to_string(&log).unwrap_or_default();
    let before = seen.flange_between(moved_at - 300_000_000, moved_at);
    let after = seen.flange_between(moved_at, i64::MAX);
    let Some(old) = before.last() else {
        panic!("{interface}: no joint states before the move:\n{log}")
    };
    // The jump: the farthest the arm got from the old pose in the half second after the reset.
    let away: Vec<f64> = after.iter().map(|p| (p - old).norm()).collect();
    let settle = seen.flange_between(moved_at, moved_at + 500_000_000).len().min(away.len());
    let (peak, jump) = away[..settle].iter().enumerate().fold((0, 0.0f64), |best, (i, d)| {
        if *d > best.1 {
            (i, *d)
        } else {
            best
        }
    });
    assert!(
        jump > 0.05,
        "{interface}: the arm moved only {:.1} mm: the check proves nothing\n{log}",
        jump * 1e3
    );
    let back = away[peak..].iter().map(|d| jump - d).fold(0.0f64, f64::max);
    println!("{interface}: moved {:.1} mm while latched; afterwards at most {:.2} mm back towards the old pose", jump * 1e3, back * 1e3);
    assert!(
        back < 0.002,
        "{interface}: the arm went {:.1} mm back towards where it was before the move:\n{log}",
        back * 1e3
    );
    assert!(seen.commands > 10, "{interface}: only {} commands seen:\n{log}", seen.commands);
}

#[test]
fn a_latched_stop_holds_where_the_arm_is_after_it_was_moved_not_where_it_was() {
    if !in_private_netns(
        "failsafe::a_latched_stop_holds_where_the_arm_is_after_it_was_moved_not_where_it_was",
    ) {
        return;
    }
    latched_then_moved(69, "joint_trajectory", TRAJECTORY);
    latched_then_moved(71, "pose", POSE);
}

#[test]
fn teleop_beside_an_unrecovered_part_file_keeps_it_and_a_kill_nine_loses_at_most_the_last_second() {
    if !in_private_netns("failsafe::teleop_beside_an_unrecovered_part_file_keeps_it_and_a_kill_nine_loses_at_most_the_last_second") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // What a session killed mid-episode left, which its error told the operator to recover.
    let demos = dir.path().join("demos");
    std::fs::create_dir_all(&demos).expect("mkdir");
    let left = demos.join("lift_000.mcap.part");
    let left_bytes: Vec<u8> = (0..100_000u32).map(|i| (i * 7 % 251) as u8).collect();
    std::fs::write(&left, &left_bytes).expect("write");
    let sim = StandIn::start_with(dir.path(), 70, 1, "real_time");
    let config = teleop_config(dir.path(), 70, "twist", TWIST, "");
    let mut teleop = scripted_teleop(dir.path(), &config, 1, None);
    let part = demos.join("lift_001.mcap.part");
    let started = Instant::now();
    while !part.exists() {
        assert!(
            teleop.try_wait().expect("wait").is_none(),
            "teleop ended:\n{}",
            std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default()
        );
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no episode started:\n{}",
            std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let recording_from = wall_ns();
    std::thread::sleep(Duration::from_millis(4000));
    let killed_at = wall_ns();
    Command::new("kill").args(["-KILL", &teleop.id().to_string()]).status().expect("kill");
    let _ = teleop.wait();
    sim.stop();
    let log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();
    assert_eq!(
        std::fs::read(&left).expect("the old .part is still there"),
        left_bytes,
        "the old .part was changed:\n{log}"
    );
    let fixed = dir.path().join("recovered.mcap");
    let said = super::common::mcr_ok(&[
        "inspect",
        part.to_str().expect("utf-8"),
        "--recover",
        fixed.to_str().expect("utf-8"),
    ]);
    let episode = mcr::record::Episode::open(&fixed).unwrap_or_else(|e| panic!("{e}\n{said}"));
    let actions = episode.actions().expect("actions");
    let last = actions.last().map_or(0, |(t, _)| *t as i64);
    let kept_s = (last - recording_from) as f64 * 1e-9;
    let recorded_s = (killed_at - recording_from) as f64 * 1e-9;
    println!("{} actions recovered, the last {kept_s:.2} s after the episode began; killed {recorded_s:.2} s in", actions.len());
    assert!(
        kept_s >= recorded_s - 1.0,
        "recovered {kept_s:.2} s of the {recorded_s:.2} s recorded:\n{said}\n{log}"
    );
}

/// Keyboard teleop pushing the flange up (`r`, +z at 0.1 m/s) for 3 s into a box whose top is
/// 3 cm above home, on `interface`, with `fault` armed: how far the flange got above the top, the
/// most it fell back while pushed up (metres), and the log.
fn push_at_the_top(
    (domain, terminal): (u16, &'static str),
    interface: &str,
    topic: &'static str,
    fault: Option<&str>,
) -> (f64, f64, String) {
    let dir = tempfile::tempdir().expect("tempdir");
    let home: mcr::config::Home =
        mcr::config::read_toml(&super::common::repo().join("calib/home.toml")).expect("home");
    let top = kinematics::forward(&home.joint_positions_rad).translation.vector.z + 0.03;
    let workspace = dir.path().join("workspace.toml");
    std::fs::write(
        &workspace,
        format!(
            "min_m = [-0.80, -0.80, 0.02]\nmax_m = [0.80, 0.80, {top}]\ntool_length_m = 0.165\n"
        ),
    )
    .expect("workspace");
    let sim = StandIn::start_with(dir.path(), domain, 1, "real_time");
    let watch = Watch::start(domain, topic);
    let config = teleop_config(dir.path(), domain, interface, topic, "");
    let calib = super::common::repo().join("calib/workspace.toml").display().to_string();
    let text = std::fs::read_to_string(&config).expect("config");
    std::fs::write(&config, text.replace(&calib, &workspace.display().to_string())).expect("edit");
    let teleop = keyboard_teleop(dir.path(), &config, 1);
    let command = match fault {
        Some(f) => format!("MCR_FAULT={f} {teleop}"),
        None => teleop,
    };
    let term = Terminal::start(terminal, &command);
    term.wait_for("streams: fresh", Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(500));
    let pushed = wall_ns();
    term.hold("r", Duration::from_millis(3000));
    std::thread::sleep(Duration::from_millis(500));
    term.key("C-c", 0);
    term.wait_exit(Duration::from_secs(20));
    let seen = watch.finish();
    sim.stop();
    let log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();
    let path = seen.flange_between(pushed, i64::MAX);
    let above = path.iter().map(|p| p.z - top).fold(f64::NEG_INFINITY, f64::max);
    let (mut highest, mut fell) = (f64::NEG_INFINITY, 0.0f64);
    for p in &path {
        highest = highest.max(p.z);
        fell = fell.max(highest - p.z);
    }
    (above, fell, log)
}

#[test]
fn a_slow_actor_s_command_is_checked_from_where_the_arm_is_once_it_answers() {
    if !in_private_netns(
        "failsafe::a_slow_actor_s_command_is_checked_from_where_the_arm_is_once_it_answers",
    ) {
        return;
    }
    // 150 ms more inference each step: the arm moves up to 15 mm under the last command meanwhile.
    let cases = [
        ((74, "top-twist-slow"), "twist", TWIST, Some("actor-delay:150")),
        ((75, "top-trajectory-slow"), "joint_trajectory", TRAJECTORY, Some("actor-delay:150")),
        ((76, "top-twist"), "twist", TWIST, None),
        ((77, "top-trajectory"), "joint_trajectory", TRAJECTORY, None),
    ];
    // Every case first, then the verdicts: a failure still shows what the other cases did.
    let results: Vec<_> = cases
        .into_iter()
        .map(|(run, interface, topic, fault)| {
            let (above, fell, log) = push_at_the_top(run, interface, topic, fault);
            println!(
                "{interface}, {}: the flange {:+.2} mm from the top, fell back at most {:.2} mm",
                fault.unwrap_or("no delay"),
                above * 1e3,
                fell * 1e3
            );
            (interface, fault, above, log)
        })
        .collect();
    for (interface, fault, above, log) in results {
        let case = format!("{interface}, {}", fault.unwrap_or("no delay"));
        assert!(above > -0.005, "{case}: never reached the top ({above} m): proves nothing\n{log}");
        assert!(above < 0.001, "{case}: {:.2} mm out of the box\n{log}", above * 1e3);
    }
}
