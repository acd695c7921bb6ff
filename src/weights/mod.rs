//! Encoder weight files: the ResNet and ViT layouts, the releases' families, reading checkpoints
//! as released, and the safetensors files the runtime loads.
//!
//! Everything here is plain Rust over bytes: no libtorch, no Python, and no pickled code is ever
//! executed. `policy::encoder` turns a checked [`EncoderWeights`] into libtorch tensors.

pub mod backbone;
mod convert;
mod family;
mod pickle;
mod torch_archive;

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

pub use backbone::{Backbone, Vit, VitSize, CONV4_FEATURES, VIT_PATCH};
pub use convert::{convert_checkpoint, ConvertOptions, ConvertReport, SourceFormat};
pub use family::{Family, Recipe};

/// A dense, row-major f32 tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor32 {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Tensors by name, in name order (the order safetensors files are written in).
pub type TensorMap = BTreeMap<String, Tensor32>;

/// A complete, checked set of encoder weights.
#[derive(Debug, Clone)]
pub struct EncoderWeights {
    pub backbone: Backbone,
    /// Whose release it is: how frames are preprocessed for it.
    pub family: Family,
    pub tensors: TensorMap,
    /// sha256 of the file the weights were read from, lowercase hex.
    pub file_sha256: String,
}

/// Where a weights file and the backbone layout disagree.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LayoutReport {
    pub missing: Vec<String>,
    pub unexpected: Vec<String>,
    /// (name, expected shape, found shape)
    pub misshaped: Vec<(String, Vec<usize>, Vec<usize>)>,
}

impl LayoutReport {
    /// Compare the names and shapes found in a file against what `backbone` needs.
    pub fn compare<'a>(
        backbone: Backbone,
        found: impl IntoIterator<Item = (&'a str, &'a [usize])>,
    ) -> Self {
        let expected = backbone.expected_tensors();
        let found: BTreeMap<&str, &[usize]> = found.into_iter().collect();
        let mut report = LayoutReport::default();
        for (name, shape) in &expected {
            match found.get(name.as_str()) {
                None => report.missing.push(name.clone()),
                Some(s) if *s != shape.as_slice() => {
                    report.misshaped.push((name.clone(), shape.clone(), s.to_vec()))
                }
                Some(_) => {}
            }
        }
        report.unexpected =
            found.keys().filter(|k| !expected.contains_key(**k)).map(|k| k.to_string()).collect();
        report
    }

    pub fn is_clean(&self) -> bool {
        self.missing.is_empty() && self.unexpected.is_empty() && self.misshaped.is_empty()
    }
}

impl fmt::Display for LayoutReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fn list(what: &str, items: &[String]) -> Option<String> {
            let shown: Vec<&str> = items.iter().take(8).map(String::as_str).collect();
            let more = items.len() - shown.len();
            (!items.is_empty()).then(|| {
                format!(
                    "{} {what}: {}{}",
                    items.len(),
                    shown.join(", "),
                    if more > 0 { format!(", … ({more} more)") } else { String::new() }
                )
            })
        }
        let misshaped: Vec<String> = self
            .misshaped
            .iter()
            .map(|(n, e, g)| format!("{n} (expected {e:?}, found {g:?})"))
            .collect();
        let parts: Vec<String> = [
            list("missing", &self.missing),
            list("unexpected", &self.unexpected),
            list("mis-shaped", &misshaped),
        ]
        .into_iter()
        .flatten()
        .collect();
        f.write_str(&parts.join("; "))
    }
}

/// Why a weights file was not usable. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read {path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("cannot write {path}: {why}")]
    Write { path: PathBuf, why: String },
    #[error("{path} is damaged or truncated: {why}")]
    Corrupt { path: PathBuf, why: String },
    #[error("{path}: {why}")]
    Unsupported { path: PathBuf, why: String },
    #[error(
        "{path} is not a ResNet-18/34/50, ViT-S/B/L or learning-from-scratch (conv4) state_dict (keys start with: {sample}): {why}"
    )]
    UnknownLayout { path: PathBuf, sample: String, why: String },
    #[error("{path} does not hold a complete {backbone}: {report}")]
    Mismatch { path: PathBuf, backbone: Backbone, report: LayoutReport },
    #[error("{path}: tensor {name} holds NaN or infinite values")]
    NonFinite { path: PathBuf, name: String },
}

/// Metadata key under which converted files carry the backbone name.
pub(crate) const META_BACKBONE: &str = "mcr.backbone";
/// Metadata key under which converted files carry the family (see [`Family`]).
pub(crate) const META_FAMILY: &str = "mcr.family";
/// Metadata key under which converted files carry the preprocessing recipe, for people to read.
pub(crate) const META_PREPROCESS: &str = "mcr.preprocess";

/// The metadata that makes a safetensors file an encoder file [`read_encoder_file`] reads as
/// `backbone` of `family` (with its recipe, for people to read); each writer adds what made it.
pub(crate) fn encoder_metadata(backbone: Backbone, family: Family) -> HashMap<String, String> {
    HashMap::from([
        (META_BACKBONE.to_owned(), backbone.to_string()),
        (META_FAMILY.to_owned(), family.to_string()),
        (META_PREPROCESS.to_owned(), family.recipe().to_string()),
    ])
}

/// Read an encoder file written by `mcr convert` (or any safetensors file with exactly the
/// torchvision tensors in f32) and check it against its backbone. The backbone is the one its
/// metadata names (a ViT's heads are nowhere else), else the one its tensors describe; the
/// family is the one its metadata names, else MCR's for a ResNet (files from before families).
pub fn read_encoder_file(path: &Path) -> Result<EncoderWeights, WeightsError> {
    let bytes = read_all(path)?;
    let file_sha256 = sha256_hex(&bytes);
    let tensors = convert::read_safetensors(path, &bytes)?;
    let meta = convert::read_metadata(path, &bytes)?;
    let corrupt = |why: String| WeightsError::Corrupt { path: path.to_owned(), why };
    let backbone = match meta.get(META_BACKBONE) {
        Some(name) => {
            name.parse().map_err(|e| corrupt(format!("metadata {META_BACKBONE}: {e}")))?
        }
        None => Backbone::detect(&shapes(&tensors))
            .map_err(|why| unknown_layout(path, tensors.keys().map(String::as_str), why))?,
    };
    let family = match meta.get(META_FAMILY) {
        Some(name) => name.parse().map_err(|e| corrupt(format!("metadata {META_FAMILY}: {e}")))?,
        None if matches!(backbone, Backbone::Vit(_)) => {
            return Err(WeightsError::Unsupported {
                path: path.to_owned(),
                why: format!("a {backbone} without {META_FAMILY} metadata, so how its frames are preprocessed is unknown; convert the release with `mcr convert --family vc1|mvp|hrp`"),
            })
        }
        None if backbone == Backbone::Conv4 => Family::Lfs,
        None => Family::Mcr,
    };
    if !family.fits(backbone) {
        return Err(corrupt(format!("metadata says family {family} and backbone {backbone}, which {family} does not release")));
    }
    let report = LayoutReport::compare(
        backbone,
        tensors.iter().map(|(k, t)| (k.as_str(), t.shape.as_slice())),
    );
    if !report.is_clean() {
        return Err(WeightsError::Mismatch { path: path.to_owned(), backbone, report });
    }
    Ok(EncoderWeights { backbone, family, tensors, file_sha256 })
}

/// Write f32 tensors and string metadata as a safetensors file.
pub fn write_safetensors(
    path: &Path,
    tensors: &TensorMap,
    metadata: HashMap<String, String>,
) -> Result<(), WeightsError> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            (k.clone(), t.data.iter().flat_map(|x| x.to_le_bytes()).collect(), t.shape.clone())
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(k, b, s)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (k.as_str(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| WeightsError::Write { path: path.to_owned(), why: e.to_string() })?;
    // Written beside and renamed into place: a reader (another process sharing a feature cache,
    // a run started while training saves) sees the old file or the whole new one, and a crash
    // mid-write leaves no truncated file under the real name.
    let mut part = path.as_os_str().to_owned();
    part.push(format!(".part-{}", std::process::id()));
    let part = std::path::PathBuf::from(part);
    let failed = |why: String| {
        let _ = std::fs::remove_file(&part);
        WeightsError::Write { path: path.to_owned(), why }
    };
    safetensors::serialize_to_file(views, Some(metadata), &part)
        .map_err(|e| failed(e.to_string()))?;
    std::fs::rename(&part, path).map_err(|e| failed(e.to_string()))
}

/// Read a safetensors file of f32 tensors (a head, say); any other dtype is an error naming it.
pub fn read_f32_safetensors(path: &Path) -> Result<TensorMap, WeightsError> {
    let bytes = read_all(path)?;
    convert::read_safetensors(path, &bytes)
}

pub(crate) fn read_all(path: &Path) -> Result<Vec<u8>, WeightsError> {
    std::fs::read(path).map_err(|cause| WeightsError::Io { path: path.to_owned(), cause })
}

/// Lowercase hex sha256 of a byte string.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// sha256 of a file's contents.
pub fn file_sha256(path: &Path) -> Result<String, WeightsError> {
    Ok(sha256_hex(&read_all(path)?))
}

/// Each tensor's shape by name, as [`Backbone::detect`] reads them.
fn shapes(tensors: &TensorMap) -> BTreeMap<&str, &[usize]> {
    tensors.iter().map(|(k, t)| (k.as_str(), t.shape.as_slice())).collect()
}

fn unknown_layout<'a>(
    path: &Path,
    names: impl Iterator<Item = &'a str>,
    why: String,
) -> WeightsError {
    let sample: Vec<&str> = names.take(5).collect();
    WeightsError::UnknownLayout {
        path: path.to_owned(),
        sample: if sample.is_empty() { "no tensors".into() } else { sample.join(", ") },
        why,
    }
}
