//! LeRobot datasets from mcr episodes (`mcr export --format lerobot`): the v3.0 layout that the
//! `lerobot` package (0.4 on PyPI) loads with `LeRobotDataset`, so ACT, diffusion policy and the
//! tools that read LeRobot datasets (rerun, openpi, GR00T) train on mcr's demos.
//!
//! What is written: `meta/info.json` (fps, features with per-dimension names), `meta/stats.json`
//! (min, max, mean, std, count and the q01…q99 quantiles LeRobot's normalisers read; exact, not
//! LeRobot's histogram estimate), `meta/tasks.parquet`, `meta/episodes/…parquet` (one row per
//! episode: length, frame range, data file, source file, seed) and `data/…parquet` (one row per
//! control step, a row group per episode). The camera is an image feature: the recorded JPEG
//! bytes as they are (raw recordings become PNG, lossless), so the export adds no loss.
//!
//! The rows are exactly the pairing `mcr train` learns from ([`Episode::steps`]): each recorded
//! action with the newest frame and joint state logged at or before it. Their timestamps are
//! `frame_index / fps`, the control-rate grid, never the recorder's wall-clock log times: LeRobot
//! looks frames up by timestamp within 1e-4 s of that grid, and jittered log times are what
//! makes its "timestamps violate the tolerance" errors. A control step that came late keeps its
//! row (no recorded action is dropped or invented); the export counts them and says so.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int64Array,
    LargeStringArray, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use image::ImageEncoder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Value};

use crate::policy::preprocess::to_packed_rgb;
use crate::record::{read_meta, Episode, RecordError, ACTION_LABEL};
use crate::spaces::{ACTION_DIM, PROPRIO_DIM, PROPRIO_NAMES};

/// The dataset format version written (`lerobot.datasets.lerobot_dataset.CODEBASE_VERSION`).
pub const CODEBASE_VERSION: &str = "v3.0";
/// LeRobot's defaults: files per chunk folder, and the size at which a data file is closed.
const CHUNKS_SIZE: usize = 1000;
const DATA_FILE_MB: usize = 100;
const QUANTILES: [(&str, f64); 5] =
    [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];

/// How the dataset names what mcr recorded.
#[derive(Debug, Clone)]
pub struct LerobotOptions {
    /// The camera's frames become `observation.images.<camera>`.
    pub camera: String,
    /// `robot_type` in `meta/info.json`.
    pub robot_type: String,
}

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LerobotSummary {
    pub out: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub fps: u32,
    pub tasks: Vec<String>,
    pub data_files: usize,
    /// `next.success` is written only when every episode has a verdict.
    pub success_column: bool,
    /// Control steps logged more than 1.5 periods after the one before (an overrun on the
    /// robot): their rows are 1/fps apart in the dataset all the same.
    pub late_steps: usize,
}

/// Export `files` (mcr episodes) as one LeRobot dataset in `out`, which must not exist or be
/// empty. The dataset is built in `<out>.part` and renamed into place only when complete.
/// `progress` is called after each episode.
pub fn export_lerobot(
    files: &[PathBuf],
    out: &Path,
    options: &LerobotOptions,
    mut progress: impl FnMut(&Path),
) -> Result<LerobotSummary, RecordError> {
    let camera = &options.camera;
    if camera.is_empty() || camera.contains('/') {
        return Err(RecordError::Content {
            path: out.to_owned(),
            why: format!("camera name {camera:?} must be non-empty and without '/' (LeRobot feature names cannot hold one)"),
        });
    }
    if std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_some()) {
        return Err(RecordError::Content {
            path: out.to_owned(),
            why: "the folder exists and is not empty; export into a new folder".into(),
        });
    }
    let plan = Plan::of(files)?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let part = out.with_file_name(format!("{name}.part"));
    let _ = std::fs::remove_dir_all(&part);
    let written = write_dataset(files, &part, &plan, options, &mut progress);
    let (frames, data_files, late_steps) = match written {
        Ok(w) => w,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&part);
            return Err(e);
        }
    };
    if std::fs::read_dir(out).is_ok() {
        std::fs::remove_dir(out)
            .map_err(|cause| RecordError::Create { path: out.to_owned(), cause })?;
    }
    std::fs::rename(&part, out)
        .map_err(|cause| RecordError::Create { path: out.to_owned(), cause })?;
    Ok(LerobotSummary {
        out: out.to_owned(),
        episodes: files.len(),
        frames,
        fps: plan.fps,
        tasks: plan.tasks,
        data_files,
        success_column: plan.success_column,
        late_steps,
    })
}

/// The whole dataset into `part`; returns the frames, data files and late steps written.
fn write_dataset(
    files: &[PathBuf],
    part: &Path,
    plan: &Plan,
    options: &LerobotOptions,
    progress: &mut impl FnMut(&Path),
) -> Result<(usize, usize, usize), RecordError> {
    let camera = &options.camera;
    let mut data = DataFiles::new(part);
    let mut stats = Stats::default();
    let mut episodes = EpisodeRows::default();
    let mut size = None;
    let mut late_steps = 0;
    for (episode_index, file) in files.iter().enumerate() {
        let episode = Episode::open(file)?;
        episode.require_whole()?;
        let rows = Rows::of(&episode, &mut size, plan.fps)?;
        late_steps += rows.late;
        let from = stats.frames;
        let task_index = plan.task_index(&episode.meta.task);
        let batch = rows
            .batch(plan, camera, episode_index, from, task_index, episode.meta.success)
            .map_err(|e| arrow_error(part, e))?;
        stats.add(&rows, &batch);
        let (chunk, file_index) = data.write(&batch, rows.bytes)?;
        episodes.push(EpisodeRow {
            index: episode_index,
            task: episode.meta.task.clone(),
            length: rows.len(),
            chunk,
            file: file_index,
            from,
            source: file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            seed: episode.meta.seed,
        });
        progress(file);
    }
    let data_files = data.finish()?;
    let (height, width) = size.unwrap_or_default();
    let features = plan.features(camera, height, width);
    write_parquet(
        &part.join("meta/episodes/chunk-000/file-000.parquet"),
        episodes.batch().map_err(|e| arrow_error(part, e))?,
    )?;
    write_parquet(
        &part.join("meta/tasks.parquet"),
        tasks_batch(&plan.tasks).map_err(|e| arrow_error(part, e))?,
    )?;
    let info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": options.robot_type,
        "total_episodes": files.len(),
        "total_frames": stats.frames,
        "total_tasks": plan.tasks.len(),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": 200,
        "fps": plan.fps,
        "splits": {"train": format!("0:{}", files.len())},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null,
        "features": features,
    });
    write_json(&part.join("meta/info.json"), &info)?;
    write_json(&part.join("meta/stats.json"), &stats.json(camera))?;
    Ok((stats.frames, data_files, late_steps))
}

fn arrow_error(part: &Path, e: impl std::fmt::Display) -> RecordError {
    RecordError::Content {
        path: part.to_owned(),
        why: format!("building the dataset's columns: {e}"),
    }
}

/// What holds for the whole dataset, read from every episode's metadata before any is written.
struct Plan {
    fps: u32,
    /// In order of first appearance; a task's index is its place here.
    tasks: Vec<String>,
    success_column: bool,
}

impl Plan {
    fn of(files: &[PathBuf]) -> Result<Plan, RecordError> {
        let mut fps = None;
        let mut tasks: Vec<String> = Vec::new();
        let mut success_column = true;
        for file in files {
            let meta = read_meta(file)?;
            let rate = meta.control_rate_hz;
            if !(rate >= 1.0 && rate.fract() == 0.0 && rate <= 1000.0) {
                return Err(RecordError::Content {
                    path: file.clone(),
                    why: format!("control rate {rate} Hz is not a whole number of frames per second, which LeRobot's fps must be"),
                });
            }
            let rate = rate as u32;
            match fps {
                None => fps = Some((rate, file.clone())),
                Some((f, ref first)) if f != rate => {
                    return Err(RecordError::Content {
                        path: file.clone(),
                        why: format!("recorded at {rate} Hz, but {} at {f} Hz; one dataset has one fps, so export them apart", first.display()),
                    })
                }
                Some(_) => {}
            }
            if !tasks.contains(&meta.task) {
                tasks.push(meta.task.clone());
            }
            success_column &= meta.success.is_some();
        }
        let Some((fps, _)) = fps else {
            return Err(RecordError::Content {
                path: PathBuf::new(),
                why: "no episodes to export".into(),
            });
        };
        if !success_column {
            tracing::warn!(
                "some episodes have no verdict, so the dataset has no next.success column"
            );
        }
        Ok(Plan { fps, tasks, success_column })
    }

    fn task_index(&self, task: &str) -> usize {
        self.tasks.iter().position(|t| t == task).unwrap_or_default()
    }

    /// The features of `meta/info.json`, in the data files' column order.
    fn features(&self, camera: &str, height: u32, width: u32) -> Value {
        let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
        let mut f = serde_json::Map::new();
        f.insert(
            "observation.state".into(),
            json!({"dtype": "float32", "shape": [PROPRIO_DIM], "names": PROPRIO_NAMES}),
        );
        f.insert("action".into(), json!({"dtype": "float32", "shape": [ACTION_DIM], "names": ACTION_LABEL.split(',').collect::<Vec<_>>()}));
        f.insert(image_key(camera), json!({"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channels"]}));
        if self.success_column {
            f.insert("next.success".into(), scalar("bool"));
        }
        f.insert("next.done".into(), scalar("bool"));
        f.insert("timestamp".into(), scalar("float32"));
        for key in ["frame_index", "episode_index", "index", "task_index"] {
            f.insert(key.into(), scalar("int64"));
        }
        Value::Object(f)
    }
}

fn image_key(camera: &str) -> String {
    format!("observation.images.{camera}")
}

/// One episode's rows, before they become columns.
struct Rows {
    states: Vec<[f32; PROPRIO_DIM]>,
    actions: Vec<[f32; ACTION_DIM]>,
    /// The frame as stored (JPEG as recorded, or PNG) and its file name.
    images: Vec<(Vec<u8>, &'static str)>,
    /// Per channel, how many pixels of the rows' frames have each value.
    histogram: [[u64; 256]; 3],
    late: usize,
    bytes: usize,
}

impl Rows {
    fn of(episode: &Episode, size: &mut Option<(u32, u32)>, fps: u32) -> Result<Rows, RecordError> {
        let steps = episode.steps()?;
        let jpegs = episode.jpeg_frames()?;
        let content = |why: String| RecordError::Content { path: episode.path.clone(), why };
        let period_ns = 1e9 / f64::from(fps);
        let late = steps
            .windows(2)
            .filter(|w| (w[1].log_ns - w[0].log_ns) as f64 > 1.5 * period_ns)
            .count();
        if late > 0 {
            tracing::warn!(
                "{}: {late} control steps came more than 1.5 periods after the one before; their rows are 1/fps apart all the same",
                episode.path.display()
            );
        }
        let mut rows = Rows {
            states: Vec::new(),
            actions: Vec::new(),
            images: Vec::new(),
            histogram: [[0; 256]; 3],
            late,
            bytes: 0,
        };
        for step in &steps {
            let frame = &step.image;
            match *size {
                None => *size = Some((frame.height, frame.width)),
                Some((h, w)) if (h, w) != (frame.height, frame.width) => {
                    return Err(content(format!(
                        "its frames are {}x{}, the dataset's first episode's {w}x{h}; one image feature has one shape",
                        frame.width, frame.height
                    )))
                }
                Some(_) => {}
            }
            let rgb = to_packed_rgb(frame).map_err(|e| {
                content(format!("the frame logged at {} ns: {e}", step.image_log_ns))
            })?;
            for px in rgb.chunks_exact(3) {
                for (c, &v) in px.iter().enumerate() {
                    rows.histogram[c][usize::from(v)] += 1;
                }
            }
            let image = match jpegs.get(&step.image_log_ns) {
                Some(jpeg) => (jpeg.clone(), "jpg"),
                None => {
                    let mut png = Vec::new();
                    image::codecs::png::PngEncoder::new(&mut png)
                        .write_image(
                            &rgb,
                            frame.width,
                            frame.height,
                            image::ExtendedColorType::Rgb8,
                        )
                        .map_err(|e| {
                            content(format!(
                                "PNG-encoding the frame logged at {} ns: {e}",
                                step.image_log_ns
                            ))
                        })?;
                    (png, "png")
                }
            };
            rows.bytes += image.0.len() + 4 * (PROPRIO_DIM + ACTION_DIM) + 64;
            rows.images.push(image);
            rows.states.push(step.proprio.to_vector());
            rows.actions.push(step.action.to_vector());
        }
        Ok(rows)
    }

    fn len(&self) -> usize {
        self.states.len()
    }

    /// The data file's columns for this episode; its global frame indices start at `from`.
    fn batch(
        &self,
        plan: &Plan,
        camera: &str,
        episode: usize,
        from: usize,
        task: usize,
        success: Option<bool>,
    ) -> Result<RecordBatch, arrow_schema::ArrowError> {
        let n = self.len();
        let last = |i: usize| i + 1 == n;
        let image_fields = Fields::from(vec![
            Field::new("bytes", DataType::Binary, true),
            Field::new("path", DataType::Utf8, true),
        ]);
        let images = StructArray::try_new(
            image_fields,
            vec![
                Arc::new(BinaryArray::from_vec(
                    self.images.iter().map(|(b, _)| b.as_slice()).collect(),
                )) as ArrayRef,
                Arc::new(StringArray::from_iter_values(
                    self.images
                        .iter()
                        .enumerate()
                        .map(|(i, (_, ext))| format!("episode-{episode:06}/frame-{i:06}.{ext}")),
                )),
            ],
            None,
        )?;
        let index = |f: &dyn Fn(usize) -> usize| {
            Arc::new(Int64Array::from_iter_values((0..n).map(|i| f(i) as i64))) as ArrayRef
        };
        let key = image_key(camera);
        let mut columns: Vec<(&str, ArrayRef)> = vec![
            ("observation.state", fixed_list(&self.states)?),
            ("action", fixed_list(&self.actions)?),
            (key.as_str(), Arc::new(images)),
        ];
        if plan.success_column {
            columns.push((
                "next.success",
                Arc::new(BooleanArray::from_iter(
                    (0..n).map(|i| Some(last(i) && success == Some(true))),
                )),
            ));
        }
        columns
            .push(("next.done", Arc::new(BooleanArray::from_iter((0..n).map(|i| Some(last(i)))))));
        columns.push((
            "timestamp",
            Arc::new(Float32Array::from_iter_values(
                (0..n).map(|i| (i as f64 / f64::from(plan.fps)) as f32),
            )),
        ));
        columns.push(("frame_index", index(&|i| i)));
        columns.push(("episode_index", index(&|_| episode)));
        columns.push(("index", index(&|i| from + i)));
        columns.push(("task_index", index(&|_| task)));
        let fields: Vec<Field> = columns
            .iter()
            .map(|(name, a)| Field::new(*name, a.data_type().clone(), true))
            .collect();
        let huggingface = json!({"info": {"features": hf_features(&fields)}});
        let schema = Schema::new_with_metadata(
            fields,
            HashMap::from([("huggingface".to_string(), huggingface.to_string())]),
        );
        RecordBatch::try_new(Arc::new(schema), columns.into_iter().map(|(_, a)| a).collect())
    }
}

fn fixed_list<const N: usize>(rows: &[[f32; N]]) -> Result<ArrayRef, arrow_schema::ArrowError> {
    let values = Float32Array::from_iter_values(rows.iter().flatten().copied());
    Ok(Arc::new(FixedSizeListArray::try_new(
        Arc::new(Field::new("element", DataType::Float32, true)),
        N as i32,
        Arc::new(values),
        None,
    )?))
}

/// The `huggingface` schema metadata `datasets` writes beside its parquet files: with it, plain
/// `datasets.load_dataset("parquet", …)` also decodes the image column as images.
fn hf_features(fields: &[Field]) -> Value {
    let value = |t: &DataType| match t {
        DataType::Boolean => "bool",
        DataType::Float32 => "float32",
        _ => "int64",
    };
    let features = fields.iter().map(|f| {
        let feature = match f.data_type() {
            DataType::Struct(_) => json!({"_type": "Image"}),
            DataType::FixedSizeList(_, len) => json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": len, "_type": "List"}),
            t => json!({"dtype": value(t), "_type": "Value"}),
        };
        (f.name().clone(), feature)
    });
    Value::Object(features.collect())
}

/// The data parquet files: a row group per episode, a new file once the current one passes
/// LeRobot's 100 MB.
struct DataFiles {
    root: PathBuf,
    writer: Option<(PathBuf, ArrowWriter<File>)>,
    chunk: usize,
    file: usize,
    bytes_in_file: usize,
    files: usize,
}

impl DataFiles {
    fn new(root: &Path) -> DataFiles {
        DataFiles {
            root: root.to_owned(),
            writer: None,
            chunk: 0,
            file: 0,
            bytes_in_file: 0,
            files: 0,
        }
    }

    /// Write one episode; returns the (chunk, file) index it went to.
    fn write(&mut self, batch: &RecordBatch, bytes: usize) -> Result<(usize, usize), RecordError> {
        if self.writer.is_some() && self.bytes_in_file + bytes > DATA_FILE_MB << 20 {
            self.close()?;
            (self.chunk, self.file) = if self.file + 1 == CHUNKS_SIZE {
                (self.chunk + 1, 0)
            } else {
                (self.chunk, self.file + 1)
            };
        }
        if self.writer.is_none() {
            let path = self
                .root
                .join(format!("data/chunk-{:03}/file-{:03}.parquet", self.chunk, self.file));
            self.writer = Some((path.clone(), open_parquet(&path, batch.schema())?));
            self.files += 1;
            self.bytes_in_file = 0;
        }
        if let Some((path, w)) = self.writer.as_mut() {
            w.write(batch).map_err(|e| parquet_error(path, e))?;
            w.flush().map_err(|e| parquet_error(path, e))?;
        }
        self.bytes_in_file += bytes;
        Ok((self.chunk, self.file))
    }

    fn close(&mut self) -> Result<(), RecordError> {
        if let Some((path, w)) = self.writer.take() {
            w.close().map_err(|e| parquet_error(&path, e))?;
        }
        Ok(())
    }

    /// Close the last file; returns how many were written.
    fn finish(mut self) -> Result<usize, RecordError> {
        self.close()?;
        Ok(self.files)
    }
}

fn parquet_error(path: &Path, e: parquet::errors::ParquetError) -> RecordError {
    RecordError::Content {
        path: path.to_owned(),
        why: format!(
            "writing parquet failed: {e}; the export is incomplete (nothing was moved into place)"
        ),
    }
}

fn open_parquet(
    path: &Path,
    schema: arrow_schema::SchemaRef,
) -> Result<ArrowWriter<File>, RecordError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|cause| RecordError::Create { path: dir.to_owned(), cause })?;
    }
    let file =
        File::create(path).map_err(|cause| RecordError::Create { path: path.to_owned(), cause })?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| parquet_error(path, e))
}

fn write_parquet(path: &Path, batch: RecordBatch) -> Result<(), RecordError> {
    let mut w = open_parquet(path, batch.schema())?;
    w.write(&batch).map_err(|e| parquet_error(path, e))?;
    w.close().map_err(|e| parquet_error(path, e))?;
    Ok(())
}

fn write_json(path: &Path, value: &Value) -> Result<(), RecordError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| RecordError::Content { path: path.to_owned(), why: e.to_string() })?;
    std::fs::write(path, text).map_err(|cause| RecordError::Create { path: path.to_owned(), cause })
}

struct EpisodeRow {
    index: usize,
    task: String,
    length: usize,
    chunk: usize,
    file: usize,
    from: usize,
    source: String,
    seed: Option<u64>,
}

/// `meta/episodes`: where each episode's rows are, and where it came from.
#[derive(Default)]
struct EpisodeRows(Vec<EpisodeRow>);

impl EpisodeRows {
    fn push(&mut self, row: EpisodeRow) {
        self.0.push(row);
    }

    fn batch(&self) -> Result<RecordBatch, arrow_schema::ArrowError> {
        let int = |f: &dyn Fn(&EpisodeRow) -> usize| {
            Arc::new(Int64Array::from_iter_values(self.0.iter().map(|e| f(e) as i64))) as ArrayRef
        };
        let mut tasks = ListBuilder::new(StringBuilder::new()).with_field(Arc::new(Field::new(
            "element",
            DataType::Utf8,
            true,
        )));
        for e in &self.0 {
            tasks.values().append_value(&e.task);
            tasks.append(true);
        }
        let columns: Vec<(&str, ArrayRef)> = vec![
            ("episode_index", int(&|e| e.index)),
            ("tasks", Arc::new(tasks.finish())),
            ("length", int(&|e| e.length)),
            ("data/chunk_index", int(&|e| e.chunk)),
            ("data/file_index", int(&|e| e.file)),
            ("dataset_from_index", int(&|e| e.from)),
            ("dataset_to_index", int(&|e| e.from + e.length)),
            ("meta/episodes/chunk_index", int(&|_| 0)),
            ("meta/episodes/file_index", int(&|_| 0)),
            (
                "mcr/source_file",
                Arc::new(StringArray::from_iter_values(self.0.iter().map(|e| e.source.as_str()))),
            ),
            (
                "mcr/seed",
                Arc::new(Int64Array::from_iter(self.0.iter().map(|e| e.seed.map(|s| s as i64)))),
            ),
        ];
        let fields: Vec<Field> = columns
            .iter()
            .map(|(name, a)| Field::new(*name, a.data_type().clone(), true))
            .collect();
        RecordBatch::try_new(
            Arc::new(Schema::new(fields)),
            columns.into_iter().map(|(_, a)| a).collect(),
        )
    }
}

/// `meta/tasks.parquet` as pandas writes it: the task text is the frame's index (LeRobot looks
/// a row's task up as `tasks.iloc[task_index].name`), which only pandas' own schema metadata
/// restores.
fn tasks_batch(tasks: &[String]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null},
        ],
        "attributes": {},
        "creator": {"library": "mcr", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3",
    });
    let fields = vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("__index_level_0__", DataType::LargeUtf8, true),
    ];
    let schema = Schema::new_with_metadata(
        fields,
        HashMap::from([("pandas".to_string(), pandas.to_string())]),
    );
    RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(LargeStringArray::from_iter_values(tasks.iter())),
        ],
    )
}

/// Every column's values over the whole dataset, for `meta/stats.json`.
struct Stats {
    frames: usize,
    /// Non-image features by name: per dimension, every value.
    columns: Vec<(String, Kind, Vec<Vec<f64>>)>,
    histogram: [[u64; 256]; 3],
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Float,
    Int,
    Bool,
}

impl Default for Stats {
    fn default() -> Stats {
        Stats { frames: 0, columns: Vec::new(), histogram: [[0; 256]; 3] }
    }
}

impl Stats {
    fn add(&mut self, rows: &Rows, batch: &RecordBatch) {
        for (c, h) in self.histogram.iter_mut().zip(&rows.histogram) {
            for (total, n) in c.iter_mut().zip(h) {
                *total += n;
            }
        }
        self.frames += rows.len();
        for (field, column) in batch.schema().fields().iter().zip(batch.columns()) {
            let (kind, dims) = match field.data_type() {
                DataType::FixedSizeList(_, len) => (Kind::Float, *len as usize),
                DataType::Float32 => (Kind::Float, 1),
                DataType::Int64 => (Kind::Int, 1),
                DataType::Boolean => (Kind::Bool, 1),
                _ => continue,
            };
            let values = column_values(column.as_ref());
            let slot = match self.columns.iter().position(|(n, _, _)| n == field.name()) {
                Some(i) => i,
                None => {
                    self.columns.push((field.name().clone(), kind, vec![Vec::new(); dims]));
                    self.columns.len() - 1
                }
            };
            for (i, v) in values.into_iter().enumerate() {
                self.columns[slot].2[i % dims].push(v);
            }
        }
    }

    fn json(&self, camera: &str) -> Value {
        let mut out = serde_json::Map::new();
        for (name, kind, dims) in &self.columns {
            out.insert(name.clone(), column_stats(*kind, dims));
        }
        let channels: Vec<Summary> = self.histogram.iter().map(histogram_summary).collect();
        let nested = |f: &dyn Fn(&Summary) -> f64| {
            Value::from(channels.iter().map(|s| json!([[f(s)]])).collect::<Vec<_>>())
        };
        let mut image = serde_json::Map::new();
        image.insert("min".into(), nested(&|s| s.min));
        image.insert("max".into(), nested(&|s| s.max));
        image.insert("mean".into(), nested(&|s| s.mean));
        image.insert("std".into(), nested(&|s| s.std));
        image.insert("count".into(), json!([self.frames]));
        for (i, (key, _)) in QUANTILES.iter().enumerate() {
            image.insert((*key).into(), nested(&|s| s.quantiles[i]));
        }
        out.insert(image_key(camera), Value::Object(image));
        Value::Object(out)
    }
}

/// A column's values as f64, flattened row-major.
fn column_values(column: &dyn arrow_array::Array) -> Vec<f64> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, Int64Type};
    match column.data_type() {
        DataType::FixedSizeList(..) => column_values(column.as_fixed_size_list().values().as_ref()),
        DataType::Float32 => {
            column.as_primitive::<Float32Type>().values().iter().map(|&v| f64::from(v)).collect()
        }
        DataType::Int64 => {
            column.as_primitive::<Int64Type>().values().iter().map(|&v| v as f64).collect()
        }
        DataType::Boolean => {
            column.as_boolean().iter().map(|v| if v == Some(true) { 1.0 } else { 0.0 }).collect()
        }
        _ => Vec::new(),
    }
}

struct Summary {
    min: f64,
    max: f64,
    mean: f64,
    std: f64,
    quantiles: [f64; 5],
}

/// NumPy's default (linear) quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn summary(values: &[f64]) -> Summary {
    if values.is_empty() {
        return Summary { min: 0.0, max: 0.0, mean: 0.0, std: 0.0, quantiles: [0.0; 5] };
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    Summary {
        min: sorted[0],
        max: sorted[sorted.len() - 1],
        mean,
        std,
        quantiles: QUANTILES.map(|(_, q)| quantile(&sorted, q)),
    }
}

fn column_stats(kind: Kind, dims: &[Vec<f64>]) -> Value {
    let s: Vec<Summary> = dims.iter().map(|d| summary(d)).collect();
    let typed = |v: f64| match kind {
        Kind::Float => json!(v),
        Kind::Int => json!(v as i64),
        Kind::Bool => json!(v > 0.5),
    };
    let mut m = serde_json::Map::new();
    m.insert("min".into(), s.iter().map(|x| typed(x.min)).collect());
    m.insert("max".into(), s.iter().map(|x| typed(x.max)).collect());
    m.insert("mean".into(), s.iter().map(|x| json!(x.mean)).collect());
    m.insert("std".into(), s.iter().map(|x| json!(x.std)).collect());
    m.insert("count".into(), json!([dims.first().map_or(0, Vec::len)]));
    for (i, (key, _)) in QUANTILES.iter().enumerate() {
        m.insert((*key).into(), s.iter().map(|x| json!(x.quantiles[i])).collect());
    }
    Value::Object(m)
}

/// [`summary`] of the pixel values a histogram counts, scaled to [0, 1] as LeRobot's images are.
fn histogram_summary(h: &[u64; 256]) -> Summary {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return Summary { min: 0.0, max: 0.0, mean: 0.0, std: 0.0, quantiles: [0.0; 5] };
    }
    let value = |v: usize| v as f64 / 255.0;
    let mean = h.iter().enumerate().map(|(v, &c)| value(v) * c as f64).sum::<f64>() / n as f64;
    let var = h.iter().enumerate().map(|(v, &c)| (value(v) - mean).powi(2) * c as f64).sum::<f64>()
        / n as f64;
    // The value at rank r (0-based) of the sorted pixels.
    let at_rank = |r: u64| {
        let mut seen = 0;
        for (v, &c) in h.iter().enumerate() {
            seen += c;
            if seen > r {
                return value(v);
            }
        }
        1.0
    };
    let quantiles = QUANTILES.map(|(_, q)| {
        let pos = q * (n - 1) as f64;
        let lo = pos.floor() as u64;
        let (a, b) = (at_rank(lo), at_rank((lo + 1).min(n - 1)));
        a + (b - a) * (pos - lo as f64)
    });
    let min = h.iter().position(|&c| c > 0).map_or(0.0, value);
    let max = h.iter().rposition(|&c| c > 0).map_or(0.0, value);
    Summary { min, max, mean, std: var.sqrt(), quantiles }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpys_linear_rule() {
        // np.quantile([3, 1, 2, 10], [.01, .1, .5, .9, .99]) = 1.03, 1.3, 2.5, 7.9, 9.79
        let s = summary(&[3.0, 1.0, 2.0, 10.0]);
        for (got, want) in s.quantiles.iter().zip([1.03, 1.3, 2.5, 7.9, 9.79]) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        assert_eq!((s.min, s.max, s.mean), (1.0, 10.0, 4.0));
        assert!((s.std - 3.535_533_905_932_737_6).abs() < 1e-12, "population std, as np.std");
    }

    #[test]
    fn a_histogram_summarises_as_its_pixels_would() {
        let pixels: Vec<u8> = (0..1000u32).map(|i| ((i * 37) % 251) as u8).collect();
        let mut h = [0u64; 256];
        for &p in &pixels {
            h[usize::from(p)] += 1;
        }
        let direct = summary(&pixels.iter().map(|&p| f64::from(p) / 255.0).collect::<Vec<_>>());
        let from_h = histogram_summary(&h);
        for (a, b) in [
            (direct.min, from_h.min),
            (direct.max, from_h.max),
            (direct.mean, from_h.mean),
            (direct.std, from_h.std),
        ]
        .into_iter()
        .chain(direct.quantiles.into_iter().zip(from_h.quantiles))
        {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }
}
