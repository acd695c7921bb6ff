//! Shared helpers: the repo's Python venv, the `mcr` binary, and fixtures PyTorch writes once
//! per test run.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn venv_python() -> PathBuf {
    let p = repo().join(".venv/bin/python");
    assert!(p.exists(), "no Python venv at {}; run scripts/setup.sh", p.display());
    p
}

/// Run `tests/python/<script>` with the venv's Python; panics with its stderr if it fails.
pub fn run_python<S: AsRef<OsStr>>(script: &str, args: &[S]) -> String {
    let out = Command::new(venv_python())
        .arg(repo().join("tests/python").join(script))
        .args(args)
        .env("PYTHONUNBUFFERED", "1")
        .output()
        .expect("python starts");
    assert!(out.status.success(), "{script} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A weights-file tensor as a libtorch one.
pub fn tensor(t: &mcr::weights::Tensor32) -> tch::Tensor {
    let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
    tch::Tensor::from_slice(&t.data).reshape(&shape)
}

/// Largest |a - b| relative to the largest |b|.
pub fn rel_diff(a: &tch::Tensor, b: &tch::Tensor) -> f64 {
    let scale = b.abs().max().double_value(&[]).max(1e-12);
    (a - b).abs().max().double_value(&[]) / scale
}

/// Run the `mcr` binary.
pub fn mcr<S: AsRef<OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(args)
        .env("RUST_LOG", "mcr=warn")
        .output()
        .expect("mcr starts")
}

/// `mcr` that must succeed; returns stdout.
pub fn mcr_ok<S: AsRef<OsStr>>(args: &[S]) -> String {
    let out = mcr(args);
    assert!(
        out.status.success(),
        "mcr failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `mcr` that must fail; returns stderr.
pub fn mcr_err<S: AsRef<OsStr>>(args: &[S]) -> String {
    let out = mcr(args);
    assert!(
        !out.status.success(),
        "mcr succeeded but should not have:\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn fixture_dir(name: &str, script: &str, cell: &'static OnceLock<PathBuf>) -> &'static Path {
    cell.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
        let _ = std::fs::remove_dir_all(&dir);
        run_python(script, &[&dir]);
        dir
    })
}

/// Written by tests/python/encoder_fixture.py (see its docstring for the files).
pub fn encoder_fixtures() -> &'static Path {
    static CELL: OnceLock<PathBuf> = OnceLock::new();
    fixture_dir("encoder-fixtures", "encoder_fixture.py", &CELL)
}

/// Written by tests/python/head_reference.py.
pub fn head_fixtures() -> &'static Path {
    static CELL: OnceLock<PathBuf> = OnceLock::new();
    fixture_dir("head-fixtures", "head_reference.py", &CELL)
}

/// The ResNet-50 fixture converted once by `mcr convert`.
pub fn converted_resnet50() -> &'static Path {
    static CELL: OnceLock<PathBuf> = OnceLock::new();
    CELL.get_or_init(|| {
        let out = encoder_fixtures().join("converted50.safetensors");
        let input = encoder_fixtures().join("state_dict.pth");
        mcr_ok(&[OsStr::new("convert"), input.as_os_str(), out.as_os_str()]);
        out
    })
}

/// Row-wise comparison of two .npy feature files by tests/python/compare_features.py.
pub struct FeatureDiff {
    pub cosine_min: f64,
    pub max_abs_diff: f64,
    pub max_abs_ref: f64,
}

pub fn compare_features(reference: &Path, ours: &Path) -> FeatureDiff {
    let out = run_python("compare_features.py", &[reference, ours]);
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).expect("compare_features prints JSON");
    assert!(v.get("error").is_none(), "feature files differ in layout: {v}");
    let f = |k: &str| v[k].as_f64().expect("number");
    FeatureDiff {
        cosine_min: f("cosine_min"),
        max_abs_diff: f("max_abs_diff"),
        max_abs_ref: f("max_abs_ref"),
    }
}

/// Run `tests/python/<script>` with `input` on its stdin; panics with its stderr if it fails.
pub fn run_python_stdin(script: &str, input: &str) -> String {
    use std::io::Write;
    let mut child = Command::new(venv_python())
        .arg(repo().join("tests/python").join(script))
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python starts");
    child.stdin.take().expect("piped").write_all(input.as_bytes()).expect("stdin");
    let out = child.wait_with_output().expect("python runs");
    assert!(out.status.success(), "{script} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Re-run the test `test_path` in a fresh namespace (`unshare <flag>`) after `setup` (shell),
/// with `marker` set in its environment; panics if it fails there.
fn rerun_in_namespace(test_path: &str, flag: &str, setup: &str, marker: &str) {
    let mut unshare = Command::new("unshare");
    unshare
        .args([flag, "--", "sh", "-c", &format!("{setup} && exec \"$0\" \"$@\"")])
        .arg(std::env::current_exe().expect("test binary path"));
    rerun_through(unshare, test_path, marker);
}

/// Run `launcher` (the test binary, or a program that execs it as its next argument) on just
/// `test_path`, with `marker` set; panics if it fails there.
/// This test run's identity, shared by the harnesses scripts/test.sh starts side by side and by
/// the children tests re-run themselves in: fixtures made once per run are made by whichever
/// gets there first and reused by the rest ([`TEST_RUN`] if set, else the harness's pid).
pub fn run_id() -> String {
    std::env::var(TEST_RUN).unwrap_or_else(|_| std::process::id().to_string())
}

/// Set by scripts/test.sh for every harness of one run, and by a harness for its children.
const TEST_RUN: &str = "MCR_TEST_RUN";

fn rerun_through(mut launcher: Command, test_path: &str, marker: &str) {
    let status = launcher
        .args(["--exact", test_path, "--nocapture", "--test-threads=1"])
        .env(marker, "1")
        .env(TEST_RUN, run_id())
        .status()
        .expect("the test binary runs again (a namespace needs util-linux's unshare and root or user namespaces)");
    assert!(status.success(), "{test_path} failed when run again on its own (output above)");
}

/// Where a test may fill a disk: called first in such a test, outside it re-runs this one test in
/// a private mount namespace with a `size` tmpfs (e.g. "4m") mounted there, and returns None;
/// inside, the tmpfs's path.
pub fn on_small_disk(test_path: &str, size: &str) -> Option<PathBuf> {
    const MOUNT: &str = "/tmp/mcr-small-disk";
    if std::env::var_os("MCR_ON_SMALL_DISK").is_some() {
        return Some(PathBuf::from(MOUNT));
    }
    rerun_in_namespace(
        test_path,
        "-m",
        &format!("mkdir -p {MOUNT} && mount -t tmpfs -o size={size} mcr-small-disk {MOUNT}"),
        "MCR_ON_SMALL_DISK",
    );
    None
}

/// A test whose outcome hangs on libtorch's global random generator (training seeds it, then
/// draws from it) runs in a process of its own: beside it in the harness, another test seeding
/// or drawing from the same generator changes its draws, and with them its result. Called first
/// in such a test: outside it re-runs this one test in a child of the test binary and returns
/// false; inside, true.
pub fn in_own_process(test_path: &str) -> bool {
    if std::env::var_os(OWN_PROCESS).is_some() {
        return true;
    }
    rerun_through(
        Command::new(std::env::current_exe().expect("test binary path")),
        test_path,
        OWN_PROCESS,
    );
    false
}

/// Set in the child that [`in_own_process`] starts.
const OWN_PROCESS: &str = "MCR_OWN_PROCESS";

/// DDS tests run in a private network namespace, so their traffic stays on a loopback nobody
/// else shares. Called first in such a test: outside the namespace it re-runs this one test
/// inside one (`unshare -n`, loopback with multicast) and returns false; inside, true.
///
/// They run one at a time: each drives a real-time stand-in or peer whose timing the test
/// checks, and two of them on a two-core machine starve each other (scripts/test.sh also runs
/// them after the CPU-heavy tests, on their own).
pub fn in_private_netns(test_path: &str) -> bool {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    if std::env::var_os("MCR_IN_NETNS").is_some() {
        return true;
    }
    // A test that failed while holding it poisons it; the next one still runs.
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    rerun_in_namespace(
        test_path,
        "-n",
        "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo",
        "MCR_IN_NETNS",
    );
    false
}

/// A minimal real episode: one frame of `w`×`h`, one joint state (unless `joints` is false),
/// then `actions` zero actions.
pub fn tiny_episode(path: &Path, rate: f64, w: u32, h: u32, actions: usize, joints: bool) {
    use mcr::record::{RecordOptions, Recorder, Sample};
    let m = test_episode_meta(rate);
    let r = Recorder::start(
        path,
        &m,
        RecordOptions { image_format: mcr::record::ImageFormat::Raw, ..RecordOptions::default() },
    )
    .expect("start");
    let header = mcr::msg::Header::default();
    r.record(
        1,
        Sample::Image(mcr::msg::Image {
            header: header.clone(),
            height: h,
            width: w,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: w * 3,
            data: vec![128; (w * h * 3) as usize],
        }),
    );
    if joints {
        let mut names: Vec<String> =
            mcr::spaces::JOINT_NAMES.iter().map(|s| (*s).to_owned()).collect();
        names.push(m.gripper_joint.clone());
        r.record(
            1,
            Sample::Joints(mcr::msg::JointState {
                header,
                name: names,
                position: vec![0.0, -1.5, 1.5, -1.5, -1.5, 0.0, 0.0],
                velocity: vec![],
                effort: vec![],
            }),
        );
    }
    for k in 0..actions {
        r.record(2 + k as i64, Sample::Action([0.0; 7]));
    }
    r.finish(&m).expect("finish");
}

/// Episode metadata for hand-made test recordings (a keyboard episode at `rate_hz`).
pub fn test_episode_meta(rate_hz: f64) -> mcr::record::EpisodeMeta {
    mcr::record::EpisodeMeta {
        task: "lift".into(),
        operator: mcr::record::Operator::Keyboard,
        success: None,
        seed: Some(1),
        start_spread: 1.0,
        control_rate_hz: rate_hz,
        image_topic: "/camera/camera/color/image_raw".into(),
        camera_info_topic: "/camera/camera/color/camera_info".into(),
        joints_topic: "/joint_states".into(),
        gripper_joint: "robotiq_85_left_knuckle_joint".into(),
        gripper_closed_rad: 0.7929,
        mcr_version: "test".into(),
        calibration_sha256: String::new(),
        started_unix_ns: 0,
        final_object_position_m: None,
        recording_errors: Vec::new(),
    }
}

/// A ResNet-18 policy with a random head, saved in `dir`/policy with its encoder beside it.
pub fn random_policy(dir: &Path) -> std::path::PathBuf {
    use mcr::policy::bundle::{EncoderRef, Normalization};
    use mcr::policy::{Compute, Encoder, Head, Manifest, Policy};
    let encoder_path = dir.join("r18.safetensors");
    mcr::policy::encoder::write_generated(mcr::weights::Backbone::Resnet18, 5, &encoder_path)
        .expect("save encoder");
    let encoder = Encoder::load(&encoder_path, Compute::cpu()).expect("load encoder");
    let sha256 = mcr::weights::file_sha256(&encoder_path).expect("hash");
    let enc_ref = EncoderRef::new("../r18.safetensors".into(), sha256, &encoder);
    let manifest = Manifest::new(enc_ref, Normalization::identity(), 10.0);
    let head = Head::new(manifest.head_dims(), tch::Device::Cpu);
    let bundle = dir.join("policy");
    Policy::new(manifest, encoder, head)
        .expect("consistent parts")
        .save(&bundle)
        .expect("save bundle");
    bundle
}
