//! mcr: the runtime that puts MCR manipulation policies ("Robots Pre-train Robots", ICLR 2025)
//! on a UR5e with a RealSense camera.
//!
//! Modules, in dependency order: each uses only the ones above it (ARCHITECTURE.md has the table,
//! and a test holds the code to it).

/// The shared vocabulary: camera frames, proprioception and the 7-d action layout.
pub mod spaces;
/// The seeded generator behind every reproducible draw.
pub mod rng;
/// The fuzz drivers' seeded corpus mutations (tests only).
#[cfg(test)]
pub mod fuzz;
/// Small file formats other tools read (NumPy `.npy`).
pub mod npy;
/// Latency statistics for benchmarks and the control loop's reports; rate-limited logs.
pub mod stats;
/// ROS 2 message structs in IDL field order, and their CDR bytes.
pub mod msg;
/// What crosses between the ROS thread and the control loop, and the wall clock they stamp with.
pub mod wire;
/// Fault injection for the fail-safe tests (`MCR_FAULT`).
pub mod fault;
/// UR5e kinematics, joint-state reading and the safety filter.
pub mod robot;
/// Encoder weight files: ResNet layouts, checkpoint conversion, safetensors I/O (no libtorch).
pub mod weights;
/// Frame + proprioception → action: preprocessing, frozen encoder, BatchNorm-MLP head, bundles.
pub mod policy;
/// Launch configs and calibration files: typed, checked, errors naming file and field.
pub mod config;
/// Episode files: the MCAP recorder, metadata, the dataset reader, inspect and recovery.
pub mod record;
/// LeRobot datasets: mcr's episodes exported as one, and any v3.0 or v2.1 dataset read, videos too.
pub mod lerobot;
/// The one thread that owns the ROS 2 node; latest-value slots in, a command queue out.
pub mod ros;
/// The control step (observation → actor → safety filter → command) and the one runtime loop.
pub mod control;
/// The encoder host of a split deployment (`mcr serve`): camera frames in, features out.
pub mod serve;
/// What the robot sees, for a person: rerun views of a running loop and of recorded episodes.
pub mod view;
/// The MuJoCo stand-in of the cell: scene, physics, camera, tasks and scripted experts.
pub mod sim;
/// Keyboard teleoperation as logic: key map, held keys, speed, gripper, episode states.
pub mod teleop;
/// Demos → cached features → BC head → policy bundle.
pub mod train;
/// A bundle's int8 encoder, calibrated on the user's recordings and checked on held-out ones.
pub mod quantize;
/// MCR pre-training of the encoder on robot data: time contrast, dynamics alignment and action
/// prediction.
pub mod pretrain;
/// Manipulation centricity: Grad-CAM of an encoder against masks of the gripper and the objects.
pub mod centricity;
