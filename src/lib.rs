//! mcr: the runtime that puts MCR manipulation policies ("Robots Pre-train Robots", ICLR 2025)
//! on a UR5e with a RealSense camera.
//!
//! Modules, in the order data flows through them:

/// The shared vocabulary: camera frames, proprioception and the 7-d action layout.
pub mod spaces;
/// Encoder weight files: ResNet layouts, checkpoint conversion, safetensors I/O (no libtorch).
pub mod weights;
/// Frame + proprioception → action: preprocessing, frozen encoder, BatchNorm-MLP head, bundles.
pub mod policy;
/// Small file formats other tools read (NumPy `.npy`).
pub mod npy;
/// Latency statistics for benchmarks and the control loop's reports.
pub mod stats;
