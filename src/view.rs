//! What the robot sees, for a person: rerun views of a running control loop (`--rerun` on
//! `mcr run`, `mcr teleop`, `mcr eval`, `mcr collect`), of the stand-in cell (`mcr sim`), of
//! recorded episodes (`mcr view`) and of an encoder's attention (`mcr centricity`), in one
//! layout.
//!
//! The layout, by entity (rerun's default views group them by their first part):
//! - `world`: the arm's frames by forward kinematics (base → each joint → flange → fingertips),
//!   the safety filter's workspace box, the camera's pose and pinhole from the calibration with
//!   the frame in it (`world/camera/image`, JPEG), and the commanded flange velocity as an arrow
//!   (metres per second drawn as metres);
//! - `encoder/crop`: the 224² crop the encoder sees, with its Grad-CAM over it where asked for
//!   (`encoder/crop/gradcam`, red by heat) and the gripper-and-objects mask (`encoder/crop/mask`);
//! - `world/object`: the task object, where the stand-in knows it;
//! - time series, one plot per group with a named line per dimension: `proprio/joints`,
//!   `proprio/flange`, `proprio/gripper`, `action` (the actor's raw action), `command/linear`,
//!   `command/angular`, `command/gripper` (after the safety filter), `timing` (image age,
//!   inference, period, ms);
//! - `events`: holds and their causes, clamps, emergency stops, episode start, end and verdict.
//!
//! Timelines: `step` (the loop's step index) and `stamp` (the command's or the recorded
//! message's time). Logging never blocks the control thread: steps go through a bounded queue to
//! a thread of its own, which encodes and logs them (and runs the Grad-CAM backward pass, when
//! asked for); a full queue drops the step and counts it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use nalgebra::{Isometry3, Vector3};

use crate::config::CameraCalibration;
use crate::control::runtime::{
    self, Directive, Finished, Hooks, Link, RealTime, RuntimeError, Tick,
};
use crate::control::{Actor, ControlStep, OutputSettings};
use crate::robot::safety::{Clamps, Workspace};
use crate::ros::RosLink;
use crate::spaces::{Action, ImageFrame, JOINT_NAMES};
use crate::wire::{Received, StampedFrame};

/// Where a view goes (`--rerun`), with rerun's usual meanings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// Start a viewer (the `rerun` program on PATH) and stream to it.
    Spawn,
    /// Stream to a running viewer: rerun's default address, or the `rerun+http://…/proxy` URL.
    Connect(Option<String>),
    /// Write an `.rrd` file.
    Save(PathBuf),
    /// Serve over gRPC on rerun's port (9876) for viewers to connect to.
    Serve,
}

impl std::str::FromStr for Target {
    type Err = String;

    fn from_str(s: &str) -> Result<Target, String> {
        match s.split_once('=') {
            None if s == "spawn" => Ok(Target::Spawn),
            None if s == "connect" => Ok(Target::Connect(None)),
            None if s == "serve" => Ok(Target::Serve),
            Some(("connect", url)) if !url.is_empty() => Ok(Target::Connect(Some(url.to_owned()))),
            Some(("save", file)) if file.ends_with(".rrd") => Ok(Target::Save(PathBuf::from(file))),
            Some(("save", file)) => Err(format!("save={file}: the file must end in .rrd")),
            _ => Err(format!("{s:?}: expected spawn, connect, connect=rerun+http://HOST:PORT/proxy, save=FILE.rrd or serve")),
        }
    }
}

impl Target {
    /// Where episode `name` of a run goes: a save target gets one file per episode when there
    /// are `several`, FILE-<episode>.rrd; the others stream each episode as a recording of its own.
    pub fn for_episode(&self, name: &str, several: bool) -> Target {
        match self {
            Target::Save(path) if several => {
                let stem =
                    path.file_stem().map_or_else(String::new, |s| s.to_string_lossy().into_owned());
                Target::Save(path.with_file_name(format!("{stem}-{name}.rrd")))
            }
            _ => self.clone(),
        }
    }
}

/// What the encoder attends to in a frame: a heat map over its 224² crop, row-major in [0, 1]
/// (`centricity::GradCam`). It runs on the view's thread, never on the control thread: a slow
/// one makes a live view drop steps (and a [`View::waiting`] one hold its simulated loop up).
pub trait Attention: Send {
    fn heatmap(&mut self, frame: &ImageFrame) -> Result<Vec<f32>, String>;
}

/// One attention shared by the views of a run (one recording per episode, one model loaded).
pub type SharedAttention = Arc<std::sync::Mutex<dyn Attention>>;

/// What does not change over a run: drawn once.
#[derive(Debug, Clone)]
pub struct CellLayout {
    pub workspace: Workspace,
    pub camera: CameraCalibration,
}

impl CellLayout {
    pub fn new(workspace: &Workspace, camera: &CameraCalibration) -> CellLayout {
        CellLayout { workspace: workspace.clone(), camera: camera.clone() }
    }
}

/// One control step as the view shows it.
#[derive(Debug, Clone, Default)]
pub struct StepView {
    pub step: u64,
    pub stamp_ns: i64,
    /// The frame the step used; the same frame as the step before is not drawn again.
    pub frame: Option<Frame>,
    pub joints: Option<[f64; 6]>,
    pub gripper: Option<f64>,
    /// What the actor answered, before the safety filter.
    pub action: Option<Action>,
    /// The task object's position in the base frame (the stand-in knows it; the robot does not).
    pub object: Option<[f64; 3]>,
    /// The filtered command: flange linear and angular velocity, gripper (None: left alone).
    pub command: Option<(Vector3<f64>, Vector3<f64>, Option<f64>)>,
    pub clamps: Clamps,
    /// Why the arm holds still this step (a hold's kind and its account).
    pub hold: Option<(&'static str, String)>,
    pub image_age_ms: Option<f64>,
    pub inference_ms: Option<f64>,
    pub period_ms: Option<f64>,
}

/// A camera frame for the view: shared with the loop (never copied on it), or as recorded.
#[derive(Debug, Clone)]
pub enum Frame {
    Live(Arc<Received<StampedFrame>>),
    /// With the JPEG it was decoded from, where it was recorded as one: shown as it is.
    Recorded(ImageFrame, Option<Vec<u8>>),
}

/// How loud an event is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info,
    Warn,
    Error,
}

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("this mcr was built without rerun: build it with `cargo build --release --features rerun` (on by default)")]
    NotBuilt,
    #[error("opening the rerun view ({target:?}): {why}")]
    Open { target: Target, why: String },
    #[error("the rerun view failed: {0}")]
    Log(String),
}

/// Steps and events on their way to the logging thread.
enum Entry {
    Step(Box<StepView>),
    Event {
        step: u64,
        stamp_ns: i64,
        level: Level,
        text: String,
    },
    /// Log what came before, flush, and end (other clones may still hold senders).
    Close,
}

/// A live view: a bounded queue to the thread that logs. Cheap to clone; every clone feeds the
/// same view.
#[derive(Clone)]
pub struct View {
    tx: crossbeam_channel::Sender<Entry>,
    dropped: Arc<AtomicU64>,
    /// The newest step handed in: where events go on the step timeline.
    step: Arc<AtomicU64>,
    thread: Arc<std::sync::Mutex<Option<LoggingThread>>>,
    /// Wait for room instead of dropping: for loops on a simulated clock, which lose nothing by
    /// waiting.
    waits: bool,
}

type LoggingThread = std::thread::JoinHandle<Result<(), ViewError>>;

/// The calling thread (and the threads it starts) at the lowest priority, nice 19: on two cores
/// the view's JPEG and crop work otherwise preempts the control thread for milliseconds (`mcr
/// bench loop`, ResNet-18: p99 of the view's hooks 4.3 ms at nice 0, 0.25-0.45 ms at 19). A view
/// that falls behind drops steps, counted; a control step that waits does not happen. Raising
/// one's own niceness needs no privilege, so a failure is only logged.
fn yield_to_control() {
    let tid = rustix::thread::gettid();
    if let Err(e) = rustix::process::setpriority_process(Some(tid), 19) {
        tracing::debug!("the view's thread keeps its priority: setpriority failed: {e}");
    }
}

/// Steps that may wait for the logging thread: about a second at the control rate.
const QUEUE: usize = 16;

impl View {
    /// Open a view named `name` on `target`, with the static scene drawn, and with `attention`
    /// drawn over the crop of each new frame.
    pub fn open(
        target: &Target,
        name: &str,
        scene: &CellLayout,
        attention: Option<SharedAttention>,
    ) -> Result<View, ViewError> {
        let (tx, rx) = crossbeam_channel::bounded(QUEUE);
        let (opened_tx, opened) = crossbeam_channel::bounded(1);
        let (target_, name, scene) = (target.clone(), name.to_string(), scene.clone());
        let thread = std::thread::Builder::new()
            .name("mcr-view".into())
            .spawn(move || {
                // Before the recording opens, so that rerun's own threads (batching, encoding,
                // the file or the network), which it starts from here, inherit the priority.
                yield_to_control();
                let mut logger = match Logger::open(&target_, &name, &scene) {
                    Ok(logger) => {
                        let _ = opened_tx.send(Ok(()));
                        logger
                    }
                    Err(e) => {
                        let _ = opened_tx.send(Err(e));
                        return Ok(());
                    }
                };
                logger.attend(attention);
                logger.run(&rx)
            })
            .map_err(|e| ViewError::Open { target: target.clone(), why: e.to_string() })?;
        let gone = || ViewError::Open {
            target: target.clone(),
            why: "the view's thread ended before opening it".into(),
        };
        opened.recv().map_err(|_| gone())??;
        Ok(View {
            tx,
            dropped: Arc::new(AtomicU64::new(0)),
            step: Arc::new(AtomicU64::new(0)),
            thread: Arc::new(std::sync::Mutex::new(Some(thread))),
            waits: false,
        })
    }

    /// This view for a loop on a simulated clock (in-process episodes): a full queue makes the
    /// loop wait, so every step is drawn. Never for a loop that drives an arm.
    pub fn waiting(self) -> View {
        View { waits: true, ..self }
    }

    /// Hand a step to the view; never blocks unless [`View::waiting`] (a full queue drops it,
    /// counted).
    pub fn step(&self, step: StepView) {
        self.step.store(step.step, Ordering::Relaxed);
        self.offer(Entry::Step(Box::new(step)));
    }

    /// Something that happened at `stamp_ns` (wall clock), at the newest step.
    pub fn event(&self, stamp_ns: i64, level: Level, text: impl Into<String>) {
        self.offer(Entry::Event {
            step: self.step.load(Ordering::Relaxed),
            stamp_ns,
            level,
            text: text.into(),
        });
    }

    fn offer(&self, entry: Entry) {
        let sent =
            if self.waits { self.tx.send(entry).is_ok() } else { self.tx.try_send(entry).is_ok() };
        if !sent {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Steps and events the queue had no room for.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Wait for everything queued to be logged and flushed (the first caller does; later ones
    /// return at once).
    pub fn close(self) -> Result<(), ViewError> {
        let View { tx, thread, .. } = self;
        // Blocking, unlike steps: this one must get through.
        let _ = tx.send(Entry::Close);
        let handle = thread.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take();
        match handle {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(ViewError::Log("the view's thread panicked".into()))),
            None => Ok(()),
        }
    }
}

/// A command's hooks with every step drawn in a view: what the loop did (the frame, the arm, the
/// action and the command, the timings), holds when they start, and the operator's stops.
pub struct Viewed<'a, H> {
    inner: &'a mut H,
    view: &'a View,
    steps: u64,
    last_tick: Option<std::time::Instant>,
    holding: Option<&'static str>,
    object: Option<[f64; 3]>,
}

impl<'a, H> Viewed<'a, H> {
    pub fn new(inner: &'a mut H, view: &'a View) -> Viewed<'a, H> {
        Viewed { inner, view, steps: 0, last_tick: None, holding: None, object: None }
    }
}

/// [`runtime::run`] with its steps drawn in `view`, when there is one.
pub fn run_viewed<'l, A: Actor, H: Hooks<A, RealTime<'l>>>(
    control: &mut ControlStep<A>,
    link: &'l RosLink,
    out: &OutputSettings,
    hooks: &mut H,
    max_steps: Option<u64>,
    view: Option<&View>,
) -> Result<Finished, RuntimeError<H::Error>> {
    match view {
        Some(view) => runtime::run(control, link, out, &mut Viewed::new(hooks, view), max_steps),
        None => runtime::run(control, link, out, hooks, max_steps),
    }
}

impl<A: Actor, L: Link, H: Hooks<A, L>> Hooks<A, L> for Viewed<'_, H> {
    type Error = H::Error;

    fn before_step(
        &mut self,
        now: std::time::Instant,
        actor: &mut A,
        link: &mut L,
    ) -> Result<Directive, H::Error> {
        let directive = self.inner.before_step(now, actor, link)?;
        let said = match directive {
            Directive::EmergencyStop => Some((Level::Error, "EMERGENCY STOP by the operator")),
            Directive::Resume => Some((Level::Info, "emergency stop released by the operator")),
            Directive::Quit => Some((Level::Info, "the operator quit")),
            Directive::Continue => None,
        };
        if let Some((level, text)) = said {
            self.view.event(link.now().wall_ns, level, text);
        }
        self.object = link.object_position();
        Ok(directive)
    }

    fn after_step(&mut self, tick: &Tick<'_>) -> Result<(), H::Error> {
        self.inner.after_step(tick)?;
        let o = tick.output;
        // A hold is news when it starts or changes; the same one every step is not.
        let key = o.hold.as_ref().map(crate::control::Hold::key);
        let hold = match (&o.hold, key != self.holding) {
            (Some(h), true) => Some((h.key(), h.to_string())),
            _ => None,
        };
        self.holding = key;
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        let moving = o.hold.is_none();
        self.view.step(StepView {
            step: self.steps,
            stamp_ns: tick.stamp_ns,
            frame: tick.image.map(|i| Frame::Live(Arc::clone(i))),
            joints: o.joints,
            // The step's output carries the joints, not the knuckle: the live view draws the
            // commanded gripper, the recorded one the measured.
            gripper: None,
            object: self.object,
            action: o.action,
            command: moving.then_some((
                o.command.linear_m_s,
                o.command.angular_rad_s,
                o.command.gripper,
            )),
            clamps: o.command.clamps,
            hold,
            image_age_ms: o.image_age.map(ms),
            inference_ms: o.inference.map(ms),
            period_ms: self.last_tick.map(|t| ms(tick.now.saturating_duration_since(t))),
        });
        self.last_tick = Some(tick.now);
        self.steps += 1;
        Ok(())
    }
}

/// The time series, one plot each, and the names of their lines in the order logged.
const SERIES: [(&str, &[&str]); 8] = [
    ("proprio/joints", &JOINT_NAMES),
    ("proprio/flange", &["x", "y", "z"]),
    ("proprio/gripper", &["gripper"]),
    ("action", &["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]),
    ("command/linear", &["x", "y", "z"]),
    ("command/angular", &["x", "y", "z"]),
    ("command/gripper", &["gripper"]),
    ("timing", &["image_age_ms", "inference_ms", "period_ms"]),
];

/// Where the rerun side lives; without the feature there is nothing to log to.
#[cfg(feature = "rerun")]
mod sink {
    use super::*;
    use rerun::RecordingStream;

    /// The recording and what it has drawn already.
    pub struct Logger {
        rec: RecordingStream,
        scene: CellLayout,
        last_frame_seq: Option<u64>,
        crop: crate::policy::preprocess::Preprocessor,
        attention: Option<SharedAttention>,
    }

    fn failed(e: impl std::fmt::Display) -> ViewError {
        ViewError::Log(e.to_string())
    }

    impl Logger {
        pub fn open(target: &Target, name: &str, scene: &CellLayout) -> Result<Logger, ViewError> {
            let builder = rerun::RecordingStreamBuilder::new("mcr").recording_name(name);
            let opened = match target {
                Target::Spawn => builder.spawn().map_err(|e| e.to_string()),
                Target::Connect(None) => builder.connect_grpc().map_err(|e| e.to_string()),
                Target::Connect(Some(url)) => {
                    builder.connect_grpc_opts(url.clone()).map_err(|e| e.to_string())
                }
                Target::Save(path) => builder.save(path).map_err(|e| e.to_string()),
                Target::Serve => builder.serve_grpc().map_err(|e| e.to_string()),
            };
            let rec = opened.map_err(|why| ViewError::Open { target: target.clone(), why })?;
            let logger = Logger {
                rec,
                scene: scene.clone(),
                last_frame_seq: None,
                crop: Default::default(),
                attention: None,
            };
            logger.draw_scene()?;
            Ok(logger)
        }

        pub fn attend(&mut self, attention: Option<SharedAttention>) {
            self.attention = attention;
        }

        pub fn run(mut self, rx: &crossbeam_channel::Receiver<Entry>) -> Result<(), ViewError> {
            for entry in rx {
                match entry {
                    Entry::Step(s) => self.step(&s)?,
                    Entry::Event { step, stamp_ns, level, text } => {
                        self.event(step, stamp_ns, level, &text)?
                    }
                    Entry::Close => break,
                }
            }
            self.finish()
        }

        /// Everything logged reaches the file or the viewer.
        pub fn finish(self) -> Result<(), ViewError> {
            self.rec.flush_blocking().map_err(failed)
        }

        fn draw_scene(&self) -> Result<(), ViewError> {
            let rec = &self.rec;
            rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP()).map_err(failed)?;
            rec.log_static(
                "encoder/crop/mask",
                &rerun::AnnotationContext::new([(
                    1,
                    "gripper and task objects",
                    rerun::Rgba32::from_rgb(40, 255, 40),
                )]),
            )
            .map_err(failed)?;
            for (path, names) in SERIES {
                rec.log_static(path, &rerun::SeriesLines::new().with_names(names.iter().copied()))
                    .map_err(failed)?;
            }
            let w = &self.scene.workspace;
            let centre = [
                (w.min_m[0] + w.max_m[0]) / 2.0,
                (w.min_m[1] + w.max_m[1]) / 2.0,
                (w.min_m[2] + w.max_m[2]) / 2.0,
            ]
            .map(|v| v as f32);
            let half = [
                (w.max_m[0] - w.min_m[0]) / 2.0,
                (w.max_m[1] - w.min_m[1]) / 2.0,
                (w.max_m[2] - w.min_m[2]) / 2.0,
            ]
            .map(|v| v as f32);
            rec.log_static(
                "world/workspace",
                &rerun::Boxes3D::from_centers_and_half_sizes([centre], [half])
                    .with_labels(["workspace (flange and fingertips)"]),
            )
            .map_err(failed)?;
            let c = &self.scene.camera;
            let [x, y, z, qw] = [
                c.base_from_camera_rotation_xyzw[0],
                c.base_from_camera_rotation_xyzw[1],
                c.base_from_camera_rotation_xyzw[2],
                c.base_from_camera_rotation_xyzw[3],
            ];
            rec.log_static(
                "world/camera",
                &rerun::Transform3D::from_translation_rotation(
                    c.base_from_camera_translation_m.map(|v| v as f32),
                    rerun::Quaternion::from_xyzw([x, y, z, qw].map(|v| v as f32)),
                ),
            )
            .map_err(failed)?;
            rec.log_static(
                "world/camera/image",
                &rerun::Pinhole::from_focal_length_and_resolution(
                    [c.fx as f32, c.fy as f32],
                    [c.width as f32, c.height as f32],
                )
                .with_principal_point([c.cx as f32, c.cy as f32])
                .with_camera_xyz(rerun::components::ViewCoordinates::RDF)
                .with_image_plane_distance(0.2),
            )
            .map_err(failed)
        }

        fn at(&self, step: u64, stamp_ns: i64) {
            self.rec.set_time_sequence("step", step as i64);
            self.rec.set_timestamp_nanos_since_epoch("stamp", stamp_ns);
        }

        /// One value per named dimension of a [`SERIES`] group: one plot, a line per name.
        fn series(&self, path: &str, values: &[f64]) -> Result<(), ViewError> {
            self.rec.log(path, &rerun::Scalars::new(values.iter().copied())).map_err(failed)
        }

        pub fn event(
            &self,
            step: u64,
            stamp_ns: i64,
            level: Level,
            text: &str,
        ) -> Result<(), ViewError> {
            self.at(step, stamp_ns);
            let level = match level {
                Level::Info => rerun::TextLogLevel::INFO,
                Level::Warn => rerun::TextLogLevel::WARN,
                Level::Error => rerun::TextLogLevel::ERROR,
            };
            self.rec.log("events", &rerun::TextLog::new(text).with_level(level)).map_err(failed)
        }

        pub fn step(&mut self, s: &StepView) -> Result<(), ViewError> {
            self.at(s.step, s.stamp_ns);
            match &s.frame {
                Some(Frame::Live(r)) if self.last_frame_seq != Some(r.seq) => {
                    self.last_frame_seq = Some(r.seq);
                    // Features from an encoder host have no picture to show.
                    if let crate::spaces::Sight::Frame(frame) = &r.msg.sight {
                        self.frame(frame, None)?;
                    }
                }
                Some(Frame::Recorded(frame, jpeg)) => self.frame(frame, jpeg.as_deref())?,
                _ => {}
            }
            if let Some(q) = &s.joints {
                self.arm(q, s.command.as_ref().map(|c| c.0))?;
                self.series("proprio/joints", q)?;
                self.series(
                    "proprio/flange",
                    crate::robot::kinematics::forward(q).translation.vector.as_slice(),
                )?;
            }
            if let Some(g) = s.gripper {
                self.series("proprio/gripper", &[g])?;
            }
            if let Some(p) = s.object {
                self.rec
                    .log(
                        "world/object",
                        &rerun::Points3D::new([p.map(|v| v as f32)])
                            .with_radii([0.02f32])
                            .with_labels(["task object"]),
                    )
                    .map_err(failed)?;
            }
            if let Some(a) = &s.action {
                let (p, r) = (a.delta_position_m, a.delta_rotation_rad);
                self.series("action", &[p.x, p.y, p.z, r.x, r.y, r.z, a.gripper])?;
            }
            if let Some((linear, angular, gripper)) = &s.command {
                self.series("command/linear", linear.as_slice())?;
                self.series("command/angular", angular.as_slice())?;
                if let Some(g) = gripper {
                    self.series("command/gripper", &[*g])?;
                }
            }
            let clamps = [
                (s.clamps.speed, "speed"),
                (s.clamps.workspace, "workspace"),
                (s.clamps.joint_speed, "joint speed"),
                (s.clamps.joint_limit, "joint limit"),
                (s.clamps.singularity, "singularity"),
            ];
            let clamped: Vec<&str> =
                clamps.iter().filter(|(on, _)| *on).map(|(_, name)| *name).collect();
            if !clamped.is_empty() {
                self.event(
                    s.step,
                    s.stamp_ns,
                    Level::Info,
                    &format!("the safety filter clamped: {}", clamped.join(", ")),
                )?;
            }
            if let Some((kind, why)) = &s.hold {
                self.event(s.step, s.stamp_ns, Level::Warn, &format!("hold ({kind}): {why}"))?;
            }
            if let (Some(age), Some(inference)) = (s.image_age_ms, s.inference_ms) {
                self.series("timing", &[age, inference, s.period_ms.unwrap_or(f64::NAN)])?;
            }
            Ok(())
        }

        /// The frame as JPEG in the camera's pinhole, and the crop the encoder sees.
        fn frame(
            &mut self,
            frame: &ImageFrame,
            recorded_jpeg: Option<&[u8]>,
        ) -> Result<(), ViewError> {
            let rgb = crate::policy::preprocess::to_packed_rgb(frame).map_err(failed)?;
            let jpeg = match recorded_jpeg {
                Some(bytes) => bytes.to_vec(),
                None => {
                    let mut jpeg = Vec::new();
                    jpeg_encoder::Encoder::new(&mut jpeg, 85)
                        .encode(
                            &rgb,
                            frame.width as u16,
                            frame.height as u16,
                            jpeg_encoder::ColorType::Rgb,
                        )
                        .map_err(failed)?;
                    jpeg
                }
            };
            self.rec
                .log(
                    "world/camera/image",
                    &rerun::EncodedImage::from_file_contents(jpeg)
                        .with_media_type(rerun::MediaType::JPEG),
                )
                .map_err(failed)?;
            let crop = self.crop.crop_rgb(frame.width, frame.height, &rgb).map_err(failed)?;
            self.rec
                .log("encoder/crop", &rerun::Image::from_rgb24(crop.rgb, [crop.width, crop.height]))
                .map_err(failed)?;
            let Some(attention) = &self.attention else { return Ok(()) };
            let heat =
                attention.lock().unwrap_or_else(std::sync::PoisonError::into_inner).heatmap(frame);
            match heat {
                Ok(heat) => self.heatmap(&heat),
                // The picture lacks its overlay; the loop and the rest of the view go on.
                Err(why) => self
                    .rec
                    .log(
                        "events",
                        &rerun::TextLog::new(format!("no Grad-CAM for this frame: {why}"))
                            .with_level(rerun::TextLogLevel::WARN),
                    )
                    .map_err(failed),
            }
        }

        /// A heat map over the crop, red with its heat as opacity.
        pub fn heatmap(&self, heat: &[f32]) -> Result<(), ViewError> {
            let side = crate::policy::preprocess::CROP;
            if heat.len() != (side * side) as usize {
                return Err(ViewError::Log(format!(
                    "a heat map must be {side}² values, not {}",
                    heat.len()
                )));
            }
            let rgba: Vec<u8> = heat
                .iter()
                .flat_map(|h| [255, 0, 0, (h.clamp(0.0, 1.0) * 0.6 * 255.0) as u8])
                .collect();
            self.rec
                .log(
                    "encoder/crop/gradcam",
                    &rerun::Image::from_rgba32(rgba, [side, side]).with_draw_order(1.0),
                )
                .map_err(failed)
        }

        /// A mask over the crop, as class 1 of the annotation context.
        pub fn mask(&self, mask: &[bool]) -> Result<(), ViewError> {
            let side = crate::policy::preprocess::CROP;
            let classes: Vec<u8> = mask.iter().map(|&m| u8::from(m)).collect();
            let format = rerun::datatypes::ImageFormat::segmentation(
                [side, side],
                rerun::datatypes::ChannelDatatype::U8,
            );
            let image = rerun::SegmentationImage::new(classes, format)
                .with_opacity(0.35)
                .with_draw_order(2.0);
            self.rec.log("encoder/crop/mask", &image).map_err(failed)
        }

        pub fn series_at(
            &self,
            path: &str,
            step: u64,
            stamp_ns: i64,
            values: &[f64],
        ) -> Result<(), ViewError> {
            self.at(step, stamp_ns);
            self.series(path, values)
        }

        /// The arm's frames base → joints → flange → fingertips, and the commanded velocity.
        fn arm(&self, q: &[f64; 6], linear: Option<Vector3<f64>>) -> Result<(), ViewError> {
            let frames = crate::robot::kinematics::joint_frames(q);
            let flange: Isometry3<f64> = frames[6];
            let tips = flange * nalgebra::Point3::new(0.0, 0.0, self.scene.workspace.tool_length_m);
            let mut points: Vec<[f32; 3]> =
                frames.iter().map(|f| f.translation.vector.map(|v| v as f32).into()).collect();
            points.push(tips.coords.map(|v| v as f32).into());
            self.rec
                .log("world/arm", &rerun::LineStrips3D::new([points.clone()]).with_radii([0.01f32]))
                .map_err(failed)?;
            self.rec
                .log("world/arm/frames", &rerun::Points3D::new(points).with_radii([0.015f32]))
                .map_err(failed)?;
            let origin: [f32; 3] = flange.translation.vector.map(|v| v as f32).into();
            let v: [f32; 3] = linear.unwrap_or_else(Vector3::zeros).map(|v| v as f32).into();
            self.rec
                .log("world/command", &rerun::Arrows3D::from_vectors([v]).with_origins([origin]))
                .map_err(failed)
        }
    }
}

#[cfg(not(feature = "rerun"))]
mod sink {
    use super::*;

    /// Never made: opening fails, so there is nothing to log to.
    pub enum Logger {}

    impl Logger {
        pub fn open(_: &Target, _: &str, _: &CellLayout) -> Result<Logger, ViewError> {
            Err(ViewError::NotBuilt)
        }

        pub fn run(self, _: &crossbeam_channel::Receiver<Entry>) -> Result<(), ViewError> {
            match self {}
        }

        pub fn step(&mut self, _: &StepView) -> Result<(), ViewError> {
            match *self {}
        }

        pub fn event(&self, _: u64, _: i64, _: Level, _: &str) -> Result<(), ViewError> {
            match *self {}
        }

        pub fn attend(&mut self, _: Option<SharedAttention>) {
            match *self {}
        }

        pub fn heatmap(&self, _: &[f32]) -> Result<(), ViewError> {
            match *self {}
        }

        pub fn mask(&self, _: &[bool]) -> Result<(), ViewError> {
            match *self {}
        }

        pub fn series_at(&self, _: &str, _: u64, _: i64, _: &[f64]) -> Result<(), ViewError> {
            match *self {}
        }

        pub fn finish(self) -> Result<(), ViewError> {
            match self {}
        }
    }
}

use sink::Logger;

/// Draw recorded episodes into one recording each, on `target` (`mcr view`): the frames (JPEGs
/// as recorded, not encoded again), the proprioception and the recorded actions, with the start
/// (task, operator, seed) and the verdict as events. Returns the steps drawn per episode.
pub fn recorded(
    episodes: &[crate::record::Episode],
    target: &Target,
    scene: &CellLayout,
) -> Result<Vec<usize>, ViewError> {
    let mut drawn = Vec::new();
    for (i, e) in episodes.iter().enumerate() {
        let name = e
            .path
            .file_stem()
            .map_or_else(|| format!("episode {i}"), |s| s.to_string_lossy().into_owned());
        let target = target.for_episode(&name, episodes.len() > 1);
        let steps = e.steps().map_err(|err| ViewError::Log(err.to_string()))?;
        let jpegs = e.jpeg_frames().map_err(|err| ViewError::Log(err.to_string()))?;
        let mut logger = Logger::open(&target, &name, scene)?;
        let meta = &e.meta;
        let seed = meta.seed.map_or_else(|| "none".to_owned(), |s| s.to_string());
        let (first_ns, last_ns) = (
            steps.first().map_or(0, |s| s.log_ns as i64),
            steps.last().map_or(0, |s| s.log_ns as i64),
        );
        logger.event(
            0,
            first_ns,
            Level::Info,
            &format!("episode start: {}, {:?} operator, seed {seed}", meta.task, meta.operator),
        )?;
        for (n, s) in steps.iter().enumerate() {
            logger.step(&StepView {
                step: n as u64,
                stamp_ns: s.log_ns as i64,
                frame: Some(Frame::Recorded(s.image.clone(), jpegs.get(&s.image_log_ns).cloned())),
                joints: Some(s.proprio.joint_positions_rad),
                gripper: Some(s.proprio.gripper),
                action: Some(s.action),
                ..StepView::default()
            })?;
        }
        let verdict = match meta.success {
            Some(true) => "succeeded",
            Some(false) => "failed",
            None => "no verdict",
        };
        logger.event(
            steps.len().saturating_sub(1) as u64,
            last_ns,
            Level::Info,
            &format!("episode end: {verdict}"),
        )?;
        logger.finish()?;
        drawn.push(steps.len());
    }
    Ok(drawn)
}

/// One frame scored for manipulation centricity: its crop, where the encoder attends, the mask
/// of the gripper and the task's objects, and their Jaccard index.
pub struct ScoredFrame<'a> {
    pub episode: &'a str,
    pub frame: &'a ImageFrame,
    pub heatmap: &'a [f32],
    pub mask: &'a [bool],
    pub jaccard: f64,
}

/// A centricity run as one recording (`mcr centricity --rerun`): on the `step` timeline, one
/// scored frame after another with the heat map and the mask over its crop, the Jaccard index as
/// a series, and which episode and frame each is as an event.
pub struct CentricityView {
    logger: Logger,
    next: u64,
}

impl CentricityView {
    pub fn open(
        target: &Target,
        name: &str,
        scene: &CellLayout,
    ) -> Result<CentricityView, ViewError> {
        let logger = Logger::open(target, name, scene)?;
        Ok(CentricityView { logger, next: 0 })
    }

    pub fn frame(&mut self, scored: &ScoredFrame<'_>) -> Result<(), ViewError> {
        let step = self.next;
        self.next += 1;
        let stamp_ns = crate::wire::wall_ns();
        self.logger.step(&StepView {
            step,
            stamp_ns,
            frame: Some(Frame::Recorded(scored.frame.clone(), None)),
            ..StepView::default()
        })?;
        self.logger.heatmap(scored.heatmap)?;
        self.logger.mask(scored.mask)?;
        self.logger.series_at("centricity/jaccard", step, stamp_ns, &[scored.jaccard])?;
        self.logger.event(
            step,
            stamp_ns,
            Level::Info,
            &format!("{}: Jaccard {:.3}", scored.episode, scored.jaccard),
        )
    }

    pub fn finish(self) -> Result<(), ViewError> {
        self.logger.finish()
    }
}

#[cfg(test)]
#[cfg(feature = "rerun")]
mod tests {
    use super::*;

    /// The niceness of each of this process's threads named `name`.
    fn nice_of(name: &str) -> Vec<i64> {
        let mut nice = Vec::new();
        for task in std::fs::read_dir("/proc/self/task").expect("/proc/self/task") {
            let dir = task.expect("task").path();
            let (Ok(comm), Ok(stat)) = (
                std::fs::read_to_string(dir.join("comm")),
                std::fs::read_to_string(dir.join("stat")),
            ) else {
                continue;
            };
            if comm.trim_end() == name {
                // After the parenthesised name: state is field 3, nice field 19.
                let fields: Vec<&str> =
                    stat[stat.rfind(')').expect("comm in stat") + 2..].split(' ').collect();
                nice.push(fields[16].parse().expect("nice"));
            }
        }
        nice
    }

    #[test]
    fn the_view_logs_at_the_lowest_priority_and_leaves_its_caller_alone() {
        let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        let workspace: Workspace =
            crate::config::read_toml(&repo.join("calib/workspace.toml")).expect("workspace");
        let camera: CameraCalibration =
            crate::config::read_toml(&repo.join("calib/d435i.toml")).expect("camera");
        let file = std::env::temp_dir().join(format!("mcr-view-nice-{}.rrd", std::process::id()));
        let caller = rustix::process::getpriority_process(Some(rustix::thread::gettid()))
            .expect("getpriority");
        let view = View::open(
            &Target::Save(file.clone()),
            "nice",
            &CellLayout::new(&workspace, &camera),
            None,
        )
        .expect("open");
        let nice = nice_of("mcr-view");
        view.close().expect("close");
        let _ = std::fs::remove_file(&file);
        assert!(
            !nice.is_empty() && nice.iter().all(|&n| n == 19),
            "the view's threads run at nice {nice:?}, not 19"
        );
        assert_eq!(
            rustix::process::getpriority_process(Some(rustix::thread::gettid()))
                .expect("getpriority"),
            caller,
            "opening a view changed its caller's priority"
        );
    }
}
