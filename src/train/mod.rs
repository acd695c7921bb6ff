//! Behaviour cloning of the head on frozen-encoder features, as the paper trains it: demos →
//! features (computed once, cached on disk by episode and encoder hash) → BatchNorm-MLP head by
//! Gaussian negative log-likelihood (Adam, lr 1e-4, batch 256) → the best checkpoint on held-out
//! episodes → a policy bundle and a training report with its loss curves.

mod data;
mod plot;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

pub use data::{load_demos, DemoSet, EpisodeData};
pub(crate) use plot::curves as plot_curves;
pub use plot::PlotError;

use crate::policy::bundle::{EncoderRef, Normalization};
use crate::policy::{Encoder, Head, Manifest, Policy, PolicyError};
use crate::record::RecordError;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{path}: {why}")]
    Demos { path: PathBuf, why: String },
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("{path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("cannot resume from {path}: {why}")]
    Resume { path: PathBuf, why: String },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// Share of episodes held out for validation (at least one when there are three or more).
    pub val_fraction: f64,
    pub seed: i64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 300,
            batch_size: 256,
            learning_rate: 1e-4,
            val_fraction: 0.1,
            seed: 0,
        }
    }
}

/// What training did, written beside the bundle as `train_report.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainReport {
    pub config: TrainConfig,
    pub encoder: String,
    pub train_episodes: Vec<String>,
    pub val_episodes: Vec<String>,
    pub train_samples: usize,
    pub val_samples: usize,
    /// Mean NLL per epoch (normalised action space).
    pub train_nll: Vec<f64>,
    pub val_nll: Vec<f64>,
    pub best_epoch: usize,
    /// How much of the held-out actions' variance the best head explains, per action dimension
    /// (1 is perfect, 0 is no better than their mean); None without validation episodes.
    pub val_action_r2: Option<Vec<f64>>,
    pub steps: usize,
    pub seconds: f64,
    /// sha256 over the demo files, so a resume refuses a changed demo set.
    pub demos_sha256: String,
}

pub const REPORT_FILE: &str = "train_report.json";
pub const PLOT_FILE: &str = "loss.png";
const CHECKPOINT_DIR: &str = "checkpoint";
/// In the units of the proprioception: 2 cm, 0.02 rad, 0.02 of a rotation-matrix entry.
const PROPRIO_STD_FLOOR: f64 = 0.02;

/// Tensors of one split: head inputs are built per batch from these.
struct Split {
    features: Tensor,
    proprio: Tensor,
    actions: Tensor,
}

impl Split {
    fn of(episodes: &[&EpisodeData], norm: &Normalization) -> Option<Split> {
        if episodes.is_empty() {
            return None;
        }
        let cat = |f: fn(&EpisodeData) -> &Tensor| {
            Tensor::cat(&episodes.iter().map(|e| f(e)).collect::<Vec<_>>(), 0)
        };
        let pm = Tensor::from_slice(&norm.proprio_mean).view([1, -1]);
        let ps = Tensor::from_slice(&norm.proprio_std).view([1, -1]);
        let am = Tensor::from_slice(&norm.action_mean).view([1, -1]);
        let sd = Tensor::from_slice(&norm.action_std).view([1, -1]);
        Some(Split {
            features: cat(|e| &e.features),
            proprio: (cat(|e| &e.proprio) - pm) / ps,
            actions: (cat(|e| &e.actions) - am) / sd,
        })
    }

    fn len(&self) -> i64 {
        self.actions.size()[0]
    }

    fn input(&self, idx: &Tensor) -> Tensor {
        Tensor::cat(&[self.features.index_select(0, idx), self.proprio.index_select(0, idx)], 1)
    }
}

/// Per-dimension mean and standard deviation (floored, so constant dimensions stay finite).
fn stats(x: &Tensor, floor: f64) -> Result<(Vec<f32>, Vec<f32>), PolicyError> {
    let mean = x.mean_dim(0, false, Kind::Float);
    let std = x.std_dim(0, false, false).clamp_min(floor);
    let v = |t: Tensor| Vec::<f32>::try_from(t).map_err(PolicyError::torch);
    Ok((v(mean)?, v(std)?))
}

/// Train a head on `demos` (features from `encoder`, whose file is `encoder_file`) and write the
/// bundle to `out`. With `resume`, continue from `out/checkpoint`.
pub fn train(
    demos: &DemoSet,
    encoder: &Encoder,
    encoder_file: &Path,
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> Result<TrainReport, TrainError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |cause| TrainError::Io { path, cause }
    };
    std::fs::create_dir_all(out.join(CHECKPOINT_DIR)).map_err(io(out))?;
    tch::manual_seed(config.seed);
    // Hold out the last episodes of a seeded shuffle.
    let n = demos.episodes.len();
    let mut order: Vec<usize> = (0..n).collect();
    let mut state = config.seed as u64 ^ 0x9E37_79B9_7F4A_7C15;
    for i in (1..n).rev() {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        order.swap(i, (state >> 33) as usize % (i + 1));
    }
    let n_val = if n >= 3 { ((n as f64 * config.val_fraction).round() as usize).max(1) } else { 0 };
    let (val_idx, train_idx) = order.split_at(n_val);
    let pick = |idx: &[usize]| idx.iter().map(|&i| &demos.episodes[i]).collect::<Vec<_>>();
    let (train_eps, val_eps) = (pick(train_idx), pick(val_idx));

    let all_train = |f: fn(&EpisodeData) -> &Tensor| {
        Tensor::cat(&train_eps.iter().map(|e| f(e)).collect::<Vec<_>>(), 0)
    };
    // A floor well above numerical noise: dimensions the demos barely vary (the tool's roll and
    // pitch) must not turn a small deviation at run time into a huge input.
    let (proprio_mean, proprio_std) = stats(&all_train(|e| &e.proprio), PROPRIO_STD_FLOOR)?;
    let (action_mean, action_std) = stats(&all_train(|e| &e.actions), 1e-4)?;
    let norm = Normalization { proprio_mean, proprio_std, action_mean, action_std };
    let train_set = Split::of(&train_eps, &norm).ok_or_else(|| TrainError::Demos {
        path: demos.dir.clone(),
        why: "no training episodes".into(),
    })?;
    let val_set = Split::of(&val_eps, &norm);

    let sha256 = crate::weights::file_sha256(encoder_file).map_err(PolicyError::from)?;
    let encoder_ref = EncoderRef::new(relative_to(encoder_file, out), sha256, encoder);
    let mut manifest = Manifest::new(encoder_ref, norm, demos.control_rate_hz);
    let gripper = all_train(|e| &e.actions).select(1, (crate::spaces::ACTION_DIM - 1) as i64);
    manifest.binary_gripper =
        gripper.eq(0.0).logical_or(&gripper.eq(1.0)).all().int64_value(&[]) != 0;
    let dims = manifest.head_dims();
    let ckpt = out.join(CHECKPOINT_DIR);
    let mut report = TrainReport {
        config: config.clone(),
        encoder: encoder_file.display().to_string(),
        train_episodes: train_eps.iter().map(|e| e.name.clone()).collect(),
        val_episodes: val_eps.iter().map(|e| e.name.clone()).collect(),
        train_samples: train_set.len() as usize,
        val_samples: val_set.as_ref().map_or(0, |v| v.len() as usize),
        train_nll: Vec::new(),
        val_nll: Vec::new(),
        best_epoch: 0,
        val_action_r2: None,
        steps: 0,
        seconds: 0.0,
        demos_sha256: demos.sha256.clone(),
    };
    let head = if resume {
        let path = ckpt.join(REPORT_FILE);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| TrainError::Resume { path: path.clone(), why: e.to_string() })?;
        let before: TrainReport = serde_json::from_str(&text)
            .map_err(|e| TrainError::Resume { path: path.clone(), why: e.to_string() })?;
        if before.demos_sha256 != demos.sha256 {
            return Err(TrainError::Resume {
                path,
                why: "the demos changed since; train afresh without --resume".into(),
            });
        }
        report.train_nll = before.train_nll;
        report.val_nll = before.val_nll;
        report.best_epoch = before.best_epoch;
        report.steps = before.steps;
        report.seconds = before.seconds;
        Head::load(&ckpt.join("last_head.safetensors"), dims, Device::Cpu)?
    } else {
        Head::new(dims, Device::Cpu)
    };
    // Adam's moments are not saved: a resumed run restarts them (a brief warm-up, no more).
    let mut opt = nn::Adam::default()
        .build(head.var_store(), config.learning_rate)
        .map_err(PolicyError::torch)?;
    let batch = (config.batch_size as i64).min(train_set.len());
    let started = Instant::now();
    let seconds_before = report.seconds;
    let first_epoch = report.train_nll.len();
    progress.set_length(config.epochs as u64);
    progress.set_position(first_epoch as u64);
    for epoch in first_epoch..config.epochs {
        let perm = Tensor::randperm(train_set.len(), (Kind::Int64, Device::Cpu));
        let (mut sum, mut count) = (0.0, 0);
        let mut start = 0;
        // A last batch too small for BatchNorm statistics is left for the next epoch's shuffle.
        while start + batch.max(2) <= train_set.len() {
            let idx = perm.narrow(0, start, batch);
            let loss =
                head.nll(&train_set.input(&idx), &train_set.actions.index_select(0, &idx), true)?;
            opt.backward_step(&loss);
            sum += loss.double_value(&[]);
            count += 1;
            start += batch;
        }
        report.steps += count;
        report.train_nll.push(sum / count.max(1) as f64);
        let val = match &val_set {
            Some(v) => {
                let all = Tensor::arange(v.len(), (Kind::Int64, Device::Cpu));
                tch::no_grad(|| head.nll(&v.input(&all), &v.actions, false))?.double_value(&[])
            }
            None => *report.train_nll.last().unwrap_or(&f64::NAN),
        };
        report.val_nll.push(val);
        if epoch == 0 || val <= report.val_nll[report.best_epoch] {
            report.best_epoch = epoch;
            head.save(&ckpt.join("best_head.safetensors"))?;
        }
        report.seconds = seconds_before + started.elapsed().as_secs_f64();
        if epoch % 10 == 9 || epoch + 1 == config.epochs {
            head.save(&ckpt.join("last_head.safetensors"))?;
            write_json(&ckpt.join(REPORT_FILE), &report)?;
        }
        progress.set_message(format!(
            "train NLL {:.3}, val NLL {val:.3} (best epoch {})",
            report.train_nll[epoch],
            report.best_epoch + 1
        ));
        progress.inc(1);
    }
    let best = Head::load(&ckpt.join("best_head.safetensors"), dims, Device::Cpu)?;
    report.val_action_r2 = val_set.as_ref().map(|v| action_r2(&best, v)).transpose()?;
    let reloaded = Encoder::load(encoder_file, crate::policy::Compute::cpu())?;
    Policy::new(manifest, reloaded, best)?.save(out)?;
    write_json(&out.join(REPORT_FILE), &report)?;
    plot::loss_curves(&out.join(PLOT_FILE), &report.train_nll, &report.val_nll)?;
    Ok(report)
}

/// Per-dimension R² of `head`'s means on `split`.
fn action_r2(head: &Head, split: &Split) -> Result<Vec<f64>, PolicyError> {
    let all = Tensor::arange(split.len(), (Kind::Int64, Device::Cpu));
    let pred = tch::no_grad(|| head.forward_t(&split.input(&all), false))?;
    let sse = (&pred - &split.actions).square().sum_dim_intlist(0, false, Kind::Float);
    let sst = (&split.actions - split.actions.mean_dim(0, true, Kind::Float))
        .square()
        .sum_dim_intlist(0, false, Kind::Float)
        .clamp_min(1e-12);
    let r2 = Vec::<f32>::try_from(1.0 - sse / sst).map_err(PolicyError::torch)?;
    Ok(r2.into_iter().map(f64::from).collect())
}

/// Head training speed on random inputs: `steps` Adam steps of batch `batch` after 10 untimed
/// ones; returns steps per second. The same work `train` does per step.
pub fn time_training_steps(
    feature_dim: usize,
    batch: usize,
    steps: usize,
) -> Result<f64, PolicyError> {
    let dims = crate::policy::HeadDims {
        feature_dim,
        proprio_dim: crate::spaces::PROPRIO_DIM,
        hidden_dim: crate::policy::bundle::HIDDEN_DIM,
        action_dim: crate::spaces::ACTION_DIM,
    };
    tch::manual_seed(0);
    let head = Head::new(dims, Device::Cpu);
    let mut opt = nn::Adam::default().build(head.var_store(), 1e-4).map_err(PolicyError::torch)?;
    let n = (batch * 8) as i64;
    let inputs = Tensor::randn([n, dims.input_dim() as i64], (Kind::Float, Device::Cpu));
    let actions = Tensor::randn([n, dims.action_dim as i64], (Kind::Float, Device::Cpu));
    let mut step = |k: usize| -> Result<(), PolicyError> {
        let idx = Tensor::arange_start(
            ((k * batch) as i64) % n,
            ((k * batch) as i64) % n + batch as i64,
            (Kind::Int64, Device::Cpu),
        )
        .remainder(n);
        let loss = head.nll(&inputs.index_select(0, &idx), &actions.index_select(0, &idx), true)?;
        opt.backward_step(&loss);
        Ok(())
    };
    for k in 0..10 {
        step(k)?;
    }
    let t = Instant::now();
    for k in 0..steps {
        step(k)?;
    }
    Ok(steps as f64 / t.elapsed().as_secs_f64())
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(v)
        .map_err(|e| TrainError::Demos { path: path.to_owned(), why: e.to_string() })?;
    std::fs::write(path, text).map_err(|cause| TrainError::Io { path: path.to_owned(), cause })
}

/// `target` as seen from the folder `from` (both made absolute first).
fn relative_to(target: &Path, from: &Path) -> PathBuf {
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_owned());
    let (t, f) = (abs(target), abs(from));
    let common = t.components().zip(f.components()).take_while(|(a, b)| a == b).count();
    let mut rel = PathBuf::new();
    for _ in f.components().skip(common) {
        rel.push("..");
    }
    for c in t.components().skip(common) {
        rel.push(c);
    }
    rel
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_climb_out_of_the_bundle() {
        assert_eq!(
            relative_to(Path::new("/a/enc/x.safetensors"), Path::new("/a/runs/lift/policy")),
            PathBuf::from("../../../enc/x.safetensors")
        );
        assert_eq!(relative_to(Path::new("/a/p/x"), Path::new("/a/p")), PathBuf::from("x"));
    }
}
