//! The frozen visual encoder, one interface over its families: a torchvision-layout ResNet (18,
//! 34 or 50) without its classifier, a timm ViT (`policy::vit`) or the learning-from-scratch net
//! (`policy::conv4`), in eval mode, run without gradients. Frozen, a ResNet's BatchNorm is a
//! fixed affine map per channel, folded into the convolution before it at load: one kernel per
//! layer instead of two, in the run precision and channels-last.
//!
//! The backbone and the family (whose release, so how frames are preprocessed) come from the
//! weights file itself; its contents were checked by `weights::read_encoder_file` before any of
//! it reaches libtorch. The same interface runs an int8 encoder (`policy::int8`) that a bundle
//! carries.

use std::path::Path;

use std::collections::BTreeMap;

use tch::nn::VarStore;
use tch::{Kind, Tensor};

use super::conv4::{self, Conv4Net};
use super::int8::Int8Net;
use super::resnet::{self, channels_last};
use super::vit::{self, VitNet};
use super::{native_bf16, tensors, Compute, PolicyError, Precision, Preprocessor, BF16_MIN_COSINE};
use crate::weights::{self, Backbone, Family, TensorMap};

/// Where the encoder's weights came from, for logs and reports.
#[derive(Debug, Clone, PartialEq)]
pub enum EncoderSource {
    File {
        path: std::path::PathBuf,
        sha256: String,
    },
    /// Randomly initialised: good for timing and plumbing, useless for manipulation.
    Generated {
        seed: i64,
    },
    /// An int8 TorchScript file made by `mcr quantize` from the fp32 encoder `of`.
    Int8 {
        path: std::path::PathBuf,
        sha256: String,
        of: Box<EncoderSource>,
    },
}

impl std::fmt::Display for EncoderSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EncoderSource::File { path, sha256 } => {
                write!(f, "{} (sha256 {}…)", path.display(), &sha256[..12.min(sha256.len())])
            }
            EncoderSource::Generated { seed } => {
                write!(f, "generated random weights (seed {seed}), not MCR")
            }
            EncoderSource::Int8 { path, sha256, of } => write!(
                f,
                "{} (int8, sha256 {}…) of {of}",
                path.display(),
                &sha256[..12.min(sha256.len())]
            ),
        }
    }
}

/// The encoder as it runs: only the folded ResNet, the ViT or the learning-from-scratch net in
/// its run precision, or the int8 module (the fp32 file's own weights are not kept).
pub struct Encoder {
    net: Net,
    family: Family,
    source: EncoderSource,
}

enum Net {
    Folded(Folded),
    Vit(VitNet),
    Conv4(Conv4Net),
    Int8(Int8Net),
}

impl Net {
    fn forward(&self, images: &Tensor) -> Result<Tensor, PolicyError> {
        match self {
            Net::Folded(net) => net.forward(images),
            Net::Vit(net) => tch::no_grad(|| net.forward(images)),
            Net::Conv4(net) => tch::no_grad(|| net.forward(images)),
            Net::Int8(net) => net.forward(images),
        }
    }
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder")
            .field("backbone", &self.backbone())
            .field("family", &self.family)
            .field("source", &self.source)
            .field("precision", &self.precision())
            .finish()
    }
}

/// The frozen network in one precision on one device: each convolution's folded weight and bias,
/// by the convolution's name.
struct Folded {
    convs: BTreeMap<String, (Tensor, Tensor)>,
    backbone: Backbone,
    precision: Precision,
    device: tch::Device,
}

/// torchvision's BatchNorm epsilon.
const BN_EPS: f64 = 1e-5;

impl Folded {
    /// Every convolution with the eval-mode BatchNorm after it folded in: `w·s` and `β − μ·s`
    /// with `s = γ / √(σ² + ε)` per output channel, computed in fp32, then put in the run
    /// precision and layout.
    fn new(vs: &mut VarStore, backbone: Backbone, precision: Precision) -> Folded {
        vs.freeze();
        let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
        // The names come from the backbone's own table; a miss is a bug here, not bad input.
        let var = |name: String| {
            vars.get(&name)
                .unwrap_or_else(|| panic!("{backbone} has no variable {name}"))
                .to_kind(Kind::Float)
        };
        let convs = tch::no_grad(|| {
            resnet::conv_bn_pairs(backbone)
                .into_iter()
                .map(|(conv, bn)| {
                    let scale = var(format!("{bn}.weight"))
                        / (var(format!("{bn}.running_var")) + BN_EPS).sqrt();
                    let weight = var(format!("{conv}.weight")) * scale.view([-1, 1, 1, 1]);
                    let bias =
                        var(format!("{bn}.bias")) - var(format!("{bn}.running_mean")) * &scale;
                    let kind = precision.kind();
                    (conv, (channels_last(&weight.to_kind(kind)), bias.to_kind(kind)))
                })
                .collect()
        });
        Folded { convs, backbone, precision, device: vs.device() }
    }

    /// Features of a batch of preprocessed images `[N, 3, 224, 224]` (checked by
    /// [`Encoder::encode`]) → `[N, feature_dim]` f32.
    fn forward(&self, images: &Tensor) -> Result<Tensor, PolicyError> {
        let x = images
            .f_to_device(self.device)
            .and_then(|x| x.f_to_kind(self.precision.kind()))
            .map_err(PolicyError::torch)?;
        let conv = |x: &Tensor, c: resnet::ConvBn<'_>| {
            // Every pair was folded from the backbone's own table; a miss is a bug in resnet.rs.
            let (w, b) = self
                .convs
                .get(c.conv)
                .unwrap_or_else(|| panic!("{} has no folded {}", self.backbone, c.conv));
            x.conv2d(w, Some(b), [c.stride, c.stride], [c.padding, c.padding], [1, 1], 1)
        };
        let maps = tch::no_grad(|| resnet::trunk(self.backbone, &channels_last(&x), &conv));
        Ok(maps.adaptive_avg_pool2d([1, 1]).flatten(1, -1).to_kind(Kind::Float))
    }
}

/// Seeded random weights of a ResNet `backbone`, in the variables' own layout.
fn generated_weights(backbone: Backbone, seed: i64, device: tch::Device) -> VarStore {
    tch::manual_seed(seed);
    let vs = VarStore::new(device);
    resnet::declare_vars(&vs.root(), backbone);
    vs
}

/// Seeded random weights of `backbone` on the CPU, by name.
pub(crate) fn generated_tensors(backbone: Backbone, seed: i64) -> Result<TensorMap, PolicyError> {
    match backbone {
        Backbone::Vit(v) => vit::generated(v, seed),
        Backbone::Conv4 => conv4::generated(seed),
        resnet => tensors::save_from(&generated_weights(resnet, seed, tch::Device::Cpu)),
    }
}

/// The family generated weights are preprocessed as: MCR's for a ResNet, VC-1's (the ResNets'
/// crop, bicubic) for a ViT, learning from scratch's for its net. Random weights belong to no
/// release; this only fixes the input.
pub(crate) fn generated_family(backbone: Backbone) -> Family {
    match backbone {
        Backbone::Vit(_) => Family::Vc1,
        Backbone::Conv4 => Family::Lfs,
        _ => Family::Mcr,
    }
}

/// Write seeded random weights of `backbone` as an encoder file that [`Encoder::load`] reads:
/// the same weights [`Encoder::generated`] draws from `seed` on the CPU (a GPU's generator
/// draws others).
pub fn write_generated(backbone: Backbone, seed: i64, path: &Path) -> Result<(), PolicyError> {
    let source = EncoderSource::Generated { seed };
    let family = generated_family(backbone);
    let mut meta = weights::encoder_metadata(backbone, family);
    meta.insert("mcr.source".to_owned(), source.to_string());
    let tensors = generated_tensors(backbone, seed)?;
    Ok(weights::write_safetensors(path, &tensors, meta)?)
}

/// The network in `compute`'s precision, `auto` resolved: bf16 where it is native and its
/// features agree with fp32's on [`tensors::reference_batch`], fp32 otherwise; `at` builds it in
/// a precision.
fn resolved(
    mut at: impl FnMut(Precision) -> Result<Net, PolicyError>,
    backbone: Backbone,
    compute: Compute,
) -> Result<Net, PolicyError> {
    match compute.precision {
        Precision::Auto if !native_bf16(compute.device) => {
            tracing::info!("encoder in fp32: {:?} has no native bf16 (AVX-512 BF16 or AMX), where bf16 is slower than fp32", compute.device);
            at(Precision::Fp32)
        }
        Precision::Auto => {
            // Both networks are needed for the check; the one that passes is the one that runs.
            let (bf16, fp32) = (at(Precision::Bf16)?, at(Precision::Fp32)?);
            let batch = tensors::reference_batch(backbone.input_size());
            let cosine = tensors::cosines(&bf16.forward(&batch)?, &fp32.forward(&batch)?)?.1;
            if cosine >= BF16_MIN_COSINE {
                tracing::info!(
                    "encoder in bf16: native on {:?}, and its features agree with fp32's to cosine {cosine:.5} on the reference batch",
                    compute.device
                );
                Ok(bf16)
            } else {
                tracing::warn!("encoder in fp32: its bf16 features agree with fp32's only to cosine {cosine:.5} on the reference batch (at least {BF16_MIN_COSINE} needed)");
                Ok(fp32)
            }
        }
        Precision::Int8 => Err(PolicyError::Input(
            "an int8 encoder is made from a bundle and its recordings by mcr quantize, and runs from that bundle (mcr run, mcr eval --policy); this command takes an encoder file, so use fp32, bf16 or auto".into(),
        )),
        p => at(p),
    }
}

impl Encoder {
    /// Load an encoder file (see `mcr convert`).
    pub fn load(path: &Path, compute: Compute) -> Result<Encoder, PolicyError> {
        let w = weights::read_encoder_file(path)?;
        let source = EncoderSource::File { path: path.to_owned(), sha256: w.file_sha256 };
        Encoder::from_tensors(&w.tensors, w.backbone, w.family, source, path, compute)
    }

    /// An encoder with seeded random weights, for benchmarks and tests that need no features
    /// worth having.
    pub fn generated(backbone: Backbone, seed: i64, compute: Compute) -> Encoder {
        let source = EncoderSource::Generated { seed };
        let family = generated_family(backbone);
        // Generated weights are finite and named by the backbone's own table, so neither
        // loading nor the precision check's maths can fail on them.
        generated_tensors(backbone, seed)
            .and_then(|t| {
                Encoder::from_tensors(
                    &t,
                    backbone,
                    family,
                    source,
                    Path::new("<generated>"),
                    compute,
                )
            })
            .unwrap_or_else(|e| panic!("generated {backbone}: {e}"))
    }

    fn from_tensors(
        tensors: &TensorMap,
        backbone: Backbone,
        family: Family,
        source: EncoderSource,
        path: &Path,
        compute: Compute,
    ) -> Result<Encoder, PolicyError> {
        let net = match backbone {
            Backbone::Vit(v) => {
                let at = |p| VitNet::new(tensors, v, p, compute.device).map(Net::Vit);
                resolved(at, backbone, compute)?
            }
            Backbone::Conv4 => {
                let at = |p| Conv4Net::new(tensors, p, compute.device).map(Net::Conv4);
                resolved(at, backbone, compute)?
            }
            resnet => {
                let mut vs = VarStore::new(compute.device);
                resnet::declare_vars(&vs.root(), resnet);
                tensors::load_into(&vs, tensors, path)?;
                // The file's weights (`vs`) are dropped once folded.
                let at = |p| Ok(Net::Folded(Folded::new(&mut vs, resnet, p)));
                resolved(at, backbone, compute)?
            }
        };
        Ok(Encoder { net, family, source })
    }

    /// Load an int8 TorchScript encoder of `backbone` made by `mcr quantize` from the fp32
    /// encoder `of`, whose `family` says how its frames are preprocessed. It runs on the CPU.
    pub fn load_int8(
        path: &Path,
        backbone: Backbone,
        family: Family,
        of: EncoderSource,
    ) -> Result<Encoder, PolicyError> {
        let sha256 = weights::file_sha256(path)?;
        let net = Int8Net::load(path, backbone)?;
        Ok(Encoder {
            net: Net::Int8(net),
            family,
            source: EncoderSource::Int8 { path: path.to_owned(), sha256, of: Box::new(of) },
        })
    }

    /// The number format it runs in (`auto` resolved).
    pub fn precision(&self) -> Precision {
        match &self.net {
            Net::Folded(net) => net.precision,
            Net::Vit(net) => net.precision,
            Net::Conv4(net) => net.precision,
            Net::Int8(_) => Precision::Int8,
        }
    }

    /// The smallest cosine similarity between this encoder's features and `reference`'s over
    /// [`tensors::reference_batch`]: how far a precision moves the features.
    pub fn agreement_with(&self, reference: &Encoder) -> Result<f64, PolicyError> {
        let batch = tensors::reference_batch(self.backbone().input_size());
        Ok(tensors::cosines(&self.encode(&batch)?, &reference.encode(&batch)?)?.1)
    }

    pub fn backbone(&self) -> Backbone {
        match &self.net {
            Net::Folded(net) => net.backbone,
            Net::Vit(net) => Backbone::Vit(net.vit),
            Net::Conv4(_) => Backbone::Conv4,
            Net::Int8(net) => net.backbone,
        }
    }

    /// Whose release it is, and so how frames are preprocessed for it.
    pub fn family(&self) -> Family {
        self.family
    }

    /// A preprocessor that turns camera frames into this encoder's input, as its authors did.
    pub fn preprocessor(&self) -> Preprocessor {
        Preprocessor::for_encoder(self.family, self.backbone())
    }

    /// Features of images its [`Encoder::preprocessor`] made, concatenated: `[N, feature_dim]`.
    pub fn encode_pixels(&self, pixels: &[f32]) -> Result<Tensor, PolicyError> {
        let side = self.backbone().input_size() as i64;
        let per_image = (3 * side * side) as usize;
        if pixels.is_empty() || !pixels.len().is_multiple_of(per_image) {
            return Err(PolicyError::Input(format!(
                "{} preprocessed values are not a whole number of 3 × {side} × {side} images",
                pixels.len()
            )));
        }
        let n = (pixels.len() / per_image) as i64;
        self.encode(&Tensor::from_slice(pixels).view([n, 3, side, side]))
    }

    pub fn source(&self) -> &EncoderSource {
        &self.source
    }

    /// Features of a batch of preprocessed images `[N, 3, S, S]` (S the backbone's input size)
    /// → `[N, feature_dim]` f32 on the encoder's device.
    pub fn encode(&self, images: &Tensor) -> Result<Tensor, PolicyError> {
        let size = images.size();
        let side = self.backbone().input_size() as i64;
        if size.len() != 4 || size[1..] != [3, side, side] {
            return Err(PolicyError::Input(format!(
                "encoder input has shape {size:?}, expected [N, 3, {side}, {side}]"
            )));
        }
        self.net.forward(images)
    }
}
