//! `mcr centricity`: an encoder's manipulation centricity over episodes recorded with masks.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

use mcr::centricity::{binarise, crop_mask, jaccard, overlay, CamTarget, GradCam, TOP_SHARE};
use mcr::policy::preprocess::CROP;
use mcr::record::Episode;

use crate::cli::CentricityArgs;

#[derive(serde::Serialize)]
struct Scored {
    episode: String,
    task: String,
    frame: usize,
    jaccard: f64,
}

/// The encoder file of a policy bundle, checked against the hash it was trained with.
fn bundle_encoder(bundle: &Path) -> anyhow::Result<PathBuf> {
    let manifest = mcr::policy::Manifest::read(bundle)?;
    let path = bundle.join(&manifest.encoder.file);
    if mcr::weights::file_sha256(&path)? != manifest.encoder.sha256 {
        bail!(
            "{} is not the encoder {} was trained with (its sha256 differs)",
            path.display(),
            bundle.display()
        );
    }
    Ok(path)
}

/// Grad-CAM of a policy bundle's encoder, for a live view (`--gradcam`).
pub fn bundle_attention(bundle: &Path) -> anyhow::Result<mcr::view::SharedAttention> {
    let path = bundle_encoder(bundle)?;
    let cam = GradCam::load(&path, CamTarget::FeatureNorm)
        .with_context(|| format!("loading {} for Grad-CAM", path.display()))?;
    Ok(std::sync::Arc::new(std::sync::Mutex::new(cam)))
}

/// A policy bundle's head and statistics: Grad-CAM of its action.
fn bundle_target(bundle: &Path) -> anyhow::Result<CamTarget> {
    let manifest = mcr::policy::Manifest::read(bundle)?;
    let path = bundle.join(&manifest.head.file);
    let head = mcr::policy::Head::load(&path, manifest.head_dims(), tch::Device::Cpu)
        .with_context(|| format!("loading {}", path.display()))?;
    Ok(CamTarget::PolicyAction { head: Box::new(head), normalization: manifest.normalization })
}

pub fn run(args: &CentricityArgs) -> anyhow::Result<()> {
    let (file, cam_target) = match (&args.encoder, &args.policy) {
        (Some(path), _) => (Some(path.clone()), CamTarget::FeatureNorm),
        (None, Some(bundle)) => (Some(bundle_encoder(bundle)?), bundle_target(bundle)?),
        (None, None) => (None, CamTarget::FeatureNorm),
    };
    let target_name = match cam_target {
        CamTarget::FeatureNorm => "the feature norm",
        CamTarget::PolicyAction { .. } => "the policy's action",
    };
    let (mut cam, name) = match file {
        Some(path) => (GradCam::load(&path, cam_target)?, path.display().to_string()),
        None => (
            GradCam::generated(args.backbone, args.seed, cam_target)?,
            format!("random {} (seed {})", args.backbone, args.seed),
        ),
    };
    let label = match &args.policy {
        Some(bundle) => format!("policy {} (encoder {name})", bundle.display()),
        None => format!("encoder {name}"),
    };
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    }
    let mut view = match &args.rerun {
        Some(target) => {
            let setup = mcr::config::SimSetup::load(&args.config)?;
            Some(mcr::view::CentricityView::open(
                target,
                &format!("mcr centricity {label}"),
                &mcr::view::CellLayout::new(&setup.workspace, &setup.camera)
                    .seen_through(cam.preprocessor()),
            )?)
        }
        None => None,
    };
    let files = mcr::record::episode_files(&args.demos)?;
    let bar =
        super::progress_bar(files.len() as u64, "Grad-CAM {bar:30} {pos}/{len} episodes {elapsed}");
    let mut scored = Vec::new();
    for file in &files {
        let episode = Episode::open(file)?;
        let pairs = episode.masked_frames()?;
        if pairs.is_empty() {
            bail!(
                "{} has no segmentation masks: record it with `mcr collect --segmentation`",
                file.display()
            );
        }
        let stem = file.file_stem().map_or_else(String::new, |s| s.to_string_lossy().into_owned());
        let n = args.frames_per_episode.clamp(1, pairs.len());
        for k in 0..n {
            let i = if n == 1 { 0 } else { k * (pairs.len() - 1) / (n - 1) };
            let masked = &pairs[i];
            let frame = &masked.frame;
            let heat = cam
                .heatmap(frame, masked.proprio.as_ref())
                .with_context(|| format!("{} frame {i}", file.display()))?;
            let mask = crop_mask(&masked.mask, cam.preprocessor())?;
            // A frame whose crop shows none of the gripper or objects says nothing either way.
            let Some(j) = jaccard(&binarise(&heat), &mask).filter(|_| mask.iter().any(|m| *m))
            else {
                continue;
            };
            if let Some(out) = &args.out {
                let png = out.join(format!("{stem}_frame{i:03}.png"));
                image::save_buffer(
                    &png,
                    &overlay(frame, &heat, &mask, cam.preprocessor())?,
                    CROP,
                    CROP,
                    image::ExtendedColorType::Rgb8,
                )
                .with_context(|| format!("writing {}", png.display()))?;
            }
            if let Some(view) = &mut view {
                view.frame(&mcr::view::ScoredFrame {
                    episode: &format!("{stem} frame {i}"),
                    frame,
                    heatmap: &heat,
                    mask: &mask,
                    jaccard: j,
                })?;
            }
            scored.push(Scored {
                episode: stem.clone(),
                task: episode.meta.task.clone(),
                frame: i,
                jaccard: j,
            });
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(view) = view {
        view.finish()?;
    }
    if scored.is_empty() {
        bail!(
            "no frame of {} shows the gripper or the task's objects inside the encoder's crop",
            args.demos.display()
        );
    }
    let mut tasks: Vec<&str> = scored.iter().map(|s| s.task.as_str()).collect();
    tasks.sort_unstable();
    tasks.dedup();
    println!("{label}: manipulation centricity (Jaccard of the top {:.0}% of Grad-CAM for {target_name} with the gripper and task objects)", TOP_SHARE * 100.0);
    for task in tasks {
        let v: Vec<f64> = scored.iter().filter(|s| s.task == task).map(|s| s.jaccard).collect();
        let (mean, sd) = mean_sd(&v);
        println!("  {task}: {mean:.3} ± {sd:.3} over {} frames", v.len());
    }
    if let Some(out) = &args.out {
        let all: Vec<f64> = scored.iter().map(|s| s.jaccard).collect();
        let (mean, sd) = mean_sd(&all);
        let report = serde_json::json!({ "encoder": name, "target": target_name, "top_share": TOP_SHARE, "mean": mean, "sd": sd, "frames": scored });
        let path = out.join("centricity.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("overlays and centricity.json in {}", out.display());
    }
    Ok(())
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    (mean, (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt())
}
