//! `mcr sim` through real DDS: an rclpy peer drives the stand-in with the real cell's command
//! interfaces and checks its joint states, images and CameraInfo.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use mcr::config::{read_toml, CameraCalibration};
use mcr::robot::kinematics;
use serde_json::Value;

use super::common::{in_private_netns, repo, venv_python};
use super::failsafe::Watch;
use super::teleop::StandIn;

/// Run the peer's `script` against `mcr sim` (with `extra` flags), stop the stand-in, and return
/// what the peer saw and the sim's log.
fn drive(dir: &Path, domain: u16, mode: &str, script: &str, extra: &[&str]) -> (Value, String) {
    let sim = StandIn::spawn(dir, domain, 1, mode, extra);
    let out = dir.join("peer.json");
    let peer = Command::new(venv_python())
        .arg(repo().join("tests/python/sim_peer.py"))
        .args(["--script", script, "--out"])
        .arg(&out)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("PYTHONUNBUFFERED", "1")
        .status()
        .expect("peer runs");
    let sim_status = sim.stop();
    let stderr = std::fs::read_to_string(dir.join("sim.log")).unwrap_or_default();
    assert!(peer.success(), "peer failed; stand-in log:\n{stderr}");
    assert!(sim_status.success(), "mcr sim failed:\n{stderr}");
    let got =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("peer output")).expect("json");
    (got, stderr)
}

fn joints(v: &Value) -> [f64; 6] {
    std::array::from_fn(|i| v["q"][i].as_f64().expect("joint"))
}

fn stamp(v: &Value) -> i64 {
    v["stamp_ns"].as_i64().expect("stamp")
}

fn load_rgb(path: &Path) -> Vec<u8> {
    // .npy written by numpy: a header, then the raw uint8 array.
    let bytes = std::fs::read(path).expect("npy");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    bytes[10 + header_len..].to_vec()
}

#[test]
fn stand_in_in_lock_step_moves_under_servo_and_joint_velocity_commands() {
    if !in_private_netns(
        "sim_ros::stand_in_in_lock_step_moves_under_servo_and_joint_velocity_commands",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let (got, log) = drive(dir.path(), 42, "lock_step", "lockstep", &[]);
    let (start, twisted, turned, after_nan) =
        (&got["start"], &got["after_twists"], &got["after_joint_velocities"], &got["after_nan"]);

    // Lock-step: each command buys exactly 0.1 s of simulated time, NaN ones included.
    let dt = |a: &Value, b: &Value| (stamp(b) - stamp(a)) as f64 * 1e-9;
    assert!((dt(start, twisted) - 2.0).abs() < 1e-6, "20 twists advanced {} s", dt(start, twisted));
    assert!(
        (dt(twisted, turned) - 1.0).abs() < 1e-6,
        "10 joint commands advanced {} s",
        dt(twisted, turned)
    );
    assert!(
        (dt(turned, after_nan) - 0.5).abs() < 1e-6,
        "5 refused twists advanced {} s",
        dt(turned, after_nan)
    );
    // Every physics step's joint state arrived once: 500 Hz of simulated time.
    let stamps: Vec<i64> = got["joint_stamps"]
        .as_array()
        .expect("stamps")
        .iter()
        .map(|s| s.as_i64().expect("ns"))
        .collect();
    let in_twists = stamps.iter().filter(|&&s| s > stamp(start) && s <= stamp(twisted)).count();
    assert_eq!(in_twists, 1000, "joint states during 2 s of simulated time");
    assert_eq!(
        got["bad_joint_names"], 0,
        "joint states must name the six UR joints first, then the knuckle"
    );

    // 20 × 0.1 s at +x 0.05 m/s: the flange moved 10 cm along x, without turning.
    let (p0, p1) = (kinematics::forward(&joints(start)), kinematics::forward(&joints(twisted)));
    let moved = p1.translation.vector - p0.translation.vector;
    println!("flange moved {moved:?} under twists");
    assert!(
        (moved - nalgebra::Vector3::new(0.1, 0.0, 0.0)).norm() < 0.003,
        "moved {moved:?}, commanded (0.1, 0, 0)"
    );
    assert!(p0.rotation.angle_to(&p1.rotation) < 0.01);
    // The gripper closed on nothing: the knuckle reads the closed position.
    assert!(
        (twisted["q"][6].as_f64().expect("knuckle") - 0.7929).abs() < 0.02,
        "knuckle {}",
        twisted["q"][6]
    );

    // 10 × 0.1 s of wrist 3 at 0.5 rad/s: half a radian there, nothing elsewhere.
    let (q1, q2) = (joints(twisted), joints(turned));
    assert!((q2[5] - q1[5] - 0.5).abs() < 0.01, "wrist 3 turned {}", q2[5] - q1[5]);
    assert!((0..5).all(|i| (q2[i] - q1[i]).abs() < 0.005), "other joints moved: {q1:?} → {q2:?}");

    // NaN twists are refused, logged, and hold the arm.
    let p3 = kinematics::forward(&joints(after_nan));
    assert!(
        (p3.translation.vector - kinematics::forward(&q2).translation.vector).norm() < 0.001,
        "moved on NaN commands"
    );
    assert!(log.contains("non-finite"), "refused commands were not logged:\n{log}");

    // Images: the RealSense's topic, frame and size; CameraInfo from the calibration.
    let cam: CameraCalibration = read_toml(&repo().join("calib/d435i.toml")).expect("calibration");
    let images = got["images"].as_array().expect("images");
    assert!(!images.is_empty());
    for m in images {
        assert_eq!(
            (m["width"].as_u64(), m["height"].as_u64(), m["step"].as_u64()),
            (Some(640), Some(480), Some(1920))
        );
        assert_eq!(
            (m["encoding"].as_str(), m["frame_id"].as_str()),
            (Some("rgb8"), Some(cam.frame_id.as_str()))
        );
    }
    let k: Vec<f64> =
        got["info"]["k"].as_array().expect("k").iter().map(|v| v.as_f64().expect("k")).collect();
    assert_eq!(k, vec![cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]);
    // The picture changed where the hand moved, and only there.
    let (a, b) = (
        load_rgb(&dir.path().join("peer.json.first.npy")),
        load_rgb(&dir.path().join("peer.json.moved.npy")),
    );
    assert_eq!(a.len(), 640 * 480 * 3);
    let changed = a
        .chunks(3)
        .zip(b.chunks(3))
        .filter(|(p, q)| {
            p.iter().zip(q.iter()).map(|(x, y)| x.abs_diff(*y) as u32).sum::<u32>() > 60
        })
        .count();
    let share = changed as f64 / (640.0 * 480.0);
    println!("pixels changed by the motion: {:.2}%", share * 100.0);
    assert!((0.002..0.3).contains(&share), "{:.3}% of pixels changed", share * 100.0);
}

#[test]
fn stand_in_in_real_time_follows_the_wall_clock_and_times_out_commands() {
    if !in_private_netns(
        "sim_ros::stand_in_in_real_time_follows_the_wall_clock_and_times_out_commands",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let rrd = dir.path().join("sim.rrd");
    let save = format!("save={}", rrd.display());
    let (got, log) = drive(dir.path(), 43, "real_time", "realtime", &["--rerun", &save]);
    // Stamps run on the simulated clock: joints every 2 ms physics step, images at 30 Hz of it.
    let stamps: Vec<i64> = got["joint_stamps"]
        .as_array()
        .expect("stamps")
        .iter()
        .map(|s| s.as_i64().expect("ns"))
        .collect();
    assert!(stamps.len() > 500, "only {} joint states", stamps.len());
    assert!(
        stamps.windows(2).all(|w| (w[1] - w[0]) % 2_000_000 == 0),
        "joint stamps off the 2 ms grid"
    );
    let image_stamps: Vec<i64> = got["images"]
        .as_array()
        .expect("images")
        .iter()
        .map(|m| m["stamp_ns"].as_i64().expect("ns"))
        .collect();
    let span_s = (image_stamps.last().copied().unwrap_or(0) - image_stamps[0]) as f64 * 1e-9;
    let rate = (image_stamps.len() - 1) as f64 / span_s;
    println!("{} images over {span_s:.2} s of simulated time: {rate:.2} Hz", image_stamps.len());
    assert!((rate - 30.0).abs() < 1.0, "images at {rate} Hz of simulated time");
    // …and that clock is the wall clock.
    let lag_s =
        (got["now_ns"].as_i64().expect("now") - stamps.last().copied().unwrap_or(0)) as f64 * 1e-9;
    assert!(lag_s.abs() < 1.0, "simulated clock is {lag_s} s behind the wall clock");
    // One twist at 0.1 m/s and then silence: the arm moves for the 250 ms timeout and stops.
    let moved = (kinematics::forward(&joints(&got["after"])).translation.vector
        - kinematics::forward(&joints(&got["start"])).translation.vector)
        .norm();
    println!("flange moved {:.1} mm after one command", moved * 1e3);
    assert!(
        (0.015..0.035).contains(&moved),
        "moved {:.1} mm; expected about 25 (0.1 m/s for the 250 ms timeout)",
        moved * 1e3
    );

    // `--rerun`: every frame published is drawn (less what the view's queue dropped, which the
    // log counts), each with the arm and the task object; the last pose drawn is where the
    // peer saw the arm come to rest.
    let count = |after: &str| {
        log.rsplit(after)
            .next()
            .filter(|_| log.contains(after))
            .and_then(|t| t.split_whitespace().next())
            .and_then(|n| n.parse::<usize>().ok())
    };
    let published =
        count("published ").unwrap_or_else(|| panic!("no image count in the log:\n{log}"));
    let dropped = count("the rerun view dropped ").unwrap_or(0);
    let dump: Value = serde_json::from_str(&super::common::run_python("rrd_dump.py", &[&rrd]))
        .expect("rrd_dump.py prints JSON");
    let rows = |path: &str| dump[path]["rows"].as_u64().unwrap_or(0) as usize;
    let frames = rows("/world/camera/image");
    println!("mcr sim --rerun: {frames} frames drawn of {published} published, {dropped} dropped");
    assert!(
        frames >= published / 2 && frames + dropped >= published && frames <= published,
        "{frames} drawn, {published} published, {dropped} dropped"
    );
    assert_eq!(
        (rows("/world/arm"), rows("/world/object"), rows("/encoder/crop")),
        (frames, frames, frames)
    );
    let drawn =
        dump["/proprio/joints"]["scalars"].as_array().and_then(|r| r.last()).expect("drawn joints");
    let rest = joints(&got["after"]);
    for (i, q) in rest.iter().enumerate() {
        let d = drawn[i].as_f64().expect("joint");
        assert!((d - q).abs() < 2e-3, "joint {i}: drawn {d}, the peer saw {q} at rest");
    }
}

/// Processes that keep both cores busy until dropped.
struct Load(Vec<std::process::Child>);

impl Load {
    fn both_cores() -> Load {
        Load(
            (0..2)
                .map(|_| {
                    Command::new("sh").args(["-c", "while :; do :; done"]).spawn().expect("sh")
                })
                .collect(),
        )
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn the_real_time_stand_in_keeps_its_stamps_on_the_wall_clock_with_both_cores_busy() {
    if !in_private_netns(
        "sim_ros::the_real_time_stand_in_keeps_its_stamps_on_the_wall_clock_with_both_cores_busy",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let load = Load::both_cores();
    let sim = StandIn::spawn(dir.path(), 73, 1, "real_time", &[]);
    let watch = Watch::start(73, "/servo_node/delta_twist_cmds");
    std::thread::sleep(Duration::from_secs(10));
    let seen = watch.finish();
    let status = sim.stop();
    drop(load);
    let log = std::fs::read_to_string(dir.path().join("sim.log")).unwrap_or_default();
    assert!(status.success(), "{log}");
    // Arrival (wall clock) minus stamp, per joint state, after the first second of readings
    // (the first render is the start-up's hold-up).
    let lags = seen.stamp_lags_s();
    let settled: Vec<f64> = lags.iter().skip(500).copied().collect();
    assert!(settled.len() > 500, "only {} joint states under load:\n{log}", lags.len());
    let mut sorted = settled.clone();
    sorted.sort_by(f64::total_cmp);
    let (p50, max) = (sorted[sorted.len() / 2], sorted[sorted.len() - 1]);
    let late = settled.iter().filter(|l| l.abs() > 0.3).count();
    println!(
        "{} joint states under load: stamp lag p50 {:.1} ms, max {:.1} ms, {late} beyond 300 ms",
        settled.len(),
        p50 * 1e3,
        max * 1e3
    );
    // The stated tolerance: a quarter second behind, then the world pauses and says so.
    assert!(p50.abs() < 0.05, "the stamps run {:.0} ms off the wall clock:\n{log}", p50 * 1e3);
    assert!(
        late == 0 || log.contains("behind real time"),
        "{late} readings beyond 300 ms, and the stand-in never said it fell behind:\n{log}"
    );
}
