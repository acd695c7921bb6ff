//! The encoder while it is being pre-trained: the same torchvision-layout ResNet the runtime
//! loads (tch builds the variables, so names, shapes and initialisation are tch's), run through
//! the shared trunk (`policy::resnet`) with live BatchNorm, so it can compute in bfloat16 while
//! the weights, BatchNorm statistics and optimiser stay fp32 (what PyTorch's CPU autocast does;
//! tch's `autocast` only reaches CUDA).

use std::collections::BTreeMap;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::policy::resnet::{channels_last, trunk, ConvBn};
use crate::weights::Backbone;

pub struct TrainableEncoder {
    vs: VarStore,
    vars: BTreeMap<String, Tensor>,
    backbone: Backbone,
    /// What convolutions run in.
    compute: Kind,
}

const BN_MOMENTUM: f64 = 0.1;
const BN_EPS: f64 = 1e-5;

impl TrainableEncoder {
    /// Randomly initialised (tch's initialisation, seeded by the caller's `tch::manual_seed`).
    pub fn new(backbone: Backbone, device: Device, compute: Kind) -> TrainableEncoder {
        let vs = VarStore::new(device);
        let root = vs.root();
        // Built for its variables; the forward pass below is this file's own.
        crate::policy::resnet::declare_vars(&root, backbone);
        let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
        // The convolution weights live channels-last, as PyTorch's
        // `model.to(memory_format=torch.channels_last)` keeps them: oneDNN's fast kernels then
        // take them as they are (or their bf16 casts, which keep the layout), forward and
        // backward, and their gradients and Adam's moments come out in the same layout (saving
        // reads them in logical order).
        tch::no_grad(|| {
            for w in vars.values().filter(|w| w.dim() == 4) {
                w.shallow_clone().set_data(&channels_last(w));
            }
        });
        TrainableEncoder { vs, vars, backbone, compute }
    }

    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    pub fn backbone(&self) -> Backbone {
        self.backbone
    }

    fn var(&self, name: &str) -> &Tensor {
        // The names below are the backbone's own; a miss is a bug in this file, not bad input.
        self.vars.get(name).unwrap_or_else(|| panic!("{} has no variable {name}", self.backbone))
    }

    fn conv(&self, x: &Tensor, name: &str, stride: i64, padding: i64) -> Tensor {
        let w = self.var(&format!("{name}.weight"));
        // A cast keeps the layout (`to_kind` preserves strides), so bf16 costs one copy.
        let w =
            if self.compute == Kind::Float { w.shallow_clone() } else { w.to_kind(self.compute) };
        x.conv2d(&w, None::<Tensor>, [stride, stride], [padding, padding], [1, 1], 1)
    }

    fn bn(&self, x: &Tensor, name: &str, train: bool) -> Tensor {
        let v = |s: &str| self.var(&format!("{name}.{s}"));
        x.batch_norm(
            Some(v("weight")),
            Some(v("bias")),
            Some(v("running_mean")),
            Some(v("running_var")),
            train,
            BN_MOMENTUM,
            BN_EPS,
            false,
        )
    }

    /// Load an encoder file (what `mcr pretrain` and `mcr convert` write), in fp32.
    pub fn load(path: &std::path::Path) -> Result<TrainableEncoder, crate::policy::PolicyError> {
        TrainableEncoder::from_weights(&crate::weights::read_encoder_file(path)?, path)
    }

    /// The checked weights `w` of the file at `path` (named in errors), in fp32.
    pub(crate) fn from_weights(
        w: &crate::weights::EncoderWeights,
        path: &std::path::Path,
    ) -> Result<TrainableEncoder, crate::policy::PolicyError> {
        if !w.backbone.is_resnet() {
            return Err(crate::policy::PolicyError::Input(format!(
                "{} is a {}: Grad-CAM and pre-training run on ResNets so far",
                path.display(),
                w.backbone
            )));
        }
        let enc = TrainableEncoder::new(w.backbone, Device::Cpu, Kind::Float);
        crate::policy::tensors::load_into(&enc.vs, &w.tensors, path)?;
        Ok(enc)
    }

    /// Features `[N, feature_dim]` (fp32) of preprocessed images `[N, 3, 224, 224]`; `train`
    /// uses batch statistics and updates the running ones, as PyTorch's train mode does.
    pub fn forward(&self, images: &Tensor, train: bool) -> Tensor {
        self.feature_maps(images, train)
            .adaptive_avg_pool2d([1, 1])
            .flatten(1, -1)
            .to_kind(Kind::Float)
    }

    /// The last block's output `[N, C, 7, 7]`, before pooling: what Grad-CAM weighs.
    pub fn feature_maps(&self, images: &Tensor, train: bool) -> Tensor {
        let x = channels_last(&images.to_kind(self.compute));
        trunk(self.backbone, &x, &|x, c: ConvBn<'_>| {
            self.bn(&self.conv(x, c.conv, c.stride, c.padding), c.bn, train)
        })
    }
}
