//! `mcr teleop` in a real terminal: tmux runs it against the stand-in (`mcr sim`, lock-step, real
//! DDS in a private network namespace), `send-keys` drives one episode, and the saved file must
//! hold the motion and actions the keys asked for, and replay in the stand-in.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use mcr::record::{Episode, Operator};

use super::common::{in_private_netns, mcr_ok, repo};

fn config(dir: &Path, name: &str, domain: u16, edit: impl Fn(String) -> String) -> std::path::PathBuf {
    let text = std::fs::read_to_string(repo().join("launch_configs").join(name)).expect("config");
    let text = text.replace("# domain_id = 0 ", &format!("domain_id = {domain} #")).replace("../calib/", &format!("{}/", repo().join("calib").display()));
    let path = dir.join(name);
    std::fs::write(&path, edit(text)).expect("write config");
    path
}

fn tmux(socket: &str, args: &[&str]) -> String {
    let out = Command::new("tmux").args(["-L", socket]).args(args).env("TERM", "xterm-256color").output().expect("tmux runs");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn keyboard_episode_in_tmux_records_the_commanded_motion() {
    if !in_private_netns("teleop::keyboard_episode_in_tmux_records_the_commanded_motion") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let sim_config = config(dir.path(), "sim.toml", 44, |t| t.replace("mode = \"real_time\"", "mode = \"lock_step\""));
    let teleop_config = config(dir.path(), "teleop.toml", 44, |t| t.replace("threads = 2", "threads = 1"));
    let sim_log = std::fs::File::create(dir.path().join("sim.log")).expect("log");
    let mut sim = Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(["sim", "--task", "lift", "--seed", "3", "--config"])
        .arg(&sim_config)
        .env("RUST_LOG", "mcr=info")
        .stderr(sim_log)
        .spawn()
        .expect("mcr sim starts");

    let out = dir.path().join("demos");
    let socket = format!("mcr-test-{}", std::process::id());
    let teleop = format!(
        "RUST_LOG=mcr=info {} teleop --config {} --task lift --episodes 1 --sim-seed 3 --out {} 2> {}",
        env!("CARGO_BIN_EXE_mcr"),
        teleop_config.display(),
        out.display(),
        dir.path().join("teleop.log").display()
    );
    tmux(&socket, &["new-session", "-d", "-s", "teleop", "-x", "130", "-y", "30", &teleop]);
    // Wait until the screen says the streams are fresh (discovery done).
    let started = Instant::now();
    let mut screen = String::new();
    while !screen.contains("streams: fresh") {
        assert!(started.elapsed() < Duration::from_secs(30), "teleop never saw fresh streams; screen:\n{screen}");
        std::thread::sleep(Duration::from_millis(200));
        screen = tmux(&socket, &["capture-pane", "-p", "-t", "teleop"]);
    }
    assert!(screen.contains("[w] +x") && screen.contains("EMERGENCY STOP") && screen.contains("episode 1 of 1"), "key map and status missing:\n{screen}");
    tmux(&socket, &["send-keys", "-t", "teleop", "Space"]);
    std::thread::sleep(Duration::from_millis(300));
    screen = tmux(&socket, &["capture-pane", "-p", "-t", "teleop"]);
    assert!(screen.contains("RECORDING"), "space did not start recording:\n{screen}");
    // Hold `r` (+z) for 1.5 s, as a terminal's key repeat delivers it.
    let hold = Instant::now();
    while hold.elapsed() < Duration::from_millis(1500) {
        tmux(&socket, &["send-keys", "-t", "teleop", "r"]);
        std::thread::sleep(Duration::from_millis(40));
    }
    std::thread::sleep(Duration::from_millis(600));
    tmux(&socket, &["send-keys", "-t", "teleop", "c"]);
    std::thread::sleep(Duration::from_millis(800));
    // Nothing was lifted: the operator marks it a failure, as the stand-in's check will.
    tmux(&socket, &["send-keys", "-t", "teleop", "n"]);
    let waiting = Instant::now();
    while tmux(&socket, &["list-sessions"]).contains("teleop") {
        assert!(waiting.elapsed() < Duration::from_secs(20), "teleop did not exit after its one episode");
        std::thread::sleep(Duration::from_millis(200));
    }
    Command::new("kill").args(["-TERM", &sim.id().to_string()]).status().expect("kill");
    sim.wait().expect("sim exits");
    let log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();

    let file = out.join("lift_000.mcap");
    let episode = Episode::open(&file).unwrap_or_else(|e| panic!("{e}\nteleop log:\n{log}"));
    assert_eq!((episode.meta.operator, episode.meta.success, episode.meta.seed), (Operator::Keyboard, Some(false), Some(3)));
    let summary = episode.summary();
    println!("{:#?}", summary.topics.iter().map(|t| (t.topic.clone(), t.count, t.rate_hz)).collect::<Vec<_>>());
    for topic in ["/camera/camera/color/image_raw/compressed", "/camera/camera/color/camera_info", "/joint_states", "/mcr/ee_pose", "/mcr/gripper_state", "/mcr/action"] {
        assert!(summary.topics.iter().any(|t| t.topic == topic && t.count > 3), "{topic} missing or nearly empty: {:?}", summary.topics);
    }
    let actions = episode.actions().expect("actions");
    let up: Vec<_> = actions.iter().filter(|(_, a)| a.delta_position_m.z > 0.009).collect();
    println!("{} actions, {} moving up at 0.1 m/s", actions.len(), up.len());
    assert!((10..=20).contains(&up.len()), "1.5 s of +z at 10 Hz should give about 15 upward steps, got {}", up.len());
    assert!(actions.iter().all(|(_, a)| a.delta_position_m.x.abs() < 1e-9 && a.delta_position_m.y.abs() < 1e-9), "only z was pressed");
    assert!(actions.last().is_some_and(|(_, a)| (a.gripper - 1.0).abs() < 1e-9), "the gripper was closed before stopping");
    // The flange went up by what was commanded (lock-step: each command is one period).
    let path = episode.ee_path().expect("poses");
    let rise = path.last().expect("pose").1.z - path.first().expect("pose").1.z;
    let commanded: f64 = actions.iter().map(|(_, a)| a.delta_position_m.z).sum();
    println!("flange rose {:.1} mm for {:.1} mm commanded", rise * 1e3, commanded * 1e3);
    assert!((rise - commanded).abs() < 0.01, "rose {rise} m for {commanded} m commanded");
    // And the demo replays in the stand-in from its seed.
    let replay = mcr_ok(&["replay", file.to_str().expect("utf-8"), "--tolerance-m", "0.02"]);
    println!("{replay}");
    assert!(replay.contains("matches the recording"), "{replay}");
}

#[test]
fn scripted_expert_demo_recorded_through_dds_replays_to_success() {
    if !in_private_netns("teleop::scripted_expert_demo_recorded_through_dds_replays_to_success") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let sim_config = config(dir.path(), "sim.toml", 45, |t| t.replace("mode = \"real_time\"", "mode = \"lock_step\""));
    let teleop_config = config(dir.path(), "teleop.toml", 45, |t| t.replace("threads = 2", "threads = 1"));
    let mut sim = Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(["sim", "--task", "lift", "--seed", "5", "--config"])
        .arg(&sim_config)
        .env("RUST_LOG", "mcr=warn")
        .spawn()
        .expect("mcr sim starts");
    let out = dir.path().join("demos");
    // No terminal: the scripted operator runs headless.
    let mut teleop = Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(["teleop", "--operator", "scripted", "--task", "lift", "--episodes", "1", "--sim-seed", "5", "--config"])
        .arg(&teleop_config)
        .arg("--out")
        .arg(&out)
        .env("RUST_LOG", "mcr=warn")
        .stdin(std::process::Stdio::null())
        .spawn()
        .expect("mcr teleop starts");
    let started = Instant::now();
    let status = loop {
        if let Some(s) = teleop.try_wait().expect("wait") {
            break s;
        }
        if started.elapsed() > Duration::from_secs(90) {
            let _ = teleop.kill();
            panic!("the scripted episode did not finish in 90 s");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    Command::new("kill").args(["-TERM", &sim.id().to_string()]).status().expect("kill");
    sim.wait().expect("sim exits");
    assert!(status.success(), "mcr teleop failed");
    let file = out.join("lift_000.mcap");
    let episode = Episode::open(&file).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((episode.meta.operator, episode.meta.success), (Operator::Scripted, Some(true)));
    let replay = mcr_ok(&["replay", file.to_str().expect("utf-8"), "--tolerance-m", "0.02"]);
    println!("{replay}");
    assert!(replay.contains("replayed true") && replay.contains("matches the recording"), "{replay}");
}

#[test]
fn operator_run_trials_on_the_ros_side_are_started_and_marked_by_key() {
    if !in_private_netns("teleop::operator_run_trials_on_the_ros_side_are_started_and_marked_by_key") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // A small real bundle: three scripted demos, a generated encoder, a couple of epochs.
    let demos = dir.path().join("demos");
    let policy = dir.path().join("policy");
    mcr_ok(&["collect", "--task", "lift", "--episodes", "3", "--out", demos.to_str().expect("utf-8")]);
    mcr_ok(&["train", "--demos", demos.to_str().expect("utf-8"), "--random-encoder", "resnet18", "--epochs", "2", "--out", policy.to_str().expect("utf-8")]);
    let sim_config = config(dir.path(), "sim.toml", 46, |t| t.replace("mode = \"real_time\"", "mode = \"lock_step\""));
    let robot_config = config(dir.path(), "robot.toml", 46, |t| t.replace("threads = 2", "threads = 1"));
    let mut sim = Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(["sim", "--task", "lift", "--seed", "2", "--config"])
        .arg(&sim_config)
        .env("RUST_LOG", "mcr=warn")
        .spawn()
        .expect("mcr sim starts");
    let out = dir.path().join("eval");
    let socket = format!("mcr-eval-{}", std::process::id());
    let eval = format!(
        "RUST_LOG=mcr=warn {} eval --robot --robot-config {} --policy {} --task lift --trials 2 --out {} --threads 1 2> {}",
        env!("CARGO_BIN_EXE_mcr"),
        robot_config.display(),
        policy.display(),
        out.display(),
        dir.path().join("eval.log").display()
    );
    tmux(&socket, &["new-session", "-d", "-s", "eval", "-x", "130", "-y", "30", &eval]);
    let started = Instant::now();
    let mut screen = String::new();
    while !screen.contains("streams: fresh") {
        assert!(started.elapsed() < Duration::from_secs(60), "eval never saw fresh streams; screen:\n{screen}");
        std::thread::sleep(Duration::from_millis(200));
        screen = tmux(&socket, &["capture-pane", "-p", "-t", "eval"]);
    }
    let key = |k: &str, wait_ms: u64| {
        tmux(&socket, &["send-keys", "-t", "eval", k]);
        std::thread::sleep(Duration::from_millis(wait_ms));
    };
    key("Space", 800);
    assert!(tmux(&socket, &["capture-pane", "-p", "-t", "eval"]).contains("trial 1 running"));
    key("y", 500);
    key("Space", 500);
    key("e", 400);
    assert!(tmux(&socket, &["capture-pane", "-p", "-t", "eval"]).contains("EMERGENCY STOP"));
    key("Space", 400);
    key("n", 0);
    let waiting = Instant::now();
    while tmux(&socket, &["list-sessions"]).contains("eval") {
        assert!(waiting.elapsed() < Duration::from_secs(20), "eval did not exit after its trials");
        std::thread::sleep(Duration::from_millis(200));
    }
    Command::new("kill").args(["-TERM", &sim.id().to_string()]).status().expect("kill");
    sim.wait().expect("sim exits");
    let log = std::fs::read_to_string(out.join("trials.jsonl")).unwrap_or_else(|e| panic!("no trials.jsonl ({e}); eval log:\n{}", std::fs::read_to_string(dir.path().join("eval.log")).unwrap_or_default()));
    let trials: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).expect("json line")).collect();
    assert_eq!(trials.len(), 2, "{log}");
    assert_eq!((trials[0]["success"].as_bool(), trials[1]["success"].as_bool()), (Some(true), Some(false)));
}
