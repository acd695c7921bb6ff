//! The policy core: one camera frame plus proprioception → one 7-d action, through the frozen
//! encoder and the BatchNorm-MLP head, as the control loop calls it ([`Policy::act`]).
//!
//! libtorch enters mcr here (and in training). Nothing here knows about DDS, the safety
//! filter or the clock: it computes an action and says when it cannot.

pub mod bundle;
pub(crate) mod conv4;
pub mod encoder;
pub mod head;
pub mod int8;
pub mod parity;
pub mod preprocess;
pub(crate) mod resnet;
pub(crate) mod tensors;
pub(crate) mod vit;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tch::{Device, Kind, Tensor};

pub use bundle::Manifest;
pub use encoder::{Encoder, EncoderSource};
pub use head::{Head, HeadDims};
pub use preprocess::{CropBox, FrameError, PackedRgb, Preprocessor};

use crate::spaces::{Action, ImageFrame, Observation, RemoteFeatures, Sight, ACTION_DIM};
use crate::weights::WeightsError;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error("{path}: {why}")]
    Bundle { path: PathBuf, why: String },
    #[error("{path}: field {field} {why}")]
    Field { path: PathBuf, field: &'static str, why: String },
    #[error("{path} does not match its bundle: {why}")]
    Mismatch { path: PathBuf, why: String },
    #[error("encoder {path} has sha256 {found}, but the policy was trained with {expected}; use the encoder file it was trained on, or retrain")]
    EncoderHash { path: PathBuf, expected: String, found: String },
    #[error("{0}")]
    Input(String),
    #[error("{what} holds NaN or infinite values")]
    NonFinite { what: &'static str },
    #[error("device {0:?}: expected auto, cpu, cuda or cuda:N")]
    DeviceName(String),
    #[error("CUDA was asked for but libtorch sees no GPU; use --device cpu")]
    NoCuda,
    #[error("int8 encoder {path}: {why}")]
    Int8 { path: PathBuf, why: String },
    #[error("libtorch: {0}")]
    Torch(String),
    /// A loop at another rate than the demos': the actions are per-step deltas at theirs.
    #[error("the launch config runs at {config_hz} Hz but the policy's actions are per-step deltas at {trained_hz} Hz; set control.rate_hz = {trained_hz}")]
    Rate { config_hz: f64, trained_hz: f64 },
    /// Features from an encoder host this head must not use.
    #[error("remote features refused: {0}")]
    RemoteEncoder(String),
    /// A camera frame, or a question about the encoder, for a policy loaded without one.
    #[error("this policy was loaded without its encoder, to take features from an encoder host (mcr serve); load the whole bundle to run on camera frames")]
    NoEncoder,
}

impl PolicyError {
    pub(crate) fn torch(e: tch::TchError) -> Self {
        PolicyError::Torch(e.to_string())
    }
}

/// Where the encoder and head run.
pub fn parse_device(name: &str) -> Result<Device, PolicyError> {
    let cuda = || if tch::Cuda::is_available() { Ok(()) } else { Err(PolicyError::NoCuda) };
    match name {
        "auto" => Ok(if tch::Cuda::is_available() { Device::Cuda(0) } else { Device::Cpu }),
        "cpu" => Ok(Device::Cpu),
        "cuda" => cuda().map(|_| Device::Cuda(0)),
        _ => match name.strip_prefix("cuda:").and_then(|n| n.parse::<usize>().ok()) {
            Some(i) => cuda().map(|_| Device::Cuda(i)),
            None => Err(PolicyError::DeviceName(name.to_owned())),
        },
    }
}

/// Number format the encoder runs in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// bf16 where this machine computes it natively (CUDA, or a CPU with AVX-512 BF16 or AMX)
    /// and the bf16 encoder's features agree with fp32's on a reference batch (cosine ≥
    /// [`BF16_MIN_COSINE`]); fp32 otherwise, with a log line saying why. Resolved when the
    /// encoder loads ([`Encoder::precision`] says which).
    #[default]
    Auto,
    /// Matches PyTorch's fp32 features to cosine ≥ 0.9999.
    Fp32,
    /// bfloat16 weights and activations: about 2.5× faster on CPUs with AVX-512 BF16, features
    /// a little further from fp32 (see docs/speed.md's figures); emulated, and several times
    /// slower than fp32, on CPUs without it.
    Bf16,
    /// The int8 encoder a bundle carries (`mcr quantize`: calibrated on the user's recordings,
    /// and kept only if it passed the parity guard on held-out frames); CPU only. `auto` runs
    /// it only where the operator opted in (`allow_int8`).
    Int8,
}

/// The agreement with fp32 that `auto` asks of bf16 features before it runs them.
pub const BF16_MIN_COSINE: f64 = 0.999;

impl Precision {
    /// The tensor kind; `Auto` is resolved before anything runs, and counts as fp32.
    fn kind(self) -> Kind {
        match self {
            Precision::Auto | Precision::Fp32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
            Precision::Int8 => unreachable!(
                "an int8 encoder is a TorchScript module (policy::int8), never a folded network"
            ),
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(Precision::Auto),
            "fp32" => Ok(Precision::Fp32),
            "bf16" => Ok(Precision::Bf16),
            "int8" => Ok(Precision::Int8),
            _ => Err(format!("unknown precision {s:?}; expected auto, fp32, bf16 or int8")),
        }
    }
}

/// Whether `device` computes bfloat16 natively: CUDA, or a CPU with AVX-512 BF16 or AMX.
/// Elsewhere bf16 is emulated and slower than fp32.
pub fn native_bf16(device: Device) -> bool {
    device.is_cuda()
        || std::fs::read_to_string("/proc/cpuinfo")
            .is_ok_and(|s| s.contains("avx512_bf16") || s.contains("amx_bf16"))
}

/// Where and in what number format the encoder runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Compute {
    pub device: Device,
    pub precision: Precision,
    /// Whether `auto` may pick the int8 encoder a bundle carries (never without this).
    pub allow_int8: bool,
}

impl Compute {
    /// fp32 on the CPU: the reference configuration.
    pub fn cpu() -> Self {
        Compute::new(Device::Cpu, Precision::Fp32)
    }

    /// `precision` on `device`, int8 only where asked for by name.
    pub fn new(device: Device, precision: Precision) -> Self {
        Compute { device, precision, allow_int8: false }
    }
}

/// Set libtorch's intra-op thread count (process-wide).
pub fn set_threads(n: usize) {
    tch::set_num_threads(n.max(1) as i32);
}

/// How long each stage of one [`Policy::act`] took.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    pub preprocess: Duration,
    pub encoder: Duration,
    pub head: Duration,
}

impl StageTimes {
    pub fn total(&self) -> Duration {
        self.preprocess + self.encoder + self.head
    }
}

/// Encoder + head + the normalisation that ties them to real units.
pub struct Policy {
    manifest: Manifest,
    eyes: Eyes,
    head: Head,
}

/// How the policy turns what it sees into the head's input.
enum Eyes {
    /// Its own encoder, on camera frames.
    /// (Boxed: a ResNet's or a ViT's weights by name make it far larger than `Remote`.)
    Own { encoder: Box<Encoder>, preprocessor: Preprocessor },
    /// Features an encoder host made (the robot PC of a split deployment): no encoder is
    /// loaded, the manifest's hash and feature length are what features are checked against.
    Remote,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let encoder = match &self.eyes {
            Eyes::Own { encoder, .. } => format!("{encoder:?}"),
            Eyes::Remote => format!("remote, sha256 {}", self.manifest.encoder.sha256),
        };
        f.debug_struct("Policy").field("encoder", &encoder).field("head", &self.head).finish()
    }
}

impl Policy {
    /// Join parts that were made for each other; dimensions must agree.
    pub fn new(manifest: Manifest, encoder: Encoder, head: Head) -> Result<Policy, PolicyError> {
        let where_ = PathBuf::from("<in memory>");
        if encoder.backbone() != manifest.encoder.backbone {
            return Err(PolicyError::Mismatch {
                path: where_,
                why: format!(
                    "encoder is {}, manifest says {}",
                    encoder.backbone(),
                    manifest.encoder.backbone
                ),
            });
        }
        if head.dims() != manifest.head_dims() {
            return Err(PolicyError::Mismatch {
                path: where_,
                why: format!("head is {:?}, manifest says {:?}", head.dims(), manifest.head_dims()),
            });
        }
        let preprocess = encoder.preprocessor().version();
        if preprocess != manifest.encoder.preprocess {
            return Err(PolicyError::Mismatch {
                path: where_,
                why: format!(
                    "the head was trained on frames preprocessed as {:?}, and this encoder's are preprocessed as {:?}; train the head again with this encoder",
                    manifest.encoder.preprocess, preprocess
                ),
            });
        }
        let eyes = Eyes::Own { preprocessor: encoder.preprocessor(), encoder: Box::new(encoder) };
        Ok(Policy { manifest, eyes, head })
    }

    /// Load `dir/policy.toml` and its head, without the encoder, for a policy that takes its
    /// features from an encoder host. The encoder file need not be in `dir`: a robot PC carries
    /// only the manifest (whose sha256 the features must name) and the head.
    pub fn load_for_features(dir: &Path, compute: Compute) -> Result<Policy, PolicyError> {
        let manifest = Manifest::read(dir)?;
        // Head::load builds the head to the manifest's dimensions: nothing to compare.
        let head =
            Head::load(&dir.join(&manifest.head.file), manifest.head_dims(), compute.device)?;
        Ok(Policy { manifest, eyes: Eyes::Remote, head })
    }

    /// Load `dir/policy.toml`, the encoder it names (hash-checked) and its head.
    pub fn load(dir: &Path, compute: Compute) -> Result<Policy, PolicyError> {
        let manifest = Manifest::read(dir)?;
        let encoder_path = dir.join(&manifest.encoder.file);
        let found = crate::weights::file_sha256(&encoder_path)?;
        if found != manifest.encoder.sha256 {
            return Err(PolicyError::EncoderHash {
                path: encoder_path,
                expected: manifest.encoder.sha256.clone(),
                found,
            });
        }
        let encoder = match Policy::int8_to_run(dir, &manifest, compute)? {
            Some(int8_path) => {
                let of = EncoderSource::File { path: encoder_path.clone(), sha256: found };
                // The fp32 file's family fixes the int8 encoder's preprocessing.
                let family = crate::weights::read_encoder_file(&encoder_path)?.family;
                let encoder =
                    Encoder::load_int8(&int8_path, manifest.encoder.backbone, family, of)?;
                tracing::info!("encoder in int8: {}", encoder.source());
                encoder
            }
            None => Encoder::load(&encoder_path, compute)?,
        };
        if encoder.backbone() != manifest.encoder.backbone {
            return Err(PolicyError::Mismatch {
                path: encoder_path,
                why: format!(
                    "the file is a {}, policy.toml says {}",
                    encoder.backbone(),
                    manifest.encoder.backbone
                ),
            });
        }
        let head =
            Head::load(&dir.join(&manifest.head.file), manifest.head_dims(), compute.device)?;
        Policy::new(manifest, encoder, head)
    }

    /// The int8 encoder file of the bundle in `dir` to run, hash-checked: where int8 is asked
    /// for by name, or `auto` with `allow_int8` on the CPU; None for the fp32 encoder.
    fn int8_to_run(
        dir: &Path,
        manifest: &Manifest,
        compute: Compute,
    ) -> Result<Option<PathBuf>, PolicyError> {
        let int8 = manifest.encoder.int8.as_ref();
        let chosen = match (compute.precision, int8) {
            (Precision::Int8, None) => {
                return Err(PolicyError::Bundle {
                    path: dir.to_owned(),
                    why: "carries no int8 encoder; make one with `mcr quantize --policy <bundle> --demos <recordings>`, or run fp32".into(),
                })
            }
            (Precision::Int8, Some(int8)) => int8,
            (Precision::Auto, Some(int8)) if compute.allow_int8 && compute.device == Device::Cpu => int8,
            (Precision::Auto, Some(_)) if compute.device == Device::Cpu => {
                tracing::info!("the bundle carries an int8 encoder; it runs only where the operator opts in (allow_int8 / --allow-int8)");
                return Ok(None);
            }
            _ => return Ok(None),
        };
        if compute.device != Device::Cpu {
            return Err(PolicyError::Int8 {
                path: dir.join(&chosen.file),
                why: format!(
                    "runs on the CPU only, not {:?}; use fp32, bf16 or auto there",
                    compute.device
                ),
            });
        }
        let path = dir.join(&chosen.file);
        let found = crate::weights::file_sha256(&path)?;
        if found != chosen.sha256 {
            return Err(PolicyError::Int8 {
                path,
                why: format!(
                    "has sha256 {found}, but the bundle recorded {} when mcr quantize wrote it; the file changed: run mcr quantize again",
                    chosen.sha256
                ),
            });
        }
        Ok(Some(path))
    }

    /// Write `dir/policy.toml` and the head; the encoder stays where the manifest points.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        self.manifest.write(dir)?;
        self.head.save(&dir.join(&self.manifest.head.file))
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The policy runs only at the rate its demos were recorded at.
    pub fn check_rate(&self, rate_hz: f64) -> Result<(), PolicyError> {
        let trained_hz = self.manifest.control_rate_hz;
        if (trained_hz - rate_hz).abs() > 1e-9 {
            return Err(PolicyError::Rate { config_hz: rate_hz, trained_hz });
        }
        Ok(())
    }

    /// The encoder this policy runs; an error for one loaded for features
    /// ([`Policy::load_for_features`]).
    pub fn encoder(&self) -> Result<&Encoder, PolicyError> {
        match &self.eyes {
            Eyes::Own { encoder, .. } => Ok(encoder.as_ref()),
            Eyes::Remote => Err(PolicyError::NoEncoder),
        }
    }

    /// The encoder's features of one camera frame (batch 1, on the encoder's device), and when
    /// preprocessing ended.
    fn encode_frame(&mut self, frame: &ImageFrame) -> Result<(Tensor, Instant), PolicyError> {
        let Eyes::Own { encoder, preprocessor } = &mut self.eyes else {
            return Err(PolicyError::NoEncoder);
        };
        let pixels = preprocessor.run(frame)?;
        let t1 = Instant::now();
        let features = encoder.encode_pixels(&pixels)?;
        let _ = features.f_to_device(Device::Cpu).map_err(PolicyError::torch)?; // synchronise for honest timing
        Ok((features, t1))
    }

    /// What an encoder host sends for one camera frame (`mcr serve`): this bundle's encoder's
    /// features of it, and what made them.
    pub fn remote_features(&mut self, frame: &ImageFrame) -> Result<RemoteFeatures, PolicyError> {
        let (features, _) = self.encode_frame(frame)?;
        let values =
            Vec::<f32>::try_from(features.to_device(Device::Cpu).to_kind(Kind::Float).view([-1]))
                .map_err(PolicyError::torch)?;
        Ok(RemoteFeatures {
            values,
            encoder_sha256: self.manifest.encoder.sha256.clone(),
            // Policy::new checked that the encoder preprocesses as the manifest says.
            preprocess: self.manifest.encoder.preprocess.clone(),
            precision: format!("{:?}", self.encoder()?.precision()).to_lowercase(),
        })
    }

    /// Features from an encoder host are the head's input only if that host ran the encoder this
    /// head was trained on, with the same preprocessing, and they are finite.
    fn check_remote(&self, remote: &RemoteFeatures) -> Result<(), PolicyError> {
        let e = &self.manifest.encoder;
        if remote.encoder_sha256 != e.sha256 {
            return Err(PolicyError::RemoteEncoder(format!(
                "the features come from encoder sha256 {} (the encoder host, mcr serve), but this head was trained on {} (the bundle here, on the robot PC); run mcr serve with this bundle's encoder",
                remote.encoder_sha256, e.sha256
            )));
        }
        if remote.preprocess != e.preprocess {
            return Err(PolicyError::RemoteEncoder(format!(
                "the encoder host preprocesses as {:?}, this head was trained on frames preprocessed as {:?}: run the same mcr version on both hosts",
                remote.preprocess, e.preprocess
            )));
        }
        if remote.values.len() != e.feature_dim {
            return Err(PolicyError::RemoteEncoder(format!(
                "{} features arrived, the head takes {}",
                remote.values.len(),
                e.feature_dim
            )));
        }
        if remote.values.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite { what: "the remote features" });
        }
        Ok(())
    }

    /// The action for one observation: the Gaussian's mean, in real units, scaled.
    pub fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        self.act_timed(obs).map(|(a, _)| a)
    }

    /// [`Policy::act`], with the time each stage took.
    pub fn act_timed(&mut self, obs: &Observation) -> Result<(Action, StageTimes), PolicyError> {
        let proprio = obs.proprio.to_vector();
        if proprio.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite { what: "proprioception" });
        }
        let t0 = Instant::now();
        let (features, t1) = match &obs.sight {
            Sight::Frame(frame) => self.encode_frame(frame)?,
            Sight::Features(remote) => {
                self.check_remote(remote)?;
                (Tensor::from_slice(&remote.values).view([1, -1]), Instant::now())
            }
        };
        let t2 = Instant::now();
        let n = &self.manifest.normalization;
        let normalised = n.proprio(&proprio);
        let proprio_t = Tensor::from_slice(&normalised).view([1, -1]).to_device(features.device());
        let input = Tensor::cat(&[features, proprio_t], 1);
        let mean = tch::no_grad(|| self.head.forward_t(&input, false))?;
        let mean =
            Vec::<f32>::try_from(mean.to_device(Device::Cpu).to_kind(Kind::Float).view([-1]))
                .map_err(PolicyError::torch)?;
        let t3 = Instant::now();
        let mut raw = [0f32; ACTION_DIM];
        for (i, slot) in raw.iter_mut().enumerate() {
            let scale = if i < 6 { self.manifest.action_scale as f32 } else { 1.0 };
            *slot = (mean[i] * n.action_std[i] + n.action_mean[i]) * scale;
        }
        if self.manifest.binary_gripper && raw[ACTION_DIM - 1].is_finite() {
            raw[ACTION_DIM - 1] = if raw[ACTION_DIM - 1] >= 0.5 { 1.0 } else { 0.0 };
        }
        let action =
            Action::from_vector(&raw).ok_or(PolicyError::NonFinite { what: "policy output" })?;
        Ok((action, StageTimes { preprocess: t1 - t0, encoder: t2 - t1, head: t3 - t2 }))
    }
}
