//! `mcr pretrain`: flags → config, the data loaded with a progress bar, the run with one, and a
//! summary of what was written.

use anyhow::{bail, Context};

use mcr::pretrain::{self, PretrainConfig};

use crate::cli::PretrainArgs;

pub fn run(args: &PretrainArgs) -> anyhow::Result<()> {
    use mcr::policy::Precision;
    super::keep_freed_memory();
    let compute = super::compute(&args.compute)?;
    let device = compute.device;
    let bf16 = match compute.precision {
        Precision::Auto => mcr::policy::native_bf16(device),
        Precision::Bf16 => true,
        Precision::Fp32 => false,
        Precision::Int8 => bail!(
            "--precision int8: pre-training trains the encoder in fp32 or bf16; int8 is for running a trained one (mcr quantize)"
        ),
    };
    if compute.allow_int8 {
        bail!("--allow-int8: pre-training trains the encoder in fp32 or bf16, never int8");
    }
    if args.steps == 0 || args.checkpoint_every == 0 {
        bail!("--steps and --checkpoint-every must be at least 1");
    }
    if !(args.lr.is_finite() && args.lr > 0.0) {
        bail!("--lr {} must be a positive number", args.lr);
    }
    let config = PretrainConfig {
        backbone: args.backbone,
        objectives: args.objectives,
        steps: args.steps,
        batch: args.batch,
        learning_rate: args.lr,
        seed: args.seed,
        checkpoint_every: args.checkpoint_every,
        bf16,
        ..PretrainConfig::default()
    };
    let bar = super::progress_bar(0, "reading episodes {bar:30} {pos}/{len} {elapsed}");
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let select = pretrain::LerobotSelect {
        camera: args.camera.clone(),
        state: args.state.clone(),
        action: args.action.clone(),
    };
    let data = pretrain::load(&args.data, &select, threads, &bar)
        .context("loading the pre-training data")?;
    bar.finish_and_clear();
    if data.short_episodes > 0 {
        tracing::warn!(
            "{} LeRobot episodes are shorter than a sample's 5 frames; left out",
            data.short_episodes
        );
    }
    tracing::info!(
        "{} episodes, {} steps at {} Hz, {}-d states and {}-d actions (data sha256 {}…); {} {} on {device:?} in {}, objectives {}, batch {} × 5 frames, lr {}",
        data.episodes.len(),
        data.steps(),
        data.control_rate_hz,
        data.dims.state,
        data.dims.action,
        &data.sha256[..12],
        if args.resume { "resuming" } else { "pre-training" },
        config.backbone,
        if bf16 { "bf16" } else { "fp32" },
        config.objectives,
        config.batch,
        config.learning_rate
    );
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let bar = super::progress_bar(
        config.steps as u64,
        "pre-training {bar:30} {pos}/{len} steps {elapsed} (ETA {eta})  {msg}",
    );
    let report = pretrain::pretrain(
        &data,
        &args.data,
        &config,
        pretrain::Resources { device, loaders: args.loaders },
        &args.out,
        args.resume,
        &bar,
    )?;
    bar.finish_and_clear();
    let [tcl, dynamics, action] = report.recent(50);
    println!(
        "{}: {} pre-trained for {} steps ({:.0} s), objectives {}; last 50 steps: tcl {tcl:.4}, dyn {dynamics:.4}, act {action:.4}",
        args.out.display(),
        config.backbone,
        report.steps_done,
        report.seconds,
        config.objectives
    );
    println!("curves: {}", pretrain::work_dir(&args.out).join(pretrain::PLOT_FILE).display());
    Ok(())
}
