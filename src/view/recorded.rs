//! Views of what was recorded or scored rather than of a running loop: recorded episodes
//! (`mcr view`) and a centricity run's scored frames (`mcr centricity --rerun`).

use super::{CellLayout, Frame, Level, Logger, StepView, Target, ViewError};
use crate::spaces::ImageFrame;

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
