//! The episode recorder: a thread that owns the MCAP writer, fed through a bounded queue so
//! recording never stalls the control loop or the ROS thread. A full queue is a loud error and
//! a counted drop, never a silent one. JPEG encoding happens here, off the control thread.
//!
//! Crash safety: the open chunk is closed every `flush_period` (0.5 s), so a `kill -9` loses at
//! most that much; `mcr inspect --recover` rebuilds an index for what was written.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use serde::{Deserialize, Serialize};

use super::schema::Schema;
use super::{mcap_why, EpisodeMeta, RecordError, ACTION_LABEL, ACTION_TOPIC, EE_POSE_TOPIC, GRIPPER_TOPIC, META_NAME};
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
    /// Wait for room in the queue instead of dropping: for producers on a simulated clock
    /// (in-process episodes), which can wait and must not lose data. Never on the robot path.
    pub wait_when_full: bool,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions { image_format: ImageFormat::Jpeg { quality: 90 }, flush_period: Duration::from_millis(500), queue: 4096, wait_when_full: false }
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
}

enum Job {
    Sample { log_ns: u64, sample: Sample },
    Finish(Box<EpisodeMeta>),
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
}

/// A cheap, clonable way in for other threads (the ROS thread records what it receives).
#[derive(Clone)]
pub struct RecorderHandle {
    tx: Sender<Job>,
    dropped: Arc<AtomicU64>,
    wait: bool,
}

impl RecorderHandle {
    /// Queue `sample` logged at `log_ns` (wall or simulated clock, nanoseconds); never blocks,
    /// unless the options asked to wait when the queue is full.
    pub fn record(&self, log_ns: i64, sample: Sample) {
        let job = Job::Sample { log_ns: log_ns.max(0) as u64, sample };
        if self.wait {
            if self.tx.send(job).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
            return;
        }
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                let n = self.dropped.fetch_add(1, Ordering::Relaxed) + 1;
                if n == 1 || n.is_multiple_of(100) {
                    tracing::error!("the recorder cannot keep up: {n} messages dropped so far (disk too slow? try JPEG images)");
                }
            }
            Err(TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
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
    pub fn start(path: &Path, meta: &EpisodeMeta, options: RecordOptions) -> Result<Recorder, RecordError> {
        let part = part_path(path);
        let file = File::create(&part).map_err(|source| RecordError::Create { path: part.clone(), source })?;
        let mut out = Output::open(&part, BufWriter::with_capacity(1 << 20, file), meta, options.image_format)?;
        let (tx, rx) = crossbeam_channel::bounded(options.queue);
        let wait = options.wait_when_full;
        let dropped = Arc::new(AtomicU64::new(0));
        let thread_dropped = Arc::clone(&dropped);
        let thread = std::thread::Builder::new()
            .name("mcr-record".into())
            .spawn(move || {
                let mut summary = out.run(&rx, options.flush_period)?;
                summary.dropped = thread_dropped.load(Ordering::Relaxed);
                Ok(summary)
            })
            .map_err(|source| RecordError::Create { path: part.clone(), source })?;
        Ok(Recorder { handle: RecorderHandle { tx, dropped, wait }, thread: Some(thread), path: path.to_owned(), part })
    }

    pub fn handle(&self) -> RecorderHandle {
        self.handle.clone()
    }

    pub fn record(&self, log_ns: i64, sample: Sample) {
        self.handle.record(log_ns, sample);
    }

    /// Write everything queued, the final metadata, and the file's summary, then move the file
    /// to its name. On an error the `.part` file stays, for `mcr inspect --recover`.
    pub fn finish(mut self, meta: &EpisodeMeta) -> Result<RecordSummary, RecordError> {
        // Blocking here is fine: the episode is over.
        let _ = self.handle.tx.send(Job::Finish(Box::new(meta.clone())));
        let summary = match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r?,
            _ => return Err(RecordError::Write { path: self.part.clone(), messages: 0, why: "the recording thread panicked".into() }),
        };
        std::fs::rename(&self.part, &self.path).map_err(|e| RecordError::Write {
            path: self.part.clone(),
            messages: summary.messages,
            why: format!("renaming it to {}: {e}", self.path.display()),
        })?;
        Ok(summary)
    }
}

struct Channels {
    image: u16,
    info: u16,
    joints: u16,
    ee_pose: u16,
    gripper: u16,
    action: u16,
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
    fn open(path: &Path, file: BufWriter<File>, meta: &EpisodeMeta, image_format: ImageFormat) -> Result<Output, RecordError> {
        let fail = |e: mcap::McapError| RecordError::Write { path: path.to_owned(), messages: 0, why: mcap_why(&e) };
        let mut writer =
            mcap::WriteOptions::new().profile("ros2").library(format!("mcr {}", env!("CARGO_PKG_VERSION"))).compression(None).create(file).map_err(fail)?;
        let image = match image_format {
            ImageFormat::Raw => channel::<msg::Image>(&mut writer, &meta.image_topic),
            ImageFormat::Jpeg { .. } => channel::<msg::CompressedImage>(&mut writer, &format!("{}/compressed", meta.image_topic)),
        }
        .map_err(fail)?;
        let channels = Channels {
            image,
            info: channel::<msg::CameraInfo>(&mut writer, &meta.camera_info_topic).map_err(fail)?,
            joints: channel::<msg::JointState>(&mut writer, &meta.joints_topic).map_err(fail)?,
            ee_pose: channel::<msg::PoseStamped>(&mut writer, EE_POSE_TOPIC).map_err(fail)?,
            gripper: channel::<msg::JointState>(&mut writer, GRIPPER_TOPIC).map_err(fail)?,
            action: channel::<msg::Float64MultiArray>(&mut writer, ACTION_TOPIC).map_err(fail)?,
        };
        writer.write_metadata(&mcap::records::Metadata { name: META_NAME.into(), metadata: meta.to_map() }).map_err(fail)?;
        writer.flush().map_err(fail)?;
        Ok(Output { path: path.to_owned(), writer, channels, image_format, sequence: 0, messages: 0, last_log_ns: 0 })
    }

    fn fail(&self, why: impl std::fmt::Display) -> RecordError {
        RecordError::Write { path: self.path.clone(), messages: self.messages, why: why.to_string() }
    }

    fn run(&mut self, rx: &Receiver<Job>, flush_period: Duration) -> Result<RecordSummary, RecordError> {
        let mut busy = Duration::ZERO;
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
                Err(RecvTimeoutError::Disconnected) => return Err(self.fail("the recorder was dropped without finishing the episode")),
            };
            let t = Instant::now();
            match job {
                Job::Sample { log_ns, sample } => self.write(log_ns, sample)?,
                Job::Finish(meta) => {
                    self.writer
                        .write_metadata(&mcap::records::Metadata { name: META_NAME.into(), metadata: meta.to_map() })
                        .map_err(|e| self.fail(mcap_why(&e)))?;
                    self.writer.finish().map_err(|e| self.fail(mcap_why(&e)))?;
                    busy += t.elapsed();
                    let bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
                    return Ok(RecordSummary { path: self.path.clone(), messages: self.messages, bytes, dropped: 0, busy });
                }
            }
            // Flush on either clock: wall time bounds a crash's loss for a live recording, log
            // time for one running faster than real time (the stand-in in-process).
            if last_flush.elapsed() >= flush_period || self.last_log_ns.saturating_sub(flushed_log_ns) >= flush_period.as_nanos() as u64 {
                self.writer.flush().map_err(|e| self.fail(mcap_why(&e)))?;
                last_flush = Instant::now();
                flushed_log_ns = self.last_log_ns;
            }
            busy += t.elapsed();
        }
    }

    fn write(&mut self, log_ns: u64, sample: Sample) -> Result<(), RecordError> {
        let c = &self.channels;
        let stamp = |h: &msg::Header| h.stamp.as_nanos().max(0) as u64;
        let (channel, publish_ns, bytes) = match sample {
            Sample::Image(m) => match self.image_format {
                ImageFormat::Raw => (c.image, stamp(&m.header), msg::to_cdr(&m)),
                ImageFormat::Jpeg { quality } => {
                    let jpeg = encode_jpeg(&m, quality).map_err(|e| self.fail(e))?;
                    (c.image, stamp(&m.header), msg::to_cdr(&jpeg))
                }
            },
            Sample::CameraInfo(m) => (c.info, stamp(&m.header), msg::to_cdr(m.as_ref())),
            Sample::Joints(m) => (c.joints, stamp(&m.header), msg::to_cdr(&m)),
            Sample::EePose(m) => (c.ee_pose, stamp(&m.header), msg::to_cdr(&m)),
            Sample::Gripper(m) => (c.gripper, stamp(&m.header), msg::to_cdr(&m)),
            Sample::Action(a) => (c.action, log_ns, msg::to_cdr(&msg::Float64MultiArray::vector(ACTION_LABEL, a.to_vec()))),
        };
        let bytes = bytes.map_err(|e| self.fail(e))?;
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader { channel_id: channel, sequence: self.sequence, log_time: log_ns, publish_time: publish_ns };
        self.writer.write_to_known_channel(&header, &bytes).map_err(|e| self.fail(mcap_why(&e)))?;
        self.messages += 1;
        if self.messages == 1 {
            self.last_log_ns = log_ns;
        }
        self.last_log_ns = self.last_log_ns.max(log_ns);
        Ok(())
    }
}

fn encode_jpeg(m: &msg::Image, quality: u8) -> Result<msg::CompressedImage, String> {
    let color = match m.encoding.as_str() {
        "rgb8" => jpeg_encoder::ColorType::Rgb,
        "bgr8" => jpeg_encoder::ColorType::Bgr,
        other => return Err(format!("cannot JPEG-encode a {other} image; record raw images instead")),
    };
    let (w, h) = (m.width as usize, m.height as usize);
    // Drop any row padding.
    let packed: Vec<u8> =
        if m.step as usize == w * 3 { m.data.clone() } else { m.data.chunks(m.step as usize).take(h).flat_map(|r| r[..w * 3].to_vec()).collect() };
    let mut out = Vec::with_capacity(w * h / 4);
    jpeg_encoder::Encoder::new(&mut out, quality).encode(&packed, m.width as u16, m.height as u16, color).map_err(|e| e.to_string())?;
    Ok(msg::CompressedImage { header: m.header.clone(), format: format!("{}; jpeg compressed bgr8", m.encoding), data: out })
}
