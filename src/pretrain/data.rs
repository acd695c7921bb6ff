//! Pre-training data: every episode of the given folders (the same MCAP episodes demos are),
//! checked and held in memory, with each step's frame resized to the runtime's 256 short side,
//! its 16-d proprioception and its 7-d action; and LeRobot datasets, of which only the
//! metadata is held and each sample reads its episode's rows and frames; the statistics that
//! scale states and actions.
//!
//! mcr's frames are held JPEG-compressed (quality 95) and decoded when a sample uses them: raw, the
//! 34,000 steps of the default dataset would take 9 GB; compressed they take under 1 GB, and a
//! decode of 341 x 256 costs about a millisecond.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::objectives::DataDims;
use super::sampler::MIN_EPISODE_STEPS;
use super::PretrainError;
use crate::lerobot::{self, Dataset, Moments};
use crate::policy::{PackedRgb, Preprocessor};
use crate::record::Episode;
use crate::weights;

/// A frame at the runtime's 256 short side, JPEG-compressed.
pub struct StoredFrame {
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
        Ok(StoredFrame { jpeg })
    }

    pub fn decode(&self) -> image::ImageResult<PackedRgb> {
        let img =
            image::load_from_memory_with_format(&self.jpeg, image::ImageFormat::Jpeg)?.to_rgb8();
        Ok(PackedRgb { width: img.width(), height: img.height(), rgb: img.into_raw() })
    }
}

pub struct PretrainEpisode {
    pub name: String,
    steps: usize,
    source: Source,
}

/// Where an episode's frames, states and actions come from.
enum Source {
    /// An mcr episode, held in memory: frames compressed, states and actions row after row.
    Held { frames: Vec<StoredFrame>, states: Vec<f32>, actions: Vec<f32> },
    /// An episode of a LeRobot dataset, read when a sample needs it.
    Lerobot { dataset: Arc<Dataset>, position: usize, select: Arc<LerobotSelect> },
}

/// Which features of a LeRobot dataset pre-training reads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LerobotSelect {
    /// The camera feature (`observation.images.…`); by default the dataset's first.
    pub camera: Option<String>,
    /// The state's features, concatenated in this order (MCR's DROID state is cartesian
    /// position, gripper and joints).
    pub state: Vec<String>,
    /// The action's features, concatenated in this order.
    pub action: Vec<String>,
}

impl Default for LerobotSelect {
    fn default() -> Self {
        LerobotSelect {
            camera: None,
            state: vec!["observation.state".into()],
            action: vec!["action".into()],
        }
    }
}

/// Rows of several features side by side: `columns[k]` holds `dims[k]` values a row.
fn concatenated(columns: &[Vec<f32>], dims: &[usize], rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * dims.iter().sum::<usize>());
    for r in 0..rows {
        for (c, &d) in columns.iter().zip(dims) {
            out.extend_from_slice(&c[r * d..(r + 1) * d]);
        }
    }
    out
}

/// What a sample reads of an episode: the frames asked for at the runtime's 256 short side,
/// and every step's state and action (`steps × dim` values; an episode's are a few kilobytes).
pub struct EpisodeRead<'a> {
    pub frames: Vec<PackedRgb>,
    pub states: Cow<'a, [f32]>,
    pub actions: Cow<'a, [f32]>,
}

impl PretrainEpisode {
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The frames at `frames` and the episode's states and actions.
    pub fn read(
        &self,
        frames: &[usize],
        pre: &mut Preprocessor,
    ) -> Result<EpisodeRead<'_>, PretrainError> {
        let bad = |why: String| PretrainError::Data { path: PathBuf::from(&self.name), why };
        match &self.source {
            Source::Held { frames: stored, states, actions } => Ok(EpisodeRead {
                frames: frames
                    .iter()
                    .map(|&f| stored[f].decode().map_err(|e| bad(format!("step {f}: {e}"))))
                    .collect::<Result<_, _>>()?,
                states: Cow::Borrowed(states),
                actions: Cow::Borrowed(actions),
            }),
            Source::Lerobot { dataset, position, select } => {
                let camera = select.camera.as_deref().unwrap_or_default();
                let names: Vec<&str> =
                    select.state.iter().chain(&select.action).map(String::as_str).collect();
                let rows = dataset.rows(*position, &names)?;
                let decoded = dataset.frames(*position, camera, &rows, frames)?;
                let frames = decoded
                    .iter()
                    .map(|f| {
                        pre.resize_short_side_256(f.width, f.height, &f.rgb)
                            .map_err(|e| bad(e.to_string()))
                    })
                    .collect::<Result<_, _>>()?;
                let dims = names
                    .iter()
                    .map(|n| Ok(dataset.feature(n, false)?.dim()))
                    .collect::<Result<Vec<_>, PretrainError>>()?;
                let k = select.state.len();
                let (states, actions) = (
                    concatenated(&rows.columns[..k], &dims[..k], self.steps),
                    concatenated(&rows.columns[k..], &dims[k..], self.steps),
                );
                Ok(EpisodeRead { frames, states: Cow::Owned(states), actions: Cow::Owned(actions) })
            }
        }
    }
}

pub struct PretrainData {
    pub episodes: Vec<PretrainEpisode>,
    pub control_rate_hz: f64,
    /// sha256 over the episode files' hashes, in path order (and each LeRobot dataset's
    /// metadata hash with the features read).
    pub sha256: String,
    pub dims: DataDims,
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
    /// LeRobot episodes left out for being shorter than a sample.
    pub short_episodes: usize,
}

impl PretrainData {
    pub fn steps(&self) -> usize {
        self.episodes.iter().map(|e| e.steps).sum()
    }
}

/// Floors of the scaling statistics: the tool's roll and pitch barely vary, and a constant
/// dimension must not divide by zero.
const STATE_STD_FLOOR: f32 = 0.02;
const ACTION_STD_FLOOR: f32 = 1e-3;

fn episode_files(dir: &Path) -> Result<Vec<PathBuf>, PretrainError> {
    let entries = std::fs::read_dir(dir)
        .map_err(|cause| PretrainError::Io { path: dir.to_owned(), cause })?;
    let mut here: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    if here.is_empty() {
        return Err(PretrainError::Data {
            path: dir.to_owned(),
            why: "no .mcap episodes in this folder and no LeRobot dataset (meta/info.json); record some with mcr dataset, mcr collect or mcr teleop".into(),
        });
    }
    here.sort();
    Ok(here)
}

fn read_episode(
    path: &Path,
    pre: &mut Preprocessor,
) -> Result<(PretrainEpisode, f64, String), PretrainError> {
    let bad = |why: String| PretrainError::Data { path: path.to_owned(), why };
    let sha = weights::file_sha256(path).map_err(|e| bad(e.to_string()))?;
    let episode = Episode::open(path)?;
    episode.require_whole()?;
    let rate_hz = episode.meta.control_rate_hz;
    let steps = episode.steps()?;
    if steps.len() < MIN_EPISODE_STEPS {
        return Err(bad(format!(
            "{} steps; a pre-training sample needs {MIN_EPISODE_STEPS} frames of one episode",
            steps.len()
        )));
    }
    let (mut frames, mut states, mut actions) = (Vec::new(), Vec::new(), Vec::new());
    for s in &steps {
        let rgb = crate::policy::preprocess::to_packed_rgb(&s.image)
            .map_err(|e| bad(format!("image at {} ns: {e}", s.log_ns)))?;
        let resized = pre
            .resize_short_side_256(s.image.width, s.image.height, &rgb)
            .map_err(|e| bad(format!("image at {} ns: {e}", s.log_ns)))?;
        frames.push(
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
        states.extend(state);
        actions.extend(action);
    }
    let episode = PretrainEpisode {
        name: path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        steps: steps.len(),
        source: Source::Held { frames, states, actions },
    };
    Ok((episode, rate_hz, sha))
}

/// One source's contribution: its episodes, rate, dims, identity and statistics.
struct Part {
    /// What an error about the whole part names: an mcr folder's first episode file (they
    /// share one rate), or the LeRobot dataset's root.
    path: PathBuf,
    episodes: Vec<PretrainEpisode>,
    rate_hz: f64,
    dims: DataDims,
    identity: String,
    state: Moments,
    action: Moments,
    short: usize,
}

/// An mcr folder: every episode read, on `threads` threads.
fn mcr_part(
    dir: &Path,
    threads: usize,
    progress: &indicatif::ProgressBar,
) -> Result<Part, PretrainError> {
    let files = episode_files(dir)?;
    progress.inc_length(files.len() as u64);
    let threads = threads.clamp(1, files.len());
    let per = files.len().div_ceil(threads);
    // Each episode with its control rate (Hz) and its file hash.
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
    let held = |pick: fn(&Source) -> &[f32]| -> Vec<f32> {
        episodes.iter().flat_map(|e| pick(&e.source).iter().copied()).collect()
    };
    let states = held(|s| if let Source::Held { states, .. } = s { states } else { &[] });
    let actions = held(|s| if let Source::Held { actions, .. } = s { actions } else { &[] });
    let dims = DataDims::CELL;
    Ok(Part {
        path: files[0].clone(),
        state: Moments::of(&states, dims.state),
        action: Moments::of(&actions, dims.action),
        episodes,
        rate_hz: rate.map_or(0.0, |(_, r)| r),
        dims,
        identity: hashes,
        short: 0,
    })
}

fn features_dim(dataset: &Dataset, names: &[String]) -> Result<usize, PretrainError> {
    if names.is_empty() {
        return Err(PretrainError::Config(
            "--state and --action each need at least one feature".into(),
        ));
    }
    names.iter().map(|n| Ok(dataset.feature(n, false)?.dim())).sum()
}

/// The dataset's statistics of `names`, side by side.
fn features_stats(dataset: &Dataset, names: &[String]) -> Result<Moments, PretrainError> {
    let mut all = Moments::default();
    for n in names {
        let m = dataset.stats(n)?;
        all.mean.extend(m.mean);
        all.std.extend(m.std);
        all.count = m.count;
    }
    Ok(all)
}

/// A LeRobot dataset: its metadata and the features `select` names, checked; episodes too short
/// for a sample are left out.
fn lerobot_part(root: &Path, select: &LerobotSelect) -> Result<Part, PretrainError> {
    let dataset = Arc::new(Dataset::open(root)?);
    let camera = match &select.camera {
        Some(c) => dataset.feature(c, true).map(|_| c.clone())?,
        None => dataset
            .features()
            .iter()
            .find(|(_, f)| f.is_camera())
            .map(|(k, _)| k.clone())
            .ok_or_else(|| PretrainError::Data { path: root.to_owned(), why: "the dataset has no camera feature (video or image); pre-training learns from frames".into() })?,
    };
    let dims = DataDims {
        state: features_dim(&dataset, &select.state)?,
        action: features_dim(&dataset, &select.action)?,
    };
    let select = Arc::new(LerobotSelect { camera: Some(camera.clone()), ..select.clone() });
    let mut short = 0;
    let episodes = (0..dataset.episodes().len())
        .filter_map(|position| {
            let e = &dataset.episodes()[position];
            if e.length < MIN_EPISODE_STEPS {
                short += 1;
                return None;
            }
            Some(PretrainEpisode {
                name: format!("{} episode {}", root.display(), e.index),
                steps: e.length,
                source: Source::Lerobot {
                    dataset: Arc::clone(&dataset),
                    position,
                    select: Arc::clone(&select),
                },
            })
        })
        .collect();
    Ok(Part {
        path: root.to_owned(),
        episodes,
        rate_hz: dataset.fps(),
        dims,
        identity: format!(
            "lerobot:{}:{camera}:{}:{}",
            dataset.identity(),
            select.state.join(","),
            select.action.join(",")
        ),
        state: features_stats(&dataset, &select.state)?,
        action: features_stats(&dataset, &select.action)?,
        short,
    })
}

/// Read every source in `dirs` (folders of mcr episodes, read on `threads` threads, or LeRobot
/// datasets, of which only the metadata is read); `progress` counts mcr files.
pub fn load(
    dirs: &[PathBuf],
    select: &LerobotSelect,
    threads: usize,
    progress: &indicatif::ProgressBar,
) -> Result<PretrainData, PretrainError> {
    let mut parts = Vec::new();
    for dir in dirs {
        parts.push(if lerobot::is_dataset(dir) {
            lerobot_part(dir, select)?
        } else {
            mcr_part(dir, threads, progress)?
        });
    }
    let first = parts.first().ok_or_else(|| PretrainError::Config("no --data given".into()))?;
    let (rate, dims, first_path) = (first.rate_hz, first.dims, first.path.clone());
    for p in &parts[1..] {
        if (p.rate_hz - rate).abs() > 1e-9 {
            return Err(PretrainError::Data {
                path: p.path.clone(),
                why: format!(
                    "recorded at {} Hz, but {} at {rate} Hz; actions are per-step deltas, so one run needs one control rate",
                    p.rate_hz,
                    first_path.display()
                ),
            });
        }
        if p.dims != dims {
            return Err(PretrainError::Data {
                path: p.path.clone(),
                why: format!(
                    "{}-d states and {}-d actions, but {} has {}-d and {}-d; the dynamics and action heads need one size (pick other features with --state / --action, or pre-train on them apart)",
                    p.dims.state, p.dims.action, first_path.display(), dims.state, dims.action
                ),
            });
        }
    }
    let pooled = |pick: fn(&Part) -> &Moments| {
        let mut it = parts.iter().map(pick);
        let first = it.next().cloned().unwrap_or_default();
        it.fold(first, |a, b| a.pool(b))
    };
    let (state, action) = (pooled(|p| &p.state), pooled(|p| &p.action));
    let floored = |v: Vec<f64>, floor: f32| v.into_iter().map(|x| (x as f32).max(floor)).collect();
    let identity: String = parts.iter().map(|p| p.identity.as_str()).collect();
    let short_episodes = parts.iter().map(|p| p.short).sum();
    Ok(PretrainData {
        episodes: parts.into_iter().flat_map(|p| p.episodes).collect(),
        control_rate_hz: rate,
        sha256: weights::sha256_hex(identity.as_bytes()),
        dims,
        state_mean: state.mean.into_iter().map(|x| x as f32).collect(),
        state_std: floored(state.std, STATE_STD_FLOOR),
        action_mean: action.mean.into_iter().map(|x| x as f32).collect(),
        action_std: floored(action.std, ACTION_STD_FLOOR),
        short_episodes,
    })
}
