//! int8 encoders (`mcr quantize`): on a trained stand-in head the guard passes and the bundle pins
//! the file, the calibration set and the figures; `auto` runs it only when the operator opts in;
//! a changed file is refused by its hash, a file that is not TorchScript by libtorch; a
//! calibration on one constant frame is refused with the figures of every attempt; `mcr bench
//! policy` times it. The rollouts on it are in `train`'s test, beside fp32's on the same trials.

use std::path::Path;

use mcr::policy::{Compute, Encoder, EncoderSource, Policy, Precision};
use mcr::weights::Backbone;

use super::common::{mcr, mcr_ok, random_policy, tiny_episode};

/// Frames per set: enough for the guard to mean something, few enough for the suite.
const FRAMES: &str = "64";

fn quantize_args<'a>(bundle: &'a str, demos: &'a str) -> Vec<&'a str> {
    vec![
        "quantize",
        "--policy",
        bundle,
        "--demos",
        demos,
        "--calibration-frames",
        FRAMES,
        "--heldout-frames",
        FRAMES,
    ]
}

/// `mcr quantize` on the trained bundle `bundle` with the demos it was trained on must pass the
/// guard and record it; then the loading rules and the hash check, on that bundle.
pub(super) fn quantize_passes(bundle: &Path, demos: &Path) {
    let (b, d) = (bundle.to_str().expect("utf-8"), demos.to_str().expect("utf-8"));
    let stdout = mcr_ok(&quantize_args(b, d));
    assert!(stdout.contains("passed the guard"), "{stdout}");
    let manifest = mcr::policy::Manifest::read(bundle).expect("the rewritten manifest reads");
    let int8 = manifest.encoder.int8.clone().expect("policy.toml records the int8 encoder");
    println!(
        "int8 of the trained head: {} block(s) kept fp32, cosine mean {:.5}, actions R² {:.4} on {} held-out frames",
        int8.fp32_blocks, int8.mean_cosine, int8.action_r2, int8.heldout_frames
    );
    assert_eq!(
        int8.sha256,
        mcr::weights::file_sha256(&bundle.join(&int8.file)).expect("hash"),
        "the pinned hash is the file's"
    );
    assert_eq!((int8.calibration_frames, int8.heldout_frames), (64, 64));
    assert_eq!(int8.calibration_sha256.len(), 64);
    assert!(
        int8.calibration_episodes.iter().all(|e| !int8.heldout_episodes.contains(e)),
        "held-out episodes must not calibrate"
    );
    assert_eq!(int8.calibration_episodes.len() + int8.heldout_episodes.len(), 30);
    assert!(int8.mean_cosine >= 0.995 && int8.action_r2 >= 0.98);

    let load = |precision, allow_int8| {
        Policy::load(bundle, Compute { device: tch::Device::Cpu, precision, allow_int8 })
    };
    assert_eq!(
        load(Precision::Int8, false).expect("int8 by name").encoder().unwrap().precision(),
        Precision::Int8
    );
    assert_eq!(
        load(Precision::Auto, true).expect("auto, opted in").encoder().unwrap().precision(),
        Precision::Int8
    );
    assert_ne!(
        load(Precision::Auto, false).expect("auto").encoder().unwrap().precision(),
        Precision::Int8,
        "auto must not pick int8 without allow_int8"
    );
    assert_eq!(
        load(Precision::Fp32, true).expect("fp32").encoder().unwrap().precision(),
        Precision::Fp32
    );

    // One flipped byte in a copy of the bundle: refused by the hash before libtorch reads it.
    let copy = bundle.with_file_name("good-corrupted-int8");
    std::fs::create_dir_all(&copy).expect("mkdir");
    for f in ["policy.toml", "head.safetensors", "encoder.int8.pt"] {
        std::fs::copy(bundle.join(f), copy.join(f)).expect("copy");
    }
    let mut manifest = manifest;
    manifest.encoder.file =
        std::fs::canonicalize(bundle.join(&manifest.encoder.file)).expect("encoder path");
    manifest.write(&copy).expect("manifest");
    let mut bytes = std::fs::read(copy.join("encoder.int8.pt")).expect("read");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    std::fs::write(copy.join("encoder.int8.pt"), bytes).expect("write");
    let err = Policy::load(&copy, Compute::new(tch::Device::Cpu, Precision::Int8))
        .expect_err("a changed int8 file must be refused")
        .to_string();
    assert!(
        err.contains("encoder.int8.pt") && err.contains("sha256") && err.contains("mcr quantize"),
        "{err}"
    );
}

#[test]
fn files_that_are_not_torchscript_are_refused_by_name() {
    let dir = tempfile::tempdir().expect("tempdir");
    let of = EncoderSource::Generated { seed: 0 };
    for (name, bytes) in [
        ("empty.pt", Vec::new()),
        ("text.pt", b"not a zip archive".to_vec()),
        ("zip-cut.pt", b"PK\x03\x04\x14\x00\x00\x00".to_vec()),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).expect("write");
        let err =
            Encoder::load_int8(&path, Backbone::Resnet18, mcr::weights::Family::Mcr, of.clone())
                .expect_err("refused")
                .to_string();
        assert!(
            err.contains(name)
                && err.contains("TorchScript")
                && !err.contains("Exception raised from"),
            "{name}: {err}"
        );
    }
}

#[test]
fn a_calibration_on_one_constant_frame_is_refused_with_the_figures_and_leaves_the_bundle_as_it_was()
{
    let dir = tempfile::tempdir().expect("tempdir");
    let bundle = random_policy(dir.path());
    let before = std::fs::read_to_string(bundle.join("policy.toml")).expect("manifest");
    // Episode a (calibration): one grey frame over 40 steps; episode b (held out): a real demo.
    let demos = dir.path().join("demos");
    std::fs::create_dir_all(&demos).expect("mkdir");
    tiny_episode(&demos.join("a_constant.mcap"), 10.0, 640, 480, 40, true);
    let demo = std::fs::read_dir(&super::train::fixtures().0)
        .expect("demos")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("a demo");
    std::fs::copy(demo, demos.join("b_demo.mcap")).expect("copy");
    let out = mcr(&quantize_args(bundle.to_str().expect("utf-8"), demos.to_str().expect("utf-8")));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a constant calibration passed:\n{stderr}");
    assert!(
        stderr.contains("refused") && stderr.contains("cosine mean") && stderr.contains("R²"),
        "{stderr}"
    );
    for kept in 0..=2 {
        assert!(
            stderr.contains(&format!("with {kept} block(s) kept fp32")),
            "attempt {kept} missing:\n{stderr}"
        );
    }
    assert_eq!(
        std::fs::read_to_string(bundle.join("policy.toml")).expect("manifest"),
        before,
        "a refused encoder must leave the bundle unchanged"
    );
    let left: Vec<_> = std::fs::read_dir(&bundle)
        .expect("bundle")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(left.iter().all(|f| !f.contains("int8")), "int8 files left behind: {left:?}");
}

#[test]
fn bench_policy_times_an_int8_encoder() {
    let stdout = mcr_ok(&[
        "bench",
        "policy",
        "--backbone",
        "resnet18",
        "--precision",
        "int8",
        "--threads",
        "1",
        "--runs",
        "3",
        "--warmup",
        "1",
        "--device",
        "cpu",
    ]);
    assert!(
        stdout.contains("calibrated on synthetic frames") && stdout.contains("cosine mean"),
        "{stdout}"
    );
    assert!(
        stdout.lines().any(|l| l.trim_start().starts_with("int8") && l.contains("encoder")),
        "no int8 row:\n{stdout}"
    );
}
