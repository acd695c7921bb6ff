//! `mcr collect`, `mcr inspect` and `mcr replay`: demonstrations in the stand-in, on disk, and
//! checked against the stand-in again.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};

use mcr::config::SimSetup;
use mcr::record::{self, EpisodeMeta, ImageFormat, Operator, RecordOptions, Recorder};
use mcr::robot::safety::SafetyFilter;
use mcr::sim::episode::{run_episode, EpisodeActor, EpisodeOutcome, EpisodeSpec, Expert, Playback, RecordSetup};
use mcr::sim::play::{NoisyExpert, Play};
use mcr::sim::variation::Variation;
use mcr::sim::{Cell, Start, TaskKind};

use crate::cli::{CollectArgs, DatasetArgs, ImageStorage, InspectArgs, ReplayArgs};

/// Demos are recorded at the paper's control rate.
pub const CONTROL_RATE_HZ: f64 = 10.0;

/// The metadata of an episode of `task` in the stand-in described by `setup`.
pub fn episode_meta(setup: &SimSetup, task: TaskKind, start: Start, operator: Operator, start_ns: i64) -> anyhow::Result<EpisodeMeta> {
    let c = &setup.config;
    Ok(EpisodeMeta {
        task: task.name().into(),
        operator,
        success: None,
        seed: Some(start.seed),
        start_spread: start.spread(),
        control_rate_hz: CONTROL_RATE_HZ,
        image_topic: c.camera.image_topic.clone(),
        camera_info_topic: c.camera.info_topic.clone(),
        joints_topic: c.joints.topic.clone(),
        gripper_joint: c.gripper.joint_name.clone(),
        gripper_closed_rad: c.gripper.closed_position_rad,
        mcr_version: env!("CARGO_PKG_VERSION").into(),
        calibration_sha256: record::calibration_sha256(&setup.calibration_files()).context("hashing the calibration files")?,
        started_unix_ns: start_ns,
        final_object_position_m: None,
    })
}

pub fn collect(args: &CollectArgs) -> anyhow::Result<()> {
    let setup = SimSetup::load(&args.config)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let paths = collect_demos(&setup, args)?;
    println!("{} {} demos in {}", paths.len(), args.task, args.out.display());
    Ok(())
}

/// Record the scripted demos `args` asks for into `args.out`; returns the files kept.
fn collect_demos(setup: &SimSetup, args: &CollectArgs) -> anyhow::Result<Vec<PathBuf>> {
    let CollectArgs { task, episodes, first_seed, image, keep_failures, start: spread, .. } = *args;
    let out = &args.out;
    let mut cell = Cell::new(task, &setup.camera, &setup.home)?;
    let filter = SafetyFilter::new(setup.limits.clone(), setup.workspace.clone());
    let options = record_options(image);
    let bar = ProgressBar::new(u64::from(episodes))
        .with_style(ProgressStyle::with_template("collecting {msg} demos {bar:30} {pos}/{len} {elapsed}").expect("static template"));
    bar.set_message(task.name());
    let (mut kept, mut failed) = (Vec::new(), 0);
    for i in 0..episodes {
        let seed = first_seed + u64::from(i);
        let path = out.join(format!("{task}_{seed:05}.mcap"));
        let spec = EpisodeSpec {
            start: spread.at(seed)?,
            period_s: 1.0 / CONTROL_RATE_HZ,
            max_steps: (task.time_limit_s() * CONTROL_RATE_HZ) as usize,
            steps_after_success: 5,
            camera_rate_hz: setup.config.camera.rate_hz,
        };
        let outcome =
            record_episode(setup, &mut cell, &spec, &mut Expert { period_s: spec.period_s }, &filter, scripted(setup, task, spec.start, &path, &options)?)?;
        if outcome.success || keep_failures {
            kept.push(path);
        } else {
            failed += 1;
            tracing::warn!("seed {seed}: the expert failed; discarding {}", path.display());
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if failed > 0 {
        tracing::info!("{failed} of {episodes} expert episodes failed and were not kept");
    }
    Ok(kept)
}

/// In-process episodes run on the simulated clock, so the recorder is waited for, not outrun.
pub fn record_options(image: ImageStorage) -> RecordOptions {
    RecordOptions {
        image_format: match image {
            ImageStorage::Raw => ImageFormat::Raw,
            ImageStorage::Jpeg => ImageFormat::Jpeg { quality: 90 },
        },
        wait_when_full: true,
        ..RecordOptions::default()
    }
}

/// Where and how an in-process episode is recorded.
pub struct Recording<'a> {
    pub path: &'a Path,
    pub options: &'a RecordOptions,
    /// Written at the start; completed with the verdict and the object's final position.
    pub meta: EpisodeMeta,
}

/// Run one in-process episode of `cell`'s task with `actor` and record it as `recording` says.
pub fn record_episode(
    setup: &SimSetup,
    cell: &mut Cell,
    spec: &EpisodeSpec,
    actor: &mut dyn EpisodeActor,
    filter: &SafetyFilter,
    recording: Recording,
) -> anyhow::Result<EpisodeOutcome> {
    let Recording { path, options, mut meta } = recording;
    let recorder = Recorder::start(path, &meta, options.clone())?;
    let rec = RecordSetup {
        recorder: recorder.handle(),
        camera: &setup.camera,
        gripper_joint: &meta.gripper_joint,
        gripper_closed_rad: meta.gripper_closed_rad,
        start_ns: meta.started_unix_ns,
    };
    let outcome = run_episode(cell, spec, actor, filter, Some(&rec))?;
    drop(rec);
    meta.success = Some(outcome.success);
    let p = outcome.final_object_position;
    meta.final_object_position_m = Some([p.x, p.y, p.z]);
    let summary = recorder.finish(&meta)?;
    if summary.dropped > 0 {
        bail!("{}: the recorder dropped {} messages; the episode is incomplete", path.display(), summary.dropped);
    }
    Ok(outcome)
}

/// A scripted episode's recording into `path`.
fn scripted<'a>(setup: &SimSetup, task: TaskKind, start: Start, path: &'a Path, options: &'a RecordOptions) -> anyhow::Result<Recording<'a>> {
    Ok(Recording { path, options, meta: episode_meta(setup, task, start, Operator::Scripted, mcr::wire::wall_ns())? })
}

/// Seeds below this belong to evaluation (0…) and demos (1000…).
const FIRST_DATASET_SEED: u64 = 10_000;

/// How a pre-training episode is driven.
#[derive(Debug, Clone, Copy, serde::Serialize)]
#[serde(rename_all = "snake_case")]
enum Collection {
    /// The clean scripted expert.
    Expert,
    /// The expert with noise and pushes it recovers from.
    Noisy,
    /// Free play over the table and the task's objects.
    Play,
}

impl Collection {
    /// As in file names and dataset.json.
    fn name(self) -> &'static str {
        match self {
            Collection::Expert => "expert",
            Collection::Noisy => "noisy",
            Collection::Play => "play",
        }
    }
}

/// Episode `i`'s task and operator: the three scenes in turn; of each ten, three clean, four
/// noisy and three play.
fn dataset_plan(i: u32) -> (TaskKind, Collection) {
    let task = TaskKind::ALL[i as usize % 3];
    let collection = match (i / 3) % 10 {
        0..=2 => Collection::Expert,
        3..=6 => Collection::Noisy,
        _ => Collection::Play,
    };
    (task, collection)
}

#[derive(serde::Serialize)]
struct DatasetEntry {
    file: String,
    task: TaskKind,
    collection: Collection,
    seed: u64,
    steps: usize,
    success: bool,
}

/// `mcr dataset`: robot data for pre-training, recorded as demos are.
pub fn dataset(args: &DatasetArgs) -> anyhow::Result<()> {
    if args.first_seed < FIRST_DATASET_SEED {
        bail!("--first-seed {} overlaps the seeds of evaluation (0…) and demos (1000…); start at {FIRST_DATASET_SEED} or above", args.first_seed);
    }
    let setup = SimSetup::load(&args.config)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let filter = SafetyFilter::new(setup.limits.clone(), setup.workspace.clone());
    let options = record_options(args.image);
    let period_s = 1.0 / CONTROL_RATE_HZ;
    let bar = ProgressBar::new(u64::from(args.episodes)).with_style(
        ProgressStyle::with_template("recording pre-training data {bar:30} {pos}/{len} episodes, {elapsed} (ETA {eta}) {msg}").expect("static template"),
    );
    let mut entries = Vec::new();
    let started = std::time::Instant::now();
    for i in 0..args.episodes {
        let seed = args.first_seed + u64::from(i);
        let (task, collection) = dataset_plan(i);
        let mut cell = Cell::varied(task, &setup.camera, &setup.home, &Variation::draw(seed))?;
        let name = format!("{}_{task}_{seed:05}.mcap", collection.name());
        let path = args.out.join(&name);
        let (max_steps, mut actor): (usize, Box<dyn EpisodeActor>) = match collection {
            Collection::Expert => ((task.time_limit_s() * CONTROL_RATE_HZ) as usize, Box::new(Expert { period_s })),
            Collection::Noisy => ((task.time_limit_s() * CONTROL_RATE_HZ) as usize, Box::new(NoisyExpert::new(seed, period_s))),
            Collection::Play => (args.play_steps, Box::new(Play::new(seed, period_s))),
        };
        // Frames at the control rate: the steps are what pre-training samples.
        let spec = EpisodeSpec { start: Start::seed(seed), period_s, max_steps, steps_after_success: 10, camera_rate_hz: CONTROL_RATE_HZ };
        let outcome = record_episode(&setup, &mut cell, &spec, actor.as_mut(), &filter, scripted(&setup, task, spec.start, &path, &options)?)?;
        entries.push(DatasetEntry { file: name, task, collection, seed, steps: outcome.steps, success: outcome.success });
        let manifest = serde_json::json!({ "first_seed": args.first_seed, "control_rate_hz": CONTROL_RATE_HZ, "episodes": entries });
        std::fs::write(args.out.join("dataset.json"), serde_json::to_string_pretty(&manifest)?)
            .with_context(|| format!("writing {}", args.out.join("dataset.json").display()))?;
        bar.set_message(format!("{} steps", entries.iter().map(|e| e.steps).sum::<usize>()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let steps: usize = entries.iter().map(|e| e.steps).sum();
    println!(
        "{} episodes, {steps} steps, in {} ({:.0} s); seeds {}..{}",
        entries.len(),
        args.out.display(),
        started.elapsed().as_secs_f64(),
        args.first_seed,
        args.first_seed + u64::from(args.episodes)
    );
    Ok(())
}

pub fn inspect(args: &InspectArgs) -> anyhow::Result<()> {
    if let Some(out) = &args.recover {
        let kept = record::recover(&args.path, out)?;
        println!("recovered {kept} messages from {} into {}", args.path.display(), out.display());
        return Ok(());
    }
    let summaries = record::inspect(&args.path)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summaries)?);
        return Ok(());
    }
    for s in &summaries {
        let success = match s.success {
            Some(true) => "success",
            Some(false) => "failure",
            None => "no verdict",
        };
        println!("{}: {} episode, {:.1} s, {} steps, {success}", s.path.display(), s.task, s.duration_s, s.steps);
        for t in &s.topics {
            println!("  {:<45} {:<32} {:>6} msgs {:>7.1} Hz   longest gap {:>6.3} s", t.topic, t.schema, t.count, t.rate_hz, t.max_gap_s);
        }
    }
    if summaries.len() > 1 {
        let ok = summaries.iter().filter(|s| s.success == Some(true)).count();
        let total: f64 = summaries.iter().map(|s| s.duration_s).sum();
        println!("{} episodes, {ok} successful, {:.1} s in all", summaries.len(), total);
    }
    Ok(())
}

pub fn replay(args: &ReplayArgs) -> anyhow::Result<()> {
    let setup = SimSetup::load(&args.config)?;
    let episode = record::Episode::open(&args.episode)?;
    let meta = &episode.meta;
    let task: TaskKind = meta.task.parse().map_err(|e: String| anyhow::anyhow!("{}: {e}", args.episode.display()))?;
    let Some(seed) = meta.seed else { bail!("{} has no seed: only stand-in episodes can be replayed", args.episode.display()) };
    let start = Start::with_spread(seed, meta.start_spread).map_err(|e| anyhow::anyhow!("{}: metadata: {e}", args.episode.display()))?;
    let actions: Vec<_> = episode.actions()?.into_iter().map(|(_, a)| a).collect();
    if actions.is_empty() {
        bail!("{} has zero steps (no actions on {})", args.episode.display(), record::ACTION_TOPIC);
    }
    let recorded_path = episode.ee_path()?;
    let mut cell = Cell::new(task, &setup.camera, &setup.home)?;
    // The recorded actions already passed this filter; passing them again changes nothing
    // unless the calibration changed since, and keeps the replay as safe as the recording.
    let filter = SafetyFilter::new(setup.limits.clone(), setup.workspace.clone());
    let period_s = 1.0 / meta.control_rate_hz;
    let spec = EpisodeSpec { start, period_s, max_steps: actions.len(), steps_after_success: usize::MAX, camera_rate_hz: setup.config.camera.rate_hz };
    let outcome = run_episode(&mut cell, &spec, &mut Playback { actions: actions.into_iter() }, &filter, None)?;
    // Compare the flange at each step with the recorded pose logged at that step's time.
    let action_times: Vec<u64> = episode.actions()?.into_iter().map(|(t, _)| t).collect();
    let mut path_error: f64 = 0.0;
    for (t, replayed) in action_times.iter().zip(&outcome.ee_path) {
        if let Some((_, recorded)) = recorded_path.iter().rev().find(|(rt, _)| rt <= t) {
            path_error = path_error.max((recorded - replayed).norm());
        }
    }
    let object_error = meta.final_object_position_m.map(|p| (nalgebra::Vector3::from(p) - outcome.final_object_position).norm());
    println!("replayed {} steps of {} (seed {seed})", outcome.steps, args.episode.display());
    println!("  success: recorded {:?}, replayed {}", meta.success, outcome.success);
    println!("  flange path error: max {:.2} mm", path_error * 1e3);
    if let Some(e) = object_error {
        println!("  final object position error: {:.2} mm", e * 1e3);
    }
    let matches = meta.success.is_none_or(|s| s == outcome.success) && path_error <= args.tolerance_m && object_error.is_none_or(|e| e <= args.tolerance_m);
    if !matches {
        bail!("the replay does not match the recording (tolerance {} m)", args.tolerance_m);
    }
    println!("  matches the recording");
    Ok(())
}
