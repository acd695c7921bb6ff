//! Learning from scratch, the paper's LfS column: DrQ-v2's four-convolution net
//! (`Backbone::Conv4`) trained end to end with the BatchNorm-MLP head on the demos' 84² squares,
//! under DrQ's random-shift augmentation, and written as a learning-from-scratch encoder file
//! that `mcr run`, `eval` and `serve` load like any other.

use std::collections::BTreeMap;
use std::path::Path;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::policy::conv4::{generated, maps_by_name, trunk_by_name};
use crate::policy::preprocess::normalise_rgb8;
use crate::policy::tensors::{from_tensor, load_into};
use crate::policy::PolicyError;
use crate::weights::{self, Backbone, Family, TensorMap};

/// DrQ and DrQ-v2 pad 84² frames by 4 pixels (replicating the border) and crop 84² back at a
/// random offset: shifts of up to ±4 pixels, a different one per sample.
const SHIFT_PAD: i64 = 4;

/// The net being trained: its variables by DrQ-v2 name, on the CPU in fp32.
pub(crate) struct ScratchEncoder {
    vs: VarStore,
    vars: BTreeMap<String, Tensor>,
}

impl ScratchEncoder {
    /// Initialised as `mcr::policy::encoder::write_generated(Conv4, seed, …)` would write it:
    /// He-normal convolutions and projection, zero biases, the LayerNorm at identity. (DrQ-v2
    /// initialises orthogonally; He's scale keeps the ReLU stack's activations at the same size.)
    pub(crate) fn new(seed: i64) -> Result<ScratchEncoder, PolicyError> {
        ScratchEncoder::from_tensors(&generated(seed)?, Path::new("<initialisation>"))
    }

    /// A checkpoint written by [`ScratchEncoder::save`].
    pub(crate) fn load(path: &Path) -> Result<ScratchEncoder, PolicyError> {
        let file = weights::read_encoder_file(path)?;
        if file.backbone != Backbone::Conv4 {
            return Err(PolicyError::Mismatch {
                path: path.to_owned(),
                why: format!(
                    "a {} checkpoint, not the {} being trained",
                    file.backbone,
                    Backbone::Conv4
                ),
            });
        }
        ScratchEncoder::from_tensors(&file.tensors, path)
    }

    /// The net holding `tensors` (checked against its layout; `path` names them in errors).
    pub(crate) fn from_tensors(
        tensors: &TensorMap,
        path: &Path,
    ) -> Result<ScratchEncoder, PolicyError> {
        let vs = VarStore::new(Device::Cpu);
        for (name, shape) in Backbone::Conv4.expected_tensors() {
            // tch joins path segments with '.', so "convnet.0.weight" is convnet / 0 / weight.
            let mut parts: Vec<&str> = name.split('.').collect();
            let leaf = parts.pop().unwrap_or_default();
            let path = parts.iter().fold(vs.root(), |p, part| p / *part);
            let dims: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
            let _declared = path.zeros(leaf, &dims);
        }
        load_into(&vs, tensors, path)?;
        let vars = vs.variables().into_iter().collect();
        Ok(ScratchEncoder { vs, vars })
    }

    pub(super) fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// Features `[N, 50]` of rgb8 squares `[N, 3, 84, 84]`, each randomly shifted in training.
    pub(super) fn features(&self, squares: &Tensor, train: bool) -> Tensor {
        let x = normalise_rgb8(squares);
        let x = if train { random_shift(&x, SHIFT_PAD) } else { x };
        self.trunk(self.maps(x))
    }

    /// The last convolution's maps of normalised images (as [`crate::policy::Preprocessor`]
    /// makes them).
    pub(crate) fn maps(&self, images: Tensor) -> Tensor {
        maps_by_name(|name| self.var(name), images)
    }

    /// Features of [`ScratchEncoder::maps`]'s maps.
    pub(crate) fn trunk(&self, maps: Tensor) -> Tensor {
        trunk_by_name(|name| self.var(name), maps)
    }

    fn var(&self, name: &str) -> &Tensor {
        self.vars
            .get(name)
            .unwrap_or_else(|| panic!("{} has no variable {name}: declared above", Backbone::Conv4))
    }

    /// The net as an encoder file (family lfs, its preprocessing recorded), written beside and
    /// renamed; `source` says what trained it.
    pub(super) fn save(&self, path: &Path, source: &str) -> Result<(), PolicyError> {
        let tensors: TensorMap = self
            .vars
            .iter()
            .map(|(name, t)| Ok((name.clone(), from_tensor(t)?)))
            .collect::<Result<_, PolicyError>>()?;
        let mut meta = weights::encoder_metadata(Backbone::Conv4, Family::Lfs);
        meta.extend([
            ("mcr.source".to_owned(), source.to_owned()),
            ("mcr.version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
        ]);
        Ok(weights::write_safetensors(path, &tensors, meta)?)
    }
}

/// Each image of `x` `[N, C, H, W]` padded by `pad` (border replicated) and cropped back to
/// `H × W` at an offset drawn from libtorch's generator.
fn random_shift(x: &Tensor, pad: i64) -> Tensor {
    let size = x.size();
    let (n, h, w) = (size[0], size[2], size[3]);
    let padded = x.pad([pad, pad, pad, pad], "replicate", None);
    let offsets = Tensor::randint(2 * pad + 1, [n, 2], (Kind::Int64, Device::Cpu));
    let offsets = Vec::<i64>::try_from(offsets.view([-1])).unwrap_or_default();
    let crops: Vec<Tensor> = offsets
        .chunks_exact(2)
        .enumerate()
        .map(|(i, o)| padded.get(i as i64).narrow(1, o[0], h).narrow(2, o[1], w))
        .collect();
    Tensor::stack(&crops, 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shift_moves_the_image_by_at_most_the_pad_and_replicates_the_border() {
        tch::manual_seed(3);
        let x = Tensor::arange(2 * 36, (Kind::Float, Device::Cpu)).view([2, 1, 6, 6]);
        let shifted = random_shift(&x, 2);
        assert_eq!(shifted.size(), [2, 1, 6, 6]);
        for i in 0..2 {
            let (img, out) = (x.get(i).get(0), shifted.get(i).get(0));
            // Some offset in [-2, 2]² explains every pixel, clamping at the border.
            let explained = (-2..=2i64).any(|dy| {
                (-2..=2i64).any(|dx| {
                    (0..6).all(|r| {
                        (0..6).all(|c| {
                            let (sr, sc) = ((r + dy).clamp(0, 5), (c + dx).clamp(0, 5));
                            out.int64_value(&[r, c]) == img.int64_value(&[sr, sc])
                        })
                    })
                })
            });
            assert!(explained, "sample {i}: {out:?} is no shift of {img:?}");
        }
    }

    #[test]
    fn a_saved_net_loads_back_as_the_runtime_s_lfs_encoder_with_the_same_features() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("lfs.safetensors");
        let net = ScratchEncoder::new(5).expect("net");
        net.save(&path, "test").expect("save");
        let encoder =
            crate::policy::Encoder::load(&path, crate::policy::Compute::cpu()).expect("loads");
        assert_eq!(encoder.family(), Family::Lfs);
        tch::manual_seed(0);
        let squares = Tensor::randint(256, [3, 3, 84, 84], (Kind::Uint8, Device::Cpu));
        let ours = tch::no_grad(|| net.features(&squares, false));
        let runtime = encoder.encode(&normalise_rgb8(&squares)).expect("encodes");
        assert!(ours.allclose(&runtime, 1e-5, 1e-5, false), "{ours:?} against {runtime:?}");
        let again = ScratchEncoder::load(&path).expect("reloads");
        assert!(tch::no_grad(|| again.features(&squares, false)).equal(&ours));
    }
}
