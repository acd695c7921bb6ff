//! The torchvision ResNet's trunk (stem, four stages of basic or bottleneck blocks), written once
//! for both networks that run it: the frozen encoder, whose convolutions carry their BatchNorm
//! folded in, and the encoder being pre-trained, whose BatchNorm is live. Each computes a
//! convolution and the BatchNorm after it in its own way; the wiring between them is here.

use tch::Tensor;

use crate::weights::Backbone;

/// NCHW logical layout with NHWC strides. tch has no memory-format API, but libtorch picks its
/// convolution kernels from the strides, and oneDNN's channels-last kernels are the fast ones.
pub(crate) fn channels_last(t: &Tensor) -> Tensor {
    t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// One convolution followed by its BatchNorm, by the weights' names for both.
pub(crate) struct ConvBn<'a> {
    pub conv: &'a str,
    pub bn: &'a str,
    pub stride: i64,
    pub padding: i64,
}

/// Every convolution + BatchNorm pair of `backbone`, in the weights' names: what folding walks.
pub(crate) fn conv_bn_pairs(backbone: Backbone) -> Vec<(String, String)> {
    let mut pairs = vec![("conv1".to_owned(), "bn1".to_owned())];
    for (layer, &count) in blocks(backbone).iter().enumerate() {
        for i in 0..count {
            let prefix = format!("layer{}.{i}", layer + 1);
            let convs = if backbone == Backbone::Resnet50 { 3 } else { 2 };
            pairs.extend(
                (1..=convs).map(|c| (format!("{prefix}.conv{c}"), format!("{prefix}.bn{c}"))),
            );
            if i == 0 && (layer > 0 || backbone == Backbone::Resnet50) {
                pairs.push((format!("{prefix}.downsample.0"), format!("{prefix}.downsample.1")));
            }
        }
    }
    pairs
}

fn blocks(backbone: Backbone) -> [i64; 4] {
    backbone.blocks().map(|n| n as i64)
}

/// Declare `backbone`'s variables in `root` as tch's torchvision ResNets name, shape and
/// initialise them; both networks then read them by name.
pub(crate) fn declare_vars(root: &tch::nn::Path<'_>, backbone: Backbone) {
    match backbone {
        Backbone::Resnet18 => drop(tch::vision::resnet::resnet18_no_final_layer(root)),
        Backbone::Resnet34 => drop(tch::vision::resnet::resnet34_no_final_layer(root)),
        Backbone::Resnet50 => drop(tch::vision::resnet::resnet50_no_final_layer(root)),
        // ViTs and the learning-from-scratch net hold their weights by name (policy::vit,
        // policy::conv4).
        Backbone::Vit(_) | Backbone::Conv4 => unreachable!("{backbone} is not a ResNet"),
    }
}

/// The last block's output `[N, C, 7, 7]` for images `[N, 3, 224, 224]`, with every
/// convolution + BatchNorm computed by `conv_bn`.
pub(crate) fn trunk(
    backbone: Backbone,
    images: &Tensor,
    conv_bn: &dyn Fn(&Tensor, ConvBn<'_>) -> Tensor,
) -> Tensor {
    let cb = |x: &Tensor, conv: &str, bn: &str, stride: i64, padding: i64| {
        conv_bn(x, ConvBn { conv, bn, stride, padding })
    };
    // In place where autograd allows it, as torchvision's ReLU(inplace=True) and `out +=
    // identity`: neither BatchNorm's backward nor the sum's needs the values overwritten, and on a
    // small CPU the saved allocations and memory traffic are a tenth of a training step.
    let relu = |mut t: Tensor| t.relu_();
    let x = relu(cb(images, "conv1", "bn1", 2, 3));
    let mut x = x.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
    for (layer, &count) in blocks(backbone).iter().enumerate() {
        for i in 0..count {
            let stride = if i == 0 && layer > 0 { 2 } else { 1 };
            let p = format!("layer{}.{i}", layer + 1);
            let (c, b) = (|k: usize| format!("{p}.conv{k}"), |k: usize| format!("{p}.bn{k}"));
            let mut y = if backbone == Backbone::Resnet50 {
                let y = relu(cb(&x, &c(1), &b(1), 1, 0));
                let y = relu(cb(&y, &c(2), &b(2), stride, 1));
                cb(&y, &c(3), &b(3), 1, 0)
            } else {
                let y = relu(cb(&x, &c(1), &b(1), stride, 1));
                cb(&y, &c(2), &b(2), 1, 1)
            };
            if i == 0 && (layer > 0 || backbone == Backbone::Resnet50) {
                y += cb(&x, &format!("{p}.downsample.0"), &format!("{p}.downsample.1"), stride, 0);
            } else {
                y += &x;
            }
            x = relu(y);
        }
    }
    x
}
