//! mcr: the runtime that puts MCR manipulation policies ("Robots Pre-train Robots", ICLR 2025)
//! on a UR5e with a RealSense camera.
//!
//! Modules, in the order data flows through them:

/// The shared vocabulary: camera frames, proprioception and the 7-d action layout.
pub mod spaces;
/// The seeded generator behind every reproducible draw.
pub mod rng;
/// Launch configs and calibration files: typed, checked, errors naming file and field.
pub mod config;
/// ROS 2 message structs in IDL field order, and their CDR bytes.
pub mod msg;
/// The one thread that owns the ROS 2 node; latest-value slots in, a command queue out.
pub mod record;
pub mod ros;
/// UR5e kinematics, joint-state reading and the safety filter.
pub mod robot;
/// Encoder weight files: ResNet layouts, checkpoint conversion, safetensors I/O (no libtorch).
pub mod weights;
/// Frame + proprioception → action: preprocessing, frozen encoder, BatchNorm-MLP head, bundles.
pub mod policy;
/// The control step: observation → policy → safety filter → command, with the watchdog.
pub mod control;
/// The MuJoCo stand-in of the cell: scene, physics, camera, tasks and scripted experts.
pub mod sim;
/// Small file formats other tools read (NumPy `.npy`).
pub mod npy;
/// Latency statistics for benchmarks and the control loop's reports.
pub mod stats;

pub mod teleop;
pub mod train;
/// MCR pre-training of the encoder on robot data: time contrast, dynamics alignment and action
/// prediction.
pub mod pretrain;
