//! mcr: the runtime that puts MCR manipulation policies ("Robots Pre-train Robots", ICLR 2025)
//! on a UR5e with a RealSense camera.
//!
//! Modules, in dependency order: each uses only the ones above it (ARCHITECTURE.md has the table,
//! and a test holds the code to it).

/// Launch configs and calibration files: typed, checked, errors naming file and field.
pub mod config;
/// The control step (observation → actor → safety filter → command) and the one runtime loop.
pub mod control;
/// Fault injection for the fail-safe tests (`MCR_FAULT`).
pub mod fault;
/// ROS 2 message structs in IDL field order, and their CDR bytes.
pub mod msg;
/// Small file formats other tools read (NumPy `.npy`).
pub mod npy;
/// Frame + proprioception → action: preprocessing, frozen encoder, BatchNorm-MLP head, bundles.
pub mod policy;
/// MCR pre-training of the encoder on robot data: time contrast, dynamics alignment and action
/// prediction.
pub mod pretrain;
/// Episode files: the MCAP recorder, metadata, the dataset reader, inspect and recovery.
pub mod record;
/// The seeded generator behind every reproducible draw.
pub mod rng;
/// UR5e kinematics, joint-state reading and the safety filter.
pub mod robot;
/// The one thread that owns the ROS 2 node; latest-value slots in, a command queue out.
pub mod ros;
/// The MuJoCo stand-in of the cell: scene, physics, camera, tasks and scripted experts.
pub mod sim;
/// The shared vocabulary: camera frames, proprioception and the 7-d action layout.
pub mod spaces;
/// Latency statistics for benchmarks and the control loop's reports; rate-limited logs.
pub mod stats;
/// Keyboard teleoperation as logic: key map, held keys, speed, gripper, episode states.
pub mod teleop;
/// Demos → cached features → BC head → policy bundle.
pub mod train;
/// Encoder weight files: ResNet layouts, checkpoint conversion, safetensors I/O (no libtorch).
pub mod weights;
/// What crosses between the ROS thread and the control loop, and the wall clock they stamp with.
pub mod wire;
