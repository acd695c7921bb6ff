//! The ResNet layouts mcr can run as a frozen encoder, as torchvision names and shapes them.
//!
//! This is the single description of "what a valid encoder file holds": the converter checks
//! checkpoints against it and the encoder checks files against it before libtorch sees them.
//! It knows nothing of libtorch.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

/// A torchvision ResNet with `fc = Identity`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backbone {
    /// The paper's ablation backbone (512-d).
    Resnet18,
    /// The paper's ablation backbone (512-d).
    Resnet34,
    /// The MCR release (2048-d).
    Resnet50,
}

impl Backbone {
    pub const ALL: [Backbone; 3] = [Backbone::Resnet18, Backbone::Resnet34, Backbone::Resnet50];

    /// Length of the pooled feature vector.
    pub fn feature_dim(self) -> usize {
        match self {
            Backbone::Resnet18 | Backbone::Resnet34 => 512,
            Backbone::Resnet50 => 2048,
        }
    }

    /// Blocks in layer1..layer4.
    fn blocks(self) -> [usize; 4] {
        match self {
            Backbone::Resnet18 => [2, 2, 2, 2],
            Backbone::Resnet34 | Backbone::Resnet50 => [3, 4, 6, 3],
        }
    }

    fn is_bottleneck(self) -> bool {
        self == Backbone::Resnet50
    }

    /// Every parameter and buffer the encoder needs, by torchvision name, with its shape.
    /// `num_batches_tracked` and `fc.*` are not part of it: libtorch's eval-mode BatchNorm
    /// never reads the former, and the encoder has no classifier.
    pub fn expected_tensors(self) -> BTreeMap<String, Vec<usize>> {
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

    /// Which backbone a set of torchvision names describes, from the block structure alone
    /// (shapes are checked afterwards against [`Backbone::expected_tensors`]).
    pub fn detect<'a>(names: impl IntoIterator<Item = &'a str> + Clone) -> Option<Backbone> {
        let has = |n: &str| names.clone().into_iter().any(|k| k == n);
        if has("layer1.0.conv3.weight") {
            return Some(Backbone::Resnet50);
        }
        if !has("layer1.0.conv1.weight") {
            return None;
        }
        // ResNet-18 has two blocks in layer1, ResNet-34 three.
        Some(if has("layer1.2.conv1.weight") { Backbone::Resnet34 } else { Backbone::Resnet18 })
    }
}

impl fmt::Display for Backbone {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Backbone::Resnet18 => "resnet18",
            Backbone::Resnet34 => "resnet34",
            Backbone::Resnet50 => "resnet50",
        })
    }
}

impl FromStr for Backbone {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Backbone::ALL.into_iter().find(|b| b.to_string() == s).ok_or_else(|| {
            format!("unknown backbone {s:?}; expected resnet18, resnet34 or resnet50")
        })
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
    fn parameter_counts_match_torchvision_without_fc() {
        // torchvision's published totals minus the 1000-way fc layer.
        assert_eq!(parameter_count(Backbone::Resnet18), 11_689_512 - (512 * 1000 + 1000));
        assert_eq!(parameter_count(Backbone::Resnet34), 21_797_672 - (512 * 1000 + 1000));
        assert_eq!(parameter_count(Backbone::Resnet50), 25_557_032 - (2048 * 1000 + 1000));
    }

    #[test]
    fn detect_tells_the_three_apart() {
        for b in Backbone::ALL {
            let spec = b.expected_tensors();
            assert_eq!(Backbone::detect(spec.keys().map(String::as_str)), Some(b));
        }
        assert_eq!(Backbone::detect(["encoder.weight"]), None);
    }
}
