//! The episode recorder: a thread that owns the MCAP writer, fed through a queue bounded in
//! messages and in bytes, so recording never stalls the control loop or the ROS thread and raw
//! frames cannot pile up in memory. A full queue is a loud error and a counted drop, never a
//! silent one. JPEG encoding happens here, off the control thread.
//!
//! Recording must not lie: what could not be written (a frame that cannot be encoded, drops)
//! goes into the episode's metadata as `recording_errors`, and a write that fails (a full disk)
//! is visible to the caller at once through [`Recorder::failure`], not only at the end.
//!
//! Crash safety: the open chunk is closed every `flush_period` (0.5 s), so a `kill -9` loses at
//! most that much; `mcr inspect --recover` rebuilds an index for what was written.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use serde::{Deserialize, Serialize};

use super::schema::Schema;
use super::{
    mcap_why, EpisodeMeta, RecordError, ACTION_LABEL, ACTION_TOPIC, EE_POSE_TOPIC, GRIPPER_TOPIC,
    MASK_TOPIC, META_NAME,
};
use crate::msg;

/// How camera frames go into the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "format")]
pub enum ImageFormat {
    /// `sensor_msgs/Image` as it arrived: about 1.6 GB per minute at 640x480 @ 30 Hz.
    Raw,
    /// `sensor_msgs/CompressedImage` on `<image_topic>/compressed`, as image_transport names it.
    Jpeg { quality: u8 },
}

#[derive(Debug, Clone)]
pub struct RecordOptions {
    pub image_format: ImageFormat,
    /// How often the open chunk is closed: the most a crash can lose.
    pub flush_period: Duration,
    /// Messages the queue holds before it drops (and says so).
    pub queue: usize,
    /// Bytes of samples the queue holds before it drops (and says so): raw frames are about
    /// 0.9 MB each at 640x480.
    pub queue_bytes: usize,
    /// Wait for room in the queue instead of dropping: for producers on a simulated clock
    /// (in-process episodes), which can wait and must not lose data. Never on the robot path.
    pub wait_when_full: bool,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions {
            image_format: ImageFormat::Jpeg { quality: 90 },
            flush_period: Duration::from_millis(500),
            queue: 4096,
            queue_bytes: 128 << 20,
            wait_when_full: false,
        }
    }
}

/// One thing to record.
#[derive(Debug, Clone)]
pub enum Sample {
    Image(msg::Image),
    CameraInfo(Box<msg::CameraInfo>),
    Joints(msg::JointState),
    EePose(msg::PoseStamped),
    Gripper(msg::JointState),
    /// The commanded action, in [`ACTION_LABEL`] order.
    Action([f64; 7]),
    /// A segmentation mask of the frame logged at the same time (mono8; PNG-compressed on
    /// [`MASK_TOPIC`]).
    Mask(msg::Image),
}

impl Sample {
    /// Roughly what it holds in memory while queued.
    fn bytes(&self) -> usize {
        match self {
            Sample::Image(m) | Sample::Mask(m) => m.data.len() + 64,
            Sample::CameraInfo(_) => 400,
            Sample::Joints(m) | Sample::Gripper(m) => 64 + 32 * m.name.len(),
            Sample::EePose(_) | Sample::Action(_) => 96,
        }
    }
}

enum Job {
    Sample { log_ns: u64, sample: Sample, bytes: usize },
    Finish(Box<EpisodeMeta>),
}

/// What the producers and the recording thread share.
#[derive(Default)]
struct Shared {
    dropped: AtomicU64,
    queued_bytes: AtomicUsize,
    /// The write error that ended the recording, as soon as it happened.
    failure: Mutex<Option<String>>,
}

/// What a finished recording holds.
#[derive(Debug, Clone, Default)]
pub struct RecordSummary {
    pub path: PathBuf,
    pub messages: u64,
    pub bytes: u64,
    pub dropped: u64,
    /// Time the recording thread spent working (encoding, writing), for its share of a core.
    pub busy: Duration,
    /// What could not be recorded (also in the episode's metadata).
    pub errors: Vec<String>,
}

/// A cheap, clonable way in for other threads (the ROS thread records what it receives).
#[derive(Clone)]
pub struct RecorderHandle {
    tx: Sender<Job>,
    shared: Arc<Shared>,
    wait: bool,
    queue_bytes: usize,
}

impl RecorderHandle {
    /// Queue `sample` logged at `log_ns` (wall or simulated clock, nanoseconds); never blocks,
    /// unless the options asked to wait when the queue is full.
    pub fn record(&self, log_ns: i64, sample: Sample) {
        let bytes = sample.bytes();
        let job = Job::Sample { log_ns: log_ns.max(0) as u64, sample, bytes };
        let shared = &self.shared;
        if self.wait {
            shared.queued_bytes.fetch_add(bytes, Ordering::Relaxed);
            if self.tx.send(job).is_err() {
                shared.dropped.fetch_add(1, Ordering::Relaxed);
            }
            return;
        }
        let full =
            shared.queued_bytes.fetch_add(bytes, Ordering::Relaxed) + bytes > self.queue_bytes;
        let sent = if full { Err(TrySendError::Full(job)) } else { self.tx.try_send(job) };
        if let Err(e) = sent {
            shared.queued_bytes.fetch_sub(bytes, Ordering::Relaxed);
            let n = shared.dropped.fetch_add(1, Ordering::Relaxed) + 1;
            if matches!(e, TrySendError::Full(_)) && (n == 1 || n.is_multiple_of(100)) {
                tracing::error!("the recorder cannot keep up: {n} messages dropped so far (disk too slow? try JPEG images)");
            }
        }
    }

    /// The write error that stopped the recording, if one has (a full disk, a vanished folder).
    pub fn failure(&self) -> Option<String> {
        self.shared.failure.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

pub struct Recorder {
    handle: RecorderHandle,
    thread: Option<JoinHandle<Result<RecordSummary, RecordError>>>,
    /// Written as `<path>.part` and renamed onto `path` once finished, so an existing file of
    /// that name (a re-run of `mcr collect`) is never truncated before its replacement is whole.
    path: PathBuf,
    part: PathBuf,
}

/// Where an episode is written while it is being recorded.
pub fn part_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_owned();
    name.push(".part");
    path.with_file_name(name)
}

impl Recorder {
    /// Create `path`'s `.part` file and start the recording thread; `meta` is written at once
    /// (success unknown).
    pub fn start(
        path: &Path,
        meta: &EpisodeMeta,
        options: RecordOptions,
    ) -> Result<Recorder, RecordError> {
        let part = part_path(path);
        // Never over an existing `.part`: it is what a crashed session left for recovery.
        let file = File::options().write(true).create_new(true).open(&part).map_err(|source| {
            if source.kind() == std::io::ErrorKind::AlreadyExists {
                RecordError::Create {
                    path: part.clone(),
                    cause: std::io::Error::new(
                        source.kind(),
                        format!(
                            "it exists, left by a recording that did not finish: recover it with `mcr inspect --recover {}`, or move it away",
                            part.display()
                        ),
                    ),
                }
            } else {
                RecordError::Create { path: part.clone(), cause: source }
            }
        })?;
        sync_dir(&part).map_err(|cause| RecordError::Create { path: part.clone(), cause })?;
        let mut out = Output::open(
            &part,
            BufWriter::with_capacity(1 << 20, file),
            meta,
            options.image_format,
        )?;
        let (tx, rx) = crossbeam_channel::bounded(options.queue);
        let shared = Arc::new(Shared::default());
        let handle = RecorderHandle {
            tx,
            shared: Arc::clone(&shared),
            wait: options.wait_when_full,
            queue_bytes: options.queue_bytes,
        };
        let thread = std::thread::Builder::new()
            .name("mcr-record".into())
            .spawn(move || {
                let result = out
                    .run(&rx, options.flush_period, &shared)
                    .and_then(|summary| out.sync().map(|()| summary));
                if let Err(e) = &result {
                    *shared.failure.lock().unwrap_or_else(PoisonError::into_inner) =
                        Some(e.to_string());
                    tracing::error!("recording stopped: {e}");
                }
                result
            })
            .map_err(|cause| RecordError::Create { path: part.clone(), cause })?;
        Ok(Recorder { handle, thread: Some(thread), path: path.to_owned(), part })
    }

    pub fn handle(&self) -> RecorderHandle {
        self.handle.clone()
    }

    pub fn record(&self, log_ns: i64, sample: Sample) {
        self.handle.record(log_ns, sample);
    }

    /// The write error that stopped the recording, as soon as it happened.
    pub fn failure(&self) -> Option<String> {
        self.handle.failure()
    }

    /// Write everything queued, the final metadata, and the file's summary, then move the file
    /// to its name. On an error the `.part` file stays, for `mcr inspect --recover`.
    pub fn finish(mut self, meta: &EpisodeMeta) -> Result<RecordSummary, RecordError> {
        // Blocking here is fine: the episode is over.
        let _ = self.handle.tx.send(Job::Finish(Box::new(meta.clone())));
        let summary = match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r?,
            _ => {
                return Err(RecordError::Write {
                    path: self.part.clone(),
                    messages: 0,
                    why: "the recording thread panicked".into(),
                })
            }
        };
        // The file's bytes are on disk (the thread synced them); the rename and then the folder
        // entry follow, so a power cut leaves either the whole `.part` or the whole file.
        std::fs::rename(&self.part, &self.path).and_then(|()| sync_dir(&self.path)).map_err(
            |e| RecordError::Write {
                path: self.part.clone(),
                messages: summary.messages,
                why: format!("renaming it to {}: {e}", self.path.display()),
            },
        )?;
        Ok(summary)
    }
}

/// Make `path`'s entry in its folder durable (a new file, a rename).
fn sync_dir(path: &Path) -> std::io::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    File::open(dir)?.sync_all()
}

struct Channels {
    image: u16,
    info: u16,
    joints: u16,
    ee_pose: u16,
    gripper: u16,
    action: u16,
    /// Opened with the first mask: most episodes have none.
    mask: Option<u16>,
}

struct Output {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: Channels,
    image_format: ImageFormat,
    sequence: u32,
    messages: u64,
    last_log_ns: u64,
}

/// QoS the channels advertise (rosbag2 expects it): reliable, volatile, keep-last.
const QOS_YAML: &str = "- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false";

fn channel<T: Schema>(w: &mut mcap::Writer<BufWriter<File>>, topic: &str) -> mcap::McapResult<u16> {
    let schema = w.add_schema(&T::type_name(), "ros2msg", T::definition().as_bytes())?;
    let meta = BTreeMap::from([("offered_qos_profiles".to_owned(), QOS_YAML.to_owned())]);
    w.add_channel(schema, topic, "cdr", &meta)
}

impl Output {
    fn open(
        path: &Path,
        file: BufWriter<File>,
        meta: &EpisodeMeta,
        image_format: ImageFormat,
    ) -> Result<Output, RecordError> {
        let fail = |e: mcap::McapError| RecordError::Write {
            path: path.to_owned(),
            messages: 0,
            why: mcap_why(&e),
        };
        let mut writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(format!("mcr {}", env!("CARGO_PKG_VERSION")))
            .compression(None)
            .create(file)
            .map_err(fail)?;
        let image = match image_format {
            ImageFormat::Raw => channel::<msg::Image>(&mut writer, &meta.image_topic),
            ImageFormat::Jpeg { .. } => channel::<msg::CompressedImage>(
                &mut writer,
                &format!("{}/compressed", meta.image_topic),
            ),
        }
        .map_err(fail)?;
        let channels = Channels {
            image,
            info: channel::<msg::CameraInfo>(&mut writer, &meta.camera_info_topic).map_err(fail)?,
            joints: channel::<msg::JointState>(&mut writer, &meta.joints_topic).map_err(fail)?,
            ee_pose: channel::<msg::PoseStamped>(&mut writer, EE_POSE_TOPIC).map_err(fail)?,
            gripper: channel::<msg::JointState>(&mut writer, GRIPPER_TOPIC).map_err(fail)?,
            action: channel::<msg::Float64MultiArray>(&mut writer, ACTION_TOPIC).map_err(fail)?,
            mask: None,
        };
        writer
            .write_metadata(&mcap::records::Metadata {
                name: META_NAME.into(),
                metadata: meta.to_map(),
            })
            .map_err(fail)?;
        writer.flush().map_err(fail)?;
        Ok(Output {
            path: path.to_owned(),
            writer,
            channels,
            image_format,
            sequence: 0,
            messages: 0,
            last_log_ns: 0,
        })
    }

    /// Everything written, down to the disk (after `run` finished the file).
    fn sync(self) -> Result<(), RecordError> {
        let (path, messages) = (self.path.clone(), self.messages);
        let fail = |why: String| RecordError::Write { path: path.clone(), messages, why };
        let file = self
            .writer
            .into_inner()
            .into_inner()
            .map_err(|e| fail(format!("flushing: {}", e.error())))?;
        file.sync_all().map_err(|e| fail(format!("syncing to disk: {e}")))
    }

    fn fail(&self, why: impl std::fmt::Display) -> RecordError {
        RecordError::Write {
            path: self.path.clone(),
            messages: self.messages,
            why: why.to_string(),
        }
    }

    fn run(
        &mut self,
        rx: &Receiver<Job>,
        flush_period: Duration,
        shared: &Shared,
    ) -> Result<RecordSummary, RecordError> {
        let mut busy = Duration::ZERO;
        // Samples that could not be written, by reason: the episode goes on without them.
        let mut skipped: BTreeMap<String, u64> = BTreeMap::new();
        let mut last_flush = Instant::now();
        let mut flushed_log_ns = 0u64;
        loop {
            let job = match rx.recv_timeout(flush_period) {
                Ok(job) => job,
                Err(RecvTimeoutError::Timeout) => {
                    self.writer.flush().map_err(|e| self.fail(mcap_why(&e)))?;
                    last_flush = Instant::now();
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(self.fail("the recorder was dropped without finishing the episode"))
                }
            };
            let t = Instant::now();
            match job {
                Job::Sample { log_ns, sample, bytes } => {
                    shared.queued_bytes.fetch_sub(bytes, Ordering::Relaxed);
                    if let Some(why) = self.write(log_ns, sample)? {
                        let n = skipped.entry(why).or_default();
                        *n += 1;
                        if *n == 1 {
                            tracing::error!(
                                "the recorder skipped a message: {}",
                                skipped.keys().last().map_or("", String::as_str)
                            );
                        }
                    }
                }
                Job::Finish(mut meta) => {
                    let dropped = shared.dropped.load(Ordering::Relaxed);
                    meta.recording_errors =
                        skipped.iter().map(|(why, n)| format!("{n} not recorded: {why}")).collect();
                    if dropped > 0 {
                        meta.recording_errors.push(format!(
                            "{dropped} messages dropped: the recorder could not keep up"
                        ));
                    }
                    self.writer
                        .write_metadata(&mcap::records::Metadata {
                            name: META_NAME.into(),
                            metadata: meta.to_map(),
                        })
                        .map_err(|e| self.fail(mcap_why(&e)))?;
                    self.writer.finish().map_err(|e| self.fail(mcap_why(&e)))?;
                    busy += t.elapsed();
                    let bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
                    return Ok(RecordSummary {
                        path: self.path.clone(),
                        messages: self.messages,
                        bytes,
                        dropped,
                        busy,
                        errors: meta.recording_errors,
                    });
                }
            }
            // Flush on either clock: wall time bounds a crash's loss for a live recording, log
            // time for one running faster than real time (the stand-in in-process).
            if last_flush.elapsed() >= flush_period
                || self.last_log_ns.saturating_sub(flushed_log_ns) >= flush_period.as_nanos() as u64
            {
                self.writer.flush().map_err(|e| self.fail(mcap_why(&e)))?;
                last_flush = Instant::now();
                flushed_log_ns = self.last_log_ns;
            }
            busy += t.elapsed();
        }
    }

    /// Write one sample. `Ok(Some(why))`: this sample could not be encoded and is skipped
    /// (the caller counts it); `Err`: the file cannot be written any more.
    fn write(&mut self, log_ns: u64, sample: Sample) -> Result<Option<String>, RecordError> {
        let mask = match (&sample, self.channels.mask) {
            (Sample::Mask(_), None) => {
                let id = channel::<msg::CompressedImage>(&mut self.writer, MASK_TOPIC)
                    .map_err(|e| self.fail(mcap_why(&e)))?;
                self.channels.mask = Some(id);
                id
            }
            // Only a mask reads it.
            (_, id) => id.unwrap_or_default(),
        };
        let c = &self.channels;
        let stamp = |h: &msg::Header| h.stamp.as_nanos().max(0) as u64;
        let (channel, publish_ns, bytes) = match sample {
            Sample::Image(m) => match self.image_format {
                ImageFormat::Raw => (c.image, stamp(&m.header), msg::to_cdr(&m)),
                ImageFormat::Jpeg { quality } => match encode_jpeg(&m, quality) {
                    Ok(jpeg) => (c.image, stamp(&m.header), msg::to_cdr(&jpeg)),
                    Err(why) => return Ok(Some(format!("frame: {why}"))),
                },
            },
            Sample::CameraInfo(m) => (c.info, stamp(&m.header), msg::to_cdr(m.as_ref())),
            Sample::Joints(m) => (c.joints, stamp(&m.header), msg::to_cdr(&m)),
            Sample::EePose(m) => (c.ee_pose, stamp(&m.header), msg::to_cdr(&m)),
            Sample::Gripper(m) => (c.gripper, stamp(&m.header), msg::to_cdr(&m)),
            Sample::Action(a) => (
                c.action,
                log_ns,
                msg::to_cdr(&msg::Float64MultiArray::vector(ACTION_LABEL, a.to_vec())),
            ),
            Sample::Mask(m) => match encode_png_mask(&m) {
                Ok(png) => (mask, stamp(&m.header), msg::to_cdr(&png)),
                Err(why) => return Ok(Some(format!("mask: {why}"))),
            },
        };
        let bytes = match bytes {
            Ok(b) => b,
            Err(e) => return Ok(Some(format!("CDR encoding: {e}"))),
        };
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: log_ns,
            publish_time: publish_ns,
        };
        self.writer.write_to_known_channel(&header, &bytes).map_err(|e| self.fail(mcap_why(&e)))?;
        self.messages += 1;
        if self.messages == 1 {
            self.last_log_ns = log_ns;
        }
        self.last_log_ns = self.last_log_ns.max(log_ns);
        Ok(None)
    }
}

/// A mono8 mask as image_transport's PNG form (a binary mask is a few kilobytes so).
fn encode_png_mask(m: &msg::Image) -> Result<msg::CompressedImage, String> {
    use image::ImageEncoder;
    let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
    if m.encoding != "mono8" || w == 0 || h == 0 || step < w || m.data.len() < step * (h - 1) + w {
        return Err(format!(
            "a {w}x{h} {} mask with step {step} and {} bytes is not a mono8 image",
            m.encoding,
            m.data.len()
        ));
    }
    let packed: Vec<u8> =
        m.data.chunks(step).take(h).flat_map(|row| row[..w].iter().copied()).collect();
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&packed, m.width, m.height, image::ExtendedColorType::L8)
        .map_err(|e| e.to_string())?;
    Ok(msg::CompressedImage {
        header: m.header.clone(),
        format: "mono8; png compressed".into(),
        data: out,
    })
}

/// `m` as JPEG; the alpha of rgba8/bgra8 is dropped. A frame whose size fields disagree with
/// its data is an error, not a panic.
fn encode_jpeg(m: &msg::Image, quality: u8) -> Result<msg::CompressedImage, String> {
    let (color, channels) = match m.encoding.as_str() {
        "rgb8" | "rgba8" => {
            (jpeg_encoder::ColorType::Rgb, if m.encoding == "rgb8" { 3 } else { 4 })
        }
        "bgr8" | "bgra8" => {
            (jpeg_encoder::ColorType::Bgr, if m.encoding == "bgr8" { 3 } else { 4 })
        }
        other => {
            return Err(format!("cannot JPEG-encode a {other} image; record raw images instead"))
        }
    };
    let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
    let (Ok(w16), Ok(h16)) = (u16::try_from(m.width), u16::try_from(m.height)) else {
        return Err(format!("a {w}x{h} image is too large for JPEG"));
    };
    if w == 0 || h == 0 || step < w * channels || m.data.len() < step * (h - 1) + w * channels {
        return Err(format!(
            "a {w}x{h} {} image with step {step} and {} bytes of data is malformed",
            m.encoding,
            m.data.len()
        ));
    }
    let mut packed = Vec::with_capacity(w * h * 3);
    for row in m.data.chunks(step).take(h) {
        if channels == 3 {
            packed.extend_from_slice(&row[..w * 3]);
        } else {
            packed.extend(row[..w * 4].chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]));
        }
    }
    let mut out = Vec::with_capacity(w * h / 4);
    jpeg_encoder::Encoder::new(&mut out, quality)
        .encode(&packed, w16, h16, color)
        .map_err(|e| e.to_string())?;
    let layout = if matches!(color, jpeg_encoder::ColorType::Rgb) { "rgb8" } else { "bgr8" };
    Ok(msg::CompressedImage {
        header: m.header.clone(),
        format: format!("{layout}; jpeg compressed bgr8"),
        data: out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{test_meta as meta, Episode};

    fn image(encoding: &str, width: u32, height: u32, channels: u32, data: Vec<u8>) -> Sample {
        let header = msg::Header { stamp: msg::Time::from_nanos(1), frame_id: "camera".into() };
        Sample::Image(msg::Image {
            header,
            height,
            width,
            encoding: encoding.into(),
            is_bigendian: 0,
            step: width * channels,
            data,
        })
    }

    #[test]
    fn frames_it_cannot_encode_are_named_in_the_metadata_and_alpha_is_dropped() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("e.mcap");
        let r = Recorder::start(&path, &meta(), RecordOptions::default()).expect("start");
        // Orange with alpha, in both channel orders: both must come back orange.
        r.record(1, image("rgba8", 32, 16, 4, [250u8, 120, 10, 7].repeat(32 * 16)));
        r.record(2, image("bgra8", 32, 16, 4, [10u8, 120, 250, 7].repeat(32 * 16)));
        r.record(3, image("mono16", 32, 16, 2, vec![0; 32 * 16 * 2]));
        r.record(4, image("rgb8", 32, 16, 3, vec![0; 100]));
        r.record(5, Sample::Action([0.0; 7]));
        let summary = r.finish(&meta()).expect("finish");
        assert_eq!(summary.errors.len(), 2, "{:?}", summary.errors);
        assert!(
            summary.errors.iter().any(|e| e.contains("mono16"))
                && summary.errors.iter().any(|e| e.contains("malformed")),
            "{:?}",
            summary.errors
        );
        let episode = Episode::open(&path).expect("opens");
        assert_eq!(episode.meta.recording_errors, summary.errors);
        let e = episode.require_whole().expect_err("not whole");
        assert!(e.to_string().contains("mono16") && e.to_string().contains("re-record"), "{e}");
        let frames = episode.images().expect("images");
        assert_eq!(frames.len(), 2);
        for (_, f) in frames {
            let px = &f.data[..3];
            assert!(
                px[0].abs_diff(250) < 12 && px[1].abs_diff(120) < 12 && px[2].abs_diff(10) < 12,
                "{px:?}"
            );
        }
    }

    #[test]
    fn the_queue_is_bounded_in_bytes_and_its_drops_are_in_the_metadata() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("e.mcap");
        // Room for small messages only: every frame is dropped, nothing else.
        let r = Recorder::start(
            &path,
            &meta(),
            RecordOptions {
                queue_bytes: 4096,
                image_format: ImageFormat::Raw,
                ..RecordOptions::default()
            },
        )
        .expect("start");
        for t in 0..5 {
            r.record(t, image("rgb8", 64, 48, 3, vec![9; 64 * 48 * 3]));
            r.record(t, Sample::Action([0.0; 7]));
        }
        let summary = r.finish(&meta()).expect("finish");
        assert_eq!((summary.dropped, summary.messages), (5, 5));
        assert_eq!(summary.errors, ["5 messages dropped: the recorder could not keep up"]);
        assert!(Episode::open(&path).expect("opens").require_whole().is_err());
    }
}
