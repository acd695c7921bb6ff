//! MCR pre-training ("Robots Pre-train Robots", the authors' released trainer): a ResNet
//! encoder trained on robot episodes with time contrast, dynamics alignment and action
//! prediction, and written as an encoder file the runtime loads like converted MCR weights.
//!
//! Data: the same MCAP episodes demos are (`mcr dataset` records DROID's part in the stand-in).
//! Each step: `batch` samples of five frames, each from its own episode, one random resized crop
//! per sample for all five (R3M's choice; the authors' code crops each frame on its own by a
//! string-comparison slip), the runtime's 256-short-side resize and ImageNet normalisation, the
//! encoder in train mode, the three terms summed with equal weights, one Adam over encoder and
//! heads. States are the runtime's 16-d proprioception (joints 6, flange position 3, flange
//! rotation as its first two columns 6, gripper 1) and, unlike the authors' code, states and
//! actions are scaled by the data's mean and standard deviation: mcr's per-step deltas are
//! millimetres, which would leave the dynamics and action terms nothing to see.

mod data;
pub mod objectives;
pub mod resnet;
pub mod sampler;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

pub use data::{load, LerobotSelect, PretrainData, PretrainEpisode};
pub use objectives::{DataDims, Heads, Losses, ObjectiveSet};
pub use resnet::TrainableEncoder;

use crate::policy::tensors::{from_tensor, to_tensor};
use crate::policy::{PolicyError, Preprocessor};
use crate::record::RecordError;
use crate::rng::Rng;
use crate::weights::{self, Backbone, TensorMap, WeightsError};

#[derive(Debug, thiserror::Error)]
pub enum PretrainError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    Lerobot(#[from] crate::lerobot::LerobotError),
    #[error("{path}: {why}")]
    Data { path: PathBuf, why: String },
    #[error(transparent)]
    Plot(#[from] crate::train::PlotError),
    #[error("{path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("cannot resume from {path}: {why}")]
    Resume { path: PathBuf, why: String },
    #[error("{0}")]
    Config(String),
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PretrainConfig {
    pub backbone: Backbone,
    pub objectives: ObjectiveSet,
    pub steps: usize,
    pub batch: usize,
    pub learning_rate: f64,
    /// RandomResizedCrop's area range.
    pub crop_scale: (f64, f64),
    pub seed: u64,
    /// Checkpoint (and write the encoder file) every this many steps.
    pub checkpoint_every: usize,
    pub bf16: bool,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            backbone: Backbone::Resnet18,
            objectives: ObjectiveSet::MCR,
            steps: 3000,
            batch: 32,
            learning_rate: 1e-4,
            crop_scale: (0.5, 1.0),
            seed: 0,
            checkpoint_every: 100,
            bf16: false,
        }
    }
}

/// Where a run computes, and how many threads build its batches: neither changes what it learns.
#[derive(Debug, Clone, Copy)]
pub struct Resources {
    pub device: Device,
    /// Loader threads building batches ahead of the optimiser (1 on a CPU, whose cores libtorch
    /// takes; more where a GPU waits for decoded video).
    pub loaders: usize,
}

/// Every step's loss terms, and what the run was.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PretrainReport {
    pub config: PretrainConfig,
    pub data_dirs: Vec<PathBuf>,
    pub episodes: usize,
    pub data_steps: usize,
    pub data_sha256: String,
    pub steps_done: usize,
    pub seconds: f64,
    pub tcl: Vec<f64>,
    pub dynamics: Vec<f64>,
    pub action: Vec<f64>,
    /// Each step's wall time, seconds (the first of each process includes libtorch's warm-up;
    /// absent from runs written before it was kept).
    #[serde(default)]
    pub step_seconds: Vec<f64>,
    /// The part of each step spent waiting for its batch (read, decoded and preprocessed on a
    /// loader thread ahead of the optimiser), seconds: what a PyTorch step on ready tensors does
    /// not do.
    #[serde(default)]
    pub batch_seconds: Vec<f64>,
    pub mcr_version: String,
}

impl PretrainReport {
    /// Mean of each term over the last `n` steps: tcl, dyn, act.
    pub fn recent(&self, n: usize) -> [f64; 3] {
        [tail_mean(&self.tcl, n), tail_mean(&self.dynamics, n), tail_mean(&self.action, n)]
    }
}

/// The mean of the last `n` values of `v` (of all of them when there are fewer).
fn tail_mean(v: &[f64], n: usize) -> f64 {
    let tail = &v[v.len().saturating_sub(n)..];
    tail.iter().sum::<f64>() / tail.len().max(1) as f64
}

/// Where a run keeps its checkpoint and curves: `<out without extension>.pretrain/`.
pub fn work_dir(out: &Path) -> PathBuf {
    out.with_extension("pretrain")
}
const STATE_FILE: &str = "checkpoint.safetensors";
pub const REPORT_FILE: &str = "curves.json";
pub const PLOT_FILE: &str = "curves.png";
/// Batches each loader thread builds ahead of the optimiser.
const LOADER_AHEAD: usize = 2;
/// Steps between log lines when no progress bar is shown.
const LOG_EVERY: usize = 25;

/// Adam (PyTorch's defaults) with moments kept by name, so a resumed run continues exactly.
struct Adam {
    lr: f64,
    step: i64,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const ADAM_EPS: f64 = 1e-8;

impl Adam {
    fn new(lr: f64, params: Vec<(String, Tensor)>) -> Adam {
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam { lr, step: 0, params, m, v }
    }

    fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// One step, as `torch.optim.Adam`'s single-tensor path writes it, in place: a fresh tensor
    /// per term used to cost a tenth of a ResNet-18 step on two cores (memory traffic, not maths).
    fn apply(&mut self) {
        self.step += 1;
        let (c1, c2) = (1.0 - BETA1.powi(self.step as i32), 1.0 - BETA2.powi(self.step as i32));
        // p -= lr / c1 · m / (√v / √c2 + ε), with the step folded into the denominator so that
        // `addcdiv_` (no scale argument in tch) takes it: d = (√v / √c2 + ε) / (−lr / c1).
        let neg_step = -self.lr / c1;
        let (d_scale, d_shift) = (1.0 / (c2.sqrt() * neg_step), ADAM_EPS / neg_step);
        tch::no_grad(|| {
            for (((_, p), m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(&g, 1.0 - BETA1);
                let _ = v.g_mul_scalar_(BETA2).addcmul_(&g, &(&g * (1.0 - BETA2)));
                let mut denom = v.sqrt();
                let _ = denom.g_mul_scalar_(d_scale).g_add_scalar_(d_shift);
                let _ = p.addcdiv_(m, &denom);
            }
        });
    }
}

/// Trainable variables of `vs` by name, under `scope`, sorted.
fn trainable(scope: &str, vs: &tch::nn::VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .map(|(n, t)| (format!("{scope}/{n}"), t))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// One step's input tensors, built from the data.
struct Batch {
    images: Tensor,
    windows: Tensor,
    actions: Tensor,
    shuffles_s0: Tensor,
    shuffles_s2: Tensor,
}

fn build_batch(
    data: &PretrainData,
    config: &PretrainConfig,
    step: usize,
    pre: &mut Preprocessor,
) -> Result<Batch, PretrainError> {
    use sampler::{FRAMES, S0, S2, SHUFFLES};
    // Each step draws from its own seed, so a resumed run draws what the uninterrupted one would.
    let mut rng = Rng::new(
        config.seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x3C6E_F372_FE94_F82B,
    );
    let lengths: Vec<usize> = data.episodes.iter().map(|e| e.steps()).collect();
    let samples = sampler::draw_batch(&lengths, config.batch, &mut rng);
    let b = samples.len();
    let dims = data.dims;
    let mut pixels = Vec::with_capacity(b * FRAMES * 3 * 224 * 224);
    let mut windows = Vec::with_capacity(b * 2 * dims.window());
    let mut actions = Vec::with_capacity(b * FRAMES * dims.action);
    let scale = |x: &[f32], mean: &[f32], std: &[f32]| {
        x.iter().zip(mean).zip(std).map(|((x, m), s)| (x - m) / s).collect::<Vec<f32>>()
    };
    for s in &samples {
        let e = &data.episodes[s.episode];
        let read = e.read(&s.frames, pre)?;
        let state = |t: usize| &read.states[t * dims.state..(t + 1) * dims.state];
        let action = |t: usize| &read.actions[t * dims.action..(t + 1) * dims.action];
        let first = &read.frames[0];
        let crop =
            sampler::random_resized_crop(first.width, first.height, config.crop_scale, &mut rng);
        for (frame, &f) in read.frames.iter().zip(&s.frames) {
            let bad = |why: String| PretrainError::Data {
                path: PathBuf::from(&e.name),
                why: format!("step {f}: {why}"),
            };
            pixels.extend(pre.crop_resize(frame, crop).map_err(|why| bad(why.to_string()))?);
            actions.extend(scale(action(f), &data.action_mean, &data.action_std));
        }
        for anchor in [S0, S2] {
            let [before, t, after] = sampler::window(s.frames[anchor], e.steps());
            for (i, step) in [before, t, after].into_iter().enumerate() {
                windows.extend(scale(state(step), &data.state_mean, &data.state_std));
                if i < 2 {
                    windows.extend(scale(action(step), &data.action_mean, &data.action_std));
                }
            }
        }
    }
    let shuffles = |rng: &mut Rng| {
        Tensor::stack(
            &(0..SHUFFLES)
                .map(|_| Tensor::from_slice(&sampler::derangement(b, rng)))
                .collect::<Vec<_>>(),
            0,
        )
    };
    let (shuffles_s0, shuffles_s2) = (shuffles(&mut rng), shuffles(&mut rng));
    Ok(Batch {
        images: Tensor::from_slice(&pixels).view([(b * FRAMES) as i64, 3, 224, 224]),
        windows: Tensor::from_slice(&windows).view([b as i64, 2, dims.window() as i64]),
        actions: Tensor::from_slice(&actions).view([b as i64, FRAMES as i64, dims.action as i64]),
        shuffles_s0,
        shuffles_s2,
    })
}

/// A run in progress: the encoder, the heads and their optimiser.
struct Run {
    encoder: TrainableEncoder,
    heads_vs: tch::nn::VarStore,
    heads: Heads,
    adam: Adam,
}

impl Run {
    fn new(config: &PretrainConfig, dims: DataDims, device: Device) -> Run {
        tch::manual_seed(config.seed as i64);
        let encoder = TrainableEncoder::new(
            config.backbone,
            device,
            if config.bf16 { Kind::BFloat16 } else { Kind::Float },
        );
        let heads_vs = tch::nn::VarStore::new(device);
        let heads = Heads::new(&heads_vs.root(), config.backbone.feature_dim() as i64, dims);
        let mut params = trainable("encoder", encoder.var_store());
        params.extend(trainable("heads", &heads_vs));
        let adam = Adam::new(config.learning_rate, params);
        Run { encoder, heads_vs, heads, adam }
    }

    fn save_state(&self, path: &Path, step: usize) -> Result<(), PretrainError> {
        let mut map: TensorMap = BTreeMap::new();
        for (scope, vs) in [("encoder", self.encoder.var_store()), ("heads", &self.heads_vs)] {
            for (name, t) in vs.variables() {
                map.insert(format!("{scope}/{name}"), from_tensor(&t)?);
            }
        }
        for (((name, _), m), v) in self.adam.params.iter().zip(&self.adam.m).zip(&self.adam.v) {
            map.insert(format!("adam_m/{name}"), from_tensor(m)?);
            map.insert(format!("adam_v/{name}"), from_tensor(v)?);
        }
        let meta = [
            ("step".to_owned(), step.to_string()),
            ("adam_step".to_owned(), self.adam.step.to_string()),
        ]
        .into_iter()
        .collect();
        write_atomically(path, |tmp| Ok(weights::write_safetensors(tmp, &map, meta)?))
    }

    fn load_state(&mut self, path: &Path) -> Result<(), PretrainError> {
        let resume = |why: String| PretrainError::Resume { path: path.to_owned(), why };
        let map = weights::read_f32_safetensors(path)?;
        let adam_step = safetensors_meta(path, "adam_step")?
            .parse::<i64>()
            .map_err(|e| resume(format!("adam_step: {e}")))?;
        let take = |key: &str| {
            map.get(key).ok_or_else(|| {
                resume(format!(
                    "no tensor {key}; it was written for another backbone or objective set"
                ))
            })
        };
        tch::no_grad(|| -> Result<(), PretrainError> {
            for (scope, vs) in [("encoder", self.encoder.var_store()), ("heads", &self.heads_vs)] {
                for (name, mut t) in vs.variables() {
                    let src = to_tensor(take(&format!("{scope}/{name}"))?)?.to_device(t.device());
                    if src.size() != t.size() {
                        return Err(resume(format!(
                            "{scope}/{name} has shape {:?}, expected {:?}",
                            src.size(),
                            t.size()
                        )));
                    }
                    t.copy_(&src);
                }
            }
            for (((name, _), m), v) in
                self.adam.params.iter().zip(&mut self.adam.m).zip(&mut self.adam.v)
            {
                m.copy_(&to_tensor(take(&format!("adam_m/{name}"))?)?.to_device(m.device()));
                v.copy_(&to_tensor(take(&format!("adam_v/{name}"))?)?.to_device(v.device()));
            }
            Ok(())
        })?;
        self.adam.step = adam_step;
        Ok(())
    }

    /// The encoder as a file `mcr train`, `mcr run` and `mcr encode` load.
    fn write_encoder(&self, out: &Path, report: &PretrainReport) -> Result<(), PretrainError> {
        let mut map: TensorMap = BTreeMap::new();
        for (name, t) in self.encoder.var_store().variables() {
            map.insert(name, from_tensor(&t)?);
        }
        let [tcl, dynamics, action] = report.recent(50);
        let meta = [
            (weights::META_BACKBONE.to_owned(), self.encoder.backbone().to_string()),
            (
                "mcr.source".to_owned(),
                format!("mcr pretrain, objectives {}", report.config.objectives),
            ),
            ("mcr.objectives".to_owned(), report.config.objectives.to_string()),
            ("mcr.steps".to_owned(), report.steps_done.to_string()),
            ("mcr.batch".to_owned(), report.config.batch.to_string()),
            ("mcr.data_sha256".to_owned(), report.data_sha256.clone()),
            ("mcr.data_episodes".to_owned(), report.episodes.to_string()),
            (
                "mcr.final_losses".to_owned(),
                format!(
                    "tcl {tcl:.4}, dyn {dynamics:.4}, act {action:.4} (mean of the last 50 steps)"
                ),
            ),
            ("mcr.version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
        ];
        write_atomically(out, |tmp| {
            Ok(weights::write_safetensors(tmp, &map, meta.into_iter().collect())?)
        })
    }
}

/// A safetensors header's metadata entry.
fn safetensors_meta(path: &Path, key: &str) -> Result<String, PretrainError> {
    let bytes =
        std::fs::read(path).map_err(|cause| PretrainError::Io { path: path.to_owned(), cause })?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| PretrainError::Resume { path: path.to_owned(), why: e.to_string() })?;
    meta.metadata().as_ref().and_then(|m| m.get(key).cloned()).ok_or_else(|| {
        PretrainError::Resume { path: path.to_owned(), why: format!("no {key} in its metadata") }
    })
}

/// Write through a temporary file and rename, so a crash never leaves half a file under `path`.
fn write_atomically(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), PretrainError>,
) -> Result<(), PretrainError> {
    let tmp = path.with_extension("partial");
    write(&tmp)?;
    std::fs::rename(&tmp, path).map_err(|cause| PretrainError::Io { path: path.to_owned(), cause })
}

/// Pre-train on `data` (read from `data_dirs`) and write the encoder to `out`; with `resume`,
/// continue from `out`'s checkpoint up to `config.steps`.
pub fn pretrain(
    data: &PretrainData,
    data_dirs: &[PathBuf],
    config: &PretrainConfig,
    on: Resources,
    out: &Path,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> Result<PretrainReport, PretrainError> {
    if !config.backbone.is_resnet() {
        return Err(PretrainError::Config(format!(
            "pre-training builds ResNets (the paper's MCR recipe); {} is not one: convert a ViT's release with mcr convert; the learning-from-scratch net is trained with its policy, never pre-trained",
            config.backbone
        )));
    }
    if config.batch < 2 {
        return Err(PretrainError::Config(format!(
            "batch {} is too small: time contrast takes its negatives from the other samples of a batch (at least 2)",
            config.batch
        )));
    }
    if data.episodes.len() < config.batch {
        return Err(PretrainError::Config(format!(
            "{} episodes for batch {}: each sample of a batch comes from its own episode; record more episodes or lower --batch",
            data.episodes.len(),
            config.batch
        )));
    }
    let dir = work_dir(out);
    std::fs::create_dir_all(&dir)
        .map_err(|cause| PretrainError::Io { path: dir.clone(), cause })?;
    let mut report = PretrainReport {
        config: config.clone(),
        data_dirs: data_dirs.to_vec(),
        episodes: data.episodes.len(),
        data_steps: data.steps(),
        data_sha256: data.sha256.clone(),
        steps_done: 0,
        seconds: 0.0,
        tcl: Vec::new(),
        dynamics: Vec::new(),
        action: Vec::new(),
        step_seconds: Vec::new(),
        batch_seconds: Vec::new(),
        mcr_version: env!("CARGO_PKG_VERSION").to_owned(),
    };
    let Resources { device, loaders } = on;
    let mut run = Run::new(config, data.dims, device);
    if resume {
        let path = dir.join(REPORT_FILE);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| PretrainError::Resume { path: path.clone(), why: e.to_string() })?;
        let before: PretrainReport = serde_json::from_str(&text)
            .map_err(|e| PretrainError::Resume { path: path.clone(), why: e.to_string() })?;
        if before.data_sha256 != data.sha256 {
            return Err(PretrainError::Resume {
                path,
                why: "the data changed since; pre-train afresh without --resume".into(),
            });
        }
        let same = PretrainConfig {
            steps: config.steps,
            checkpoint_every: config.checkpoint_every,
            ..before.config.clone()
        };
        if &same != config {
            return Err(PretrainError::Resume {
                path,
                why: format!(
                    "the run was started with {:?}; only --steps may change on --resume",
                    before.config
                ),
            });
        }
        run.load_state(&dir.join(STATE_FILE))?;
        let step = before.steps_done;
        report = PretrainReport { config: config.clone(), ..before };
        report.tcl.truncate(step);
        report.dynamics.truncate(step);
        report.action.truncate(step);
        report.step_seconds.truncate(step);
        report.batch_seconds.truncate(step);
    }
    progress.set_length(config.steps as u64);
    progress.set_position(report.steps_done as u64);
    let started = Instant::now();
    let seconds_before = report.seconds;
    let first_step = report.steps_done;
    // Loader threads build the next batches while the optimiser runs (loader k the steps
    // k, k + n, …): reading and decoding (a LeRobot dataset's videos above all) then costs the
    // step only what they cannot hide. Each step draws from its own seed, so how many loaders
    // there are changes nothing in what is learned.
    let loaders = loaders.max(1);
    let (batches, received) =
        crossbeam_channel::bounded::<(usize, Result<Batch, PretrainError>)>(LOADER_AHEAD * loaders);
    std::thread::scope(|scope| -> Result<PretrainReport, PretrainError> {
        // Owned here, so that however this returns (an error included) the receiver goes, and
        // loaders blocked on a full channel see it and stop instead of holding the scope open.
        let received = received;
        for k in 0..loaders {
            let batches = batches.clone();
            scope.spawn(move || {
                let mut pre = Preprocessor::default();
                for step in (first_step + k..config.steps).step_by(loaders) {
                    let batch = build_batch(data, config, step, &mut pre);
                    let failed = batch.is_err();
                    // The run stopped (an error, or done): nothing more to build.
                    if batches.send((step, batch)).is_err() || failed {
                        break;
                    }
                }
            });
        }
        drop(batches);
        let mut early = BTreeMap::new();
        for step in first_step..config.steps {
            let step_started = Instant::now();
            while !early.contains_key(&step) {
                let (s, batch) = received
                    .recv()
                    .map_err(|_| PretrainError::Config("the batch loaders stopped".into()))?;
                early.insert(s, batch);
            }
            let batch = early
                .remove(&step)
                .ok_or_else(|| PretrainError::Config("a batch went missing".into()))??;
            report.batch_seconds.push(step_started.elapsed().as_secs_f64());
            let b = config.batch as i64;
            let z = run.encoder.forward(&batch.images.to_device(device), true).view([
                b,
                sampler::FRAMES as i64,
                -1,
            ]);
            let losses = run.heads.losses(
                &z,
                &batch.windows.to_device(device),
                &batch.actions.to_device(device),
                &batch.shuffles_s0.to_device(device),
                &batch.shuffles_s2.to_device(device),
            );
            let total = losses.total(config.objectives);
            run.adam.zero_grad();
            total.backward();
            run.adam.apply();
            let values =
                [&losses.tcl, &losses.dynamics, &losses.action].map(|t| t.double_value(&[]));
            if values.iter().any(|v| !v.is_finite()) {
                return Err(PretrainError::Config(format!(
                    "step {step}: a loss is not finite (tcl {}, dyn {}, act {}); lower --lr",
                    values[0], values[1], values[2]
                )));
            }
            report.tcl.push(values[0]);
            report.dynamics.push(values[1]);
            report.action.push(values[2]);
            report.step_seconds.push(step_started.elapsed().as_secs_f64());
            report.steps_done = step + 1;
            report.seconds = seconds_before + started.elapsed().as_secs_f64();
            let [tcl, dynamics, action] = report.recent(25);
            progress.set_message(format!("tcl {tcl:.3}  dyn {dynamics:.3}  act {action:.3}"));
            progress.inc(1);
            // Without a terminal (a log file, CI) the bar is hidden: say where the run is instead.
            if progress.is_hidden() && report.steps_done.is_multiple_of(LOG_EVERY) {
                // The steps' own time, not the wall clock since the start: a paused run (SIGSTOP
                // while the tests own the cores) would otherwise read as a slow one.
                let per_step = tail_mean(&report.step_seconds, 25);
                tracing::info!(
                    "step {}/{}: tcl {tcl:.3}, dyn {dynamics:.3}, act {action:.3}, {per_step:.2} s a step (last 25 steps)",
                    report.steps_done,
                    config.steps
                );
            }
            if report.steps_done.is_multiple_of(config.checkpoint_every)
                || report.steps_done == config.steps
            {
                checkpoint(&run, &report, &dir, out)?;
            }
        }
        drop(received);
        if report.steps_done == 0 || !out.exists() {
            checkpoint(&run, &report, &dir, out)?;
        }
        Ok(report)
    })
}

fn checkpoint(
    run: &Run,
    report: &PretrainReport,
    dir: &Path,
    out: &Path,
) -> Result<(), PretrainError> {
    run.save_state(&dir.join(STATE_FILE), report.steps_done)?;
    run.write_encoder(out, report)?;
    let text =
        serde_json::to_string_pretty(report).map_err(|e| PretrainError::Config(e.to_string()))?;
    write_atomically(&dir.join(REPORT_FILE), |tmp| {
        std::fs::write(tmp, text).map_err(|cause| PretrainError::Io { path: tmp.to_owned(), cause })
    })?;
    let smooth = |v: &[f64]| -> Vec<f64> {
        (0..v.len())
            .map(|i| {
                v[i.saturating_sub(24)..=i].iter().sum::<f64>()
                    / (i - i.saturating_sub(24) + 1) as f64
            })
            .collect()
    };
    let series = [smooth(&report.tcl), smooth(&report.dynamics), smooth(&report.action)];
    Ok(crate::train::plot_curves(
        &dir.join(PLOT_FILE),
        &series.iter().map(Vec::as_slice).collect::<Vec<_>>(),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Adam as its paper and `torch.optim.Adam`'s documentation write it, in f64, for one value.
    fn textbook(lr: f64, grads: &[f64], mut p: f64) -> f64 {
        let (mut m, mut v) = (0.0, 0.0);
        for (t, g) in (1..).zip(grads) {
            m = BETA1 * m + (1.0 - BETA1) * g;
            v = BETA2 * v + (1.0 - BETA2) * g * g;
            let (m_hat, v_hat) = (m / (1.0 - BETA1.powi(t)), v / (1.0 - BETA2.powi(t)));
            p -= lr * m_hat / (v_hat.sqrt() + ADAM_EPS);
        }
        p
    }

    #[test]
    fn adam_steps_as_the_textbook_writes_them() {
        // Gradients of either sign, one near ε and a zero, over the steps where the bias
        // corrections still weigh most: a wrongly folded step size or ε shows at once.
        let grads = [[0.5, -2e-3, 1e-7], [0.4, 3e-3, -1e-7], [-1.0, 0.0, 2e-7], [0.2, -1e-3, 0.0]];
        let start = [1.0, -0.5, 0.25];
        let lr = 1e-2;
        let p = Tensor::from_slice(&start).set_requires_grad(true);
        let mut adam = Adam::new(lr, vec![("p".into(), p.shallow_clone())]);
        for g in &grads {
            adam.zero_grad();
            (&p * Tensor::from_slice(g)).sum(Kind::Double).backward();
            adam.apply();
        }
        for (i, &from) in start.iter().enumerate() {
            let want = textbook(lr, &grads.map(|g| g[i]), from);
            let got = p.double_value(&[i as i64]);
            assert!((got - want).abs() < 1e-12, "value {i}: {got} after 4 steps, textbook {want}");
        }
    }
}
