//! `mcr teleop` in a real terminal: tmux runs it against the stand-in (`mcr sim`, lock-step, real
//! DDS in a private network namespace), `send-keys` drives one episode, and the saved file must
//! hold the motion and actions the keys asked for, and replay in the stand-in.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mcr::record::{Episode, Operator};

use super::common::{in_private_netns, mcr_ok, repo};

/// A shipped launch config on `domain`, calibration paths made absolute.
pub fn config(
    dir: &Path,
    name: &str,
    domain: u16,
    edit: impl Fn(String) -> String,
) -> std::path::PathBuf {
    let text = std::fs::read_to_string(repo().join("launch_configs").join(name)).expect("config");
    let text = text
        .replace("# domain_id = 0 ", &format!("domain_id = {domain} #"))
        .replace("../calib/", &format!("{}/", repo().join("calib").display()));
    let path = dir.join(name);
    std::fs::write(&path, edit(text)).expect("write config");
    path
}

/// A consumer's config for the lock-step stand-in, on one thread. Its world stands still between
/// commands and its clock falls behind the wall clock (it waits for them), so a reading does not
/// go stale while it waits: the age limits and the stamp tolerance are wide. (Staleness on a
/// real-time clock is what tests/it/ros.rs and failsafe.rs check.)
fn lock_step_config(dir: &Path, name: &str, domain: u16) -> std::path::PathBuf {
    config(dir, name, domain, |t| {
        t.replace("threads = 2", "threads = 1")
            .replace("clock_tolerance_ms = 100 ", "clock_tolerance_ms = 600000 ")
            .replace("max_age_ms = 200 ", "max_age_ms = 5000 ")
            .replace("max_age_ms = 50 ", "max_age_ms = 5000 ")
    })
}

pub fn tmux(socket: &str, args: &[&str]) -> String {
    let out = Command::new("tmux")
        .args(["-L", socket])
        .args(args)
        .env("TERM", "xterm-256color")
        .output()
        .expect("tmux runs");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `mcr sim` in DDS domain `domain` (`dir/sim.toml`), logging to `dir/sim.log`.
pub struct StandIn(pub std::process::Child);

impl StandIn {
    fn start(dir: &Path, domain: u16, seed: u32) -> StandIn {
        StandIn::start_with(dir, domain, seed, "lock_step")
    }

    /// On the `mode` clock (`real_time` or `lock_step`).
    pub fn start_with(dir: &Path, domain: u16, seed: u32, mode: &str) -> StandIn {
        StandIn::spawn(dir, domain, seed, mode, &[])
    }

    /// Lock-step, speaking only the robot's topics (`--as-real-cell`): no scene, reset or expert.
    fn start_as_real_cell(dir: &Path, domain: u16, seed: u32) -> StandIn {
        StandIn::spawn(dir, domain, seed, "lock_step", &["--as-real-cell"])
    }

    /// On the `mode` clock with `extra` flags: the one way every test starts a stand-in node.
    pub fn spawn(dir: &Path, domain: u16, seed: u32, mode: &str, extra: &[&str]) -> StandIn {
        let sim_config = config(dir, "sim.toml", domain, |t| {
            t.replace("mode = \"real_time\"", &format!("mode = \"{mode}\""))
        });
        let log = std::fs::File::create(dir.join("sim.log")).expect("log");
        let child = Command::new(env!("CARGO_BIN_EXE_mcr"))
            .args(["sim", "--task", "lift", "--seed", &seed.to_string(), "--config"])
            .arg(&sim_config)
            .args(extra)
            .env("RUST_LOG", "mcr=info")
            .stderr(log)
            .spawn()
            .expect("mcr sim starts");
        StandIn(child)
    }

    /// SIGTERM, as an operator's Ctrl-C; its exit status.
    pub fn stop(mut self) -> std::process::ExitStatus {
        Command::new("kill").args(["-TERM", &self.0.id().to_string()]).status().expect("kill");
        self.0.wait().expect("sim exits")
    }
}

impl Drop for StandIn {
    /// A test that failed before `stop` must not leave a rendering stand-in running: it would
    /// load the machine under every test after it.
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// A detached tmux session running `command` in a 130x30 terminal.
pub struct Terminal {
    socket: String,
    session: &'static str,
}

impl Terminal {
    pub fn start(session: &'static str, command: &str) -> Terminal {
        let t = Terminal { socket: format!("mcr-{session}-{}", std::process::id()), session };
        tmux(&t.socket, &["new-session", "-d", "-s", session, "-x", "130", "-y", "30", command]);
        t
    }

    pub fn screen(&self) -> String {
        tmux(&self.socket, &["capture-pane", "-p", "-t", self.session])
    }

    /// Type `key`, then give the program `wait_ms` to react.
    pub fn key(&self, key: &str, wait_ms: u64) {
        tmux(&self.socket, &["send-keys", "-t", self.session, key]);
        std::thread::sleep(Duration::from_millis(wait_ms));
    }

    /// Hold `key` for `duration`, as a terminal's key repeat delivers it.
    pub fn hold(&self, key: &str, duration: Duration) {
        let held = Instant::now();
        while held.elapsed() < duration {
            self.key(key, 40);
        }
    }

    /// The screen once it shows `text`.
    pub fn wait_for(&self, text: &str, timeout: Duration) -> String {
        let started = Instant::now();
        let mut screen = String::new();
        while !screen.contains(text) {
            assert!(
                started.elapsed() < timeout,
                "{} never showed {text:?}; screen:\n{screen}",
                self.session
            );
            std::thread::sleep(Duration::from_millis(200));
            screen = self.screen();
        }
        screen
    }

    /// Close the terminal, as an ssh drop does: its programs get SIGHUP.
    pub fn hang_up(&self) {
        tmux(&self.socket, &["kill-session", "-t", self.session]);
    }

    pub fn wait_exit(&self, timeout: Duration) {
        let started = Instant::now();
        while tmux(&self.socket, &["list-sessions"]).contains(self.session) {
            assert!(started.elapsed() < timeout, "{} did not exit", self.session);
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

/// `mcr teleop` on the keyboard for `episodes` lift episodes into `dir/demos`, logging to
/// `dir/teleop.log`: the command line a test's terminal runs.
pub fn keyboard_teleop(dir: &Path, config: &Path, episodes: u32) -> String {
    format!(
        "RUST_LOG=mcr=info {} teleop --config {} --task lift --episodes {episodes} --out {} 2> {}",
        env!("CARGO_BIN_EXE_mcr"),
        config.display(),
        dir.join("demos").display(),
        dir.join("teleop.log").display()
    )
}

/// `mcr teleop --operator scripted` for `episodes` lift episodes on `config` into `dir/demos`,
/// headless, logging to `dir/teleop.log`, with `fault` armed (`MCR_FAULT`).
pub fn scripted_teleop(dir: &Path, config: &Path, episodes: u32, fault: Option<&str>) -> Child {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mcr"));
    cmd.args(["teleop", "--operator", "scripted", "--task", "lift", "--episodes"])
        .arg(episodes.to_string())
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(dir.join("demos"))
        .env("RUST_LOG", "mcr=info")
        .stdin(Stdio::null())
        .stderr(std::fs::File::create(dir.join("teleop.log")).expect("log"));
    if let Some(f) = fault {
        cmd.env("MCR_FAULT", f);
    }
    cmd.spawn().expect("mcr teleop starts")
}

/// The largest joint offset of `q` from `calib/home.toml`'s pose, radians.
fn off_home(q: &[f64; 6]) -> f64 {
    let home: mcr::config::Home =
        mcr::config::read_toml(&repo().join("calib/home.toml")).expect("home");
    q.iter().zip(&home.joint_positions_rad).map(|(q, h)| (q - h).abs()).fold(0.0, f64::max)
}

/// How close to `calib/home.toml` the arm must be at the start of an episode after a reset:
/// the stand-in puts it exactly there, and the idle holds before the operator presses space may
/// let it sag under gravity by a few thousandths of a radian.
const AT_HOME_RAD: f64 = 0.01;

#[test]
fn keyboard_episodes_in_tmux_record_the_commanded_motion_and_start_at_home_after_a_reset() {
    if !in_private_netns("teleop::keyboard_episodes_in_tmux_record_the_commanded_motion_and_start_at_home_after_a_reset") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let teleop_config = lock_step_config(dir.path(), "teleop.toml", 44);
    let sim = StandIn::start(dir.path(), 44, 3);

    let out = dir.path().join("demos");
    let out_dir = out.clone();
    let term = Terminal::start("teleop", &keyboard_teleop(dir.path(), &teleop_config, 2));
    // Wait until the screen says the streams are fresh (discovery done) and the stand-in's scene
    // has been heard.
    term.wait_for("streams: fresh", Duration::from_secs(30));
    let screen = term.wait_for("scene 0 (seed 3", Duration::from_secs(10));
    assert!(
        screen.contains("[w] +x")
            && screen.contains("EMERGENCY STOP")
            && screen.contains("episode 1 of 2"),
        "key map and status missing:\n{screen}"
    );
    term.key("Space", 300);
    let screen = term.screen();
    assert!(screen.contains("RECORDING"), "space did not start recording:\n{screen}");
    // Hold `r` (+z) for 1.5 s.
    term.hold("r", Duration::from_millis(1500));
    std::thread::sleep(Duration::from_millis(600));
    term.key("c", 800);
    // Nothing was lifted: the operator marks it a failure, as the stand-in's check will.
    term.key("n", 0);
    // The stand-in resets to the next seed with the arm at home; a second, short episode.
    let screen = term.wait_for("space starts the next episode", Duration::from_secs(20));
    assert!(screen.contains("episode 2 of 2") && screen.contains("scene 1 (seed 4"), "{screen}");
    term.key("Space", 500);
    assert!(
        term.screen().contains("RECORDING"),
        "space did not start the second episode:\n{}",
        term.screen()
    );
    term.key("n", 0);
    term.wait_exit(Duration::from_secs(20));
    sim.stop();
    let log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();

    let file = out.join("lift_000.mcap");
    let episode = Episode::open(&file).unwrap_or_else(|e| panic!("{e}\nteleop log:\n{log}"));
    assert_eq!(
        (episode.meta.operator, episode.meta.success, episode.meta.seed),
        (Operator::Keyboard, Some(false), Some(3))
    );
    let summary = episode.summary();
    println!(
        "{:#?}",
        summary.topics.iter().map(|t| (t.topic.clone(), t.count, t.rate_hz)).collect::<Vec<_>>()
    );
    for topic in [
        "/camera/camera/color/image_raw/compressed",
        "/camera/camera/color/camera_info",
        "/joint_states",
        "/mcr/ee_pose",
        "/mcr/gripper_state",
        "/mcr/action",
    ] {
        assert!(
            summary.topics.iter().any(|t| t.topic == topic && t.count > 3),
            "{topic} missing or nearly empty: {:?}",
            summary.topics
        );
    }
    let actions = episode.actions().expect("actions");
    let up: Vec<_> = actions.iter().filter(|(_, a)| a.delta_position_m.z > 0.009).collect();
    println!("{} actions, {} moving up at 0.1 m/s", actions.len(), up.len());
    assert!(
        (10..=20).contains(&up.len()),
        "1.5 s of +z at 10 Hz should give about 15 upward steps, got {}",
        up.len()
    );
    assert!(
        actions
            .iter()
            .all(|(_, a)| a.delta_position_m.x.abs() < 1e-9 && a.delta_position_m.y.abs() < 1e-9),
        "only z was pressed"
    );
    assert!(
        actions.last().is_some_and(|(_, a)| (a.gripper - 1.0).abs() < 1e-9),
        "the gripper was closed before stopping"
    );
    // The flange went up by what was commanded (lock-step: each command is one period).
    let path = episode.ee_path().expect("poses");
    let rise = path.last().expect("pose").1.z - path.first().expect("pose").1.z;
    let commanded: f64 = actions.iter().map(|(_, a)| a.delta_position_m.z).sum();
    println!("flange rose {:.1} mm for {:.1} mm commanded", rise * 1e3, commanded * 1e3);
    assert!((rise - commanded).abs() < 0.01, "rose {rise} m for {commanded} m commanded");
    // And the demo replays in the stand-in from its seed.
    let out =
        super::common::mcr(&["replay", file.to_str().expect("utf-8"), "--tolerance-m", "0.01"]);
    let replay = String::from_utf8_lossy(&out.stdout);
    println!("{replay}");
    assert!(
        out.status.success() && replay.contains("matches the recording"),
        "{replay}\n{}\nteleop log:\n{log}",
        String::from_utf8_lossy(&out.stderr)
    );

    // The second episode: the next seed, and it starts at home where the first ended above it.
    let episode_off_home = |e: &Episode, first: bool| {
        let steps = e.steps().expect("steps");
        let step = if first { steps.first() } else { steps.last() }.expect("a step");
        off_home(&step.proprio.joint_positions_rad)
    };
    let second = Episode::open(&out_dir.join("lift_001.mcap"))
        .unwrap_or_else(|e| panic!("{e}\nteleop log:\n{log}"));
    assert_eq!((second.meta.seed, second.meta.success), (Some(4), Some(false)));
    let (ended, restarted) = (episode_off_home(&episode, false), episode_off_home(&second, true));
    println!("largest joint offset from home: {ended:.3} rad at the end of episode 1, {restarted:.4} rad at the start of episode 2");
    assert!(
        ended > 0.05,
        "the first episode never left home ({ended} rad), so the reset proves nothing"
    );
    assert!(restarted < AT_HOME_RAD, "episode 2 started {restarted} rad from home");
}

#[test]
fn on_a_real_cell_the_arm_returns_home_slowly_between_keyboard_episodes() {
    if !in_private_netns(
        "teleop::on_a_real_cell_the_arm_returns_home_slowly_between_keyboard_episodes",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let teleop_config = lock_step_config(dir.path(), "teleop.toml", 47);
    let sim = StandIn::start_as_real_cell(dir.path(), 47, 3);
    let watch = super::failsafe::Watch::start(47, "/servo_node/delta_twist_cmds");
    let out = dir.path().join("demos");
    let term = Terminal::start("teleop-real-cell", &keyboard_teleop(dir.path(), &teleop_config, 2));
    // No stand-in heard: a real cell. The arm starts at home, so the first return ends at once.
    let screen = term.wait_for("space starts the next episode", Duration::from_secs(40));
    assert!(screen.contains("no stand-in heard") && screen.contains("at home after"), "{screen}");
    term.key("Space", 300);
    assert!(
        term.screen().contains("RECORDING"),
        "space did not start recording:\n{}",
        term.screen()
    );
    term.hold("r", Duration::from_millis(1500));
    term.key("c", 800);
    let left = mcr::wire::wall_ns();
    term.key("n", 0);
    // On the way home the emergency stop holds the arm, space resumes the way home (it does not
    // start an episode), and space again is refused until the arm is home.
    let screen = term.wait_for("returning to home", Duration::from_secs(5));
    assert!(screen.contains("episode 2 of 2"), "{screen}");
    term.key("e", 300);
    let stopped = mcr::wire::wall_ns();
    std::thread::sleep(Duration::from_millis(1000));
    let (resumed, stop_screen) = (mcr::wire::wall_ns(), term.screen());
    term.key("Space", 300);
    let resume_screen = term.screen();
    term.key("Space", 300);
    let refused = term.screen();
    let screen = term.wait_for("space starts the next episode", Duration::from_secs(40));
    let arrived = mcr::wire::wall_ns();
    term.key("Space", 500);
    assert!(
        term.screen().contains("RECORDING"),
        "space did not start the second episode:\n{}",
        term.screen()
    );
    term.key("n", 0);
    term.wait_exit(Duration::from_secs(20));
    let seen = watch.finish();
    sim.stop();
    let log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();
    assert!(stop_screen.contains("EMERGENCY STOP"), "e on the way home:\n{stop_screen}");
    assert!(
        !resume_screen.contains("RECORDING") && resume_screen.contains("returning to home"),
        "space after the stop:\n{resume_screen}"
    );
    assert!(
        refused.contains("not yet: the arm is returning home") || refused.contains("rad away"),
        "space on the way home:\n{refused}"
    );
    assert!(!refused.contains("RECORDING"), "space started an episode on the way home:\n{refused}");
    let (held, _) = seen.joint_motion_between(stopped, resumed);
    println!("while stopped on the way home: fastest joint {held:.4} rad/s");
    assert!(held < 0.01, "the arm moved at {held} rad/s during the emergency stop");
    println!("{screen}");

    let home: mcr::config::Home =
        mcr::config::read_toml(&repo().join("calib/home.toml")).expect("home");
    let first = Episode::open(&out.join("lift_000.mcap"))
        .unwrap_or_else(|e| panic!("{e}\nteleop log:\n{log}"));
    let second = Episode::open(&out.join("lift_001.mcap"))
        .unwrap_or_else(|e| panic!("{e}\nteleop log:\n{log}"));
    assert_eq!((first.meta.seed, second.meta.seed), (None, None), "a real cell has no seeds");
    let (first, second) = (first.steps().expect("steps"), second.steps().expect("steps"));
    let (end, start) = (first.last().expect("a step"), second.first().expect("a step"));
    let (ended, restarted) =
        (off_home(&end.proprio.joint_positions_rad), off_home(&start.proprio.joint_positions_rad));
    println!("largest joint offset from home: {ended:.3} rad at the end of episode 1, {restarted:.4} rad at the start of episode 2");
    assert!(ended > 0.05, "the first episode never left home ({ended} rad)");
    assert!(restarted < AT_HOME_RAD, "episode 2 started {restarted} rad from home");
    assert!(
        end.proprio.gripper > 0.5 && start.proprio.gripper < 0.1,
        "the gripper, closed at the end ({}), is open at the start ({})",
        end.proprio.gripper,
        start.proprio.gripper
    );
    // The stand-in's own joint states on the way home: no joint faster than home.toml's speed,
    // and the trip no shorter than the farthest joint's distance at that speed.
    let (fastest, seconds) = seen.joint_motion_between(left, arrived);
    println!("on the way home: fastest joint {fastest:.3} rad/s (limit {}), {seconds:.2} s of stand-in time", home.speed_rad_s);
    assert!(
        fastest <= home.speed_rad_s * 1.05,
        "a joint moved at {fastest} rad/s on the way home, limit {}",
        home.speed_rad_s
    );
    assert!(
        fastest > home.speed_rad_s * 0.5,
        "the way home never came near its speed ({fastest} rad/s)"
    );
    assert!(
        seconds >= ended / home.speed_rad_s * 0.95,
        "{ended} rad in {seconds} s is faster than {} rad/s",
        home.speed_rad_s
    );
}

#[test]
fn scripted_expert_demos_from_one_stand_in_run_have_their_own_seeds_and_replay_to_success() {
    if !in_private_netns("teleop::scripted_expert_demos_from_one_stand_in_run_have_their_own_seeds_and_replay_to_success") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let teleop_config = lock_step_config(dir.path(), "teleop.toml", 45);
    let sim = StandIn::start(dir.path(), 45, 5);
    let out = dir.path().join("demos");
    let mut teleop = scripted_teleop(dir.path(), &teleop_config, 3, None);
    let status = super::failsafe::wait_exit(&mut teleop, Duration::from_secs(180));
    sim.stop();
    assert!(status.success(), "mcr teleop failed");
    let sim_log = std::fs::read_to_string(dir.path().join("sim.log")).unwrap_or_default();
    assert!(
        sim_log.contains("reset: scene 2 of task lift, seed 7"),
        "the stand-in did not reset twice:\n{sim_log}"
    );
    for (i, seed) in [5, 6, 7].into_iter().enumerate() {
        let file = out.join(format!("lift_{i:03}.mcap"));
        let episode = Episode::open(&file).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (episode.meta.operator, episode.meta.seed),
            (Operator::Scripted, Some(seed)),
            "{}",
            file.display()
        );
        // Each replays, open loop from its own seed, to the outcome it recorded.
        let replay = mcr_ok(&["replay", file.to_str().expect("utf-8"), "--tolerance-m", "0.01"]);
        println!("{}: {replay}", file.display());
        let recorded = episode.meta.success.expect("a verdict");
        assert!(
            replay.contains(&format!("replayed {recorded}"))
                && replay.contains("matches the recording"),
            "{}: {replay}",
            file.display()
        );
    }
}

#[test]
fn operator_run_trials_are_started_and_marked_by_key_and_a_hang_up_ends_them_with_a_zero() {
    if !in_private_netns("teleop::operator_run_trials_are_started_and_marked_by_key_and_a_hang_up_ends_them_with_a_zero") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // A small real bundle: three scripted demos, a generated encoder, a couple of epochs.
    let demos = dir.path().join("demos");
    let policy = dir.path().join("policy");
    mcr_ok(&[
        "collect",
        "--task",
        "lift",
        "--episodes",
        "3",
        "--out",
        demos.to_str().expect("utf-8"),
    ]);
    mcr_ok(&[
        "train",
        "--demos",
        demos.to_str().expect("utf-8"),
        "--random-encoder",
        "resnet18",
        "--epochs",
        "2",
        "--out",
        policy.to_str().expect("utf-8"),
    ]);
    let robot_config = lock_step_config(dir.path(), "robot.toml", 46);
    let sim = StandIn::start(dir.path(), 46, 2);
    let out = dir.path().join("eval");
    let eval = format!(
        "RUST_LOG=mcr=warn {} eval --robot --robot-config {} --policy {} --task lift --trials 2 --out {} --threads 1 2> {}",
        env!("CARGO_BIN_EXE_mcr"),
        robot_config.display(),
        policy.display(),
        out.display(),
        dir.path().join("eval.log").display()
    );
    let term = Terminal::start("eval", &eval);
    term.wait_for("streams: fresh", Duration::from_secs(60));
    // The stand-in starts at home: the return home before trial 1 ends at once.
    term.wait_for("space starts trial 1", Duration::from_secs(10));
    term.key("Space", 1500);
    assert!(term.screen().contains("trial 1 running"));
    term.key("y", 0);
    // The policy moved the arm; it goes home before trial 2, and space waits for that.
    let screen = term.wait_for("returning to home", Duration::from_secs(5));
    assert!(screen.contains("trial 1 marked success") || screen.contains("rad away"), "{screen}");
    term.wait_for("space starts trial 2", Duration::from_secs(30));
    term.key("Space", 500);
    term.key("e", 400);
    assert!(term.screen().contains("EMERGENCY STOP"));
    term.key("Space", 400);
    term.key("n", 0);
    term.wait_exit(Duration::from_secs(20));
    sim.stop();
    let log = std::fs::read_to_string(out.join("trials.jsonl")).unwrap_or_else(|e| {
        panic!(
            "no trials.jsonl ({e}); eval log:\n{}",
            std::fs::read_to_string(dir.path().join("eval.log")).unwrap_or_default()
        )
    });
    let trials: Vec<serde_json::Value> =
        log.lines().map(|l| serde_json::from_str(l).expect("json line")).collect();
    assert_eq!(trials.len(), 2, "{log}");
    assert_eq!(
        (trials[0]["success"].as_bool(), trials[1]["success"].as_bool()),
        (Some(true), Some(false))
    );

    // An ssh drop mid-trial: closing the terminal hangs up on eval (SIGHUP). The last command the
    // arm gets is a zero, and the trial is not counted.
    let sim = StandIn::start(dir.path(), 46, 2);
    let watch = super::failsafe::Watch::start(46, "/servo_node/delta_twist_cmds");
    let (said, log) = (dir.path().join("hup.out"), dir.path().join("hup.log"));
    let eval = format!(
        "RUST_LOG=mcr=info {} eval --robot --robot-config {} --policy {} --task lift --trials 1 --out {} --threads 1 > {} 2> {}",
        env!("CARGO_BIN_EXE_mcr"),
        robot_config.display(),
        policy.display(),
        dir.path().join("eval-hup").display(),
        said.display(),
        log.display()
    );
    let term = Terminal::start("eval-hup", &eval);
    let started = Instant::now();
    while !std::fs::read_to_string(&log).unwrap_or_default().contains("streams fresh again") {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "eval never saw fresh streams:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    while !std::fs::read_to_string(&said).unwrap_or_default().contains("space starts trial 1") {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "eval never got the arm home:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    term.key("Space", 2000);
    term.hang_up();
    // Until eval has said why it ended (it prints that last).
    let hung_up = Instant::now();
    while !std::fs::read_to_string(&said).unwrap_or_default().contains("not counted") {
        assert!(
            hung_up.elapsed() < Duration::from_secs(20),
            "eval did not end on SIGHUP:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    let seen = watch.finish();
    sim.stop();
    let (said, log) = (
        std::fs::read_to_string(&said).unwrap_or_default(),
        std::fs::read_to_string(&log).unwrap_or_default(),
    );
    assert!(said.contains("trial 1 was running") && said.contains("Signal(1)"), "{said}\n{log}");
    assert!(seen.twists.iter().any(|(_, m)| *m > 0.0), "the policy never moved the arm:\n{log}");
    assert_eq!(
        seen.twists.last().map(|t| t.1),
        Some(0.0),
        "the last command after SIGHUP is not a zero:\n{log}"
    );
}
