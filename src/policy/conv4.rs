//! The learning-from-scratch encoder's network (`Backbone::Conv4`, the paper's LfS column):
//! DrQ-v2's four-convolution image encoder and its actor's trunk, run over the weights of a
//! checked encoder file by their DrQ-v2 names. Cheap enough (a few milliseconds a frame on one
//! core) that it also serves the tests whose subject is the node around an encoder, not the
//! encoder.

use std::collections::BTreeMap;

use tch::{Device, Kind, Tensor};

use super::{tensors, PolicyError, Precision};
use crate::weights::{Backbone, TensorMap, CONV4_FEATURES};

/// `nn.LayerNorm`'s default epsilon, which DrQ-v2's trunk keeps.
const LN_EPS: f64 = 1e-5;

/// The network's weights in one precision on one device, by DrQ-v2 name.
pub(super) struct Conv4Net {
    weights: BTreeMap<String, Tensor>,
    pub(super) precision: Precision,
    device: Device,
}

impl Conv4Net {
    /// The weights of a checked file (names and shapes are the backbone's own) in `precision`
    /// on `device`.
    pub(super) fn new(
        file: &TensorMap,
        precision: Precision,
        device: Device,
    ) -> Result<Conv4Net, PolicyError> {
        Ok(Conv4Net { weights: tensors::on_device(file, precision, device)?, precision, device })
    }

    fn w(&self, name: &str) -> &Tensor {
        self.weights.get(name).unwrap_or_else(|| {
            panic!(
                "{} has no tensor {name}: the file was checked against its layout",
                Backbone::Conv4
            )
        })
    }

    /// Features of preprocessed images `[N, 3, 84, 84]` (checked by `Encoder::encode`) →
    /// `[N, 50]` f32.
    pub(super) fn forward(&self, images: &Tensor) -> Result<Tensor, PolicyError> {
        let x = images
            .f_to_device(self.device)
            .and_then(|x| x.f_to_kind(self.precision.kind()))
            .map_err(PolicyError::torch)?;
        Ok(forward_by_name(|name| self.w(name), x).to_kind(Kind::Float))
    }
}

/// DrQ-v2's forward over weights looked up by their DrQ-v2 names. The halves serve the net being
/// trained from scratch (`train`) and Grad-CAM (`centricity`) too, over their own variables.
fn forward_by_name<'a>(w: impl Fn(&str) -> &'a Tensor + Copy, images: Tensor) -> Tensor {
    trunk_by_name(w, maps_by_name(w, images))
}

/// The last convolution's maps `[N, 32, 35, 35]` (after its ReLU): where Grad-CAM looks.
pub(crate) fn maps_by_name<'a>(w: impl Fn(&str) -> &'a Tensor, images: Tensor) -> Tensor {
    let mut x = images;
    for (i, stride) in [2, 1, 1, 1].into_iter().enumerate() {
        let (weight, bias) =
            (w(&format!("convnet.{}.weight", 2 * i)), w(&format!("convnet.{}.bias", 2 * i)));
        x = x.conv2d(weight, Some(bias), [stride, stride], [0, 0], [1, 1], 1).relu();
    }
    x
}

/// Features `[N, 50]` of [`maps_by_name`]'s maps: the trunk's projection, LayerNorm and tanh.
pub(crate) fn trunk_by_name<'a>(w: impl Fn(&str) -> &'a Tensor, maps: Tensor) -> Tensor {
    let h = maps.flatten(1, -1).linear(w("trunk.0.weight"), Some(w("trunk.0.bias")));
    let d = CONV4_FEATURES as i64;
    h.layer_norm([d], Some(w("trunk.1.weight")), Some(w("trunk.1.bias")), LN_EPS, false).tanh()
}

/// Seeded random weights on the CPU: He-normal convolutions and projection (std √(2 / fan-in)),
/// zero biases, the LayerNorm at identity: what benchmarks and plumbing tests run.
pub(crate) fn generated(seed: i64) -> Result<TensorMap, PolicyError> {
    tensors::seeded(Backbone::Conv4, seed, |name, dims| {
        let opts = (Kind::Float, Device::Cpu);
        if name.ends_with(".bias") {
            Tensor::zeros(dims, opts)
        } else if name.starts_with("trunk.1") {
            Tensor::ones(dims, opts)
        } else {
            let fan_in: i64 = dims[1..].iter().product();
            Tensor::randn(dims, opts) * (2.0 / fan_in as f64).sqrt()
        }
    })
}
