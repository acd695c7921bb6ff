//! Reading a LeRobot dataset, v3.0 (episodes share data and video files, found through
//! `meta/episodes/…parquet`) and v2.1 (a data file and a video per episode, listed in
//! `meta/episodes.jsonl`): the metadata on open, an episode's rows and frames when asked for,
//! so a dataset of any size costs its metadata in memory.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use parquet::file::statistics::Statistics;
use serde_json::Value;
use sha2::{Digest, Sha256};

use super::columns::{f32_rows, i64_values, image_bytes, string_lists};
use super::video;
use crate::policy::PackedRgb;

#[derive(Debug, thiserror::Error)]
pub enum LerobotError {
    #[error("{path}: {why}")]
    Meta { path: PathBuf, why: String },
    #[error("{root}, episode {episode}: {why}")]
    Episode { root: PathBuf, episode: u64, why: String },
    #[error("{root}, episode {episode}, {camera} at {timestamp:.4} s ({file}): {why}")]
    Frame {
        root: PathBuf,
        episode: u64,
        camera: String,
        timestamp: f64,
        file: PathBuf,
        why: String,
    },
}

/// The layouts read: how episodes find their files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// v3.0: files shared by many episodes, located through the episodes' metadata.
    Shared,
    /// v2.0 / v2.1: one data file and one video per episode, found from the path templates.
    PerEpisode,
}

/// One feature of `meta/info.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// `float32`, `int64`, `bool`, `string`, `image`, `video`, …
    pub dtype: String,
    pub shape: Vec<usize>,
    /// Per-dimension names where the dataset gives them (a list, or `{"axes": [...]}` and the
    /// like with one list).
    pub names: Option<Vec<String>>,
}

impl Feature {
    /// Values per row (the product of the shape).
    pub fn dim(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }

    pub fn is_camera(&self) -> bool {
        self.dtype == "video" || self.dtype == "image"
    }
}

/// An episode as the metadata describes it.
#[derive(Debug, Clone)]
pub struct EpisodeEntry {
    pub index: u64,
    pub length: usize,
    pub tasks: Vec<String>,
    data: PathBuf,
    /// Per video key (in [`Dataset::video_keys`] order): its file and where the episode starts
    /// in it, seconds.
    videos: Vec<(PathBuf, f64)>,
}

/// Some columns of an episode's rows, in frame order.
#[derive(Debug, Clone)]
pub struct EpisodeRows {
    /// The `timestamp` column, seconds from the episode's start.
    pub timestamps: Vec<f64>,
    /// Each asked-for column, `len × dim` values row after row.
    pub columns: Vec<Vec<f32>>,
}

/// An open dataset: its metadata, and the paths to read the rest from.
#[derive(Debug)]
pub struct Dataset {
    root: PathBuf,
    version: String,
    layout: Layout,
    fps: f64,
    features: BTreeMap<String, Feature>,
    video_keys: Vec<String>,
    episodes: Vec<EpisodeEntry>,
    identity: String,
}

/// Whether `path` is the root of a LeRobot dataset (it has `meta/info.json`).
pub fn is_dataset(path: &Path) -> bool {
    path.join("meta").join("info.json").is_file()
}

impl Dataset {
    /// Read the metadata of the dataset at `root`: `meta/info.json` and the episodes' index.
    pub fn open(root: &Path) -> Result<Dataset, LerobotError> {
        let info_path = root.join("meta").join("info.json");
        let meta_err = |path: &Path, why: String| LerobotError::Meta { path: path.to_owned(), why };
        let text = std::fs::read_to_string(&info_path).map_err(|e| {
            meta_err(&info_path, format!("{e}; a LeRobot dataset has meta/info.json"))
        })?;
        let info: Value =
            serde_json::from_str(&text).map_err(|e| meta_err(&info_path, e.to_string()))?;
        let field = |key: &str| {
            info.get(key).ok_or_else(|| meta_err(&info_path, format!("no \"{key}\" in it")))
        };
        let version = field("codebase_version")?.as_str().unwrap_or_default().to_owned();
        let layout = match version.as_str() {
            "v3.0" => Layout::Shared,
            "v2.0" | "v2.1" => Layout::PerEpisode,
            v => {
                return Err(meta_err(
                    &info_path,
                    format!("codebase_version {v:?}; mcr reads v3.0 and v2.1 (convert older ones with lerobot's own converters)"),
                ))
            }
        };
        let fps = field("fps")?
            .as_f64()
            .filter(|f| f.is_finite() && *f > 0.0)
            .ok_or_else(|| meta_err(&info_path, "\"fps\" is not a positive number".into()))?;
        let mut features = BTreeMap::new();
        for (name, f) in field("features")?
            .as_object()
            .ok_or_else(|| meta_err(&info_path, "\"features\" is not an object".into()))?
        {
            features.insert(
                name.clone(),
                parse_feature(f)
                    .map_err(|why| meta_err(&info_path, format!("feature {name}: {why}")))?,
            );
        }
        let template = |key: &str| -> Result<String, LerobotError> {
            Ok(field(key)?
                .as_str()
                .ok_or_else(|| meta_err(&info_path, format!("\"{key}\" is not a string")))?
                .to_owned())
        };
        let data_path = template("data_path")?;
        let video_keys: Vec<String> =
            features.iter().filter(|(_, f)| f.dtype == "video").map(|(k, _)| k.clone()).collect();
        let video_path =
            if video_keys.is_empty() { String::new() } else { template("video_path")? };
        let chunks_size = info.get("chunks_size").and_then(Value::as_u64).unwrap_or(1000).max(1);

        let mut hasher = Sha256::new();
        hasher.update(text.as_bytes());
        let episodes = match layout {
            Layout::Shared => {
                shared_episodes(root, &data_path, &video_path, &video_keys, &mut hasher)?
            }
            Layout::PerEpisode => per_episode_entries(
                root,
                &data_path,
                &video_path,
                &video_keys,
                chunks_size,
                &mut hasher,
            )?,
        };
        if episodes.is_empty() {
            return Err(meta_err(root, "the dataset lists no episodes".into()));
        }
        let identity = hasher.finalize().iter().map(|b| format!("{b:02x}")).collect();
        Ok(Dataset {
            root: root.to_owned(),
            version,
            layout,
            fps,
            features,
            video_keys,
            episodes,
            identity,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn version(&self) -> &str {
        &self.version
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }

    pub fn fps(&self) -> f64 {
        self.fps
    }

    pub fn episodes(&self) -> &[EpisodeEntry] {
        &self.episodes
    }

    /// sha256 over the metadata files (info.json and the episodes' index): what identifies the
    /// dataset without reading its terabytes.
    pub fn identity(&self) -> &str {
        &self.identity
    }

    pub fn features(&self) -> &BTreeMap<String, Feature> {
        &self.features
    }

    /// The feature `name`, or an error listing the ones of `kind` the dataset has.
    pub fn feature(&self, name: &str, cameras: bool) -> Result<&Feature, LerobotError> {
        match self.features.get(name) {
            Some(f) if f.is_camera() == cameras => Ok(f),
            _ => {
                let have: Vec<&str> = self
                    .features
                    .iter()
                    .filter(|(k, f)| {
                        f.is_camera() == cameras
                            && (cameras || (f.dtype.starts_with("float") && !is_bookkeeping(k)))
                    })
                    .map(|(k, _)| k.as_str())
                    .collect();
                Err(LerobotError::Meta {
                    path: self.root.join("meta").join("info.json"),
                    why: format!(
                        "no {} feature {name:?}; it has {}",
                        if cameras { "camera" } else { "numeric" },
                        if have.is_empty() { "none".to_owned() } else { have.join(", ") }
                    ),
                })
            }
        }
    }

    /// The numeric columns `columns` (and the timestamps) of `episode` (a position in
    /// [`Dataset::episodes`]), checked: one row per frame, frame indices 0‥length, finite values.
    pub fn rows(&self, episode: usize, columns: &[&str]) -> Result<EpisodeRows, LerobotError> {
        let entry = &self.episodes[episode];
        let bad = |why: String| LerobotError::Episode {
            root: self.root.clone(),
            episode: entry.index,
            why,
        };
        let mut wanted = vec!["episode_index", "frame_index", "timestamp"];
        wanted.extend_from_slice(columns);
        let batches = read_episode_batches(&entry.data, entry.index, &wanted)
            .map_err(|why| bad(format!("{}: {why}", entry.data.display())))?;
        let mut frame_index = Vec::new();
        let mut timestamps = Vec::new();
        let mut values: Vec<Vec<f32>> = vec![Vec::new(); columns.len()];
        for batch in &batches {
            let episodes =
                i64_values(column(batch, "episode_index").map_err(&bad)?).map_err(&bad)?;
            let keep: Vec<bool> = episodes.iter().map(|&e| e == entry.index as i64).collect();
            let take = |v: Vec<i64>| v.into_iter().zip(&keep).filter(|(_, k)| **k).map(|(x, _)| x);
            frame_index.extend(take(
                i64_values(column(batch, "frame_index").map_err(&bad)?).map_err(&bad)?,
            ));
            let ts = f32_rows(column(batch, "timestamp").map_err(&bad)?, 1)
                .map_err(|why| bad(format!("timestamp: {why}")))?;
            timestamps
                .extend(ts.iter().zip(&keep).filter(|(_, k)| **k).map(|(t, _)| f64::from(*t)));
            for (out, name) in values.iter_mut().zip(columns) {
                let dim = self.feature(name, false)?.dim();
                let rows = f32_rows(column(batch, name).map_err(&bad)?, dim)
                    .map_err(|why| bad(format!("{name}: {why}")))?;
                for (row, k) in rows.chunks_exact(dim).zip(&keep) {
                    if *k {
                        out.extend_from_slice(row);
                    }
                }
            }
        }
        if frame_index.len() != entry.length {
            return Err(bad(format!(
                "{} rows in {}, but the metadata says {} frames",
                frame_index.len(),
                entry.data.display(),
                entry.length
            )));
        }
        // Rows are written in frame order; a file that is not is put in order, not trusted blindly.
        let mut order: Vec<usize> = (0..frame_index.len()).collect();
        order.sort_by_key(|&i| frame_index[i]);
        if order.iter().enumerate().any(|(want, &i)| frame_index[i] != want as i64) {
            return Err(bad("its frame_index column is not 0, 1, 2, … without gaps".into()));
        }
        let timestamps: Vec<f64> = order.iter().map(|&i| timestamps[i]).collect();
        if let Some(f) = timestamps.iter().position(|t| !t.is_finite()) {
            return Err(bad(format!("its timestamp at frame {f} is not a number")));
        }
        let columns = values
            .into_iter()
            .zip(columns)
            .map(|(v, name)| {
                let dim = v.len() / entry.length.max(1);
                if let Some(row) =
                    v.chunks_exact(dim.max(1)).position(|r| r.iter().any(|x| !x.is_finite()))
                {
                    return Err(bad(format!(
                        "{name} holds NaN or infinite values at frame {}",
                        frame_index[row]
                    )));
                }
                Ok(order.iter().flat_map(|&i| v[i * dim..(i + 1) * dim].iter().copied()).collect())
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(EpisodeRows { timestamps, columns })
    }

    /// The frames of `camera` at the given positions of `episode`, whose rows (for their
    /// timestamps) are `rows`: decoded from the video by timestamp, or from the image column.
    pub fn frames(
        &self,
        episode: usize,
        camera: &str,
        rows: &EpisodeRows,
        positions: &[usize],
    ) -> Result<Vec<PackedRgb>, LerobotError> {
        let entry = &self.episodes[episode];
        let feature = self.feature(camera, true)?;
        let frame_err = |timestamp: f64, file: &Path, why: String| LerobotError::Frame {
            root: self.root.clone(),
            episode: entry.index,
            camera: camera.to_owned(),
            timestamp,
            file: file.to_owned(),
            why,
        };
        if let Some(k) = self.video_keys.iter().position(|v| v == camera) {
            let (file, from) = &entry.videos[k];
            let queries: Vec<f64> = positions.iter().map(|&p| from + rows.timestamps[p]).collect();
            let frames = video::frames_at(file, &queries).map_err(|e| {
                let at = match &e {
                    video::VideoError::Missing { timestamp, .. } => *timestamp,
                    _ => queries.iter().copied().fold(f64::INFINITY, f64::min),
                };
                frame_err(at - from, file, e.to_string())
            })?;
            return check_size(frames, feature, |f| {
                frame_err(rows.timestamps[positions[f]], file, "".into())
            });
        }
        let batches = read_episode_batches(
            &entry.data,
            entry.index,
            &["episode_index", "frame_index", camera],
        )
        .map_err(|why| frame_err(0.0, &entry.data, why))?;
        let mut by_frame: BTreeMap<i64, Vec<u8>> = BTreeMap::new();
        let wanted: std::collections::BTreeSet<i64> = positions.iter().map(|&p| p as i64).collect();
        for batch in &batches {
            let bad = |why: String| frame_err(0.0, &entry.data, why);
            let episodes = i64_values(column(batch, "episode_index").map_err(bad)?).map_err(bad)?;
            let frames = i64_values(column(batch, "frame_index").map_err(bad)?).map_err(bad)?;
            let images =
                image_bytes(column(batch, camera).map_err(bad)?, &self.root).map_err(bad)?;
            for ((e, f), image) in episodes.into_iter().zip(frames).zip(images) {
                if e == entry.index as i64 && wanted.contains(&f) {
                    by_frame.insert(f, image);
                }
            }
        }
        let (h, w) = image_size(feature);
        let frames = positions
            .iter()
            .map(|&p| {
                let ts = rows.timestamps[p];
                let bytes = by_frame.get(&(p as i64)).ok_or_else(|| {
                    frame_err(ts, &entry.data, "no image in the data file for this frame".into())
                })?;
                let format = image::guess_format(bytes)
                    .map_err(|e| frame_err(ts, &entry.data, e.to_string()))?;
                let img = crate::policy::preprocess::decode_bounded(
                    bytes,
                    format,
                    w.max(1) * 2,
                    h.max(1) * 2,
                )
                .map_err(|e| frame_err(ts, &entry.data, e.to_string()))?
                .to_rgb8();
                Ok(PackedRgb { width: img.width(), height: img.height(), rgb: img.into_raw() })
            })
            .collect::<Result<Vec<_>, LerobotError>>()?;
        check_size(frames, feature, |f| {
            frame_err(rows.timestamps[positions[f]], &entry.data, String::new())
        })
    }

    /// The dataset-wide mean, standard deviation and count of `name`: `meta/stats.json` where
    /// there is one, else the per-episode statistics of `meta/episodes_stats.jsonl` pooled.
    pub fn stats(&self, name: &str) -> Result<Moments, LerobotError> {
        let meta = self.root.join("meta");
        let dim = self.feature(name, false)?.dim();
        let stats_path = meta.join("stats.json");
        let missing = |path: &Path, why: String| LerobotError::Meta { path: path.to_owned(), why };
        if let Ok(text) = std::fs::read_to_string(&stats_path) {
            let v: Value =
                serde_json::from_str(&text).map_err(|e| missing(&stats_path, e.to_string()))?;
            let s = v
                .get(name)
                .ok_or_else(|| missing(&stats_path, format!("no statistics of {name}")))?;
            return feature_stats(s, dim)
                .map_err(|why| missing(&stats_path, format!("{name}: {why}")));
        }
        let path = meta.join("episodes_stats.jsonl");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            missing(&path, format!("{e}; neither meta/stats.json nor this, so no statistics"))
        })?;
        let mut pooled: Option<Moments> = None;
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let v: Value = serde_json::from_str(line).map_err(|e| missing(&path, e.to_string()))?;
            let s = v.get("stats").and_then(|s| s.get(name)).ok_or_else(|| {
                missing(&path, format!("an episode without statistics of {name}"))
            })?;
            let m =
                feature_stats(s, dim).map_err(|why| missing(&path, format!("{name}: {why}")))?;
            pooled = Some(match pooled {
                None => m,
                Some(p) => p.pool(&m),
            });
        }
        pooled.ok_or_else(|| missing(&path, "no episodes".into()))
    }
}

/// A feature's per-dimension mean and (population) standard deviation over `count` rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Moments {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: f64,
}

impl Moments {
    /// Of `rows`, `dim` values each.
    pub fn of(rows: &[f32], dim: usize) -> Moments {
        let n = (rows.len() / dim.max(1)) as f64;
        let mut mean = vec![0f64; dim];
        for r in rows.chunks_exact(dim) {
            for (m, x) in mean.iter_mut().zip(r) {
                *m += f64::from(*x) / n.max(1.0);
            }
        }
        let mut var = vec![0f64; dim];
        for r in rows.chunks_exact(dim) {
            for ((v, x), m) in var.iter_mut().zip(r).zip(&mean) {
                *v += (f64::from(*x) - m).powi(2) / n.max(1.0);
            }
        }
        Moments { mean, std: var.into_iter().map(f64::sqrt).collect(), count: n }
    }

    /// Two groups' moments as the union's.
    pub fn pool(&self, other: &Moments) -> Moments {
        let (a, b) = (self, other);
        let n = a.count + b.count;
        let mean: Vec<f64> = a
            .mean
            .iter()
            .zip(&b.mean)
            .map(|(x, y)| (x * a.count + y * b.count) / n.max(1.0))
            .collect();
        let std = (0..mean.len())
            .map(|i| {
                let second = a.count * (a.std[i].powi(2) + a.mean[i].powi(2))
                    + b.count * (b.std[i].powi(2) + b.mean[i].powi(2));
                (second / n.max(1.0) - mean[i].powi(2)).max(0.0).sqrt()
            })
            .collect();
        Moments { mean, std, count: n }
    }
}

fn feature_stats(s: &Value, dim: usize) -> Result<Moments, String> {
    let list = |key: &str| -> Result<Vec<f64>, String> {
        let v: Vec<f64> = s
            .get(key)
            .and_then(Value::as_array)
            .ok_or(format!("no {key}"))?
            .iter()
            .map(|x| {
                x.as_f64().filter(|x| x.is_finite()).ok_or(format!("{key} holds a non-number"))
            })
            .collect::<Result<_, _>>()?;
        if v.len() != dim {
            return Err(format!("{key} has {} values for {dim} dimensions", v.len()));
        }
        Ok(v)
    };
    let count = s
        .get("count")
        .and_then(Value::as_array)
        .and_then(|c| c.first())
        .and_then(Value::as_f64)
        .unwrap_or(1.0);
    Ok(Moments { mean: list("mean")?, std: list("std")?, count })
}

fn is_bookkeeping(name: &str) -> bool {
    matches!(name, "timestamp" | "frame_index" | "episode_index" | "index" | "task_index")
}

fn image_size(feature: &Feature) -> (u32, u32) {
    let dim = |i: usize| feature.shape.get(i).copied().unwrap_or(0) as u32;
    // LeRobot writes camera shapes as [height, width, channels]; a few datasets put channels first.
    if feature.shape.first() == Some(&3) && feature.shape.len() == 3 {
        (dim(1), dim(2))
    } else {
        (dim(0), dim(1))
    }
}

/// Frames whose size is not the feature's are refused: the wrong stream, or a damaged file.
fn check_size(
    frames: Vec<PackedRgb>,
    feature: &Feature,
    err: impl Fn(usize) -> LerobotError,
) -> Result<Vec<PackedRgb>, LerobotError> {
    let (h, w) = image_size(feature);
    if let Some(i) = frames.iter().position(|f| (f.height, f.width) != (h, w)) {
        let mut e = err(i);
        if let LerobotError::Frame { why, .. } = &mut e {
            *why = format!(
                "the frame is {}x{}, the feature says {w}x{h}",
                frames[i].width, frames[i].height
            );
        }
        return Err(e);
    }
    Ok(frames)
}

fn parse_feature(f: &Value) -> Result<Feature, String> {
    let dtype = f.get("dtype").and_then(Value::as_str).ok_or("no dtype")?.to_owned();
    let shape = f
        .get("shape")
        .and_then(Value::as_array)
        .ok_or("no shape")?
        .iter()
        .map(|d| d.as_u64().map(|d| d as usize).ok_or("a shape entry is not a count"))
        .collect::<Result<Vec<_>, _>>()?;
    let strings = |v: &Value| -> Option<Vec<String>> {
        v.as_array()?.iter().map(|s| s.as_str().map(str::to_owned)).collect()
    };
    let names = match f.get("names") {
        Some(v @ Value::Array(_)) => strings(v),
        // {"axes": [...]} (DROID), {"motors": [...]} (ALOHA): one list under one key.
        Some(Value::Object(m)) if m.len() == 1 => m.values().next().and_then(strings),
        _ => None,
    };
    Ok(Feature { dtype, shape, names })
}

fn column<'a>(batch: &'a RecordBatch, name: &str) -> Result<&'a dyn Array, String> {
    batch.column_by_name(name).map(|c| c.as_ref()).ok_or_else(|| format!("no column {name:?}"))
}

/// Expand a LeRobot path template (`{name}` and `{name:03d}` fields) with `values`.
fn expand(template: &str, values: &[(&str, &str)], ints: &[(&str, u64)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close =
            rest[open..].find('}').ok_or_else(|| format!("unclosed {{ in {template:?}"))? + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        if let Some((_, v)) = values.iter().find(|(n, _)| *n == name) {
            out.push_str(v);
        } else if let Some((_, v)) = ints.iter().find(|(n, _)| *n == name) {
            let width: usize =
                spec.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0);
            out.push_str(&format!("{v:0width$}"));
        } else {
            return Err(format!("{template:?} names {{{name}}}, which mcr does not know"));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// v3.0: every `meta/episodes/chunk-*/file-*.parquet`, read for the columns that locate files.
fn shared_episodes(
    root: &Path,
    data_path: &str,
    video_path: &str,
    video_keys: &[String],
    hasher: &mut Sha256,
) -> Result<Vec<EpisodeEntry>, LerobotError> {
    let dir = root.join("meta").join("episodes");
    let meta_err = |path: &Path, why: String| LerobotError::Meta { path: path.to_owned(), why };
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(&dir)
        .map_err(|e| meta_err(&dir, format!("{e}; a v3.0 dataset lists its episodes here")))?;
    for chunk in chunks.filter_map(Result::ok) {
        if let Ok(inner) = std::fs::read_dir(chunk.path()) {
            files.extend(
                inner
                    .filter_map(Result::ok)
                    .map(|e| e.path())
                    .filter(|p| p.extension().is_some_and(|x| x == "parquet")),
            );
        }
    }
    files.sort();
    let mut columns = vec![
        "episode_index".to_owned(),
        "length".to_owned(),
        "tasks".to_owned(),
        "data/chunk_index".to_owned(),
        "data/file_index".to_owned(),
    ];
    for key in video_keys {
        for c in ["chunk_index", "file_index", "from_timestamp"] {
            columns.push(format!("videos/{key}/{c}"));
        }
    }
    let mut episodes = Vec::new();
    for path in &files {
        let bad = |why: String| meta_err(path, why);
        hasher.update(std::fs::read(path).map_err(|e| bad(e.to_string()))?);
        let names: Vec<&str> = columns.iter().map(String::as_str).collect();
        for batch in read_batches(path, &names, None).map_err(&bad)? {
            let ints = |name: &str| i64_values(column(&batch, name)?);
            let index = ints("episode_index").map_err(&bad)?;
            let length = ints("length").map_err(&bad)?;
            let tasks = string_lists(column(&batch, "tasks").map_err(&bad)?).map_err(&bad)?;
            let data_chunk = ints("data/chunk_index").map_err(&bad)?;
            let data_file = ints("data/file_index").map_err(&bad)?;
            let mut video_cols = Vec::new();
            for key in video_keys {
                let chunk = ints(&format!("videos/{key}/chunk_index")).map_err(&bad)?;
                let file = ints(&format!("videos/{key}/file_index")).map_err(&bad)?;
                let from = f32_or_f64(
                    column(&batch, &format!("videos/{key}/from_timestamp")).map_err(&bad)?,
                )
                .map_err(&bad)?;
                video_cols.push((key, chunk, file, from));
            }
            for row in 0..batch.num_rows() {
                let located = |template: &str, chunk: i64, file: i64, key: &str| {
                    expand(
                        template,
                        &[("video_key", key)],
                        &[("chunk_index", chunk as u64), ("file_index", file as u64)],
                    )
                    .map(|p| root.join(p))
                };
                let videos = video_cols
                    .iter()
                    .map(|(key, chunk, file, from)| {
                        Ok((located(video_path, chunk[row], file[row], key)?, from[row]))
                    })
                    .collect::<Result<Vec<_>, String>>()
                    .map_err(&bad)?;
                episodes.push(EpisodeEntry {
                    index: u64::try_from(index[row])
                        .map_err(|_| bad("a negative episode_index".into()))?,
                    length: usize::try_from(length[row])
                        .map_err(|_| bad("a negative length".into()))?,
                    tasks: tasks[row].clone(),
                    data: located(data_path, data_chunk[row], data_file[row], "").map_err(&bad)?,
                    videos,
                });
            }
        }
    }
    episodes.sort_by_key(|e| e.index);
    Ok(episodes)
}

/// v2.x: `meta/episodes.jsonl`, one line per episode, files found from the templates.
fn per_episode_entries(
    root: &Path,
    data_path: &str,
    video_path: &str,
    video_keys: &[String],
    chunks_size: u64,
    hasher: &mut Sha256,
) -> Result<Vec<EpisodeEntry>, LerobotError> {
    let path = root.join("meta").join("episodes.jsonl");
    let bad = |why: String| LerobotError::Meta { path: path.clone(), why };
    let text = std::fs::read_to_string(&path)
        .map_err(|e| bad(format!("{e}; a v2.1 dataset lists its episodes here")))?;
    hasher.update(text.as_bytes());
    let mut episodes = Vec::new();
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: Value =
            serde_json::from_str(line).map_err(|e| bad(format!("line {}: {e}", n + 1)))?;
        let int = |key: &str| {
            v.get(key)
                .and_then(Value::as_u64)
                .ok_or_else(|| bad(format!("line {}: no {key}", n + 1)))
        };
        let index = int("episode_index")?;
        let chunk = index / chunks_size;
        let ints = [("episode_chunk", chunk), ("episode_index", index)];
        let data = root.join(expand(data_path, &[], &ints).map_err(&bad)?);
        let videos = video_keys
            .iter()
            .map(|key| Ok((root.join(expand(video_path, &[("video_key", key)], &ints)?), 0.0)))
            .collect::<Result<Vec<_>, String>>()
            .map_err(&bad)?;
        let tasks = v
            .get("tasks")
            .and_then(Value::as_array)
            .map(|t| t.iter().filter_map(Value::as_str).map(str::to_owned).collect())
            .unwrap_or_default();
        episodes.push(EpisodeEntry { index, length: int("length")? as usize, tasks, data, videos });
    }
    episodes.sort_by_key(|e| e.index);
    Ok(episodes)
}

fn f32_or_f64(array: &dyn Array) -> Result<Vec<f64>, String> {
    Ok(f32_rows(array, 1)?.into_iter().map(f64::from).collect())
}

/// The columns `names` of `path`, from the row groups given (all by default).
fn read_batches(
    path: &Path,
    names: &[&str],
    row_groups: Option<Vec<usize>>,
) -> Result<Vec<RecordBatch>, String> {
    let file = File::open(path).map_err(|e| e.to_string())?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| format!("not a readable parquet file: {e}"))?;
    let schema = builder.schema().clone();
    let roots = names
        .iter()
        .map(|n| schema.index_of(n).map_err(|_| format!("no column {n:?}")))
        .collect::<Result<Vec<_>, _>>()?;
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let mut builder = builder.with_projection(mask);
    if let Some(groups) = row_groups {
        builder = builder.with_row_groups(groups);
    }
    builder
        .build()
        .map_err(|e| e.to_string())?
        .map(|b| b.map_err(|e| format!("damaged: {e}")))
        .collect()
}

/// The rows of `episode` in a data file: only the row groups whose `episode_index` statistics
/// can hold it are read (LeRobot writes a row group per episode).
fn read_episode_batches(
    path: &Path,
    episode: u64,
    names: &[&str],
) -> Result<Vec<RecordBatch>, String> {
    let file = File::open(path).map_err(|e| e.to_string())?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| format!("not a readable parquet file: {e}"))?;
    let meta = builder.metadata().clone();
    let column =
        builder.parquet_schema().columns().iter().position(|c| c.name() == "episode_index");
    let groups: Vec<usize> = (0..meta.num_row_groups())
        .filter(|&g| {
            let Some(c) = column else { return true };
            match meta.row_group(g).column(c).statistics() {
                Some(Statistics::Int64(s)) => match (s.min_opt(), s.max_opt()) {
                    (Some(lo), Some(hi)) => (*lo..=*hi).contains(&(episode as i64)),
                    _ => true,
                },
                _ => true,
            }
        })
        .collect();
    if groups.is_empty() {
        return Err(format!("no rows of episode {episode} in it"));
    }
    drop(builder);
    read_batches(path, names, Some(groups))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_expand_as_python_formats_them() {
        let t = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
        assert_eq!(
            expand(
                t,
                &[("video_key", "observation.images.top")],
                &[("chunk_index", 2), ("file_index", 17)]
            )
            .unwrap(),
            "videos/observation.images.top/chunk-002/file-017.mp4"
        );
        let t = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        assert_eq!(
            expand(t, &[], &[("episode_chunk", 0), ("episode_index", 42)]).unwrap(),
            "data/chunk-000/episode_000042.parquet"
        );
        assert!(expand("{camera}.mp4", &[], &[]).unwrap_err().contains("camera"));
    }

    #[test]
    fn pooled_statistics_are_those_of_the_union() {
        let a = [1.0, 2.0, 3.0, 4.0, -1.0, 0.5];
        let b = [10.0, 12.0, 7.0, 7.5];
        let pooled = Moments::of(&a, 2).pool(&Moments::of(&b, 2));
        let all = Moments::of(&[a.as_slice(), b.as_slice()].concat(), 2);
        assert!((pooled.count - 5.0).abs() < 1e-12);
        for i in 0..2 {
            assert!((pooled.mean[i] - all.mean[i]).abs() < 1e-12);
            assert!((pooled.std[i] - all.std[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn names_come_as_a_list_or_one_list_under_a_key() {
        let f = parse_feature(
            &serde_json::json!({"dtype": "float32", "shape": [2], "names": {"axes": ["x", "y"]}}),
        )
        .unwrap();
        assert_eq!(f.names.as_deref(), Some(["x".to_owned(), "y".to_owned()].as_slice()));
        let f = parse_feature(
            &serde_json::json!({"dtype": "float32", "shape": [2], "names": ["a", "b"]}),
        )
        .unwrap();
        assert_eq!(f.names.unwrap(), ["a", "b"]);
        let f =
            parse_feature(&serde_json::json!({"dtype": "float32", "shape": [3, 2], "names": null}))
                .unwrap();
        assert_eq!((f.dim(), f.names), (6, None));
    }
}
