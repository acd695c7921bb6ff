//! The command line: every subcommand, its flags and their help text. Parsing only; the work
//! happens in `cmd/`.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "mcr",
    version,
    about = "Run MCR manipulation policies (frozen ResNet encoder + BatchNorm-MLP head) on a UR5e",
    long_about = "mcr puts the policies of \"Robots Pre-train Robots\" (MCR) on a real UR5e with a\n\
RealSense camera: record keyboard demos into MCAP, train the BatchNorm-MLP\n\
head on a frozen MCR encoder, and run it as a ROS 2 node through a safety\n\
filter, on the robot or on its MuJoCo stand-in. Also: pre-train and quantise\n\
encoders, export LeRobot datasets, and split the encoder onto a GPU host.\n\n\
Logs go to stderr; set RUST_LOG (e.g. RUST_LOG=mcr=debug) for more detail."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Convert released encoder weights into a checked encoder file.
    ///
    /// Convert encoder weights as released (mcr_resnet50.pth, an R3M checkpoint, VC-1's, MVP's
    /// or HRP's ViT checkpoints, or safetensors) into the checked safetensors file mcr loads,
    /// which records the backbone and the family, and so how frames are preprocessed for it.
    ///
    /// The checkpoint is parsed, never unpickled: no code inside it runs. Every expected tensor
    /// and shape is checked, and the input's sha256 is recorded in the output.
    Convert(ConvertArgs),
    /// Encoder features of image files, to compare with PyTorch.
    ///
    /// Write the encoder features of PNG/JPEG images to a .npy file (N × feature_dim), with
    /// exactly the preprocessing the policy uses: for comparing against PyTorch.
    Encode(EncodeArgs),
    /// Run a policy on the robot: a ROS 2 node behind the safety filter.
    ///
    /// Run a policy on the robot: the ROS 2 node that reads the RealSense and the UR driver,
    /// runs encoder + head at the control rate, and publishes commands through the safety
    /// filter. Stops the arm (zero command) when a stream goes stale, and on SIGINT/SIGTERM.
    Run(RunArgs),
    /// The encoder host of a split deployment (a GPU beside the robot PC).
    ///
    /// The encoder host of a split deployment (a GPU workstation beside a small robot PC): it
    /// subscribes the camera, runs the bundle's frozen encoder (CUDA when present, else the CPU
    /// with the config's precision), and publishes the features for `mcr run` on the robot PC,
    /// stamped with each source image's stamp and carrying the encoder's sha256 and the
    /// preprocessing's version.
    ///
    /// The launch config's [encoder] remote names the topic, on both hosts. The head and every
    /// safety decision stay on the robot PC: features that stop, age past camera.max_age_ms by
    /// their source stamp, or come from another encoder hold the arm there. Stops on
    /// SIGINT/SIGTERM.
    Serve(ServeArgs),
    /// The MuJoCo stand-in of the cell, a ROS 2 node on the cell's topics.
    ///
    /// The MuJoCo stand-in of the cell as a ROS 2 node: it publishes rendered RealSense images,
    /// CameraInfo and UR joint states on the real cell's topics and moves under the same
    /// commands (Servo twists, joint velocities, gripper), so `mcr run` and `mcr teleop` drive
    /// it as they drive the robot.
    ///
    /// Real time by default; `mode = "lock_step"` in the config's [clock] advances simulated time
    /// one control period per command, for deterministic runs on a loaded machine. Stops on
    /// SIGINT/SIGTERM or after --duration-s of simulated time.
    Sim(SimArgs),
    /// Keyboard demonstrations on the cell or the stand-in, into MCAP.
    ///
    /// Record keyboard demonstrations on the real cell or the stand-in (same topics): drive the
    /// arm in end-effector space from the terminal (works over SSH and in tmux; no window system),
    /// through the same safety filter and command interface as `mcr run`, one MCAP episode per
    /// demo. The screen shows the key map and live status; `e` is an emergency stop.
    Teleop(TeleopArgs),
    /// Scripted-expert demonstrations in the stand-in, into MCAP.
    ///
    /// Collect demonstrations in the stand-in, in-process, with the task's scripted expert as
    /// the operator: one MCAP episode per file, recorded as the real cell's are (camera,
    /// CameraInfo, joint states at 500 Hz, flange pose, gripper, the commanded actions).
    ///
    /// Seeds start at --first-seed (1000 by default) so that `mcr eval`'s trials, from seed 0,
    /// never repeat a demo's start.
    Collect(CollectArgs),
    /// Summarise recorded episodes, or recover a truncated one.
    ///
    /// Summarise recorded episodes (a file, or every .mcap in a folder): duration, steps, message
    /// counts and rates per topic, the longest gap, success. With --recover, rebuild a readable
    /// file from a truncated one (after a crash or kill -9).
    Inspect(InspectArgs),
    /// Recorded episodes as a LeRobot dataset.
    ///
    /// Write recorded episodes as a dataset other trainers read: a LeRobot dataset (format
    /// v3.0, what the `lerobot` package 0.4 loads), for ACT, diffusion policy and the tools that
    /// read LeRobot datasets.
    ///
    /// One row per control step, paired as `mcr train` pairs them (each action with the newest
    /// frame and joint state before it), timestamps on the control-rate grid, the recorded JPEGs
    /// unchanged as an image feature, 16-d observation.state and 7-d action with per-dimension
    /// names, next.done, next.success when every episode has a verdict, and exact stats.
    Export(ExportArgs),
    /// Re-run an episode's recorded actions in the stand-in.
    ///
    /// Re-run an episode's recorded actions open-loop in the stand-in, from its recorded start
    /// conditions, and report whether the outcome matches: success, final object position,
    /// flange path error. Checks that a demo is faithful before training on it.
    Replay(ReplayArgs),
    /// Train the behaviour-cloning head on demos → a policy bundle.
    ///
    /// Train the behaviour-cloning head on demos: encoder features computed once (batched, cached
    /// under <demos>/.mcr-cache by episode and encoder hash), BatchNorm-MLP head by Gaussian NLL
    /// (Adam, lr 1e-4, batch 256), best checkpoint on held-out episodes. Writes the policy bundle,
    /// train_report.json and loss.png to --out. With --from-scratch the encoder (DrQ-v2's small
    /// conv net) is trained with the head instead of frozen, on the CPU.
    Train(TrainArgs),
    /// The int8 encoder of a policy bundle, for small CPUs.
    ///
    /// Make the int8 encoder of a policy bundle, for small CPUs: for a ResNet, post-training
    /// static quantisation (BatchNorm folded, per-channel int8 weights) with activation ranges
    /// calibrated on frames of your own recordings, preprocessed exactly as at run time; for a
    /// ViT, PyTorch's dynamic quantisation of its Linear layers (ranges taken per frame).
    ///
    /// Even-numbered episodes (in name order) calibrate; odd-numbered ones judge: the int8
    /// features must agree with fp32's to mean cosine ≥ 0.995 and the head's actions to R² ≥
    /// 0.98 on their frames, or the encoder is refused with the figures. A passing one is
    /// written into the bundle (encoder.int8.pt, pinned by sha256 in policy.toml with the
    /// calibration set's hash) and runs with --precision int8 (or auto with allow_int8).
    /// Needs PyTorch's quantisation tooling (the setup script's .venv); running does not.
    Quantize(QuantizeArgs),
    /// Robot data for pre-training, recorded in the stand-in.
    ///
    /// Record robot data for pre-training in the stand-in (the part DROID plays in the paper):
    /// all three scenes over their full start ranges, each episode with its own object colours,
    /// distractors, lighting and a nudged camera, driven by the clean expert, by the expert with
    /// injected noise and pushes it recovers from, or by free play. Same MCAP episodes as demos,
    /// frames at the control rate, and a dataset.json listing each episode's seed and operator.
    ///
    /// Seeds start at --first-seed (20000); seeds below 10000 belong to evaluation and demos.
    Dataset(DatasetArgs),
    /// Pre-train an encoder with MCR's objectives.
    ///
    /// Pre-train an encoder with MCR's objectives on robot episodes (mcr dataset's, or your own
    /// recordings): time contrast, dynamics alignment and action prediction, as the authors'
    /// released trainer computes them. Writes an encoder file that mcr train, mcr run and
    /// mcr encode load like converted MCR weights, with a checkpoint, curves.json and
    /// curves.png in <out>.pretrain/ every --checkpoint-every steps (--resume continues).
    Pretrain(PretrainArgs),
    /// Roll a policy out in the stand-in or on the cell: a success table.
    ///
    /// Roll a policy out in the stand-in from start conditions the demos did not use (seeds from
    /// --seed, 0 by default; demos start at 1000) and print the paper's table: task, successes /
    /// trials. Per-trial results go to <out>/trials.jsonl.
    Eval(EvalArgs),
    /// Manipulation centricity of an encoder (Grad-CAM vs masks).
    ///
    /// Manipulation centricity of an encoder, the paper's diagnostic: Grad-CAM of its last block
    /// (for the feature norm) over the crop it sees, its hottest 20% of pixels against the mask
    /// of the gripper and the objects the task moves, by the Jaccard index. Needs episodes with
    /// masks (`mcr collect --segmentation`). Prints the mean and spread; writes overlay PNGs
    /// (heat in red, mask outline in green) with --out.
    Centricity(CentricityArgs),
    /// Show recorded episodes in rerun.
    ///
    /// Show recorded episodes in rerun (a file, or every .mcap in a folder), one recording per
    /// episode in the live view's layout: the camera frames in the camera's pinhole and the crop
    /// the encoder sees, the arm from its joint states, the recorded actions per dimension, and
    /// the start and verdict as events. The camera and workspace come from --config.
    View(ViewArgs),
    /// Measure speed.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Args)]
pub struct CentricityArgs {
    /// Encoder file (mcr convert, mcr pretrain); without it (or --policy), a random encoder of
    /// --backbone.
    #[arg(long, conflicts_with = "policy")]
    pub encoder: Option<PathBuf>,
    /// A policy bundle: Grad-CAM of its action (the norm of its head's normalised output on its
    /// encoder's features, hash-checked, and the proprioception at each frame). For the
    /// bundle's encoder on the feature norm, pass that file as --encoder.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// The random encoder's backbone (without --encoder).
    #[arg(long, default_value = "resnet18")]
    pub backbone: mcr::weights::Backbone,
    /// The random encoder's seed (without --encoder).
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Episodes recorded with --segmentation: a file or a folder of them.
    #[arg(long)]
    pub demos: PathBuf,
    /// Frames scored per episode, evenly spaced over it.
    #[arg(long, default_value_t = 5)]
    pub frames_per_episode: usize,
    /// Folder for overlay PNGs (one per scored frame) and centricity.json.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Show the scored frames in rerun, one after another on the step timeline: the crop with
    /// the Grad-CAM (red) and the mask (green) over it, and the Jaccard index as a series.
    #[arg(long, value_name = "spawn|connect[=URL]|save=FILE.rrd|serve")]
    pub rerun: Option<mcr::view::Target>,
    /// Launch config whose calibration files draw the camera and the workspace in that view.
    #[arg(long, default_value = "launch_configs/sim.toml")]
    pub config: PathBuf,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Launch config (topics, rate, device, output interface, calibration files).
    #[arg(long, default_value = "launch_configs/robot.toml")]
    pub config: PathBuf,
    /// Policy bundle folder (policy.toml + head.safetensors).
    #[arg(long)]
    pub policy: PathBuf,
    #[command(flatten)]
    pub view: LiveViewArg,
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Launch config: the camera's topic and bounds, the DDS domain, [control] device,
    /// precision and threads, and [encoder] remote.topic (the same file as the robot PC's).
    #[arg(long, default_value = "launch_configs/split.toml")]
    pub config: PathBuf,
    /// Policy bundle whose encoder runs here: the robot PC's bundle (its head is not used).
    #[arg(long)]
    pub policy: PathBuf,
}

#[derive(Debug, Args)]
pub struct SimArgs {
    /// Sim launch config (topics, rates, clock, calibration files).
    #[arg(long, default_value = "launch_configs/sim.toml")]
    pub config: PathBuf,
    /// lift, sweep or rearrange.
    #[arg(long, default_value = "lift")]
    pub task: mcr::sim::TaskKind,
    /// Start conditions (object placement) are drawn from this seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub start: StartSpread,
    /// Stop after this much simulated time (over every scene, resets included).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Speak only the robot's topics, none of the stand-in's own (its scene, reset and expert):
    /// `mcr teleop` and `mcr eval --robot` then take it for a real cell, bring the arm home
    /// themselves between episodes, and leave the scene as the episode left it.
    #[arg(long)]
    pub as_real_cell: bool,
    /// Draw the cell at the camera's rate: its frame, the arm, the task object.
    #[command(flatten)]
    pub view: LiveViewArg,
}

/// How camera frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ImageStorage {
    /// sensor_msgs/Image as rendered: about 1.6 GB per minute.
    Raw,
    /// sensor_msgs/CompressedImage, JPEG quality 90: about 30x smaller.
    Jpeg,
}

#[derive(Debug, Args)]
pub struct ViewArgs {
    /// An episode file, or a folder of them.
    pub path: PathBuf,
    /// spawn (start a viewer), connect[=URL], save=FILE.rrd (FILE-<episode>.rrd for each of
    /// several), or serve.
    #[arg(long, value_name = "spawn|connect[=URL]|save=FILE.rrd|serve", default_value = "spawn")]
    pub rerun: mcr::view::Target,
    /// Launch config whose calibration files draw the camera and the workspace.
    #[arg(long, default_value = "launch_configs/robot.toml")]
    pub config: PathBuf,
}

/// A live view of the loop in rerun.
#[derive(Debug, Clone, Args)]
pub struct LiveViewArg {
    /// Show the loop in rerun: spawn (start a viewer; the `rerun` program on PATH, from the
    /// rerun-sdk Python package), connect or connect=rerun+http://HOST:9876/proxy (a running
    /// viewer), save=FILE.rrd, or serve (gRPC on port 9876 for viewers to connect to). Logging
    /// never holds the loop up: steps the viewer cannot take are dropped and counted.
    #[arg(long, value_name = "spawn|connect[=URL]|save=FILE.rrd|serve")]
    pub rerun: Option<mcr::view::Target>,
}

#[derive(Debug, Args)]
pub struct TeleopArgs {
    /// Launch config with a [teleop] section.
    #[arg(long, default_value = "launch_configs/teleop.toml")]
    pub config: PathBuf,
    /// The task being demonstrated (recorded in each episode's metadata).
    #[arg(long)]
    pub task: mcr::sim::TaskKind,
    /// Folder for the episode files (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Episodes to record before quitting (the paper: 30 for lift, 40 for sweep and rearrange).
    #[arg(long, default_value_t = 30)]
    pub episodes: u32,
    /// Who operates: the keyboard, or the stand-in's scripted expert (it publishes its action on
    /// /mcr_sim/expert). Against the stand-in (`mcr sim`), each episode records the scene's seed
    /// from /mcr_sim/scene, so `mcr replay` can check it, and the stand-in is reset between
    /// episodes (/mcr_sim/reset: the next seed, the arm at home).
    #[arg(long, value_enum, default_value = "keyboard")]
    pub operator: TeleopOperator,
    #[command(flatten)]
    pub view: LiveViewArg,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TeleopOperator {
    Keyboard,
    Scripted,
}

#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Sim launch config (topic names recorded, gripper joint, calibration files).
    #[arg(long, default_value = "launch_configs/sim.toml")]
    pub config: PathBuf,
    /// lift, sweep or rearrange.
    #[arg(long, default_value = "lift")]
    pub task: mcr::sim::TaskKind,
    /// Episodes to record (the paper used 30 for lift, 40 for sweep and rearrange).
    #[arg(long, default_value_t = 30)]
    pub episodes: u32,
    /// Folder for the episode files (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the first episode; episode i uses first_seed + i.
    #[arg(long, default_value_t = 1000)]
    pub first_seed: u64,
    #[command(flatten)]
    pub start: StartSpread,
    #[arg(long, value_enum, default_value = "jpeg")]
    pub image: ImageStorage,
    /// Keep failed episodes too (marked success = false); by default they are deleted.
    #[arg(long)]
    pub keep_failures: bool,
    /// Also record, with every frame, a mask of the gripper and the objects the task moves
    /// (on /mcr/segmentation, for `mcr centricity`).
    #[arg(long)]
    pub segmentation: bool,
    /// One recording per demo (FILE-<episode>.rrd each when saving several).
    #[command(flatten)]
    pub view: LiveViewArg,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// An episode file, a folder of them, or a LeRobot dataset (its features, episodes and fps).
    pub path: PathBuf,
    /// Rebuild a readable copy of a truncated file here instead of summarising.
    #[arg(long, value_name = "OUT")]
    pub recover: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Dataset formats `mcr export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// LeRobot's v3.0 layout: meta/info.json, meta/stats.json, parquet data and metadata.
    Lerobot,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// An episode file, or a folder of them (every .mcap in it, by name).
    pub episodes: PathBuf,
    /// Folder for the dataset: must not exist yet, or be empty. Written as <OUT>.part and
    /// renamed when complete.
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "lerobot")]
    pub format: ExportFormat,
    /// The camera's name in the dataset: its frames become observation.images.<CAMERA>.
    #[arg(long, default_value = "front")]
    pub camera: String,
    /// robot_type in meta/info.json.
    #[arg(long, default_value = "ur5e")]
    pub robot_type: String,
}

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The episode to replay (recorded in the stand-in: it needs the seed).
    pub episode: PathBuf,
    /// Sim launch config (calibration files).
    #[arg(long, default_value = "launch_configs/sim.toml")]
    pub config: PathBuf,
    /// Largest flange path error (m) and final object error (m) that still count as a match.
    #[arg(long, default_value_t = 0.01)]
    pub tolerance_m: f64,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Folder of episode files (.mcap).
    #[arg(long)]
    pub demos: PathBuf,
    /// Encoder file written by `mcr convert` (the MCR weights: policies/encoders/mcr_resnet50.safetensors).
    #[arg(
        long,
        required_unless_present_any = ["random_encoder", "from_scratch"],
        conflicts_with_all = ["random_encoder", "from_scratch"]
    )]
    pub encoder: Option<PathBuf>,
    /// Without MCR weights: a randomly initialised (seed 0), frozen encoder of this backbone,
    /// written beside the bundle. A baseline, not the paper's setup.
    #[arg(long, value_name = "BACKBONE", conflicts_with = "from_scratch")]
    pub random_encoder: Option<mcr::weights::Backbone>,
    /// The paper's learning-from-scratch baseline: no pre-trained encoder; DrQ-v2's small conv
    /// net (84² input) is trained end to end with the head on the demos, with random-shift
    /// augmentation, and written into the bundle (encoder_lfs.safetensors).
    #[arg(long)]
    pub from_scratch: bool,
    /// Bundle folder to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Passes over the demos. From scratch an epoch also trains the encoder: on 30 stand-in lift
    /// demos (1,546 steps) 4 s on two cores, against 0.06 s for the head alone.
    #[arg(long, default_value_t = 300)]
    pub epochs: usize,
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Share of episodes held out for validation; the head kept is the epoch best on them. 0
    /// trains on every episode and keeps the last epoch: refit with --epochs set to the best
    /// epoch of a run with held-out episodes (train_report.json's best_epoch + 1).
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Continue an interrupted run from <out>/checkpoint (same demos) up to --epochs.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub compute: ComputeArgs,
}

#[derive(Debug, Args)]
pub struct QuantizeArgs {
    /// Policy bundle folder (mcr train's --out); the int8 encoder is written into it.
    #[arg(long)]
    pub policy: PathBuf,
    /// Recordings to calibrate on and judge by: folders of .mcap episodes or files (at least
    /// two episodes), e.g. the demos the head was trained on.
    #[arg(long, required = true, num_args = 1..)]
    pub demos: Vec<PathBuf>,
    /// Frames to calibrate on, spread over the calibration episodes. On the stand-in's lift
    /// demos 64 made a closer encoder than 128 (actions R² 0.994 against 0.979).
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub calibration_frames: u32,
    /// Held-out frames to judge by, spread over the other episodes.
    #[arg(long, default_value_t = 128, value_parser = clap::value_parser!(u32).range(8..=4096))]
    pub heldout_frames: u32,
    #[command(flatten)]
    pub python: PythonArg,
}

/// `--python`, for the commands that make an int8 encoder.
#[derive(Debug, Clone, Args)]
pub struct PythonArg {
    /// A Python with torch and torchvision, for PyTorch's quantisation tooling (int8 only).
    #[arg(long, default_value = ".venv/bin/python", env = "MCR_PYTHON")]
    pub python: PathBuf,
}

#[derive(Debug, Args)]
pub struct DatasetArgs {
    /// Sim launch config (topic names recorded, gripper joint, calibration files).
    #[arg(long, default_value = "launch_configs/sim.toml")]
    pub config: PathBuf,
    /// Episodes to record: lift, sweep and rearrange in turn; of each ten per scene, three clean
    /// expert, four noisy expert and three play.
    #[arg(long, default_value_t = 240)]
    pub episodes: u32,
    /// Folder for the episode files (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the first episode; episode i uses first_seed + i for its scene, start and noise.
    #[arg(long, default_value_t = 20000)]
    pub first_seed: u64,
    /// Length of a play episode, in control steps (10 Hz).
    #[arg(long, default_value_t = 80)]
    pub play_steps: usize,
    #[arg(long, value_enum, default_value = "jpeg")]
    pub image: ImageStorage,
    /// Continue a dataset in --out that an earlier run left unfinished, from its first missing
    /// episode (each episode depends only on its seed, so the result is the same).
    #[arg(long)]
    pub resume: bool,
}

#[derive(Debug, Args)]
pub struct PretrainArgs {
    /// Folders of episode files (.mcap) or LeRobot datasets (v3.0 or v2.1, the folder holding
    /// meta/info.json); every episode in them is used, and they may be mixed where their rates
    /// and state and action sizes agree.
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// A LeRobot dataset's camera feature to learn from (default: its first camera), e.g.
    /// observation.images.exterior_1_left for DROID.
    #[arg(long)]
    pub camera: Option<String>,
    /// A LeRobot dataset's state: one feature, or several joined in order, e.g. MCR's DROID
    /// state observation.state.cartesian_position,observation.state.gripper_position,observation.state.joint_position.
    #[arg(long, value_delimiter = ',', default_value = "observation.state")]
    pub state: Vec<String>,
    /// A LeRobot dataset's action: one feature or several joined in order, e.g.
    /// action.cartesian_velocity,action.gripper_position.
    #[arg(long, value_delimiter = ',', default_value = "action")]
    pub action: Vec<String>,
    #[arg(long, default_value = "resnet18")]
    pub backbone: mcr::weights::Backbone,
    /// Encoder file to write (safetensors); its checkpoint and curves go to <out>.pretrain/.
    #[arg(long)]
    pub out: PathBuf,
    /// Optimiser steps.
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    /// Samples per step, each five frames of its own episode.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// The loss terms: a comma-separated subset of dyn, act, tcl (tcl alone is R3M-like).
    #[arg(long, default_value = "dyn,act,tcl")]
    pub objectives: mcr::pretrain::ObjectiveSet,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Checkpoint, curves and the encoder file every this many steps.
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: usize,
    /// Continue from <out>.pretrain/ (same data and settings) up to --steps.
    #[arg(long)]
    pub resume: bool,
    /// Threads building batches ahead of the optimiser (reading episodes, decoding LeRobot
    /// videos). One suits a CPU, whose cores libtorch takes; on a GPU host give it several.
    #[arg(long, default_value_t = 1)]
    pub loaders: usize,
    /// Where it trains: fp32 or bf16 (auto: bf16 where native), never int8. Weights,
    /// BatchNorm statistics and Adam stay fp32.
    #[command(flatten)]
    pub compute: ComputeArgs,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// lift, sweep or rearrange.
    #[arg(long)]
    pub task: mcr::sim::TaskKind,
    /// Policy bundle folder.
    #[arg(long)]
    pub policy: PathBuf,
    #[arg(long, default_value_t = 10)]
    pub trials: u32,
    /// Trial i starts from seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub start: StartSpread,
    /// Sim launch config (calibration files, camera rate).
    #[arg(long, default_value = "launch_configs/sim.toml")]
    pub config: PathBuf,
    /// Folder for trials.jsonl (and rollout recordings with --record); default <policy>/eval.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Record every rollout as an MCAP episode (JPEG images; stand-in only).
    #[arg(long)]
    pub record: bool,
    /// Trials on the robot (or on `mcr sim`, which speaks its topics) instead of in-process: the
    /// operator resets the scene, starts each trial with space, and marks it with y (success) or
    /// n (failure); e or Esc is the emergency stop. Needs a terminal.
    #[arg(long)]
    pub robot: bool,
    /// Launch config for --robot (topics, rate, output interface, calibration).
    #[arg(long, default_value = "launch_configs/robot.toml")]
    pub robot_config: PathBuf,
    #[command(flatten)]
    pub compute: ComputeArgs,
    /// One recording per trial in-process (FILE-<trial>.rrd each when saving several), the
    /// whole session with --robot.
    #[command(flatten)]
    pub view: LiveViewArg,
    /// With --rerun: the encoder's Grad-CAM (feature-norm target, as `mcr centricity`) over the
    /// crop of every new frame. A backward pass per frame on the view's thread: the view drops
    /// frames it cannot keep up with; on the robot it also takes CPU from the loop, so it is off
    /// by default.
    #[arg(long, requires = "rerun")]
    pub gradcam: bool,
    /// End each trial after this many control steps even if the task's time limit (lift 15 s,
    /// sweep and rearrange longer) has not: a quick look at a bundle. A trial cut short counts as
    /// failed; success rates are measured at the full limit, the default.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..), conflicts_with = "robot")]
    pub max_steps: Option<u32>,
}

#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Checkpoint to read, as its authors released it: torch.save zip (.pth/.pt) or
    /// .safetensors.
    pub input: PathBuf,
    /// Encoder file to write (.safetensors), e.g. policies/encoders/mcr_resnet50.safetensors.
    pub output: PathBuf,
    /// Whose release it is: mcr, r3m, torchvision (ResNets), vc1, mvp, hrp (ViTs) or lfs (the
    /// learning-from-scratch net). It fixes how frames are preprocessed for the encoder. By
    /// default from the file's keys and its released name (vc1_vitb.pth,
    /// mae_pretrain_egosoup_vit_small.pth, IN_hrp.pth, model.pt); a ViT that neither tells is
    /// refused.
    #[arg(long)]
    pub family: Option<mcr::weights::Family>,
    /// A ViT's attention heads, which no tensor's shape shows. By default the family's own
    /// count: MVP's ViT-S 12, otherwise timm's (ViT-S 6, ViT-B 12, ViT-L 16).
    #[arg(long)]
    pub heads: Option<usize>,
}

/// Where and how libtorch runs.
#[derive(Debug, Clone, Args)]
pub struct ComputeArgs {
    /// auto (CUDA when present), cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// libtorch intra-op threads (0: leave libtorch's default, one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Encoder number format: fp32 (matches PyTorch), bf16 (faster on CPUs with AVX-512 BF16
    /// or AMX, emulated and slower elsewhere), int8 (the bundle's int8 encoder, made by mcr
    /// quantize; CPU only), or auto (bf16 where native and its features agree with fp32's at
    /// load, else fp32; the bundle's int8 encoder with --allow-int8).
    #[arg(long, default_value = "fp32")]
    pub precision: mcr::policy::Precision,
    /// Let auto pick the int8 encoder a bundle carries.
    #[arg(long)]
    pub allow_int8: bool,
}

#[derive(Debug, Args)]
pub struct EncodeArgs {
    /// Encoder file written by `mcr convert`.
    #[arg(long)]
    pub encoder: PathBuf,
    /// Images (PNG or JPEG, any size).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Output .npy file: float32, one row per image, in the order given.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write what the encoder was given: the images after its family's preprocessing, a
    /// float32 .npy of [N, 3, side, side], ImageNet-normalised (to compare with the authors'
    /// transforms, or to look at).
    #[arg(long)]
    pub inputs_out: Option<PathBuf>,
    /// Images per encoder call.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    #[command(flatten)]
    pub compute: ComputeArgs,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Latency of one policy step at batch 1: preprocess (640x480 rgb8 → 224²) + encoder +
    /// head, median / p90 / p99, for each thread count.
    ///
    /// Without --encoder it runs generated random weights (the timing is the same as MCR's).
    /// scripts/bench-policy.sh runs this beside a PyTorch-eager reference and prints the ratio.
    Policy(BenchPolicyArgs),
    /// Image-arrival-to-command latency of the whole node through real DDS: an in-process peer
    /// publishes 640x480 images at 30 Hz and joint states at 500 Hz, `mcr run`'s loop runs the
    /// real encoder, and the peer times each command's arrival. Also prints the loop's own
    /// overhead excluding the encoder.
    ///
    /// DDS discovery uses multicast: run it through scripts/bench-loop.sh, which gives it a
    /// private network namespace.
    Loop(BenchLoopArgs),
    /// The MuJoCo stand-in's speed: physics steps/s, render fps at 224² and 640x480, and the
    /// real-time factor of a closed loop (10 Hz control, 30 Hz camera, scripted expert) per task.
    Sim(BenchSimArgs),
    /// Training speed: feature caching (640x480 frames → preprocess → encoder, batch 16) in
    /// frames/s, and head training (Adam steps at batch 256 on the paper's head) in steps/s.
    /// scripts/bench-train.sh runs this beside a PyTorch reference of the same head.
    Train(BenchTrainArgs),
    /// The recorder under the real cell's load: 640x480 rgb8 frames at 30 Hz and joint states at
    /// 500 Hz, fed at real-time pace for --seconds, raw and JPEG. Prints the recording thread's
    /// share of one core, drops (must be 0), and bytes per minute.
    Record(BenchRecordArgs),
    /// Write the benchmarks' policy as a bundle `mcr run` loads: the encoder (generated weights
    /// of --backbone, or --encoder), a seeded random BatchNorm-MLP head, and action statistics of
    /// keyboard demos (a few cm/s), so its commands stay inside the safety filter's limits and
    /// follow the scene. For timing a node from outside (scripts/bench-reaction.sh); it has
    /// learned nothing, so never run it on a robot.
    Bundle(BenchBundleArgs),
    /// Reading a LeRobot dataset: the metadata's open time, whole episodes decoded (frames/s),
    /// and pre-training's samples (five frames of a random episode, with its rows) per second.
    /// scripts/bench-lerobot.sh runs this beside PyAV with lerobot's frame selection.
    Lerobot(BenchLerobotArgs),
}

#[derive(Debug, Args)]
pub struct BenchLerobotArgs {
    /// The dataset's root (the folder holding meta/info.json).
    pub data: PathBuf,
    /// Camera feature; default: the dataset's first.
    #[arg(long)]
    pub camera: Option<String>,
    /// Whole episodes to decode (from the first).
    #[arg(long, default_value_t = 8)]
    pub episodes: usize,
    /// Pre-training samples to draw (seeded).
    #[arg(long, default_value_t = 64)]
    pub samples: usize,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct BenchBundleArgs {
    /// Folder to write (policy.toml, head.safetensors and, for generated weights,
    /// encoder.safetensors); must not exist yet.
    pub out: PathBuf,
    /// Encoder file to reference; default: generated weights of --backbone, written beside.
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// Backbone of the generated encoder.
    #[arg(long, default_value = "resnet50")]
    pub backbone: mcr::weights::Backbone,
    /// The rate the bundle's actions are per-step deltas for (the node's control.rate_hz).
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Seed of the generated encoder and the head.
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Also an int8 encoder, calibrated and judged on fixed synthetic frames (for timing the
    /// int8 path; a benchmark bundle never runs a robot).
    #[arg(long)]
    pub int8: bool,
    #[command(flatten)]
    pub python: PythonArg,
}

#[derive(Debug, Args)]
pub struct BenchRecordArgs {
    /// Seconds to record per image format.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Folder for the two files (deleted afterwards); default: the system temp folder.
    #[arg(long)]
    pub dir: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct BenchTrainArgs {
    /// Backbone whose features are cached and whose feature size the head takes.
    #[arg(long, default_value = "resnet50")]
    pub backbone: mcr::weights::Backbone,
    /// Frames to encode.
    #[arg(long, default_value_t = 64)]
    pub frames: usize,
    /// Timed head training steps.
    #[arg(long, default_value_t = 200)]
    pub steps: usize,
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct BenchSimArgs {
    /// Camera calibration the stand-in's RealSense is placed by.
    #[arg(long, default_value = "calib/d435i.toml")]
    pub camera: PathBuf,
    /// Start pose.
    #[arg(long, default_value = "calib/home.toml")]
    pub home: PathBuf,
    /// Simulated seconds per measurement.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
}

#[derive(Debug, Args)]
pub struct BenchLoopArgs {
    /// Launch config whose loop is measured (its output interface is forced to twist, and every
    /// topic to a private /mcr_bench_loop/… name: the policy is random).
    #[arg(long, default_value = "launch_configs/robot.toml")]
    pub config: PathBuf,
    /// Frames to time, after --warmup.
    #[arg(long, default_value_t = 300)]
    pub frames: u64,
    #[arg(long, default_value_t = 20)]
    pub warmup: u64,
    /// Encoder file; default: generated ResNet-50 weights.
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    #[command(flatten)]
    pub python: PythonArg,
    /// DDS domain for the node and its peer.
    #[arg(long, default_value_t = 77)]
    pub domain_id: u16,
    /// What starts a step, instead of the config's control.trigger.
    #[arg(long, value_enum)]
    pub trigger: Option<TriggerArg>,
    #[command(flatten)]
    pub view: LiveViewArg,
}

/// What starts a control step (`[control] trigger` in a launch config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TriggerArg {
    /// A new camera frame, within 10 % of one period after the last step.
    Frame,
    /// A fixed tick every period.
    Tick,
}

#[derive(Debug, Args)]
pub struct BenchPolicyArgs {
    /// Encoder file; default: generated weights of --backbone.
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// Backbone of the generated encoder.
    #[arg(long, default_value = "resnet50")]
    pub backbone: mcr::weights::Backbone,
    /// Thread counts to measure, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Timed runs per thread count.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..))]
    pub runs: u32,
    /// Untimed runs first, per thread count.
    #[arg(long, default_value_t = 10)]
    pub warmup: u32,
    /// Encoder number formats to measure, comma-separated (fp32, bf16, int8, auto). int8 is
    /// made here as mcr quantize makes it, calibrated on fixed synthetic frames (there are no
    /// recordings), which times it but says nothing of its accuracy.
    #[arg(long, value_delimiter = ',', default_value = "fp32,bf16")]
    pub precision: Vec<mcr::policy::Precision>,
    #[command(flatten)]
    pub python: PythonArg,
    /// auto (CUDA when present), cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `--spread`, shared by the commands that place the stand-in's objects.
#[derive(Debug, Clone, Copy, Args)]
pub struct StartSpread {
    /// Shrink the task's start ranges (object positions, turns) to this share of their width
    /// around their centres, like an operator resetting the scene near a mark: 1 is the full
    /// ranges, 0.25 a quarter. Evaluate with the demos' spread.
    #[arg(long, default_value_t = 1.0, value_parser = parse_spread)]
    pub spread: f64,
}

impl StartSpread {
    /// The start of the episode drawn from `seed` at this spread.
    pub fn at(self, seed: u64) -> anyhow::Result<mcr::sim::Start> {
        Ok(mcr::sim::Start::with_spread(seed, self.spread)?)
    }
}

fn parse_spread(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{s:?} is not a number: {e}"))?;
    mcr::sim::Start::with_spread(0, v).map(|start| start.spread()).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    #[test]
    fn cli_definition_is_consistent() {
        super::Cli::command().debug_assert();
    }
}
