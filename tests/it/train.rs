//! Training on stand-in demos: held-out actions are learned (and a broken pipeline, with
//! shuffled labels or a head frozen at its initialisation, does not learn them); features are
//! cached and reused; training resumes; bad demo sets are refused, naming the file.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use mcr::policy::{Compute, Encoder};
use mcr::record::{RecordOptions, Recorder, Sample};
use mcr::train::{load_demos, train, DemoSet, TrainConfig, TrainError};
use mcr::weights::Backbone;

use super::common::{mcr_ok, test_episode_meta};

/// Twelve scripted lift demos and a generated ResNet-18, made once per test run.
fn fixtures() -> &'static (PathBuf, PathBuf) {
    static CELL: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    CELL.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("train-fixtures");
        let _ = std::fs::remove_dir_all(&dir);
        let demos = dir.join("demos");
        mcr_ok(&["collect", "--task", "lift", "--episodes", "12", "--out", demos.to_str().expect("utf-8")]);
        let encoder = dir.join("r18.safetensors");
        Encoder::generated(Backbone::Resnet18, 0, Compute::cpu()).save(&encoder).expect("save encoder");
        (demos, encoder)
    })
}

fn demos() -> (DemoSet, Encoder, PathBuf) {
    let (dir, encoder_file) = fixtures();
    let encoder = Encoder::load(encoder_file, Compute::cpu()).expect("encoder");
    let sha = mcr::weights::file_sha256(encoder_file).expect("hash");
    let set = load_demos(dir, &encoder, &sha, &indicatif::ProgressBar::hidden()).expect("demos load");
    (set, encoder, encoder_file.clone())
}

fn config(epochs: usize) -> TrainConfig {
    // A higher rate than the paper's 1e-4 so that a dozen demos train in seconds.
    TrainConfig { epochs, val_fraction: 0.25, learning_rate: 1e-3, ..TrainConfig::default() }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn held_out_actions_are_learned_and_broken_pipelines_do_not_learn_them() {
    let (set, encoder, encoder_file) = demos();
    let out = tempfile::tempdir().expect("tempdir");
    let bar = indicatif::ProgressBar::hidden();
    // Translation and gripper: the dimensions the lift expert actually varies.
    let moving = |r2: &[f64]| mean(&[r2[0], r2[1], r2[2], r2[6]]);

    let good = train(&set, &encoder, &encoder_file, &config(150), &out.path().join("good"), false, &bar).expect("trains");
    let r2_good = good.val_action_r2.clone().expect("validation episodes");
    assert!(out.path().join("good/policy.toml").exists() && out.path().join("good/loss.png").exists() && out.path().join("good/train_report.json").exists());
    assert!(good.train_nll.last() < good.train_nll.first(), "training NLL did not fall: {:?}", good.train_nll);

    // Labels shuffled in time within each episode: features no longer predict actions.
    let (mut shuffled, _, _) = demos();
    for e in &mut shuffled.episodes {
        let n = e.actions.size()[0];
        e.actions = e.actions.index_select(0, &tch::Tensor::randperm(n, (tch::Kind::Int64, tch::Device::Cpu)));
    }
    let r2_shuffled = train(&shuffled, &encoder, &encoder_file, &config(150), &out.path().join("shuffled"), false, &bar).expect("trains").val_action_r2.expect("val");
    // A head that never moves from its initialisation (learning rate 0).
    let frozen_config = TrainConfig { learning_rate: 0.0, ..config(150) };
    let r2_frozen = train(&set, &encoder, &encoder_file, &frozen_config, &out.path().join("frozen"), false, &bar).expect("trains").val_action_r2.expect("val");

    println!("held-out R² (dx, dy, dz, gripper mean): trained {:.3}, shuffled labels {:.3}, frozen head {:.3}", moving(&r2_good), moving(&r2_shuffled), moving(&r2_frozen));
    println!("trained per dimension: {r2_good:.3?}");
    // Measured on this machine: trained ≈ 0.3, shuffled ≈ 0.0, frozen ≈ −0.1 (a random-init
    // ResNet-18 encoder, nine training episodes: the features, not the pipeline, cap it).
    assert!(moving(&r2_good) > 0.2, "the trained head explains too little of the held-out actions: {r2_good:?}");
    assert!(moving(&r2_shuffled) < 0.1, "shuffled labels should not be learnable: {r2_shuffled:?}");
    assert!(moving(&r2_frozen) < 0.05, "an untrained head should explain nothing: {r2_frozen:?}");
}

#[test]
fn features_are_cached_by_episode_and_encoder_and_training_resumes() {
    let (first, encoder, encoder_file) = demos();
    let (second, _, _) = demos();
    assert_eq!(second.cached, second.episodes.len(), "every episode should come from the cache the second time");
    assert_eq!(second.encoded_frames, 0);
    for (a, b) in first.episodes.iter().zip(&second.episodes) {
        assert!(a.features.equal(&b.features), "{}: cached features differ", a.name);
    }
    // Another encoder does not reuse them.
    let other_file = tempfile::tempdir().expect("tempdir");
    let other_path = other_file.path().join("r18b.safetensors");
    Encoder::generated(Backbone::Resnet18, 1, Compute::cpu()).save(&other_path).expect("save");
    let other = Encoder::load(&other_path, Compute::cpu()).expect("load");
    let sha = mcr::weights::file_sha256(&other_path).expect("hash");
    let third = load_demos(&fixtures().0, &other, &sha, &indicatif::ProgressBar::hidden()).expect("loads");
    assert_eq!(third.cached, 0, "features of another encoder must not come from this one's cache");

    // Resume: 4 epochs, then on to 8 from the checkpoint.
    let out = tempfile::tempdir().expect("tempdir");
    let bar = indicatif::ProgressBar::hidden();
    let cfg = |epochs| TrainConfig { epochs, ..TrainConfig::default() };
    let early = train(&second, &encoder, &encoder_file, &cfg(10), out.path(), false, &bar).expect("trains");
    let resumed = train(&second, &encoder, &encoder_file, &cfg(20), out.path(), true, &bar).expect("resumes");
    assert_eq!(resumed.train_nll.len(), 20);
    assert_eq!(resumed.train_nll[..10], early.train_nll[..], "a resume keeps the curve so far");
    assert!(resumed.steps > early.steps);
    // A resume over other demos is refused.
    let mut changed = second;
    changed.sha256 = "something else".into();
    let e = train(&changed, &encoder, &encoder_file, &cfg(30), out.path(), true, &bar).expect_err("changed demos");
    assert!(e.to_string().contains("demos changed"), "{e}");
}


/// A minimal real episode: one frame of `w`×`h`, one joint state, three actions.
fn tiny_episode(path: &Path, rate: f64, w: u32, h: u32, actions: usize) {
    let m = test_episode_meta(rate);
    let r = Recorder::start(path, &m, RecordOptions { image_format: mcr::record::ImageFormat::Raw, ..RecordOptions::default() }).expect("start");
    let header = mcr::msg::Header::default();
    r.record(1, Sample::Image(mcr::msg::Image { header: header.clone(), height: h, width: w, encoding: "rgb8".into(), is_bigendian: 0, step: w * 3, data: vec![128; (w * h * 3) as usize] }));
    let mut names: Vec<String> = mcr::spaces::JOINT_NAMES.iter().map(|s| (*s).to_owned()).collect();
    names.push(m.gripper_joint.clone());
    r.record(1, Sample::Joints(mcr::msg::JointState { header, name: names, position: vec![0.0, -1.5, 1.5, -1.5, -1.5, 0.0, 0.0], velocity: vec![], effort: vec![] }));
    for k in 0..actions {
        r.record(2 + k as i64, Sample::Action([0.0; 7]));
    }
    r.finish(&m).expect("finish");
}

fn load_err(dir: &Path) -> TrainError {
    let encoder = Encoder::generated(Backbone::Resnet18, 0, Compute::cpu());
    match load_demos(dir, &encoder, "0123456789abcdef0123", &indicatif::ProgressBar::hidden()) {
        Ok(_) => panic!("{} should be refused", dir.display()),
        Err(e) => e,
    }
}

#[test]
fn bad_demo_sets_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = load_err(dir.path());
    assert!(e.to_string().contains("no .mcap episodes"), "{e}");

    tiny_episode(&dir.path().join("a.mcap"), 10.0, 64, 48, 3);
    tiny_episode(&dir.path().join("b.mcap"), 5.0, 64, 48, 3);
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("b.mcap") && e.contains("5 Hz") && e.contains("10 Hz"), "{e}");

    std::fs::remove_file(dir.path().join("b.mcap")).expect("rm");
    tiny_episode(&dir.path().join("c.mcap"), 10.0, 32, 24, 3);
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("c.mcap") && e.contains("32x24"), "{e}");

    std::fs::remove_file(dir.path().join("c.mcap")).expect("rm");
    tiny_episode(&dir.path().join("d.mcap"), 10.0, 64, 48, 0);
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("d.mcap") && e.contains("zero steps"), "{e}");

    std::fs::remove_file(dir.path().join("d.mcap")).expect("rm");
    std::fs::write(dir.path().join("e.mcap"), b"\x89MCAP0\r\ntruncated").expect("write");
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("e.mcap"), "{e}");
}
