//! The frozen visual encoder: a torchvision-layout ResNet (18, 34 or 50) without its
//! classifier, in eval mode, run without gradients.
//!
//! The backbone comes from the weights file itself; its contents were checked by
//! `weights::read_encoder_file` before any of it reaches libtorch.

use std::path::Path;

use tch::nn::{ModuleT, VarStore};
use tch::{Kind, Tensor};

use super::{tensors, Compute, PolicyError, Precision};
use crate::weights::{self, Backbone};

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
}

impl std::fmt::Display for EncoderSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EncoderSource::File { path, sha256 } => write!(f, "{} (sha256 {}…)", path.display(), &sha256[..12.min(sha256.len())]),
            EncoderSource::Generated { seed } => write!(f, "generated random weights (seed {seed}), not MCR"),
        }
    }
}

pub struct Encoder {
    vs: VarStore,
    net: Box<dyn ModuleT + Send>,
    backbone: Backbone,
    source: EncoderSource,
    precision: Precision,
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder").field("backbone", &self.backbone).field("source", &self.source).field("precision", &self.precision).finish()
    }
}

fn build(vs: &VarStore, backbone: Backbone) -> Box<dyn ModuleT + Send> {
    let root = vs.root();
    match backbone {
        Backbone::Resnet18 => Box::new(tch::vision::resnet::resnet18_no_final_layer(&root)),
        Backbone::Resnet34 => Box::new(tch::vision::resnet::resnet34_no_final_layer(&root)),
        Backbone::Resnet50 => Box::new(tch::vision::resnet::resnet50_no_final_layer(&root)),
    }
}

/// NCHW logical layout with NHWC strides. tch has no memory-format API, but libtorch picks its
/// convolution kernels from the strides, and oneDNN's channels-last kernels are the fast ones.
fn channels_last(t: &Tensor) -> Tensor {
    t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// Put the weights in the layout and precision they will run in.
fn prepare(vs: &mut VarStore, precision: Precision) {
    vs.freeze();
    if precision == Precision::Bf16 {
        vs.bfloat16();
    }
    tch::no_grad(|| {
        for (_, mut var) in vs.variables() {
            if var.dim() == 4 {
                let v = channels_last(&var);
                var.set_data(&v);
            }
        }
    });
}

impl Encoder {
    /// Load an encoder file (see `mcr convert`).
    pub fn load(path: &Path, compute: Compute) -> Result<Encoder, PolicyError> {
        let w = weights::read_encoder_file(path)?;
        let mut vs = VarStore::new(compute.device);
        let net = build(&vs, w.backbone);
        tensors::load_into(&vs, &w.tensors, path)?;
        prepare(&mut vs, compute.precision);
        let source = EncoderSource::File { path: path.to_owned(), sha256: w.file_sha256 };
        Ok(Encoder { vs, net, backbone: w.backbone, source, precision: compute.precision })
    }

    /// An encoder with seeded random weights, for benchmarks and tests that need no features
    /// worth having.
    pub fn generated(backbone: Backbone, seed: i64, compute: Compute) -> Encoder {
        tch::manual_seed(seed);
        let mut vs = VarStore::new(compute.device);
        let net = build(&vs, backbone);
        prepare(&mut vs, compute.precision);
        Encoder { vs, net, backbone, source: EncoderSource::Generated { seed }, precision: compute.precision }
    }

    /// Write the weights as an encoder file that [`Encoder::load`] reads back.
    pub fn save(&self, path: &Path) -> Result<(), PolicyError> {
        let map = tensors::save_from(&self.vs)?;
        let meta = [(weights::META_BACKBONE.to_owned(), self.backbone.to_string()), ("mcr.source".to_owned(), self.source.to_string())];
        Ok(weights::write_safetensors(path, &map, meta.into_iter().collect())?)
    }

    pub fn backbone(&self) -> Backbone {
        self.backbone
    }

    pub fn source(&self) -> &EncoderSource {
        &self.source
    }

    /// Features of a batch of preprocessed images `[N, 3, 224, 224]` → `[N, feature_dim]` f32 on
    /// the encoder's device.
    pub fn encode(&self, images: &Tensor) -> Result<Tensor, PolicyError> {
        let size = images.size();
        if size.len() != 4 || size[1..] != [3, 224, 224] {
            return Err(PolicyError::Input(format!("encoder input has shape {size:?}, expected [N, 3, 224, 224]")));
        }
        let x = images.f_to_device(self.vs.device()).and_then(|x| x.f_to_kind(self.precision.kind())).map_err(PolicyError::torch)?;
        Ok(tch::no_grad(|| self.net.forward_t(&channels_last(&x), false)).to_kind(Kind::Float))
    }
}
