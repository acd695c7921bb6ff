//! `mcr quantize`: a bundle's fp32 encoder → its int8 encoder, calibrated on frames of the
//! user's own recordings (preprocessed exactly as at run time) and kept in the bundle only if it
//! passes the parity guard on held-out frames of other episodes. Also the int8 encoder of a bare
//! encoder file for benchmarks, calibrated on fixed synthetic frames.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use tch::Tensor;

use crate::policy::bundle::Int8Ref;
use crate::policy::int8::{self, QuantizeRun};
use crate::policy::parity::{self, Parity};
use crate::policy::{encoder, Compute, Encoder, EncoderSource, Policy, PolicyError, Preprocessor};
use crate::record::{self, Episode, RecordError};
use crate::spaces::{ImageFrame, PROPRIO_DIM};
use crate::weights::Backbone;

/// The int8 file's name in a bundle.
pub const INT8_FILE: &str = "encoder.int8.pt";
/// The most blocks that may stay fp32 when all-int8 is refused (two: ResNet-18's whole last
/// stage, or a ViT's first two transformer blocks).
const MAX_FP32_BLOCKS: usize = 2;

#[derive(Debug, thiserror::Error)]
pub enum QuantizeError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Weights(#[from] crate::weights::WeightsError),
    #[error("{0}")]
    Demos(String),
    #[error(
        "the int8 encoder is refused: {}. It was calibrated on {calibration_frames} frames (sha256 {calibration_sha256}); \
         calibrate on more varied recordings (more episodes, the task's whole range), or run fp32",
        refused.iter().enumerate().map(|(kept, p)| format!("with {kept} block(s) kept fp32, held out, {p}")).collect::<Vec<_>>().join("; ")
    )]
    Guard { refused: Vec<Parity>, calibration_frames: usize, calibration_sha256: String },
}

/// How many frames to calibrate on and to judge by.
#[derive(Debug, Clone)]
pub struct QuantizeConfig {
    pub calibration_frames: usize,
    pub heldout_frames: usize,
    /// A Python with torch and torchvision (scripts/setup.sh's `.venv/bin/python`).
    pub python: PathBuf,
}

#[derive(Debug, Clone)]
pub struct QuantizeReport {
    pub int8: Int8Ref,
    pub run: QuantizeRun,
    pub parity: Parity,
}

/// Frames drawn from recordings, preprocessed, with the proprioception beside each.
struct Frames {
    images: Tensor,
    proprio: Tensor,
    sha256: String,
    episodes: Vec<String>,
}

/// `count` frames spread evenly over the steps of `files` taken together (all of them when they
/// hold fewer). Only one episode's decoded frames are held at a time: the steps are counted
/// first, then each episode is read again for the frames that fall in it.
fn draw(files: &[PathBuf], count: usize, pre: &mut Preprocessor) -> Result<Frames, QuantizeError> {
    let read = |path: &PathBuf| -> Result<Vec<crate::record::Step>, QuantizeError> {
        let episode = Episode::open(path)?;
        episode.require_whole()?;
        Ok(episode.steps()?)
    };
    let mut lengths = Vec::with_capacity(files.len());
    for path in files {
        lengths.push(read(path)?.len());
    }
    let total: usize = lengths.iter().sum();
    let wanted: Vec<usize> = if total <= count {
        (0..total).collect()
    } else {
        (0..count).map(|i| i * total / count).collect()
    };
    if wanted.is_empty() {
        return Err(QuantizeError::Demos(format!(
            "the recordings {files:?} hold no steps to draw frames from"
        )));
    }
    let side = i64::from(pre.side());
    let (mut pixels, mut proprio) = (
        Vec::with_capacity(wanted.len() * (3 * side * side) as usize),
        Vec::with_capacity(wanted.len() * PROPRIO_DIM),
    );
    let (mut first, mut next) = (0usize, 0usize);
    let mut episodes = Vec::new();
    for (path, &len) in files.iter().zip(&lengths) {
        let end = first + len;
        if next < wanted.len() && wanted[next] < end {
            let steps = read(path)?;
            while next < wanted.len() && wanted[next] < end {
                let step = &steps[wanted[next] - first];
                pixels.extend(pre.run(&step.image).map_err(PolicyError::from)?);
                proprio.extend(step.proprio.to_vector());
                next += 1;
            }
            episodes.push(
                path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            );
        }
        first = end;
    }
    let picked = wanted.len();
    let n = picked as i64;
    let sha256 = sha256_f32(&pixels);
    Ok(Frames {
        images: Tensor::from_slice(&pixels).view([n, 3, side, side]),
        proprio: Tensor::from_slice(&proprio).view([n, PROPRIO_DIM as i64]),
        sha256,
        episodes,
    })
}

fn sha256_f32(values: &[f32]) -> String {
    let mut h = Sha256::new();
    for v in values {
        h.update(v.to_le_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Quantise the encoder of the bundle in `dir` on frames of the recordings in `demos` (folders or
/// files): even-numbered episodes (in name order) calibrate, odd-numbered ones judge. A passing
/// encoder is written to `dir/encoder.int8.pt` and recorded in `policy.toml`; a failing one is
/// deleted and the error carries its figures.
pub fn quantize_bundle(
    dir: &Path,
    demos: &[PathBuf],
    config: &QuantizeConfig,
) -> Result<QuantizeReport, QuantizeError> {
    let policy = Policy::load(dir, Compute::cpu())?;
    let mut files = Vec::new();
    for d in demos {
        files.extend(record::episode_files(d)?);
    }
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    if files.len() < 2 {
        return Err(QuantizeError::Demos(format!(
            "{} recording(s) given; quantising needs at least two episodes, one to calibrate on and another to check it on",
            files.len()
        )));
    }
    let (calibration_files, heldout_files): (Vec<_>, Vec<_>) =
        files.iter().cloned().enumerate().partition(|(i, _)| i % 2 == 0);
    let unindex =
        |v: Vec<(usize, PathBuf)>| -> Vec<PathBuf> { v.into_iter().map(|(_, p)| p).collect() };
    // The frames as the encoder's own family preprocesses them (a ViT's side, its resize).
    let mut pre = policy.encoder()?.preprocessor();
    let calibration = draw(&unindex(calibration_files), config.calibration_frames, &mut pre)?;
    let heldout = draw(&unindex(heldout_files), config.heldout_frames, &mut pre)?;
    quantize_into(dir, &policy, &calibration, &heldout, &config.python)
}

/// A benchmark bundle's int8 encoder (`mcr bench bundle --int8`), calibrated and judged on fixed
/// synthetic frames (the reference batch and `frame`) with zero proprioception: it times the
/// int8 path through `mcr run`; it says nothing of accuracy, and such a bundle never runs a robot.
pub fn quantize_benchmark_bundle(
    dir: &Path,
    frame: &ImageFrame,
    python: &Path,
) -> Result<QuantizeReport, QuantizeError> {
    let policy = Policy::load(dir, Compute::cpu())?;
    let images = synthetic_frames(policy.encoder()?, frame)?;
    let n = images.size()[0];
    let frames = Frames {
        proprio: Tensor::zeros([n, PROPRIO_DIM as i64], (tch::Kind::Float, tch::Device::Cpu)),
        sha256: sha256_f32(&Vec::<f32>::try_from(images.view([-1])).map_err(PolicyError::torch)?),
        images,
        episodes: vec!["(synthetic)".into()],
    };
    quantize_into(dir, &policy, &frames, &frames, python)
}

/// The reference batch and `frame` preprocessed for `encoder`: `[5, 3, side, side]`.
fn synthetic_frames(encoder: &Encoder, frame: &ImageFrame) -> Result<Tensor, QuantizeError> {
    let mut pre = encoder.preprocessor();
    let side = i64::from(pre.side());
    let pixels = pre.run(frame).map_err(PolicyError::from)?;
    Ok(Tensor::cat(
        &[
            crate::policy::tensors::reference_batch(side as usize),
            Tensor::from_slice(&pixels).view([1, 3, side, side]),
        ],
        0,
    ))
}

/// Quantise `policy`'s encoder (the bundle in `dir`) on `calibration`, judge it on `heldout`, and
/// write it into the bundle if it passes.
fn quantize_into(
    dir: &Path,
    policy: &Policy,
    calibration: &Frames,
    heldout: &Frames,
    python: &Path,
) -> Result<QuantizeReport, QuantizeError> {
    let mut manifest = policy.manifest().clone();
    let encoder_file = dir.join(&manifest.encoder.file);
    let out = dir.join(INT8_FILE);
    let candidate = dir.join(format!("{INT8_FILE}.candidate"));
    let calibration_frames = calibration.images.size()[0] as usize;
    // All int8 first; where the guard refuses that, one block in fp32, then two: a ResNet's last
    // (the blocks whose rounding the head feels most; each is about a tenth of ResNet-18's
    // compute and less of ResNet-50's), a ViT's first (a twelfth of a ViT-S/B's compute each; on
    // seeded ViT-S weights keeping blocks 0-1 cut the feature error 0.165 → 0.119 of the
    // frames' spread, keeping the last two 0.165 → 0.163: a ViT's early rounding grows through
    // every block after it).
    let mut refused = Vec::new();
    let (run, parity) = loop {
        let fp32_blocks = refused.len();
        let run = int8::quantize(
            &encoder_file,
            manifest.encoder.backbone,
            &calibration.images,
            fp32_blocks,
            python,
            &candidate,
        )?;
        let fp32 = policy.encoder()?;
        let judged = Encoder::load_int8(
            &candidate,
            manifest.encoder.backbone,
            fp32.family(),
            fp32.source().clone(),
        )
        .and_then(|int8| policy.int8_parity(&int8, &heldout.images, &heldout.proprio));
        match judged {
            Ok(parity) if parity.passes() => break (run, parity),
            Ok(parity) if fp32_blocks < MAX_FP32_BLOCKS => {
                tracing::info!(
                    "int8 with {fp32_blocks} fp32 block(s) refused: held out, {parity}; trying {}",
                    fp32_blocks + 1
                );
                refused.push(parity);
            }
            other => {
                let _ = std::fs::remove_file(&candidate);
                refused.push(other?);
                return Err(QuantizeError::Guard {
                    refused,
                    calibration_frames,
                    calibration_sha256: calibration.sha256.clone(),
                });
            }
        }
    };
    std::fs::rename(&candidate, &out)
        .map_err(|e| PolicyError::Int8 { path: out.clone(), why: e.to_string() })?;
    let int8 = Int8Ref {
        file: INT8_FILE.into(),
        sha256: crate::weights::file_sha256(&out)?,
        torch: run.torch.clone(),
        engine: run.engine.clone(),
        fp32_blocks: run.fp32_blocks,
        calibration_sha256: calibration.sha256.clone(),
        calibration_frames,
        calibration_episodes: calibration.episodes.clone(),
        heldout_frames: parity.frames,
        heldout_episodes: heldout.episodes.clone(),
        mean_cosine: parity.mean_cosine,
        min_cosine: parity.min_cosine,
        action_r2: parity.action_r2.unwrap_or(f64::NAN),
    };
    manifest.encoder.int8 = Some(int8.clone());
    manifest.write(dir)?;
    Ok(QuantizeReport { int8, run, parity })
}

/// The int8 encoder of `source` (an encoder file, or generated weights of `backbone` when None)
/// for timing: calibrated on the reference batch and `frame`, preprocessed. Its features are
/// judged on the same frames (there is no head and no recording to judge by).
pub fn for_benchmark(
    source: Option<&Path>,
    backbone: Backbone,
    frame: &ImageFrame,
    python: &Path,
) -> Result<(Encoder, Parity), QuantizeError> {
    let dir = ScratchDir::new()?;
    let (file, of) = match source {
        Some(path) => (
            path.to_owned(),
            EncoderSource::File {
                path: path.to_owned(),
                sha256: crate::weights::file_sha256(path)?,
            },
        ),
        None => {
            let path = dir.0.join("encoder.safetensors");
            encoder::write_generated(backbone, 0, &path)?;
            (path, EncoderSource::Generated { seed: 0 })
        }
    };
    let fp32 = Encoder::load(&file, Compute::cpu())?;
    let frames = synthetic_frames(&fp32, frame)?;
    let out = dir.0.join(INT8_FILE);
    int8::quantize(&file, fp32.backbone(), &frames, 0, python, &out)?;
    let int8 = Encoder::load_int8(&out, fp32.backbone(), fp32.family(), of)?;
    let parity = parity::feature_parity(&fp32, &int8, &frames)?;
    Ok((int8, parity))
}

/// A folder of its own under the system's temporary folder, removed when dropped.
struct ScratchDir(PathBuf);

impl ScratchDir {
    fn new() -> Result<ScratchDir, QuantizeError> {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let path = std::env::temp_dir().join(format!("mcr-int8-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&path)
            .map_err(|e| QuantizeError::Demos(format!("cannot create {}: {e}", path.display())))?;
        Ok(ScratchDir(path))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
