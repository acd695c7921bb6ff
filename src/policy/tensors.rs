//! Moving named f32 tensors between mcr's [`TensorMap`] and libtorch var stores, with the
//! name and shape checks that turn a wrong file into a clear error instead of a libtorch abort;
//! and the reference batch and cosine figure every encoder's precision checks share.

use std::path::Path;

use tch::{nn::VarStore, Device, Kind, Tensor};

use super::PolicyError;
use crate::weights::{Tensor32, TensorMap};

/// Copy every variable of `vs` from `tensors`; a missing, extra or mis-shaped entry is an error
/// naming the file and the tensor.
pub fn load_into(vs: &VarStore, tensors: &TensorMap, path: &Path) -> Result<(), PolicyError> {
    // Sorted, so the first mismatch reported is the same on every run.
    let vars: std::collections::BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let mismatch = |why: String| PolicyError::Mismatch { path: path.to_owned(), why };
    let mut missing: Vec<&String> = vars.keys().filter(|k| !tensors.contains_key(*k)).collect();
    missing.sort();
    if !missing.is_empty() {
        return Err(mismatch(format!("missing tensors: {missing:?}")));
    }
    let unexpected: Vec<&String> = tensors.keys().filter(|k| !vars.contains_key(*k)).collect();
    if !unexpected.is_empty() {
        return Err(mismatch(format!("unexpected tensors: {unexpected:?}")));
    }
    tch::no_grad(|| {
        for (name, var) in &vars {
            let src = &tensors[name];
            let want: Vec<usize> = var.size().iter().map(|&d| d as usize).collect();
            if src.shape != want {
                return Err(mismatch(format!(
                    "tensor {name} has shape {:?}, expected {want:?}",
                    src.shape
                )));
            }
            let mut var = var.shallow_clone();
            let value = to_tensor(src)?.to_device(var.device());
            var.f_copy_(&value).map_err(PolicyError::torch)?;
        }
        Ok(())
    })
}

/// Every variable of `vs`, copied out to host memory.
pub fn save_from(vs: &VarStore) -> Result<TensorMap, PolicyError> {
    vs.variables().into_iter().map(|(name, t)| Ok((name, from_tensor(&t)?))).collect()
}

/// A checked file's tensors by name, in `precision` on `device`: for the networks that run on
/// their weights by name (ViTs, the learning-from-scratch net) rather than from a var store.
pub(super) fn on_device(
    file: &TensorMap,
    precision: super::Precision,
    device: Device,
) -> Result<std::collections::BTreeMap<String, Tensor>, PolicyError> {
    file.iter()
        .map(|(name, t)| {
            let t = to_tensor(t)?
                .f_to_device(device)
                .and_then(|t| t.f_to_kind(precision.kind()))
                .map_err(PolicyError::torch)?;
            Ok((name.clone(), t))
        })
        .collect()
}

/// Seeded random weights of `backbone` on the CPU, each tensor drawn by `init(name, shape)` in
/// the backbone's own order: for the networks that hold their weights by name.
pub(super) fn seeded(
    backbone: crate::weights::Backbone,
    seed: i64,
    init: impl Fn(&str, &[i64]) -> Tensor,
) -> Result<TensorMap, PolicyError> {
    tch::manual_seed(seed);
    backbone
        .expected_tensors()
        .into_iter()
        .map(|(name, shape)| {
            let dims: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
            let t = from_tensor(&init(&name, &dims))?;
            Ok((name, t))
        })
        .collect()
}

pub fn to_tensor(t: &Tensor32) -> Result<Tensor, PolicyError> {
    let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
    Tensor::f_from_slice(&t.data).and_then(|x| x.f_reshape(&shape)).map_err(PolicyError::torch)
}

pub fn from_tensor(t: &Tensor) -> Result<Tensor32, PolicyError> {
    let shape = t.size().iter().map(|&d| d as usize).collect();
    let flat = t
        .f_to_kind(Kind::Float)
        .and_then(|x| x.f_to_device(tch::Device::Cpu))
        .and_then(|x| x.f_flatten(0, -1))
        .map_err(PolicyError::torch)?;
    let data = Vec::<f32>::try_from(&flat).map_err(PolicyError::torch)?;
    Ok(Tensor32 { shape, data })
}

/// Four preprocessed "scenes" `[4, 3, side, side]`, the same on every machine: smooth colour
/// gradients at a few scales with hard-edged blocks on them, in the ImageNet-normalised range.
/// Enough structure to reach every layer, unlike constant or noise images.
pub fn reference_batch(side: usize) -> Tensor {
    let n = side as i64;
    let ramp = Tensor::linspace(0.0, 1.0, n, (Kind::Float, tch::Device::Cpu));
    let (y, x) = (ramp.view([n, 1]).expand([n, n], false), ramp.view([1, n]).expand([n, n], false));
    let scenes: Vec<Tensor> = (1..=4)
        .map(|k| {
            let k = f64::from(k);
            let blocks = ((&x * (3.0 * k)).floor() + (&y * (2.0 * k)).floor()).remainder(2.0);
            let channels =
                [(&x * (6.0 * k)).sin(), (&y * (4.0 * k) + &x * 2.0).cos(), &blocks * 1.5 - 0.75];
            Tensor::stack(&channels, 0) * 1.8
        })
        .collect();
    Tensor::stack(&scenes, 0)
}

/// The mean and the smallest cosine similarity between the rows of `a` and `b`.
pub fn cosines(a: &Tensor, b: &Tensor) -> Result<(f64, f64), PolicyError> {
    let c =
        Tensor::cosine_similarity(&a.to_device(Device::Cpu), &b.to_device(Device::Cpu), 1, 1e-12);
    let mean =
        c.f_mean(Kind::Double).and_then(|m| m.f_double_value(&[])).map_err(PolicyError::torch)?;
    let min = c.f_min().and_then(|m| m.f_double_value(&[])).map_err(PolicyError::torch)?;
    Ok((mean, min))
}
