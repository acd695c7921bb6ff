//! The one thread that owns the ros2-client node of `mcr run`: it takes camera images and joint
//! states off DDS into latest-value slots, and publishes the commands the control loop hands it.
//!
//! ros2-client enters mcr here and nowhere else. The control loop never waits on DDS: it reads
//! the slots and drops commands into a bounded queue (`try_send`), so a slow or blocked publish
//! cannot stall it. Malformed messages are counted and logged (rate-limited), never passed on.
//!
//! The loop also keeps a *final command* here (`set_final`): the zero that goes out last, after
//! everything queued, whenever the thread stops, including when the loop unwinds from a panic
//! and drops the link. The queue can drop commands when full; the final slot cannot.

pub mod cell;
pub mod features;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher,
    QosProfile, Subscription,
};

use crate::config::QosChoice;
use crate::fault::Fault;
use crate::msg::{self, RosMessage};
use crate::policy::preprocess;
use crate::spaces::ImageFrame;
use crate::stats::LogLimiter;
use crate::wire::{wall_ns, Outbound, Received, StampedFrame};

#[derive(Debug, thiserror::Error)]
pub enum RosError {
    #[error("ROS 2 setup failed: {0}")]
    Setup(String),
    #[error("topic name {topic:?}: {why}")]
    TopicName { topic: String, why: String },
    #[error("the ROS thread stopped unexpectedly")]
    ThreadDied,
}

/// The newest accepted message of one stream, shared between the ROS thread and the loop; the
/// loop can also sleep until one arrives (a frame-triggered step).
pub struct Latest<T>(Arc<Slot<T>>);

struct Slot<T> {
    newest: Mutex<Option<Arc<Received<T>>>>,
    arrived: Condvar,
}

impl<T> Clone for Latest<T> {
    fn clone(&self) -> Self {
        Latest(Arc::clone(&self.0))
    }
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Latest(Arc::new(Slot { newest: Mutex::new(None), arrived: Condvar::new() }))
    }
}

impl<T> Latest<T> {
    fn put(&self, msg: T, at: Instant) {
        let mut slot = self.0.newest.lock().unwrap_or_else(|p| p.into_inner());
        let seq = slot.as_ref().map_or(0, |r| r.seq + 1);
        *slot = Some(Arc::new(Received { msg, at, seq }));
        self.0.arrived.notify_all();
    }

    /// The newest message, if any arrived.
    pub fn get(&self) -> Option<Arc<Received<T>>> {
        self.0.newest.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Block until the newest message arrived at or after `after`, or until `until`; returns
    /// at once when it already has (or `until` has passed).
    pub fn wait_arrival(&self, after: Instant, until: Instant) {
        let mut slot = self.0.newest.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            let now = Instant::now();
            if now >= until || slot.as_ref().is_some_and(|r| r.at >= after) {
                return;
            }
            slot =
                self.0.arrived.wait_timeout(slot, until - now).unwrap_or_else(|p| p.into_inner()).0;
        }
    }
}

/// Why a stamp was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
enum StampRefusal {
    /// The same stamp as the last accepted message: a frozen camera, a relay republishing a
    /// cached joint state, a `ros2 topic pub` of a fixed message: not news.
    Repeated,
    Older {
        stamp_ns: i64,
        last_ns: i64,
    },
    Future {
        ahead_ms: i64,
        tolerance_ms: i64,
    },
}

impl std::fmt::Display for StampRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StampRefusal::Repeated => write!(f, "its stamp repeats the previous one's (a frozen driver?); it is not a fresh message"),
            StampRefusal::Older { stamp_ns, last_ns } => write!(f, "stamp {stamp_ns} ns is older than the previous message's {last_ns} ns"),
            StampRefusal::Future { ahead_ms, tolerance_ms } => {
                write!(f, "its stamp is {ahead_ms} ms ahead of this PC's clock (tolerance {tolerance_ms} ms): check the clock sync between the PCs")
            }
        }
    }
}

/// Header stamps must move forward and not run ahead of the wall clock. A refused stamp is never
/// remembered, so one bad stamp from the future cannot block the stream: it recovers as soon as
/// stamps are sane again (a driver restart). A repeated stamp is refused too: the slot keeps the
/// last real reading, which then goes stale by its arrival.
#[derive(Debug)]
struct StampGuard {
    last_ns: Option<i64>,
    tolerance_ns: i64,
}

impl StampGuard {
    fn new(tolerance: Duration) -> StampGuard {
        StampGuard { last_ns: None, tolerance_ns: tolerance.as_nanos() as i64 }
    }

    fn accept(&mut self, stamp_ns: i64, wall_now_ns: i64) -> Result<(), StampRefusal> {
        if stamp_ns > wall_now_ns.saturating_add(self.tolerance_ns) {
            return Err(StampRefusal::Future {
                ahead_ms: (stamp_ns - wall_now_ns) / 1_000_000,
                tolerance_ms: self.tolerance_ns / 1_000_000,
            });
        }
        match self.last_ns {
            Some(last) if stamp_ns == last => Err(StampRefusal::Repeated),
            Some(last) if stamp_ns < last => Err(StampRefusal::Older { stamp_ns, last_ns: last }),
            _ => {
                self.last_ns = Some(stamp_ns);
                Ok(())
            }
        }
    }
}

/// The frames the node takes: anything else is refused before a byte is allocated for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageLimits {
    pub max_width: u32,
    pub max_height: u32,
    /// Longer side over shorter side.
    pub max_aspect: f64,
    /// Clock offset allowed between the camera's PC and this one.
    pub clock_tolerance: Duration,
}

impl ImageLimits {
    /// The bounds a launch config's `[camera]` sets.
    pub fn for_camera(c: &crate::config::CameraSection) -> ImageLimits {
        ImageLimits {
            max_width: c.max_width,
            max_height: c.max_height,
            max_aspect: c.max_aspect,
            clock_tolerance: Duration::from_millis(c.clock_tolerance_ms),
        }
    }

    /// The frame's size against the bounds, from the header fields alone.
    pub fn check(&self, width: u32, height: u32) -> Result<(), ImageRefusal> {
        if width == 0 || height == 0 {
            return Err(ImageRefusal::Empty { width, height });
        }
        if width > self.max_width || height > self.max_height {
            let (max_width, max_height) = (self.max_width, self.max_height);
            return Err(ImageRefusal::TooLarge { width, height, max_width, max_height });
        }
        let aspect = f64::from(width.max(height)) / f64::from(width.min(height));
        if aspect > self.max_aspect {
            return Err(ImageRefusal::Aspect { width, height, aspect, max: self.max_aspect });
        }
        Ok(())
    }

    /// A received image as a frame the control loop may take: within the bounds (checked from
    /// the header, so nothing downstream allocates for a frame outside them), and with an
    /// encoding, step and data that agree.
    pub fn admit(&self, m: msg::Image) -> Result<ImageFrame, ImageRefusal> {
        self.check(m.width, m.height)?;
        let msg::Image { height, width, encoding, step, data, .. } = m;
        let frame = ImageFrame { width, height, encoding, step, data };
        preprocess::check_frame(&frame)?;
        Ok(frame)
    }

    /// A received JPEG (image_transport's `compressed` form) as an rgb8 frame: its size read
    /// from the JPEG's own header and checked before anything is decoded, so a frame outside the
    /// bounds (or a damaged header claiming any size) allocates nothing.
    pub fn admit_jpeg(&self, m: &msg::CompressedImage) -> Result<ImageFrame, ImageRefusal> {
        // "jpeg", or "<encoding>; jpeg compressed <encoding>" as compressed_image_transport
        // writes it.
        if !m.format.split([';', ' ']).any(|w| w.eq_ignore_ascii_case("jpeg")) {
            return Err(ImageRefusal::Compressed(format!(
                "format {:?} is not JPEG (set the camera's compressed transport to jpeg)",
                m.format
            )));
        }
        let undecodable =
            |e: image::ImageError| ImageRefusal::Compressed(format!("undecodable JPEG: {e}"));
        let (width, height) = image::ImageReader::with_format(
            std::io::Cursor::new(&m.data),
            image::ImageFormat::Jpeg,
        )
        .into_dimensions()
        .map_err(undecodable)?;
        self.check(width, height)?;
        let rgb = preprocess::decode_bounded(
            &m.data,
            image::ImageFormat::Jpeg,
            self.max_width,
            self.max_height,
        )
        .map_err(undecodable)?
        .to_rgb8();
        Ok(ImageFrame::rgb8(rgb.width(), rgb.height(), rgb.into_raw()))
    }
}

/// Why a camera image was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageRefusal {
    #[error("{width}x{height} frame is empty")]
    Empty { width: u32, height: u32 },
    #[error("{width}x{height} frame is larger than camera.max_width x max_height {max_width}x{max_height}")]
    TooLarge { width: u32, height: u32, max_width: u32, max_height: u32 },
    #[error("{width}x{height} frame has aspect {aspect:.1}, above camera.max_aspect {max}")]
    Aspect { width: u32, height: u32, aspect: f64, max: f64 },
    /// Its encoding, step and data disagree, or the encoding is not one the encoder takes.
    #[error(transparent)]
    Frame(#[from] preprocess::FrameError),
    /// A compressed image that is not a JPEG, or does not decode.
    #[error("compressed image: {0}")]
    Compressed(String),
}

/// The topics of the policy node.
#[derive(Debug, Clone)]
pub struct PolicyNodeSpec {
    pub domain_id: u16,
    pub node_name: String,
    pub image_topic: String,
    pub image_qos: QosChoice,
    pub joints_topic: String,
    pub joints_qos: QosChoice,
    /// The gripper's own joint-state topic, where its driver publishes the knuckle apart from
    /// the arm's joints (same QoS as the joints).
    pub gripper_state_topic: Option<String>,
    pub image_limits: ImageLimits,
    /// Split deployment: `image_topic` carries features of this length from an encoder host
    /// (`features` module), not camera frames.
    pub features_dim: Option<usize>,
    pub output: crate::config::OutputInterface,
    pub output_topic: String,
    pub gripper_topic: String,
    /// Subscribed only for recording (teleop).
    pub camera_info_topic: Option<String>,
    /// A fault to inject (tests of the fail-safe paths only).
    pub fault: Option<Fault>,
}

impl PolicyNodeSpec {
    /// The node a launch config describes, in `domain_id`, taking `image` (topic and QoS:
    /// [`crate::config::RobotSetup::image_stream`]) with features of `features_dim` there in a
    /// split deployment; `camera_info_topic` for recording only.
    pub fn for_config(
        c: &crate::config::RobotConfig,
        domain_id: u16,
        image: (String, QosChoice),
        features_dim: Option<usize>,
        camera_info_topic: Option<String>,
        fault: Option<Fault>,
    ) -> PolicyNodeSpec {
        let (image_topic, image_qos) = image;
        PolicyNodeSpec {
            domain_id,
            node_name: c.ros.node_name.clone(),
            image_topic,
            image_qos,
            joints_topic: c.joints.topic.clone(),
            joints_qos: c.joints.qos,
            gripper_state_topic: c.joints.gripper_topic.clone(),
            image_limits: ImageLimits::for_camera(&c.camera),
            features_dim,
            output: c.output.interface,
            output_topic: c.output.topic.clone(),
            gripper_topic: c.gripper.command_topic.clone(),
            camera_info_topic,
            fault,
        }
    }
}

/// Where the ROS thread sends a copy of every accepted camera frame, CameraInfo and joint state
/// while an episode is being recorded (None between episodes).
pub type RecordTap = Arc<Mutex<Option<crate::record::RecorderHandle>>>;

/// Counts of what did not go through, for the loop's summaries.
#[derive(Debug, Default)]
pub struct Counters {
    pub images_rejected: AtomicU64,
    /// Of the rejected images, those whose stamp repeated the previous one's.
    pub images_repeated: AtomicU64,
    pub joints_rejected: AtomicU64,
    pub undecodable: AtomicU64,
    pub publish_failed: AtomicU64,
    pub commands_dropped: AtomicU64,
}

impl Counters {
    /// One line for the loop's summaries.
    pub fn summary(&self) -> String {
        let n = |c: &AtomicU64| c.load(Ordering::Relaxed);
        format!(
            "rejected images {} ({} of them repeated stamps), rejected joint states {}, undecodable {}, failed publishes {}, dropped commands {}",
            n(&self.images_rejected),
            n(&self.images_repeated),
            n(&self.joints_rejected),
            n(&self.undecodable),
            n(&self.publish_failed),
            n(&self.commands_dropped)
        )
    }
}

/// The loop's handle on the ROS thread.
pub struct RosLink {
    pub images: Latest<StampedFrame>,
    pub joints: Latest<msg::JointState>,
    /// Empty unless the spec names a gripper state topic.
    pub gripper_states: Latest<msg::JointState>,
    pub counters: Arc<Counters>,
    pub record_tap: RecordTap,
    outbound: Sender<Outbound>,
    final_command: FinalCommand,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// What the ROS thread publishes last, after the queue, whenever it stops.
type FinalCommand = Arc<Mutex<Vec<Outbound>>>;

impl RosLink {
    /// Start the node thread; returns once its subscriptions and publishers exist.
    pub fn start(spec: PolicyNodeSpec) -> Result<RosLink, RosError> {
        let images = Latest::default();
        let joints = Latest::default();
        let gripper_states = Latest::default();
        let counters = Arc::new(Counters::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (outbound, outbound_rx) = crossbeam_channel::bounded(64);
        let (ready_tx, ready_rx) = crossbeam_channel::bounded(1);
        let record_tap = RecordTap::default();
        let final_command = FinalCommand::default();
        let io = NodeIo {
            final_command: Arc::clone(&final_command),
            image_limits: spec.image_limits,
            features_dim: spec.features_dim,
            fault: spec.fault,
            images: images.clone(),
            joints: joints.clone(),
            gripper_states: gripper_states.clone(),
            counters: Arc::clone(&counters),
            stop: Arc::clone(&stop),
            outbound: outbound_rx,
            tap: Arc::clone(&record_tap),
        };
        let thread = std::thread::Builder::new()
            .name("mcr-ros".into())
            .spawn(move || match NodeThread::create(&spec) {
                Ok(mut node) => {
                    let _ = ready_tx.send(Ok(()));
                    node.run(io);
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            })
            .map_err(|e| RosError::Setup(format!("starting the ROS thread: {e}")))?;
        ready_rx.recv().map_err(|_| RosError::ThreadDied)??;
        Ok(RosLink {
            images,
            joints,
            gripper_states,
            counters,
            record_tap,
            outbound,
            final_command,
            stop,
            thread: Some(thread),
        })
    }

    /// The command the thread publishes last when it stops, replacing the one set before.
    pub fn set_final(&self, messages: Vec<Outbound>) {
        *self.final_command.lock().unwrap_or_else(|p| p.into_inner()) = messages;
    }

    /// Whether the ROS thread still runs; once it is gone nothing reaches the robot.
    pub fn alive(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Queue a message for publishing; never blocks. A full queue drops it and counts that.
    pub fn send(&self, m: Outbound) {
        if self.outbound.try_send(m).is_err() {
            self.counters.commands_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Publish what is queued and then the final command, then stop the thread.
    pub fn shutdown(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for RosLink {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

struct NodeIo {
    final_command: FinalCommand,
    image_limits: ImageLimits,
    features_dim: Option<usize>,
    fault: Option<Fault>,
    images: Latest<StampedFrame>,
    joints: Latest<msg::JointState>,
    gripper_states: Latest<msg::JointState>,
    counters: Arc<Counters>,
    stop: Arc<AtomicBool>,
    outbound: Receiver<Outbound>,
    tap: RecordTap,
}

impl NodeIo {
    fn recording(&self) -> bool {
        self.tap.lock().unwrap_or_else(|p| p.into_inner()).is_some()
    }

    fn record(&self, sample: impl FnOnce() -> crate::record::Sample) {
        if let Some(h) = self.tap.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
            h.record(crate::wire::log_ns(), sample());
        }
    }
}

enum CommandPublisher {
    Twist(Publisher<msg::TwistStamped>),
    Joints(Publisher<msg::Float64MultiArray>),
    Trajectory(Publisher<msg::JointTrajectory>),
    Pose(Publisher<msg::PoseStamped>),
}

struct NodeThread {
    // Dropping the node and context shuts DDS down; they must outlive the entities.
    _context: Context,
    _node: Node,
    images: Subscription<msg::Image>,
    joints: Subscription<msg::JointState>,
    gripper_state: Option<Subscription<msg::JointState>>,
    command: CommandPublisher,
    gripper: Publisher<msg::Float64MultiArray>,
    camera_info: Option<Subscription<msg::CameraInfo>>,
}

const IMAGES: Token = Token(1);
const JOINTS: Token = Token(2);

/// Take every waiting message of a joint-state stream into its slot: stamps must move forward
/// (see [`StampGuard`]); `record`: a copy goes to the episode being recorded.
fn drain_joint_states(
    sub: &Subscription<msg::JointState>,
    slot: &Latest<msg::JointState>,
    what: &'static str,
    record: bool,
    io: &NodeIo,
    log: &mut LogLimiter,
    order: &mut StampGuard,
) {
    loop {
        match sub.take() {
            Ok(Some((m, _))) => {
                let now = Instant::now();
                match order.accept(m.header.stamp.as_nanos(), wall_ns()) {
                    Err(why) => {
                        io.counters.joints_rejected.fetch_add(1, Ordering::Relaxed);
                        log.warn(what, now, &format!("rejected a {what}: {why}"));
                    }
                    Ok(()) => {
                        if record {
                            io.record(|| crate::record::Sample::Joints(m.clone()));
                        }
                        slot.put(m, now);
                    }
                }
            }
            Ok(None) => return,
            Err(e) => {
                io.counters.undecodable.fetch_add(1, Ordering::Relaxed);
                log.warn("joints-decode", Instant::now(), &format!("undecodable {what}: {e}"));
            }
        }
    }
}

pub fn subscription_qos(choice: QosChoice) -> QosProfile {
    let base = QosProfile::subscription_default()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 1 });
    match choice {
        QosChoice::BestEffort => base.reliability_best_effort(),
        QosChoice::Reliable => base.reliability_reliable(WhenFull::Fail),
    }
}

/// Reliable, keep-last: never blocks the writer (`WhenFull::Fail` returns instead of waiting).
pub fn publisher_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Fail)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

fn topic_name(topic: &str) -> Result<Name, RosError> {
    Name::parse(topic).map_err(|e| RosError::TopicName { topic: topic.into(), why: e.to_string() })
}

pub fn new_node(domain_id: u16, node_name: &str) -> Result<(Context, Node), RosError> {
    let setup = |e: String| RosError::Setup(e);
    let context = Context::with_options(ContextOptions::new().domain_id(domain_id)).map_err(|e| {
        setup(format!(
            "joining DDS domain {domain_id}: {e}; check that a network interface with multicast is up and that the domain (ROS_DOMAIN_ID or [ros] domain_id) is 0 to 232"
        ))
    })?;
    let name = NodeName::new("/", node_name).map_err(|e| {
        setup(format!(
            "node name {node_name:?}: {e}; use letters, digits and underscores ([ros] node_name)"
        ))
    })?;
    let node = context
        .new_node(name, NodeOptions::new().enable_rosout(false))
        .map_err(|e| setup(format!("node {node_name}: {e}")))?;
    Ok((context, node))
}

pub fn subscribe<T: RosMessage + serde::de::DeserializeOwned + 'static>(
    node: &mut Node,
    topic: &str,
    qos: QosProfile,
) -> Result<Subscription<T>, RosError> {
    let t = node
        .create_topic(&topic_name(topic)?, MessageTypeName::new(T::PACKAGE, T::NAME), &qos)
        .map_err(|e| RosError::Setup(format!("topic {topic}: {e}")))?;
    node.create_subscription::<T>(&t, Some(qos))
        .map_err(|e| RosError::Setup(format!("subscribing to {topic}: {e}")))
}

pub fn advertise<T: RosMessage + serde::Serialize>(
    node: &mut Node,
    topic: &str,
    qos: QosProfile,
) -> Result<Publisher<T>, RosError> {
    let t = node
        .create_topic(&topic_name(topic)?, MessageTypeName::new(T::PACKAGE, T::NAME), &qos)
        .map_err(|e| RosError::Setup(format!("topic {topic}: {e}")))?;
    node.create_publisher::<T>(&t, Some(qos))
        .map_err(|e| RosError::Setup(format!("publishing on {topic}: {e}")))
}

impl NodeThread {
    fn create(spec: &PolicyNodeSpec) -> Result<NodeThread, RosError> {
        use crate::config::OutputInterface as O;
        let (context, mut node) = new_node(spec.domain_id, &spec.node_name)?;
        let images = subscribe(&mut node, &spec.image_topic, subscription_qos(spec.image_qos))?;
        let joints = subscribe(&mut node, &spec.joints_topic, subscription_qos(spec.joints_qos))?;
        let gripper_state = spec
            .gripper_state_topic
            .as_deref()
            .map(|t| subscribe(&mut node, t, subscription_qos(spec.joints_qos)))
            .transpose()?;
        let command = match spec.output {
            O::Twist => {
                CommandPublisher::Twist(advertise(&mut node, &spec.output_topic, publisher_qos())?)
            }
            O::JointVelocity => {
                CommandPublisher::Joints(advertise(&mut node, &spec.output_topic, publisher_qos())?)
            }
            O::JointTrajectory => CommandPublisher::Trajectory(advertise(
                &mut node,
                &spec.output_topic,
                publisher_qos(),
            )?),
            O::Pose => {
                CommandPublisher::Pose(advertise(&mut node, &spec.output_topic, publisher_qos())?)
            }
        };
        let gripper = advertise(&mut node, &spec.gripper_topic, publisher_qos())?;
        let camera_info = spec
            .camera_info_topic
            .as_deref()
            .map(|t| subscribe(&mut node, t, subscription_qos(QosChoice::BestEffort)))
            .transpose()?;
        tracing::info!(
            "ROS 2 node /{} on domain {}: images {} ({:?}), joints {} ({:?}), commands → {} ({:?}), gripper → {}",
            spec.node_name,
            spec.domain_id,
            spec.image_topic,
            spec.image_qos,
            spec.joints_topic,
            spec.joints_qos,
            spec.output_topic,
            spec.output,
            spec.gripper_topic
        );
        if let Some(t) = &spec.gripper_state_topic {
            tracing::info!("the gripper's joint state comes on {t}, apart from the arm's");
        }
        Ok(NodeThread {
            _context: context,
            _node: node,
            images,
            joints,
            gripper_state,
            command,
            gripper,
            camera_info,
        })
    }

    fn run(&mut self, io: NodeIo) {
        let poll = Poll::new();
        let mut poll = match poll {
            Ok(p) => p,
            Err(e) => {
                tracing::error!("ROS thread cannot poll: {e}");
                return;
            }
        };
        let registered = poll
            .registry()
            .register(&mut self.images, IMAGES, Interest::READABLE)
            .and_then(|_| poll.registry().register(&mut self.joints, JOINTS, Interest::READABLE));
        if let Err(e) = registered {
            tracing::error!("ROS thread cannot watch its subscriptions: {e}");
            return;
        }
        let mut events = Events::with_capacity(8);
        let mut log = LogLimiter::new(Duration::from_secs(2));
        let mut image_order = StampGuard::new(io.image_limits.clock_tolerance);
        let mut joint_order = StampGuard::new(io.image_limits.clock_tolerance);
        let mut gripper_order = StampGuard::new(io.image_limits.clock_tolerance);
        let started = Instant::now();
        loop {
            if let Some(Fault::RosThreadPanic { after }) = io.fault {
                // An injected fault for the fail-safe tests: the thread dies as a bug would kill it.
                assert!(
                    started.elapsed() < after,
                    "injected fault: the ROS thread panics ({}={:?})",
                    crate::fault::ENV,
                    io.fault
                );
            }
            // A short timeout: outbound commands are checked at least every millisecond.
            if let Err(e) = poll.poll(&mut events, Some(Duration::from_millis(1))) {
                tracing::error!("ROS poll failed: {e}");
            }
            self.drain_images(&io, &mut log, &mut image_order);
            drain_joint_states(
                &self.joints,
                &io.joints,
                "joint state",
                true,
                &io,
                &mut log,
                &mut joint_order,
            );
            if let Some(sub) = &self.gripper_state {
                // The loop records the gripper's state with each step (teleop), not here.
                drain_joint_states(
                    sub,
                    &io.gripper_states,
                    "gripper joint state",
                    false,
                    &io,
                    &mut log,
                    &mut gripper_order,
                );
            }
            if let Some(sub) = &self.camera_info {
                while let Ok(Some((m, _))) = sub.take() {
                    io.record(|| crate::record::Sample::CameraInfo(Box::new(m)));
                }
            }
            for m in io.outbound.try_iter() {
                self.publish(m, &io.counters, &mut log);
            }
            if io.stop.load(Ordering::SeqCst) {
                for m in io.outbound.try_iter() {
                    self.publish(m, &io.counters, &mut log);
                }
                let last = std::mem::take(
                    &mut *io.final_command.lock().unwrap_or_else(|p| p.into_inner()),
                );
                for m in last {
                    self.publish(m, &io.counters, &mut log);
                }
                // Give reliable writers a moment to get the last command out.
                std::thread::sleep(Duration::from_millis(100));
                return;
            }
        }
    }

    fn drain_images(&self, io: &NodeIo, log: &mut LogLimiter, order: &mut StampGuard) {
        loop {
            match self.images.take() {
                Ok(Some((m, _))) if io.features_dim.is_some() => {
                    self.take_features(m, io, log, order)
                }
                Ok(Some((m, _))) => {
                    let now = Instant::now();
                    let stamp = m.header.stamp.as_nanos();
                    let header = m.header.clone();
                    let is_bigendian = m.is_bigendian;
                    let frame = match io.image_limits.admit(m) {
                        Ok(frame) => frame,
                        Err(why) => {
                            io.counters.images_rejected.fetch_add(1, Ordering::Relaxed);
                            log.warn("image-frame", now, &format!("rejected an image: {why}"));
                            continue;
                        }
                    };
                    let checked = order.accept(stamp, wall_ns()).map_err(|r| {
                        if r == StampRefusal::Repeated {
                            io.counters.images_repeated.fetch_add(1, Ordering::Relaxed);
                        }
                        r.to_string()
                    });
                    match checked {
                        Err(why) => {
                            io.counters.images_rejected.fetch_add(1, Ordering::Relaxed);
                            log.warn("image", now, &format!("rejected an image: {why}"));
                        }
                        Ok(()) => {
                            // Copied only while an episode is being recorded.
                            if io.recording() {
                                let f = &frame;
                                let copy = msg::Image {
                                    header: header.clone(),
                                    height: f.height,
                                    width: f.width,
                                    encoding: f.encoding.clone(),
                                    is_bigendian,
                                    step: f.step,
                                    data: f.data.clone(),
                                };
                                io.record(|| crate::record::Sample::Image(copy));
                            }
                            io.images.put(StampedFrame::camera(stamp, header.frame_id, frame), now);
                        }
                    }
                }
                Ok(None) => return,
                Err(e) => {
                    io.counters.undecodable.fetch_add(1, Ordering::Relaxed);
                    log.warn(
                        "image-decode",
                        Instant::now(),
                        &format!("undecodable image message: {e}"),
                    );
                }
            }
        }
    }

    /// A features message from an encoder host, admitted like an image: well formed, and its
    /// source stamp moving forward and not ahead of this PC's clock.
    fn take_features(
        &self,
        m: msg::Image,
        io: &NodeIo,
        log: &mut LogLimiter,
        order: &mut StampGuard,
    ) {
        let now = Instant::now();
        let dim = io.features_dim.unwrap_or_default();
        let admitted = features::admit(m, dim).map_err(|r| r.to_string()).and_then(|f| {
            order.accept(f.stamp_ns, wall_ns()).map(|_| f).map_err(|r| {
                if r == StampRefusal::Repeated {
                    io.counters.images_repeated.fetch_add(1, Ordering::Relaxed);
                }
                r.to_string()
            })
        });
        match admitted {
            Ok(f) => io.images.put(f, now),
            Err(why) => {
                io.counters.images_rejected.fetch_add(1, Ordering::Relaxed);
                log.warn("features", now, &format!("rejected features: {why}"));
            }
        }
    }

    fn publish(&self, m: Outbound, counters: &Counters, log: &mut LogLimiter) {
        let result = match (m, &self.command) {
            (Outbound::Twist(t), CommandPublisher::Twist(p)) => {
                p.publish(t).map_err(|e| e.to_string())
            }
            (Outbound::JointVelocities(j), CommandPublisher::Joints(p)) => {
                p.publish(j).map_err(|e| e.to_string())
            }
            (Outbound::Trajectory(t), CommandPublisher::Trajectory(p)) => {
                p.publish(t).map_err(|e| e.to_string())
            }
            (Outbound::Pose(t), CommandPublisher::Pose(p)) => {
                p.publish(t).map_err(|e| e.to_string())
            }
            (Outbound::Gripper(g), _) => self.gripper.publish(g).map_err(|e| e.to_string()),
            _ => Err("command does not match the configured output interface".into()),
        };
        if let Err(e) = result {
            counters.publish_failed.fetch_add(1, Ordering::Relaxed);
            log.warn("publish", Instant::now(), &format!("publish failed: {e}"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fuzz;
    use crate::robot::joints::JointMap;

    const NOW: i64 = 1_765_000_000_000_000_000;
    const MS: i64 = 1_000_000;

    /// What the ROS thread does with an image's bytes, then what the control step does with the
    /// frame; the same for a joint state. True if the message got through.
    fn take_message(
        bytes: &[u8],
        limits: &ImageLimits,
        pre: &mut preprocess::Preprocessor,
    ) -> bool {
        if let Ok(m) = msg::from_cdr::<msg::Image>(bytes) {
            let Ok(frame) = limits.admit(m) else { return false };
            let input = pre.run(&frame).expect("an admitted frame preprocesses");
            assert_eq!(input.len(), 3 * 224 * 224);
            return true;
        }
        let map = JointMap {
            gripper_joint: "knuckle".into(),
            gripper_closed_rad: 0.8,
            ignored: Vec::new(),
        };
        msg::from_cdr::<msg::JointState>(bytes).is_ok_and(|m| map.read(&m).is_ok())
    }

    #[test]
    fn mutated_cdr_images_and_joint_states_are_refused_or_fit_the_bounds() {
        // Tight bounds, so mutated sizes meet them often; nothing allocates beyond them.
        let limits = ImageLimits {
            max_width: 128,
            max_height: 96,
            max_aspect: 4.0,
            clock_tolerance: Duration::ZERO,
        };
        let header = msg::Header { stamp: msg::Time::from_nanos(NOW), frame_id: "camera".into() };
        let image = |encoding: &str, width: u32, height: u32, step: u32| msg::Image {
            header: header.clone(),
            height,
            width,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data: (0..step * height).map(|i| (i % 251) as u8).collect(),
        };
        let mut names: Vec<String> =
            crate::spaces::JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect();
        names.push("knuckle".into());
        let joints = msg::JointState {
            header: header.clone(),
            name: names,
            position: vec![0.1; 7],
            velocity: vec![0.0; 7],
            effort: Vec::new(),
        };
        let seeds = vec![
            msg::to_cdr(&image("rgb8", 64, 48, 64 * 3)).expect("cdr"),
            msg::to_cdr(&image("bgra8", 40, 30, 40 * 4 + 8)).expect("cdr"),
            msg::to_cdr(&joints).expect("cdr"),
        ];
        let mut pre = preprocess::Preprocessor::default();
        assert!(
            seeds.iter().all(|s| take_message(s, &limits, &mut pre)),
            "every seed gets through"
        );
        let (_, accepted, slowest) =
            fuzz::run("cdr", &seeds, fuzz::cases(3000), |b| take_message(b, &limits, &mut pre));
        assert!(
            accepted > 0 && slowest < Duration::from_secs(2),
            "{accepted} accepted, slowest {slowest:?}"
        );
    }

    #[test]
    fn stamps_that_go_backwards_are_refused() {
        let mut joints = StampGuard::new(Duration::from_millis(100));
        assert!(joints.accept(NOW, NOW).is_ok());
        assert_eq!(
            joints.accept(NOW, NOW + MS),
            Err(StampRefusal::Repeated),
            "a relay republishing one joint state"
        );
        let e = joints.accept(NOW - 1, NOW).expect_err("older stamp").to_string();
        assert!(e.contains(&(NOW - 1).to_string()) && e.contains(&NOW.to_string()), "{e}");
        assert!(joints.accept(NOW + MS, NOW).is_ok());
    }

    #[test]
    fn a_frozen_camera_repeating_its_stamp_is_not_fresh() {
        let mut images = StampGuard::new(Duration::from_millis(100));
        assert!(images.accept(NOW, NOW).is_ok());
        for k in 1..5 {
            let e = images.accept(NOW, NOW + k * 33 * MS).expect_err("repeated stamp");
            assert_eq!(e, StampRefusal::Repeated);
            assert!(e.to_string().contains("repeats"), "{e}");
        }
        assert!(images.accept(NOW + 33 * MS, NOW + 200 * MS).is_ok(), "a new stamp is news again");
    }

    #[test]
    fn one_future_stamp_is_refused_and_the_stream_recovers() {
        let mut images = StampGuard::new(Duration::from_millis(100));
        assert!(images.accept(NOW, NOW).is_ok());
        // A stamp an hour ahead (a camera PC with a wrong clock, a corrupted header).
        let e = images.accept(NOW + 3_600_000 * MS, NOW + 33 * MS).expect_err("future");
        assert!(matches!(e, StampRefusal::Future { .. }) && e.to_string().contains("ahead"), "{e}");
        // Sane stamps after it pass: the bad one was never taken as the newest.
        assert!(images.accept(NOW + 66 * MS, NOW + 66 * MS).is_ok());
        // Within the tolerance is fine; beyond it is not.
        assert!(images.accept(NOW + 150 * MS, NOW + 66 * MS).is_ok());
        assert!(images.accept(NOW + 400 * MS, NOW + 200 * MS).is_err());
    }

    #[test]
    fn a_jpeg_is_decoded_to_rgb8_and_refused_by_its_header_or_its_format_before_decoding() {
        let limits = ImageLimits {
            max_width: 320,
            max_height: 240,
            max_aspect: 4.0,
            clock_tolerance: Duration::ZERO,
        };
        let jpeg = |w: u32, h: u32| {
            let img = image::RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([(x * 4) as u8, (y * 4) as u8, 90])
            });
            let mut bytes = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95)
                .encode_image(&img)
                .expect("encode");
            msg::CompressedImage {
                format: "rgb8; jpeg compressed bgr8".into(),
                data: bytes,
                ..Default::default()
            }
        };
        let frame = limits.admit_jpeg(&jpeg(64, 48)).expect("a small JPEG");
        assert_eq!(
            (frame.width, frame.height, frame.encoding.as_str(), frame.step),
            (64, 48, "rgb8", 192)
        );
        // Its pixels, within JPEG's loss: red rises along x.
        let red = |x: usize| i32::from(frame.data[(10 * 64 + x) * 3]);
        assert!((red(40) - 160).abs() < 12 && (red(5) - 20).abs() < 12, "{} {}", red(5), red(40));
        let too_big = limits.admit_jpeg(&jpeg(640, 480)).expect_err("larger than the bounds");
        assert!(
            matches!(too_big, ImageRefusal::TooLarge { width: 640, height: 480, .. }),
            "{too_big:?}"
        );
        let png = msg::CompressedImage { format: "png".into(), ..jpeg(64, 48) };
        assert!(
            matches!(limits.admit_jpeg(&png), Err(ImageRefusal::Compressed(why)) if why.contains("not JPEG"))
        );
        let truncated = jpeg(64, 48);
        let truncated = msg::CompressedImage { data: truncated.data[..20].to_vec(), ..truncated };
        assert!(matches!(limits.admit_jpeg(&truncated), Err(ImageRefusal::Compressed(_))));
    }

    #[test]
    fn frames_outside_the_bounds_are_refused_by_their_header() {
        let limits = ImageLimits {
            max_width: 1920,
            max_height: 1080,
            max_aspect: 4.0,
            clock_tolerance: Duration::ZERO,
        };
        assert!(limits.check(640, 480).is_ok());
        let e = limits.check(1, 1_000_000).expect_err("1 x 1,000,000");
        assert!(matches!(e, ImageRefusal::TooLarge { .. }), "{e:?}");
        let e = e.to_string();
        assert!(e.contains("1x1000000") && e.contains("max_height"), "{e}");
        let e = limits.check(1000, 10).expect_err("thin");
        assert!(matches!(e, ImageRefusal::Aspect { .. }) && e.to_string().contains("aspect 100.0"));
        let e = limits.check(0, 480).expect_err("empty");
        assert_eq!(e, ImageRefusal::Empty { width: 0, height: 480 });
        assert!(e.to_string().contains("empty"));
        assert!(matches!(limits.check(4000, 3000), Err(ImageRefusal::TooLarge { .. })));
    }

    #[test]
    fn latest_keeps_the_newest_and_counts() {
        let slot = Latest::default();
        assert!(slot.get().is_none());
        let t = Instant::now();
        slot.put(1u8, t);
        slot.put(2u8, t);
        let r = slot.get().expect("value");
        assert_eq!((r.msg, r.seq), (2, 1));
    }
}
