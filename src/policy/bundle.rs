//! The policy bundle on disk: `policies/<name>/policy.toml` (what the head was trained with and
//! for) beside `head.safetensors`. The encoder file is referenced by path and pinned by sha256.
//!
//! Loading checks everything it can before the robot moves: field ranges, vector lengths, the
//! encoder's hash and backbone, the head's tensor names, shapes and dtype.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::head::HeadDims;
use super::parity::{INT8_MIN_ACTION_R2, INT8_MIN_MEAN_COSINE};
use super::PolicyError;
use crate::spaces::{ACTION_DIM, PROPRIO_DIM};
use crate::weights::Backbone;

/// Bumped when a field changes meaning; older bundles are refused rather than misread.
pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST_FILE: &str = "policy.toml";
pub const HEAD_FILE: &str = "head.safetensors";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    /// The mcr version that wrote the bundle.
    pub mcr_version: String,
    /// The rate the demos were recorded at, and so the rate the actions are per-step deltas for.
    pub control_rate_hz: f64,
    /// Multiplies the translation and rotation of every action at run time; ≤ 1, so a policy
    /// never runs faster than its demos.
    pub action_scale: f64,
    /// The demos only ever opened or closed the gripper (keyboard, scripted): the policy's
    /// gripper output is then snapped to 0 or 1, since a half-closed command grasps nothing.
    #[serde(default)]
    pub binary_gripper: bool,
    pub encoder: EncoderRef,
    pub head: HeadRef,
    pub normalization: Normalization,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderRef {
    /// Relative to the bundle's folder.
    pub file: PathBuf,
    pub sha256: String,
    pub backbone: Backbone,
    pub feature_dim: usize,
    /// How the head's training frames were preprocessed (`Preprocessor::version`); bundles from
    /// before encoder families were all MCR's.
    #[serde(default = "mcr_preprocessing")]
    pub preprocess: String,
    /// The int8 encoder `mcr quantize` made of this one, when it has.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub int8: Option<Int8Ref>,
}

fn mcr_preprocessing() -> String {
    super::Preprocessor::default().version()
}

impl EncoderRef {
    /// The fp32 encoder file `file` (relative to the bundle) that `encoder` was loaded from, with
    /// its sha256.
    pub fn new(file: PathBuf, sha256: String, encoder: &super::Encoder) -> EncoderRef {
        let backbone = encoder.backbone();
        EncoderRef {
            file,
            sha256,
            backbone,
            feature_dim: backbone.feature_dim(),
            preprocess: encoder.preprocessor().version(),
            int8: None,
        }
    }
}

/// An int8 encoder in the bundle, with what it was calibrated on and how it passed the guard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Int8Ref {
    /// Relative to the bundle's folder: frozen TorchScript.
    pub file: PathBuf,
    pub sha256: String,
    /// PyTorch's version and quantisation engine that made it.
    pub torch: String,
    pub engine: String,
    /// Blocks kept in fp32 (0: all int8): a ResNet's last residual blocks, a ViT's first
    /// transformer blocks (where the guard's ladder found each family's rounding felt most).
    #[serde(alias = "fp32_tail_blocks")]
    pub fp32_blocks: usize,
    /// sha256 over the calibration frames as the encoder saw them (preprocessed, f32
    /// little-endian, in order), and which recordings they came from.
    pub calibration_sha256: String,
    pub calibration_frames: usize,
    pub calibration_episodes: Vec<String>,
    /// The guard's figures on held-out frames (from other episodes than the calibration's).
    pub heldout_frames: usize,
    pub heldout_episodes: Vec<String>,
    pub mean_cosine: f64,
    pub min_cosine: f64,
    pub action_r2: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadRef {
    /// Relative to the bundle's folder.
    pub file: PathBuf,
    pub hidden_dim: usize,
    pub proprio_dim: usize,
    pub action_dim: usize,
}

/// Per-dimension statistics: the head sees `(x - mean) / std`, and 0 in the proprioception's
/// held dimensions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub proprio_mean: Vec<f32>,
    pub proprio_std: Vec<f32>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
    /// Proprioception dimensions the demos held still (indices, ascending): the head is fed 0
    /// there whatever the arm reports. The head's input BatchNorm divides each dimension by its
    /// spread in the demos, up to 1/√eps ≈ 300 times for one that never moved, so a wrist pushed
    /// off vertical by contact at run time would otherwise reach the head as a huge input and
    /// come out as a wild command. Bundles from before this field hold none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub proprio_held: Vec<usize>,
}

impl Normalization {
    /// Statistics that leave values unchanged (for untrained heads and benchmarks).
    pub fn identity() -> Self {
        Normalization {
            proprio_mean: vec![0.0; PROPRIO_DIM],
            proprio_std: vec![1.0; PROPRIO_DIM],
            action_mean: vec![0.0; ACTION_DIM],
            action_std: vec![1.0; ACTION_DIM],
            proprio_held: Vec::new(),
        }
    }

    /// The head's proprioception input for one observation's vector.
    pub fn proprio(&self, x: &[f32; PROPRIO_DIM]) -> [f32; PROPRIO_DIM] {
        std::array::from_fn(|i| {
            if self.proprio_held.contains(&i) {
                0.0
            } else {
                (x[i] - self.proprio_mean[i]) / self.proprio_std[i]
            }
        })
    }

    /// [`Normalization::proprio`] of every row of `x` (`[N, PROPRIO_DIM]`, real units).
    pub fn proprio_rows(&self, x: &Tensor) -> Tensor {
        let row = |v: &[f32]| Tensor::from_slice(v).view([1, -1]);
        let keep: Vec<f32> = (0..PROPRIO_DIM)
            .map(|i| if self.proprio_held.contains(&i) { 0.0 } else { 1.0 })
            .collect();
        // Multiplying by 1 keeps the other dimensions bit for bit what they were before the mask.
        (x.to_kind(Kind::Float) - row(&self.proprio_mean)) / row(&self.proprio_std) * row(&keep)
    }
}

/// The paper's head width.
pub const HIDDEN_DIM: usize = 1024;

impl Manifest {
    /// A manifest for this mcr version with the paper's head, for `encoder` and `normalization`.
    pub fn new(
        encoder: EncoderRef,
        normalization: Normalization,
        control_rate_hz: f64,
    ) -> Manifest {
        Manifest {
            format_version: FORMAT_VERSION,
            mcr_version: env!("CARGO_PKG_VERSION").to_owned(),
            control_rate_hz,
            action_scale: 1.0,
            binary_gripper: false,
            head: HeadRef {
                file: HEAD_FILE.into(),
                hidden_dim: HIDDEN_DIM,
                proprio_dim: PROPRIO_DIM,
                action_dim: ACTION_DIM,
            },
            encoder,
            normalization,
        }
    }

    pub fn head_dims(&self) -> HeadDims {
        HeadDims {
            feature_dim: self.encoder.feature_dim,
            proprio_dim: self.head.proprio_dim,
            hidden_dim: self.head.hidden_dim,
            action_dim: self.head.action_dim,
        }
    }

    /// Read and check `dir/policy.toml`.
    pub fn read(dir: &Path) -> Result<Manifest, PolicyError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| PolicyError::Bundle {
            path: path.clone(),
            why: format!("{e}; a bundle is a folder with {MANIFEST_FILE} and {HEAD_FILE} (written by `mcr train`)"),
        })?;
        let manifest: Manifest = toml::from_str(&text)
            .map_err(|e| PolicyError::Bundle { path: path.clone(), why: e.to_string() })?;
        manifest.validate().map_err(|(field, why)| PolicyError::Field { path, field, why })?;
        Ok(manifest)
    }

    /// Write `dir/policy.toml`; a manifest [`Manifest::read`] would refuse is refused here, before
    /// anything is written.
    pub fn write(&self, dir: &Path) -> Result<(), PolicyError> {
        let path = dir.join(MANIFEST_FILE);
        self.validate().map_err(|(field, why)| PolicyError::Field {
            path: path.clone(),
            field,
            why,
        })?;
        let io = |e: std::io::Error| PolicyError::Bundle { path: path.clone(), why: e.to_string() };
        std::fs::create_dir_all(dir).map_err(io)?;
        let text = toml::to_string_pretty(self)
            .map_err(|e| PolicyError::Bundle { path: path.clone(), why: e.to_string() })?;
        // Renamed into place: a reader (mcr run, mcr eval) never sees half a manifest, and one
        // that `mcr quantize` rewrites stays whole if it is interrupted.
        let part = dir.join(format!("{MANIFEST_FILE}.part"));
        std::fs::write(&part, text).map_err(io)?;
        std::fs::rename(&part, &path).map_err(io)
    }

    /// Range checks; the error names the field.
    fn validate(&self) -> Result<(), (&'static str, String)> {
        if self.format_version != FORMAT_VERSION {
            return Err((
                "format_version",
                format!("is {}, this mcr reads {FORMAT_VERSION}", self.format_version),
            ));
        }
        if !(self.control_rate_hz.is_finite()
            && self.control_rate_hz > 0.0
            && self.control_rate_hz <= 100.0)
        {
            return Err((
                "control_rate_hz",
                format!("is {}, expected 0 < rate ≤ 100", self.control_rate_hz),
            ));
        }
        if !(self.action_scale.is_finite() && self.action_scale > 0.0 && self.action_scale <= 1.0) {
            return Err((
                "action_scale",
                format!("is {}, expected 0 < scale ≤ 1", self.action_scale),
            ));
        }
        if self.encoder.feature_dim != self.encoder.backbone.feature_dim() {
            return Err((
                "encoder.feature_dim",
                format!(
                    "is {}, but {} gives {}",
                    self.encoder.feature_dim,
                    self.encoder.backbone,
                    self.encoder.backbone.feature_dim()
                ),
            ));
        }
        if let Some(int8) = &self.encoder.int8 {
            // mcr quantize writes only passing figures: lower ones mean the file was edited.
            if !(int8.mean_cosine >= INT8_MIN_MEAN_COSINE && int8.mean_cosine <= 1.0 + 1e-6) {
                return Err((
                    "encoder.int8.mean_cosine",
                    format!("is {}, below the {INT8_MIN_MEAN_COSINE} an int8 encoder needs; run mcr quantize again", int8.mean_cosine),
                ));
            }
            if !(int8.action_r2 >= INT8_MIN_ACTION_R2 && int8.action_r2 <= 1.0) {
                return Err((
                    "encoder.int8.action_r2",
                    format!("is {}, below the {INT8_MIN_ACTION_R2} an int8 encoder needs; run mcr quantize again", int8.action_r2),
                ));
            }
            if int8.sha256.len() != 64 || !int8.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err((
                    "encoder.int8.sha256",
                    format!("is {:?}, expected 64 hex digits", int8.sha256),
                ));
            }
        }
        if self.head.proprio_dim != PROPRIO_DIM {
            return Err((
                "head.proprio_dim",
                format!(
                    "is {}, this mcr's proprioception has {PROPRIO_DIM}",
                    self.head.proprio_dim
                ),
            ));
        }
        if self.head.action_dim != ACTION_DIM {
            return Err((
                "head.action_dim",
                format!("is {}, this mcr's actions have {ACTION_DIM}", self.head.action_dim),
            ));
        }
        if self.head.hidden_dim == 0 {
            return Err(("head.hidden_dim", "is 0".into()));
        }
        let n = &self.normalization;
        if !n.proprio_held.windows(2).all(|w| w[0] < w[1])
            || n.proprio_held.iter().any(|&i| i >= PROPRIO_DIM)
        {
            return Err((
                "normalization.proprio_held",
                format!("is {:?}; expected ascending indices below {PROPRIO_DIM}", n.proprio_held),
            ));
        }
        for (field, v, len, is_std) in [
            ("normalization.proprio_mean", &n.proprio_mean, PROPRIO_DIM, false),
            ("normalization.proprio_std", &n.proprio_std, PROPRIO_DIM, true),
            ("normalization.action_mean", &n.action_mean, ACTION_DIM, false),
            ("normalization.action_std", &n.action_std, ACTION_DIM, true),
        ] {
            if v.len() != len {
                return Err((field, format!("has {} values, expected {len}", v.len())));
            }
            if let Some(x) = v.iter().find(|x| !x.is_finite() || (is_std && **x <= 0.0)) {
                return Err((
                    field,
                    format!(
                        "holds {x}; expected finite values{}",
                        if is_std { " > 0" } else { "" }
                    ),
                ));
            }
        }
        Ok(())
    }
}
