//! LeRobot datasets, both ways: `mcr export` writes mcr's episodes as one (v3.0, [`export_lerobot`]),
//! and [`Dataset`] reads one (v3.0, and v2.1 which most of the hub still is) for `mcr pretrain`
//! and `mcr train`: the metadata when opened, an episode's rows and frames only when asked for.

mod columns;
mod dataset;
mod export;
mod video;

pub use dataset::{
    is_dataset, Dataset, EpisodeEntry, EpisodeRows, Feature, Layout, LerobotError, Moments,
};
pub use export::{export_lerobot, LerobotOptions, LerobotSummary, CODEBASE_VERSION};
