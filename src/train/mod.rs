//! Behaviour cloning of the head on frozen-encoder features, as the paper trains it: demos →
//! features (computed once, cached on disk by episode and encoder hash) → BatchNorm-MLP head by
//! Gaussian negative log-likelihood (Adam, lr 1e-4, batch 256) → the best checkpoint on held-out
//! episodes → a policy bundle and a training report with its loss curves. Or, for the paper's
//! learning-from-scratch baseline, the encoder trained with the head on the demos' frames
//! (`scratch`), by the same loop.

mod data;
mod plot;
pub(crate) mod scratch;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

pub use data::{load_demos, DemoSet, EpisodeData, Observe};
pub(crate) use plot::curves as plot_curves;
pub use plot::PlotError;

use crate::policy::bundle::{EncoderRef, Normalization, HIDDEN_DIM};
use crate::policy::{Encoder, Head, HeadDims, Manifest, Policy, PolicyError, Preprocessor};
use crate::record::RecordError;
use crate::spaces::{ACTION_DIM, PROPRIO_DIM};
use crate::weights::{Backbone, Family};
use scratch::ScratchEncoder;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{path}: {why}")]
    Demos { path: PathBuf, why: String },
    #[error(transparent)]
    Lerobot(#[from] crate::lerobot::LerobotError),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("{path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("cannot resume from {path}: {why}")]
    Resume { path: PathBuf, why: String },
    #[error("{0}")]
    Config(String),
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// Share of episodes held out for validation (at least one when there are three or more), in
    /// [0, 1). With 0 every episode trains the head and the last epoch is kept: a refit after a
    /// run with held-out episodes chose `epochs`.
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
    observations: Tensor,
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
        let am = Tensor::from_slice(&norm.action_mean).view([1, -1]);
        let sd = Tensor::from_slice(&norm.action_std).view([1, -1]);
        Some(Split {
            observations: cat(|e| &e.observations),
            proprio: norm.proprio_rows(&cat(|e| &e.proprio)),
            actions: (cat(|e| &e.actions) - am) / sd,
        })
    }

    fn len(&self) -> i64 {
        self.actions.size()[0]
    }
}

/// What is trained with the head.
pub enum Trainee<'a> {
    /// Nothing: the encoder in `file` stays frozen and the head learns on its cached features
    /// ([`Observe::Features`]).
    FrozenEncoder { encoder: &'a Encoder, file: &'a Path },
    /// The learning-from-scratch net, trained end to end with the head on the squares
    /// [`Trainee::scratch_squares`] makes ([`Observe::Squares`]), written into the bundle as
    /// [`SCRATCH_ENCODER_FILE`].
    FromScratch,
}

impl Trainee<'_> {
    /// The preprocessing whose squares [`Trainee::FromScratch`] trains on: the LfS family's.
    pub fn scratch_squares() -> Preprocessor {
        Preprocessor::for_encoder(Family::Lfs, Backbone::Conv4)
    }

    fn feature_dim(&self) -> usize {
        match self {
            Trainee::FrozenEncoder { encoder, .. } => encoder.backbone().feature_dim(),
            Trainee::FromScratch => Backbone::Conv4.feature_dim(),
        }
    }
}

/// The encoder `mcr train --from-scratch` writes into the bundle.
pub const SCRATCH_ENCODER_FILE: &str = "encoder_lfs.safetensors";
/// Samples encoded at once outside training (validation, R²), to bound the memory.
const EVAL_CHUNK: i64 = 256;

/// The head, and the encoder where it is trained too, with their optimisers.
struct Learner {
    head: Head,
    encoder: Option<ScratchEncoder>,
    optimisers: Vec<nn::Optimizer>,
}

impl Learner {
    fn new(head: Head, encoder: Option<ScratchEncoder>, lr: f64) -> Result<Learner, PolicyError> {
        let adam =
            |vs: &nn::VarStore| nn::Adam::default().build(vs, lr).map_err(PolicyError::torch);
        let mut optimisers = vec![adam(head.var_store())?];
        if let Some(e) = &encoder {
            optimisers.push(adam(e.var_store())?);
        }
        Ok(Learner { head, encoder, optimisers })
    }

    /// Head inputs of samples `idx` of `split`: features (the frozen encoder's, or the trained
    /// one's on the squares) ‖ normalised proprioception.
    fn input(&self, split: &Split, idx: &Tensor, train: bool) -> Tensor {
        let seen = split.observations.index_select(0, idx);
        let features = match &self.encoder {
            None => seen,
            Some(e) => e.features(&seen, train),
        };
        Tensor::cat(&[features, split.proprio.index_select(0, idx)], 1)
    }

    /// Every sample's head input, without gradients, in chunks.
    fn inputs(&self, split: &Split) -> Tensor {
        let chunks: Vec<Tensor> = (0..split.len())
            .step_by(EVAL_CHUNK as usize)
            .map(|start| {
                let idx = Tensor::arange_start(
                    start,
                    (start + EVAL_CHUNK).min(split.len()),
                    (Kind::Int64, Device::Cpu),
                );
                tch::no_grad(|| self.input(split, &idx, false))
            })
            .collect();
        Tensor::cat(&chunks, 0)
    }

    fn step(&mut self, loss: &Tensor) {
        self.optimisers.iter_mut().for_each(nn::Optimizer::zero_grad);
        loss.backward();
        self.optimisers.iter_mut().for_each(nn::Optimizer::step);
    }

    /// `dir/<tag>_head.safetensors` (and `<tag>_encoder.safetensors`).
    fn save(&self, dir: &Path, tag: &str, source: &str) -> Result<(), PolicyError> {
        self.head.save(&dir.join(format!("{tag}_head.safetensors")))?;
        match &self.encoder {
            Some(e) => e.save(&dir.join(format!("{tag}_encoder.safetensors")), source),
            None => Ok(()),
        }
    }

    /// What [`Learner::save`] wrote under `tag`, for a head of `dims` (and an encoder trained
    /// with it where `scratch`), with fresh optimisers.
    fn load(
        dir: &Path,
        tag: &str,
        dims: HeadDims,
        scratch: bool,
        lr: f64,
    ) -> Result<Learner, PolicyError> {
        let head = Head::load(&dir.join(format!("{tag}_head.safetensors")), dims, Device::Cpu)?;
        let encoder = scratch
            .then(|| ScratchEncoder::load(&dir.join(format!("{tag}_encoder.safetensors"))))
            .transpose()?;
        Learner::new(head, encoder, lr)
    }
}

/// Per-dimension statistics of samples.
struct Stats {
    mean: Vec<f32>,
    /// Floored, so constant dimensions stay finite.
    std: Vec<f32>,
    /// The dimensions whose spread was under the floor.
    held: Vec<usize>,
}

fn stats(x: &Tensor, floor: f64) -> Result<Stats, PolicyError> {
    let std = x.std_dim(0, false, false);
    let v = |t: Tensor| Vec::<f32>::try_from(t).map_err(PolicyError::torch);
    let held = v(std.lt(floor).to_kind(Kind::Float))?
        .iter()
        .enumerate()
        .filter_map(|(i, &below)| (below > 0.0).then_some(i))
        .collect();
    Ok(Stats { mean: v(x.mean_dim(0, false, Kind::Float))?, std: v(std.clamp_min(floor))?, held })
}

/// Train a head on `demos` (and, from scratch, the encoder with it) and write the bundle to
/// `out`. With `resume`, continue from `out/checkpoint`.
pub fn train(
    demos: &DemoSet,
    trainee: &Trainee,
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> Result<TrainReport, TrainError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |cause| TrainError::Io { path, cause }
    };
    if !(0.0..1.0).contains(&config.val_fraction) {
        return Err(TrainError::Config(format!(
            "val_fraction {} is not in [0, 1): it is the share of episodes held out for validation",
            config.val_fraction
        )));
    }
    if config.epochs == 0 {
        return Err(TrainError::Config("0 epochs: at least one must run to make a head".into()));
    }
    std::fs::create_dir_all(out.join(CHECKPOINT_DIR)).map_err(io(out))?;
    check_observations(demos, trainee)?;
    tch::manual_seed(config.seed);
    // Hold out the last episodes of a seeded shuffle.
    let n = demos.episodes.len();
    let mut order: Vec<usize> = (0..n).collect();
    let mut state = config.seed as u64 ^ 0x9E37_79B9_7F4A_7C15;
    for i in (1..n).rev() {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        order.swap(i, (state >> 33) as usize % (i + 1));
    }
    let n_val = if n >= 3 && config.val_fraction > 0.0 {
        ((n as f64 * config.val_fraction).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    let (val_idx, train_idx) = order.split_at(n_val);
    let pick = |idx: &[usize]| idx.iter().map(|&i| &demos.episodes[i]).collect::<Vec<_>>();
    let (train_eps, val_eps) = (pick(train_idx), pick(val_idx));

    let all_train = |f: fn(&EpisodeData) -> &Tensor| {
        Tensor::cat(&train_eps.iter().map(|e| f(e)).collect::<Vec<_>>(), 0)
    };
    // A floor well above numerical noise: dimensions the demos barely vary (the tool's roll and
    // pitch) are held at 0 for the head, so a deviation at run time cannot become a huge input.
    let proprio = stats(&all_train(|e| &e.proprio), PROPRIO_STD_FLOOR)?;
    let actions = stats(&all_train(|e| &e.actions), 1e-4)?;
    let norm = Normalization {
        proprio_mean: proprio.mean,
        proprio_std: proprio.std,
        action_mean: actions.mean,
        action_std: actions.std,
        proprio_held: proprio.held,
    };
    let train_set = Split::of(&train_eps, &norm).ok_or_else(|| TrainError::Demos {
        path: demos.dir.clone(),
        why: "no training episodes".into(),
    })?;
    let val_set = Split::of(&val_eps, &norm);
    let gripper = all_train(|e| &e.actions).select(1, (ACTION_DIM - 1) as i64);
    let binary_gripper = gripper.eq(0.0).logical_or(&gripper.eq(1.0)).all().int64_value(&[]) != 0;

    let dims = HeadDims {
        feature_dim: trainee.feature_dim(),
        proprio_dim: PROPRIO_DIM,
        hidden_dim: HIDDEN_DIM,
        action_dim: ACTION_DIM,
    };
    let scratch = matches!(trainee, Trainee::FromScratch);
    let source = format!(
        "mcr train --from-scratch, with the head on demos {} (sha256 {})",
        demos.dir.display(),
        &demos.sha256[..16.min(demos.sha256.len())]
    );
    let scratch_name = format!("{} trained from scratch", Backbone::Conv4);
    let ckpt = out.join(CHECKPOINT_DIR);
    let mut report = TrainReport {
        config: config.clone(),
        encoder: match trainee {
            Trainee::FrozenEncoder { file, .. } => file.display().to_string(),
            Trainee::FromScratch => scratch_name.clone(),
        },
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
    let mut learner = if resume {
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
        if (before.encoder == scratch_name) != scratch {
            return Err(TrainError::Resume {
                path,
                why: format!(
                    "it trained with {}, this run with {}; train afresh without --resume",
                    before.encoder, report.encoder
                ),
            });
        }
        report.train_nll = before.train_nll;
        report.val_nll = before.val_nll;
        report.best_epoch = before.best_epoch;
        report.steps = before.steps;
        report.seconds = before.seconds;
        // Adam's moments are not saved: a resumed run restarts them (a brief warm-up, no more).
        Learner::load(&ckpt, "last", dims, scratch, config.learning_rate)?
    } else {
        let encoder = scratch.then(|| ScratchEncoder::new(config.seed)).transpose()?;
        Learner::new(Head::new(dims, Device::Cpu), encoder, config.learning_rate)?
    };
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
            let input = learner.input(&train_set, &idx, true);
            let loss = learner.head.nll(&input, &train_set.actions.index_select(0, &idx), true)?;
            learner.step(&loss);
            sum += loss.double_value(&[]);
            count += 1;
            start += batch;
        }
        report.steps += count;
        report.train_nll.push(sum / count.max(1) as f64);
        let val = match &val_set {
            Some(v) => tch::no_grad(|| learner.head.nll(&learner.inputs(v), &v.actions, false))?
                .double_value(&[]),
            None => *report.train_nll.last().unwrap_or(&f64::NAN),
        };
        report.val_nll.push(val);
        // Without held-out episodes nothing can pick an epoch: the last one is the head.
        if val_set.is_none() || epoch == 0 || val <= report.val_nll[report.best_epoch] {
            report.best_epoch = epoch;
            learner.save(&ckpt, "best", &source)?;
        }
        report.seconds = seconds_before + started.elapsed().as_secs_f64();
        // An epoch from scratch takes seconds to minutes: each one is kept.
        if scratch || epoch % 10 == 9 || epoch + 1 == config.epochs {
            learner.save(&ckpt, "last", &source)?;
            write_json(&ckpt.join(REPORT_FILE), &report)?;
        }
        progress.set_message(format!(
            "train NLL {:.3}, val NLL {val:.3} (best epoch {})",
            report.train_nll[epoch],
            report.best_epoch + 1
        ));
        progress.inc(1);
    }
    let best = Learner::load(&ckpt, "best", dims, scratch, config.learning_rate)?;
    report.val_action_r2 = val_set.as_ref().map(|v| action_r2(&best, v)).transpose()?;
    let encoder_file = match trainee {
        Trainee::FrozenEncoder { file, .. } => file.to_path_buf(),
        Trainee::FromScratch => {
            let file = out.join(SCRATCH_ENCODER_FILE);
            std::fs::copy(ckpt.join("best_encoder.safetensors"), &file).map_err(io(&file))?;
            file
        }
    };
    let encoder = Encoder::load(&encoder_file, crate::policy::Compute::cpu())?;
    let sha256 = crate::weights::file_sha256(&encoder_file).map_err(PolicyError::from)?;
    let encoder_ref = EncoderRef::new(relative_to(&encoder_file, out), sha256, &encoder);
    let mut manifest = Manifest::new(encoder_ref, norm, demos.control_rate_hz);
    manifest.binary_gripper = binary_gripper;
    Policy::new(manifest, encoder, best.head)?.save(out)?;
    write_json(&out.join(REPORT_FILE), &report)?;
    plot::loss_curves(&out.join(PLOT_FILE), &report.train_nll, &report.val_nll)?;
    Ok(report)
}

/// The demos were loaded as the trainee needs them: features of its width, or 84² squares.
fn check_observations(demos: &DemoSet, trainee: &Trainee) -> Result<(), TrainError> {
    let Some(first) = demos.episodes.first() else { return Ok(()) };
    let found = first.observations.size();
    let side = Backbone::Conv4.input_size() as i64;
    let (want, how): (Vec<i64>, &str) = match trainee {
        Trainee::FrozenEncoder { .. } => {
            (vec![found[0], trainee.feature_dim() as i64], "Observe::Features with this encoder")
        }
        Trainee::FromScratch => {
            (vec![found[0], 3, side, side], "Observe::Squares(Trainee::scratch_squares())")
        }
    };
    if found != want {
        return Err(TrainError::Demos {
            path: demos.dir.clone(),
            why: format!(
                "{}: observations of shape {found:?}, expected {want:?}; load the demos with {how}",
                first.name
            ),
        });
    }
    Ok(())
}

/// Per-dimension R² of `learner`'s means on `split`.
fn action_r2(learner: &Learner, split: &Split) -> Result<Vec<f64>, PolicyError> {
    let pred = tch::no_grad(|| learner.head.forward_t(&learner.inputs(split), false))?;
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
    let dims = HeadDims {
        feature_dim,
        proprio_dim: PROPRIO_DIM,
        hidden_dim: HIDDEN_DIM,
        action_dim: ACTION_DIM,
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
