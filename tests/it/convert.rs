//! `mcr convert` on checkpoints PyTorch wrote: the official format, R3M, safetensors, half
//! precision, and the broken files a user will meet.

use std::ffi::OsStr;
use std::path::Path;

use mcr::weights::{self, Backbone};

use super::common::{converted_resnet50, encoder_fixtures, mcr_err, mcr_ok};

fn convert_ok(input: &Path, out: &Path) -> String {
    mcr_ok(&[OsStr::new("convert"), input.as_os_str(), out.as_os_str()])
}

fn convert_err(input: &Path) -> String {
    let out = input.with_extension("converted.safetensors");
    let err = mcr_err(&[OsStr::new("convert"), input.as_os_str(), out.as_os_str()]);
    assert!(!out.exists(), "a failed conversion must not leave an output file");
    err
}

#[test]
fn official_state_dict_converts_and_records_its_hash() {
    let input = encoder_fixtures().join("state_dict.pth");
    let sha = weights::file_sha256(&input).expect("fixture readable");
    let out = tempfile::tempdir().expect("tempdir").path().join("enc.safetensors");
    let stdout = convert_ok(&input, &out);
    assert!(stdout.contains(&sha) && stdout.contains("resnet50"), "{stdout}");

    let bytes = std::fs::read(&out).expect("output written");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("valid safetensors");
    let meta = meta.metadata().clone().expect("metadata present");
    assert_eq!(meta["mcr.source_sha256"], sha);
    assert_eq!(meta["mcr.source_format"], "torch-state-dict");

    let enc = weights::read_encoder_file(&out).expect("converted file loads");
    assert_eq!(enc.backbone, Backbone::Resnet50);
    assert_eq!(enc.tensors.len(), Backbone::Resnet50.expected_tensors().len());
    assert!(!enc.tensors.keys().any(|k| k.contains("num_batches_tracked")));
}

#[test]
fn r3m_checkpoint_gives_the_same_tensors_as_the_state_dict() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("r3m.safetensors");
    let stdout = convert_ok(&encoder_fixtures().join("r3m.pt"), &out);
    assert!(stdout.contains("R3m") && stdout.contains("ignored 2 entries"), "{stdout}");
    let a = weights::read_encoder_file(&out).expect("loads");
    let b = weights::read_encoder_file(converted_resnet50()).expect("loads");
    assert_eq!(a.tensors, b.tensors);
}

#[test]
fn half_precision_and_safetensors_inputs_convert() {
    let dir = tempfile::tempdir().expect("tempdir");
    let half = dir.path().join("half.safetensors");
    convert_ok(&encoder_fixtures().join("half.pth"), &half);
    assert_eq!(weights::read_encoder_file(&half).expect("loads").backbone, Backbone::Resnet50);
    let r18 = dir.path().join("r18.safetensors");
    let stdout = convert_ok(&encoder_fixtures().join("resnet18.safetensors"), &r18);
    assert!(stdout.contains("resnet18"), "{stdout}");
    assert_eq!(weights::read_encoder_file(&r18).expect("loads").backbone, Backbone::Resnet18);
}

#[test]
fn truncated_and_corrupt_files_are_named_as_damaged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let full = std::fs::read(encoder_fixtures().join("state_dict.pth")).expect("fixture");
    let truncated = dir.path().join("truncated.pth");
    std::fs::write(&truncated, &full[..full.len() / 2]).expect("write");
    let err = convert_err(&truncated);
    assert!(err.contains("truncated.pth") && err.contains("damaged or truncated"), "{err}");

    let mut flipped = full.clone();
    let mid = flipped.len() / 2;
    for b in &mut flipped[mid..mid + 4] {
        *b ^= 0xff;
    }
    let corrupt = dir.path().join("corrupt.pth");
    std::fs::write(&corrupt, flipped).expect("write");
    let err = convert_err(&corrupt);
    assert!(err.contains("damaged") && err.contains("checksum"), "{err}");

    let text = dir.path().join("notes.pth");
    std::fs::write(&text, "not a checkpoint").expect("write");
    assert!(convert_err(&text).contains("neither a torch.save zip archive nor a safetensors file"));
}

#[test]
fn missing_and_misshaped_keys_are_listed() {
    let err = convert_err(&encoder_fixtures().join("missing.pth"));
    assert!(err.contains("1 missing: layer4.2.bn3.weight"), "{err}");
    let err = convert_err(&encoder_fixtures().join("wrong_shape.pth"));
    assert!(err.contains("conv1.weight (expected [64, 3, 7, 7], found [64, 3, 5, 5])"), "{err}");
}

#[test]
fn pickled_code_is_refused_and_never_runs() {
    let dir = encoder_fixtures();
    let err = convert_err(&dir.join("evil.pth"));
    assert!(err.contains("posix.system") && err.contains("does not run"), "{err}");
    assert!(!dir.join("PWNED").exists(), "the pickled os.system call ran");
}

#[test]
fn legacy_torch_files_get_a_way_out() {
    let err = convert_err(&encoder_fixtures().join("legacy.pth"));
    assert!(err.contains("legacy (pre-1.6)") && err.contains("re-save"), "{err}");
}
