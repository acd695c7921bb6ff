//! Whose release an encoder file came from, and so how its authors turn a camera frame into the
//! encoder's input: the one fact about an encoder that no tensor shape tells.

use std::fmt;
use std::str::FromStr;

use super::Backbone;

/// The released encoder an encoder file was converted from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// MCR (ResNet-50, torchvision names) and mcr's own pre-trained encoders.
    Mcr,
    /// R3M's `model.pt` (`module.convnet.*`), and R3M-DROID.
    R3m,
    /// Any other torchvision ResNet state_dict (ImageNet weights, say).
    Torchvision,
    /// VC-1 (facebookresearch/eai-vc): `vc1_vitb.pth`, `vc1_vitl.pth`.
    Vc1,
    /// MVP (ir413/mvp): `mae_pretrain_{egosoup,hoi}_vit_*.pth`.
    Mvp,
    /// HRP (SudeepDasari/data4robotics): `IN_hrp.pth` and its siblings.
    Hrp,
    /// Learning from scratch: the small net (`Backbone::Conv4`) trained with the policy here.
    Lfs,
}

/// How a family's authors preprocess a frame before their encoder, each ending in ImageNet's
/// mean and std (the side is the backbone's input size).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Recipe {
    /// torchvision `Resize(256)` (bilinear, antialiased) → `CenterCrop(224)`: R3M, MCR.
    ShortSide256Crop,
    /// `Resize(256, BICUBIC)` → `CenterCrop(224)` on a PIL image: VC-1's `vit_transforms`.
    ShortSide256BicubicCrop,
    /// The lower-centre square of 448/480 of the frame's height (448² of 480 × 640) → the side
    /// (bilinear): MVP's real-robot behaviour cloning.
    LowerCentreSquare,
    /// `Resize((side, side))`, bilinear without antialiasing, aspect not kept: HRP.
    Squash,
    /// [`Recipe::ShortSide256Crop`], then that 224² resized to the side (PIL's bilinear):
    /// learning from scratch sees what MCR sees, at its net's 84².
    ShortSide256CropResized,
}

impl Family {
    const ALL: [Family; 7] = [
        Family::Mcr,
        Family::R3m,
        Family::Torchvision,
        Family::Vc1,
        Family::Mvp,
        Family::Hrp,
        Family::Lfs,
    ];

    /// Whether the family releases Vision Transformers (else ResNets).
    pub fn is_vit(self) -> bool {
        matches!(self, Family::Vc1 | Family::Mvp | Family::Hrp)
    }

    pub fn recipe(self) -> Recipe {
        match self {
            Family::Mcr | Family::R3m | Family::Torchvision => Recipe::ShortSide256Crop,
            Family::Vc1 => Recipe::ShortSide256BicubicCrop,
            Family::Mvp => Recipe::LowerCentreSquare,
            Family::Hrp => Recipe::Squash,
            Family::Lfs => Recipe::ShortSide256CropResized,
        }
    }

    /// The heads a family's ViT of this width has where the shapes cannot tell: MVP builds its
    /// ViT-S with 12 (`mvp/backbones/vit.py::vit_s16`), everyone else as timm does.
    pub fn vit_heads(self, size: super::VitSize) -> usize {
        match (self, size) {
            (Family::Mvp, super::VitSize::Small) => 12,
            _ => size.timm_heads(),
        }
    }

    /// Whether `backbone` is what this family releases.
    pub fn fits(self, backbone: Backbone) -> bool {
        match backbone {
            Backbone::Vit(_) => self.is_vit(),
            Backbone::Conv4 => self == Family::Lfs,
            _ => !self.is_vit() && self != Family::Lfs,
        }
    }

    /// What the family's files hold, for refusals.
    pub fn holds(self) -> &'static str {
        match self {
            Family::Lfs => "the learning-from-scratch net (conv4)",
            f if f.is_vit() => "Vision Transformers",
            _ => "ResNets",
        }
    }
}

impl fmt::Display for Family {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Family::Mcr => "mcr",
            Family::R3m => "r3m",
            Family::Torchvision => "torchvision",
            Family::Vc1 => "vc1",
            Family::Mvp => "mvp",
            Family::Hrp => "hrp",
            Family::Lfs => "lfs",
        })
    }
}

impl FromStr for Family {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Family::ALL.into_iter().find(|f| f.to_string() == s).ok_or_else(|| {
            format!("unknown encoder family {s:?}; expected mcr, r3m, torchvision, vc1, mvp, hrp or lfs")
        })
    }
}

impl fmt::Display for Recipe {
    /// The recipe's identity, carried with features computed on another host: a head may use
    /// features only if they were preprocessed as its training frames were. Change it with any
    /// change to what `policy::preprocess` computes for the recipe.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Recipe::ShortSide256Crop => "short256-crop224-imagenet/1",
            Recipe::ShortSide256BicubicCrop => "short256-bicubic-crop224-imagenet/1",
            Recipe::LowerCentreSquare => "lower-centre-square-bilinear-imagenet/1",
            Recipe::Squash => "squash-bilinear-imagenet/1",
            Recipe::ShortSide256CropResized => "short256-crop224-resized-imagenet/1",
        })
    }
}
