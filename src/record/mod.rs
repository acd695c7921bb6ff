//! Demonstrations on disk: one MCAP file per episode in the ROS 2 convention (schema encoding
//! `ros2msg` with full definitions, message encoding `cdr`), so Foxglove, rosbag2 and the Python
//! MCAP readers open them; episode metadata as MCAP metadata; the dataset reader training uses;
//! inspection and recovery of damaged files.
//!
//! What a file holds, by topic (the sensor topics are the cell's own, named in the metadata):
//! camera images (raw `sensor_msgs/Image` or JPEG `sensor_msgs/CompressedImage`), CameraInfo,
//! `/joint_states`, [`EE_POSE_TOPIC`] (tool0 in base_link, from the joints), [`GRIPPER_TOPIC`]
//! (the knuckle alone) and [`ACTION_TOPIC`]: the 7-d actions actually commanded, after the
//! safety filter, stamped at the control rate. Those are the training labels.

mod align;
mod reader;
mod schema;
mod writer;

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use align::{align_path, PathAlignment};
pub(crate) use reader::read_meta;
pub use reader::{
    episode_files, inspect, recover, Episode, EpisodeSummary, MaskedFrame, Step, TopicSummary,
};
pub use writer::{
    part_path, ImageFormat, RecordOptions, RecordSummary, Recorder, RecorderHandle, Sample,
};

pub const EE_POSE_TOPIC: &str = "/mcr/ee_pose";
pub const GRIPPER_TOPIC: &str = "/mcr/gripper_state";
pub const ACTION_TOPIC: &str = "/mcr/action";
/// Optional (`mcr collect --segmentation`): which pixels of each frame show the gripper or the
/// objects the task moves, mono8 (255 = them) as PNG CompressedImage, stamped like the frame.
pub const MASK_TOPIC: &str = "/mcr/segmentation/compressed";
/// Name of the MCAP metadata record holding [`EpisodeMeta`]; written at the start and again,
/// complete, at the end (the reader takes the last).
pub const META_NAME: &str = "mcr_episode";
/// Layout label of the action arrays: the order of the seven values.
pub const ACTION_LABEL: &str = "dx,dy,dz,drx,dry,drz,gripper";

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("cannot create {path}: {cause}")]
    Create { path: PathBuf, cause: std::io::Error },
    #[error("writing {path} failed after {messages} messages: {why}; the episode up to that point is kept in the file (if it was cut short, `mcr inspect --recover {path}` rebuilds it)")]
    Write { path: PathBuf, messages: u64, why: String },
    #[error("cannot read {path}: {cause}")]
    Read { path: PathBuf, cause: std::io::Error },
    #[error("{path} is not an MCAP file: {why}")]
    NotMcap { path: PathBuf, why: String },
    #[error("{path} is damaged: {why}; `mcr inspect --recover {path}` keeps every complete chunk")]
    Damaged { path: PathBuf, why: String },
    #[error("{path}: {why}")]
    Content { path: PathBuf, why: String },
}

/// Who drove an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Operator {
    Keyboard,
    Scripted,
    Policy,
}

/// What the metadata says about an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub task: String,
    pub operator: Operator,
    /// None while recording, or when the episode ended without a verdict.
    pub success: Option<bool>,
    /// The stand-in's start conditions come from this seed; None on the real cell.
    pub seed: Option<u64>,
    /// How much of the task's start ranges the seed's draws spanned (1: all; `sim::Start`).
    /// Episodes recorded before it existed used the full ranges.
    #[serde(default = "full_spread")]
    pub start_spread: f64,
    pub control_rate_hz: f64,
    pub image_topic: String,
    pub camera_info_topic: String,
    pub joints_topic: String,
    pub gripper_joint: String,
    pub gripper_closed_rad: f64,
    pub mcr_version: String,
    /// sha256 of the calibration files in use, so demos from a moved camera can be told apart.
    pub calibration_sha256: String,
    pub started_unix_ns: i64,
    /// Where the task object ended up (the stand-in knows; on the robot, None).
    pub final_object_position_m: Option<[f64; 3]>,
    /// What the recorder could not write (a frame it could not encode, messages dropped because
    /// it fell behind), filled in by the recorder when it finishes. An episode with any is not
    /// whole: training refuses it.
    #[serde(default)]
    pub recording_errors: Vec<String>,
}

fn full_spread() -> f64 {
    1.0
}

impl EpisodeMeta {
    fn to_map(&self) -> BTreeMap<String, String> {
        let v = serde_json::to_value(self).unwrap_or_default();
        v.as_object()
            .map(|o| o.iter().map(|(k, v)| (k.clone(), v.to_string())).collect())
            .unwrap_or_default()
    }

    fn from_map(map: &BTreeMap<String, String>) -> Result<EpisodeMeta, String> {
        let mut obj = serde_json::Map::new();
        for (k, v) in map {
            let value =
                serde_json::from_str(v).map_err(|e| format!("metadata field {k} = {v:?}: {e}"))?;
            obj.insert(k.clone(), value);
        }
        serde_json::from_value(serde_json::Value::Object(obj))
            .map_err(|e| format!("episode metadata: {e}"))
    }
}

/// An MCAP error with its cause (mcap's own text hides the io::Error, e.g. "No space left").
fn mcap_why(e: &mcap::McapError) -> String {
    match std::error::Error::source(e) {
        Some(cause) => format!("{e}: {cause}"),
        None => e.to_string(),
    }
}

/// Metadata for the record module's unit tests: a keyboard lift episode at 10 Hz with short
/// topic names and a "knuckle" gripper joint at 0.8 rad closed.
#[cfg(test)]
pub(crate) fn test_meta() -> EpisodeMeta {
    EpisodeMeta {
        task: "lift".into(),
        operator: Operator::Keyboard,
        success: None,
        seed: None,
        start_spread: 1.0,
        control_rate_hz: 10.0,
        image_topic: "/image".into(),
        camera_info_topic: "/info".into(),
        joints_topic: "/joint_states".into(),
        gripper_joint: "knuckle".into(),
        gripper_closed_rad: 0.8,
        mcr_version: "test".into(),
        calibration_sha256: String::new(),
        started_unix_ns: 0,
        final_object_position_m: None,
        recording_errors: Vec::new(),
    }
}

/// sha256 over the named calibration files' bytes, in order.
pub fn calibration_sha256(files: &[PathBuf]) -> std::io::Result<String> {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for f in files {
        h.update(std::fs::read(f)?);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_round_trips_through_strings() {
        let m = EpisodeMeta {
            task: "lift".into(),
            operator: Operator::Scripted,
            success: Some(true),
            seed: Some(7),
            start_spread: 0.25,
            control_rate_hz: 10.0,
            image_topic: "/i".into(),
            camera_info_topic: "/c".into(),
            joints_topic: "/j".into(),
            gripper_joint: "k".into(),
            gripper_closed_rad: 0.7929,
            mcr_version: "0.1.0".into(),
            calibration_sha256: "ab".into(),
            started_unix_ns: 5,
            final_object_position_m: Some([0.1, 0.2, 0.3]),
            recording_errors: vec!["1 frame not encoded: cannot JPEG-encode a mono16 image".into()],
        };
        let map = m.to_map();
        assert_eq!(map["success"], "true");
        assert_eq!(EpisodeMeta::from_map(&map), Ok(m.clone()));
        // Episodes recorded before the start spread existed used the full ranges.
        let mut older = map.clone();
        older.remove("start_spread");
        older.remove("recording_errors");
        assert_eq!(
            EpisodeMeta::from_map(&older).map(|o| (o.start_spread, o.recording_errors.len())),
            Ok((1.0, 0))
        );
        let mut bad = map.clone();
        bad.insert("seed".into(), "x".into());
        assert!(EpisodeMeta::from_map(&bad).expect_err("bad").contains("seed"));
    }
}
