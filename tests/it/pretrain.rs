//! MCR pre-training: the objectives against a PyTorch reference (values and gradients), the
//! trainable encoder against the runtime's, and `mcr dataset` → `mcr pretrain` end to end (each
//! loss falls, resume continues the curve, bad data is refused naming the file).

use std::path::Path;

use mcr::pretrain::{Heads, TrainableEncoder};
use mcr::weights::{read_f32_safetensors, Backbone, Tensor32};
use tch::{Device, Kind, Tensor};

use super::common::{mcr_err, mcr_ok, rel_diff, run_python, tensor, tiny_episode};

#[test]
fn objectives_match_pytorch_in_value_and_gradient() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("pretrain-reference");
    run_python("pretrain_reference.py", &[&dir]);
    let weights = read_f32_safetensors(&dir.join("heads.safetensors")).expect("heads file");
    let case = read_f32_safetensors(&dir.join("case.safetensors")).expect("case file");
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let heads = Heads::new(&vs.root(), 32, mcr::pretrain::DataDims::CELL);
    let vars = vs.variables();
    assert_eq!(
        vars.len(),
        weights.len(),
        "same parameters as PyTorch's heads: {:?}",
        vars.keys().collect::<Vec<_>>()
    );
    tch::no_grad(|| {
        for (name, var) in &vars {
            let src = weights.get(name).unwrap_or_else(|| panic!("PyTorch has no {name}"));
            var.shallow_clone().copy_(&tensor(src));
        }
    });
    let z = tensor(&case["z"]).set_requires_grad(true);
    let index = |k: &str| tensor(&case[k]).to_kind(Kind::Int64);
    let losses = heads.losses(
        &z,
        &tensor(&case["windows"]),
        &tensor(&case["actions"]),
        &index("shuffles_s0"),
        &index("shuffles_s2"),
    );
    for (name, got) in [("tcl", &losses.tcl), ("dyn", &losses.dynamics), ("act", &losses.action)] {
        let (got, want) = (got.double_value(&[]), f64::from(case[name].data[0]));
        println!("{name}: mcr {got:.6}, PyTorch {want:.6}");
        assert!((got - want).abs() <= 1e-4 * want.abs(), "{name}: {got} vs PyTorch's {want}");
    }
    losses.total(mcr::pretrain::ObjectiveSet::MCR).backward();
    let d = rel_diff(&z.grad(), &tensor(&case["grad_z"]));
    println!("gradient with respect to the features: relative difference {d:.2e}");
    assert!(d < 1e-4, "gradient with respect to the features differs by {d:e}");
    for (name, var) in &vars {
        let d = rel_diff(&var.grad(), &tensor(&case[&format!("grad.{name}")]));
        assert!(d < 1e-4, "gradient of {name} differs by {d:e}");
    }
    // Each term alone: switching one off removes exactly its share.
    let only_tcl = losses
        .total(mcr::pretrain::ObjectiveSet { tcl: true, dynamics: false, action: false })
        .double_value(&[]);
    assert!((only_tcl - losses.tcl.double_value(&[])).abs() < 1e-9);
}

#[test]
fn the_trainable_encoder_computes_what_the_runtime_loads() {
    tch::manual_seed(4);
    let enc = TrainableEncoder::new(Backbone::Resnet18, Device::Cpu, Kind::Float);
    let images = Tensor::randn([3, 3, 224, 224], (Kind::Float, Device::Cpu));
    let ours = tch::no_grad(|| enc.forward(&images, false));
    // Through the encoder file: the runtime's own loader and tch's own ResNet forward.
    let file = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("trainable-resnet18.safetensors");
    let map: mcr::weights::TensorMap = enc
        .var_store()
        .variables()
        .into_iter()
        .map(|(n, t)| {
            let flat = t.flatten(0, -1);
            (
                n,
                Tensor32 {
                    shape: t.size().iter().map(|&d| d as usize).collect(),
                    data: Vec::<f32>::try_from(&flat).expect("f32"),
                },
            )
        })
        .collect();
    mcr::weights::write_safetensors(
        &file,
        &map,
        [("mcr.backbone".to_owned(), "resnet18".to_owned())].into_iter().collect(),
    )
    .expect("writes");
    let runtime = mcr::policy::Encoder::load(&file, mcr::policy::Compute::cpu())
        .expect("the runtime loads it");
    let theirs = runtime.encode(&images).expect("encodes");
    let d = rel_diff(&ours, &theirs);
    println!("trainable vs runtime ResNet-18 features: relative difference {d:.2e}");
    assert!(d < 1e-4, "the pre-training forward pass is not the runtime's ResNet: {d:e}");
    // bfloat16 compute stays close (the weights stay fp32).
    let bf16 = TrainableEncoder::new(Backbone::Resnet18, Device::Cpu, Kind::BFloat16);
    tch::no_grad(|| {
        for (name, var) in bf16.var_store().variables() {
            var.shallow_clone().copy_(&enc.var_store().variables()[&name]);
        }
    });
    let low = tch::no_grad(|| bf16.forward(&images, false));
    let cos = Tensor::cosine_similarity(&low, &ours, 1, 1e-8).min().double_value(&[]);
    println!("bf16 vs fp32 features: cosine {cos:.4}");
    assert!(cos > 0.99, "bf16 compute drifted: cosine {cos}");
    assert!(
        bf16.var_store().variables().values().all(|v| v.kind() == Kind::Float),
        "weights stay fp32"
    );
}

/// Every loss term per step of a finished run.
fn curves(out: &Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(mcr::pretrain::work_dir(out).join(mcr::pretrain::REPORT_FILE))
            .expect("curves.json");
    serde_json::from_str(&text).expect("json")
}

fn series(report: &serde_json::Value, name: &str) -> Vec<f64> {
    report[name].as_array().expect("series").iter().map(|v| v.as_f64().expect("number")).collect()
}

#[test]
fn dataset_then_pretrain_lowers_every_loss_resumes_and_refuses_bad_data() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    // 24 episodes: the plan's first eight rounds of the three scenes reach every operator.
    let dataset = |extra: &[&str]| {
        let mut args = vec!["dataset", "--episodes", "24", "--play-steps", "30"];
        args.extend_from_slice(&["--first-seed", "50000", "--out", data.to_str().expect("utf8")]);
        args.extend_from_slice(extra);
        args.iter().map(|a| a.to_string()).collect::<Vec<_>>()
    };
    let out = mcr_ok(&dataset(&[]));
    assert!(out.contains("24 episodes"), "{out}");
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data.join("dataset.json")).expect("dataset.json"),
    )
    .expect("json");
    let episodes = manifest["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 24);
    for kind in ["expert", "noisy", "play"] {
        assert!(
            episodes.iter().any(|e| e["collection"] == kind),
            "no {kind} episode in {manifest}"
        );
    }
    for task in ["lift", "sweep", "rearrange"] {
        assert_eq!(episodes.iter().filter(|e| e["task"] == task).count(), 8, "{task}");
    }
    let err = mcr_err(&[
        "dataset",
        "--episodes",
        "1",
        "--first-seed",
        "1000",
        "--out",
        data.to_str().expect("utf8"),
    ]);
    assert!(err.contains("overlaps"), "{err}");
    // A dataset is never overwritten; --resume records what is missing, the same as before.
    let err = mcr_err(&dataset(&[]));
    assert!(
        err.contains("already holds a dataset of 24 episodes") && err.contains("--resume"),
        "{err}"
    );
    let last = episodes[23]["file"].as_str().expect("file");
    std::fs::remove_file(data.join(last)).expect("rm the last episode");
    let part = data.join(format!("{last}.part"));
    std::fs::write(&part, b"\x89MCAP0\r\ncut off by a kill").expect("a partial recording");
    let out = mcr_ok(&dataset(&["--resume"]));
    assert!(out.contains("24 episodes"), "{out}");
    let resumed: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data.join("dataset.json")).expect("dataset.json"),
    )
    .expect("json");
    assert_eq!(resumed["episodes"], manifest["episodes"], "a resumed dataset differs");
    assert!(data.join(last).is_file() && !part.exists());
    // The variations are visual only: a noisy-expert and a play episode replay, open loop, in the
    // plain cell to what was recorded.
    for kind in ["noisy", "play"] {
        let e = episodes.iter().find(|e| e["collection"] == kind).expect("episode");
        let out = mcr_ok(&[
            "replay",
            data.join(e["file"].as_str().expect("file")).to_str().expect("utf8"),
        ]);
        assert!(out.contains("matches the recording"), "{kind}: {out}");
    }

    let enc = tmp.path().join("enc.safetensors");
    let args = |steps: &str| -> Vec<String> {
        [
            "pretrain",
            "--data",
            data.to_str().expect("utf8"),
            "--out",
            enc.to_str().expect("utf8"),
            "--batch",
            "4",
            "--lr",
            "3e-4",
            "--checkpoint-every",
            "6",
            "--steps",
            steps,
        ]
        .map(str::to_owned)
        .to_vec()
    };
    // 24 steps of 4 × 5 frames: on one core of a slow CPU (ResNet-18 forward and backward at
    // 0.6 s a frame) about 6 minutes, and enough for every loss to fall (measured on the
    // 48-episode data set of runs/pretrain-data: TCL 0.79 → 0.61, dynamics 7.4 → 3.3, action
    // 1.13 → 0.72, first six steps against the last six).
    mcr_ok(&args("12"));
    let first = curves(&enc);
    let mut resumed = args("24");
    resumed.push("--resume".into());
    mcr_ok(&resumed);
    let report = curves(&enc);
    assert_eq!(report["steps_done"], 24);
    for name in ["tcl", "dynamics", "action"] {
        let (before, after) = (series(&first, name), series(&report, name));
        assert_eq!(after.len(), 24, "{name}");
        assert_eq!(&after[..12], &before[..], "{name}: resume keeps the curve it continues");
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let (early, late) = (mean(&after[..6]), mean(&after[18..]));
        println!("{name}: first 6 steps {early:.4}, last 6 {late:.4}");
        assert!(late < early, "{name} did not fall: {early} → {late}");
    }
    // The encoder file is what the runtime loads, with its provenance.
    let encoder = mcr::policy::Encoder::load(&enc, mcr::policy::Compute::cpu())
        .expect("the runtime loads the pre-trained encoder");
    assert_eq!(encoder.backbone(), Backbone::Resnet18);
    let bytes = std::fs::read(&enc).expect("read");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    let meta = meta.metadata().clone().expect("metadata");
    assert_eq!(meta["mcr.steps"], "24");
    assert_eq!(meta["mcr.objectives"], "dyn,act,tcl");
    assert_eq!(meta["mcr.data_sha256"], report["data_sha256"].as_str().expect("hash"));

    // Resume refuses changed settings.
    let mut changed: Vec<String> =
        args("30").into_iter().map(|a| if a == "3e-4" { "1e-3".into() } else { a }).collect();
    changed.push("--resume".into());
    let err = mcr_err(&changed);
    assert!(err.contains("only --steps may change"), "{err}");
}

fn load_err(dirs: &[&Path]) -> String {
    let dirs: Vec<std::path::PathBuf> = dirs.iter().map(|d| d.to_path_buf()).collect();
    match mcr::pretrain::load(&dirs, &Default::default(), 2, &indicatif::ProgressBar::hidden()) {
        Ok(_) => panic!("{dirs:?} should be refused"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_pretraining_data_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = load_err(&[dir.path()]);
    assert!(e.contains("no .mcap episodes"), "{e}");

    tiny_episode(&dir.path().join("a.mcap"), 10.0, 64, 48, 3, true);
    let e = load_err(&[dir.path()]);
    assert!(e.contains("a.mcap") && e.contains("3 steps"), "{e}");

    std::fs::remove_file(dir.path().join("a.mcap")).expect("rm");
    let other = tempfile::tempdir().expect("tempdir");
    tiny_episode(&dir.path().join("b.mcap"), 10.0, 64, 48, 6, true);
    tiny_episode(&other.path().join("c.mcap"), 5.0, 64, 48, 6, true);
    let e = load_err(&[dir.path(), other.path()]);
    assert!(e.contains("c.mcap") && e.contains("5 Hz") && e.contains("10 Hz"), "{e}");

    tiny_episode(&dir.path().join("d.mcap"), 10.0, 64, 48, 6, false);
    let e = load_err(&[dir.path()]);
    assert!(e.contains("d.mcap") && e.contains("/joint_states"), "{e}");

    std::fs::remove_file(dir.path().join("d.mcap")).expect("rm");
    std::fs::write(dir.path().join("e.mcap"), b"\x89MCAP0\r\ntruncated").expect("write");
    let e = load_err(&[dir.path()]);
    assert!(e.contains("e.mcap"), "{e}");

    std::fs::remove_file(dir.path().join("e.mcap")).expect("rm");
    let ok = mcr::pretrain::load(
        &[dir.path().to_path_buf()],
        &Default::default(),
        2,
        &indicatif::ProgressBar::hidden(),
    )
    .expect("one good episode loads");
    assert_eq!((ok.episodes.len(), ok.steps()), (1, 6));
}

/// Held-out R² (mean over x and y) of a ridge-regression probe from frozen features to where the
/// lift bag starts, on the first five frames of each episode in `demos` (the arm still at home,
/// the bag untouched): two thirds of the episodes fit the probe, the rest score it.
fn bag_probe_r2(encoder: &mcr::policy::Encoder, demos: &Path) -> f64 {
    let camera: mcr::config::CameraCalibration =
        mcr::config::read_toml(&super::common::repo().join("calib/d435i.toml")).expect("camera");
    let home: mcr::config::Home =
        mcr::config::read_toml(&super::common::repo().join("calib/home.toml")).expect("home");
    let mut cell = mcr::sim::Cell::new(mcr::sim::TaskKind::Lift, &camera, &home).expect("cell");
    let mut files: Vec<_> = std::fs::read_dir(demos)
        .expect("demos")
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    let mut pre = mcr::policy::Preprocessor::default();
    let (mut features, mut targets) = (Vec::new(), Vec::new());
    for f in &files {
        let episode = mcr::record::Episode::open(f).expect("episode");
        cell.reset(
            mcr::sim::Start::with_spread(
                episode.meta.seed.expect("seed"),
                episode.meta.start_spread,
            )
            .expect("spread"),
        );
        let bag = cell.task_object_position();
        let steps = episode.steps().expect("steps");
        let pixels: Vec<f32> =
            steps[..5].iter().flat_map(|s| pre.run(&s.image).expect("frame")).collect();
        features.push(
            encoder.encode(&Tensor::from_slice(&pixels).view([5, 3, 224, 224])).expect("encodes"),
        );
        targets.push(Tensor::from_slice(&[bag.x as f32, bag.y as f32]).view([1, 2]).repeat([5, 1]));
    }
    let n_fit = files.len() * 2 / 3 * 5;
    let x = Tensor::cat(&features, 0);
    let y = Tensor::cat(&targets, 0);
    let (x_fit, y_fit) = (x.narrow(0, 0, n_fit as i64), y.narrow(0, 0, n_fit as i64));
    let (x_test, y_test) = (
        x.narrow(0, n_fit as i64, x.size()[0] - n_fit as i64),
        y.narrow(0, n_fit as i64, y.size()[0] - n_fit as i64),
    );
    let (mu, sd) =
        (x_fit.mean_dim(0, true, Kind::Float), x_fit.std_dim(0, false, true).clamp_min(1e-6));
    let ymu = y_fit.mean_dim(0, true, Kind::Float);
    let z = |t: &Tensor| (t - &mu) / &sd;
    let (a, b) = (z(&x_fit), &y_fit - &ymu);
    let d = a.size()[1];
    const RIDGE: f64 = 10.0;
    let gram = a.transpose(0, 1).matmul(&a) + Tensor::eye(d, (Kind::Float, Device::Cpu)) * RIDGE;
    let w = Tensor::linalg_solve(&gram, &a.transpose(0, 1).matmul(&b), true);
    let pred = z(&x_test).matmul(&w) + &ymu;
    let sse = (&pred - &y_test).square().sum_dim_intlist(0, false, Kind::Float);
    let sst = (&y_test - y_test.mean_dim(0, true, Kind::Float)).square().sum_dim_intlist(
        0,
        false,
        Kind::Float,
    );
    let r2: Tensor = 1.0 - sse / sst;
    r2.mean(Kind::Float).double_value(&[])
}

#[test]
fn pretrained_features_locate_the_bag_better_than_random_ones() {
    let tmp = tempfile::tempdir().expect("tmp");
    let demos = tmp.path().join("demos");
    mcr_ok(&[
        "collect",
        "--task",
        "lift",
        "--episodes",
        "30",
        "--first-seed",
        "60000",
        "--keep-failures",
        "--out",
        demos.to_str().expect("utf8"),
    ]);
    let file =
        std::env::var_os("MCR_PROBE_ENCODER").map(std::path::PathBuf::from).unwrap_or_else(|| {
            super::common::repo().join("policies/encoders/standin-mcr-resnet18.safetensors")
        });
    let pretrained = mcr::policy::Encoder::load(&file, mcr::policy::Compute::cpu())
        .expect("the pre-trained encoder");
    let random =
        mcr::policy::Encoder::generated(Backbone::Resnet18, 0, mcr::policy::Compute::cpu());
    let (p, r) = (bag_probe_r2(&pretrained, &demos), bag_probe_r2(&random, &demos));
    println!("linear probe of the bag's start position, held-out R²: pre-trained {p:.3}, random init {r:.3}");
    assert!(
        p > r + 0.1,
        "pre-trained features locate the bag no better than random ones: R² {p} vs {r}"
    );
}
