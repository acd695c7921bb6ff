//! The encoder against PyTorch: same weights, same picture, each side's own preprocessing.

use std::ffi::OsStr;
use std::path::Path;

use super::common::{compare_features, converted_resnet50, encoder_fixtures, mcr_ok};

fn encode(encoder: &Path, image: &Path, out: &Path) {
    encode_with(encoder, image, out, "fp32")
}

fn encode_with(encoder: &Path, image: &Path, out: &Path, precision: &str) {
    mcr_ok(&[
        OsStr::new("encode"),
        OsStr::new("--device"),
        OsStr::new("cpu"),
        OsStr::new("--precision"),
        OsStr::new(precision),
        OsStr::new("--encoder"),
        encoder.as_os_str(),
        image.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
    ]);
}

#[test]
fn resnet50_features_match_pytorch_through_each_sides_preprocessing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ours = dir.path().join("ours.npy");
    encode(converted_resnet50(), &encoder_fixtures().join("image.png"), &ours);
    let d = compare_features(&encoder_fixtures().join("features50.npy"), &ours);
    println!(
        "resnet50 640x480: cosine {:.7}, max abs diff {:.4} (largest feature {:.1})",
        d.cosine_min, d.max_abs_diff, d.max_abs_ref
    );
    assert!(d.cosine_min >= 0.9999, "cosine {}", d.cosine_min);
}

#[test]
fn resnet50_is_exact_when_no_resampling_happens() {
    // A frame already at Resize(256)'s output size isolates the network (and crop and
    // normalisation) from the two resamplers' rounding.
    let dir = tempfile::tempdir().expect("tempdir");
    let ours = dir.path().join("ours.npy");
    encode(converted_resnet50(), &encoder_fixtures().join("image_341x256.png"), &ours);
    let d = compare_features(&encoder_fixtures().join("features50_341x256.npy"), &ours);
    println!(
        "resnet50 341x256: max abs diff {:.2e} (largest feature {:.1})",
        d.max_abs_diff, d.max_abs_ref
    );
    assert!(d.max_abs_diff <= 1e-4 * d.max_abs_ref, "max abs diff {}", d.max_abs_diff);
}

#[test]
fn resnet18_34_and_half_precision_weights_match_pytorch() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (checkpoint, reference, dim) in [
        ("resnet18.safetensors", "features18.npy", 512),
        ("resnet34.safetensors", "features34.npy", 512),
        ("half.pth", "features50_half.npy", 2048),
    ] {
        let enc = dir.path().join(format!("{checkpoint}.safetensors"));
        mcr_ok(&[
            OsStr::new("convert"),
            encoder_fixtures().join(checkpoint).as_os_str(),
            enc.as_os_str(),
        ]);
        let ours = dir.path().join(format!("{checkpoint}.npy"));
        encode(&enc, &encoder_fixtures().join("image.png"), &ours);
        let d = compare_features(&encoder_fixtures().join(reference), &ours);
        println!(
            "{checkpoint} ({dim}-d): cosine {:.7}, max abs diff {:.4}",
            d.cosine_min, d.max_abs_diff
        );
        assert!(d.cosine_min >= 0.9999, "{checkpoint}: cosine {}", d.cosine_min);
    }
}

#[test]
fn bf16_features_stay_close_to_pytorch_fp32() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ours = dir.path().join("bf16.npy");
    encode_with(converted_resnet50(), &encoder_fixtures().join("image.png"), &ours, "bf16");
    let d = compare_features(&encoder_fixtures().join("features50.npy"), &ours);
    println!(
        "resnet50 bf16 vs PyTorch fp32: cosine {:.7}, max abs diff {:.4}",
        d.cosine_min, d.max_abs_diff
    );
    assert!(d.cosine_min >= 0.999, "cosine {}", d.cosine_min);
}

#[test]
fn auto_precision_runs_bf16_only_where_native_and_its_parity_check_can_refuse() {
    use mcr::policy::{native_bf16, Compute, Encoder, Precision, BF16_MIN_COSINE};
    use mcr::weights::Backbone;
    let cpu = tch::Device::Cpu;
    let auto =
        Encoder::load(converted_resnet50(), Compute::new(cpu, Precision::Auto)).expect("loads");
    let native = native_bf16(cpu);
    println!("this CPU computes bf16 natively: {native}; auto chose {:?}", auto.precision());
    assert_eq!(auto.precision(), if native { Precision::Bf16 } else { Precision::Fp32 });
    // The check itself, as auto runs it: bf16 against fp32 of the same weights passes, and
    // measures a real difference; another encoder's features fail it.
    let at = |seed: i64, precision: Precision| {
        Encoder::generated(Backbone::Resnet18, seed, Compute::new(cpu, precision))
    };
    let fp32 = at(5, Precision::Fp32);
    // Emulated on CPUs without native bf16: slow, but only four images.
    let bf16 = at(5, Precision::Bf16);
    let same = bf16.agreement_with(&fp32).expect("agreement");
    let other = at(6, Precision::Fp32).agreement_with(&fp32).expect("agreement");
    println!("resnet18 bf16 vs fp32 on the reference batch: cosine {same:.6}; another encoder: {other:.4}");
    assert!((BF16_MIN_COSINE..1.0 - 1e-7).contains(&same), "bf16 against fp32: {same}");
    assert!(other < BF16_MIN_COSINE, "another encoder's features pass the check: {other}");
}
