//! Encoder features on the wire, for the split deployment (the encoder on a GPU host, the head
//! and the safety filter on the robot PC): their message, its admission on the robot PC, and the
//! encoder host's node thread (camera in, features out).
//!
//! The message is a stock `sensor_msgs/Image` so that `ros2 topic echo`, `ros2 topic hz` and
//! rosbag handle it without a package of ours: `32FC1`, one row of `feature_dim` little-endian
//! floats, the **source image's header stamp** (so the robot PC ages features by when the camera
//! took the picture), and `frame_id` saying what made them:
//! `mcr-features/1 encoder=<sha256 of the fp32 encoder file> preprocess=<version> precision=<p> camera=<source frame_id>`.
//! A message that does not parse, has the wrong size, or holds NaN is refused like a bad image.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};

use super::{
    advertise, new_node, subscribe, subscription_qos, ImageLimits, ImageRefusal, Latest, RosError,
    StampGuard,
};
use crate::config::{ImageTransport, QosChoice};
use crate::msg::{self, Header, Time};
use crate::spaces::{ImageFrame, RemoteFeatures};
use crate::stats::LogLimiter;
use crate::wire::{wall_ns, StampedFrame};

const TAG: &str = "mcr-features/1";
const ENCODING: &str = "32FC1";

/// The features message for the image stamped `stamp_ns` in `camera_frame`.
pub fn to_message(stamp_ns: i64, camera_frame: &str, f: &RemoteFeatures) -> msg::Image {
    let frame_id = format!(
        "{TAG} encoder={} preprocess={} precision={} camera={camera_frame}",
        f.encoder_sha256, f.preprocess, f.precision
    );
    let data = f.values.iter().flat_map(|x| x.to_le_bytes()).collect();
    let width = f.values.len() as u32;
    msg::Image {
        header: Header { stamp: Time::from_nanos(stamp_ns), frame_id },
        height: 1,
        width,
        encoding: ENCODING.into(),
        is_bigendian: 0,
        step: 4 * width,
        data,
    }
}

/// Why a features message was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FeaturesRefusal {
    #[error("a features message is {ENCODING}, one row, little-endian; got {encoding:?}, {height} rows, is_bigendian {is_bigendian} (is the topic a camera's?)")]
    NotFeatures { encoding: String, height: u32, is_bigendian: u8 },
    #[error("{width} features (step {step}, {bytes} bytes) arrived; the head takes {dim} ({} bytes)", 4 * dim)]
    Length { width: u32, step: u32, bytes: usize, dim: usize },
    /// The identity in `frame_id` does not parse: not from `mcr serve`, or a field missing.
    #[error("frame_id {frame_id:?} {why}")]
    Identity { frame_id: String, why: String },
    #[error("the features hold NaN or infinite values")]
    NotFinite,
}

/// A received features message as the control loop may take it: `dim` floats, all finite, and
/// an identity that parses (whether it is the right encoder is the policy's check).
pub fn admit(m: msg::Image, dim: usize) -> Result<StampedFrame, FeaturesRefusal> {
    if m.encoding != ENCODING || m.height != 1 || m.is_bigendian != 0 {
        let (encoding, height, is_bigendian) = (m.encoding, m.height, m.is_bigendian);
        return Err(FeaturesRefusal::NotFeatures { encoding, height, is_bigendian });
    }
    if m.width as usize != dim || m.step != 4 * m.width || m.data.len() != 4 * dim {
        let (width, step, bytes) = (m.width, m.step, m.data.len());
        return Err(FeaturesRefusal::Length { width, step, bytes, dim });
    }
    let frame_id = &m.header.frame_id;
    let identity = |why: String| FeaturesRefusal::Identity { frame_id: frame_id.clone(), why };
    let mut fields = std::collections::HashMap::new();
    let mut words = frame_id.split_whitespace();
    if words.next() != Some(TAG) {
        return Err(identity(format!("does not start with {TAG:?}: not features from mcr serve")));
    }
    for w in words {
        let (k, v) =
            w.split_once('=').ok_or_else(|| identity(format!("has {w:?}, not key=value")))?;
        fields.insert(k, v);
    }
    let field = |k: &str| {
        fields.get(k).map(|v| (*v).to_owned()).ok_or_else(|| identity(format!("lacks {k}=")))
    };
    let values: Vec<f32> =
        m.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    if values.iter().any(|x| !x.is_finite()) {
        return Err(FeaturesRefusal::NotFinite);
    }
    let features = RemoteFeatures {
        values,
        encoder_sha256: field("encoder")?,
        preprocess: field("preprocess")?,
        precision: field("precision")?,
    };
    Ok(StampedFrame {
        stamp_ns: m.header.stamp.as_nanos(),
        frame_id: fields.get("camera").map(|c| (*c).to_owned()).unwrap_or_default(),
        sight: crate::spaces::Sight::Features(Arc::new(features)),
    })
}

/// What the encoder host's node subscribes and publishes.
#[derive(Debug, Clone)]
pub struct EncoderNodeSpec {
    pub domain_id: u16,
    pub node_name: String,
    /// The camera's topic; with `transport` compressed, its JPEG form on `<image_topic>/compressed`
    /// is subscribed instead.
    pub image_topic: String,
    pub transport: ImageTransport,
    pub image_qos: QosChoice,
    pub image_limits: ImageLimits,
    pub features_topic: String,
}

/// A camera frame as the encoder host took it: the frame, its stamp and frame id.
pub type SourceFrame = (i64, String, ImageFrame);

/// The encoder host's handle on its ROS thread: the newest admitted camera frame in, features
/// out through a bounded queue (never blocks; a full queue drops and counts).
pub struct EncoderNode {
    pub frames: Latest<SourceFrame>,
    pub rejected: Arc<std::sync::atomic::AtomicU64>,
    out: Sender<msg::Image>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl EncoderNode {
    /// Start the thread; returns once its subscription and publisher exist.
    pub fn start(spec: EncoderNodeSpec) -> Result<EncoderNode, RosError> {
        let frames = Latest::default();
        let rejected = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (out, out_rx) = crossbeam_channel::bounded::<msg::Image>(4);
        let (ready_tx, ready_rx) = crossbeam_channel::bounded(1);
        let (slot, count, flag) = (frames.clone(), Arc::clone(&rejected), Arc::clone(&stop));
        let thread = std::thread::Builder::new()
            .name("mcr-serve-ros".into())
            .spawn(move || {
                let made = (|| {
                    let (context, mut node) = new_node(spec.domain_id, &spec.node_name)?;
                    let qos = subscription_qos(spec.image_qos);
                    let images = match spec.transport {
                        ImageTransport::Raw => {
                            CameraIn::Raw(subscribe(&mut node, &spec.image_topic, qos)?)
                        }
                        ImageTransport::Compressed => CameraIn::Jpeg(subscribe(
                            &mut node,
                            &format!("{}/compressed", spec.image_topic),
                            qos,
                        )?),
                    };
                    // Best effort, keep last 1: a late features message is worth nothing to the
                    // robot, and a reliable writer would retransmit it after newer ones exist.
                    let features = advertise::<msg::Image>(
                        &mut node,
                        &spec.features_topic,
                        subscription_qos(QosChoice::BestEffort),
                    )?;
                    Ok::<_, RosError>((context, node, images, features))
                })();
                match made {
                    Ok((_context, _node, images, features)) => {
                        let _ = ready_tx.send(Ok(()));
                        serve_io(
                            &images,
                            &features,
                            &spec.image_limits,
                            &slot,
                            &count,
                            &out_rx,
                            &flag,
                        );
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| RosError::Setup(e.to_string()))?;
        ready_rx.recv().map_err(|_| RosError::ThreadDied)??;
        Ok(EncoderNode { frames, rejected, out, stop, thread: Some(thread) })
    }

    /// Queue a features message; false if the queue was full (the message is dropped).
    pub fn publish(&self, m: msg::Image) -> bool {
        self.out.try_send(m).is_ok()
    }

    /// Whether the ROS thread still runs.
    pub fn alive(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }
}

impl Drop for EncoderNode {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The camera as the encoder host takes it.
enum CameraIn {
    Raw(ros2_client::Subscription<msg::Image>),
    Jpeg(ros2_client::Subscription<msg::CompressedImage>),
}

impl CameraIn {
    /// The next queued image (None when none is): its stamp and frame id, and the frame or why
    /// it was refused.
    #[allow(clippy::type_complexity)]
    fn take(
        &self,
        limits: &ImageLimits,
    ) -> Result<Option<(i64, String, Result<ImageFrame, ImageRefusal>)>, ros2_client::ReadError>
    {
        Ok(match self {
            CameraIn::Raw(s) => s.take()?.map(|(m, _)| {
                let (stamp, frame_id) = (m.header.stamp.as_nanos(), m.header.frame_id.clone());
                (stamp, frame_id, limits.admit(m))
            }),
            CameraIn::Jpeg(s) => s.take()?.map(|(m, _)| {
                (m.header.stamp.as_nanos(), m.header.frame_id.clone(), limits.admit_jpeg(&m))
            }),
        })
    }
}

fn serve_io(
    images: &CameraIn,
    features: &ros2_client::Publisher<msg::Image>,
    limits: &ImageLimits,
    slot: &Latest<SourceFrame>,
    rejected: &std::sync::atomic::AtomicU64,
    out: &Receiver<msg::Image>,
    stop: &AtomicBool,
) {
    let mut log = LogLimiter::new(Duration::from_secs(2));
    let mut order = StampGuard::new(limits.clock_tolerance);
    while !stop.load(Ordering::SeqCst) {
        loop {
            match images.take(limits) {
                Ok(Some((stamp, frame_id, frame))) => {
                    let now = Instant::now();
                    let admitted = frame.map_err(|r| r.to_string()).and_then(|frame| {
                        order.accept(stamp, wall_ns()).map(|_| frame).map_err(|r| r.to_string())
                    });
                    match admitted {
                        Ok(frame) => slot.put((stamp, frame_id, frame), now),
                        Err(why) => {
                            rejected.fetch_add(1, Ordering::Relaxed);
                            log.warn("image", now, &format!("rejected an image: {why}"));
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    rejected.fetch_add(1, Ordering::Relaxed);
                    log.warn(
                        "image-decode",
                        Instant::now(),
                        &format!("undecodable image message: {e}"),
                    );
                }
            }
        }
        if let Ok(m) = out.recv_timeout(Duration::from_millis(1)) {
            if let Err(e) = features.publish(m) {
                log.warn("publish", Instant::now(), &format!("publishing features failed: {e}"));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features() -> RemoteFeatures {
        RemoteFeatures {
            values: vec![0.5, -1.25, 3.0],
            encoder_sha256: "ab".repeat(32),
            preprocess: "short256-crop224-imagenet/1".into(),
            precision: "fp32".into(),
        }
    }

    #[test]
    fn features_round_trip_through_the_message_with_the_source_stamp() {
        let m = to_message(1_765_000_000_123_456_789, "camera_color_optical_frame", &features());
        let bytes = msg::to_cdr(&m).expect("cdr");
        let back = admit(msg::from_cdr(&bytes).expect("decodes"), 3).expect("admitted");
        assert_eq!(back.stamp_ns, 1_765_000_000_123_456_789);
        assert_eq!(back.frame_id, "camera_color_optical_frame");
        match back.sight {
            crate::spaces::Sight::Features(f) => assert_eq!(*f, features()),
            crate::spaces::Sight::Frame(_) => panic!("features came back as a frame"),
        }
    }

    #[test]
    fn camera_images_wrong_sizes_nan_and_foreign_frame_ids_are_refused_naming_why() {
        let good = to_message(1, "cam", &features());
        let mut camera = good.clone();
        camera.encoding = "rgb8".into();
        let e = admit(camera, 3).expect_err("rgb8");
        assert!(
            matches!(e, FeaturesRefusal::NotFeatures { .. }) && e.to_string().contains("camera's")
        );
        let e = admit(good.clone(), 2048).expect_err("dim");
        assert!(matches!(e, FeaturesRefusal::Length { dim: 2048, .. }), "{e:?}");
        assert!(e.to_string().contains("the head takes 2048"), "{e}");
        let mut nan = features();
        nan.values[1] = f32::NAN;
        assert!(admit(to_message(1, "cam", &nan), 3).expect_err("nan").to_string().contains("NaN"));
        let mut foreign = good.clone();
        foreign.header.frame_id = "camera_color_optical_frame".into();
        assert!(admit(foreign, 3).expect_err("foreign").to_string().contains("mcr serve"));
        let mut partial = good;
        partial.header.frame_id = format!("{TAG} preprocess=x precision=fp32");
        assert!(admit(partial, 3).expect_err("no encoder").to_string().contains("lacks encoder="));
    }
}
