//! The ViT families (VC-1, MVP, HRP) and the learning-from-scratch net from checkpoints in their
//! releases' own layouts, against timm's network (DrQ-v2's, for LfS) and each release's own
//! preprocessing (tests/python/vit_fixture.py).

use std::ffi::OsStr;
use std::path::Path;
use std::sync::OnceLock;

use mcr::weights::{self, Backbone, Family};

use super::common::{compare_features, encoder_fixtures, mcr_err, mcr_ok, run_python};

/// Written by tests/python/vit_fixture.py (see its docstring for the files).
pub(super) fn fixtures() -> &'static Path {
    static CELL: OnceLock<std::path::PathBuf> = OnceLock::new();
    CELL.get_or_init(|| {
        let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("vit-fixtures");
        let _ = std::fs::remove_dir_all(&dir);
        // With ViT-L at 256² (1.2 GB; its files are deleted once its parity is checked).
        run_python("vit_fixture.py", &[dir.as_os_str(), OsStr::new("--large")]);
        dir
    })
}

fn convert_args(input: &Path, out: &Path, extra: &[&str]) -> Vec<std::ffi::OsString> {
    let mut args = vec!["convert".into(), input.into(), out.into()];
    args.extend(extra.iter().map(Into::into));
    args
}

fn convert(input: &Path, out: &Path, extra: &[&str]) -> String {
    mcr_ok(&convert_args(input, out, extra))
}

fn convert_err(input: &Path, out: &Path, extra: &[&str]) -> String {
    mcr_err(&convert_args(input, out, extra))
}

/// (mean, max) absolute difference between two encoder inputs, in 1/255.
fn input_difference(reference: &Path, ours: &Path) -> (f64, f64) {
    let out = run_python("compare_inputs.py", &[reference, ours]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    assert!(v.get("error").is_none(), "{v}");
    (v["mean"].as_f64().expect("mean"), v["max"].as_f64().expect("max"))
}

#[test]
fn each_vit_and_lfs_release_converts_and_matches_its_reference_through_its_preprocessing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let image = fixtures().join("image.png");
    for (release, family, backbone) in [
        ("vc1_vitb", Family::Vc1, "vit-b16"),
        ("mae_pretrain_egosoup_vit_small", Family::Mvp, "vit-s16-h12"),
        ("IN_hrp", Family::Hrp, "vit-b16"),
        ("lfs_conv4", Family::Lfs, "conv4"),
        ("mae_pretrain_egosoup_vit_large_256", Family::Mvp, "vit-l16-256"),
    ] {
        let input = fixtures().join(format!("{release}.pth"));
        let file = dir.path().join(format!("{release}.safetensors"));
        // The family comes from the released file's name (HRP's from its `features` key, LfS's
        // from its layout).
        let said = convert(&input, &file, &[]);
        assert!(said.contains(&format!("{family} {backbone}")), "{release}: {said}");
        let w = weights::read_encoder_file(&file).expect("converted file loads");
        assert_eq!((w.family, w.backbone.to_string()), (family, backbone.to_owned()));
        assert!(
            !w.tensors.keys().any(|k| k.contains("decoder") || k == "mask_token"),
            "{release}: the MAE decoder is left out"
        );

        let (features, inputs) = (dir.path().join("f.npy"), dir.path().join("x.npy"));
        mcr_ok(&[
            OsStr::new("encode"),
            OsStr::new("--device"),
            OsStr::new("cpu"),
            OsStr::new("--precision"),
            OsStr::new("fp32"),
            OsStr::new("--encoder"),
            file.as_os_str(),
            image.as_os_str(),
            OsStr::new("--out"),
            features.as_os_str(),
            OsStr::new("--inputs-out"),
            inputs.as_os_str(),
        ]);
        let (mean, max) =
            input_difference(&fixtures().join(format!("{release}.input.npy")), &inputs);
        let d = compare_features(&fixtures().join(format!("{release}.features.npy")), &features);
        println!(
            "{release} ({family} {backbone}): input off by {mean:.3}/255 on average, {max:.2}/255 at most; features cosine {:.7}, max abs diff {:.2e} (largest {:.2})",
            d.cosine_min, d.max_abs_diff, d.max_abs_ref
        );
        assert!(mean <= 1.0 && max <= 4.0, "{release}: preprocessing off by {mean} / {max}");
        assert!(d.cosine_min >= 0.9999, "{release}: cosine {}", d.cosine_min);
        if backbone.starts_with("vit-l") {
            let _ = (std::fs::remove_file(&input), std::fs::remove_file(&file));
        }
    }
}

#[test]
fn what_no_tensor_shows_is_asked_for_and_checked() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A MAE ViT under a name that says nothing: VC-1 and MVP preprocess differently.
    let anonymous = dir.path().join("checkpoint-0399.pth");
    std::fs::copy(fixtures().join("mae_pretrain_egosoup_vit_small.pth"), &anonymous).expect("copy");
    let out = dir.path().join("out.safetensors");
    let e = convert_err(&anonymous, &out, &[]);
    assert!(e.contains("--family vc1, mvp or hrp") && !out.exists(), "{e}");

    // Said outright, MVP's ViT-S gets MVP's 12 heads; VC-1 would build it with timm's 6.
    let said = convert(&anonymous, &out, &["--family", "mvp"]);
    assert!(said.contains("vit-s16-h12"), "{said}");
    let said = convert(&anonymous, &out, &["--family", "vc1", "--heads", "6"]);
    assert!(said.contains("vc1 vit-s16 "), "{said}");
    let e = convert_err(&anonymous, &out, &["--heads", "7", "--family", "mvp"]);
    assert!(e.contains("--heads 7") && e.contains("divide"), "{e}");
    // A ResNet family for a ViT, and heads for a ResNet, are refused naming what is wrong.
    let e = convert_err(&anonymous, &out, &["--family", "r3m"]);
    assert!(e.contains("--family r3m releases ResNets") && e.contains("vit-s16"), "{e}");
    let resnet = encoder_fixtures().join("state_dict.pth");
    let e = convert_err(&resnet, &dir.path().join("r50.safetensors"), &["--heads", "8"]);
    assert!(e.contains("--heads is for Vision Transformers") && e.contains("resnet50"), "{e}");
    let e = convert_err(&resnet, &dir.path().join("r50.safetensors"), &["--family", "lfs"]);
    assert!(e.contains("--family lfs releases the learning-from-scratch net"), "{e}");

    // A ViT file without its family is refused at load, not preprocessed by guesswork.
    let mut meta = std::collections::HashMap::new();
    meta.insert("mcr.backbone".to_owned(), "vit-s16-h12".to_owned());
    let bare = dir.path().join("bare.safetensors");
    let w = weights::read_encoder_file(&out).expect("converted");
    weights::write_safetensors(&bare, &w.tensors, meta).expect("write");
    let e = weights::read_encoder_file(&bare).expect_err("no family").to_string();
    assert!(e.contains("mcr convert --family"), "{e}");
    assert!(matches!(w.backbone, Backbone::Vit(_)));
}

/// A ViT's int8 encoder (PyTorch's dynamic quantisation of its Linear layers): MVP-S (12 heads)
/// converted from its release layout quantises and keeps its features (cosine against fp32 on
/// frames preprocessed as MVP does); a bundle on a ViT-S passes the guard with it and then runs
/// it as the family it was made from (VC-1's preprocessing, which its head was made for).
#[test]
fn a_vit_quantises_to_int8_behind_the_guard_and_runs_as_its_family() {
    use mcr::policy::{Compute, Policy, Precision};
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("mvp_s.safetensors");
    convert(&fixtures().join("mae_pretrain_egosoup_vit_small.pth"), &file, &[]);
    let encoder = file.to_str().expect("utf-8");
    let bench = mcr_ok(&[
        "bench",
        "policy",
        "--encoder",
        encoder,
        "--precision",
        "int8",
        "--threads",
        "1",
        "--runs",
        "2",
        "--warmup",
        "1",
    ]);
    let cosine: f64 = bench
        .split("feature cosine mean ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no cosine in:\n{bench}"));
    println!("MVP-S int8 against fp32 on MVP-preprocessed frames: feature cosine mean {cosine:.5}");
    assert!(cosine >= 0.995, "{bench}");

    let bundle = dir.path().join("bundle");
    let made = mcr_ok(&[
        "bench",
        "bundle",
        "--backbone",
        "vit-s16",
        "--int8",
        bundle.to_str().expect("utf-8"),
    ]);
    assert!(made.contains("passed the guard") || made.contains("int8 encoder"), "{made}");
    let int8 = mcr::policy::Manifest::read(&bundle).expect("manifest").encoder.int8.expect("int8");
    println!(
        "ViT-S bundle int8: {} fp32 block(s), feature cosine mean {:.5}, actions R² {:.4} on {} frames",
        int8.fp32_blocks, int8.mean_cosine, int8.action_r2, int8.heldout_frames
    );
    let policy = Policy::load(&bundle, Compute::new(tch::Device::Cpu, Precision::Int8))
        .expect("the int8 bundle loads");
    let encoder = policy.encoder().expect("an encoder");
    assert_eq!(
        (encoder.precision(), encoder.family(), encoder.backbone().to_string()),
        (Precision::Int8, Family::Vc1, "vit-s16".to_owned())
    );
}
