//! `mcr convert`: checkpoints as released (torchvision state_dicts, R3M, the MAE-family ViTs of
//! VC-1, MVP and HRP, safetensors) → one checked f32 safetensors file per encoder, stamped with
//! the source's sha256, its backbone and its family (and so its preprocessing).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use super::pickle::{StorageDtype, Value};
use super::torch_archive::{RawTensor, TorchArchive};
use super::{
    read_all, sha256_hex, unknown_layout, write_safetensors, Backbone, Family, LayoutReport,
    Tensor32, TensorMap, WeightsError,
};

/// What kind of file a checkpoint was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceFormat {
    /// `torch.save(model.state_dict())`: the MCR release.
    TorchStateDict,
    /// `torch.save({'r3m': ...})` with `module.convnet.*` keys.
    R3m,
    /// `torch.save({'model': state_dict, ...})`: MAE checkpoints (VC-1, MVP).
    ModelCheckpoint,
    /// `torch.save({'features': state_dict, ...})`: HRP.
    FeaturesCheckpoint,
    Safetensors,
}

impl SourceFormat {
    fn name(self) -> &'static str {
        match self {
            SourceFormat::TorchStateDict => "torch-state-dict",
            SourceFormat::R3m => "r3m",
            SourceFormat::ModelCheckpoint => "checkpoint['model']",
            SourceFormat::FeaturesCheckpoint => "checkpoint['features']",
            SourceFormat::Safetensors => "safetensors",
        }
    }
}

/// What the user said about a checkpoint that its tensors cannot say.
#[derive(Debug, Clone, Copy, Default)]
pub struct ConvertOptions {
    /// Whose release it is; by default from its keys and file name.
    pub family: Option<Family>,
    /// A ViT's attention heads; by default the family's own count for the width.
    pub heads: Option<usize>,
}

/// What a conversion did, for the user to read.
#[derive(Debug, Clone)]
pub struct ConvertReport {
    pub source_format: SourceFormat,
    pub backbone: Backbone,
    pub family: Family,
    pub source_sha256: String,
    pub tensors_written: usize,
    /// Entries left out on purpose: `num_batches_tracked` counters, a classifier (`fc.*`,
    /// `head.*`) and an MAE decoder (`decoder*`, `mask_token`).
    pub dropped: Vec<String>,
    /// Entries of an R3M checkpoint outside its convnet (language encoder, reward head).
    pub outside_encoder: usize,
}

/// Convert `input` into a checked encoder file at `output`.
pub fn convert_checkpoint(
    input: &Path,
    output: &Path,
    options: ConvertOptions,
) -> Result<ConvertReport, WeightsError> {
    let bytes = read_all(input)?;
    let source_sha256 = sha256_hex(&bytes);
    let (raw, mut source_format) = if bytes.starts_with(b"PK\x03\x04") {
        torch_entries(input, &bytes)?
    } else if bytes.first() == Some(&0x80) {
        return Err(WeightsError::Unsupported {
            path: input.to_owned(),
            why: "this is a legacy (pre-1.6) torch.save file; re-save it with a current PyTorch (torch.save(torch.load(f), g)) and convert that".into(),
        });
    } else if looks_like_safetensors(&bytes) {
        (safetensors_entries(input, &bytes)?, SourceFormat::Safetensors)
    } else {
        return Err(WeightsError::Unsupported {
            path: input.to_owned(),
            why: "neither a torch.save zip archive nor a safetensors file".into(),
        });
    };

    let (entries, outside_encoder, r3m) = select_encoder_entries(raw);
    if r3m && source_format == SourceFormat::TorchStateDict {
        source_format = SourceFormat::R3m;
    }
    let mut dropped = Vec::new();
    let mut tensors = Vec::new();
    for (name, t) in entries {
        let classifier = name.starts_with("fc.") || name.starts_with("head.");
        let mae_decoder = name.contains("decoder") || name == "mask_token";
        if name.ends_with("num_batches_tracked") || classifier || mae_decoder {
            dropped.push(name);
        } else {
            tensors.push((name, t));
        }
    }
    let found: BTreeMap<&str, &[usize]> =
        tensors.iter().map(|(n, t)| (n.as_str(), t.shape.as_slice())).collect();
    let detected = Backbone::detect(&found)
        .map_err(|why| unknown_layout(input, found.keys().copied(), why))?;
    let family = family_of(input, detected, source_format, options.family)?;
    let backbone = match detected {
        Backbone::Vit(mut vit) => {
            vit.heads = options.heads.unwrap_or(family.vit_heads(vit.size));
            // The name's parser holds the rule for heads (they must divide the width).
            Backbone::Vit(vit).to_string().parse().map_err(|why| WeightsError::Unsupported {
                path: input.to_owned(),
                why: format!("--heads {}: {why}", vit.heads),
            })?
        }
        other if options.heads.is_some() => {
            return Err(WeightsError::Unsupported {
                path: input.to_owned(),
                why: format!("--heads is for Vision Transformers; this is a {other}"),
            })
        }
        other => other,
    };
    let report = LayoutReport::compare(
        backbone,
        tensors.iter().map(|(n, t)| (n.as_str(), t.shape.as_slice())),
    );
    if !report.is_clean() {
        return Err(WeightsError::Mismatch { path: input.to_owned(), backbone, report });
    }

    let mut out = TensorMap::new();
    for (name, t) in tensors {
        let data = t.to_f32().ok_or_else(|| WeightsError::Unsupported {
            path: input.to_owned(),
            why: format!("tensor {name} is {:?}; encoder weights must be floating point", t.dtype),
        })?;
        if data.iter().any(|x| !x.is_finite()) {
            return Err(WeightsError::NonFinite { path: input.to_owned(), name });
        }
        out.insert(name, Tensor32 { shape: t.shape, data });
    }
    let mut metadata = super::encoder_metadata(backbone, family);
    metadata.extend([
        ("mcr.source_sha256".to_owned(), source_sha256.clone()),
        ("mcr.source_format".to_owned(), source_format.name().to_owned()),
        ("mcr.source_file".to_owned(), file_name(input)),
        ("mcr.version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
    ]);
    write_safetensors(output, &out, metadata)?;
    Ok(ConvertReport {
        source_format,
        backbone,
        family,
        source_sha256,
        tensors_written: out.len(),
        dropped,
        outside_encoder,
    })
}

fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Whose release `input` is: `given` if the user said so (and it releases `backbone`), else what
/// its format and its released file name tell. A ViT that neither tells is refused: VC-1, MVP and
/// HRP preprocess frames differently, and a wrong guess runs without complaint, only worse.
fn family_of(
    input: &Path,
    backbone: Backbone,
    format: SourceFormat,
    given: Option<Family>,
) -> Result<Family, WeightsError> {
    let refuse = |why: String| WeightsError::Unsupported { path: input.to_owned(), why };
    if let Some(family) = given {
        if !family.fits(backbone) {
            return Err(refuse(format!(
                "--family {family} releases {}, but this file holds a {backbone}",
                family.holds()
            )));
        }
        return Ok(family);
    }
    let name = file_name(input).to_lowercase();
    let vit = matches!(backbone, Backbone::Vit(_));
    Ok(match () {
        _ if backbone == Backbone::Conv4 => Family::Lfs,
        _ if format == SourceFormat::R3m || (!vit && name.contains("r3m")) => Family::R3m,
        _ if !vit && name.contains("mcr") => Family::Mcr,
        _ if !vit => Family::Torchvision,
        _ if name.contains("vc1") => Family::Vc1,
        _ if name.contains("hrp") || format == SourceFormat::FeaturesCheckpoint => Family::Hrp,
        _ if name.contains("mvp") || name.starts_with("mae_pretrain_") => Family::Mvp,
        _ => {
            return Err(refuse(format!(
                "a {backbone} whose release neither its keys nor its file name tell (VC-1, MVP and HRP preprocess frames differently); pass --family vc1, mvp or hrp"
            )))
        }
    })
}

/// Pick the encoder's tensors out of whatever a checkpoint holds, with torchvision names.
/// Returns the entries, how many were outside the encoder, and whether it was R3M-shaped.
fn select_encoder_entries(
    raw: Vec<(String, RawTensor)>,
) -> (Vec<(String, RawTensor)>, usize, bool) {
    const R3M_PREFIXES: [&str; 2] = ["module.convnet.", "convnet."];
    // R3M's convnet is a ResNet under the prefix; DrQ-v2's `convnet.0.weight` (the
    // learning-from-scratch net) is not, and keeps its names.
    let r3m = raw.iter().any(|(n, _)| {
        R3M_PREFIXES.iter().filter_map(|p| n.strip_prefix(p)).any(|rest| rest.starts_with("conv1."))
    });
    if r3m {
        let total = raw.len();
        let kept: Vec<_> = raw
            .into_iter()
            .filter_map(|(n, t)| {
                R3M_PREFIXES.iter().find_map(|p| n.strip_prefix(p)).map(|s| (s.to_owned(), t))
            })
            .collect();
        let outside = total - kept.len();
        return (kept, outside, true);
    }
    // A model saved from inside nn.DataParallel carries "module." on every key.
    if !raw.is_empty() && raw.iter().all(|(n, _)| n.starts_with("module.")) {
        let stripped = raw.into_iter().map(|(n, t)| (n["module.".len()..].to_owned(), t)).collect();
        return (stripped, 0, false);
    }
    (raw, 0, false)
}

/// Every tensor of a torch.save archive whose root is a state_dict, or a dict holding one under
/// `r3m` (R3M), `features` (HRP, which reads it before `model`) or `model` (MAE checkpoints), with
/// the format that tells.
fn torch_entries(
    path: &Path,
    bytes: &[u8],
) -> Result<(Vec<(String, RawTensor)>, SourceFormat), WeightsError> {
    let mut archive = TorchArchive::open(path, bytes)?;
    let root = std::mem::replace(&mut archive.root, Value::None);
    let (dict, format) = [
        ("r3m", SourceFormat::TorchStateDict),
        ("features", SourceFormat::FeaturesCheckpoint),
        ("model", SourceFormat::ModelCheckpoint),
    ]
    .into_iter()
    .find_map(|(key, format)| match root.get(key) {
        Some(inner @ Value::Dict(_)) => Some((inner, format)),
        _ => None,
    })
    .unwrap_or((&root, SourceFormat::TorchStateDict));
    let Value::Dict(items) = dict else {
        return Err(WeightsError::Unsupported {
            path: path.to_owned(),
            why: format!("the saved object is a {}; expected a state_dict (torch.save(model.state_dict(), f))", dict.kind()),
        });
    };
    let mut out = Vec::new();
    for (k, v) in items {
        let Value::Str(name) = k else { continue };
        match v {
            Value::Tensor(t) => out.push((name.clone(), archive.tensor(name, t)?)),
            Value::Opaque(what) => {
                return Err(WeightsError::Unsupported {
                    path: path.to_owned(),
                    why: format!("entry {name} is built by {what}, which mcr does not run; save plain tensors (a state_dict)"),
                })
            }
            _ => {}
        }
    }
    Ok((out, format))
}

fn looks_like_safetensors(bytes: &[u8]) -> bool {
    let Some(len) = bytes.get(..8) else { return false };
    let mut n = [0u8; 8];
    n.copy_from_slice(len);
    let n = u64::from_le_bytes(n);
    n > 0 && n < 100_000_000 && bytes.get(8) == Some(&b'{')
}

fn storage_dtype(d: safetensors::Dtype) -> Option<StorageDtype> {
    use safetensors::Dtype as D;
    Some(match d {
        D::F16 => StorageDtype::F16,
        D::BF16 => StorageDtype::BF16,
        D::F32 => StorageDtype::F32,
        D::F64 => StorageDtype::F64,
        D::I64 => StorageDtype::I64,
        D::I32 => StorageDtype::I32,
        D::I16 => StorageDtype::I16,
        D::I8 => StorageDtype::I8,
        D::U8 => StorageDtype::U8,
        D::BOOL => StorageDtype::Bool,
        _ => return None,
    })
}

fn safetensors_entries(
    path: &Path,
    bytes: &[u8],
) -> Result<Vec<(String, RawTensor)>, WeightsError> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| WeightsError::Corrupt {
        path: path.to_owned(),
        why: format!("safetensors: {e}"),
    })?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        let dtype = storage_dtype(view.dtype()).ok_or_else(|| WeightsError::Unsupported {
            path: path.to_owned(),
            why: format!("tensor {name} has dtype {:?}", view.dtype()),
        })?;
        out.push((
            name,
            RawTensor { dtype, shape: view.shape().to_vec(), bytes: view.data().to_vec() },
        ));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// The string metadata of a safetensors file (empty where it has none).
pub(super) fn read_metadata(
    path: &Path,
    bytes: &[u8],
) -> Result<HashMap<String, String>, WeightsError> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| {
        WeightsError::Corrupt { path: path.to_owned(), why: format!("safetensors: {e}") }
    })?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// The f32 tensors of a safetensors file the runtime wrote (or `mcr convert` did).
/// `num_batches_tracked` counters are skipped; any other non-f32 tensor is an error.
pub(super) fn read_safetensors(path: &Path, bytes: &[u8]) -> Result<TensorMap, WeightsError> {
    let mut out = TensorMap::new();
    for (name, raw) in safetensors_entries(path, bytes)? {
        if name.ends_with("num_batches_tracked") {
            continue;
        }
        if raw.dtype != StorageDtype::F32 {
            return Err(WeightsError::Unsupported {
                path: path.to_owned(),
                why: format!(
                    "tensor {name} is {:?}, expected F32 (convert the file with `mcr convert`)",
                    raw.dtype
                ),
            });
        }
        let Some(data) = raw.to_f32() else {
            return Err(WeightsError::Unsupported {
                path: path.to_owned(),
                why: format!("tensor {name}: its F32 data does not decode"),
            });
        };
        out.insert(name, Tensor32 { shape: raw.shape, data });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use std::io::Read;
    use std::time::Duration;

    use super::super::pickle::{self, TensorRef};
    use super::*;
    use crate::fuzz;

    /// tests/python/fuzz_corpus.py wrote it with torch.save.
    const TINY: &[u8] = include_bytes!("../../tests/fuzz_corpus/tiny_state_dict.pth");

    fn entries(bytes: &[u8]) -> Result<Vec<(String, RawTensor)>, WeightsError> {
        let path = Path::new("fuzz.pth");
        if bytes.starts_with(b"PK\x03\x04") {
            torch_entries(path, bytes).map(|(entries, _)| entries)
        } else {
            safetensors_entries(path, bytes)
        }
    }

    fn data_pkl() -> Vec<u8> {
        let mut zip = zip::ZipArchive::new(std::io::Cursor::new(TINY)).expect("zip");
        let name = zip
            .file_names()
            .filter_map(Result::ok)
            .find(|n| n.ends_with("data.pkl"))
            .expect("data.pkl")
            .into_owned();
        let mut out = Vec::new();
        zip.by_name(&name).expect("entry").read_to_end(&mut out).expect("read");
        out
    }

    #[test]
    fn mutated_checkpoints_are_errors_never_panics_and_stay_small_and_quick() {
        // The seeds parse, so the mutations start from files that reach every layer.
        let torch = entries(TINY).expect("the torch seed parses");
        assert_eq!(torch.len(), 4);
        let transposed = torch.iter().find(|(n, _)| n == "fc.weight").expect("fc.weight");
        assert_eq!(
            (transposed.1.shape.as_slice(), transposed.1.to_f32().map(|v| v.len())),
            ([2, 3].as_slice(), Some(6))
        );
        let dir = tempfile::tempdir().expect("tempdir");
        let st = dir.path().join("seed.safetensors");
        let t = TensorMap::from([(
            "conv1.weight".to_owned(),
            Tensor32 { shape: vec![2, 3], data: vec![1.0; 6] },
        )]);
        write_safetensors(&st, &t, HashMap::new()).expect("write");
        let st = std::fs::read(&st).expect("read");
        assert_eq!(entries(&st).expect("the safetensors seed parses").len(), 1);

        let cases = fuzz::cases(3000);
        let (_, _, slowest) =
            fuzz::run("checkpoint", &[TINY.to_vec(), st], cases, |b| entries(b).is_ok());
        assert!(slowest < Duration::from_secs(2), "a mutated checkpoint took {slowest:?}");
        // Zip CRCs stop most mutations of the archive; the pickle inside is mutated directly too.
        let (_, accepted, slowest) =
            fuzz::run("pickle", &[data_pkl()], cases, |b| pickle::parse(b).is_ok());
        assert!(
            slowest < Duration::from_secs(2) && accepted > 0,
            "{accepted} accepted, slowest {slowest:?}"
        );
    }

    #[test]
    fn copy_bombs_and_oversized_views_are_refused_before_allocating() {
        // A list holding itself twice, 64 levels deep: 2^64 values from 500 bytes.
        let mut bomb = b"\x80\x02]q\x00".to_vec();
        for _ in 0..64 {
            bomb.extend_from_slice(b"](h\x00h\x00eq\x000");
        }
        bomb.extend_from_slice(b"h\x00.");
        let e = pickle::parse(&bomb).expect_err("a bomb");
        assert!(e.to_string().contains("bomb"), "{e}");

        let path = Path::new("tiny.pth");
        let mut archive = TorchArchive::open(path, TINY).expect("opens");
        let Some(Value::Tensor(real)) = archive.root.get("conv1.weight").cloned() else {
            panic!("conv1.weight is a tensor")
        };
        // Stride 0 over a terabyte of elements, from a 96-byte storage.
        let broadcast =
            TensorRef { shape: vec![1 << 20, 1 << 20], stride: vec![0, 0], ..real.clone() };
        let e = archive.tensor("conv1.weight", &broadcast).expect_err("too big");
        assert!(e.to_string().contains("holds more than its storage"), "{e}");
        let overflow = TensorRef { shape: vec![usize::MAX, 2], stride: vec![2, 1], ..real.clone() };
        assert!(archive
            .tensor("conv1.weight", &overflow)
            .expect_err("overflow")
            .to_string()
            .contains("overflows"));
        let far = TensorRef { offset: usize::MAX - 3, ..real };
        assert!(archive
            .tensor("conv1.weight", &far)
            .expect_err("past the end")
            .to_string()
            .contains("past the end"));
    }
}
