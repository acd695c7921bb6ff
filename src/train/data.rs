//! Demos for training: every episode of a folder, checked (readable, same control rate, same
//! image size, not empty), or of a LeRobot dataset recorded in the cell's own spaces (the
//! cell's 16-d proprioception and 7-d actions, as `mcr export` writes them), turned into what
//! the learner sees of each step: a frozen encoder's
//! features, computed once and cached on disk under
//! `<demos>/.mcr-cache/<encoder hash>/<episode hash>.safetensors` so a re-run skips them, or the
//! encoder's input squares as bytes, for an encoder trained with the head.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use sha2::{Digest, Sha256};
use tch::{Device, Kind, Tensor};

use super::TrainError;
use crate::policy::preprocess::to_packed_rgb;
use crate::policy::tensors::{from_tensor, to_tensor};
use crate::policy::{Encoder, FrameError, PolicyError, Preprocessor};
use crate::record::{Episode, Step};
use crate::spaces::{ACTION_DIM, PROPRIO_DIM, PROPRIO_NAMES};
use crate::weights::{self, Tensor32, TensorMap};

/// One episode's training tensors: observations (see [`Observe`]), `[N, 16]`, `[N, 7]`.
pub struct EpisodeData {
    pub name: String,
    /// `[N, feature_dim]` f32 features, or `[N, 3, side, side]` u8 squares.
    pub observations: Tensor,
    pub proprio: Tensor,
    pub actions: Tensor,
}

pub struct DemoSet {
    pub dir: PathBuf,
    pub episodes: Vec<EpisodeData>,
    pub control_rate_hz: f64,
    /// sha256 over the episode files' hashes, in name order.
    pub sha256: String,
    /// Episodes whose features came from the cache.
    pub cached: usize,
    /// Frames encoded now, and how long that took.
    pub encoded_frames: usize,
    pub encode_seconds: f64,
    /// Episodes left out because their metadata marks them failed.
    pub skipped_failures: usize,
}

const ENCODE_BATCH: usize = 16;

impl DemoSet {
    /// An episode's cached tensors (see [`CACHED`]) under `<demos>/.mcr-cache/<encoder>/`: read
    /// where a whole entry is there, otherwise made by `encode`, counted and written for next time.
    fn cached_features(
        &mut self,
        encoder_sha: &str,
        episode_sha: &str,
        encode: impl FnOnce() -> Result<TensorMap, TrainError>,
    ) -> Result<TensorMap, TrainError> {
        let cache = self.dir.join(".mcr-cache").join(&encoder_sha[..16.min(encoder_sha.len())]);
        std::fs::create_dir_all(&cache)
            .map_err(|cause| TrainError::Io { path: cache.clone(), cause })?;
        let cache_file = cache.join(format!("{}.safetensors", &episode_sha[..16]));
        if let Ok(t) = weights::read_f32_safetensors(&cache_file) {
            if CACHED.iter().all(|k| t.contains_key(*k)) {
                self.cached += 1;
                return Ok(t);
            }
        }
        let t0 = Instant::now();
        let t = encode()?;
        self.encoded_frames += t["actions"].shape[0];
        self.encode_seconds += t0.elapsed().as_secs_f64();
        weights::write_safetensors(&cache_file, &t, Default::default())
            .map_err(PolicyError::from)?;
        Ok(t)
    }
}
/// The tensors of a cached episode.
const CACHED: [&str; 4] = ["features", "proprio", "actions", "image_size"];

/// What each demo step becomes for the learner.
pub enum Observe<'a> {
    /// The features of a frozen encoder (whose file has this sha256), cached.
    Features { encoder: &'a Encoder, sha256: &'a str },
    /// The square this preprocessing feeds an encoder, rgb8 channels first: for an encoder
    /// trained with the head. Not cached: decoding and resizing take milliseconds a frame, and
    /// the cache would be the frames over again.
    Squares(Preprocessor),
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Read every episode in `dir` (mcr episodes, or a LeRobot dataset) and observe each step as
/// `observe` says (features from the cache where they are there).
pub fn load_demos(
    dir: &Path,
    mut observe: Observe,
    progress: &indicatif::ProgressBar,
) -> Result<DemoSet, TrainError> {
    if crate::lerobot::is_dataset(dir) {
        return load_lerobot_demos(dir, observe, progress);
    }
    let demos_err = |path: &Path, why: String| TrainError::Demos { path: path.to_owned(), why };
    let entries =
        std::fs::read_dir(dir).map_err(|cause| TrainError::Io { path: dir.to_owned(), cause })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(demos_err(
            dir,
            "no .mcap episodes in this folder; record some with mcr collect or mcr teleop".into(),
        ));
    }
    let mut set = DemoSet {
        dir: dir.to_owned(),
        episodes: Vec::new(),
        control_rate_hz: 0.0,
        sha256: String::new(),
        cached: 0,
        encoded_frames: 0,
        encode_seconds: 0.0,
        skipped_failures: 0,
    };
    let mut all = Sha256::new();
    let mut image_size: Option<(PathBuf, [u32; 2])> = None;
    progress.set_length(files.len() as u64);
    for path in &files {
        let bytes =
            std::fs::read(path).map_err(|cause| TrainError::Io { path: path.clone(), cause })?;
        let file_sha = hex(&Sha256::digest(&bytes));
        drop(bytes);
        let episode = Episode::open(path)?;
        episode.require_whole()?;
        let meta = &episode.meta;
        if meta.success == Some(false) {
            set.skipped_failures += 1;
            tracing::warn!("{}: marked failed; not training on it", path.display());
            progress.inc(1);
            continue;
        }
        all.update(file_sha.as_bytes());
        if set.control_rate_hz == 0.0 {
            set.control_rate_hz = meta.control_rate_hz;
        } else if (meta.control_rate_hz - set.control_rate_hz).abs() > 1e-9 {
            return Err(demos_err(
                path,
                format!(
                    "recorded at {} Hz, the demos before it at {} Hz; actions are per-step deltas, so one policy needs one rate",
                    meta.control_rate_hz, set.control_rate_hz
                ),
            ));
        }
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let (data, size) = match &mut observe {
            Observe::Features { encoder, sha256 } => {
                let tensors =
                    set.cached_features(sha256, &file_sha, || encode_episode(&episode, encoder))?;
                let size = &tensors["image_size"].data;
                let data = EpisodeData {
                    name,
                    observations: to_tensor(&tensors["features"])?,
                    proprio: to_tensor(&tensors["proprio"])?,
                    actions: to_tensor(&tensors["actions"])?,
                };
                (data, [size[0] as u32, size[1] as u32])
            }
            Observe::Squares(pre) => square_episode(&episode, name, pre)?,
        };
        match &image_size {
            None => image_size = Some((path.clone(), size)),
            Some((first, s)) if *s != size => {
                return Err(demos_err(
                    path,
                    format!("images are {}x{}, but {} has {}x{}; record all demos with one camera setting", size[0], size[1], first.display(), s[0], s[1]),
                ));
            }
            Some(_) => {}
        }
        set.episodes.push(data);
        progress.inc(1);
    }
    if set.episodes.is_empty() {
        return Err(demos_err(dir, "every episode is marked failed; nothing to learn from".into()));
    }
    set.sha256 = hex(&all.finalize());
    Ok(set)
}

fn encode_episode(episode: &Episode, encoder: &Encoder) -> Result<TensorMap, TrainError> {
    let steps = episode.steps()?;
    let mut pre = encoder.preprocessor();
    let mut features = Vec::with_capacity(steps.len());
    for chunk in steps.chunks(ENCODE_BATCH) {
        let mut pixels = Vec::new();
        for s in chunk {
            pixels.extend(pre.run(&s.image).map_err(|e| frame_err(episode, s.log_ns, e))?);
        }
        features.push(encoder.encode_pixels(&pixels)?.to_device(Device::Cpu).to_kind(Kind::Float));
    }
    let (proprio, actions) = proprio_and_actions(&steps);
    let first = &steps[0].image;
    cached_tensors(&features, &proprio, &actions, [first.width, first.height])
}

/// What the feature cache holds of an episode.
fn cached_tensors(
    features: &[Tensor],
    proprio: &Tensor,
    actions: &Tensor,
    size: [u32; 2],
) -> Result<TensorMap, TrainError> {
    Ok(BTreeMap::from([
        ("features".to_owned(), from_tensor(&Tensor::cat(features, 0))?),
        ("proprio".to_owned(), from_tensor(proprio)?),
        ("actions".to_owned(), from_tensor(actions)?),
        (
            "image_size".to_owned(),
            Tensor32 { shape: vec![2], data: vec![size[0] as f32, size[1] as f32] },
        ),
    ]))
}

/// The features of the cell's spaces a LeRobot dataset must have to be trained on as demos.
const LEROBOT_STATE: &str = "observation.state";
const LEROBOT_ACTION: &str = "action";
const LEROBOT_SUCCESS: &str = "next.success";

/// A LeRobot dataset as demos: refused unless its state and action are the cell's (sizes, and
/// names where it gives them), its frames from its first camera feature.
fn load_lerobot_demos(
    dir: &Path,
    mut observe: Observe,
    progress: &indicatif::ProgressBar,
) -> Result<DemoSet, TrainError> {
    let dataset = crate::lerobot::Dataset::open(dir)?;
    let refuse = |why: String| TrainError::Demos { path: dir.to_owned(), why };
    let action_names: Vec<&str> = crate::record::ACTION_LABEL.split(',').collect();
    for (name, dim, names) in [
        (LEROBOT_STATE, PROPRIO_DIM, PROPRIO_NAMES.as_slice()),
        (LEROBOT_ACTION, ACTION_DIM, action_names.as_slice()),
    ] {
        let f = dataset.feature(name, false)?;
        if f.dim() != dim {
            return Err(refuse(format!(
                "{name} has {} values, the cell's has {dim} ({}); a policy trained on it could not drive this arm (pre-train on it with mcr pretrain instead)",
                f.dim(),
                names.join(", ")
            )));
        }
        if let Some(have) = &f.names {
            let differ: Vec<String> = have
                .iter()
                .zip(names)
                .filter(|(a, b)| a != b)
                .map(|(a, b)| format!("{a} where the cell has {b}"))
                .collect();
            if !differ.is_empty() {
                return Err(refuse(format!(
                    "{name} is not the cell's: {}; mcr trains on its own spaces only ({})",
                    differ.join(", "),
                    names.join(", ")
                )));
            }
        }
    }
    let camera = dataset
        .features()
        .iter()
        .find(|(_, f)| f.is_camera())
        .map(|(k, _)| k.clone())
        .ok_or_else(|| refuse("the dataset has no camera feature (video or image)".into()))?;
    let mut set = DemoSet {
        dir: dir.to_owned(),
        episodes: Vec::new(),
        control_rate_hz: dataset.fps(),
        sha256: String::new(),
        cached: 0,
        encoded_frames: 0,
        encode_seconds: 0.0,
        skipped_failures: 0,
    };
    // `next.success` (as `mcr export` writes it): true on the last frame of a successful episode.
    let verdicts = dataset.features().get(LEROBOT_SUCCESS).is_some_and(|f| f.dtype == "bool");
    progress.set_length(dataset.episodes().len() as u64);
    let mut all = Sha256::new();
    for (position, entry) in dataset.episodes().iter().enumerate() {
        // An episode is identified by the dataset's metadata and its index: hashing its rows
        // and video would mean reading them all again on every run.
        let episode_sha = hex(&Sha256::digest(
            format!("{}:{camera}:{}", dataset.identity(), entry.index).as_bytes(),
        ));
        let name = format!("episode {}", entry.index);
        let mut columns = vec![LEROBOT_STATE, LEROBOT_ACTION];
        if verdicts {
            columns.push(LEROBOT_SUCCESS);
        }
        let rows = dataset.rows(position, &columns)?;
        // As with mcr's own episodes, one marked failed is not learned from.
        if verdicts && rows.columns[2].iter().all(|&v| v < 0.5) {
            set.skipped_failures += 1;
            tracing::warn!(
                "{}, {name}: marked failed (next.success); not training on it",
                dir.display()
            );
            progress.inc(1);
            continue;
        }
        all.update(episode_sha.as_bytes());
        let n = entry.length as i64;
        let proprio = Tensor::from_slice(&rows.columns[0]).view([n, PROPRIO_DIM as i64]);
        let actions = Tensor::from_slice(&rows.columns[1]).view([n, ACTION_DIM as i64]);
        let chunks: Vec<Vec<usize>> = (0..entry.length)
            .collect::<Vec<_>>()
            .chunks(ENCODE_BATCH)
            .map(<[usize]>::to_vec)
            .collect();
        let frame_err = |e: FrameError| refuse(format!("{name}: {e}"));
        let observations = match &mut observe {
            Observe::Features { encoder, sha256 } => {
                let tensors = set.cached_features(sha256, &episode_sha, || {
                    let mut pre = encoder.preprocessor();
                    let mut features = Vec::with_capacity(chunks.len());
                    let mut size = [0, 0];
                    for chunk in &chunks {
                        let mut pixels = Vec::new();
                        for f in dataset.frames(position, &camera, &rows, chunk)? {
                            size = [f.width, f.height];
                            pixels.extend(
                                pre.run_packed(f.width, f.height, &f.rgb).map_err(frame_err)?,
                            );
                        }
                        features.push(
                            encoder
                                .encode_pixels(&pixels)?
                                .to_device(Device::Cpu)
                                .to_kind(Kind::Float),
                        );
                    }
                    cached_tensors(&features, &proprio, &actions, size)
                })?;
                to_tensor(&tensors["features"])?
            }
            Observe::Squares(pre) => {
                let side = pre.side() as i64;
                let mut bytes = Vec::with_capacity(entry.length * (3 * side * side) as usize);
                for chunk in &chunks {
                    for f in dataset.frames(position, &camera, &rows, chunk)? {
                        bytes.extend_from_slice(
                            &pre.crop_rgb(f.width, f.height, &f.rgb).map_err(frame_err)?.rgb,
                        );
                    }
                }
                Tensor::from_slice(&bytes)
                    .view([n, side, side, 3])
                    .permute([0, 3, 1, 2])
                    .contiguous()
            }
        };
        set.episodes.push(EpisodeData { name, observations, proprio, actions });
        progress.inc(1);
    }
    if set.episodes.is_empty() {
        return Err(refuse("every episode is marked failed; nothing to learn from".into()));
    }
    set.sha256 = hex(&all.finalize());
    Ok(set)
}

/// An episode's squares, `[N, 3, side, side]` u8, and its image size.
fn square_episode(
    episode: &Episode,
    name: String,
    pre: &mut Preprocessor,
) -> Result<(EpisodeData, [u32; 2]), TrainError> {
    let steps = episode.steps()?;
    let side = pre.side() as i64;
    let mut bytes = Vec::with_capacity(steps.len() * (3 * side * side) as usize);
    for s in &steps {
        let rgb = to_packed_rgb(&s.image).map_err(|e| frame_err(episode, s.log_ns, e))?;
        let square = pre
            .crop_rgb(s.image.width, s.image.height, &rgb)
            .map_err(|e| frame_err(episode, s.log_ns, e))?;
        bytes.extend_from_slice(&square.rgb);
    }
    let squares = Tensor::from_slice(&bytes)
        .view([steps.len() as i64, side, side, 3])
        .permute([0, 3, 1, 2])
        .contiguous();
    let (proprio, actions) = proprio_and_actions(&steps);
    let size = [steps[0].image.width, steps[0].image.height];
    Ok((EpisodeData { name, observations: squares, proprio, actions }, size))
}

fn frame_err(episode: &Episode, log_ns: u64, e: FrameError) -> TrainError {
    TrainError::Demos { path: episode.path.clone(), why: format!("image at {log_ns} ns: {e}") }
}

/// `[N, 16]` and `[N, 7]` f32.
fn proprio_and_actions(steps: &[Step]) -> (Tensor, Tensor) {
    let rows =
        |v: Vec<f32>, dim: usize| Tensor::from_slice(&v).view([steps.len() as i64, dim as i64]);
    (
        rows(steps.iter().flat_map(|s| s.proprio.to_vector()).collect(), PROPRIO_DIM),
        rows(steps.iter().flat_map(|s| s.action.to_vector()).collect(), ACTION_DIM),
    )
}
