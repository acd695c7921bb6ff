//! Reading episodes back: checked opening (not MCAP, damaged, missing topics are named errors),
//! per-topic summaries for `mcr inspect`, recovery of a truncated file, and the time-aligned
//! (image, proprioception, action) steps training reads.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use super::schema::Schema;
use super::{
    mcap_why, EpisodeMeta, RecordError, ACTION_TOPIC, EE_POSE_TOPIC, MASK_TOPIC, META_NAME,
};
use crate::msg;
use crate::policy::preprocess::decode_bounded;
use crate::robot::joints::JointMap;
use crate::robot::kinematics;
use crate::spaces::{Action, ImageFrame, Proprio};

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

struct Message {
    topic: usize,
    log_ns: u64,
    data: Vec<u8>,
}

struct Topic {
    name: String,
    schema: String,
}

/// One recorded episode, in memory.
pub struct Episode {
    pub path: PathBuf,
    pub meta: EpisodeMeta,
    topics: Vec<Topic>,
    messages: Vec<Message>,
}

/// A camera frame with its segmentation mask (mono8), and the proprioception of the newest
/// joint state logged at or before it (None when none was).
#[derive(Debug, Clone)]
pub struct MaskedFrame {
    pub frame: ImageFrame,
    pub mask: ImageFrame,
    pub proprio: Option<Proprio>,
}

/// One control step of a demonstration: what the operator saw, and what was commanded.
#[derive(Debug, Clone)]
pub struct Step {
    pub log_ns: u64,
    pub image: ImageFrame,
    /// When the step's image was logged: its key in [`Episode::jpeg_frames`].
    pub image_log_ns: u64,
    pub proprio: Proprio,
    pub action: Action,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct TopicSummary {
    pub topic: String,
    pub schema: String,
    pub count: usize,
    pub rate_hz: f64,
    /// Longest time between two messages, seconds.
    pub max_gap_s: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeSummary {
    pub path: PathBuf,
    pub task: String,
    pub success: Option<bool>,
    pub duration_s: f64,
    pub steps: usize,
    pub topics: Vec<TopicSummary>,
}

fn read_file(path: &Path) -> Result<Vec<u8>, RecordError> {
    let bytes =
        std::fs::read(path).map_err(|cause| RecordError::Read { path: path.to_owned(), cause })?;
    if !bytes.starts_with(MAGIC) {
        return Err(RecordError::NotMcap {
            path: path.to_owned(),
            why: "it does not start with the MCAP magic bytes".into(),
        });
    }
    Ok(bytes)
}

/// The last `mcr_episode` metadata record in `bytes`.
fn metadata(path: &Path, bytes: &[u8], lenient: bool) -> Result<EpisodeMeta, RecordError> {
    let reader = if lenient {
        mcap::read::LinearReader::new_with_options(
            bytes,
            mcap::read::Options::IgnoreEndMagic.into(),
        )
    } else {
        mcap::read::LinearReader::new(bytes)
    };
    let reader =
        reader.map_err(|e| RecordError::Damaged { path: path.to_owned(), why: e.to_string() })?;
    let mut last = None;
    for record in reader {
        match record {
            Ok(mcap::records::Record::Metadata(m)) if m.name == META_NAME => {
                last = Some(m.metadata)
            }
            Ok(_) => {}
            Err(_) if lenient => break,
            Err(e) => {
                return Err(RecordError::Damaged { path: path.to_owned(), why: e.to_string() })
            }
        }
    }
    let map = last.ok_or_else(|| RecordError::Content {
        path: path.to_owned(),
        why: format!("no {META_NAME} metadata; was it recorded by mcr?"),
    })?;
    EpisodeMeta::from_map(&map).map_err(|why| RecordError::Content { path: path.to_owned(), why })
}

/// An episode's metadata alone (the file is checked as [`Episode::open`] checks it, its messages
/// are not kept).
pub(crate) fn read_meta(path: &Path) -> Result<EpisodeMeta, RecordError> {
    metadata(path, &read_file(path)?, false)
}

impl Episode {
    pub fn open(path: &Path) -> Result<Episode, RecordError> {
        let bytes = read_file(path)?;
        let meta = metadata(path, &bytes, false)?;
        let stream = mcap::MessageStream::new(&bytes)
            .map_err(|e| RecordError::Damaged { path: path.to_owned(), why: e.to_string() })?;
        let mut topics: Vec<Topic> = Vec::new();
        let mut messages = Vec::new();
        for m in stream {
            let m =
                m.map_err(|e| RecordError::Damaged { path: path.to_owned(), why: e.to_string() })?;
            let topic = match topics.iter().position(|t| t.name == m.channel.topic) {
                Some(i) => i,
                None => {
                    topics.push(Topic {
                        name: m.channel.topic.clone(),
                        schema: m
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| s.name.clone())
                            .unwrap_or_default(),
                    });
                    topics.len() - 1
                }
            };
            messages.push(Message { topic, log_ns: m.log_time, data: m.data.into_owned() });
        }
        messages.sort_by_key(|m| m.log_ns);
        Ok(Episode { path: path.to_owned(), meta, topics, messages })
    }

    fn content(&self, why: String) -> RecordError {
        RecordError::Content { path: self.path.clone(), why }
    }

    fn topic_index(&self, name: &str) -> Result<usize, RecordError> {
        self.topics
            .iter()
            .position(|t| t.name == name)
            .ok_or_else(|| self.content(format!("no messages on {name}")))
    }

    /// Messages on `topic` decoded as `T`, with their log times.
    fn decoded<T: Schema + serde::de::DeserializeOwned>(
        &self,
        topic: &str,
    ) -> Result<Vec<(u64, T)>, RecordError> {
        let i = self.topic_index(topic)?;
        if self.topics[i].schema != T::type_name() {
            return Err(self.content(format!(
                "{topic} holds {}, expected {}",
                self.topics[i].schema,
                T::type_name()
            )));
        }
        self.messages
            .iter()
            .filter(|m| m.topic == i)
            .map(|m| {
                msg::from_cdr(&m.data).map(|v| (m.log_ns, v)).map_err(|e| {
                    self.content(format!("undecodable {} on {topic}: {e}", T::type_name()))
                })
            })
            .collect()
    }

    /// An error naming what the recorder could not write, if anything: such an episode has
    /// holes (missing frames, dropped messages) that training must not paper over.
    pub fn require_whole(&self) -> Result<(), RecordError> {
        if self.meta.recording_errors.is_empty() {
            return Ok(());
        }
        Err(self.content(format!(
            "recorded with errors ({}); re-record it, or move it out of the folder to train without it",
            self.meta.recording_errors.join("; ")
        )))
    }

    /// The commanded actions, in order.
    pub fn actions(&self) -> Result<Vec<(u64, Action)>, RecordError> {
        if !self.topics.iter().any(|t| t.name == ACTION_TOPIC) {
            return Ok(Vec::new());
        }
        let arrays = self.decoded::<msg::Float64MultiArray>(ACTION_TOPIC)?;
        arrays
            .into_iter()
            .map(|(t, a)| {
                let v: [f64; 7] = a.data.as_slice().try_into().map_err(|_| {
                    self.content(format!(
                        "an action on {ACTION_TOPIC} has {} values, expected 7",
                        a.data.len()
                    ))
                })?;
                Ok((
                    t,
                    Action {
                        delta_position_m: Vector3::new(v[0], v[1], v[2]),
                        delta_rotation_rad: Vector3::new(v[3], v[4], v[5]),
                        gripper: v[6],
                    },
                ))
            })
            .collect()
    }

    /// The flange path as recorded.
    pub fn ee_path(&self) -> Result<Vec<(u64, Vector3<f64>)>, RecordError> {
        Ok(self
            .decoded::<msg::PoseStamped>(EE_POSE_TOPIC)?
            .into_iter()
            .map(|(t, p)| {
                (t, Vector3::new(p.pose.position.x, p.pose.position.y, p.pose.position.z))
            })
            .collect())
    }

    /// The flange path the recorded joint states give, by their header stamps (the robot's or
    /// the stand-in's clock, not the recorder's), one entry per distinct stamp, in stamp order.
    /// A repeated stamp is a sensor repeating its last reading, not news.
    pub fn flange_by_stamp(&self) -> Result<Vec<(i64, Vector3<f64>)>, RecordError> {
        let map = JointMap {
            gripper_joint: self.meta.gripper_joint.clone(),
            gripper_closed_rad: self.meta.gripper_closed_rad,
            ignored: Vec::new(),
        };
        let mut path = self
            .decoded::<msg::JointState>(&self.meta.joints_topic)?
            .into_iter()
            .map(|(t, m)| {
                let r = map
                    .read(&m)
                    .map_err(|e| self.content(format!("joint state logged at {t} ns: {e}")))?;
                Ok((r.stamp_ns, kinematics::forward(&r.positions_rad).translation.vector))
            })
            .collect::<Result<Vec<_>, RecordError>>()?;
        path.sort_by_key(|(stamp, _)| *stamp);
        path.dedup_by_key(|(stamp, _)| *stamp);
        Ok(path)
    }

    pub(crate) fn images(&self) -> Result<Vec<(u64, ImageFrame)>, RecordError> {
        let raw = &self.meta.image_topic;
        let jpeg = format!("{raw}/compressed");
        if self.topics.iter().any(|t| t.name == *raw) {
            return Ok(self
                .decoded::<msg::Image>(raw)?
                .into_iter()
                .map(|(t, m)| {
                    (
                        t,
                        ImageFrame {
                            width: m.width,
                            height: m.height,
                            encoding: m.encoding,
                            step: m.step,
                            data: m.data,
                        },
                    )
                })
                .collect());
        }
        if !self.topics.iter().any(|t| t.name == jpeg) {
            return Err(self.content(format!("no camera images (neither {raw} nor {jpeg})")));
        }
        self.decoded::<msg::CompressedImage>(&jpeg)?
            .into_iter()
            .map(|(t, m)| {
                let img = decode_bounded(
                    &m.data,
                    image::ImageFormat::Jpeg,
                    STORED_MAX_SIDE,
                    STORED_MAX_SIDE,
                )
                .map_err(|e| self.content(format!("undecodable JPEG on {jpeg}: {e}")))?
                .to_rgb8();
                Ok((t, ImageFrame::rgb8(img.width(), img.height(), img.into_raw())))
            })
            .collect()
    }

    /// The camera's JPEG frames as recorded, by log time; none when the episode holds raw
    /// images. For showing them without decoding and encoding again (`mcr view`).
    pub fn jpeg_frames(&self) -> Result<BTreeMap<u64, Vec<u8>>, RecordError> {
        let jpeg = format!("{}/compressed", self.meta.image_topic);
        if self.topics.iter().any(|t| t.name == self.meta.image_topic)
            || !self.topics.iter().any(|t| t.name == jpeg)
        {
            return Ok(BTreeMap::new());
        }
        Ok(self
            .decoded::<msg::CompressedImage>(&jpeg)?
            .into_iter()
            .map(|(t, m)| (t, m.data))
            .collect())
    }

    /// Each camera frame that has a segmentation mask (on [`MASK_TOPIC`], logged with it), with
    /// the mask as mono8 and the proprioception at it; none when the episode was recorded
    /// without masks.
    pub fn masked_frames(&self) -> Result<Vec<MaskedFrame>, RecordError> {
        if !self.topics.iter().any(|t| t.name == MASK_TOPIC) {
            return Ok(Vec::new());
        }
        let masks: BTreeMap<u64, msg::CompressedImage> =
            self.decoded::<msg::CompressedImage>(MASK_TOPIC)?.into_iter().collect();
        // Feature-norm centricity needs no joints, so an episode without them still scores;
        // a policy target then reports which frame lacks its proprioception.
        let has_joints = self.topics.iter().any(|t| t.name == self.meta.joints_topic);
        let joints = if has_joints {
            self.decoded::<msg::JointState>(&self.meta.joints_topic)?
        } else {
            Vec::new()
        };
        let map = JointMap {
            gripper_joint: self.meta.gripper_joint.clone(),
            gripper_closed_rad: self.meta.gripper_closed_rad,
            ignored: Vec::new(),
        };
        let mut pairs = Vec::new();
        let mut jj = 0usize;
        for (t, frame) in self.images()? {
            while jj < joints.len() && joints[jj].0 <= t {
                jj += 1;
            }
            let Some(m) = masks.get(&t) else { continue };
            let proprio = match jj.checked_sub(1).map(|j| &joints[j].1) {
                Some(joint) => {
                    let reading = map.read(joint).map_err(|e| {
                        self.content(format!("joint state before the frame at {t} ns: {e}"))
                    })?;
                    Some(kinematics::proprio(
                        &reading.positions_rad,
                        reading.gripper.unwrap_or(0.0),
                    ))
                }
                None => None,
            };
            let mask =
                decode_bounded(&m.data, image::ImageFormat::Png, STORED_MAX_SIDE, STORED_MAX_SIDE)
                    .map_err(|e| {
                        self.content(format!("undecodable PNG mask on {MASK_TOPIC} at {t} ns: {e}"))
                    })?
                    .to_luma8();
            if (mask.width(), mask.height()) != (frame.width, frame.height) {
                return Err(self.content(format!(
                    "the mask at {t} ns is {}x{}, its frame {}x{}",
                    mask.width(),
                    mask.height(),
                    frame.width,
                    frame.height
                )));
            }
            let (width, height) = mask.dimensions();
            pairs.push(MaskedFrame {
                frame,
                mask: ImageFrame {
                    width,
                    height,
                    encoding: "mono8".into(),
                    step: width,
                    data: mask.into_raw(),
                },
                proprio,
            });
        }
        Ok(pairs)
    }

    /// Time-aligned steps at the control rate: each commanded action with the newest image and
    /// joint state logged at or before it. Actions before the first image or joint state are
    /// skipped (nothing was seen yet).
    pub fn steps(&self) -> Result<Vec<Step>, RecordError> {
        let actions = self.actions()?;
        if actions.is_empty() {
            return Err(self.content("the episode has zero steps (no actions)".into()));
        }
        let images = self.images()?;
        let joints = self.decoded::<msg::JointState>(&self.meta.joints_topic)?;
        let map = JointMap {
            gripper_joint: self.meta.gripper_joint.clone(),
            gripper_closed_rad: self.meta.gripper_closed_rad,
            ignored: Vec::new(),
        };
        let size = images.first().map(|(_, f)| (f.width, f.height));
        let mut steps = Vec::with_capacity(actions.len());
        let (mut ii, mut jj) = (0usize, 0usize);
        for (t, action) in actions {
            while ii < images.len() && images[ii].0 <= t {
                ii += 1;
            }
            while jj < joints.len() && joints[jj].0 <= t {
                jj += 1;
            }
            let (Some((image_log_ns, image)), Some(joint)) =
                (ii.checked_sub(1).map(|i| &images[i]), jj.checked_sub(1).map(|j| &joints[j].1))
            else {
                continue;
            };
            if Some((image.width, image.height)) != size {
                return Err(self.content(format!(
                    "an image is {}x{}, the episode's first is {:?}",
                    image.width, image.height, size
                )));
            }
            let reading =
                map.read(joint).map_err(|e| self.content(format!("joint state at {t} ns: {e}")))?;
            steps.push(Step {
                log_ns: t,
                image: image.clone(),
                image_log_ns: *image_log_ns,
                proprio: kinematics::proprio(
                    &reading.positions_rad,
                    reading.gripper.unwrap_or(0.0),
                ),
                action,
            });
        }
        if steps.is_empty() {
            return Err(self.content("no action comes after an image and a joint state".into()));
        }
        Ok(steps)
    }

    pub fn summary(&self) -> EpisodeSummary {
        let mut by_topic: BTreeMap<usize, Vec<u64>> = BTreeMap::new();
        for m in &self.messages {
            by_topic.entry(m.topic).or_default().push(m.log_ns);
        }
        let topics = by_topic
            .into_iter()
            .map(|(i, times)| {
                let span = (times[times.len() - 1] - times[0]) as f64 * 1e-9;
                let max_gap_s =
                    times.windows(2).map(|w| (w[1] - w[0]) as f64 * 1e-9).fold(0.0, f64::max);
                let rate_hz = if span > 0.0 { (times.len() - 1) as f64 / span } else { 0.0 };
                TopicSummary {
                    topic: self.topics[i].name.clone(),
                    schema: self.topics[i].schema.clone(),
                    count: times.len(),
                    rate_hz,
                    max_gap_s,
                }
            })
            .collect();
        let duration_s = match (self.messages.first(), self.messages.last()) {
            (Some(a), Some(b)) => (b.log_ns - a.log_ns) as f64 * 1e-9,
            _ => 0.0,
        };
        let steps = self
            .topics
            .iter()
            .position(|t| t.name == ACTION_TOPIC)
            .map_or(0, |i| self.messages.iter().filter(|m| m.topic == i).count());
        EpisodeSummary {
            path: self.path.clone(),
            task: self.meta.task.clone(),
            success: self.meta.success,
            duration_s,
            steps,
            topics,
        }
    }
}

/// The largest side a stored frame or mask may decode to: a damaged header can claim any size,
/// and the decoder may not allocate past a large camera frame.
const STORED_MAX_SIDE: u32 = 8192;

/// Summaries of `path` (a file) or of every `.mcap` file in it (a folder), sorted by name.
pub fn inspect(path: &Path) -> Result<Vec<EpisodeSummary>, RecordError> {
    episode_files(path)?.iter().map(|f| Episode::open(f).map(|e| e.summary())).collect()
}

/// `path` itself (a file), or every `.mcap` file in it (a folder), sorted by name.
pub fn episode_files(path: &Path) -> Result<Vec<PathBuf>, RecordError> {
    if !path.is_dir() {
        return Ok(vec![path.to_owned()]);
    }
    let entries = std::fs::read_dir(path)
        .map_err(|cause| RecordError::Read { path: path.to_owned(), cause })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(RecordError::Content {
            path: path.to_owned(),
            why: "no .mcap files in this folder".into(),
        });
    }
    Ok(files)
}

/// Rebuild a readable file at `out` from a truncated or unfinished `path`: every message of every
/// complete chunk, the schemas and channels, and the metadata written at the start. Returns the
/// number of messages kept.
pub fn recover(path: &Path, out: &Path) -> Result<u64, RecordError> {
    let bytes = read_file(path)?;
    let mut meta = metadata(path, &bytes, true)?;
    meta.success = None;
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| RecordError::Damaged { path: path.to_owned(), why: e.to_string() })?;
    let file = std::fs::File::create(out)
        .map_err(|cause| RecordError::Create { path: out.to_owned(), cause })?;
    let fail = |e: mcap::McapError| RecordError::Write {
        path: out.to_owned(),
        messages: 0,
        why: mcap_why(&e),
    };
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .compression(None)
        .create(std::io::BufWriter::new(file))
        .map_err(fail)?;
    let mut kept = 0u64;
    for m in stream {
        // The first error is where the cut is: everything before it is whole.
        let Ok(m) = m else { break };
        w.write(&m).map_err(fail)?;
        kept += 1;
    }
    let mut map = meta.to_map();
    map.insert(
        "recovered_from".into(),
        serde_json::Value::String(path.display().to_string()).to_string(),
    );
    w.write_metadata(&mcap::records::Metadata { name: META_NAME.into(), metadata: map })
        .map_err(fail)?;
    w.finish().map_err(fail)?;
    Ok(kept)
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;
    use crate::fuzz;
    use crate::record::{test_meta, EpisodeMeta, Operator, RecordOptions, Recorder, Sample};

    /// A short recorded episode: JPEG frames, joint states, poses and actions.
    fn seed_episode(dir: &Path) -> Vec<u8> {
        let meta = EpisodeMeta {
            operator: Operator::Scripted,
            success: Some(true),
            seed: Some(3),
            ..test_meta()
        };
        let path = dir.join("seed.mcap");
        let r = Recorder::start(
            &path,
            &meta,
            RecordOptions { flush_period: Duration::from_secs(60), ..RecordOptions::default() },
        )
        .expect("start");
        let mut names: Vec<String> =
            crate::spaces::JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect();
        names.push("knuckle".into());
        for k in 0..6i64 {
            let header = msg::Header {
                stamp: msg::Time::from_nanos(k * 100_000_000),
                frame_id: "camera".into(),
            };
            let data = (0..32 * 24 * 3).map(|i| ((i + k as usize * 7) % 256) as u8).collect();
            r.record(
                k * 100_000_000,
                Sample::Image(msg::Image {
                    header: header.clone(),
                    height: 24,
                    width: 32,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: 96,
                    data,
                }),
            );
            let q = vec![0.1 * k as f64, -1.4, 1.5, -1.6, -1.57, 0.2, 0.3];
            r.record(
                k * 100_000_000 + 1,
                Sample::Joints(msg::JointState {
                    header,
                    name: names.clone(),
                    position: q,
                    velocity: vec![0.0; 7],
                    effort: Vec::new(),
                }),
            );
            r.record(k * 100_000_000 + 2, Sample::Action([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]));
        }
        r.finish(&meta).expect("finish");
        std::fs::read(&path).expect("read")
    }

    #[test]
    fn mutated_episode_files_are_named_errors_never_panics() {
        let dir = tempfile::tempdir().expect("tempdir");
        let seed = seed_episode(dir.path());
        let (file, recovered) = (dir.path().join("case.mcap"), dir.path().join("recovered.mcap"));
        let target = |bytes: &[u8]| {
            std::fs::write(&file, bytes).expect("write");
            let _ = recover(&file, &recovered);
            let Ok(episode) = Episode::open(&file) else { return false };
            let _ = episode.summary();
            let _ = (
                episode.actions(),
                episode.ee_path(),
                episode.flange_by_stamp(),
                episode.require_whole(),
            );
            episode.steps().is_ok()
        };
        assert!(target(&seed), "the seed reads back");
        assert_eq!(Episode::open(&file).expect("opens").steps().expect("steps").len(), 6);
        let (_, accepted, slowest) = fuzz::run("mcap", &[seed], fuzz::cases(2000), target);
        assert!(
            accepted > 0 && slowest < Duration::from_secs(2),
            "{accepted} accepted, slowest {slowest:?}"
        );
    }
}
