//! The ROS 2 side against real ROS 2: message bytes against rclpy's serializer, and `mcr run`
//! talking real DDS to an rclpy peer (Fast DDS) inside a private network namespace.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mcr::config::RobotSetup;
use mcr::msg::{
    self, CameraInfo, CompressedImage, Float64MultiArray, Header, Image, JointState, PoseStamped,
    Time, TwistStamped,
};
use mcr::policy::bundle::{EncoderRef, Normalization};
use mcr::policy::{Compute, Encoder, Head, Manifest, Policy};
use mcr::robot::kinematics;
use mcr::robot::safety::SafetyFilter;
use mcr::spaces::{ImageFrame, Observation, Proprio};
use mcr::weights::{self, Backbone};
use serde::Serialize;
use serde_json::{json, Value};

use super::common::{in_private_netns, repo, run_python, run_python_stdin, venv_python};

fn header() -> Header {
    Header {
        stamp: Time { sec: 1_765_000_000, nanosec: 123_456_789 },
        frame_id: "camera_color_optical_frame".into(),
    }
}

/// One of each message, with values in every field.
fn samples() -> Vec<(&'static str, Value, Vec<u8>)> {
    fn entry<T: Serialize>(name: &'static str, m: &T) -> (&'static str, Value, Vec<u8>) {
        (name, serde_json::to_value(m).expect("json"), msg::to_cdr(m).expect("cdr"))
    }
    vec![
        entry(
            "Image",
            &Image {
                header: header(),
                height: 2,
                width: 3,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: 9,
                data: (0..18).collect(),
            },
        ),
        entry(
            "CompressedImage",
            &CompressedImage {
                header: header(),
                format: "jpeg".into(),
                data: vec![0xff, 0xd8, 0xff, 0xe0, 7],
            },
        ),
        entry(
            "CameraInfo",
            &CameraInfo {
                header: header(),
                height: 480,
                width: 640,
                distortion_model: "plumb_bob".into(),
                d: vec![0.1, -0.2, 0.001, 0.002, 0.0],
                k: [615.0, 0.0, 320.0, 0.0, 615.5, 240.0, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [615.0, 0.0, 320.0, 0.0, 0.0, 615.5, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                binning_x: 1,
                binning_y: 2,
                roi: msg::RegionOfInterest {
                    x_offset: 1,
                    y_offset: 2,
                    height: 3,
                    width: 4,
                    do_rectify: true,
                },
            },
        ),
        entry(
            "JointState",
            &JointState {
                header: header(),
                name: vec!["elbow_joint".into(), "shoulder_pan_joint".into()],
                position: vec![1.5, -0.25],
                velocity: vec![0.1, 0.2],
                effort: vec![],
            },
        ),
        entry(
            "PoseStamped",
            &PoseStamped {
                header: header(),
                pose: msg::Pose {
                    position: msg::Point { x: 0.4, y: -0.1, z: 0.3 },
                    orientation: msg::Quaternion { x: 0.0, y: 1.0, z: 0.0, w: 0.0 },
                },
            },
        ),
        entry(
            "TwistStamped",
            &TwistStamped {
                header: header(),
                twist: msg::Twist {
                    linear: msg::Vector3 { x: 0.05, y: -0.01, z: 0.0 },
                    angular: msg::Vector3 { x: 0.0, y: 0.0, z: 0.3 },
                },
            },
        ),
        entry(
            "Float64MultiArray",
            &Float64MultiArray::vector("joints", vec![0.1, -0.2, 0.3, 0.0, 0.0, 1.0]),
        ),
        // The stand-in's reset request and scene announcement.
        entry("UInt64", &msg::UInt64 { data: u64::MAX - 7 }),
        entry(
            "String",
            &msg::StringMsg { data: r#"{"number":2,"task":"lift","seed":7,"spread":1.0}"#.into() },
        ),
    ]
}

#[test]
fn message_bytes_match_rclpy() {
    let samples = samples();
    let request = json!({
        "encode": samples.iter().map(|(t, v, _)| json!([t, v])).collect::<Vec<_>>(),
        "decode": samples.iter().map(|(t, _, b)| json!([t, b.iter().map(|x| format!("{x:02x}")).collect::<String>()])).collect::<Vec<_>>(),
    });
    let out: Value = serde_json::from_str(&run_python_stdin("ros_cdr.py", &request.to_string()))
        .expect("json from ros_cdr.py");
    for (i, (name, fields, ours)) in samples.iter().enumerate() {
        let hex = out["encoded"][i].as_str().expect("hex");
        let theirs: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|k| u8::from_str_radix(&hex[k..k + 2], 16).expect("hex"))
            .collect();
        // rclpy leaves alignment padding (and a few trailing bytes) uninitialised: every byte
        // where the two differ must be padding, which mcr writes as zero.
        assert!(
            theirs.len() >= ours.len() && theirs.len() < ours.len() + 8,
            "{name}: {} vs {} bytes",
            theirs.len(),
            ours.len()
        );
        for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            assert!(
                a == b || *a == 0,
                "{name}: byte {k} is {a:#04x} in mcr's encoding, {b:#04x} in rclpy's"
            );
        }
        // Each side's bytes decode on the other to the same values.
        assert_eq!(&out["decoded"][i], fields, "{name}: rclpy decodes mcr's bytes to other values");
        let back = match *name {
            "Image" => serde_json::to_value(msg::from_cdr::<Image>(&theirs).expect("decodes")),
            "CompressedImage" => {
                serde_json::to_value(msg::from_cdr::<CompressedImage>(&theirs).expect("decodes"))
            }
            "CameraInfo" => {
                serde_json::to_value(msg::from_cdr::<CameraInfo>(&theirs).expect("decodes"))
            }
            "JointState" => {
                serde_json::to_value(msg::from_cdr::<JointState>(&theirs).expect("decodes"))
            }
            "PoseStamped" => {
                serde_json::to_value(msg::from_cdr::<PoseStamped>(&theirs).expect("decodes"))
            }
            "TwistStamped" => {
                serde_json::to_value(msg::from_cdr::<TwistStamped>(&theirs).expect("decodes"))
            }
            "UInt64" => {
                serde_json::to_value(msg::from_cdr::<msg::UInt64>(&theirs).expect("decodes"))
            }
            "String" => {
                serde_json::to_value(msg::from_cdr::<msg::StringMsg>(&theirs).expect("decodes"))
            }
            _ => {
                serde_json::to_value(msg::from_cdr::<Float64MultiArray>(&theirs).expect("decodes"))
            }
        }
        .expect("json");
        assert_eq!(&back, fields, "{name}: mcr decodes rclpy's bytes to other values");
    }
}

/// A twist the rclpy peer received (`ros_peer.py --out`): when (seconds since the peer started).
pub(super) fn at(c: &Value) -> f64 {
    c["t"].as_f64().expect("t")
}

/// Its linear part.
pub(super) fn lin(c: &Value) -> nalgebra::Vector3<f64> {
    let v = |i: usize| c["linear"][i].as_f64().unwrap_or(f64::NAN);
    nalgebra::Vector3::new(v(0), v(1), v(2))
}

/// Whether it moves the arm (a hold is an exact zero).
pub(super) fn moving(c: &Value) -> bool {
    lin(c).norm() > 0.0
}

/// The twists received from `a` to `b` seconds.
pub(super) fn within(cmds: &[Value], a: f64, b: f64) -> impl Iterator<Item = &Value> {
    cmds.iter().filter(move |c| at(c) >= a && at(c) < b)
}

/// The rclpy peer (`tests/python/ros_peer.py`) on `domain` for `duration_s`: the camera and the
/// driver at [`Q`], with `faults` (its flags), the commands it receives written to `out`. Returns
/// once its clock has started, with when.
pub(super) fn start_peer(
    domain: u16,
    duration_s: f64,
    out: &Path,
    faults: &[&str],
) -> (std::process::Child, Instant) {
    let joints: Vec<String> = Q.iter().map(|q| q.to_string()).collect();
    let mut peer = Command::new(venv_python())
        .arg(repo().join("tests/python/ros_peer.py"))
        .args(["--duration", &duration_s.to_string(), "--out"])
        .arg(out)
        .arg("--joints")
        .args(&joints)
        .args(["--knuckle", &KNUCKLE.to_string()])
        .args(faults)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("PYTHONUNBUFFERED", "1")
        .stdout(Stdio::piped())
        .spawn()
        .expect("peer starts");
    let mut line = String::new();
    BufReader::new(peer.stdout.take().expect("piped"))
        .read_line(&mut line)
        .expect("peer says started");
    (peer, Instant::now())
}

/// The frame ros_peer.py publishes, pixel for pixel.
pub(super) fn peer_frame() -> ImageFrame {
    let mut data = Vec::with_capacity(640 * 480 * 3);
    for y in 0..480u32 {
        for x in 0..640u32 {
            data.extend([
                (x * 255 / 640) as u8,
                (y * 255 / 480) as u8,
                (((x / 32 + y / 32) % 2) * 200) as u8,
            ]);
        }
    }
    ImageFrame::rgb8(640, 480, data)
}

pub(super) const Q: [f64; 6] = [0.1, -1.4, 1.5, -1.6, -1.57, 0.2];
pub(super) const KNUCKLE: f64 = 0.2;

/// A policy of random weights, and a launch config whose workspace box is tight around the start
/// pose, so the policy's motion gets clamped. Its encoder is the learning-from-scratch net: these
/// tests are about the node around an encoder, whose timing windows a ResNet-18 on one thread of a
/// slow CPU (220 ms a frame seen in CI) would miss by itself; every encoder runs behind the same
/// interface, and the ResNets are checked against PyTorch elsewhere.
pub(super) fn setup(dir: &Path, domain: u16) -> (std::path::PathBuf, std::path::PathBuf) {
    let encoder_path = dir.join("lfs.safetensors");
    mcr::policy::encoder::write_generated(Backbone::Conv4, 11, &encoder_path)
        .expect("save encoder");
    let sha256 = weights::file_sha256(&encoder_path).expect("hash");
    let encoder = Encoder::load(&encoder_path, Compute::cpu()).expect("load encoder");
    let enc_ref = EncoderRef::new("../lfs.safetensors".into(), sha256, &encoder);
    let mut norm = Normalization::identity();
    norm.action_std = vec![0.02, 0.02, 0.02, 0.05, 0.05, 0.05, 0.5];
    let manifest = Manifest::new(enc_ref, norm, 10.0);
    tch::manual_seed(12);
    let head = Head::new(manifest.head_dims(), tch::Device::Cpu);
    let encoder = Encoder::load(&encoder_path, Compute::cpu()).expect("encoder");
    let bundle = dir.join("policy");
    Policy::new(manifest, encoder, head).expect("policy").save(&bundle).expect("save");

    let p = kinematics::forward(&Q).translation.vector;
    let calib = dir.join("calib");
    std::fs::create_dir_all(&calib).expect("mkdir");
    for f in ["ur5e_limits.toml", "d435i.toml", "home.toml"] {
        std::fs::copy(repo().join("calib").join(f), calib.join(f)).expect("copy calib");
    }
    let (lo, hi) = (
        p - nalgebra::Vector3::new(0.001, 0.001, 0.001),
        p + nalgebra::Vector3::new(0.001, 0.001, 0.001),
    );
    std::fs::write(
        calib.join("workspace.toml"),
        format!(
            "min_m = [{}, {}, {}]\nmax_m = [{}, {}, {}]\ntool_length_m = 0.0\n",
            lo.x, lo.y, lo.z, hi.x, hi.y, hi.z
        ),
    )
    .expect("workspace");
    let text =
        std::fs::read_to_string(repo().join("launch_configs/robot.toml")).expect("robot.toml");
    let text = text
        .replace("# domain_id = 0 ", &format!("domain_id = {domain} #"))
        .replace("../calib/", "calib/")
        .replace("threads = 2", "threads = 1")
        // The expected command is computed in fp32; a CPU with native bf16 would otherwise pick it.
        .replace("precision = \"auto\"", "precision = \"fp32\"");
    let config = dir.join("robot.toml");
    std::fs::write(&config, text).expect("config");
    (config, bundle)
}

/// `mcr run` on `config` and `bundle` (with `extra` arguments), logging to `log` at `rust_log`,
/// once its control loop runs: loading libtorch and the policy can take seconds on a loaded
/// machine.
pub(super) fn start_node(
    config: &Path,
    bundle: &Path,
    log: &Path,
    rust_log: &str,
    extra: &[String],
) -> std::process::Child {
    let mut node = Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(["run", "--config"])
        .arg(config)
        .arg("--policy")
        .arg(bundle)
        .args(extra)
        .env("RUST_LOG", rust_log)
        .stderr(std::fs::File::create(log).expect("log file"))
        .spawn()
        .expect("mcr run starts");
    let ready = Instant::now();
    while !std::fs::read_to_string(log).unwrap_or_default().contains("control loop at") {
        assert!(
            ready.elapsed() < Duration::from_secs(120),
            "mcr run never started its loop:\n{}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
        assert!(
            node.try_wait().expect("wait").is_none(),
            "mcr run exited early:\n{}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    node
}

/// What the node must send for the peer's frame and joints: the same policy and filter on the
/// same inputs, computed here.
pub(super) fn expected_command(config: &Path, bundle: &Path) -> mcr::robot::safety::SafeCommand {
    let setup = RobotSetup::load(config).expect("config loads");
    let mut policy = Policy::load(bundle, Compute::cpu()).expect("bundle");
    let pose = kinematics::forward(&Q);
    let obs = Observation {
        sight: mcr::spaces::Sight::Frame(std::sync::Arc::new(peer_frame())),
        proprio: Proprio {
            joint_positions_rad: Q,
            ee_position_m: pose.translation.vector,
            base_from_ee: pose.rotation.to_rotation_matrix(),
            gripper: KNUCKLE / 0.7929,
        },
    };
    let action = policy.act(&obs).expect("acts");
    let horizon = mcr::control::OutputSettings::for_config(&setup.config).safety_horizon();
    let expected = SafetyFilter::new(setup.limits.clone(), setup.workspace.clone(), horizon)
        .filter(&action, &Q, 0.1)
        .expect("finite");
    assert!(expected.clamps.workspace, "the test's workspace box must clamp this policy's motion");
    assert!(
        expected.linear_m_s.norm() > 1e-4 || expected.angular_rad_s.norm() > 1e-3,
        "expected a non-zero command"
    );
    expected
}

#[test]
fn policy_node_against_an_rclpy_peer() {
    if !in_private_netns("ros::policy_node_against_an_rclpy_peer") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let (config, bundle) = setup(dir.path(), 41);
    let expected = expected_command(&config, &bundle);

    let log = dir.path().join("mcr.log");
    let rrd = dir.path().join("run.rrd");
    // The peer's timeline starts when it does, once the loop runs.
    let mut node = start_node(
        &config,
        &bundle,
        &log,
        "mcr=info",
        &["--rerun".to_owned(), format!("save={}", rrd.display())],
    );
    let out = dir.path().join("peer.json");
    #[rustfmt::skip]
    let faults = [
        "--no-images", "5", "6.5", "--nan-joints", "8", "9", "--bad-encoding", "10.5", "11.5", "--frozen-stamps", "13", "14.5",
        "--future-stamp", "15.5", "--frozen-joints", "17", "18.5",
    ];
    let (mut peer, t0) = start_peer(41, 21.0, &out, &faults);
    std::thread::sleep(Duration::from_millis(19_500));
    let sigterm_at = t0.elapsed().as_secs_f64();
    // SAFETY-free: a plain kill(2) on our own child.
    Command::new("kill").args(["-TERM", &node.id().to_string()]).status().expect("kill");
    let node_status = node.wait().expect("mcr exits");
    assert!(peer.wait().expect("peer exits").success(), "peer failed");
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(node_status.success(), "mcr run failed:\n{stderr}");

    let got: Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("peer output")).expect("json");
    let cmds = got["commands"].as_array().expect("commands");
    let window = |a: f64, b: f64| within(cmds, a, b);

    // Normal operation (2 s to 5 s): commands at 10 Hz, equal to policy + safety filter.
    let normal: Vec<&Value> = window(2.0, 5.0).collect();
    println!("commands received: {} in total, {} between 2 s and 5 s", cmds.len(), normal.len());
    // A loaded machine (the suite runs two tests at once, some beside a rendering stand-in) can
    // take longer than the period for a step: the loop then overruns, and an
    // action whose image went stale meanwhile is held back (a zero, and the log says why).
    // Either way every command is exactly the policy's filtered one or exactly zero.
    assert!(
        (10..=36).contains(&normal.len()),
        "expected ~30 commands in 3 s at 10 Hz, got {}:\n{stderr}",
        normal.len()
    );
    let angular = |c: &Value| {
        nalgebra::Vector3::new(
            c["angular"][0].as_f64().unwrap_or(f64::NAN),
            c["angular"][1].as_f64().unwrap_or(f64::NAN),
            c["angular"][2].as_f64().unwrap_or(f64::NAN),
        )
    };
    let mut acted = 0;
    for c in &normal {
        assert_eq!(c["frame_id"], "base_link");
        if moving(c) {
            acted += 1;
            assert!(
                (lin(c) - expected.linear_m_s).norm() < 1e-6,
                "command {:?} differs from the expected {:?}",
                lin(c),
                expected.linear_m_s
            );
            assert!(
                (angular(c) - expected.angular_rad_s).norm() < 1e-6,
                "command {:?} differs from the expected {:?}",
                angular(c),
                expected.angular_rad_s
            );
        } else {
            assert_eq!(angular(c).norm(), 0.0, "a hold must be a zero twist: {c}");
        }
    }
    assert!(
        acted >= 5,
        "only {acted} of {} commands in 2–5 s carried the policy's action:\n{stderr}",
        normal.len()
    );
    let stamps: Vec<i64> = normal.iter().map(|c| c["stamp_ns"].as_i64().unwrap_or(0)).collect();
    assert!(stamps.windows(2).all(|w| w[1] > w[0]), "header stamps must increase");
    let gripper = got["gripper"].as_array().expect("gripper");
    let want_gripper = expected.gripper.expect("set") * 0.7929;
    assert!(
        gripper
            .iter()
            .any(|g| (g["data"][0].as_f64().unwrap_or(f64::NAN) - want_gripper).abs() < 1e-6),
        "gripper command {want_gripper} not seen"
    );

    // Images stop at 5 s (max age 200 ms, period 100 ms): zero from 5.3 s until they resume.
    // The windows below start 0.2 s later than that, for a step that runs late on a loaded
    // machine (the other tests run beside this one).
    assert!(window(5.5, 6.5).all(|c| !moving(c)), "moved without images");
    assert!(window(7.0, 8.0).any(moving), "did not resume after images returned");
    // NaN joints 8–9 s: zero.
    assert!(window(8.25, 9.0).all(|c| !moving(c)), "moved on NaN joints");
    assert!(window(9.5, 10.5).any(moving), "did not resume after joints recovered");
    // mono16 frames 10.5–11.5 s are rejected; the last good image goes stale: zero.
    assert!(window(11.0, 11.5).all(|c| !moving(c)), "moved on rejected images");
    assert!(stderr.contains("mono16"), "the wrong encoding was not logged:\n{stderr}");
    assert!(stderr.contains("holding still"), "holds were not logged:\n{stderr}");
    // 13–14.5 s: a frozen driver republishes one stamp; arrivals keep coming but are not news.
    assert!(window(13.4, 14.5).all(|c| !moving(c)), "moved on a frozen camera's repeated stamps");
    assert!(window(14.9, 15.4).any(moving), "did not resume after the stamps moved again");
    assert!(
        stderr.contains("repeats the previous one"),
        "repeated stamps were not logged:\n{stderr}"
    );
    // 15.5 s: one frame an hour in the future is refused, and does not block the ones after it.
    assert!(
        stderr.contains("ahead of this PC's clock"),
        "the future stamp was not logged:\n{stderr}"
    );
    assert!(window(15.8, 16.8).any(moving), "one future stamp blocked the stream");
    // 17–18.5 s: one joint state republished at 100 Hz (same stamp, same positions): held within
    // joints.max_age_ms (50 ms) + one period (100 ms), though every arrival is fresh.
    assert!(window(17.15, 18.5).all(|c| !moving(c)), "moved on a repeated joint state");
    assert!(window(18.9, 19.4).any(moving), "did not resume after the joint stamps moved again");
    assert!(
        stderr.contains("rejected a joint state: its stamp repeats"),
        "repeated joint stamps were not logged:\n{stderr}"
    );
    // SIGTERM at ~19.5 s: the last command is a zero.
    let last = cmds.last().expect("commands");
    assert!(
        !moving(last) && at(last) > sigterm_at - 0.2,
        "last command {last} is not the final zero (SIGTERM at {sigterm_at:.2} s)"
    );

    // The live view, read back by rerun's own reader: each moving command the peer received is
    // in it at its stamp, with the same values; the holds are events with their causes.
    let view: Value =
        serde_json::from_str(&run_python("rrd_dump.py", &[&rrd])).expect("rrd_dump.py prints JSON");
    let e = &view["/command/linear"];
    let logged: std::collections::HashMap<i64, nalgebra::Vector3<f64>> = e["stamps"]
        .as_array()
        .expect("no /command/linear in the view")
        .iter()
        .zip(e["scalars"].as_array().expect("scalars"))
        .filter_map(|(t, v)| {
            let v: Vec<f64> = v.as_array()?.iter().filter_map(Value::as_f64).collect();
            Some((t.as_i64()?, nalgebra::Vector3::new(*v.first()?, *v.get(1)?, *v.get(2)?)))
        })
        .collect();
    let mut matched = 0;
    for c in cmds.iter().filter(|c| moving(c)) {
        let stamp = c["stamp_ns"].as_i64().expect("stamp");
        let Some(v) = logged.get(&stamp) else { continue };
        assert_eq!(
            *v,
            lin(c),
            "the view's command at stamp {stamp} differs from the one published"
        );
        matched += 1;
    }
    println!("{matched} of the published moving commands are in the view at their stamps");
    let dropped = stderr.contains("the rerun view dropped");
    assert!(
        matched >= acted / 2 || dropped,
        "only {matched} published commands are in the view:\n{stderr}"
    );
    let texts: Vec<&str> = view["/events"]["texts"]
        .as_array()
        .expect("events")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for cause in ["hold (stale-image)", "hold (bad-joints)"] {
        assert!(
            texts.iter().any(|t| t.starts_with(cause)) || dropped,
            "no {cause:?} event in the view: {texts:?}"
        );
    }
    assert!(
        view["/world/camera/image"]["components"].to_string().contains("EncodedImage:blob"),
        "no camera frames in the view"
    );
    assert!(view["/encoder/crop"]["rows"].as_u64().unwrap_or(0) > 10, "too few crops in the view");
}

/// The node's peak resident memory (VmHWM), in bytes.
fn peak_resident(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("status");
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmHWM");
    kb * 1024
}

#[test]
fn samples_too_big_for_dds_are_dropped_before_they_are_allocated() {
    if !in_private_netns("ros::samples_too_big_for_dds_are_dropped_before_they_are_allocated") {
        return;
    }
    // A peer publishing 75 MB frames: RustDDS as published would allocate (and zero) each from
    // its first fragment's declared size, before mcr's own frame bounds see it.
    let dir = tempfile::tempdir().expect("tempdir");
    let (config, bundle) = setup(dir.path(), 49);
    let log = dir.path().join("mcr.log");
    // The refusal is RustDDS's own log line: proof the fragments reached it.
    let mut node =
        start_node(&config, &bundle, &log, "mcr=info,rustdds::rtps::fragment_assembler=error", &[]);
    std::thread::sleep(Duration::from_secs(1));
    let before = peak_resident(node.id());
    let peer = Command::new(venv_python())
        .arg(repo().join("tests/python/big_sample_peer.py"))
        .args(["--count", "3", "--period", "1.0"])
        .env("ROS_DOMAIN_ID", "49")
        .output()
        .expect("peer runs");
    assert!(
        peer.status.success() && String::from_utf8_lossy(&peer.stdout).contains("sent 3"),
        "peer failed: {}",
        String::from_utf8_lossy(&peer.stderr)
    );
    std::thread::sleep(Duration::from_secs(1));
    let after = peak_resident(node.id());
    assert!(
        node.try_wait().expect("wait").is_none(),
        "mcr run died under the big samples:\n{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    Command::new("kill").args(["-TERM", &node.id().to_string()]).status().expect("kill");
    let status = node.wait().expect("mcr exits");
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "mcr run failed:\n{stderr}");
    let grew = after.saturating_sub(before);
    println!(
        "peak resident {:.0} MB before three 75 MB frames, {:.0} MB after (+{:.1} MB)",
        before as f64 / 1e6,
        after as f64 / 1e6,
        grew as f64 / 1e6
    );
    // Unbounded (RustDDS without patches/), the three frames took it up by 225 MB; bounded, 0 to
    // 27 MB (a loaded machine).
    assert!(
        grew < 60_000_000,
        "the node's peak memory grew by {:.0} MB: a 75 MB sample was allocated",
        grew as f64 / 1e6
    );
    assert!(
        stderr.contains("is above the 67108864 bytes allowed for one sample"),
        "no fragment of the big frames reached RustDDS: the check proves nothing"
    );
}

#[test]
fn a_gripper_state_on_a_topic_of_its_own_is_read_and_watched() {
    if !in_private_netns("ros::a_gripper_state_on_a_topic_of_its_own_is_read_and_watched") {
        return;
    }
    // The Robotiq driver under its own controller manager: the knuckle on a topic of its own at
    // 50 Hz, not in the arm's /joint_states; its stream is watched with its own age limit.
    let dir = tempfile::tempdir().expect("tempdir");
    let (config, bundle) = setup(dir.path(), 48);
    let text = std::fs::read_to_string(&config).expect("config").replace(
        "ignored_names = []",
        "ignored_names = []\ngripper_topic = \"/gripper/joint_states\"",
    );
    std::fs::write(&config, text).expect("config");
    let log = dir.path().join("mcr.log");
    let mut node = start_node(&config, &bundle, &log, "mcr=info", &[]);
    let out = dir.path().join("peer.json");
    let (mut peer, _) = start_peer(
        48,
        8.0,
        &out,
        &["--gripper-state-topic", "/gripper/joint_states", "--no-gripper", "4", "5.5"],
    );
    let status = peer.wait().expect("peer runs");
    Command::new("kill").args(["-TERM", &node.id().to_string()]).status().expect("kill");
    let node_status = node.wait().expect("mcr exits");
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        status.success() && node_status.success(),
        "peer {status}, mcr {node_status}:\n{stderr}"
    );
    let got: Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("peer output")).expect("json");
    let cmds = got["commands"].as_array().expect("commands");
    let window = |a: f64, b: f64| within(cmds, a, b);
    assert!(
        window(2.0, 4.0).filter(|c| moving(c)).count() >= 10,
        "the arm did not move on the gripper's own state:\n{stderr}"
    );
    // The gripper's stream stops at 4 s: held within its 100 ms bound and a period.
    assert!(window(4.25, 5.5).all(|c| !moving(c)), "moved without the gripper's state:\n{stderr}");
    assert!(
        stderr.contains("the gripper's own joint state: the newest is"),
        "the gripper hold was not logged:\n{stderr}"
    );
    assert!(
        window(6.0, 7.5).any(moving),
        "did not resume when the gripper's state came back:\n{stderr}"
    );
}
