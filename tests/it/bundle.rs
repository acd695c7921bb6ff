//! Policy bundles: a saved policy acts exactly as the one in memory, and every way a bundle
//! can disagree with itself is an error that names the file and what differs.

use std::path::{Path, PathBuf};

use mcr::policy::bundle::{EncoderRef, Normalization, HEAD_FILE, MANIFEST_FILE};
use mcr::policy::{Compute, Encoder, Head, Manifest, Policy, PolicyError};
use mcr::spaces::{ImageFrame, Observation, Proprio, RemoteFeatures, Sight};
use mcr::weights::{self, Backbone};
use nalgebra::{Rotation3, Vector3};
use tch::Device;

struct Saved {
    _dir: tempfile::TempDir,
    bundle: PathBuf,
    encoder: PathBuf,
}

fn observation() -> Observation {
    let data = (0..320 * 240 * 3).map(|i| ((i * 7) % 251) as u8).collect();
    Observation {
        sight: Sight::Frame(std::sync::Arc::new(ImageFrame::rgb8(320, 240, data))),
        proprio: Proprio {
            joint_positions_rad: [0.1, -1.5, 1.4, -1.6, -1.57, 0.2],
            ee_position_m: Vector3::new(0.45, 0.1, 0.3),
            base_from_ee: Rotation3::from_euler_angles(3.1, 0.1, -0.2),
            gripper: 0.3,
        },
    }
}

fn normalization() -> Normalization {
    Normalization {
        proprio_mean: (0..16).map(|i| i as f32 * 0.01).collect(),
        proprio_std: (0..16).map(|i| 0.5 + i as f32 * 0.1).collect(),
        action_mean: vec![0.001, -0.002, 0.0, 0.0, 0.01, 0.0, 0.5],
        action_std: vec![0.01, 0.01, 0.02, 0.05, 0.05, 0.05, 0.5],
        // wrist_2 and the vertical component of the flange's x axis, as vertical-tool demos hold them.
        proprio_held: vec![4, 11],
    }
}

/// A ResNet-18 policy (small and quick) saved as policies/<p>/ with its encoder beside it.
fn save_policy() -> (Saved, Policy) {
    let dir = tempfile::tempdir().expect("tempdir");
    let encoder_path = dir.path().join("encoders/r18.safetensors");
    std::fs::create_dir_all(encoder_path.parent().expect("has parent")).expect("mkdir");
    mcr::policy::encoder::write_generated(Backbone::Resnet18, 5, &encoder_path)
        .expect("save encoder");
    let encoder = Encoder::load(&encoder_path, Compute::cpu()).expect("load encoder");
    let sha256 = weights::file_sha256(&encoder_path).expect("hash");
    let enc_ref = EncoderRef::new("../encoders/r18.safetensors".into(), sha256, &encoder);
    let manifest = Manifest::new(enc_ref, normalization(), 10.0);
    let head = Head::new(manifest.head_dims(), Device::Cpu);
    let policy = Policy::new(manifest, encoder, head).expect("consistent parts");
    let bundle = dir.path().join("policy");
    policy.save(&bundle).expect("save bundle");
    (Saved { _dir: dir, bundle, encoder: encoder_path }, policy)
}

fn edit_manifest(bundle: &Path, from: &str, to: &str) {
    let path = bundle.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path).expect("manifest");
    assert!(text.contains(from), "manifest has no {from:?}:\n{text}");
    std::fs::write(&path, text.replacen(from, to, 1)).expect("write manifest");
}

#[test]
fn a_loaded_bundle_acts_exactly_like_the_saved_policy() {
    let (saved, mut original) = save_policy();
    let mut loaded = Policy::load(&saved.bundle, Compute::cpu()).expect("bundle loads");
    let obs = observation();
    let a = original.act(&obs).expect("acts");
    let b = loaded.act(&obs).expect("acts");
    assert_eq!(a, b);
    assert!(a.to_vector().iter().any(|&x| x != 0.0));
}

#[test]
fn held_proprioception_dimensions_do_not_reach_the_head() {
    let (saved, _) = save_policy();
    let manifest = std::fs::read_to_string(saved.bundle.join(MANIFEST_FILE)).expect("manifest");
    assert!(manifest.contains("proprio_held = ["), "{manifest}");
    let mut policy = Policy::load(&saved.bundle, Compute::cpu()).expect("bundle loads");
    let act = |policy: &mut Policy, change: &dyn Fn(&mut Proprio)| {
        let mut obs = observation();
        change(&mut obs.proprio);
        policy.act(&obs).expect("acts")
    };
    let before = act(&mut policy, &|_| {});
    // wrist_2 pushed a radian off, as contact pushed it in the stand-in (dimension 4, held).
    let pushed_held = act(&mut policy, &|p| p.joint_positions_rad[4] += 1.0);
    assert_eq!(pushed_held, before, "a held dimension moved the head's action");
    // The same push on a dimension the demos varied does move it.
    let pushed = act(&mut policy, &|p| p.joint_positions_rad[3] += 1.0);
    assert_ne!(pushed, before, "wrist_1 is not held and must reach the head");
}

#[test]
fn bundle_mismatches_name_the_field_or_file() {
    let (saved, _) = save_policy();
    let load_err = |bundle: &Path| {
        Policy::load(bundle, Compute::cpu()).expect_err("must not load").to_string()
    };

    edit_manifest(&saved.bundle, "action_dim = 7", "action_dim = 6");
    let err = load_err(&saved.bundle);
    assert!(err.contains("head.action_dim") && err.contains(MANIFEST_FILE), "{err}");
    edit_manifest(&saved.bundle, "action_dim = 6", "action_dim = 7\nactoin_scale = 1.0");
    let err = load_err(&saved.bundle);
    assert!(err.contains("actoin_scale"), "unknown fields must be named: {err}");
    edit_manifest(&saved.bundle, "\nactoin_scale = 1.0", "");
    edit_manifest(&saved.bundle, "action_scale = 1.0", "action_scale = 3.0");
    assert!(load_err(&saved.bundle).contains("action_scale"));
    edit_manifest(&saved.bundle, "action_scale = 3.0", "action_scale = 1.0");
    for (from, to) in [("    4,\n    11,", "    11,\n    4,"), ("    11,\n]", "    16,\n]")] {
        edit_manifest(&saved.bundle, from, to);
        let err = load_err(&saved.bundle);
        assert!(err.contains("normalization.proprio_held") && err.contains("ascending"), "{err}");
        edit_manifest(&saved.bundle, to, from);
    }
    Policy::load(&saved.bundle, Compute::cpu()).expect("restored bundle loads again");

    // A different encoder file under the same name: the hash catches it.
    mcr::policy::encoder::write_generated(Backbone::Resnet18, 6, &saved.encoder)
        .expect("overwrite");
    let err = load_err(&saved.bundle);
    assert!(
        matches!(Policy::load(&saved.bundle, Compute::cpu()), Err(PolicyError::EncoderHash { .. })),
        "{err}"
    );
    assert!(err.contains("r18.safetensors"), "{err}");
}

#[test]
fn head_file_problems_name_the_file() {
    let (saved, _) = save_policy();
    let head = saved.bundle.join(HEAD_FILE);
    let load_err =
        || Policy::load(&saved.bundle, Compute::cpu()).expect_err("must not load").to_string();

    // Wrong dtype: the same tensors as f64.
    let good = std::fs::read(&head).expect("head");
    let st = safetensors::SafeTensors::deserialize(&good).expect("valid");
    let doubled: Vec<(String, Vec<u8>, Vec<usize>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| {
            let bytes = v
                .data()
                .chunks_exact(4)
                .flat_map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_le_bytes())
                .collect();
            (n, bytes, v.shape().to_vec())
        })
        .collect();
    let views: Vec<(&str, safetensors::tensor::TensorView)> = doubled
        .iter()
        .map(|(n, b, s)| {
            (
                n.as_str(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F64, s.clone(), b)
                    .expect("view"),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, &head).expect("write f64 head");
    let err = load_err();
    assert!(
        err.contains("F64") && err.contains("expected F32") && err.contains(HEAD_FILE),
        "{err}"
    );

    // Wrong width: a head trained with another hidden size.
    let dims =
        mcr::policy::HeadDims { feature_dim: 512, proprio_dim: 16, hidden_dim: 256, action_dim: 7 };
    Head::new(dims, Device::Cpu).save(&head).expect("save narrow head");
    let err = load_err();
    assert!(err.contains("tensor fc1.bias has shape [256], expected [1024]"), "{err}");

    std::fs::remove_file(&head).expect("rm");
    let err = load_err();
    assert!(err.contains(HEAD_FILE) && err.contains("cannot read"), "{err}");
}

#[test]
fn bad_observations_are_errors_not_actions() {
    let (_saved, mut policy) = save_policy();
    let mut obs = observation();
    obs.proprio.joint_positions_rad[2] = f64::NAN;
    assert!(matches!(policy.act(&obs), Err(PolicyError::NonFinite { what: "proprioception" })));

    let frame_of = |obs: &Observation| match &obs.sight {
        Sight::Frame(f) => (**f).clone(),
        Sight::Features(_) => unreachable!("observation() is a frame"),
    };
    let mut obs = observation();
    let mut frame = frame_of(&obs);
    frame.encoding = "yuv422".into();
    obs.sight = Sight::Frame(std::sync::Arc::new(frame));
    let err = policy.act(&obs).expect_err("unsupported encoding");
    assert!(err.to_string().contains("yuv422"), "{err}");

    let mut obs = observation();
    let mut frame = frame_of(&obs);
    frame.data.truncate(1000);
    obs.sight = Sight::Frame(std::sync::Arc::new(frame));
    assert!(matches!(policy.act(&obs), Err(PolicyError::Frame(_))));
}

#[test]
fn remote_features_act_as_the_local_encoder_and_a_wrong_encoder_is_refused_naming_both() {
    let (saved, mut whole) = save_policy();
    let obs = observation();
    let local = whole.act(&obs).expect("local encoder");
    let Sight::Frame(frame) = &obs.sight else { unreachable!("a frame") };
    let remote = whole.remote_features(frame).expect("features");
    assert_eq!(remote.encoder_sha256, whole.manifest().encoder.sha256);
    let with = |f: RemoteFeatures| Observation {
        sight: Sight::Features(std::sync::Arc::new(f)),
        proprio: obs.proprio.clone(),
    };
    assert_eq!(
        whole.act(&with(remote.clone())).expect("remote features"),
        local,
        "the head on served features must act as the whole policy"
    );

    // The robot PC of a split deployment loads the head only: its bundle need not carry the
    // encoder, and it acts on served features as the whole policy does.
    std::fs::remove_file(&saved.encoder).expect("remove the encoder");
    assert!(Policy::load(&saved.bundle, Compute::cpu()).is_err(), "the whole policy needs it");
    let mut policy = Policy::load_for_features(&saved.bundle, Compute::cpu()).expect("head only");
    assert_eq!(policy.act(&with(remote.clone())).expect("served features"), local);
    let e = policy.act(&obs).expect_err("a camera frame, no encoder").to_string();
    assert!(e.contains("without its encoder") && e.contains("mcr serve"), "{e}");
    assert!(matches!(policy.encoder(), Err(PolicyError::NoEncoder)));

    let ours = remote.encoder_sha256.clone();
    let other = "0".repeat(64);
    let e = policy
        .act(&with(RemoteFeatures { encoder_sha256: other.clone(), ..remote.clone() }))
        .expect_err("another encoder")
        .to_string();
    assert!(e.contains(&other) && e.contains(&ours) && e.contains("mcr serve"), "{e}");
    let e = policy
        .act(&with(RemoteFeatures { preprocess: "v0".into(), ..remote.clone() }))
        .expect_err("preprocessing")
        .to_string();
    assert!(e.contains("\"v0\"") && e.contains("same mcr version"), "{e}");
    let e = policy
        .act(&with(RemoteFeatures { values: remote.values[..10].to_vec(), ..remote.clone() }))
        .expect_err("length")
        .to_string();
    assert!(e.contains("10 features arrived"), "{e}");
    let e = policy.check_rate(15.0).expect_err("another rate").to_string();
    assert!(
        e.contains("15 Hz")
            && e.contains(&format!("{} Hz", policy.manifest().control_rate_hz))
            && e.contains("control.rate_hz"),
        "{e}"
    );
    assert!(policy.check_rate(policy.manifest().control_rate_hz).is_ok());
    let mut nan = remote.values.clone();
    nan[3] = f32::NAN;
    assert!(matches!(
        policy.act(&with(RemoteFeatures { values: nan, ..remote })),
        Err(PolicyError::NonFinite { .. })
    ));
}

/// The two scenes of scripts/bench_reaction.py: gradients and blocks, and their negative rolled.
fn bench_scene(negative: bool) -> ImageFrame {
    let (w, h) = (640usize, 480usize);
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            // The negative is rolled by (120, 160) pixels.
            let (sx, sy) = if negative { ((x + w - 160) % w, (y + h - 120) % h) } else { (x, y) };
            let px = [
                (sx * 255 / w) as u8,
                (sy * 255 / h) as u8,
                if (sx / 32 + sy / 32) % 2 == 1 { 200 } else { 0 },
            ];
            data.extend(px.map(|v| if negative { 255 - v } else { v }));
        }
    }
    ImageFrame::rgb8(w as u32, h as u32, data)
}

#[test]
fn the_benchmark_bundle_runs_and_its_commands_follow_the_scene_inside_every_limit() {
    use mcr::config::{read_toml, Home};
    use mcr::robot::kinematics;
    use mcr::robot::safety::{Clamps, Limits, SafetyFilter, Workspace};

    let dir = tempfile::tempdir().expect("tempdir");
    let generated = dir.path().join("generated");
    let path = |p: &Path| p.to_str().expect("a UTF-8 temp path").to_owned();
    let out =
        crate::common::mcr_ok(&["bench", "bundle", &path(&generated), "--backbone", "resnet18"]);
    assert!(out.contains("never on a robot"), "{out}");
    let again = crate::common::mcr_err(&["bench", "bundle", &path(&generated)]);
    assert!(again.contains("already exists"), "{again}");
    let stalled = dir.path().join("zero-rate");
    let zero = crate::common::mcr_err(&[
        "bench",
        "bundle",
        &path(&stalled),
        "--backbone",
        "resnet18",
        "--rate-hz",
        "0",
    ]);
    assert!(
        zero.contains("control_rate_hz"),
        "a bundle mcr run would refuse must not be written: {zero}"
    );
    assert!(!stalled.exists(), "a refused bundle leaves no folder behind");
    // The same encoder by path, and the same seed for the head: the same policy.
    let by_path = dir.path().join("by-path");
    crate::common::mcr_ok(&[
        "bench",
        "bundle",
        &path(&by_path),
        "--encoder",
        &path(&generated.join("encoder.safetensors")),
    ]);

    let repo = crate::common::repo();
    let limits: Limits = read_toml(&repo.join("calib/ur5e_limits.toml")).expect("limits");
    let workspace: Workspace = read_toml(&repo.join("calib/workspace.toml")).expect("workspace");
    let home: Home = read_toml(&repo.join("calib/home.toml")).expect("home");
    let filter =
        SafetyFilter::new(limits.clone(), workspace, mcr::robot::safety::Horizon::ONE_PERIOD);
    let q = home.joint_positions_rad;
    let mut policies = [&generated, &by_path]
        .map(|b| Policy::load(b, Compute::cpu()).expect("the bundle loads as mcr run loads it"));
    assert_eq!(policies[0].manifest().control_rate_hz, 10.0);
    let mut commands = Vec::new();
    for negative in [false, true] {
        let obs = Observation::of_frame(
            std::sync::Arc::new(bench_scene(negative)),
            kinematics::proprio(&q, 0.0),
        );
        let [a, b] = &mut policies;
        let action = a.act(&obs).expect("acts");
        assert_eq!(
            action,
            b.act(&obs).expect("acts"),
            "an encoder by path must make the same policy"
        );
        let command = filter.filter(&action, &q, 0.1).expect("finite");
        assert_eq!(
            command.clamps,
            Clamps::default(),
            "the benchmark policy's command must pass the filter unchanged: {command:?}"
        );
        let speed = command.linear_m_s.norm();
        assert!(
            (1e-3..limits.max_linear_m_s).contains(&speed),
            "{speed} m/s is not a keyboard demo's speed"
        );
        commands.push(command.linear_m_s);
    }
    let apart = (commands[0] - commands[1]).norm();
    assert!(
        apart > 0.1 * commands[0].norm(),
        "the two scenes' commands are only {apart} m/s apart: a reaction would not show"
    );
}

#[test]
fn int8_rules_name_what_is_missing_or_wrong() {
    use mcr::policy::Precision;
    let (saved, _) = save_policy();
    let err = Policy::load(&saved.bundle, Compute::new(Device::Cpu, Precision::Int8))
        .expect_err("no int8 encoder")
        .to_string();
    assert!(err.contains("carries no int8 encoder") && err.contains("mcr quantize"), "{err}");
    // auto with allow_int8 on a bundle without one is fp32, not an error.
    let auto = Policy::load(
        &saved.bundle,
        Compute { device: Device::Cpu, precision: Precision::Auto, allow_int8: true },
    )
    .expect("auto loads");
    assert_ne!(auto.encoder().unwrap().precision(), Precision::Int8);

    // An [encoder.int8] table whose figures are below the guard's is refused, naming the field.
    let table = |cosine: f64, r2: f64| {
        format!(
            "\n[encoder.int8]\nfile = \"encoder.int8.pt\"\nsha256 = \"{}\"\ntorch = \"2.15.0\"\nengine = \"x86\"\nfp32_blocks = 0\n\
             calibration_sha256 = \"{}\"\ncalibration_frames = 64\ncalibration_episodes = [\"a.mcap\"]\nheldout_frames = 64\n\
             heldout_episodes = [\"b.mcap\"]\nmean_cosine = {cosine}\nmin_cosine = {cosine}\naction_r2 = {r2}\n\n[head]",
            "0".repeat(64),
            "1".repeat(64)
        )
    };
    for (cosine, r2, field) in
        [(0.99, 0.99, "encoder.int8.mean_cosine"), (0.999, 0.9, "encoder.int8.action_r2")]
    {
        let text = std::fs::read_to_string(saved.bundle.join(MANIFEST_FILE)).expect("manifest");
        let edited = text.replacen("\n[head]", &table(cosine, r2), 1);
        let copy = saved.bundle.with_file_name(format!("edited-{field}"));
        std::fs::create_dir_all(&copy).expect("mkdir");
        std::fs::write(copy.join(MANIFEST_FILE), edited).expect("write");
        let err = mcr::policy::Manifest::read(&copy).expect_err("below the guard").to_string();
        assert!(err.contains(field) && err.contains("mcr quantize"), "{err}");
    }
}
