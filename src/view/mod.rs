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

use nalgebra::Vector3;

use crate::config::CameraCalibration;
use crate::robot::safety::{Clamps, Workspace};
use crate::spaces::{Action, ImageFrame};
use crate::wire::{Received, StampedFrame};

mod hooks;
mod recorded;
/// Where the rerun side lives; without the feature there is nothing to log to.
#[cfg(feature = "rerun")]
mod sink;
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

pub use hooks::{run_viewed, Viewed};
pub use recorded::{recorded, CentricityView, ScoredFrame};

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
    /// How the encoder turns a frame into its input (recipe, side): the crop drawn beside each
    /// frame is what the encoder saw.
    encoder_input: (crate::weights::Recipe, u32),
}

impl CellLayout {
    /// With the ResNets' crop (MCR's), for views with no encoder of their own in them.
    pub fn new(workspace: &Workspace, camera: &CameraCalibration) -> CellLayout {
        let resnets = crate::policy::Preprocessor::default();
        CellLayout {
            workspace: workspace.clone(),
            camera: camera.clone(),
            encoder_input: (resnets.recipe(), resnets.side()),
        }
    }

    /// The crop drawn as `pre` makes it: the running encoder's (a ViT's, the
    /// learning-from-scratch net's 84²).
    pub fn seen_through(mut self, pre: &crate::policy::Preprocessor) -> CellLayout {
        self.encoder_input = (pre.recipe(), pre.side());
        self
    }

    /// A preprocessor that crops as the encoder does.
    fn encoder_crop(&self) -> crate::policy::Preprocessor {
        crate::policy::Preprocessor::new(self.encoder_input.0, self.encoder_input.1)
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
// Without rerun no logger ever opens, so nothing reads what the entries carry.
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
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

#[cfg(test)]
mod layout_tests {
    use super::*;

    #[test]
    fn the_crop_drawn_is_the_one_the_running_encoder_takes() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("calib");
        let camera: CameraCalibration =
            crate::config::read_toml(&dir.join("d435i.toml")).expect("camera");
        let workspace: Workspace =
            crate::config::read_toml(&dir.join("workspace.toml")).expect("workspace");
        let scene = CellLayout::new(&workspace, &camera);
        assert_eq!(scene.encoder_crop().version(), "short256-crop224-imagenet/1");
        let lfs = crate::policy::Encoder::generated(
            crate::weights::Backbone::Conv4,
            0,
            crate::policy::Compute::cpu(),
        );
        let seen = scene.seen_through(&lfs.preprocessor()).encoder_crop();
        assert_eq!((seen.side(), seen.version()), (84, lfs.preprocessor().version()));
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
