//! Pre-training data in memory: every episode of the given folders (the same MCAP episodes
//! demos are), checked, with each step's frame resized to the runtime's 256 short side, its
//! 16-d proprioception and its 7-d action, and the statistics that scale states and actions.
//!
//! Frames are held JPEG-compressed (quality 95) and decoded when a sample uses them: raw, the
//! 34,000 steps of the default dataset would take 9 GB; compressed they take under 1 GB, and a
//! decode of 341 x 256 costs about a millisecond.

use std::path::{Path, PathBuf};

use super::sampler::MIN_EPISODE_STEPS;
use super::PretrainError;
use crate::policy::{PackedRgb, Preprocessor};
use crate::record::Episode;
use crate::spaces::{ACTION_DIM, PROPRIO_DIM};
use crate::weights;

/// A frame at the runtime's 256 short side, JPEG-compressed.
pub struct StoredFrame {
    pub width: u32,
    pub height: u32,
    jpeg: Vec<u8>,
}

const STORE_QUALITY: u8 = 95;

impl StoredFrame {
    fn store(frame: &PackedRgb) -> Result<StoredFrame, String> {
        let mut jpeg = Vec::with_capacity(frame.rgb.len() / 8);
        jpeg_encoder::Encoder::new(&mut jpeg, STORE_QUALITY)
            .encode(
                &frame.rgb,
                frame.width as u16,
                frame.height as u16,
                jpeg_encoder::ColorType::Rgb,
            )
            .map_err(|e| e.to_string())?;
        Ok(StoredFrame { width: frame.width, height: frame.height, jpeg })
    }

    pub fn decode(&self) -> image::ImageResult<PackedRgb> {
        let img =
            image::load_from_memory_with_format(&self.jpeg, image::ImageFormat::Jpeg)?.to_rgb8();
        Ok(PackedRgb { width: img.width(), height: img.height(), rgb: img.into_raw() })
    }
}

pub struct PretrainEpisode {
    pub name: String,
    pub frames: Vec<StoredFrame>,
    pub states: Vec<[f32; PROPRIO_DIM]>,
    pub actions: Vec<[f32; ACTION_DIM]>,
}

pub struct PretrainData {
    pub episodes: Vec<PretrainEpisode>,
    pub control_rate_hz: f64,
    /// sha256 over the episode files' hashes, in path order.
    pub sha256: String,
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
}

impl PretrainData {
    pub fn steps(&self) -> usize {
        self.episodes.iter().map(|e| e.actions.len()).sum()
    }
}

/// Floors of the scaling statistics: the tool's roll and pitch barely vary, and a constant
/// dimension must not divide by zero.
const STATE_STD_FLOOR: f32 = 0.02;
const ACTION_STD_FLOOR: f32 = 1e-3;

fn episode_files(dirs: &[PathBuf]) -> Result<Vec<PathBuf>, PretrainError> {
    let mut files = Vec::new();
    for dir in dirs {
        let entries = std::fs::read_dir(dir)
            .map_err(|cause| PretrainError::Io { path: dir.clone(), cause })?;
        let mut here: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        if here.is_empty() {
            return Err(PretrainError::Data {
                path: dir.clone(),
                why: "no .mcap episodes in this folder; record some with mcr dataset, mcr collect or mcr teleop".into(),
            });
        }
        here.sort();
        files.extend(here);
    }
    Ok(files)
}

fn read_episode(
    path: &Path,
    pre: &mut Preprocessor,
) -> Result<(PretrainEpisode, f64, String), PretrainError> {
    let bad = |why: String| PretrainError::Data { path: path.to_owned(), why };
    let sha = weights::file_sha256(path).map_err(|e| bad(e.to_string()))?;
    let episode = Episode::open(path)?;
    episode.require_whole()?;
    let steps = episode.steps()?;
    if steps.len() < MIN_EPISODE_STEPS {
        return Err(bad(format!(
            "{} steps; a pre-training sample needs {MIN_EPISODE_STEPS} frames of one episode",
            steps.len()
        )));
    }
    let mut out = PretrainEpisode {
        name: path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        frames: Vec::new(),
        states: Vec::new(),
        actions: Vec::new(),
    };
    for s in &steps {
        let rgb = crate::policy::preprocess::to_packed_rgb(&s.image)
            .map_err(|e| bad(format!("image at {} ns: {e}", s.log_ns)))?;
        let resized = pre
            .resize_short_side_256(s.image.width, s.image.height, &rgb)
            .map_err(|e| bad(format!("image at {} ns: {e}", s.log_ns)))?;
        out.frames.push(
            StoredFrame::store(&resized)
                .map_err(|e| bad(format!("image at {} ns: {e}", s.log_ns)))?,
        );
        let state = s.proprio.to_vector();
        let action = s.action.to_vector();
        if state.iter().chain(&action).any(|x| !x.is_finite()) {
            return Err(bad(format!(
                "the step at {} ns holds NaN or infinite proprioception or actions",
                s.log_ns
            )));
        }
        out.states.push(state);
        out.actions.push(action);
    }
    Ok((out, episode.meta.control_rate_hz, sha))
}

/// Per-dimension mean and floored standard deviation of `rows`.
fn stats<const N: usize>(
    rows: impl Iterator<Item = [f32; N]> + Clone,
    floor: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = rows.clone().count().max(1) as f64;
    let mut mean = [0f64; N];
    for r in rows.clone() {
        for (m, x) in mean.iter_mut().zip(r) {
            *m += f64::from(x) / n;
        }
    }
    let mut var = [0f64; N];
    for r in rows {
        for ((v, x), m) in var.iter_mut().zip(r).zip(&mean) {
            *v += (f64::from(x) - m).powi(2) / n;
        }
    }
    (
        mean.iter().map(|&m| m as f32).collect(),
        var.iter().map(|&v| (v.sqrt() as f32).max(floor)).collect(),
    )
}

/// Read every episode in `dirs`, on `threads` threads; `progress` counts files.
pub fn load(
    dirs: &[PathBuf],
    threads: usize,
    progress: &indicatif::ProgressBar,
) -> Result<PretrainData, PretrainError> {
    let files = episode_files(dirs)?;
    progress.set_length(files.len() as u64);
    let threads = threads.clamp(1, files.len());
    let per = files.len().div_ceil(threads);
    // Each episode with its control rate (Hz) and its calibration hash.
    type Loaded = Vec<(PretrainEpisode, f64, String)>;
    let results: Vec<Result<Loaded, PretrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = files
            .chunks(per)
            .map(|chunk| {
                scope.spawn(move || {
                    let mut pre = Preprocessor::default();
                    chunk
                        .iter()
                        .map(|p| {
                            let r = read_episode(p, &mut pre);
                            progress.inc(1);
                            r
                        })
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(PretrainError::Data {
                        path: PathBuf::from("<reader thread>"),
                        why: "a reader thread panicked".into(),
                    })
                })
            })
            .collect()
    });
    let mut read = Vec::with_capacity(files.len());
    for r in results {
        read.extend(r?);
    }
    let mut rate: Option<(usize, f64)> = None;
    let mut hashes = String::new();
    for (i, (_, hz, sha)) in read.iter().enumerate() {
        match rate {
            None => rate = Some((i, *hz)),
            Some((first, r)) if (r - hz).abs() > 1e-9 => {
                return Err(PretrainError::Data {
                    path: files[i].clone(),
                    why: format!(
                        "recorded at {hz} Hz, but {} at {r} Hz; actions are per-step deltas, so one run needs one control rate",
                        files[first].display()
                    ),
                })
            }
            Some(_) => {}
        }
        hashes.push_str(sha);
    }
    let episodes: Vec<PretrainEpisode> = read.into_iter().map(|(e, _, _)| e).collect();
    let (state_mean, state_std) =
        stats(episodes.iter().flat_map(|e| e.states.iter().copied()), STATE_STD_FLOOR);
    let (action_mean, action_std) =
        stats(episodes.iter().flat_map(|e| e.actions.iter().copied()), ACTION_STD_FLOOR);
    Ok(PretrainData {
        episodes,
        control_rate_hz: rate.map_or(0.0, |(_, r)| r),
        sha256: weights::sha256_hex(hashes.as_bytes()),
        state_mean,
        state_std,
        action_mean,
        action_std,
    })
}
