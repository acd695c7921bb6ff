//! `mcr convert`: checkpoints as released (torchvision state_dict, R3M, safetensors) →
//! one checked f32 safetensors file per encoder, stamped with the source's sha256.

use std::collections::HashMap;
use std::path::Path;

use super::pickle::{StorageDtype, Value};
use super::torch_archive::{RawTensor, TorchArchive};
use super::{read_all, sha256_hex, unknown_layout, write_safetensors, Backbone, LayoutReport, Tensor32, TensorMap, WeightsError, META_BACKBONE};

/// What kind of file a checkpoint was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceFormat {
    /// `torch.save(model.state_dict())`: the MCR release.
    TorchStateDict,
    /// `torch.save({'r3m': ...})` with `module.convnet.*` keys.
    R3m,
    Safetensors,
}

impl SourceFormat {
    fn name(self) -> &'static str {
        match self {
            SourceFormat::TorchStateDict => "torch-state-dict",
            SourceFormat::R3m => "r3m",
            SourceFormat::Safetensors => "safetensors",
        }
    }
}

/// What a conversion did, for the user to read.
#[derive(Debug, Clone)]
pub struct ConvertReport {
    pub source_format: SourceFormat,
    pub backbone: Backbone,
    pub source_sha256: String,
    pub tensors_written: usize,
    /// Entries left out on purpose: `num_batches_tracked` counters and a classifier (`fc.*`).
    pub dropped: Vec<String>,
    /// Entries of an R3M checkpoint outside its convnet (language encoder, reward head).
    pub outside_encoder: usize,
}

/// Convert `input` into a checked encoder file at `output`.
pub fn convert_checkpoint(input: &Path, output: &Path) -> Result<ConvertReport, WeightsError> {
    let bytes = read_all(input)?;
    let source_sha256 = sha256_hex(&bytes);
    let (raw, mut source_format) = if bytes.starts_with(b"PK\x03\x04") {
        (torch_entries(input, &bytes)?, SourceFormat::TorchStateDict)
    } else if bytes.first() == Some(&0x80) {
        return Err(WeightsError::Unsupported {
            path: input.to_owned(),
            why: "this is a legacy (pre-1.6) torch.save file; re-save it with a current PyTorch (torch.save(torch.load(f), g)) and convert that".into(),
        });
    } else if looks_like_safetensors(&bytes) {
        (safetensors_entries(input, &bytes)?, SourceFormat::Safetensors)
    } else {
        return Err(WeightsError::Unsupported { path: input.to_owned(), why: "neither a torch.save zip archive nor a safetensors file".into() });
    };

    let (entries, outside_encoder, r3m) = select_encoder_entries(raw);
    if r3m && source_format == SourceFormat::TorchStateDict {
        source_format = SourceFormat::R3m;
    }
    let mut dropped = Vec::new();
    let mut tensors = Vec::new();
    for (name, t) in entries {
        if name.ends_with("num_batches_tracked") || name.starts_with("fc.") {
            dropped.push(name);
        } else {
            tensors.push((name, t));
        }
    }
    let names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
    let backbone = Backbone::detect(names.iter().copied()).ok_or_else(|| unknown_layout(input, &names))?;
    let report = LayoutReport::compare(backbone, tensors.iter().map(|(n, t)| (n.as_str(), t.shape.as_slice())));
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
    let source_file = input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let metadata = HashMap::from([
        (META_BACKBONE.to_owned(), backbone.to_string()),
        ("mcr.source_sha256".to_owned(), source_sha256.clone()),
        ("mcr.source_format".to_owned(), source_format.name().to_owned()),
        ("mcr.source_file".to_owned(), source_file),
        ("mcr.version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
    ]);
    write_safetensors(output, &out, metadata)?;
    Ok(ConvertReport { source_format, backbone, source_sha256, tensors_written: out.len(), dropped, outside_encoder })
}

/// Pick the encoder's tensors out of whatever a checkpoint holds, with torchvision names.
/// Returns the entries, how many were outside the encoder, and whether it was R3M-shaped.
fn select_encoder_entries(raw: Vec<(String, RawTensor)>) -> (Vec<(String, RawTensor)>, usize, bool) {
    const R3M_PREFIXES: [&str; 2] = ["module.convnet.", "convnet."];
    let r3m = raw.iter().any(|(n, _)| R3M_PREFIXES.iter().any(|p| n.starts_with(p)));
    if r3m {
        let total = raw.len();
        let kept: Vec<_> = raw.into_iter().filter_map(|(n, t)| R3M_PREFIXES.iter().find_map(|p| n.strip_prefix(p)).map(|s| (s.to_owned(), t))).collect();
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

/// Every tensor of a torch.save archive whose root is a state_dict or an `{'r3m': state_dict}`.
fn torch_entries(path: &Path, bytes: &[u8]) -> Result<Vec<(String, RawTensor)>, WeightsError> {
    let mut archive = TorchArchive::open(path, bytes)?;
    let root = std::mem::replace(&mut archive.root, Value::None);
    let dict = match root.get("r3m") {
        Some(inner @ Value::Dict(_)) => inner,
        _ => &root,
    };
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
    Ok(out)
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

fn safetensors_entries(path: &Path, bytes: &[u8]) -> Result<Vec<(String, RawTensor)>, WeightsError> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| WeightsError::Corrupt { path: path.to_owned(), why: format!("safetensors: {e}") })?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        let dtype = storage_dtype(view.dtype())
            .ok_or_else(|| WeightsError::Unsupported { path: path.to_owned(), why: format!("tensor {name} has dtype {:?}", view.dtype()) })?;
        out.push((name, RawTensor { dtype, shape: view.shape().to_vec(), bytes: view.data().to_vec() }));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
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
                why: format!("tensor {name} is {:?}, expected F32 (convert the file with `mcr convert`)", raw.dtype),
            });
        }
        let Some(data) = raw.to_f32() else {
            return Err(WeightsError::Unsupported { path: path.to_owned(), why: format!("tensor {name}: its F32 data does not decode") });
        };
        out.insert(name, Tensor32 { shape: raw.shape, data });
    }
    Ok(out)
}
