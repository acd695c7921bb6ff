//! Training on stand-in demos: over the task's full start ranges, a head on the stand-in's own
//! MCR encoder succeeds on held-out lift trials where one on random features mostly does not (and
//! a broken pipeline, with shuffled labels or a head frozen at its initialisation, never does);
//! features are cached and reused; training resumes; bad demo sets are refused, naming the file.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use mcr::policy::{Compute, Encoder, Policy};
use mcr::train::{load_demos, train, DemoSet, Observe, TrainConfig, TrainError, Trainee};
use mcr::weights::Backbone;
use tch::{Kind, Tensor};

use super::common::{mcr_ok, tiny_episode};

/// Epochs of learning from scratch (batch 64: 24 steps an epoch on the lift fixtures), in two
/// runs, the second resuming the first. Six took 17 s on one thread here and explained 0.79 of
/// the held-out actions (dx dy dz gripper) against the frozen random net's 0.52.
const SCRATCH_EPOCHS: usize = 8;

/// Held-out lift successes of 10 trials for each of two heads (seeds 0 and 1) the stand-in MCR
/// encoder must reach together: half of them (see the measured line below). One head is one draw:
/// on these demos and trials a head's seed alone moves it from 3 to 10 of 10.
const MCR_AT_LEAST: usize = 10;

/// Rollouts of each broken pipeline (shuffled labels, a frozen head). A success of either means
/// the verdict is broken; each failure runs the whole time limit, on one core of a slow CI
/// machine about 40 s, so three rather than five.
const BROKEN_TRIALS: u32 = 3;

/// The embedded default: the encoder `mcr pretrain` made from the stand-in's robot data.
fn standin_encoder() -> PathBuf {
    super::common::repo().join("policies/encoders/standin-mcr-resnet18.safetensors")
}

/// Thirty scripted lift demos (full start ranges) and a generated ResNet-18, made once per test run
/// (`common::run_id`) by whichever harness or child asks first, under a lock, and reused by the
/// rest; their features are cached by encoder beside the demos, so each encoder's are computed
/// once a run too.
pub(super) fn fixtures() -> &'static (PathBuf, PathBuf) {
    static CELL: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    CELL.get_or_init(|| {
        let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
        let dir = tmp.join("train-fixtures");
        let (demos, encoder) = (dir.join("demos"), dir.join("r18.safetensors"));
        let lock = std::fs::File::create(tmp.join("train-fixtures.lock")).expect("lock file");
        lock.lock().expect("lock the fixtures");
        let marker = dir.join("made-by-run");
        let run = super::common::run_id();
        if std::fs::read_to_string(&marker).ok().as_deref() != Some(run.as_str()) {
            let _ = std::fs::remove_dir_all(&dir);
            mcr_ok(&[
                "collect",
                "--task",
                "lift",
                "--episodes",
                "30",
                "--out",
                demos.to_str().expect("utf-8"),
            ]);
            mcr::policy::encoder::write_generated(Backbone::Resnet18, 0, &encoder)
                .expect("save encoder");
            std::fs::write(&marker, &run).expect("marker");
        }
        (demos, encoder)
    })
}

/// The demos with features from the random ResNet-18.
fn demos() -> (DemoSet, Encoder, PathBuf) {
    demos_with(&fixtures().1)
}

fn demos_with(encoder_file: &Path) -> (DemoSet, Encoder, PathBuf) {
    let encoder = Encoder::load(encoder_file, Compute::cpu()).expect("encoder");
    let sha = mcr::weights::file_sha256(encoder_file).expect("hash");
    let observe = Observe::Features { encoder: &encoder, sha256: &sha };
    let set =
        load_demos(&fixtures().0, observe, &indicatif::ProgressBar::hidden()).expect("demos load");
    (set, encoder, encoder_file.to_owned())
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
/// 1000..) with the encoder in `precision`: the successes.
fn successes(policy: &Path, trials: u32, precision: &str) -> usize {
    let out = policy.join(format!("eval-{precision}"));
    let stdout = mcr_ok(&[
        "eval",
        "--precision",
        precision,
        "--task",
        "lift",
        "--policy",
        policy.to_str().expect("utf-8"),
        "--trials",
        &trials.to_string(),
        "--seed",
        "0",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(
        stdout.contains(if precision == "int8" { "(int8, sha256" } else { ".safetensors (sha256" }),
        "not the {precision} encoder:\n{stdout}"
    );
    let log = std::fs::read_to_string(out.join("trials.jsonl")).expect("trials.jsonl");
    let rows: Vec<serde_json::Value> =
        log.lines().map(|l| serde_json::from_str(l).expect("a JSON trial")).collect();
    assert_eq!(rows.len(), trials as usize, "one log line per trial");
    let ok = rows.iter().filter(|r| r["success"] == true).count();
    for r in &rows {
        // A lift that succeeded closed the gripper, so its turn after the close was watched.
        let turn = &r["turn_after_close_rad"];
        match turn.as_f64() {
            Some(rad) => assert!(rad.is_finite() && rad >= 0.0, "turn {rad} in {r}"),
            None => assert!(turn.is_null() && r["success"] == false, "no turn watched: {r}"),
        }
    }
    assert!(
        stdout.contains(&format!("| lift | {ok} / {trials} |")),
        "the table disagrees with the log:\n{stdout}"
    );
    ok
}

#[test]
fn the_standin_mcr_encoder_lifts_over_full_ranges_where_random_features_and_broken_pipelines_fail()
{
    // Its trials hang on the heads' random initialisation and batches: the same draws every run.
    if !super::common::in_own_process("train::the_standin_mcr_encoder_lifts_over_full_ranges_where_random_features_and_broken_pipelines_fail") {
        return;
    }
    let (set, encoder, encoder_file) = demos_with(&standin_encoder());
    let out = tempfile::tempdir().expect("tempdir");
    let bar = indicatif::ProgressBar::hidden();
    // Translation and gripper: the dimensions the lift expert actually varies.
    let moving = |r2: &[f64]| mean(&[r2[0], r2[1], r2[2], r2[6]]);

    let standin = Trainee::FrozenEncoder { encoder: &encoder, file: &encoder_file };
    let good =
        train(&set, &standin, &config(), &out.path().join("good"), false, &bar).expect("trains");
    let second_seed = TrainConfig { seed: 1, ..config() };
    train(&set, &standin, &second_seed, &out.path().join("good-1"), false, &bar).expect("trains");
    assert!(
        out.path().join("good/policy.toml").exists()
            && out.path().join("good/loss.png").exists()
            && out.path().join("good/train_report.json").exists()
    );
    assert!(
        good.train_nll.last() < good.train_nll.first(),
        "training NLL did not fall: {:?}",
        good.train_nll
    );

    // The same recipe on random features (the baseline the paper's table starts from).
    let (random_set, random_encoder, random_file) = demos();
    let random_trainee = Trainee::FrozenEncoder { encoder: &random_encoder, file: &random_file };
    let random =
        train(&random_set, &random_trainee, &config(), &out.path().join("random"), false, &bar)
            .expect("trains");
    // Labels shuffled in time within each episode: features no longer predict actions.
    let (mut shuffled, _, _) = demos_with(&standin_encoder());
    for e in &mut shuffled.episodes {
        let n = e.actions.size()[0];
        e.actions = e
            .actions
            .index_select(0, &tch::Tensor::randperm(n, (tch::Kind::Int64, tch::Device::Cpu)));
    }
    let bad_labels =
        train(&shuffled, &standin, &config(), &out.path().join("shuffled"), false, &bar)
            .expect("trains");
    // A head that never moves from its initialisation (learning rate 0): ten epochs, as its
    // weights stay where they are for any number, and their fifty-odd steps settle its BatchNorm statistics.
    let frozen_config = TrainConfig { learning_rate: 0.0, epochs: 10, ..config() };
    let frozen = train(&set, &standin, &frozen_config, &out.path().join("frozen"), false, &bar)
        .expect("trains");

    let r2 = |report: &mcr::train::TrainReport| {
        moving(report.val_action_r2.as_deref().expect("validation episodes"))
    };
    println!(
        "held-out R² (dx, dy, dz, gripper mean): stand-in MCR {:.3}, random features {:.3}, shuffled labels {:.3}, frozen head {:.3}",
        r2(&good),
        r2(&random),
        r2(&bad_labels),
        r2(&frozen)
    );
    // Two evaluations at a time: the suite gives each test's libtorch half the cores, and this
    // test is often the last one running.
    let evals = |runs: &[(&str, u32)]| -> Vec<usize> {
        runs.iter().map(|(run, trials)| successes(&out.path().join(run), *trials, "fp32")).collect()
    };
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| {
            evals(&[("good", 10), ("shuffled", BROKEN_TRIALS), ("frozen", BROKEN_TRIALS)])
        });
        let b = s.spawn(|| evals(&[("good-1", 10), ("random", 10)]));
        (a.join().expect("evaluations"), b.join().expect("evaluations"))
    });
    let (trained, shuffled_ok, frozen_ok, random_ok) = (a[0] + b[0], a[1], a[2], b[1]);
    // The good head's int8 encoder, calibrated on the demos and judged on held-out ones of them,
    // then two rollouts on it through mcr eval (its success against fp32's is a benchmark, in
    // docs/results.md: 30 trials each).
    super::int8::quantize_passes(&out.path().join("good"), &fixtures().0);
    let int8_ok = successes(&out.path().join("good"), 2, "int8");
    println!("held-out lift trials, full start ranges: stand-in MCR {trained} / 20 with two heads (int8 encoder {int8_ok} / 2), random features {random_ok} / 10, shuffled labels {shuffled_ok} / {BROKEN_TRIALS}, frozen head {frozen_ok} / {BROKEN_TRIALS}");
    // Measured on the 2-core AVX-512 EPYC with one libtorch thread, as the suite runs it, on
    // 2026-12-25: the head of seed 0 lifts 3 / 10 (held-out R² mean 0.90), seed 1's 10 / 10,
    // seed 2's 5 / 10; random features 2 / 10 (0.63), shuffled labels 0 / 3 (0.04), frozen head
    // 0 / 3 (−0.84). Before the held proprioception was fed 0 (06bcebe) the same seeds lifted 9,
    // 3 and 7 / 10: each code has a seed that would fail a one-head test, so the test takes two.
    assert!(
        trained >= MCR_AT_LEAST,
        "the stand-in MCR encoder's two policies lifted the bag in only {trained} of 20 held-out trials"
    );
    assert!(
        2 * random_ok < MCR_AT_LEAST && 2 * random_ok < trained,
        "random features did as well as MCR's: {random_ok} of 10 vs {trained} of 20"
    );
    assert_eq!((shuffled_ok, frozen_ok), (0, 0), "a broken pipeline should not succeed");
    assert!(
        r2(&good) > 0.5 && r2(&bad_labels) < 0.1 && r2(&frozen) < 0.05,
        "held-out R² out of line"
    );
}

#[test]
fn features_are_cached_by_episode_and_encoder_and_training_resumes() {
    let (first, encoder, encoder_file) = demos();
    let (second, _, _) = demos();
    assert_eq!(
        second.cached,
        second.episodes.len(),
        "every episode should come from the cache the second time"
    );
    assert_eq!(second.encoded_frames, 0);
    for (a, b) in first.episodes.iter().zip(&second.episodes) {
        assert!(a.observations.equal(&b.observations), "{}: cached features differ", a.name);
    }
    // Another encoder does not reuse them: on two of the demos (each encoder encodes every frame
    // it is not given from the cache, so two are as telling as thirty and cost a fifteenth).
    let other_file = tempfile::tempdir().expect("tempdir");
    let two = other_file.path().join("two");
    std::fs::create_dir(&two).expect("mkdir");
    for e in first.episodes.iter().take(2) {
        std::fs::copy(fixtures().0.join(&e.name), two.join(&e.name)).expect("copy a demo");
    }
    let encoder_sha = mcr::weights::file_sha256(&encoder_file).expect("hash");
    let observe = Observe::Features { encoder: &encoder, sha256: &encoder_sha };
    let by_first = load_demos(&two, observe, &indicatif::ProgressBar::hidden()).expect("loads");
    assert_eq!((by_first.episodes.len(), by_first.cached), (2, 0));
    let other_path = other_file.path().join("r18b.safetensors");
    mcr::policy::encoder::write_generated(Backbone::Resnet18, 1, &other_path).expect("save");
    let other = Encoder::load(&other_path, Compute::cpu()).expect("load");
    let sha = mcr::weights::file_sha256(&other_path).expect("hash");
    let observe = Observe::Features { encoder: &other, sha256: &sha };
    let third = load_demos(&two, observe, &indicatif::ProgressBar::hidden()).expect("loads");
    assert_eq!(third.cached, 0, "features of another encoder must not come from this one's cache");

    // Resume: 4 epochs, then on to 8 from the checkpoint.
    let out = tempfile::tempdir().expect("tempdir");
    let bar = indicatif::ProgressBar::hidden();
    let cfg = |epochs| TrainConfig { epochs, ..TrainConfig::default() };
    let frozen = Trainee::FrozenEncoder { encoder: &encoder, file: &encoder_file };
    let early = train(&second, &frozen, &cfg(10), out.path(), false, &bar).expect("trains");
    // The proprioception dimensions the training episodes held under 0.02 are fed to the head as
    // 0 (the scripted lift keeps the tool vertical: wrist_2 and the z row of the flange's axes).
    let held = Policy::load_for_features(out.path(), Compute::cpu())
        .expect("the bundle loads")
        .manifest()
        .normalization
        .proprio_held
        .clone();
    let trained: Vec<_> = second
        .episodes
        .iter()
        .filter(|e| early.train_episodes.contains(&e.name))
        .map(|e| e.proprio.shallow_clone())
        .collect();
    let spread = Vec::<f64>::try_from(
        Tensor::cat(&trained, 0).to_kind(Kind::Double).std_dim(0, false, false),
    )
    .expect("spreads");
    let below: Vec<usize> = (0..spread.len()).filter(|&i| spread[i] < 0.02).collect();
    assert_eq!(held, below, "spreads {spread:?}");
    assert!(held.contains(&4) && held.contains(&11), "{held:?}");
    let resumed = train(&second, &frozen, &cfg(20), out.path(), true, &bar).expect("resumes");
    assert_eq!(resumed.train_nll.len(), 20);
    assert_eq!(resumed.train_nll[..10], early.train_nll[..], "a resume keeps the curve so far");
    assert!(resumed.steps > early.steps);
    // A resume over other demos is refused.
    let mut changed = second;
    changed.sha256 = "something else".into();
    let e = train(&changed, &frozen, &cfg(30), out.path(), true, &bar).expect_err("changed demos");
    assert!(e.to_string().contains("demos changed"), "{e}");

    // A refit: no held-out episodes, every one trains the head, and the last epoch is the head
    // (nothing held out can choose another).
    let refit = tempfile::tempdir().expect("tempdir");
    let all = TrainConfig { val_fraction: 0.0, ..cfg(6) };
    let report = train(&changed, &frozen, &all, refit.path(), false, &bar).expect("refits");
    assert!(report.val_episodes.is_empty(), "{:?}", report.val_episodes);
    assert_eq!(report.train_episodes.len(), changed.episodes.len());
    assert_eq!((report.best_epoch, report.val_action_r2), (5, None));
    for share in [1.0, -0.1, f64::NAN] {
        let bad = TrainConfig { val_fraction: share, ..cfg(2) };
        let e = train(&changed, &frozen, &bad, refit.path(), false, &bar).expect_err("refused");
        assert!(e.to_string().contains("val_fraction"), "{share}: {e}");
    }
    // Refused before anything is written, where it once failed reading a head never saved; a
    // batch too small for BatchNorm is refused by the head.
    for (batch_size, epochs, says) in [(256, 0, "0 epochs"), (1, 2, "at least 2 samples")] {
        let bad = TrainConfig { batch_size, ..cfg(epochs) };
        let e = train(&changed, &frozen, &bad, refit.path(), false, &bar).expect_err("refused");
        assert!(e.to_string().contains(says), "batch {batch_size}, {epochs} epochs: {e}");
    }
    let untouched = tempfile::tempdir().expect("tempdir");
    let bad = TrainConfig { val_fraction: 2.0, ..cfg(2) };
    train(&changed, &frozen, &bad, untouched.path(), false, &bar).expect_err("refused");
    assert_eq!(std::fs::read_dir(untouched.path()).expect("ls").count(), 0, "a refused run wrote");
}

fn load_err(dir: &Path) -> TrainError {
    let encoder = Encoder::generated(Backbone::Resnet18, 0, Compute::cpu());
    let observe = Observe::Features { encoder: &encoder, sha256: "0123456789abcdef0123" };
    match load_demos(dir, observe, &indicatif::ProgressBar::hidden()) {
        Ok(_) => panic!("{} should be refused", dir.display()),
        Err(e) => e,
    }
}

#[test]
fn bad_demo_sets_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = load_err(dir.path());
    assert!(e.to_string().contains("no .mcap episodes"), "{e}");

    tiny_episode(&dir.path().join("a.mcap"), 10.0, 64, 48, 3, true);
    tiny_episode(&dir.path().join("b.mcap"), 5.0, 64, 48, 3, true);
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("b.mcap") && e.contains("5 Hz") && e.contains("10 Hz"), "{e}");

    std::fs::remove_file(dir.path().join("b.mcap")).expect("rm");
    tiny_episode(&dir.path().join("c.mcap"), 10.0, 32, 24, 3, true);
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("c.mcap") && e.contains("32x24"), "{e}");

    std::fs::remove_file(dir.path().join("c.mcap")).expect("rm");
    tiny_episode(&dir.path().join("d.mcap"), 10.0, 64, 48, 0, true);
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("d.mcap") && e.contains("zero steps"), "{e}");

    std::fs::remove_file(dir.path().join("d.mcap")).expect("rm");
    std::fs::write(dir.path().join("e.mcap"), b"\x89MCAP0\r\ntruncated").expect("write");
    let e = load_err(dir.path()).to_string();
    assert!(e.contains("e.mcap"), "{e}");
}

/// Learning from scratch learns: DrQ-v2's conv net trained with the head explains more of the
/// held-out actions than the same net frozen at its random initialisation with a head trained on
/// its features; an interrupted run resumes with its encoder; the bundle carries the trained
/// encoder as a learning-from-scratch file and `mcr eval` runs it.
#[test]
fn learning_from_scratch_beats_the_frozen_random_net_and_resumes() {
    let demos = fixtures().0.to_str().expect("utf-8").to_owned();
    let out = tempfile::tempdir().expect("tempdir");
    let path = |name: &str| out.path().join(name).to_str().expect("utf-8").to_owned();
    let train = |extra: &[&str]| {
        let mut args =
            vec!["train", "--demos", &demos, "--lr", "1e-3", "--batch", "64", "--threads", "1"];
        args.extend_from_slice(extra);
        mcr_ok(&args)
    };
    let report = |name: &str| -> mcr::train::TrainReport {
        let text = std::fs::read_to_string(out.path().join(name).join("train_report.json"))
            .expect("train_report.json");
        serde_json::from_str(&text).expect("a report")
    };
    let scratch = path("scratch");
    train(&["--from-scratch", "--out", &scratch, "--epochs", &(SCRATCH_EPOCHS / 2).to_string()]);
    let early = report("scratch");
    let stdout = train(&[
        "--from-scratch",
        "--out",
        &scratch,
        "--epochs",
        &SCRATCH_EPOCHS.to_string(),
        "--resume",
    ]);
    let learnt = report("scratch");
    assert_eq!(learnt.train_nll.len(), SCRATCH_EPOCHS);
    assert_eq!(
        learnt.train_nll[..SCRATCH_EPOCHS / 2],
        early.train_nll[..],
        "the resume kept the curve"
    );
    assert!(stdout.contains("trained from scratch"), "{stdout}");
    train(&["--random-encoder", "conv4", "--out", &path("random"), "--epochs", "100"]);
    let random = report("random");
    assert_eq!(learnt.val_episodes, random.val_episodes, "both hold out the same episodes");

    // Translation and gripper: the dimensions the lift expert actually varies.
    let r2 = |r: &mcr::train::TrainReport| {
        let r2 = r.val_action_r2.as_deref().expect("validation episodes");
        mean(&[r2[0], r2[1], r2[2], r2[6]])
    };
    println!(
        "held-out R² (dx, dy, dz, gripper mean): from scratch {:.3} after {SCRATCH_EPOCHS} epochs in {:.0} s, frozen random conv4 {:.3}",
        r2(&learnt),
        learnt.seconds,
        r2(&random)
    );
    assert!(
        r2(&learnt) > r2(&random) + 0.05,
        "from scratch {:.3} is no better than the frozen random net's {:.3}",
        r2(&learnt),
        r2(&random)
    );

    let manifest = mcr::policy::Manifest::read(Path::new(&scratch)).expect("manifest");
    assert_eq!(manifest.encoder.file, Path::new(mcr::train::SCRATCH_ENCODER_FILE));
    assert_eq!(manifest.encoder.backbone, Backbone::Conv4);
    let encoder = Encoder::load(&Path::new(&scratch).join(&manifest.encoder.file), Compute::cpu())
        .expect("the bundle's encoder loads");
    assert_eq!(encoder.family(), mcr::weights::Family::Lfs);
    let initial = out.path().join("initial.safetensors");
    mcr::policy::encoder::write_generated(Backbone::Conv4, 0, &initial).expect("save");
    let initial = Encoder::load(&initial, Compute::cpu()).expect("loads");
    assert!(
        encoder.agreement_with(&initial).expect("compares") < 0.999,
        "the encoder did not train"
    );
    let eval = mcr_ok(&[
        "eval",
        "--task",
        "lift",
        "--policy",
        &scratch,
        "--trials",
        "1",
        "--max-steps",
        "20",
        "--out",
        &path("eval"),
    ]);
    assert!(eval.contains("| lift | "), "{eval}");
}
