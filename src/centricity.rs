//! Manipulation centricity, the paper's diagnostic of an encoder: where its Grad-CAM falls on
//! the 224² crop it sees, binarised, against a mask of the gripper and the objects the task moves,
//! scored by the Jaccard index (intersection over union). The paper finds it tracks downstream
//! success across its simulation domains.
//!
//! The choices, stated once:
//! - Grad-CAM of the last convolutional block (a ResNet's `layer4`, 7 × 7; the LfS net's fourth
//!   convolution, 35 × 35 over its 84² shrink of the same crop), or of a ViT's patch tokens as
//!   its last block's attention reads them (`blocks[-1].norm1`, on the patch grid: what
//!   pytorch-grad-cam does for ViTs), for a stated scalar
//!   ([`CamTarget`]): for a bare encoder the L2 norm of the pooled feature vector ("what makes
//!   the representation strong"); for a policy the L2 norm of its BC head's normalised action
//!   mean, given the frame and the robot's proprioception at it ("what makes the policy move").
//!   Channel weights are the spatial mean of the gradient, the map is the ReLU of the weighted
//!   sum, upsampled bilinearly (align_corners = false) to the 224² crop and scaled to a maximum
//!   of 1. (The LfS net's features are its trunk's on the maps, not a pooling of them.)
//! - Binarised by its top [`TOP_SHARE`] of pixels; the mask is brought into the crop with the
//!   runtime's own resize-and-crop geometry (nearest pixel).

use tch::{Device, Kind, Tensor};

use std::path::Path;

use crate::policy::bundle::Normalization;
use crate::policy::preprocess::CROP;
use crate::policy::vit::VitNet;
use crate::policy::Precision;
use crate::policy::{Head, PolicyError, Preprocessor};
use crate::pretrain::resnet::TrainableEncoder;
use crate::spaces::{ImageFrame, Proprio};
use crate::train::scratch::ScratchEncoder;
use crate::weights::{Backbone, Family};

/// The share of the crop's pixels the binarised Grad-CAM keeps (its hottest).
pub const TOP_SHARE: f64 = 0.2;

const PIXELS: usize = (CROP * CROP) as usize;

/// The scalar whose gradient weights the last block's channels.
pub enum CamTarget {
    /// The L2 norm of the encoder's features: for a bare encoder.
    FeatureNorm,
    /// The L2 norm of a policy's normalised action mean: its BC head (BatchNorm in eval mode)
    /// on the encoder's features and the normalised proprioception, as the runtime feeds it.
    PolicyAction { head: Box<Head>, normalization: Normalization },
}

/// The network Grad-CAM differentiates.
enum CamNet {
    Resnet(TrainableEncoder),
    Conv4(ScratchEncoder),
    Vit(VitNet),
}

impl CamNet {
    /// The maps Grad-CAM weighs, as a leaf that asks for its gradient, and the features made
    /// from them: a CNN's last block's maps, a ViT's tokens into its last attention.
    fn leaf_and_features(&self, image: &Tensor) -> (Tensor, Tensor) {
        let leaf = |maps: Tensor| maps.to_kind(Kind::Float).detach().set_requires_grad(true);
        match self {
            CamNet::Resnet(e) => {
                let maps = leaf(tch::no_grad(|| e.feature_maps(image, false)));
                let features = maps.adaptive_avg_pool2d([1, 1]).flatten(1, -1);
                (maps, features)
            }
            CamNet::Conv4(e) => {
                let maps = leaf(tch::no_grad(|| e.maps(image.shallow_clone())));
                let features = e.trunk(maps.shallow_clone());
                (maps, features)
            }
            CamNet::Vit(v) => v.last_attention_input(image),
        }
    }

    /// A leaf-shaped tensor (the leaf or its gradient) as maps `[1, C, h, w]`: a ViT's patch
    /// tokens on their grid, the class token dropped (pytorch-grad-cam's `reshape_transform`).
    fn on_grid(&self, t: &Tensor) -> Tensor {
        match self {
            CamNet::Vit(_) => {
                let s = t.size();
                let grid = ((s[1] - 1) as f64).sqrt().round() as i64;
                t.narrow(1, 1, s[1] - 1).reshape([s[0], grid, grid, s[2]]).permute([0, 3, 1, 2])
            }
            _ => t.shallow_clone(),
        }
    }
}

/// Grad-CAM of one encoder, for one target.
pub struct GradCam {
    net: CamNet,
    preprocess: Preprocessor,
    target: CamTarget,
}

impl GradCam {
    /// For the feature norm.
    pub fn new(encoder: TrainableEncoder) -> GradCam {
        GradCam::for_target(encoder, CamTarget::FeatureNorm)
    }

    pub fn for_target(encoder: TrainableEncoder, target: CamTarget) -> GradCam {
        GradCam { net: CamNet::Resnet(encoder), preprocess: Preprocessor::default(), target }
    }

    /// Of an encoder file, preprocessing frames as its family does.
    pub fn load(path: &Path, target: CamTarget) -> Result<GradCam, PolicyError> {
        let file = crate::weights::read_encoder_file(path)?;
        let net = match file.backbone {
            Backbone::Conv4 => CamNet::Conv4(ScratchEncoder::from_tensors(&file.tensors, path)?),
            Backbone::Vit(v) => {
                CamNet::Vit(VitNet::new(&file.tensors, v, Precision::Fp32, Device::Cpu)?)
            }
            _ => CamNet::Resnet(TrainableEncoder::from_weights(&file, path)?),
        };
        Ok(GradCam::of(net, file.family, file.backbone, target))
    }

    /// Of a randomly initialised `backbone` (seeded), preprocessing as its generated weights do.
    pub fn generated(
        backbone: Backbone,
        seed: i64,
        target: CamTarget,
    ) -> Result<GradCam, PolicyError> {
        let net = match backbone {
            Backbone::Conv4 => CamNet::Conv4(ScratchEncoder::new(seed)?),
            Backbone::Vit(v) => {
                let tensors = crate::policy::encoder::generated_tensors(backbone, seed)?;
                CamNet::Vit(VitNet::new(&tensors, v, Precision::Fp32, Device::Cpu)?)
            }
            _ => {
                tch::manual_seed(seed);
                CamNet::Resnet(TrainableEncoder::new(backbone, Device::Cpu, Kind::Float))
            }
        };
        let family = crate::policy::encoder::generated_family(backbone);
        Ok(GradCam::of(net, family, backbone, target))
    }

    fn of(net: CamNet, family: Family, backbone: Backbone, target: CamTarget) -> GradCam {
        GradCam { net, preprocess: Preprocessor::for_encoder(family, backbone), target }
    }

    /// How it preprocesses frames: masks and overlays are brought into its map by it.
    pub fn preprocessor(&self) -> &Preprocessor {
        &self.preprocess
    }

    /// The heat map over the crop, `224 × 224` row-major in [0, 1] (all zero where nothing in
    /// the last block raises the target). The policy target needs the proprioception at the
    /// frame.
    pub fn heatmap(
        &mut self,
        frame: &ImageFrame,
        proprio: Option<&Proprio>,
    ) -> Result<Vec<f32>, PolicyError> {
        let input = self.preprocess.run(frame)?;
        let side = i64::from(self.preprocess.side());
        let image = Tensor::from_slice(&input).reshape([1, 3, side, side]);
        self.heatmap_of(&image, proprio)
    }

    /// [`GradCam::heatmap`] of a preprocessed image `[1, 3, side, side]` (224 for a ResNet, 84
    /// for the LfS net).
    pub fn heatmap_of(
        &self,
        image: &Tensor,
        proprio: Option<&Proprio>,
    ) -> Result<Vec<f32>, PolicyError> {
        let (leaf, features) = self.net.leaf_and_features(image);
        let score = match &self.target {
            CamTarget::FeatureNorm => features.square().sum(Kind::Float).sqrt(),
            CamTarget::PolicyAction { head, normalization: n } => {
                let proprio = proprio.ok_or_else(|| {
                    PolicyError::Input(
                        "Grad-CAM of a policy's action needs the proprioception at the frame"
                            .into(),
                    )
                })?;
                let normalised = n.proprio(&proprio.to_vector());
                let input =
                    Tensor::cat(&[features, Tensor::from_slice(&normalised).view([1, -1])], 1);
                head.forward_t(&input, false)?.square().sum(Kind::Float).sqrt()
            }
        };
        score.f_backward().map_err(PolicyError::torch)?;
        let maps = self.net.on_grid(&leaf.detach());
        let weights =
            self.net.on_grid(&leaf.grad()).mean_dim([2i64, 3].as_slice(), true, Kind::Float);
        let cam = tch::no_grad(|| {
            let cam =
                (weights * &maps).sum_dim_intlist([1i64].as_slice(), true, Kind::Float).relu();
            let cam =
                cam.upsample_bilinear2d([i64::from(CROP), i64::from(CROP)], false, None, None);
            let peak = cam.max().double_value(&[]);
            if peak > 0.0 {
                cam / peak
            } else {
                cam
            }
        });
        let flat = cam.flatten(0, -1).to_device(Device::Cpu);
        let values = Vec::<f32>::try_from(&flat).map_err(PolicyError::torch)?;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(PolicyError::NonFinite { what: "the Grad-CAM map" });
        }
        Ok(values)
    }
}

/// Grad-CAM drawn over the crop in a live view (`--gradcam`), on the view's own thread: of the
/// feature norm, which needs the frame alone.
impl crate::view::Attention for GradCam {
    fn heatmap(&mut self, frame: &ImageFrame) -> Result<Vec<f32>, String> {
        GradCam::heatmap(self, frame, None).map_err(|e| e.to_string())
    }
}

/// The hottest [`TOP_SHARE`] of `heatmap`'s pixels (ties at the threshold included). An all-zero
/// map marks nothing.
pub fn binarise(heatmap: &[f32]) -> Vec<bool> {
    let mut sorted: Vec<f32> = heatmap.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let keep = ((heatmap.len() as f64 * TOP_SHARE).round() as usize).clamp(1, heatmap.len().max(1));
    let threshold = sorted.get(keep - 1).copied().unwrap_or(f32::INFINITY);
    heatmap.iter().map(|&v| v > 0.0 && v >= threshold).collect()
}

/// A mono8 mask of the full frame (non-zero = masked), on the 224² map of what `pre` shows the
/// encoder.
pub fn crop_mask(mask: &ImageFrame, pre: &Preprocessor) -> Result<Vec<bool>, PolicyError> {
    if mask.encoding != "mono8"
        || mask.width == 0
        || mask.height == 0
        || mask.data.len() < (mask.step * (mask.height - 1) + mask.width) as usize
    {
        return Err(PolicyError::Input(format!(
            "a mask must be mono8 with its rows filled; got {} {}x{} (step {}, {} bytes)",
            mask.encoding,
            mask.width,
            mask.height,
            mask.step,
            mask.data.len()
        )));
    }
    let mut out = Vec::with_capacity(PIXELS);
    for y in 0..CROP {
        for x in 0..CROP {
            let (sx, sy) = pre.source_pixel(mask.width, mask.height, x, y);
            out.push(mask.data[(sy * mask.step + sx) as usize] != 0);
        }
    }
    Ok(out)
}

/// Intersection over union; `None` when both are empty.
pub fn jaccard(a: &[bool], b: &[bool]) -> Option<f64> {
    let (mut both, mut either) = (0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        both += usize::from(x && y);
        either += usize::from(x || y);
    }
    (either > 0).then(|| both as f64 / either as f64)
}

/// What the encoder sees (through `pre`) with the heat map over it (red, by heat) and the mask's
/// outline (green): a 224² rgb8 picture for a person to check the score by.
pub fn overlay(
    frame: &ImageFrame,
    heatmap: &[f32],
    mask: &[bool],
    pre: &Preprocessor,
) -> Result<Vec<u8>, PolicyError> {
    let rgb = crate::policy::preprocess::to_packed_rgb(frame)?;
    let edge = |x: u32, y: u32| {
        let at = |x: u32, y: u32| mask[(y * CROP + x) as usize];
        at(x, y)
            && [(x.wrapping_sub(1), y), (x + 1, y), (x, y.wrapping_sub(1)), (x, y + 1)]
                .iter()
                .any(|&(u, v)| u >= CROP || v >= CROP || !at(u, v))
    };
    let mut out = Vec::with_capacity(PIXELS * 3);
    for y in 0..CROP {
        for x in 0..CROP {
            let (sx, sy) = pre.source_pixel(frame.width, frame.height, x, y);
            let i = ((sy * frame.width + sx) * 3) as usize;
            if edge(x, y) {
                out.extend_from_slice(&[40, 255, 40]);
                continue;
            }
            let h = heatmap[(y * CROP + x) as usize].clamp(0.0, 1.0) * 0.6;
            let blend = |c: u8, to: f32| (f32::from(c) * (1.0 - h) + to * h) as u8;
            out.extend_from_slice(&[
                blend(rgb[i], 255.0),
                blend(rgb[i + 1], 0.0),
                blend(rgb[i + 2], 0.0),
            ]);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binarise_keeps_the_top_share_and_jaccard_counts_overlap() {
        let heat: Vec<f32> = (0..100).map(|i| i as f32 / 99.0).collect();
        let top = binarise(&heat);
        assert_eq!(top.iter().filter(|b| **b).count(), 20);
        assert!(top[99] && top[80] && !top[79]);
        assert!(binarise(&[0.0; 10]).iter().all(|b| !b), "a flat zero map marks nothing");
        let a = [true, true, false, false];
        let b = [false, true, true, false];
        assert_eq!(jaccard(&a, &b), Some(1.0 / 3.0));
        assert_eq!(jaccard(&[false; 4], &[false; 4]), None);
    }

    #[test]
    fn the_mask_is_cropped_as_the_encoder_crops_the_frame() {
        // 640 x 480 → 341 x 256, crop offset (58, 16): the crop spans x ≈ 109..530, y ≈ 30..450.
        let mut data = vec![0u8; 640 * 480];
        for y in 0..480 {
            for x in 0..320 {
                data[y * 640 + x] = 255;
            }
        }
        let mask =
            ImageFrame { width: 640, height: 480, encoding: "mono8".into(), step: 640, data };
        let crop = crop_mask(&mask, &Preprocessor::default()).expect("mono8");
        // Frame column 320 is crop column (320 * 341 / 640) - 58 ≈ 112.5.
        let row: Vec<bool> = crop[100 * 224..101 * 224].to_vec();
        assert!(
            row[..112].iter().all(|b| *b) && row[113..].iter().all(|b| !b),
            "{:?}",
            row.iter().position(|b| !b)
        );
        let bad = ImageFrame { encoding: "rgb8".into(), ..mask };
        assert!(crop_mask(&bad, &Preprocessor::default()).is_err());
    }

    #[test]
    fn the_mask_is_brought_into_mvp_s_square_and_hrp_s_squash_as_each_recipe_shows_the_frame() {
        // The top half of a 640 x 480 frame masked.
        let mut data = vec![0u8; 640 * 480];
        data[..640 * 240].fill(255);
        let mask =
            ImageFrame { width: 640, height: 480, encoding: "mono8".into(), step: 640, data };
        let first_unmasked_row = |recipe| {
            let crop = crop_mask(&mask, &Preprocessor::new(recipe, 224)).expect("mono8");
            (0..224).find(|&y| !crop[y * 224 + 100]).expect("an unmasked row")
        };
        // Squash: row 240 of 480 is map row 112. MVP's lower-centre 448² starts at frame row 32:
        // row 240 is map row (240 - 32) · 224 / 448 = 104. MCR's crop: (240 · 256 / 480) - 16 ≈ 112.
        assert_eq!(first_unmasked_row(crate::weights::Recipe::Squash), 112);
        assert_eq!(first_unmasked_row(crate::weights::Recipe::LowerCentreSquare), 104);
        assert_eq!(first_unmasked_row(crate::weights::Recipe::ShortSide256Crop), 112);
    }
}
