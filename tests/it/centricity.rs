//! Manipulation centricity: MuJoCo's masks, Grad-CAM against PyTorch, and the score's behaviour
//! on encoders built to look at the objects or away from them.

use std::path::{Path, PathBuf};

use mcr::centricity::{binarise, crop_mask, jaccard, CamTarget, GradCam};
use mcr::config::{read_toml, CameraCalibration, Home};
use mcr::pretrain::TrainableEncoder;
use mcr::sim::{Cell, Start, TaskKind};
use mcr::spaces::ImageFrame;
use serde_json::Value;
use tch::{Device, Kind, Tensor};

use super::common::{mcr_ok, repo, run_python};

const MCR_ENCODER: &str = "policies/encoders/standin-mcr-resnet18.safetensors";

fn cell(kind: TaskKind, seed: u64) -> Cell {
    let camera: CameraCalibration =
        read_toml(&repo().join("calib/d435i.toml")).expect("camera calibration");
    let home: Home = read_toml(&repo().join("calib/home.toml")).expect("home");
    let mut c = Cell::new(kind, &camera, &home).expect("the scene builds");
    c.reset(Start::seed(seed));
    c
}

fn masked(mask: &ImageFrame, (u, v): (f64, f64)) -> bool {
    mask.data[v as usize * mask.step as usize + u as usize] != 0
}

fn input(frame: &ImageFrame) -> Tensor {
    let x = mcr::policy::Preprocessor::default().run(frame).expect("preprocesses");
    Tensor::from_slice(&x).reshape([1, 3, 224, 224])
}

#[test]
fn masks_cover_the_gripper_and_the_task_object_and_nothing_else() {
    for kind in TaskKind::ALL {
        let mut c = cell(kind, 0);
        let mask = c.render_mask().expect("renders");
        assert_eq!(
            (mask.encoding.as_str(), mask.width, mask.height, mask.data.len()),
            ("mono8", 640, 480, 640 * 480)
        );
        let object = c.project(&c.task_object_position()).expect("the object is in view");
        let tcp = c.project(&c.tcp_position()).expect("the fingertips are in view");
        assert!(
            masked(&mask, object) && masked(&mask, tcp),
            "{kind}: object {object:?} or fingertips {tcp:?} not masked"
        );
        // The table beside the base (the frame's lower corners are table or floor) is not.
        assert!(
            !masked(&mask, (5.0, 475.0)) && !masked(&mask, (634.0, 475.0)),
            "{kind}: the frame's corner is masked"
        );
        let share = mask.data.iter().filter(|v| **v != 0).count() as f64 / mask.data.len() as f64;
        println!("{kind}: {:.1}% of the frame masked", share * 100.0);
        assert!(share > 0.002 && share < 0.25, "{kind}: {share}");
    }
}

/// Grad-CAM of the feature norm against pytorch-grad-cam's recipe in PyTorch, on the stand-in's
/// MCR ResNet-18, the learning-from-scratch net (seeded weights: its maps come from its fourth
/// convolution and its features from its trunk) and MVP's ViT-S (its patch tokens into the last
/// block's attention, on their 14 × 14 grid), each on its own preprocessing.
#[test]
fn grad_cam_matches_pytorch_on_the_mcr_encoder_the_lfs_net_and_a_vit() {
    let dir = tempfile::tempdir().expect("tempdir");
    let frame = cell(TaskKind::Lift, 2).render().expect("renders");
    let lfs = dir.path().join("lfs.safetensors");
    mcr::policy::encoder::write_generated(mcr::weights::Backbone::Conv4, 7, &lfs).expect("saves");
    // MVP's ViT-S (12 heads) as its release lays it out, timm weights drawn larger than timm's
    // own init (whose maps are ~1e-8 before scaling, and so mostly rounding); VC-1's fixture
    // gives an all-zero map on this frame, which would compare nothing.
    let vit = dir.path().join("mvp_s.safetensors");
    let release = super::vit::fixtures().join("mae_pretrain_egosoup_vit_small.pth");
    mcr_ok(&[std::ffi::OsStr::new("convert"), release.as_os_str(), vit.as_os_str()]);
    for (encoder, backbone) in
        [(repo().join(MCR_ENCODER), "resnet18"), (lfs, "conv4"), (vit, "vit-s16-h12")]
    {
        let loaded =
            mcr::policy::Encoder::load(&encoder, mcr::policy::Compute::cpu()).expect("loads");
        let mut pre = loaded.preprocessor();
        let side = i64::from(pre.side());
        let x =
            Tensor::from_slice(&pre.run(&frame).expect("preprocesses")).reshape([1, 3, side, side]);
        let input_npy = dir.path().join(format!("{backbone}.input.npy"));
        let flat = Vec::<f32>::try_from(&x.flatten(0, -1)).expect("f32");
        mcr::npy::write_f32(&input_npy, &[1, 3, side as usize, side as usize], &flat)
            .expect("writes");
        let theirs_npy = dir.path().join(format!("{backbone}.cam.npy"));
        run_python(
            "gradcam_reference.py",
            &[
                encoder.as_os_str(),
                backbone.as_ref(),
                input_npy.as_os_str(),
                theirs_npy.as_os_str(),
            ],
        );
        let theirs = read_npy_f32(&theirs_npy);
        let mut cam = GradCam::load(&encoder, CamTarget::FeatureNorm).expect("loads");
        let ours = cam.heatmap_of(&x, None).expect("grad-cam");
        assert_eq!(ours.len(), theirs.len());
        let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        println!("{backbone}: Grad-CAM vs PyTorch: max |difference| {worst:.2e} (maps scaled to a maximum of 1)");
        assert!(worst < 1e-4, "{backbone}: Grad-CAM differs from PyTorch's by {worst}");
        assert!(theirs.iter().any(|v| *v > 0.5), "{backbone}: a degenerate reference map");
        assert_eq!(
            cam.heatmap(&frame, None).expect("from the frame"),
            ours,
            "{backbone}: heatmap() preprocesses as the encoder does"
        );
    }
}

/// The policy target: Grad-CAM of a BC head's action (BatchNorm in eval mode, on the pooled
/// features and the normalised proprioception) equals PyTorch's, and is not the feature norm's.
#[test]
fn grad_cam_of_a_policy_action_matches_pytorch() {
    use mcr::policy::{bundle::Normalization, Head, HeadDims};
    let dir = tempfile::tempdir().expect("tempdir");
    let mut c = cell(TaskKind::Lift, 2);
    let frame = c.render().expect("renders");
    let proprio = c.proprio();
    let x = input(&frame);
    tch::manual_seed(11);
    let head = Head::new(
        HeadDims { feature_dim: 512, proprio_dim: 16, hidden_dim: 64, action_dim: 7 },
        Device::Cpu,
    );
    // Away from the initial BatchNorm (unit scale, zero mean, unit variance) so that eval mode matters.
    tch::no_grad(|| {
        for (name, var) in head.var_store().variables() {
            let noise = Tensor::rand_like(&var);
            let value = if name.ends_with("running_var") {
                noise * 1.5 + 0.5
            } else {
                (noise - 0.5) * 0.4 + &var
            };
            var.shallow_clone().copy_(&value);
        }
    });
    let head_file = dir.path().join("head.safetensors");
    head.save(&head_file).expect("saves");
    let normalization = Normalization {
        proprio_mean: (0..16).map(|i| i as f32 * 0.03).collect(),
        proprio_std: (0..16).map(|i| 0.4 + i as f32 * 0.05).collect(),
        ..Normalization::identity()
    };
    let normalised: Vec<f32> = proprio
        .to_vector()
        .iter()
        .zip(&normalization.proprio_mean)
        .zip(&normalization.proprio_std)
        .map(|((p, m), s)| (p - m) / s)
        .collect();
    let (input_npy, proprio_npy, theirs_npy) =
        (dir.path().join("input.npy"), dir.path().join("proprio.npy"), dir.path().join("cam.npy"));
    mcr::npy::write_f32(
        &input_npy,
        &[1, 3, 224, 224],
        &Vec::<f32>::try_from(&x.flatten(0, -1)).expect("f32"),
    )
    .expect("writes");
    mcr::npy::write_f32(&proprio_npy, &[1, 16], &normalised).expect("writes");
    let encoder = repo().join(MCR_ENCODER);
    let (enc, inp, th, hf, pn) = (
        encoder.as_os_str(),
        input_npy.as_os_str(),
        theirs_npy.as_os_str(),
        head_file.as_os_str(),
        proprio_npy.as_os_str(),
    );
    run_python(
        "gradcam_reference.py",
        &[enc, "resnet18".as_ref(), inp, th, "--head".as_ref(), hf, pn],
    );
    let theirs = read_npy_f32(&theirs_npy);
    let cam = GradCam::for_target(
        TrainableEncoder::load(&encoder).expect("loads"),
        CamTarget::PolicyAction { head: Box::new(head), normalization },
    );
    let ours = cam.heatmap_of(&x, Some(&proprio)).expect("grad-cam");
    let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    let feature_norm = GradCam::new(TrainableEncoder::load(&encoder).expect("loads"))
        .heatmap_of(&x, None)
        .expect("grad-cam");
    let apart = ours.iter().zip(&feature_norm).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    println!("Grad-CAM of the policy's action vs PyTorch: max |difference| {worst:.2e}; vs the feature-norm map {apart:.2}");
    assert!(worst < 1e-4, "the policy target's Grad-CAM differs from PyTorch's by {worst}");
    assert!(apart > 0.05, "the policy target gave the feature norm's map (max difference {apart})");
    let err = cam.heatmap_of(&x, None).expect_err("needs the proprioception");
    assert!(err.to_string().contains("proprioception"), "{err}");
}

/// A float32 `.npy` as numpy writes it (little-endian, C order).
fn read_npy_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).expect("reads");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = String::from_utf8_lossy(&bytes[10..10 + header_len]);
    assert!(header.contains("'<f4'") && header.contains("'fortran_order': False"), "{header}");
    bytes[10 + header_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// A ResNet-18 that sees one thing: a linear colour detector in the stem (channel 0 of conv1,
/// averaged over its 7 × 7 window, thresholded by bn1's bias), carried to layer4 unchanged by
/// blocks whose residual branch is zero, except where a layer halves the resolution: there the
/// shortcut is an identity on the first channels and the branch a 3 × 3 mean (conv1, then an
/// identity conv2), so nothing falls between the samples. Every BatchNorm is the identity.
fn colour_detector(weights: [f32; 3], bias: f32) -> TrainableEncoder {
    tch::manual_seed(0);
    let enc = TrainableEncoder::new(mcr::weights::Backbone::Resnet18, Device::Cpu, Kind::Float);
    let opts = (Kind::Float, Device::Cpu);
    tch::no_grad(|| {
        for (name, mut var) in enc.var_store().variables() {
            let size = var.size();
            let value = if name == "conv1.weight" {
                let w = Tensor::zeros([64, 3, 7, 7], opts);
                for (c, v) in weights.iter().enumerate() {
                    let _ = w.get(0).get(c as i64).fill_(f64::from(*v) / 49.0);
                }
                w
            } else if name == "bn1.bias" {
                Tensor::zeros([64], opts).index_fill(
                    0,
                    &Tensor::from_slice(&[0i64]),
                    f64::from(bias),
                )
            } else if name.ends_with("running_var")
                || (name.contains("bn") || name.contains("downsample.1"))
                    && name.ends_with("weight")
            {
                Tensor::ones(size.as_slice(), opts)
            } else if name.ends_with("downsample.0.weight") {
                Tensor::eye_m(size[0], size[1], opts).reshape([size[0], size[1], 1, 1])
            } else if name.ends_with(".0.conv1.weight") && !name.starts_with("layer1") {
                let w = Tensor::zeros(size.as_slice(), opts);
                let _ = w.get(0).get(0).fill_(1.0 / 9.0);
                w
            } else if name.ends_with(".0.conv2.weight") && !name.starts_with("layer1") {
                let w = Tensor::zeros(size.as_slice(), opts);
                let _ = w.get(0).get(0).get(1).get(1).fill_(1.0);
                w
            } else {
                Tensor::zeros(size.as_slice(), opts)
            };
            var.copy_(&value);
        }
    });
    enc
}

#[test]
fn centricity_ranks_an_encoder_that_looks_at_the_objects_above_one_that_looks_away_and_falls_off_them(
) {
    // Sweep: the broom is the green (head) and yellow (handle) in the scene; the table is brown.
    let mut c = cell(TaskKind::Sweep, 1);
    let frame = c.render().expect("renders");
    let pre = mcr::policy::Preprocessor::default();
    let mask = crop_mask(&c.render_mask().expect("mask"), &pre).expect("mono8");
    let x = input(&frame);
    // Greenness G - (R + B) / 2 above 0.1 (0 on the table, about 0.3 on the broom's head), in
    // the ImageNet-normalised units the stem sees: v = x * std + mean.
    let (mean, std) = ([0.485f32, 0.456, 0.406], [0.229f32, 0.224, 0.225]);
    let k = [-0.5f32, 1.0, -0.5];
    let w: [f32; 3] = std::array::from_fn(|c| k[c] * std[c]);
    let b: f32 = (0..3).map(|c| k[c] * mean[c]).sum::<f32>() - 0.1;
    let score = |enc: TrainableEncoder, mask: &[bool]| {
        jaccard(&binarise(&GradCam::new(enc).heatmap_of(&x, None).expect("grad-cam")), mask)
            .unwrap_or(0.0)
    };
    let looking = score(colour_detector(w, b), &mask);
    let away = score(colour_detector(w.map(|v| -v), -b), &mask);
    // The same map against the mask moved half the crop over (wrapping), off the objects.
    let plane = 224 * 224;
    let shifted: Vec<bool> =
        (0..plane).map(|i| mask[i - i % 224 + (i % 224 + 112) % 224]).collect();
    let off = score(colour_detector(w, b), &shifted);
    println!("centricity: looking at the broom {looking:.3}, looking away {away:.3}, mask shifted off {off:.3}");
    assert!(looking > 0.05, "the broom detector scored only {looking}");
    assert!(
        looking > 3.0 * away && looking > 2.0 * off,
        "looking {looking}, away {away}, shifted {off}"
    );
}

fn dump(path: &Path) -> Value {
    serde_json::from_str(run_python("mcap_dump.py", &[path]).trim()).expect("mcap_dump prints JSON")
}

#[test]
fn collect_with_segmentation_then_centricity_reports_and_draws() {
    let dir = tempfile::tempdir().expect("tempdir");
    let demos = dir.path().join("demos");
    let d = demos.to_str().expect("utf-8");
    mcr_ok(&[
        "collect",
        "--task",
        "sweep",
        "--episodes",
        "1",
        "--keep-failures",
        "--segmentation",
        "--out",
        d,
    ]);
    let file: PathBuf = std::fs::read_dir(&demos)
        .expect("dir")
        .map(|e| e.expect("entry").path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("an episode");
    // The independent reader decodes the masks: one PNG per frame, partly set.
    let dumped = dump(&file);
    let masks = &dumped["topics"]["/mcr/segmentation/compressed"];
    let topics = dumped["topics"].as_object().expect("topics");
    let frames = topics
        .iter()
        .find(|(name, _)| name.ends_with("image_raw/compressed"))
        .and_then(|(_, t)| t["count"].as_u64())
        .expect("frames");
    assert_eq!(masks["schema"], "sensor_msgs/msg/CompressedImage", "{dumped}");
    assert_eq!(masks["count"].as_u64(), Some(frames));
    let first = &masks["samples"][0];
    assert_eq!(
        (first["format"].as_str(), &first["shape"]),
        (Some("mono8; png compressed"), &serde_json::json!([480, 640, 3]))
    );
    assert!(first["mean"].as_f64().is_some_and(|m| m > 0.5 && m < 64.0), "{first}");
    let out = dir.path().join("overlays");
    let rrd = dir.path().join("centricity.rrd");
    let save = format!("save={}", rrd.display());
    let report = mcr_ok(&[
        "centricity",
        "--encoder",
        MCR_ENCODER,
        "--demos",
        d,
        "--frames-per-episode",
        "3",
        "--out",
        out.to_str().expect("utf-8"),
        "--rerun",
        &save,
    ]);
    println!("{report}");
    assert!(report.contains("sweep: 0.") && report.contains("over 3 frames"), "{report}");
    let json: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("centricity.json")).expect("report"),
    )
    .expect("json");
    assert_eq!(json["frames"].as_array().map(Vec::len), Some(3));
    let pngs = std::fs::read_dir(&out)
        .expect("out")
        .filter(|e| e.as_ref().is_ok_and(|e| e.path().extension().is_some_and(|x| x == "png")))
        .count();
    assert_eq!(pngs, 3);
    // The view: per scored frame the Grad-CAM and the mask over the crop, and the Jaccard index
    // that the Python reader computes again from the drawn overlay (its heat, quantised to the
    // alpha channel) and the drawn mask.
    let view: Value = serde_json::from_str(&run_python(
        "rrd_dump.py",
        &[rrd.to_str().expect("utf-8"), "--jaccard", "0.2"],
    ))
    .expect("rrd_dump prints JSON");
    let reported: Vec<f64> = json["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .filter_map(|f| f["jaccard"].as_f64())
        .collect();
    let drawn: Vec<f64> = view["/centricity/jaccard"]["scalars"]
        .as_array()
        .expect("series")
        .iter()
        .filter_map(|r| r[0].as_f64())
        .collect();
    assert_eq!(drawn, reported, "the drawn Jaccard series");
    let again: Vec<f64> =
        view["jaccard"].as_array().expect("recomputed").iter().filter_map(Value::as_f64).collect();
    assert_eq!(again.len(), reported.len(), "{view}");
    for (a, r) in again.iter().zip(&reported) {
        assert!((a - r).abs() < 0.05, "Jaccard from the drawn overlay {a}, reported {r}");
    }
    // A policy bundle is scored for its action, with the proprioception at each frame.
    let bundle = super::common::random_policy(dir.path());
    let report = mcr_ok(&[
        "centricity",
        "--policy",
        bundle.to_str().expect("utf-8"),
        "--demos",
        d,
        "--frames-per-episode",
        "2",
    ]);
    assert!(
        report.contains("for the policy's action") && report.contains("over 2 frames"),
        "{report}"
    );
    // A file without masks is refused with the way to make one.
    let plain = dir.path().join("plain");
    mcr_ok(&[
        "collect",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--keep-failures",
        "--out",
        plain.to_str().expect("utf-8"),
    ]);
    let err = super::common::mcr_err(&["centricity", "--demos", plain.to_str().expect("utf-8")]);
    assert!(err.contains("no segmentation masks") && err.contains("--segmentation"), "{err}");
}
