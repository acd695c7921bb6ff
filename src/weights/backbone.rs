//! The encoder layouts mcr can run frozen: torchvision's ResNets, timm's Vision Transformers and
//! the small convolutional net learning-from-scratch baselines train, as those libraries name and
//! shape their tensors.
//!
//! This is the single description of "what a valid encoder file holds": the converter checks
//! checkpoints against it and the encoder checks files against it before libtorch sees them.
//! It knows nothing of libtorch.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

/// A frozen encoder's architecture: a torchvision ResNet with `fc = Identity`, a timm ViT read
/// out at its class token, or the learning-from-scratch convolutional net.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Backbone {
    /// The paper's ablation backbone (512-d).
    Resnet18,
    /// The paper's ablation backbone (512-d).
    Resnet34,
    /// The MCR release (2048-d).
    Resnet50,
    /// MVP, VC-1 and HRP.
    Vit(Vit),
    /// The paper's LfS column: DrQ-v2's image encoder (facebookresearch/drqv2, `drqv2.py`) with
    /// its actor's trunk, the form learning-from-scratch baselines (Hansen et al. 2022) train end
    /// to end: four 3 × 3 convolutions of 32 channels, strides 2, 1, 1, 1, each followed by ReLU,
    /// on an 84² input, flattened, then Linear → LayerNorm → tanh to [`CONV4_FEATURES`].
    /// A few milliseconds a frame on one core.
    Conv4,
}

/// The learning-from-scratch net's input side (DrQ's 84²).
pub const CONV4_INPUT: usize = 84;
/// Its convolutions' channels.
pub const CONV4_CHANNELS: usize = 32;
/// Its feature length (DrQ-v2's `feature_dim`).
pub const CONV4_FEATURES: usize = 50;

/// Side of the last convolution's map: one stride-2 and three unpadded 3 × 3 convolutions.
pub fn conv4_map_side() -> usize {
    (CONV4_INPUT - 3) / 2 + 1 - 3 * 2
}

/// A timm `VisionTransformer` as MAE-family releases (MVP, VC-1, HRP) build it: 16-pixel
/// patches, a class token, pre-norm blocks with a qkv bias, LayerNorm ε 1e-6, exact GELU, MLP
/// ratio 4, no classifier; the feature is the class token after the final norm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Vit {
    pub size: VitSize,
    /// Attention heads: not visible in any tensor's shape (MVP's ViT-S has 12, timm's 6).
    pub heads: usize,
    /// Side of the square input in pixels, from the position embedding's grid.
    pub image: usize,
}

/// The three widths the paper's encoders come in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VitSize {
    Small,
    Base,
    Large,
}

/// Side of a ViT patch in pixels.
pub const VIT_PATCH: usize = 16;

impl VitSize {
    const ALL: [VitSize; 3] = [VitSize::Small, VitSize::Base, VitSize::Large];

    pub fn width(self) -> usize {
        match self {
            VitSize::Small => 384,
            VitSize::Base => 768,
            VitSize::Large => 1024,
        }
    }

    pub fn depth(self) -> usize {
        match self {
            VitSize::Small | VitSize::Base => 12,
            VitSize::Large => 24,
        }
    }

    /// timm's head count for the width (`vit_small_patch16_224` has 6).
    pub fn timm_heads(self) -> usize {
        match self {
            VitSize::Small => 6,
            VitSize::Base => 12,
            VitSize::Large => 16,
        }
    }

    fn letter(self) -> char {
        match self {
            VitSize::Small => 's',
            VitSize::Base => 'b',
            VitSize::Large => 'l',
        }
    }
}

impl Vit {
    /// Patches along each side of the input.
    pub fn grid(self) -> usize {
        self.image / VIT_PATCH
    }

    fn expected_tensors(self) -> BTreeMap<String, Vec<usize>> {
        let d = self.size.width();
        let mut out = BTreeMap::from([
            ("cls_token".to_owned(), vec![1, 1, d]),
            ("pos_embed".to_owned(), vec![1, 1 + self.grid() * self.grid(), d]),
            ("patch_embed.proj.weight".to_owned(), vec![d, 3, VIT_PATCH, VIT_PATCH]),
            ("patch_embed.proj.bias".to_owned(), vec![d]),
            ("norm.weight".to_owned(), vec![d]),
            ("norm.bias".to_owned(), vec![d]),
        ]);
        for i in 0..self.size.depth() {
            let p = format!("blocks.{i}");
            for (name, shape) in [
                ("norm1.weight", vec![d]),
                ("norm1.bias", vec![d]),
                ("attn.qkv.weight", vec![3 * d, d]),
                ("attn.qkv.bias", vec![3 * d]),
                ("attn.proj.weight", vec![d, d]),
                ("attn.proj.bias", vec![d]),
                ("norm2.weight", vec![d]),
                ("norm2.bias", vec![d]),
                ("mlp.fc1.weight", vec![4 * d, d]),
                ("mlp.fc1.bias", vec![4 * d]),
                ("mlp.fc2.weight", vec![d, 4 * d]),
                ("mlp.fc2.bias", vec![d]),
            ] {
                out.insert(format!("{p}.{name}"), shape);
            }
        }
        out
    }

    /// The ViT a set of timm tensors describes, with timm's head count (see [`Vit::heads`]).
    fn detect(found: &BTreeMap<&str, &[usize]>) -> Result<Vit, String> {
        let shape = |n: &str| found.get(n).copied();
        let width = match shape("cls_token") {
            Some([1, 1, d]) => *d,
            other => return Err(format!("cls_token has shape {other:?}, expected [1, 1, width]")),
        };
        let depth = (0..)
            .take_while(|i| found.contains_key(format!("blocks.{i}.norm1.weight").as_str()))
            .count();
        let size = VitSize::ALL
            .into_iter()
            .find(|s| s.width() == width && s.depth() == depth)
            .ok_or_else(|| format!("a ViT of width {width} and depth {depth}, which is none of ViT-S (384, 12), ViT-B (768, 12) or ViT-L (1024, 24)"))?;
        let tokens = match shape("pos_embed") {
            Some([1, n, d]) if *d == width => *n,
            other => {
                return Err(format!(
                    "pos_embed has shape {other:?}, expected [1, 1 + grid², {width}]"
                ))
            }
        };
        let grid = (1..=64).find(|g| 1 + g * g == tokens).ok_or_else(|| {
            format!("pos_embed holds {tokens} positions: not a class token and a square grid of patches")
        })?;
        Ok(Vit { size, heads: size.timm_heads(), image: grid * VIT_PATCH })
    }
}

impl Backbone {
    /// The ResNets, which `mcr pretrain` and generated weights can build.
    pub const RESNETS: [Backbone; 3] = [Backbone::Resnet18, Backbone::Resnet34, Backbone::Resnet50];

    /// Length of the feature vector.
    pub fn feature_dim(self) -> usize {
        match self {
            Backbone::Resnet18 | Backbone::Resnet34 => 512,
            Backbone::Resnet50 => 2048,
            Backbone::Vit(v) => v.size.width(),
            Backbone::Conv4 => CONV4_FEATURES,
        }
    }

    /// Side of the square image the encoder takes.
    pub fn input_size(self) -> usize {
        match self {
            Backbone::Vit(v) => v.image,
            Backbone::Conv4 => CONV4_INPUT,
            _ => 224,
        }
    }

    /// Whether it is one of [`Backbone::RESNETS`].
    pub fn is_resnet(self) -> bool {
        Backbone::RESNETS.contains(&self)
    }

    /// Blocks in a ResNet's layer1..layer4 (the others have none).
    pub fn blocks(self) -> [usize; 4] {
        match self {
            Backbone::Resnet18 => [2, 2, 2, 2],
            Backbone::Resnet34 | Backbone::Resnet50 => [3, 4, 6, 3],
            Backbone::Vit(_) | Backbone::Conv4 => [0; 4],
        }
    }

    fn is_bottleneck(self) -> bool {
        self == Backbone::Resnet50
    }

    /// Every parameter and buffer the encoder needs, by torchvision or timm name, with its
    /// shape. `num_batches_tracked`, classifiers (`fc.*`, `head.*`) and MAE decoders are not part
    /// of it: eval-mode BatchNorm never reads the first, and the encoder has no classifier.
    pub fn expected_tensors(self) -> BTreeMap<String, Vec<usize>> {
        match self {
            Backbone::Vit(v) => return v.expected_tensors(),
            Backbone::Conv4 => return conv4_tensors(),
            _ => {}
        }
        let mut convs: Vec<(String, usize, usize, usize)> = vec![("conv1".into(), 64, 3, 7)];
        let mut norms: Vec<(String, usize)> = vec![("bn1".into(), 64)];
        let expansion = if self.is_bottleneck() { 4 } else { 1 };
        let mut c_in = 64;
        for (layer, (&count, width)) in self.blocks().iter().zip([64, 128, 256, 512]).enumerate() {
            for block in 0..count {
                let p = format!("layer{}.{block}", layer + 1);
                let c_out = width * expansion;
                if self.is_bottleneck() {
                    convs.push((format!("{p}.conv1"), width, c_in, 1));
                    convs.push((format!("{p}.conv2"), width, width, 3));
                    convs.push((format!("{p}.conv3"), c_out, width, 1));
                    norms.extend([(format!("{p}.bn1"), width), (format!("{p}.bn2"), width)]);
                    norms.push((format!("{p}.bn3"), c_out));
                } else {
                    convs.push((format!("{p}.conv1"), width, c_in, 3));
                    convs.push((format!("{p}.conv2"), width, width, 3));
                    norms.extend([(format!("{p}.bn1"), width), (format!("{p}.bn2"), width)]);
                }
                // torchvision adds a projection where the stride or the width changes.
                let stride = if layer > 0 && block == 0 { 2 } else { 1 };
                if block == 0 && (stride != 1 || c_in != c_out) {
                    convs.push((format!("{p}.downsample.0"), c_out, c_in, 1));
                    norms.push((format!("{p}.downsample.1"), c_out));
                }
                c_in = c_out;
            }
        }
        let mut out = BTreeMap::new();
        for (name, c_out, c_in, k) in convs {
            out.insert(format!("{name}.weight"), vec![c_out, c_in, k, k]);
        }
        for (name, c) in norms {
            for suffix in ["weight", "bias", "running_mean", "running_var"] {
                out.insert(format!("{name}.{suffix}"), vec![c]);
            }
        }
        out
    }

    /// Which backbone a set of tensors describes: a ResNet from its block structure, a ViT from
    /// its class token, blocks and position embedding (with timm's head count). The names and
    /// shapes are checked afterwards against [`Backbone::expected_tensors`].
    pub fn detect(found: &BTreeMap<&str, &[usize]>) -> Result<Backbone, String> {
        let has = |n: &str| found.contains_key(n);
        if has("cls_token") || has("blocks.0.attn.qkv.weight") {
            return Vit::detect(found).map(Backbone::Vit);
        }
        if has("convnet.0.weight") {
            return Ok(Backbone::Conv4);
        }
        if has("layer1.0.conv3.weight") {
            return Ok(Backbone::Resnet50);
        }
        if !has("layer1.0.conv1.weight") {
            return Err("neither torchvision ResNet names (conv1.weight, layer1.0.conv1.weight), timm ViT names (cls_token, blocks.0.attn.qkv.weight) nor the learning-from-scratch net's (convnet.0.weight)".into());
        }
        // ResNet-18 has two blocks in layer1, ResNet-34 three.
        Ok(if has("layer1.2.conv1.weight") { Backbone::Resnet34 } else { Backbone::Resnet18 })
    }
}

impl fmt::Display for Backbone {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Backbone::Resnet18 => f.write_str("resnet18"),
            Backbone::Resnet34 => f.write_str("resnet34"),
            Backbone::Resnet50 => f.write_str("resnet50"),
            Backbone::Conv4 => f.write_str("conv4"),
            Backbone::Vit(v) => {
                write!(f, "vit-{}{VIT_PATCH}", v.size.letter())?;
                if v.image != 224 {
                    write!(f, "-{}", v.image)?;
                }
                if v.heads != v.size.timm_heads() {
                    write!(f, "-h{}", v.heads)?;
                }
                Ok(())
            }
        }
    }
}

impl FromStr for Backbone {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let unknown = || {
            format!("unknown backbone {s:?}; expected resnet18, resnet34, resnet50, conv4 (learning from scratch) or vit-s16, vit-b16, vit-l16 (with -256 for a 256-pixel input, -hN for N heads where the width's usual count does not hold: vit-s16-h12)")
        };
        if let Some(b) =
            Backbone::RESNETS.into_iter().chain([Backbone::Conv4]).find(|b| b.to_string() == s)
        {
            return Ok(b);
        }
        let mut parts = s.strip_prefix("vit-").ok_or_else(unknown)?.split('-');
        let size = match parts.next() {
            Some("s16") => VitSize::Small,
            Some("b16") => VitSize::Base,
            Some("l16") => VitSize::Large,
            _ => return Err(unknown()),
        };
        let mut vit = Vit { size, heads: size.timm_heads(), image: 224 };
        for part in parts {
            match part.strip_prefix('h') {
                Some(h) => vit.heads = h.parse().map_err(|_| unknown())?,
                None => vit.image = part.parse().map_err(|_| unknown())?,
            }
        }
        let width = size.width();
        if vit.heads == 0
            || !width.is_multiple_of(vit.heads)
            || !vit.image.is_multiple_of(VIT_PATCH)
            || vit.image == 0
        {
            return Err(format!("{s}: {} heads must divide the width {width}, and the image side must be a multiple of {VIT_PATCH}", vit.heads));
        }
        Ok(Backbone::Vit(vit))
    }
}

/// DrQ-v2's names: `convnet` is an `nn.Sequential` of convolutions and ReLUs (so the
/// convolutions are 0, 2, 4 and 6), `trunk` one of Linear, LayerNorm and Tanh.
fn conv4_tensors() -> BTreeMap<String, Vec<usize>> {
    let c = CONV4_CHANNELS;
    let side = conv4_map_side();
    let mut out = BTreeMap::new();
    for (i, c_in) in [3, c, c, c].into_iter().enumerate() {
        out.insert(format!("convnet.{}.weight", 2 * i), vec![c, c_in, 3, 3]);
        out.insert(format!("convnet.{}.bias", 2 * i), vec![c]);
    }
    out.insert("trunk.0.weight".into(), vec![CONV4_FEATURES, c * side * side]);
    for name in ["trunk.0.bias", "trunk.1.weight", "trunk.1.bias"] {
        out.insert(name.into(), vec![CONV4_FEATURES]);
    }
    out
}

impl TryFrom<String> for Backbone {
    type Error = String;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<Backbone> for String {
    fn from(b: Backbone) -> String {
        b.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parameter_count(b: Backbone) -> usize {
        b.expected_tensors()
            .iter()
            .filter(|(k, _)| !k.ends_with("running_mean") && !k.ends_with("running_var"))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    #[test]
    fn parameter_counts_match_torchvision_and_timm_without_classifiers() {
        // torchvision's and timm's published totals minus the 1000-way classifier.
        assert_eq!(parameter_count(Backbone::Resnet18), 11_689_512 - (512 * 1000 + 1000));
        assert_eq!(parameter_count(Backbone::Resnet34), 21_797_672 - (512 * 1000 + 1000));
        assert_eq!(parameter_count(Backbone::Resnet50), 25_557_032 - (2048 * 1000 + 1000));
        let vit = |s: &str| parameter_count(s.parse().expect("a ViT"));
        assert_eq!(vit("vit-s16"), 22_050_664 - (384 * 1000 + 1000));
        assert_eq!(vit("vit-b16"), 86_567_656 - (768 * 1000 + 1000));
        assert_eq!(vit("vit-l16"), 304_326_632 - (1024 * 1000 + 1000));
        // DrQ-v2's encoder (32·3·9 + 32 + 3·(32·32·9 + 32)) and trunk (39200·50 + 50 + 2·50).
        assert_eq!(conv4_map_side(), 35);
        assert_eq!(parameter_count(Backbone::Conv4), 28_640 + 1_960_150);
    }

    fn detected(b: Backbone) -> Result<Backbone, String> {
        let spec = b.expected_tensors();
        Backbone::detect(&spec.iter().map(|(k, s)| (k.as_str(), s.as_slice())).collect())
    }

    #[test]
    fn detect_tells_every_layout_apart() {
        for b in Backbone::RESNETS.into_iter().chain([Backbone::Conv4]) {
            assert_eq!(detected(b), Ok(b));
        }
        for name in ["vit-s16", "vit-b16", "vit-l16", "vit-l16-256"] {
            let b: Backbone = name.parse().expect("a ViT");
            assert_eq!(detected(b), Ok(b));
            assert_eq!(b.to_string(), name);
        }
        // Heads leave no trace in the shapes: detection gives timm's count.
        let mvp_small: Backbone = "vit-s16-h12".parse().expect("a ViT");
        assert_eq!(detected(mvp_small), "vit-s16".parse());
        assert_eq!(mvp_small.input_size(), 224);
        assert_eq!("vit-l16-256".parse::<Backbone>().map(Backbone::input_size), Ok(256));
        let e = Backbone::detect(&BTreeMap::from([("encoder.weight", [4usize].as_slice())]));
        assert!(e.expect_err("unknown").contains("cls_token"));
    }

    #[test]
    fn names_round_trip_and_bad_ones_say_what_is_accepted() {
        for name in ["resnet18", "resnet50", "conv4", "vit-b16", "vit-s16-h12", "vit-l16-256"] {
            let b: Backbone = name.parse().expect(name);
            assert_eq!(b.to_string(), name);
            assert_eq!(serde_json::to_string(&b).expect("json"), format!("\"{name}\""));
        }
        for bad in ["vit-x16", "vit-b16-h5", "vit-b16-250", "resnet101"] {
            let e = bad.parse::<Backbone>().expect_err(bad);
            assert!(e.contains(bad) && (e.contains("vit-b16") || e.contains("divide")), "{e}");
        }
    }
}
