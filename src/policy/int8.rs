//! The int8 encoder: the frozen fp32 encoder after post-training quantisation, as frozen
//! TorchScript that libtorch's x86 int8 kernels run. A ResNet is quantised statically (BatchNorm
//! folded, per-channel int8 weights, activation ranges calibrated on frames preprocessed as at
//! run time); a ViT dynamically, PyTorch's standard for transformers (its Linear layers' weights
//! int8, each activation's range taken as it comes; attention's softmax and the LayerNorms stay
//! fp32). This file owns making it
//! (PyTorch's quantisation tooling, in `scripts/quantize_encoder.py`, built into the binary),
//! loading and running it; whether it may run is `policy::parity`'s to say. It imports nothing
//! of the fp32 encoders.
//!
//! Loading a TorchScript file runs the code in it, so mcr loads only the file a bundle pins by
//! sha256 (or one it has just written).

use std::path::{Path, PathBuf};
use std::process::Command;

use tch::{CModule, Device, Kind, Tensor};

use super::{tensors, PolicyError};
use crate::weights::Backbone;

const SCRIPT: &str = include_str!("../../scripts/quantize_encoder.py");

/// A loaded int8 TorchScript encoder.
pub(crate) struct Int8Net {
    module: CModule,
    pub(crate) backbone: Backbone,
}

fn first_line(e: &tch::TchError) -> String {
    // libtorch's messages carry a C++ backtrace after the first line.
    e.to_string().lines().next().unwrap_or_default().to_owned()
}

impl Int8Net {
    /// Load `path` and check that it maps a frame to `backbone`'s features.
    pub(crate) fn load(path: &Path, backbone: Backbone) -> Result<Int8Net, PolicyError> {
        let bad = |why: String| PolicyError::Int8 { path: path.to_owned(), why };
        let mut module = CModule::load_on_device(path, Device::Cpu).map_err(|e| {
            bad(format!(
                "not a TorchScript module libtorch can load ({}); remake it with mcr quantize",
                first_line(&e)
            ))
        })?;
        module.set_eval();
        let net = Int8Net { module, backbone };
        let probe = net
            .forward(&tensors::reference_batch(backbone.input_size()).narrow(0, 0, 1))
            .map_err(|e| bad(format!("does not run on a frame: {e}")))?;
        let finite = probe.isfinite().all().int64_value(&[]) == 1;
        if !finite {
            return Err(bad("gives non-finite features on a reference frame".into()));
        }
        Ok(net)
    }

    /// Features of preprocessed images `[N, 3, side, side]` (checked by [`Encoder::encode`]) →
    /// `[N, feature_dim]` f32 on the CPU.
    pub(crate) fn forward(&self, images: &Tensor) -> Result<Tensor, PolicyError> {
        let n = images.size()[0];
        let x = images
            .f_to_device(Device::Cpu)
            .and_then(|x| x.f_to_kind(Kind::Float))
            .map_err(PolicyError::torch)?;
        let y = tch::no_grad(|| self.module.forward_ts(&[x]))
            .map_err(|e| PolicyError::Torch(first_line(&e)))?;
        let want = [n, self.backbone.feature_dim() as i64];
        if y.size() != want {
            return Err(PolicyError::Input(format!(
                "the int8 module gives features of shape {:?}, expected {want:?}",
                y.size()
            )));
        }
        Ok(y.to_kind(Kind::Float))
    }
}

/// What one quantisation run reported.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct QuantizeRun {
    pub torch: String,
    pub engine: String,
    pub frames: usize,
    /// Blocks kept in fp32 (see `Int8Ref::fp32_blocks`).
    pub fp32_blocks: usize,
    pub seconds: f64,
}

/// Quantise the fp32 encoder file `encoder` (a `backbone`) with activation ranges calibrated on
/// `calibration` (`[N, 3, side, side]`, preprocessed as at run time; a ViT's ranges are taken per
/// frame at run time, so its frames only trace the module), writing TorchScript to `out`;
/// `fp32_blocks` stay in fp32: a ResNet's last residual blocks, a ViT's first transformer blocks. `python` is an interpreter with
/// torch and torchvision (scripts/setup.sh's `.venv`).
pub fn quantize(
    encoder: &Path,
    backbone: Backbone,
    calibration: &Tensor,
    fp32_blocks: usize,
    python: &Path,
    out: &Path,
) -> Result<QuantizeRun, PolicyError> {
    let failed = |why: String| PolicyError::Int8 { path: out.to_owned(), why };
    if backbone == Backbone::Conv4 {
        return Err(failed(format!(
            "the {backbone} net takes a few milliseconds a frame in fp32; it has no int8 form"
        )));
    }
    let size = calibration.size();
    let side = backbone.input_size() as i64;
    if size.len() != 4 || size[1..] != [3, side, side] || size[0] == 0 {
        return Err(PolicyError::Input(format!(
            "calibration frames have shape {size:?}, expected [N > 0, 3, {side}, {side}]"
        )));
    }
    let frames = Vec::<f32>::try_from(calibration.to_kind(Kind::Float).contiguous().view([-1]))
        .map_err(PolicyError::torch)?;
    let part = PathBuf::from(format!("{}.part", out.display()));
    let npy = PathBuf::from(format!("{}.calibration.npy", out.display()));
    // A file, not `python -c`: TorchScript compiles the script's own module from its source.
    let script = PathBuf::from(format!("{}.quantize_encoder.py", out.display()));
    let shape: Vec<usize> = size.iter().map(|&d| d as usize).collect();
    crate::npy::write_f32(&npy, &shape, &frames)
        .map_err(|e| PolicyError::Int8 { path: npy.clone(), why: e.to_string() })?;
    std::fs::write(&script, SCRIPT)
        .map_err(|e| PolicyError::Int8 { path: script.clone(), why: e.to_string() })?;
    let output = Command::new(python)
        .arg(&script)
        .arg(encoder)
        .arg(backbone.to_string())
        .arg(&npy)
        .arg(&part)
        .arg(fp32_blocks.to_string())
        .output();
    let _ = (std::fs::remove_file(&npy), std::fs::remove_file(&script));
    let output = output.map_err(|e| {
        failed(format!(
            "cannot run {} ({e}); pass --python an interpreter with torch and torchvision (scripts/setup.sh makes .venv/bin/python)",
            python.display()
        ))
    })?;
    if !output.status.success() {
        let _ = std::fs::remove_file(&part);
        let stderr = String::from_utf8_lossy(&output.stderr);
        let tail: Vec<&str> =
            stderr.lines().rev().take(6).collect::<Vec<_>>().into_iter().rev().collect();
        return Err(failed(format!(
            "PyTorch's quantisation failed ({}): {}",
            output.status,
            tail.join("\n")
        )));
    }
    let stdout = String::from_utf8_lossy(&output.stdout);
    let report: QuantizeRun =
        stdout.lines().rev().find_map(|l| serde_json::from_str(l).ok()).ok_or_else(|| {
            failed(format!("the quantisation script printed no report: {stdout}"))
        })?;
    std::fs::rename(&part, out).map_err(|e| failed(e.to_string()))?;
    Ok(report)
}
