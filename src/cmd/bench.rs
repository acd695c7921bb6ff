//! `mcr bench …`: figures printed as a table (and JSON for scripts), never asserted.

use std::time::Duration;

use anyhow::Context;
use nalgebra::{Rotation3, Vector3};
use serde::Serialize;

use mcr::policy::bundle::{EncoderRef, Normalization};
use mcr::policy::{self, Compute, Encoder, Head, Manifest, Policy, Precision, StageTimes};
use mcr::spaces::{ImageFrame, Observation, Proprio};
use mcr::stats::Percentiles;

use crate::cli::BenchPolicyArgs;

#[derive(Serialize)]
struct PolicyBench {
    device: String,
    backbone: String,
    encoder: String,
    frame: &'static str,
    runs: u32,
    warmup: u32,
    results: Vec<RunResult>,
}

#[derive(Serialize)]
struct RunResult {
    precision: Precision,
    threads: usize,
    preprocess: Percentiles,
    encoder: Percentiles,
    head: Percentiles,
    total: Percentiles,
}

/// A 640x480 frame with structure (gradients and blocks), as a D435i delivers it.
fn test_frame() -> ImageFrame {
    let (w, h) = (640u32, 480u32);
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let block = ((x / 40 + y / 40) % 2) as u8 * 60;
            data.extend([(x * 255 / w) as u8 ^ block, (y * 255 / h) as u8, block.wrapping_add((x + y) as u8)]);
        }
    }
    ImageFrame::rgb8(w, h, data)
}

fn test_observation() -> Observation {
    Observation {
        image: test_frame(),
        proprio: Proprio {
            joint_positions_rad: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
            ee_position_m: Vector3::new(0.49, 0.13, 0.49),
            base_from_ee: Rotation3::identity(),
            gripper: 0.0,
        },
    }
}

fn build_policy(args: &BenchPolicyArgs, compute: Compute) -> anyhow::Result<Policy> {
    let encoder = match &args.encoder {
        Some(path) => Encoder::load(path, compute)?,
        None => Encoder::generated(args.backbone, 0, compute),
    };
    let backbone = encoder.backbone();
    let encoder_ref = EncoderRef { file: "<bench>".into(), sha256: String::new(), backbone, feature_dim: backbone.feature_dim() };
    let manifest = Manifest::new(encoder_ref, Normalization::identity(), 10.0);
    let head = Head::new(manifest.head_dims(), compute.device);
    Ok(Policy::new(manifest, encoder, head)?)
}

pub fn policy(args: &BenchPolicyArgs) -> anyhow::Result<()> {
    let device = policy::parse_device(&args.device)?;
    let obs = test_observation();
    let mut results = Vec::new();
    let mut source = String::new();
    let mut backbone = String::new();
    for &precision in &args.precision {
        let mut policy = build_policy(args, Compute { device, precision })?;
        if results.is_empty() {
            source = policy.encoder().source().to_string();
            backbone = policy.encoder().backbone().to_string();
            println!("mcr bench policy: {backbone}, {source}");
            println!("device {device:?}, 640x480 rgb8 frame, batch 1, {} timed runs after {} warm-up", args.runs, args.warmup);
            println!("{:>9} {:>7}  {:<10} {:>9} {:>9} {:>9} {:>9}", "precision", "threads", "stage", "median", "p90", "p99", "max");
        }
        for &threads in &args.threads {
            policy::set_threads(threads);
            for _ in 0..args.warmup {
                policy.act_timed(&obs)?;
            }
            let mut times: Vec<StageTimes> = Vec::with_capacity(args.runs as usize);
            for _ in 0..args.runs {
                times.push(policy.act_timed(&obs)?.1);
            }
            let pick = |f: fn(&StageTimes) -> Duration| Percentiles::of(&times.iter().map(f).collect::<Vec<_>>()).expect("runs ≥ 1");
            let r = RunResult {
                precision,
                threads,
                preprocess: pick(|t| t.preprocess),
                encoder: pick(|t| t.encoder),
                head: pick(|t| t.head),
                total: pick(StageTimes::total),
            };
            for (stage, p) in [("preprocess", &r.preprocess), ("encoder", &r.encoder), ("head", &r.head), ("total", &r.total)] {
                let name = format!("{precision:?}").to_lowercase();
                println!("{name:>9} {threads:>7}  {stage:<10} {:>7.2}ms {:>7.2}ms {:>7.2}ms {:>7.2}ms", p.median_ms, p.p90_ms, p.p99_ms, p.max_ms);
            }
            results.push(r);
        }
    }
    if let Some(path) = &args.json {
        let report = PolicyBench { device: format!("{device:?}"), backbone, encoder: source, frame: "640x480 rgb8", runs: args.runs, warmup: args.warmup, results };
        std::fs::write(path, serde_json::to_string_pretty(&report)?).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
