//! The ViT encoders' network (MVP, VC-1, HRP): timm's `VisionTransformer` forward pass over the
//! weights of a checked encoder file, read out as the class token after the final norm, which is
//! what all three release codes feed their policies. Written against the weights' timm names, so
//! nothing here depends on a Python model definition.

use std::collections::BTreeMap;

use tch::{Device, Kind, Tensor};

use super::{tensors, PolicyError, Precision};
use crate::weights::{Backbone, TensorMap, Vit, VIT_PATCH};

/// timm builds these ViTs with `partial(nn.LayerNorm, eps=1e-6)`.
const LN_EPS: f64 = 1e-6;

/// The network's weights in one precision on one device, by timm name.
pub(crate) struct VitNet {
    weights: BTreeMap<String, Tensor>,
    pub(super) vit: Vit,
    pub(super) precision: Precision,
    device: Device,
}

impl VitNet {
    /// The weights of a checked file (names and shapes are the backbone's own, so a miss
    /// below is a bug, not bad input) in `precision` on `device`.
    pub(crate) fn new(
        file: &TensorMap,
        vit: Vit,
        precision: Precision,
        device: Device,
    ) -> Result<VitNet, PolicyError> {
        let weights = tensors::on_device(file, precision, device)?;
        Ok(VitNet { weights, vit, precision, device })
    }

    fn w(&self, name: &str) -> &Tensor {
        self.weights.get(name).unwrap_or_else(|| {
            panic!(
                "{} has no tensor {name}: the file was checked against its layout",
                Backbone::Vit(self.vit)
            )
        })
    }

    fn norm(&self, x: &Tensor, name: &str) -> Tensor {
        let d = self.vit.size.width() as i64;
        let (w, b) = (self.w(&format!("{name}.weight")), self.w(&format!("{name}.bias")));
        x.layer_norm([d], Some(w), Some(b), LN_EPS, false)
    }

    fn linear(&self, x: &Tensor, name: &str) -> Tensor {
        x.linear(self.w(&format!("{name}.weight")), Some(self.w(&format!("{name}.bias"))))
    }

    /// Features of preprocessed images `[N, 3, S, S]` (checked by `Encoder::encode`) →
    /// `[N, width]` f32. Gradients flow to the input if it asks for them (Grad-CAM).
    pub(super) fn forward(&self, images: &Tensor) -> Result<Tensor, PolicyError> {
        let x = images
            .f_to_device(self.device)
            .and_then(|x| x.f_to_kind(self.precision.kind()))
            .map_err(PolicyError::torch)?;
        Ok(self.head(&self.tokens_after_blocks(&x)).to_kind(Kind::Float))
    }

    /// Every token after the last block, before the final norm: `[N, 1 + grid², width]`.
    fn tokens_after_blocks(&self, x: &Tensor) -> Tensor {
        let x = self.tokens_into_last_block(x);
        self.last_block(&x, &self.last_norm1(&x))
    }

    /// The tokens entering the last block (patch embedding, class token, position embedding and
    /// every block before it).
    fn tokens_into_last_block(&self, x: &Tensor) -> Tensor {
        let n = x.size()[0];
        let d = self.vit.size.width() as i64;
        let p = VIT_PATCH as i64;
        let patches = x
            .conv2d(
                self.w("patch_embed.proj.weight"),
                Some(self.w("patch_embed.proj.bias")),
                [p, p],
                [0, 0],
                [1, 1],
                1,
            )
            .flatten(2, -1)
            .transpose(1, 2);
        let cls = self.w("cls_token").expand([n, 1, d], false);
        let mut x = Tensor::cat(&[cls, patches], 1) + self.w("pos_embed");
        for i in 0..self.vit.size.depth() - 1 {
            let normed = self.norm(&x, &format!("blocks.{i}.norm1"));
            x = self.block(&x, i, &normed);
        }
        x
    }

    /// Block `i` on tokens `x`, given `normed`, their `norm1`: attention on `normed` and the MLP,
    /// each added to the residual stream.
    fn block(&self, x: &Tensor, i: usize, normed: &Tensor) -> Tensor {
        let size = x.size();
        let (n, t) = (size[0], size[1]);
        let (d, heads) = (self.vit.size.width() as i64, self.vit.heads as i64);
        let b = format!("blocks.{i}");
        let qkv = self
            .linear(normed, &format!("{b}.attn.qkv"))
            .reshape([n, t, 3, heads, d / heads])
            .permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let attended = Tensor::scaled_dot_product_attention::<Tensor>(
            &q, &k, &v, None, 0.0, false, None, false,
        )
        .transpose(1, 2)
        .reshape([n, t, d]);
        let x = x + self.linear(&attended, &format!("{b}.attn.proj"));
        let h = self.linear(&self.norm(&x, &format!("{b}.norm2")), &format!("{b}.mlp.fc1"));
        &x + self.linear(&h.gelu("none"), &format!("{b}.mlp.fc2"))
    }

    fn last_block(&self, x: &Tensor, normed: &Tensor) -> Tensor {
        self.block(x, self.vit.size.depth() - 1, normed)
    }

    fn last_norm1(&self, x: &Tensor) -> Tensor {
        self.norm(x, &format!("blocks.{}.norm1", self.vit.size.depth() - 1))
    }

    /// What Grad-CAM differentiates, as pytorch-grad-cam's ViT recipe takes it (target layer
    /// `blocks[-1].norm1`): the tokens the last block's attention reads, `[1, 1 + grid², width]`,
    /// as a leaf that asks for its gradient, and the features made from them (the last block's
    /// residual stream comes in as a constant). The class token after the final norm sees the
    /// patches only through that attention, so the maps must be taken before it.
    pub(crate) fn last_attention_input(&self, image: &Tensor) -> (Tensor, Tensor) {
        let x = tch::no_grad(|| self.tokens_into_last_block(image));
        let normed = tch::no_grad(|| self.last_norm1(&x)).detach().set_requires_grad(true);
        let features = self.head(&self.last_block(&x, &normed));
        (normed, features)
    }

    /// The class token of `tokens_after_blocks`'s output, after the final norm.
    fn head(&self, tokens: &Tensor) -> Tensor {
        self.norm(&tokens.select(1, 0), "norm")
    }
}

/// Seeded random weights of `vit` as timm initialises them (truncated normal, std 0.02, for
/// the projections, the class token and the position embedding; LayerNorms at identity; zero
/// biases), on the CPU: for benchmarks and plumbing, never for manipulation.
pub(super) fn generated(vit: Vit, seed: i64) -> Result<TensorMap, PolicyError> {
    tensors::seeded(Backbone::Vit(vit), seed, |name, dims| {
        let opts = (Kind::Float, Device::Cpu);
        if name.ends_with(".bias") {
            Tensor::zeros(dims, opts)
        } else if name.contains("norm") {
            Tensor::ones(dims, opts)
        } else {
            (Tensor::randn(dims, opts) * 0.02).clamp(-0.04, 0.04)
        }
    })
}
