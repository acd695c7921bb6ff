//! Training on stand-in demos: the trained policy succeeds on held-out lift trials (and a broken
//! pipeline, with shuffled labels or a head frozen at its initialisation, does not); features
//! are cached and reused; training resumes; bad demo sets are refused, naming the file.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use mcr::policy::{Compute, Encoder};
use mcr::record::{RecordOptions, Recorder, Sample};
use mcr::train::{load_demos, train, DemoSet, TrainConfig, TrainError};
use mcr::weights::Backbone;

use super::common::{mcr_ok, test_episode_meta};

/// The demos' and trials' start spread: the scene reset near a mark. A random-init encoder (the
/// only one obtainable here) does not carry enough about where the bag is to generalise over
/// the full ranges from 30 demos (0 / 10 measured), so the test narrows the scene instead of
/// the pipeline.
const SPREAD: &str = "0.25";

/// Thirty scripted lift demos and a generated ResNet-18, made once per test run.
fn fixtures() -> &'static (PathBuf, PathBuf) {
    static CELL: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    CELL.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("train-fixtures");
        let _ = std::fs::remove_dir_all(&dir);
        let demos = dir.join("demos");
        mcr_ok(&["collect", "--task", "lift", "--episodes", "30", "--spread", SPREAD, "--out", demos.to_str().expect("utf-8")]);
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

/// The paper's recipe but for the learning rate: 1e-3 rather than 1e-4, so that 1,500 steps
/// (seconds here) train the head rather than leave it underfit.
fn config() -> TrainConfig {
    TrainConfig { epochs: 300, learning_rate: 1e-3, ..TrainConfig::default() }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// `mcr eval` of the bundle in `policy` on `trials` lift trials from seed 0 (the demos used
/// 1000..): the successes.
fn successes(policy: &Path, trials: u32) -> usize {
    let out = policy.join("eval");
    let stdout = mcr_ok(&["eval", "--task", "lift", "--policy", policy.to_str().expect("utf-8"), "--trials", &trials.to_string(), "--seed", "0", "--spread", SPREAD, "--out", out.to_str().expect("utf-8")]);
    let log = std::fs::read_to_string(out.join("trials.jsonl")).expect("trials.jsonl");
    let rows: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).expect("a JSON trial")).collect();
    assert_eq!(rows.len(), trials as usize, "one log line per trial");
    let ok = rows.iter().filter(|r| r["success"] == true).count();
    assert!(stdout.contains(&format!("| lift | {ok} / {trials} |")), "the table disagrees with the log:\n{stdout}");
    ok
}

#[test]
fn trained_head_succeeds_on_held_out_lift_trials_and_broken_pipelines_do_not() {
    let (set, encoder, encoder_file) = demos();
    let out = tempfile::tempdir().expect("tempdir");
    let bar = indicatif::ProgressBar::hidden();
    // Translation and gripper: the dimensions the lift expert actually varies.
    let moving = |r2: &[f64]| mean(&[r2[0], r2[1], r2[2], r2[6]]);

    let good = train(&set, &encoder, &encoder_file, &config(), &out.path().join("good"), false, &bar).expect("trains");
    assert!(out.path().join("good/policy.toml").exists() && out.path().join("good/loss.png").exists() && out.path().join("good/train_report.json").exists());
    assert!(good.train_nll.last() < good.train_nll.first(), "training NLL did not fall: {:?}", good.train_nll);

    // Labels shuffled in time within each episode: features no longer predict actions.
    let (mut shuffled, _, _) = demos();
    for e in &mut shuffled.episodes {
        let n = e.actions.size()[0];
        e.actions = e.actions.index_select(0, &tch::Tensor::randperm(n, (tch::Kind::Int64, tch::Device::Cpu)));
    }
    let bad_labels = train(&shuffled, &encoder, &encoder_file, &config(), &out.path().join("shuffled"), false, &bar).expect("trains");
    // A head that never moves from its initialisation (learning rate 0).
    let frozen = train(&set, &encoder, &encoder_file, &TrainConfig { learning_rate: 0.0, ..config() }, &out.path().join("frozen"), false, &bar).expect("trains");

    let r2 = |report: &mcr::train::TrainReport| moving(report.val_action_r2.as_deref().expect("validation episodes"));
    println!("held-out R² (dx, dy, dz, gripper mean): trained {:.3}, shuffled labels {:.3}, frozen head {:.3}", r2(&good), r2(&bad_labels), r2(&frozen));
    let trained = successes(&out.path().join("good"), 10);
    let shuffled_ok = successes(&out.path().join("shuffled"), 5);
    let frozen_ok = successes(&out.path().join("frozen"), 5);
    println!("held-out lift trials: trained {trained} / 10, shuffled labels {shuffled_ok} / 5, frozen head {frozen_ok} / 5");
    // Measured on this machine: 6 / 10 trained (held-out R² 0.66), 0 / 5 for both broken
    // pipelines (R² −0.1 to −0.2, shuffles differ run to run; and −0.45). `mcr eval` of the same
    // recipe over seeds 0..29: 19 / 30.
    assert!(trained >= 4, "the trained policy lifted the bag in only {trained} of 10 held-out trials");
    assert_eq!((shuffled_ok, frozen_ok), (0, 0), "a broken pipeline should not succeed");
    assert!(r2(&good) > 0.5 && r2(&bad_labels) < 0.1 && r2(&frozen) < 0.05, "held-out R² out of line");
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
